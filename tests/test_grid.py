"""Grid.locate against the exact edges: a point lies in the cell it is assigned to, exactly."""

from fractions import Fraction

import numpy as np
import pytest
import torch

from ssr_torch.grid import Grid


def test_locate_agrees_with_the_edges_exactly():
    """Points on, and one ulp either side of, every edge: e_k ≤ z < e_{k+1} for the cell k
    it returns (the last cell closed), −1 outside [lo, hi]; checked in Fractions."""
    for lo, hi, n in [(-3.1, 4.7, 16), (-10.0, 10.0, 150), (0.3, 2.7, 7), (19.5, 20.5, 16)]:
        grid = Grid([lo], [hi], [n])
        e = grid.exact_edges(0)
        f = grid.edges(0)
        assert f[0] == lo and f[-1] == hi and np.all(np.diff(f) > 0)
        assert all(abs(Fraction(float(x)) - y) <= 4 * np.spacing(max(abs(lo), abs(hi))) for x, y in zip(f, e))
        near = np.array([float(v) for v in e])  # the floats nearest the exact edges
        z = np.concatenate([near, np.nextafter(near, -np.inf), np.nextafter(near, np.inf), f])
        k = grid.locate(torch.as_tensor(z[:, None])).numpy()
        for zi, ki in zip(z, k):
            if zi < lo or zi > hi:
                assert ki == -1
                continue
            assert 0 <= ki < n
            assert e[ki] <= Fraction(zi)
            assert Fraction(zi) < e[ki + 1] or (ki == n - 1 and zi == hi)


def test_locate_flat_index_in_c_order_and_float32():
    grid = Grid([-1.0, 0.0, 2.0], [1.0, 3.0, 4.0], [4, 3, 2])
    z = torch.tensor([[-1.0, 0.0, 2.0], [1.0, 3.0, 4.0], [0.0, 1.5, 3.0], [1.5, 0.0, 2.0]])
    assert grid.locate(z).tolist() == [0, 23, 2 * 6 + 1 * 2 + 1, -1]
    assert grid.locate(z.double()).tolist() == grid.locate(z).tolist()
    assert grid.locate(torch.tensor([[float("nan"), 0.0, 2.0]])).tolist() == [-1]


def test_locate_far_outside_and_non_finite():
    """Points far outside (where every float is an integer multiple of h) and ±inf, NaN: −1."""
    grid = Grid([-1.0, -1.0], [1.0, 1.0], [10, 10])
    z = torch.tensor([[1e30, 0.0], [-1e300, 0.0], [float("inf"), 0.0], [0.0, float("-inf")],
                      [float("nan"), 0.0], [2.0 ** 60, 2.0 ** 60], [0.05, 0.05]],
                     dtype=torch.float64)
    assert grid.locate(z).tolist() == [-1] * 6 + [5 * 10 + 5]


@pytest.mark.parametrize("lo, hi, n", [(0.0, 4.94e-322, 7), (-1.7e308, 1.7e308, 5),
                                       (1e16, 1e16 + 64, 32)])
def test_grids_whose_cells_cannot_be_represented_are_refused(lo, hi, n):
    """The review's degenerate grids: a subnormal width, an extent that overflows, cells
    narrower than 64 ulps of their coordinates."""
    from ssr_torch.errors import InputError

    with pytest.raises(InputError) as err:
        Grid([lo], [hi], [n])
    assert err.value.field == "grid.cells"
