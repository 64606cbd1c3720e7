"""Reduced-order relations (DESIGN §13, ssr_torch.reduction): each bound against an independent
computation, and each check shown catching a wrong input.

* the interface's equations AP + BQ = PÂ, CP = Ĉ and the balanced truncation's W V = I;
* δ_r's radius against the χ² closed form of two degrees of freedom;
* the invariant ellipsoid against brute-force sampling of M E(X) ⊕ E(S) (and a shrunk X fails);
* ε_r = sup ‖C e‖ against boundary samples (tight);
* the relation on the plant itself: x and x̂ stepped by the plant and the controller's state
  mapping (not the error formula) from related pairs on the relation's boundary, with θ at Θ's
  vertices, û over Û and x̂ over the reach: related again whenever ‖v‖ ≤ r_v (a larger noise
  breaks it), and the per-step break rate from the boundary is at most δ_r (Clopper–Pearson; a
  noise 4× the model's is caught);
* the full 7-D closed loop of BAS 7-D against its certificate (Monte Carlo), and a plant the
  certificate does not cover (a zone-1 offset outside Θ) refuted by the same check;
* the errors of bad configurations.
"""

import dataclasses
import math

import numpy as np
import pytest
import torch
from scipy.stats import beta

from ssr_torch.app.builders import (certificate_from_config, problem_from_config,
                                    system_from_config)
from ssr_torch.app.config import compose_config
from ssr_torch.errors import InfeasibleError, InputError
from ssr_torch.grid import Grid
from ssr_torch.reduction import (FullOrderPlant, NoiseGain, ReducedController,
                                 balanced_truncation, interface_projection, invariant_ellipsoid,
                                 reduce_linear, truncation_radius)
from ssr_torch.refinement import monte_carlo_check
from ssr_torch.systems import LinearParametricSystem, GaussianNoise, ParameterSet, box_vertices


def bas7(*overrides):
    return compose_config(["system=bas7", *overrides])


@pytest.fixture(scope="module")
def reduced_bas7():
    """The shipped BAS 7-D problem and its reduction (with the zone-1 offset uncertain, so that
    θ enters both δ1 and the error's bounded terms)."""
    cfg = bas7("system.theta_radius=[0.001,0,0,0,0,0,0]")
    return problem_from_config(cfg)


def test_truncation_and_projection_solve_their_equations():
    plant = system_from_config(bas7())
    A, B, C, G = plant.A, plant.B, plant.C, plant.noise.chol
    V, W, hsv = balanced_truncation(A, np.hstack([B, G]), C, 2)
    assert np.allclose(W @ V, np.eye(2), atol=1e-9)
    assert np.all(np.diff(hsv) <= 1e-15)  # sorted, largest first
    Ah, Ch = W @ A @ V, C @ V
    P, Q, R, cres = interface_projection(A, B, C, Ah, Ch)
    assert np.abs(A @ P + B @ Q - P @ Ah).max() < 1e-12 and np.abs(R).max() < 1e-12
    assert cres < 1e-12  # m = p = 1: CP = Ĉ exactly
    with pytest.raises(Exception, match="not stable"):
        balanced_truncation(np.eye(2) * 1.01, np.eye(2), np.eye(2), 1)


def test_truncation_radius_matches_the_two_dof_closed_form():
    for delta in (1e-2, 1e-5, 1e-9):  # P(χ²_2 > r²) = exp(−r²/2)
        assert truncation_radius(delta, 2) == pytest.approx(math.sqrt(-2 * math.log(delta)),
                                                            rel=1e-9)
    assert truncation_radius(1e-5, 6) > truncation_radius(1e-5, 2)


def _boundary(X, count, rng):
    """Points on the boundary of E(X) = {X^{1/2} z : ‖z‖ ≤ 1}, [count, n]."""
    z = rng.standard_normal((count, X.shape[0]))
    z /= np.linalg.norm(z, axis=1, keepdims=True)
    return z @ np.linalg.cholesky(X).T


