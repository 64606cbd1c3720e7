"""Open-loop chance bounds (DESIGN §15): the fragment, the bound against closed forms, an
independent evaluation at the cells' corners and Θ's vertices, Monte Carlo of the true plant
with a confidence bound, the Monte Carlo check's power, the chain benchmarks and the refusals."""

import math

import numpy as np
import pytest
import torch

from ssr_torch import (GaussianNoise, Grid, InputError, LinearParametricSystem, OpenLoop,
                       ParameterSet, Problem, UniformNoise, make_regions, synthesize)
from ssr_torch.openloop import (PHI_MARGIN, TINY, OpenLoopResult, chance_rows,
                                open_loop_bound, open_loop_check, parse_timed)


def _phi(z: float) -> float:
    """Φ from the C library's erfc (independent of torch's ndtr)."""
    return 0.5 * math.erfc(-z / math.sqrt(2.0))


def _chain(n, tau=0.1, theta=(0.0, 0.0), cov=0.01):
    A = np.array([[tau ** (j - i) / math.factorial(j - i) if j >= i else 0.0 for j in range(n)]
                  for i in range(n)])
    B = np.array([[tau ** (n - i) / math.factorial(n - i)] for i in range(n)])
    E = np.zeros((n, 1))
    E[-1, 0] = 1.0
    return LinearParametricSystem(A=A, B=B, E=E, noise=GaussianNoise(cov * np.eye(n)),
                                  theta_set=ParameterSet.box([theta[0]], [theta[1]]),
                                  theta0=[sum(theta) / 2], input_lo=[-1.0], input_hi=[1.0])


def _chain_regions(n):
    return make_regions({"safe": {"lo": [-10.0] * n, "hi": [10.0] * n},
                         "target": {"lo": [-8.0] * n, "hi": [8.0] * n}}, n)


CHAIN = "G[<=4] safe & X[5] target"


# -- the fragment --------------------------------------------------------------------------


def test_timed_atoms_of_the_fragment():
    s = parse_timed(CHAIN)
    assert s.atoms == (("safe",),) * 5 + (("target",),) and s.horizon == 5
    s = parse_timed("a & X (b & X[2] G[<=1] (a & c)) & true")
    assert s.atoms == (("a",), ("b",), (), ("a", "c"), ("a", "c"))
    assert parse_timed("G[<=0] a & X a").atoms == (("a",), ("a",))


@pytest.mark.parametrize("formula, words", [
    ("F[<=3] a", "F/U"), ("a U[<=2] b", "F/U"), ("X a | X b", "disjunction"),
    ("X !a", "not convex"), ("a & false", "cannot hold"), ("true", "asks nothing"),
    ("a", "only x0"), ("G a", "not co-safe")])
def test_fragment_refusals_name_the_reason(formula, words):
    with pytest.raises(InputError) as err:
        parse_timed(formula)
    assert err.value.field == "spec.formula" and words in str(err.value)


# -- the bound against closed forms --------------------------------------------------------


def _line(a=0.95, b=0.4, theta=(-0.05, 0.08), sigma=0.3):
    return LinearParametricSystem(A=[[a]], B=[[b]], noise=GaussianNoise([[sigma ** 2]]),
                                  theta_set=ParameterSet.box([theta[0]], [theta[1]]),
                                  theta0=[0.0], input_lo=[-1.0], input_hi=[1.0])


def test_one_step_bound_is_the_exact_worst_case_boole_bound():
    """X target on a line: the bound of a cell is 1 − Φ((μ̄ − hi)/σ) − Φ((lo − μ̲')/σ) with
    μ̄ (μ̲') the mean's sup over the cell × Θ of each side (Boole); for the cell's own u it
    is below the exact P(x1 ∈ target) at the cell's ends and Θ's vertices, and it is the
    brute-force best over u to 1e-5."""
    a, b, th, sig = 0.95, 0.4, (-0.05, 0.08), 0.3
    system = _line(a, b, th, sig)
    grid = Grid([-3.0], [3.0], (24,))
    regions = make_regions({"target": {"lo": [-0.5], "hi": [0.7]}}, 1)
    res = open_loop_bound(system, grid, parse_timed("X target"), regions, progress=False)
    edges = grid.edges(0)
    us = np.linspace(-1, 1, 20001)
    for j in range(grid.n_cells):
        xl, xh = edges[j], edges[j + 1]
        u = float(res.inputs[j, 0, 0])
        worst = min(_phi((0.7 - (a * x + b * u + t)) / sig) - _phi((-0.5 - (a * x + b * u + t))
                                                                     / sig)
                    for x in (xl, xh) for t in th)
        assert res.value[j] <= worst + 1e-15
        from scipy.special import ndtr

        boole = 1 - ndtr((a * xh + b * us + th[1] - 0.7) / sig) \
            - ndtr((-0.5 - a * xl - b * us - th[0]) / sig)
        assert float(res.value[j]) == pytest.approx(max(0.0, boole.max()), abs=1e-5)


