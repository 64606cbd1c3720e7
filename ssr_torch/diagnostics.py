"""Telling the user why a bound is low: degenerate labels, an all-zero map, and the limits.

Nothing here is a certificate. :func:`label_warnings` runs before the value iteration and names
every region that the ε-labels make unreachable; :func:`zero_map_warning` explains a map that is
zero everywhere; :func:`limits` solves the same abstraction twice more, once with δ = 0 and once
with ε = 0 (exact labels at the cell centres), so a user sees whether the per-step δ or the
ε-shrinkage of the regions costs more. Both limits overstate the certificate and are labelled so.
"""

from __future__ import annotations

import dataclasses
from typing import List, Optional

import numpy as np
import torch

from .spec import MUST, NONE, Box, Prop, ap_status, letter_masks, successor_masks
from .synthesis import robust_value_iteration

__all__ = ["positive_atoms", "output_box", "label_warnings", "zero_map_warning",
           "first_letter_warning", "limits"]

_KNOBS = ("a finer grid (grid.cells), a smaller abstraction.eps2, or "
          "abstraction.interface=feedback")
#: the same for a reduced-order run (DESIGN §13): its grid's interface is direct, and its ε has
#: the relation's ε_r (the feedback interface and the interval MDP are refused there)
_REDUCED_KNOBS = ("a finer grid (grid.cells), a smaller abstraction.eps2, or a smaller ε_r "
                  "(abstraction.reduce_weight, abstraction.reduce_to)")


def positive_atoms(formula) -> set:
    """Names of the atomic propositions that occur un-negated in a (negation normal) formula."""
    if isinstance(formula, Prop):
        return {formula.name}
    out: set = set()
    if dataclasses.is_dataclass(formula):
        for f in dataclasses.fields(formula):
            child = getattr(formula, f.name)
            for c in child if isinstance(child, tuple) else (child,):
                if dataclasses.is_dataclass(c):
                    out |= positive_atoms(c)
    return out


def _shrunk(region, eps: float) -> str:
    if isinstance(region, Box):
        lo, hi = np.asarray(region.lo, dtype=float), np.asarray(region.hi, dtype=float)
        if np.any(hi - lo <= 2 * eps):
            widths = ", ".join(f"{w:.4g}" for w in hi - lo)
            return f"widths {widths} against 2ε = {2 * eps:.4g}: shrunk by ε it is empty"
        sides = " × ".join(f"[{a:.4g}, {b:.4g}]" for a, b in zip(lo + eps, hi - eps))
        return f"shrunk by ε it is {sides}, which holds no cell centre of the grid"
    return "no ε-ball around a cell centre fits inside it"


def output_box(C, grid) -> tuple:
    """(lo, hi) [p] bounding y = C x over the grid's box (interval arithmetic), the part of the
    output space that a region must meet to be labelled anywhere."""
    C = np.asarray(C, dtype=float)
    lo, hi = np.asarray(grid.lo, dtype=float), np.asarray(grid.hi, dtype=float)
    pos, neg = np.clip(C, 0, None), np.clip(C, None, 0)
    return pos @ lo + neg @ hi, pos @ hi + neg @ lo


def _outside_message(a: str, away: str) -> str:
    return (f"region {a!r} lies entirely outside the grid ({away}), so the bound is 0 wherever "
            f"{a} must hold; widen the grid (grid.lo, grid.hi) or move the region "
            f"(spec.regions.{a})")


def outside_warnings(formula, regions, C, grid) -> List[str]:
    """:func:`label_warnings`' first kind for the certificates without ε-labels (the interval
    MDP): each box region of an atom that must hold somewhere (``formula`` parsed) and that
    lies entirely outside the outputs y = C x of the ``grid``."""
    domain = output_box(C, grid)
    return [_outside_message(a, away) for a in sorted(positive_atoms(formula))
            if a in regions and (away := _outside(regions[a], domain)) is not None]