def test_invariant_ellipsoid_holds_its_image_by_brute_force():
    rng = np.random.default_rng(0)
    M = np.array([[0.9, 0.3, 0.0], [-0.1, 0.8, 0.2], [0.0, 0.05, 0.95]])
    g = rng.standard_normal((3, 2))
    S = g @ g.T * 0.01  # singular: a 2-D disturbance in 3-D
    C = np.array([[1.0, 0.0, 0.0]])
    X, lam = invariant_ellipsoid(M, S, C)
    Xi = np.linalg.inv(X)
    e = _boundary(X, 20000, rng)
    w = rng.standard_normal((20000, 2))
    w /= np.linalg.norm(w, axis=1, keepdims=True)  # z on the boundary of E(S) = g·0.1·ball
    nxt = e @ M.T + 0.1 * w @ g.T
    assert np.einsum("ti,ij,tj->t", nxt, Xi, nxt).max() <= 1 + 1e-9
    # a wrong (smaller) ellipsoid does not hold its image: the same check fails
    Xs = 0.5 * X
    e = _boundary(Xs, 20000, rng)
    nxt = e @ M.T + 0.1 * w @ g.T
    assert np.einsum("ti,ij,tj->t", nxt, np.linalg.inv(Xs), nxt).max() > 1


def test_output_bound_is_the_sup_over_the_relation(reduced_bas7):
    red = reduced_bas7.reduction
    e = _boundary(red.X, 50000, np.random.default_rng(1))
    out = np.abs(e @ red.plant.C.T).max()
    assert out <= red.eps * (1 + 1e-9)
    assert out >= 0.98 * red.eps  # tight (the sampled sup; CP − Ĉ = 0 here)


def _step(red, x, xh, uh, v, theta):
    """(x⁺, x̂⁺, u): one step of the plant and of the controller's state mapping (the
    mapping of ReducedController.observe, written out) from (x, x̂) with the grid's input û,
    θ and the plant's noise v (rows); u is checked to lie in U."""
    e = red.error(x, xh)
    u = uh + (xh - red.xr_ref) @ red.Q.T + e @ red.K.T
    assert np.all(u >= red.plant.input_lo - 1e-9) and np.all(u <= red.plant.input_hi + 1e-9)
    p, r = red.plant, red.reduced
    x_next = x @ p.A.T + u @ p.B.T + theta @ p.E.T + p.offset + v @ p.noise.chol.T
    innov = x_next - x @ p.A.T - u @ p.B.T - p.theta0 @ p.E.T - p.offset
    xh_next = xh @ r.A.T + uh @ r.B.T + r.theta0 @ r.E.T + r.offset + innov @ red.H.T
    return x_next, xh_next


def _step_pairs(red, v, rng, theta):
    """From related pairs with e on the relation's boundary: (x⁺, x̂⁺) after one step, with û
    uniform in Û, x̂ in the reach, θ given and the plant's noise v [T, q]."""
    T = v.shape[0]
    lo, hi = red.reach
    xh = lo + (hi - lo) * rng.uniform(size=(T, red.dim))
    x = red.x_ref + (xh - red.xr_ref) @ red.P.T + _boundary(red.X, T, rng)
    ulo, uhi = red.reduced.input_lo, red.reduced.input_hi
    uh = ulo + (uhi - ulo) * rng.uniform(size=(T, len(ulo)))
    return _step(red, x, xh, uh, v, theta)