def _corner_risk(system, spec, regions, lo, hi, U):
    """max over the box corners × Θ's vertices of Boole's sum at the inputs U [N, m], in
    plain numpy from the plant's matrices (apart from the package's rational rows)."""
    A, B, E, C = system.A, system.B, system.E, system.C
    cov, n = system.noise.cov, system.A.shape[0]
    worst = 0.0
    corners = np.array(np.meshgrid(*[[l_, h_] for l_, h_ in zip(lo, hi)],
                                   indexing="ij")).reshape(n, -1).T
    for x0 in corners:
        for th in system.theta_set.vertices:
            total, x, S = 0.0, x0.copy(), np.zeros((n, n))
            for k in range(1, spec.horizon + 1):
                x = A @ x + B @ U[k - 1] + E @ th + system.offset
                S = A @ S @ A.T + cov
                for name in spec.atoms[k]:
                    r = regions[name]
                    y, Sy = C @ x, C @ S @ C.T
                    sd = np.sqrt(np.diag(Sy))
                    total += sum(_phi((y[i] - r.hi[i]) / sd[i]) + _phi((r.lo[i] - y[i]) / sd[i])
                                 for i in range(len(y)))
            worst = max(worst, total)
    return worst


@pytest.mark.parametrize("theta", [(0.0, 0.0), (-0.05, 0.05)])
def test_chain_bound_below_the_corner_evaluation(theta):
    """n = 3 chain, each cell of a coarse grid: the bound is at most 1 − (Boole's sum at the
    worst corner and vertex), evaluated independently, and within the cell-wise sup of it."""
    n = 3
    system = _chain(n, theta=theta)
    grid = Grid([-10.0, -10.0, -1.0], [10.0, 10.0, 1.0], (9, 7, 2))
    regions = _chain_regions(n)
    spec = parse_timed(CHAIN)
    res = open_loop_bound(system, grid, spec, regions, progress=False)
    sub = np.array(np.unravel_index(np.arange(grid.n_cells), grid.cells)).T
    checked = 0
    for j in range(grid.n_cells):
        lo = np.array([grid.edges(d)[sub[j, d]] for d in range(n)])
        hi = np.array([grid.edges(d)[sub[j, d] + 1] for d in range(n)])
        risk = _corner_risk(system, spec, regions, lo, hi, res.inputs[j].numpy())
        v = float(res.value[j])
        assert v <= max(0.0, 1.0 - risk) + 1e-15, (j, v, 1 - risk)
        checked += v > 0.05
    assert checked >= 10  # the bound is not trivially 0


@pytest.mark.slow
def test_bound_below_monte_carlo_of_the_true_plant():
    """P(every timed atom) of the plant, from corners and interior points of cells with a
    positive bound, under the cell's inputs and θ at Θ's vertices: 10⁵ loops each, the
    (1 − 10⁻⁴) Clopper–Pearson upper bound never below the certified bound."""
    from ssr_torch.refinement import clopper_pearson_upper, simulate

    n = 2
    system = _chain(n, theta=(-0.05, 0.05))
    grid = Grid([-10.0, -10.0], [10.0, 10.0], (40, 40))
    regions = _chain_regions(n)
    spec = parse_timed(CHAIN)
    res = open_loop_bound(system, grid, spec, regions, progress=False)
    ctrl = synthesize(Problem(system, grid, CHAIN, regions), OpenLoop())[0].controller()
    v = res.value
    cells = torch.nonzero((v > 0.3) & (v < 0.97)).reshape(-1)[::11][:6]
    assert len(cells) >= 4
    T = 100_000
    for c in cells.tolist()[:4]:
        lo = np.array([grid.edges(d)[i] for d, i in enumerate(np.unravel_index(c, grid.cells))])
        for corner in (lo, lo + grid.width * (1 - 1e-9), lo + grid.width * [0.3, 0.8]):
            for th in system.theta_set.vertices:
                x0 = torch.as_tensor(np.tile(corner, (T, 1)))
                tr = simulate(system, ctrl, x0, torch.as_tensor(th), spec.horizon, seed=c)
                ok = torch.ones(T, dtype=torch.bool)
                for k, names in enumerate(spec.atoms):
                    for name in names:
                        ok &= regions[name].contains(tr.x[k])
                upper = clopper_pearson_upper(np.array([int(ok.sum())]), T, 1e-4)[0]
                assert upper >= float(v[c]), (c, corner, th, upper, float(v[c]))


