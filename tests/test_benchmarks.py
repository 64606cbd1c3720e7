"""n-dimensional pipelines (issue 12 item 2) and the ARCH-COMP benchmark configs (item 3).

n = 1, 3, 4 on tiny grids with each backend: kernel expectations against a brute-force product
of Gaussian cell masses, the whole pipeline with its Monte Carlo check, Storm on a 3-D product;
then every benchmark config composes, runs in-process and is checked against an independent
computation (the published matrices rebuilt from their definitions, Monte Carlo closed loops).
"""

import json
import math
import re

import numpy as np
import pytest
import torch
from scipy.stats import norm

from ssr_torch import Grid, formula_to_dfa, make_kernel, parse, robust_value_iteration
from ssr_torch.pipeline import SolverOptions, build_abstraction, synthesize
from ssr_torch.refinement import Controller, monte_carlo_check
from ssr_torch.spec import Box, ap_status, letter_masks, make_regions, successor_masks
from ssr_torch.systems import GaussianNoise, LinearParametricSystem, ParameterSet
from ssr_torch.certificates import SsrCertificate
from ssr_torch.app.validate import horizon_bound

DIMS = [1, 3, 4]


def brute_force_kernel(grid: Grid, means: np.ndarray, sigma: np.ndarray) -> np.ndarray:
    """P[u, n, j] = ∏_a (Φ((e⁺_{j_a} − μ_a)/σ_a) − Φ((e⁻_{j_a} − μ_a)/σ_a)) with scipy, [U, N, N]."""
    U, N, d = means.shape
    P = np.ones((U, N, N))
    idx = np.stack(np.unravel_index(np.arange(N), grid.cells), -1)  # [N, d] (C order, as Grid)
    for a in range(d):
        e = grid.edges(a)
        lo, hi = e[idx[:, a]], e[idx[:, a] + 1]  # [N] edges of the target cell j
        mu = means[..., a][..., None]  # [U, N, 1]
        P *= norm.cdf((hi - mu) / sigma[a]) - norm.cdf((lo - mu) / sigma[a])
    return P


@pytest.mark.parametrize("n", DIMS)
@pytest.mark.parametrize("backend, snap", [("exact", 1), ("dense", 1), ("conv", 1), ("conv", 2)])
def test_kernel_expectation_in_n_dimensions(n, backend, snap):
    """E[V(x̃⁺)] of every backend against the brute-force kernel (conv: at its snapped means)."""
    from ssr_torch.kernels.conv import snap_means

    cells = {1: (7,), 3: (6, 5, 4), 4: (5, 4, 4, 3)}[n]
    g = Grid([-2.0] * n, [2.0] * n, cells)
    rng = np.random.default_rng(n)
    x = g.centres()
    A = np.diag(rng.uniform(0.3, 0.9, n))
    shift = torch.as_tensor(rng.uniform(-1.5, 1.5, (2, 1, n)))  # 2 inputs, some mass leaves
    means = (x @ torch.as_tensor(A).T)[None] + shift
    sigma = rng.uniform(0.3, 0.8, n)
    k = make_kernel(backend, g, means, sigma, **({"snap": snap} if backend == "conv" else {}))
    mu = means.numpy() if backend != "conv" else snap_means(g, means, snap)[0].numpy()
    P = brute_force_kernel(g, mu, sigma)
    V = torch.as_tensor(rng.random((3, g.n_cells)))
    ours = k.expect(V).numpy()  # [3, U, N]
    ref = np.einsum("unj,lj->lun", P, V.numpy())
    # windows drop at most window_mass per row (sound: ours ≤ ref); rounding within the margin
    assert np.all(ours <= ref + k.rounding_margin)
    assert np.abs(ours - ref).max() < 1e-8


def toy(n: int, theta_radius: float = 0.05):
    """x⁺ = 0.2x + 0.5·u·e1 + θ + w, w ~ N(0, I), on [−3, 3]ⁿ; goal [−1, 3] × [−2.5, 2.5]ⁿ⁻¹
    (reached with u pushing x1 up: the bound is neither 0 nor 1 outside the goal)."""
    system = LinearParametricSystem(
        A=0.2 * np.eye(n), B=0.5 * np.eye(n)[:, :1], noise=GaussianNoise(np.eye(n)),
        theta_set=ParameterSet.box([-theta_radius] * n, [theta_radius] * n), theta0=[0.0] * n,
        input_lo=[-1.0], input_hi=[1.0])
    regions = make_regions({"safe": {"lo": [-3.0] * n, "hi": [3.0] * n},
                            "goal": {"lo": [-1.0] + [-2.5] * (n - 1), "hi": [3.0] + [2.5] * (n - 1)}},
                           n)
    return system, regions


