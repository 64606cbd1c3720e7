"""ε and δ of the sub-simulation relations (paper Thms 1 and 3, DESIGN §2–§4).

Stage 1 relates the parametric model M(θ) to the nominal model M̂ (θ = θ0) with ε1 = 0 and δ1;
stage 2 relates the grid model M̃ to M̂ with ε2 and δ2; Thm 3 composes them,
ε = ε1 + ε2 and δ = δ1 + δ2.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Optional

import numpy as np

from .errors import InfeasibleError, InputError
from .grid import Grid
from .systems import LinearParametricSystem

__all__ = ["tv_gaussian", "delta1_linear", "Stage2", "stage2_linear", "compose", "rounding_radius"]


def tv_gaussian(g):
    """Total-variation distance of N(m1, Σ) and N(m2, Σ) with g = ‖m1 − m2‖_Σ.

    tv(g) = 1 − 2Φ(−g/2) = erf(g / (2√2)) (paper eq. (global_delta)). Works on floats and arrays.
    """
    g = np.asarray(g, dtype=np.float64)
    from scipy.special import erf

    out = erf(g / (2.0 * math.sqrt(2.0)))
    return float(out) if out.ndim == 0 else out


def delta1_linear(system: LinearParametricSystem) -> float:
    """δ1 of Thm 1 for x⁺ = Ax + Bu + Eθ + w: max over the vertices v of Θ of tv(‖E(v − θ0)‖_Σ).

    ‖E(θ − θ0)‖_Σ is convex in θ, so its sup over the polytope Θ sits at a vertex.
    """
    shifts = (system.theta_set.vertices - system.theta0) @ system.E.T  # [V, n]
    return float(np.max(tv_gaussian(system.noise.norm(shifts))))


@dataclass(frozen=True)
class Stage2:
    """Result of the stage-2 analysis (grid model M̃ against the nominal model M̂).

    Attributes:
        rho: radius of the relation R2 = {‖x̂ − x̃‖_Σ ≤ ρ}.
        eps2: sup over R2 of the output distance, ρ·‖C L‖₂.
        delta2: δ2 (a constant for an LTI nominal model).
        r: max whitened norm of the rounding error of Π (half the whitened cell diagonal).
        r_s: max whitened norm of the mean snapping (0 for the exact kernel).
        contraction: ‖L⁻¹ A L‖₂.
    """

    rho: float
    eps2: float
    delta2: float
    r: float
    r_s: float
    contraction: float


def rounding_radius(grid: Grid, chol: np.ndarray, fraction: float = 1.0) -> float:
    """max over the box [−f·h/2, f·h/2]^d of ‖L⁻¹e‖₂ (a convex function: at a corner).

    f = 1 gives r (the rounding of Π); f = 1/s gives r_s (snapping of order s).
    """
    corners = grid.rounding_vertices(fraction)
    return float(np.max(np.linalg.norm(np.linalg.solve(chol, corners.T), axis=0)))


def stage2_linear(system: LinearParametricSystem, grid: Grid, eps2: Optional[float],
                  r_s: float = 0.0) -> Stage2:
    """ε2/δ2 of the gridding of the LTI nominal model (DESIGN §4).

    With ŵ = w̃ + γ2 where γ2 shrinks the mean mismatch Δ = A(x̂ − x̃) just enough,
    δ2 = tv(max(0, κρ − (ρ − r − r_s))), κ = ‖L⁻¹AL‖₂, because sup_{R2} ‖Δ‖_Σ ≤ κρ.

    Args:
        eps2: the output error ε2 to allow (then ρ = ε2/‖CL‖₂ and δ2 follows), or ``None`` for
            the smallest ε2 with δ2 = 0, ρ = (r + r_s)/(1 − κ).
        r_s: the extra rounding of a snapped kernel (0 for the exact and dense kernels).
    Raises:
        InputError: ε2 below the grid's rounding error (no relation can hold).
        InfeasibleError: δ2 = 0 asked for but κ ≥ 1.
    """
    L = system.noise.chol
    Linv = np.linalg.inv(L)
    kappa = float(np.linalg.norm(Linv @ system.A @ L, 2))
    out_gain = float(np.linalg.norm(system.C @ L, 2))
    r = rounding_radius(grid, L)
    need = r + r_s
    if eps2 is None:
        if kappa >= 1.0:
            raise InfeasibleError(
                "abstraction.eps2",
                f"δ2 = 0 is unreachable: ‖L⁻¹AL‖₂ = {kappa:.4g} ≥ 1 (no contraction); "
                "set abstraction.eps2 to a number to get δ2 > 0",
            )
        rho = need / (1.0 - kappa)
        return Stage2(rho, rho * out_gain, 0.0, r, r_s, kappa)
    eps2 = float(eps2)
    if not math.isfinite(eps2) or eps2 <= 0:
        raise InputError("abstraction.eps2", f"must be a positive number or null, got {eps2}")
    rho = eps2 / out_gain
    if rho < need:
        raise InputError(
            "abstraction.eps2",
            f"{eps2:.4g} is smaller than the grid's rounding error {need * out_gain:.4g} "
            "(refine grid.cells or raise abstraction.eps2)",
        )
    delta2 = tv_gaussian(max(0.0, kappa * rho - (rho - need)))
    return Stage2(rho, eps2, delta2, r, r_s, kappa)


def compose(eps1: float, delta1, eps2: float, delta2):
    """Thm 3: (ε, δ) = (ε1 + ε2, δ1 + δ2); δ may be arrays that broadcast."""
    return eps1 + eps2, np.asarray(delta1) + np.asarray(delta2)
