"""Θ from data (DESIGN §11): estimator, confidence sets, ellipsoidal Θ, data I/O, CLI."""

import argparse
import dataclasses
import json
import math

import numpy as np
import pytest
import torch
from scipy.stats import chi2

from ssr_torch import (SsrOptions, GaussianNoise, Grid, InputError, ParameterSet,
                       SolverOptions, build_abstraction, make_regions)
from ssr_torch.pipeline import synthesize
from ssr_torch.errors import EXIT_INPUT
from ssr_torch.app.learn import _parser, _split_argv, main
from ssr_torch.learn import (Transitions, confidence_set, confidence_sets, fit, learn_theta,
                             read_transitions, simulate_transitions, theta_set_from_record,
                             write_transitions)
from ssr_torch.models import get_model, register_model
from ssr_torch import intervals as I
from ssr_torch.refinement import Controller, monte_carlo_check, sample_thetas
from ssr_torch.similarity import delta1_linear, gamma_norm_bound, tv_gaussian
from ssr_torch.systems import NonlinearParametricSystem
from ssr_torch.certificates import SsrCertificate
from ssr_torch.app.validate import horizon_bound

from cases import linear_system, vanderpol_system

THETA_STAR = np.array([0.03, -0.02])


# ------------------------------------------------------------------ estimator (closed forms)

def test_gls_matches_hand_formula_scalar_theta():
    """E = [1, 2]ᵀ, Σ = diag(s1, s2): θ̂ = Σ_k (r_k1/s1 + 2 r_k2/s2) / (N (1/s1 + 4/s2))."""
    s1, s2 = 0.5, 2.0
    sys_ = linear_system(theta_set=ParameterSet.box([-1], [1]), cov=(s1, s2), E=[[1.0], [2.0]])
    rng = np.random.default_rng(3)
    x, u = rng.normal(size=(7, 2)), rng.uniform(-1, 1, size=(7, 2))
    xn = rng.normal(size=(7, 2))
    r = xn - x * 0.9 - u * 0.7
    want = (r[:, 0] / s1 + 2 * r[:, 1] / s2).sum() / (7 * (1 / s1 + 4 / s2))
    est = fit(Transitions(x, u, xn), sys_)
    assert est.theta_hat[0] == pytest.approx(want, rel=1e-12)
    assert est.M[0, 0] == pytest.approx(7 * (1 / s1 + 4 / s2), rel=1e-12)
    assert est.dof == 13


def test_gls_vanderpol_closed_form_and_noise_free_exactness():
    """G_k = [0, τ(1 − x1²)x2]ᵀ: θ̂ = Σ g_k r_k / Σ g_k² with r_k the x2 residual; without noise
    θ̂ = θ* exactly."""
    sys_ = vanderpol_system()
    rng = np.random.default_rng(0)
    x, u = rng.uniform(-3, 3, size=(50, 2)), rng.uniform(-1, 1, size=(50, 1))
    tau, th = 0.1, 1.1
    x1, x2 = x[:, 0], x[:, 1]
    clean = np.stack([x1 + tau * x2, x2 + (-x1 + th * (1 - x1 ** 2) * x2) * tau + u[:, 0]], 1)
    assert fit(Transitions(x, u, clean), sys_).theta_hat[0] == pytest.approx(th, rel=1e-12)
    noisy = clean + rng.normal(size=clean.shape) * math.sqrt(0.2)
    g = tau * (1 - x1 ** 2) * x2
    r = noisy[:, 1] - (x2 + (-x1) * tau + u[:, 0])
    est = fit(Transitions(x, u, noisy), sys_)
    assert est.theta_hat[0] == pytest.approx((g * r).sum() / (g * g).sum(), rel=1e-10)
    assert est.M[0, 0] == pytest.approx((g * g).sum() / 0.2, rel=1e-12)


# ------------------------------------------------------------------ confidence sets

def test_chi2_coverage_500_repetitions_at_N100():
    """θ* ∈ Θ̂ in a fraction ≥ 1 − α within 3 binomial standard errors (and not far above: the
    χ² set is exact). A χ²_1 radius for p = 2 would cover only ≈ 85%."""
    sys_ = linear_system()
    for alpha in (0.05, 0.01):
        hits = 0
        for rep in range(500):
            data, _ = simulate_transitions(sys_, THETA_STAR, 100, [-10, -10], [10, 10], seed=rep)
            hits += confidence_set(fit(data, sys_), alpha).contains(THETA_STAR, tol=0.0)
        se = math.sqrt(alpha * (1 - alpha) / 500)
        assert 1 - alpha - 3 * se <= hits / 500 <= 1 - alpha + 3 * se + 1 / 500, (alpha, hits)


