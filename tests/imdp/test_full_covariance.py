"""The interval MDP with a full noise covariance (DESIGN §2, §10): built in z = L⁻¹x, where the
noise N(0, I) has independent axes, on the bounding box of L⁻¹X, its labels on y = (CL) z, and
a controller that reads the plant's x.

The checks: on a diagonal Σ ≠ I, the whitened route (forced) reproduces the direct one cell by
cell, an independent computation of the same certificate (labels read through the wrong map
differ); with a full Σ the closed loop of the plant in x keeps the bound (Monte Carlo, the
Clopper–Pearson upper bound at level α), a plant with a stronger noise refutes it, and best-of
runs both halves on the same whitened grid; what cannot be whitened is refused by name."""

import dataclasses

import numpy as np
import pytest

from cases import LINEAR_REGIONS, check_closed_loop, linear_system
from ssr_torch import (IMDP, SSR, Best, Grid, InputError, NoiseGain, Problem, SolverOptions,
                       SsrOptions, make_regions, synthesize)
from ssr_torch.coordinates import whiten, whitened_grid
from ssr_torch.imdp import synthesize_imdp
from ssr_torch.refinement import Controller
from ssr_torch.systems import GaussianNoise, box_vertices

FULL = [[0.5, 0.3], [0.3, 0.5]]
GRID = Grid([-10.0, -10.0], [10.0, 10.0], (20, 20))
REGIONS = make_regions(LINEAR_REGIONS, 2)
SOLVER = SolverOptions(tol=1e-6, max_iter=3000, progress=False)


def _imdp(system, grid, **kw):
    return synthesize_imdp(system, grid, "!p2 U p1", REGIONS, progress=False, tol=1e-7,
                           max_iter=5000, extrapolate=False, backup="axis", **kw)


@pytest.mark.slow  # 3–5 s: the fast tier's budget (90 s)
def test_whitened_route_reproduces_the_direct_one_on_a_diagonal_sigma():
    """Σ = diag(0.5, 2): the interval MDP of z = L⁻¹x on the scaled grid (its labels through
    y = (CL) z) gives the direct interval MDP's bounds cell by cell; reading z's labels as if
    z were x (C = I) does not."""
    system = linear_system(cov=[0.5, 2.0])
    grid = Grid([-10.0, -10.0], [10.0, 10.0], (12, 12))
    direct = _imdp(system, grid)
    assert direct.to_grid is None  # a diagonal Σ is handled natively
    z_system, T = whiten(system)
    z_grid = whitened_grid(grid, T)
    assert np.allclose(z_grid.lo, [-10 / np.sqrt(0.5), -10 / np.sqrt(2.0)])
    whitened = _imdp(z_system, z_grid)
    a, b = direct.satisfaction_map, whitened.satisfaction_map
    assert a.max() > 0.9 and a.min() < 0.1  # a map with something to compare
    assert np.abs(a - b).max() < 1e-6, np.abs(a - b).max()
    wrong = _imdp(dataclasses.replace(z_system, C=np.eye(2)), z_grid)
    assert np.abs(a - wrong.satisfaction_map).max() > 0.1


@pytest.fixture(scope="module")
def full_sigma():
    system = linear_system(cov=FULL)
    problem = Problem(system, GRID, "!p2 U p1", REGIONS)
    return problem, synthesize(problem, IMDP(solver=SOLVER))[0]


def test_a_full_sigma_is_whitened(full_sigma):
    """The certificate's grid is the bounding box of L⁻¹X with the same cells, its plant the
    system in x, and result.json says which coordinates the maps are over."""
    problem, cert = full_sigma
    L = np.linalg.cholesky(np.asarray(FULL))
    T = np.linalg.inv(L)
    assert np.allclose(cert.to_grid, T)
    corners = box_vertices(GRID.lo, GRID.hi) @ T.T
    assert np.allclose(cert.grid.lo, corners.min(0)) and np.allclose(cert.grid.hi, corners.max(0))
    assert cert.grid.cells == GRID.cells
    assert np.allclose(cert.plant.noise.cov, FULL) and np.allclose(cert.plant.B, problem.system.B)
    assert cert.synthesis.system.noise.is_diagonal  # the interval MDP's own model: Σ = I
    summary = cert.summary()
    assert np.allclose(summary["grid_coordinates"]["z = T x, T"], T)
    assert summary["satisfaction_max"] > 0.99


def test_the_closed_loop_of_the_plant_keeps_the_bound(full_sigma):
    """The controller reads the plant's x (z = T x itself); over Θ's vertices and its centre no
    check refutes the H-step bound, while a bound of 1 is refuted (the check's power here;
    the coordinates themselves are checked against the direct route above)."""
    _, cert = full_sigma
    ctrl = check_closed_loop(cert, horizon=20, seed=3)
    assert np.allclose(ctrl.to_grid, cert.to_grid)


