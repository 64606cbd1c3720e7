"""The feedback interface û = ũ + K(x̂ − x̃) and ellipsoidal relations (LTI)."""

import math

import numpy as np
import pytest
import torch

from ssr_torch import (SsrOptions, GaussianNoise, Grid, InfeasibleError, InputError,
                       LinearParametricSystem, ParameterSet, SolverOptions, build_abstraction,
                       make_regions, tv_gaussian)
from ssr_torch.pipeline import synthesize
from ssr_torch.refinement import Controller, monte_carlo_check, sample_thetas, simulate
from ssr_torch.feedback import feedback_gain_linear
from ssr_torch.similarity import stage2_linear
from ssr_torch.certificates import SsrCertificate
from ssr_torch.app.validate import horizon_bound

from cases import LINEAR_REGIONS, linear_system, vanderpol_system



GRID = Grid([-10, -10], [10, 10], (150, 150))


def test_deadbeat_gain_closed_form():
    s = linear_system()
    K = -np.linalg.inv(s.B) @ s.A
    st = stage2_linear(s, GRID, None, K=K, budget=[0.4, 0.4])
    r = 0.5 * math.sqrt(2) * (20 / 150) / math.sqrt(0.5)
    assert st.contraction == pytest.approx(0.0, abs=1e-12)
    assert st.rho == pytest.approx(r) and st.eps2 == pytest.approx(r * math.sqrt(0.5))
    assert st.feedback == pytest.approx(r * np.linalg.norm(K @ s.noise.chol, axis=1))
    # the chosen gain is the deadbeat one when the budget allows it: exactly for the closed
    # form, to the interior-point solver's accuracy for the convex program
    K_auto, st_auto = feedback_gain_linear(s, GRID, None, [0.4, 0.4], method="pinv")
    assert np.allclose(K_auto, K) and st_auto.eps2 == pytest.approx(st.eps2)
    K_lmi, st_lmi = feedback_gain_linear(s, GRID, None, [0.4, 0.4], method="lmi")
    assert np.allclose(K_lmi, K, rtol=1e-3) and st_lmi.eps2 == pytest.approx(st.eps2, rel=1e-3)
    # and the smallest ε2 with δ2 = 0 falls tenfold against û = ũ
    assert st.eps2 < stage2_linear(s, GRID, None).eps2 / 9


def test_tight_budget_scales_the_gain_down():
    s = linear_system()
    K, st = feedback_gain_linear(s, GRID, None, [0.02, 0.02])
    assert np.all(st.feedback <= 0.02 * (1 + 1e-9))
    assert 0 < st.contraction < 0.9 and st.eps2 < stage2_linear(s, GRID, None).eps2


def test_non_invertible_input_matrix():
    A = np.array([[1.0, 0.1], [0.0, 1.0]])
    s = LinearParametricSystem(A=A, B=np.array([[0.0], [1.0]]), noise=GaussianNoise(np.eye(2) * 0.5),
                               theta_set=ParameterSet.box([-0.05] * 2, [0.05] * 2), theta0=[0, 0],
                               input_lo=[-1], input_hi=[1])
    with pytest.raises(InfeasibleError):
        stage2_linear(s, GRID, None)  # ‖A‖ > 1: no δ2 = 0 without feedback
    direct = stage2_linear(s, GRID, 1.0)
    K, st = feedback_gain_linear(s, GRID, 1.0, [0.5])
    assert st.delta2 <= direct.delta2 and np.all(st.feedback <= 0.5 + 1e-12)


def sample_ellipse(Q_inv, L, rho, n=20000, seed=0):
    z = np.random.default_rng(seed).normal(size=(n, 2))
    z = z / np.linalg.norm(z, axis=1, keepdims=True) * rho  # ‖Q L⁻¹ v‖ = ρ on the boundary
    return z @ (L @ Q_inv).T


