"""Tests of ssr_torch.spec.regions: boxes, H-polytopes and their construction from config data."""

import math

import numpy as np
import pytest
import torch

from ssr_torch.errors import InputError
from ssr_torch.spec.regions import Box, Polytope, make_region, make_regions

DTYPES = [torch.float32, torch.float64]


@pytest.mark.parametrize("dtype", DTYPES)
def test_box_contains(dtype):
    box = Box([0.0, -1.0], [1.0, 2.0])
    y = torch.tensor([[0.5, 0.0], [0.0, -1.0], [1.0, 2.0], [1.01, 0.0], [0.5, -1.5]], dtype=dtype)
    assert box.contains(y).tolist() == [True, True, True, False, False]
    assert box.dim == 2
    # batch dimensions are kept
    grid = torch.rand(4, 5, 2, dtype=dtype) * 3 - 1
    expected = ((grid[..., 0] >= 0) & (grid[..., 0] <= 1) & (grid[..., 1] >= -1)
                & (grid[..., 1] <= 2))
    assert torch.equal(box.contains(grid), expected)


@pytest.mark.parametrize("dtype", DTYPES)
def test_polytope_contains(dtype):
    tri = Polytope([[-1, 0], [0, -1], [1, 1]], [0, 0, 1])  # the simplex x, y ≥ 0, x + y ≤ 1
    y = torch.tensor([[0.2, 0.2], [0.0, 0.0], [0.5, 0.5], [0.6, 0.6], [-0.1, 0.5]], dtype=dtype)
    assert tri.contains(y).tolist() == [True, True, True, False, False]
    assert tri.dim == 2
    pts = torch.rand(1000, 2, dtype=dtype) * 2 - 0.5
    expected = (pts[:, 0] >= 0) & (pts[:, 1] >= 0) & (pts.sum(1) <= 1)
    assert torch.equal(tri.contains(pts), expected)


def test_polytope_3d_matches_box():
    box = Box([0, 0, 0], [1, 2, 3])
    poly = Polytope([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]],
                    [1, 0, 2, 0, 3, 0])
    pts = torch.rand(2000, 3, dtype=torch.float64) * 5 - 1
    assert torch.equal(box.contains(pts), poly.contains(pts))


def test_frozen_and_normalised():
    box = Box(np.array([0, 1]), torch.tensor([1.0, 2.0]))
    assert box.lo == (0.0, 1.0) and box.hi == (1.0, 2.0)
    assert hash(box) == hash(Box((0, 1), (1, 2)))
    with pytest.raises(Exception):
        box.lo = (5.0, 5.0)
    poly = Polytope(np.eye(2), [1, 1])
    assert poly.H == ((1.0, 0.0), (0.0, 1.0))


def test_make_region():
    assert make_region("goal", {"lo": [0, 0], "hi": [1, 1]}) == Box((0, 0), (1, 1))
    assert make_region("obs", {"H": [[1, 1]], "b": [2]}) == Polytope(((1, 1),), (2,))
    box = Box((0,), (1,))
    assert make_region("g", box) is box


@pytest.mark.parametrize("spec, word", [
    ({"lo": [1, 0], "hi": [0, 1]}, "exceeds"),
    ({"lo": [0, 0], "hi": [1]}, "entries"),
    ({"lo": [], "hi": []}, "empty"),
    ({"lo": [0, math.nan], "hi": [1, 1]}, "finite"),
    ({"lo": [0, -math.inf], "hi": [1, 1]}, "finite"),
    ({"lo": [0, "a"], "hi": [1, 1]}, "numbers"),
    ({"lo": [0, True], "hi": [1, 1]}, "numbers"),
    ({"lo": 0, "hi": 1}, "list"),
    ({"lo": [[0]], "hi": [[1]]}, "numbers"),
    ({"H": [[1, 0], [0, 1]], "b": [1]}, "rows"),
    ({"H": [[1, 0], [0]], "b": [1, 1]}, "lengths"),
    ({"H": [], "b": []}, "non-empty"),
    ({"H": [[0, 0]], "b": [1]}, "zero"),
    ({"H": [[1, math.inf]], "b": [1]}, "finite"),
    ({"H": [[1, 0]], "b": [math.nan]}, "finite"),
    ({"lo": [0], "hi": [1], "H": [[1]]}, "keys"),
    ({"low": [0], "high": [1]}, "keys"),
    ([0, 1], "mapping"),
])
def test_bad_region(spec, word):
    with pytest.raises(InputError) as info:
        make_region("goal", spec)
    assert info.value.field == "spec.regions.goal"
    assert word in info.value.reason


def test_make_regions():
    regs = make_regions({"a": {"lo": [0, 0], "hi": [1, 1]}, "b": {"H": [[1, 0]], "b": [0]}}, 2)
    assert set(regs) == {"a", "b"} and isinstance(regs["b"], Polytope)
    with pytest.raises(InputError) as info:
        make_regions({"a": {"lo": [0, 0], "hi": [1, 1]}, "c": {"lo": [0], "hi": [1]}}, 2)
    assert info.value.field == "spec.regions.c" and "dimension" in info.value.reason
    for bad in ("G", "true", "1x", "a-b"):
        with pytest.raises(InputError) as info:
            make_regions({bad: {"lo": [0], "hi": [1]}}, 1)
        assert info.value.field == f"spec.regions.{bad}"
    with pytest.raises(InputError, match="spec.regions"):
        make_regions([("a", {"lo": [0], "hi": [1]})], 1)


def test_contains_checks_shape():
    with pytest.raises(InputError):
        Box((0, 0), (1, 1)).contains(torch.zeros(3, 3))
    with pytest.raises(InputError):
        Polytope(((1.0, 0.0),), (1.0,)).contains(torch.zeros(3, dtype=torch.int64))