def test_phi_margin_bounds_the_float_tail():
    """Φ as the bound evaluates it, raised by its margins, is above Φ in 40-digit arithmetic
    from z = −40 to 8 (torch's ndtr, (1 + erf)/2, is 0 at z = −8.4 where Φ = 2.6·10⁻¹⁷: the
    bound must not use it)."""
    mpmath = pytest.importorskip("mpmath")
    from ssr_torch.openloop import _phi as phi

    mpmath.mp.dps = 40
    z = torch.cat([torch.linspace(-40.0, 8.0, 6001, dtype=torch.float64),
                   torch.tensor([-37.5, -37.0, -8.38, -1e-300, 0.0])])
    ours = phi(z) * (1 + PHI_MARGIN) + TINY
    for t, o in zip(z.tolist(), ours.tolist()):
        assert mpmath.mpf(o) >= mpmath.ncdf(mpmath.mpf(t)), t
    assert float(torch.special.ndtr(torch.tensor(-8.4, dtype=torch.float64))) == 0.0


def test_rows_are_exact_and_rounded_outward():
    system = _chain(2, theta=(-0.05, 0.05))
    rows = chance_rows(system, parse_timed(CHAIN), _chain_regions(2))
    assert rows.count == 5 * 4 and not rows.never
    assert bool((rows.s_lo <= rows.s_hi).all()) and bool((rows.s_lo > 0).all())
    # x_1's first coordinate: variance 0.01, its θ term is 0 at k = 1 (θ enters x2 first)
    first = int(torch.nonzero(rows.time == 1)[0])
    assert float(rows.s_lo[first]) ** 2 <= 0.01 <= float(rows.s_hi[first]) ** 2
    # d of the x2 rows at k = 5: Σ_{i<5} (A^i)_22 · θ̄ = 5 · 0.05, rounded up
    k5 = torch.nonzero(rows.time == 5).reshape(-1)
    x2 = [int(r) for r in k5 if rows.a[r, 1] != 0 and rows.a[r, 0] == 0]
    assert x2 and all(float(rows.d[r]) >= 0.25 for r in x2)


def test_initial_atoms_decide_the_cell():
    """x0 is not random: a cell that leaves ``safe`` at t = 0 gets 0, whatever follows."""
    system = _line(theta=(0.0, 0.0))
    grid = Grid([-1.0], [1.0], (4,))
    regions = make_regions({"safe": {"lo": [-0.6], "hi": [1.0]}, "t": {"lo": [-5.0],
                                                                      "hi": [5.0]}}, 1)
    res = open_loop_bound(system, grid, parse_timed("safe & X t"), regions, progress=False)
    assert float(res.value[0]) == 0.0 and bool((res.value[1:] > 0.9).all())


# -- the check, the app, the benchmark -----------------------------------------------------


def test_check_refutes_an_inflated_bound():
    n = 2
    system = _chain(n)
    grid = Grid([-10.0, -10.0], [10.0, 10.0], (30, 30))
    regions = _chain_regions(n)
    cert = synthesize(Problem(system, grid, CHAIN, regions), OpenLoop())[0]
    ctrl = cert.controller()
    thetas = system.theta_set.vertices
    ok = cert.check_closed_loop(ctrl, thetas, None, horizon=5, cells=20, trajectories=2000)
    assert ok["checks"] == 20 and ok["violations"] == 0
    res = cert.result
    # a bound that claims a quarter of the true failure probability (as one that dropped
    # three of Boole's four terms would)
    fake = OpenLoopResult(torch.where(res.value > 0, 1 - (1 - res.value) / 4, 0.0),
                          res.inputs, res.rows, res.initial_ok, res.steps, res.seconds)
    bad = open_loop_check(system, ctrl, fake, regions, cert.spec, thetas, cells=20,
                          trajectories=2000)
    assert bad["violations"] >= 5


