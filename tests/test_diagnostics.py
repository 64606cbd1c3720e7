"""Warnings for degenerate labels and maps, and the δ = 0 / ε = 0 limits."""

import numpy as np
import pytest

from ssr_torch import Grid, SolverOptions, build_abstraction, make_regions, parse
from ssr_torch.pipeline import synthesize
from ssr_torch.diagnostics import label_warnings, limits, positive_atoms, zero_map_warning

from cases import LINEAR_REGIONS, linear_system

SOLVER = SolverOptions()


def build(cells, radius=0.09, formula="!p2 U p1", solver=SOLVER):
    regions = make_regions(LINEAR_REGIONS, 2)
    ab = build_abstraction(linear_system(radius), Grid([-10, -10], [10, 10], cells), formula, regions,
                           inputs_per_axis=3, solver=solver)
    return ab, regions


def test_positive_atoms():
    assert positive_atoms(parse("!p2 U p1")) == {"p1"}
    assert positive_atoms(parse("F (a & !b) | X c")) == {"a", "c"}


def test_swallowed_target_is_named_and_the_zero_map_explained():
    ab, regions = build((40, 40))  # ε = 3.54 > half of p1's 4-wide side
    msgs = label_warnings(parse("!p2 U p1"), ab.label_status, ab.dfa.aps, regions, ab.eps)
    assert len(msgs) == 1 and "'p1'" in msgs[0] and "empty" in msgs[0]
    assert f"{ab.eps:.4g}" in msgs[0] and "grid.cells" in msgs[0]
    sol = synthesize(ab, SOLVER).solution
    assert float(sol.satisfaction.max()) == 0.0
    assert "0 everywhere" in zero_map_warning(0.0, ab)


def test_no_warning_for_a_healthy_case():
    ab, regions = build((100, 100))
    assert label_warnings(parse("!p2 U p1"), ab.label_status, ab.dfa.aps, regions, ab.eps) == []
    assert zero_map_warning(0.3, ab) is None
    # an avoided region that covers every cell: its negation never holds
    big = make_regions({"p1": LINEAR_REGIONS["p1"], "p2": {"lo": [-30, -30], "hi": [30, 30]}}, 2)
    ab2 = build_abstraction(linear_system(), Grid([-10, -10], [10, 10], (100, 100)), "!p2 U p1", big,
                            inputs_per_axis=3, solver=SOLVER)
    msgs = label_warnings(parse("!p2 U p1"), ab2.label_status, ab2.dfa.aps, big, ab2.eps)
    assert len(msgs) == 1 and "!p2" in msgs[0]


@pytest.mark.slow
def test_limits_against_independent_runs():
    conv = SolverOptions(backend="conv", snap=3)  # any backend; this one is fast
    ab, regions = build((150, 150), solver=conv)
    lim = limits(ab, conv, ab.dfa.aps, regions)
    certified = float(synthesize(ab, conv).solution.satisfaction[0].mean())
    # δ = 0 is what Θ = {θ0} gives for this LTI model (δ1 = 0, δ2 = 0): the same kernel and ε
    nominal, _ = build((150, 150), radius=0.0, solver=conv)
    assert float(nominal.delta.max()) == 0.0 and nominal.eps == pytest.approx(ab.eps)
    exact = float(synthesize(nominal, conv).solution.satisfaction[0].mean())
    assert lim["mean_delta0"] == pytest.approx(exact, abs=1e-9)
    assert lim["mean_delta0"] > certified + 0.01 and lim["mean_eps0"] > certified + 0.01


@pytest.mark.slow
def test_a_void_limit_reuses_the_certificate(monkeypatch):
    """With δ = 0 already (Θ = {θ0}), the δ = 0 limit is the certificate's mean, not a second
    solve of the same problem; the ε = 0 limit is still solved."""
    import ssr_torch.diagnostics as diag

    conv = SolverOptions(backend="conv", snap=3)
    nominal, regions = build((100, 100), radius=0.0, solver=conv)
    sol = synthesize(nominal, conv).solution
    calls = []
    real = diag.robust_value_iteration
    monkeypatch.setattr(diag, "robust_value_iteration",
                        lambda *a, **k: calls.append(1) or real(*a, **k))
    lim = limits(nominal, conv, nominal.dfa.aps, regions, certified=sol)
    assert len(calls) == 1  # only ε = 0
    assert lim["mean_delta0"] == float(sol.satisfaction[0].double().mean())
    assert lim["converged_delta0"] and lim["mean_eps0"] > lim["mean_delta0"]
    again = limits(nominal, conv, nominal.dfa.aps, regions)  # without it: both solved
    assert len(calls) == 3 and again["mean_delta0"] == pytest.approx(lim["mean_delta0"], abs=1e-9)


