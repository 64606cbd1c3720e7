"""Certificates as peers: one protocol for every certificate (DESIGN §10); the methods that
compute them and the entry point are :mod:`ssr_torch.methods`.

    synthesize(problem, SSR(...) | IMDP(...) | Best(...))  →  Synthesis: one certificate per Θ

Each certificate names the Θ it holds for (``plant.theta_set``) and gives its satisfaction map
(a lower bound for every point of a cell and every θ ∈ Θ), the controller it certifies, the
H-step bound of that controller (what the Monte Carlo check, :mod:`ssr_torch.app.validate`, compares
with closed loops of ``plant`` at θ drawn from that same Θ), its ``result.json`` fields and
``arrays.npz`` arrays. The runner, ``ssr-validate`` and the experiments use only this protocol
(:class:`Certificate`). A sweep over Θ (several radii, the confidence levels of a learned Θ̂) is
one certificate per set, each checked against its own Θ.

* :class:`SSR` → :class:`SsrCertificate`: sub-simulation relations, the paper (DESIGN §3–§6);
* :class:`IMDP` → :class:`ImdpCertificate`: an interval MDP (DESIGN §10);
* :class:`Best` → :class:`BestCertificate`: both for the same Θ and grid; from each initial cell
  the one whose bound is higher runs the whole loop (DESIGN §10, last line);
* :class:`Recurrence` → :class:`RecurrenceCertificate`: G a ∧ G F b under a bounded noise,
  almost surely (DESIGN §14);
* :class:`OpenLoop` → :class:`OpenLoopCertificate`: timed atoms of a linear Gaussian plant, an
  input sequence per initial cell, Boole's bound (DESIGN §15).
"""

from __future__ import annotations

import dataclasses
import logging
from dataclasses import dataclass, field
from typing import Any, ClassVar, Dict, Mapping, Optional, Protocol, runtime_checkable

import numpy as np
import torch

from . import __version__
from .errors import InputError
from .imdp import ImdpSynthesis, imdp_value_iteration
from .options import SsrOptions, SolverOptions
from .problem import Problem
from .refinement import BestOfController, Controller
from .synthesis import ValueIterationResult, robust_value_iteration

__all__ = ["Certificate", "SsrCertificate", "ImdpCertificate", "BestCertificate",
           "RecurrenceCertificate", "OpenLoopCertificate", "same_set", "memory_fields"]

log = logging.getLogger("ssr_torch")


def same_set(a, b) -> bool:
    """Whether two :class:`ssr_torch.systems.ParameterSet` are the same set (exactly)."""
    if a.kind != b.kind or not (np.array_equal(a.lo, b.lo) and np.array_equal(a.hi, b.hi)):
        return False
    if a.kind == "ellipsoid":
        return (np.array_equal(a.center, b.center) and np.array_equal(a.shape, b.shape)
                and a.radius2 == b.radius2)
    return np.array_equal(np.unique(a.vertices, axis=0), np.unique(b.vertices, axis=0))


def memory_fields(plan, estimate, peaks) -> dict:
    """result.json's ``memory``: the iteration's plan, the run's estimate (DESIGN §6, the run's
    own arrays) and the measured peak resident bytes per stage: the process's peak so far at
    each stage's end, interpreter and libraries included (jobs of an in-process multirun
    inherit the peaks of the jobs before them)."""
    out = plan.as_dict() if plan is not None else {}
    out["run_estimate_bytes"] = estimate
    out["peak_resident_bytes"] = max(peaks.values()) if peaks else None
    out["peak_resident_by_stage"] = dict(peaks or {})
    return out


@runtime_checkable
class Certificate(Protocol):
    """What every certificate gives (SSR, IMDP, best of both), for one Θ.

    Attributes:
        method: ``ssr``, ``imdp`` or ``best``.
        problem: the :class:`ssr_torch.Problem` it certifies.
        plant: the system with the Θ this certificate holds for.
        solution: its value iteration (best: the SSR one); ``residuals`` per sweep.
    """

    method: ClassVar[str]
    problem: Problem

    @property
    def plant(self) -> Any: ...

    @property
    def solution(self) -> ValueIterationResult: ...

    @property
    def grid(self) -> Any:
        """The grid of its maps (an SSR abstraction with a full Σ: over z = T x)."""

    @property
    def to_grid(self) -> Optional[np.ndarray]:
        """[n, n] T with z = T x where its grid is over whitened coordinates, else None."""

    @property
    def satisfaction(self) -> np.ndarray:
        """[*grid.cells] float64: the certified lower bound per initial cell."""

    @property
    def interrupted(self) -> bool: ...

    def controller(self, formula: Optional[str] = None, regions=None) -> Controller:
        """The controller it certifies (one that does not depend on θ); the problem's formula
        and regions unless given."""

    def horizon_bound(self, controller, H: int) -> np.ndarray:
        """[N] the H-step robust value of ``controller``'s own stationary policy."""

    def summary(self) -> dict:
        """Its ``result.json`` fields."""

    def arrays(self) -> Dict[str, np.ndarray]:
        """Its ``arrays.npz`` arrays (``satisfaction``, ``value``, ``policy``, …)."""

    def maps(self) -> Dict[str, tuple]:
        """Diagnostic maps: recording path → (values [*cells], figure title or None)."""

    def title(self) -> str:
        """The satisfaction map's figure title."""

    def warnings(self) -> list:
        """Messages a user must see: an estimate called a bound, a map zero everywhere."""

    def limits(self, max_iter: int) -> Optional[dict]:
        """Why the bound is low (limits, not certificates), or None where not defined."""

    def headline(self) -> str:
        """What the run's final log line adds (best: both certificates' means), or ""."""