@pytest.mark.slow
def test_chain_slice_shares_above_sreachtools():
    """The integrator chain (ARCH-COMP19 reading) on the (x1, x2) slice through 0 of the other
    coordinates, 200² cells: the share certified ≥ 0.8 is above SReachTools' 0.629 / 0.596 /
    0.587 / 0.586 (n = 2 … 5), and x0 = 0 is certified ≥ 0.9999."""
    published = {2: 0.629, 3: 0.596, 4: 0.587, 5: 0.586}
    for n, share in published.items():
        e = 1e-6
        grid = Grid([-10.0, -10.0] + [-e] * (n - 2), [10.0, 10.0] + [e] * (n - 2),
                    (200, 200) + (1,) * (n - 2))
        res = open_loop_bound(_chain(n), grid, parse_timed(CHAIN), _chain_regions(n),
                              progress=False)
        assert float((res.value >= 0.8).double().mean()) > share
        assert float(res.value[grid.locate(torch.zeros(1, n))]) >= 0.9999


def _bas4():
    """BAS 4-D as SReachTools poses it (ARCH-COMP20, ``buildingAutomationSystem4D.m``): the
    offset Q and the gain Σ_w = diag(0.0774, 0.0774, 0.3872, 0.3098) on N(0, I)."""
    A = np.array([[0.6682, 0.0, 0.02632, 0.0], [0.0, 0.6830, 0.0, 0.02096],
                  [1.0005, 0.0, -0.000499, 0.0], [0.0, 0.8004, 0.0, 0.1996]])
    q = [3.3378, 2.9272, 13.0207, 10.4166]
    return LinearParametricSystem(
        A=A, B=np.array([[0.1320], [0.1402], [0.0], [0.0]]), E=np.eye(4),
        C=np.eye(4)[:2], noise=GaussianNoise(np.diag([0.0774, 0.0774, 0.3872, 0.3098]) ** 2),
        theta_set=ParameterSet.box(q, q), theta0=q, input_lo=[15.0], input_hi=[22.0])


def test_bas4_slice_above_sreachtools():
    """BAS 4-D, ``G[<=6] safe`` from the slice x3 = x4 = 20 of the initial states, 100² cells
    over the safe (x1, x2): the largest certified bound is at least SReachTools' 0.9978 and the
    share certified ≥ 0.8 at least its 0.969 (both open loop, ARCH-COMP20); the best cell's
    bound is below Boole's sum at its corners under its own inputs, evaluated independently."""
    system, e = _bas4(), 1e-6
    grid = Grid([19.5, 19.5, 20 - e, 20 - e], [20.5, 20.5, 20 + e, 20 + e], (100, 100, 1, 1))
    regions = make_regions({"safe": {"lo": [19.5, 19.5], "hi": [20.5, 20.5]}}, 2)
    spec = parse_timed("G[<=6] safe")
    res = open_loop_bound(system, grid, spec, regions, progress=False)
    j = int(res.value.argmax())
    assert float(res.value[j]) >= 0.9978
    assert float((res.value >= 0.8).double().mean()) >= 0.969
    sub = np.unravel_index(j, grid.cells)
    lo = np.array([grid.edges(d)[sub[d]] for d in range(4)])
    hi = np.array([grid.edges(d)[sub[d] + 1] for d in range(4)])
    risk = _corner_risk(system, spec, regions, lo, hi, res.inputs[j].numpy())
    assert float(res.value[j]) <= 1.0 - risk + 1e-15


