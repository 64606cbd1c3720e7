"""Almost-sure recurrence under a bounded noise: the specification G a ∧ G F b (DESIGN §14).

G a ∧ G F b (stay in a, visit b infinitely often) is not co-safe: no finite prefix proves it, so
the DFA routes (SSR, the interval MDP) cannot pose it. Under a noise with bounded support
(:class:`~ssr_torch.systems.UniformNoise`) it has a qualitative certificate. On the grid, per
cell c and input u, interval arithmetic over the cell × Θ encloses the mean, [m̲, m̄]; then

* every successor lies in the box [m̲ − r, m̄ + r] (**sure** successors: the cells it touches,
  failure where it leaves the grid), and
* every cell meeting the open box (m̄ − r, m̲ + r) with positive volume is reached with
  probability ≥ its volume there / ∏ 2r_d > 0 from every point of c and every θ (**positive**
  successors: that box lies in the support of every mean of the enclosure).

The certificate is the largest set W of cells inside a (every point of the closed cell
satisfies a) with, for every c ∈ W, an input u*(c) whose sure successors lie in W and, unless c
lies in b, a positive successor of lower rank (the rank: steps of a positive path to b ∩ W):

    W = νZ. μP. [b ∩ Z ∩ Keep(Z)] ∪ [Z ∩ ∃u (keep_u(Z) ∧ pos_u(P))],   Z ⊆ a.

Under u*, every trajectory from W stays in W ⊆ a forever, and from every state of W it reaches
b within R (the largest rank) steps with probability at least p_min^R > 0, whatever θ ∈ Θ: by
the Markov property it visits b infinitely often with probability 1 (the chance of avoiding b
for k·R steps is at most (1 − p_min^R)^k). So P(G a ∧ G F b) = 1 from every x0 that
:meth:`~ssr_torch.grid.Grid.locate` puts in a cell of W (half-open cells: a point on W's upper
edge belongs to the next cell, whose value is read there), for every θ ∈ Θ; the states after
x0 are covered whichever cell they are located in, since every closed cell a successor can
touch lies in W. Elsewhere the certificate claims 0 (sound, not tight).
"""

from __future__ import annotations

import itertools
import logging
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Mapping, Optional, Tuple

import numpy as np
import torch

from .errors import InputError
from .grid import Grid
from .memory import size_text
from .refinement import GridStateController
from .spec.cells import cell_status
from .spec.formula import TRUE, And, Const, Globally, NotProp, Or, Prop, Until, parse_ltl
from .spec.labels import MUST
from .systems import UniformNoise

__all__ = ["RecurrenceSpec", "parse_recurrence", "RecurrenceResult", "almost_sure_recurrence",
           "RecurrenceController", "recurrence_check", "successor_ranges", "recurrence_bytes",
           "require_bounded"]

log = logging.getLogger("ssr_torch")

FIELD = "spec.formula"
#: padding of the successor index ranges, in cell widths (above the float rounding of the
#: index coordinates t = (x − lo)/h, ≈ 4u·|t| for |t| < 10⁶), plus 8u (|lo| + |hi|)/h
INDEX_PAD = 1e-9


@dataclass(frozen=True)
class RecurrenceSpec:
    """G ``safe`` ∧ G F ``recur``, each a propositional formula over atoms (no negation).

    Attributes: safe, recur: the two formulas; text: the specification as given.
    """

    safe: object
    recur: object
    text: str

    @property
    def aps(self) -> Tuple[str, ...]:
        seen = []
        for f in (self.safe, self.recur):
            for name in _atoms(f):
                if name not in seen:
                    seen.append(name)
        return tuple(seen)


def _atoms(f) -> list:
    if isinstance(f, Prop):
        return [f.name]
    if isinstance(f, (And, Or)):
        return [n for a in f.args for n in _atoms(a)]
    return []


def _propositional(f, text: str):
    """``f`` if it is a positive propositional formula (atoms, &, |, true), else a named error."""
    if isinstance(f, (Prop, Const)):
        return f
    if isinstance(f, (And, Or)):
        for a in f.args:
            _propositional(a, text)
        return f
    what = "a negated atom" if isinstance(f, NotProp) else f"the temporal formula {f}"
    raise InputError(FIELD, f"{text!r}: G a & G F b needs a and b propositional over the regions "
                     f"without negation (give a complement as its own region); found {what}")


