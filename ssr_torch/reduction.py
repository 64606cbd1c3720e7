"""Reduced-order relations: a linear plant certified through a low-dimensional grid (DESIGN §13).

The plant x⁺ = A x + B u + E θ + G v (v ~ N(0, I_q), θ ∈ Θ, y = C x; its noise covariance
G Gᵀ may be singular) is related to a reduced model of dimension k < n,

    x̂⁺ = Â x̂ + B̂ û + Ê θ + ĉ + H G v,        ŷ = Ĉ x̂ = [I_p 0] x̂,

by the interface u = û + Q (x̂ − x̂_r) + K e and the error e = x − x_r − P (x̂ − x̂_r), where
(x_r, u_r) is an equilibrium of the plant at θ0, AP + BQ = PÂ and CP = Ĉ. The error obeys

    e⁺ = (A + BK) e + R ξ̂ + (B − PB̂)(û − u_r) + (I − PH) E (θ − θ0) + (I − PH) G v,

(ξ̂ = x̂ − x̂_r, R = AP + BQ − PÂ ≈ 0), and the relation is the ellipsoid eᵀ X⁻¹ e ≤ 1: it stays
invariant whenever ‖v‖ ≤ r_v (:func:`invariant_ellipsoid`), which fails with probability
δ_r = P(χ²_q > r_v²) per step, and ‖y − ŷ‖ = ‖C e‖ ≤ ε_r = √λmax(C X Cᵀ). The reduced model
keeps Θ: its stage 1 (Thm 3, δ1 from Ê = H E) and stage 2 (the grid) are the package's usual
ones, and Thm 2 adds (ε_r, δ_r) to theirs. :class:`ReducedController` runs the grid controller
on x̂ and acts on the n-dimensional plant. The sources: van Huijgevoort and Haesaert,
*Similarity quantification for linear stochastic systems: a coupling compensator approach*
(Automatica 2022) and their toolbox SySCoRe (``ModelReduction.m``, ``ComputeProjection.m``,
``ComputeDelta_intPQRK.m``); the invariance test here is the Lyapunov form of the same
S-procedure, with a truncated noise ball instead of their box.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Any, Optional, Sequence

import numpy as np
import torch

from .errors import InfeasibleError, InputError
from .grid import Grid
from .refinement import state_letters
from .systems import (GaussianNoise, LinearDynamics, LinearParametricSystem, ParameterSet,
                      as_matrix, as_vector, box_vertices, require_gaussian)

__all__ = ["NoiseGain", "FullOrderPlant", "ReducedOrder", "ReducedController", "reduce_linear",
           "reduce_for", "reach_box",
           "balanced_truncation", "interface_projection", "invariant_ellipsoid",
           "truncation_radius"]


# --------------------------------------------------------------------------------------------
# The plant
# --------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class NoiseGain:
    """w = G v with v ~ N(0, I_q): a Gaussian noise whose covariance G Gᵀ may be singular.

    Attributes:
        chol: G [n, q] (the name of :class:`GaussianNoise`'s factor: what a simulation
            multiplies q standard normals by).
        given: (G, V) as the user gave them where v ~ N(0, V) and ``chol`` is the float
            product G·chol(V) (:meth:`exact_cov` is then G V Gᵀ in rationals); None: G = chol,
            V = I.
    """

    chol: np.ndarray
    given: Optional[tuple] = field(default=None, compare=False, repr=False)

    def __post_init__(self) -> None:
        G = as_matrix(self.chol, "system.noise_gain")
        if not np.all(np.isfinite(G)):
            raise InputError("system.noise_gain", "must be finite")
        object.__setattr__(self, "chol", G)

    @classmethod
    def of(cls, gain, cov=None) -> "NoiseGain":
        """w = G v with v ~ N(0, V) (``cov`` V [q, q], a :class:`GaussianNoise`'s checks; None:
        I_q): the factor G·chol(V) for simulations, G and V kept for :meth:`exact_cov`."""
        G = cls(gain).chol
        if cov is None:
            return cls(G)
        V = GaussianNoise(cov)
        if V.dim != G.shape[1]:
            raise InputError("system.noise_cov", f"with system.noise_gain it is the covariance "
                             f"of v in w = G v: {G.shape[1]}x{G.shape[1]}, got {V.dim}x{V.dim}")
        return cls(G @ V.chol, given=(G, V.cov))

    def exact_cov(self) -> list:
        """Σ = G V Gᵀ [n, n] in exact rationals of the floats given (G Gᵀ of ``chol`` without
        ``given``): the covariance the user's plant has, not its float product."""
        from .rational import dot, fractions, vec_mat

        G, V = (self.chol, None) if self.given is None else self.given
        Gq = fractions(G)
        GV = Gq if V is None else [vec_mat(r, fractions(V)) for r in Gq]  # rows of G V
        return [[dot(r, c) for c in Gq] for r in GV]

    @property
    def dim(self) -> int:
        return self.chol.shape[0]

    @property
    def cov(self) -> np.ndarray:
        return self.chol @ self.chol.T

    def sample(self, count: int, generator: torch.Generator) -> torch.Tensor:
        """``count`` draws of w = G v, [count, n] float64 (a simulation's)."""
        G = torch.as_tensor(self.chol, dtype=torch.float64)
        return torch.randn(count, G.shape[1], generator=generator, dtype=torch.float64) @ G.T


