"""Nonlinear systems (the paper's Thm 4): per-cell δ1/δ2 bounds, Van der Pol, the linear special case."""

import math

import numpy as np
import pytest
import torch

from ssr_torch import (SsrOptions, GaussianNoise, Grid, InputError, LinearParametricSystem,
                       ParameterSet, SolverOptions, build_abstraction, input_levels, make_regions)
from ssr_torch.pipeline import synthesize
from ssr_torch import intervals as I
from ssr_torch.models import get_model, register_model
from ssr_torch.similarity import (cell_bounds, gamma_norm_bound, jacobian_norm_bound,
                                  relation_halfwidth, stage2_nonlinear_rho, tv_gaussian)
from ssr_torch.systems import NonlinearParametricSystem

from cases import VDP_SIGMA2, vanderpol_system



def closed_form_gamma(x, theta=(0.7, 1.3), theta0=1.0, tau=0.1):
    """sup_θ ‖γ‖_Σ = τ·max|θ − θ0|·|(1 − x1²)x2| / σ (paper Sec. V-B)."""
    dth = max(abs(theta[0] - theta0), abs(theta[1] - theta0))
    return tau * dth * np.abs((1 - x[..., 0] ** 2) * x[..., 1]) / math.sqrt(VDP_SIGMA2)


def test_pointwise_delta1_is_the_closed_form():
    s = vanderpol_system()
    g = Grid([-3, -3], [3, 3], (30, 30))
    rho, _, r, r_s = stage2_nonlinear_rho(s, g, 0.5)
    U = torch.tensor(input_levels([-1], [1], 3))
    cb = cell_bounds(s, g, g.centres(), U, rho, r, r_s, mode="pointwise")
    want = tv_gaussian(closed_form_gamma(g.centres().numpy()))
    assert not cb.certified and cb.method == "pointwise"
    assert np.all(cb.delta1[0].numpy() >= want - 1e-15)
    assert np.allclose(cb.delta1[0].numpy(), want, atol=1e-12)


def test_cell_delta1_never_below_the_closed_form_in_the_ball():
    s = vanderpol_system()
    g = Grid([-3, -3], [3, 3], (20, 20))
    rho, _, r, r_s = stage2_nonlinear_rho(s, g, 0.5)
    U = torch.tensor(input_levels([-1], [1], 3))
    cb = cell_bounds(s, g, g.centres(), U, rho, r, r_s)
    assert cb.certified and cb.method == "interval"
    rng = np.random.default_rng(1)
    c = g.centres().numpy()
    L = s.noise.chol
    for _ in range(50):  # random points x̂ of each cell's relation ball
        z = rng.normal(size=c.shape)
        z *= (rng.uniform(size=(len(c), 1)) ** 0.5) * rho / np.linalg.norm(z, axis=1, keepdims=True)
        xh = c + z @ L.T
        assert np.all(cb.delta1[0].numpy() >= tv_gaussian(closed_form_gamma(xh)) - 1e-14)
    # and not vacuous: within a small factor of the closed form over the box
    half = relation_halfwidth(L, rho)
    corners = np.stack([c + np.array(sg) * half for sg in [(1, 1), (1, -1), (-1, 1), (-1, -1)]])
    gmax = closed_form_gamma(corners).max(0)
    ratio = cb.delta1[0].numpy() / np.maximum(tv_gaussian(gmax), 1e-12)
    assert np.all(ratio < 1.5)


