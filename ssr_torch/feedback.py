"""Design of the feedback interface û = ũ + K(x̂ − x̃) and of the relation's shape D (DESIGN §4).

Nothing here is trusted: every gain and shape it proposes is analysed afterwards by
:func:`ssr_torch.similarity.stage2_linear` (LTI) or :func:`ssr_torch.similarity.cell_bounds`
(nonlinear, sound interval bounds). The methods, picked by name (``abstraction.design``):

=========  =============================================================================
LTI
``lmi``    the convex program of :func:`lmi_candidates` (a line search over the contraction
           κ, one semidefinite program per κ), every candidate analysed exactly (default)
``pinv``   K = −t·B⁺A, t ∈ [0, 1]: the exact optimum for an invertible B with D fixed
nonlinear  (input-affine models, constant ∂f/∂u = B)
``lmi``    the convex program on the linearisation at the grid centre gives D and K0; a gain
           per cell then cancels the Jacobian's variation (default)
``lqr``    an LQR design at the grid centre gives K0 and D = P/λ_min(P)
=========  =============================================================================
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from typing import Callable, Dict, List, Optional, Sequence

import numpy as np
import torch

from .errors import InfeasibleError, InputError
from .grid import Grid
from .similarity import (Stage2, relation_halfwidth, relation_metric, rounding_radius,
                         stage2_linear, stage2_nonlinear_rho)
from .systems import LinearParametricSystem, ParameterSet

__all__ = ["LmiCandidate", "lmi_candidates", "feedback_gain_linear", "nonlinear_feedback",
           "constant_input_matrix", "point_jacobians", "LINEAR_DESIGNS", "NONLINEAR_DESIGNS"]


@dataclass(frozen=True)
class LmiCandidate:
    """One solution of the convex program for a fixed κ (whitened coordinates z = L⁻¹x).

    Attributes:
        kappa: the contraction imposed, ‖A + BK‖ ≤ κ in the norm of E.
        P: [n, n] the relation E = {z : zᵀP⁻¹z ≤ 1}, so D ∝ P⁻¹.
        Kw: [m, n] the whitened gain (K = Kw L⁻¹).
        value: the optimum: ε2² (δ2 = 0 mode) or β², the squared rounding radius in E (ε2 given).
    """

    kappa: float
    P: np.ndarray
    Kw: np.ndarray
    value: float

    def shape(self) -> np.ndarray:
        """D = P⁻¹·λ_max(P): the relation's shape normalised to λ_min(D) = 1."""
        D = np.linalg.inv(self.P)
        D = (D + D.T) / 2
        return D / np.linalg.eigvalsh(D).min()


