"""The SSR relations with a uniform noise w_d ~ U[−r_d, r_d] (DESIGN §2): the total variation of
shifted boxes against brute force, δ1 against Θ sampled, the grid model's kernels against exact
rational cell masses, a one-step certificate against the exact minimum over the cell and Θ,
and the closed loop by Monte Carlo."""

import dataclasses
import math
from fractions import Fraction

import numpy as np
import pytest
import torch

from cases import check_closed_loop, linear_system, vanderpol_system
from ssr_torch import (IMDP, SSR, Best, Grid, ParameterSet, Problem, SolverOptions, UniformNoise,
                       delta1_linear, make_regions, synthesize)
from ssr_torch.kernels import make_kernel
from ssr_torch.kernels.conv import snap_means
from ssr_torch.systems import GaussianNoise, sample_thetas, tv_ball_gaussian


def _tv_brute(s, r, points=1200):
    """½∫|p − q| of U(box) and U(box + s) on a midpoint lattice over both boxes (2-D)."""
    lo = np.minimum(-r, s - r)
    hi = np.maximum(r, s + r)
    axes = [lo[d] + (np.arange(points) + 0.5) * (hi[d] - lo[d]) / points for d in range(2)]
    X, Y = np.meshgrid(*axes, indexing="ij")
    vol = np.prod(2 * r)
    p = ((np.abs(X) <= r[0]) & (np.abs(Y) <= r[1])) / vol
    q = ((np.abs(X - s[0]) <= r[0]) & (np.abs(Y - s[1]) <= r[1])) / vol
    return 0.5 * np.abs(p - q).sum() * np.prod((hi - lo) / points)


def test_tv_shift_is_one_minus_the_overlap_of_the_boxes():
    """2-D shifts against a lattice integral of |p − q| (within its discretisation), 1-D against
    |s|/2r; beyond the support's width the distance is 1."""
    r = np.array([0.7, 1.3])
    noise = UniformNoise(r)
    rng = np.random.default_rng(1)
    for s in rng.uniform(-1.6, 1.6, (6, 2)):
        assert float(noise.tv_shift(s)) == pytest.approx(_tv_brute(s, r), abs=4e-3)
    one = UniformNoise([0.5])
    s = np.linspace(-1.2, 1.2, 25)[:, None]
    assert np.allclose(one.tv_shift(s), np.minimum(1.0, np.abs(s[:, 0]) / 1.0), atol=1e-14)
    assert float(noise.tv_shift([3.0, 0.0])) == 1.0


@pytest.mark.parametrize("n", [1, 2, 3])
def test_tv_ball_bounds_every_shift_of_the_ball_and_is_attained(n):
    """sup over ‖s/r‖ ≤ g of tv_shift: every sampled shift of the sphere is below tv_ball(g), the
    equal split attains it for g ≤ 1; the Gaussian formula erf(g/2√2) at the same scale is
    below sampled shifts (a relation that used it would understate δ)."""
    r = np.linspace(0.5, 1.5, n)
    noise = UniformNoise(r)
    rng = np.random.default_rng(n)
    gaussian_low = False
    for g in (0.05, 0.3, 0.9, 1.0, 1.7, 4.0):
        v = rng.normal(size=(4000, n))
        v = np.vstack([v, np.ones((1, n)), np.eye(n)])
        s = g * r * v / np.linalg.norm(v, axis=1, keepdims=True)  # ‖L⁻¹s‖ = g, L = diag(r)
        tv = 1.0 - np.prod(1.0 - np.minimum(1.0, np.abs(s) / (2 * r)), axis=1)  # independent
        assert np.all(tv <= noise.tv_ball(g)), (g, tv.max(), noise.tv_ball(g))
        if g <= 1.0:
            equal = float(noise.tv_shift(g * r / math.sqrt(n)))
            assert noise.tv_ball(g) == pytest.approx(equal, abs=1e-13)
        gaussian_low |= bool(tv.max() > tv_ball_gaussian(g))
    assert gaussian_low