@dataclass(frozen=True)
class FullOrderPlant(LinearDynamics):
    """x⁺ = A x + B u + E θ + c + G v,  y = C x,  v ~ N(0, I_q),  θ ∈ Θ,  u ∈ [u_lo, u_hi].

    The plant of a reduced-order run (DESIGN §13): what the Monte Carlo check simulates. Its
    noise may be singular (BAS 7-D: rank 4 in 7 dimensions), so it is not gridded itself.

    Args:
        A [n, n], B [n, m], E [n, p] (None: I), C [o, n] (None: I): the matrices above.
        noise: the :class:`NoiseGain` G, or a :class:`GaussianNoise` (its Cholesky factor).
        theta_set, theta0: Θ and the nominal θ0 ∈ Θ.
        input_lo, input_hi: the input box U.
        name: a label.
        offset: the constant c (None: 0).
    """

    A: np.ndarray
    B: np.ndarray
    noise: Any
    theta_set: ParameterSet
    theta0: np.ndarray
    input_lo: np.ndarray
    input_hi: np.ndarray
    E: Optional[np.ndarray] = None
    C: Optional[np.ndarray] = None
    name: str = "linear"
    offset: Optional[np.ndarray] = None

    def __post_init__(self) -> None:
        # the same checks (and messages) as a LinearParametricSystem with a unit noise
        n = as_matrix(self.A, "system.A").shape[0]
        ref = LinearParametricSystem(A=self.A, B=self.B, E=self.E, C=self.C,
                                     noise=GaussianNoise(np.eye(n)), theta_set=self.theta_set,
                                     theta0=self.theta0, input_lo=self.input_lo,
                                     input_hi=self.input_hi, offset=self.offset)
        # a uniform noise's chol is the relations' scale diag(r), not a Gaussian factor
        require_gaussian(self.noise, "a reduced-order plant (DESIGN §13)")
        # a covariance Σ keeps Σ itself for exact_cov (the open loop's Σ), the factor L for
        # the simulation and the relations
        noise = (self.noise if isinstance(self.noise, NoiseGain)
                 else NoiseGain.of(np.eye(n), self.noise.cov))
        if noise.dim != n:
            raise InputError("system.noise_gain", f"must have {n} rows (the state's dimension), "
                             f"got {noise.dim}")
        for k in ("A", "B", "E", "C", "theta0", "input_lo", "input_hi", "offset"):
            object.__setattr__(self, k, getattr(ref, k))
        object.__setattr__(self, "noise", noise)


# --------------------------------------------------------------------------------------------
# The building blocks (each a pure function of matrices)
# --------------------------------------------------------------------------------------------

def dlqr(A: np.ndarray, B: np.ndarray, Qc: np.ndarray, R: np.ndarray) -> np.ndarray:
    """The discrete LQR gain F of u = −F x for x⁺ = Ax + Bu, cost xᵀQc x + uᵀR u, [m, n]."""
    import scipy.linalg as sla  # here: ``import ssr_torch`` stays light

    S = sla.solve_discrete_are(A, B, Qc, R)
    return np.linalg.solve(R + B.T @ S @ B, B.T @ S @ A)


def balanced_truncation(A: np.ndarray, B: np.ndarray, C: np.ndarray, k: int) -> tuple:
    """(V [n, k], W [k, n], Hankel singular values [n]) of the square-root balanced truncation
    of the stable x⁺ = Ax + Bw, y = Cx: the reduced model is (W A V, W B, C V), W V = I.

    Raises:
        InfeasibleError: A not Schur stable.
    """
    if np.max(np.abs(np.linalg.eigvals(A))) >= 1:
        raise InfeasibleError("abstraction.reduce_balance_weight", "the loop balanced for the "
                              "reduction is not stable (give a positive weight: an LQR loop)")
    n = A.shape[0]
    import scipy.linalg as sla

    Wc = sla.solve_discrete_lyapunov(A, B @ B.T)
    Wo = sla.solve_discrete_lyapunov(A.T, C.T @ C)
    # the Gramians are PSD; a jitter far below their scale keeps Cholesky defined
    jit = 1e-13 * max(np.trace(Wc), np.trace(Wo)) / n
    Lc = np.linalg.cholesky(Wc + jit * np.eye(n))
    Lo = np.linalg.cholesky(Wo + jit * np.eye(n))
    U, s, Vt = np.linalg.svd(Lo.T @ Lc)
    if s[k - 1] <= 1e-12 * s[0]:
        raise InfeasibleError("abstraction.reduce_to", f"the system has only "
                              f"{int(np.sum(s > 1e-12 * s[0]))} significant Hankel singular "
                              f"values: reduce to fewer dimensions")
    S = np.diag(s[:k] ** -0.5)
    return Lc @ Vt[:k].T @ S, S @ U[:, :k].T @ Lo.T, s


def interface_projection(A: np.ndarray, B: np.ndarray, C: np.ndarray, Ah: np.ndarray,
                         Ch: np.ndarray) -> tuple:
    """(P [n, k], Q [m, k]) solving AP + BQ = PÂ and CP = Ĉ in the least-squares sense: (P, Q,
    R = AP + BQ − PÂ, max |CP − Ĉ|). Both residuals are charged (R in the error's bounded terms,
    CP − Ĉ in ε_r), so an inexact solution costs ε, never soundness; it is exact when m ≥ p.

    The unknowns vec(P), vec(Q) satisfy (I ⊗ A − Âᵀ ⊗ I) vec P + (I ⊗ B) vec Q = 0 and
    (I ⊗ C) vec P = vec Ĉ (column-major vec; SySCoRe's ``ComputeProjection`` solves the same).
    """
    n, k, m, p = A.shape[0], Ah.shape[0], B.shape[1], C.shape[0]
    top = np.hstack([np.kron(np.eye(k), A) - np.kron(Ah.T, np.eye(n)), np.kron(np.eye(k), B)])
    bottom = np.hstack([np.kron(np.eye(k), C), np.zeros((p * k, m * k))])
    rhs = np.concatenate([np.zeros(n * k), Ch.T.reshape(-1)])
    sol = np.linalg.lstsq(np.vstack([top, bottom]), rhs, rcond=None)[0]
    P = sol[:n * k].reshape(k, n).T
    Q = sol[n * k:].reshape(k, m).T
    return P, Q, A @ P + B @ Q - P @ Ah, float(np.max(np.abs(C @ P - Ch)))


