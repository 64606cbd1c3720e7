"""The certificate methods and the one entry point (DESIGN §10): how a certificate is computed.

    synthesize(problem, SSR(...) | IMDP(...) | Best(...))  →  Synthesis: one certificate per Θ

* :class:`SSR` → :class:`~ssr_torch.certificates.SsrCertificate`: sub-simulation relations,
  the paper (DESIGN §3–§6);
* :class:`IMDP` → :class:`~ssr_torch.certificates.ImdpCertificate`: an interval MDP (DESIGN §10);
* :class:`Best` → :class:`~ssr_torch.certificates.BestCertificate`: both for the same Θ and grid;
* :class:`Recurrence` → :class:`~ssr_torch.certificates.RecurrenceCertificate`: G a ∧ G F b
  under a bounded noise, almost surely (DESIGN §14);
* :class:`OpenLoop` → :class:`~ssr_torch.certificates.OpenLoopCertificate`: timed atoms of a
  linear Gaussian plant, an input sequence per initial cell (DESIGN §15).

Each method is an immutable options object, like a solver object of diffrax; what they return
follows one protocol, :class:`ssr_torch.certificates.Certificate`.
"""

from __future__ import annotations

import dataclasses
import logging
from dataclasses import dataclass, field
from typing import Any, ClassVar, Dict, Optional, Tuple

import numpy as np
import torch

from .certificates import (BestCertificate, ImdpCertificate, OpenLoopCertificate,
                           RecurrenceCertificate, SsrCertificate)
from .coordinates import grid_coordinates
from .errors import InputError
from .grid import Grid, input_levels
from .imdp import mean_boxes, mean_lattice, synthesize_imdp
from .imdp.bounds import check_bounds_memory
from .imdp.synthesis import check_noise
from .options import ImdpOptions, OpenLoopOptions, SolverOptions, SsrOptions
from .problem import Problem
from .refinement import BestOfController, Controller
from .validation import expect

__all__ = ["Synthesis", "SSR", "IMDP", "Best", "Recurrence", "OpenLoop", "synthesize"]

log = logging.getLogger("ssr_torch")


@dataclass(frozen=True)
class Synthesis:
    """What :func:`synthesize` returns: one certificate per uncertainty set of the problem
    (``problem.sets``; fewer when interrupted) and the seconds per stage.

    Attributes:
        certificates: the certificates, ``problem.sets`` order.
        seconds: wall-clock seconds per stage (summed over the sets).
    """

    certificates: Tuple[Any, ...]
    seconds: Dict[str, float] = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.certificates)

    def __iter__(self):
        return iter(self.certificates)

    def __getitem__(self, b: int):
        return self.certificates[b]

    @property
    def interrupted(self) -> bool:
        return any(c.interrupted for c in self.certificates)


def _add_seconds(total: dict, more: dict, prefix: str = "") -> None:
    """Add one certificate's seconds per stage to the total (a sweep sums its sets)."""
    for k, v in more.items():
        total[prefix + k] = total.get(prefix + k, 0.0) + v