def test_ellipsoidal_relation_formulas_hold_on_samples():
    s = linear_system(A=np.array([[0.8, 0.3], [-0.2, 0.7]]))
    D = np.array([[3.0, 0.5], [0.5, 1.0]])
    w, V = np.linalg.eigh(D)
    Q, Qinv = (V * np.sqrt(w)) @ V.T, (V / np.sqrt(w)) @ V.T
    L = s.noise.chol
    K = np.array([[-0.5, -0.2], [0.1, -0.6]])
    st = stage2_linear(s, GRID, 0.8, K=K, D=D, budget=[1.0, 1.0])
    v = sample_ellipse(Qinv, L, st.rho)
    M = lambda x: np.linalg.norm(x @ np.linalg.solve(L, np.eye(2)).T @ Q.T, axis=1)  # noqa: E731
    assert np.allclose(M(v), st.rho)
    assert np.linalg.norm(v, axis=1).max() <= st.eps2 * (1 + 1e-9)  # output distance (C = I)
    dv = v @ (s.A + s.B @ K).T
    assert M(dv).max() <= st.contraction * st.rho * (1 + 1e-9)
    assert np.abs(v @ K.T).max(0) == pytest.approx(st.feedback, rel=1e-3)
    # rounding radius in the M-norm: corners of the cell box
    h = GRID.width / 2
    corners = np.array([[a, b] for a in (-h[0], h[0]) for b in (-h[1], h[1])])
    assert st.r == pytest.approx(M(corners).max())
    # the δ2 bound: ‖L⁻¹γ2‖ ≤ ‖Q⁻¹‖(‖Δ‖_M − a)⁺ for the radial shrink used by the controller
    a = st.rho - st.r - st.r_s
    g = dv * np.clip(1 - a / M(dv), 0, None)[:, None]
    tv_needed = tv_gaussian(np.linalg.norm(np.linalg.solve(L, g.T).T, axis=1).max())
    assert tv_needed <= st.delta2 + 1e-12
    # a D that is not positive definite is refused
    with pytest.raises(InputError) as err:
        stage2_linear(s, GRID, 0.8, D=np.array([[1.0, 2.0], [2.0, 1.0]]))
    assert err.value.field == "abstraction.relation_D"


def test_bad_feedback_settings():
    s = linear_system()
    regions = make_regions(LINEAR_REGIONS, 2)
    with pytest.raises(InputError) as err:
        build_abstraction(s, GRID, "!p2 U p1", regions, inputs_per_axis=3,
                          options=SsrOptions(interface="feedback", feedback=1.0))
    assert err.value.field == "abstraction.feedback"
    with pytest.raises(InputError) as err:
        build_abstraction(s, GRID, "!p2 U p1", regions, inputs_per_axis=3,
                          options=SsrOptions(interface="feedback", feedback=0.01, K=(-np.linalg.inv(s.B) @ s.A).tolist()))
    assert err.value.field == "abstraction.K"
    with pytest.raises(InputError) as err:
        build_abstraction(s, GRID, "!p2 U p1", regions, inputs_per_axis=3,
                          options=SsrOptions(K=[[-1.0, 0.0], [0.0, -1.0]]))
    assert err.value.field == "abstraction.K"


def double_integrator():
    return LinearParametricSystem(A=np.array([[1.0, 0.1], [0.0, 1.0]]), B=np.array([[0.0], [1.0]]),
                                  noise=GaussianNoise(np.eye(2) * 0.5),
                                  theta_set=ParameterSet.box([-0.05] * 2, [0.05] * 2),
                                  theta0=[0, 0], input_lo=[-1], input_hi=[1])