@pytest.mark.slow
def test_martingale_coverage_on_trajectories_and_chi2_refused():
    """Trajectory data (regressors depend on past noise): the martingale set covers θ* in ≥ 1 − α
    of 200 repetitions; the χ² radius is refused."""
    sys_ = vanderpol_system()
    hits, alpha = 0, 0.05
    for rep in range(200):
        # short trajectories: under random u ∈ [−1, 1] per step Van der Pol's x2 diverges
        data, _ = simulate_transitions(sys_, [1.1], 100, [-2, -2], [2, 2], seed=rep,
                                       trajectory_length=10)
        est = fit(data, sys_)
        ts = confidence_set(est, alpha, "martingale", lam=1.0, prior_radius=2.0)
        hits += ts.contains([1.1], tol=0.0)
    assert hits / 200 >= 1 - alpha - 3 * math.sqrt(alpha * (1 - alpha) / 200)
    with pytest.raises(InputError, match="martingale"):
        confidence_set(est, alpha, "chi2")


def test_martingale_radius_formula_p1():
    """p = 1: V = M + λ, centre (b + λθ_p)/V, β = √(2 log(√(V/λ)/α)) + √λ S (AY 2011, Thm 2)."""
    x = np.array([[0.5, 1.0], [0.2, -1.0], [-0.5, 0.3], [1.5, 2.0]])
    est = fit(Transitions(x, np.zeros((4, 1)), x * 1.3), vanderpol_system())
    lam, S, tp, a = 0.5, 3.0, 0.7, 0.1
    ts = confidence_set(est, a, "martingale", lam=lam, prior_radius=S, prior_center=[tp])
    V = est.M[0, 0] + lam
    assert ts.center[0] == pytest.approx((est.b[0] + lam * tp) / V, rel=1e-12)
    beta = math.sqrt(2 * math.log(math.sqrt(V / lam) / a)) + math.sqrt(lam) * S
    assert ts.radius2 == pytest.approx(beta ** 2, rel=1e-12)
    with pytest.raises(InputError, match="theta_prior_radius"):
        confidence_set(est, a, "martingale")


def test_confidence_sets_batch_share_centre_and_grow():
    data, _ = simulate_transitions(linear_system(), THETA_STAR, 200, [-10, -10], [10, 10], seed=1)
    est = fit(data, linear_system())
    a, b = confidence_sets(est, [0.05, 0.01])
    np.testing.assert_array_equal(a.center, b.center)
    assert a.radius2 == pytest.approx(chi2.ppf(0.95, 2)) and b.radius2 == pytest.approx(chi2.ppf(0.99, 2))
    with pytest.raises(InputError, match="theta_confidence"):
        confidence_set(est, 1.0)


# ------------------------------------------------------------------ ellipsoidal Θ

def ellipse():
    return ParameterSet.ellipsoid([0.03, -0.02], [[4e3, 1.5e3], [1.5e3, 2e3]], 5.99)


def test_ellipsoid_set_basics():
    ts = ellipse()
    pts = sample_thetas(ts, 400, seed=2)
    d = pts - ts.center
    np.testing.assert_allclose(np.einsum("ij,jk,ik->i", d, ts.shape, d), 5.99, rtol=1e-10)
    assert np.all(pts >= ts.lo) and np.all(pts <= ts.hi)
    # the bounding box is tight: the axis extremes c ± r√(M⁻¹)_ii are reached
    half = np.sqrt(5.99 * np.diag(np.linalg.inv(ts.shape)))
    np.testing.assert_allclose(ts.hi - ts.center, half, rtol=1e-8)
    assert ts.contains(ts.center) and not ts.contains(ts.hi)
    with pytest.raises(InputError, match="no vertices"):
        ts.vertices
    with pytest.raises(InputError, match="positive definite"):
        ParameterSet.ellipsoid([0, 0], [[1, 2], [2, 1]], 1.0)