def _outside(region, domain) -> Optional[str]:
    """Where a box region misses the output box ``domain`` entirely, the axis and the two
    ranges; None if it meets it (or is not a box)."""
    if domain is None or not isinstance(region, Box):
        return None
    lo, hi = np.asarray(region.lo, dtype=float), np.asarray(region.hi, dtype=float)
    for a, (l, h, dl, dh) in enumerate(zip(lo, hi, *domain)):
        if h < dl or l > dh:
            return (f"axis {a}: the region spans [{l:.4g}, {h:.4g}], the grid's outputs "
                    f"[{dl:.4g}, {dh:.4g}]")
    return None


def label_warnings(formula, status: torch.Tensor, aps, regions, eps: float,
                   domain: Optional[tuple] = None, reduced: bool = False) -> List[str]:
    """Warnings for regions the ε-labels make useless (DESIGN §5), before the value iteration.

    Args:
        formula: the parsed specification (to know which atoms must hold somewhere).
        status: [k, N] int8 AP status per cell (:func:`ssr_torch.spec.ap_status`).
        aps: the k atom names in status order.
        regions: name → region.
        eps: the ε of the labels.
        domain: (lo, hi), the outputs the grid can produce (:func:`output_box`); a box region
            that misses them entirely is named as such (no finer grid or smaller ε helps).
        reduced: a reduced-order run (DESIGN §13): the knobs suggested are those it takes.
    Returns:
        one message per degenerate region: an atom that occurs un-negated but holds for certain
        in no cell (its region is swallowed by ε, has zero width or lies outside the grid), or an
        atom whose region covers every cell's ε-ball so that its negation never holds.
    """
    msgs = []
    positive = positive_atoms(formula)
    for i, a in enumerate(aps):
        row = status[i]
        away = _outside(regions[a], domain)
        if a in positive and away is not None:
            msgs.append(_outside_message(a, away))
        elif a in positive and not bool((row == MUST).any()):
            msgs.append(f"region {a!r}: no grid cell lies inside it with margin ε = {eps:.4g} "
                        f"({_shrunk(regions[a], eps)}), so the bound is 0 wherever {a} must "
                        f"hold; try {_REDUCED_KNOBS if reduced else _KNOBS}")
        if a not in positive and not bool((row == NONE).any()):
            msgs.append(f"region {a!r}: every grid cell lies within ε = {eps:.4g} of it, so "
                        f"!{a} holds for certain nowhere; try "
                        f"{_REDUCED_KNOBS if reduced else _KNOBS}")
    return msgs


def zero_map_warning(satisfaction_max: float, abstraction=None,
                     reduced: bool = False) -> Optional[str]:
    """A message when the certified map is zero everywhere, with the likely cause: for an SSR
    ``abstraction`` its ε and δ; without one (an interval MDP, or both) the grid and inputs.
    ``reduced``: a reduced-order run (DESIGN §13), whose knobs differ."""
    if satisfaction_max > 0:
        return None
    if abstraction is None:
        return ("the certified satisfaction map is 0 everywhere; try a finer grid (grid.cells) "
                "or more inputs (grid.inputs_per_axis)")
    dmin = float(abstraction.delta.min())
    why = (f"δ ≥ {dmin:.3g} per step everywhere" if dmin >= 0.5 else
           f"no cell reaches acceptance with ε = {abstraction.eps:.4g} and δ ≥ {dmin:.3g}")
    return (f"the certified satisfaction map is 0 everywhere ({why}); try "
            f"{_zero_knobs(abstraction, reduced)}")


def first_letter_warning(satisfaction: np.ndarray, decided: np.ndarray) -> Optional[str]:
    """A message when the certified map is positive only on cells whose first letter already
    satisfies the specification (``decided`` [N] bool: every DFA state the cell's label can
    lead to from q0 is accepting), though some cell is not decided so: no transition then earned
    any value, which is a degenerate abstraction rather than a property of the plant (the
    interval MDP under a bounded noise whose cells' successor means spread wider than the noise,
    so that no successor has a positive lower bound). ``satisfaction`` [N]."""
    satisfaction, decided = np.asarray(satisfaction).reshape(-1), np.asarray(decided, bool)
    if decided.all() or satisfaction[~decided].max(initial=0.0) > 0:
        return None
    return (f"the certified satisfaction map is positive only on the {int(decided.sum())} "
            "cells whose first letter satisfies the specification: no transition from the "
            f"other {int((~decided).sum())} cells earned a positive bound (each successor's "
            "lower probability is 0; with a bounded noise, a cell whose one-step means spread "
            "wider than the noise's support has none); try a finer grid (grid.cells) or more "
            "inputs (grid.inputs_per_axis)")


