"""Certificates for one uncertainty set Θ, behind one interface.

A certificate names the Θ it holds for (``plant.theta_set``) and gives the controller it
certifies and the H-step bound of that controller, which the Monte Carlo check
(:mod:`ssr_torch.validate`) compares with closed loops of ``plant`` at θ drawn from that same
Θ. A sweep over Θ (``sweep.theta_radii``, several confidence levels of a learned Θ̂) is one
certificate per set: each is checked against its own Θ (README: soundness table).

* :class:`SsrCertificate`: entry ``batch`` of a (batched) SSR abstraction (DESIGN §3–§6);
* :class:`ImdpCertificate`: an interval-MDP synthesis (DESIGN §10);
* :class:`BestCertificate`: two certificates of the same Θ and grid; from each initial cell
  the one whose bound is higher runs the whole loop (DESIGN §10, last line).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any, Mapping, Optional

import numpy as np
import torch

from .imdp import ImdpSynthesis, imdp_value_iteration
from .refinement import BestOfController, Controller
from .synthesis import ValueIterationResult, robust_value_iteration

__all__ = ["SsrCertificate", "ImdpCertificate", "BestCertificate", "same_set"]


def same_set(a, b) -> bool:
    """Whether two :class:`ssr_torch.systems.ParameterSet` are the same set (exactly)."""
    if a.kind != b.kind or not (np.array_equal(a.lo, b.lo) and np.array_equal(a.hi, b.hi)):
        return False
    if a.kind == "ellipsoid":
        return (np.array_equal(a.center, b.center) and np.array_equal(a.shape, b.shape)
                and a.radius2 == b.radius2)
    return np.array_equal(np.unique(a.vertices, axis=0), np.unique(b.vertices, axis=0))


@dataclass(frozen=True)
class SsrCertificate:
    """Entry ``batch`` of an SSR abstraction (one Θ of ``abstraction.theta_sets``).

    Attributes:
        abstraction: the :class:`ssr_torch.pipeline.Abstraction`.
        solution: its value iteration (None: only :meth:`horizon_bound` is available).
        batch: which uncertainty set.
        plant: the plant M(θ) in its own coordinates (a full Σ whitens only the
            abstraction's); its Θ is replaced by ``abstraction.theta_sets[batch]``.
    """

    abstraction: Any
    solution: Optional[ValueIterationResult] = None
    batch: int = 0
    plant: Any = None

    def __post_init__(self) -> None:
        plant = self.abstraction.system if self.plant is None else self.plant
        sets = self.abstraction.theta_sets
        if sets:
            plant = dataclasses.replace(plant, theta_set=sets[self.batch])
        object.__setattr__(self, "plant", plant)

    def controller(self, formula: str, regions: Mapping) -> Controller:
        return Controller.from_abstraction(self.abstraction, self.solution, formula, regions,
                                           batch=self.batch)

    def horizon_bound(self, controller: Controller, H: int) -> np.ndarray:
        """[N] the H-step robust value of the controller's own stationary policy."""
        ab = self.abstraction
        delta = ab.delta[self.batch:self.batch + 1] if ab.delta.shape[0] > 1 else ab.delta[:1]
        sol = robust_value_iteration(ab.kernel, ab.successors, torch.tensor(ab.dfa.accepting),
                                     delta, initial=ab.dfa.initial, sink=ab.dfa.sink, tol=0.0,
                                     max_iter=H, progress=False, policy=controller.policy[None])
        return sol.satisfaction[0].cpu().double().numpy()


@dataclass(frozen=True)
class ImdpCertificate:
    """An interval-MDP synthesis.

    Attributes:
        synthesis: the :class:`ssr_torch.imdp.ImdpSynthesis`
            (:func:`ssr_torch.imdp.synthesize_imdp`); its Θ is ``synthesis.system.theta_set``.
    """

    synthesis: ImdpSynthesis

    @property
    def plant(self):
        return self.synthesis.system

    def controller(self, formula: str, regions: Mapping) -> Controller:
        return Controller.from_imdp(self.synthesis, formula, regions)

    def horizon_bound(self, controller: Controller, H: int) -> np.ndarray:
        """[N] the H-step robust value of the controller's policy, with the certificate's own
        backup, the levels its iteration ended with and its initial letters."""
        s, dfa = self.synthesis, self.synthesis.dfa
        sol = imdp_value_iteration(s.kernel, s.successors, dfa.accepting, initial=dfa.initial,
                                   sink=dfa.sink, tol=0.0, max_iter=H, progress=False,
                                   policy=controller.policy[None], method=s.method,
                                   levels=s.levels, initial_successors=s.initial_successors)
        return sol.satisfaction[0].cpu().double().numpy()


@dataclass(frozen=True)
class BestCertificate:
    """Two certificates for the same Θ and grid; from each initial cell the one whose bound is
    higher runs the whole loop.

    Attributes:
        first, second: the two certificates (SSR and IMDP in ``abstraction.method=best``).
        use_second: [N] bool per initial cell: the second one's bound is higher there.
    """

    first: Any
    second: Any
    use_second: np.ndarray

    def __post_init__(self) -> None:
        if not same_set(self.first.plant.theta_set, self.second.plant.theta_set):
            raise ValueError("BestCertificate: the two certificates name different Θ")

    @property
    def plant(self):
        return self.first.plant

    def controller(self, formula: str, regions: Mapping) -> BestOfController:
        return BestOfController(self.first.controller(formula, regions),
                                self.second.controller(formula, regions),
                                torch.as_tensor(np.asarray(self.use_second).reshape(-1)))

    def horizon_bound(self, controller: BestOfController, H: int) -> np.ndarray:
        first = self.first.horizon_bound(controller.first, H)
        second = self.second.horizon_bound(controller.second, H)
        return np.where(controller.use_second.numpy(), second, first)
