"""The certificate methods' checks before anything is solved (``ssr_torch.methods``): what the
interval MDP would refuse late is refused up front, so that ``Best`` fails before its (possibly
long) SSR half runs, with the same one-line error as the IMDP route gives."""

import numpy as np
import pytest
import torch

import ssr_torch as ssr
from ssr_torch import (IMDP, SSR, Best, GaussianNoise, Grid, InputError, LinearParametricSystem,
                       NonlinearParametricSystem, ParameterSet, Problem, SolverOptions,
                       SsrOptions, make_regions, synthesize)
from ssr_torch.imdp import synthesize_imdp

REGIONS = {"p1": {"lo": [4.0, -4.0], "hi": [10.0, 0.0]},
           "p2": {"lo": [4.0, 0.0], "hi": [10.0, 4.0]}}
GRID = Grid([-10.0, -10.0], [10.0, 10.0], (12, 12))
QUICK = SolverOptions(max_iter=20, progress=False)


def linear(cov=((0.5, 0.0), (0.0, 0.5))) -> LinearParametricSystem:
    """The paper's linear case study (conf/system/linear.yaml) with noise covariance ``cov``."""
    return LinearParametricSystem(A=np.eye(2) * 0.9, B=np.eye(2) * 0.7,
                                  noise=GaussianNoise(np.asarray(cov)),
                                  theta_set=ParameterSet.box([-0.09, -0.09], [0.09, 0.09]),
                                  theta0=np.zeros(2), input_lo=[-1.0, -1.0],
                                  input_hi=[1.0, 1.0])


def plain_torch_model() -> NonlinearParametricSystem:
    """A model on plain torch operations (torch.sin): SSR estimates its δ (uncertified), the
    interval MDP cannot bound it."""
    def f(x, u, th):
        return torch.stack([x[..., 0] + 0.1 * x[..., 1],
                            x[..., 1] + 0.1 * th[..., 0] * torch.sin(x[..., 0]) + u[..., 0]], -1)

    return NonlinearParametricSystem(f, 2, 1, GaussianNoise(np.eye(2) * 0.5),
                                     ParameterSet.box([0.9], [1.1]), [1.0], [-1.0], [1.0])


def noise_gain() -> LinearParametricSystem:
    """The linear case study with w = G v, G G^T singular: the interval MDP cannot whiten it
    (a full Σ is whitened: tests/imdp/test_full_covariance.py)."""
    import dataclasses

    return dataclasses.replace(linear(), noise=ssr.NoiseGain(np.array([[0.7], [0.7]])))


def problem(system, **kw) -> Problem:
    return Problem(system, GRID, "!p2 U p1", make_regions(REGIONS, 2), **kw)


@pytest.fixture
def no_ssr_half(monkeypatch):
    """The SSR half (its abstraction, the first thing it builds) fails the test if it runs."""
    def refuse(self, problem):
        raise AssertionError("the SSR half ran before the check")

    monkeypatch.setattr(SSR, "abstraction", refuse)


@pytest.mark.parametrize("case, field, words", [
    ("noise gain", "system.noise_gain", "positive definite"),
    ("plain torch model", "system.model", "ssr_torch.intervals operations"),
    ("memory budget", "solver.memory_budget", "transition bounds"),
])
def test_best_refuses_what_the_imdp_half_would_before_the_ssr_half(no_ssr_half, case, field,
                                                                    words):
    solver = {"memory budget": SolverOptions(memory_budget="64KiB")}.get(case, QUICK)
    system = {"noise gain": noise_gain(),
              "plain torch model": plain_torch_model()}.get(case, linear())
    best = Best(SSR(SsrOptions(eps2=2.0), solver), IMDP(solver=solver))
    with pytest.raises(InputError) as err:
        synthesize(problem(system), best)
    assert err.value.field == field and words in str(err.value), err.value
    assert "\n" not in str(err.value)
    with pytest.raises(InputError) as direct:  # IMDP.check alone: the same error
        IMDP(solver=solver).check(problem(system))
    assert str(direct.value) == str(err.value)


@pytest.mark.parametrize("case", ["noise gain", "plain torch model"])
def test_the_check_gives_the_error_the_imdp_route_gives(case):
    """The same field and message as the interval-MDP route itself (bounds.py) raises."""
    system = noise_gain() if case == "noise gain" else plain_torch_model()
    with pytest.raises(InputError) as late:
        synthesize_imdp(system, GRID, "!p2 U p1", make_regions(REGIONS, 2), max_iter=1,
                        progress=False)
    with pytest.raises(InputError) as early:
        IMDP().check(problem(system))
    assert early.value.field == late.value.field and str(early.value) == str(late.value)


def test_the_check_builds_no_bounds(monkeypatch):
    """One evaluation of f on the first cell: the transition bounds are not built."""
    import ssr_torch.imdp.bounds as bounds
    import ssr_torch.imdp.synthesis as route

    def refuse(*args, **kwargs):
        raise AssertionError("the check built the transition bounds")

    monkeypatch.setattr(bounds, "imdp_bounds", refuse)
    monkeypatch.setattr(route, "imdp_bounds", refuse)
    calls = []
    real = bounds.mean_boxes

    def count(system, grid, inputs, **kw):
        calls.append(grid.n_cells)
        return real(system, grid, inputs, **kw)

    monkeypatch.setattr(ssr.methods, "mean_boxes", count)
    sets = [ParameterSet.box([-r, -r], [r, r]) for r in (0.0, 0.05)]
    IMDP().check(problem(linear(), theta_sets=sets))
    assert calls == [1, 1]  # one cell per Θ


def test_a_valid_problem_is_not_refused():
    """Linear and an interval-ready nonlinear model (Van der Pol) pass the check, on the grid
    alone or with the problem; best-of then runs both halves as before."""
    from cases import vanderpol_system

    vdp = Problem(vanderpol_system(), Grid([-3.0, -3.0], [3.0, 3.0], (10, 10)), "F goal",
                  make_regions({"goal": {"lo": [-1.0, -1.0], "hi": [1.0, 1.0]}}, 2))
    for p in (problem(linear()), vdp):
        IMDP().check(p)
        IMDP().check(p.grid)
        Best().check(p)
    out = synthesize(problem(linear()), Best(SSR(SsrOptions(eps2=2.0), QUICK), IMDP(solver=QUICK)))
    assert len(out) == 1 and out[0].satisfaction.shape == GRID.cells
    assert np.array_equal(out[0].satisfaction,
                          np.maximum(out[0].first.satisfaction, out[0].second.satisfaction))