def test_delta1_is_the_largest_tv_over_theta():
    """Thm 3's δ1 for a uniform noise: at least tv_shift(E(θ − θ0)) at θ sampled in a box, a
    polytope and an ellipsoid Θ, and attained on the box (at a vertex: quasi-convexity)."""
    rng = np.random.default_rng(2)
    noise = UniformNoise([0.4, 0.9])
    E = np.array([[1.0, 0.3], [-0.2, 0.8]])
    sets = [ParameterSet.box([-0.1, -0.2], [0.15, 0.05]),
            ParameterSet.from_vertices([[0.0, 0.0], [0.2, -0.1], [-0.1, 0.25], [0.05, 0.3]]),
            ParameterSet.ellipsoid([0.02, -0.01], np.array([[40.0, 5.0], [5.0, 20.0]]), 1.0)]
    for ts in sets:
        th0 = ts.center if ts.kind == "ellipsoid" else np.mean(ts.vertices, axis=0)
        system = dataclasses.replace(linear_system(E=E, theta_set=ts, theta0=th0), noise=noise)
        d1 = delta1_linear(system)
        th = sample_thetas(ts, 3000, seed=3) if ts.kind == "ellipsoid" else (
            rng.dirichlet(np.ones(len(ts.vertices)), 3000) @ ts.vertices)
        tv = noise.tv_shift((th - th0) @ E.T)
        assert np.all(tv <= d1) and tv.max() > 0.6 * d1, (ts.kind, tv.max(), d1)
        if ts.kind == "box":
            assert d1 == pytest.approx(float(noise.tv_shift((ts.vertices - th0) @ E.T).max()),
                                       abs=1e-14)


def _exact_rows(grid, means, radius, snapped=None):
    """P[u, n, j] as exact rationals of |cell ∩ [m − r, m + r]| / 2r per axis, rounded once;
    ``snapped``: the conv lattice (cell j's centre + φh/s, exact) instead of the float mean."""
    U, N, d = means.shape
    P = np.ones((U, N, grid.n_cells))
    for a in range(d):
        h = Fraction(float(grid.width[a]))
        lo = Fraction(float(grid.lo[a]))
        R = Fraction(float(radius[a]))
        F = np.zeros((U, N, grid.cells[a]))
        for u in range(U):
            for n in range(N):
                if snapped is None:
                    m = Fraction(float(means[u, n, a]))
                else:
                    j, phi, s = snapped
                    m = lo + (int(j[u, n, a]) + Fraction(1, 2) + Fraction(int(phi[u, n, a]), s)) * h
                for c in range(grid.cells[a]):
                    a0, b0 = lo + c * h, lo + (c + 1) * h
                    F[u, n, c] = float(max(Fraction(0), min(b0, m + R) - max(a0, m - R)) / (2 * R))
        # axis a's factor on the flat (C-order) cell index
        idx = np.indices(grid.cells).reshape(d, -1)[a]
        P *= F[:, :, idx]
    return P


@pytest.mark.parametrize("backend, knobs", [
    ("exact", {}), ("dense", {}), ("conv", dict(snap=1, method="direct")),
    ("conv", dict(snap=3, method="direct")), ("conv", dict(snap=2, method="fft")),
    ("exact", dict(dtype=torch.float32)), ("dense", dict(dtype=torch.float32)),
    ("conv", dict(snap=2, method="direct", dtype=torch.float32)),
    ("conv", dict(snap=3, method="fft", dtype=torch.float32))])
def test_kernels_hold_the_exact_uniform_cell_masses(backend, knobs):
    """Every backend's expectation of random values is the exact rational kernel's within its
    own rounding bound, nothing is lost to windows, and a support that leaves the grid loses
    exactly its share (the outside state); a Gaussian kernel of the same variance differs."""
    grid = Grid([-2.0, -1.5], [2.0, 1.5], (8, 6))
    radius = np.array([0.7, 0.35])
    rng = np.random.default_rng(4)
    means = torch.as_tensor(rng.uniform(-2.3, 2.3, (2, grid.n_cells, 2)) * [1.0, 0.75])
    K = make_kernel(backend, grid, means, UniformNoise(radius), **knobs)
    assert K.lost_mass_max == 0.0
    snapped = None
    if backend == "conv":
        _, j, phi = snap_means(grid, means, knobs["snap"])
        snapped = (j.numpy(), phi.numpy(), knobs["snap"])
    P = _exact_rows(grid, means.numpy(), radius, snapped)
    # the values as the kernel holds them (float32: rounded once)
    V = torch.as_tensor(rng.uniform(0, 1, (3, grid.n_cells))).to(K.dtype).double()
    got = K.expect(V).double().numpy()
    want = np.einsum("unj,lj->lun", P, V.numpy())
    assert np.abs(got - want).max() <= K.expectation_error + 1e-15, np.abs(got - want).max()
    ones = K.expect(torch.ones(1, grid.n_cells, dtype=torch.float64)).double().numpy()[0]
    assert np.abs(ones - P.sum(-1)).max() <= K.expectation_error + 1e-15
    assert ones.min() < 0.9 and ones.max() > 0.999
    gauss = make_kernel(backend, grid, means, radius / math.sqrt(3), **knobs).expect(V)
    gauss = gauss.double().numpy()
    assert np.abs(gauss - got).max() > 0.01


