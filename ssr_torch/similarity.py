"""ε and δ of the sub-simulation relations (the paper's Theorems 2–4, DESIGN §2–§4).

Stage 1 relates the parametric model M(θ) to the nominal model M̂ (θ = θ0) with ε1 = 0 and δ1;
stage 2 relates the grid model M̃ to M̂ with ε2 and δ2; Thm 2 composes them,
ε = ε1 + ε2 and δ = δ1 + δ2.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple, Optional

import numpy as np
import torch

from .errors import InfeasibleError, InputError
from .grid import Grid
from .systems import (HALF_AXES_MARGIN, LinearParametricSystem, UniformNoise, sample_thetas,
                      tv_ball_gaussian)

__all__ = ["tv_gaussian", "delta1_linear", "Stage2", "stage2_linear", "compose", "rounding_radius",
           "CellBounds", "cell_bounds", "stage2_nonlinear_rho", "relation_halfwidth",
           "gamma_norm_bound", "jacobian_norm_bound", "relation_metric", "ellipsoid_shift_norm"]


def tv_gaussian(g):
    """Total-variation distance of N(m1, Σ) and N(m2, Σ) with g = ‖m1 − m2‖_Σ.

    tv(g) = 1 − 2Φ(−g/2) = erf(g / (2√2)) (paper eq. (global_delta)). Works on floats and arrays.
    A noise's own :meth:`tv_ball` (Gaussian: this; uniform: the boxes' overlap) is what the
    relations use.
    """
    return tv_ball_gaussian(g)


def delta1_linear(system: LinearParametricSystem) -> float:
    """δ1 of Thm 3 for x⁺ = Ax + Bu + Eθ + w: sup over Θ of tv(w, w + E(θ − θ0)).

    The noise's total variation of a shift (:meth:`GaussianNoise.tv_shift`: a function of
    ‖L⁻¹s‖ increasing and convex in s; :meth:`UniformNoise.tv_shift`: quasi-convex in s) peaks
    at a vertex of a polytope Θ. Ellipsoid Θ = {c + W z : ‖z‖ ≤ 1}, W = r·M^{-1/2} (DESIGN §11):
    the sup of ‖L⁻¹E(θ − θ0)‖ is ‖L⁻¹E(c − θ0) + L⁻¹EW z‖ over the unit ball, exactly
    r·‖L⁻¹E M^{-1/2}‖₂ when θ0 = c and at most ‖L⁻¹E(c − θ0)‖ + that otherwise (triangle
    inequality; a relative 1e-9 covers the rounding of M^{-1/2} and the SVD), and
    :meth:`tv_ball` of it bounds δ1; a uniform noise also takes the per-axis bound
    |E_d(θ − θ0)| ≤ |E_d(c − θ0)| + ‖W E_dᵀ‖ (tv_shift grows with every |s_d|), the smaller.

    Args: system: the LTI model (its E, noise, Θ and θ0). Returns δ1 as a float.
    """
    ts, noise = system.theta_set, system.noise
    if ts.kind == "ellipsoid":
        tv = noise.tv_ball(ellipsoid_shift_norm(system.E, noise.chol, ts, system.theta0))
        if isinstance(noise, UniformNoise):
            E = np.asarray(system.E, dtype=np.float64)
            off = np.abs(E @ (ts.center - np.asarray(system.theta0, dtype=np.float64)))
            per_axis = (off + np.linalg.norm(E @ ts.half_axes, axis=1)) \
                * (1 + HALF_AXES_MARGIN)
            tv = min(tv, float(noise.tv_shift(per_axis)))
        return float(tv)
    shifts = (ts.vertices - system.theta0) @ system.E.T  # [V, n]
    return float(np.max(noise.tv_shift(shifts)))


def ellipsoid_shift_norm(E: np.ndarray, chol: np.ndarray, theta_set, theta0) -> float:
    """sup over the ellipsoid Θ of ‖L⁻¹E(θ − θ0)‖₂ (upper bound, exact when θ0 = c).

    Args: E [n, k]; chol: L [n, n]; theta_set: the ellipsoid; theta0: θ0 [k]. See
    :func:`delta1_linear`. Returns a float.
    """
    LE = np.linalg.solve(chol, E)  # L⁻¹E [n, k]
    off = float(np.linalg.norm(LE @ (theta_set.center - np.asarray(theta0, dtype=np.float64))))
    return (off + float(np.linalg.norm(LE @ theta_set.half_axes, 2))) * (1 + HALF_AXES_MARGIN)


@dataclass(frozen=True)
class Stage2:
    """Result of the stage-2 analysis (grid model M̃ against the nominal model M̂).

    Attributes:
        rho: radius of the relation R2 = {‖x̂ − x̃‖_M ≤ ρ}, ‖v‖_M = ‖D^{1/2} L⁻¹ v‖₂
            (D = I: the whitened ball).
        eps2: sup over R2 of the output distance, ρ·‖C L D^{-1/2}‖₂.
        delta2: δ2 (a constant for an LTI nominal model).
        r: max ‖·‖_M of the rounding error of Π.
        r_s: max ‖·‖_M of the mean snapping (0 for the exact kernel).
        contraction: κ = ‖D^{1/2} L⁻¹ (A + BK) L D^{-1/2}‖₂.
        K: the feedback gain of the interface û = ũ + K(x̂ − x̃) (None: û = ũ).
        D: the relation's shape in whitened coordinates (None: identity).
        feedback: per input axis, sup over R2 of |K(x̂ − x̃)| (None without feedback).
    """

    rho: float
    eps2: float
    delta2: float
    r: float
    r_s: float
    contraction: float
    K: Optional[np.ndarray] = None
    D: Optional[np.ndarray] = None
    feedback: Optional[np.ndarray] = None


def relation_metric(chol: np.ndarray, D: Optional[np.ndarray]):
    """(Q, Q⁻¹) with Q = D^{1/2} (symmetric), checking D; the metric is ‖v‖_M = ‖Q L⁻¹ v‖."""
    n = chol.shape[0]
    if D is None:
        return np.eye(n), np.eye(n)
    D = np.asarray(D, dtype=np.float64)
    if D.shape != (n, n) or not np.allclose(D, D.T):
        raise InputError("abstraction.relation_D", f"must be a symmetric {n}x{n} matrix")
    w, V = np.linalg.eigh(D)
    if w.min() <= 0:
        raise InputError("abstraction.relation_D", "must be positive definite")
    return (V * np.sqrt(w)) @ V.T, (V / np.sqrt(w)) @ V.T


def rounding_radius(grid: Grid, chol: np.ndarray, fraction: float = 1.0,
                    Q: Optional[np.ndarray] = None) -> float:
    """max over the box [−f·h/2, f·h/2]^d of ‖Q L⁻¹e‖₂ (a convex function: at a corner).

    f = 1 gives r (the rounding of Π); f = 1/s gives r_s (snapping of order s); Q = D^{1/2}
    (default I) is the relation's shape.
    """
    corners = grid.rounding_vertices(fraction)
    z = np.linalg.solve(chol, corners.T)
    if Q is not None:
        z = Q @ z
    return float(np.max(np.linalg.norm(z, axis=0)))


def _rho_from_eps2(eps2, out_gain: float, need: float) -> tuple:
    """(ρ, ε2) for a requested ε2: ρ = ε2/out_gain, refused when ρ < r + r_s (``need``)."""
    eps2 = float(eps2)
    if not math.isfinite(eps2) or eps2 <= 0:
        raise InputError("abstraction.eps2", f"must be a positive number, got {eps2}")
    rho = eps2 / out_gain
    if rho < need:
        raise InputError(
            "abstraction.eps2",
            f"{eps2:.4g} is smaller than the grid's rounding error {need * out_gain:.4g} "
            "(refine grid.cells or raise abstraction.eps2)")
    return rho, eps2


def _feedback_terms(system, K, Q, Qinv):
    """κ, ‖C L Q⁻¹‖, ‖Q⁻¹‖ and the per-axis gains ‖K_i L Q⁻¹‖ of a gain K (or None)."""
    L = system.noise.chol
    Acl = system.A if K is None else system.A + system.B @ K
    kappa = float(np.linalg.norm(Q @ np.linalg.solve(L, Acl @ L) @ Qinv, 2))
    out_gain = float(np.linalg.norm(system.C @ L @ Qinv, 2))
    gains = None if K is None else np.linalg.norm(K @ L @ Qinv, axis=1)
    return kappa, out_gain, float(np.linalg.norm(Qinv, 2)), gains


def stage2_linear(system: LinearParametricSystem, grid: Grid, eps2: Optional[float],
                  r_s: float = 0.0, *, snap: Optional[int] = None, K=None, D=None,
                  budget=None) -> Stage2:
    """ε2/δ2 of the gridding of the LTI nominal model (DESIGN §4), with an optional feedback
    interface û = ũ + K(x̂ − x̃) and an ellipsoidal relation ‖x̂ − x̃‖_M ≤ ρ.

    With ŵ = w̃ + γ2 where γ2 shrinks the mean mismatch Δ = (A + BK)(x̂ − x̃) radially (in the
    M-norm) just enough, ‖L⁻¹γ2‖ ≤ ‖D^{-1/2}‖₂ (‖Δ‖_M − (ρ − r − r_s))⁺ and ‖Δ‖_M ≤ κρ, so

        δ2 = tv(‖D^{-1/2}‖₂ · max(0, κρ − (ρ − r − r_s))).

    D = I and K = None give the plain ball and interface: δ2 = tv(max(0, κρ − (ρ − r − r_s))).
    tv(g) is the noise's sup of the total variation over shifts with ‖L⁻¹γ‖ ≤ g
    (:meth:`~ssr_torch.systems.GaussianNoise.tv_ball`; for a uniform noise the boxes' one).

    Args:
        system: the LTI model; grid: its grid.
        eps2: the output error ε2 to allow (then ρ = ε2/‖CLD^{-1/2}‖₂ and δ2 follows), or
            ``None`` for the smallest ε2 with δ2 = 0, ρ = (r + r_s)/(1 − κ).
        r_s: the snapping error for D = I (ignored when ``snap`` is given: then r_s is the
            M-norm radius of the h/(2s) box).
        K: [m, n] feedback gain; budget: [m] the most |K(x̂ − x̃)| may reach per input axis
            (checked over the whole relation).
    Raises:
        InputError: ε2 below the grid's rounding error, a K that breaks the budget, a bad D.
        InfeasibleError: δ2 = 0 asked for but κ ≥ 1.
    """
    L = system.noise.chol
    Q, Qinv = relation_metric(L, D)
    K = None if K is None else np.asarray(K, dtype=np.float64)
    if K is not None and K.shape != (system.input_dim, system.state_dim):
        raise InputError("abstraction.K", f"must be {system.input_dim}x{system.state_dim}, "
                         f"got {K.shape}")
    kappa, out_gain, qinv, gains = _feedback_terms(system, K, Q, Qinv)
    r = rounding_radius(grid, L, 1.0, Q)
    if snap is not None:
        r_s = rounding_radius(grid, L, 1.0 / snap, Q)
    need = r + r_s
    if eps2 is None:
        if kappa >= 1.0:
            raise InfeasibleError(
                "abstraction.eps2",
                f"δ2 = 0 is unreachable: the contraction κ = {kappa:.4g} ≥ 1; "
                "set abstraction.eps2 to a number to get δ2 > 0 (or use a feedback interface)",
            )
        rho, delta2 = need / (1.0 - kappa), 0.0
    else:
        rho, eps2 = _rho_from_eps2(eps2, out_gain, need)
        delta2 = float(system.noise.tv_ball(qinv * max(0.0, kappa * rho - (rho - need))))
    feedback = None if K is None else rho * gains
    if feedback is not None and budget is not None:
        budget = np.asarray(budget, dtype=np.float64)
        over = np.nonzero(feedback > budget * (1 + 1e-12))[0]
        if over.size:
            i = int(over[0])
            raise InputError("abstraction.K", f"K(x̂ − x̃) reaches {feedback[i]:.4g} on input "
                             f"axis {i} over the relation, above its budget {budget[i]:.4g}")
    return Stage2(rho, rho * out_gain if eps2 is None else eps2, delta2, r, r_s, kappa, K,
                  None if D is None else np.asarray(D, dtype=np.float64), feedback)


def compose(eps1: float, delta1, eps2: float, delta2):
    """Thm 2: (ε, δ) = (ε1 + ε2, δ1 + δ2); δ may be numbers, arrays or tensors that broadcast.

    Args:
        eps1, delta1: the first relation's ε and δ (stage 1).
        eps2, delta2: the second's (stage 2).
    """
    return eps1 + eps2, delta1 + delta2


# --------------------------------------------------------------------------------------------
# Nonlinear systems (Thm 4, DESIGN §3–§4): state-dependent δ1 and δ2 from sound box bounds.
# --------------------------------------------------------------------------------------------

#: rows (cell × input pairs) per chunk of the interval evaluations
BOUND_CHUNK = 1 << 16


@dataclass(frozen=True)
class CellBounds:
    """Per (input, cell) bounds of a nonlinear system.

    Attributes:
        delta1: [U or 1, N] δ1(x̃, ũ) = sup over the cell's relation box of sup_θ tv(‖γ‖_Σ).
        delta2: [U or 1, N] δ2(x̃, ũ) of DESIGN §4.
        kappa: [U or 1, N] upper bound of ‖Q L⁻¹ (∂f0/∂x + BK) L Q⁻¹‖₂ over the box (Q = I,
            K = 0 without a feedback interface).
        certified: whether every bound came from interval arithmetic over the whole box.
        method: how δ1 was obtained: ``interval`` (cell mode), ``pointwise`` or ``sampled``.
    """

    delta1: torch.Tensor
    delta2: torch.Tensor
    kappa: torch.Tensor
    certified: bool
    method: str


def relation_halfwidth(chol: np.ndarray, rho: float, Qinv: Optional[np.ndarray] = None) -> np.ndarray:
    """Half-widths of the bounding box of {v : ‖Q L⁻¹v‖₂ ≤ ρ}: ρ·‖(L Q⁻¹)_{i,:}‖₂ per axis, [n]."""
    M = chol if Qinv is None else chol @ Qinv
    return rho * np.linalg.norm(M, axis=1)


def _theta_box(system):
    from . import intervals as I

    ts = system.theta_set
    return I.Interval(torch.as_tensor(ts.lo, dtype=torch.float64),
                      torch.as_tensor(ts.hi, dtype=torch.float64))


def _rows(centres, inputs):
    """(x [U·N, n], u [U·N, m]) for every (input, cell) pair, input-major."""
    U, N = inputs.shape[0], centres.shape[0]
    x = centres[None].expand(U, N, -1).reshape(U * N, -1)
    u = inputs[:, None].expand(U, N, -1).reshape(U * N, -1)
    return x, u


def _chunk_starts(rows: int, desc: str):
    """Start rows of the chunks of an interval evaluation, with a progress bar on a terminal
    (the interval bounds are the longest stage of a nonlinear run)."""
    from .memory import progress_range

    return progress_range(range(0, rows, BOUND_CHUNK), desc, "chunk")


def _chunk(u, s: int):
    """Rows s.. of per-row inputs (points [R, m] or an Interval [R, m]), or a shared input box
    (an Interval [1, m]) as it is."""
    from . import intervals as I

    if isinstance(u, I.Interval):
        return u if u.shape[0] == 1 else u[s:s + BOUND_CHUNK]
    return u[s:s + BOUND_CHUNK].double()


def runs_on_intervals(system) -> bool:
    """Whether the model evaluates on interval arguments (a probe on one small box)."""
    from . import intervals as I

    n = system.state_dim
    x = I.Interval(torch.zeros(1, n, dtype=torch.float64), torch.full((1, n), 1e-3, dtype=torch.float64))
    u = I.Interval(torch.as_tensor(system.input_lo, dtype=torch.float64)[None],
                   torch.as_tensor(system.input_hi, dtype=torch.float64)[None])
    try:
        out = I.bound(lambda xx, uu, tt: system.mean(xx, uu, tt), x, u, _theta_box(system))
        I.jacobian_bound(lambda xx, uu: system.mean(xx, uu, torch.as_tensor(
            system.theta0, dtype=torch.float64)), x, u)
    except (TypeError, NotImplementedError, AttributeError, ValueError, RuntimeError):
        return False
    return isinstance(out, I.Interval) and tuple(out.shape) == (1, n)


def _outward_box(x: torch.Tensor, half: torch.Tensor):
    """The interval box x ± half [R, n], widened by a few ulps so that it holds the exact one:
    x − half and x + half are rounded, and ``half`` (:func:`relation_halfwidth`, a float norm of
    n terms) is within about n ulps of its exact value."""
    from . import intervals as I

    pad = 4 * torch.finfo(torch.float64).eps * (x.abs() + x.shape[-1] * half.abs())
    return I.Interval(x - half - pad, x + half + pad)


def gamma_norm_bound(system, x, u, half) -> torch.Tensor:
    """Sound upper bound of sup ‖L⁻¹γ(x', u', θ)‖₂ over x' ∈ x ± half, θ ∈ Θ (the polytope,
    not only its bounding box; DESIGN §3) and u' = u (points [R, m]), u' ∈ u (an Interval
    [R, m] per row) or u' in a shared input box (an Interval [1, m]).

    γ = f(x', u'; θ) − f(x', u'; θ0) = M(θ − θ0) with M the mean of ∂f/∂θ on the segment
    [θ0, θ], so M lies in J, the interval enclosure of ∂f/∂θ over the boxes × the bounding box
    of Θ and θ0. For a fixed M, ‖L⁻¹M(θ − θ0)‖ is convex in θ and peaks at a vertex v of Θ, hence

        sup ≤ max_v sup_{M ∈ J} ‖L⁻¹M(v − θ0)‖,

    sound for every model and exact up to the box enclosure for models affine in θ (J then does
    not depend on θ). The enclosure over all of Θ's bounding box (mean-value form ∩ the
    naive difference, as :func:`ssr_torch.intervals.difference_bound`) is also sound; the
    smaller of the two is returned. Args: x [R, n], half [n] ≥ 0. Returns [R].

    An ellipsoid Θ = {c + W z : ‖z‖ ≤ 1} (DESIGN §11) has no vertices; its support function
    takes their place: θ − θ0 = (c − θ0) + W z, so for every M ∈ J

        ‖L⁻¹M(θ − θ0)‖ ≤ ‖L⁻¹M(c − θ0)‖ + ‖L⁻¹M W‖₂,

    and sup over M ∈ J is bounded by the interval enclosures of L⁻¹J(c − θ0) (:func:`norm_upper`)
    and of L⁻¹J W (an interval matrix holding every L⁻¹MW, M ∈ J, bounded by the sound
    :func:`spectral_norm_upper`). For θ0 = c and J a point matrix this is √c·‖L⁻¹J M^{-1/2}‖₂.
    """
    from . import intervals as I

    Linv = torch.as_tensor(np.linalg.inv(system.noise.chol), dtype=torch.float64)
    h = torch.as_tensor(half, dtype=torch.float64)
    th = _theta_box(system)
    th0 = torch.as_tensor(system.theta0, dtype=torch.float64)
    seg = I.hull(th, th0)  # holds every segment [θ0, θ] (θ0 ∈ Θ up to the check's tolerance)
    ts = system.theta_set
    if ts.kind == "ellipsoid":
        W = torch.as_tensor(ts.half_axes, dtype=torch.float64)  # [k, k], symmetric
        off = torch.as_tensor(ts.center, dtype=torch.float64) - th0  # [k]
    else:
        dv = torch.as_tensor(ts.vertices, dtype=torch.float64) - th0  # [V, k]
    diag = torch.diagonal(Linv)
    if torch.equal(Linv, torch.diag(diag)):  # diagonal Σ: L⁻¹ scales the axes (exact per axis)
        whiten = lambda iv: iv * diag  # noqa: E731
    else:
        whiten = lambda iv: I.matmul_const(Linv, iv)  # noqa: E731
    f_theta = lambda t, xx, uu: system.mean(xx, uu, t)  # noqa: E731
    out = torch.empty(x.shape[0], dtype=torch.float64)
    for s in _chunk_starts(x.shape[0], "δ1 bounds"):
        xs, us = x[s:s + BOUND_CHUNK].double(), _chunk(u, s)
        box = _outward_box(xs, h) if float(h.abs().max()) > 0 else xs
        J = I.jacobian_bound(f_theta, seg, box, us)  # [r, n, k] over the boxes × hull(Θ, θ0)
        mv = (J * (th - th0).unsqueeze(-2)).sum(-1)  # [r, n]
        naive = I.bound(f_theta, th, box, us) - I.bound(f_theta, th0, box, us)
        g = I.Interval(torch.maximum(mv.lo, naive.lo), torch.minimum(mv.hi, naive.hi))
        whole = I.norm_upper(whiten(g))  # [r]
        if ts.kind == "ellipsoid":
            LJ = whiten(J.mT).mT  # L⁻¹J, [r, n, k]
            centre = I.norm_upper(I.matmul_const(off[None], LJ)[..., 0])  # ‖L⁻¹J(c − θ0)‖
            # + sup ‖L⁻¹JW‖₂; HALF_AXES_MARGIN covers the rounding of W = r·M^{-1/2}
            verts = (centre + I.spectral_norm_upper(I.matmul_const(W, LJ))) \
                * (1 + HALF_AXES_MARGIN)
        else:
            per_v = (J.unsqueeze(-3) * dv[:, None, :]).sum(-1)  # [r, V, n]
            verts = I.norm_upper(whiten(per_v)).amax(-1)  # [r]
        out[s:s + BOUND_CHUNK] = torch.minimum(whole, verts)
    return out


def gamma_norm_sampled(system, x, u, half, samples: int = 16, seed: int = 0) -> torch.Tensor:
    """An estimate (not a bound) of the same sup by sampling the box and the vertices of Θ
    (an ellipsoid: 2k + 8 points of its boundary, :func:`ssr_torch.systems.sample_thetas`)."""
    gen = torch.Generator().manual_seed(seed)
    Linv = torch.as_tensor(np.linalg.inv(system.noise.chol), dtype=torch.float64)
    h = torch.as_tensor(half, dtype=torch.float64)
    ts = system.theta_set
    pts = sample_thetas(ts, 2 * ts.dim + 8, seed) if ts.kind == "ellipsoid" else ts.vertices
    verts = torch.as_tensor(pts, dtype=torch.float64)
    th0 = torch.as_tensor(system.theta0, dtype=torch.float64)
    best = torch.zeros(x.shape[0], dtype=torch.float64)
    for _ in range(samples):
        xs = x.double() + (2 * torch.rand(x.shape, generator=gen, dtype=torch.float64) - 1) * h
        f0 = system.mean(xs, u.double(), th0.expand(x.shape[0], -1))
        for v in verts:
            g = system.mean(xs, u.double(), v.expand(x.shape[0], -1)) - f0
            best = torch.maximum(best, torch.linalg.vector_norm(g @ Linv.T, dim=-1))
    return best


def jacobian_norm_bound(system, x, u, half, Q=None, BK=None) -> torch.Tensor:
    """Sound upper bound of sup ‖Q L⁻¹ (∂f0/∂x(x') + BK) L Q⁻¹‖₂ over x' ∈ x ± half (nominal
    θ0; Q = I and BK = 0 by default; BK [R, n, n] per row: the feedback of each cell).
    Returns [R]."""
    from . import intervals as I

    Qm = np.eye(system.state_dim) if Q is None else np.asarray(Q)
    L = torch.as_tensor(system.noise.chol @ np.linalg.inv(Qm), dtype=torch.float64)  # L Q⁻¹
    Linv = torch.as_tensor(Qm @ np.linalg.inv(system.noise.chol), dtype=torch.float64)  # Q L⁻¹
    h = torch.as_tensor(half, dtype=torch.float64)
    th0 = torch.as_tensor(system.theta0, dtype=torch.float64)
    f0 = lambda xx, uu: system.mean(xx, uu, th0)  # noqa: E731
    out = torch.empty(x.shape[0], dtype=torch.float64)
    for s in _chunk_starts(x.shape[0], "δ2 bounds"):
        xs, us = x[s:s + BOUND_CHUNK].double(), _chunk(u, s)
        J = I.jacobian_bound(f0, _outward_box(xs, h), us)  # [r, n, n]
        if BK is not None:
            J = J + BK[s:s + BOUND_CHUNK].double()
        JL = I.matmul_const(L.T, J)  # (J L Q⁻¹)_{ij}
        M = I.matmul_const(Linv, JL.mT).mT  # Q L⁻¹ J L Q⁻¹
        out[s:s + BOUND_CHUNK] = I.spectral_norm_upper(M)
    return out


def jacobian_norm_sampled(system, x, u, half, samples: int = 8, seed: int = 0,
                          step: float = 1e-6) -> torch.Tensor:
    """An estimate (not a bound) of the same sup by central differences at sampled points."""
    gen = torch.Generator().manual_seed(seed)
    L = torch.as_tensor(system.noise.chol, dtype=torch.float64)
    Linv = torch.linalg.inv(L)
    h = torch.as_tensor(half, dtype=torch.float64)
    th0 = torch.as_tensor(system.theta0, dtype=torch.float64).expand(x.shape[0], -1)
    n = x.shape[1]
    best = torch.zeros(x.shape[0], dtype=torch.float64)
    for _ in range(samples):
        xs = x.double() + (2 * torch.rand(x.shape, generator=gen, dtype=torch.float64) - 1) * h
        cols = []
        for j in range(n):
            e = torch.zeros(n, dtype=torch.float64)
            e[j] = step
            cols.append((system.mean(xs + e, u.double(), th0) - system.mean(xs - e, u.double(), th0))
                        / (2 * step))
        J = torch.stack(cols, dim=-1)
        best = torch.maximum(best, torch.linalg.matrix_norm(Linv @ J @ L, ord=2))
    return best


class RelationRadii(NamedTuple):
    """Stage 2 of a nonlinear model in the relation's metric: ρ, the ε2 it gives, and the
    rounding radii r (gridding) and r_s (snapping)."""

    rho: float
    eps2: float
    r: float
    r_s: float


def stage2_nonlinear_rho(system, grid: Grid, eps2: Optional[float], r_s: float = 0.0,
                         Q: Optional[np.ndarray] = None, snap: Optional[int] = None
                         ) -> RelationRadii:
    """ρ, ε2 and the rounding terms of stage 2 for a nonlinear model (ε2 must be given), in the
    relation's metric ‖v‖_M = ‖Q L⁻¹ v‖ (Q = I: the whitened ball; with ``snap`` r_s is the
    M-norm radius of the h/(2s) box)."""
    if eps2 is None:
        raise InputError("abstraction.eps2", "must be a number for nonlinear systems "
                         "(δ2 is state dependent; null, the δ2 = 0 search, is for LTI models)")
    L = system.noise.chol
    Qinv = np.eye(L.shape[0]) if Q is None else np.linalg.inv(Q)
    out_gain = float(np.linalg.norm(system.C @ L @ Qinv, 2))
    r = rounding_radius(grid, L, 1.0, Q)
    if snap is not None:
        r_s = rounding_radius(grid, L, 1.0 / snap, Q)
    rho, eps2 = _rho_from_eps2(eps2, out_gain, r + r_s)
    return RelationRadii(rho, eps2, r, r_s)


def _plant_inputs(system, u: torch.Tensor, K_cells: torch.Tensor, rho: float, Qinv, U: int):
    """Per (input, cell) row the box of inputs û = ũ + K_cell(x̂ − x̃) the plant can receive
    over the relation ‖x̂ − x̃‖_M ≤ ρ, within the input box: an Interval [U·N, m].

    sup over the relation of |(K e)_i| = ρ‖(K L Q⁻¹)_i‖₂ (DESIGN §4, feedback interface), taken
    with a relative margin of 1e-9 for the rounding of this float computation and ũ ± reach
    rounded outwards.
    """
    from . import intervals as I

    LQ = torch.as_tensor(system.noise.chol @ (np.eye(system.state_dim) if Qinv is None else Qinv),
                         dtype=torch.float64)
    reach = rho * torch.linalg.vector_norm(K_cells @ LQ, dim=-1) * (1 + 1e-9)  # [N, m]
    reach = reach[None].expand(U, -1, -1).reshape(-1, reach.shape[-1])  # input-major rows
    lo = torch.as_tensor(system.input_lo, dtype=torch.float64)
    hi = torch.as_tensor(system.input_hi, dtype=torch.float64)
    inf = torch.tensor(float("inf"), dtype=torch.float64)
    return I.Interval(torch.maximum(torch.nextafter(u - reach, -inf), lo),  # one ulp outwards
                      torch.minimum(torch.nextafter(u + reach, inf), hi))


def cell_bounds(system, grid: Grid, centres, inputs, rho: float, r: float, r_s: float,
                mode: str = "cell", per_input: bool = False, Q=None, K_cells=None,
                B=None) -> CellBounds:
    """δ1 and δ2 per (input, cell) for a nonlinear model (Thm 4 and DESIGN §4, Thm 2).

    mode ``cell`` (default, sound): bounds over the bounding box of the cell's relation ball
    {x̂ : ‖x̂ − x̃‖_Σ ≤ ρ}; ``pointwise``: δ1 at the cell centre only, as the paper's Fig. 2 —
    not a certificate, reported as ``certified: false``. When the model cannot run on intervals,
    δ1 and κ fall back to sampled estimates, also reported as not certified.

    per_input: bound each (input, cell) pair separately (U·N interval evaluations); by default
    one bound per cell holds for the whole input box at once (N evaluations) — equal when the
    model's γ and Jacobian do not depend on u (e.g. input-affine models such as Van der Pol).

    Q, K_cells [N, m, n], B [n, m]: the feedback interface of :func:`nonlinear_feedback` (the
    relation ‖x̂ − x̃‖_M ≤ ρ, ‖v‖_M = ‖Q L⁻¹v‖, and û = ũ + K_cell(x̂ − x̃) for input-affine
    models): κ bounds ‖Q L⁻¹(∂f0/∂x + B K_cell) L Q⁻¹‖₂ and δ2 = tv(‖Q⁻¹‖₂ max(0, κρ − (ρ − r − r_s))).
    With ``per_input`` the plant's input is û, not ũ: δ1 and κ of a pair are bounded over
    every û the feedback can produce from ũ (:func:`_plant_inputs`), since stage 1 compares
    M(θ) with M̂ at the plant's input.

    Returns delta1, delta2, kappa shaped [U, N], or [1, N] without ``per_input``.
    """
    from . import intervals as I

    if mode not in ("cell", "pointwise"):
        raise InputError("abstraction.delta1_mode", f"must be cell or pointwise, got {mode!r}")
    centres, inputs = centres.cpu().double(), inputs.cpu().double()
    U, N = inputs.shape[0], centres.shape[0]
    if per_input:
        x, u = _rows(centres, inputs)
    else:
        x = centres
        u = I.Interval(torch.as_tensor(system.input_lo, dtype=torch.float64)[None],
                       torch.as_tensor(system.input_hi, dtype=torch.float64)[None])
    rows = U if per_input else 1
    Qinv = None if Q is None else np.linalg.inv(Q)
    qinv_norm = 1.0 if Q is None else float(np.linalg.norm(Qinv, 2))
    BK = None
    if K_cells is not None:
        Kc = torch.as_tensor(K_cells).cpu().double()  # [N, m, n]
        BK = torch.as_tensor(B, dtype=torch.float64) @ Kc  # [N, n, n]
        if per_input:
            BK = BK[None].expand(U, -1, -1, -1).reshape(U * N, *BK.shape[1:])
            u = _plant_inputs(system, u, Kc, rho, Qinv, U)
    half = relation_halfwidth(system.noise.chol, rho, Qinv)
    half1 = half if mode == "cell" else 0.0 * half
    certified = mode == "cell"
    if runs_on_intervals(system):
        kappa = jacobian_norm_bound(system, x, u, half, Q, BK)
        g = gamma_norm_bound(system, x, u, half1)
        method = "interval" if mode == "cell" else "pointwise"
    else:
        if K_cells is not None:
            raise InputError("abstraction.interface", "feedback needs a model that runs on "
                             "intervals (certified Jacobian bounds)")
        xs, us = _rows(centres, inputs)  # estimates on plain tensors, every input
        kappa = jacobian_norm_sampled(system, xs, us, half).reshape(U, N).amax(0)
        g = gamma_norm_sampled(system, xs, us, half1).reshape(U, N).amax(0)
        if per_input:
            kappa, g = kappa.expand(U, N).reshape(-1), g.expand(U, N).reshape(-1)
        method, certified = "sampled", False
    delta1 = torch.as_tensor(system.noise.tv_ball(g.numpy())).reshape(rows, N)
    mismatch = qinv_norm * torch.clamp(kappa * rho - (rho - r - r_s), min=0.0)
    delta2 = torch.as_tensor(system.noise.tv_ball(mismatch.numpy())).reshape(rows, N)
    return CellBounds(delta1, delta2, kappa.reshape(rows, N), certified, method)