def lmi_candidates(A: np.ndarray, B: np.ndarray, corners: np.ndarray, budget: np.ndarray,
                   out: np.ndarray, eps2: Optional[float], kappas: Sequence[float],
                   shape: Optional[np.ndarray] = None) -> List[LmiCandidate]:
    """Feedback gain and relation shape as a convex program, one per κ (extends DESIGN §4).

    In whitened coordinates z = L⁻¹x let E = {z : zᵀP⁻¹z ≤ 1} be the relation (its radius
    absorbed in P = ρ²D⁻¹) and Y = K_w P. For a fixed κ every requirement is a linear matrix
    inequality in (P, Y):

    - contraction ‖A + BK_w‖_E ≤ κ:     [[κ²P, AP + BY], [(AP + BY)ᵀ, P]] ⪰ 0 (each A given);
    - rounding ‖c‖_E ≤ β at the corners c of the rounding box (r + r_s):  [[β², cᵀ], [c, P]] ⪰ 0;
    - budget sup_E |(K_w z)_i| ≤ b_i:   [[b_i², Y_i], [Y_iᵀ, P]] ⪰ 0;
    - output sup_E ‖CLz‖ ≤ ε2:          (CL) P (CL)ᵀ ⪯ ε2² I.

    δ2 = 0 needs κ + β ≤ 1 (:func:`ssr_torch.similarity.stage2_linear`): with ``eps2=None``
    β = 1 − κ is imposed and ε2² minimised; with ε2 given, β² is minimised (the mismatch
    κρ − (ρ − r − r_s) is then smallest for this κ). Solved with Clarabel through cvxpy, the
    program compiled once and re-solved per κ.

    Args:
        A: [V, n, n] or [n, n] whitened dynamics L⁻¹AL (V vertices: one K for all of them);
        B: [n, m] whitened input matrix L⁻¹B; corners: [C, n] whitened rounding-box corners;
        budget: [m] bounds on |K_w z| over E; out: [p, n] = CL;
        shape: optional [n, n] fixed D (then P = s·D⁻¹ with s free).
    Returns: the candidates whose program was solved (possibly none).
    """
    import cvxpy as cp

    A = np.asarray(A, dtype=np.float64)
    A = A[None] if A.ndim == 2 else A
    n, m, p = A.shape[1], B.shape[1], out.shape[0]
    Y = cp.Variable((m, n))
    t = cp.Variable(nonneg=True)
    if shape is None:
        P = cp.Variable((n, n), symmetric=True)
        cons = [P >> 1e-10 * np.eye(n)]
    else:
        s = cp.Variable(nonneg=True)
        P0 = np.linalg.inv(np.asarray(shape, dtype=np.float64))
        P = s * ((P0 + P0.T) / 2)
        cons = [s >= 1e-10]
    k2 = cp.Parameter(nonneg=True)
    b2 = cp.Parameter(nonneg=True)
    for Av in A:
        AK = Av @ P + B @ Y
        cons.append(cp.bmat([[k2 * P, AK], [AK.T, P]]) >> 0)
    for i in range(m):
        cons.append(cp.bmat([[np.array([[float(budget[i]) ** 2]]), Y[i:i + 1, :]],
                             [Y[i:i + 1, :].T, P]]) >> 0)
    lim = cp.reshape(b2 if eps2 is None else t, (1, 1), order="C")
    for c in np.asarray(corners, dtype=np.float64):
        cons.append(cp.bmat([[lim, c[None, :]], [c[:, None], P]]) >> 0)
    bound = t if eps2 is None else float(eps2) ** 2
    cons.append(out @ P @ out.T << bound * np.eye(p))
    prob = cp.Problem(cp.Minimize(t), cons)
    found = []
    for k in kappas:
        k2.value, b2.value = float(k) ** 2, max(1.0 - float(k), 0.0) ** 2
        try:
            with warnings.catch_warnings():  # "may be inaccurate": every result is re-analysed
                warnings.simplefilter("ignore", UserWarning)
                prob.solve(solver="CLARABEL")
        except cp.error.SolverError:
            continue
        if prob.status not in ("optimal", "optimal_inaccurate") or Y.value is None:
            continue
        Pv = np.asarray(P.value, dtype=np.float64)
        Pv = (Pv + Pv.T) / 2
        if not np.all(np.isfinite(Pv)) or np.linalg.eigvalsh(Pv).min() <= 0:
            continue
        found.append(LmiCandidate(float(k), Pv, Y.value @ np.linalg.inv(Pv), float(t.value)))
    return found


def _whitened(system, A: np.ndarray, B: np.ndarray, grid: Grid, snap: Optional[int]):
    """(L⁻¹AL, L⁻¹B, corners of the r + r_s box in whitened coordinates, C L)."""
    L = system.noise.chol
    Linv = np.linalg.inv(L)
    corners = grid.rounding_vertices(1.0 + (0.0 if snap is None else 1.0 / snap))
    return Linv @ A @ L, Linv @ B, corners @ Linv.T, system.C @ L


def _kappa_grid(eps2) -> np.ndarray:
    return np.linspace(0.0, 0.99, 34) if eps2 is None else np.linspace(0.0, 1.5, 31)


def _refine(best: float, grid: np.ndarray, eps2) -> np.ndarray:
    step = grid[1] - grid[0]
    hi = 0.995 if eps2 is None else grid[-1] + step
    return np.clip(np.linspace(best - step, best + step, 9), 0.0, hi)


def _lti_evaluate(system, grid, eps2, snap, K, D, budget, shrink=True) -> Optional[Stage2]:
    """The exact stage-2 analysis of one (K, D), or None when it is not valid.

    With ε2 given, K is scaled down to the budget where it breaks it, or (``shrink``) the
    relation is shrunk instead, to the largest radius within the budget or to the rounding error
    r + r_s (best when κ ≥ 1: the mismatch κρ − (ρ − r − r_s) grows with ρ); the certificate then
    reports the smaller ε2. The option with the smallest (δ2, ε2) is kept.
    """
    tries = [(eps2, K)]
    if eps2 is not None:
        L = system.noise.chol
        Q, Qinv = relation_metric(L, D)
        gains = np.linalg.norm(K @ L @ Qinv, axis=1)
        out_gain = float(np.linalg.norm(system.C @ L @ Qinv, 2))
        rho_max = float(np.min(np.asarray(budget) / np.maximum(gains, 1e-300)))
        tries.append((eps2, K * min(1.0, rho_max * out_gain / float(eps2))))
        if shrink:
            need = rounding_radius(grid, L, 1.0 + (0.0 if snap is None else 1.0 / snap), Q)
            for rho in (rho_max * (1 - 1e-9), need * (1 + 1e-9)):
                if rho * out_gain < float(eps2):
                    tries.append((rho * out_gain, K))
    options = []
    for e, k in tries:
        try:
            options.append(stage2_linear(system, grid, e, snap=snap, K=k, D=D, budget=budget))
        except (InputError, InfeasibleError):
            pass
    if not options:
        return None
    return min(options, key=lambda st: (st.delta2, st.eps2))