@dataclass(frozen=True)
class SSR:
    """Sub-simulation relations, the paper's certificate (DESIGN §3–§6): the grid model M̃,
    the relation's (ε, δ) and the robust value iteration of Prop. 1.

    Attributes:
        options: how the grid model and its relation are built (:class:`SsrOptions`).
        solver: the kernel and the iteration (:class:`SolverOptions`).
    """

    options: SsrOptions = field(default_factory=SsrOptions)
    solver: SolverOptions = field(default_factory=SolverOptions)
    method: ClassVar[str] = "ssr"

    def __post_init__(self) -> None:
        expect("SSR.options", self.options, SsrOptions, "ssr_torch.SsrOptions (SSR(options, "
               "solver): the relation's options first, then the SolverOptions)")
        expect("SSR.solver", self.solver, SolverOptions)

    def check(self, problem) -> None:
        """Refuse a plant given by its noise gain (:class:`~ssr_torch.FullOrderPlant`: its
        covariance may be singular, and SSR grids the plant's own noise) unless it is a
        reduced-order run's plant; otherwise both noise families are taken (DESIGN §2) and the
        build checks ε2, the relation and memory. Given only a :class:`Grid`, nothing."""
        from .reduction import FullOrderPlant

        if isinstance(problem, Grid):
            return
        if self.options.reduce_to is not None and problem.reduction is None:
            # the config path turns reduce_to into Problem.reduction; here it would be ignored
            raise InputError("abstraction.reduce_to", "is read where a config becomes a "
                             "Problem (ssr_torch.problem_from_config); in Python, give "
                             "Problem(reduction=ssr_torch.reduce_for(plant, k, grid, options, "
                             "snap)) and the reduced system")
        if isinstance(problem.system, FullOrderPlant):
            raise InputError("system.noise_gain", "SSR grids a plant with its own noise "
                             "covariance (a LinearParametricSystem); a plant given by its noise "
                             "gain (FullOrderPlant) is for certificate=openloop, or for SSR "
                             "through a reduced-order relation (abstraction.reduce_to)")

    def abstraction(self, problem: Problem):
        """Stages 1 and 2, the DFA and the ε-labels (everything but the iteration)."""
        from .pipeline import build_abstraction

        self.check(problem)
        red = problem.reduction
        ab = build_abstraction(problem.system, problem.grid, problem.formula, problem.regions,
                               inputs_per_axis=problem.inputs_per_axis, options=self.options,
                               solver=self.solver, theta_sets=problem.theta_sets,
                               prior=None if red is None else (red.eps, red.delta))
        ab.provenance = None if problem.provenance is None else list(problem.provenance)
        if red is not None:
            from .reduction import covers, reach_box

            need = reach_box(ab.system, ab.grid, ab.to_grid, ab.stage2)
            if self.options.interface != "direct" or not covers(red.reach, need):
                raise InputError("abstraction.reduce_to", "the reduced-order relation was built "
                                 "for reduced states in a box that the stage-2 relation leaves "
                                 "(or for another interface): build it with "
                                 "ssr_torch.reduction.reduce_for(plant, k, grid, options, snap)")
        return ab

    def solve(self, problem: Problem, *, callback=None) -> Synthesis:
        """Every Θ of ``problem`` in one batched iteration; ``callback(sweep, residual)``."""
        from .diagnostics import label_warnings, output_box
        from .pipeline import synthesize as iterate
        from .spec import parse

        ab = self.abstraction(problem)
        most = "" if ab.bounds is None else "max "  # nonlinear: maps, their maxima
        log.info("%sδ1 = %.6g, ε2 = %.6g (ρ = %.4g), %sδ2 = %.3g; %d cells, %d inputs, %d DFA "
                 "states", most, float(ab.delta1[0]), ab.stage2.eps2, ab.stage2.rho, most,
                 ab.stage2.delta2, ab.grid.n_cells, len(ab.inputs), ab.dfa.n_states)
        for msg in label_warnings(parse(problem.formula), ab.label_status, ab.dfa.aps,
                                  problem.regions, ab.eps, output_box(ab.system.C, ab.grid),
                                  reduced=problem.reduction is not None):
            log.warning(msg)
        result = iterate(ab, self.solver, callback)
        certs = tuple(SsrCertificate(ab, result.solution, b, problem, solver=self.solver,
                                     options=self.options, peaks=dict(result.peaks))
                      for b in range(len(ab.theta_sets)))
        return Synthesis(certs, dict(result.seconds))

    def restore(self, problem: Problem, run_dir, result: dict) -> tuple:
        """(certificate, controller) of a finished run's first Θ, without solving again: the
        abstraction rebuilt, the saved ``controller.npz`` (``ssr-validate``)."""
        from pathlib import Path

        cert = SsrCertificate(self.abstraction(problem), None, 0, problem, solver=self.solver,
                              options=self.options)
        controller = Controller.load(Path(run_dir) / "controller.npz")
        if problem.reduction is not None:
            from .reduction import ReducedController, check_saved

            check_saved(problem.reduction, Path(run_dir) / "reduction.json")
            controller = ReducedController(controller, problem.reduction)
        return cert, controller