def test_a_noise_through_a_gain_with_a_noiseless_direction():
    """w = G v with G = (0.3, 0)ᵀ, v ~ N(0, 2): x2 has no noise (s = 0 for its rows), so each
    cell's x2-rows are decided by the mean alone. ``X a`` from cells of [−2, 2]², x2⁺ = x2 + θ,
    θ ∈ [−0.1, 0.1]: every bound is below the exact probability at the cell's corners × Θ's
    vertices, 0 where some corner leaves a's x2-band surely (or touches its edge: the cells are
    padded outward), positive where none comes near it; Σ is
    G V Gᵀ exactly (not the float product of the factor)."""
    from fractions import Fraction as F

    from ssr_torch import FullOrderPlant, NoiseGain

    noise = NoiseGain.of([[0.3], [0.0]], [[2.0]])
    assert noise.exact_cov() == [[F(0.3) * F(0.3) * 2, 0], [0, 0]]
    assert noise.exact_cov() != [[F(float(noise.chol[0, 0])) ** 2, 0], [0, 0]]  # not the float
    system = FullOrderPlant(A=np.eye(2), B=[[1.0], [0.0]], E=[[0.0], [1.0]], noise=noise,
                            theta_set=ParameterSet.box([-0.1], [0.1]), theta0=[0.0],
                            input_lo=[-0.5], input_hi=[0.5])
    grid = Grid([-2.0, -2.0], [2.0, 2.0], (8, 40))
    regions = make_regions({"a": {"lo": [-1.0, -1.0], "hi": [1.0, 1.0]}}, 2)
    res = open_loop_bound(system, grid, parse_timed("X a"), regions, progress=False)
    sig = 0.3 * math.sqrt(2.0)
    sub = np.array(np.unravel_index(np.arange(grid.n_cells), grid.cells)).T
    surely_in = surely_out = 0
    for j in range(grid.n_cells):
        x1 = grid.edges(0)[sub[j, 0]:sub[j, 0] + 2]
        x2 = grid.edges(1)[sub[j, 1]:sub[j, 1] + 2]
        u = float(res.inputs[j, 0, 0])
        exact = min((_phi((1 - a - u) / sig) - _phi((-1 - a - u) / sig))
                    * float(abs(b + t) <= 1.0) for a in x1 for b in x2 for t in (-0.1, 0.1))
        v = float(res.value[j])
        assert v <= exact + 1e-15, (j, v, exact)
        if max(abs(x2[0]), abs(x2[1])) + 0.1 > 1.0:
            assert v == 0.0
            surely_out += 1
        elif max(abs(x2[0]), abs(x2[1])) + 0.1 < 0.999 and max(abs(x1[0]), abs(x1[1])) < 1.5:
            assert v > 0.3
            surely_in += 1
    assert surely_in >= 50 and surely_out >= 50


def test_a_plant_of_a_reduced_run_keeps_its_covariance_and_tiny_gains_stay_finite():
    """Three defects an independent review found on the gain path: (1) a FullOrderPlant given a
    covariance Σ of eigenvalue ratio 1.5·10⁻¹² kept only its float Cholesky factor L, and
    L Lᵀ ≠ Σ over-claimed 0.99865033 where the exact probability is 0.99865005 (one row:
    Boole is exact); (2) a gain of 10⁻³¹⁰ overflowed z to −∞ and the rounding step made it
    NaN, reported as certified; (3) SSR on such a plant raised an AttributeError."""
    from ssr_torch import SSR, FullOrderPlant, NoiseGain

    mpmath = pytest.importorskip("mpmath")
    ang = 2.117240632933267
    R = np.array([[math.cos(ang), -math.sin(ang)], [math.sin(ang), math.cos(ang)]])
    cov = R @ np.diag([1.0, 1.5e-12]) @ R.T
    noise = GaussianNoise((cov + cov.T) / 2)
    v = R[:, 1]
    var = float(v @ noise.cov @ v)
    regions = make_regions({"a": {"H": [v.tolist()], "b": [3 * math.sqrt(var)]}}, 2)  # v·x ≤ 3σ
    kw = dict(A=np.zeros((2, 2)), B=np.zeros((2, 1)), E=np.zeros((2, 1)), noise=noise,
              theta_set=ParameterSet.box([0.0], [0.0]), theta0=[0.0], input_lo=[0.0],
              input_hi=[0.0])
    grid = Grid([-1.0, -1.0], [1.0, 1.0], (1, 1))
    mpmath.mp.dps = 40
    from fractions import Fraction as F

    vq = [F(x) for x in v]
    s2 = sum(vq[i] * F(noise.cov[i][j]) * vq[j] for i in range(2) for j in range(2))
    exact = mpmath.ncdf(mpmath.mpf(3 * math.sqrt(var)) / mpmath.sqrt(
        mpmath.mpf(s2.numerator) / s2.denominator))
    for plant in (LinearParametricSystem(**kw), FullOrderPlant(**kw)):
        value = float(open_loop_bound(plant, grid, parse_timed("X a"), regions,
                                      progress=False).value[0])
        assert mpmath.mpf(value) <= exact and value > 0.998
    tiny = FullOrderPlant(A=[[1.0]], B=[[1.0]], noise=NoiseGain.of([[1e-310]], [[1.0]]),
                          theta_set=ParameterSet.box([0.0], [0.0]), theta0=[0.0],
                          input_lo=[-0.1], input_hi=[0.1])
    line = make_regions({"a": {"lo": [-1.0], "hi": [1.0]}}, 1)
    val = open_loop_bound(tiny, Grid([-0.5], [0.5], (2,)), parse_timed("X a"), line,
                          progress=False).value
    assert torch.isfinite(val).all() and float(val.min()) > 0.999
    with pytest.raises(InputError, match="system.noise_gain"):
        synthesize(Problem(tiny, Grid([-0.5], [0.5], (4,)), "F a", line), SSR())