@pytest.mark.slow
@pytest.mark.parametrize("n", DIMS)
@pytest.mark.parametrize("backend", ["exact", "conv", "dense"])
def test_pipeline_and_monte_carlo_check_in_n_dimensions(n, backend):
    """Grid, kernel, ε-labels, bounds, controller and the Monte Carlo check for n = 1, 3, 4."""
    system, regions = toy(n)
    # conv pays the snapping error r_s: finer cells (and s = 2 where it is cheap; at n = 4 the
    # s^n phases of the padded grid make s = 2 cost ~25 s)
    cells = (6,) * n if backend != "conv" else (12,) * n if n < 4 else (10,) * n
    grid = Grid([-3.0] * n, [3.0] * n, cells)
    solver = SolverOptions(backend=backend, snap=2 if backend == "conv" and n < 4 else 1)
    ab = build_abstraction(system, grid, "safe U goal", regions, inputs_per_axis=3,
                           solver=solver)
    sol = synthesize(ab, solver).solution
    sat = sol.satisfaction[0].double().numpy()
    assert sat.shape == (grid.n_cells,)
    # not a trivial map: cells outside the goal (bound < 1) with a positive bound
    assert np.sum((sat > 0.05) & (sat < 1.0)) >= 2
    assert np.all((sat >= 0) & (sat <= 1))
    ctrl = Controller.from_abstraction(ab, sol, "safe U goal", regions)
    H = 10
    bound = horizon_bound(SsrCertificate(ab), ctrl, H)
    thetas = system.theta_set.vertices[:3]
    rep = monte_carlo_check(system, ctrl, bound, thetas, horizon=H, cells=6, trajectories=200,
                            seed=n)
    assert len(rep["cells"]) >= 2 and rep["checks"] == len(thetas) * len(rep["cells"])
    assert rep["violations"] == 0


@pytest.mark.parametrize("n", [3, 4])
def test_exact_and_dense_agree_in_n_dimensions(n):
    """Two independent kernel codes (windowed per-axis factors vs the full matrix) give the
    same certified map."""
    system, regions = toy(n)
    grid = Grid([-3.0] * n, [3.0] * n, (6,) * n)
    maps = []
    for backend in ("exact", "dense"):
        solver = SolverOptions(backend=backend)
        ab = build_abstraction(system, grid, "safe U goal", regions, solver=solver)
        maps.append(synthesize(ab, solver).solution.satisfaction[0].double().numpy())
    assert maps[0].max() > 0.5
    assert np.abs(maps[0] - maps[1]).max() < 1e-7


def test_storm_agrees_on_a_3d_product(tmp_path):
    """Storm's Pmax on the exported 3-D product MDP equals our δ = 0 iteration (exact labels)."""
    stormpy = pytest.importorskip("stormpy")
    from ssr_torch.storm import export_drn, kernel_triplets

    g = Grid([-2.0] * 3, [2.0] * 3, (4, 4, 4))  # edges at integers: ε = 0 labels are exact
    U = torch.tensor([[-1.0], [0.0], [1.0]], dtype=torch.float64)
    x = g.centres()
    means = 0.8 * x[None] + 0.6 * U[:, None, :] * torch.tensor([1.0, 0.0, -1.0])
    k = make_kernel("exact", g, means, [0.6, 0.5, 0.7])
    regions = {"p1": Box((0.0, -2.0, -2.0), (2.0, 0.0, 2.0)),
               "p2": Box((-2.0, 0.0, -2.0), (0.0, 2.0, 0.0))}
    aps = ["p1", "p2"]
    dfa = formula_to_dfa(parse("!p2 U p1"), aps)
    succ = successor_masks(dfa, letter_masks(ap_status(x, 0.0, regions, aps)))
    assert bool(torch.all(succ.sum(dim=1) == 1))
    res = robust_value_iteration(k, succ, torch.tensor(dfa.accepting), torch.tensor(0.0),
                                 initial=dfa.initial, sink=dfa.sink, tol=1e-13, max_iter=100_000)
    active = export_drn(tmp_path / "p.drn", kernel_triplets(k), k.n_inputs, k.n_cells, succ,
                        dfa.accepting, dfa.sink)
    model = stormpy.build_model_from_drn(str(tmp_path / "p.drn"))
    prop = stormpy.parse_properties('Pmax=? [F "goal"]')[0]
    env = stormpy.Environment()
    env.solver().min_max().method = stormpy.developer._core.MinMaxMethod.POLICY_ITERATION
    storm = np.array(stormpy.model_checking(model, prop, environment=env,
                                            only_initial_states=False).get_value_vector())
    ours = res.value[0, torch.as_tensor(active)].reshape(-1).numpy()
    assert ours.max() > 0.2
    assert np.abs(storm[: len(active) * g.n_cells] - ours).max() < 1e-6


# --- ARCH-COMP benchmark configs (issue 12 item 3) ------------------------------------------

def _compose(overrides):
    from ssr_torch.app.config import compose_config

    return compose_config(overrides)