def parse_recurrence(formula: str) -> Optional[RecurrenceSpec]:
    """The :class:`RecurrenceSpec` of a formula whose tree (the package's grammar,
    :func:`ssr_torch.spec.formula.parse_ltl`: unary operators bind tighter than &, & tighter
    than |) is exactly G a ∧ G F b, in either order (a, b propositional, parenthesised when
    compound), or None for any other formula (``G a & G F b & c`` is a third conjunct, not
    G F (b ∧ c)).

    Raises: InputError (spec.formula) when the formula does not parse, or has that form with
    an a or b that is not propositional and positive.
    """
    tree = parse_ltl(formula)
    if not (isinstance(tree, And) and len(tree.args) == 2
            and all(isinstance(g, Globally) and g.bound is None for g in tree.args)):
        return None
    inner = [g.arg for g in tree.args]
    recur = [k for k, f in enumerate(inner)
             if isinstance(f, Until) and f.bound is None and f.left == TRUE]
    if len(recur) == 2:
        raise InputError(FIELD, f"{formula!r}: two recurrences (G F b & G F c, generalised "
                         "Büchi) are not certified; one G a & G F b is")
    if not recur:
        return None
    b, a = inner[recur[0]].right, inner[1 - recur[0]]
    return RecurrenceSpec(_propositional(a, formula), _propositional(b, formula), formula)


def require_bounded(noise, formula: str) -> None:
    """Refuse a noise without bounded support (the certificate needs sure successors)."""
    if not isinstance(noise, UniformNoise):
        raise InputError("system.noise_cov", f"{formula!r} is certified under a noise with "
                         "bounded support (system.noise_radius, with system.noise_cov=null): "
                         "a Gaussian noise leaves every bounded set with positive probability")


def _evaluate(f, atom, shape) -> torch.Tensor:
    """The positive propositional ``f`` as a bool tensor of ``shape``, an atom's value being
    ``atom(name)`` (monotone in the atoms, so a sound per-atom value is sound for f)."""
    if isinstance(f, Const):
        return torch.full(shape, bool(f.value), dtype=torch.bool)
    if isinstance(f, Prop):
        return atom(f.name)
    parts = [_evaluate(a, atom, shape) for a in f.args]
    out = parts[0]
    for p in parts[1:]:
        out = out & p if isinstance(f, And) else out | p
    return out


def _must(f, status: torch.Tensor, aps: Tuple[str, ...]) -> torch.Tensor:
    """[N] bool: cells on which ``f`` holds at every point (regions are closed, so the open
    cell's MUST is the closed cell's)."""
    return _evaluate(f, lambda name: status[aps.index(name)] == MUST, (status.shape[1],))


@dataclass(frozen=True)
class SuccessorRanges:
    """Per (input, cell) row, [U·N] rows input-major: the index box of the sure successors
    (``sure_lo``, ``sure_hi`` [R, n] int64; ``escape`` [R] bool: some successor may leave the
    grid) and of the positive ones (``pos_lo``, ``pos_hi``; ``pos_any`` [R] bool: any)."""

    sure_lo: torch.Tensor
    sure_hi: torch.Tensor
    escape: torch.Tensor
    pos_lo: torch.Tensor
    pos_hi: torch.Tensor
    pos_any: torch.Tensor