# --------------------------------------------------------------------------------------------
# The certificates: one Θ each, the protocol of Certificate
# --------------------------------------------------------------------------------------------

def _spec(problem: Optional[Problem], formula, regions) -> tuple:
    """(formula, regions): those given, else the problem's. Given ones must be the problem's
    (the controller runs the certificate's policy on the problem's automaton and letters:
    another formula or other regions would run it on a task it was not computed for, and a
    saved controller would be refused on loading)."""
    if problem is None:
        if formula is None or regions is None:
            raise InputError("formula", "a certificate without its problem needs the formula "
                             "and regions")
        return formula, regions
    if formula is not None and formula != problem.formula:
        from .spec import spec_dfa

        ours, theirs = spec_dfa(problem.formula, problem.regions), spec_dfa(formula,
                                                                           problem.regions)
        if ours.aps != theirs.aps or not torch.equal(ours.delta_tensor(),
                                                      theirs.delta_tensor()):
            raise InputError("formula", f"{formula!r} is not the problem's specification "
                             f"({problem.formula!r}): the controller is the certificate's, "
                             "for that one")
    if regions is not None and regions is not problem.regions:
        from .spec import make_regions, parse
        from .spec.formula import atoms

        if type(regions).__module__.startswith("omegaconf"):  # cfg.spec.regions
            from omegaconf import OmegaConf

            regions = OmegaConf.to_container(regions, resolve=True)
        if not isinstance(regions, Mapping):
            raise InputError("regions", f"must be a mapping name → region, got "
                             f"{type(regions).__name__}")
        given = make_regions(regions, problem.system.output_dim)
        # the atoms of the specification must have the problem's regions (others are unused)
        for a in sorted(atoms(parse(problem.formula))):
            if given.get(a) != problem.regions[a]:
                raise InputError(f"regions.{a}", "is not the problem's region "
                                 f"({'missing' if a not in given else 'another one'}): the "
                                 "controller is the certificate's, for the problem's regions")
    return problem.formula, problem.regions


def _unconverged(solution: Optional[ValueIterationResult], solver: SolverOptions) -> list:
    """[a warning] where the value iteration used all of ``solver.max_iter`` sweeps before its
    residual fell below ``solver.tol``; none where it converged, was stopped (the run reports
    that) or ran exactly max_iter sweeps as asked (tol = 0)."""
    if solution is None or solution.converged or solution.interrupted or not solver.tol > 0:
        return []
    return [f"not converged: the value iteration ended after {solution.iterations} sweeps "
            f"(solver.max_iter) at residual {solution.residual:.2e}, above solver.tol = "
            f"{solver.tol:g}; the map is a sound lower bound but may be well below the "
            "converged one (a larger solver.max_iter tightens it)"]


def _zero_map(zero: Optional[str], problem: Optional[Problem], C, grid) -> list:
    """The zero-map warning, or in its place the regions of atoms that must hold and lie
    entirely outside the grid (:func:`~ssr_torch.diagnostics.outside_warnings`: then no finer
    grid helps)."""
    if not zero:
        return []
    if problem is not None:
        from .diagnostics import outside_warnings
        from .spec import parse
        from .spec.formula import parse_ltl

        try:
            tree = parse(problem.formula)
        except InputError:  # G a ∧ G F b (recurrence) is not co-safe
            tree = parse_ltl(problem.formula)
        away = outside_warnings(tree, problem.regions, C, grid)
        if away:
            return away
    return [zero]


def _first_reason(*reasons: Optional[str]) -> Optional[str]:
    """The stop that matters most of several iterations': a signal (the user stopped the run),
    then the callback, then the time budget; None if none stopped early."""
    for r in ("signal", "callback", "time_budget"):
        if r in reasons:
            return r
    return None


