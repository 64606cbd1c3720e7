"""The refined controller, closed-loop simulation and the Monte Carlo check of the certificate."""

import dataclasses

import numpy as np
import pytest
import torch

from ssr_torch import (SsrOptions, GaussianNoise, Grid, InputError, ParameterSet,
                       SolverOptions, build_abstraction, make_regions)
from ssr_torch.pipeline import synthesize
from ssr_torch.models import get_model
from ssr_torch.refinement import (Controller, clopper_pearson_upper, monte_carlo_check,
                                  sample_thetas, simulate)
from ssr_torch.systems import NonlinearParametricSystem
from ssr_torch.certificates import SsrCertificate
from ssr_torch.app.validate import horizon_bound

from cases import LINEAR_REGIONS, linear_system

H = 20


def synth(system, cells=(80, 80), eps2=1.0, backend="exact", zero_delta=False, regions=LINEAR_REGIONS,
          formula="!p2 U p1", lo=(-10, -10), hi=(10, 10), inputs=3, horizon=H):
    g = Grid(lo, hi, cells)
    regions = make_regions(regions, 2)
    solver = SolverOptions(backend=backend)
    ab = build_abstraction(system, g, formula, regions, inputs_per_axis=inputs,
                           options=SsrOptions(eps2=eps2), solver=solver)
    if zero_delta:
        ab.delta = torch.zeros_like(ab.delta)
    sol = synthesize(ab, solver).solution
    ctl = Controller.from_abstraction(ab, sol, formula, regions)
    return ab, ctl, horizon_bound(SsrCertificate(ab), ctl, horizon)


@pytest.fixture(scope="module")
def linear_case():
    return synth(linear_system())


def thetas_of(system, n_random=3):
    return np.vstack([system.theta_set.vertices, sample_thetas(system.theta_set, n_random)])


def test_linear_closed_loop_has_no_violations(linear_case):
    ab, ctl, bound = linear_case
    system = linear_system()
    res = monte_carlo_check(system, ctl, bound, thetas_of(system), horizon=H, cells=15,
                            trajectories=300)
    assert res["checks"] == 15 * 7
    assert res["violations"] == 0 and res["worst_margin"] >= 0


def test_a_check_stopped_before_it_starts_says_so(linear_case):
    """A signal that cut the H-step bound short leaves zeros that say nothing: the check
    reports ``interrupted`` with 0 checks, not "no cell has a positive bound" (which read as a
    passed check; found by the review of issue 24's time-limited rows). Without the signal
    the same zeros give the note."""
    import os
    import signal

    from ssr_torch.interrupts import stop_on_signals

    ab, ctl, bound = linear_case
    system = linear_system()
    zeros = np.zeros_like(bound)
    with stop_on_signals():
        os.kill(os.getpid(), signal.SIGTERM)
        res = monte_carlo_check(system, ctl, zeros, thetas_of(system), horizon=H, cells=5,
                                trajectories=10)
    assert res["interrupted"] is True and res["checks"] == 0
    assert "positive" not in res["note"]
    res = monte_carlo_check(system, ctl, zeros, thetas_of(system), horizon=H, cells=5,
                            trajectories=10)
    assert not res.get("interrupted") and res["note"] == "no cell has a positive bound"


def test_relation_is_kept_along_the_closed_loop(linear_case):
    ab, ctl, _ = linear_case
    system = linear_system()
    x0 = torch.tensor(np.random.default_rng(0).uniform(-9, 9, size=(400, 2)))
    ctl.reset(x0)
    x = x0
    gen = torch.Generator().manual_seed(1)
    L = torch.as_tensor(system.noise.chol)
    theta = torch.tensor([0.09, -0.09], dtype=torch.float64)
    for _ in range(15):
        u = ctl.step(x)
        # the input only depends on (x̃, q): the controller holds no θ
        assert torch.all((u.abs() <= 1.0 + 1e-12))
        x = system.mean(x, u, theta) + torch.randn(400, 2, generator=gen, dtype=torch.float64) @ L.T
        ctl.observe(x)
        rel = ctl.relation
        inside = torch.isfinite(rel)
        assert torch.all(rel[inside] <= ab.stage2.rho * (1 + 1e-9))
    assert not any("theta" in f.name for f in dataclasses.fields(Controller) if f.name != "system_spec")


