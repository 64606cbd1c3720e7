"""Exact letters of whole grid cells (DESIGN §10, "labels on cell edges").

A region is closed ({y : Hy ≤ b}, a box is the special case H = [I; −I]) and lives in output
space y = Cx; a cell is the box of the grid between its exact edges
(:meth:`ssr_torch.grid.Grid.exact_edges`, the rationals :meth:`~ssr_torch.grid.Grid.locate`
decides with). Every region becomes rows
g·x ≤ β over the state with g = H_i C and β = b_i, and per cell and row

    sup_cell g·x = Σ_d max(g_d a_d, g_d b_d),   inf_cell g·x = Σ_d min(g_d a_d, g_d b_d)

(a_d, b_d the cell's edges). The status of an AP on a cell is

* ``MUST``: every row holds on the whole cell (sup ≤ β for every row);
* ``NONE``: some row fails on the whole cell (inf > β for a closed cell, inf ≥ β for the open
  one, where a row with g ≠ 0 does not attain its infimum);
* ``MAY`` otherwise (sound: a cell that misses the region only through several rows together
  keeps both letters).

Two semantics, both needed (:func:`cell_status`'s ``initial``):

* the **open** cell, for successors: x⁺ = f + w has a density, so it lands on a cell edge with
  probability 0, and the letters of a successor cell need only hold on its interior;
* the cell **as** :meth:`~ssr_torch.grid.Grid.locate` **assigns points**, for the initial
  state: half open [a_d, b_d), the last one along an axis closed. x0 is not random, and a point
  on a region's edge (regions are closed) must get its letter in the cell that holds it: the
  cell just above a region's upper edge b touches it (x_d = b is in [b, b + h)), the one just
  below its lower edge does not. Rows with several non-zero entries are decided on the closed
  cell there (a superset: sound).

Every comparison is exact. Rows with one non-zero entry (boxes with C = I, or C that selects or
scales axes, as BAS's y = (x1, x2)) are decided per axis in rational arithmetic on the edges;
other rows are first decided in float64 with a bound on its rounding, and the cells that bound
leaves open (those within a few ulps of the row's plane) are decided in rational arithmetic.
"""

from __future__ import annotations

from fractions import Fraction
from typing import List, Mapping, Sequence

import numpy as np
import torch

from ssr_torch.errors import InputError
from ssr_torch.spec.labels import MAY, MUST, NONE, letter_masks, successor_masks
from ssr_torch.spec.regions import Box, Polytope

__all__ = ["cell_status", "cell_successors", "region_rows", "row_slack", "MAX_EXACT_CELLS"]

_U = float(np.finfo(np.float64).eps) / 2  # unit roundoff of float64
#: cells per row decided in rational arithmetic at most; beyond, the undecided ones stay MAY
MAX_EXACT_CELLS = 200_000


def region_rows(region, C: np.ndarray, name: str = "", with_h: bool = False) -> List[tuple]:
    """The rows (g, β) of ``region`` pulled back through y = Cx: g = H_i C exactly.

    Args:
        region: a :class:`Box` or :class:`Polytope` of output dimension p.
        C: [p, n] the output map.
        with_h: also give each row's H_i [p] (Fractions) in output space.
    Returns:
        a list of (g [n] Fractions, β Fraction) (with ``with_h``: (g, β, H_i)); rows with
        g = 0 are kept (they hold everywhere or nowhere).
    """
    C = np.asarray(C, dtype=np.float64)
    p, n = C.shape
    Cf = [[Fraction(float(C[i, j])) for j in range(n)] for i in range(p)]
    if isinstance(region, Box):
        H = [[Fraction(int(k == i)) for k in range(p)] for i in range(p)]
        H += [[Fraction(-int(k == i)) for k in range(p)] for i in range(p)]
        b = [Fraction(v) for v in region.hi] + [-Fraction(v) for v in region.lo]
    elif isinstance(region, Polytope):
        H = [[Fraction(v) for v in row] for row in region.H]
        b = [Fraction(v) for v in region.b]
    else:
        raise InputError(f"spec.regions.{name}", f"not a region: {type(region).__name__}")
    if region.dim != p:
        raise InputError(f"spec.regions.{name}", f"the region has dimension {region.dim} but "
                         f"the output y = Cx has dimension {p}")
    rows = []
    for Hi, bi in zip(H, b):
        g = [sum((Hi[k] * Cf[k][j] for k in range(p)), Fraction(0)) for j in range(n)]
        rows.append((g, bi, Hi) if with_h else (g, bi))
    return rows