def truncation_radius(delta: float, dof: int) -> float:
    """r with P(‖v‖ > r) = δ for v ~ N(0, I_dof) (the χ² tail)."""
    from scipy.stats import chi2

    return math.sqrt(float(chi2.isf(delta, dof)))


def _minkowski(shapes: Sequence[np.ndarray], n: int) -> np.ndarray:
    """S with E(S) ⊇ E(S_1) ⊕ … ⊕ E(S_j) (E(S) = {S^{1/2} z : ‖z‖ ≤ 1}, S ⪰ 0): Σ S_i / p_i with
    p_i ∝ √tr S_i (Cauchy–Schwarz on the support functions; the trace-optimal weights)."""
    shapes = [s for s in shapes if np.trace(s) > 0]
    if not shapes:
        return np.zeros((n, n))
    w = np.sqrt([np.trace(s) for s in shapes])
    return sum(s * (w.sum() / wi) for s, wi in zip(shapes, w))


def invariant_ellipsoid(M: np.ndarray, S: np.ndarray, C: np.ndarray,
                        lambdas: Optional[Sequence[float]] = None) -> tuple:
    """(X, λ): an ellipsoid E(X) with M E(X) ⊕ E(S) ⊆ E(X), chosen to make the output bound
    √λmax(C X Cᵀ) small.

    For λ ∈ (ρ(M)², 1), X = M X Mᵀ/λ + S/(1 − λ) (a discrete Lyapunov equation) gives it:
    E(MXMᵀ) ⊕ E(S) ⊆ E(MXMᵀ/λ + S/(1 − λ)) = E(X). The λ of a grid with the smallest bound
    is kept. X solves the equation for S + pad·I (pad ≪ ‖S‖), and X − MXMᵀ/λ − S/(1 − λ) is
    then checked positive definite with a margin above its rounding.

    Args:
        M: [n, n] the error's closed loop (Schur stable); S: [n, n] ⪰ 0 the bounded inputs'
            shape (:func:`_minkowski`); C: [o, n] the output map.
    Raises:
        InfeasibleError: M not stable, or no λ passes the check.
    """
    import scipy.linalg as sla

    n = M.shape[0]
    rho = float(np.max(np.abs(np.linalg.eigvals(M))))
    if rho >= 1:
        raise InfeasibleError("abstraction.reduce_weight", f"the error dynamics A + BK have "
                              f"spectral radius {rho:.4g} ≥ 1: no invariant relation")
    if lambdas is None:
        lo = rho * rho
        lambdas = lo + (1 - lo) * np.linspace(0.002, 0.998, 250)
    scale = max(float(np.linalg.norm(S, 2)), 1e-300)
    for pad in (1e-9, 1e-7, 1e-5):
        # X solves the equation for S + pad·I, so X − MXMᵀ/λ − S/(1 − λ) = pad/(1 − λ)·I up
        # to the solver's rounding; X ≻ 0 even where S is singular
        Sp = S + pad * scale * np.eye(n)
        best = None
        for lam in lambdas:
            X = sla.solve_discrete_lyapunov(M / math.sqrt(lam), Sp / (1 - lam))
            X = (X + X.T) / 2
            out = float(np.max(np.linalg.eigvalsh(C @ X @ C.T)))
            if best is None or out < best[0]:
                best = (out, lam, X)
        _, lam, X = best
        resid = X - M @ X @ M.T / lam - S / (1 - lam)
        margin = float(np.min(np.linalg.eigvalsh((resid + resid.T) / 2)))
        # the residual's own rounding, a multiple of n·u times the norms that formed it
        noise = 64 * n * np.finfo(float).eps * (np.linalg.norm(X, 2) * (1 + np.linalg.norm(M, 2)
                                                                        ** 2 / lam)
                                                 + scale / (1 - lam))
        if margin > noise:
            return X, float(lam)
    raise InfeasibleError("abstraction.reduce_to", "the invariance check of the reduced-order "
                          "relation failed numerically")