def test_teeth_delta_forced_to_zero_with_a_large_theta():
    ab, ctl, bound = synth(linear_system(), zero_delta=True)
    truth = linear_system(radius=1.0)  # the plant's real Θ is far larger than what δ = 0 stands for
    res = monte_carlo_check(truth, ctl, bound, truth.theta_set.vertices, horizon=H, cells=15,
                            trajectories=300)
    assert res["violations"] > 0 and res["worst_margin"] < -0.1


def test_teeth_wrong_noise_scale():
    """A certificate computed for Σ = 0.02 I (Θ = {0}, δ = 0) fails for a plant with Σ = 2 I."""
    ab, ctl, bound = synth(linear_system(radius=0.0, cov=0.02), eps2=None, cells=(150, 150), horizon=40)
    truth = linear_system(radius=0.0, cov=2.0)
    res = monte_carlo_check(truth, ctl, bound, truth.theta_set.vertices, horizon=40, cells=15,
                            trajectories=300)
    assert res["violations"] > 0
    same = monte_carlo_check(linear_system(radius=0.0, cov=0.02), ctl, bound,
                             truth.theta_set.vertices, horizon=40, cells=15, trajectories=300)
    assert same["violations"] == 0


def test_save_and_load_give_identical_actions(tmp_path, linear_case):
    _, ctl, _ = linear_case
    ctl.save(tmp_path / "controller.npz")
    back = Controller.load(tmp_path / "controller.npz")
    system = linear_system()
    x0 = torch.tensor(np.random.default_rng(3).uniform(-9, 9, size=(200, 2)))
    a = simulate(system, ctl, x0, torch.tensor([0.05, 0.0]), 10, seed=5)
    b = simulate(system, back, x0, torch.tensor([0.05, 0.0]), 10, seed=5)
    assert torch.equal(a.u, b.u) and torch.equal(a.x, b.x) and torch.equal(a.q, b.q)


def test_simulation_is_seeded(linear_case):
    _, ctl, _ = linear_case
    x0 = torch.zeros(50, 2, dtype=torch.float64)
    a = simulate(linear_system(), ctl, x0, torch.zeros(2), 5, seed=1)
    b = simulate(linear_system(), ctl, x0, torch.zeros(2), 5, seed=1)
    c = simulate(linear_system(), ctl, x0, torch.zeros(2), 5, seed=2)
    assert torch.equal(a.x, b.x) and not torch.equal(a.x, c.x)


def test_bad_input(tmp_path, linear_case):
    _, ctl, _ = linear_case
    with pytest.raises(InputError) as err:
        ctl.reset(torch.tensor([[20.0, 0.0]]))
    assert err.value.field == "x0"
    with pytest.raises(InputError, match="no controller file"):
        Controller.load(tmp_path / "missing.npz")
    ctl.save(tmp_path / "c.npz")
    data = dict(np.load(tmp_path / "c.npz"))
    meta = str(data["meta"]).replace('"version": "', '"version": "0.0.0-')
    data["meta"] = np.array(meta)
    np.savez(tmp_path / "old.npz", **data)
    with pytest.raises(InputError, match="synthesize again"):
        Controller.load(tmp_path / "old.npz")


def test_clopper_pearson_against_exact_binomial():
    from scipy.stats import binom

    for n, k, a in [(100, 37, 0.05), (500, 499, 0.01), (50, 0, 0.1)]:
        up = float(clopper_pearson_upper(np.array(k), n, a))
        # P(X ≤ k | p = up) = α at the upper bound (exact definition of the CP bound)
        assert binom.cdf(k, n, up) == pytest.approx(a, rel=1e-6)
    assert float(clopper_pearson_upper(np.array(10), 10, 0.05)) == 1.0