def row_slack(Hi, slack) -> float:
    """2·Σ_k |H_ik| e_k: how far a region row H_i y ≤ b_i is widened for an output known to
    within e_k per coordinate (:func:`cell_status`'s ``slack``; twice, for safety)."""
    return 2.0 * sum(abs(float(h)) * float(e) for h, e in zip(Hi, slack))


def _axis_row(edges: List[Fraction], g: Fraction, beta: Fraction, initial: bool):
    """(all, some) per cell of one axis for the row g·x_d ≤ β, g ≠ 0: BoolTensors [n_d].

    ``initial``: cells [a, b) as located (the last [a, b]); else open (a, b)."""
    t = beta / g
    lo, hi = edges[:-1], edges[1:]
    if g > 0:  # x_d ≤ t: attained at a in [a, b), not in (a, b)
        every = [b <= t for b in hi]
        some = [a <= t for a in lo] if initial else [a < t for a in lo]
    else:  # x_d ≥ t: b is in the last cell only
        every = [a >= t for a in lo]
        some = [b > t for b in hi]
        if initial:
            some[-1] = hi[-1] >= t
    return torch.tensor(every), torch.tensor(some)


def _general_row(grid, edges, g: List[Fraction], beta: Fraction, closed: bool):
    """(all, some) per cell for a row with several non-zero entries: BoolTensors [N].

    float64 first: S = Σ_d max/min(g_d a_d, g_d b_d) with g_d and the exact edges rounded to
    nearest float64 (each within u of itself, relatively); each product and the sum of n terms
    are then within (n + 3)·u·Σ_d |g_d| max(|a_d|, |b_d|) of the exact value (γ bound, with the
    rounding of g and of the edges), widened ×4. Cells within that of β are decided again in
    Fractions.
    """
    n = grid.dim
    gf = [float(v) for v in g]
    hi_terms, lo_terms, mag = [], [], []
    for d in range(n):
        # the exact edges rounded to nearest: |â − a| ≤ u|a|, relative to the edge itself
        # (grid.edges' lo + k·h errs by ulps of the grid's extent, not of the edge: near 0
        # that is far more than u|a|)
        e = torch.tensor([float(v) for v in edges[d]], dtype=torch.float64)
        a, b = e[:-1], e[1:]
        t1, t2 = gf[d] * a, gf[d] * b
        shape = [1] * n
        shape[d] = -1
        hi_terms.append(torch.maximum(t1, t2).reshape(shape))
        lo_terms.append(torch.minimum(t1, t2).reshape(shape))
        mag.append((abs(gf[d]) * torch.maximum(a.abs(), b.abs())).reshape(shape))
    s_hi = sum(hi_terms).reshape(-1)
    s_lo = sum(lo_terms).reshape(-1)
    slack = (4.0 * (n + 3) * _U) * sum(mag).reshape(-1) + 1e-300
    bf = float(beta)
    slack = slack + 4 * _U * abs(bf)  # β rounded to float64
    every = s_hi + slack <= bf
    unsure_every = (s_hi - slack <= bf) & ~every
    if closed:
        some = s_lo + slack <= bf
        unsure_some = (s_lo - slack <= bf) & ~some
    else:
        some = s_lo + slack < bf
        unsure_some = (s_lo - slack <= bf) & ~some
    todo = torch.nonzero(unsure_every | unsure_some).reshape(-1)
    every[todo] = False  # sound until decided: MAY
    some[todo] = True
    if 0 < len(todo) <= MAX_EXACT_CELLS:
        idx = np.unravel_index(todo.numpy(), grid.cells)
        for pos, cell in enumerate(todo.tolist()):
            sup = inf = Fraction(0)
            for d in range(n):
                k = int(idx[d][pos])
                t1, t2 = g[d] * edges[d][k], g[d] * edges[d][k + 1]
                sup += max(t1, t2)
                inf += min(t1, t2)
            every[cell] = sup <= beta
            some[cell] = inf <= beta if closed else inf < beta
    return every, some


