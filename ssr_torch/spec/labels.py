"""ε-inflated, conservative letter sets L(B_ε(y)) (DESIGN §5; paper §4, τ̄(q, x̂')).

For an output point y and ε ≥ 0 (Euclidean distance in output space) every atomic proposition
gets a status:

* ``MUST`` (2): the closed ball B_ε(y) lies inside the region: every letter of the ball has it;
* ``NONE`` (0): the ball certainly misses the region: no letter of the ball has it;
* ``MAY``  (1): otherwise.

Soundness: a status may be MAY where the exact answer is MUST or NONE (the letter set then
grows, which only makes τ̄ larger and the robust value smaller), never the converse.
Boxes are decided exactly. For a polytope P = {z : Hz ≤ b}, MUST is exact
(H_i·y + ε‖H_i‖ ≤ b_i ∀i), and NONE is decided by a dual certificate: for every λ ≥ 0,

    dist(y, P) ≥ λᵀ(Hy − b) / ‖Hᵀλ‖

(for z ∈ P, λᵀH(y − z) ≥ λᵀ(Hy − b) and λᵀH(y − z) ≤ ‖Hᵀλ‖‖y − z‖), with equality for the KKT
multipliers of the projection of y on P. Those are supported on at most p linearly independent
rows S, where λ_S = (H_S H_Sᵀ)⁺(H_S y − b_S); so the maximum of the bound over all row sets
|S| ≤ min(p, m), clamped to λ ≥ 0, is the exact distance. Whatever the rounding of λ, the bound
holds for the λ actually used, so only its evaluation needs a slack. This runs on the cells the
single-half-space tests leave open, for polytopes with at most :data:`MAX_FACE_SETS` row sets
(otherwise those cells stay MAY).

All comparisons run in float64 and must clear a slack of ``(p + 8)·eps(dtype of y)`` times the
magnitudes involved, so points that are (numerically) on a boundary get MAY. Consequently, with
ε = 0 a point farther than that slack from every region boundary gets exactly one letter.
"""

from __future__ import annotations

import functools
import itertools
import math
from typing import Mapping, Sequence

import torch

from ssr_torch.errors import InputError
from ssr_torch.spec.dfa import DFA
from ssr_torch.spec.regions import Box, Polytope, Region

__all__ = ["NONE", "MAY", "MUST", "MAX_FACE_SETS", "ap_status", "letter_masks", "successor_masks"]

NONE, MAY, MUST = 0, 1, 2

_CHUNK_POINTS = 1 << 20  # points per chunk of ap_status (float64 temporaries ~ chunk · p · 8 B)
_CHUNK_ELEMS = 1 << 25  # elements per chunk of successor_masks' float32 product
_CHUNK_CERT = 1 << 22  # elements (points · row sets · p) per chunk of the distance certificate
MAX_FACE_SETS = 4096  # row sets |S| ≤ min(p, m) of a polytope for the exact NONE test


def _check_eps(eps: float) -> float:
    try:
        e = float(eps)
    except (TypeError, ValueError):
        raise InputError("spec.eps", f"ε must be a number, got {eps!r}") from None
    if not math.isfinite(e) or e < 0:
        raise InputError("spec.eps", f"ε must be finite and ≥ 0, got {e}")
    return e


def _box_status(y: torch.Tensor, eps: float, box: Box, rtol: float) -> tuple[torch.Tensor, ...]:
    """(must, none) BoolTensors [n] for float64 points y [n, p]."""
    lo, hi = box.bounds(y)
    scale = y.abs() + torch.maximum(lo.abs(), hi.abs()) + eps  # [n, p]
    tol = rtol * scale
    must = ((y - lo - eps >= tol) & (hi - y - eps >= tol)).all(dim=-1)
    gap = torch.clamp(torch.maximum(lo - y, y - hi), min=0.0)  # per-axis distance to the box
    dist = torch.linalg.vector_norm(gap, dim=-1)
    none = dist - eps > rtol * scale.amax(dim=-1)
    return must, none


def _n_row_sets(poly: Polytope) -> int:
    m = len(poly.H)
    return sum(math.comb(m, t) for t in range(1, min(poly.dim, m) + 1))


@functools.lru_cache(maxsize=64)
def _row_sets(poly: Polytope) -> tuple[torch.Tensor, torch.Tensor]:
    """All row sets S, |S| ≤ s = min(p, m), padded to s: idx [K, s], M [K, s, s] (float64, CPU).

    M = (H_S H_Sᵀ)⁺ in the leading |S| × |S| block, zero elsewhere (padded rows get λ = 0).
    """
    m, p = len(poly.H), poly.dim
    s = min(p, m)
    sets = [c for t in range(1, s + 1) for c in itertools.combinations(range(m), t)]
    H = torch.tensor(poly.H, dtype=torch.float64)
    idx = torch.tensor([c + (c[0],) * (s - len(c)) for c in sets], dtype=torch.long)
    M = torch.zeros(len(sets), s, s, dtype=torch.float64)
    for k, c in enumerate(sets):
        hs = H[list(c)]
        M[k, :len(c), :len(c)] = torch.linalg.pinv(hs @ hs.T)
    return idx, M