def _not_certified(method: Optional[str]) -> str:
    """The one warning of an SSR result whose δ are estimates, naming why."""
    return (f"NOT CERTIFIED: δ1 and δ2 are {method} estimates, not bounds, because the model's f "
            "does not run on intervals (write it with ssr_torch.intervals operations, "
            "docs/getting-started.md#your-own-nonlinear-model); every number of this run is an estimate"
            if method == "sampled" else
            f"NOT CERTIFIED: δ1 is the {method} value at the cell centres "
            "(abstraction.delta1_mode=cell gives the bound); every number of this run is an "
            "estimate")


@dataclass(frozen=True)
class SsrCertificate:
    """Entry ``batch`` of an SSR abstraction (one Θ of ``abstraction.theta_sets``).

    Attributes:
        abstraction: the :class:`ssr_torch.pipeline.Abstraction`.
        solution: its value iteration (None: only :meth:`horizon_bound` is available).
        batch: which uncertainty set.
        problem: the problem it certifies (None: an abstraction built by hand, whose
            controller needs the formula and regions given).
        solver, options: the methods' options it was computed with.
        peaks: the peak resident bytes per stage.
    """

    abstraction: Any
    solution: Optional[ValueIterationResult] = None
    batch: int = 0
    problem: Optional[Problem] = None
    solver: SolverOptions = field(default_factory=SolverOptions)
    options: SsrOptions = field(default_factory=SsrOptions)
    peaks: Dict[str, int] = field(default_factory=dict)
    method: ClassVar[str] = "ssr"

    @property
    def plant(self):
        """The plant M(θ) in its own coordinates (a full Σ whitens only the abstraction's),
        with Θ = ``abstraction.theta_sets[batch]``; a reduced-order problem's n-dimensional
        plant (DESIGN §13)."""
        if self.problem is not None and self.problem.reduction is not None:
            return self.problem.plant()
        plant = self.abstraction.system if self.problem is None else self.problem.system
        sets = self.abstraction.theta_sets
        return dataclasses.replace(plant, theta_set=sets[self.batch]) if sets else plant

    @property
    def interrupted(self) -> bool:
        return bool(self.solution.interrupted)

    @property
    def grid(self):
        return self.abstraction.grid

    @property
    def to_grid(self) -> Optional[np.ndarray]:
        return self.abstraction.to_grid

    @property
    def satisfaction(self) -> np.ndarray:
        return self.solution.satisfaction[self.batch].cpu().double().numpy().reshape(
            self.abstraction.grid.cells)

    def controller(self, formula: Optional[str] = None, regions=None) -> Controller:
        formula, regions = _spec(self.problem, formula, regions)
        inner = Controller.from_abstraction(self.abstraction, self.solution, formula, regions,
                                            batch=self.batch)
        if self.problem is not None and self.problem.reduction is not None:
            from .reduction import ReducedController

            return ReducedController(inner, self.problem.reduction)
        return inner

    def horizon_bound(self, controller: Controller, H: int) -> np.ndarray:
        """[N] the H-step robust value of the controller's own stationary policy."""
        ab = self.abstraction
        delta = ab.delta[self.batch:self.batch + 1] if ab.delta.shape[0] > 1 else ab.delta[:1]
        sol = robust_value_iteration(ab.kernel, ab.successors, torch.tensor(ab.dfa.accepting),
                                     delta, initial=ab.dfa.initial, sink=ab.dfa.sink, tol=0.0,
                                     max_iter=H, progress=False, policy=controller.policy[None])
        return sol.satisfaction[0].cpu().double().numpy()

    def _deltas(self):
        """(δ1 map, δ2 map, certified, how δ1 was obtained) over the cells; LTI: constants."""
        ab, shape = self.abstraction, self.abstraction.grid.cells
        if ab.bounds is None:
            return (np.full(shape, float(ab.delta1[self.batch])), np.full(shape, ab.stage2.delta2),
                    True, "closed form (Thm 3)")
        cb = ab.bounds[self.batch]  # the worst input per cell, for the maps
        return (cb.delta1.amax(0).numpy().reshape(shape), cb.delta2.amax(0).numpy().reshape(shape),
                cb.certified, cb.method)

    def _delta(self) -> np.ndarray:
        ab = self.abstraction
        n_in, grid = len(ab.inputs), ab.grid
        return np.broadcast_to(ab.delta[self.batch].cpu().double().numpy(),
                               (n_in, grid.n_cells)).reshape(-1, *grid.cells)

    def summary(self) -> dict:
        ab, sol, b, st = self.abstraction, self.solution, self.batch, self.abstraction.stage2
        grid, solver, opts = ab.grid, self.solver, self.options
        sat = self.satisfaction
        d1, d2, certified, how = self._deltas()
        delta = self._delta()
        out = {
            "version": __version__,
            "system": self.problem.name,
            "formula": self.problem.formula,
            "method": "ssr",
            "certified": certified,
            "delta1": float(d1.max()),
            "delta1_mean": float(d1.mean()),
            "delta1_method": how,
            "delta1_certified": certified,
            "delta2_max": float(d2.max()),
            "delta2_mean": float(d2.mean()),
            "delta2_min": float(d2.min()),
            "delta2_certified": certified,
            "delta_max": float(delta.max()),
            "eps": ab.eps,
            "eps2": st.eps2,
            "rho": st.rho,
            "rounding_radius": st.r,
            "contraction": st.contraction,
            "grid_cells": list(grid.cells),
            "n_states": grid.n_cells,
            "n_inputs": len(ab.inputs),
            "dfa_states": ab.dfa.n_states,
            "iterations": sol.iterations,
            "residual": sol.residual,
            "converged": sol.converged,
            "interrupted": sol.interrupted,
            "stopped_by": sol.stopped_by,
            "memory": memory_fields(sol.memory, ab.estimate_bytes, self.peaks),
            "snap": solver.snap_order,
            "snap_radius": st.r_s,
            "interface": opts.interface,
            "design": opts.design if opts.interface == "feedback" else None,
            "relation_D": None if st.D is None else st.D.tolist(),
            "K": None if st.K is None else st.K.tolist(),
            "feedback_max": None if st.feedback is None else st.feedback.tolist(),
            "satisfaction_max": float(sat.max()),
            "satisfaction_mean": float(sat.mean()),
            "lost_mass_max": ab.kernel.lost_mass_max,
            "rounding_margin": ab.kernel.rounding_margin,
            "backend": solver.backend,
            "dtype": solver.dtype,
            "device": solver.device,
            "threads": torch.get_num_threads(),
        }
        if ab.provenance:
            out["theta_learned"] = ab.provenance[b]
        if self.problem is not None and self.problem.reduction is not None:
            red = self.problem.reduction  # ε and δ above include its ε_r, δ_r (Thm 2)
            out["reduction"] = red.record()
            out["eps_reduction"], out["delta_reduction"] = red.eps, red.delta
        if ab.to_grid is not None:  # a full Σ: the grid and the maps are over z = T x
            out["grid_coordinates"] = {"z = T x, T": ab.to_grid.tolist(),
                                       "lo": ab.grid.lo.tolist(), "hi": ab.grid.hi.tolist()}
        return out

    def arrays(self) -> Dict[str, np.ndarray]:
        sol, b, shape = self.solution, self.batch, self.abstraction.grid.cells
        d1, d2, _, _ = self._deltas()
        return dict(satisfaction=self.satisfaction,
                    value=sol.value[b].cpu().double().numpy().reshape(-1, *shape),
                    policy=sol.policy[b].cpu().numpy().reshape(-1, *shape),
                    delta=self._delta(), delta1=d1, delta2=d2)

    def maps(self) -> Dict[str, tuple]:
        """δ1 and δ2 over the cells; LTI δ are constants: recorded, no figure."""
        d1, d2, _, how = self._deltas()
        figure = self.abstraction.bounds is not None
        return {"delta/delta1": (d1, f"δ1 ({how})" if figure else None),
                "delta/delta2": (d2, f"δ2 at ε2 = {self.abstraction.stage2.eps2:g}"
                                 if figure else None)}

    def title(self) -> str:
        return (f"{self.problem.formula}:  ε = {self.abstraction.eps:.3f}, "
                f"max δ = {float(self._delta().max()):.4f}")

    def warnings(self) -> list:
        from .diagnostics import zero_map_warning

        _, _, certified, how = self._deltas()
        out = [] if certified else [_not_certified(how)]
        reduced = self.problem is not None and self.problem.reduction is not None
        zero = zero_map_warning(float(self.satisfaction.max()), self.abstraction, reduced)
        ab = self.abstraction
        return (out + _zero_map(zero, self.problem, ab.system.C, ab.grid)
                + _unconverged(self.solution, self.solver))

    def limits(self, max_iter: int) -> Optional[dict]:
        """The mean bound with δ = 0 and with ε = 0 (:func:`ssr_torch.diagnostics.limits`),
        logged; capped at ``max_iter`` sweeps."""
        from .diagnostics import limits

        ab = self.abstraction
        out = limits(ab, self.solver, ab.dfa.aps, self.problem.regions, max_iter=max_iter,
                     certified=self.solution)
        _, _, certified, _ = self._deltas()
        log.info("why the bound is low (limits, not certificates): mean %.4f %s, "
                 "%.4f with δ = 0, %.4f with ε = 0", float(self.satisfaction.mean()),
                 "certified" if certified else "(NOT certified)", out["mean_delta0"],
                 out["mean_eps0"])
        return out

    def headline(self) -> str:
        return ""


