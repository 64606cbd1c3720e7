"""The shared test cases (tests/cases.py) are the models the shipped configs build."""

import numpy as np
import pytest
import torch

from ssr_torch.app.builders import system_from_config
from ssr_torch.app.config import compose_config
from ssr_torch.systems import LinearParametricSystem, NonlinearParametricSystem

from cases import (LINEAR_REGIONS, VDP_REGIONS, linear_grid, linear_system, vanderpol_grid,
                   vanderpol_system)


def _same_parameter_set(a, b):
    return a.kind == b.kind and np.array_equal(a.lo, b.lo) and np.array_equal(a.hi, b.hi)


def _same_common(ours, shipped):
    """Noise, Θ, θ0 and the input box agree exactly."""
    assert np.array_equal(ours.noise.cov, shipped.noise.cov)
    assert _same_parameter_set(ours.theta_set, shipped.theta_set)
    assert np.array_equal(ours.theta0, shipped.theta0)
    assert np.array_equal(ours.input_lo, shipped.input_lo)
    assert np.array_equal(ours.input_hi, shipped.input_hi)


def _grid_and_regions(cfg):
    c = cfg.grid
    regions = {k: {"lo": list(v.lo), "hi": list(v.hi)} for k, v in cfg.spec.regions.items()}
    return list(c.lo), list(c.hi), list(c.cells), regions


def test_linear_case_is_conf_system_linear():
    cfg = compose_config(["system=linear"])
    shipped, ours = system_from_config(cfg), linear_system()
    assert isinstance(shipped, LinearParametricSystem) and isinstance(ours, LinearParametricSystem)
    _same_common(ours, shipped)
    assert np.array_equal(ours.A, shipped.A) and np.array_equal(ours.B, shipped.B)
    assert np.array_equal(ours.E, shipped.E)
    lo, hi, cells, regions = _grid_and_regions(cfg)
    g = linear_grid(cells[0])
    assert list(g.lo) == lo and list(g.hi) == hi and list(g.cells) == cells
    assert regions == LINEAR_REGIONS


def test_vanderpol_case_is_conf_system_vanderpol():
    cfg = compose_config(["system=vanderpol"])
    shipped, ours = system_from_config(cfg), vanderpol_system()
    assert isinstance(ours, NonlinearParametricSystem) and ours.name == shipped.name
    _same_common(ours, shipped)
    assert dict(ours.params) == dict(shipped.params)
    # the same f: compare the maps at random points (the registered function itself)
    gen = torch.Generator().manual_seed(0)
    x = torch.rand(64, 2, generator=gen, dtype=torch.float64) * 6 - 3
    u = torch.rand(64, 1, generator=gen, dtype=torch.float64) * 2 - 1
    th = torch.full((64, 1), 1.2, dtype=torch.float64)
    assert torch.equal(ours.f(x, u, th, **ours.params), shipped.f(x, u, th, **shipped.params))
    lo, hi, cells, regions = _grid_and_regions(cfg)
    g = vanderpol_grid(cells[0])
    assert list(g.lo) == lo and list(g.hi) == hi and list(g.cells) == cells
    assert regions == VDP_REGIONS


def test_the_comparison_catches_a_drifted_case():
    """The check is not vacuous: a case with another Θ or another Σ is told apart."""
    shipped = system_from_config(compose_config(["system=linear"]))
    with pytest.raises(AssertionError):
        _same_common(linear_system(radius=0.1), shipped)
    with pytest.raises(AssertionError):
        _same_common(linear_system(cov=0.4), shipped)
