"""The contraction plan of the IMDP's interval kernel (DESIGN §10): in which order
:meth:`~ssr_torch.imdp.kernel.IntervalKernel.contract_columns` and
:meth:`~ssr_torch.imdp.kernel.IntervalKernel.robust_columns` contract the axes.

A plan (:class:`ContractionPlan`) is a sequence of axis steps (:class:`AxisStep`: row gathers
of the window, or one GEMM over the whole axis) over the distinct tuples of axis-rows, then,
for the axes left, one window-box gather per distinct tuple (:class:`BoxGather`). The cheapest
sequence is found by dynamic programming over the subsets of axes (:func:`contraction_plan`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Optional, Sequence, Tuple

import torch

__all__ = ["AxisStep", "BoxGather", "ContractionPlan", "contraction_plan"]

#: elements per gathered temporary of one contraction step
STEP_BLOCK = 1 << 22
#: codes in [0, size) are numbered by a presence table (9 bytes an entry) instead of a sort
#: where size ≤ DENSE_CODES · their number + 2²⁰ (:func:`unique_codes`)
DENSE_CODES = 2


def unique_codes(code: torch.Tensor, size: int) -> Tuple[torch.Tensor, torch.Tensor]:
    """``torch.unique(code, return_inverse=True)`` of integer codes in [0, ``size``): the
    sorted distinct codes and each code's index among them, the same tensors. Where ``size``
    is at most :data:`DENSE_CODES` times the codes (plus 2²⁰), by a table of the codes
    present and its running count, O(codes + size) instead of a sort (docs/benchmarks.md);
    else by the sort."""
    if size > DENSE_CODES * code.numel() + (1 << 20):
        return torch.unique(code, return_inverse=True)
    present = torch.zeros(size, dtype=torch.bool, device=code.device)
    present[code] = True
    rank = torch.cumsum(present, 0)
    rank -= 1
    return present.nonzero()[:, 0].to(code.dtype), rank[code]


def _joined(kernel, a: int, ids: torch.Tensor, G: int) -> Tuple[torch.Tensor, torch.Tensor]:
    """The distinct (axis-row of axis a, tuple among G) pairs of the rows, coded a·G + tuple,
    and each row's index among them (:func:`unique_codes`)."""
    return unique_codes(kernel.rows[a] * G + ids, int(kernel.lower[a].shape[0]) * G)


@dataclass(frozen=True, eq=False)
class AxisStep:
    """One step of a plan: contract axis ``axis`` for every (axis-row, tuple so far) pair used.

    Attributes:
        axis: the state axis k contracted.
        heads: [G'] the axis-row of axis k of each output (a used pair).
        first: [G'] the first window cell of each output in the flattened (n_k, G) of the
            step's input; window cell w is ``first + w·G``.
        window: W_k, the cells of axis k's windows.
        gemm: the step is one GEMM over the whole axis (the axis's factors scattered into
            [R_k, n_k]) instead of W_k row gathers per output.
        pairs: for a GEMM step that uses only some of the R_k·G pairs of its output, their
            indices a·G + g in the plan's order (None: every pair, in GEMM order, or a
            gather step).
    """

    axis: int
    heads: torch.Tensor
    first: torch.Tensor
    window: int
    gemm: bool
    pairs: Optional[torch.Tensor] = None


@dataclass(frozen=True, eq=False)
class BoxGather:
    """The last stage of a plan: one gather of the window box of the axes left per tuple.

    Attributes:
        axes: the state axes left after the steps, in order.
        heads: [G_final, len(axes) + 1] per final tuple its axis-rows on ``axes``, then its
            tuple index after the steps.
        groups_before: G, the distinct tuples after the steps.
        size: ∏ W_d over ``axes``, the cells of one window box.
    """

    axes: Tuple[int, ...]
    heads: torch.Tensor
    groups_before: int
    size: int


@dataclass(frozen=True, eq=False)
class ContractionPlan:
    """The contraction order of an :class:`~ssr_torch.imdp.kernel.IntervalKernel`.

    Attributes:
        steps: the axis steps, in order.
        box: the window-box gather of the axes left (None: every axis is a step).
        ids: [U·N] the column of each row in the plan's output (its distinct tuple).
        groups: G, the distinct tuples of axis-rows (columns of the output).
        cost: multiply-adds per value vector (gathered-multiply-add units).
        bytes_per_column: the largest live tensors' bytes per value vector.
    """

    steps: Tuple[AxisStep, ...]
    box: Optional[BoxGather]
    ids: torch.Tensor
    groups: int
    cost: float
    bytes_per_column: int


