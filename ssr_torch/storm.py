"""Export of a product MDP (grid model × DFA) in Storm's explicit DRN format.

The export is the δ = 0 analysis of an abstraction: every DFA state q that is neither accepting
nor the sink and every cell n form a state (q, n); under input u the product moves to
(τ(q, L(c_j)), j) with probability P(j | n, u); reaching an accepting DFA state leads to the
state labelled ``goal``, the sink or leaving the grid to ``fail``. Storm's
``Pmax=? [F "goal"]`` at (q, n) then equals V(q, n) of :func:`ssr_torch.robust_value_iteration`
with δ = 0. Labels must be exact (one letter per cell, ε = 0).

Transitions come as triplets (:func:`kernel_triplets` reads them off a dense or exact kernel),
so grids of a few thousand cells export without a dense [U, N, N] matrix.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Optional, Sequence, Tuple

import numpy as np
import torch

__all__ = ["export_drn", "kernel_triplets", "export_imdp_drn", "storm_imdp_values"]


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


def _labels(model: ProductModel, state: int) -> str:
    names = [name for name, s in (("init", model.initial), ("goal", model.goal),
                                  ("fail", model.fail)) if s == state]
    return (" " + " ".join(names)) if names else ""


def write_drn(path: Path, model: ProductModel, header: Sequence[str] = ()) -> None:
    """Storm's explicit DRN format; ``header`` lines become ``//`` comments (e.g. ε and δ)."""
    out = [f"// {line}" for line in ("product MDP exported by ssr_torch", *header)]
    out += ["@type: MDP", "@parameters", "", "@reward_models", "", "@nr_states",
            str(model.n_states), "@nr_choices", str((model.n_states - 2) * model.n_actions + 2),
            "@model"]
    starts = np.searchsorted(model.src * model.n_actions + model.act,
                             np.arange(model.n_states * model.n_actions + 1))
    for s_ in range(model.n_states):
        out.append(f"state {s_}{_labels(model, s_)}")
        for a in range(model.n_actions if s_ < model.goal else 1):
            lo, hi = starts[s_ * model.n_actions + a], starts[s_ * model.n_actions + a + 1]
            out.append(f"\taction {a}")
            out.extend(f"\t\t{t} : {w:.17g}" for t, w in zip(model.tgt[lo:hi], model.prob[lo:hi]))
    Path(path).write_text("\n".join(out) + "\n")


def write_prism(prefix: Path, model: ProductModel) -> Tuple[Path, Path]:
    """PRISM's explicit files ``prefix.tra`` (transitions) and ``prefix.lab`` (labels)."""
    prefix = Path(prefix)
    tra, lab = prefix.with_suffix(".tra"), prefix.with_suffix(".lab")
    choices = (model.n_states - 2) * model.n_actions + 2
    lines = [f"{model.n_states} {choices} {len(model.prob)}"]
    lines += [f"{s_} {a} {t} {w:.17g}" for s_, a, t, w in
              zip(model.src, model.act, model.tgt, model.prob)]
    tra.write_text("\n".join(lines) + "\n")
    names = ["init", "deadlock", "goal", "fail"]
    rows = [" ".join(f'{i}="{nm}"' for i, nm in enumerate(names))]
    by_state: dict = {}
    for i, st in ((0, model.initial), (2, model.goal), (3, model.fail)):
        if st is not None:
            by_state.setdefault(st, []).append(str(i))
    rows += [f"{st}: {' '.join(ids)}" for st, ids in sorted(by_state.items())]
    lab.write_text("\n".join(rows) + "\n")
    return tra, lab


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