def test_bounds_dominate_dense_samples_and_are_tight():
    s = vanderpol_system()
    rng = np.random.default_rng(0)
    x = torch.tensor(rng.uniform(-3, 3, size=(200, 2)))
    u = torch.tensor(rng.uniform(-1, 1, size=(200, 1)))
    half = np.array([0.05, 0.08])
    gb = gamma_norm_bound(s, x, u, half).numpy()
    jb = jacobian_norm_bound(s, x, u, half).numpy()
    # dense samples: a 9×9 grid of each box and the two vertices of Θ
    offs = np.stack(np.meshgrid(np.linspace(-1, 1, 9), np.linspace(-1, 1, 9)), -1).reshape(-1, 2)
    gs = np.zeros(200)
    js = np.zeros(200)
    L = s.noise.chol
    for o in offs:
        xs = x.numpy() + o * half
        gs = np.maximum(gs, closed_form_gamma(xs))
        x1, x2 = xs[:, 0], xs[:, 1]
        J = np.zeros((200, 2, 2))
        J[:, 0, 0], J[:, 0, 1] = 1.0, 0.1
        J[:, 1, 0] = 0.1 * (-1 - 2 * x1 * x2)
        J[:, 1, 1] = 1 + 0.1 * (1 - x1 ** 2)
        js = np.maximum(js, np.linalg.norm(np.linalg.inv(L) @ J @ L, ord=2, axis=(1, 2)))
    assert np.all(gb >= gs - 1e-12) and np.all(gb <= 1.5 * gs + 1e-9)
    assert np.all(jb >= js - 1e-12) and np.all(jb <= 1.5 * js + 1e-9)


def test_check_catches_a_bound_that_is_too_small():
    """The sampling check above has teeth: the centre value alone is below the sampled sup."""
    s = vanderpol_system()
    x = torch.tensor([[2.0, 2.0]], dtype=torch.float64)
    u = torch.zeros(1, 1, dtype=torch.float64)
    at_centre = gamma_norm_bound(s, x, u, np.zeros(2)).item()
    sampled = closed_form_gamma(np.array([[2.05, 2.08]]))[0]
    assert at_centre < sampled


REGIONS = {"p1": {"lo": [4, -4], "hi": [10, 0]}, "p2": {"lo": [4, 0], "hi": [10, 4]}}


def test_linear_system_written_as_nonlinear_gives_the_same_certificate():
    noise = GaussianNoise(np.eye(2) * 0.5)
    theta = ParameterSet.box([-0.09] * 2, [0.09] * 2)
    lin = LinearParametricSystem(A=np.eye(2) * 0.9, B=np.eye(2) * 0.7, noise=noise,
                                 theta_set=theta, theta0=[0, 0], input_lo=[-1, -1], input_hi=[1, 1])
    spec = get_model("linear2")
    nl = NonlinearParametricSystem(spec.fn, 2, 2, noise, theta, [0, 0], [-1, -1], [1, 1])
    g = Grid([-10, -10], [10, 10], (60, 60))
    regions = make_regions(REGIONS, 2)
    solver = SolverOptions(tol=1e-9)
    out = []
    for system in (lin, nl):
        ab = build_abstraction(system, g, "!p2 U p1", regions, inputs_per_axis=3,
                               options=SsrOptions(eps2=1.0), solver=solver)
        out.append((ab, synthesize(ab, solver).solution))
    (a_lin, s_lin), (a_nl, s_nl) = out
    assert a_nl.bounds[0].certified
    d_lin = a_lin.delta.expand(1, 9, g.n_cells)
    d_nl = a_nl.delta.expand(1, 9, g.n_cells)
    assert torch.allclose(d_lin, d_nl, atol=1e-12, rtol=0)
    assert a_lin.stage2.delta2 > 0  # ε2 = 1 leaves a δ2 to compare
    assert torch.allclose(s_lin.satisfaction, s_nl.satisfaction, atol=1e-9, rtol=0)