def test_best_of_runs_both_halves_on_the_whitened_grid(full_sigma):
    problem, cert = full_sigma
    out = synthesize(problem, Best(SSR(SsrOptions(eps2=2.0), SOLVER), IMDP(solver=SOLVER)))[0]
    assert np.allclose(out.first.to_grid, cert.to_grid)
    assert np.allclose(out.second.to_grid, cert.to_grid)
    assert out.satisfaction.shape == GRID.cells
    assert np.array_equal(out.satisfaction,
                          np.maximum(out.first.satisfaction, out.second.satisfaction))
    assert np.allclose(out.second.satisfaction, cert.satisfaction)


def test_what_cannot_be_whitened_is_refused_by_name():
    """A noise through a gain (its covariance may be singular) and a full Σ of a nonlinear
    model: one-line errors naming the field, from the check and from the route alike."""
    from cases import vanderpol_system

    gain = dataclasses.replace(linear_system(), noise=NoiseGain(np.array([[1.0], [0.5]])))
    vdp = dataclasses.replace(vanderpol_system(), noise=GaussianNoise(np.asarray(FULL)))
    with pytest.raises(InputError) as singular:  # Cholesky succeeds on rounding there
        GaussianNoise(np.array([[0.5, 0.5], [0.5, 0.5]]))
    assert singular.value.field == "system.noise_cov" and "singular" in str(singular.value)
    for system, field in ((gain, "system.noise_gain"), (vdp, "system.noise_cov")):
        with pytest.raises(InputError) as early:
            IMDP().check(Problem(system, GRID, "!p2 U p1", REGIONS))
        with pytest.raises(InputError) as late:
            synthesize_imdp(system, GRID, "!p2 U p1", REGIONS, max_iter=1, progress=False)
        assert early.value.field == late.value.field == field
        assert str(early.value) == str(late.value) and "\n" not in str(early.value)


def test_points_on_a_region_edge_keep_their_letter_through_the_whitening():
    """G[<=5] !p2 fails at once from any point of p2's closed box, its edges included: the
    certified value of the cell such a point lands in (z = T x, rounded) is 0 and the
    controller's first letter has p2 (a review found 0.82 certified at (4, 2): the rounded
    y = (CL) z put the point just outside the edge x1 = 4)."""
    cov = [[0.7, 0.2], [0.2, 0.5]]
    system = linear_system(cov=cov)
    res = synthesize_imdp(system, GRID, "G[<=5] !p2", REGIONS, progress=False)
    T = res.to_grid
    rng = np.random.default_rng(1)
    t = rng.uniform(0, 1, 60)
    edge = np.concatenate([np.stack([np.full(15, 4.0), 4 * t[:15]], 1),   # x1 = 4
                           np.stack([np.full(15, 10.0), 4 * t[15:30]], 1),
                           np.stack([4 + 6 * t[30:45], np.zeros(15)], 1),  # x2 = 0
                           np.stack([4 + 6 * t[45:], np.full(15, 4.0)], 1),
                           [[4.0, 2.0], [4.0, 3.72], [4.0, 0.0], [10.0, 4.0]]])
    import torch as _t

    cells = res.grid.locate(_t.as_tensor(edge) @ _t.as_tensor(T).T)
    assert bool((cells >= 0).all())
    assert np.all(res.satisfaction_map.reshape(-1)[cells.numpy()] == 0.0)
    ctrl = Controller.from_imdp(res, "G[<=5] !p2", REGIONS)
    ctrl.reset(_t.as_tensor(edge))
    assert bool((ctrl.q == res.dfa.sink).all())  # the letter of y = C x itself
    inside = synthesize_imdp(system, GRID, "G[<=5] !p2", REGIONS, progress=False)
    assert inside.kernel.label_margin > 0 and inside.kernel.label_margin < 1e-9