def test_vanderpol_closed_loop_has_no_violations():
    spec = get_model("vanderpol")
    vdp = NonlinearParametricSystem(spec.fn, 2, 1, GaussianNoise(np.eye(2) * 0.2),
                                    ParameterSet.box([0.7], [1.3]), [1.0], [-1], [1])
    regions = {"p1": {"lo": [-3, -3], "hi": [3, 3]}, "p2": {"lo": [2, -1], "hi": [3, 1]}}
    ab, ctl, bound = synth(vdp, cells=(60, 60), eps2=0.1, regions=regions, formula="p1 U p2",
                           lo=(-3, -3), hi=(3, 3), inputs=5)
    assert bound.max() > 0.5
    res = monte_carlo_check(vdp, ctl, bound, thetas_of(vdp, 2), horizon=H, cells=15,
                            trajectories=300)
    assert res["checks"] == 15 * 4 and res["violations"] == 0


def test_outside_its_domain_the_controller_says_so(linear_case):
    """Off the grid, after acceptance and in the sink: the documented fallback and the flag."""
    ab, ctl, _ = linear_case
    x0 = torch.tensor([[7.0, -2.0], [-5.0, -5.0], [7.0, 2.0]])  # in p1 (accepted), free, in p2
    ctl.reset(x0)
    u = ctl.step(x0)
    centre = (ctl.inputs.amin(0) + ctl.inputs.amax(0)) / 2
    assert ctl.out_of_domain.tolist() == [True, False, True]  # accepting, inside, sink
    assert torch.equal(u[0], centre) and torch.equal(u[2], centre)
    assert torch.equal(u[1], ctl.inputs[ctl.policy[ctl.q[1], ctl.cell[1]]])
    ctl.step(torch.tensor([[7.0, -2.0], [50.0, 50.0], [7.0, 2.0]]))  # loop 1 leaves the grid
    assert ctl.cell[1] == -1 and ctl.out_of_domain[1]


@pytest.mark.slow
def test_full_covariance_by_whitening():
    """Σ with correlation (DESIGN §2): δ1 is the closed form and the Monte Carlo check passes,
    simulated on the plant in its own coordinates x (the controller maps x to z = L⁻¹x)."""
    from scipy.stats import norm

    S = np.array([[0.5, 0.3], [0.3, 0.5]])
    plant = linear_system(cov=S)
    ab, ctl, bound = synth(plant)
    L = np.linalg.cholesky(S)
    g = max(np.linalg.norm(np.linalg.solve(L, v)) for v in ParameterSet.box([-0.09] * 2,
                                                                               [0.09] * 2).vertices)
    assert float(ab.delta1[0]) == pytest.approx(1 - 2 * norm.cdf(-g / 2), rel=1e-12)
    assert np.allclose(ab.to_grid @ L, np.eye(2))
    assert np.allclose(ab.system.noise.cov, np.eye(2))
    res = monte_carlo_check(plant, ctl, bound, thetas_of(plant, 2), horizon=H, cells=15,
                            trajectories=300)
    assert res["checks"] > 0 and res["violations"] == 0
    # the controller reads x: an x0 in p1 is accepted at once, whatever z it maps to
    ctl.reset(torch.tensor([[7.0, -2.0]]))
    assert bool(ctl.done[0])
    # `u = step(x)` alone (observe called by step) is the same loop as step + observe: both
    # map the plant's x to z once (a step that whitened twice applied other inputs from k = 1)
    explicit, implicit = (_inputs_along(ctl, plant, observe) for observe in (True, False))
    assert torch.equal(explicit, implicit)
    assert len(torch.unique(explicit.reshape(-1, 2), dim=0)) > 1  # the policy does vary


def _inputs_along(ctl, plant, observe: bool, steps: int = 12, loops: int = 40) -> torch.Tensor:
    """Inputs [steps, loops, m] of closed loops from x0 = (0, −2) under θ = 0, fixed noise."""
    gen = torch.Generator().manual_seed(5)
    L = torch.tensor(plant.noise.chol)
    A, B = torch.tensor(plant.A), torch.tensor(plant.B)
    x = torch.tensor([[0.0, -2.0]], dtype=torch.float64).repeat(loops, 1)
    ctl.reset(x)
    us = []
    for _ in range(steps):
        u = ctl.step(x)
        us.append(u)
        x = x @ A.T + u @ B.T + torch.randn(x.shape, generator=gen, dtype=torch.float64) @ L.T
        if observe:
            ctl.observe(x)
    return torch.stack(us)