def test_bad_models_are_refused():
    noise = GaussianNoise(np.eye(2) * 0.2)
    theta = ParameterSet.box([0.7], [1.3])

    def wrong_shape(x, u, th):
        return x[..., :1]

    with pytest.raises(InputError, match="must return") as err:
        NonlinearParametricSystem(wrong_shape, 2, 1, noise, theta, [1.0], [-1], [1])
    assert err.value.field == "system.model"

    def blows_up(x, u, th):
        return x / (x[..., :1] - 0.5 + 0 * x)

    s = NonlinearParametricSystem(blows_up, 2, 1, noise, theta, [1.0], [-1], [1])
    g = Grid([0.25, 0], [0.75, 1], (1, 2))  # cell 0 has its centre at x1 = 0.5: division by zero
    with pytest.raises(InputError, match="not finite at cell 0") as err:
        build_abstraction(s, g, "F p", make_regions({"p": {"lo": [0, 0], "hi": [1, 1]}}, 2),
                          inputs_per_axis=1, options=SsrOptions(eps2=0.9))
    assert err.value.field == "system.model"
    with pytest.raises(InputError) as err:
        vanderpol_system(theta0=1.5)
    assert err.value.field == "system.theta0"
    with pytest.raises(InputError, match="rounding") as err:
        stage2_nonlinear_rho(vanderpol_system(), Grid([-3, -3], [3, 3], (60, 60)), 0.05)
    assert err.value.field == "abstraction.eps2"


def test_a_model_without_interval_support_is_reported_uncertified():
    @register_model("test_sin_torch", state_dim=2, input_dim=1, param_dim=1)
    def f(x, u, th):  # uses torch.sin directly: cannot run on intervals
        return torch.stack([x[..., 0] + 0.1 * x[..., 1],
                            x[..., 1] + 0.1 * (-th[..., 0] * torch.sin(x[..., 0]) + u[..., 0])], -1)

    s = NonlinearParametricSystem(get_model("test_sin_torch").fn, 2, 1, GaussianNoise(np.eye(2) * 0.2),
                                  ParameterSet.box([0.7], [1.3]), [1.0], [-1], [1])
    g = Grid([-3, -3], [3, 3], (20, 20))
    rho, _, r, r_s = stage2_nonlinear_rho(s, g, 0.5)
    cb = cell_bounds(s, g, g.centres(), torch.tensor([[0.0]], dtype=torch.float64), rho, r, r_s)
    assert not cb.certified and cb.method == "sampled"
    assert float(cb.delta1.max()) > 0


def test_user_registered_model_with_interval_ops_is_certified():
    @register_model("test_pendulum", state_dim=2, input_dim=1, param_dim=1)
    def pendulum(x, u, theta, tau=0.05):
        x1, x2 = x[..., 0], x[..., 1]
        return I.stack([x1 + tau * x2, x2 + tau * (-theta[..., 0] * I.sin(x1) + u[..., 0])], dim=-1)

    s = NonlinearParametricSystem(get_model("test_pendulum").fn, 2, 1, GaussianNoise(np.eye(2) * 0.1),
                                  ParameterSet.box([0.8], [1.2]), [1.0], [-1], [1])
    g = Grid([-2, -2], [2, 2], (20, 20))
    rho, _, r, r_s = stage2_nonlinear_rho(s, g, 0.3)
    cb = cell_bounds(s, g, g.centres(), torch.tensor([[0.0]], dtype=torch.float64), rho, r, r_s)
    assert cb.certified
    # closed form: |γ2| = τ|θ − θ0||sin x1| ≤ over the box
    c = g.centres().numpy()
    want = tv_gaussian(0.05 * 0.2 * np.abs(np.sin(c[:, 0])) / math.sqrt(0.1))
    assert np.all(cb.delta1[0].numpy() >= want - 1e-15)


DIAMOND = ParameterSet.from_vertices([[0.09, 0], [-0.09, 0], [0, 0.09], [0, -0.09]])


