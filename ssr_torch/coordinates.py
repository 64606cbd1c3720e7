"""The whitening change of coordinates for a full noise covariance (DESIGN §2).

With Σ = L Lᵀ (Cholesky) and z = T x, T = L⁻¹, the linear model x⁺ = Ax + Bu + Eθ + c + w becomes

    z⁺ = (L⁻¹AL) z + (L⁻¹B) u + (L⁻¹E) θ + L⁻¹c + L⁻¹w,   L⁻¹w ~ N(0, I),   y = (CL) z,

a model with diagonal (identity) noise that the grid kernels handle natively. The output y, and
so the regions and the output metric of ε, are unchanged: only the state is re-coordinated. The
grid lives in z; its box is the bounding box of T·X (X the user's box), with the same number of
cells per axis. The controller reads the plant's x and maps it to z itself (``Controller.to_grid``),
so it never needs the user to change coordinates.
"""

from __future__ import annotations

import itertools

import numpy as np

from .errors import InputError
from .grid import Grid
from .systems import GaussianNoise, LinearParametricSystem

__all__ = ["whiten", "whitened_grid", "grid_coordinates", "output_rounding", "locate_rounded"]


def whiten(system) -> tuple:
    """(the system in z = L⁻¹x, T = L⁻¹ [n, n]) for a full Σ; refuses nonlinear models."""
    if not isinstance(system, LinearParametricSystem):
        raise InputError("system.noise_cov", "a full (non-diagonal) covariance is supported for "
                         "linear models; for a registered model, write f in the whitened "
                         "coordinates z = L⁻¹x with Σ = I")
    L = np.asarray(system.noise.chol, dtype=np.float64)
    T = np.linalg.inv(L)
    z_system = LinearParametricSystem(
        A=T @ system.A @ L, B=T @ system.B, E=T @ system.E, C=system.C @ L,
        noise=GaussianNoise(np.eye(system.state_dim)), theta_set=system.theta_set,
        theta0=system.theta0, input_lo=system.input_lo, input_hi=system.input_hi,
        offset=T @ system.offset)
    return z_system, T


def whitened_grid(grid: Grid, T: np.ndarray) -> Grid:
    """The bounding box of T·X (X = the grid's box), with the grid's cells per axis. (Not
    widened: its edges stay the images of X's where L is triangular, aligned with the regions'
    edges there; :meth:`ssr_torch.refinement.Controller.reset` takes an x0 whose rounded z
    falls outside by rounding.)"""
    corners = np.array(list(itertools.product(*zip(grid.lo, grid.hi))), dtype=np.float64)
    z = corners @ T.T
    return Grid(z.min(0), z.max(0), grid.cells)


def grid_coordinates(system, grid: Grid) -> tuple:
    """(system, grid, T) in the coordinates the grid lives in: z = T x with T = L⁻¹ and the
    whitened grid for a full Σ, else the inputs unchanged and T = None (DESIGN §2)."""
    if system.noise.is_diagonal:
        return system, grid, None
    z_system, T = whiten(system)
    return z_system, whitened_grid(grid, T), T


def output_rounding(C: np.ndarray, z_C: np.ndarray, T: np.ndarray, z_grid: Grid) -> np.ndarray:
    """[p] e_k ≥ |(C x)_k − (z_C · fl(T x))_k| for every plant state x whose z = fl(T x) lies in
    ``z_grid``: what rounding lets the whitened labels (on y = z_C z, z_C = fl(C L)) differ from
    the plant's output y = C x (DESIGN §10: the interval MDP widens the initial labels by it
    and charges successors that land that close to a region's edge).

    |z_C fl(Tx) − Cx| ≤ |z_C| γ_n |T| |x| + |z_C T − C| |x|, with |z_C T − C| bounded from its
    float64 value plus its own rounding, and |x| ≤ |L| |z|max (x = T⁻¹ z, T⁻¹ ≈ L) widened by
    10 %; γ_n = n u / (1 − n u).
    """
    C, z_C, T = (np.asarray(a, dtype=np.float64) for a in (C, z_C, T))
    n = T.shape[0]
    u = np.finfo(np.float64).eps / 2
    g = n * u / (1 - n * u)
    zmax = np.maximum(np.abs(z_grid.lo), np.abs(z_grid.hi))
    xmax = 1.1 * (np.abs(np.linalg.inv(T)) @ zmax)
    D = np.abs(z_C @ T - C) + 2 * g * (np.abs(z_C) @ np.abs(T)) + u * np.abs(C)
    return np.abs(z_C) @ (g * (np.abs(T) @ xmax)) + D @ xmax


def locate_rounded(grid: Grid, z, x, T):
    """The cells [B] of z = fl(T x) [B, n] on a whitened ``grid``, taking the points that lie
    outside by rounding only (within 64 ulps of n·|T||x| and of the grid's extent: the exact
    T x of a point of X is in the grid, whichever order computed the corners and z) into the
    nearest cell; −1 for the others."""
    import torch

    z = torch.as_tensor(z, dtype=torch.float64)
    cell = grid.locate(z)
    if not bool((cell < 0).any()):
        return cell
    lo = torch.as_tensor(grid.lo, dtype=torch.float64)
    hi = torch.as_tensor(grid.hi, dtype=torch.float64)
    x = torch.as_tensor(x, dtype=torch.float64)
    Ta = torch.as_tensor(np.abs(np.asarray(T, dtype=np.float64)))
    tol = 64 * torch.finfo(torch.float64).eps * (x.abs() @ Ta.T
                                                 + torch.maximum(lo.abs(), hi.abs()) + 1)
    near = ((z >= lo - tol) & (z <= hi + tol)).all(dim=1)
    return torch.where((cell < 0) & near, grid.locate(torch.minimum(torch.maximum(z, lo), hi)),
                       cell)
