"""Export of a product MDP (grid model × DFA) in Storm's explicit DRN format.

The export is the δ = 0 analysis of an abstraction: every DFA state q that is neither accepting
nor the sink and every cell n form a state (q, n); under input u the product moves to
(τ(q, L(c_j)), j) with probability P(j | n, u); reaching an accepting DFA state leads to the
state labelled ``goal``, the sink or leaving the grid to ``fail``. Storm's
``Pmax=? [F "goal"]`` at (q, n) then equals V(q, n) of :func:`ssr_torch.robust_value_iteration`
with δ = 0. Labels must be exact (one letter per cell, ε = 0).

Transitions come as triplets (:func:`kernel_triplets` reads them off a dense or exact kernel),
so grids of a few thousand cells export without a dense [U, N, N] matrix. The writers stream
their lines (memory does not grow with the file), and :func:`estimate_export_size` bounds the
files' bytes from the kernel's rows (:func:`kernel_row_counts`) before the product is built.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Optional, Sequence, Tuple

import numpy as np
import torch

__all__ = ["ProductModel", "product_model", "write_drn", "write_prism", "write_prism_files",
           "to_stormpy", "export_drn", "kernel_triplets", "kernel_row_counts",
           "estimate_export_size", "ExportSize", "export_imdp_drn", "storm_imdp_values"]

#: the longest ``{p:.17g}`` of a float64 in (0, 1]: ``d.dddddddddddddddde-ddd`` (23 characters)
MAX_PROB_CHARS = 23
#: product states (DRN) or transitions (PRISM) per write of the streaming writers
_WRITE_CHUNK = 1 << 14


def kernel_triplets(kernel) -> Tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Non-zero transitions of a ``dense`` or ``exact`` kernel as (u, n, j, p) arrays.

    For the exact backend the rows are the windowed products of its per-axis factors, i.e. the
    very numbers its ``expect`` sums.
    """
    if hasattr(kernel, "matrix"):
        P = kernel.matrix.detach().cpu().double().numpy()
        u, n, j = np.nonzero(P > 0)
        return u, n, j, P[u, n, j]
    if not hasattr(kernel, "row_factors"):
        raise TypeError(f"cannot list the transitions of a {type(kernel).__name__}")
    U, N = kernel.n_inputs, kernel.n_cells
    idx, val = kernel.row_factors()  # [R, W] flat cell indices and probabilities
    keep = val > 0
    rows = np.broadcast_to(np.arange(U * N)[:, None], val.shape)[keep]
    return rows // N, rows % N, idx[keep], val[keep]


def kernel_row_counts(kernel) -> np.ndarray:
    """[U·N] int64: how many transitions :func:`kernel_triplets` lists per row r = u·N + n.

    Dense: the positive entries of each row of the matrix. Exact: the product over axes of the
    positive entries of the row's windowed factor (the windows clipped to the grid), read off
    the per-axis factors without forming the rows (memory U·N, not U·N·W). A product of
    positive factors that underflows to 0 would be counted but not listed, so the count is
    exact or (never seen in practice) an upper bound.
    """
    if hasattr(kernel, "matrix"):
        return (kernel.matrix > 0).sum(dim=-1).reshape(-1).cpu().numpy().astype(np.int64)
    if not hasattr(kernel, "row_factors"):
        raise TypeError(f"cannot list the transitions of a {type(kernel).__name__}")
    counts = np.ones(kernel.n_inputs * kernel.n_cells, dtype=np.int64)
    # the row → distinct-mean index per axis that row_factors reads too
    for F, inv in zip(kernel.factors, kernel._axis_inverses):
        per_mean = (F > 0).sum(dim=1).cpu().numpy().astype(np.int64)  # [M_a]
        counts *= per_mean[inv.cpu().numpy()]
    return counts