def successor_ranges(system, grid: Grid, inputs: torch.Tensor) -> SuccessorRanges:
    """The sure and positive successor cells of every (input, cell) row (module docstring).

    The mean boxes are :func:`ssr_torch.imdp.bounds.mean_boxes` (sound over the cell and Θ's
    bounding box); r ± rounds outwards (sure) and inwards (positive) by one ulp, and the index
    coordinates are padded by :data:`INDEX_PAD` cell widths plus 8u (|lo| + |hi|)/h, towards
    more sure successors and fewer positive ones.
    """
    from .imdp.bounds import mean_boxes

    lo, hi = mean_boxes(system, grid, inputs)
    U, N, n = lo.shape
    lo, hi = lo.reshape(U * N, n), hi.reshape(U * N, n)
    r = torch.as_tensor(system.noise.radius, dtype=torch.float64)
    up, down = torch.tensor(np.inf, dtype=torch.float64), torch.tensor(-np.inf,
                                                                        dtype=torch.float64)
    g0 = torch.as_tensor(grid.lo, dtype=torch.float64)
    g1 = torch.as_tensor(grid.hi, dtype=torch.float64)
    h = torch.as_tensor(grid.width, dtype=torch.float64)
    cells = torch.as_tensor(grid.cells, dtype=torch.long)
    u64 = float(np.finfo(np.float64).eps) / 2
    pad = INDEX_PAD + 8 * u64 * (g0.abs() + g1.abs()) / h
    s_lo = (torch.nextafter(lo - r, down) - g0) / h - pad
    s_hi = (torch.nextafter(hi + r, up) - g0) / h + pad
    escape = ((s_lo < 0) | (s_hi > cells)).any(-1)
    sure_lo = torch.floor(s_lo).long().clamp(min=0)
    sure_lo = torch.minimum(sure_lo, cells - 1)
    sure_hi = torch.minimum(torch.floor(s_hi).long(), cells - 1).clamp(min=0)
    p_lo = (torch.nextafter(hi - r, up) - g0) / h + pad
    p_hi = (torch.nextafter(lo + r, down) - g0) / h - pad
    pos_lo = torch.floor(p_lo).long().clamp(min=0)
    pos_hi = torch.minimum(torch.ceil(p_hi).long() - 1, cells - 1)
    pos_any = ((p_hi > p_lo) & (pos_lo <= pos_hi) & (pos_hi >= 0)
               & (pos_lo <= cells - 1)).all(-1)
    pos_lo = torch.minimum(pos_lo, cells - 1)
    pos_hi = pos_hi.clamp(min=0)
    return SuccessorRanges(sure_lo, sure_hi, escape, pos_lo, pos_hi, pos_any)


def _box_counts(mask: torch.Tensor, cells, lo: torch.Tensor, hi: torch.Tensor) -> torch.Tensor:
    """Number of True cells of ``mask`` [N] in each index box [lo, hi] (inclusive, [R, n]):
    inclusion–exclusion over the 2ⁿ corners of a summed-area table. Returns [R] int64."""
    d = len(cells)
    S = mask.reshape(cells).to(torch.int64)
    for a in range(d):
        S = S.cumsum(a)
    S = torch.nn.functional.pad(S, [1, 0] * d)  # a zero slice before each axis
    total = torch.zeros(lo.shape[0], dtype=torch.int64)
    for corner in itertools.product((0, 1), repeat=d):
        idx = tuple(hi[:, a] + 1 if c else lo[:, a] for a, c in enumerate(corner))
        sign = 1 if (d - sum(corner)) % 2 == 0 else -1
        total += sign * S[idx]
    return total


@dataclass(frozen=True)
class RecurrenceResult:
    """What :func:`almost_sure_recurrence` certifies.

    Attributes:
        win: [N] bool, the cells W (P(G a ∧ G F b) = 1 from every point located in each).
        policy: [N] input index u*(c) on W, −1 elsewhere.
        rank: [N] the steps of c's positive path to b under u* (0 on b ∩ W, −1 off W).
        safe, recur: [N] bool, the cells where a (b) holds at every point.
        iterations: the outer fixpoint's rounds; seconds: wall time.
    """

    win: torch.Tensor
    policy: torch.Tensor
    rank: torch.Tensor
    safe: torch.Tensor
    recur: torch.Tensor
    iterations: int
    seconds: float