def _certified_miss(y: torch.Tensor, eps: float, poly: Polytope, rtol: float) -> torch.Tensor:
    """BoolTensor [n]: max_S λ_Sᵀ(Hy − b) − ε‖Hᵀλ_S‖ clears its rounding slack (see module doc).

    y: float64 points [n, p]. Temporaries [chunk, K] per row of S, K row sets.
    """
    out = torch.zeros(y.shape[0], dtype=torch.bool, device=y.device)
    if y.shape[0] == 0 or _n_row_sets(poly) > MAX_FACE_SETS:
        return out
    idx, M = (t.to(y.device) for t in _row_sets(poly))
    H, b = poly.matrices(y)  # [m, p], [m]
    nrm = torch.linalg.vector_norm(H, dim=-1)  # [m]
    K, s = idx.shape
    Hs = H[idx]  # [K, s, p]
    # loops over s and p only: every operand is a [c, K] slice
    chunk = max(1, _CHUNK_CERT // (K * s))
    for start in range(0, y.shape[0], chunk):
        yc = y[start:start + chunk]
        res = yc @ H.T - b  # [c, m]
        mag = yc.abs() @ H.abs().T + b.abs() + eps * nrm  # [c, m]
        r = [res[:, idx[:, j]] for j in range(s)]  # s × [c, K]
        lam = [sum(M[:, i, j] * r[j] for j in range(s)).clamp_(min=0.0) for i in range(s)]
        num = sum(lam[i] * r[i] for i in range(s))  # λᵀ(Hy − b)
        den = sum(sum(lam[i] * Hs[:, i, d] for i in range(s)) ** 2
                  for d in range(H.shape[1])).sqrt_()  # ‖Hᵀλ‖
        slack = rtol * sum(lam[i] * mag[:, idx[:, i]] for i in range(s))
        out[start:start + chunk] = (num - eps * den > slack).any(dim=-1)
    return out


def _visibly_met(y: torch.Tensor, eps: float, poly: Polytope) -> torch.Tensor:
    """BoolTensor [n]: y ∈ P, or y's projection on one facet's plane lies in P within ε.

    Then dist(y, P) ≤ ε (up to rounding), no certificate can exist, and the cell stays MAY;
    this only saves work (a wrong answer here could only leave a cell MAY, which is sound).
    """
    H, b = poly.matrices(y)  # [m, p], [m]
    res = y @ H.T - b  # [n, m]
    sq = (H * H).sum(-1)  # [m]
    z = y[:, None, :] - (res / sq)[:, :, None] * H  # projections on the planes, [n, m, p]
    on_face = ((z @ H.T - b) <= 1e-12 * (1 + b.abs())).all(-1)  # [n, m]
    near = res.abs() <= eps * sq.sqrt()  # ‖y − z‖ ≤ ε
    return (res <= 0).all(-1) | (on_face & near).any(-1)


def _poly_status(y: torch.Tensor, eps: float, poly: Polytope,
                 rtol: float) -> tuple[torch.Tensor, ...]:
    """(must, none) BoolTensors [n] for float64 points y [n, p]."""
    H, b = poly.matrices(y)  # [m, p], [m]
    nrm = torch.linalg.vector_norm(H, dim=-1)  # [m]
    s = y @ H.T  # [n, m]
    tol = rtol * (y.abs() @ H.abs().T + b.abs() + eps * nrm)
    must = (b - s - eps * nrm >= tol).all(dim=-1)
    none = (s - eps * nrm - b > tol).any(dim=-1)
    open_ = (~must & ~none).nonzero().squeeze(-1)
    open_ = open_[~_visibly_met(y[open_], eps, poly)]
    none[open_] = _certified_miss(y[open_], eps, poly, rtol)
    return must, none


def ap_status(y: torch.Tensor, eps: float, regions: Mapping[str, Region],
              aps: Sequence[str]) -> torch.Tensor:
    """Status of every AP at every point.

    Args:
        y: Tensor[N, p] of output points h(x̃) (float32 or float64, any device).
        eps: ε ≥ 0, radius of the closed Euclidean ball around each point.
        regions: region of every AP (see :func:`~ssr_torch.spec.regions.make_regions`).
        aps: AP names in letter-bit order (``dfa.aps``).

    Returns:
        Int8Tensor[k, N] on y's device with entries NONE=0, MAY=1, MUST=2 (k = len(aps)).
    """
    e = _check_eps(eps)
    if not isinstance(y, torch.Tensor) or not y.is_floating_point() or y.dim() != 2:
        raise InputError("spec.points", "points must be a floating-point tensor of shape [N, p]")
    n, p = y.shape
    missing = [a for a in aps if a not in regions]
    if missing:
        raise InputError("spec.regions", f"no region for atomic propositions {missing}")
    for a in aps:
        if regions[a].dim != p:
            raise InputError(f"spec.regions.{a}", f"the region has dimension {regions[a].dim} "
                                                  f"but the points have dimension {p}")
    if n and not bool(torch.isfinite(y).all()):
        raise InputError("spec.points", "points must be finite")
    rtol = (p + 8) * torch.finfo(y.dtype).eps
    out = torch.full((len(aps), n), MAY, dtype=torch.int8, device=y.device)
    for start in range(0, n, _CHUNK_POINTS):
        y64 = y[start:start + _CHUNK_POINTS].to(torch.float64)
        for i, a in enumerate(aps):
            region = regions[a]
            if isinstance(region, Box):
                must, none = _box_status(y64, e, region, rtol)
            elif isinstance(region, Polytope):
                must, none = _poly_status(y64, e, region, rtol)
            else:
                raise InputError(f"spec.regions.{a}", f"not a region: {type(region).__name__}")
            row = out[i, start:start + _CHUNK_POINTS]
            row[none] = NONE
            row[must] = MUST
    return out


def letter_masks(status: torch.Tensor) -> torch.Tensor:
    """Possible letters per point.

    Args:
        status: IntTensor[k, N] from :func:`ap_status`.

    Returns:
        BoolTensor[2^k, N]: letter α (bit i ⇔ AP i) is possible at n iff for every AP i,
        status MUST ⇒ bit i set and status NONE ⇒ bit i unset. Every column has ≥ 1 letter.
    """
    if not isinstance(status, torch.Tensor) or status.dim() != 2 or status.is_floating_point():
        raise InputError("spec.status", "status must be an integer tensor of shape [k, N]")
    k, n = status.shape
    if k > 16:
        raise InputError("spec.status", f"{k} atomic propositions exceed the limit of 16")
    if status.numel() and (int(status.min()) < NONE or int(status.max()) > MUST):
        raise InputError("spec.status", "status entries must be 0 (NONE), 1 (MAY) or 2 (MUST)")
    letters = torch.arange(1 << k, device=status.device)
    mask = torch.ones((1 << k, n), dtype=torch.bool, device=status.device)
    for i in range(k):
        bit = ((letters >> i) & 1).bool()[:, None]  # [2^k, 1]
        must = (status[i] == MUST)[None, :]  # [1, N]
        none = (status[i] == NONE)[None, :]
        mask &= torch.where(bit, ~none, ~must)
    return mask


def successor_masks(dfa: DFA, letters_possible: torch.Tensor) -> torch.Tensor:
    """τ̄(q, ·) as masks: out[q, q', n] = ∃ possible α at n with τ(q, α) = q'.

    Args:
        dfa: the automaton, over the same APs (bit order) as the letters.
        letters_possible: BoolTensor[2^k, N] from :func:`letter_masks`.

    Returns:
        BoolTensor[Q, Q, N] on the letters' device. Computed as a 0/1 float32 product
        onehot(τ)[Q·Q, 2^k] @ letters[2^k, N] (exact: sums of ≤ 2^16 ones), chunked over N.
    """
    if (not isinstance(letters_possible, torch.Tensor) or letters_possible.dim() != 2
            or letters_possible.shape[0] != dfa.n_letters):
        raise InputError("spec.letters", f"letter masks must have shape [{dfa.n_letters}, N]")
    dev = letters_possible.device
    q_count, n = dfa.n_states, letters_possible.shape[1]
    delta = dfa.delta_tensor(dev)  # [Q, A]
    targets = torch.arange(q_count, device=dev)
    onehot = (delta[:, None, :] == targets[None, :, None]).reshape(q_count * q_count, -1)
    onehot = onehot.to(torch.float32)  # [Q·Q, A], row q·Q + q'
    out = torch.empty((q_count * q_count, n), dtype=torch.bool, device=dev)
    chunk = max(1, _CHUNK_ELEMS // (q_count * q_count + dfa.n_letters))
    for start in range(0, n, chunk):
        lp = letters_possible[:, start:start + chunk].to(torch.float32)
        out[:, start:start + chunk] = (onehot @ lp) > 0.5
    return out.reshape(q_count, q_count, n)
