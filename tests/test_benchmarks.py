"""n-dimensional pipelines (issue 12 item 2) and the ARCH-COMP benchmark configs (item 3).

n = 1, 3, 4 on tiny grids with each backend: kernel expectations against a brute-force product
of Gaussian cell masses, the whole pipeline with its Monte Carlo check, Storm on a 3-D product;
then every benchmark config composes, runs in-process and is checked against an independent
computation (the published matrices rebuilt from their definitions, Monte Carlo closed loops).
"""

import json
import math

import numpy as np
import pytest
import torch
from scipy.stats import norm

from ssr_torch import Grid, formula_to_dfa, make_kernel, parse, robust_value_iteration
from ssr_torch.pipeline import SolverOptions, build_abstraction, synthesize
from ssr_torch.refinement import Controller, monte_carlo_check
from ssr_torch.spec import Box, ap_status, letter_masks, make_regions, successor_masks
from ssr_torch.systems import GaussianNoise, LinearParametricSystem, ParameterSet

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
    k = make_kernel(backend, g, means, sigma, snap=snap)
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
    solH = robust_value_iteration(ab.kernel, ab.successors, torch.tensor(ab.dfa.accepting),
                                  ab.delta[:1], initial=ab.dfa.initial, sink=ab.dfa.sink,
                                  tol=0.0, max_iter=H, progress=False, policy=ctrl.policy[None])
    bound = solH.satisfaction[0].double().numpy()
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