def _run(tmp_path, overrides):
    from ssr_torch.app.runner import run

    cfg = _compose(overrides)
    summary = run(cfg, tmp_path / "run")
    return cfg, summary, json.loads((tmp_path / "run" / "result.json").read_text())


@pytest.mark.parametrize("n", [2, 3, 4, 5])
def test_integrator_chain_config_is_the_discretised_chain(n):
    """A and B of integrator{n}.yaml are the exact sampling (τ = 0.1) of ẋ_i = x_{i+1},
    ẋ_n = u: expm of the augmented matrix, computed independently with scipy."""
    from scipy.linalg import expm

    from ssr_torch.app.builders import system_from_config

    cfg = _compose([f"system=integrator{n}"])
    system = system_from_config(cfg)
    M = np.zeros((n + 1, n + 1))
    M[np.arange(n), np.arange(1, n + 1)] = 1.0  # shift: ẋ_i = x_{i+1}, ẋ_n = u
    Phi = expm(0.1 * M)
    np.testing.assert_allclose(system.A, Phi[:n, :n], rtol=0, atol=1e-15)
    np.testing.assert_allclose(system.B, Phi[:n, n:], rtol=0, atol=1e-15)
    np.testing.assert_array_equal(system.noise.sigma, np.full(n, 0.1))  # covariance 0.01 I
    assert system.theta_set.vertices.tolist() == [[0.0]]
    assert cfg.grid.cells and len(cfg.grid.cells) == n


@pytest.mark.parametrize("n, cells, sigma, eps2, formula", [
    (2, [40, 40], 1.0, 0.36, None),
    (3, [14, 14, 14], 1.0, 1.3, "G[<=1] safe & X[1] target"),
    (4, [7, 7, 7, 7], 2.0, 3.0, "X[1] target"),
])
def test_integrator_chain_runs_and_its_bound_holds_in_closed_loop(tmp_path, n, cells, sigma,
                                                                  eps2, formula):
    """The chain on a coarse grid, run by the runner end to end (figures of the central slice,
    n-D tensors in run.rrd). The published σ = 0.1 gives a zero map on any coarse grid (δ2 ≈ 1
    per step), so σ is raised (and for n = 3, 4 the horizon shortened) until the coarse bound is
    positive; then the refined controller's closed loops bound it from above (Monte Carlo,
    Clopper–Pearson, 0 violations)."""
    cov = (sigma ** 2 * np.eye(n)).tolist()
    extra = [] if formula is None else [f"spec.formula='{formula}'"]
    cfg, summary, res = _run(tmp_path, [  # the configs' default is the IMDP: SSR asked for
        f"system=integrator{n}", "certificate=ssr", f"grid.cells={cells}",
        f"system.noise_cov={cov}",
        f"abstraction.eps2={eps2}", "solver.backend=exact", "run.limits=false",
        "validate.enabled=true", "validate.horizon=5", "validate.cells=6",
        "validate.trajectories=300", "validate.random_thetas=0"] + extra)
    assert res["satisfaction_max"] > 0.05, res["satisfaction_max"]
    assert res["validation"]["violations"] == 0 and res["validation"]["checks"] > 0
    sat = np.load(tmp_path / "run" / "arrays.npz")["satisfaction"]
    assert sat.shape == tuple(cells)
    assert (tmp_path / "run" / "satisfaction.png").stat().st_size > 1000
    from rerun.chunk import RrdReader

    chunks = {str(c.entity_path): c for c in RrdReader(str(tmp_path / "run" / "run.rrd")).stream()}
    t = chunks["/satisfaction/raw"].to_record_batch().column("Tensor:data").to_pylist()[0][0]
    assert list(t["shape"]) == cells and list(t["names"]) == [f"x{d + 1}" for d in range(n)]


def test_integrator_chain_bound_is_bracketed_by_independent_limits():
    """n = 2, Θ = {θ0}, σ = 1, 40²: the certified value near x0 = 0 lies (a) below a closed-form
    bound for every controller: |u| ≤ 1 moves x2 by ≤ 0.5 in 5 steps, so P ≤ P(|x2_5| ≤ 8.5)
    with x2_5 − x2_0 ~ N(0, 5) centred (the centred normal maximises a symmetric interval);
    (b) between the δ = 0 value of the same abstraction and that value minus 5δ (each of the
    5 steps costs at most δ)."""
    from ssr_torch.app.builders import abstraction_from_config
    from ssr_torch.pipeline import synthesize as synth

    cfg = _compose(["system=integrator2", "certificate=ssr", "grid.cells=[40,40]",
                    "system.noise_cov=[[1,0],[0,1]]",
                    "abstraction.eps2=0.36", "solver.backend=exact", "run.limits=false"])
    system, ab, regions = abstraction_from_config(cfg)
    centre = (slice(19, 21), slice(19, 21))  # the 4 cells around x0 = 0
    sol = synth(ab, SolverOptions(backend="exact")).solution
    s0 = sol.satisfaction[0].reshape(40, 40)[centre].numpy()
    assert s0.min() > 0.05 and s0.max() <= 2 * norm.cdf(8.5 / math.sqrt(5.0)) - 1
    d0 = dataclasses_replace_delta(ab, 0.0)
    s_d0 = synth(d0, SolverOptions(backend="exact")).solution.satisfaction[0] \
        .reshape(40, 40)[centre].numpy()
    delta = float(ab.delta.max())
    assert delta > 0.05  # the published-chain regime: δ2 > 0 since κ = ‖A‖ > 1
    assert np.all(s0 <= s_d0 + 1e-9) and np.all(s0 >= s_d0 - 5 * delta - 1e-9)