@dataclass(frozen=True)
class ProductModel:
    """The product MDP as sorted transition arrays (one entry per (state, action, target)).

    States (active[i], n) have index i·N + n; then ``goal`` and ``fail`` (absorbing, action 0).
    Attributes: active [A] DFA states, src/act/tgt [E] int64, prob [E] float64 sorted by
    (src, act, tgt), n_states, n_actions (U: actions 0..U−1 in every product state), goal,
    fail, initial (the state labelled ``init``, or None).
    """

    active: np.ndarray
    src: np.ndarray
    act: np.ndarray
    tgt: np.ndarray
    prob: np.ndarray
    n_states: int
    n_actions: int
    goal: int
    fail: int
    initial: Optional[int] = None


def _product_states(successors: torch.Tensor, accepting, sink: Optional[int], N: int):
    """The numbering of a product's states: (nxt [Q, N] the DFA state after reading cell n's
    label, accepting [Q] bool, the active DFA states (neither accepting nor the sink), pos [Q]
    their rank (−1 otherwise), goal, fail); state (active[i], n) is i·N + n."""
    succ = successors.detach().cpu().numpy()
    acc = np.asarray(accepting, dtype=bool)
    if not np.all(succ.sum(axis=1) == 1):
        raise ValueError("successors must be deterministic (one letter per cell, ε = 0 labels) "
                         "for the export")
    Q = succ.shape[0]
    active = np.array([q for q in range(Q) if not acc[q] and q != sink], dtype=np.int64)
    pos = np.full(Q, -1)
    pos[active] = np.arange(len(active))
    goal = len(active) * N
    return succ.argmax(axis=1), acc, active, pos, goal, goal + 1