@dataclass(frozen=True)
class IMDP:
    """The interval-MDP certificate (DESIGN §10): transition intervals per cell pair, exact
    labels of open cells, the robust value iteration over the interval polytope.

    Attributes:
        options: the backup, its levels and the mean lattice (:class:`ImdpOptions`).
        solver: tol, max_iter, dtype, device, window_mass, memory budget, progress.
    """

    options: ImdpOptions = field(default_factory=ImdpOptions)
    solver: SolverOptions = field(default_factory=SolverOptions)
    method: ClassVar[str] = "imdp"

    def __post_init__(self) -> None:
        expect("IMDP.options", self.options, ImdpOptions, "ssr_torch.ImdpOptions (IMDP(options, "
               "solver): the certificate's options first, then the SolverOptions)")
        expect("IMDP.solver", self.solver, SolverOptions)

    def check(self, problem) -> None:
        """Refuse, before anything is built or solved, what the interval-MDP route would refuse
        later, with the same :class:`~ssr_torch.InputError`: a mean lattice the grid cannot
        hold; given a :class:`Problem` (not only its :class:`~ssr_torch.Grid`) also a grid
        whose axes are not the state's, a noise through a singular gain, a full covariance of
        a nonlinear model (a linear one is whitened, DESIGN §2), a window mass outside
        (0, 1), transition bounds larger than the memory budget, and an f that does not run on
        interval arithmetic (one evaluation on the first cell, every input, each Θ: cheap, no
        bounds are built).

        Args:
            problem: the :class:`Problem`, or only its grid (the grid's checks alone).
        """
        grid = problem if isinstance(problem, Grid) else problem.grid
        mean_lattice(grid, self.options.mean_quantum)
        if isinstance(problem, Grid):
            return
        if problem.reduction is not None:
            raise InputError("certificate.method", "a reduced-order relation (DESIGN §13) is "
                             "an SSR certificate: the interval MDP grids the plant itself")
        system, s = problem.system, self.solver
        if grid.dim != system.state_dim:
            raise InputError("grid.cells", f"has {grid.dim} axes but the state has dimension "
                             f"{system.state_dim}")
        check_noise(system)
        grid_coordinates(system, grid)  # a full Σ: a linear model is whitened, others refused
        if not (0.0 < s.window_mass < 1.0):
            raise InputError("solver.window_mass", f"must lie in (0, 1), got {s.window_mass}")
        inputs = input_levels(system.input_lo, system.input_hi, problem.inputs_per_axis)
        check_bounds_memory(len(inputs), grid.n_cells, grid.dim, s.budget_bytes)
        first = Grid(grid.lo, grid.lo + grid.width, (1,) * grid.dim)  # the first cell alone
        u = torch.as_tensor(inputs, dtype=torch.float64)
        for b in range(len(problem.sets)):
            mean_boxes(problem.plant(b), first, u)

    def solve_set(self, problem: Problem, plant, b: int = 0, *, callback=None,
                  solve: bool = True, backup: Optional[str] = None,
                  levels: Optional[int] = None) -> "ImdpCertificate":
        """The certificate of one Θ (``plant.theta_set``). ``solve=False``: the abstraction
        only, with the ``backup`` and ``levels`` a saved certificate used (``ssr-validate``)."""
        from .imdp import imdp_abstraction

        s, o = self.solver, self.options
        common = dict(inputs_per_axis=problem.inputs_per_axis, mean_quantum=o.mean_quantum,
                      window_mass=s.window_mass, dtype=s.torch_dtype, device=s.device,
                      axis_orders=o.axis_orders)
        if not solve:
            synthesis = imdp_abstraction(plant, problem.grid, problem.formula, problem.regions,
                                         **common, backup=backup or o.backup,
                                         levels=int(levels or o.levels),
                                         memory_budget=s.budget_bytes)
        else:
            synthesis = synthesize_imdp(plant, problem.grid, problem.formula, problem.regions,
                                        **common, tol=s.tol, max_iter=int(s.max_iter),
                                        backup=o.backup, levels=int(o.levels),
                                        progress=s.progress, callback=callback,
                                        memory_budget=s.budget_bytes,
                                        time_budget=s.time_budget,
                                        extrapolate=s.extrapolate)
        return ImdpCertificate(synthesis, b, problem, solver=s)

    def solve(self, problem: Problem, *, callback=None) -> Synthesis:
        """One interval MDP per Θ of ``problem``, in order; one stopped by a signal or by the
        callback ends the sweep (``solver.time_budget`` holds for each iteration: the next set
        gets its own)."""
        from .diagnostics import outside_warnings
        from .spec import parse

        self.check(problem)
        gridded, grid, _ = grid_coordinates(problem.system, problem.grid)  # z = L⁻¹x (full Σ)
        for msg in outside_warnings(parse(problem.formula), problem.regions, gridded.C, grid):
            log.warning(msg)
        sets = problem.sets
        certs, seconds = [], {}
        for b, th in enumerate(sets):
            if len(sets) > 1:
                log.info("interval MDP %d of %d (Θ ⊂ [%s, %s])", b + 1, len(sets),
                         np.asarray(th.lo).tolist(), np.asarray(th.hi).tolist())
            c = self.solve_set(problem, dataclasses.replace(problem.system, theta_set=th), b,
                               callback=callback)
            _add_seconds(seconds, c.synthesis.seconds)
            certs.append(c)
            if c.solution.stopped_by in ("signal", "callback"):
                if b + 1 < len(sets):
                    log.warning("interrupted: the interval MDPs of the %d Θ after the %d-th are "
                                "not solved", len(sets) - b - 1, b + 1)
                break
        return Synthesis(tuple(certs), seconds)

    def restore(self, problem: Problem, run_dir, result: dict, plant=None) -> tuple:
        """(certificate, controller) of a finished run's first Θ (or of ``plant``'s), without
        solving again: the interval bounds with the backup and levels its result.json names,
        the saved controller (``controller_imdp.npz`` as the half of a best-of run)."""
        from pathlib import Path

        cert = self.solve_set(problem, problem.plant(0) if plant is None else plant, 0,
                              solve=False, backup=result.get("imdp_backup", result.get("imdp_method")),
                              levels=result.get("imdp_levels"))
        name = "controller.npz" if plant is None else "controller_imdp.npz"
        return cert, Controller.load(Path(run_dir) / name)