@dataclass(frozen=True)
class ImdpCertificate:
    """An interval-MDP synthesis for one Θ (``synthesis.system.theta_set``).

    Attributes:
        synthesis: the :class:`ssr_torch.imdp.ImdpSynthesis`.
        batch: which uncertainty set of the problem.
        problem: the problem it certifies (None: a synthesis made by hand, whose controller
            needs the formula and regions given).
        solver: the options it was computed with.
    """

    synthesis: ImdpSynthesis
    batch: int = 0
    problem: Optional[Problem] = None
    solver: SolverOptions = field(default_factory=SolverOptions)
    method: ClassVar[str] = "imdp"

    @property
    def plant(self):
        """The plant in its own coordinates x (a full Σ whitens only the interval MDP's)."""
        s = self.synthesis
        return s.system if s.plant is None else s.plant

    @property
    def solution(self) -> ValueIterationResult:
        return self.synthesis.solution

    @property
    def interrupted(self) -> bool:
        return bool(self.synthesis.solution.interrupted)

    @property
    def grid(self):
        return self.synthesis.grid

    @property
    def to_grid(self) -> Optional[np.ndarray]:
        return self.synthesis.to_grid

    @property
    def satisfaction(self) -> np.ndarray:
        return self.synthesis.satisfaction_map

    def controller(self, formula: Optional[str] = None, regions=None) -> Controller:
        formula, regions = _spec(self.problem, formula, regions)
        return Controller.from_imdp(self.synthesis, formula, regions)

    def horizon_bound(self, controller: Controller, H: int) -> np.ndarray:
        """[N] the H-step robust value of the controller's policy, with the certificate's own
        backup, the levels its iteration ended with and its initial letters."""
        s, dfa = self.synthesis, self.synthesis.dfa
        sol = imdp_value_iteration(s.kernel, s.successors, dfa.accepting, initial=dfa.initial,
                                   sink=dfa.sink, tol=0.0, max_iter=H, progress=False,
                                   policy=controller.policy[None], backup=s.backup,
                                   levels=s.levels, initial_successors=s.initial_successors)
        return sol.satisfaction[0].cpu().double().numpy()

    def fields(self) -> dict:
        """result.json fields of its own knobs (``imdp`` and ``best`` runs)."""
        s = self.synthesis
        return {"imdp_backup": s.backup, "imdp_levels": s.solution.levels,
                "imdp_mean_quantum": list(s.kernel.mean_quantum),
                "imdp_axis_orders": s.kernel.axis_orders,
                "imdp_window": [int(w) for w in s.kernel.window],
                "imdp_jumps": s.solution.jumps}

    def summary(self) -> dict:
        s, sol = self.synthesis, self.synthesis.solution
        grid, sat = s.grid, self.satisfaction
        out = {"version": __version__, "system": self.problem.name,
               "formula": self.problem.formula, "method": "imdp", **self.fields(),
               "certified": True, "delta_max": 0.0, "eps": 0.0, "grid_cells": list(grid.cells),
               "n_states": grid.n_cells, "n_inputs": len(s.inputs),
               "dfa_states": s.dfa.n_states, "iterations": sol.iterations,
               "residual": sol.residual, "converged": sol.converged,
               "interrupted": sol.interrupted, "stopped_by": sol.stopped_by,
               "rounding_margin": s.kernel.margin(s.backup),
               "memory": memory_fields(None, s.estimate_bytes, s.peaks),
               "satisfaction_max": float(sat.max()), "satisfaction_mean": float(sat.mean()),
               "dtype": self.solver.dtype, "device": self.solver.device,
               "threads": torch.get_num_threads()}
        if self.problem.provenance:
            out["theta_learned"] = self.problem.provenance[self.batch]
        if s.to_grid is not None:  # a full Σ: the grid and the maps are over z = T x
            out["grid_coordinates"] = {"z = T x, T": s.to_grid.tolist(),
                                       "lo": grid.lo.tolist(), "hi": grid.hi.tolist()}
        return out

    def arrays(self) -> Dict[str, np.ndarray]:
        sol, shape = self.synthesis.solution, self.synthesis.grid.cells
        return dict(satisfaction=self.satisfaction,
                    value=sol.value[0].cpu().double().numpy().reshape(-1, *shape),
                    policy=sol.policy[0].cpu().numpy().reshape(-1, *shape))

    def maps(self) -> Dict[str, tuple]:
        return {}

    def title(self) -> str:
        return f"{self.problem.formula}:  interval MDP"

    def warnings(self) -> list:
        from .diagnostics import first_letter_warning, zero_map_warning

        late = _unconverged(self.solution, self.solver)
        s = self.synthesis
        zero = zero_map_warning(float(self.satisfaction.max()))
        if zero:
            return _zero_map(zero, self.problem, s.system.C, s.grid) + late
        first = (s.initial_successors if s.initial_successors is not None
                 else s.successors[s.dfa.initial])  # [Q, N] τ̄(q0, ·)
        acc = s.dfa.accepting_tensor(first.device)
        decided = (~first.bool() | acc[:, None]).all(0).cpu().numpy()  # [N]
        msg = first_letter_warning(self.satisfaction.reshape(-1), decided)
        return ([msg] if msg else []) + late

    def limits(self, max_iter: int) -> Optional[dict]:
        return None  # no ε, no δ: nothing to drop

    def headline(self) -> str:
        return ""