def test_delta1_over_a_polytope_is_taken_at_its_vertices():
    # the linear case study as a nonlinear model with Θ = {|θ1| + |θ2| ≤ 0.09}: δ1 must be the
    # LTI value max_v tv(‖v‖_Σ) = tv(0.09/√0.5) = 0.0507, not the bounding box's 0.0717
    noise = GaussianNoise(np.eye(2) * 0.5)
    lin = LinearParametricSystem(A=np.eye(2) * 0.9, B=np.eye(2) * 0.7, noise=noise,
                                 theta_set=DIAMOND, theta0=[0, 0], input_lo=[-1, -1],
                                 input_hi=[1, 1])
    nl = NonlinearParametricSystem(get_model("linear2").fn, 2, 2, noise, DIAMOND, [0, 0],
                                   [-1, -1], [1, 1])
    from ssr_torch.similarity import delta1_linear

    want = tv_gaussian(0.09 / math.sqrt(0.5))
    assert delta1_linear(lin) == pytest.approx(want, abs=1e-15)
    assert want == pytest.approx(0.0507, abs=1e-4)
    g = Grid([-10, -10], [10, 10], (60, 60))
    regions = make_regions(REGIONS, 2)
    solver = SolverOptions(tol=1e-9)
    a_lin = build_abstraction(lin, g, "!p2 U p1", regions, inputs_per_axis=3,
                              options=SsrOptions(eps2=1.0), solver=solver)
    a_nl = build_abstraction(nl, g, "!p2 U p1", regions, inputs_per_axis=3,
                             options=SsrOptions(eps2=1.0), solver=solver)
    assert a_nl.bounds[0].certified
    assert float(a_nl.bounds[0].delta1.min()) >= want  # sound
    assert torch.allclose(a_nl.delta.expand(1, 9, g.n_cells), a_lin.delta.expand(1, 9, g.n_cells),
                          atol=1e-12, rtol=0)


def test_polytope_bound_is_sound_for_a_model_not_affine_in_theta():
    # γ = (θ1·θ2, 0) vanishes at every vertex of the diamond |θ1| + |θ2| ≤ 1 but reaches 1/4
    # at (½, ½): evaluating γ at the vertices alone would certify δ1 = 0
    @register_model("test_bilinear_theta", state_dim=2, input_dim=1, param_dim=2)
    def f(x, u, th):
        return I.stack([0.5 * x[..., 0] + th[..., 0] * th[..., 1],
                        0.5 * x[..., 1] + u[..., 0]], dim=-1)

    diamond = ParameterSet.from_vertices([[1, 0], [-1, 0], [0, 1], [0, -1]])
    s = NonlinearParametricSystem(f, 2, 1, GaussianNoise(np.eye(2) * 0.25), diamond, [0, 0],
                                  [-1], [1])
    x = torch.zeros(3, 2, dtype=torch.float64)
    got = gamma_norm_bound(s, x, torch.zeros(3, 1, dtype=torch.float64), np.zeros(2))
    a = np.linspace(-1, 1, 200001)  # the edges θ = (a, ±(1 − |a|)) hold the sup of |θ1θ2|
    brute = np.max(np.abs(a * (1 - np.abs(a))))
    assert brute == pytest.approx(0.25)
    assert np.all(got.numpy() >= brute / 0.5)  # σ = 0.5


def test_an_uncertified_run_says_so_once_on_the_console(tmp_path, caplog):
    """Issue 26 item 5: a model on plain torch operations gets certified: false, one loud
    warning naming why, and no 'certified' on its limits or final lines."""
    import logging

    from ssr_torch import compose_config, run

    @register_model("test_sin_console", state_dim=2, input_dim=1, param_dim=1)
    def f(x, u, th, tau=0.1):
        return torch.stack([x[..., 0] + tau * x[..., 1],
                            x[..., 1] + tau * (-x[..., 0] + th[..., 0] * torch.sin(x[..., 1])
                                               ) + u[..., 0]], -1)

    with caplog.at_level(logging.INFO, logger="ssr_torch"):
        res = run(compose_config(["system=vanderpol", "system.model=test_sin_console",
                                  "grid.cells=[40,40]", "abstraction.eps2=0.6",
                                  "tracking.enabled=false", "solver.max_iter=50"]),
                  tmp_path / "run")
    assert res["certified"] is False
    warnings = [r.getMessage() for r in caplog.records if r.levelno >= logging.WARNING]
    loud = [w for w in warnings if w.startswith("NOT CERTIFIED")]
    assert len(loud) == 1 and "intervals" in loud[0]
    infos = [r.getMessage() for r in caplog.records if r.levelno == logging.INFO]
    assert not any(" certified" in m and "NOT certified" not in m
                   for m in infos if m.startswith(("why the bound", "S max")))
    assert any("NOT certified" in m for m in infos if m.startswith("S max"))