def _small_problem(formula="F[<=1] goal", radius=(1.0, 1.0)):
    """x⁺ = 0.5x + 0.7u + θ + w, w ~ U[−r, r] (r = (1, 1)), Θ = [−0.09, 0.09]², goal [−1, 1]²,
    bad [1.5, 4] × [−4, 4], on [−4, 4]²."""
    system = dataclasses.replace(linear_system(A=0.5 * np.eye(2)), noise=UniformNoise(radius))
    regions = make_regions({"goal": {"lo": [-1.0, -1.0], "hi": [1.0, 1.0]},
                            "bad": {"lo": [1.5, -4.0], "hi": [4.0, 4.0]}}, 2)
    return Problem(system, Grid([-4.0, -4.0], [4.0, 4.0], (32, 32)), formula, regions)


def test_one_step_certificate_is_below_the_exact_minimum_over_the_cell_and_theta():
    """F[<=1] goal from cells outside the goal: the certified value is at most the exact
    P(x⁺ ∈ goal) = ∏_d |[m_d − 1, m_d + 1] ∩ [−1, 1]| / 2 at every corner of the cell (pulled in
    by 10⁻⁹ h) and every vertex of Θ, under the input the controller gives there. The mass is
    log-concave in the mean, the mean affine in (x, θ): its minimum over cell × Θ is at such
    a vertex."""
    problem = _small_problem()
    cert = synthesize(problem, SSR(solver=SolverOptions(progress=False)))[0]
    grid = problem.grid
    sat = cert.satisfaction.reshape(-1)
    lo = grid.lo + np.indices(grid.cells).reshape(2, -1).T * grid.width  # [N, 2]
    outside = np.any((lo + grid.width <= -1.0) | (lo >= 1.0), axis=1)  # disjoint from the goal
    assert sat[outside].max() > 0.3
    thetas = cert.plant.theta_set.vertices
    corners = np.array([[0, 0], [0, 1], [1, 0], [1, 1]], dtype=float)
    pull = 1e-9 * grid.width
    worst = np.full(grid.n_cells, np.inf)
    for c in corners:
        x = lo + c * grid.width + np.where(c > 0, -pull, pull)
        ctrl = cert.controller()
        ctrl.reset(torch.as_tensor(x))
        u = ctrl.step(torch.as_tensor(x)).numpy()
        for th in thetas:
            m = 0.5 * x + 0.7 * u + th
            p = np.prod(np.clip(np.minimum(1.0, m + 1.0) - np.maximum(-1.0, m - 1.0), 0, None) / 2,
                        axis=1)
            worst = np.minimum(worst, p)
    assert np.all(sat[outside] <= worst[outside] + 1e-12), (sat - worst)[outside].max()


def test_the_closed_loop_keeps_the_bound_and_best_takes_the_higher():
    """Reach-avoid !bad U goal under the uniform noise: no Monte Carlo check
    refutes the SSR controller's H-step bound over Θ's vertices and centre while a bound of 1
    is refuted; best-of is the per-cell maximum of SSR's and the interval MDP's maps."""
    problem = _small_problem("!bad U goal", radius=(1.8, 1.0))  # bad is reachable from x1 > 0.8
    solver = SolverOptions(progress=False)
    ssr = synthesize(problem, SSR(solver=solver))[0]
    assert ssr.summary()["satisfaction_max"] == pytest.approx(1.0)
    check_closed_loop(ssr, horizon=20, seed=7)
    best = synthesize(problem, Best(ssr=SSR(solver=solver), imdp=IMDP(solver=solver)))[0]
    imdp = synthesize(problem, IMDP(solver=solver))[0]
    want = np.maximum(ssr.satisfaction, imdp.satisfaction)
    assert np.allclose(best.satisfaction, want, atol=1e-12)


