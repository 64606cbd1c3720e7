"""Cases and oracles shared by the interval-MDP tests (DESIGN §10)."""

import dataclasses

import numpy as np
import torch
from scipy.stats import norm

from ssr_torch.grid import Grid
from ssr_torch.imdp import o_maximise
from ssr_torch.spec import Box, make_regions
from ssr_torch.systems import GaussianNoise, LinearParametricSystem, ParameterSet

from cases import (LINEAR_REGIONS, VDP_REGIONS, linear_grid, linear_system, vanderpol_grid,
                   vanderpol_system)


def linear_case(n, radius=0.09):
    """conf/system/linear.yaml on an n × n grid (region bounds on cell edges for n = 10, 20)."""
    return linear_system(radius), linear_grid(n), "!p2 U p1", make_regions(LINEAR_REGIONS, 2), 3


def vanderpol_case(n):
    """conf/system/vanderpol.yaml on an n × n grid."""
    return vanderpol_system(), vanderpol_grid(n), "p1 U p2", make_regions(VDP_REGIONS, 2), 5


def chain3_case(n=6, drift=0.05, cov=0.25):
    """A 3-D integrator chain (τ = 0.2, shared axis-rows: the contraction steps) with a drift
    θ ∈ [−drift, drift] on the last integrator, on [−3, 3]³."""
    t = 0.2
    A = np.array([[1, t, t * t / 2], [0, 1, t], [0, 0, 1]])
    B = np.array([[t ** 3 / 6], [t * t / 2], [t]])
    s = LinearParametricSystem(A, B, GaussianNoise(cov * np.eye(3)),
                               ParameterSet.box([-drift], [drift]), [0.0], [-1.0], [1.0],
                               E=np.array([[0.0], [0.0], [1.0]]))
    regions = {"safe": Box((-3.0,) * 3, (3.0,) * 3), "goal": Box((-1.0,) * 3, (1.0,) * 3)}
    return s, Grid([-3] * 3, [3] * 3, (n, n, n)), "safe U goal", regions, 3


def coupled3_case(n=6):
    """A 3-D system whose every mean coordinate depends on every state coordinate (no shared
    axis-rows: the window-box gather), Θ a box on all axes."""
    A = np.array([[0.8, 0.1, 0.05], [0.05, 0.85, 0.1], [0.1, 0.05, 0.8]])
    s = LinearParametricSystem(A, np.ones((3, 1)), GaussianNoise(0.25 * np.eye(3)),
                               ParameterSet.box([-0.05] * 3, [0.05] * 3), [0.0] * 3, [-0.5],
                               [0.5])
    regions = {"safe": Box((-3.0,) * 3, (3.0,) * 3), "goal": Box((-1.0,) * 3, (1.0,) * 3)}
    return s, Grid([-3] * 3, [3] * 3, (n, n, n)), "safe U goal", regions, 3


def bas_like_case():
    """4-D, axes coupled in pairs (x1, x3) and (x2, x4) like BAS: the greedy axis order."""
    A = np.array([[0.67, 0, 0.03, 0], [0, 0.68, 0, 0.02], [0.9, 0, 0.05, 0], [0, 0.8, 0, 0.2]])
    s = LinearParametricSystem(A, np.array([[0.13], [0.14], [0.0], [0.0]]),
                               GaussianNoise(np.diag([0.04, 0.04, 0.09, 0.09])),
                               ParameterSet.box([-0.05] * 4, [0.05] * 4), [0.0] * 4, [-1.0],
                               [1.0])
    regions = {"safe": Box((-1.0,) * 4, (1.0,) * 4)}
    return s, Grid([-1, -1, -1, -1], [1, 1, 1, 1], (5, 5, 3, 3)), "G[<=3] safe", regions, 3