def _lti_lmi(system: LinearParametricSystem, grid: Grid, eps2, budget, snap, D, shrink=True):
    Aw, Bw, corners, out = _whitened(system, system.A, system.B, grid, snap)
    bw = 0.999 * np.asarray(budget)  # the solver's tolerance must not break the exact check
    best = None
    kappas = _kappa_grid(eps2)
    for _ in range(2):  # a coarse grid of κ, then a finer one around the best
        for cand in lmi_candidates(Aw, Bw, corners, bw, out, eps2, kappas, shape=D):
            K = cand.Kw @ np.linalg.inv(system.noise.chol)
            st = _lti_evaluate(system, grid, eps2, snap, K, cand.shape() if D is None else D,
                               budget, shrink)
            if st is not None and (best is None or (st.delta2, st.eps2) < (best[1].delta2,
                                                                            best[1].eps2)):
                best = (cand.kappa, st)
        if best is None:
            break
        kappas = _refine(best[0], kappas, eps2)
    if best is None:
        raise InfeasibleError("abstraction.feedback", "the convex program for K and D has no "
                              "solution within the budget with a valid relation; raise "
                              "abstraction.feedback or abstraction.eps2 (or refine the grid)")
    return best[1].K, best[1]


def _lti_pinv(system: LinearParametricSystem, grid: Grid, eps2, budget, snap, D, steps=2001):
    base = -np.linalg.pinv(system.B) @ system.A
    best = None
    for t in np.linspace(0.0, 1.0, steps):
        st = _lti_evaluate(system, grid, eps2, snap, t * base, D, budget)
        if st is not None and (best is None or (st.delta2, st.eps2) < (best.delta2, best.eps2)):
            best = st
    if best is None:
        raise InfeasibleError("abstraction.feedback", "no feedback gain fits the budget with a "
                              "valid relation; raise abstraction.feedback or abstraction.eps2")
    return best.K, best


#: LTI design methods: (system, grid, eps2, budget, snap, D) → (K, Stage2)
LINEAR_DESIGNS: Dict[str, Callable] = {"lmi": _lti_lmi, "pinv": _lti_pinv}


def feedback_gain_linear(system: LinearParametricSystem, grid: Grid, eps2: Optional[float],
                         budget, snap: Optional[int] = None, D=None, method: str = "lmi"):
    """A gain K (and, for ``lmi`` without a given D, a relation shape) for an LTI model.

    Minimises ε2 with δ2 = 0 (``eps2=None``) or δ2 for the given ε2, with sup over the relation
    of |K(x̂ − x̃)| within ``budget`` per input axis. With ε2 given the relation may come out
    smaller than ε2 allows (the certificate then reports the smaller ε2) when that keeps K within
    the budget at a better δ2. Returns (K [m, n], Stage2), the latter the exact analysis.

    Raises:
        InputError: an unknown ``method`` (``abstraction.design``).
        InfeasibleError: no gain within the budget gives a valid relation.
    """
    if method not in LINEAR_DESIGNS:
        raise InputError("abstraction.design", f"must be one of {sorted(LINEAR_DESIGNS)} for "
                         f"linear systems, got {method!r}")
    return LINEAR_DESIGNS[method](system, grid, eps2, np.asarray(budget, dtype=np.float64),
                                  snap, None if D is None else np.asarray(D, dtype=np.float64))


# --------------------------------------------------------------------------------------------
# Nonlinear, input-affine models: one shape D, a gain per cell.
# --------------------------------------------------------------------------------------------