# --------------------------------------------------------------------------------------------
# The reduction
# --------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class ReducedOrder:
    """A reduced model with its relation to the plant (DESIGN §13).

    Attributes:
        plant: the :class:`FullOrderPlant` (n-dimensional) the certificate holds for.
        reduced: the k-dimensional :class:`LinearParametricSystem` that is gridded (Θ the
            plant's; its input box Û; its offset ĉ).
        P [n, k], Q [m, k], K [m, n], H [k, n]: the projection, the interface's reference
            and error gains, the noise map (B̂_w = H G).
        x_ref [n], xr_ref [k], u_ref [m]: the equilibrium (x_r, u_r) of the plant at θ0 and
            the reduced state x̂_r with Ĉ x̂_r = C x_r.
        X: [n, n] the relation eᵀ X⁻¹ e ≤ 1.
        eps: ε_r = sup ‖C e‖ over the relation.
        delta: δ_r per step, P(‖v‖ > noise_radius) for v ~ N(0, I_q) (plus the total
            variation of the rounding-level correlations dropped from Σ̂, about 10⁻¹⁴).
        noise_radius: r_v; lam: the S-procedure's λ.
        feedback_max: [m] sup |K e| over the relation; reference_max: [m] sup |Q ξ̂| over
            the reach.
        reach: (lo, hi), the box of reduced states x̂ the relation's bounds assumed (ξ̂ in
            Q ξ̂ and R ξ̂); a certificate needs it to hold every x̂ the stage-2 relation lets a
            grid state reach (:func:`reach_box`).
        hankel: the Hankel singular values of the balanced closed loop.
        residual: max |AP + BQ − PÂ| (charged in the error's bounded terms).
        output_residual: max |CP − Ĉ| (charged in ε_r over the reach).
    """

    plant: FullOrderPlant
    reduced: LinearParametricSystem
    reach: tuple
    P: np.ndarray
    Q: np.ndarray
    K: np.ndarray
    H: np.ndarray
    x_ref: np.ndarray
    xr_ref: np.ndarray
    u_ref: np.ndarray
    X: np.ndarray
    eps: float
    delta: float
    noise_radius: float
    lam: float
    feedback_max: np.ndarray
    reference_max: np.ndarray
    hankel: np.ndarray = field(default_factory=lambda: np.zeros(0))
    residual: float = 0.0
    output_residual: float = 0.0

    @property
    def dim(self) -> int:
        return self.reduced.state_dim

    def error(self, x, xh) -> np.ndarray:
        """e = x − x_r − P (x̂ − x̂_r) for x [..., n], x̂ [..., k] (arrays or tensors)."""
        x, xh = np.asarray(x, dtype=np.float64), np.asarray(xh, dtype=np.float64)
        return x - self.x_ref - (xh - self.xr_ref) @ self.P.T

    @cached_property
    def _X_inv(self) -> np.ndarray:
        return np.linalg.inv(self.X)

    @cached_property
    def _to_reduced(self) -> np.ndarray:
        """[k, n] the X⁻¹-weighted left inverse of P (the error's least-norm projection)."""
        Xi = self._X_inv
        return np.linalg.solve(self.P.T @ Xi @ self.P, self.P.T @ Xi)

    def relation_value(self, x, xh) -> np.ndarray:
        """eᵀ X⁻¹ e (≤ 1: related), [...]."""
        e = self.error(x, xh)
        return np.einsum("...i,ij,...j->...", e, self._X_inv, e)

    def reduced_state(self, x) -> np.ndarray:
        """x̂ minimising the relation's norm of e for the plant state x [..., n], [..., k]."""
        return self.xr_ref + (np.asarray(x, dtype=np.float64) - self.x_ref) @ self._to_reduced.T

    def related_states(self, x, field_name: str) -> np.ndarray:
        """The reduced states [T, k] of plant states x [T, n], refusing (``field_name``) the
        first one the relation does not cover."""
        x = np.asarray(x, dtype=np.float64)
        xh = self.reduced_state(x)
        value = self.relation_value(x, xh)
        if np.any(value > 1.0):
            i = int(np.argmax(value))
            raise InputError(field_name, f"{x[i].tolist()} is not related to any reduced state "
                             f"(its error has relation norm² {value[i]:.4g} > 1): the "
                             "certificate covers the plant states x_r + P(x̂ − x̂_r) + e with "
                             "eᵀX⁻¹e ≤ 1")
        return xh

    def full_state(self, xh) -> np.ndarray:
        """x = x_r + P (x̂ − x̂_r) (e = 0) for x̂ [..., k], [..., n]."""
        return self.x_ref + (np.asarray(xh, dtype=np.float64) - self.xr_ref) @ self.P.T

    def related_point(self, x, field_name: str = "tracking.points") -> np.ndarray:
        """The reduced state of a plant state x [n], refusing one the relation does not cover."""
        x = as_vector(x, field_name, self.plant.state_dim)
        return self.related_states(x[None], field_name)[0]

    def record(self) -> dict:
        """The reduction's numbers for result.json."""
        return {"dim": self.dim, "eps": self.eps, "delta": self.delta,
                "noise_radius": self.noise_radius, "noise_dof": int(self.plant.noise.chol.shape[1]),
                "lambda": self.lam, "feedback_max": self.feedback_max.tolist(),
                "reference_max": self.reference_max.tolist(),
                "input_box": {"lo": self.reduced.input_lo.tolist(),
                              "hi": self.reduced.input_hi.tolist()},
                "u_ref": self.u_ref.tolist(), "x_ref": self.x_ref.tolist(),
                "hankel": self.hankel.tolist(), "projection_residual": self.residual,
                "output_residual": self.output_residual,
                "P": self.P.tolist(), "Q": self.Q.tolist(), "K": self.K.tolist(),
                "H": self.H.tolist(), "A": self.reduced.A.tolist(), "B": self.reduced.B.tolist(),
                "E": self.reduced.E.tolist(), "offset": self.reduced.offset.tolist(),
                "noise_cov": self.reduced.noise.cov.tolist()}


def check_saved(reduction: ReducedOrder, path: Path) -> None:
    """Refuse a saved run whose ``reduction.json`` differs from ``reduction`` (rebuilt from the
    config): its controller was certified with that relation, not this one.

    Raises:
        InputError: the file is missing or a number differs (relative 10⁻⁹).
    """
    path = Path(path)
    if not path.exists():
        raise InputError("run_dir", f"{path.parent} has no reduction.json: its controller "
                         "cannot be paired with a reduced-order relation")
    saved = json.loads(path.read_text(encoding="utf-8"))
    now = reduction.record()
    for key, value in now.items():
        old = saved.get(key)
        same = (old == value if isinstance(value, (str, dict)) or value is None else
                old is not None and np.shape(old) == np.shape(value)
                and np.allclose(old, value, rtol=1e-9, atol=1e-300))
        if not same:
            raise InputError("run_dir", f"the reduced-order relation rebuilt from the config "
                             f"differs from the run's reduction.json in {key!r}: the config or "
                             "the package changed since the run")


def _segments(M: np.ndarray, half: np.ndarray) -> list:
    """The shapes of the segments M[:, j]·[−h_j, h_j] (a box's image, as Minkowski terms)."""
    return [np.outer(M[:, j], M[:, j]) * h * h for j, h in enumerate(half) if h > 0]