def dataclasses_replace_delta(ab, value: float):
    import dataclasses

    return dataclasses.replace(ab, delta=torch.full_like(ab.delta, value))


def test_bas_config_is_the_published_model():
    """Noise covariance Σ_w² (Σ_w a gain), Q as θ0, output (x1, x2), and a grid for x3, x4
    that holds their one-step means from the safe set with ≥ 3.5σ to spare."""
    from ssr_torch.app.builders import system_from_config

    cfg = _compose(["system=bas4"])
    s = system_from_config(cfg)
    gains = np.array([0.0774, 0.0774, 0.3872, 0.3098])
    np.testing.assert_allclose(s.noise.sigma, gains, rtol=1e-12)
    np.testing.assert_allclose(s.theta0, [3.3378, 2.9272, 13.0207, 10.4166])
    np.testing.assert_array_equal(s.C, np.eye(4)[:2])
    lo, hi = np.array(cfg.grid.lo), np.array(cfg.grid.hi)
    corners = np.array(np.meshgrid(*[[lo[a], hi[a]] for a in range(4)], indexing="ij"))
    corners = corners.reshape(4, -1).T
    corners[:, :2] = np.clip(corners[:, :2], 19.5, 20.5)  # safe zone temperatures
    means = [corners @ s.A.T + u * s.B[:, 0] + s.theta0 for u in (15.0, 22.0)]
    m = np.concatenate(means)
    assert np.all(m[:, 2:] - 3.5 * gains[2:] >= lo[2:])
    assert np.all(m[:, 2:] + 3.5 * gains[2:] <= hi[2:])


def test_bas_runs_and_its_parametric_delta1_is_the_closed_form(tmp_path):
    """BAS 4-D end to end on a coarse grid (figures of the central slice, 4-D tensors), and the
    parametric version's δ1 = 1 − 2Φ(−½‖L⁻¹(0.1, 0.1, 0, 0)‖) (Thm 3), computed here."""
    cfg, summary, res = _run(tmp_path, ["system=bas4", "grid.cells=[8,8,4,4]",
                                        "system.theta_radius=[0.1,0.1,0,0]",
                                        "run.limits=false"])
    w = np.linalg.norm([0.1 / 0.0774, 0.1 / 0.0774])
    assert res["delta1"] == pytest.approx(1 - 2 * norm.cdf(-w / 2), rel=1e-9)
    assert res["grid_cells"] == [8, 8, 4, 4] and 0 <= res["satisfaction_max"] <= 1
    assert (tmp_path / "run" / "satisfaction.png").stat().st_size > 1000


def test_anaesthesia_model_is_the_published_matrices_and_certified(tmp_path):
    """The registered model equals A x + θ B u (numpy, published matrices) at random points;
    the parametric run (θ ∈ [0.8, 1.2]) is certified with δ1 at least the exact
    sup over u ∈ [0, 7] of tv(‖L⁻¹(θ − 1) B u‖) = tv(0.2 · 7 ‖B‖ / σ), and at most 2 % above."""
    from ssr_torch.models import get_model

    A = np.array([[0.8192, 0.03412, 0.01265], [0.01646, 0.9822, 0.0001],
                  [0.0009, 0.00002, 0.9989]])
    B = np.array([0.01883, 0.0002, 0.00001])
    f = get_model("anaesthesia").fn
    rng = np.random.default_rng(0)
    x, u, th = rng.uniform(0, 10, (50, 3)), rng.uniform(0, 7, (50, 1)), rng.uniform(0.8, 1.2, (50, 1))
    got = f(torch.as_tensor(x), torch.as_tensor(u), torch.as_tensor(th)).numpy()
    np.testing.assert_allclose(got, x @ A.T + th * u * B, rtol=0, atol=1e-12)
    cfg, summary, res = _run(tmp_path, ["system=anaesthesia", "certificate=ssr",
                                        "grid.cells=[10,10,10]",
                                        "abstraction.eps2=4.0", "system.theta_radius=0.2",
                                        "run.limits=false"])
    exact = 2 * norm.cdf(0.5 * 0.2 * 7 * np.linalg.norm(B) / math.sqrt(1e-3)) - 1
    # (1e-12: the reference itself is computed in float64)
    assert res["certified"] and exact * (1 - 1e-12) <= res["delta1"] <= 1.02 * exact