@dataclass(frozen=True)
class Best:
    """Both certificates for the same Θ and grid; from each initial cell the one whose bound
    is higher runs the whole loop (DESIGN §10, last line).

    Attributes:
        ssr: the SSR method; imdp: the interval-MDP method.
    """

    ssr: SSR = field(default_factory=SSR)
    imdp: IMDP = field(default_factory=IMDP)
    method: ClassVar[str] = "best"

    def __post_init__(self) -> None:
        expect("Best.ssr", self.ssr, SSR, "ssr_torch.SSR (Best(ssr, imdp): the SSR method "
               "first, then the IMDP one)")
        expect("Best.imdp", self.imdp, IMDP)

    def check(self, problem) -> None:
        """What :meth:`SSR.check` and :meth:`IMDP.check` refuse (``problem``: a
        :class:`Problem` or its grid), before the SSR half runs: a problem the interval MDP
        cannot take fails before the (possibly long) SSR solve, not after it."""
        self.ssr.check(problem)
        self.imdp.check(problem)

    def solve(self, problem: Problem, *, callback=None) -> Synthesis:
        """The SSR certificates (batched over Θ), then one interval MDP per SSR certificate's
        own Θ; per set, the higher bound per initial cell."""
        self.check(problem)
        first = self.ssr.solve(problem, callback=callback)
        seconds = dict(first.seconds)
        if any(c.solution.stopped_by == "signal" for c in first):
            # the user stopped the run: the interval MDPs stop after their first (sound) sweep
            callback = lambda sweep, residual: True  # noqa: E731
        certs = []
        for b, c in enumerate(first):
            second = self.imdp.solve_set(problem, c.plant, b, callback=callback)
            _add_seconds(seconds, second.synthesis.seconds, "imdp_")
            use = second.satisfaction > c.satisfaction
            certs.append(BestCertificate(c, second, use.reshape(-1)))
        return Synthesis(tuple(certs), seconds)

    def restore(self, problem: Problem, run_dir, result: dict) -> tuple:
        """(certificate, controller) of a finished best-of run's first Θ: both halves restored
        and the saved ``use_imdp`` map."""
        from pathlib import Path

        from .errors import InputError

        run_dir = Path(run_dir)
        for need in ("controller_imdp.npz", "arrays.npz"):
            if not (run_dir / need).exists():
                raise InputError("run_dir", f"{run_dir} is not a complete best-of run: {need} "
                                 "is missing")
        first, c1 = self.ssr.restore(problem, run_dir, result)
        second, c2 = self.imdp.restore(problem, run_dir, result, plant=first.plant)
        use = np.load(run_dir / "arrays.npz")["use_imdp"].reshape(-1)
        return BestCertificate(first, second, use), BestOfController(c1, c2, torch.as_tensor(use))