def _worst_case(red, theta, restarts=64, rounds=60, seed=0):
    """The largest next relation value found by ascent over the relation's boundary (e), the
    noise ball (v), Û's and the reach's corners and θ: each round aims e and v at the
    direction X⁻¹e⁺ of the current next error (the error formula only steers the search; the
    value is that of :func:`_step`, the plant and the mapping)."""
    rng = np.random.default_rng(seed)
    Xi, L = np.linalg.inv(red.X), np.linalg.cholesky(red.X)
    p, G = red.plant, red.plant.noise.chol
    M = p.A + p.B @ red.K
    N = (np.eye(p.state_dim) - red.P @ red.H) @ G
    best = 0.0
    for uh in box_vertices(red.reduced.input_lo, red.reduced.input_hi):
        for xh in box_vertices(*red.reach):
            y = rng.standard_normal((restarts, p.state_dim))
            y /= np.linalg.norm(y, axis=1, keepdims=True)
            w = rng.standard_normal((restarts, G.shape[1]))
            w /= np.linalg.norm(w, axis=1, keepdims=True)
            for _ in range(rounds):
                e = y @ L.T
                x = red.x_ref + (xh - red.xr_ref) @ red.P.T + e
                xn, xhn = _step(red, x, np.tile(xh, (restarts, 1)),
                                np.tile(uh, (restarts, 1)), red.noise_radius * w, theta)
                g = red.error(xn, xhn) @ Xi  # the ascent direction X⁻¹ e⁺
                y = g @ M @ L
                y /= np.linalg.norm(y, axis=1, keepdims=True)
                w = g @ N
                w /= np.maximum(np.linalg.norm(w, axis=1, keepdims=True), 1e-300)
            best = max(best, float(red.relation_value(xn, xhn).max()))
    return best


def _vertices(theta_set):
    return box_vertices(theta_set.lo, theta_set.hi)


def test_relation_is_invariant_while_the_noise_is_in_its_ball(reduced_bas7):
    red = reduced_bas7.reduction
    rng = np.random.default_rng(2)
    q = red.plant.noise.chol.shape[1]
    for theta in _vertices(red.plant.theta_set):
        v = rng.standard_normal((4000, q))
        v *= red.noise_radius / np.linalg.norm(v, axis=1, keepdims=True)  # the worst radius
        x1, xh1 = _step_pairs(red, v, rng, theta)
        assert red.relation_value(x1, xh1).max() <= 1 + 1e-9
    # a noise beyond the ball (a wrong δ_r would allow it) breaks the relation
    v = rng.standard_normal((4000, q))
    v *= 3 * red.noise_radius / np.linalg.norm(v, axis=1, keepdims=True)
    x1, xh1 = _step_pairs(red, v, rng, red.plant.theta0)
    assert red.relation_value(x1, xh1).max() > 1


@pytest.mark.slow  # 3–5 s: the fast tier's budget (90 s)
def test_relation_holds_its_worst_case_found_by_ascent(reduced_bas7):
    """The largest next relation value that ascent finds over the boundary, the noise ball,
    Û's ends, the reach's corners and Θ's vertices stays ≤ 1, and is near 1 (the relation is
    tight); an off-centre Û checked with the centred test broke it (1.00005, the review)."""
    red = reduced_bas7.reduction
    worst = max(_worst_case(red, th, restarts=16, rounds=40)
                for th in _vertices(red.plant.theta_set))
    assert 0.99 < worst <= 1 + 1e-9


def test_relation_breaks_at_most_delta_per_step():
    """From the boundary with the model's Gaussian v, the break rate's Clopper–Pearson lower
    bound stays below δ_r = 0.05 (measured: no break in 40 000; the ball's worst case is far
    from the typical step); with v 4× the model's it does not (measured 10.5 %: caught)."""
    plant = system_from_config(bas7())
    grid = Grid([19.5, -12.0], [20.5, 12.0], [10, 10])
    red = reduce_linear(plant, 2, grid, delta=0.05, u_ref=[17.585175411925384])
    rng = np.random.default_rng(3)
    T, q = 40000, plant.noise.chol.shape[1]

    def lower(scale):
        x1, xh1 = _step_pairs(red, scale * rng.standard_normal((T, q)), rng, plant.theta0)
        k = int((red.relation_value(x1, xh1) > 1).sum())
        return beta.ppf(1e-3, k, T - k + 1) if k else 0.0

    assert lower(1.0) <= red.delta
    assert lower(4.0) > red.delta