def test_convex_program_inequalities_hold():
    """Each LMI candidate's claims, recomputed directly: ‖A + BK‖ in E ≤ κ, corners in E ≤ β,
    budget and output bounds over E (sampled boundary and closed forms)."""
    from ssr_torch.feedback import _whitened, lmi_candidates

    s = double_integrator()
    Aw, Bw, corners, out = _whitened(s, s.A, s.B, GRID, None)
    for eps2 in (None, 2.0):
        cands = lmi_candidates(Aw, Bw, corners, np.array([0.5]), out, eps2, [0.85, 0.9, 1.1])
        assert len(cands) >= 2
        for c in cands:
            w, V = np.linalg.eigh(c.P)
            S = (V * np.sqrt(w)) @ V.T  # E = S·(unit ball)
            Acl = Aw + Bw @ c.Kw
            assert np.linalg.norm(np.linalg.solve(S, Acl @ S), 2) <= c.kappa * (1 + 1e-5)
            beta = max(math.sqrt(x @ np.linalg.solve(c.P, x)) for x in corners)
            lim = 1 - c.kappa if eps2 is None else math.sqrt(c.value)
            assert beta <= lim * (1 + 1e-5) + 1e-9
            assert np.all(np.linalg.norm(c.Kw @ S, axis=1) <= 0.5 * (1 + 1e-5))
            bound = c.value if eps2 is None else eps2 ** 2
            assert np.linalg.norm(out @ S, 2) ** 2 <= bound * (1 + 1e-5)


def test_convex_program_beats_brute_force_and_the_closed_form():
    """Non-invertible B: −t·B⁺A finds no δ2 = 0 relation within the budget; the convex program
    does, and no (K, D) of a brute-force search does better than it."""
    s = double_integrator()
    with pytest.raises(InfeasibleError) as err:
        feedback_gain_linear(s, GRID, None, [0.5], method="pinv")
    assert err.value.field == "abstraction.feedback"
    K, st = feedback_gain_linear(s, GRID, None, [0.5], method="lmi")
    assert st.delta2 == 0.0 and st.feedback[0] <= 0.5 and st.contraction < 1
    # the certificate is the exact analysis of (K, D)
    again = stage2_linear(s, GRID, None, K=K, D=st.D, budget=[0.5])
    assert again.eps2 == pytest.approx(st.eps2) and again.rho == pytest.approx(st.rho)
    # brute force over (D = R diag(1, a) Rᵀ, K): random starts, then Nelder–Mead from the best
    from scipy.optimize import minimize

    def eps2_of(p):
        la, ang, k1, k2 = p
        R = np.array([[math.cos(ang), -math.sin(ang)], [math.sin(ang), math.cos(ang)]])
        try:
            return stage2_linear(s, GRID, None, K=np.array([[k1, k2]]),
                                 D=R @ np.diag([1.0, math.exp(la)]) @ R.T, budget=[0.5]).eps2
        except (InputError, InfeasibleError):
            return 1e3

    rng = np.random.default_rng(0)
    starts = rng.uniform([0, 0, -1.5, -1.5], [6, math.pi, 0.5, 0.5], size=(1500, 4))
    vals = np.array([eps2_of(p) for p in starts])
    best = min(minimize(eps2_of, starts[i], method="Nelder-Mead",
                        options=dict(maxiter=600, xatol=1e-6, fatol=1e-8)).fun
               for i in np.argsort(vals)[:4])
    assert best < 1.05 * st.eps2  # the search is not vacuous: it gets close
    assert st.eps2 <= best * (1 + 1e-3)


def test_convex_program_with_eps2_given_and_fixed_shape():
    s = double_integrator()
    direct = stage2_linear(s, GRID, 2.0)
    K, st = feedback_gain_linear(s, GRID, 2.0, [0.5])
    assert st.eps2 <= 2.0 and st.delta2 < direct.delta2 / 10
    again = stage2_linear(s, GRID, st.eps2, K=K, D=st.D, budget=[0.5])
    assert again.delta2 == pytest.approx(st.delta2)
    # a given shape D is kept; only K (and the radius) are designed
    D = np.array([[2.0, 0.3], [0.3, 1.0]])
    K2, st2 = feedback_gain_linear(s, GRID, 2.0, [0.5], D=D)
    assert np.allclose(st2.D, D) and st2.delta2 <= direct.delta2