def _output_coordinates(Ch: np.ndarray, Sh: np.ndarray) -> np.ndarray:
    """T [k, k] with Ĉ T⁻¹ = [I_p 0]: the first p reduced coordinates are the outputs, the
    others are uncorrelated with them under the reduced noise Σ̂ and have unit variance."""
    p, k = Ch.shape
    L = np.linalg.cholesky(Sh)
    import scipy.linalg as sla

    rest = sla.null_space(Ch @ L).T  # [k − p, k], orthonormal rows ⟂ (C L)ᵀ
    T = np.vstack([Ch, rest @ np.linalg.inv(L)])
    if np.linalg.matrix_rank(T) < k:
        raise InfeasibleError("abstraction.reduce_to", "the reduced output map has rank "
                              "below the output's dimension")
    return T


def reduce_linear(plant: FullOrderPlant, k: int, grid: Grid, *, delta: float = 1e-5,
                  weight: float = 0.001, balance_weight: Optional[float] = 0.3, u_ref=None,
                  input_box=None, reach=None) -> ReducedOrder:
    """The reduced model of dimension k and its relation to ``plant`` (DESIGN §13).

    1. K = −F(``weight``), F(w) the LQR gain of (A, B) with state weight CᵀC (plus 10⁻⁶ I) and
       input weight w; the loop A − BF(``balance_weight``) with inputs [B G] and output C is
       balanced and truncated to k states (SySCoRe's ``ModelReduction``, which uses one gain
       for both): Â, B̂, Ĉ and H (so B̂_w = H G). The reference term Q ξ̂ of the interface then
       carries about −F(``balance_weight``)·P.
    2. P, Q from AP + BQ = PÂ, CP = Ĉ (:func:`interface_projection`).
    3. Coordinates with Ĉ = [I_p 0] (:func:`_output_coordinates`), the equilibrium (x_r, u_r)
       at θ0 and x̂_r = (C x_r, 0).
    4. The relation: E(X) invariant for the error dynamics with v truncated to ‖v‖ ≤ r_v
       (δ_r = ``delta``), û within Û, θ within Θ's bounding box and ξ̂ within the reach;
       the input box Û around u_r is the largest that keeps u = û + Qξ̂ + Ke inside U.

    Args:
        plant: the n-dimensional plant; k: the reduced dimension (p ≤ k < n).
        grid: the reduced model's grid (its box is the default reach).
        delta: δ_r, the per-step probability that the truncated noise breaks the relation.
        weight: the LQR input weight of K (smaller: a stiffer error loop, a smaller ε_r).
        balance_weight: the LQR input weight of the loop that is balanced (None: the open
            loop, A must be stable); smaller: a reduced model that is itself a stiffer loop,
            whose reference term Q ξ̂ takes more of U.
        u_ref: [m] the input of the equilibrium (None: the centre of ``input_box`` or of U).
        input_box: (lo, hi) of Û if given (``grid.input_lo/hi``), checked against the budget;
            None: the largest box centred at u_ref that the budget allows.
    Raises:
        InputError: k, delta, weight, u_ref or the input box out of range (the field named).
        InfeasibleError: no stable loop, no equilibrium, or no input left for û.
    """
    n, m, o = plant.state_dim, plant.input_dim, plant.output_dim
    if not isinstance(k, (int, np.integer)) or isinstance(k, bool) or not o <= k < n:
        raise InputError("abstraction.reduce_to", f"must be an integer with {o} ≤ k < {n} (the "
                         f"outputs' and the state's dimensions), got {k!r}")
    if not 0 < float(delta) < 1:
        raise InputError("abstraction.reduce_delta", f"must lie strictly between 0 and 1, got "
                         f"{delta}")
    for name, w in (("reduce_weight", weight), ("reduce_balance_weight", balance_weight)):
        if w is not None and not (float(w) > 0 and math.isfinite(float(w))):
            raise InputError(f"abstraction.{name}", f"must be a positive number, got {w}")
    if weight is None:
        raise InputError("abstraction.reduce_weight", "must be a positive number, got None")
    if grid.dim != k:
        raise InputError("grid.cells", f"has {grid.dim} axes but the reduced model has {k} "
                         "(abstraction.reduce_to)")
    A, B, C, E, G = plant.A, plant.B, plant.C, plant.E, plant.noise.chol
    ulo, uhi = plant.input_lo, plant.input_hi
    if input_box is not None:
        blo, bhi = (np.asarray(v, dtype=np.float64) for v in input_box)
        if np.any(blo < ulo) or np.any(bhi > uhi) or np.any(blo > bhi):
            raise InputError("grid.input_lo", "the reduced input box must lie inside the "
                             "plant's input box, lo ≤ hi")
    u_ref = ((ulo + uhi) / 2 if input_box is None else (blo + bhi) / 2) if u_ref is None \
        else as_vector(u_ref, "abstraction.reduce_input_ref", m)
    if np.any(u_ref < ulo) or np.any(u_ref > uhi):
        raise InputError("abstraction.reduce_input_ref", f"{u_ref.tolist()} lies outside the "
                         "input box")
    # 1. the loop and the balanced truncation
    Qc = C.T @ C + 1e-6 * np.eye(n)
    K = -dlqr(A, B, Qc, float(weight) * np.eye(m))
    Fb = np.zeros((m, n)) if balance_weight is None else \
        dlqr(A, B, Qc, float(balance_weight) * np.eye(m))
    V, W, hsv = balanced_truncation(A - B @ Fb, np.hstack([B, G]), C, k)
    Ah, Bh, Ch, H = W @ (A - B @ Fb) @ V, W @ B, C @ V, W
    # 2. the interface
    P, Q, R, _ = interface_projection(A, B, C, Ah, Ch)
    # 3. output coordinates and the equilibrium
    Sh = H @ G @ G.T @ H.T
    if np.min(np.linalg.eigvalsh(Sh)) <= 1e-14 * np.trace(Sh):
        raise InfeasibleError("abstraction.reduce_to", "the reduced noise H G Gᵀ Hᵀ is "
                              "singular: the noise does not reach every reduced direction")
    T = _output_coordinates(Ch, Sh)
    Ti = np.linalg.inv(T)
    Ah, Bh, Ch, H, P, Q = T @ Ah @ Ti, T @ Bh, Ch @ Ti, T @ H, P @ Ti, Q @ Ti
    R = R @ Ti
    Ch = np.round(Ch, 12)  # exactly [I_p 0] up to rounding: the labels read the first p axes
    I = np.eye(n)
    # an equilibrium at (u_r, θ0): (I − A) x_r = B u_r + E θ0 + c (least squares: I − A may be
    # singular, an integrator, and still hold one)
    rhs = B @ u_ref + E @ plant.theta0 + plant.offset
    x_ref = np.linalg.lstsq(I - A, rhs, rcond=None)[0]
    if np.abs((I - A) @ x_ref - rhs).max() > 1e-9 * max(1.0, float(np.abs(rhs).max())):
        raise InfeasibleError("abstraction.reduce_input_ref", f"the plant has no equilibrium "
                              f"at u_r = {u_ref.tolist()} (I − A is singular and B u_r + E θ0 + c "
                              "is not in its range): choose another reduce_input_ref")
    xr_ref = np.concatenate([C @ x_ref, np.zeros(k - o)])
    Eh = H @ E
    offset = xr_ref - Ah @ xr_ref - Bh @ u_ref - Eh @ plant.theta0
    # 4. the relation and the input budget
    r_v = truncation_radius(float(delta), G.shape[1])
    N = (I - P @ H) @ G
    M = A + B @ K
    t_half = np.maximum(np.abs(plant.theta_set.lo - plant.theta0),
                        np.abs(plant.theta_set.hi - plant.theta0))
    box = (grid.lo, grid.hi) if reach is None else tuple(np.asarray(v, dtype=np.float64)
                                                          for v in reach)
    xi_half = np.maximum(np.abs(box[0] - xr_ref), np.abs(box[1] - xr_ref))
    reference = np.abs(Q) @ xi_half  # sup |Q ξ̂| over the reach
    half_u = np.minimum(u_ref - ulo, uhi - u_ref)
    fixed = ([N @ N.T * r_v * r_v] + _segments((I - P @ H) @ E, t_half)
             + _segments(R, xi_half))

    def relation(b):
        S = _minkowski(fixed + _segments(B - P @ Bh, b), n)
        X, lam = invariant_ellipsoid(M, S, C)
        return X, lam, np.sqrt(np.einsum("mi,ij,mj->m", K, X, K)) * (1 + 1e-9)

    if input_box is not None:  # Û given: it need not be centred at u_r
        # û − u_r ranges over [blo − u_r, bhi − u_r] ⊂ ±h: the error's input term with h
        h = np.maximum(np.abs(blo - u_ref), np.abs(bhi - u_ref))
        X, lam, fb = relation(h)
        # u = û + Q ξ̂ + K e inside U on both sides, for every û in [blo, bhi]
        over = np.maximum(bhi + fb + reference - uhi, ulo - (blo - fb - reference))
        if np.any(over > 0):
            i = int(np.argmax(over))
            raise InputError("grid.input_lo", f"input axis {i}: Û = [{blo[i]:.6g}, "
                             f"{bhi[i]:.6g}] with |K e| ≤ {fb[i]:.4g} over the relation and "
                             f"|Q ξ̂| ≤ {reference[i]:.4g} over the reach leaves U = "
                             f"[{ulo[i]:g}, {uhi[i]:g}] by {over[i]:.4g}: narrow "
                             "grid.input_lo/hi")
    else:
        # the largest Û = u_r ± s·(room) with Û + |K e| + |Q ξ̂| inside U (|K e| grows with Û:
        # bisection on s)
        room = half_u - reference
        if np.any(room <= 0):
            i = int(np.argmin(room))
            raise InfeasibleError("abstraction.reduce_to", f"input axis {i}: |Q ξ̂| reaches "
                                  f"{reference[i]:.4g} over the reach (the grid box grown by "
                                  f"the stage-2 relation), all of the {half_u[i]:.4g} U leaves "
                                  "on the nearer side of u_r (a smaller grid box, or a larger "
                                  "abstraction.reduce_balance_weight)")

        def fits(s):
            X, lam, fb = relation(s * room)
            return bool(np.all(s * room + fb + reference <= half_u)), (X, lam, fb)

        ok, found = fits(1e-3)
        if not ok:
            fb = found[2]
            i = int(np.argmax(fb + reference - half_u))
            raise InfeasibleError("abstraction.reduce_to", f"input axis {i}: |K e| reaches "
                                  f"{fb[i]:.4g} over the relation and |Q ξ̂| {reference[i]:.4g} "
                                  f"over the reach, above the {half_u[i]:.4g} U leaves on the "
                                  "nearer side of u_r: no input is left for the reduced model (a "
                                  "larger abstraction.reduce_weight or reduce_delta, a smaller "
                                  "grid box)")
        lo_s, hi_s = 1e-3, 1.0
        ok1, top = fits(1.0)
        if ok1:
            lo_s, found = 1.0, top
        else:
            for _ in range(24):
                mid = math.sqrt(lo_s * hi_s)
                ok, res = fits(mid)
                lo_s, hi_s, found = (mid, hi_s, res) if ok else (lo_s, mid, found)
                if hi_s / lo_s < 1.01:
                    break
        b = lo_s * room
        X, lam, fb = found
    # y − ŷ = C e + (CP − Ĉ) ξ̂: CP = Ĉ has an exact solution only when m ≥ p (BAS 4-D:
    # one input, two outputs); the least-squares residual is charged over the reach
    Cres = C @ P - Ch
    eps = (float(np.sqrt(np.max(np.linalg.eigvalsh(C @ X @ C.T))))
           + float(np.linalg.norm(Cres, axis=0) @ xi_half)) * (1 + 1e-9)
    S_true = H @ G @ G.T @ H.T
    S_true = (S_true + S_true.T) / 2
    d = np.sqrt(np.diag(S_true))
    # the coordinates make Σ̂ block-diagonal (output block, unit block) up to rounding: the
    # rounding-level correlations (relative 10⁻¹⁴) are dropped, so a diagonal Σ̂ stays diagonal
    # and the grid is not re-made in whitened coordinates; the reduced model then has the noise
    # N(0, Sr) where x̂ gets N(0, S_true), and their total variation is charged to δ_r:
    # TV ≤ 3/2 ‖S^{-1/2} Sr S^{-1/2} − I‖_F (Devroye, Mehrabian, Reddad 2018, Thm 1.1)
    Sr = S_true.copy()
    Sr[np.abs(Sr) < 1e-14 * np.outer(d, d)] = 0.0
    Li = np.linalg.inv(np.linalg.cholesky(S_true))
    tv_noise = 0.0 if np.array_equal(Sr, S_true) else \
        1.5 * float(np.linalg.norm(Li @ Sr @ Li.T - np.eye(k), "fro")) * (1 + 1e-6) + 1e-300
    box_lo, box_hi = (blo, bhi) if input_box is not None else (u_ref - b, u_ref + b)
    reduced = LinearParametricSystem(
        A=Ah, B=Bh, E=Eh, C=Ch, noise=GaussianNoise(Sr),
        theta_set=plant.theta_set, theta0=plant.theta0, input_lo=box_lo, input_hi=box_hi,
        offset=offset)
    return ReducedOrder(plant=plant, reduced=reduced, reach=(box[0].copy(), box[1].copy()),
                        P=P, Q=Q, K=K, H=H, x_ref=x_ref,
                        xr_ref=xr_ref, u_ref=u_ref, X=X, eps=eps,
                        delta=float(delta) + tv_noise,
                        noise_radius=r_v, lam=lam, feedback_max=fb, reference_max=reference,
                        hankel=hsv, residual=float(np.max(np.abs(R))) if R.size else 0.0,
                        output_residual=float(np.max(np.abs(Cres))))