def test_reduced_model_with_offset_whitens_and_saves(tmp_path):
    """The reduced model's constant ĉ: in the mean, in whitened coordinates, in controller files."""
    sys_ = LinearParametricSystem(A=[[0.5, 0.1], [0.0, 0.4]], B=[[1.0], [0.5]],
                                  noise=GaussianNoise([[0.2, 0.05], [0.05, 0.1]]),
                                  theta_set=ParameterSet.box([0.0], [0.0]), theta0=[0.0],
                                  E=[[1.0], [0.0]], input_lo=[-1.0], input_hi=[1.0],
                                  offset=[0.3, -0.2])
    x = torch.tensor([[1.0, 2.0]], dtype=torch.float64)
    u = torch.tensor([[0.5]], dtype=torch.float64)
    want = np.array([0.5 + 0.2 + 0.5 + 0.3, 0.8 + 0.25 - 0.2])
    assert np.allclose(sys_.nominal_mean(x, u).numpy()[0], want)
    assert np.allclose(sys_.mean(x, u, torch.zeros(1, 1, dtype=torch.float64)).numpy()[0], want)
    from ssr_torch.coordinates import whiten
    from ssr_torch.refinement import nominal_from_spec, system_spec

    z_sys, T = whiten(sys_)
    z = x @ torch.as_tensor(T).T
    assert np.allclose(z_sys.nominal_mean(z, u).numpy()[0], T @ want)
    f0 = nominal_from_spec(system_spec(sys_))
    assert np.allclose(f0(x, u).numpy()[0], want)


@pytest.fixture(scope="module")
def solved_bas7():
    cfg = bas7("solver.progress=false")
    problem = problem_from_config(cfg)
    from ssr_torch.methods import synthesize

    return problem, synthesize(problem, certificate_from_config(cfg))[0]


def test_bas7_certifies_its_initial_state_and_the_7d_loop_agrees(solved_bas7):
    problem, cert = solved_bas7
    red = problem.reduction
    x0 = np.array(compose_config(["system=bas7"]).tracking.points[0], dtype=float)
    cell = int(cert.grid.locate(torch.as_tensor(red.related_point(x0)[None]))[0])
    assert cert.satisfaction.reshape(-1)[cell] >= 0.99  # issue 25's target
    ctl = cert.controller()
    assert isinstance(ctl, ReducedController)
    bound = cert.horizon_bound(ctl, 7)
    plant = problem.plant()
    report = monte_carlo_check(plant, ctl, bound, plant.theta0[None], horizon=7, cells=10,
                               trajectories=400, seed=4)
    assert report["checks"] == 10 and report["violations"] == 0
    # the loops stayed in their relation and never needed the clip inside the domain
    x = ctl.plant_state(cert.grid.centres()[torch.as_tensor(report["cells"])])
    ctl.reset(x)
    for _ in range(6):
        u = ctl.step(x)
        assert not bool(ctl.clipped.any())
        x = plant.mean(x, u, torch.as_tensor(plant.theta0)) + \
            torch.randn(x.shape[0], plant.noise.chol.shape[1], dtype=torch.float64) @ \
            torch.as_tensor(plant.noise.chol).T
        ctl.observe(x)
        assert float(ctl.relation.max()) <= 1.0


def test_the_check_refutes_a_plant_outside_the_certificate(solved_bas7):
    """The same Monte Carlo check on a plant the certificate does not cover (x1's offset
    0.1 °C per step above θ0, counted as if inside Θ) finds the violations (measured 9 of 10).
    Any controller keeps BAS 7-D safe for 6 steps inside Θ (the loop is slow, its noise
    small), so this, with the relation tests above, is what shows the check can fail."""
    problem, cert = solved_bas7
    ctl = cert.controller()
    bound = cert.horizon_bound(ctl, 7)
    plant = problem.plant()
    theta = plant.theta0.copy()
    theta[0] += 0.1
    report = monte_carlo_check(plant, ctl, bound, theta[None], horizon=7, cells=10,
                               trajectories=400, seed=4, inside=[True])
    assert report["violations"] >= 5


