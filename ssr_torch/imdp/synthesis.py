"""The IMDP route's entry point (DESIGN §10): bounds, exact cell labels, DFA and robust value
iteration in one call (:func:`synthesize_imdp`), its result (:class:`ImdpSynthesis`) and the
abstraction alone (:func:`imdp_abstraction`). The best of an SSR and an IMDP bound per cell is
:class:`ssr_torch.Best`.

Labels are exact on cells (:mod:`ssr_torch.spec.cells`: a cell has p only if all of it lies in
p's region, lacks p only if it misses the region, otherwise both letters are possible): on open
cells for successors, on the cells as ``Grid.locate`` assigns points for the initial state (an
x0 on a region's edge). δ = 0.

A full noise covariance Σ = L Lᵀ (linear models) is handled as on the SSR route (DESIGN §2,
:func:`ssr_torch.coordinates.grid_coordinates`): the interval MDP is built for z = L⁻¹x, whose
noise N(0, I) has independent axes (the per-axis bounds of DESIGN §10 need that), on the
bounding box of L⁻¹X with the grid's cells, and its labels read y = (CL) z; the controller maps
the plant's x to z itself.
"""

from __future__ import annotations

import dataclasses
import logging
from dataclasses import dataclass, field
from typing import Dict, Mapping, Optional, Sequence

import numpy as np
import torch

from ..coordinates import grid_coordinates, output_rounding
from ..errors import InputError
from ..grid import Grid, input_levels
from ..memory import stage
from ..spec import spec_dfa
from ..spec.cells import cell_status as spec_cell_status
from ..spec.cells import cell_successors, region_rows, row_slack
from ..synthesis import ValueIterationResult, dfa_acyclic
from ..systems import GaussianNoise, UniformNoise
from ..validation import device_of, dtype_of
from .backups import BackupPlan, allowed_bytes, plan_backup
from .bounds import (adopt_plans, bounds_bytes, check_bounds_memory, imdp_bounds,
                     kernel_layout, planning_kernel)
from .iteration import imdp_value_iteration
from .kernel import IntervalKernel

__all__ = ["ImdpSynthesis", "synthesize_imdp", "imdp_abstraction",
           "cell_status", "imdp_successors", "initial_successors"]

log = logging.getLogger("ssr_torch")


def cell_status(system, grid: Grid, regions: Mapping, aps: Sequence[str], *,
                initial: bool = False) -> torch.Tensor:
    """:func:`ssr_torch.spec.cells.cell_status` with the system's output map C: the exact status
    of every AP on every cell, Int8Tensor [k, N]."""
    return spec_cell_status(system.C, grid, regions, aps, initial=initial)


def imdp_successors(system, grid: Grid, regions: Mapping, dfa) -> torch.Tensor:
    """τ̄ on open cells, for successors, [Q, Q, N] bool
    (:func:`ssr_torch.spec.cells.cell_successors` with the system's output map C)."""
    return cell_successors(system.C, grid, regions, dfa)


def initial_successors(system, grid: Grid, regions: Mapping, dfa, slack=None) -> torch.Tensor:
    """τ̄(q0, ·) for the initial state, [Q, N] bool, on the cells as ``Grid.locate`` assigns
    points (:func:`ssr_torch.spec.cells.cell_successors` with ``initial=True``; ``slack``
    the whitened grid's output rounding, :func:`ssr_torch.coordinates.output_rounding`)."""
    return cell_successors(system.C, grid, regions, dfa, initial=True, slack=slack)


def label_sliver_mass(C_z: np.ndarray, regions: Mapping, aps: Sequence[str],
                      slack: np.ndarray) -> float:
    """An upper bound on the probability, per step, that a successor's letter on the whitened
    grid differs from the plant's: x⁺ lands within the rounding ``slack`` of a region row's
    plane. In z the noise is N(0, I), so g·z⁺ has density at most 1/(√(2π)‖g‖) and a slab of
    half-width s around its plane has mass ≤ 2s/(√(2π)‖g‖); summed over the rows of every
    region an AP names (s twice the row's rounding, as :func:`cell_status` widens)."""
    total = 0.0
    for name in aps:
        for g, _, Hi in region_rows(regions[name], C_z, name, with_h=True):
            norm = float(np.sqrt(sum(float(v) ** 2 for v in g)))
            if norm == 0.0:
                continue  # a constant row: no plane to straddle
            total += 2.0 * row_slack(Hi, slack) / (np.sqrt(2.0 * np.pi) * norm)
    return 2.0 * total