def test_a_target_entirely_outside_the_grid_is_named_as_such():
    """Before, a goal beyond the grid got "shrunk by ε … holds no cell centre; try a finer
    grid", which no finer grid fixes. A goal that meets the grid keeps the old message."""
    from ssr_torch.diagnostics import output_box

    grid = Grid([-10, -10], [10, 10], (40, 40))
    far = make_regions({"p1": {"lo": [12.0, -4.0], "hi": [18.0, 0.0]},
                        "p2": LINEAR_REGIONS["p2"]}, 2)
    ab = build_abstraction(linear_system(), grid, "!p2 U p1", far, inputs_per_axis=3,
                           solver=SOLVER)
    domain = output_box(np.eye(2), grid)
    assert np.allclose(domain[0], [-10, -10]) and np.allclose(domain[1], [10, 10])
    msgs = label_warnings(parse("!p2 U p1"), ab.label_status, ab.dfa.aps, far, ab.eps, domain)
    assert len(msgs) == 1 and "entirely outside the grid" in msgs[0]
    assert "axis 0" in msgs[0] and "grid.lo" in msgs[0] and "finer" not in msgs[0]
    ab2, regions = build((40, 40))  # swallowed by ε but inside the grid: as before
    msgs = label_warnings(parse("!p2 U p1"), ab2.label_status, ab2.dfa.aps, regions, ab2.eps,
                          output_box(np.eye(2), ab2.grid))
    assert len(msgs) == 1 and "empty" in msgs[0] and "outside" not in msgs[0]
    # y = C x: a projection's box (C = [1, -1]: y ∈ [-20, 20])
    lo, hi = output_box(np.array([[1.0, -1.0]]), grid)
    assert np.allclose(lo, [-20]) and np.allclose(hi, [20])


def test_the_zero_map_warning_suggests_only_what_can_help():
    """integrator2 at 20², ε2 at the grid's rounding error: before, the warning suggested a
    smaller abstraction.eps2 (then refused) and never the interval-MDP certificate."""
    from ssr_torch import compose_config
    from ssr_torch.app.builders import abstraction_from_config

    probe = compose_config(["system=integrator2", "certificate=ssr", "grid.cells=[20,20]",
                            "abstraction.eps2=100"])
    _, ab, _ = abstraction_from_config(probe)
    floor = (ab.stage2.r + ab.stage2.r_s) * ab.stage2.eps2 / ab.stage2.rho
    cfg = compose_config(["system=integrator2", "certificate=ssr", "grid.cells=[20,20]",
                          f"abstraction.eps2={floor * (1 + 1e-9)!r}"])
    _, ab, _ = abstraction_from_config(cfg)
    msg = zero_map_warning(0.0, ab)
    assert "smaller abstraction.eps2" not in msg and "certificate=imdp" in msg
    assert "already this grid's rounding error" in msg
    assert "abstraction.interface=feedback" in msg  # not in use here
    # ε2 well above the floor: a smaller one is worth trying
    assert "smaller abstraction.eps2" in zero_map_warning(0.0, build((40, 40))[0])


def _uniform_reach(cells):
    """x⁺ = 2 x + u + w, w ~ U[−0.05, 0.05], u ∈ {−0.3, 0, 0.3}, F p with p = [−0.2, 0.2],
    certified by the interval MDP on ``cells`` cells of [−2, 2] (a cell of width h has means
    spread over 2h: a successor has a positive lower probability only if 2h < h + 2r)."""
    from ssr_torch import (IMDP, LinearParametricSystem, ParameterSet, Problem, UniformNoise,
                           synthesize as solve)

    system = LinearParametricSystem(A=[[2.0]], B=[[1.0]], noise=UniformNoise([0.05]),
                                    theta_set=ParameterSet.box([0.0], [0.0]), theta0=[0.0],
                                    input_lo=[-0.3], input_hi=[0.3])
    regions = make_regions({"p": {"lo": [-0.2], "hi": [0.2]}}, 1)
    problem = Problem(system, Grid([-2.0], [2.0], (cells,)), "F p", regions, inputs_per_axis=3)
    return solve(problem, IMDP(solver=SolverOptions(progress=False)))[0]


def test_a_map_positive_only_at_the_first_letter_is_named():
    """A bounded noise on cells wider than it: the interval MDP's successors all have lower
    probability 0, so only the target's own cells are certified (> 0) and the warning says why;
    on cells narrower than the noise, transitions earn value and there is no warning."""
    from ssr_torch.diagnostics import first_letter_warning

    coarse = _uniform_reach(20)  # cells 0.2 wide: means spread 0.4 > h + 2r = 0.3
    sat = coarse.satisfaction.reshape(-1)
    assert sat.max() > 0 and (sat > 0).sum() <= 2  # the cells inside p alone
    (msg,) = coarse.warnings()
    assert "first letter" in msg and "grid.cells" in msg
    fine = _uniform_reach(400)
    assert (fine.satisfaction > 0).sum() > 60 and fine.warnings() == []
    # the rule itself: one undecided cell with a positive bound silences it
    assert first_letter_warning(np.array([1.0, 0.0, 0.0]), np.array([True, False, False]))
    assert first_letter_warning(np.array([1.0, 0.2, 0.0]), np.array([True, False, False])) is None
    assert first_letter_warning(np.array([1.0, 1.0]), np.array([True, True])) is None