def cell_status(C, grid, regions: Mapping, aps: Sequence[str], *, initial: bool = False,
                slack=None) -> torch.Tensor:
    """Status (NONE/MAY/MUST) of every AP on every cell, Int8Tensor [k, N], like
    :func:`ssr_torch.spec.ap_status` (module doc: exact; open cells, or as located).

    Args:
        C: [p, n] the output map y = Cx.
        grid: the :class:`~ssr_torch.grid.Grid`.
        regions: AP name → region in output space.
        aps: AP names in letter-bit order (``dfa.aps``).
        initial: decide for initial states, on the cells as ``Grid.locate`` assigns points,
            instead of on open cells (successors).
        slack: [p] a bound e_k on |y_k − (Cx)_k| between the true output y of a state and the
            C of these cells' coordinates (a whitened grid's rounding,
            :func:`ssr_torch.coordinates.output_rounding`), or None (exact): a row H_i y ≤ b_i
            then holds on the whole cell only if H_i C x ≤ b_i − Σ_k |H_ik| e_k there, and may
            hold somewhere if H_i C x ≤ b_i + Σ_k |H_ik| e_k somewhere.
    """
    N, n = grid.n_cells, grid.dim
    C = np.asarray(C, dtype=np.float64)
    if C.ndim != 2 or C.shape[1] != n:
        raise InputError("system.C", f"must be [p, {n}] for a grid of {n} axes, got {C.shape}")
    edges = [grid.exact_edges(d) for d in range(n)]
    out = torch.full((len(aps), N), MAY, dtype=torch.int8)
    for i, name in enumerate(aps):
        if name not in regions:
            raise InputError("spec.regions", f"no region for atomic proposition {name!r}")
        every = torch.ones(grid.cells, dtype=torch.bool)
        some = torch.ones(grid.cells, dtype=torch.bool)
        for g, beta, Hi in region_rows(regions[name], C, name, with_h=True):
            s = Fraction(0) if slack is None else Fraction(row_slack(Hi, slack))
            axes = [d for d in range(n) if g[d] != 0]
            if not axes:  # 0 ≤ β everywhere or nowhere
                if beta - s < 0:
                    every[...] = False
                if beta + s < 0:
                    some[...] = False
                continue

            def decide(bound):  # (all, some) per cell for the row g·x ≤ bound
                if len(axes) == 1:
                    d = axes[0]
                    shape = [1] * n
                    shape[d] = -1
                    ev, so = _axis_row(edges[d], g[d], bound, initial)
                    return ev.reshape(shape), so.reshape(shape)
                ev, so = _general_row(grid, edges, g, bound, initial)
                return ev.reshape(grid.cells), so.reshape(grid.cells)

            if s:  # the whole cell within b − s, some point within b + s
                ev, so = decide(beta - s)[0], decide(beta + s)[1]
            else:
                ev, so = decide(beta)
            every &= ev
            some &= so
        row = out[i]
        row[~some.reshape(-1)] = NONE
        row[every.reshape(-1)] = MUST
    return out


def cell_successors(C, grid, regions: Mapping, dfa, *, initial: bool = False,
                    slack=None) -> torch.Tensor:
    """τ̄ of ``dfa`` from the exact letters of :func:`cell_status` (DESIGN §10).

    Without ``initial``: on open cells, for successors, [Q, Q, N] bool (q' ∈ τ̄(q, n) ⇔ some
    letter of the interior of cell n leads there). With ``initial``: τ̄(q0, ·) for the initial
    state, [Q, N] bool, from the letters of every point that ``Grid.locate`` assigns to the
    cell, its edges included (an x0 on a region's edge: S(x0) holds for every x0 of the cell).

    Args:
        C: [p, n] the output map y = Cx.
        grid, regions: as :func:`cell_status`.
        dfa: the specification automaton (its ``aps`` in letter-bit order).
        initial: the initial state's τ̄(q0, ·) instead of the successors' τ̄.
        slack: as :func:`cell_status`.
    """
    status = cell_status(C, grid, regions, dfa.aps, initial=initial, slack=slack)
    masks = successor_masks(dfa, letter_masks(status))
    return masks[dfa.initial] if initial else masks