def test_infeasible_convex_program_and_unknown_design():
    s = linear_system(A=np.eye(2) * 1.2)
    with pytest.raises(InfeasibleError) as err:
        feedback_gain_linear(s, GRID, None, [1e-4, 1e-4])
    assert err.value.field == "abstraction.feedback"
    regions = make_regions(LINEAR_REGIONS, 2)
    with pytest.raises(InputError) as err:
        build_abstraction(linear_system(), GRID, "!p2 U p1", regions, inputs_per_axis=3,
                          options=SsrOptions(interface="feedback", design="simplex"))
    assert err.value.field == "abstraction.design"
    with pytest.raises(InputError) as err:
        feedback_gain_linear(linear_system(), GRID, None, [0.4, 0.4], method="lqr")
    assert err.value.field == "abstraction.design"


@pytest.fixture(scope="module")
def feedback_case():
    g = Grid([-10, -10], [10, 10], (100, 100))
    regions = make_regions(LINEAR_REGIONS, 2)
    ab = build_abstraction(linear_system(), g, "!p2 U p1", regions, inputs_per_axis=3,
                           options=SsrOptions(interface="feedback", feedback=0.2),
                           solver=SolverOptions())
    sol = synthesize(ab).solution
    return ab, sol, Controller.from_abstraction(ab, sol, "!p2 U p1", regions), regions


def test_feedback_beats_direct_and_passes_the_monte_carlo_check(feedback_case):
    ab, sol, ctl, regions = feedback_case
    direct = build_abstraction(linear_system(), ab.grid, "!p2 U p1", regions, inputs_per_axis=3,
                               solver=SolverOptions())
    sol_d = synthesize(direct).solution
    assert ab.eps < direct.eps / 9
    assert sol.satisfaction.mean() > 1.5 * sol_d.satisfaction.mean()
    H = 20
    system = linear_system()
    thetas = np.vstack([system.theta_set.vertices, sample_thetas(system.theta_set, 2)])
    res = monte_carlo_check(system, ctl, horizon_bound(SsrCertificate(ab), ctl, H), thetas, horizon=H,
                            cells=15, trajectories=300)
    assert res["checks"] == 15 * 6 and res["violations"] == 0


def assert_loop_keeps_relation_and_budget(ctl, system, theta, x0, steps, rho, budget):
    """Closed loops of ctl with system at θ: |u − ũ| ≤ budget, u ∈ U, ‖x − x̃‖_M ≤ ρ at every step."""
    x = torch.as_tensor(x0, dtype=torch.float64)
    T = x.shape[0]
    th = torch.as_tensor(theta, dtype=torch.float64).expand(T, -1)
    L = torch.as_tensor(system.noise.chol)
    gen = torch.Generator().manual_seed(0)
    ctl.reset(x)
    for _ in range(steps):
        u = ctl.step(x)
        assert torch.all((u - ctl._ut).abs() <= torch.as_tensor(budget) * (1 + 1e-9))
        assert torch.all(u.abs() <= 1 + 1e-12)
        x = system.mean(x, u, th) + torch.randn(T, 2, generator=gen, dtype=torch.float64) @ L.T
        ctl.observe(x)
        rel = ctl.relation
        assert torch.all(rel[torch.isfinite(rel)] <= rho * (1 + 1e-9))


def test_relation_and_budget_hold_along_the_loop(feedback_case, tmp_path):
    ab, sol, ctl, _ = feedback_case
    system = linear_system()
    assert_loop_keeps_relation_and_budget(
        ctl, system, [0.09, -0.09], np.random.default_rng(0).uniform(-9, 9, size=(300, 2)), 12,
        ab.stage2.rho, ab.stage2.feedback)
    # save/load keeps the gain: identical closed loops
    ctl.save(tmp_path / "c.npz")
    back = Controller.load(tmp_path / "c.npz")
    x0 = torch.tensor(np.random.default_rng(1).uniform(-9, 9, size=(100, 2)))
    a = simulate(system, ctl, x0, torch.zeros(2), 8, seed=3)
    b = simulate(system, back, x0, torch.zeros(2), 8, seed=3)
    assert torch.equal(a.u, b.u) and np.allclose(back.K, ab.stage2.K)