def reach_box(grid_system, grid: Grid, to_grid, stage2) -> tuple:
    """(lo, hi): a box of reduced states x̂ holding every x̂ related by stage 2 to a cell of
    ``grid`` (the abstraction's: in whitened coordinates z = T x̂ when ``to_grid`` is T).

    The cell centres span [lo + h/2, hi − h/2] in the grid's coordinates; the relation is
    ‖D^{1/2} L⁻¹ (x̂ − x̃)‖ ≤ ρ there (L the grid system's noise factor), so x̂ − x̃ lies in
    T⁻¹ L D^{-1/2} B(ρ), whose bounding box has half-widths ρ·‖row_i(T⁻¹ L D^{-1/2})‖.
    """
    from .similarity import relation_metric

    Ti = np.eye(grid.dim) if to_grid is None else np.linalg.inv(np.asarray(to_grid))
    _, Qinv = relation_metric(np.asarray(grid_system.noise.chol), stage2.D)
    half = stage2.rho * np.linalg.norm(Ti @ grid_system.noise.chol @ Qinv, axis=1)
    clo, chi = grid.lo + grid.width / 2, grid.hi - grid.width / 2
    corners = box_vertices(clo, chi) @ Ti.T
    lo, hi = corners.min(0) - half, corners.max(0) + half
    pad = 1e-12 * (np.abs(lo) + np.abs(hi) + 1.0)  # outward: the products above round
    return lo - pad, hi + pad