def _zero_knobs(abstraction, reduced: bool = False) -> str:
    """The knobs that can still help an all-zero SSR map: never a smaller ε2 where it already
    sits at the grid's rounding error (such an ε2 is refused), nor the feedback interface where
    it is in use; always the interval-MDP certificate, which needs neither ε nor δ. A
    reduced-order run takes neither of the last two: its relation's knobs instead."""
    st = abstraction.stage2
    knobs = ["a finer grid (grid.cells)"]
    at_floor = st.rho <= (st.r + st.r_s) * (1.0 + 1e-6)
    if not at_floor:
        knobs.append("a smaller abstraction.eps2")
    elif st.r_s > 0:
        knobs.append("a finer solver.snap")
    if reduced:
        knobs.append("a smaller ε_r or δ_r (abstraction.reduce_weight, reduce_delta, reduce_to)")
    else:
        if st.K is None and abstraction.feedback_gains is None:
            knobs.append("abstraction.interface=feedback")
        knobs.append("the interval-MDP certificate (certificate=imdp or best)")
    floor = (f" (ε2 = {st.eps2:.4g} is already this grid's rounding error)" if at_floor
             else "")
    return ", ".join(knobs[:-1]) + " or " + knobs[-1] + floor


def limits(abstraction, solver, formula_aps, regions, max_iter: Optional[int] = None,
           certified=None) -> dict:
    """Mean bound of the first uncertainty set with δ = 0 and with ε = 0: limits, not certificates.

    Args:
        abstraction: a built :class:`ssr_torch.pipeline.Abstraction`.
        solver: its :class:`ssr_torch.pipeline.SolverOptions` (tol, max_iter, memory budget).
        formula_aps: the atom names in letter order (``abstraction.dfa.aps``).
        regions: name → region.
        max_iter: the most sweeps per limit (default ``solver.max_iter``): without δ the
            iteration converges far slower than the certificate's, so the app caps it; a capped
            limit is reported with ``converged: false`` (its mean is then itself a lower value).
        certified: the certificate's own converged :class:`ssr_torch.synthesis.Solution`, if
            at hand: a limit whose change is void (δ already 0 everywhere, or ε = 0) is then
            that solution's mean instead of the same solve again.
    Returns:
        ``{"mean_delta0": …, "mean_eps0": …, "converged_delta0": …, "converged_eps0": …,
        "note": …}``: the mean of S over the grid when δ is dropped (labels still ε-shrunk)
        and when ε is dropped (δ kept), each an upper estimate of what removing that cost
        alone could give.
    """
    dfa = abstraction.dfa
    grid = abstraction.grid
    accepting = torch.tensor(dfa.accepting)

    def mean(successors, delta):
        sol = robust_value_iteration(abstraction.kernel, successors, accepting, delta,
                                     initial=dfa.initial, sink=dfa.sink, tol=solver.tol,
                                     max_iter=int(max_iter or solver.max_iter),
                                     memory_budget=solver.budget_bytes, progress=False)
        return float(sol.satisfaction[0].double().mean()), sol.converged

    delta = abstraction.delta[:1]
    same = None
    if certified is not None and certified.converged:
        same = (float(certified.satisfaction[0].double().mean()), True)
    if same and not bool(delta.any()):
        d0, c_d0 = same  # δ is 0 already: the δ = 0 limit is the certificate
    else:
        d0, c_d0 = mean(abstraction.successors, torch.zeros_like(delta))
    if same and abstraction.eps == 0:
        e0, c_e0 = same
    else:
        centres = grid.centres(dtype=torch.float64, device=abstraction.successors.device)
        status0 = ap_status(abstraction.system.output(centres), 0.0, regions, formula_aps)
        succ0 = successor_masks(dfa, letter_masks(status0)).to(abstraction.successors.device)
        e0, c_e0 = mean(succ0, delta)
    return {"mean_delta0": d0, "mean_eps0": e0, "converged_delta0": c_d0,
            "converged_eps0": c_e0,
            "note": "limits, not certificates: the mean bound if δ (resp. ε) were 0"}