@pytest.mark.slow
def test_tradeoff_script(tmp_path):
    import json
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    proc = subprocess.run([sys.executable, str(root / "experiments" / "tradeoff.py"), "--eps2",
                           "0.4", "0.8", "--out", str(tmp_path), "grid.cells=[100,100]",
                           "abstraction.feedback=0.2"], capture_output=True, text=True,
                          timeout=600)
    assert proc.returncode == 0, proc.stderr
    rows = json.loads((tmp_path / "tradeoff.json").read_text())["rows"]
    by = {(r["interface"], r["eps2"]): r for r in rows}
    for e in (0.4, 0.8):
        assert by["feedback", e]["delta2_max"] <= by["direct", e]["delta2_max"]
        assert by["direct", e]["delta2_max"] > 0
    assert by["direct", 0.4]["delta2_max"] > by["direct", 0.8]["delta2_max"]  # the trade-off
    assert (tmp_path / "tradeoff.png").stat().st_size > 5000
    assert (tmp_path / "tradeoff.rrd").exists()


# ----------------------------------------------------------------- nonlinear (input-affine)

def test_nonlinear_feedback_bounds_are_sound_and_within_budget():
    from ssr_torch.feedback import nonlinear_feedback, point_jacobians
    from ssr_torch.similarity import cell_bounds

    s = vanderpol_system()
    g = Grid([-3, -3], [3, 3], (300, 300))
    idx = torch.as_tensor(np.random.default_rng(0).choice(g.n_cells, 400, replace=False))
    c = g.centres()[idx]
    nf = nonlinear_feedback(s, g, c, 0.1, [0.4], snap=2)
    D, Q, K, B, rho, r, r_s, fb = (nf.D, nf.Q, nf.K_cells, nf.B, nf.rho, nf.r, nf.r_s,
                                   nf.feedback)
    assert np.all(np.linalg.eigvalsh(D) > 0)
    L = s.noise.chol
    Qinv = np.linalg.inv(Q)
    gains = rho * np.linalg.norm(K.numpy() @ (L @ Qinv), axis=-1)  # sup |K(x̂ − x̃)| per cell
    assert np.all(gains <= 0.4 * (1 + 1e-9)) and fb == pytest.approx(gains.max(0))
    U = torch.tensor([[0.0]], dtype=torch.float64)
    cb = cell_bounds(s, g, c, U, rho, r, r_s, Q=Q, K_cells=K, B=B)
    # κ bounds ‖Q L⁻¹(J + BK)L Q⁻¹‖₂ at points of each cell's relation box
    from ssr_torch.similarity import relation_halfwidth

    half = relation_halfwidth(L, rho, Qinv)
    rng = np.random.default_rng(1)
    M = Q @ np.linalg.inv(L)
    for _ in range(5):
        x = c + torch.as_tensor(rng.uniform(-1, 1, size=c.shape) * half)
        J = point_jacobians(s, x).numpy() + B @ K.numpy()
        norms = np.linalg.norm(M @ J @ L @ Qinv, ord=2, axis=(1, 2))
        assert np.all(cb.kappa[0].numpy() >= norms - 1e-12)
    # a model whose input enters nonlinearly is refused
    from ssr_torch.models import register_model
    from ssr_torch.feedback import constant_input_matrix
    from ssr_torch.systems import NonlinearParametricSystem

    @register_model("test_u_squared", state_dim=2, input_dim=1, param_dim=1)
    def f(x, u, th):
        from ssr_torch import intervals as I

        return I.stack([x[..., 0], x[..., 1] + 0.1 * u[..., 0] ** 2 * th[..., 0]], -1)

    bad = NonlinearParametricSystem(f, 2, 1, GaussianNoise(np.eye(2) * 0.2),
                                    ParameterSet.box([0.7], [1.3]), [1.0], [-1], [1])
    with pytest.raises(InputError) as err:
        constant_input_matrix(bad, g)
    assert err.value.field == "abstraction.interface"