# --- SSR vs IMDP side by side (issue 14 item 4) ----------------------------------------------

@pytest.mark.slow
def test_compare_methods_best_of_is_the_pointwise_max_and_failures_are_kept(tmp_path):
    """experiments/compare_methods.py at a tiny size, in-process: the best-of mean and shares
    recomputed from the saved maps (pointwise max; every cell counted once), each map sound-
    looking (in [0, 1], S = 1 somewhere), a larger Θ never raises a bound (pointwise: the
    same kernel with a larger δ1 / wider intervals; the iterates are monotone in both), and a
    bad Θ scale kept as a failed row naming its field instead of silently dropped."""
    cm = _experiment("compare_methods")
    out = tmp_path / "cmp"
    # ε2 = 1 (δ2 > 0) so that the SSR map is not 0 on a 24² grid; 40 sweeps cap the IMDP's
    # slow convergence on a coarse grid (a stopped iterate is still a lower bound)
    cm.main(["--cases", "linear", "--cells", "24", "--theta-scales", "1", "2", "-1",
             "--methods", "ssr_direct", "imdp", "--set", "abstraction.eps2=1.0",
             "--max-iter", "40", "--in-process", "--out", str(out), "--threads", "1"])
    rep = json.loads((out / "compare_methods.json").read_text())
    ok = {(r["theta_scale"], r["method"]): r for r in rep["rows"] if "failed" not in r}
    bad = [r for r in rep["rows"] if "failed" in r]
    assert set(ok) == {(1.0, "ssr_direct"), (1.0, "imdp"), (2.0, "ssr_direct"), (2.0, "imdp")}
    assert len(bad) == 2 and all("system.theta_radius" in r["failed"] for r in bad)
    maps = {k: np.load(out / r["map"]) for k, r in ok.items()}
    for k, m in maps.items():
        assert m.shape == (24, 24) and m.min() >= 0 and m.max() == pytest.approx(1.0)
        assert ok[k]["s_mean"] == pytest.approx(m.mean(), rel=1e-12)
    for scale in (1.0, 2.0):
        g = next(g for g in rep["groups"] if g["theta_scale"] == scale)
        s, i = maps[scale, "ssr_direct"], maps[scale, "imdp"]
        best = np.maximum(s, i)
        assert g["best_mean"] == pytest.approx(best.mean(), rel=1e-12)
        assert g["best_mean"] >= max(s.mean(), i.mean())
        assert g["share_imdp_highest"] == pytest.approx((i > s).mean())
        assert g["share_ssr_direct_highest"] == pytest.approx((s > i).mean())
        assert g["share_equal"] == pytest.approx((s == i).mean())
    for method in ("ssr_direct", "imdp"):
        assert np.all(maps[2.0, method] <= maps[1.0, method] + 1e-12)
        assert maps[2.0, method].mean() < maps[1.0, method].mean()
    assert (out / "compare_linear.png").stat().st_size > 5000


@pytest.mark.slow
def test_compare_methods_mean_lattice_is_the_same_step_on_every_grid(tmp_path):
    """--imdp-mean-lattice STEP gives the IMDP rows certificate.mean_quantum = STEP / cell
    width (Van der Pol, [−3, 3]²: 0.03 is 1, 2, 3 cells at 200², 400², 600²), recorded in the
    row; the SSR rows do not get it."""
    cm = _experiment("compare_methods")
    for cells, q in ((200, 1.0), (400, 2.0), (600, 3.0)):
        assert cm.mean_quantum("vanderpol", cells, 0.03) == pytest.approx([q, q], rel=1e-12)
    out = tmp_path / "cmp"
    cm.main(["--cases", "vanderpol", "--cells", "20", "--theta-scales", "1", "--methods",
             "ssr_direct", "imdp", "--imdp-mean-lattice", "0.6", "--max-iter", "20",
             "--set", "abstraction.eps2=1.0", "--in-process", "--out", str(out),
             "--threads", "1"])
    rows = {r["method"]: r for r in json.loads((out / "compare_methods.json").read_text())["rows"]}
    assert rows["imdp"]["imdp_mean_quantum"] == pytest.approx([2.0, 2.0])
    assert "certificate.mean_quantum=[2.0, 2.0]" in rows["imdp"]["overrides"]
    assert not any("imdp_mean_quantum" in o for o in rows["ssr_direct"]["overrides"])