def almost_sure_recurrence(system, grid: Grid, spec: RecurrenceSpec, regions: Mapping,
                           inputs: np.ndarray, *, memory_budget: Optional[int] = None
                           ) -> RecurrenceResult:
    """W, u* and the ranks of G a ∧ G F b (module docstring; DESIGN §14).

    Args:
        system: the plant with a :class:`~ssr_torch.systems.UniformNoise` (bounded support)
            and an f that runs on interval arithmetic.
        grid: the grid (mass that may leave it fails).
        spec: the parsed specification; regions: atom → region (in y = C x).
        inputs: [U, m] the finite inputs.
        memory_budget: bytes the fixpoint may take (:func:`recurrence_bytes`; None: 3/4 of the
            available memory), refused above before anything is allocated.
    Raises:
        InputError: a noise without bounded support, a missing region, ranges over budget.
    """
    t0 = time.perf_counter()
    require_bounded(system.noise, spec.text)
    for name in spec.aps:
        if name not in regions:
            raise InputError("spec.regions", f"no region for atomic proposition {name!r}")
    from .imdp.backups import allowed_bytes

    U, N, n = len(inputs), grid.n_cells, grid.dim
    need, budget = recurrence_bytes(U, N, n), allowed_bytes(memory_budget)
    if budget is not None and need > budget:
        raise InputError("solver.memory_budget" if memory_budget is not None else "grid.cells",
                         f"the recurrence fixpoint needs about {size_text(need)} ({U} "
                         f"inputs × {N} cells), more than the {size_text(budget)} allowed; "
                         "fewer cells (grid.cells) or inputs, or a larger solver.memory_budget")
    status = cell_status(system.C, grid, regions, spec.aps)
    safe = _must(spec.safe, status, spec.aps)
    recur = _must(spec.recur, status, spec.aps) & safe
    rg = successor_ranges(system, grid, torch.as_tensor(inputs, dtype=torch.float64))
    cells = grid.cells

    def keep(Z):  # [U, N]: all sure successors in Z, none outside the grid
        out = _box_counts(~Z, cells, rg.sure_lo, rg.sure_hi) == 0
        return (out & ~rg.escape).reshape(U, N)

    def positive(P):  # [U, N]: some positive successor in P
        return (rg.pos_any & (_box_counts(P, cells, rg.pos_lo, rg.pos_hi) > 0)).reshape(U, N)

    Z = safe.clone()
    rounds = 0
    while True:
        rounds += 1
        while True:  # the largest part of Z some input keeps surely
            Zn = Z & keep(Z).any(0)
            if torch.equal(Zn, Z):
                break
            Z = Zn
        K = keep(Z) & Z[None]
        P = recur & K.any(0)
        rank = torch.full((N,), -1, dtype=torch.long)
        policy = torch.full((N,), -1, dtype=torch.long)
        rank[P] = 0
        policy[P] = K[:, P].to(torch.int8).argmax(0)
        k = 0
        while True:
            cand = K & positive(P)
            new = cand.any(0) & ~P
            if not bool(new.any()):
                break
            k += 1
            rank[new] = k
            policy[new] = cand[:, new].to(torch.int8).argmax(0)
            P = P | new
        log.info("recurrence round %d: %d cells kept surely, %d reach b (largest rank %d)",
                 rounds, int(Z.sum()), int(P.sum()), k)
        if torch.equal(P, Z):
            break
        Z = P
    return RecurrenceResult(Z, policy, rank, safe, recur, rounds, time.perf_counter() - t0)


def recurrence_bytes(n_inputs: int, n_cells: int, dim: int) -> int:
    """Peak bytes of :func:`almost_sure_recurrence` before it allocates: per (input, cell) row
    the mean boxes and the four float index coordinates (6 × n float64), the four int64 index
    ranges (4 × n), a summed-area gather per corner (2ⁿ int64) and the flags; per cell the
    table, the masks, ranks and policy."""
    return int(n_inputs) * int(n_cells) * (80 * int(dim) + 8 * 2 ** int(dim) + 16) \
        + 48 * int(n_cells)