@pytest.mark.slow
def test_vanderpol_feedback_closed_loop():
    s = vanderpol_system()
    regions = make_regions({"p1": {"lo": [-3, -3], "hi": [3, 3]},
                            "p2": {"lo": [2, -1], "hi": [3, 1]}}, 2)
    g = Grid([-3, -3], [3, 3], (200, 200))
    solver = SolverOptions(backend="conv", snap=3)
    ab = build_abstraction(s, g, "p1 U p2", regions, inputs_per_axis=5,
                           options=SsrOptions(interface="feedback", eps2=0.1),
                           solver=solver)
    assert ab.feedback_gains.shape == (g.n_cells, 1, 2)
    sol = synthesize(ab, solver).solution
    ctl = Controller.from_abstraction(ab, sol, "p1 U p2", regions)
    H = 20
    thetas = np.vstack([s.theta_set.vertices, sample_thetas(s.theta_set, 1)])
    res = monte_carlo_check(s, ctl, horizon_bound(SsrCertificate(ab), ctl, H), thetas, horizon=H, cells=12,
                            trajectories=200)
    assert res["checks"] == 12 * 3 and res["violations"] == 0
    # along the loops: the relation and the budget hold
    assert_loop_keeps_relation_and_budget(
        ctl, s, [1.3], np.random.default_rng(2).uniform(-2.5, 2.5, size=(200, 2)), 10,
        ab.stage2.rho, [0.4])


def test_nonlinear_convex_design_beats_lqr():
    """Van der Pol: the convex program's shape and gains give a smaller sound δ2 than the LQR
    design at the same ε2 and budget (both bounded by interval arithmetic)."""
    from ssr_torch.feedback import nonlinear_feedback
    from ssr_torch.similarity import cell_bounds

    s = vanderpol_system()
    g = Grid([-3, -3], [3, 3], (300, 300))
    idx = torch.as_tensor(np.random.default_rng(3).choice(g.n_cells, 400, replace=False))
    c = g.centres()[idx]
    U = torch.tensor([[0.0]], dtype=torch.float64)
    mean = {}
    for method in ("lmi", "lqr"):
        nf = nonlinear_feedback(s, g, c, 0.1, [0.15], snap=2, method=method)
        assert np.all(nf.feedback <= 0.15 * (1 + 1e-9))
        mean[method] = float(cell_bounds(s, g, c, U, nf.rho, nf.r, nf.r_s, Q=nf.Q,
                                         K_cells=nf.K_cells, B=nf.B).delta2.mean())
    direct = cell_bounds(s, g, c, U, *_direct_rho(s, g, 0.1, 2)).delta2.mean()
    assert mean["lmi"] < mean["lqr"] and mean["lmi"] < 0.5 * float(direct)
    with pytest.raises(InputError) as err:
        nonlinear_feedback(s, g, c, 0.1, [0.15], method="pinv")
    assert err.value.field == "abstraction.design"


def _direct_rho(s, g, eps2, snap):
    from ssr_torch.similarity import stage2_nonlinear_rho

    rho, _, r, r_s = stage2_nonlinear_rho(s, g, eps2, snap=snap)
    return rho, r, r_s


def _theta_through_u():
    """x⁺ = 0.8x − 0.4 + u + 100·θ·u² + w (issue 11 item 1): input affine at θ0 = 0 only."""
    from ssr_torch import intervals as I
    from ssr_torch.models import register_model
    from ssr_torch.systems import NonlinearParametricSystem

    @register_model("test_theta_u2", state_dim=1, input_dim=1, param_dim=1)
    def f(x, u, th):
        return I.stack([0.8 * x[..., 0] - 0.4 + u[..., 0] + 100 * th[..., 0] * u[..., 0] ** 2], -1)

    return NonlinearParametricSystem(f, 1, 1, GaussianNoise(np.eye(1) * 0.01),
                                     ParameterSet.box([0.0], [1.0]), [0.0], [-1], [1])