@pytest.mark.parametrize("overrides, field", [
    (["system=bas4", "system.noise_gain=[[1,0,0,0],[0,1,0,0],[0,0,1,0],[0,0,0,1]]",
      "system.noise_cov=null"], "system.noise_gain"),  # a gain needs reduce_to
    (["system=bas7", "certificate=imdp"], "certificate.method"),
    (["system=bas7", "abstraction.reduce_to=7"], "abstraction.reduce_to"),
    (["system=bas7", "abstraction.reduce_to=0"], "abstraction.reduce_to"),
    (["system=bas7", "grid.cells=[10,10,10]", "grid.lo=[19.5,-1,-1]", "grid.hi=[20.5,1,1]"],
     "grid.cells"),
    (["system=bas7", "sweep.theta_radii=[0,0.001]"], "sweep.theta_radii"),
    (["system=bas7", "abstraction.interface=feedback"], "abstraction.interface"),
    (["system=bas7", "abstraction.reduce_delta=0"], "abstraction.reduce_delta"),
    (["system=bas7", "abstraction.reduce_input_ref=[30.0]"], "abstraction.reduce_input_ref"),
    (["system=bas7", "grid.input_lo=[15.0]", "grid.input_hi=[20.17]"], "grid.input_lo"),
    (["system=bas7", "system.noise_cov=[[1,0],[0,1]]"], "system.noise_cov"),
    (["system=vanderpol", "abstraction.reduce_to=1"], "abstraction.reduce_to"),
])
def test_bad_configurations_name_their_field(overrides, field):
    with pytest.raises(InputError) as err:
        cfg = compose_config(overrides)
        certificate_from_config(cfg)
        problem_from_config(cfg)
    assert err.value.field == field


def test_a_plant_state_off_the_relation_is_refused(reduced_bas7):
    red = reduced_bas7.reduction
    x0 = red.x_ref.copy()
    assert red.related_point(x0) == pytest.approx(red.xr_ref)
    # an error e the reduced states cannot absorb (X⁻¹-orthogonal to range P), of norm² 4
    Xi = np.linalg.inv(red.X)
    e = _boundary(red.X, 1, np.random.default_rng(5))[0]
    e -= red.P @ np.linalg.solve(red.P.T @ Xi @ red.P, red.P.T @ Xi @ e)
    e *= 2 / math.sqrt(e @ Xi @ e)
    assert red.relation_value(x0 + e, red.reduced_state(x0 + e)) == pytest.approx(4)
    with pytest.raises(InputError, match="not related"):
        red.related_point(x0 + e)
    assert red.related_point(x0 + e / 4) is not None  # norm² 1/4: related


def test_noise_gain_plant_checks_its_shape():
    with pytest.raises(InputError, match="system.noise_gain"):
        FullOrderPlant(A=np.eye(2) * 0.5, B=[[1.0], [0.0]], noise=NoiseGain(np.ones((3, 1))),
                       theta_set=ParameterSet.box([0.0, 0.0], [0.0, 0.0]), theta0=[0.0, 0.0],
                       input_lo=[-1.0], input_hi=[1.0])


@pytest.mark.parametrize("k", [1, 2])
def test_a_small_plant_with_offset_and_theta_agrees_with_its_monte_carlo(k):
    """A 3-D plant with a constant offset, a full-rank noise and an uncertain parameter,
    through k = 1 and 2 (library path, reduce_for): the bound is far from trivial (max 0.27 /
    0.52 measured) and the 3-D closed loop at Θ's vertices and centre never falls below it."""
    from ssr_torch import SSR, Problem, SolverOptions, SsrOptions, make_regions
    from ssr_torch.reduction import reduce_for

    plant = FullOrderPlant(A=[[0.9, 0.05, 0.0], [0.0, 0.7, 0.1], [0.02, 0.0, 0.5]],
                           B=[[0.1], [0.05], [0.0]], C=[[1.0, 0.0, 0.0]], E=[[1.0], [0.0], [0.0]],
                           noise=NoiseGain(np.diag([0.05, 0.02, 0.1])),
                           theta_set=ParameterSet.box([-0.002], [0.002]), theta0=[0.0],
                           input_lo=[-3.0], input_hi=[3.0], offset=[0.1, -0.05, 0.02])
    grid = Grid([-0.6] + [-6.0] * (k - 1), [0.6] + [6.0] * (k - 1), [300] + [40] * (k - 1))
    options = SsrOptions(eps2=0.1)
    red = reduce_for(plant, k, grid, options, snap=1, delta=1e-4)
    assert red.eps < 0.05 and red.reach[0][0] < grid.lo[0]  # the stage-2 reach is counted
    regions = make_regions({"safe": {"lo": [-0.6], "hi": [0.6]}}, 1)
    problem = Problem(red.reduced, grid, "G[<=20] safe", regions, inputs_per_axis=7,
                      reduction=red)
    cert = SSR(options, SolverOptions(backend="conv", progress=False)).solve(problem)[0]
    ctl = cert.controller()
    bound = cert.horizon_bound(ctl, 21)
    assert 0.1 < bound.max() < 0.9
    report = monte_carlo_check(problem.plant(), ctl, bound, np.array([[-0.002], [0.002], [0.0]]),
                               horizon=21, cells=20, trajectories=1000, seed=1)
    assert report["checks"] == 60 and report["violations"] == 0