def constant_input_matrix(system, grid: Grid, half=None) -> np.ndarray:
    """B with f(x, u; θ0) = g(x) + B u on the grid box enlarged by ``half`` [n] (the half-widths
    of the relation's bounding box: every x̂ related to a cell) and the input box, or an
    InputError.

    The feedback interface relies on Δ = f0(x̂, ũ + Ke) − f0(x̃, ũ) = g(x̂) − g(x̃) + BKe
    (DESIGN §4), which holds when ∂f0/∂u is one constant matrix on a convex set holding every
    x̂ and x̃: checked soundly with an interval Jacobian over both boxes (its width must be
    exactly zero).
    """
    from . import intervals as I

    pad = np.zeros(system.state_dim) if half is None else np.asarray(half, dtype=np.float64)
    x = I.Interval(torch.as_tensor(grid.lo - pad, dtype=torch.float64)[None],
                   torch.as_tensor(grid.hi + pad, dtype=torch.float64)[None])
    u = I.Interval(torch.as_tensor(system.input_lo, dtype=torch.float64)[None],
                   torch.as_tensor(system.input_hi, dtype=torch.float64)[None])
    th0 = torch.as_tensor(system.theta0, dtype=torch.float64)
    try:
        Ju = I.jacobian_bound(lambda uu, xx: system.mean(xx, uu, th0), u, x)[0]  # [n, m]
    except (TypeError, NotImplementedError, AttributeError, ValueError, RuntimeError):
        raise InputError("abstraction.interface", "feedback needs a model that runs on "
                         "intervals (certified Jacobian bounds)") from None
    if not torch.equal(Ju.lo, Ju.hi):
        raise InputError("abstraction.interface", "feedback for nonlinear models needs f affine "
                         "in u with a constant input matrix (∂f/∂u varies over the boxes)")
    return Ju.lo.numpy()


def point_jacobians(system, x: torch.Tensor) -> torch.Tensor:
    """∂f0/∂x at the points x [N, n] (any input: the model is input affine), [N, n, n]."""
    th0 = torch.as_tensor(system.theta0, dtype=torch.float64)
    u = torch.as_tensor((system.input_lo + system.input_hi) / 2, dtype=torch.float64)
    xs = x.detach().double().clone().requires_grad_(True)
    out = system.mean(xs, u.expand(x.shape[0], -1), th0.expand(x.shape[0], -1))
    rows = [torch.autograd.grad(out[:, i].sum(), xs, retain_graph=i + 1 < out.shape[1])[0]
            for i in range(out.shape[1])]
    return torch.stack(rows, dim=1).detach()


def _centre_lqr(system, grid, eps2, budget, snap, D, J0, B, lqr_weight):
    from scipy.linalg import solve_discrete_are

    L = system.noise.chol
    Aw0, Bw = np.linalg.solve(L, J0 @ L), np.linalg.solve(L, B)
    m = B.shape[1]
    P = solve_discrete_are(Aw0, Bw, np.eye(system.state_dim), lqr_weight * np.eye(m))
    P = (P + P.T) / 2
    Kw0 = -np.linalg.solve(lqr_weight * np.eye(m) + Bw.T @ P @ Bw, Bw.T @ P @ Aw0)
    return Kw0 @ np.linalg.inv(L), (P / np.linalg.eigvalsh(P).min() if D is None else D)


def _centre_lmi(system, grid, eps2, budget, snap, D, J0, B, lqr_weight):
    """The LTI convex program on the linearisation f0 ≈ J0 x + B u, scored exactly as LTI."""
    n = system.state_dim
    lin = LinearParametricSystem(A=J0, B=B, noise=system.noise,
                                 theta_set=ParameterSet.box(np.zeros(n), np.zeros(n)),
                                 theta0=np.zeros(n), input_lo=system.input_lo,
                                 input_hi=system.input_hi, C=system.C)
    try:
        K0, st = _lti_lmi(lin, grid, eps2, budget, snap, D, shrink=False)
    except InfeasibleError:
        raise InfeasibleError("abstraction.feedback", "the convex program on the linearisation "
                              "at the grid centre has no solution within the budget; raise "
                              "abstraction.feedback or abstraction.eps2") from None
    return K0, st.D if st.D is not None else np.eye(n)


@dataclass(frozen=True)
class NonlinearFeedback:
    """The relation and gains of :func:`nonlinear_feedback`: D [n, n] and Q = D^{1/2}, K_cells
    [N, m, n], the constant input matrix B [n, m], ρ, the rounding radii r and r_s, and
    feedback [m] (sup over the relation of |K(x̂ − x̃)| per input)."""

    D: np.ndarray
    Q: np.ndarray
    K_cells: torch.Tensor
    B: np.ndarray
    rho: float
    r: float
    r_s: float
    feedback: np.ndarray


#: nonlinear design methods of K0 and D at the grid centre
NONLINEAR_DESIGNS: Dict[str, Callable] = {"lmi": _centre_lmi, "lqr": _centre_lqr}