def contraction_plan(kernel, split: Optional[int] = None,
                     order: Optional[Sequence[int]] = None, gemm: bool = True) -> ContractionPlan:
    """The contraction order of :meth:`~ssr_torch.imdp.kernel.IntervalKernel.contract_columns`.

    A step contracting axis k costs P·G'·W_k multiply-adds per value vector (P the cells of
    the other axes left, G' the distinct tuples of axis-rows of the axes contracted so far,
    which does not depend on their order), or one GEMM over the whole axis for all
    (axis-row, tuple) pairs where that is cheaper and most pairs are used or its output
    is at most :data:`DENSE_OUTPUT` (quantised mean boxes: few axis-rows), and the axes
    left after the steps are finished by one window-box gather per distinct tuple
    (G_final · ∏ W of the axes left). The cheapest sequence is found by dynamic
    programming over the 2^d subsets of axes. Coupled dynamics (every mean coordinate
    depends on every state coordinate) make every row its own tuple and the box gather
    wins; the integrator chain and BAS share axis-rows and the steps win.

    Args:
        kernel: the :class:`~ssr_torch.imdp.kernel.IntervalKernel`.
        split: force this many axis steps (0…d) instead of the cheapest (for tests).
        order: contract these axes by steps in this order (the rest by the box gather)
            instead of the cheapest sequence.
        gemm: whether a step may be one GEMM (False: every step costs its window gathers,
            P·G'·W_k — the axis backup's O-maximisations, which have no GEMM form).
    Returns:
        the :class:`ContractionPlan`.
    """
    dim, cells = kernel.grid.dim, list(kernel.grid.cells)
    dev = kernel.device
    Wd = [int(f.shape[1]) for f in kernel.lower]
    R = kernel.n_inputs * kernel.n_cells
    # the distinct tuples of axis-rows of every subset of axes (the order of the steps does
    # not change them) and of all axes, with one row per final tuple: the kernel's, whatever
    # the order asked for (cached in it), then the cheapest path (dynamic programming)
    key = ("tuple_counts",)
    if key not in kernel._cache:
        count, final_ids = _subset_counts(kernel)
        G_final = int(final_ids.max()) + 1 if R else 0
        first = torch.full((G_final,), R, dtype=torch.long, device=dev)
        first.scatter_reduce_(0, final_ids, torch.arange(R, device=dev), reduce="amin")
        final = torch.stack([kernel.rows[a][first] for a in range(dim)], dim=1)  # [G_final, d]
        kernel._cache[key] = (count, G_final, final_ids, final)
    count, G_final, final_ids, final = kernel._cache[key]
    best = {0: (0.0, None)}  # mask → (cost, previous mask)
    for mask in sorted(range(1 << dim), key=lambda m: bin(m).count("1")):
        if mask not in best:
            continue
        left = [a for a in range(dim) if not mask >> a & 1]
        for k in left:
            P = math.prod(cells[a] for a in left if a != k)
            nxt = mask | 1 << k
            c = best[mask][0] + (
                _step_cost(P, count[nxt], Wd[k], kernel.lower[k].shape[0], count[mask],
                           cells[k]) if gemm else P * count[nxt] * Wd[k])
            if nxt not in best or c < best[nxt][0]:
                best[nxt] = (c, mask)

    def total(mask):
        left = [a for a in range(dim) if not mask >> a & 1]
        return best[mask][0] + (G_final * math.prod(Wd[a] for a in left) if left else 0)

    if split is None:
        end = min(best, key=total)
    else:  # the cheapest way to contract ``split`` axes by steps
        end = min((m for m in best if bin(m).count("1") == split), key=lambda m: best[m][0])
    best_cost = total(end)
    path, m = [], end
    while m:
        prev = best[m][1]
        path.append((m ^ prev).bit_length() - 1)
        m = prev
    path.reverse()
    if order is not None:
        path = [int(a) for a in order]
        if sorted(set(path)) != sorted(path) or not all(0 <= a < dim for a in path):
            raise ValueError(f"order must list distinct axes of 0…{dim - 1}, got {order}")
        end = sum(1 << a for a in path)
        best_cost = total(end)
    seq = []
    ids, G = torch.zeros(R, dtype=torch.long, device=dev), 1
    for k in path:
        uniq, inv = _joined(kernel, k, ids, G)
        seq.append((k, uniq, inv, G, None))
        ids, G = inv, uniq.shape[0]
    best_t = len(path)
    steps, ids, G = [], torch.zeros(R, dtype=torch.long, device=dev), 1
    mem = kernel.n_cells  # elements per value vector of the largest live tensors
    rem = list(range(dim))
    for k, uniq, inv, G_prev, cost in seq[:best_t]:
        heads, tails = uniq // G_prev, uniq % G_prev
        # [G'] the first window cell of each output in the flattened (n_k, G) of the step's
        # input; cell w is first + w·G (an index [G', W] would take 8·G'·W bytes)
        first = kernel.starts[k][heads] * G_prev + tails
        P = math.prod(cells[a] for a in rem if a != k)
        R_k = kernel.lower[k].shape[0]
        # (the axis backup's plans, gemm=False, have no GEMM steps: none to hold)
        dense = gemm and _dense_step(P, uniq.shape[0], Wd[k], R_k, G_prev, cells[k])
        # a dense step holds its GEMM output and, with other axes left (P > 1), the
        # transposed copy :func:`_dense_outputs` makes of it
        mem = max(mem, P * cells[k] * G_prev * 2 + P * uniq.shape[0]
                  + (P * R_k * G_prev * (2 if P > 1 else 1) if dense else 0))
        # a GEMM step that uses only some (axis-row, tuple) pairs keeps their indices
        pairs = uniq if dense and uniq.shape[0] != R_k * G_prev else None
        steps.append(AxisStep(axis=k, heads=heads, first=first, window=Wd[k], gemm=dense,
                              pairs=pairs))
        rem.remove(k)
        ids, G = inv, uniq.shape[0]
    box = None
    if rem:
        # per final tuple: its axis-rows on the axes left and its index after the steps
        g_t = torch.empty(G_final, dtype=torch.long, device=dev)
        g_t[final_ids] = ids
        heads = torch.cat([final[:, rem], g_t[:, None]], dim=1)
        box = BoxGather(axes=tuple(rem), heads=heads, groups_before=G,
                        size=math.prod(Wd[a] for a in rem))
        mem = max(mem, math.prod(cells[a] for a in rem) * G + G_final)
        ids, G = final_ids, G_final
    return ContractionPlan(steps=tuple(steps), box=box, ids=ids, groups=G, cost=best_cost,
                           bytes_per_column=8 * (mem + STEP_BLOCK // 64))


def _subset_counts(kernel) -> tuple:
    """(mask → the distinct tuples of axis-rows on the axes of the mask (a single axis: its
    axis-rows R_d), [U·N] each row's tuple of all axes, numbered 0…G − 1): each subset from
    its prefix (the subset without its last axis) by one 1-D unique of pair codes (faster
    than a unique over rows), 2^d − d − 1 of them over U·N rows, the inverses of at most d
    subsets alive at once (depth-first)."""
    dim = kernel.grid.dim
    count = {0: 1}
    final: dict = {}
    _visit_subsets(kernel, count, final, 0, None, 1, 0)
    if dim == 1:  # the axis-rows used, numbered densely
        final["ids"] = unique_codes(final["ids"], int(kernel.lower[0].shape[0]))[1]
    return count, final["ids"]


def _visit_subsets(kernel, count: dict, final: dict, mask: int, ids, G: int, start: int) -> None:
    """The depth-first walk of :func:`_subset_counts` below ``mask`` (its tuple ids ``ids``, G
    of them; None for the empty mask), adding the axes from ``start`` on. A module function,
    not a recursive closure: that is a reference cycle, which kept the kernel (a policy's,
    dropped after one backup) alive until the cyclic collector ran."""
    dim = kernel.grid.dim
    for a in range(start, dim):
        m = mask | 1 << a
        if ids is None:  # a single axis: its axis-rows are the codes
            sub_ids, sub_G = kernel.rows[a], int(kernel.lower[a].shape[0])
        else:
            uniq, sub_ids = _joined(kernel, a, ids, G)
            sub_G = int(uniq.shape[0])
        count[m] = sub_G
        if m == (1 << dim) - 1:
            final["ids"] = sub_ids
        if a + 1 < dim:
            _visit_subsets(kernel, count, final, m, sub_ids, sub_G, a + 1)


#: a GEMM multiply-add costs about this fraction of a gathered one (2-core CPU, float64)
GEMM_SPEEDUP = 32
#: elements per value vector up to which a step may be one GEMM over all (axis-row, tuple)
#: pairs even where few of them are used (the outputs it computes and drops)
DENSE_OUTPUT = 1 << 23


def _dense_step(P: int, G_new: int, W: int, R: int, G: int, n: int) -> bool:
    """Whether a contraction step is cheaper as one GEMM over the whole axis ([R, n] times
    [n, P·G], then the G_new used pairs of R·G) than as W row gathers per used pair; the GEMM's
    output (P·R·G per value vector) must be at most 8 times the used one or at most
    :data:`DENSE_OUTPUT` elements."""
    fits = R * G <= 8 * G_new or P * R * G <= DENSE_OUTPUT
    return fits and R * G * n <= GEMM_SPEEDUP * G_new * W


def _step_cost(P: int, G_new: int, W: int, R: int, G: int, n: int) -> float:
    """Multiply-adds per value vector of one step, in gathered-multiply-add units."""
    if _dense_step(P, G_new, W, R, G, n):
        return P * R * G * n / GEMM_SPEEDUP
    return P * G_new * W