@dataclass(frozen=True)
class BestCertificate:
    """Two certificates for the same Θ and grid; from each initial cell the one whose bound is
    higher runs the whole loop.

    Attributes:
        first, second: the two certificates (SSR and IMDP in ``certificate=best``).
        use_second: [N] bool per initial cell: the second one's bound is higher there.
    """

    first: Any
    second: Any
    use_second: np.ndarray
    method: ClassVar[str] = "best"

    def __post_init__(self) -> None:
        if not same_set(self.first.plant.theta_set, self.second.plant.theta_set):
            raise ValueError("BestCertificate: the two certificates name different Θ")

    @property
    def problem(self) -> Problem:
        return self.first.problem

    @property
    def plant(self):
        return self.first.plant

    @property
    def solution(self) -> ValueIterationResult:
        return self.first.solution

    @property
    def interrupted(self) -> bool:
        return self.first.interrupted or self.second.interrupted

    @property
    def grid(self):
        return self.first.grid

    @property
    def to_grid(self) -> Optional[np.ndarray]:
        return self.first.to_grid

    @property
    def satisfaction(self) -> np.ndarray:
        return np.maximum(self.first.satisfaction, self.second.satisfaction)

    def controller(self, formula: Optional[str] = None, regions=None) -> BestOfController:
        return BestOfController(self.first.controller(formula, regions),
                                self.second.controller(formula, regions),
                                torch.as_tensor(np.asarray(self.use_second).reshape(-1)))

    def horizon_bound(self, controller: BestOfController, H: int) -> np.ndarray:
        first = self.first.horizon_bound(controller.first, H)
        second = self.second.horizon_bound(controller.second, H)
        return np.where(controller.use_second.numpy(), second, first)

    def summary(self) -> dict:
        out = self.first.summary()
        s1, s2 = self.first.satisfaction, self.second.satisfaction
        sol2 = self.second.solution
        use = np.asarray(self.use_second).reshape(s1.shape)
        out.update(method="best", satisfaction_ssr_mean=out["satisfaction_mean"],
                   interrupted=out["interrupted"] or sol2.interrupted,
                   stopped_by=_first_reason(out["stopped_by"], sol2.stopped_by),
                   imdp_stopped_by=sol2.stopped_by,
                   converged=out["converged"] and sol2.converged,  # both halves' iterations
                   imdp_iterations=sol2.iterations, imdp_residual=sol2.residual,
                   imdp_converged=sol2.converged, **self.second.fields(),
                   satisfaction_imdp_mean=float(s2.mean()),
                   share_imdp_higher=float(use.mean()),
                   share_ssr_higher=float((s1 > s2).mean()),
                   satisfaction_max=float(self.satisfaction.max()),
                   satisfaction_mean=float(self.satisfaction.mean()))
        return out

    def arrays(self) -> Dict[str, np.ndarray]:
        out = self.first.arrays()
        s1, s2 = out["satisfaction"], self.second.satisfaction
        out.update(satisfaction_ssr=s1, satisfaction_imdp=s2,
                   use_imdp=np.asarray(self.use_second).reshape(s1.shape),
                   satisfaction=np.maximum(s1, s2))
        return out

    def maps(self) -> Dict[str, tuple]:
        use = np.asarray(self.use_second).reshape(self.first.satisfaction.shape)
        return dict(self.first.maps(),
                    **{"maps/use_imdp": (use.astype(float), "IMDP's bound is higher (1)")})

    def title(self) -> str:
        return f"{self.problem.formula}:  best of SSR and IMDP"

    def warnings(self) -> list:
        from .diagnostics import zero_map_warning

        out = [w for w in self.first.warnings() if w.startswith("NOT CERTIFIED")]
        zero = zero_map_warning(float(self.satisfaction.max()))
        late = [f"{name}: {w}" for name, c in (("SSR", self.first), ("IMDP", self.second))
                for w in _unconverged(c.solution, c.solver)]
        s = self.second.synthesis
        return out + _zero_map(zero, self.problem, s.system.C, s.grid) + late

    def limits(self, max_iter: int) -> Optional[dict]:
        return self.first.limits(max_iter)

    def headline(self) -> str:
        sol2 = self.second.solution
        return (f"SSR mean {float(self.first.satisfaction.mean()):.4f}, IMDP mean "
                f"{float(self.second.satisfaction.mean()):.4f} after {sol2.iterations} sweeps, "
                f"residual {sol2.residual:.2e}")