def test_refusals_name_the_field():
    regions = make_regions({"target": {"lo": [-0.5], "hi": [0.7]}}, 1)
    grid = Grid([-1.0], [1.0], (4,))
    uniform = LinearParametricSystem(A=[[0.9]], B=[[1.0]], noise=UniformNoise([0.2]),
                                     theta_set=ParameterSet.box([0.0], [0.0]), theta0=[0.0],
                                     input_lo=[-1.0], input_hi=[1.0])
    with pytest.raises(InputError) as err:
        synthesize(Problem(uniform, grid, "X target", regions), OpenLoop())
    assert err.value.field == "system.noise_radius"
    with pytest.raises(InputError) as err:
        synthesize(Problem(_line(), grid, "F[<=2] target", regions), OpenLoop())
    assert err.value.field == "spec.formula"
    from ssr_torch.options import OpenLoopOptions

    with pytest.raises(InputError) as err:
        OpenLoopOptions(ascent_steps=-1)
    assert err.value.field == "certificate.ascent_steps"


@pytest.mark.slow
def test_app_runs_and_validates(tmp_path):
    from ssr_torch.app.config import compose_config
    from ssr_torch.app.runner import run

    cfg = compose_config(["system=integrator3", "certificate=openloop",
                          "grid.cells=[60,60,1]", "grid.lo=[-10,-10,-1e-6]",
                          "grid.hi=[10,10,1e-6]", "validate.enabled=true",
                          "validate.trajectories=400", "tracking.enabled=false"])
    res = run(cfg, tmp_path / "run")
    assert res["method"] == "openloop" and res["certified"]
    assert res["validation"]["checks"] > 0 and res["validation"]["violations"] == 0
    assert res["satisfaction_at"][0]["value"] >= 0.9999
    arr = np.load(tmp_path / "run" / "arrays.npz")
    assert arr["inputs"].shape == (60 * 60, 5, 1)
    # ssr-validate recomputes the bound from the run's config and checks it again
    import json

    from omegaconf import OmegaConf

    from ssr_torch.app.validate import main as validate_main

    (tmp_path / "run" / ".hydra").mkdir()  # what hydra's app writes beside the results
    OmegaConf.save(cfg, tmp_path / "run" / ".hydra" / "config.yaml")
    with pytest.raises(SystemExit) as done:
        validate_main([str(tmp_path / "run"), "validate.trajectories=300"])
    assert done.value.code == 0
    again = json.loads((tmp_path / "run" / "result.json").read_text())["validation"]
    assert again["checks"] > 0 and again["violations"] == 0 and again["trajectories"] == 300


def test_anaesthesia_through_b_against_sreachtools(tmp_path):
    """``system=anaesthesia_input_noise`` (SReachTools' reading: the noise B v, v ~ N(0, 5),
    rank 1) runs end to end on 10·20·20 initial cells with its check: 0.9999 at (4, 5, 5) and
    more than SReachTools' 0.704 of the safe set ≥ 0.99, below the corner evaluation of
    Boole's sum with Σ = 5 B Bᵀ (numpy); the routes that grid the noise refuse the gain by name."""
    from ssr_torch import InputError
    from ssr_torch.app.builders import problem_from_config
    from ssr_torch.app.config import compose_config
    from ssr_torch.app.runner import run

    over = ["system=anaesthesia_input_noise", "grid.cells=[10,20,20]"]
    cfg = compose_config(over + ["validate.enabled=true", "validate.trajectories=300",
                                 "tracking.enabled=false"])
    res = run(cfg, tmp_path / "run")
    assert res["validation"]["checks"] > 0 and res["validation"]["violations"] == 0
    assert res["satisfaction_at"][0]["value"] >= 0.9999
    arr = np.load(tmp_path / "run" / "arrays.npz")
    sat = arr["satisfaction"].reshape(-1)
    assert (sat >= 0.99).mean() > 0.704
    system = problem_from_config(cfg).system
    B = np.array([[0.01883], [0.0002], [0.00001]])
    np.testing.assert_allclose(system.noise.cov, 5 * B @ B.T, rtol=1e-14)
    grid = problem_from_config(cfg).grid
    regions = make_regions({"safe": {"lo": [1.0, 0.0, 0.0], "hi": [6.0, 10.0, 10.0]}}, 3)
    spec = parse_timed("G[<=10] safe")
    for j in np.random.default_rng(0).choice(grid.n_cells, 25, replace=False):
        sub = np.unravel_index(j, grid.cells)
        lo = np.array([grid.edges(d)[sub[d]] for d in range(3)])
        hi = np.array([grid.edges(d)[sub[d] + 1] for d in range(3)])
        risk = _corner_risk(system, spec, regions, lo, hi, arr["inputs"][j])
        assert sat[j] <= max(0.0, 1.0 - risk) + 1e-12
    for method in ("ssr", "imdp", "best"):
        with pytest.raises(InputError, match="system.noise_gain"):
            problem_from_config(compose_config(over + [f"certificate={method}"]))