def test_delta1_linear_ellipsoid_closed_form_and_dense_boundary():
    """δ1 = tv(√c‖L⁻¹E M^{-1/2}‖₂) (DESIGN §11) against 20 000 boundary points: never below
    their max, and within 1e-6 of it."""
    ts = ellipse()
    for cov, E in (((0.5, 0.5), None), ((0.3, 1.2), [[1.0, 0.5], [-0.2, 2.0]])):
        sys_ = linear_system(theta_set=ts, cov=cov, E=E)
        d1 = delta1_linear(sys_)
        pts = sample_thetas(ts, 20000, seed=0)
        sampled = float(np.max(tv_gaussian(sys_.noise.norm((pts - ts.center) @ sys_.E.T))))
        assert sampled <= d1 <= sampled + 1e-6
        # independent closed form for E = I, Σ = σ²I: √c / (σ √λ_min(M))
        if E is None:
            want = math.sqrt(5.99 / (0.5 * np.linalg.eigvalsh(ts.shape).min()))
            # above it by at most the half axes' margin (systems.HALF_AXES_MARGIN)
            assert tv_gaussian(want) <= d1 <= tv_gaussian(want * (1 + 2e-6))
    # θ0 off the centre: a triangle bound, still above every boundary point
    sys_ = dataclasses.replace(linear_system(theta_set=ts), theta0=ts.center + np.array([0.005, 0.0]))
    pts = sample_thetas(ts, 20000, seed=1)
    assert float(np.max(tv_gaussian(sys_.noise.norm(pts - sys_.theta0)))) <= delta1_linear(sys_)


@register_model("_bilinear_test", state_dim=2, input_dim=1, param_dim=2)
def _bilinear(x, u, theta):
    """A model with a θ-dependent ∂f/∂θ (not affine in θ): tests the interval reasoning."""
    return I.stack([x[..., 0] + 0.3 * theta[..., 0] * theta[..., 1] + u[..., 0],
                    x[..., 1] + 0.2 * theta[..., 1] * theta[..., 1] * x[..., 0]], dim=-1)


@pytest.mark.parametrize("off", [0.0, 0.1])
def test_gamma_norm_bound_ellipsoid_is_sound(off):
    """The nonlinear δ1 bound over an ellipsoid is ≥ ‖L⁻¹γ‖ at dense samples of the x-box and
    Θ's boundary, with θ0 at the centre and off it."""
    ts = ParameterSet.ellipsoid([0.5, 1.0], [[30.0, 8.0], [8.0, 12.0]], 2.0)
    spec = get_model("_bilinear_test")
    th0 = ts.center + np.array([off * 0.1, -off * 0.2])
    assert ts.contains(th0)
    sys_ = NonlinearParametricSystem(f=spec.fn, state_dim=2, input_dim=1,
                                     noise=GaussianNoise([[0.3, 0.1], [0.1, 0.2]]), theta_set=ts,
                                     theta0=th0, input_lo=[-1], input_hi=[1])
    x = torch.tensor([[0.5, -1.0], [2.0, 0.3]], dtype=torch.float64)
    half = np.array([0.2, 0.1])
    u = I.Interval(torch.tensor([[-1.0]], dtype=torch.float64), torch.tensor([[1.0]], dtype=torch.float64))
    bound = gamma_norm_bound(sys_, x, u, half)
    rng = np.random.default_rng(0)
    th = torch.as_tensor(sample_thetas(ts, 2000, seed=3))
    Linv = torch.linalg.inv(torch.as_tensor(sys_.noise.chol))
    for r in range(2):
        xs = x[r] + torch.as_tensor(rng.uniform(-1, 1, size=(2000, 2)) * half)
        us = torch.as_tensor(rng.uniform(-1, 1, size=(2000, 1)))
        g = sys_.mean(xs, us, th) - sys_.mean(xs, us, torch.as_tensor(th0).expand(2000, -1))
        sampled = torch.linalg.vector_norm(g @ Linv.T, dim=-1).max()
        assert sampled <= bound[r]
        assert bound[r] <= 3 * sampled  # and not vacuous


def test_gamma_norm_bound_ellipsoid_exact_for_constant_G():
    """linear2 (G = I): the nonlinear bound equals the LTI closed form √c‖L⁻¹M^{-1/2}‖₂."""
    ts = ellipse()
    spec = get_model("linear2")
    sys_ = NonlinearParametricSystem(f=spec.fn, state_dim=2, input_dim=2,
                                     noise=GaussianNoise(np.eye(2) * 0.5), theta_set=ts,
                                     theta0=ts.center, input_lo=[-1, -1], input_hi=[1, 1])
    x = torch.zeros(3, 2, dtype=torch.float64)
    g = gamma_norm_bound(sys_, x, torch.zeros(3, 2, dtype=torch.float64), np.array([0.1, 0.1]))
    W = ts.half_axes
    want = np.linalg.norm(np.linalg.solve(sys_.noise.chol, W), 2)
    # above it by the half axes' margin (systems.HALF_AXES_MARGIN) and the interval rounding
    assert np.all(g.numpy() >= want) and np.all(g.numpy() <= want * (1 + 2e-6))