def product_model(triplets, n_inputs: int, n_cells: int, successors: torch.Tensor, accepting,
                  sink: Optional[int] = None, initial_cell: Optional[int] = None,
                  initial_q: int = 0) -> ProductModel:
    """The δ = 0 product of a kernel's transitions and the DFA (see the module docstring).

    Args:
        triplets: (u, n, j, p) arrays: P(j | n, u) = p (rows may sum to < 1; the rest leaves the
            grid and goes to ``fail``); e.g. from :func:`kernel_triplets`.
        n_inputs, n_cells: U and N.
        successors: [Q, Q, N] bool with exactly one successor per (q, n) (ε = 0 labels).
        accepting: [Q] bool.
        sink: the DFA's rejecting trap, if any.
        initial_cell: a cell n0 of x0: the state reached from DFA state ``initial_q`` by reading
            n0's label is the one labelled ``init`` (Storm's ``Pmax=? [F "goal"]`` then reports
            S(x0)); None: no initial state.
        initial_q: the DFA's initial state.
    """
    u, n, j, p = (np.asarray(a) for a in triplets)
    U, N = int(n_inputs), int(n_cells)
    nxt, acc, active, pos, goal, fail = _product_states(successors, accepting, sink, N)
    S = goal + 2

    def state_of(q2, cell):  # product state after moving to `cell` in DFA state q2
        return np.where(acc[q2], goal, np.where(q2 == sink, fail, pos[q2] * N + cell))

    q2 = nxt[active[:, None], j[None, :]]  # [A, R]
    src = (pos[active][:, None] * N + n[None, :]).ravel()
    act = np.broadcast_to(u, q2.shape).ravel()
    tgt = state_of(q2, j[None, :]).ravel()
    prob = np.broadcast_to(p, q2.shape).ravel()
    # the mass a row does not list leaves the grid: to fail (every state has all U actions)
    rows = len(active) * N * U
    rest = 1.0 - np.bincount(src * U + act, weights=prob, minlength=rows)
    lost = np.nonzero(rest > 0)[0]
    src = np.concatenate([src, lost // U, [goal, fail]])
    act = np.concatenate([act, lost % U, [0, 0]])
    tgt = np.concatenate([tgt, np.full(len(lost), fail), [goal, fail]])
    prob = np.concatenate([prob, rest[lost], [1.0, 1.0]])
    key, inv = np.unique((src * U + act) * S + tgt, return_inverse=True)
    prob = np.bincount(inv.ravel(), weights=prob)
    initial = None
    if initial_cell is not None:
        initial = int(state_of(nxt[initial_q, int(initial_cell)], int(initial_cell)))
    return ProductModel(active, key // S // U, key // S % U, key % S, prob, S, U, goal, fail,
                        initial)


def _labels_of(goal: int, fail: int, initial: Optional[int], state: int) -> str:
    """The label suffix of ``state`` in a DRN ``state`` line (`` init``, `` goal``, …)."""
    names = [name for name, s in (("init", initial), ("goal", goal), ("fail", fail))
             if s == state]
    return (" " + " ".join(names)) if names else ""


def _n_choices(n_states: int, n_actions: int) -> int:
    """Choices of a product: U per state but goal and fail, which have one each."""
    return (n_states - 2) * n_actions + 2


def _drn_preamble(n_states: int, n_actions: int, header: Sequence[str]) -> str:
    """The DRN text before the first ``state`` line (header comments, one ``//`` line each:
    a line break inside a header line becomes a space; type, sizes)."""
    out = [f"// {' '.join(str(line).splitlines())}"
           for line in ("product MDP exported by ssr_torch", *header)]
    out += ["@type: MDP", "@parameters", "", "@reward_models", "", "@nr_states",
            str(n_states), "@nr_choices", str(_n_choices(n_states, n_actions)), "@model"]
    return "\n".join(out) + "\n"


def _lab_text(goal: int, fail: int, initial: Optional[int]) -> str:
    """PRISM's ``.lab`` file: the label declarations, then the labelled states."""
    names = ["init", "deadlock", "goal", "fail"]
    rows = [" ".join(f'{i}="{nm}"' for i, nm in enumerate(names))]
    by_state: dict = {}
    for i, st in ((0, initial), (2, goal), (3, fail)):
        if st is not None:
            by_state.setdefault(st, []).append(str(i))
    rows += [f"{st}: {' '.join(ids)}" for st, ids in sorted(by_state.items())]
    return "\n".join(rows) + "\n"


def write_drn(path: Path, model: ProductModel, header: Sequence[str] = ()) -> None:
    """Storm's explicit DRN format (UTF-8, ``\\n`` line ends); ``header`` lines become ``//``
    comments. The lines are streamed in chunks of states: memory stays that of the model's
    arrays, whatever the file's size.
    """
    U = model.n_actions
    starts = np.searchsorted(model.src * U + model.act, np.arange(model.n_states * U + 1))

    def chunks():
        for first in range(0, model.n_states, _WRITE_CHUNK):
            out = []
            for s_ in range(first, min(model.n_states, first + _WRITE_CHUNK)):
                out.append(f"state {s_}{_labels_of(model.goal, model.fail, model.initial, s_)}\n")
                for a in range(U if s_ < model.goal else 1):
                    lo, hi = starts[s_ * U + a], starts[s_ * U + a + 1]
                    out.append(f"\taction {a}\n")
                    out.extend(f"\t\t{t} : {w:.17g}\n"
                               for t, w in zip(model.tgt[lo:hi].tolist(),
                                               model.prob[lo:hi].tolist()))
            yield "".join(out)

    with open(path, "w", encoding="utf-8", newline="") as fh:
        fh.write(_drn_preamble(model.n_states, U, header))
        fh.writelines(chunks())


def write_prism(prefix: Path, model: ProductModel) -> Tuple[Path, Path]:
    """PRISM's explicit files ``prefix.tra`` (transitions) and ``prefix.lab`` (labels)."""
    prefix = Path(prefix)
    tra, lab = prefix.with_suffix(".tra"), prefix.with_suffix(".lab")
    write_prism_files(tra, lab, model)
    return tra, lab


def write_prism_files(tra: Path, lab: Path, model: ProductModel) -> None:
    """PRISM's explicit files at the paths ``tra`` and ``lab`` (transitions streamed)."""
    E = len(model.prob)

    def chunks():
        for a in range(0, E, _WRITE_CHUNK):
            b = min(E, a + _WRITE_CHUNK)
            yield "".join(f"{s_} {u} {t} {w:.17g}\n" for s_, u, t, w in zip(
                model.src[a:b].tolist(), model.act[a:b].tolist(), model.tgt[a:b].tolist(),
                model.prob[a:b].tolist()))

    with open(tra, "w", encoding="utf-8", newline="") as fh:
        fh.write(f"{model.n_states} {_n_choices(model.n_states, model.n_actions)} {E}\n")
        fh.writelines(chunks())
    with open(lab, "w", encoding="utf-8", newline="") as fh:
        fh.write(_lab_text(model.goal, model.fail, model.initial))


def _digit_sum(n: int) -> int:
    """Σ_{s=0}^{n−1} len(str(s)): the characters of the numbers 0 … n−1."""
    total, width, lo = 0, 1, 0
    while lo < n:
        hi = min(n, 10 ** width)
        total += (hi - lo) * width
        lo, width = hi, width + 1
    return total


@dataclass(frozen=True)
class ExportSize:
    """Bytes of an export's files, before it is built (:func:`estimate_export_size`).

    ``drn``, ``tra`` bound the files' bytes from above: every line but the transition lines
    is counted exactly; each transition line is counted at its longest (the widest state
    index, a probability of :data:`MAX_PROB_CHARS` characters) and ``transitions`` bounds
    their number. ``lab`` is exact.
    """

    states: int
    choices: int
    transitions: int
    drn: int
    tra: int
    lab: int

    @property
    def total(self) -> int:
        """The bound on all three files together."""
        return self.drn + self.tra + self.lab


def estimate_export_size(row_counts: np.ndarray, n_inputs: int, n_cells: int,
                         successors: torch.Tensor, accepting, sink: Optional[int] = None,
                         initial_cell: Optional[int] = None, initial_q: int = 0,
                         header: Sequence[str] = ()) -> ExportSize:
    """An upper bound on the bytes :func:`write_drn` and :func:`write_prism` write for the
    product of a kernel whose rows list ``row_counts`` transitions (:func:`kernel_row_counts`),
    before the product is built (memory U·N, not that of the transitions).

    Each product state (q, n) under input u lists at most one line per listed successor j plus
    one to ``fail`` (the mass the row does not list); successors entering an accepting DFA
    state or the sink are lumped into one line, so the product has at most
    A·Σ_r (row_counts[r] + 1) + 2 transitions (A active DFA states, plus the self-loops of goal
    and fail). Every other line is counted exactly, each transition line at its longest (the
    widest state index; a probability of :data:`MAX_PROB_CHARS` characters where 17 significant
    digits take 19 to 23). The bound exceeds the files by the lumped lines and those widths.

    Args:
        row_counts: [U·N] listed transitions per kernel row r = u·N + n.
        n_inputs, n_cells, successors, accepting, sink, initial_cell, initial_q: as
            :func:`product_model`.
        header: the DRN header comments, as given to :func:`write_drn`.
    """
    U, N = int(n_inputs), int(n_cells)
    nxt, acc, active, pos, goal, fail = _product_states(successors, accepting, sink, N)
    A, S = len(active), goal + 2
    initial = None
    if initial_cell is not None:  # as product_model numbers it
        n0 = int(initial_cell)
        q2 = nxt[initial_q, n0]
        initial = goal if acc[q2] else fail if q2 == sink else int(pos[q2]) * N + n0
    choices = _n_choices(S, U)
    counts = np.asarray(row_counts, dtype=np.int64)
    T = A * (int(counts.sum()) + counts.size) + 2
    width = len(str(S - 1))
    labels = sum(len(_labels_of(goal, fail, initial, s_))
                 for s_ in {goal, fail, initial} - {None})
    action_lines = (S - 2) * (9 * U + _digit_sum(U)) + 2 * 10  # "\taction a\n"
    preamble = len(_drn_preamble(S, U, header).encode("utf-8"))
    drn = (preamble + 7 * S + _digit_sum(S) + labels + action_lines  # "state s labels\n"
           + T * (6 + width + MAX_PROB_CHARS))  # "\t\tt : p\n"
    tra = (len(f"{S} {choices} {T}\n")
           + T * (2 * width + len(str(U - 1)) + 4 + MAX_PROB_CHARS))  # "s a t p\n"
    lab = len(_lab_text(goal, fail, initial))
    return ExportSize(S, choices, T, drn, tra, lab)


def to_stormpy(model: ProductModel):
    """The product as a stormpy sparse MDP, built directly (no text parsing; needs stormpy)."""
    import stormpy
    from stormpy import datastructures, models
    from stormpy.developer.storage._storage import StateLabeling

    U = model.n_actions
    row = np.where(model.src < model.goal, model.src * U + model.act,
                   model.goal * U + (model.src - model.goal))
    groups = np.concatenate([np.arange(model.goal) * U, [model.goal * U, model.goal * U + 1]])
    builder = datastructures.SparseMatrixBuilder[float](
        rows=0, columns=0, entries=0, force_dimensions=False, has_custom_row_grouping=True,
        row_groups=0)
    builder.add_next_values(row.tolist(), model.tgt.tolist(), model.prob.tolist(),
                            groups.tolist())
    labels = StateLabeling(model.n_states)
    for name, st in (("goal", model.goal), ("fail", model.fail), ("init", model.initial)):
        labels.add_label(name)
        if st is not None:
            labels.add_label_to_state(name, int(st))
    comps = models.SparseModelComponents[float](transition_matrix=builder.build(),
                                                state_labeling=labels)
    del stormpy
    return models.SparseMdp[float](comps)


def export_drn(path: Path, triplets, n_inputs: int, n_cells: int, successors: torch.Tensor,
               accepting, sink: Optional[int] = None, **initial) -> np.ndarray:
    """Write the product MDP to ``path`` (DRN); returns the active DFA states in export order.

    Arguments as :func:`product_model` (``initial``: its ``initial_cell``, ``initial_q``).
    """
    model = product_model(triplets, n_inputs, n_cells, successors, accepting, sink, **initial)
    write_drn(path, model)
    return model.active


def export_imdp_drn(path: Path, kernel, successors: torch.Tensor, accepting,
                    sink: Optional[int] = None) -> np.ndarray:
    """Write the product of an interval MDP (:class:`ssr_torch.imdp.IntervalKernel`) and a DFA
    as a DRN file with interval probabilities (``@value_type: double-interval``).

    States are (q, n) for the active DFA states q (neither accepting nor the sink), then
    ``goal`` and ``fail``; under input u, (q, n) moves to (τ(q, L(j)), j) with probability in
    [P̲(j | n, u), P̄(j | n, u)] for the listed successors j with P̲ > 0. Successors that
    enter an accepting DFA state are one transition to ``goal``, those that enter the sink
    and the outside state one transition to ``fail``: lumping successors of equal value is
    exact for interval polytopes (the group sums range over exactly the summed intervals).
    A listed successor with P̲ = 0 < P̄ (a kernel built with ``lump=False``, the solver's
    default) is folded into ``fail`` too, its P̄ added to fail's upper bound: nature may then
    send that mass to value 0 instead of to j, so Storm's value is a lower bound of the
    kernel's robust value (sound), and equals the value of the same kernel built with
    ``lump=True``. Dropping such a successor instead would take a choice away from nature and
    could overstate the bound.
    Storm's robust until needs every listed lower bound positive (graph preservation); the
    ``fail`` group's lower bound is raised to min(upper, 1 − Σ other lower bounds), the mass
    that the minimising nature gives it anyway (value 0 is the smallest), so the robust
    Bellman operator is unchanged. ``Pmax=? [F "goal"]`` under
    ``UncertaintyResolutionMode.ROBUST`` then equals V(q, n) of
    :func:`ssr_torch.imdp.imdp_value_iteration` for a lumped kernel (and is at most V for a
    kept one). Labels must be exact (one letter per cell).

    Returns:
        the active DFA states in export order (state (active[i], n) has index i·N + n).
    """
    U, N = kernel.n_inputs, kernel.n_cells
    nxt, acc, active, pos, goal, fail = _product_states(successors, accepting, sink, N)
    T = goal + 2
    idx, lo, hi = kernel.row_successors(torch.arange(U * N, device=kernel.device))
    idx, lo, hi = idx.cpu().numpy(), lo.double().cpu().numpy(), hi.double().cpu().numpy()
    keep = hi > 0  # P̲ = P̄ = 0: not a successor
    rows = np.broadcast_to(np.arange(U * N)[:, None], idx.shape)[keep]
    j, lo, hi = idx[keep], lo[keep], hi[keep]
    folded = lo <= 0  # P̲ = 0 < P̄: into fail (see above)
    out_lo = kernel.out_lower.double().cpu().numpy()
    out_hi = kernel.out_upper.double().cpu().numpy()
    action = (rows % N) * U + rows // N  # (cell, input) order
    out_action = np.arange(U * N) % N * U + np.arange(U * N) // N
    lines = ["// interval MDP product exported by ssr_torch", "@type: MDP",
             "@value_type: double-interval", "@parameters", "", "@reward_models", "",
             "@nr_states", str(T), "@nr_choices", str(len(active) * N * U + 2), "@model"]
    for q in active:
        q2 = nxt[q, j]
        tgt = np.where(acc[q2] & ~folded, goal,
                       np.where((q2 == sink) | folded, fail, pos[q2] * N + j))
        a_all = np.concatenate([action, out_action])
        t_all = np.concatenate([tgt, np.full(U * N, fail)])
        key, inv = np.unique(a_all * T + t_all, return_inverse=True)
        s_lo = np.bincount(inv, weights=np.concatenate([lo, out_lo]))
        s_hi = np.bincount(inv, weights=np.concatenate([hi, out_hi]))
        act, tg = key // T, key % T
        is_fail = tg == fail
        nonfail_lo = np.bincount(act[~is_fail], weights=s_lo[~is_fail], minlength=N * U)
        raised = np.minimum(s_hi, 1.0 - nonfail_lo[act])
        s_lo = np.where(is_fail, np.maximum(s_lo, raised), s_lo)
        s_hi = np.minimum(s_hi, 1.0)
        starts = np.searchsorted(act, np.arange(N * U + 1))
        for a in range(N * U):
            cell, inp = divmod(a, U)
            if inp == 0:
                lines.append(f"state {pos[q] * N + cell}" + (" init" if pos[q] * N + cell == 0
                                                             else ""))
            lines.append(f"\taction {inp}")
            for k in range(starts[a], starts[a + 1]):
                if s_lo[k] > 0:  # a fail group that nature cannot give mass is left out
                    lines.append(f"\t\t{tg[k]} : [{s_lo[k]:.17g}, {s_hi[k]:.17g}]")
    lines += [f"state {goal} goal", "\taction 0", f"\t\t{goal} : [1, 1]",
              f"state {fail} fail", "\taction 0", f"\t\t{fail} : [1, 1]"]
    Path(path).write_text("\n".join(lines) + "\n")
    return active


def storm_imdp_values(path: Path, precision: float = 1e-10) -> np.ndarray:
    """Solve ``Pmax=? [F "goal"]`` on an exported interval DRN with stormpy 2.0 (robust: the
    scheduler maximises, nature minimises); the value of every state, [nr_states]."""
    import stormpy

    model = stormpy.build_model_from_drn[stormpy.Interval](str(path))
    prop = stormpy.parse_properties('Pmax=? [F "goal"]')[0]
    env = stormpy.Environment()
    minmax = env.solver().min_max()
    minmax.precision = stormpy.Rational(precision)
    minmax.relative_termination_criterion = False
    result = stormpy.model_checking(
        model, prop, only_initial_states=False, environment=env,
        uncertainty_resolution_mode=stormpy.UncertaintyResolutionMode.ROBUST)
    return np.array([result.get_value(s) for s in range(model.nr_states)])