@pytest.mark.slow
def test_app_refuses_a_nonlinear_system_and_a_reduction(tmp_path):
    import subprocess
    import sys

    for args, field in ((["system=vanderpol", "certificate=openloop", "spec.formula='X[3] p2'"],
                         "system.kind"),
                        (["system=bas7", "certificate=openloop"], "certificate.method")):
        cli = "import sys; from ssr_torch.app.synth import main; sys.argv[0] = 'ssr-synth'; main()"
        out = subprocess.run([sys.executable, "-c", cli, *args,
                              f"hydra.run.dir={tmp_path / field}"], capture_output=True,
                             text=True, timeout=300)
        assert out.returncode != 0 and field in out.stderr and "Traceback" not in out.stderr
        assert not (tmp_path / field / "result.json").exists()


# -- found by review: inputs at the edges of the float range -------------------------------


def test_a_covariance_is_symmetric_to_its_own_scale_and_symmetrised():
    """[[1e-12, 1e-12], [0, 1e-12]] passed an absolute 1e-12 test; the bound read Σ's
    symmetric part while the simulation's Cholesky factor read one triangle (0.9986 certified
    where the plant gives 0.9831)."""
    with pytest.raises(InputError) as err:
        GaussianNoise([[1e-12, 1e-12], [0.0, 1e-12]])
    assert err.value.field == "system.noise_cov"
    g = GaussianNoise([[1.0, 1e-12], [0.0, 1e-11]])  # within 1e-12 of max|Σ|: symmetrised
    assert np.array_equal(g.cov, g.cov.T)
    assert np.allclose(g.chol @ g.chol.T, g.cov, rtol=1e-12, atol=0)


def test_sqrt_bounds_bracket_exactly_from_subnormal_to_huge():
    from fractions import Fraction

    from ssr_torch.rational import sqrt_bounds

    for q in (Fraction(0), Fraction(10) ** -640, Fraction(1, 3) * Fraction(10) ** -320,
              Fraction(2), Fraction(10) ** 400, Fraction(7, 10) ** 3):
        lo, hi = sqrt_bounds(q)  # an ulp-by-ulp search hung on the small ones
        assert Fraction(lo) ** 2 <= q and (hi == math.inf or Fraction(hi) ** 2 >= q)
        if 0 < q < 10 ** 300 and q > Fraction(10) ** -600:
            assert hi <= math.nextafter(math.nextafter(lo, math.inf), math.inf) or lo == 0


def test_a_plant_that_overflows_the_floats_is_refused_by_name():
    system = LinearParametricSystem(A=[[1e100]], B=[[1.0]], noise=GaussianNoise([[1.0]]),
                                    theta_set=ParameterSet.box([0.0], [0.0]), theta0=[0.0],
                                    input_lo=[-1.0], input_hi=[1.0])
    regions = make_regions({"a": {"lo": [-1.0], "hi": [1.0]}}, 1)
    with pytest.raises(InputError) as err:
        open_loop_bound(system, Grid([-1.0], [1.0], (2,)), parse_timed("X[4] a"), regions,
                        progress=False)
    assert err.value.field == "system.A"