# ------------------------------------------------------------------ pipeline with learned Θ

def test_pipeline_batch_of_confidence_levels_and_monte_carlo_at_theta_star():
    """Θ̂ at α = 0.05 and 0.01 in one abstraction (shared θ0 = θ̂ and kernel): δ1 per set is the
    closed form, the smaller α gives a pointwise lower map, and the 0.05 certificate holds at θ*
    in a Monte Carlo check."""
    data, _ = simulate_transitions(linear_system(), THETA_STAR, 1000, [-10, -10], [10, 10], seed=10)
    est = fit(data, linear_system())
    sets = confidence_sets(est, [0.05, 0.01])
    assert sets[0].contains(THETA_STAR)
    system = linear_system(theta_set=sets[0])
    regions = make_regions({"p1": {"lo": [4, -4], "hi": [10, 0]}, "p2": {"lo": [4, 0], "hi": [10, 4]}}, 2)
    solver = SolverOptions(backend="exact")
    ab = build_abstraction(system, Grid((-10, -10), (10, 10), (60, 60)), "!p2 U p1", regions,
                           inputs_per_axis=3, options=SsrOptions(eps2=1.0), solver=solver,
                           theta_sets=sets)
    for b, ts in enumerate(sets):
        g = math.sqrt(ts.radius2 / (0.5 * np.linalg.eigvalsh(ts.shape).min()))
        # above the closed form by at most the half axes' margin (systems.HALF_AXES_MARGIN)
        assert tv_gaussian(g) <= ab.delta1[b] <= tv_gaussian(g * (1 + 2e-6))
    sol = synthesize(ab, solver).solution
    sat = sol.satisfaction.cpu().numpy()
    assert np.all(sat[1] <= sat[0] + 1e-12) and sat[0].max() > 0.5
    H = 20
    ctl = Controller.from_abstraction(ab, sol, "!p2 U p1", regions)
    thetas = np.vstack([THETA_STAR, sample_thetas(sets[0], 4, seed=0)])
    res = monte_carlo_check(system, ctl, horizon_bound(SsrCertificate(ab), ctl, H), thetas, horizon=H,
                            cells=10, trajectories=200)
    assert res["violations"] == 0


# ------------------------------------------------------------------ data files

def write_csv(path, header, rows):
    path.write_text("\n".join([header] + rows) + "\n")
    return path


def test_csv_npz_round_trip_and_trajectories(tmp_path):
    data, _ = simulate_transitions(linear_system(), THETA_STAR, 30, [-10, -10], [10, 10], seed=0)
    for name in ("d.csv", "d.npz"):
        write_transitions(tmp_path / name, data)
        back = read_transitions(tmp_path / name, 2, 2)
        np.testing.assert_array_equal(back.x_next, data.x_next)
        assert not back.trajectory and len(back.sha256) == 64
    np.savez(tmp_path / "m.npz", x=data.x, u=data.u, x_next=data.x_next)  # 2-D arrays
    np.testing.assert_array_equal(read_transitions(tmp_path / "m.npz", 2, 2).u, data.u)
    tr, (X, U, t) = simulate_transitions(vanderpol_system(), [1.1], 25, [-3, -3], [3, 3], seed=0,
                                         trajectory_length=10)  # 3 trajectories: 10 + 10 + 5
    write_transitions(tmp_path / "t.csv", Transitions(X, U, X), t)
    back = read_transitions(tmp_path / "t.csv", 2, 1)
    assert back.trajectory and back.size == 25 == tr.size
    np.testing.assert_array_equal(back.x_next, tr.x_next)


@pytest.mark.parametrize("header, rows, match", [
    ("x0,x1,u0,u1,x0_next,x1_next", ["1,2,0,0,1,2", "1,2,0,0,1"], r"row 2 \(line 3\): has 5 columns"),
    ("x0,x1,u0,u1,x0_next,x1_next", ["1,2,0,0,1,2", "1,nan,0,0,1,2"], r"row 2 \(line 3\): column x1 is nan"),
    ("x0,x1,u0,u1,x0_next,x1_next", ["1,2,0,0,1,abc"], r"row 1 \(line 2\): column x1_next is 'abc'"),
    ("x0,x1,u0,x0_next,x1_next", ["1,2,0,1,2"], "lacks column u1"),
    ("x0,x1,u0,u1,x0_next,x1_next,w", ["1,2,0,0,1,2,3"], "unknown column 'w'"),
    ("t,x0,x1,u0,u1", ["0,1,2,0,0", "1,1,2,0,0", "3,1,2,0,0"], r"row 3 \(line 4\): t goes from 1 to 3"),
])
def test_bad_csv_names_file_and_row(tmp_path, header, rows, match):
    p = write_csv(tmp_path / "bad.csv", header, rows)
    with pytest.raises(InputError, match=match) as err:
        read_transitions(p, 2, 2)
    assert err.value.field == "system.theta_data" and str(p) in str(err.value)
    assert "\n" not in str(err.value)