def test_a_reduction_built_for_too_small_a_reach_is_refused():
    """reduce_linear without the stage-2 reach (the grid's box only) is refused by the SSR
    certificate: its budget would not cover the reduced states a run can visit."""
    from ssr_torch import SSR, Problem, SsrOptions, make_regions

    cfg = bas7()
    plant = system_from_config(cfg)
    grid = Grid([19.5, -12.0], [20.5, 12.0], [100, 20])
    red = reduce_linear(plant, 2, grid, u_ref=[17.585175411925384])
    problem = Problem(red.reduced, grid, "G[<=6] safe",
                      make_regions({"safe": {"lo": [19.5], "hi": [20.5]}}, 1), reduction=red)
    with pytest.raises(InputError, match="reduce_for"):
        SSR(SsrOptions()).abstraction(problem)


def test_the_problem_must_grid_the_reduction_s_own_model(reduced_bas7):
    """A Problem whose system is not reduction.reduced (here: a wider input box and Θ = {θ0})
    would certify what the relation never assumed: refused (found by the review)."""
    import dataclasses

    from ssr_torch import Problem

    red = reduced_bas7.reduction
    other = dataclasses.replace(red.reduced, input_lo=red.plant.input_lo,
                                input_hi=red.plant.input_hi)
    with pytest.raises(InputError, match="reduction.reduced"):
        Problem(other, reduced_bas7.grid, "G[<=6] safe", reduced_bas7.regions, reduction=red)


def test_an_integrator_with_an_equilibrium_reduces():
    """I − A singular (an integrator) with B u_r + E θ0 + c in its range: accepted (the review
    found it refused); out of its range: refused, naming reduce_input_ref."""
    plant = FullOrderPlant(A=[[1.0, 0.1, 0.0], [0.0, 0.9, 0.1], [0.0, 0.0, 0.5]],
                           B=[[0.0], [0.1], [1.0]], C=[[1.0, 0.0, 0.0]],
                           noise=NoiseGain(np.diag([0.01, 0.01, 0.01])),
                           theta_set=ParameterSet.box([0.0], [0.0]), theta0=[0.0],
                           E=[[0.0], [0.0], [0.0]], input_lo=[-1.0], input_hi=[1.0])
    grid = Grid([-1.0, -3.0], [1.0, 3.0], [20, 20])
    red = reduce_linear(plant, 2, grid, u_ref=[0.0], balance_weight=1.0)
    assert np.allclose(red.x_ref, 0.0)
    with pytest.raises(InfeasibleError, match="reduce_input_ref"):
        reduce_linear(plant, 2, grid, u_ref=[0.5], balance_weight=1.0)