class RecurrenceController(GridStateController):
    """u*(c) of a :class:`RecurrenceResult` for T closed loops: ``step(x)`` reads the policy of
    x's cell, ``observe(x_next)`` locates the next one; ``out_of_domain`` flags loops whose
    cell is not in W (they get the centre of the input box; never from W under the
    certificate).
    """

    format = "ssr_torch.recurrence_controller/1"

    def __init__(self, grid: Grid, inputs: torch.Tensor, policy: torch.Tensor, win: torch.Tensor,
                 formula: str) -> None:
        super().__init__(grid, formula)
        self.inputs = torch.as_tensor(inputs, dtype=torch.float64)
        self.policy, self.win = policy, win
        self.fallback_input = (self.inputs.amin(0) + self.inputs.amax(0)) / 2
        self.out_of_domain = None

    def step(self, x: torch.Tensor) -> torch.Tensor:
        self.cell = self.grid.locate(torch.as_tensor(x, dtype=torch.float64))
        idx = self.policy[self.cell.clamp(min=0)]
        self.out_of_domain = (self.cell < 0) | (idx < 0)
        u = self.inputs[idx.clamp(min=0)]
        return torch.where(self.out_of_domain[:, None], self.fallback_input, u)

    def observe(self, x_next: torch.Tensor) -> None:
        self.cell = self.grid.locate(torch.as_tensor(x_next, dtype=torch.float64))

    def save_run(self, folder: Path) -> None:
        """``controller.npz``: the policy over the grid, the inputs and W."""
        self._save(folder, policy=self.policy.numpy(), inputs=self.inputs.numpy(),
                   win=self.win.numpy())


def recurrence_check(system, controller: RecurrenceController, result: RecurrenceResult,
                     regions: Mapping, spec: RecurrenceSpec, thetas: np.ndarray, *, horizon: int,
                     cells: int = 20, trajectories: int = 500, seed: int = 0,
                     inside=None) -> dict:
    """The Monte Carlo check of a recurrence certificate: loops from uniform points of
    ``cells`` cells of W per θ, H steps of the true plant. The certificate claims that every
    loop stays in W (so in a) at every step: one loop that leaves refutes it (a violation of
    that (cell, θ) check, no statistics needed). Also reported, not checked (a finite run
    cannot refute "infinitely often"): the share of loops that visit b in the second half.
    """
    from .refinement import run_loops

    grid, win = controller.grid, result.win
    rng = np.random.default_rng(seed)
    members = np.nonzero(win.numpy())[0]
    inside = [True] * len(thetas) if inside is None else list(inside)
    if len(members) == 0:
        return {"checks": 0, "violations": 0, "worst_margin": None, "per_theta": [],
                "note": "W is empty: nothing is claimed"}
    chosen = rng.choice(members, size=min(cells, len(members)), replace=False)
    centres = grid.centres().numpy()[chosen]
    recur_region = spec.recur
    per_theta = []
    for i, th in enumerate(np.atleast_2d(thetas)):
        x0 = centres[:, None, :] + rng.uniform(-0.5, 0.5, (len(chosen), trajectories,
                                                          grid.dim)) * grid.width
        tr = run_loops(system, controller, torch.as_tensor(x0.reshape(-1, grid.dim)),
                       torch.as_tensor(th), horizon, seed=seed + 7919 * i)
        xs = tr.x  # [H + 1, T, n]
        located = grid.locate(xs)
        stays = ((located >= 0) & win[located.clamp(min=0)]).all(0)  # [T]
        y = xs @ torch.as_tensor(np.asarray(system.C), dtype=torch.float64).T
        late = y[horizon // 2:]
        visits = _holds(recur_region, late, regions).any(0)
        stays = stays.reshape(len(chosen), trajectories)
        bad = int((~stays.all(1)).sum()) if inside[i] else 0
        per_theta.append({"theta": np.asarray(th).tolist(), "inside": bool(inside[i]),
                          "violations": bad, "left_W": int((~stays).sum()),
                          "visit_share_second_half": float(visits.double().mean())})
    counted = [p for p in per_theta if p["inside"]]
    return {"checks": len(counted) * len(chosen), "planned_checks": len(counted) * len(chosen),
            "interrupted": False, "violations": int(sum(p["violations"] for p in counted)),
            "worst_margin": None, "alpha": 0.0, "horizon": horizon,
            "trajectories": trajectories, "cells": [int(c) for c in chosen],
            "per_theta": per_theta,
            "claim": "every loop from W stays in W (so in a) for H steps; visits to b reported"}


def _holds(f, y: torch.Tensor, regions: Mapping) -> torch.Tensor:
    """Whether the propositional ``f`` holds at outputs y [..., p] (regions closed)."""
    return _evaluate(f, lambda name: regions[name].contains(y), y.shape[:-1])