def test_too_few_rows_and_singular_design(tmp_path):
    p = write_csv(tmp_path / "few.csv", "x0,x1,u0,x0_next,x1_next", [])
    with pytest.raises(InputError, match="0 transitions give 0 equations for 1 parameters"):
        fit(read_transitions(p, 2, 1), vanderpol_system())
    # Van der Pol with x2 = 0 everywhere: G = 0, θ not identifiable
    p = write_csv(tmp_path / "sing.csv", "x0,x1,u0,x0_next,x1_next",
                  ["0.5,0,0.1,0.5,0.2", "-1,0,0.3,-1,0.4"])
    with pytest.raises(InputError, match="singular") as err:
        fit(read_transitions(p, 2, 1), vanderpol_system())
    assert str(p) in str(err.value)
    # the linear_system case study (p = 2, n = 2): one row gives 2 equations, enough; none is not
    p = write_csv(tmp_path / "one.csv", "x0,x1,u0,u1,x0_next,x1_next", ["1,2,0,0,1,2"])
    fit(read_transitions(p, 2, 2), linear_system())
    np.savez(tmp_path / "bad.npz", x0=np.zeros(3), x1=np.zeros(2))
    with pytest.raises(InputError, match="column x1 has 2 rows"):
        read_transitions(tmp_path / "bad.npz", 2, 1)
    with pytest.raises(InputError, match="no such file"):
        read_transitions(tmp_path / "missing.csv", 2, 1)


def test_cli_simulate_fit_and_bad_input(tmp_path, capsys):
    data = tmp_path / "d.csv"
    assert main(["simulate", "--theta-star", "1.1", "--n", "300", "--out", str(data),
                 "system=vanderpol"]) == 0
    out = tmp_path / "theta.json"
    assert main(["fit", str(data), "--alpha", "0.05", "0.01", "--out", str(out),
                 "system=vanderpol"]) == 0
    rec = json.loads(out.read_text())["sets"]
    assert [r["confidence"] for r in rec] == [0.95, 0.99] and rec[0]["radius_kind"] == "chi2"
    assert rec[0]["data"]["transitions"] == 300
    ts = theta_set_from_record(rec[1])
    assert ts.kind == "ellipsoid" and ts.radius2 == pytest.approx(chi2.ppf(0.99, 1))
    capsys.readouterr()
    write_csv(tmp_path / "bad.csv", "x0,x1,u0,x0_next,x1_next", ["1,2,3,4"])
    assert main(["fit", str(tmp_path / "bad.csv"), "system=vanderpol"]) == EXIT_INPUT
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "bad.csv, row 1" in err


# ------------------------------------------------------------------ the ssr-learn command line

@pytest.fixture(scope="module")
def vdp_csv(tmp_path_factory):
    """300 one-step transitions of the Van der Pol case study at θ* = 1.1 (CSV)."""
    from ssr_torch.app.builders import system_from_config
    from ssr_torch.app.config import compose_config

    system = system_from_config(compose_config(["system=vanderpol"]))
    data, _ = simulate_transitions(system, [1.1], 300, [-3, -3], [3, 3], seed=4)
    path = tmp_path_factory.mktemp("vdp") / "d.csv"
    write_transitions(path, data)
    return path, system


def _subparsers(ap):
    """name → parser of each subcommand of an argparse parser."""
    return next(a for a in ap._actions if isinstance(a, argparse._SubParsersAction)).choices


def test_cli_every_option_has_help_and_the_epilog_names_the_overrides(capsys):
    """Every argument of every subcommand has a help text, and each --help says how overrides
    pick the system (with an example)."""
    ap, _ = _parser()
    subs = _subparsers(ap)
    assert set(subs) == {"fit", "simulate"}
    for name, sub in subs.items():
        for action in sub._actions:
            assert action.help and action.help.strip(), (name, action.option_strings or action.dest)
    for argv in (["--help"], ["fit", "--help"], ["simulate", "--help"]):
        with pytest.raises(SystemExit) as stop:
            main(argv)
        assert stop.value.code == 0
        out = capsys.readouterr().out
        assert "system=NAME" in out and "vanderpol" in out and "section.field=VALUE" in out
        assert "system=vanderpol" in out.split("examples:")[1], argv


