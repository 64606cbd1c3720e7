"""O-maximisation (DESIGN §10): the exact minimum of an expectation over an interval polytope.

The one algorithm under the ``sort`` backup (the joint polytope of a row) and the ``axis``
backup (one axis polytope per step, :meth:`~ssr_torch.imdp.kernel.IntervalKernel.axis_columns`):
start from the lower bounds, give the free mass to the outside state (value 0) up to its upper
bound, then to the successors by ascending value, each up to its upper bound (Givan et al.;
IntervalMDP.jl). Free mass that the upper bounds cannot take (only by rounding: the true
distribution lies in the polytope) is dropped, i.e. valued 0, which keeps the result a lower
bound.
"""

from __future__ import annotations

import torch

__all__ = ["o_maximise"]


def o_maximise(values: torch.Tensor, lower: torch.Tensor, upper: torch.Tensor,
               out_lower: torch.Tensor, out_upper: torch.Tensor) -> torch.Tensor:
    """min_p Σ_j p_j v_j over {P̲ ≤ p ≤ P̄, p_out ∈ [o̲, ō], Σ p = 1} with v_out = 0.

    O-maximisation: start from the lower bounds, give the rest 1 − ΣP̲ − o̲ to the outside state
    first (value 0), then to the successors by ascending value, each up to its P̄. Values must
    be ≥ 0 (they are: values of the product).

    Args:
        values: [..., R, S] (e.g. [L, R, S]); lower, upper: [R, S] (or broadcastable to
            ``values``); out_lower, out_upper: [R] (or broadcastable to ``values[..., 0]``).
    Returns:
        [..., R].
    """
    base = (values * lower).sum(dim=-1)
    rest = (1.0 - lower.sum(dim=-1) - out_lower).clamp(min=0.0)
    rest = (rest - (out_upper - out_lower)).clamp(min=0.0)  # what the outside cannot take
    v, perm = torch.sort(values, dim=-1)
    gap = (upper - lower).expand_as(values).gather(-1, perm)
    before = torch.cumsum(gap, dim=-1) - gap
    give = torch.minimum((rest[..., None] - before).clamp(min=0.0), gap)
    return base + (give * v).sum(dim=-1)


def o_maximise_small(values: torch.Tensor, lower: torch.Tensor, upper: torch.Tensor,
                     out_upper: torch.Tensor) -> torch.Tensor:
    """:func:`o_maximise` (with o̲ = 0) for short windows, laid out window-first: the order of
    the free mass from pairwise comparisons instead of a sort (W² elementwise passes over
    long contiguous vectors beat a sort of many rows of a few elements).

    The mass successor w receives before the others is decided by
    ``before_w = Σ_{w'} gap_w' · [x_w' < x_w, or x_w' = x_w and w' < w]`` (the position of w in
    a stable ascending sort), so the result equals :func:`o_maximise`'s up to rounding.

    Args:
        values: [..., W, C] (the window axis second to last); lower, upper: [W, C];
            out_upper: [C].
    Returns:
        [..., C].
    """
    W = values.shape[-2]
    gap = upper - lower  # [W, C]
    base = (values * lower).sum(dim=-2)
    rest = ((1.0 - lower.sum(dim=0)).clamp(min=0.0) - out_upper).clamp(min=0.0)  # [C]
    out = base
    for w in range(W):
        xw = values[..., w:w + 1, :]
        before = (values[..., :w, :] <= xw).to(values.dtype).mul_(gap[:w]).sum(dim=-2) \
            if w else torch.zeros_like(base)
        if w + 1 < W:
            before = before + (values[..., w + 1:, :] < xw).to(values.dtype).mul_(
                gap[w + 1:]).sum(dim=-2)
        give = torch.minimum((rest - before).clamp_(min=0.0), gap[w])
        out = out + give * values[..., w, :]
    return out