def test_the_slice_metrics_take_both_cells_on_an_edge(tmp_path):
    """``experiments/arch_comp.py``'s slice metrics (the share of the (x1, x2) slice certified
    ≥ 0.8 and its largest bound) against a hand count: the chain's slice through 0 of x3 (0 an
    edge of x3's cells on 4 cells, so both neighbours hold it and the smaller bound counts; on 5
    cells one cell holds it) and BAS 4-D's at x3 = x4 = 20 (an edge of both axes on 4 cells)."""
    mod = _experiment("arch_comp")
    rng = np.random.default_rng(0)
    # [−0.3, 0.7] in 10 cells: in floats (0 + 0.3)/0.1 is 2.9999999999999996, but the exact
    # edge 3 lies at −5.6·10⁻¹⁸, so 0 is inside cell 3 alone (as Grid.locate has it)
    for n3, holds, box in ((4, [1, 2], []), (5, [2], []),
                           (10, [3], ["grid.lo=[-10,-10,-0.3]", "grid.hi=[10,10,0.7]"])):
        cfg = _compose(["system=integrator3", f"grid.cells=[6,6,{n3}]"] + box)
        sat = rng.uniform(0.6, 1.0, (6, 6, n3))
        np.savez(tmp_path / "arrays.npz", satisfaction=sat.reshape(-1))
        on = sat[:, :, holds].min(axis=2)
        share, top = mod.slice_metrics(tmp_path, cfg, (0.0,))
        assert share == pytest.approx(float((on >= 0.8).mean()), abs=1e-15)
        assert top == on.max()
        if len(holds) == 2:  # one neighbour alone is a different (too kind) count
            assert share != pytest.approx(float((sat[:, :, 2] >= 0.8).mean()), abs=1e-9)
    # BAS 4-D: x1, x2 over [19, 21] in 8 cells (the outer quarter on each side outside the
    # safe [19.5, 20.5]: not counted), x3, x4 over [19, 21] in 4 cells (20 an edge: cells 1, 2)
    cfg = _compose(["system=bas4", "grid.cells=[8,8,4,4]", "grid.lo=[19,19,19,19]",
                    "grid.hi=[21,21,21,21]"])
    sat = rng.uniform(0.6, 1.0, (8, 8, 4, 4))
    np.savez(tmp_path / "arrays.npz", satisfaction=sat.reshape(-1))
    on = sat[2:6, 2:6][:, :, 1:3, 1:3].min(axis=(2, 3))
    share, top = mod.slice_metrics(tmp_path, cfg, (20.0, 20.0))
    assert share == pytest.approx(float((on >= 0.8).mean()), abs=1e-15)
    assert top == on.max()
    with pytest.raises(ValueError, match="does not hold 33"):
        mod.slice_metrics(tmp_path, cfg, (20.0, 33.0))
    # the share of the safe set (anaesthesia through B, SReachTools' volume ratio): x1 over
    # [0, 7] in 7 cells, the first and last centres (0.5, 6.5) outside the safe [1, 6]
    cfg = _compose(["system=anaesthesia_input_noise", "grid.cells=[7,4,4]",
                    "grid.lo=[0,0,0]", "grid.hi=[7,10,10]"])
    sat = rng.uniform(0.97, 1.0, (7, 4, 4))
    np.savez(tmp_path / "arrays.npz", satisfaction=sat.reshape(-1))
    share, top = mod.set_metrics(tmp_path, cfg, 0.99)
    assert share == pytest.approx(float((sat[1:6] >= 0.99).mean()), abs=1e-15)
    assert top == sat[1:6].max()


# --- the 2025 scripts' rows (issue 24): patrol robot, package delivery, Van der Pol ---------

def test_patrol_robot_model_is_the_published_map_and_bounded_over_input_boxes():
    """The registered ``patrol_robot`` equals x + θ u1 (cos u2, sin u2) (numpy) at random
    points, its declared (f0, G) rebuild it, and its interval evaluation over random boxes of
    x, u and θ holds every sampled point of them (the input enters through cos/sin: the IMDP's
    mean boxes and SSR's δ1 rest on this enclosure)."""
    from ssr_torch import intervals as I
    from ssr_torch.models import get_model

    spec = get_model("patrol_robot")
    assert (spec.state_dim, spec.input_dim, spec.param_dim) == (2, 2, 1)
    rng = np.random.default_rng(1)
    x, u = rng.uniform(-10, 10, (200, 2)), rng.uniform(-1, 1, (200, 2))
    th = rng.uniform(9, 11, (200, 1))
    want = x + th * u[:, :1] * np.stack([np.cos(u[:, 1]), np.sin(u[:, 1])], -1)
    X, U, T = (torch.as_tensor(a) for a in (x, u, th))
    np.testing.assert_allclose(spec.fn(X, U, T).numpy(), want, rtol=0, atol=1e-12)
    f0, G = spec.theta_linear
    np.testing.assert_allclose((f0(X, U) + (G(X, U) @ T[..., None])[..., 0]).numpy(), want,
                               rtol=0, atol=1e-12)
    lo = [rng.uniform(a, b - w, (50, k)) for a, b, w, k in ((-10, 10, 2, 2), (-1, 1, 0.5, 2),
                                                           (9, 11, 0.5, 1))]
    wid = [rng.uniform(0, w, (50, k)) for w, k in ((2, 2), (0.5, 2), (0.5, 1))]
    box = I.bound(spec.fn, *[(torch.as_tensor(a), torch.as_tensor(a + w))
                             for a, w in zip(lo, wid)])
    for _ in range(20):
        s = [a + w * rng.uniform(0, 1, a.shape) for a, w in zip(lo, wid)]
        y = spec.fn(*(torch.as_tensor(v) for v in s))
        assert bool(((box.lo <= y) & (y <= box.hi)).all())