def test_the_output_rounding_bound_holds_and_corners_of_x_are_in_the_grid():
    """|C x − (CL)·fl(T x)| ≤ output_rounding at sampled states of the z-grid (with the
    controller's own torch products), and every corner of X maps into the whitened grid
    (a review found 6.5 % of random cases refusing one)."""
    import torch as _t

    from ssr_torch.coordinates import output_rounding

    from ssr_torch.refinement import BestOfController

    rng = np.random.default_rng(2)
    cases = []
    for _ in range(40):
        A = rng.normal(size=(2, 2))
        cov = A @ A.T + 0.05 * np.eye(2)
        lo = rng.uniform(-15, -1, 2)
        cases.append(((cov + cov.T) / 2, Grid(lo, lo + rng.uniform(2, 20, 2), (9, 7))))
    # strong correlation far from 0: |T||x| ≫ |z| (a review found (1000, 1001) refused)
    cases.append((np.array([[1.0, 0.999], [0.999, 1.0]]),
                  Grid([1000.0, 1000.0], [1001.0, 1001.0], (9, 7))))
    for cov, grid in cases:
        system = linear_system(cov=cov)
        z_system, T = whiten(system)
        zg = whitened_grid(grid, T)
        e = output_rounding(system.C, z_system.C, T, zg)
        ctrl_T = _t.as_tensor(T)
        corners = _t.as_tensor(box_vertices(grid.lo, grid.hi))
        res = synthesize_imdp(system, grid, "!p2 U p1", REGIONS, progress=False, max_iter=1)
        assert np.array_equal(res.grid.lo, zg.lo) and np.array_equal(res.grid.hi, zg.hi)
        ctrl = Controller.from_imdp(res, "!p2 U p1", REGIONS)
        ctrl.reset(corners)  # no corner refused
        assert bool((ctrl.cell >= 0).all())
        use = _t.arange(grid.n_cells) > 0  # best-of picks by the cell reset took (not cell 0)
        best = BestOfController(ctrl, ctrl, use)
        best.reset(corners)
        assert bool((best._pick == use[ctrl.cell]).all())
        x = _t.as_tensor(rng.uniform(grid.lo, grid.hi, (500, 2)))
        y = (x @ ctrl_T.T) @ _t.as_tensor(z_system.C).T
        err = (y - x @ _t.as_tensor(system.C).T).abs().max(0).values.numpy()
        assert np.all(err <= e) and np.all(e < 1e-9)


def test_letters_of_a_general_output_map_are_exact_on_region_edges():
    """y = C x with C = [[1, 0.3], [0.1, 1]]: a state whose exact y1 is 4 − 3·10⁻¹⁶ is outside
    p1 = [4, 10] × [−4, 0] though fl(C x) puts it on the edge (a review found the controller
    accepting there at step 0); states whose exact y is on the edge are inside. Checked
    against rational arithmetic at states near p1's edges."""
    from fractions import Fraction

    import torch as _t

    from ssr_torch.refinement import output_letters, state_letters

    C = _t.tensor([[1.0, 0.3], [0.1, 1.0]], dtype=_t.float64)
    box = make_regions({"p1": {"lo": [4.0, -4.0], "hi": [10.0, 0.0]}}, 2)
    x = _t.tensor([[5.016976484442755, -3.389921614809184]], dtype=_t.float64)
    assert output_letters(x @ C.T, ("p1",), box).tolist() == [1]  # the rounded output
    assert state_letters(x, C, ("p1",), box, {}).tolist() == [0]
    rng = np.random.default_rng(4)
    x2 = rng.uniform(-4.0, 0.0, 400)
    x1 = (4.0 - 0.3 * x2) + rng.integers(-3, 4, 400) * 1e-15  # y1 within ulps of 4
    pts = _t.as_tensor(np.stack([x1, x2], 1))
    got = state_letters(pts, C, ("p1",), box, {})
    Cf = [[Fraction(float(v)) for v in row] for row in C.tolist()]
    for k in range(len(pts)):
        xf = [Fraction(float(v)) for v in pts[k]]
        y = [sum(Cf[i][j] * xf[j] for j in range(2)) for i in range(2)]
        want = int(4 <= y[0] <= 10 and -4 <= y[1] <= 0)
        assert int(got[k]) == want, (k, pts[k])


def test_tracking_points_are_located_as_the_controller_locates_them(full_sigma):
    """satisfaction_at reports the value of the cell the controller's reset takes, also for
    points whose z falls on a z-cell edge (a review found numpy's and torch's rounding put
    170 of 5058 such points in neighbouring cells, reporting up to 0.54 more)."""
    import torch as _t

    from ssr_torch.app.config import compose_config
    from ssr_torch.app.runner import _points

    _, cert = full_sigma
    grid, T = cert.grid, cert.to_grid
    rng = np.random.default_rng(5)
    edges = [np.asarray(grid.edges(d)) for d in range(2)]
    on0 = np.stack([rng.choice(edges[0][1:-1], 600), rng.uniform(grid.lo[1], grid.hi[1], 600)], 1)
    on1 = np.stack([rng.uniform(grid.lo[0], grid.hi[0], 600), rng.choice(edges[1][1:-1], 600)], 1)
    z = np.concatenate([on0, on1])
    x = np.linalg.solve(T, z.T).T
    x = x[((x >= GRID.lo) & (x <= GRID.hi)).all(1)]
    pts = [[float(a), float(b)] for a, b in x]
    cfg = compose_config(["system=linear", f"tracking.points={pts}"])
    summary = {}
    _points(summary, cfg, grid, cert.satisfaction, T)
    ctrl = cert.controller()
    ctrl.reset(_t.as_tensor(x))
    want = cert.satisfaction.reshape(-1)[ctrl.cell.numpy()]
    assert np.array_equal([p["value"] for p in summary["satisfaction_at"]], want)