def covers(reach: tuple, need: tuple) -> bool:
    """Whether the box ``reach`` contains the box ``need`` ((lo, hi) each)."""
    return bool(np.all(np.asarray(reach[0]) <= need[0]) and np.all(np.asarray(reach[1]) >= need[1]))


def reduce_for(plant: FullOrderPlant, k: int, grid: Grid, options, snap=None,
               **kwargs) -> ReducedOrder:
    """:func:`reduce_linear` with ``reach`` from the stage-2 relation of its own reduced model
    on ``grid`` (two passes: the reduced model's dynamics and noise do not depend on ``reach``,
    so its stage 2 is the same in both).

    Args:
        plant, k, grid: as for :func:`reduce_linear`.
        options: the :class:`~ssr_torch.options.SsrOptions` of the certificate (its ``eps2``,
            ``relation_D``; the direct interface only).
        snap: the kernel's snapping order (:attr:`SolverOptions.snap_order`).
        kwargs: the other arguments of :func:`reduce_linear`.
    """
    from .coordinates import grid_coordinates
    from .similarity import stage2_linear

    if options.interface != "direct":
        raise InputError("abstraction.interface", "with abstraction.reduce_to the grid's "
                         "interface is direct (û = ũ; the plant's feedback is K e)")
    first = reduce_linear(plant, k, grid, **kwargs)
    sys_, g, T = grid_coordinates(first.reduced, grid)
    st2 = stage2_linear(sys_, g, options.eps2, snap=snap, D=options.relation_D)
    return reduce_linear(plant, k, grid, reach=reach_box(sys_, g, T, st2), **kwargs)


# --------------------------------------------------------------------------------------------
# The controller on the plant
# --------------------------------------------------------------------------------------------

