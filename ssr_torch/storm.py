"""Export of a product MDP (grid model × DFA) in Storm's explicit DRN format.

The export is the δ = 0 analysis of an abstraction: every DFA state q that is neither accepting
nor the sink and every cell n form a state (q, n); under input u the product moves to
(τ(q, L(c_j)), j) with probability P(j | n, u); reaching an accepting DFA state leads to the
state labelled ``goal``, the sink or leaving the grid to ``fail``. Storm's
``Pmax=? [F "goal"]`` at (q, n) then equals V(q, n) of :func:`ssr_torch.robust_value_iteration`
with δ = 0. Labels must be exact (one letter per cell, ε = 0).
"""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import numpy as np
import torch

__all__ = ["export_drn", "product_state_index"]


def product_state_index(active: np.ndarray, n_cells: int, q: int, n: int) -> int:
    """DRN index of product state (q, n); goal and fail are the last two indices."""
    pos = int(np.nonzero(active == q)[0][0])
    return pos * n_cells + n


def export_drn(path: Path, matrix: torch.Tensor, successors: torch.Tensor, accepting,
               sink: Optional[int] = None, digits: int = 17) -> np.ndarray:
    """Write the product MDP to ``path``.

    Args:
        matrix: [U, N, N] transition probabilities of the grid model (rows may sum to < 1; the
            rest leaves the grid and goes to ``fail``).
        successors: [Q, Q, N] bool with exactly one successor per (q, n) (ε = 0 labels).
        accepting: [Q] bool.
        sink: the DFA's rejecting trap, if any.
    Returns:
        the active DFA states in export order (state (active[i], n) has index i·N + n).
    """
    P = matrix.detach().cpu().double().numpy()
    succ = successors.detach().cpu().numpy()
    acc = np.asarray(accepting, dtype=bool)
    U, N, _ = P.shape
    Q = succ.shape[0]
    if not np.all(succ.sum(axis=1) == 1):
        raise ValueError("successors must be deterministic (ε = 0 labels) for the DRN export")
    nxt = succ.argmax(axis=1)  # [Q, N]: DFA state after reading cell n's label
    active = np.array([q for q in range(Q) if not acc[q] and q != sink], dtype=np.int64)
    pos = {int(q): i for i, q in enumerate(active)}
    goal, fail = len(active) * N, len(active) * N + 1
    lines = ["// product MDP exported by ssr_torch", "@type: MDP", "@parameters", "",
             "@reward_models", "", "@nr_states", str(goal + 2), "@nr_choices",
             str(len(active) * N * U + 2), "@model"]
    fmt = f"{{:.{digits}g}}"
    for q in active:
        for n in range(N):
            lines.append(f"state {pos[int(q)] * N + n}")
            for u in range(U):
                lines.append(f"\taction {u}")
                row = P[u, n]
                targets: dict = {}
                for j in np.nonzero(row > 0)[0]:
                    q2 = int(nxt[q, j])
                    t = goal if acc[q2] else (fail if q2 == sink else pos[q2] * N + int(j))
                    targets[t] = targets.get(t, 0.0) + float(row[j])
                out = max(0.0, 1.0 - sum(targets.values()))
                if out > 0:
                    targets[fail] = targets.get(fail, 0.0) + out
                for t in sorted(targets):
                    lines.append(f"\t\t{t} : {fmt.format(targets[t])}")
    lines += [f"state {goal} goal", "\taction 0", f"\t\t{goal} : 1",
              f"state {fail} fail", "\taction 0", f"\t\t{fail} : 1"]
    Path(path).write_text("\n".join(lines) + "\n")
    return active
