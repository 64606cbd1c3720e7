"""The window-box gather of a contraction plan (DESIGN §10): the axes that the plan's steps
leave are bounded jointly, per distinct tuple of axis-rows, over the tuple's window box.

After the axis steps of :meth:`~ssr_torch.imdp.kernel.IntervalKernel.plan`, the values are a
flat [∏ n_rem · G_t, L] (the remaining axes in order, then the tuples so far). Each output
tuple reads the S = ∏ W_d cells of its window box along the remaining axes (one gather) and
their factor products: Σ_S F x for a contraction (:func:`box_contract`), or the levels bound
D(λ) of :meth:`~ssr_torch.imdp.kernel.IntervalKernel.robust_columns` over the box's joint
polytope (:func:`box_robust`). Tuples go in blocks of
:data:`~ssr_torch.imdp.plan.STEP_BLOCK` elements.
"""

from __future__ import annotations

import math
from typing import List, Sequence

import torch

from .plan import STEP_BLOCK, BoxGather

__all__ = ["box_rows", "box_contract", "box_robust"]


def box_rows(kernel, box: BoxGather, Fs: Sequence[List[torch.Tensor]], s: int, e: int):
    """(flat index [c, S], [factor product [c, S] of each of ``Fs``]) of the window boxes
    of tuples s..e (``Fs``: per-axis factor tables, e.g. (lower,) or (lower, upper))."""
    heads = box.heads[s:e]  # [c, len(axes) + 1]: axis-rows, then the tuple index g_t
    c = heads.shape[0]
    idx = heads[:, -1:].clone()
    facs = [torch.ones(c, 1, dtype=F[0].dtype, device=F[0].device) for F in Fs]
    # the flat layout of T: remaining axes in order, then G_t
    G_t = box.groups_before
    for i, d in enumerate(box.axes):
        stride = G_t * math.prod(kernel.grid.cells[a] for a in box.axes[i + 1:])
        a = heads[:, i]
        W = Fs[0][d].shape[1]
        col = kernel.starts[d][a][:, None] + torch.arange(W, device=a.device)
        idx = (idx[:, :, None] + (col * stride)[:, None, :]).reshape(c, -1)
        facs = [(f[:, :, None] * F[d][a][:, None, :]).reshape(c, -1)
                for f, F in zip(facs, Fs)]
    return idx, facs


def box_contract(kernel, flat: torch.Tensor, box: BoxGather, F: List[torch.Tensor]
                 ) -> torch.Tensor:
    """Σ_S ∏_d F_d x over each tuple's window box: flat [∏ n_rem · G_t, L] → [G, L]."""
    G, S, Lc = box.heads.shape[0], box.size, flat.shape[1]
    out = flat.new_empty(G, Lc)
    step = max(1, STEP_BLOCK // max(1, S * max(Lc, 8)))
    for s in range(0, G, step):
        e = min(G, s + step)
        idx, (fac,) = box_rows(kernel, box, (F,), s, e)  # [c, S]
        torch.bmm(fac[:, None, :], flat[idx], out=out[s:e, None])
    return out


def box_robust(kernel, flat: torch.Tensor, box: BoxGather, levels: int, *, diff: bool
               ) -> torch.Tensor:
    """The product backup's bound over each tuple's window box, the box's axes jointly:
    flat [∏ n_rem · G_t, L] → [G, L].

    max over λ of D(λ) = λ·m + Σ P̲ (x − λ)⁺ − Σ P̄ (λ − x)⁺ with m = ∏_d (1 − ō_d) (a lower
    bound of the box's mass), at λ = the box's min and max of x (D linear there) and
    ``levels`` − 2 levels evenly spaced between them; with ``diff`` each interior level is
    one contraction, Σ (P̲ − P̄)(x − λ)⁺ + Σ P̄ x + λ (m − Σ P̄), as in
    :meth:`~ssr_torch.imdp.kernel.IntervalKernel._interior_levels`."""
    G, S, Lc = box.heads.shape[0], box.size, flat.shape[1]
    out = flat.new_empty(G, Lc)
    outside = [kernel.axis_outside(d) for d in box.axes]
    Ki = max(0, levels - 2)
    t = torch.linspace(0.0, 1.0, levels, dtype=flat.dtype, device=flat.device)[1:-1]
    step = max(1, STEP_BLOCK // max(1, S * max(Lc * (1 + 2 * Ki), 8)))
    for s in range(0, G, step):
        e = min(G, s + step)
        idx, (f_lo, f_hi) = box_rows(kernel, box, (kernel.lower, kernel.upper), s, e)  # [c, S]
        x = flat[idx]  # [c, S, L]
        inside = torch.ones(e - s, dtype=flat.dtype, device=flat.device)
        for i, o in enumerate(outside):  # window-box mass ≥ ∏_d (1 − ō_d)
            inside = inside * (1.0 - o[box.heads[s:e, i]])
        c_lo = (inside - f_lo.sum(dim=1))[:, None]
        c_hi = (inside - f_hi.sum(dim=1))[:, None]
        x_lo, x_hi = x.amin(dim=1), x.amax(dim=1)  # [c, L]
        a = torch.bmm(f_lo[:, None, :], x)[:, 0].addcmul_(x_lo, c_lo)
        up = torch.bmm(f_hi[:, None, :], x)[:, 0]  # Σ P̄ x [c, L]
        b = (up.clone() if diff else up).addcmul_(x_hi, c_hi)
        best = torch.maximum(a, b, out=a)
        if Ki:  # interior levels between the box's min and max, per tuple
            lam = x_lo[:, :, None] + (x_hi - x_lo)[:, :, None] * t  # [c, L, Ki]
            A = (x[..., None] - lam[:, None]).clamp_(min=0.0).reshape(e - s, S, -1)
            D = torch.bmm((f_lo - f_hi if diff else f_lo)[:, None, :], A)[:, 0]
            del A
            if not diff:
                B = (lam[:, None] - x[..., None]).clamp_(min=0.0).reshape(e - s, S, -1)
                D -= torch.bmm(f_hi[:, None, :], B)[:, 0]
                del B
            weight = c_hi if diff else inside[:, None]  # 1 − ō (− Σ P̄)
            D = D.reshape(lam.shape).addcmul_(lam, weight[..., None])
            if diff:
                D += up[:, :, None]
            best = torch.maximum(best, D.amax(dim=2), out=best)
        out[s:e] = best
    return out