def test_package_delivery_and_robot_configs_are_the_archcomp_definitions():
    """The configs rebuild ArchComp's definitions: package delivery's A, B, variance 0.2 and
    regions with the pick-up-and-deliver DFA (3 states, accepting only after p1 then p3 without
    p2 between); the robot's variance 0.75, θ = 10, target and avoid; the ArchComp Van der
    Pol's variance 0.2 and a U b."""
    from ssr_torch.app.builders import system_from_config

    cfg = _compose(["system=package_delivery"])
    s = system_from_config(cfg)
    np.testing.assert_array_equal(s.A, np.diag([0.9, 0.8]))
    np.testing.assert_array_equal(s.B, 1.4 * np.eye(2))
    np.testing.assert_allclose(s.noise.cov, 0.2 * np.eye(2), rtol=0, atol=0)
    dfa = formula_to_dfa(parse(cfg.spec.formula))
    assert dfa.n_states == 3
    aps = list(dfa.aps)

    def run(word):
        q = dfa.initial
        for letter in word:
            q = dfa.delta[q][sum(1 << aps.index(a) for a in letter)]
        return dfa.accepting[q]

    assert run([{"p1"}, set(), {"p3"}]) and not run([{"p3"}]) and not run([{"p1"}, {"p2"}, {"p3"}])
    assert run([{"p1"}, {"p2"}, {"p1"}, {"p3"}])
    reg = cfg.spec.regions
    assert list(reg.p3.lo) == [-4.0, -4.0] and list(reg.p3.hi) == [-2.0, -3.0]
    r = system_from_config(_compose(["system=patrol_robot"]))
    np.testing.assert_allclose(r.noise.cov, 0.75 * np.eye(2), rtol=0, atol=0)
    assert r.theta0.tolist() == [10.0]
    v = _compose(["system=vanderpol_arch"])
    assert v.spec.formula == "a U b" and list(v.spec.regions.b.lo) == [-1.2, -2.9]
    np.testing.assert_allclose(system_from_config(v).noise.cov, 0.2 * np.eye(2), rtol=0, atol=0)


@pytest.mark.parametrize("config, overrides", [
    # 4 s: the slow tier (the fast one stays under 90 s)
    pytest.param("patrol_robot", ["grid.cells=[20,20]", "grid.inputs_per_axis=5",
                                  "system.theta_radius=1"], marks=pytest.mark.slow),
    # 24 s (≈ 5000 sweeps of the cyclic F(p1 ∧ (¬p2 U p3))): the slow tier
    pytest.param("package_delivery", ["grid.cells=[24,24]", "system.theta_radius=0.05"],
                 marks=pytest.mark.slow),
])
def test_archcomp_2025_rows_certify_and_their_bounds_hold_in_closed_loop(tmp_path, config,
                                                                          overrides):
    """The IMDP route on coarse grids of the robot (the input through cos/sin, Θ = [9, 11]) and
    of package delivery (a drift in [−0.05, 0.05]²): a positive bound, and the refined
    controller's closed loops from the cells, at Θ's vertices, bound it from above (Monte
    Carlo, Clopper–Pearson, 0 violations)."""
    cfg, summary, res = _run(tmp_path, [f"system={config}", "run.limits=false",
                                        "validate.enabled=true", "validate.horizon=12",
                                        "validate.cells=8", "validate.trajectories=300",
                                        "validate.random_thetas=0"] + overrides)
    assert res["satisfaction_max"] > 0.5, res["satisfaction_max"]
    assert res["validation"]["violations"] == 0 and res["validation"]["checks"] > 0


def _experiment(name):
    import importlib.util
    import sys
    from pathlib import Path

    folder = Path(__file__).resolve().parents[1] / "experiments"
    sys.path.insert(0, str(folder))
    try:
        spec = importlib.util.spec_from_file_location(f"{name}_under_test", folder / f"{name}.py")
        mod = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(mod)
    finally:
        sys.path.remove(str(folder))
    return mod


