"""The interval kernel of the IMDP (DESIGN §10): its per-axis factors, rounding margins and the
contractions that the backups run on them.

An :class:`IntervalKernel` stores, for every row r = u·N + n (input-major, like the SSR kernels),
P̲(j | r) and P̄(j | r) as products over the axes of windowed factors (W_d cells around the
mean range along axis d; everything else is the outside state). Its contractions
Σ_j P(j | r) v_j (:meth:`IntervalKernel.contract_columns`) and the product-set bound
(:meth:`IntervalKernel.robust_columns`) follow a contraction plan (:meth:`IntervalKernel.plan`):
axis steps over tuples of axis-rows, then a window-box gather of the axes left. The bounds that
fill it are :func:`ssr_torch.imdp.bounds.imdp_bounds`; the backups that use it are in
:mod:`ssr_torch.imdp.backups`.

Shapes: N cells, U inputs, window W_d per axis, S = ∏_d W_d listed successors per row.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Callable, List, Optional, Union

import numpy as np
import torch

from ..errors import InputError
from ..grid import Grid
from . import bands, boxes
from .bands import DENSE_CACHE
from .omax import o_maximise, o_maximise_small
from .plan import STEP_BLOCK, AxisStep, ContractionPlan, contraction_plan

__all__ = ["IntervalKernel"]

#: windows up to this many cells take :func:`~ssr_torch.imdp.omax.o_maximise_small` in
#: :meth:`IntervalKernel.axis_columns` (pairwise comparisons; 3× faster than a sort at W = 4,
#: 2× slower at W = 12, 2-core CPU)
SMALL_WINDOW = 8
#: from this many levels on, the product backup's interior levels take one contraction each
#: with P̲ − P̄ beside a copy of Σ P̄ x (:meth:`IntervalKernel._interior_levels`); with one
#: interior level its two contractions cost less than the copy (linear 150², Van der Pol
#: 200²: 1.2× at K = 3, 0.6× at K = 16)
DIFF_LEVELS = 4


@dataclass
class IntervalKernel:
    """Interval transition bounds of the IMDP, stored as per-axis factors of windowed rows.

    Row r = u·N + n. Along axis d, row r uses axis-row ``rows[d][r]`` (rows with the same mean
    range share one), whose window starts at cell ``starts[d][a]`` and holds W_d cells.
    P̲(j | r) = ∏_d lower[d][rows[d][r], j_d − starts[d][...]] for j in the window box, likewise
    P̄ with ``upper``; every other cell and the outside of the grid form the outside state.

    Attributes:
        grid, inputs: the grid and the finite inputs [U, m].
        rows: per axis, LongTensor [U·N] → axis-row index.
        starts: per axis, LongTensor [R_d] first window cell of each axis-row.
        lower, upper: per axis, [R_d, W_d] factor bounds (0 ≤ lower ≤ upper ≤ 1; with
            ``lumped``, lower = 0 ⇒ upper = 0: such slabs are in the outside state).
        out_lower, out_upper: [U·N] the outside state's interval.
        mean_lo, mean_hi: [U, N, n] the mean boxes the bounds were computed from (None in a
            policy's kernel, :meth:`for_policy`).
        axis_out_upper: per axis, [R_d] ō_d, an upper bound of the mass outside the window
            along axis d (for the ``product`` backup; None: :meth:`axis_outside`'s fallback).
        mean_quantum: per axis, the lattice (in cell widths) the mean boxes were widened to
            (0: exact boxes; :func:`~ssr_torch.imdp.bounds.imdp_bounds`).
        axis_orders: how many axis orders the ``axis`` backup takes the larger bound of
            (:meth:`axis_plans`: 2, or 1 for the cheapest alone).
        label_margin: per backup, the most probability with which a successor's letter may
            differ from the plant's (a whitened grid's rounding,
            :func:`~ssr_torch.imdp.synthesis.label_sliver_mass`; 0 otherwise), added to every
            backup's :meth:`margin`: such a step counts as failure.
    """

    grid: Grid
    inputs: np.ndarray
    rows: List[torch.Tensor]
    starts: List[torch.Tensor]
    lower: List[torch.Tensor]
    upper: List[torch.Tensor]
    out_lower: torch.Tensor
    out_upper: torch.Tensor
    mean_lo: Optional[torch.Tensor]
    mean_hi: Optional[torch.Tensor]
    window_mass: float = 1e-9
    lumped: bool = False
    axis_out_upper: Optional[List[torch.Tensor]] = None
    mean_quantum: tuple = ()
    axis_orders: int = 2
    label_margin: float = 0.0
    _plan: Optional[ContractionPlan] = field(default=None, repr=False)
    _cache: dict = field(default_factory=dict, repr=False)

    @property
    def n_inputs(self) -> int:
        return int(self.inputs.shape[0])

    @property
    def n_cells(self) -> int:
        return self.grid.n_cells

    @property
    def window(self) -> tuple:
        """W_d per axis."""
        return tuple(int(f.shape[1]) for f in self.lower)

    @property
    def successors_per_row(self) -> int:
        """S = ∏ W_d listed successors per row (plus the outside state)."""
        return math.prod(self.window)

    @property
    def dtype(self) -> torch.dtype:
        return self.lower[0].dtype

    @property
    def device(self) -> torch.device:
        return self.lower[0].device

    @property
    def rounding_margin(self) -> float:
        """Bound on the floating-point error of one backup of values in [0, 1].

        A backup sums about 3(S + 1) products of at most d + 1 numbers in [0, 1] (P̲·v, the
        given mass times v, the cumulative sums of the gaps); each carries a relative error of
        a few units of round-off u, so 8·(S + d + 2)·u bounds it generously. Subtracted from
        every backup, so rounding cannot overstate a bound.
        """
        u = torch.finfo(self.dtype).eps / 2.0
        return 8.0 * (self.successors_per_row + self.grid.dim + 2) * u

    @property
    def dual_margin(self) -> float:
        """The rounding margin of the ``dual`` backup: D(λ) = λ + ΣP̲(v − λ)⁺ − ΣP̄(λ − v)⁺
        adds S + 1 products of d + 1 factors whose sum is at most 1 + max_r ΣP̄ (the upper
        bounds of a row may sum to more than 1), so the margin of :attr:`rounding_margin`
        scales with that sum."""
        tot = None
        for d in range(self.grid.dim):
            s = self.upper[d].double().sum(dim=1)[self.rows[d]]
            tot = s if tot is None else tot * s
        return self.rounding_margin * (2.0 + float(tot.max()))

    def margin(self, backup: str) -> float:
        """The rounding margin of the ``sort``, ``dual``, ``product`` or ``axis`` backup, plus
        :attr:`label_margin`."""
        return {"sort": lambda: self.rounding_margin, "dual": lambda: self.dual_margin,
                "product": lambda: self.product_margin,
                "axis": lambda: self.axis_margin}[backup]() + float(self.label_margin)

    @property
    def axis_margin(self) -> float:
        """Bound on the floating-point error of :meth:`axis_columns` for values in [0, 1].

        A step on axis k is an O-maximisation over W_k successors: the sums Σ P̲ x and
        Σ give·x and the cumulative sums of the gaps, 3 W_k + 2 terms of at most two factors
        below 1 + σ̄_k (σ̄_k the largest Σ_w P̄ of an axis-row), so its own error is at most
        8·(3 W_k + 8)·(2 + σ̄_k)·u. Its weights P̲ + give sum to at most 1 − ō ≤ 1 (plus
        rounding), so an error δ in its inputs moves it by at most δ; 2δ is counted. Subtracted
        from every backup, so rounding cannot overstate a bound.
        """
        u = torch.finfo(self.dtype).eps / 2.0
        worst = 0.0
        for plan in self.axis_plans():  # the backup is the larger of its orders' bounds
            total = 0.0
            for st in plan.steps:
                sig = float(self.upper[st.axis].double().sum(dim=1).max())
                total = 2.0 * total + 8 * (3 * st.window + 8) * (2 + sig) * u
            worst = max(worst, total)
        return worst

    @property
    def product_margin(self) -> float:
        """Bound on the floating-point error of :meth:`robust_columns` for values in [0, 1].

        A step on axis k sums at most n_k products (a GEMM over the whole axis, or W_k
        gathers), adds the window min or max times c = 1 − ō − ΣP (|c| ≤ 1 + σ̄_k, σ̄_k the
        largest Σ_w P̄ of an axis-row) and takes a max: its own error is at most
        8·(n_k + W_k + 8)·(2 + σ̄_k)·u. An error δ in its inputs moves D(min) by at most
        (ΣP̲ + c_lo)·δ ≤ δ and D(max) by (ΣP̄ + |c_hi|)·δ ≤ (1 + 2σ̄_k)·δ. The window-box gather
        of the axes left adds 8·(S_box + 8)·(2 + σ̄_box)·u the same way. Subtracted from every
        backup, so rounding cannot overstate a bound.
        """
        u = torch.finfo(self.dtype).eps / 2.0
        plan = self.plan()
        total = 0.0
        for st in plan.steps:
            k = st.axis
            sig = float(self.upper[k].double().sum(dim=1).max())
            total = total * (1 + 2 * sig) + 8 * (self.grid.cells[k] + st.window + 8) \
                * (2 + sig) * u
        if plan.box is not None:
            sig = math.prod(float(self.upper[d].double().sum(dim=1).max())
                            for d in plan.box.axes)
            total = total * (1 + 2 * sig) + 8 * (plan.box.size + 8) * (2 + sig) * u
        return total

    def row_successors(self, r: torch.Tensor):
        """The explicit rows r [C]: (flat cell index [C, S], P̲ [C, S], P̄ [C, S])."""
        cells = self.grid.cells
        C = r.shape[0]
        idx = torch.zeros(C, 1, dtype=torch.long, device=self.device)
        lo = torch.ones(C, 1, dtype=self.dtype, device=self.device)
        hi = torch.ones(C, 1, dtype=self.dtype, device=self.device)
        for d in range(self.grid.dim):
            a = self.rows[d][r]
            W = self.lower[d].shape[1]
            col = self.starts[d][a][:, None] + torch.arange(W, device=self.device)
            idx = (idx[:, :, None] * cells[d] + col[:, None, :]).reshape(C, -1)
            lo = (lo[:, :, None] * self.lower[d][a][:, None, :]).reshape(C, -1)
            hi = (hi[:, :, None] * self.upper[d][a][:, None, :]).reshape(C, -1)
        return idx, lo, hi

    def contract(self, values: torch.Tensor, which: str, *,
                 budget: Optional[int] = None) -> torch.Tensor:
        """Σ_j P(j | r) values[l, j] for every row with P = P̲ (``lower``) or P̄ (``upper``).

        Args:
            values: [L, N]. Returns: [L, U·N].
        """
        return self.contract_tuples(values, which, budget=budget)[:, self.tuple_ids]

    def contract_tuples(self, values: torch.Tensor, which: str, *,
                        budget: Optional[int] = None) -> torch.Tensor:
        """:meth:`contract` per distinct tuple of axis-rows, [L, G]; row r is column
        ``tuple_ids[r]`` (rows with equal tuples have equal bounds)."""
        return self.contract_columns(values.T.contiguous(), which, budget=budget).T

    def contract_columns(self, values: torch.Tensor, which: str, *,
                         budget: Optional[int] = None) -> torch.Tensor:
        """Σ_j ∏_d F_d(j_d | r) values[j, l] per distinct tuple of axis-rows: [N, L] → [G, L].

        The contraction follows :meth:`plan`: first axis by axis over tuples of axis-rows
        (each step gathers only the W_k cells of the window, never the whole axis), then, for
        the axes left, one gather of the window box per distinct tuple. Columns (the L value
        vectors) are processed in chunks that fit ``budget`` bytes (None: all at once).
        """
        plan = self.plan()
        F = self.lower if which == "lower" else self.upper
        return _column_chunks(values, plan.groups, plan.bytes_per_column, budget,
                              lambda v: self._contract_block(v, F, plan))

    def _contract_block(self, values: torch.Tensor, F: List[torch.Tensor],
                        plan: ContractionPlan):
        cells = list(self.grid.cells)
        Lc = values.shape[1]
        T = values.reshape(*cells, 1, Lc)  # [remaining axes..., G = 1, L]
        rem = list(range(self.grid.dim))
        for st in plan.steps:
            T = self._step(T, st, F is self.upper, rem)
            rem.remove(st.axis)
        if plan.box is None:
            return T.reshape(-1, Lc)
        return boxes.box_contract(self, T.reshape(-1, Lc), plan.box, F)

    def _step(self, T: torch.Tensor, st: AxisStep, upper: Union[bool, str],
              rem: List[int]) -> torch.Tensor:
        """One contraction step of :meth:`plan` along axis ``st.axis`` with the lower
        (``upper`` False) or upper (True) factors, or their difference P̲ − P̄ ("diff"):
        [remaining axes..., G, L] → [remaining axes but this one..., G', L]."""
        k = st.axis
        Fk = self._table(k, upper)
        pos = rem.index(k)
        Lc = T.shape[-1]
        heads, first, W = st.heads, st.first, st.window
        Gn = heads.shape[0]
        if st.gemm:  # most pairs used: one GEMM over the whole axis
            lead = tuple(T.shape[i] for i in range(len(rem)) if i != pos)
            n_k, G = T.shape[pos], T.shape[-2]
            X = T.movedim(pos, 0).reshape(n_k, -1)  # [n_k, P·G·L] (a view where it can be)
            full = self.axis_matmul(k, upper, X)  # [R_k, P·G·L]
            return _dense_outputs(full, st, lead, G, Lc)
        T = T.movedim(pos, -3)  # [..., n_k, G, L]
        lead = T.shape[:-3]
        n_k, G = T.shape[-3], T.shape[-2]
        T = T.reshape(-1, n_k * G, Lc)
        out = T.new_empty(T.shape[0], Gn, Lc)
        step = max(1, STEP_BLOCK // max(1, T.shape[0] * Lc))
        for s in range(0, Gn, step):
            e = min(Gn, s + step)
            o = out[:, s:e]
            f = Fk[heads[s:e]]  # [c, W]: per block, not [G', W] at once
            col = first[s:e]  # window cell w of output g sits at first[g] + w·G
            torch.mul(T.index_select(1, col), f[None, :, 0, None], out=o)
            for w in range(1, W):  # [P, c, L] row gathers and one fused multiply-add each
                o.addcmul_(T.index_select(1, col + w * G), f[None, :, w, None])
        return out.reshape(*lead, Gn, Lc)

    def axis_outside(self, d: int) -> torch.Tensor:
        """[R_d] ō_d: an upper bound of the mass that falls outside axis-row a's window along
        axis d (beyond the grid, in the tails, or in a lumped slab) for every mean in its
        range: the stored bound 1 − P̲_R,d (+ lumped mass) of
        :func:`~ssr_torch.imdp.bounds.imdp_bounds`, else the sound fallback 1 − Σ_w P̲_d (the outside mass is 1 − Σ_w p_w ≤ 1 − Σ_w P̲_w)."""
        if self.axis_out_upper is not None:
            return self.axis_out_upper[d]
        low = self.lower[d].double()
        eps = torch.finfo(torch.float64).eps
        return (1.0 - low.sum(dim=1) + (low.shape[1] + 4) * eps).clamp_(0.0, 1.0).to(self.dtype)

    def robust_columns(self, values: torch.Tensor, *, levels: int = 2,
                       budget: Optional[int] = None) -> torch.Tensor:
        """A lower bound of the robust expectation over the *product* ambiguity set, per
        distinct tuple of axis-rows: [N, L] → [G, L] (row r is column ``tuple_ids[r]``).

        The true successor distribution of row (n, u) is ∏_d p_d with each p_d in its axis
        polytope P_d = {P̲_d ≤ p_d ≤ P̄_d, p_d(outside) ≤ ō_d, Σ = 1} (diagonal Σ: the axes
        are independent given the mean, and the mean ranges over a box). Following the plan's
        axis order, each step replaces the values along axis k by a lower bound of the 1-D
        robust expectation min_{p ∈ P_k} Σ_w p_w x_w (the outside has value 0):

            D(λ) = λ (1 − ō) + Σ_w [P̲_w (x_w − λ)⁺ − P̄_w (λ − x_w)⁺]  ≤  min_p p·x   (λ ≥ 0)

        at λ = min and λ = max of x over the row's window, where D is linear:
        D(min) = Σ P̲ x + min·(1 − ō − Σ P̲), D(max) = Σ P̄ x + max·(1 − ō − Σ P̄) (the step's
        linear contractions, GEMM or gathers, plus a sliding-window min/max), and, with
        ``levels`` K > 2, at K − 2 levels evenly spaced between the min and max of x along
        the axis (per column of the step: the other axes, tuples and value vectors), two
        contractions of (x − λ)⁺ and (λ − x)⁺ each; the optimal λ is one of the window's values,
        so K ≥ n_k would be exact. The axes left to the plan's window-box gather are bounded
        jointly the same way over the box (levels between the box's min and max).

        The min over a product is ≥ the nested mins (the inner minimiser may differ per outer
        cell), so the result is below the product set's minimum; every product distribution
        also lies in the joint interval polytope of :meth:`contract`, whose minimum is
        therefore not higher than the product set's. The bound is sound, and in practice
        tighter than the ``dual`` levels (issue 14: linear case 150², S mean 0.932 against
        0.883 for 16 levels).
        """
        if levels < 2:
            raise InputError("certificate.levels", f"must be ≥ 2 for the product backup, "
                             f"got {levels}")
        plan = self.plan()
        return _column_chunks(values, plan.groups,
                              (3 + 4 * (levels - 2)) * plan.bytes_per_column, budget,
                              lambda v: self._robust_block(v, plan, levels))

    def axis_plan(self) -> ContractionPlan:
        """The first plan of :meth:`axis_plans`: every axis a step (no window-box gather), in
        the order of :meth:`plan`'s steps, its box's axes last (a plan that is all box: the
        order of fewest window values), so that the axis bound is at least the ``product``
        one (each of its steps is a lower bound of the same exact 1-D minimum, and any
        nesting of the box's axes lies inside their joint polytope). Cached."""
        key = ("axis_plan",)
        if key not in self._cache:
            p = self.plan()
            if p.steps:
                order = [st.axis for st in p.steps] + list(p.box.axes if p.box else ())
                self._cache[key] = contraction_plan(self, self.grid.dim, order=order,
                                                    gemm=False)
            else:  # all axes in one box: any nesting of them is inside its joint polytope
                self._cache[key] = contraction_plan(self, self.grid.dim, gemm=False)
        return self._cache[key]

    def axis_plans(self) -> tuple:
        """The orders the ``axis`` backup takes the larger bound of, per row: :meth:`axis_plan`,
        and a second where it costs at most twice as much (:meth:`axis_cost`): the order of
        fewest window values (:func:`contraction_plan` without GEMM steps) if that differs,
        else the reverse (in 2-D, linear case 20²: mean 0.846 with the order of fewest window
        values alone, 0.871 with both).
        Nested bounds of different orders are different sound relaxations. With
        ``axis_orders`` = 1 only the order of fewest window values (sound too; it need not
        reach the ``product`` bound)."""
        key = ("axis_plans",)
        if key not in self._cache and self.axis_orders == 1:
            self._cache[key] = (contraction_plan(self, self.grid.dim, gemm=False),)
        if key not in self._cache:
            first = self.axis_plan()
            plans = [first]
            if self.grid.dim >= 2:
                mine = [st.axis for st in first.steps]
                other = contraction_plan(self, self.grid.dim, gemm=False)
                if [st.axis for st in other.steps] == mine:
                    other = contraction_plan(self, self.grid.dim, gemm=False,
                                             order=mine[::-1])
                if self.axis_cost(other) <= 2 * self.axis_cost(first):
                    plans.append(other)
            self._cache[key] = tuple(plans)
        return self._cache[key]

    def axis_cost(self, plan: ContractionPlan) -> float:
        """Window values O-maximised per value vector by :meth:`axis_columns` with ``plan``
        (Σ over its steps of lines × outputs × W_k)."""
        cells = list(self.grid.cells)
        rem, total = list(range(self.grid.dim)), 0.0
        for st in plan.steps:
            total += math.prod(cells[a] for a in rem if a != st.axis) * int(st.heads.shape[0]) \
                * st.window
            rem.remove(st.axis)
        return total

    def axis_columns(self, values: torch.Tensor, *, plan: Optional[ContractionPlan] = None,
                     budget: Optional[int] = None) -> torch.Tensor:
        """The exact nested per-axis robust expectation (DESIGN §10, per-axis form), per
        distinct tuple of axis-rows: [N, L] → [G, L] (row r is column ``plan.ids[r]``; the
        plan's axis order, default :meth:`axis_plan`).

        The true successor distribution of row (n, u) is ∏_d p_d with each p_d in its axis
        polytope P_d = {P̲_d ≤ p_d ≤ P̄_d on the window, p_d(outside) ≤ ō_d, Σ = 1}. Following
        :meth:`axis_plan`, each step replaces the values along axis k by the exact 1-D
        minimum min_{p ∈ P_k} Σ_w p_w x_w (the outside has value 0): an O-maximisation
        (:func:`~ssr_torch.imdp.omax.o_maximise`) of the W_k window values of each line,
        per (axis-row, tuple so far) output and per line of the other axes left.

        Letting nature choose the inner axis' distribution separately for every outer
        successor is a relaxation of the product set (its minimum is not above the product
        set's), so the result is a sound lower bound of the robust expectation over the
        product set; each product distribution lies in the joint polytope of the ``sort``
        backup, and so do these nested ones where the joint outside bound is the product of
        the axes' (:func:`~ssr_torch.imdp.bounds.imdp_bounds`), which makes this bound at
        least the joint one there. It is the limit of the ``product`` backup's levels
        (K ≥ W_k levels on the window values would be exact), at about the cost of K = 2.
        """
        plan = self.axis_plan() if plan is None else plan
        return _column_chunks(values, plan.groups, 4 * plan.bytes_per_column, budget,
                              lambda v: self._axis_block(v, plan))

    def _axis_block(self, values: torch.Tensor, plan: ContractionPlan) -> torch.Tensor:
        Lc = values.shape[1]
        T = values.reshape(*self.grid.cells, 1, Lc)
        rem = list(range(self.grid.dim))
        for st in plan.steps:
            T = self._axis_step(T, st, rem)
            rem.remove(st.axis)
        return T.reshape(-1, Lc)

    def _axis_step(self, T: torch.Tensor, st: AxisStep, rem: List[int]) -> torch.Tensor:
        """One exact step of :meth:`axis_columns` along axis ``st.axis``:
        [remaining axes..., G, L] → [remaining axes but this one..., G', L]."""
        k = st.axis
        pos = rem.index(k)
        Lc, G = T.shape[-1], T.shape[-2]
        W, heads, first = st.window, st.heads, st.first
        X = T.movedim(pos, -3)
        lead = X.shape[:-3]
        n_k = X.shape[-3]
        X = X.reshape(-1, n_k * G, Lc).transpose(1, 2)  # [P, L, n_k·G]: lines last
        Pn, Gn = X.shape[0], heads.shape[0]
        ou = self.axis_outside(k)
        zero = ou.new_zeros(())
        out = X.new_empty(Pn, Lc, Gn)
        offs = torch.arange(W, device=X.device) * G  # window cell w sits at first + w·G
        small = W <= SMALL_WINDOW
        step = max(1, STEP_BLOCK // max(1, 4 * Pn * Lc * W))
        for s in range(0, Gn, step):
            e = min(Gn, s + step)
            h = heads[s:e]
            if small:  # window-first [P, L, W, c]: pairwise comparisons, no sort
                idx = (first[None, s:e] + offs[:, None]).reshape(-1)
                x = X[:, :, idx].reshape(Pn, Lc, W, e - s)
                out[:, :, s:e] = o_maximise_small(x, self.lower[k][h].T, self.upper[k][h].T,
                                                  ou[h])
            else:
                idx = (first[s:e, None] + offs).reshape(-1)
                x = X[:, :, idx].reshape(Pn, Lc, e - s, W)  # [P, L, c, W]
                out[:, :, s:e] = o_maximise(x, self.lower[k][h], self.upper[k][h], zero, ou[h])
        return out.transpose(1, 2).reshape(*lead, Gn, Lc)

    def _stamp(self, d: int) -> tuple:
        """Identity (:func:`~ssr_torch.imdp.bands.tensor_uid`) and in-place version of axis
        d's factors, window starts and ō: a cached derivative of a kernel whose tensors were
        replaced or changed is not reused."""
        ts = [self.lower[d], self.upper[d], self.starts[d]]
        if self.axis_out_upper is not None:
            ts.append(self.axis_out_upper[d])
        return tuple((bands.tensor_uid(t), t._version) for t in ts)

    def _robust_coefficients(self, k: int) -> tuple:
        """[R_k] c_lo = 1 − ō − Σ_w P̲, c_hi = 1 − ō − Σ_w P̄ and 1 − ō of axis k's rows
        (cached)."""
        key = ("coef", k) + self._stamp(k)
        if key not in self._cache:
            keep = 1.0 - self.axis_outside(k)
            self._cache[key] = (keep - self.lower[k].sum(dim=1),
                                keep - self.upper[k].sum(dim=1), keep)
        return self._cache[key]

    def _table(self, k: int, upper: Union[bool, str]) -> torch.Tensor:
        """[R_k, W_k] axis k's lower (``upper`` False) or upper (True) factors, or P̲ − P̄
        ("diff"; cached, ≤ 0, |·| ≤ P̄)."""
        if upper != "diff":
            return (self.upper if upper else self.lower)[k]
        key = ("coef", "diff", k) + self._stamp(k)
        if key not in self._cache:
            self._cache[key] = self.lower[k] - self.upper[k]
        return self._cache[key]

    def _robust_step(self, T: torch.Tensor, st: AxisStep, rem: List[int], levels: int = 2
                     ) -> torch.Tensor:
        """One step of :meth:`robust_columns` along axis ``st.axis``: max(D(min), D(max))
        per output, [remaining axes..., G, L] → [remaining axes but this one..., G', L]."""
        k = st.axis
        pos = rem.index(k)
        Lc, G = T.shape[-1], T.shape[-2]
        W, heads = st.window, st.heads
        c_lo, c_hi, _ = self._robust_coefficients(k)
        if st.gemm:  # GEMMs over the whole axis, extremes by window start
            lead = tuple(T.shape[i] for i in range(len(rem)) if i != pos)
            n_k = T.shape[pos]
            # contiguous: the previous step's outputs are often a transposed view, and the
            # window extremes and their row gathers are several times slower on one
            X = T.movedim(pos, 0).reshape(n_k, -1).contiguous()  # [n_k, P·G·L]
            # [bands, 2, rows, P·G·L]: lower then upper factors, one band where dense
            ab, s_pad, lo_pad, hi_pad = bands.stacked_product(self, k, X)
            nb, _, size, M = ab.shape
            a, b = ab[:, 0], ab[:, 1]
            # Σ P̄ x, copied for the interior levels before the extremes go into b
            up = (b.clone().reshape(nb * size, M)[:self.starts[k].shape[0]]
                  if levels >= DIFF_LEVELS else None)
            a.addcmul_(_sliding(X[None], W, largest=False)[0].index_select(0, s_pad)
                       .view(nb, size, M), lo_pad)
            b.addcmul_(_sliding(X[None], W, largest=True)[0].index_select(0, s_pad)
                       .view(nb, size, M), hi_pad)
            # a new contiguous tensor: its rows, the padded ones cut, are a view
            full = torch.maximum(a, b).view(nb * size, M)[:self.starts[k].shape[0]]
            del a, b, ab
            return self._interior_levels(_dense_outputs(full, st, lead, G, Lc), T, st, rem,
                                         levels, up if up is None else
                                         _dense_outputs(up, st, lead, G, Lc))
        X = T.movedim(pos, -3)
        lead = X.shape[:-3]
        n_k = X.shape[-3]
        X = X.reshape(-1, n_k, G * Lc)  # [P, n_k, G·L]
        first = st.first  # window start · G + tail, into the flattened (n_k, G)
        lo_x = _sliding(X, W, largest=False).reshape(X.shape[0], -1, Lc).index_select(1, first)
        hi_x = _sliding(X, W, largest=True).reshape(X.shape[0], -1, Lc).index_select(1, first)
        del X
        a = self._step(T, st, False, rem)
        new_shape = a.shape
        a = a.reshape(lo_x.shape).addcmul_(lo_x, c_lo[heads][None, :, None])
        b = self._step(T, st, True, rem)
        up = b.clone() if levels >= DIFF_LEVELS else None  # Σ P̄ x, for the interior levels
        b = b.reshape(hi_x.shape).addcmul_(hi_x, c_hi[heads][None, :, None])
        out = torch.maximum(a, b, out=a).reshape(new_shape)
        return self._interior_levels(out, T, st, rem, levels, up)

    def _interior_levels(self, out: torch.Tensor, T: torch.Tensor, st: AxisStep, rem: List[int],
                         levels: int, up: Optional[torch.Tensor]) -> torch.Tensor:
        """max(out, D(λ_i)) for the K − 2 levels λ_i evenly spaced (strictly) between the min
        and max of T along the step's axis, per column; out [lead..., G', L].

        D(λ) = λ(1 − ō) + Σ P̲ (x − λ)⁺ − Σ P̄ (λ − x)⁺: two contractions a level, or, given
        ``up`` (the step's Σ P̄ x, like out; from :data:`DIFF_LEVELS` levels on), the same
        function as Σ (P̲ − P̄)(x − λ)⁺ + Σ P̄ x + λ (1 − ō − Σ P̄) ((λ − x)⁺ = (x − λ)⁺ −
        (x − λ)), one contraction a level; its rounding stays within
        :attr:`product_margin`'s term for the step (sums of n_k products whose weights
        |P̲ − P̄| and P̄ sum to at most σ̄_k each)."""
        if levels <= 2:
            return out
        k = st.axis
        pos = rem.index(k)
        Lc, G = T.shape[-1], T.shape[-2]
        lo, hi = T.amin(dim=pos, keepdim=True), T.amax(dim=pos, keepdim=True)
        t = torch.linspace(0.0, 1.0, levels, dtype=T.dtype, device=T.device)[1:-1]
        lam = lo[..., None] + (hi - lo)[..., None] * t  # [..., 1 (axis k), ..., G, L, K − 2]
        A = (T[..., None] - lam).clamp_(min=0.0).reshape(*T.shape[:-1], -1)
        D = self._step(A, st, False if up is None else "diff", rem)  # [lead..., G', L·(K − 2)]
        del A
        if up is None:
            B = (lam - T[..., None]).clamp_(min=0.0).reshape(*T.shape[:-1], -1)
            D -= self._step(B, st, True, rem)
            del B
        heads, tails = st.heads, st.first % G  # output g' ↔ (axis-row, tuple before)
        lam_out = lam.squeeze(pos).reshape(-1, G, Lc * (levels - 2)).index_select(1, tails)
        weight = self._robust_coefficients(k)[2 if up is None else 1][heads]  # 1 − ō (− Σ P̄)
        D = D.reshape(lam_out.shape).addcmul_(lam_out, weight[None, :, None])
        D = D.reshape(*out.shape, levels - 2)
        if up is not None:
            D += up[..., None]
        best = D.amax(dim=-1)
        return torch.maximum(out, best, out=out)

    def _robust_block(self, values: torch.Tensor, plan: ContractionPlan, levels: int
                      ) -> torch.Tensor:
        cells = list(self.grid.cells)
        Lc = values.shape[1]
        T = values.reshape(*cells, 1, Lc)
        rem = list(range(self.grid.dim))
        for st in plan.steps:
            T = self._robust_step(T, st, rem, levels)
            rem.remove(st.axis)
        if plan.box is None:
            return T.reshape(-1, Lc)
        # interior levels as in _interior_levels: by the difference from DIFF_LEVELS on
        return boxes.box_robust(self, T.reshape(-1, Lc), plan.box, levels,
                                diff=levels >= DIFF_LEVELS)

    def dense_axis(self, d: int, upper: Union[bool, str, None]) -> torch.Tensor:
        """[R_d, n_d] the lower (``upper`` False) or upper factors of axis d scattered into the
        whole axis (zeros elsewhere), their difference P̲ − P̄ (``upper`` "diff"), or both
        stacked [2 R_d, n_d] (``upper`` None); cached up to :data:`DENSE_CACHE` elements."""
        key = ("dense", d, upper) + self._stamp(d)
        if key in self._cache:
            return self._cache[key]
        D = self._dense_axis(d, upper)
        if D.numel() <= DENSE_CACHE:
            self._cache[key] = D
        return D

    def axis_matmul(self, d: int, upper: Union[bool, str, None], X: torch.Tensor
                    ) -> torch.Tensor:
        """:meth:`dense_axis` (d, ``upper``) @ X for X [n_d, M]: [R_d, M] (or [2 R_d, M]), in
        bands of axis-rows where that is cheaper (:func:`ssr_torch.imdp.bands.axis_matmul`)."""
        return bands.axis_matmul(self, d, upper, X)

    def _dense_axis(self, d: int, upper: Union[bool, str, None]) -> torch.Tensor:
        if upper is None:  # both, stacked: [2 R_d, n_d]
            return torch.cat([self._dense_axis(d, False), self._dense_axis(d, True)])
        F = self._table(d, upper)
        R, W = F.shape
        out = torch.zeros(R, self.grid.cells[d], dtype=F.dtype, device=F.device)
        col = self.starts[d][:, None] + torch.arange(W, device=F.device)
        return out.scatter_(1, col, F)

    def for_policy(self, inputs: torch.Tensor, backup: Optional[str] = None
                   ) -> "IntervalKernel":
        """The kernel of one row per cell, row inputs[n]·N + n (a stationary policy's rows):
        one input, the same factor tables (shared, not copied), and contraction plans in this
        kernel's axis orders, so that every backup of it equals this kernel's on those rows
        (up to rounding; the per-tuple bounds depend only on a row's axis-rows and the order).
        It keeps no mean boxes (``mean_lo``, ``mean_hi`` None).

        A fixed policy's value (the Monte Carlo check's H-step bound) then backs up N rows
        instead of U·N.

        Args:
            inputs: LongTensor [N], input indices 0…U − 1.
            backup: the backup it will run (``axis``: only the axis plans are made; ``sort``,
                ``dual``, ``product``: only :meth:`plan`'s); None: all.
        """
        U, N = self.n_inputs, self.n_cells
        inputs = torch.as_tensor(inputs, device=self.device).long()
        if inputs.shape != (N,) or bool(((inputs < 0) | (inputs >= U)).any()):
            raise ValueError(f"inputs must be [{N}] indices in 0…{U - 1}")
        r = inputs * N + torch.arange(N, device=self.device)
        sub = IntervalKernel(
            self.grid, self.inputs[:1], [rw[r] for rw in self.rows], self.starts, self.lower,
            self.upper, self.out_lower[r], self.out_upper[r], None, None,
            self.window_mass, lumped=self.lumped, axis_out_upper=self.axis_out_upper,
            mean_quantum=self.mean_quantum, axis_orders=self.axis_orders,
            label_margin=self.label_margin)
        # the derivatives of the shared factor tables (dense axes and their bands,
        # coefficients) carry over
        sub._cache.update({k: v for k, v in self._cache.items()
                           if k[0] in ("dense", "coef") + bands.CACHE_KEYS})
        if backup != "axis":
            sub._plan = contraction_plan(sub, self.grid.dim,
                                         order=[st.axis for st in self.plan().steps])
        if backup not in (None, "axis"):
            return sub
        made: dict = {}  # axis order → the sub-kernel's plan in it, each made once

        def in_order(p: ContractionPlan) -> ContractionPlan:
            order = tuple(st.axis for st in p.steps)
            if order not in made:
                made[order] = contraction_plan(sub, self.grid.dim, gemm=False, order=order)
            return made[order]

        sub._cache[("axis_plans",)] = tuple(in_order(p) for p in self.axis_plans())
        if backup is None or self.axis_orders != 1 or ("axis_plan",) in self._cache:
            sub._cache[("axis_plan",)] = in_order(self.axis_plan())
        # else the axis backup reads axis_plans alone: neither kernel makes an axis_plan (this
        # one's, of U·N rows, would need its plan() too); the policy kernel's, if asked for,
        # is in its own plan's order (any order is a sound nesting)
        return sub

    @property
    def tuple_ids(self) -> torch.Tensor:
        """[U·N] the column of each row in :meth:`contract_tuples`."""
        return self.plan().ids

    def plan(self, split: Optional[int] = None) -> ContractionPlan:
        """The contraction order of :meth:`contract_columns` (:func:`contraction_plan`,
        computed once, cached).

        Args:
            split: force this many axis steps (0…d) instead of the cheapest (for tests); such
                a plan is returned, not cached.
        """
        if self._plan is not None and split is None:
            return self._plan
        plan = contraction_plan(self, split)
        if split is None:
            self._plan = plan
        return plan


def _dense_outputs(full: torch.Tensor, st: AxisStep, lead: tuple, G: int, L: int
                   ) -> torch.Tensor:
    """A dense step's GEMM output [R_k, P·G·L] (rows: axis-rows; columns: the other axes left,
    the tuples so far, the value vectors) as the step's outputs [*lead, G', L] (the used
    (axis-row, tuple) pairs, in the plan's order a·G + g)."""
    P = math.prod(lead)
    full = full.reshape(-1, P, G, L).transpose(0, 1).reshape(P, -1, L)
    out = full if st.pairs is None else full.index_select(1, st.pairs)
    return out.reshape(*lead, st.heads.shape[0], L)


def _column_chunks(values: torch.Tensor, groups: int, per_col: int, budget: Optional[int],
                   block: Callable[[torch.Tensor], torch.Tensor]) -> torch.Tensor:
    """block(values) [N, L] → [groups, L], the L columns in chunks of ``budget`` bytes (None:
    all at once) at ``per_col`` bytes each."""
    L = values.shape[1]
    cols = L if budget is None else max(1, min(L, int(budget) // max(1, per_col)))
    if cols >= L:
        return block(values)
    out = values.new_empty(groups, L)
    for c0 in range(0, L, cols):
        out[:, c0:c0 + cols] = block(values[:, c0:c0 + cols])
    return out


def _sliding(X: torch.Tensor, W: int, largest: bool) -> torch.Tensor:
    """[P, n, C] → [P, n − W + 1, C]: the min (or max) of X[:, s:s + W] for every start s.

    By doubling: the extremes of windows of width w give those of width 2w in one elementwise
    pass, and a window of width W (w ≤ W < 2w) is the union of two of width w, so about
    log2(W) + 1 passes (no [P, n, W, C] temporary)."""
    n = X.shape[1]
    pick = torch.maximum if largest else torch.minimum
    m, w = X, 1
    while 2 * w <= W:
        m = pick(m[:, :m.shape[1] - w], m[:, w:])  # width 2w, length n − 2w + 1
        w *= 2
    if w == W:
        return m
    L = n - W + 1
    return pick(m[:, :L], m[:, W - w:W - w + L])