class ReducedController:
    """The grid controller of the reduced model acting on the n-dimensional plant (DESIGN §13).

    At each step it reads the plant's x, applies u = û + Q (x̂ − x̂_r) + K e with û the grid
    controller's input for x̂, then maps the observed x⁺ to
    x̂⁺ = Â x̂ + B̂ û + Ê θ0 + ĉ + H (x⁺ − f(x, u; θ0)) (the reduced model's own noise
    H G v, and Ê(θ − θ0) of its parametric model), which the grid controller's stage-2 coupling
    then reads. The DFA reads the plant's output C x. Inside the certified domain u lies in U
    by the budget of :func:`reduce_linear`; outside it (the grid state left the grid, or the
    relation broke: events the certificate counts as failure) u is clipped to U.

    It has the interface :func:`ssr_torch.refinement.simulate` and
    :func:`ssr_torch.refinement.monte_carlo_check` use.

    Args:
        inner: the grid controller of the reduced model (:class:`~ssr_torch.Controller`).
        reduction: the :class:`ReducedOrder` it was certified with.
    """

    def __init__(self, inner, reduction: ReducedOrder) -> None:
        self.inner, self.reduction = inner, reduction
        r, t = reduction, dict(dtype=torch.float64)
        self.grid, self.inputs, self.policy = inner.grid, inner.inputs, inner.policy
        self.to_grid = r.H  # not None: trajectories are drawn in the grid's coordinates
        self._C = torch.as_tensor(r.plant.C, **t)
        self._rows: dict = {}  # the regions' rows on the plant (state_letters' cache)
        self._P, self._Q, self._K, self._H = (torch.as_tensor(v, **t) for v in (r.P, r.Q, r.K, r.H))
        self._xr, self._xhr = (torch.as_tensor(v, **t) for v in (r.x_ref, r.xr_ref))
        self._mean = r.reduced.nominal_mean  # x̂'s model, in x̂ (the inner may whiten)
        self._ulo = torch.as_tensor(r.plant.input_lo, **t)
        self._uhi = torch.as_tensor(r.plant.input_hi, **t)
        self.xh = self._x = self._u = self._uh = None
        self.clipped = None

    # coordinates: the grid's (the inner controller's) and the plant's
    def grid_state(self, x) -> torch.Tensor:
        x = torch.as_tensor(x, dtype=torch.float64)
        xh = torch.as_tensor(self.reduction.reduced_state(x.numpy()))
        return self.inner.grid_state(xh)

    def plant_state(self, z) -> torch.Tensor:
        xh = self.inner.plant_state(z)
        return torch.as_tensor(self.reduction.full_state(xh.numpy()))

    def _letters(self, x: torch.Tensor) -> torch.Tensor:
        """The letter of the plant's output C x (the DFA reads the plant, DESIGN §7)."""
        return state_letters(x, self._C, self.inner.aps, self.inner.regions, self._rows)

    def reset(self, x0) -> None:
        x0 = torch.as_tensor(x0, dtype=torch.float64)
        if x0.ndim != 2 or x0.shape[1] != self.reduction.plant.state_dim:
            raise InputError("x0", f"must be [T, {self.reduction.plant.state_dim}], got "
                             f"{tuple(x0.shape)}")
        xh = torch.as_tensor(self.reduction.related_states(x0.numpy(), "x0"))
        cell = self.inner.grid.locate(self.inner.grid_state(xh))
        if bool((cell < 0).any()):
            i = int(torch.nonzero(cell < 0)[0])
            raise InputError("x0", f"initial state {x0[i].tolist()}: its reduced state "
                             f"{xh[i].tolist()} (the one closest in the relation's norm) is "
                             "outside the reduced grid")
        self.inner.reset(xh)
        self.inner.q = self.inner.dfa_delta[self.inner.initial, self._letters(x0)]
        self.xh, self._pending = xh, False

    def step(self, x) -> torch.Tensor:
        if self.xh is None:
            raise RuntimeError("call reset(x0) first")
        if self._pending:
            self.observe(x)
        x = torch.as_tensor(x, dtype=torch.float64)
        uh = self.inner.step(self.xh)
        xi = self.xh - self._xhr
        e = x - self._xr - xi @ self._P.T
        u = uh + xi @ self._Q.T + e @ self._K.T
        clip = torch.minimum(torch.maximum(u, self._ulo), self._uhi)
        self.clipped = (clip != u).any(dim=-1)
        self._x, self._uh, self._u, self._pending = x, uh, clip, True
        return clip.clone()

    def observe(self, x_next) -> None:
        if not self._pending:
            raise RuntimeError("observe() follows a step()")
        x_next = torch.as_tensor(x_next, dtype=torch.float64)
        # the plant's innovation G v + E(θ − θ0), mapped into the reduced model
        innov = x_next - self.reduction.plant.nominal_mean(self._x, self._u)
        xh_next = self._mean(self.xh, self._uh) + innov @ self._H.T
        q = self.inner.q
        self.inner.observe(xh_next)
        self.inner.q = self.inner.dfa_delta[q, self._letters(x_next)]
        self.xh, self._x, self._pending = xh_next, x_next, False

    @property
    def q(self) -> torch.Tensor:
        return self.inner.q

    @property
    def done(self) -> torch.Tensor:
        return self.inner.done

    @property
    def out_of_domain(self):
        return self.inner.out_of_domain

    @property
    def relation(self) -> np.ndarray:
        """eᵀ X⁻¹ e per loop (≤ 1 while the reduced-order relation holds)."""
        return self.reduction.relation_value(self._x.numpy(), self.xh.numpy())

    def save_run(self, folder: Path) -> None:
        """``controller.npz`` (the grid controller of the reduced model) and
        ``reduction.json`` (the reduced model, P, Q, K, H, the reference) in ``folder``."""
        self.inner.save(Path(folder) / "controller.npz")
        (Path(folder) / "reduction.json").write_text(json.dumps(self.reduction.record(),
                                                                indent=1), encoding="utf-8")