@dataclass
class ImdpSynthesis:
    """The IMDP certificate: abstraction, DFA product and solution.

    Attributes:
        system, grid: the model and the grid the interval MDP is built on (for a full Σ, in
            z = T x: :attr:`to_grid`).
        inputs: [U, m] the finite inputs.
        kernel: the :class:`IntervalKernel`.
        dfa: the specification automaton; successors: [Q, Q, N] its τ̄ from the exact labels
            of open cells; initial_successors: [Q, N] τ̄(q0, ·) from those of the cells as
            ``Grid.locate`` assigns points (edges included).
        seconds: wall-clock seconds per stage.
        peaks: the process's peak resident bytes at the end of each stage
            (:func:`ssr_torch.memory.stage`).
        plan: the value iteration's :class:`BackupPlan` (None before it ran).
        estimate_bytes: the route's estimated peak, the larger of the bounds'
            (:func:`bounds_bytes`) and the iteration's plan.
        solution: a :class:`ssr_torch.synthesis.ValueIterationResult` with batch B = 1 (None
            for the abstraction alone, :func:`imdp_abstraction`):
            value [1, Q, N], policy [1, Q, N] (input indices, −1 on accepting/sink states),
            satisfaction [1, N].
        satisfaction_map: [*grid.cells] numpy, the certified lower bound per initial cell.
        backup: the backup used (``sort`` exact O-maximisation, ``dual`` or ``product``).
        levels: the levels of the ``dual`` backup, or those the ``product`` iteration ended
            with (``solution.levels``).
        to_grid: [n, n] T with z = T x (T = L⁻¹) where Σ is full, else None.
        plant: the system in its own coordinates x (``system`` itself where ``to_grid`` is
            None).
    """

    system: object
    grid: Grid
    inputs: np.ndarray
    kernel: IntervalKernel
    dfa: object
    successors: torch.Tensor
    solution: Optional[ValueIterationResult]
    backup: str
    seconds: Dict[str, float] = field(default_factory=dict)
    levels: int = 16
    initial_successors: Optional[torch.Tensor] = None
    peaks: Dict[str, int] = field(default_factory=dict)
    plan: Optional[BackupPlan] = None
    estimate_bytes: Optional[int] = None
    to_grid: Optional[np.ndarray] = None
    plant: object = None

    @property
    def satisfaction_map(self) -> np.ndarray:
        return self.solution.satisfaction[0].cpu().double().numpy().reshape(self.grid.cells)