def _check_one_pass(problem) -> None:
    """What the one-pass certificates refuse alike: a reduced-order problem, a grid whose axes
    are not the state's."""
    if problem.reduction is not None:
        raise InputError("certificate.method", "a reduced-order relation (DESIGN §13) is an "
                         "SSR certificate")
    if problem.grid.dim != problem.system.state_dim:
        raise InputError("grid.cells", f"has {problem.grid.dim} axes but the state has "
                         f"dimension {problem.system.state_dim}")


def _restore_first(method, problem: Problem) -> tuple:
    """(certificate, controller) of a one-pass method for ``problem``'s first Θ, recomputed
    (seconds) instead of read back."""
    first = dataclasses.replace(problem, theta_sets=problem.sets[:1], provenance=None
                                if problem.provenance is None else problem.provenance[:1])
    cert = method.solve(first)[0]
    return cert, cert.controller()


@dataclass(frozen=True)
class Recurrence:
    """Almost-sure recurrence, G a ∧ G F b, under a noise with bounded support (DESIGN §14):
    the largest set W of cells kept surely inside a by some input, from each of whose cells
    positive-probability steps reach b; P = 1 on W for every θ ∈ Θ.

    Attributes:
        solver: memory_budget (the successor ranges; the other fields are not used).
    """

    solver: SolverOptions = field(default_factory=SolverOptions)
    method: ClassVar[str] = "recurrence"

    def __post_init__(self) -> None:
        expect("Recurrence.solver", self.solver, SolverOptions)

    def check(self, problem) -> None:
        """Refuse, before anything is built, what the fixpoint cannot take: a formula that is
        not G a & G F b, a noise without bounded support, a reduced-order problem, a grid whose
        axes are not the state's (``problem``: a :class:`Problem` or only its grid)."""
        from .recurrence import parse_recurrence, require_bounded

        if isinstance(problem, Grid):
            return
        spec = parse_recurrence(problem.formula)
        if spec is None:
            raise InputError("spec.formula", f"{problem.formula!r}: certificate=recurrence "
                             "certifies G a & G F b (a, b propositional over the regions); a "
                             "co-safe specification is for certificate=ssr, imdp or best")
        _check_one_pass(problem)
        require_bounded(problem.system.noise, problem.formula)

    def solve(self, problem: Problem, *, callback=None) -> Synthesis:
        """One fixpoint per Θ of ``problem`` (``callback`` is not called: a fixpoint has no
        sweeps to stop between)."""
        import time

        from .recurrence import almost_sure_recurrence, parse_recurrence

        from .diagnostics import outside_warnings
        from .spec.formula import parse_ltl

        self.check(problem)
        spec = parse_recurrence(problem.formula)
        for msg in outside_warnings(parse_ltl(problem.formula), problem.regions,
                                    problem.system.C, problem.grid):
            log.warning(msg)
        inputs = input_levels(problem.system.input_lo, problem.system.input_hi,
                              problem.inputs_per_axis)
        certs, t = [], time.perf_counter()
        for b in range(len(problem.sets)):
            plant = problem.plant(b)
            result = almost_sure_recurrence(plant, problem.grid, spec, problem.regions, inputs,
                                            memory_budget=self.solver.budget_bytes)
            log.info("recurrence: W has %d of %d cells (%d where a holds, %d where b does), "
                     "%d rounds, largest rank %d, %.1f s", int(result.win.sum()),
                     problem.grid.n_cells, int(result.safe.sum()), int(result.recur.sum()),
                     result.iterations, int(result.rank.max()), result.seconds)
            certs.append(RecurrenceCertificate(result, spec, inputs, b, problem, plant,
                                               solver=self.solver))
        return Synthesis(tuple(certs), {"recurrence": time.perf_counter() - t})

    def restore(self, problem: Problem, run_dir, result: dict) -> tuple:
        """(certificate, controller) of a finished run's first Θ: not kept, ``ssr-validate``
        reruns its fixpoint (seconds) instead of reading it."""
        return _restore_first(self, problem)