def test_tiny_cells_at_large_coordinates_against_the_exact_edges():
    """Cells of 2·10⁻⁸ at 10⁶, σ = 10⁻⁸ (90 u·|x|): the bound of every cell is at most the exact
    worst case over the cell between its exact edges (mpmath), and not vacuous (a padding of
    10⁻¹² (|lo| + |hi|) = 2·10⁻⁶ per edge gave 0 everywhere; the float evaluation's own
    rounding bound, 5·10⁻⁹ here, is what remains)."""
    mpmath = pytest.importorskip("mpmath")
    from fractions import Fraction as F

    mpmath.mp.dps = 50
    sig = 1e-8
    system = LinearParametricSystem(A=[[1.0]], B=[[0.0]], noise=GaussianNoise([[sig ** 2]]),
                                    theta_set=ParameterSet.box([0.0], [0.0]), theta0=[0.0],
                                    input_lo=[0.0], input_hi=[0.0])
    lo, hi, n = 1e6, 1e6 + 8e-8, 4
    grid = Grid([lo], [hi], (n,))
    L, R = lo - 6e-8, hi + 6e-8
    regions = make_regions({"a": {"lo": [L], "hi": [R]}}, 1)
    res = open_loop_bound(system, grid, parse_timed("X a"), regions, progress=False)
    edges = grid.exact_edges(0)

    def mp(q):
        q = F(q)
        return mpmath.mpf(q.numerator) / q.denominator

    for j in range(n):
        worst = min(mpmath.ncdf((mp(R) - mp(e)) / sig) - mpmath.ncdf((mp(L) - mp(e)) / sig)
                    for e in (edges[j], edges[j + 1]))
        assert mpmath.mpf(float(res.value[j])) <= worst
        assert float(res.value[j]) > 0.9


def test_the_certificate_protocol_and_a_sweep_over_theta(tmp_path):
    """The protocol of tests/test_contract.py's item 1 for the open loop (its iteration items
    do not apply): a ssr_torch.Certificate whose map has the grid's shape and values in [0, 1],
    result.json's common keys matching the map, arrays.npz's map, each Θ of a sweep its own
    plant and a map no higher for a larger Θ; the saved controller's sequences."""
    from ssr_torch import Certificate

    from test_contract import COMMON_KEYS

    n = 2
    grid = Grid([-10.0, -10.0], [10.0, 10.0], (20, 20))
    sets = [ParameterSet.box([-r], [r]) for r in (0.0, 0.05)]
    problem = Problem(_chain(n), grid, CHAIN, _chain_regions(n), theta_sets=sets)
    certs = list(synthesize(problem, OpenLoop()))
    assert len(certs) == 2
    for cert, ts in zip(certs, sets):
        assert isinstance(cert, Certificate) and cert.plant.theta_set is ts
        sat = cert.satisfaction
        assert sat.shape == grid.cells and sat.min() >= 0 and sat.max() <= 1
        s = cert.summary()
        assert COMMON_KEYS <= set(s) and s["method"] == "openloop"
        assert s["satisfaction_max"] == float(sat.max())
        assert s["satisfaction_mean"] == pytest.approx(float(sat.mean()), rel=1e-12)
        np.testing.assert_array_equal(cert.arrays()["satisfaction"], sat)
        assert not cert.interrupted and cert.warnings() == []
    assert np.all(certs[1].satisfaction <= certs[0].satisfaction)
    assert certs[1].satisfaction.mean() < certs[0].satisfaction.mean()
    ctrl = certs[0].controller()
    ctrl.save_run(tmp_path)
    saved = np.load(tmp_path / "controller.npz")
    np.testing.assert_array_equal(saved["inputs"], certs[0].result.inputs.numpy())
    ctrl.reset(torch.tensor([[0.1, -0.2], [3.0, 4.0]], dtype=torch.float64))
    u0 = ctrl.step(None)
    cells = grid.locate(torch.tensor([[0.1, -0.2], [3.0, 4.0]], dtype=torch.float64))
    torch.testing.assert_close(u0, certs[0].result.inputs[cells, 0])


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
def test_open_loop_on_cuda_matches_the_cpu():
    """The descent and the bound on the GPU (float64): the same bound as on the CPU up to what
    the summation order changes in the descent's accepted steps (both sound); results on the
    CPU."""
    n = 3
    e = 1e-6
    grid = Grid([-10.0, -10.0, -e], [10.0, 10.0, e], (60, 60, 1))
    args = (_chain(n), grid, parse_timed(CHAIN), _chain_regions(n))
    cpu = open_loop_bound(*args, progress=False)
    cuda = open_loop_bound(*args, progress=False, device="cuda")
    assert cuda.value.device.type == "cpu" and cuda.inputs.device.type == "cpu"
    torch.testing.assert_close(cuda.value, cpu.value, rtol=0, atol=1e-6)