def synthesize_imdp(system, grid: Grid, formula: str, regions: Mapping, *,
                    inputs_per_axis=3, inputs: Optional[np.ndarray] = None,
                    tol: float = 1e-6, max_iter: int = 10_000, backup: str = "auto",
                    levels: int = 16, window_mass: float = 1e-9,
                    dtype: torch.dtype = torch.float64, device=None,
                    progress: Optional[bool] = None, callback=None,
                    memory_budget: Optional[int] = None, lump: bool = False,
                    mean_quantum=0.0, time_budget: Optional[float] = None,
                    extrapolate: bool = True, axis_orders: int = 2) -> ImdpSynthesis:
    """The whole IMDP route: bounds, exact cell labels, DFA, robust value iteration.

    Inputs are ``input_levels(system.input_lo, system.input_hi, inputs_per_axis)`` unless given
    ([U, m]); the other arguments are those of :func:`imdp_bounds` (window_mass, dtype, device,
    lump, mean_quantum), ``axis_orders`` the kernel's (:meth:`IntervalKernel.axis_plans`)
    and :func:`imdp_value_iteration` (tol, max_iter, backup, levels, progress, callback,
    time_budget, extrapolate, memory_budget: bytes, None for 3/4 of the available memory;
    ``backup="auto"`` picks the cheaper backup by :func:`plan_backup`).

    Args:
        system: the plant (a nonlinear f must run on intervals; a full Σ needs a linear
            model: its interval MDP is built in z = L⁻¹x).
        grid: the state grid.
        formula: the scLTL specification.
        regions: name → region.
    Returns:
        an :class:`ImdpSynthesis`.
    """
    # one budget for the whole run (None: 3/4 of the memory available now), so that the bounds
    # it plans for are not counted again as memory gone when the iteration is planned
    budget = allowed_bytes(memory_budget)
    ab = imdp_abstraction(system, grid, formula, regions, inputs_per_axis=inputs_per_axis,
                          inputs=inputs, window_mass=window_mass, dtype=dtype, device=device,
                          lump=lump, mean_quantum=mean_quantum, memory_budget=memory_budget,
                          axis_orders=axis_orders, backup=backup, levels=levels,
                          plan_iteration=True, run_budget=budget)
    seconds, peaks = dict(ab.seconds), dict(ab.peaks)
    dfa = ab.dfa
    acc = torch.tensor(dfa.accepting)
    # as planned before the bounds (imdp_abstraction), now on the kernel (its plans adopted)
    plan = _plan(ab.kernel, dfa, ab.successors, ab.to_grid is not None, backup, levels, budget)
    chosen = plan.backup
    with stage("value_iteration", seconds, peaks, log,
               f"interval MDP: {ab.kernel.n_cells} cells × {ab.kernel.n_inputs} inputs × "
               f"{dfa.n_active} active DFA states, windows {list(ab.kernel.window)} "
               f"({ab.kernel.successors_per_row} successors a row); backup {chosen}, "
               f"planned {plan.bytes / 2**30:.2f} GiB"):
        sol = imdp_value_iteration(ab.kernel, ab.successors, acc, initial=dfa.initial,
                                   sink=dfa.sink, tol=tol, max_iter=max_iter, backup=chosen,
                                   levels=levels, progress=progress, callback=callback,
                                   memory_budget=budget, time_budget=time_budget,
                                   initial_successors=ab.initial_successors,
                                   extrapolate=extrapolate)
    jumps = sol.jumps or {}
    log.info("interval MDP: %d sweeps in %.1f s (%.3g s a sweep), residual %.2e%s%s",
             sol.iterations, seconds["value_iteration"],
             seconds["value_iteration"] / max(1, sol.iterations), sol.residual,
             f", {jumps['taken']} verified jumps ({jumps['failed']} failed)"
             if jumps.get("taken") or jumps.get("failed") else "",
             ", interrupted" if sol.interrupted else "")
    return dataclasses.replace(ab, solution=sol, backup=chosen, seconds=seconds,
                               levels=sol.levels or int(levels), peaks=peaks, plan=plan,
                               estimate_bytes=max(plan.bytes, bounds_bytes(
                                   ab.kernel.n_inputs, ab.kernel.n_cells, grid.dim)))


def _given_inputs(system, inputs) -> np.ndarray:
    """[U, m] the given finite inputs, refused unless finite and inside the system's input
    box (the controller applies them; a certificate for inputs outside U would not hold for
    the plant as posed). Their shape is :func:`~ssr_torch.imdp.bounds.mean_boxes`' to check."""
    try:
        U = np.asarray(inputs, dtype=np.float64)
    except (TypeError, ValueError):
        raise InputError("inputs", f"must be an [U, m] array of numbers, got "
                         f"{type(inputs).__name__}") from None
    lo = np.asarray(system.input_lo, dtype=np.float64)
    hi = np.asarray(system.input_hi, dtype=np.float64)
    if U.ndim == 2 and U.shape[1] == lo.size and (
            not np.all(np.isfinite(U)) or np.any(U < lo) or np.any(U > hi)):
        raise InputError("inputs", f"every input must lie in the system's input box "
                         f"[{lo.tolist()}, {hi.tolist()}]")
    return U


