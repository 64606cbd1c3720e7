"""The robust backups of the IMDP (DESIGN §10) and their memory plan.

Nature minimises the expectation over the interval polytope of a row. Four backups:

* ``sort`` (:func:`o_maximise`, :func:`sort_backup`): O-maximisation (Givan et al.;
  IntervalMDP.jl): sort successors by value ascending, start from P̲ and give the remaining mass
  1 − ΣP̲ in that order, each up to P̄ (exact);
* ``dual`` (:func:`dual_backup`): LP duality; for any level λ,

      D(λ) = λ + Σ_j [P̲_j (v_j − λ)⁺ − P̄_j (λ − v_j)⁺]  ≤  min_{P̲ ≤ p ≤ P̄, Σp = 1} p·v,

  with equality at the optimal λ; (v − λ)⁺ and (λ − v)⁺ are value vectors on the grid, so D is
  two separable contractions per level (like the exact SSR kernel) and the max over a set of
  levels (evenly spaced on [0, max v]) is a sound lower bound of the exact backup;
* ``product`` (:func:`product_backup`, :meth:`IntervalKernel.robust_columns`): the minimum over
  the product of the per-axis polytopes instead — the true transitions are products of
  per-axis masses, and every product distribution lies in the joint polytope, so this minimum
  is not below the joint one — axis by axis, each step a 1-D LP-dual bound at the window's
  extremes (and K − 2 levels between the line's extremes), as GEMMs where axis-rows are shared;
* ``axis`` (:func:`axis_backup`, :meth:`IntervalKernel.axis_columns`): the same nesting with
  each 1-D step exact (an O-maximisation of the window), so it is at least the ``product``
  bound for any K, and at least the ``sort`` one where the joint outside bound is the
  product of the axes' (issue 23).

:func:`plan_backup` picks one (``auto``: ``axis`` where the DFA has no cycle and its backups
are affordable, else the cheaper of sort and product) and sizes its blocks to the memory budget
(:class:`BackupPlan`), or refuses before anything is allocated.

Shapes: rows r = u·N + n, N cells, U inputs, S listed successors per row, Qa active DFA states.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Optional

import torch

from ..errors import InputError
from ..memory import available_bytes, size_text
from ..options import BACKUPS, parse_bytes
from .bands import DENSE_CACHE
from .kernel import DIFF_LEVELS, IntervalKernel
from .omax import o_maximise
from .plan import AxisStep, BoxGather, ContractionPlan

__all__ = ["o_maximise", "sort_backup", "dual_backup", "product_backup", "axis_backup",
           "BackupPlan", "plan_backup", "allowed_bytes", "policy_kernel_bytes", "BACKUPS"]

#: rows × successors × value vectors per block of the sort backup (elements of one temporary)
SORT_BLOCK = 1 << 22


def _levels(Wv: torch.Tensor, count: int) -> torch.Tensor:
    """[L, K] levels λ of the dual bound: K points evenly spaced on [0, max W] (λ_0 = 0).

    Any λ gives a sound bound; evenly spaced levels did better than quantiles of W in
    experiments (quantiles crowd the flat 0/1 regions)."""
    top = Wv.amax(dim=1, keepdim=True)
    return torch.linspace(0.0, 1.0, count, dtype=Wv.dtype, device=Wv.device)[None] * top



def sort_backup(kernel: IntervalKernel, Wv: torch.Tensor, cells_per_block: int) -> torch.Tensor:
    """[Qa, U, N] the exact robust expectations (:func:`o_maximise`) of every row for the
    values Wv [Qa, N], ``cells_per_block`` cells (× all inputs) at a time."""
    Qa, U, N = Wv.shape[0], kernel.n_inputs, kernel.n_cells
    E = torch.empty(Qa, U, N, dtype=kernel.dtype, device=kernel.device)
    for c0 in range(0, N, cells_per_block):
        cs = slice(c0, min(N, c0 + cells_per_block))
        E[:, :, cs] = _sort_block(kernel, Wv, cs)
    return E


def _sort_block(kernel: IntervalKernel, Wv: torch.Tensor, cs: slice) -> torch.Tensor:
    """[Qa, U, C] exact robust expectations of the rows (u, n ∈ cs)."""
    dev = kernel.device
    Qa, U, N = Wv.shape[0], kernel.n_inputs, kernel.n_cells
    c0, c1 = cs.start, cs.stop
    n = torch.arange(c0, c1, device=dev)
    r = (torch.arange(U, device=dev)[:, None] * N + n[None]).reshape(-1)
    idx, lo, hi = kernel.row_successors(r)
    vals = Wv[:, idx]  # [Qa, U·C, S]
    E = o_maximise(vals, lo, hi, kernel.out_lower[r], kernel.out_upper[r])
    return E.reshape(Qa, U, c1 - c0)


def outside_upper_per_tuple(kernel: IntervalKernel) -> torch.Tensor:
    """[G] the outside state's upper bound per tuple of axis-rows of :meth:`IntervalKernel.plan`
    (equal for the rows of one tuple), for :func:`dual_backup`."""
    out_hi_t = kernel.out_upper.new_empty(kernel.plan().groups)
    out_hi_t[kernel.tuple_ids] = kernel.out_upper
    return out_hi_t


def dual_backup(kernel: IntervalKernel, Wv: torch.Tensor, levels: int, states_per_block: int,
                out_hi_t: torch.Tensor) -> torch.Tensor:
    """[Qa, U, N] D(λ) maximised over the levels (a lower bound of the exact backup) for the
    values Wv [Qa, N], DFA states in blocks of ``states_per_block``; ``out_hi_t`` from
    :func:`outside_upper_per_tuple`."""
    Qa, U, N = Wv.shape[0], kernel.n_inputs, kernel.n_cells
    lam_all = _levels(Wv, levels)  # [Qa, K], λ_0 = 0
    K = lam_all.shape[1]
    ids = kernel.tuple_ids
    E = Wv.new_empty(Qa, U * N)
    for q0 in range(0, Qa, states_per_block):
        q1 = min(Qa, q0 + states_per_block)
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


def product_backup(kernel: IntervalKernel, Wv: torch.Tensor, levels: int,
                   states_per_block: int) -> torch.Tensor:
    """[Qa, U, N] the product-set bound of :meth:`IntervalKernel.robust_columns` with ``levels``
    for the values Wv [Qa, N], DFA states in blocks of ``states_per_block``."""
    return _rows_by_states(kernel, Wv, states_per_block, lambda X: [
        (kernel.robust_columns(X, levels=levels), kernel.tuple_ids)])


def axis_backup(kernel: IntervalKernel, Wv: torch.Tensor, states_per_block: int) -> torch.Tensor:
    """[Qa, U, N] the exact nested per-axis bound of :meth:`IntervalKernel.axis_columns` for
    the values Wv [Qa, N], the larger over :meth:`IntervalKernel.axis_plans`' axis orders,
    DFA states in blocks of ``states_per_block``."""
    return _rows_by_states(kernel, Wv, states_per_block, lambda X: (
        (kernel.axis_columns(X, plan=plan), plan.ids) for plan in kernel.axis_plans()))


def _rows_by_states(kernel: IntervalKernel, Wv: torch.Tensor, states_per_block: int,
                    bounds) -> torch.Tensor:
    """[Qa, U, N] per row the largest of the per-tuple bounds that ``bounds(X)`` yields, each
    (out [G, qs], ids [U·N]: each row's column), for the value columns X [N, qs] of a block of
    DFA states (computed one after the other)."""
    Qa, U, N = Wv.shape[0], kernel.n_inputs, kernel.n_cells
    E = Wv.new_empty(Qa, U * N)
    row = Wv.new_empty(U * N)
    for q0 in range(0, Qa, states_per_block):
        q1 = min(Qa, q0 + states_per_block)
        for i, (out, ids) in enumerate(bounds(Wv[q0:q1].T.contiguous())):
            for j in range(q1 - q0):  # rows in order (1-D gathers are the fast ones)
                col = out[:, j].contiguous()
                if i == 0:
                    torch.index_select(col, 0, ids, out=E[q0 + j])
                else:  # another sound bound of the same rows: keep the larger
                    torch.maximum(E[q0 + j], torch.index_select(col, 0, ids, out=row),
                                  out=E[q0 + j])
    return E.reshape(Qa, U, N)


#: seconds per unit of :func:`plan_backup`'s cost models (measured on the loaded 2-core CPU,
#: float64; only their ratio matters, for ``backup="auto"``)
SORT_COST, DUAL_COST = 1.0e-7, 1.2e-8
#: seconds per window value O-maximised by the axis backup (measured 2026-12-24, 2-core CPU,
#: float64: 2–4·10⁻⁸ on linear 40²–300², BAS 20·20·6·6, the integrator chain 30³)
AXIS_COST = 3.0e-8
#: the most seconds (by the model) that ``auto`` gives the axis backups of an acyclic DFA
AXIS_SECONDS = 600.0


@dataclass(frozen=True)
class BackupPlan:
    """The chosen backup of an IMDP value iteration and its memory plan.

    Attributes:
        backup: ``sort``, ``dual``, ``product`` or ``axis``.
        seconds_sort, seconds_dual, seconds_product, seconds_axis: rough seconds per sweep of each (cost
            models :data:`SORT_COST`, :data:`DUAL_COST`; inf for one that does not fit).
        bytes: the estimated peak of the iteration (state + the chosen backup's blocks).
        sort_cells: cells per block of the sort backup; dual_states: DFA states per block of
            the dual, product or axis backup (the chosen one's).
    """

    backup: str
    seconds_sort: float
    seconds_dual: float
    bytes: int
    sort_cells: int
    dual_states: int
    seconds_product: float = math.inf
    seconds_axis: float = math.inf


def allowed_bytes(memory_budget: Optional[int]) -> Optional[int]:
    """The bytes an IMDP may use: ``memory_budget``, else 3/4 of the available memory (None:
    unknown). The iteration's plan (:func:`plan_backup`) and the bounds' check
    (:func:`ssr_torch.imdp.bounds.bounds_bytes`) both keep to it."""
    if memory_budget is not None:
        return parse_bytes(memory_budget)  # a size such as 4GiB or a number of bytes, > 0
    free = available_bytes()
    return None if free is None else free * 3 // 4


def _tensor_bytes(obj) -> int:
    """Bytes of the tensors in ``obj`` (a tensor, a contraction plan, or dicts, lists and tuples
    of them; a private ``_plan`` attribute is skipped: :meth:`IntervalKernel.plan` is counted
    once)."""
    if isinstance(obj, torch.Tensor):
        return obj.numel() * obj.element_size()
    if isinstance(obj, (ContractionPlan, AxisStep, BoxGather)):
        return sum(_tensor_bytes(getattr(obj, f.name)) for f in dataclasses.fields(obj))
    if isinstance(obj, dict):
        return sum(_tensor_bytes(v) for k, v in obj.items() if k != "_plan")
    if isinstance(obj, (list, tuple)):
        return sum(_tensor_bytes(v) for v in obj)
    return 0


def policy_kernel_bytes(kernel: IntervalKernel, backup: str) -> int:
    """An upper estimate of the bytes :meth:`IntervalKernel.for_policy` (``backup``) allocates:
    1/U of the kernel's per-row tensors (axis-rows, outside bounds), and at most the tuple
    counts and the ``backup``'s contraction plans of the kernel (a policy's rows have no more
    distinct tuples)."""
    per_row = _tensor_bytes(kernel.rows) + _tensor_bytes([kernel.out_lower, kernel.out_upper])
    plans = kernel.axis_plans() if backup == "axis" else kernel.plan()
    return (per_row // max(1, kernel.n_inputs) + _tensor_bytes(plans)
            + _tensor_bytes(kernel._cache.get(("tuple_counts",))))


def plan_backup(kernel: IntervalKernel, active_states: int, *, backup: str = "auto",
                levels: int = 16, memory_budget: Optional[int] = None,
                acyclic: bool = False, block_states: Optional[int] = None,
                whitened: bool = False) -> BackupPlan:
    """Choose the backup and size its blocks to ``memory_budget`` bytes (None: 3/4 of the
    available memory), or refuse before allocating anything with the estimate.

    Memory: the state (values, W, the expectations [Qa, U, N]), the kernel and its contraction
    plan are fixed (counted from their tensors); the sort backup
    needs about 8 temporaries of Qa·U·S·C elements per block of C cells (C ≥ 1); the dual one
    (2K − 1 value vectors per DFA state, :meth:`IntervalKernel.plan`) needs its level vectors
    [N, K], its outputs [G, K] and one step's intermediates per DFA state of a block; the
    product one (:meth:`IntervalKernel.robust_columns`) per DFA state about max(3, K) times
    a step's intermediates (the window extremes and the level vectors; measured).
    The axis one (:meth:`IntervalKernel.axis_columns`) per DFA state its steps' outputs and
    blocks of gathered windows (:meth:`IntervalKernel.axis_plan`'s live tensors, 3 times).
    Cost (per sweep): sort ∝ Qa·U·N·S (gathers, a sort, cumulative sums), dual and product
    ∝ (2K − 1)·Qa·(the plan's multiply-adds per vector), axis ∝ Qa·(window values per
    vector of its steps).
    ``block_states``: the most DFA states an axis backup holds at once (the largest DFA
    component when they are solved in order, DESIGN §12; None: all). ``whitened``: the kernel
    is that of z = L⁻¹x (a full Σ), where the inputs and Θ enter every axis and the K = 2
    product iteration creeps (docs/configuration.md: 1950 sweeps against the exact steps'
    171): ``auto`` then takes the axis backup also where its sweep costs no more than a
    K-level product sweep by the models.
    ``auto`` (dual only when asked for): ``axis`` where the DFA has no cycle (``acyclic``:
    bounded operators, solved by one backup per DFA state, DESIGN §12) and those backups take
    at most :data:`AXIS_SECONDS` by the model or less than both others; else the cheaper of
    sort and product. (On cyclic specifications the exact steps cost 10–200× a K = 2 product
    sweep on fine grids, where they add little: linear 40², 0.922 against 0.919;
    ``certificate.backup=axis`` asks for them.)
    """
    if backup not in BACKUPS:
        raise InputError("certificate.backup",
                         f"must be one of {', '.join(BACKUPS)}, got {backup!r}")
    U, N, S = kernel.n_inputs, kernel.n_cells, kernel.successors_per_row
    Qa = max(1, int(active_states))
    e = 8
    p = kernel.plan()
    aps = kernel.axis_plans()  # cached in the kernel, so counted with it below
    # the state and expectations, and what the kernel and its contraction plan hold
    # the state: values, W, the expectations [Qa, U, N], and the verified jumps' history
    # and candidate (:mod:`ssr_torch.extrapolation`: four more value tensors)
    fixed = e * (8 * Qa * N + 2 * Qa * U * N) + _tensor_bytes(vars(kernel)) + _tensor_bytes(p)
    # the dense factor matrices of GEMM steps and their bands (ssr_torch.imdp.bands),
    # made at the first sweep: at most three times the dense matrix, where it is kept, and
    # with DIFF_LEVELS levels or more P̲ − P̄ (half of it) and its bands, and its tables;
    # where the stacked matrix is not kept, it is built for every backup (its two halves,
    # their scatter index, the pair and the GEMM's packed copy: four times it, measured 3.7×
    # on a 1-D axis of 1000 cells and 3000 axis-rows) beside the halves or differences kept
    # for the levels
    diff = levels >= DIFF_LEVELS
    for st in p.steps:
        dense = 2 * int(kernel.starts[st.axis].shape[0]) * kernel.grid.cells[st.axis]
        if st.gemm and dense <= DENSE_CACHE:
            fixed += (4 if diff else 3) * e * dense
        elif st.gemm:
            fixed += (4 + 2 * (levels > 2)) * e * dense
    fixed += diff * sum(t.numel() * t.element_size() for t in kernel.lower)
    budget = allowed_bytes(memory_budget)
    room = None if budget is None else budget - fixed
    # sort
    per_cell = 8 * e * Qa * U * S
    sort_cells = N if room is None else min(N, room // per_cell, max(1, SORT_BLOCK // (Qa * U * S)))
    sort_s = SORT_COST * Qa * U * N * S if sort_cells >= 1 else math.inf
    sort_cells = max(1, min(N, SORT_BLOCK // max(1, Qa * U * S))) if room is None else sort_cells
    # dual and product: DFA states in blocks
    K = int(levels)
    per_state = {"dual": 0, "product": 0, "axis": 0}
    states = {"dual": 0, "product": 0, "axis": 0}
    secs = {"dual": math.inf, "product": math.inf, "axis": math.inf}
    per_state["dual"] = e * (2 * N * K + 2 * p.groups * K) + p.bytes_per_column * K
    Kp = max(2, K)
    # A K-level sweep holds, per DFA state, three outputs of the last step per level (the two
    # level contractions and their λ) beside its K − 2 level inputs: measured 0.27 / 0.54 GiB
    # on linear 300² / 400² (K = 16), where this counts 0.30 / 0.53; a plan that ends in a box
    # gather (Van der Pol) peaks at about 0.65 K times bytes_per_column (measured 200²);
    # a K = 2 sweep at most 3 times (the window extremes).
    last = max([int(st.heads.shape[0]) for st in p.steps] or [p.groups])
    levels_bytes = (max(3.0, 0.65 * Kp) * p.bytes_per_column if p.box is not None
                    else 3 * p.bytes_per_column + e * (Kp - 2) * (3 * last + N))
    per_state["product"] = e * (2 * N + 4 * p.groups) + int(levels_bytes)
    vectors = {"dual": 2 * K - 1, "product": 2 * Kp - 1}
    for m in ("dual", "product"):
        states[m] = Qa if room is None else int(min(Qa, room // max(1, per_state[m])))
        if states[m] >= 1:
            secs[m] = DUAL_COST * vectors[m] * Qa * p.cost
    # axis: every axis an exact step (its own plan); per DFA state the step's outputs and
    # input, and blocks of gathered windows of at most STEP_BLOCK / 4 elements
    per_state["axis"] = max(e * (2 * N + 4 * ap.groups) + 3 * ap.bytes_per_column for ap in aps)
    Qb = Qa if block_states is None else max(1, min(Qa, int(block_states)))
    states["axis"] = Qb if room is None else int(min(Qb, room // max(1, per_state["axis"])))
    secs["axis"] = (AXIS_COST * Qa * sum(kernel.axis_cost(ap) for ap in aps)
                    if states["axis"] >= 1 else math.inf)
    if backup == "auto":
        # Qa backups of one state: the tightest, taken within the cap, and beyond it where
        # the others are slower still (sort then costs more and certifies less)
        if acyclic and secs["axis"] <= max(AXIS_SECONDS, min(sort_s, secs["product"])):
            backup = "axis"
        else:
            backup = "sort" if sort_s <= secs["product"] else "product"
            if backup == "product" and whitened and secs["axis"] <= secs["product"]:
                backup = "axis"
    fits = sort_s < math.inf if backup == "sort" else secs[backup] < math.inf
    need = fixed + (per_cell if backup == "sort" else per_state[backup])
    if not fits:
        raise InputError("solver.memory_budget",
                         f"the IMDP iteration ({backup}) needs at least {size_text(need)} "
                         f"({size_text(fixed)} state + one block) but "
                         f"{size_text(budget)} are allowed; fewer cells (grid.cells), "
                         "fewer inputs (grid.inputs_per_axis), fewer levels "
                         "(certificate.levels) or a larger solver.memory_budget help")
    blocks = sort_cells if backup == "sort" else states[backup]
    used = fixed + blocks * (per_cell if backup == "sort" else per_state[backup])
    return BackupPlan(backup, sort_s, secs["dual"], int(used), int(sort_cells),
                      int(states[backup] if backup in ("product", "axis") else states["dual"]),
                      secs["product"], secs["axis"])