def test_cli_split_argv_takes_overrides_anywhere(tmp_path):
    """key=value, +key=value, ~key are overrides wherever they stand; an option's value, an
    existing file and everything after -- are not."""
    _, one_value = _parser()
    odd = tmp_path / "a=b.csv"
    odd.write_text("")
    argv = ["fit", "d.csv", "--alpha", "0.05", "0.01", "system=vanderpol", "+grid.x=1",
            "~spec.regions", "--out", "o=1.json", "++solver.tol=0", str(odd), "--json", "--",
            "c=d.csv"]
    rest, overrides = _split_argv(argv, one_value)
    assert overrides == ["system=vanderpol", "+grid.x=1", "~spec.regions", "++solver.tol=0"]
    assert rest == ["fit", "d.csv", "--alpha", "0.05", "0.01", "--out", "o=1.json", str(odd),
                    "--json", "--", "c=d.csv"]
    assert _split_argv(["fit", "--prior-center", "-1", "0.5", "system=linear", "d.csv"],
                       one_value) == (["fit", "--prior-center", "-1", "0.5", "d.csv"],
                                      ["system=linear"])


@pytest.mark.parametrize("order", ["after_alpha", "before_data", "between_options"])
def test_cli_overrides_in_any_position(vdp_csv, capsys, order):
    """``fit DATA --alpha 0.05 0.01 system=vanderpol``: the override picks the system (p = 1)
    instead of being read as an α (it used to be an error), in every position."""
    path, _ = vdp_csv
    argv = {"after_alpha": ["fit", str(path), "--alpha", "0.05", "0.01", "system=vanderpol"],
            "before_data": ["fit", "system=vanderpol", str(path), "--alpha", "0.05", "0.01"],
            "between_options": ["fit", "--alpha", "0.05", "0.01", "system=vanderpol",
                                "--kind", "chi2", str(path)]}[order]
    assert main(argv + ["--json"]) == 0
    sets = json.loads(capsys.readouterr().out)["sets"]
    assert [s["alpha"] for s in sets] == [0.05, 0.01]
    assert len(sets[0]["theta_hat"]) == 1 and sets[0]["data"]["transitions"] == 300
    # nargs="+" of --prior-center does not swallow a following override either
    assert main(["fit", str(path), "--kind", "martingale", "--prior-radius", "2",
                 "--prior-center", "1.0", "system=vanderpol", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["sets"][0]["radius_kind"] == "martingale"


def test_cli_fit_prints_a_readable_summary_and_json_on_request(vdp_csv, capsys, tmp_path):
    """By default: per level θ̂, the set's kind, centre, radius and half-widths, N; --json: the
    record, Θ readable (no \\u escapes); --out writes the same record."""
    path, system = vdp_csv
    est = fit(read_transitions(path, 2, 1), system)
    out_file = tmp_path / "theta.json"
    assert main(["fit", str(path), "--alpha", "0.05", "0.01", "system=vanderpol",
                 "--out", str(out_file)]) == 0
    text = capsys.readouterr().out
    assert not text.lstrip().startswith("{") and "\\u" not in text
    assert "300 one-step transitions" in text and f"θ̂ = [{est.theta_hat[0]:.6g}]" in text
    for alpha, block in zip((0.05, 0.01), text.split("confidence set Θ̂")[1:]):
        r2 = chi2.ppf(1 - alpha, 1)
        assert "chi2 radius, ellipsoid" in block
        assert f"centre θ0 = [{est.theta_hat[0]:.6g}]" in block
        assert f"radius r = {math.sqrt(r2):.6g}" in block
        assert f"half-widths [{math.sqrt(r2 / est.M[0, 0]):.6g}]" in block
    assert "95% confidence set" in text and "99% confidence set" in text
    assert "ssr-synth system=vanderpol system.theta_data=" in text
    record = json.loads(out_file.read_text(encoding="utf-8"))
    assert [s["confidence"] for s in record["sets"]] == [0.95, 0.99]

    assert main(["fit", str(path), "--json", "system=vanderpol"]) == 0
    raw = capsys.readouterr().out
    assert "\\u0398" not in raw and "Θ̂" in raw
    rec = json.loads(raw)["sets"][0]
    assert rec["theta_hat"] == pytest.approx(est.theta_hat.tolist(), rel=1e-12)
    assert "Θ̂" in rec["certificate"]


@pytest.mark.parametrize("extra", [[], ["--kind", "martingale", "--lam", "0.5",
                                         "--prior-center", "0.9", "--prior-radius", "2"]])
def test_cli_fit_suggests_an_ssr_synth_line_that_learns_the_same_sets(vdp_csv, capsys, extra):
    """The summary's ``ssr-synth …`` line, composed as the app does, learns the same Θ̂."""
    import shlex

    from ssr_torch.app.builders import uncertainty_from_config
    from ssr_torch.app.config import compose_config

    path, _ = vdp_csv
    assert main(["fit", str(path), "--alpha", "0.05", "0.07", "system=vanderpol", *extra]) == 0
    line = next(ln for ln in capsys.readouterr().out.splitlines()
                if ln.strip().startswith("ssr-synth "))
    assert main(["fit", str(path), "--alpha", "0.05", "0.07", "system=vanderpol", "--json",
                 *extra]) == 0
    want = [theta_set_from_record(r) for r in json.loads(capsys.readouterr().out)["sets"]]
    _, sets, records = uncertainty_from_config(compose_config(shlex.split(line)[1:]))
    assert [r["radius_kind"] for r in records] == [("martingale" if extra else "chi2")] * 2
    for got, ref in zip(sets, want, strict=True):
        np.testing.assert_allclose(got.center, ref.center, rtol=1e-12)
        assert got.radius2 == pytest.approx(ref.radius2, rel=1e-12)


@pytest.mark.parametrize("argv, name", [
    (["--kind", "martingale", "--prior-radius", "-1"], "--prior-radius"),
    (["--kind", "martingale"], "--prior-radius"),
    (["--kind", "martingale", "--prior-radius", "1", "--lam", "0"], "--lam"),
    (["--kind", "martingale", "--prior-radius", "1", "--prior-center", "1", "2"], "--prior-center"),
    (["--alpha", "0.05", "1.5"], "--alpha"),
    (["--out", "{missing}/theta.json"], "--out"),
    (["system.theta_lambda=2"], "system.theta_lambda"),
    (["abstraction.eps2=abc"], "abstraction.eps2"),  # the schema's check names the key
    (["grid.cells=[1"], "grid.cells"),
])
def test_cli_errors_name_the_option_the_user_typed(vdp_csv, capsys, tmp_path, argv, name):
    """InputErrors from inside learn name the ssr-learn argument (--prior-radius, not
    system.theta_prior_radius); bad overrides are named as typed: one line, exit 2."""
    path, _ = vdp_csv
    argv = [a.replace("{missing}", str(tmp_path / "no" / "dir")) for a in argv]
    assert main(["fit", str(path), "system=vanderpol", *argv]) == EXIT_INPUT
    err = capsys.readouterr().err.strip()
    assert err.startswith(f"ssr-learn: {name}: ") and "\n" not in err, err
    assert "Traceback" not in err
    if name.startswith("--"):
        assert "system.theta" not in err


@pytest.mark.parametrize("argv, name", [
    (["--theta-star", "1", "2", "--n", "10"], "--theta-star"),
    (["--theta-star", "1", "--n", "0"], "--n"),
    (["--theta-star", "1", "--n", "10", "--trajectory-length", "0"], "--trajectory-length"),
])
def test_cli_simulate_errors_name_the_option(tmp_path, capsys, argv, name):
    assert main(["simulate", *argv, "--out", str(tmp_path / "d.csv"), "system=vanderpol"]) \
        == EXIT_INPUT
    err = capsys.readouterr().err.strip()
    assert err.startswith(f"ssr-learn: {name}: ") and "\n" not in err, err


def test_cli_bad_data_names_data_and_usage_errors_are_one_line(tmp_path, capsys):
    write_csv(tmp_path / "bad.csv", "x0,x1,u0,x0_next,x1_next", ["1,2,3,4"])
    assert main(["fit", str(tmp_path / "bad.csv"), "system=vanderpol"]) == EXIT_INPUT
    err = capsys.readouterr().err.strip()
    assert err.startswith("ssr-learn: DATA: ") and "bad.csv, row 1" in err
    with pytest.raises(SystemExit) as stop:
        main(["fit", str(tmp_path / "bad.csv"), "--alph", "0.1"])
    assert stop.value.code == EXIT_INPUT
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "--alph" in err and "--help" in err


def test_learn_theta_one_call_with_placeholder_theta(tmp_path):
    """learn_theta: the system's Θ is only a placeholder; Θ̂ replaces it with θ0 = its centre;
    kind auto picks martingale for a trajectory file (and needs the prior radius)."""
    data, _ = simulate_transitions(linear_system(), THETA_STAR, 400, [-10, -10], [10, 10], seed=10)
    write_transitions(tmp_path / "d.npz", data)
    placeholder = linear_system(theta_set=ParameterSet.box([0.0, 0.0], [0.0, 0.0]))
    sys_, sets, recs = learn_theta(placeholder, tmp_path / "d.npz", [0.95, 0.99])
    assert sys_.theta_set is sets[0] and np.array_equal(sys_.theta0, sets[0].center)
    assert [r["radius_kind"] for r in recs] == ["chi2", "chi2"]
    assert recs[1]["confidence"] == pytest.approx(0.99) and recs[0]["data"]["transitions"] == 400
    assert delta1_linear(sys_) > 0
    _, (X, U, t) = simulate_transitions(vanderpol_system(), [1.1], 60, [-2, -2], [2, 2], seed=0,
                                        trajectory_length=10)
    write_transitions(tmp_path / "t.csv", Transitions(X, U, X), t)
    with pytest.raises(InputError, match="theta_prior_radius"):
        learn_theta(vanderpol_system(), tmp_path / "t.csv")
    _, sets, recs = learn_theta(vanderpol_system(), tmp_path / "t.csv", prior_radius=2.0)
    assert recs[0]["radius_kind"] == "martingale" and recs[0]["data"]["trajectory"]


def test_validation_thetas_on_an_ellipsoid():
    """ssr-validate's θ list for an ellipsoid: the 2k axis ends plus random boundary points (it
    used to read .vertices, which an ellipsoid refuses)."""
    from types import SimpleNamespace as NS

    from ssr_torch.app.validate import validation_thetas

    ts = ellipse()
    th, inside = validation_thetas(NS(random_thetas=3, seed=0, thetas=None, allow_outside=False),
                                   NS(theta_set=ts))
    assert th.shape == (7, 2) and all(inside)
    d = th - ts.center
    np.testing.assert_allclose(np.einsum("ij,jk,ik->i", d, ts.shape, d), ts.radius2, rtol=1e-10)


def test_theta_from_data_through_the_config(tmp_path):
    """system.theta_data + a list of confidences: one batched run whose result.json states the
    confidence and the data; the wider 0.99 set gives the larger δ1 and the lower map."""
    from ssr_torch import compose_config, run
    from ssr_torch.app.builders import system_from_config
    from ssr_torch.learn import simulate_transitions, write_transitions

    system = system_from_config(compose_config([]))
    data, _ = simulate_transitions(system, [0.03, -0.02], 300, [-10, -10], [10, 10], seed=3)
    write_transitions(tmp_path / "d.csv", data)
    res = run(compose_config(["grid.cells=[60,60]", f"system.theta_data={tmp_path / 'd.csv'}",
                              "system.theta_confidence=[0.95,0.99]", "abstraction.eps2=2.0",
                              "tracking.enabled=false", "run.limits=false"]), tmp_path / "r")
    rec = res["theta_learned"]
    assert rec["confidence"] == 0.95 and rec["data"]["transitions"] == 300
    assert rec["radius_kind"] == "chi2" and len(rec["data"]["sha256"]) == 64
    s95, s99 = res["sweep"]
    assert (s95["theta_confidence"], s99["theta_confidence"]) == (0.95, 0.99)
    assert "theta_radius" not in s95  # a learned Θ is not a box of some radius
    assert s99["delta1"] > s95["delta1"] and s99["satisfaction_mean"] <= s95["satisfaction_mean"]


def test_library_refuses_what_would_hang_or_crash():
    """simulate_transitions with trajectory_length=0 looped forever; a prior centre of the wrong
    length gave a numpy traceback (also through ssr-synth's system.theta_prior_center)."""
    from ssr_torch import compose_config
    from ssr_torch.app.builders import system_from_config
    from ssr_torch.learn import confidence_set, fit, simulate_transitions

    system = system_from_config(compose_config([]))
    with pytest.raises(InputError) as err:
        simulate_transitions(system, [0.0, 0.0], 10, [-1, -1], [1, 1], trajectory_length=0)
    assert err.value.field == "trajectory_length"
    data, _ = simulate_transitions(system, [0.0, 0.0], 50, [-1, -1], [1, 1], seed=1)
    est = fit(data, system)
    with pytest.raises(InputError) as err:
        confidence_set(est, 0.05, "martingale", prior_center=[0.0, 0.0, 0.0], prior_radius=1.0)
    assert err.value.field == "system.theta_prior_center" and "needs 2 entries" in str(err.value)
    ok = confidence_set(est, 0.05, "martingale", prior_center=[0.0, 0.0], prior_radius=1.0)
    assert ok.dim == 2