@pytest.mark.slow  # 3–5 s: the fast tier's budget (90 s)
def test_a_row_past_its_time_limit_is_asked_to_stop_and_keeps_what_it_wrote(tmp_path):
    """``harness.run_worker`` (issue 24 item 2): past ``timeout`` a worker gets SIGTERM; one
    that answers with its row keeps it (``timed_out``), one that dies says so, one that ignores
    the signal is killed after ``grace``; without a grace it is killed at once."""
    harness = _experiment("harness")
    fake = tmp_path / "fake.py"
    fake.write_text(
        "import json, signal, sys, time\n"
        "mode = json.loads(sys.argv[2])\n"
        "if mode == 'ignore':\n    signal.signal(signal.SIGTERM, signal.SIG_IGN)\n"
        "if mode == 'row':\n"
        "    def stop(*_):\n        print('ROW ' + json.dumps({'value': 0.5})); sys.exit(0)\n"
        "    signal.signal(signal.SIGTERM, stop)\n"
        "if mode == 'now':\n    print('ROW ' + json.dumps({'value': 1.0})); sys.exit(0)\n"
        "time.sleep(60)\n")
    assert harness.run_worker(fake, "--w", "now", timeout=30, grace=5)["value"] == 1.0
    row = harness.run_worker(fake, "--w", "row", timeout=1, grace=10)
    assert row["value"] == 0.5 and row["timed_out"] is True
    died = harness.run_worker(fake, "--w", "die", timeout=1, grace=10)
    assert "stopped without a result" in died["failed"] and died["wall_s"] < 8
    ignored = harness.run_worker(fake, "--w", "ignore", timeout=1, grace=1)
    assert "did not stop within 1 s more" in ignored["failed"] and ignored["wall_s"] < 8
    assert harness.run_worker(fake, "--w", "row", timeout=1)["failed"] == "timed out after 1 s"


def test_the_arch_comp_rows_carry_the_commit_at_their_own_start(tmp_path, monkeypatch):
    """``arch_comp.main`` stamps each row with the commit when that row starts (each row's
    process imports the code as it is then; a commit landing while the script runs showed the
    older one on every later row)."""
    mod = _experiment("arch_comp")
    stamps = iter(["c1", "c2", "c3"])
    monkeypatch.setattr(mod, "_commit", lambda: next(stamps))
    monkeypatch.setattr(mod, "run_worker",
                        lambda *a, **k: {"failed": "stubbed worker", "wall_s": 1.0})
    out = tmp_path / "rows.json"
    monkeypatch.setattr("sys.argv", ["arch_comp.py", "--cases", "ic2", "ic3", "--methods", "ssr",
                                     "--out", str(out), "--table", ""])
    mod.main()
    rows = json.loads(out.read_text())["rows"]
    assert [(r["case"], r["commit"]) for r in rows] == [("ic2", "c1"), ("ic3", "c2")]


def test_the_arch_comp_table_keeps_failures_and_old_rows_readable(tmp_path):
    """``arch_comp.write_table``: one table per benchmark with its reading and published
    numbers; a failed row's reason is one table cell (a '|' or a newline in it would break the
    Markdown table), rows from before the date/commit/load fields say so, a certified
    1 − 6·10⁻⁶ is not printed as 1.0000, and a row stopped at the time limit is marked."""
    mod = _experiment("arch_comp")
    base = {"grid": [4, 4], "cells": 16, "inputs": 5, "eps": 0.0, "delta1": 0.0, "delta2": 0.0,
            "safe_mean": 0.5, "mc_checks": 10, "mc_violations": 0, "seconds_process": 2.0,
            "seconds_run": 1.0, "peak_rss_gb": 0.1, "published": "patrol_robot",
            "config": "patrol_robot"}
    rows = [dict(base, case="patrol-ra", method="imdp", at={"x": [0, 0], "value": 1 - 6e-6},
                 date="2026-12-24", commit="abc1234", loadavg=[1.5, 1, 1], converged=True),
            dict(base, case="patrol-reach", at={"x": [0, 0], "value": 0.25}),
            dict(base, case="patrol-ra-param", method="imdp", at={"x": [0, 0], "value": 0.3},
                 timed_out=True, converged=False, stopped_by="signal"),
            {"case": "patrol-ra", "method": "ssr", "published": "patrol_robot",
             "error": "InputError: a | b\nsecond line", "wall_s": 3.0}]
    out = tmp_path / "t.md"
    mod.write_table(rows, out)
    text = out.read_text()
    lines = [ln for ln in text.splitlines() if ln.startswith("| patrol")]
    assert len(lines) == 4 and text.count("## Patrol robot") == 1
    cols = mod.HEADER.count(" | ") + 1
    for ln in lines:  # every row has the header's columns ('\|' is not a separator)
        assert len(re.split(r"(?<!\\)\|", ln)) == cols + 2, ln
    assert "1 − 6.0e-06 at (0, 0)" in text and "1.0000" not in text
    assert "failed: InputError: a \\| b second line" in text
    assert "before 2026-12-24, —" in text and "| 1.5 | 2026-12-24, abc1234 |" in text
    assert "stopped at the time limit" in text