class _OneShot:
    """What the certificates computed in one pass (no value iteration to stop or to run without
    δ) share: never interrupted, the problem's own grid, no diagnostic maps, no limits, a
    warning when the map is 0 everywhere."""

    @property
    def interrupted(self) -> bool:
        return False

    @property
    def grid(self):
        return self.problem.grid

    @property
    def to_grid(self) -> Optional[np.ndarray]:
        return None

    def maps(self) -> Dict[str, tuple]:
        return {}

    def warnings(self) -> list:
        from .diagnostics import zero_map_warning

        zero = zero_map_warning(float(self.satisfaction.max()))
        return _zero_map(zero, self.problem, self.problem.system.C, self.problem.grid)

    def limits(self, max_iter: int) -> Optional[dict]:
        return None

    def headline(self) -> str:
        return ""

    def _summary(self, n_inputs, iterations: int, device: str = "cpu", **own) -> dict:
        """``result.json``'s fields: the common ones, then ``own`` (the method's record)."""
        grid, sat = self.grid, self.satisfaction
        out = {"version": __version__, "system": self.problem.name,
               "formula": self.problem.formula, "method": self.method, "certified": True,
               "delta_max": 0.0, "eps": 0.0, "grid_cells": list(grid.cells),
               "n_states": grid.n_cells, "n_inputs": n_inputs, "dfa_states": 0,
               "iterations": iterations, "residual": 0.0, "converged": True,
               "interrupted": False, "stopped_by": None, **own,
               "satisfaction_max": float(sat.max()), "satisfaction_mean": float(sat.mean()),
               "dtype": "float64", "device": device, "threads": torch.get_num_threads()}
        if self.problem.provenance:
            out["theta_learned"] = self.problem.provenance[self.batch]
        return out


