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

from pathlib import Path
from typing import Optional, Tuple

import numpy as np
import torch

__all__ = ["export_drn", "kernel_triplets"]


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


def export_drn(path: Path, triplets, n_inputs: int, n_cells: int, successors: torch.Tensor,
               accepting, sink: Optional[int] = None) -> np.ndarray:
    """Write the product MDP to ``path``.

    Args:
        triplets: (u, n, j, p) arrays: P(j | n, u) = p (rows may sum to < 1; the rest leaves the
            grid and goes to ``fail``); e.g. from :func:`kernel_triplets`.
        successors: [Q, Q, N] bool with exactly one successor per (q, n) (ε = 0 labels).
        accepting: [Q] bool.
        sink: the DFA's rejecting trap, if any.
    Returns:
        the active DFA states in export order (state (active[i], n) has index i·N + n).
    """
    u, n, j, p = (np.asarray(a) for a in triplets)
    U, N = n_inputs, n_cells
    succ = successors.detach().cpu().numpy()
    acc = np.asarray(accepting, dtype=bool)
    if not np.all(succ.sum(axis=1) == 1):
        raise ValueError("successors must be deterministic (ε = 0 labels) for the DRN export")
    nxt = succ.argmax(axis=1)  # [Q, N]: DFA state after reading cell n's label
    Q = succ.shape[0]
    active = np.array([q for q in range(Q) if not acc[q] and q != sink], dtype=np.int64)
    pos = np.full(Q, -1)
    pos[active] = np.arange(len(active))
    goal, fail = len(active) * N, len(active) * N + 1
    order = np.lexsort((j, u, n))
    u, n, j, p = u[order], n[order], j[order], p[order]
    action = n * U + u  # actions in (n, u) order
    out = ["// product MDP exported by ssr_torch", "@type: MDP", "@parameters", "",
           "@reward_models", "", "@nr_states", str(goal + 2), "@nr_choices",
           str(len(active) * N * U + 2), "@model"]
    for q in active:
        q2 = nxt[q, j]
        tgt = np.where(acc[q2], goal, np.where(q2 == sink, fail, pos[q2] * N + j))
        key, inv = np.unique(action * (goal + 2) + tgt, return_inverse=True)
        prob = np.bincount(inv, weights=p)
        act, tgt_u = key // (goal + 2), key % (goal + 2)
        mass = np.bincount(act, weights=prob, minlength=N * U)
        starts = np.searchsorted(act, np.arange(N * U + 1))
        for a in range(N * U):
            cell, inp = divmod(a, U)
            if inp == 0:
                out.append(f"state {pos[q] * N + cell}")
            out.append(f"\taction {inp}")
            lo, hi = starts[a], starts[a + 1]
            rest = 1.0 - mass[a]
            entries = {int(t): float(w) for t, w in zip(tgt_u[lo:hi], prob[lo:hi])}
            if rest > 0:
                entries[fail] = entries.get(fail, 0.0) + rest
            out.extend(f"\t\t{t} : {entries[t]:.17g}" for t in sorted(entries))
    out += [f"state {goal} goal", "\taction 0", f"\t\t{goal} : 1",
            f"state {fail} fail", "\taction 0", f"\t\t{fail} : 1"]
    Path(path).write_text("\n".join(out) + "\n")
    return active