def test_per_input_feedback_bounds_delta1_at_the_plants_input():
    # δ1 used to be bounded at ũ only, while the plant gets û = ũ + K(x̂ − x̃): a mean bound of
    # 0.90 that Monte Carlo with θ = 1 refuted (about 20 violations in 56 checks)
    s = _theta_through_u()
    g = Grid([-3], [1], (20,))
    regions = make_regions({"p1": {"lo": [-3], "hi": [1]}, "p2": {"lo": [-2.5], "hi": [-1.5]}}, 1)
    solver = SolverOptions()
    ab = build_abstraction(s, g, "p1 U p2", regions, inputs_per_axis=1,
                           options=SsrOptions(per_input_bounds=True, interface="feedback", feedback=0.5, design="lqr", lqr_weight=1e-4, eps2=0.1),
                           solver=solver)
    # independently: γ = 100·θ·û² at points of each relation ball with û = ũ + K(x̂ − x̃)
    K = ab.feedback_gains[:, 0, 0].numpy()  # [N]
    e = np.linspace(-1, 1, 201)[:, None] * ab.stage2.rho * 0.1  # ‖e‖_Σ ≤ ρ (σ = 0.1, D = 1)
    uh = ab.inputs[0, 0] + K[None] * e  # [201, N]
    assert np.abs(uh).max() > 0.01  # the feedback is used
    want = tv_gaussian(np.abs(100 * uh ** 2).max(0) / 0.1)
    assert np.all(ab.bounds[0].delta1[0].numpy() >= want - 1e-15)
    sol = synthesize(ab, solver).solution
    ctl = Controller.from_abstraction(ab, sol, "p1 U p2", regions)
    H = 20
    res = monte_carlo_check(s, ctl, horizon_bound(SsrCertificate(ab), ctl, H), np.array([[0.0], [0.5], [1.0]]),
                            horizon=H, cells=20, trajectories=300)
    assert res["checks"] > 0 and res["violations"] == 0


def test_feedback_needs_a_constant_input_matrix_beyond_the_grid():
    # ∂f0/∂u = 1 + max(x − 1, 0) is constant on the grid [−3, 1] but not on the relation's
    # x̂ beyond it, where Δ = f0(x̂, û) − f0(x̃, ũ) is no longer g(x̂) − g(x̃) + BK(x̂ − x̃)
    from ssr_torch import intervals as I
    from ssr_torch.feedback import constant_input_matrix
    from ssr_torch.models import register_model
    from ssr_torch.systems import NonlinearParametricSystem

    @register_model("test_u_gain_beyond_grid", state_dim=1, input_dim=1, param_dim=1)
    def f(x, u, th):
        return I.stack([0.5 * x[..., 0] + th[..., 0] + u[..., 0] * (1 + I.maximum(x[..., 0] - 1, 0))], -1)

    s = NonlinearParametricSystem(f, 1, 1, GaussianNoise(np.eye(1) * 0.01),
                                  ParameterSet.box([0.0], [0.1]), [0.0], [-1], [1])
    g = Grid([-3], [1], (20,))
    assert constant_input_matrix(s, g) == pytest.approx(np.eye(1))  # on the grid it is
    regions = make_regions({"p1": {"lo": [-3], "hi": [1]}, "p2": {"lo": [-2.5], "hi": [-1.5]}}, 1)
    with pytest.raises(InputError) as err:
        build_abstraction(s, g, "p1 U p2", regions, inputs_per_axis=3,
                          options=SsrOptions(interface="feedback", feedback=0.3, design="lqr", eps2=0.15),
                          solver=SolverOptions())
    assert err.value.field == "abstraction.interface"