@dataclass(frozen=True)
class RecurrenceCertificate(_OneShot):
    """An almost-sure recurrence certificate of G a ∧ G F b for one Θ (DESIGN §14): P = 1 from
    every point located in a cell of W (``Grid.locate``), for every θ ∈ Θ; 0 claimed elsewhere.

    Attributes:
        result: the :class:`ssr_torch.recurrence.RecurrenceResult`.
        spec: the parsed specification; inputs: [U, m] the finite inputs.
        batch: which uncertainty set; problem: the problem it certifies; plant: the system
        with that Θ (``problem.plant(batch)``); solver: the options it was computed with.
        solution: the fixpoint's record as a :class:`ValueIterationResult` (value = the map,
            iterations = the outer rounds, converged: a fixpoint is exact).
    """

    result: Any
    spec: Any
    inputs: np.ndarray
    batch: int
    problem: Problem
    plant: Any
    solver: SolverOptions = field(default_factory=SolverOptions)
    method: ClassVar[str] = "recurrence"

    @property
    def solution(self) -> ValueIterationResult:
        sat = self.result.win.to(torch.float64)[None]
        return ValueIterationResult(value=sat[:, None], policy=self.result.policy[None, None],
                                    satisfaction=sat, iterations=self.result.iterations,
                                    residual=0.0, converged=True, residuals=[],
                                    seconds=self.result.seconds)

    @property
    def satisfaction(self) -> np.ndarray:
        return self.result.win.to(torch.float64).numpy().reshape(self.grid.cells)

    def controller(self, formula: Optional[str] = None, regions=None):
        from .recurrence import RecurrenceController

        return RecurrenceController(self.grid, torch.as_tensor(self.inputs), self.result.policy,
                                    self.result.win, self.spec.text)

    def horizon_bound(self, controller, H: int) -> np.ndarray:
        """[N] 1 on W: every H-step prefix of a loop from W stays in W (and a), surely."""
        return self.result.win.to(torch.float64).numpy()

    def check_closed_loop(self, controller, thetas: np.ndarray, inside, *, horizon: int,
                          cells: int, trajectories: int, seed: int = 0,
                          alpha: float = 0.01) -> dict:
        """The Monte Carlo check of this certificate's own claim at ``thetas`` [M, k]
        (:func:`ssr_torch.recurrence.recurrence_check`: no loop from W may leave it, so
        ``alpha`` is not used), in place of the H-step bound check of the DFA certificates
        (:func:`ssr_torch.app.validate.validate` calls it)."""
        from .recurrence import recurrence_check

        return recurrence_check(self.plant, controller, self.result, self.problem.regions,
                                self.spec, thetas, horizon=horizon, cells=cells,
                                trajectories=trajectories, seed=seed, inside=inside)

    def summary(self) -> dict:
        r = self.result
        ranks = r.rank[r.win]
        return self._summary(len(self.inputs), r.iterations, recurrence={
            "cells_in_W": int(r.win.sum()), "cells_safe": int(r.safe.sum()),
            "cells_recur": int(r.recur.sum()),
            "max_rank": int(ranks.max()) if ranks.numel() else None,
            "claim": f"P(G ({self.spec.safe}) & G F ({self.spec.recur})) = 1 from every x0 "
                     "located in W, every θ ∈ Θ"})

    def arrays(self) -> Dict[str, np.ndarray]:
        shape = self.grid.cells
        return dict(satisfaction=self.satisfaction,
                    value=self.satisfaction.reshape(1, *shape),
                    policy=self.result.policy.numpy().reshape(1, *shape),
                    rank=self.result.rank.numpy().reshape(shape))

    def title(self) -> str:
        return f"{self.problem.formula}:  almost-sure recurrence (1 on W)"