def test_nonlinear_delta1_bounds_the_sampled_tv_per_cell():
    """Thm 4 with a uniform noise (Van der Pol, Θ = [0.7, 1.3]): each cell's δ1 is at least
    tv_shift(f(x, u; θ) − f(x, u; θ0)) at points of the cell's relation box and θ of Θ."""
    from ssr_torch.similarity import cell_bounds, relation_halfwidth

    system = dataclasses.replace(vanderpol_system(), noise=UniformNoise([0.4, 0.6]))
    grid = Grid([-3.0, -3.0], [3.0, 3.0], (12, 12))
    centres = grid.centres(dtype=torch.float64)
    u = torch.tensor([[-1.0], [0.0], [1.0]], dtype=torch.float64)
    rho = 0.3
    cb = cell_bounds(system, grid, centres, u, rho, 0.1, 0.0, per_input=True)
    half = torch.as_tensor(relation_halfwidth(system.noise.chol, rho, None))
    gen = torch.Generator().manual_seed(0)
    worst = np.zeros((3, grid.n_cells))
    th0 = torch.as_tensor(system.theta0, dtype=torch.float64)
    for _ in range(40):
        x = centres + (2 * torch.rand(centres.shape, generator=gen, dtype=torch.float64) - 1) * half
        th = 0.7 + 0.6 * torch.rand(1, generator=gen, dtype=torch.float64)
        for k in range(3):
            uu = u[k].expand(grid.n_cells, 1)
            s = system.mean(x, uu, th.expand(grid.n_cells, 1)) - system.mean(
                x, uu, th0.expand(grid.n_cells, -1))
            worst[k] = np.maximum(worst[k], system.noise.tv_shift(s.numpy()))
    assert cb.certified and np.all(cb.delta1.numpy() >= worst - 1e-15)
    assert worst.max() > 0.5 * float(cb.delta1.max())
    gauss = dataclasses.replace(system, noise=GaussianNoise(np.diag([0.4, 0.6]) ** 2))
    assert not np.allclose(cell_bounds(gauss, grid, centres, u, rho, 0.1, 0.0,
                                       per_input=True).delta1.numpy(), cb.delta1.numpy())


@pytest.mark.parametrize("uniform", [True, False])
@pytest.mark.parametrize("backend", ["exact", "dense"])
def test_the_rounding_bound_covers_the_float_cell_edges(backend, uniform):
    """Far from the origin with a tiny noise the float edges lo + k·h (3.8e-14 off the exact
    cells Π uses, on [1000, 1001]) move a factor by 2e-5: within the kernel's rounding bound
    (kernels.edge_error; it was 40 × outside at r = 0.2). The mass of cell 1 from a mean on
    its float lower edge, against exact rationals on the exact edges."""
    from scipy.stats import norm

    grid = Grid([1000.0], [1001.0], (3,))
    edges = grid.exact_edges(0)
    m = float(grid.edges(0)[1])
    scale = 1e-9
    noise = UniformNoise([scale]) if uniform else np.array([scale])
    K = make_kernel(backend, grid, torch.tensor([[[m]] * 3], dtype=torch.float64), noise)
    V = torch.zeros(1, 3, dtype=torch.float64)
    V[0, 1] = 1.0
    got = float(K.expect(V)[0, 0, 0])
    M, R = Fraction(m), Fraction(scale)
    if uniform:
        exact = float(max(Fraction(0), min(edges[2], M + R) - max(edges[1], M - R)) / (2 * R))
    else:  # the upper edge is far: Φ((e_1 − m)/σ) alone, in long double through scipy
        exact = float(norm.sf(float((edges[1] - M) / R)))
    assert abs(got - exact) > 1e-6  # the float edge is off (what the bound must cover)
    assert abs(got - exact) <= K.expectation_error, (abs(got - exact), K.expectation_error)
