"""The interval-MDP abstraction and its robust value iteration (DESIGN §10), beside the SSR one.

For every cell n, input u and successor cell j the abstraction holds sound bounds

    P̲(j | n, u) ≤ P(x⁺ ∈ cell j | x, u, θ) ≤ P̄(j | n, u)    for all x ∈ cell n, θ ∈ Θ,

with x⁺ = f(x, u; θ) + w, w ~ N(0, Σ), Σ diagonal. The mean f(x, u; θ) ranges over a box
[m̲, m̄] (interval arithmetic of :mod:`ssr_torch.intervals` over cell × bounding box of Θ; exact
for affine f), and P = ∏_d p_d(m_d) with p_d(m) = Φ((b_{j,d} − m)/σ_d) − Φ((a_{j,d} − m)/σ_d).
p_d is unimodal in m with its peak at the centre of j's interval, so over [m̲_d, m̄_d] its
minimum is at an end and its maximum at the clamped centre; products of per-axis bounds bound
the product. Per axis only a window of cells around the mean range is kept; everything else
(the rest of the grid and the outside of X) is one absorbing *outside* state with value 0 and
the interval [1 − P̄_R, 1 − P̲_R] ∩ [0, 1], where P_R is the probability of the window box R
(itself bounded per axis like a cell). With ``lump=True`` window slabs whose lower bound is 0
are lumped into the outside state as well (their upper mass is added to its upper bound): then
every listed transition has P̲ > 0, which Storm's robust model checker needs, and the model
solved here is the one exported by :func:`ssr_torch.storm.export_imdp_drn` (which folds listed
successors with P̲ = 0 into its fail state: exporting a kept kernel gives the lumped model's
value, a lower bound of the kept one). Lumping is sound but loose (nature may
send up to P̄ of a neighbour to the value-0 outside), so the solver's default keeps them.

Labels are exact on cells (:mod:`ssr_torch.spec.cells`: a cell has p only if all of it lies in
p's region, lacks p only if it misses the region, otherwise both letters are possible): on open
cells for successors, on the cells as ``Grid.locate`` assigns points for the initial state (an
x0 on a region's edge). δ = 0.

Robust backup (the adversary, nature, minimises the expectation over the interval polytope):
O-maximisation (Givan et al.; IntervalMDP.jl): sort successors by value ascending, start from P̲
and give the remaining mass 1 − ΣP̲ in that order, each up to P̄ (``method="sort"``, exact).
For large grids ``method="dual"`` uses LP duality instead: for any level λ,

    D(λ) = λ + Σ_j [P̲_j (v_j − λ)⁺ − P̄_j (λ − v_j)⁺]  ≤  min_{P̲ ≤ p ≤ P̄, Σp = 1} p·v,

with equality at the optimal λ; (v − λ)⁺ and (λ − v)⁺ are value vectors on the grid, so D is two
separable contractions per level (like the exact SSR kernel) and the max over a set of levels
(evenly spaced on [0, max v]) is a sound lower bound of the exact backup.
``method="product"`` (:meth:`IntervalKernel.robust_columns`) bounds the minimum over the
product of the per-axis polytopes instead — the true transitions are products of per-axis
masses, and every product distribution lies in the joint polytope, so this minimum is not
below the joint one — axis by axis, each step a 1-D LP-dual bound at the window's extremes
(and K − 2 levels between the line's extremes), as GEMMs where axis-rows are shared.

Shapes: rows r = u·N + n (input-major, like the SSR kernels), N cells, U inputs, window W_d per
axis, S = ∏_d W_d listed successors per row, Q DFA states.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import time
from dataclasses import dataclass, field
from typing import Callable, Dict, List, Mapping, Optional, Sequence

import numpy as np
import torch

from . import intervals as I
from .errors import InputError
from .grid import Grid, input_levels
from .kernels import interval_mass
from .kernels.exact import window_halfwidth
from .memory import available_bytes, progress_range, stage
from .options import mean_quantum as mean_quantum_of
from .spec import letter_masks, spec_dfa, successor_masks
from .spec.cells import cell_status as spec_cell_status
from .synthesis import ValueIterationResult, _iterate, _worst_successor

__all__ = ["IntervalKernel", "ImdpSynthesis", "BestOf", "mean_boxes", "imdp_bounds",
           "cell_status", "imdp_successors", "initial_successors", "o_maximise", "imdp_value_iteration",
           "plan_backup", "BackupPlan", "mean_lattice",
           "synthesize_imdp", "imdp_abstraction", "best_of", "closed_loop"]

log = logging.getLogger("ssr_torch")

#: rows × successors × value vectors per block of the sort backup (elements of one temporary)
SORT_BLOCK = 1 << 22
#: elements per gathered temporary of one contraction step
STEP_BLOCK = 1 << 22
#: elements up to which :meth:`IntervalKernel.dense_axis` keeps its matrix between sweeps
DENSE_CACHE = 1 << 22
#: elements ([axis-rows, W]) per block of the Gaussian-mass bounds of :func:`imdp_bounds`
BOUND_ELEMENTS = 1 << 20
#: rows per block of the interval evaluation of f
BOUND_CHUNK = 1 << 15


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
        mean_lo, mean_hi: [U, N, n] the mean boxes the bounds were computed from.
        axis_out_upper: per axis, [R_d] ō_d, an upper bound of the mass outside the window
            along axis d (for the ``product`` backup; None: :meth:`axis_outside`'s fallback).
        mean_quantum: per axis, the lattice (in cell widths) the mean boxes were widened to
            (0: exact boxes; :func:`imdp_bounds`).
    """

    grid: Grid
    inputs: np.ndarray
    rows: List[torch.Tensor]
    starts: List[torch.Tensor]
    lower: List[torch.Tensor]
    upper: List[torch.Tensor]
    out_lower: torch.Tensor
    out_upper: torch.Tensor
    mean_lo: torch.Tensor
    mean_hi: torch.Tensor
    window_mass: float = 1e-9
    lumped: bool = False
    axis_out_upper: Optional[List[torch.Tensor]] = None
    mean_quantum: tuple = ()
    _plan: Optional[dict] = field(default=None, repr=False)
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

    def margin(self, method: str) -> float:
        """The rounding margin of the ``sort``, ``dual`` or ``product`` backup."""
        return {"sort": lambda: self.rounding_margin, "dual": lambda: self.dual_margin,
                "product": lambda: self.product_margin}[method]()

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
        for st in plan["steps"]:
            k = st["axis"]
            sig = float(self.upper[k].double().sum(dim=1).max())
            total = total * (1 + 2 * sig) + 8 * (self.grid.cells[k] + st["window"] + 8) \
                * (2 + sig) * u
        if plan["box"] is not None:
            sig = math.prod(float(self.upper[d].double().sum(dim=1).max())
                            for d in plan["box"]["axes"])
            total = total * (1 + 2 * sig) + 8 * (plan["box"]["size"] + 8) * (2 + sig) * u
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
        return _column_chunks(values, plan["groups"], plan["bytes_per_column"], budget,
                              lambda v: self._contract_block(v, F, plan))

    def _contract_block(self, values: torch.Tensor, F: List[torch.Tensor], plan: dict):
        cells = list(self.grid.cells)
        Lc = values.shape[1]
        T = values.reshape(*cells, 1, Lc)  # [remaining axes..., G = 1, L]
        rem = list(range(self.grid.dim))
        for st in plan["steps"]:
            T = self._step(T, st, F is self.upper, rem)
            rem.remove(st["axis"])
        if plan["box"] is None:
            return T.reshape(-1, Lc)
        box = plan["box"]
        flat = T.reshape(-1, Lc)  # [∏ n_rem · G_t, L]
        G = box["heads"].shape[0]
        S = box["size"]
        out = flat.new_empty(G, Lc)
        step = max(1, STEP_BLOCK // max(1, S * max(Lc, 8)))
        for s in range(0, G, step):
            e = min(G, s + step)
            idx, (fac,) = self._box_rows(box, (F,), s, e)  # [c, S]
            torch.bmm(fac[:, None, :], flat[idx], out=out[s:e, None])
        return out

    def _step(self, T: torch.Tensor, st: dict, upper: bool, rem: List[int]) -> torch.Tensor:
        """One contraction step of :meth:`plan` along axis ``st["axis"]`` with the lower or upper
        factors: [remaining axes..., G, L] → [remaining axes but this one..., G', L]."""
        F = self.upper if upper else self.lower
        k = st["axis"]
        pos = rem.index(k)
        Lc = T.shape[-1]
        heads, first, W = st["heads"], st["first"], st["window"]
        Gn = heads.shape[0]
        if st["dense"] is not None:  # most pairs used: one GEMM over the whole axis
            lead = tuple(T.shape[i] for i in range(len(rem)) if i != pos)
            n_k, G = T.shape[pos], T.shape[-2]
            D = self.dense_axis(k, upper)  # [R_k, n_k]
            full = D @ T.movedim(pos, 0).reshape(n_k, -1)  # [R_k, P·G·L]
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
            f = F[k][heads[s:e]]  # [c, W]: per block, not [G', W] at once
            col = first[s:e]  # window cell w of output g sits at first[g] + w·G
            torch.mul(T.index_select(1, col), f[None, :, 0, None], out=o)
            for w in range(1, W):  # [P, c, L] row gathers and one fused multiply-add each
                o.addcmul_(T.index_select(1, col + w * G), f[None, :, w, None])
        return out.reshape(*lead, Gn, Lc)

    def axis_outside(self, d: int) -> torch.Tensor:
        """[R_d] ō_d: an upper bound of the mass that falls outside axis-row a's window along
        axis d (beyond the grid, in the tails, or in a lumped slab) for every mean in its
        range: the stored bound 1 − P̲_R,d (+ lumped mass) of :func:`imdp_bounds`, else the
        sound fallback 1 − Σ_w P̲_d (the outside mass is 1 − Σ_w p_w ≤ 1 − Σ_w P̲_w)."""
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
            raise InputError("abstraction.imdp_levels", f"must be ≥ 2 for the product backup, "
                             f"got {levels}")
        plan = self.plan()
        return _column_chunks(values, plan["groups"],
                              (3 + 4 * (levels - 2)) * plan["bytes_per_column"], budget,
                              lambda v: self._robust_block(v, plan, levels))

    def _stamp(self, d: int) -> tuple:
        """Identity and in-place version of axis d's factors and ō: a cached derivative of a
        kernel whose tensors were replaced or changed is not reused."""
        ts = [self.lower[d], self.upper[d]]
        if self.axis_out_upper is not None:
            ts.append(self.axis_out_upper[d])
        return tuple((id(t), t._version) for t in ts)

    def _robust_coefficients(self, k: int) -> tuple:
        """[R_k] c_lo = 1 − ō − Σ_w P̲, c_hi = 1 − ō − Σ_w P̄ and 1 − ō of axis k's rows
        (cached)."""
        key = ("coef", k) + self._stamp(k)
        if key not in self._cache:
            keep = 1.0 - self.axis_outside(k)
            self._cache[key] = (keep - self.lower[k].sum(dim=1),
                                keep - self.upper[k].sum(dim=1), keep)
        return self._cache[key]

    def _robust_step(self, T: torch.Tensor, st: dict, rem: List[int], levels: int = 2
                     ) -> torch.Tensor:
        """One step of :meth:`robust_columns` along axis ``st["axis"]``: max(D(min), D(max))
        per output, [remaining axes..., G, L] → [remaining axes but this one..., G', L]."""
        k = st["axis"]
        pos = rem.index(k)
        Lc, G = T.shape[-1], T.shape[-2]
        W, heads = st["window"], st["heads"]
        c_lo, c_hi, _ = self._robust_coefficients(k)
        if st["dense"] is not None:  # GEMMs over the whole axis, extremes by window start
            lead = tuple(T.shape[i] for i in range(len(rem)) if i != pos)
            n_k = T.shape[pos]
            X = T.movedim(pos, 0).reshape(n_k, -1)  # [n_k, P·G·L]
            starts = self.starts[k]
            R = starts.shape[0]
            ab = self.dense_axis(k, None) @ X  # [2 R_k, P·G·L]: lower, then upper factors
            a, b = ab[:R], ab[R:]
            a.addcmul_(_sliding(X[None], W, largest=False)[0].index_select(0, starts),
                       c_lo[:, None])
            b.addcmul_(_sliding(X[None], W, largest=True)[0].index_select(0, starts),
                       c_hi[:, None])
            full = torch.maximum(a, b, out=a)
            del b, ab
            return self._interior_levels(_dense_outputs(full, st, lead, G, Lc), T, st, rem,
                                         levels)
        X = T.movedim(pos, -3)
        lead = X.shape[:-3]
        n_k = X.shape[-3]
        X = X.reshape(-1, n_k, G * Lc)  # [P, n_k, G·L]
        first = st["first"]  # window start · G + tail, into the flattened (n_k, G)
        lo_x = _sliding(X, W, largest=False).reshape(X.shape[0], -1, Lc).index_select(1, first)
        hi_x = _sliding(X, W, largest=True).reshape(X.shape[0], -1, Lc).index_select(1, first)
        del X
        a = self._step(T, st, False, rem)
        new_shape = a.shape
        a = a.reshape(lo_x.shape).addcmul_(lo_x, c_lo[heads][None, :, None])
        b = self._step(T, st, True, rem).reshape(hi_x.shape).addcmul_(hi_x,
                                                                      c_hi[heads][None, :, None])
        out = torch.maximum(a, b, out=a).reshape(new_shape)
        return self._interior_levels(out, T, st, rem, levels)

    def _interior_levels(self, out: torch.Tensor, T: torch.Tensor, st: dict, rem: List[int],
                         levels: int) -> torch.Tensor:
        """max(out, D(λ_i)) for the K − 2 levels λ_i evenly spaced (strictly) between the min
        and max of T along the step's axis, per column; out [lead..., G', L]."""
        if levels <= 2:
            return out
        k = st["axis"]
        pos = rem.index(k)
        Lc, G = T.shape[-1], T.shape[-2]
        lo, hi = T.amin(dim=pos, keepdim=True), T.amax(dim=pos, keepdim=True)
        t = torch.linspace(0.0, 1.0, levels, dtype=T.dtype, device=T.device)[1:-1]
        lam = lo[..., None] + (hi - lo)[..., None] * t  # [..., 1 (axis k), ..., G, L, K − 2]
        A = (T[..., None] - lam).clamp_(min=0.0).reshape(*T.shape[:-1], -1)
        D = self._step(A, st, False, rem)  # [lead..., G', L·(K − 2)]
        del A
        B = (lam - T[..., None]).clamp_(min=0.0).reshape(*T.shape[:-1], -1)
        D -= self._step(B, st, True, rem)
        del B
        heads, tails = st["heads"], st["first"] % G  # output g' ↔ (axis-row, tuple before)
        lam_out = lam.squeeze(pos).reshape(-1, G, Lc * (levels - 2)).index_select(1, tails)
        keep = self._robust_coefficients(k)[2][heads]
        D = D.reshape(lam_out.shape).addcmul_(lam_out, keep[None, :, None])
        best = D.reshape(*out.shape, levels - 2).amax(dim=-1)
        return torch.maximum(out, best, out=out)

    def _robust_block(self, values: torch.Tensor, plan: dict, levels: int) -> torch.Tensor:
        cells = list(self.grid.cells)
        Lc = values.shape[1]
        T = values.reshape(*cells, 1, Lc)
        rem = list(range(self.grid.dim))
        for st in plan["steps"]:
            T = self._robust_step(T, st, rem, levels)
            rem.remove(st["axis"])
        if plan["box"] is None:
            return T.reshape(-1, Lc)
        box = plan["box"]
        flat = T.reshape(-1, Lc)
        G = box["heads"].shape[0]
        S = box["size"]
        out = flat.new_empty(G, Lc)
        outside = [self.axis_outside(d) for d in box["axes"]]
        Ki = max(0, levels - 2)
        t = torch.linspace(0.0, 1.0, levels, dtype=flat.dtype, device=flat.device)[1:-1]
        step = max(1, STEP_BLOCK // max(1, S * max(Lc * (1 + 2 * Ki), 8)))
        for s in range(0, G, step):
            e = min(G, s + step)
            idx, (f_lo, f_hi) = self._box_rows(box, (self.lower, self.upper), s, e)  # [c, S]
            x = flat[idx]  # [c, S, L]
            inside = torch.ones(e - s, dtype=flat.dtype, device=flat.device)
            for i, o in enumerate(outside):  # window-box mass ≥ ∏_d (1 − ō_d)
                inside = inside * (1.0 - o[box["heads"][s:e, i]])
            c_lo = (inside - f_lo.sum(dim=1))[:, None]
            c_hi = (inside - f_hi.sum(dim=1))[:, None]
            x_lo, x_hi = x.amin(dim=1), x.amax(dim=1)  # [c, L]
            a = torch.bmm(f_lo[:, None, :], x)[:, 0].addcmul_(x_lo, c_lo)
            b = torch.bmm(f_hi[:, None, :], x)[:, 0].addcmul_(x_hi, c_hi)
            best = torch.maximum(a, b, out=a)
            if Ki:  # interior levels between the box's min and max, per tuple
                lam = x_lo[:, :, None] + (x_hi - x_lo)[:, :, None] * t  # [c, L, Ki]
                A = (x[..., None] - lam[:, None]).clamp_(min=0.0).reshape(e - s, S, -1)
                D = torch.bmm(f_lo[:, None, :], A)[:, 0]
                del A
                B = (lam[:, None] - x[..., None]).clamp_(min=0.0).reshape(e - s, S, -1)
                D -= torch.bmm(f_hi[:, None, :], B)[:, 0]
                del B
                D = D.reshape(lam.shape).addcmul_(lam, inside[:, None, None])
                best = torch.maximum(best, D.amax(dim=2), out=best)
            out[s:e] = best
        return out

    def _box_rows(self, box: dict, Fs: Sequence[List[torch.Tensor]], s: int, e: int):
        """(flat index [c, S], [factor product [c, S] of each of ``Fs``]) of the window boxes
        of tuples s..e (``Fs``: e.g. (lower,) or (lower, upper))."""
        heads = box["heads"][s:e]  # [c, len(axes) + 1]: axis-rows, then the tuple index g_t
        c = heads.shape[0]
        idx = heads[:, -1:].clone()
        facs = [torch.ones(c, 1, dtype=F[0].dtype, device=F[0].device) for F in Fs]
        # the flat layout of T: remaining axes in order, then G_t
        G_t = box["groups_before"]
        for i, d in enumerate(box["axes"]):
            stride = G_t * math.prod(self.grid.cells[a] for a in box["axes"][i + 1:])
            a = heads[:, i]
            W = Fs[0][d].shape[1]
            col = self.starts[d][a][:, None] + torch.arange(W, device=a.device)
            idx = (idx[:, :, None] + (col * stride)[:, None, :]).reshape(c, -1)
            facs = [(f[:, :, None] * F[d][a][:, None, :]).reshape(c, -1)
                    for f, F in zip(facs, Fs)]
        return idx, facs

    def dense_axis(self, d: int, upper: Optional[bool]) -> torch.Tensor:
        """[R_d, n_d] the lower (``upper`` False) or upper factors of axis d scattered into the
        whole axis (zeros elsewhere), or both stacked [2 R_d, n_d] (``upper`` None); cached up
        to :data:`DENSE_CACHE` elements."""
        key = ("dense", d, upper) + self._stamp(d)
        if key in self._cache:
            return self._cache[key]
        D = self._dense_axis(d, upper)
        if D.numel() <= DENSE_CACHE:
            self._cache[key] = D
        return D

    def _dense_axis(self, d: int, upper: Optional[bool]) -> torch.Tensor:
        if upper is None:  # both, stacked: [2 R_d, n_d]
            return torch.cat([self._dense_axis(d, False), self._dense_axis(d, True)])
        F = self.upper[d] if upper else self.lower[d]
        R, W = F.shape
        out = torch.zeros(R, self.grid.cells[d], dtype=F.dtype, device=F.device)
        col = self.starts[d][:, None] + torch.arange(W, device=F.device)
        return out.scatter_(1, col, F)

    @property
    def tuple_ids(self) -> torch.Tensor:
        """[U·N] the column of each row in :meth:`contract_tuples`."""
        return self.plan()["ids"]

    def plan(self, split: Optional[int] = None) -> dict:
        """The contraction order of :meth:`contract_columns` (computed once, cached).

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
            split: force this many axis steps (0…d) instead of the cheapest (for tests); such
                a plan is returned, not cached.
        Returns a dict: ``steps`` (axis, heads, first, window, dense), ``box`` (or None),
        ``ids`` [U·N], ``groups``, ``cost`` (multiply-adds per value vector),
        ``bytes_per_column``.
        """
        if self._plan is not None and split is None:
            return self._plan
        dim, cells = self.grid.dim, list(self.grid.cells)
        dev = self.device
        Wd = [int(f.shape[1]) for f in self.lower]
        R = self.n_inputs * self.n_cells
        def tuples(axes):
            """(distinct count, inverse [U·N]) of the tuples of axis-rows on ``axes`` (1-D
            uniques of pair codes, faster than a unique over rows)."""
            ids, G = torch.zeros(R, dtype=torch.long, device=dev), 1
            for a in axes:
                uniq, ids = torch.unique(self.rows[a] * G + ids, return_inverse=True)
                G = uniq.shape[0]
            return G, ids

        G_final, final_ids = tuples(range(dim))
        # one row per final tuple: its axis-rows
        first = torch.full((G_final,), R, dtype=torch.long, device=dev)
        first.scatter_reduce_(0, final_ids, torch.arange(R, device=dev), reduce="amin")
        final = torch.stack([self.rows[a][first] for a in range(dim)], dim=1)  # [G_final, d]
        # the distinct tuples of axis-rows of every subset of axes (the order of the steps
        # does not change them), then the cheapest path over the subsets (dynamic programming)
        count = {0: 1}
        for mask in range(1, 1 << dim):
            axes = [a for a in range(dim) if mask >> a & 1]
            count[mask] = tuples(axes)[0] if len(axes) > 1 else int(self.lower[axes[0]].shape[0])
        best = {0: (0.0, None)}  # mask → (cost, previous mask)
        for mask in sorted(range(1 << dim), key=lambda m: bin(m).count("1")):
            if mask not in best:
                continue
            left = [a for a in range(dim) if not mask >> a & 1]
            for k in left:
                P = math.prod(cells[a] for a in left if a != k)
                nxt = mask | 1 << k
                c = best[mask][0] + _step_cost(P, count[nxt], Wd[k], self.lower[k].shape[0],
                                               count[mask], cells[k])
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
        seq = []
        ids, G = torch.zeros(R, dtype=torch.long, device=dev), 1
        for k in path:
            uniq, inv = torch.unique(self.rows[k] * G + ids, return_inverse=True)
            seq.append((k, uniq, inv, G, None))
            ids, G = inv, uniq.shape[0]
        best_t = len(path)
        steps, ids, G = [], torch.zeros(R, dtype=torch.long, device=dev), 1
        mem = self.n_cells  # elements per value vector of the largest live tensors
        rem = list(range(dim))
        for k, uniq, inv, G_prev, cost in seq[:best_t]:
            heads, tails = uniq // G_prev, uniq % G_prev
            # [G'] the first window cell of each output in the flattened (n_k, G) of the step's
            # input; cell w is first + w·G (an index [G', W] would take 8·G'·W bytes)
            first = self.starts[k][heads] * G_prev + tails
            P = math.prod(cells[a] for a in rem if a != k)
            R_k = self.lower[k].shape[0]
            dense = _dense_step(P, uniq.shape[0], Wd[k], R_k, G_prev, cells[k])
            # a dense step holds its GEMM output and, with other axes left (P > 1), the
            # transposed copy :func:`_dense_outputs` makes of it
            mem = max(mem, P * cells[k] * G_prev * 2 + P * uniq.shape[0]
                      + (P * R_k * G_prev * (2 if P > 1 else 1) if dense else 0))
            if dense and uniq.shape[0] == R_k * G_prev:  # every pair used, in GEMM order
                dense = True
            elif dense:
                dense = uniq
            steps.append({"axis": k, "heads": heads, "first": first, "window": Wd[k],
                          "dense": dense if dense is not False else None})
            rem.remove(k)
            ids, G = inv, uniq.shape[0]
        box = None
        if rem:
            # per final tuple: its axis-rows on the axes left and its index after the steps
            g_t = torch.empty(G_final, dtype=torch.long, device=dev)
            g_t[final_ids] = ids
            heads = torch.cat([final[:, rem], g_t[:, None]], dim=1)
            box = {"axes": rem, "heads": heads, "groups_before": G,
                   "size": math.prod(Wd[a] for a in rem)}
            mem = max(mem, math.prod(cells[a] for a in rem) * G + G_final)
            ids, G = final_ids, G_final
        plan = {"steps": steps, "box": box, "ids": ids, "groups": G, "cost": best_cost,
                "bytes_per_column": 8 * (mem + STEP_BLOCK // 64)}
        if split is None:
            self._plan = plan
        return plan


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


def _dense_outputs(full: torch.Tensor, st: dict, lead: tuple, G: int, L: int) -> torch.Tensor:
    """A dense step's GEMM output [R_k, P·G·L] (rows: axis-rows; columns: the other axes left,
    the tuples so far, the value vectors) as the step's outputs [*lead, G', L] (the used
    (axis-row, tuple) pairs, in the plan's order a·G + g)."""
    P = math.prod(lead)
    full = full.reshape(-1, P, G, L).transpose(0, 1).reshape(P, -1, L)
    out = full if st["dense"] is True else full.index_select(1, st["dense"])
    return out.reshape(*lead, st["heads"].shape[0], L)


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


# ------------------------------------------------------------------------------ bounds

def mean_boxes(system, grid: Grid, inputs: torch.Tensor, *, chunk: int = BOUND_CHUNK):
    """Boxes enclosing f(cell n, u; Θ) for every input and cell: (lo, hi), each [U, N, n].

    By :func:`ssr_torch.intervals.bound` over the cell box × the bounding box of Θ (sound for a
    polytope Θ too; exact for affine f, whose variables each appear once).
    """
    U, N, n = inputs.shape[0], grid.n_cells, grid.dim
    centres = grid.centres(dtype=torch.float64)
    half = torch.as_tensor(grid.width / 2.0, dtype=torch.float64)
    th = I.Interval(torch.as_tensor(system.theta_set.lo, dtype=torch.float64),
                    torch.as_tensor(system.theta_set.hi, dtype=torch.float64))
    x_rows = centres[None].expand(U, N, n).reshape(U * N, n)
    u_rows = inputs.double().cpu()[:, None].expand(U, N, -1).reshape(U * N, -1)
    lo = torch.empty(U * N, n, dtype=torch.float64)
    hi = torch.empty(U * N, n, dtype=torch.float64)
    for s in range(0, U * N, chunk):
        xs = x_rows[s:s + chunk]
        # the cell [c − h/2, c + h/2] widened by a few ulps: c and h are rounded, the true
        # edges are lo + k·(hi − lo)/n
        pad = 8 * torch.finfo(torch.float64).eps * (xs.abs() + half)
        box = I.Interval(xs - half - pad, xs + half + pad)
        try:
            out = I.bound(lambda x, u, t: system.mean(x, u, t), box, u_rows[s:s + chunk], th)
        except (TypeError, NotImplementedError, AttributeError, ValueError, RuntimeError) as err:
            raise InputError("system.model", "the IMDP abstraction needs f written with "
                             f"ssr_torch.intervals operations (interval evaluation failed: {err})"
                             ) from None
        if tuple(out.shape) != (xs.shape[0], n):
            raise InputError("system.model", f"f on intervals returned shape {tuple(out.shape)}")
        lo[s:s + chunk], hi[s:s + chunk] = out.lo, out.hi
    if not bool(torch.isfinite(lo).all() and torch.isfinite(hi).all()):
        raise InputError("system.model", "f is not finite on some cell (interval bound)")
    return lo.reshape(U, N, n), hi.reshape(U, N, n)


def _mass_bounds(a: torch.Tensor, b: torch.Tensor, lo: torch.Tensor, hi: torch.Tensor,
                 sigma: float, slack: torch.Tensor):
    """min and max over m ∈ [lo, hi] of Φ((b − m)/σ) − Φ((a − m)/σ), widened by ``slack``.

    Unimodal in m with its peak at (a + b)/2: the minimum is at an end, the maximum at the
    centre clamped to [lo, hi] (a, b [R, W] or [R]; lo, hi broadcastable).
    """
    def p(m):
        return interval_mass((a - m) / sigma, (b - m) / sigma)

    p_lo, p_hi = p(lo), p(hi)
    p_c = p(torch.minimum(torch.maximum((a + b) / 2.0, lo), hi))
    low = (torch.minimum(p_lo, p_hi) - slack).clamp_(min=0.0)
    up = (torch.maximum(torch.maximum(p_lo, p_hi), p_c) + slack).clamp_(max=1.0)
    return low, up


#: float64 numbers per (input, cell) row and state axis that :func:`imdp_bounds` holds at its
#: peak (the mean boxes and their uniques, the window starts, the outside-mass products), and
#: per row besides: measured 290 B a row on linear 300², 243 B on 600² (2 axes)
BOUNDS_PER_AXIS, BOUNDS_PER_ROW = 4, 28
#: float64 temporaries of :data:`BOUND_ELEMENTS` each that one block of :func:`_mass_bounds`
#: holds at its peak (the edges, the three masses with ``ndtr``'s temporaries, the bounds)
BOUND_BLOCK_TEMPS = 20


def bounds_bytes(n_inputs: int, n_cells: int, dim: int) -> int:
    """Estimated peak bytes of :func:`imdp_bounds` (before it allocates anything): the rows'
    arrays and one block of window masses."""
    return 8 * int(n_inputs) * int(n_cells) * (BOUNDS_PER_AXIS * int(dim) + BOUNDS_PER_ROW) \
        + 8 * BOUND_BLOCK_TEMPS * BOUND_ELEMENTS


def _check_bounds_memory(n_inputs: int, n_cells: int, dim: int,
                         memory_budget: Optional[int]) -> int:
    """Refuse an IMDP whose transition bounds alone exceed the budget (None: 3/4 of the
    available memory), before they are computed; returns the estimate."""
    need, budget = bounds_bytes(n_inputs, n_cells, dim), _budget(memory_budget)
    if budget is not None and need > budget:
        raise InputError("solver.memory_budget" if memory_budget is not None else "grid.cells",
                         f"the IMDP's transition bounds need about {need / 2**30:.2f} GiB "
                         f"({n_inputs} inputs × {n_cells} cells), more than the "
                         f"{budget / 2**30:.2f} GiB allowed; fewer cells (grid.cells), fewer "
                         "inputs (grid.inputs_per_axis) or a larger solver.memory_budget help")
    return need


def imdp_bounds(system, grid: Grid, inputs, *, window_mass: float = 1e-9,
                dtype: torch.dtype = torch.float64, device=None,
                means: Optional[tuple] = None, lump: bool = False,
                mean_quantum=0.0) -> IntervalKernel:
    """The IMDP abstraction of ``system`` on ``grid`` with inputs [U, m] (DESIGN §10).

    Args:
        system: a linear or nonlinear parametric system with diagonal Σ.
        inputs: [U, m] the finite inputs (e.g. :func:`ssr_torch.grid.input_levels`).
        window_mass: the most Gaussian mass per axis (two tails together, split over the d
            axes) that a window may leave out around the mean range; what it leaves out goes to
            the outside state (sound whatever its value).
        means: optional (lo, hi) [U, N, n] mean boxes (default :func:`mean_boxes`).
        lump: move the window slabs whose lower bound is 0 into the outside state (their upper
            mass is added to its upper bound), so that every listed transition has P̲ > 0, as
            Storm's robust model checker needs (:func:`ssr_torch.storm.export_imdp_drn` folds
            them into its fail state itself, so a kept kernel exports as the lumped one).
            Sound but loose: nature may then send that mass to the value-0 outside state
            instead of the neighbouring cells (on the integrator chain at 20³ it turns every
            bound into 0). Off by default; on for the Storm cross-checks.
        mean_quantum: widen each mean box outward to the lattice grid.lo + k·q_d with
            q_d = mean_quantum · h_d (a number or one per axis; 0: exact boxes). Sound, since a
            wider mean range only widens every interval; rows whose widened boxes agree share
            one axis-row, which makes the product backup a few GEMMs (Van der Pol 200²: one
            K = 2 sweep 1.1 s exact, 0.1 s at 1, 0.01 s at 2) and the factors small, at the
            price of looser bounds (Van der Pol 100²: S mean 0.770 exact, 0.721 / 0.673 /
            0.555 at 0.5 / 1 / 2).
    Returns:
        the :class:`IntervalKernel`; the bounds are computed in float64 and stored in ``dtype``
        (lower bounds rounded down, upper bounds up).
    """
    if not system.noise.is_diagonal:
        raise InputError("system.noise_cov", "the IMDP abstraction needs a diagonal covariance")
    if grid.dim != system.state_dim:
        raise InputError("grid.cells", f"has {grid.dim} axes but the state has dimension "
                         f"{system.state_dim}")
    if not (0.0 < window_mass < 1.0):
        raise InputError("solver.window_mass", f"must lie in (0, 1), got {window_mass}")
    dev = torch.device(device) if device is not None else torch.device("cpu")
    u = torch.as_tensor(np.asarray(inputs), dtype=torch.float64)
    U, N, n = u.shape[0], grid.n_cells, grid.dim
    lo, hi = mean_boxes(system, grid, u) if means is None else means
    lo = lo.reshape(U * N, n).to(dev, torch.float64)
    hi = hi.reshape(U * N, n).to(dev, torch.float64)
    quantum = mean_lattice(grid, mean_quantum)
    if np.any(quantum > 0):
        lo, hi = _quantise_outward(lo, hi, grid, quantum)
    sigma = system.noise.sigma
    h = grid.width
    eps = torch.finfo(torch.float64).eps
    rows, starts, lowers, uppers, axis_out = [], [], [], [], []
    out_lo_prod = torch.ones(U * N, dtype=torch.float64, device=dev)  # ∏_d max P_R,d
    out_hi_prod = torch.ones(U * N, dtype=torch.float64, device=dev)  # ∏_d min P_R,d
    kept_hi = torch.ones(U * N, dtype=torch.float64, device=dev)  # ∏_d Σ upper (after lumping)
    full_hi = torch.ones(U * N, dtype=torch.float64, device=dev)  # ∏_d Σ upper (before)
    for d in range(n):
        # distinct (m̲_d, m̄_d) pairs: two 1-D uniques and one of the combined code (fast)
        vlo, ilo = torch.unique(lo[:, d], return_inverse=True)
        vhi, ihi = torch.unique(hi[:, d], return_inverse=True)
        code, inv = torch.unique(ilo * len(vhi) + ihi, return_inverse=True)
        mlo, mhi = vlo[code // len(vhi)], vhi[code % len(vhi)]
        edges = torch.as_tensor(grid.edges(d), dtype=torch.float64, device=dev)
        nd = grid.cells[d]
        w = window_halfwidth(float(sigma[d]), float(h[d]), window_mass / n)
        k_lo = torch.floor((mlo - grid.lo[d]) / h[d]).long() - w
        k_hi = torch.floor((mhi - grid.lo[d]) / h[d]).long() + w
        W = int(min(nd, max(1, int((k_hi - k_lo).max()) + 1)))
        start = k_lo.clamp(min=0, max=nd - W)
        # rounding of the edges, of the means and of Φ: absolute slack on each factor
        scale = float(edges.abs().max()) + float(torch.maximum(mlo.abs(), mhi.abs()).max())
        slack = torch.tensor(eps * (16.0 + 4.0 * scale / float(sigma[d])), dtype=torch.float64)
        R_d = mlo.shape[0]
        low = torch.empty(R_d, W, dtype=dtype, device=dev)  # stored rounded down
        up = torch.empty(R_d, W, dtype=dtype, device=dev)  # stored rounded up
        up_sum = torch.empty(R_d, dtype=torch.float64, device=dev)  # Σ_w P̄ before lumping
        kept_sum = torch.empty(R_d, dtype=torch.float64, device=dev)  # and after
        lumped_d = torch.zeros_like(mlo)
        step = max(1, BOUND_ELEMENTS // W)  # axis-rows per block: the Φ temporaries stay small
        for a0 in progress_range(range(0, R_d, step), f"IMDP bounds, axis {d + 1} of {n}",
                                 "block"):
            a1 = min(R_d, a0 + step)
            col = start[a0:a1, None] + torch.arange(W, device=dev)
            lo_b, up_b = _mass_bounds(edges[col], edges[col + 1], mlo[a0:a1, None],
                                      mhi[a0:a1, None], float(sigma[d]), slack)
            up_sum[a0:a1] = up_b.sum(dim=1)
            if lump:  # lump P̲ = 0 slabs into outside
                lumped_d[a0:a1] = torch.where(lo_b > 0, torch.zeros_like(up_b), up_b).sum(dim=1)
                up_b = torch.where(lo_b > 0, up_b, torch.zeros_like(up_b))
            kept_sum[a0:a1] = up_b.sum(dim=1)
            low[a0:a1] = _round(lo_b, dtype, down=True)
            up[a0:a1] = _round(up_b, dtype, down=False)
        full_hi = full_hi * up_sum[inv]
        kept_hi = kept_hi * kept_sum[inv]
        r_lo, r_hi = _mass_bounds(edges[start], edges[start + W], mlo, mhi, float(sigma[d]),
                                  slack)
        out_hi_prod = out_hi_prod * r_lo[inv]
        out_lo_prod = out_lo_prod * r_hi[inv]
        # ō_d per axis-row: 1 − (lower bound of the window mass) + the lumped slabs, rounded up
        tiny_d = 8 * (W + 2) * eps
        axis_out.append(_round((1.0 - r_lo + lumped_d * (1 + tiny_d) + tiny_d).clamp(0.0, 1.0),
                               dtype, down=False))
        rows.append(inv)
        starts.append(start)
        lowers.append(low)
        uppers.append(up)
    tiny = 8 * n * eps
    out_lo = (1.0 - out_lo_prod - tiny).clamp(0.0, 1.0)
    # the lumped slabs' upper mass, rounded up
    lumped = ((full_hi - kept_hi) * (1 + tiny) + tiny).clamp(min=0.0)
    out_hi = (1.0 - out_hi_prod + tiny + lumped).clamp(0.0, 1.0)
    return IntervalKernel(grid, np.asarray(inputs, dtype=np.float64), rows, starts, lowers,
                          uppers, _round(out_lo, dtype, True), _round(out_hi, dtype, False),
                          lo.reshape(U, N, n), hi.reshape(U, N, n), window_mass, lumped=lump,
                          axis_out_upper=axis_out, mean_quantum=tuple(float(v) for v in quantum))


def mean_lattice(grid: Grid, mean_quantum) -> np.ndarray:
    """``abstraction.imdp_mean_quantum`` checked against ``grid``: [n] cell widths per axis.

    Raises:
        InputError: not numbers ≥ 0, the wrong number of entries, or a lattice step too fine
            to be represented beside the grid's coordinates (below 10³ ulps of them) or wider
            than the grid (every box would span it).
    """
    quantum = mean_quantum_of(mean_quantum, grid.dim)
    step = grid.width * quantum
    extent = np.asarray(grid.hi, dtype=np.float64) - np.asarray(grid.lo, dtype=np.float64)
    scale = max(float(np.abs(grid.lo).max()), float(np.abs(grid.hi).max()), 1.0)
    tiny = 1e3 * np.finfo(np.float64).eps * scale
    if not np.all(np.isfinite(step)) or np.any((quantum > 0) & ((step < tiny) | (step > extent))):
        raise InputError("abstraction.imdp_mean_quantum", f"gives a lattice step of "
                         f"{step.tolist()} (cell widths {grid.width.tolist()}); where not 0 it "
                         f"must lie between {tiny:.3g} (representable beside the grid's "
                         f"coordinates) and the grid's extent {extent.tolist()}")
    return quantum


def _quantise_outward(lo: torch.Tensor, hi: torch.Tensor, grid: Grid, quantum: np.ndarray):
    """The mean boxes [lo, hi] [R, n] widened outward to the lattice grid.lo_d + k·q_d,
    q_d = quantum_d · h_d (``quantum`` from :func:`mean_lattice`; axes with quantum_d = 0 are
    left as they are): the smallest lattice box containing each, up to one lattice step where
    the rounded arithmetic misplaces a point. A last min/max with the input makes containment
    exact whatever the rounding."""
    base = torch.as_tensor(grid.lo, dtype=torch.float64, device=lo.device)
    q = torch.as_tensor(grid.width * quantum, dtype=torch.float64, device=lo.device)
    on = q > 0
    qs = torch.where(on, q, torch.ones_like(q))
    qlo = base + torch.floor((lo - base) / qs) * qs
    qlo = torch.where(qlo > lo, qlo - qs, qlo)
    qhi = base + torch.ceil((hi - base) / qs) * qs
    qhi = torch.where(qhi < hi, qhi + qs, qhi)
    return (torch.where(on, torch.minimum(qlo, lo), lo),
            torch.where(on, torch.maximum(qhi, hi), hi))


def _round(x: torch.Tensor, dtype: torch.dtype, down: bool) -> torch.Tensor:
    """Cast to dtype, rounding down (lower bounds) or up (upper bounds)."""
    y = x.to(dtype)
    if dtype == x.dtype:
        return y
    bad = (y.double() > x) if down else (y.double() < x)
    step = torch.full_like(y, -math.inf if down else math.inf)
    return torch.where(bad, torch.nextafter(y, step), y)


# ------------------------------------------------------------------------------ labels

def cell_status(system, grid: Grid, regions: Mapping, aps: Sequence[str], *,
                initial: bool = False) -> torch.Tensor:
    """Exact status of every AP on every cell, Int8Tensor [k, N]
    (:func:`ssr_torch.spec.cells.cell_status` with the system's output map C): on open cells
    for successors (they land on an edge with probability 0), on the cells as
    ``Grid.locate`` assigns points (``initial``) for the initial state."""
    return spec_cell_status(system.C, grid, regions, aps, initial=initial)


def imdp_successors(system, grid: Grid, regions: Mapping, dfa) -> torch.Tensor:
    """τ̄ on open cells, for successors: [Q, Q, N] bool (q' ∈ τ̄(q, n) ⇔ some letter of the
    interior of cell n leads there)."""
    status = cell_status(system, grid, regions, dfa.aps)
    return successor_masks(dfa, letter_masks(status))


def initial_successors(system, grid: Grid, regions: Mapping, dfa) -> torch.Tensor:
    """τ̄(q0, ·) for the initial state: [Q, N] bool, from the letters of every point that
    ``Grid.locate`` assigns to the cell, its edges included (an x0 on a region's edge;
    DESIGN §10: S(x0) holds for every x0 of the cell)."""
    status = cell_status(system, grid, regions, dfa.aps, initial=True)
    return successor_masks(dfa, letter_masks(status))[dfa.initial]


# ------------------------------------------------------------------------------ backups

def o_maximise(values: torch.Tensor, lower: torch.Tensor, upper: torch.Tensor,
               out_lower: torch.Tensor, out_upper: torch.Tensor) -> torch.Tensor:
    """min_p Σ_j p_j v_j over {P̲ ≤ p ≤ P̄, p_out ∈ [o̲, ō], Σ p = 1} with v_out = 0.

    O-maximisation: start from the lower bounds, give the rest 1 − ΣP̲ − o̲ to the outside state
    first (value 0), then to the successors by ascending value, each up to its P̄. Values must
    be ≥ 0 (they are: values of the product).

    Args:
        values: [L, R, S]; lower, upper: [R, S]; out_lower, out_upper: [R].
    Returns:
        [L, R].
    """
    base = (values * lower).sum(dim=-1)
    rest = (1.0 - lower.sum(dim=-1) - out_lower).clamp(min=0.0)
    rest = (rest - (out_upper - out_lower)).clamp(min=0.0)  # what the outside cannot take
    v, perm = torch.sort(values, dim=-1)
    gap = (upper - lower).expand_as(values).gather(-1, perm)
    before = torch.cumsum(gap, dim=-1) - gap
    give = torch.minimum((rest[..., None] - before).clamp(min=0.0), gap)
    return base + (give * v).sum(dim=-1)


def _levels(Wv: torch.Tensor, count: int) -> torch.Tensor:
    """[L, K] levels λ of the dual bound: K points evenly spaced on [0, max W] (λ_0 = 0).

    Any λ gives a sound bound; evenly spaced levels did better than quantiles of W in
    experiments (quantiles crowd the flat 0/1 regions)."""
    top = Wv.amax(dim=1, keepdim=True)
    return torch.linspace(0.0, 1.0, count, dtype=Wv.dtype, device=Wv.device)[None] * top


@dataclass
class ImdpSynthesis:
    """The IMDP certificate: abstraction, DFA product and solution.

    Attributes:
        system, grid: the plant and the grid.
        inputs: [U, m] the finite inputs.
        kernel: the :class:`IntervalKernel`.
        dfa: the specification automaton; successors: [Q, Q, N] its τ̄ from the exact labels
            of open cells; initial_successors: [Q, N] τ̄(q0, ·) from those of the cells as
            ``Grid.locate`` assigns points (edges included).
        seconds: wall-clock seconds per stage.
        peaks: the process's peak resident bytes at the end of each stage
            (:func:`ssr_torch.memory.stage`).
        plan: the value iteration's :class:`BackupPlan` (None before it ran).
        estimate_bytes: the route's estimated peak, the larger of the bounds'
            (:func:`bounds_bytes`) and the iteration's plan.
        solution: a :class:`ssr_torch.synthesis.ValueIterationResult` with batch B = 1 (None
            for the abstraction alone, :func:`imdp_abstraction`):
            value [1, Q, N], policy [1, Q, N] (input indices, −1 on accepting/sink states),
            satisfaction [1, N].
        satisfaction_map: [*grid.cells] numpy, the certified lower bound per initial cell.
        method: the backup used (``sort`` exact O-maximisation, ``dual`` or ``product``).
        levels: the levels of the ``dual`` backup, or those the ``product`` iteration ended
            with (``solution.levels``).
    """

    system: object
    grid: Grid
    inputs: np.ndarray
    kernel: IntervalKernel
    dfa: object
    successors: torch.Tensor
    solution: Optional[ValueIterationResult]
    method: str
    seconds: Dict[str, float] = field(default_factory=dict)
    levels: int = 16
    initial_successors: Optional[torch.Tensor] = None
    peaks: Dict[str, int] = field(default_factory=dict)
    plan: Optional["BackupPlan"] = None
    estimate_bytes: Optional[int] = None

    @property
    def satisfaction_map(self) -> np.ndarray:
        return self.solution.satisfaction[0].cpu().double().numpy().reshape(self.grid.cells)


#: seconds per unit of :func:`plan_backup`'s cost models (measured on the loaded 2-core CPU,
#: float64; only their ratio matters, for ``method="auto"``)
SORT_COST, DUAL_COST = 1.0e-7, 1.2e-8


@dataclass(frozen=True)
class BackupPlan:
    """The chosen backup of an IMDP value iteration and its memory plan.

    Attributes:
        method: ``sort``, ``dual`` or ``product``.
        seconds_sort, seconds_dual, seconds_product: rough seconds per sweep of each (cost
            models :data:`SORT_COST`, :data:`DUAL_COST`; inf for one that does not fit).
        bytes: the estimated peak of the iteration (state + the chosen backup's blocks).
        sort_cells: cells per block of the sort backup; dual_states: DFA states per block of
            the dual or product backup (the chosen one's).
    """

    method: str
    seconds_sort: float
    seconds_dual: float
    bytes: int
    sort_cells: int
    dual_states: int
    seconds_product: float = math.inf


def _budget(memory_budget: Optional[int]) -> Optional[int]:
    """The bytes an IMDP may use: ``memory_budget``, else 3/4 of the available memory."""
    if memory_budget is not None:
        return int(memory_budget)
    free = available_bytes()
    return None if free is None else free * 3 // 4


def _tensor_bytes(obj) -> int:
    """Bytes of the tensors in ``obj`` (a tensor, or dicts, lists and tuples of them; a private
    ``_plan`` attribute is skipped: :meth:`IntervalKernel.plan` is counted once)."""
    if isinstance(obj, torch.Tensor):
        return obj.numel() * obj.element_size()
    if isinstance(obj, dict):
        return sum(_tensor_bytes(v) for k, v in obj.items() if k != "_plan")
    if isinstance(obj, (list, tuple)):
        return sum(_tensor_bytes(v) for v in obj)
    return 0


def plan_backup(kernel: IntervalKernel, active_states: int, *, method: str = "auto",
                levels: int = 16, memory_budget: Optional[int] = None) -> BackupPlan:
    """Choose the backup and size its blocks to ``memory_budget`` bytes (None: 3/4 of the
    available memory), or refuse before allocating anything with the estimate.

    Memory: the state (values, W, the expectations [Qa, U, N]), the kernel and its contraction
    plan are fixed (counted from their tensors); the sort backup
    needs about 8 temporaries of Qa·U·S·C elements per block of C cells (C ≥ 1); the dual one
    (2K − 1 value vectors per DFA state, :meth:`IntervalKernel.plan`) needs its level vectors
    [N, K], its outputs [G, K] and one step's intermediates per DFA state of a block; the
    product one (:meth:`IntervalKernel.robust_columns`) per DFA state about max(3, K) times
    a step's intermediates (the window extremes and the level vectors; measured).
    Cost (per sweep): sort ∝ Qa·U·N·S (gathers, a sort, cumulative sums), dual and product
    ∝ (2K − 1)·Qa·(the plan's multiply-adds per vector).
    ``auto`` picks the cheaper of sort and product (dual only when asked for).
    """
    if method not in ("sort", "dual", "product", "auto"):
        raise InputError("abstraction.imdp_method",
                         f"must be sort, dual, product or auto, got {method!r}")
    U, N, S = kernel.n_inputs, kernel.n_cells, kernel.successors_per_row
    Qa = max(1, int(active_states))
    e = 8
    p = kernel.plan()
    # the state and expectations, and what the kernel and its contraction plan hold
    fixed = e * (4 * Qa * N + 2 * Qa * U * N) + _tensor_bytes(vars(kernel)) + _tensor_bytes(p)
    budget = _budget(memory_budget)
    room = None if budget is None else budget - fixed
    # sort
    per_cell = 8 * e * Qa * U * S
    sort_cells = N if room is None else min(N, room // per_cell, max(1, SORT_BLOCK // (Qa * U * S)))
    sort_s = SORT_COST * Qa * U * N * S if sort_cells >= 1 else math.inf
    sort_cells = max(1, min(N, SORT_BLOCK // max(1, Qa * U * S))) if room is None else sort_cells
    # dual and product: DFA states in blocks
    K = int(levels)
    per_state = {"dual": 0, "product": 0}
    states = {"dual": 0, "product": 0}
    secs = {"dual": math.inf, "product": math.inf}
    per_state["dual"] = e * (2 * N * K + 2 * p["groups"] * K) + p["bytes_per_column"] * K
    Kp = max(2, K)
    # A K-level sweep holds, per DFA state, three outputs of the last step per level (the two
    # level contractions and their λ) beside its K − 2 level inputs: measured 0.27 / 0.54 GiB
    # on linear 300² / 400² (K = 16), where this counts 0.30 / 0.53; a plan that ends in a box
    # gather (Van der Pol) peaks at about 0.65 K times bytes_per_column (measured 200²);
    # a K = 2 sweep at most 3 times (the window extremes).
    last = max([int(st["heads"].shape[0]) for st in p["steps"]] or [p["groups"]])
    levels_bytes = (max(3.0, 0.65 * Kp) * p["bytes_per_column"] if p["box"] is not None
                    else 3 * p["bytes_per_column"] + e * (Kp - 2) * (3 * last + N))
    per_state["product"] = e * (2 * N + 4 * p["groups"]) + int(levels_bytes)
    vectors = {"dual": 2 * K - 1, "product": 2 * Kp - 1}
    for m in ("dual", "product"):
        states[m] = Qa if room is None else int(min(Qa, room // max(1, per_state[m])))
        if states[m] >= 1:
            secs[m] = DUAL_COST * vectors[m] * Qa * p["cost"]
    if method == "auto":
        method = "sort" if sort_s <= secs["product"] else "product"
    fits = sort_s < math.inf if method == "sort" else secs[method] < math.inf
    need = fixed + (per_cell if method == "sort" else per_state[method])
    if not fits:
        raise InputError("solver.memory_budget",
                         f"the IMDP iteration ({method}) needs at least {need / 2**30:.2f} GiB "
                         f"({fixed / 2**30:.2f} GiB state + one block) but "
                         f"{budget / 2**30:.2f} GiB are allowed; fewer cells (grid.cells), "
                         "fewer inputs (grid.inputs_per_axis), fewer levels "
                         "(abstraction.imdp_levels) or a larger solver.memory_budget help")
    blocks = sort_cells if method == "sort" else states[method]
    used = fixed + blocks * (per_cell if method == "sort" else per_state[method])
    return BackupPlan(method, sort_s, secs["dual"], int(used), int(sort_cells),
                      int(states["dual"] if method != "product" else states["product"]),
                      secs["product"])


def imdp_value_iteration(
    kernel: IntervalKernel,
    successors: torch.Tensor,
    accepting,
    *,
    initial: int = 0,
    sink: Optional[int] = None,
    tol: float = 1e-6,
    max_iter: int = 10_000,
    method: str = "auto",
    levels: int = 16,
    block: int = SORT_BLOCK,
    progress: Optional[bool] = None,
    callback: Optional[Callable[[int, float], None]] = None,
    policy: Optional[torch.Tensor] = None,
    memory_budget: Optional[int] = None,
    refine: float = 1e-3,
    initial_successors: Optional[torch.Tensor] = None,
) -> ValueIterationResult:
    """Robust value iteration over the IMDP × DFA product from V_0 = 0 (DESIGN §6, §10).

        W(q, j)       = min_{q' ∈ τ̄(q, j)} max(1_F(q'), V(q', j)),   W(q, outside) = 0
        V_{l+1}(q, n) = max_u clamp(min_{p ∈ P(n, u)} Σ_j p_j W(q, j) − m, 0, 1)

    with P(n, u) the interval polytope of row (u, n) (``sort``, ``dual``) or the product of
    its axis polytopes (``product``, :meth:`IntervalKernel.robust_columns`), and m the
    rounding margin. The exact operator T is monotone and V_0 = 0 lies below its fixed point;
    the ``dual`` and ``product`` backups B are below T (B ≤ T), and their levels follow the
    values, so B itself need not be monotone. The iteration therefore keeps
    V_{l+1} = max(V_l, B(V_l)) and, per state, the input of the sweep that last raised it:
    then V_l ≤ T(V_l) ≤ T(V*) = V* by induction (each iterate is a sound lower bound), and
    V(n) ≤ T^μ(V)(n) for the returned policy μ at every state, since the value of n came from
    μ(n) applied to an earlier, smaller iterate (T^μ is monotone): μ is certified by V.

    (The margin m > 0 gives the exact T^μ a single fixed point: two would give, on the states
    where they differ most, a closed chain whose stationary average loses m per step; so
    V ≤ T^μ(V) implies V ≤ T^μ's fixed point, the robust value of μ.)

    The ``product`` backup starts with K = 2 levels (the window extremes: cheap, and tight
    when the intervals are narrow against the noise); once that converges, one sweep with
    ``levels`` shows what more levels would add, and if it raises the mean bound by more than
    ``refine``, the iteration goes on with ``levels`` from there, else the K = 2 iterate is
    returned (the probe sweep counts in ``iterations``) (linear case: not at 150²,
    mean +4·10⁻⁴; at 40² +1·10⁻², where K = 2 alone ends at 0.28 and K = 16 at 0.92). K = 2
    also hands over when it stalls (a chunk of :data:`STALL_CHUNK` sweeps that does not halve
    the residual: max(V, B(V)) with a non-monotone B can creep for thousands of sweeps; linear
    60²: 3184 sweeps at K = 2 alone, 401 with the hand-over).

    Args:
        kernel: the :class:`IntervalKernel`.
        successors: [Q, Q, N] bool τ̄ on whole cells (:func:`imdp_successors`).
        accepting: [Q] bool.
        method: ``sort`` (exact O-maximisation, cost ∝ U·N·S·log S per DFA state and sweep),
            ``dual`` (levels; cost ∝ levels × :meth:`IntervalKernel.plan`'s multiply-adds),
            ``product`` (per-axis robust steps, :meth:`IntervalKernel.robust_columns`; cost
            ≈ 3 × the plan's multiply-adds with K = 2, 2K − 1 × with ``levels``) or ``auto``
            (the cheaper of sort and product by :func:`plan_backup`'s cost models).
        levels: number of levels λ of the dual backup (evenly spaced on [0, max W]).
        block: elements per temporary of the sort backup (at most; the memory plan may use
            fewer).
        policy: [1 or B, Q, N] a stationary policy to evaluate instead of maximising (for the
            H-step bound of a controller with ``tol=0, max_iter=H``).
        memory_budget: bytes the iteration may use (None: 3/4 of the available memory); a run
            that cannot fit is refused before the iteration (:func:`plan_backup`).
        refine: the mean raise of one ``levels`` sweep above which the ``product`` backup
            goes on with ``levels`` (above); 0 always does, 1 never.
        initial_successors: [Q, N] bool τ̄(q0, ·) for the initial letter
            (:func:`initial_successors`, cells as located); default ``successors[initial]``.
    Returns:
        a :class:`ValueIterationResult` with B = 1 (value [1, Q, N], policy, satisfaction
        [1, N], ...), ``memory`` None.
    """
    dev, dt = kernel.device, kernel.dtype
    U, N = kernel.n_inputs, kernel.n_cells
    S = kernel.successors_per_row
    if method not in ("sort", "dual", "product", "auto"):
        raise InputError("abstraction.imdp_method",
                         f"must be sort, dual, product or auto, got {method!r}")
    if levels < 1:
        raise InputError("abstraction.imdp_levels", f"must be ≥ 1, got {levels}")
    successors = successors.to(dev)
    Q = successors.shape[0]
    accepting = torch.as_tensor(accepting, device=dev).bool()
    active = ~accepting
    if sink is not None:
        active[sink] = False
    act_idx = torch.nonzero(active).flatten()
    Qa = len(act_idx)
    bplan = plan_backup(kernel, Qa, method=method, levels=levels, memory_budget=memory_budget)
    method = bplan.method
    margin = kernel.margin(method)
    vt = torch.zeros(1, Q, N, dtype=dt, device=dev)
    vt[:, accepting] = 1.0
    succ_act = successors[act_idx]
    fixed = _worst_successor(succ_act & ~active[None, :, None], vt)[0]  # [Qa, N], 2 = none
    active_succ = succ_act[:, act_idx]
    fixed_pol = None if policy is None else (
        torch.as_tensor(policy, device=dev).long()[0, act_idx])  # [Qa, N]
    cells_per_block = max(1, min(bplan.sort_cells, block // max(1, U * S * Qa)))
    if method == "dual":  # the outside upper bound per tuple (equal for rows of one tuple)
        out_hi_t = kernel.out_upper.new_empty(kernel.plan()["groups"])
        out_hi_t[kernel.tuple_ids] = kernel.out_upper

    def expectations_sort(Wv: torch.Tensor, cs: slice) -> torch.Tensor:
        """[Qa, U, C] exact robust expectations of the rows (u, n ∈ cs)."""
        c0, c1 = cs.start, cs.stop
        n = torch.arange(c0, c1, device=dev)
        r = (torch.arange(U, device=dev)[:, None] * N + n[None]).reshape(-1)
        idx, lo, hi = kernel.row_successors(r)
        vals = Wv[:, idx]  # [Qa, U·C, S]
        E = o_maximise(vals, lo, hi, kernel.out_lower[r], kernel.out_upper[r])
        return E.reshape(Qa, U, c1 - c0)

    def expectations_dual(Wv: torch.Tensor) -> torch.Tensor:
        """[Qa, U, N] D(λ) maximised over the levels (a lower bound of the exact backup),
        DFA states in blocks of ``bplan.dual_states``."""
        lam_all = _levels(Wv, levels)  # [Qa, K], λ_0 = 0
        K = lam_all.shape[1]
        ids = kernel.tuple_ids
        E = Wv.new_empty(Qa, U * N)
        for q0 in range(0, Qa, bplan.dual_states):
            q1 = min(Qa, q0 + bplan.dual_states)
            qs = q1 - q0
            WT = Wv[q0:q1].T  # [N, qs]
            lam = lam_all[q0:q1]  # [qs, K]
            A = (WT[:, :, None] - lam[None]).clamp_(min=0.0).reshape(N, qs * K)
            D = kernel.contract_columns(A, "lower", budget=None).reshape(-1, qs, K)
            del A
            if K > 1:  # (λ − W)⁺ = 0 at λ = 0
                B = (lam[None, :, 1:] - WT[:, :, None]).clamp_(min=0.0).reshape(N, qs * (K - 1))
                D[:, :, 1:] -= kernel.contract_columns(B, "upper", budget=None).reshape(
                    -1, qs, K - 1)
                del B
                D[:, :, 1:] += lam[None, :, 1:] * (1.0 - out_hi_t)[:, None, None]
            E[q0:q1] = D.amax(dim=2)[ids].T  # [qs, U·N]
        return E.reshape(Qa, U, N)

    current = {"levels": levels}  # the product backup's levels now

    def expectations_product(Wv: torch.Tensor) -> torch.Tensor:
        """[Qa, U, N] the product-set bound of :meth:`IntervalKernel.robust_columns`, DFA
        states in blocks of ``bplan.dual_states``."""
        ids = kernel.tuple_ids
        E = Wv.new_empty(Qa, U * N)
        for q0 in range(0, Qa, bplan.dual_states):
            q1 = min(Qa, q0 + bplan.dual_states)
            out = kernel.robust_columns(Wv[q0:q1].T.contiguous(), levels=current["levels"])
            for j in range(q1 - q0):  # rows in order (1-D gathers are the fast ones)
                torch.index_select(out[:, j].contiguous(), 0, ids, out=E[q0 + j])
        return E.reshape(Qa, U, N)

    def backup(V: torch.Tensor):
        Wv = _worst_successor(active_succ, V, start=fixed)[0]  # [Qa, N]
        if method == "dual":
            E = expectations_dual(Wv)
        elif method == "product":
            E = expectations_product(Wv)
        else:
            E = torch.empty(Qa, U, N, dtype=dt, device=dev)
            for c0 in range(0, N, cells_per_block):
                cs = slice(c0, min(N, c0 + cells_per_block))
                E[:, :, cs] = expectations_sort(Wv, cs)
        if fixed_pol is not None:
            best = E.gather(1, fixed_pol[:, None].clamp(min=0))[:, 0]
            arg = fixed_pol
        else:
            best, arg = E.max(dim=1)
        return (best - margin).clamp_(0.0, 1.0)[None], arg[None]

    V = torch.zeros(1, Qa, N, dtype=dt, device=dev)
    # the input of the sweep that last raised each state: V ≤ T^chosen(V) (see above; the
    # margin m > 0 makes T^μ's fixed point unique, as in synthesis.robust_value_iteration)
    chosen = (torch.zeros(1, Qa, N, dtype=torch.long, device=dev) if fixed_pol is None
              else fixed_pol.clamp(min=0)[None].clone())

    def plain(v: torch.Tensor) -> torch.Tensor:
        best, arg = backup(v)
        raised = best > v
        torch.where(raised, arg, chosen, out=chosen)
        return torch.where(raised, best, v)

    residuals: List[float] = []
    start = time.perf_counter()
    used_levels = None
    if method == "product" and levels > 2 and fixed_pol is None:
        # K = 2 until converged or stalled, then a probe sweep with ``levels``, and on with
        # ``levels`` if it raises the mean by more than ``refine`` or K = 2 stalled
        used_levels = current["levels"] = 2
        V, it, converged, interrupted, stalled = _iterate_until_stall(
            plain, V, bool(Qa), tol, max_iter, progress, callback, residuals)
        if Qa and not interrupted and it < max_iter and (converged or stalled):
            current["levels"] = levels  # what more levels add, from the K = 2 iterate
            saved = chosen.clone()
            probe = plain(V)
            it += 1
            if stalled or float((probe - V).mean()) > refine:
                used_levels = levels
                residuals.append(float((probe - V).max()))
                V, more, converged, interrupted = _iterate(plain, probe, True, tol, max_iter - it,
                                                           progress, callback, residuals)
                it += more
            else:  # keep the converged K = 2 iterate (its residual, its levels)
                chosen.copy_(saved)
    else:
        V, it, converged, interrupted = _iterate(plain, V, bool(Qa), tol, max_iter, progress,
                                                 callback, residuals)
        if method == "product":
            used_levels = levels
    if not Qa:
        converged = True
    vt[:, act_idx] = V
    pol = torch.full((1, Q, N), -1, dtype=torch.long, device=dev)
    pol[:, act_idx] = chosen
    first = (successors[initial] if initial_successors is None
             else torch.as_tensor(initial_successors, device=dev).bool())
    sat = _worst_successor(first[None], vt)[:, 0]
    return ValueIterationResult(
        value=vt, policy=pol, satisfaction=sat, iterations=it,
        residual=residuals[-1] if residuals else 0.0, converged=converged,
        interrupted=interrupted, residuals=residuals, seconds=time.perf_counter() - start,
        levels=used_levels)


#: sweeps per chunk of :func:`_iterate_until_stall`: a chunk whose last residual is above
#: STALL_RATIO times its first ends the K = 2 phase of the product iteration (the
#: level-adaptive backups are not monotone, and max(V, B(V)) can creep up by tiny steps for
#: thousands of sweeps)
STALL_CHUNK, STALL_RATIO = 100, 0.5


def _iterate_until_stall(step, V, active, tol, max_iter, progress, callback, residuals):
    """:func:`ssr_torch.synthesis._iterate` in chunks of :data:`STALL_CHUNK` sweeps, ending
    early when a chunk does not halve the residual. Returns (V, sweeps, converged,
    interrupted, stalled)."""
    it, converged, interrupted = 0, not active, False
    while active and it < max_iter:
        first = len(residuals)
        V, more, converged, interrupted = _iterate(step, V, True, tol,
                                                   min(STALL_CHUNK, max_iter - it), progress,
                                                   callback, residuals)
        it += more
        if converged or interrupted:
            return V, it, converged, interrupted, False
        if more == STALL_CHUNK and residuals[-1] > STALL_RATIO * residuals[first]:
            return V, it, False, False, True
    return V, it, converged, interrupted, False


def synthesize_imdp(system, grid: Grid, formula: str, regions: Mapping, *,
                    inputs_per_axis=3, inputs: Optional[np.ndarray] = None,
                    tol: float = 1e-6, max_iter: int = 10_000, method: str = "auto",
                    levels: int = 16, window_mass: float = 1e-9,
                    dtype: torch.dtype = torch.float64, device=None,
                    progress: Optional[bool] = None, callback=None,
                    memory_budget: Optional[int] = None, lump: bool = False,
                    mean_quantum=0.0) -> ImdpSynthesis:
    """The whole IMDP route: bounds, exact cell labels, DFA, robust value iteration.

    Inputs are ``input_levels(system.input_lo, system.input_hi, inputs_per_axis)`` unless given
    ([U, m]); the other arguments are those of :func:`imdp_bounds` (window_mass, dtype, device,
    lump, mean_quantum)
    and :func:`imdp_value_iteration` (tol, max_iter, method, levels, progress, callback,
    memory_budget: bytes, None for 3/4 of the available memory; ``method="auto"`` picks the
    cheaper backup by :func:`plan_backup`).

    Args:
        system: the plant (diagonal Σ; a nonlinear f must run on intervals).
        grid: the state grid.
        formula: the scLTL specification.
        regions: name → region.
    Returns:
        an :class:`ImdpSynthesis`.
    """
    ab = imdp_abstraction(system, grid, formula, regions, inputs_per_axis=inputs_per_axis,
                          inputs=inputs, window_mass=window_mass, dtype=dtype, device=device,
                          lump=lump, mean_quantum=mean_quantum, memory_budget=memory_budget)
    seconds, peaks = dict(ab.seconds), dict(ab.peaks)
    dfa = ab.dfa
    acc = torch.tensor(dfa.accepting)
    plan = plan_backup(ab.kernel, dfa.n_active, method=method, levels=levels,
                       memory_budget=memory_budget)
    chosen = plan.method
    with stage("value_iteration", seconds, peaks, log,
               f"interval MDP: {ab.kernel.n_cells} cells × {ab.kernel.n_inputs} inputs × "
               f"{dfa.n_active} active DFA states, windows {list(ab.kernel.window)} "
               f"({ab.kernel.successors_per_row} successors a row); backup {chosen}, "
               f"planned {plan.bytes / 2**30:.2f} GiB"):
        sol = imdp_value_iteration(ab.kernel, ab.successors, acc, initial=dfa.initial,
                                   sink=dfa.sink, tol=tol, max_iter=max_iter, method=chosen,
                                   levels=levels, progress=progress, callback=callback,
                                   memory_budget=memory_budget,
                                   initial_successors=ab.initial_successors)
    log.info("interval MDP: %d sweeps in %.1f s (%.3g s a sweep), residual %.2e%s",
             sol.iterations, seconds["value_iteration"],
             seconds["value_iteration"] / max(1, sol.iterations), sol.residual,
             ", interrupted" if sol.interrupted else "")
    return dataclasses.replace(ab, solution=sol, method=chosen, seconds=seconds,
                               levels=sol.levels or int(levels), peaks=peaks, plan=plan,
                               estimate_bytes=max(plan.bytes, bounds_bytes(
                                   ab.kernel.n_inputs, ab.kernel.n_cells, grid.dim)))


def imdp_abstraction(system, grid: Grid, formula: str, regions: Mapping, *,
                     inputs_per_axis=3, inputs: Optional[np.ndarray] = None,
                     window_mass: float = 1e-9, dtype: torch.dtype = torch.float64,
                     device=None, lump: bool = False, mean_quantum=0.0,
                     method: str = "auto", levels: int = 16,
                     memory_budget: Optional[int] = None) -> ImdpSynthesis:
    """The IMDP of :func:`synthesize_imdp` without its value iteration (``solution`` None):
    what the H-step bound of a saved controller needs (``ssr-validate``).

    Args: as :func:`synthesize_imdp` (system, grid, formula, regions, inputs_per_axis,
        inputs, window_mass, dtype, device, lump, mean_quantum); method, levels: the backup
        the certificate was computed with (its result.json's ``imdp_method``, ``imdp_levels``);
        memory_budget: bytes (None: 3/4 of the available memory) that the transition bounds
        must fit, checked before they are computed.
    """
    seconds: Dict[str, float] = {}
    peaks: Dict[str, int] = {}
    dfa = spec_dfa(formula, regions)
    U = input_levels(system.input_lo, system.input_hi, inputs_per_axis) if inputs is None \
        else np.asarray(inputs, dtype=np.float64)
    with stage("spec_labels", seconds, peaks, log,
               f"interval MDP: exact cell letters of {grid.n_cells} cells"):
        succ = imdp_successors(system, grid, regions, dfa)
        first = initial_successors(system, grid, regions, dfa)
    need = _check_bounds_memory(len(U), grid.n_cells, grid.dim, memory_budget)
    with stage("bounds", seconds, peaks, log,
               f"interval MDP: transition bounds of {grid.n_cells} cells × {len(U)} inputs, "
               f"about {need / 2**30:.2f} GiB"):
        kernel = imdp_bounds(system, grid, U, window_mass=window_mass, dtype=dtype,
                             device=device, lump=lump, mean_quantum=mean_quantum)
    return ImdpSynthesis(system, grid, U, kernel, dfa, succ, None, method, seconds,
                         levels=int(levels), initial_successors=first, peaks=peaks)


@dataclass(frozen=True)
class BestOf:
    """Per initial cell, the higher of two sound bounds (DESIGN §10, last line).

    Attributes:
        satisfaction: [*grid] max(S_ssr, S_imdp).
        use_imdp: [*grid] bool, True where the IMDP controller is the one to run.
    """

    satisfaction: np.ndarray
    use_imdp: np.ndarray


def best_of(ssr_result, imdp_result: ImdpSynthesis, batch: int = 0) -> BestOf:
    """Combine an SSR :class:`ssr_torch.pipeline.SynthesisResult` with an IMDP result on the
    same grid: from x0 in cell n, run the controller whose certified bound is higher.

    Args:
        ssr_result: the SSR synthesis.
        imdp_result: the IMDP synthesis (:func:`synthesize_imdp`).
        batch: which uncertainty set of a batched SSR result.
    """
    grid = imdp_result.grid
    ab = ssr_result.abstraction
    if tuple(ab.grid.cells) != tuple(grid.cells) or not (
            np.allclose(ab.grid.lo, grid.lo) and np.allclose(ab.grid.hi, grid.hi)):
        raise InputError("grid.cells", "best_of needs the SSR and IMDP results on the same grid")
    s = ssr_result.solution.satisfaction[batch].cpu().double().numpy().reshape(grid.cells)
    i = imdp_result.satisfaction_map
    return BestOf(np.maximum(s, i), i > s)


def closed_loop(result: ImdpSynthesis, regions: Mapping, x0: torch.Tensor, theta,
                horizon: int, *, seed: int = 0) -> torch.Tensor:
    """Simulate the IMDP controller on the true plant: whether each loop accepts within H.

    The controller reads the DFA letter of the real output (q0 → τ(q0, L(x0)) first), applies
    u = inputs[policy(q, cell of x)], and the plant moves x⁺ = f(x, u; θ) + w. A loop that
    leaves the grid counts as not accepting (the IMDP gives the outside value 0).

    Args:
        x0: [T, n] initial states inside the grid; theta: [k] or [T, k] the true parameters.
    Returns:
        BoolTensor [T].
    """
    system, grid, dfa = result.system, result.grid, result.dfa
    gen = torch.Generator().manual_seed(int(seed))
    x = torch.as_tensor(x0, dtype=torch.float64).clone()
    T, n = x.shape
    th = torch.as_tensor(np.asarray(theta), dtype=torch.float64).expand(T, -1)
    chol = torch.as_tensor(system.noise.chol, dtype=torch.float64)
    C = torch.as_tensor(system.C, dtype=torch.float64)
    delta = dfa.delta_tensor()
    acc = torch.as_tensor(dfa.accepting)
    policy = result.solution.policy[0].cpu()  # [Q, N]
    inputs = torch.as_tensor(result.inputs, dtype=torch.float64)

    def letters(z):
        y = z @ C.T
        out = torch.zeros(T, dtype=torch.long)
        for i, name in enumerate(dfa.aps):
            out |= regions[name].contains(y).long() << i
        return out

    q = delta[dfa.initial, letters(x)]
    alive = grid.locate(x) >= 0
    done = acc[q]
    for _ in range(horizon):
        run = alive & ~done
        if not bool(run.any()):
            break
        cell = grid.locate(x).clamp(min=0)
        a = policy[q, cell].clamp(min=0)
        x = torch.where(run[:, None], system.mean(x, inputs[a], th)
                        + torch.randn(T, n, generator=gen, dtype=torch.float64) @ chol.T, x)
        alive = alive & (grid.locate(x) >= 0)
        q = torch.where(run & alive, delta[q, letters(x)], q)
        done = done | (alive & acc[q])
    return done
