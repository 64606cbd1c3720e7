"""What a user asks to certify, once, for every certificate (DESIGN §1).

A :class:`Problem` holds the system M(θ) with its uncertainty set (or several sets solved
together), the grid of the state space, the specification over named regions and the abstract
inputs. :func:`ssr_torch.synthesize` takes one with a certificate method (``SSR``, ``IMDP`` or
``Best``); ``ssr_torch.app`` builds one from a composed configuration
(:func:`ssr_torch.app.builders.problem_from_config`).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any, Mapping, Optional, Sequence

from .errors import InputError
from .grid import Grid
from .validation import expect

__all__ = ["Problem"]


@dataclass(frozen=True)
class Problem:
    """A certification problem: the same for the SSR, the interval-MDP and the best-of
    certificate.

    Attributes:
        system: the plant, a :class:`ssr_torch.LinearParametricSystem` or
            :class:`ssr_torch.NonlinearParametricSystem`; its ``theta_set`` is Θ unless
            ``theta_sets`` is given.
        grid: the :class:`ssr_torch.Grid` of the state space (mass that leaves it fails).
        formula: the co-safe LTL specification (bounded operators included, DESIGN §5, §9).
        regions: atom name → :class:`ssr_torch.Box` or :class:`ssr_torch.Polytope` in the
            output space y = C x (:func:`ssr_torch.make_regions`).
        inputs_per_axis: levels of the finite input set Ũ per input axis (one, or one per axis).
        theta_sets: several uncertainty sets certified together (a sweep over Θ radii, the
            confidence levels of a learned Θ̂), one certificate each; None: ``system.theta_set``.
        provenance: per set, where Θ came from (:func:`ssr_torch.learn.confidence_record`), or
            None; it goes into each certificate's ``summary()``.
        name: the label of the system in results (default: the system's own name).
        reduction: a :class:`ssr_torch.reduction.ReducedOrder` (DESIGN §13): then ``system``
            is its reduced model, the one that is gridded, and :meth:`plant` the
            n-dimensional plant the certificate holds for (SSR only).
    """

    system: Any
    grid: Grid
    formula: str
    regions: Mapping
    inputs_per_axis: Any = 3
    theta_sets: Optional[Sequence] = None
    provenance: Optional[Sequence] = None
    name: Optional[str] = None
    reduction: Optional[Any] = None

    def __post_init__(self) -> None:
        # the routes check the rest (grid axes, a region per atom) with the config's field names
        from .reduction import ReducedOrder
        from .spec.regions import Box, Polytope, make_regions
        from .systems import LinearDynamics, NonlinearParametricSystem, ParameterSet

        expect("system", self.system, (LinearDynamics, NonlinearParametricSystem),
               "an ssr_torch.LinearParametricSystem or NonlinearParametricSystem")
        expect("grid", self.grid, Grid)
        if not isinstance(self.formula, str):
            raise InputError("spec.formula", f"must be text, got {type(self.formula).__name__}")
        if not isinstance(self.regions, Mapping):
            raise InputError("spec.regions", f"must be a mapping name → region, got "
                             f"{type(self.regions).__name__}")
        if not all(isinstance(r, (Box, Polytope)) for r in self.regions.values()):
            # {lo, hi} or {H, b} as the config writes them: made into regions here (make_regions
            # keeps region objects and refuses anything else, naming the region)
            object.__setattr__(self, "regions", make_regions(self.regions,
                                                             self.system.output_dim))
        if self.theta_sets is not None:
            if isinstance(self.theta_sets, (ParameterSet, str)) or \
                    not isinstance(self.theta_sets, Iterable):
                raise InputError("theta_sets", f"must be a list of ssr_torch.ParameterSet (or "
                                 f"None: the system's Θ), got {type(self.theta_sets).__name__}")
            object.__setattr__(self, "theta_sets", tuple(self.theta_sets))
            if not self.theta_sets:
                raise InputError("theta_sets", "is empty (None: the system's Θ)")
            for i, ts in enumerate(self.theta_sets):
                expect(f"theta_sets[{i}]", ts, ParameterSet)
        if self.provenance is not None:
            if isinstance(self.provenance, (str, Mapping)) or not hasattr(self.provenance,
                                                                          "__len__"):
                raise InputError("provenance", f"must be a list of records, one per "
                                 f"uncertainty set, or None, got "
                                 f"{type(self.provenance).__name__}")
            if len(self.provenance) != len(self.sets):
                raise InputError("provenance", f"has {len(self.provenance)} records for "
                                 f"{len(self.sets)} uncertainty sets")
        if self.reduction is not None:
            expect("reduction", self.reduction, ReducedOrder)
        if self.name is None:
            src = self.system if self.reduction is None else self.reduction.plant
            object.__setattr__(self, "name", getattr(src, "name", None) or "system")
        if self.reduction is not None:
            if self.theta_sets is not None:
                raise InputError("theta_sets", "a reduced-order problem certifies one Θ (its "
                                 "relation's ε depends on Θ)")
            if self.system is not self.reduction.reduced:
                # the relation's ε_r, δ_r and budget hold for that model (its Θ, Û) only
                raise InputError("system", "with a reduction, the system must be "
                                 "reduction.reduced itself (the model the relation was built "
                                 "for: its Θ, input box and noise)")

    @property
    def sets(self) -> tuple:
        """The uncertainty sets certified, one certificate each."""
        return tuple(self.theta_sets) if self.theta_sets is not None else (self.system.theta_set,)

    def plant(self, b: int = 0):
        """The system with Θ = ``sets[b]``: what the b-th certificate holds for, and what its
        Monte Carlo check simulates."""
        sets = self.sets
        if self.reduction is not None:
            return self.reduction.plant
        if self.theta_sets is None:
            return self.system
        return dataclasses.replace(self.system, theta_set=sets[b])