@dataclass(frozen=True)
class OpenLoop:
    """Open-loop chance bounds (DESIGN §15): for a linear plant with a Gaussian noise and a
    specification that is a conjunction of timed atoms (&, X, X[k], G[<=k] over positive
    atoms), per initial cell an input sequence and Boole's bound 1 − Σ_rows sup Φ(…), for
    every point of the cell and every θ ∈ Θ.

    Attributes:
        options: ascent_steps (the descent that chooses the sequences).
        solver: memory_budget (cells per chunk) and device (float64 whatever solver.dtype
            says; the other fields are not used).
    """

    options: OpenLoopOptions = field(default_factory=OpenLoopOptions)
    solver: SolverOptions = field(default_factory=SolverOptions)
    method: ClassVar[str] = "openloop"

    def __post_init__(self) -> None:
        expect("OpenLoop.options", self.options, OpenLoopOptions, "ssr_torch.OpenLoopOptions "
               "(OpenLoop(options, solver): the certificate's options first, then the "
               "SolverOptions)")
        expect("OpenLoop.solver", self.solver, SolverOptions)

    def check(self, problem) -> None:
        """Refuse, before anything is built, what the bound cannot take: a formula outside the
        fragment, a plant that is not linear or a noise that is not Gaussian, a reduced-order
        problem, a grid whose axes are not the state's (``problem``: a :class:`Problem` or
        only its grid)."""
        from .openloop import parse_timed, require_linear_gaussian

        if isinstance(problem, Grid):
            return
        parse_timed(problem.formula)
        _check_one_pass(problem)
        require_linear_gaussian(problem.system)

    def solve(self, problem: Problem, *, callback=None) -> Synthesis:
        """One bound per Θ of ``problem`` (``callback`` is not called: there are no sweeps)."""
        import time

        from .openloop import open_loop_bound, parse_timed

        self.check(problem)
        spec = parse_timed(problem.formula)
        certs, t = [], time.perf_counter()
        for b in range(len(problem.sets)):
            plant = problem.plant(b)
            result = open_loop_bound(plant, problem.grid, spec, problem.regions,
                                     steps=self.options.ascent_steps,
                                     memory_budget=self.solver.budget_bytes,
                                     progress=self.solver.progress is not False,
                                     device=self.solver.device)
            log.info("open loop: %d timed rows over N = %d steps, %d descent steps per cell: "
                     "max %.6g, mean %.4f, %.1f s", result.rows.count, spec.horizon,
                     result.steps, float(result.value.max()), float(result.value.mean()),
                     result.seconds)
            certs.append(OpenLoopCertificate(result, spec, b, problem, plant,
                                             options=self.options, solver=self.solver))
        return Synthesis(tuple(certs), {"openloop": time.perf_counter() - t})

    def restore(self, problem: Problem, run_dir, result: dict) -> tuple:
        """(certificate, controller) of a finished run's first Θ: recomputed (seconds), not
        read back."""
        return _restore_first(self, problem)


def synthesize(problem: Problem, certificate=None, *, callback=None) -> Synthesis:
    """Certify ``problem`` with one method: the one entry point for every certificate.

    Args:
        problem: a :class:`ssr_torch.Problem`.
        certificate: :class:`SSR` (the default), :class:`IMDP`, :class:`Best`,
            :class:`Recurrence` or :class:`OpenLoop`, each with its options.
        callback: ``callback(sweep, residual)`` after every sweep of every iteration; True
            from it stops that iteration with its sound iterate (``interrupted``,
            ``solution.stopped_by``), and an IMDP sweep over Θ there.
    Returns:
        a :class:`Synthesis`: one certificate per Θ of ``problem.sets``.
    """
    from .errors import InputError

    if not isinstance(problem, Problem):
        raise InputError("problem", f"must be an ssr_torch.Problem, got {type(problem).__name__}"
                         " (an abstraction is iterated by ssr_torch.pipeline.synthesize)")
    certificate = SSR() if certificate is None else certificate
    if callback is not None and not callable(callback):
        raise InputError("callback", f"must be callable as callback(sweep, residual) or None, "
                         f"got {type(callback).__name__}")
    if not isinstance(certificate, (SSR, IMDP, Best, Recurrence, OpenLoop)):
        raise InputError("certificate", f"must be ssr_torch.SSR, IMDP, Best, Recurrence or "
                         f"OpenLoop, "
                         f"got {type(certificate).__name__}")
    return certificate.solve(problem, callback=callback)