def sampled_probabilities(system, grid, kernel, rows, samples, rng):
    """Exact P(x⁺ ∈ cell j) (scipy normal CDFs) for x uniform in the row's cell and θ uniform in
    Θ's box and at its vertices, for the listed successors j of each row, plus the outside."""
    N = kernel.n_cells
    idx, _, _ = kernel.row_successors(torch.as_tensor(rows))
    centres = grid.centres().numpy()
    sigma = system.noise.sigma
    ts = system.theta_set
    out = []
    for k, r in enumerate(rows):
        u, n = divmod(int(r), N)
        x = centres[n] + (rng.uniform(-0.5, 0.5, (samples, grid.dim)) * grid.width)
        th = np.concatenate([rng.uniform(ts.lo, ts.hi, (samples - len(ts.vertices), ts.dim)),
                             ts.vertices])
        m = system.mean(torch.as_tensor(x), torch.as_tensor(kernel.inputs[u]).expand(samples, -1),
                        torch.as_tensor(th)).numpy()  # [samples, n]
        j = idx[k].numpy()
        P = np.ones((samples, len(j)))
        for d in range(grid.dim):
            jd = (j // int(np.prod(grid.cells[d + 1:]))) % grid.cells[d]
            e = grid.edges(d)
            P *= (norm.cdf((e[jd + 1][None] - m[:, d:d + 1]) / sigma[d])
                  - norm.cdf((e[jd][None] - m[:, d:d + 1]) / sigma[d]))
        out.append((P, 1.0 - P.sum(axis=1)))
    return out


def axis_o_max(kernel, d, a, x):
    """Exact 1-D robust expectations min over {P̲_d ≤ p ≤ P̄_d, 0 ≤ p_out ≤ ō_d, Σ = 1} of
    p·x (x_out = 0) for axis-rows a [M] and window values x [L, M, W] (o_maximise)."""
    o = kernel.axis_outside(d)[a]
    return o_maximise(x, kernel.lower[d][a], kernel.upper[d][a], torch.zeros_like(o), o)


def nested_exact_2d(kernel, values):
    """The exact minimum over the *product* set, by nested 1-D O-maximisation in the plan's
    axis order (the inner minimiser chosen per outer cell): values [N] → [U·N]."""
    plan = kernel.plan()
    assert plan.box is None and len(plan.steps) == 2
    k0, k1 = plan.steps[0].axis, plan.steps[1].axis
    n = kernel.grid.cells
    V = values.reshape(n)
    R0 = kernel.lower[k0].shape[0]
    W0 = kernel.lower[k0].shape[1]
    # inner: for every axis-row a0 of k0 and every cell j1 of k1
    a0 = torch.arange(R0).repeat_interleave(n[k1])
    j1 = torch.arange(n[k1]).repeat(R0)
    col = kernel.starts[k0][a0][:, None] + torch.arange(W0)
    x = V[col, j1[:, None]] if k0 == 0 else V[j1[:, None], col]
    inner = axis_o_max(kernel, k0, a0, x[None])[0].reshape(R0, n[k1])
    # outer: per row, along k1 over the window of its axis-row, values inner[a0(r), ·]
    r = torch.arange(kernel.n_inputs * kernel.n_cells)
    b0, b1 = kernel.rows[k0][r], kernel.rows[k1][r]
    W1 = kernel.lower[k1].shape[1]
    col = kernel.starts[k1][b1][:, None] + torch.arange(W1)
    return axis_o_max(kernel, k1, b1, inner[b0[:, None], col][None])[0]


def leaves(obj) -> list:
    """Every leaf (tensor or other value) of plans (dataclasses), dicts (their keys too, in
    insertion order), lists and tuples, depth first."""
    if isinstance(obj, torch.Tensor):
        return [obj]
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return [x for f in dataclasses.fields(obj) for x in leaves(getattr(obj, f.name))]
    if isinstance(obj, dict):
        return [x for item in obj.items() for x in leaves(item)]
    if isinstance(obj, (list, tuple)):
        return [x for v in obj for x in leaves(v)]
    return [obj]