@dataclass(frozen=True)
class OpenLoopCertificate(_OneShot):
    """An open-loop chance certificate of a conjunction of timed atoms for one Θ (DESIGN §15):
    from every point of a cell, under that cell's input sequence, P(every timed atom holds) ≥
    the cell's bound, for every θ ∈ Θ.

    Attributes:
        result: the :class:`ssr_torch.openloop.OpenLoopResult`.
        spec: the :class:`ssr_torch.openloop.TimedSpec`.
        batch: which uncertainty set; problem: the problem it certifies; plant: the system
        with that Θ (``problem.plant(batch)``); options, solver: what it was computed with.
        solution: its record as a :class:`ValueIterationResult` (value = the map, iterations
            = the descent steps, converged: the bound is final whatever the descent reached).
    """

    result: Any
    spec: Any
    batch: int
    problem: Problem
    plant: Any
    options: Any = None
    solver: SolverOptions = field(default_factory=SolverOptions)
    method: ClassVar[str] = "openloop"

    @property
    def solution(self) -> ValueIterationResult:
        sat = self.result.value[None]
        return ValueIterationResult(value=sat[:, None],
                                    policy=torch.zeros_like(sat, dtype=torch.long)[:, None],
                                    satisfaction=sat, iterations=self.result.steps,
                                    residual=0.0, converged=True, residuals=[],
                                    seconds=self.result.seconds)

    @property
    def satisfaction(self) -> np.ndarray:
        return self.result.value.numpy().reshape(self.grid.cells)

    def controller(self, formula: Optional[str] = None, regions=None):
        from .openloop import OpenLoopController

        return OpenLoopController(self.grid, self.result.inputs, self.result.value,
                                  self.spec.text, self.plant.input_lo, self.plant.input_hi)

    def horizon_bound(self, controller, H: int) -> np.ndarray:
        """[N] the cells' bounds (the specification is decided at its last timed atom)."""
        return self.result.value.numpy()

    def check_closed_loop(self, controller, thetas: np.ndarray, inside, *, horizon: int,
                          cells: int, trajectories: int, seed: int = 0,
                          alpha: float = 0.01) -> dict:
        """The Monte Carlo check of this certificate's claim at ``thetas`` [M, k]
        (:func:`ssr_torch.openloop.open_loop_check`; it simulates the specification's N steps,
        not ``horizon``)."""
        from .openloop import open_loop_check

        return open_loop_check(self.plant, controller, self.result, self.problem.regions,
                               self.spec, thetas, cells=cells, trajectories=trajectories,
                               alpha=alpha, seed=seed, inside=inside)

    def summary(self) -> dict:
        r = self.result
        return self._summary("continuous", r.steps, device=str(self.solver.device), openloop={
            "horizon": self.spec.horizon, "timed_rows": r.rows.count, "ascent_steps": r.steps,
            "cells_x0_in_initial_atoms": int(r.initial_ok.sum()),
            "claim": "P(every timed atom holds) ≥ the cell's bound from every x0 of the cell "
                     "under its input sequence, every θ ∈ Θ (Boole's inequality over the timed "
                     "rows)"})

    def arrays(self) -> Dict[str, np.ndarray]:
        shape = self.grid.cells
        return dict(satisfaction=self.satisfaction,
                    value=self.satisfaction.reshape(1, *shape),
                    policy=np.zeros((1, *shape), dtype=np.int64))

    def title(self) -> str:
        return f"{self.problem.formula}:  open-loop chance bound (Boole)"