#: the fractions t of the Jacobian cancellation tried per cell
_CANCEL_STEPS = torch.linspace(0.0, 1.0, 21, dtype=torch.float64)


def nonlinear_feedback(system, grid: Grid, centres: torch.Tensor, eps2: float, budget,
                       snap: Optional[int] = None, D=None, lqr_weight: float = 1e3,
                       method: str = "lmi"):
    """The feedback interface of an input-affine nonlinear model: a relation shape D and a gain
    per cell, computed as one batched program.

    ``method`` designs K0 and D on the linearisation at the grid's centre J0 (see the module's
    table; ``lqr`` uses the weights I and ``lqr_weight``·I). Each cell's gain then cancels a
    fraction t of its Jacobian's difference from J0 in the input directions,
    K(t) = K0 + t·B⁺(J0 − J(x̃)) (whitened), with t on a grid in [0, 1]: the t with the smallest
    ‖Q L⁻¹(J(x̃) + BK)LQ⁻¹‖₂ at the centre among those within the budget, and K scaled down
    where even that breaks it, so sup over the relation of |K(x̂ − x̃)| ≤ ``budget``. Soundness
    does not depend on these choices: :func:`ssr_torch.similarity.cell_bounds` bounds κ over
    each cell's relation box for whatever K and D result.

    Args:
        system: an input-affine nonlinear model (constant ∂f/∂u, checked).
        grid: the state grid.
        centres: [N, n] the cell centres.
        eps2: the ε2 allowed.
        budget: [m] the part of each input's half range reserved for K(x̂ − x̃).
        snap: the kernel's snapping order (None: unsnapped).
        D: a given relation shape (None: the design's).
        lqr_weight: the input weight of ``method="lqr"``.
        method: ``lmi`` or ``lqr``.
    Returns:
        a :class:`NonlinearFeedback`.
    """
    if method not in NONLINEAR_DESIGNS:
        raise InputError("abstraction.design", f"must be one of {sorted(NONLINEAR_DESIGNS)} for "
                         f"nonlinear systems, got {method!r}")
    B = constant_input_matrix(system, grid)
    L = system.noise.chol
    Linv = np.linalg.inv(L)
    m = B.shape[1]
    b = np.broadcast_to(np.asarray(budget, dtype=np.float64), (m,)).copy()
    mid = torch.as_tensor((grid.lo + grid.hi) / 2, dtype=torch.float64)[None]
    J0 = point_jacobians(system, mid)[0].numpy()
    K0, D = NONLINEAR_DESIGNS[method](system, grid, eps2, b, snap,
                                      None if D is None else np.asarray(D, dtype=np.float64),
                                      J0, B, lqr_weight)
    Q, Qinv = relation_metric(L, D)
    rho, eps2, r, r_s = stage2_nonlinear_rho(system, grid, eps2, 0.0, Q=Q, snap=snap)
    constant_input_matrix(system, grid, relation_halfwidth(L, rho, Qinv))  # x̂ beyond the grid

    T = lambda a: torch.as_tensor(a, dtype=torch.float64)  # noqa: E731
    J = point_jacobians(system, centres.cpu())  # [N, n, n]
    cancel = T(np.linalg.pinv(B)) @ (T(J0) - J)  # [N, m, n]: B⁺(J0 − J), = Bw⁺(Aw0 − Aw) L⁻¹
    LQ, QLinv = T(L @ Qinv), T(Q @ Linv)
    bt = T(b)
    best_k = best_K = None
    for t in _CANCEL_STEPS:
        K = T(K0) + t * cancel
        fits = (rho * torch.linalg.vector_norm(K @ LQ, dim=-1) <= bt).all(dim=-1)  # [N]
        kap = torch.linalg.matrix_norm(QLinv @ (J + T(B) @ K) @ LQ, ord=2)
        kap = torch.where(fits, kap, torch.full_like(kap, float("inf")))
        if best_k is None:
            best_k, best_K = kap, K
        else:
            better = kap < best_k
            best_k = torch.where(better, kap, best_k)
            best_K = torch.where(better[:, None, None], K, best_K)
    K = best_K
    gains = rho * torch.linalg.vector_norm(K @ LQ, dim=-1)  # [N, m]
    scale = torch.clamp(bt / gains.clamp(min=1e-300), max=1.0).amin(dim=-1)  # [N]
    K = K * scale[:, None, None]
    feedback = (gains * scale[:, None]).amax(dim=0).numpy()
    return NonlinearFeedback(np.asarray(D), Q, K, B, rho, r, r_s, feedback)