@pytest.mark.parametrize("box", [(17.2, 17.5), (17.585175411925384, 18.2)])
def test_a_reduced_input_box_off_centre_keeps_the_relation(box):
    """A given Û not centred at u_r = 17.585 (the review found the centred test applied to it,
    and certificates whose relation was not invariant): û at either end of Û, e on the
    relation's boundary, ‖v‖ = r_v: related again, and u inside U."""
    cfg = bas7(f"grid.input_lo=[{box[0]}]", f"grid.input_hi=[{box[1]}]")
    red = problem_from_config(cfg).reduction
    assert (red.reduced.input_lo[0], red.reduced.input_hi[0]) == box
    rng = np.random.default_rng(6)
    q = red.plant.noise.chol.shape[1]
    for end in box:
        fixed = dataclasses.replace(red, reduced=dataclasses.replace(
            red.reduced, input_lo=np.array([end]), input_hi=np.array([end])))
        v = rng.standard_normal((4000, q))
        v *= red.noise_radius / np.linalg.norm(v, axis=1, keepdims=True)
        x1, xh1 = _step_pairs(fixed, v, rng, red.plant.theta0)  # asserts u ∈ U
        assert red.relation_value(x1, xh1).max() <= 1 + 1e-9
    assert _worst_case(red, red.plant.theta0, restarts=16, rounds=40) <= 1 + 1e-9


def test_a_reduced_input_box_too_near_the_edge_of_u_is_refused():
    """Û = [15.5, 16]: û + Q ξ̂ + K e would reach 13.4 < 15 inside the certified domain."""
    with pytest.raises(InputError, match="leaves U") as err:
        problem_from_config(bas7("grid.input_lo=[15.5]", "grid.input_hi=[16.0]"))
    assert err.value.field == "grid.input_lo"


@pytest.mark.slow
def test_a_run_whose_saved_reduction_differs_is_refused(tmp_path):
    """ssr-validate's restore rebuilds the reduction from the config and compares it with the
    run's reduction.json: a changed relation is refused, the unchanged one accepted."""
    import json

    from ssr_torch.app.runner import run
    from ssr_torch.methods import SSR
    from ssr_torch.options import SsrOptions

    cfg = bas7("grid.cells=[200,30]", "tracking.enabled=false", "validate.enabled=false",
               "solver.progress=false", "run.limits=false")
    result = run(cfg, tmp_path / "run")
    problem = problem_from_config(cfg)
    ssr = SSR(SsrOptions(**dict(cfg.abstraction)), certificate_from_config(cfg).solver)
    _, ctl = ssr.restore(problem, tmp_path / "run", result)
    assert isinstance(ctl, ReducedController)
    path = tmp_path / "run" / "reduction.json"
    rec = json.loads(path.read_text())
    rec["eps"] *= 0.5
    path.write_text(json.dumps(rec))
    with pytest.raises(InputError, match="'eps'"):
        ssr.restore(problem, tmp_path / "run", result)


def test_a_slice_that_is_not_a_mapping_is_refused():
    from ssr_torch.app.tracking import make_slice

    with pytest.raises(InputError, match="tracking.slice"):
        make_slice([np.arange(3.0), np.arange(3.0)], [0])


@pytest.mark.slow
def test_the_export_writes_the_reduced_model_s_grid_model(tmp_path):
    """ssr-export of a reduced config: the reduced model's grid model, x0 (a plant state) as
    its reduced state's cell (it said the grid had 2 axes for a 7-D state)."""
    from ssr_torch.app.export import export, nominal_model

    cfg = bas7("grid.cells=[300,40]", "solver.backend=exact", "grid.inputs_per_axis=3",
               "spec.formula='G[<=1] safe'")
    nm = nominal_model(cfg)
    assert nm.system.state_dim == 2 and nm.reduction is not None
    with pytest.raises(InputError, match="max-size"):
        export(cfg, tmp_path / "m.drn", max_size="1MB")


def test_a_reduced_run_s_warnings_suggest_the_knobs_it_takes():
    """The feedback interface and the interval MDP are refused with a reduction: its
    all-zero warning suggests the relation's knobs instead (the third review)."""
    from types import SimpleNamespace

    from ssr_torch.diagnostics import zero_map_warning

    ab = SimpleNamespace(delta=torch.tensor([1e-5]), eps=0.64, feedback_gains=None,
                         stage2=SimpleNamespace(rho=1.0, r=0.5, r_s=0.0, K=None, eps2=0.02))
    plain, reduced = zero_map_warning(0.0, ab), zero_map_warning(0.0, ab, reduced=True)
    assert "certificate=imdp" in plain and "interface=feedback" in plain
    assert "certificate=imdp" not in reduced and "interface=feedback" not in reduced
    assert "reduce_weight" in reduced