def imdp_abstraction(system, grid: Grid, formula: str, regions: Mapping, *,
                     inputs_per_axis=3, inputs: Optional[np.ndarray] = None,
                     window_mass: float = 1e-9, dtype: torch.dtype = torch.float64,
                     device=None, lump: bool = False, mean_quantum=0.0,
                     backup: str = "auto", levels: int = 16,
                     memory_budget: Optional[int] = None, axis_orders: int = 2,
                     plan_iteration: bool = False,
                     run_budget: Optional[int] = None) -> ImdpSynthesis:
    """The IMDP of :func:`synthesize_imdp` without its value iteration (``solution`` None):
    what the H-step bound of a saved controller needs (``ssr-validate``).

    Args: as :func:`synthesize_imdp` (system, grid, formula, regions, inputs_per_axis,
        inputs, window_mass, dtype, device, lump, mean_quantum, axis_orders); backup, levels: the backup
        the certificate was computed with (its result.json's ``imdp_backup``, ``imdp_levels``),
        or the one to plan; memory_budget: bytes (None: 3/4 of the available memory) that the
        transition bounds must fit, checked before they are computed; plan_iteration: also
        plan the value iteration (:func:`plan_backup`, ``plan``) from the kernel's layout,
        between the mean boxes and the masses, so that a run it refuses is refused before
        the masses are computed; run_budget: the bytes that plan keeps to (the whole run's,
        fixed at its start; None: ``memory_budget``, else 3/4 of the memory available now).
    """
    if isinstance(axis_orders, bool) or axis_orders not in (1, 2):
        raise InputError("certificate.axis_orders", f"must be 1 or 2, got {axis_orders!r}")
    dtype = dtype_of("solver.dtype", dtype)
    if device is not None:
        device_of("solver.device", device)
    seconds: Dict[str, float] = {}
    peaks: Dict[str, int] = {}
    dfa = spec_dfa(formula, regions)
    U = input_levels(system.input_lo, system.input_hi, inputs_per_axis) if inputs is None \
        else _given_inputs(system, inputs)
    plant = system
    check_noise(system)
    system, grid, to_grid = grid_coordinates(system, grid)  # a full Σ: z = L⁻¹x (DESIGN §2)
    # rounding lets y = (CL) z differ from the plant's y = C x by up to this (0 unwhitened)
    slack = None if to_grid is None else output_rounding(plant.C, system.C, to_grid, grid)
    with stage("spec_labels", seconds, peaks, log,
               f"interval MDP: exact cell letters of {grid.n_cells} cells"):
        succ = imdp_successors(system, grid, regions, dfa)
        first = initial_successors(system, grid, regions, dfa, slack)
    need = check_bounds_memory(len(U), grid.n_cells, grid.dim, memory_budget)
    with stage("layout", seconds, peaks, log,
               f"interval MDP: mean boxes and windows of {grid.n_cells} cells × {len(U)} "
               "inputs"):
        layout = kernel_layout(system, grid, U, window_mass=window_mass, device=device,
                               mean_quantum=mean_quantum)
    plan = None
    if plan_iteration:
        # the contraction plans count the distinct tuples of axis-rows of every subset of axes
        # (unique over U·N rows each): seconds to a minute on 10⁶–10⁷ rows
        planned = planning_kernel(layout, grid, dtype=dtype, lump=lump,
                                  axis_orders=int(axis_orders))
        with stage("plan", seconds, peaks, log,
                   f"interval MDP: contraction plans of {len(U) * grid.n_cells} rows"):
            plan = _plan(planned, dfa, succ, to_grid is not None, backup, levels,
                         allowed_bytes(memory_budget) if run_budget is None else run_budget)
    with stage("bounds", seconds, peaks, log,
               f"interval MDP: transition bounds of {grid.n_cells} cells × {len(U)} inputs, "
               f"about {need / 2**30:.2f} GiB"):
        kernel = imdp_bounds(system, grid, U, dtype=dtype, lump=lump, layout=layout)
    del layout
    kernel.axis_orders = int(axis_orders)
    if plan_iteration:
        adopt_plans(kernel, planned)
        del planned
    if slack is not None:  # successors within the rounding of an edge: charged as failure
        kernel.label_margin = label_sliver_mass(system.C, regions, dfa.aps, slack)
    return ImdpSynthesis(system, grid, U, kernel, dfa, succ, None, backup, seconds,
                         levels=int(levels), initial_successors=first, peaks=peaks,
                         to_grid=to_grid, plant=plant, plan=plan)


def _plan(kernel: IntervalKernel, dfa, successors: torch.Tensor, whitened: bool, backup: str,
          levels: int, memory_budget: Optional[int]) -> BackupPlan:
    """:func:`plan_backup` of ``kernel`` for the product with ``dfa`` (τ̄ ``successors``; the
    order of its components, DESIGN §12), or the refusal."""
    acyclic, largest = dfa_acyclic(successors, dfa.accepting, dfa.sink)
    return plan_backup(kernel, dfa.n_active, backup=backup, levels=levels,
                       memory_budget=memory_budget, acyclic=acyclic,
                       block_states=largest or None, whitened=whitened)


def check_noise(system) -> None:
    """Refuse a noise the interval MDP cannot bound: w = G v with a gain G whose covariance
    G Gᵀ is singular (its whitening L⁻¹ does not exist), with the field to change."""
    if not isinstance(system.noise, (GaussianNoise, UniformNoise)):
        raise InputError("system.noise_gain", "the interval MDP needs a noise covariance Σ "
                         "that is positive definite (it bounds each axis of z = L⁻¹x, "
                         "Σ = L Lᵀ); a noise through a gain is taken by the SSR route "
                         "(certificate=ssr, and abstraction.reduce_to for a singular G Gᵀ)")
