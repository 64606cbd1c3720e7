"""The whole pipeline of DESIGN §1 as one function: model, grid, spec → certified satisfaction map.

    M(θ) --(Thm 3: δ1, ε1 = 0)--> M̂ --(grid: ε2, δ2)--> M̃;  scLTL → DFA;  ε-labels;
    robust value iteration with ε = ε1 + ε2, δ = δ1 + δ2 (Thm 2, Prop. 1).
"""

from __future__ import annotations

import dataclasses
import functools
import logging
import time
from dataclasses import dataclass, field
from typing import Dict, Mapping, Optional, Sequence, Union

import numpy as np
import torch

from .coordinates import grid_coordinates
from .errors import InputError
from .grid import Grid, input_levels
from .memory import available_bytes, size_text, stage
from .kernels import Kernel, available, estimate_kernel, make_kernel, options_of
from .feedback import feedback_gain_linear, nonlinear_feedback
# re-exported (AbstractionOptions: the old name of SsrOptions)
from .options import AbstractionOptions, SsrOptions, SolverOptions, parse_bytes  # noqa: F401
from .similarity import (BOUND_CHUNK, Stage2, cell_bounds, compose, delta1_linear,
                         relation_metric, stage2_linear, stage2_nonlinear_rho)
from .spec import DFA, ap_status, letter_masks, spec_dfa, successor_masks
from .synthesis import CELL_CHUNK, ValueIterationResult, robust_value_iteration
from .systems import LinearParametricSystem, NonlinearParametricSystem, ParameterSet

log = logging.getLogger("ssr_torch")

System = Union[LinearParametricSystem, NonlinearParametricSystem]

__all__ = ["SolverOptions", "SsrOptions", "Abstraction", "SynthesisResult",
           "build_abstraction", "synthesize"]

@dataclass
class Abstraction:
    """The grid model M̃ with its DFA product structure and certificate (ε, δ).

    Attributes:
        inputs: [U, m] the finite input set Ũ.
        kernel: expectation operator of M̃.
        dfa: the specification automaton.
        successors: [Q, Q, N] bool, τ̄(q, x̃) from the ε-inflated labels.
        delta1: [B] δ1 per uncertainty set of the batch (Thm 3).
        delta: δ(x̃, ũ) = δ1 + δ2 used by the robust operator, broadcastable to [B, U, N]
            ([B, 1, 1] when it is a constant per uncertainty set).
        eps: ε = ε1 + ε2.
        theta_sets: the B uncertainty sets; they share the kernel, only δ differs.
        bounds: per uncertainty set, the :class:`CellBounds` (δ1/δ2 maps) of a nonlinear
            system (None for LTI: constants).
        feedback_gains: [N, m, n] the gain per cell of a nonlinear feedback interface (LTI
            models use the single ``stage2.K``).
        seconds: wall-clock seconds per stage (spec, stage1_stage2, kernel, labels).
        label_status: [k, N] int8 status (NONE/MAY/MUST) of each atom of ``dfa.aps`` per cell.
        to_grid: [n, n] T with z = T x when Σ is full: then ``system`` and ``grid`` are those
            of the whitened coordinates z = L⁻¹x (:mod:`ssr_torch.coordinates`); None otherwise.
        plant_C: with ``to_grid``, the plant's own output map C (y = C x; the controller
            reads its letters from the plant's x with it), else None.
        provenance: per uncertainty set, where Θ came from (the record of a Θ̂ learned from
            data, :func:`ssr_torch.learn.confidence_record`), or None.
        estimate_bytes: the memory plan's estimate of the run's peak (:func:`estimate_bytes`),
            the largest of ``estimate_stages`` (:func:`estimate_stages`).
        peaks: the process's peak resident bytes at the end of each stage
            (:func:`ssr_torch.memory.stage`).
    """

    system: "System"
    grid: Grid
    inputs: np.ndarray
    kernel: Kernel
    dfa: DFA
    successors: torch.Tensor
    delta1: np.ndarray
    stage2: Stage2
    eps: float
    delta: torch.Tensor
    theta_sets: tuple = ()
    bounds: Optional[tuple] = None
    feedback_gains: Optional[torch.Tensor] = None
    seconds: Dict[str, float] = field(default_factory=dict)
    label_status: Optional[torch.Tensor] = None
    to_grid: Optional[np.ndarray] = None
    provenance: Optional[list] = None
    estimate_bytes: Optional[int] = None
    estimate_stages: Dict[str, int] = field(default_factory=dict)
    peaks: Dict[str, int] = field(default_factory=dict)
    plant_C: Optional[np.ndarray] = None


@dataclass
class SynthesisResult:
    """An ``abstraction`` with its value iteration's ``solution``; ``seconds`` and ``peaks``
    (peak resident bytes) per stage, those of the abstraction's stages included."""

    abstraction: Abstraction
    solution: ValueIterationResult
    seconds: Dict[str, float] = field(default_factory=dict)
    peaks: Dict[str, int] = field(default_factory=dict)


@dataclass(frozen=True)
class _Bounds:
    """What stages 1 and 2 give the abstraction (ε, δ and the relation), for either model kind."""

    delta1: np.ndarray  # [B] the largest δ1 per uncertainty set
    stage2: Stage2
    eps: float
    delta: torch.Tensor  # broadcastable to [B, U, N]
    bounds: Optional[tuple] = None  # per set, the CellBounds of a nonlinear model
    gains: Optional[torch.Tensor] = None  # [N, m, n] nonlinear feedback gains


def build_abstraction(
    system: System,
    grid: Grid,
    formula: str,
    regions: Mapping,
    *,
    inputs_per_axis=3,
    options: SsrOptions = SsrOptions(),
    solver: SolverOptions = SolverOptions(),
    theta_sets: Optional[Sequence[ParameterSet]] = None,
    prior: Optional[tuple] = None,
) -> Abstraction:
    """Stages 1 and 2, the DFA and the ε-labels (everything but the value iteration).

    Args:
        system: a :class:`LinearParametricSystem` (Thm 3, constant δ) or a
            :class:`NonlinearParametricSystem` (Thm 4, δ per cell and input).
        grid: the box of states and its cells (for a full Σ, the box in x; the grid is then
            re-made in z = L⁻¹x, :mod:`ssr_torch.coordinates`).
        formula: the scLTL specification (DESIGN §5, §9).
        regions: name → region of every atomic proposition (:func:`ssr_torch.make_regions`).
        inputs_per_axis: levels per input axis of the finite input set Ũ (both bounds included).
        options: ε2, the interface and the bound modes (:class:`SsrOptions`).
        solver: backend, dtype, device and the other kernel knobs (:class:`SolverOptions`).
        theta_sets: a batch of uncertainty sets (default: ``[system.theta_set]``), each holding
            θ0. The nominal model, and so the kernel, is the same for all; δ1 differs, and one
            value iteration solves them all (δ has shape [B, U, N]).
        prior: (ε_r, δ_r) of a relation in front of stage 1 (a reduced-order model's,
            DESIGN §13): Thm 2 adds them to ε and δ (labels and the robust operator).
    Returns:
        the :class:`Abstraction`.
    Raises:
        InputError: naming the field of any input that cannot be used.
    """
    seconds: Dict[str, float] = {}
    if grid.dim != system.state_dim:
        raise InputError("grid.cells", f"has {grid.dim} axes but the state has dimension "
                         f"{system.state_dim}")
    # for a full Σ the grid and the model live in z = L⁻¹x (DESIGN §2)
    plant_C = np.asarray(system.C, dtype=np.float64)
    system, grid, to_grid = grid_coordinates(system, grid)
    dev, dt = torch.device(solver.device), solver.torch_dtype
    theta_sets = tuple(theta_sets) if theta_sets else (system.theta_set,)
    for b, th in enumerate(theta_sets):
        if not th.contains(system.theta0):
            raise InputError("sweep.theta", f"uncertainty set {b} does not contain θ0")

    t = time.perf_counter()
    dfa = spec_dfa(formula, regions)
    aps = dfa.aps
    seconds["spec"] = time.perf_counter() - t

    linear = isinstance(system, LinearParametricSystem)
    if options.K is not None and not linear:
        raise InputError("abstraction.K", "nonlinear systems get a gain per cell; a given K is "
                         "for linear systems")
    budget = options.budget((np.asarray(system.input_hi) - np.asarray(system.input_lo)) / 2.0)
    reserved = 0 if budget is None else budget
    U = input_levels(np.asarray(system.input_lo) + reserved,
                     np.asarray(system.input_hi) - reserved, inputs_per_axis)
    # the run's size; checked once before the means exist and again with the kernel's bytes
    stages = functools.partial(estimate_stages, grid.n_cells, len(U), system.state_dim,
                                 dfa.n_states, batch=len(theta_sets),
                                 active_states=dfa.n_active, atoms=len(aps),
                                 per_input_delta=not linear and options.per_input_bounds,
                                 dtype_bytes=torch.empty((), dtype=dt).element_size(),
                                 cell_bounds=not linear)
    _check_memory(max(stages().values()), solver)
    peaks: Dict[str, int] = {}
    centres = grid.centres(dtype=torch.float64, device=dev)
    u = torch.as_tensor(U, dtype=torch.float64, device=dev)
    with stage("means", seconds, peaks, log, f"{len(U)} inputs × {grid.n_cells} cells"):
        means = nominal_means(system, grid, centres, u)  # [U, N, n]
    if solver.backend not in available():
        raise InputError("solver.backend", f"unknown backend {solver.backend!r}; choose one of "
                         f"{list(available())}")
    knobs = dict(window_mass=solver.window_mass, snap=solver.snap, method=solver.conv_method)
    knobs = {k: v for k, v in knobs.items() if k in options_of(solver.backend)}
    # the kernel's own bytes (its tables, build temporaries, one sweep's correlations), from
    # the means, before it is built
    kernel_bytes = estimate_kernel(solver.backend, grid, means, system.noise,
                                   len(theta_sets) * dfa.n_active, dtype=dt, **knobs)
    planned = stages(kernel=kernel_bytes)
    need = max(planned.values())
    _check_memory(need, solver, kernel_bytes, solver.backend)
    log.info("memory plan: at least %.2f GiB (the %s kernel: %.2f GiB held, %.2f GiB to build, "
             "%.2f GiB per sweep)", need / 2**30, solver.backend, kernel_bytes["static"] / 2**30,
             kernel_bytes["build"] / 2**30, kernel_bytes["prepared"] / 2**30)

    build = _linear_bounds if linear else _nonlinear_bounds
    with stage("stage1_stage2", seconds, peaks, log,
               "δ1 and δ2 (Thms 3–4)" + ("" if linear else " per cell")):
        bd = build(system, grid, centres, u, theta_sets, options, budget, solver.snap_order)
    if prior is not None:  # Thm 2 once more: the plant's relation to this (reduced) model
        bd = dataclasses.replace(bd, eps=bd.eps + float(prior[0]), delta=bd.delta + float(prior[1]))

    with stage("kernel", seconds, peaks, log, f"the {solver.backend} kernel"):
        kernel = make_kernel(solver.backend, grid, means, system.noise, dtype=dt,
                             device=dev, **knobs)
        del means  # [U, N, n] float64: not needed once the kernel holds its index

    with stage("labels", seconds, peaks, log, f"{len(aps)} atoms, {dfa.n_states} DFA states"):
        y, y_err = output_points(system, centres)
        status = ap_status(y, bd.eps + y_err, regions, aps)
        successors = successor_masks(dfa, letter_masks(status)).to(dev)

    return Abstraction(system=system, grid=grid, inputs=U, kernel=kernel, dfa=dfa,
                       successors=successors, delta1=bd.delta1, stage2=bd.stage2, eps=bd.eps,
                       delta=bd.delta.to(dev), theta_sets=theta_sets, bounds=bd.bounds,
                       feedback_gains=bd.gains, seconds=seconds, label_status=status,
                       to_grid=to_grid, estimate_bytes=need, estimate_stages=planned,
                       peaks=peaks, plant_C=None if to_grid is None else plant_C)


def output_points(system, centres: torch.Tensor):
    """(y, r): the outputs y = C x̃ [N, p] of the cell centres and a bound r on the Euclidean
    norm of their rounding error, so that the ε-labels of the ball B_{ε + r}(y) cover the exact
    output's ball (outward rounding: a label is never MUST or NONE by a rounding of Cx̃).

    r = γ_{n+1} max_x̃ ‖|C| |x̃|‖ (each y_i is a dot product of length n, in any order of
    summation); 0 when C = I (y = x̃ exactly).
    """
    y = system.output(centres)
    C = np.asarray(system.C, dtype=np.float64)
    if C.shape[0] == C.shape[1] and np.array_equal(C, np.eye(C.shape[0])):
        return y, 0.0
    u = float(np.finfo(np.float64).eps) / 2
    k = C.shape[1] + 1
    gamma = k * u / (1 - k * u)
    mag = centres.to(torch.float64).abs() @ torch.as_tensor(np.abs(C), dtype=torch.float64,
                                                            device=centres.device).T
    r = float(torch.linalg.vector_norm(mag, dim=-1).max()) if mag.numel() else 0.0
    # ×2: the float64 evaluation of the bound itself; + k subnormal steps: underflow
    return y, 2.0 * gamma * r + 2 * k * float(np.finfo(np.float64).smallest_subnormal)


def _linear_bounds(system, grid, centres, inputs, theta_sets, opts: SsrOptions, budget,
                   snap) -> _Bounds:
    """Thm 3 (δ1 per set, closed form) and the LTI stage 2, with an optional feedback design."""
    delta1 = np.array([delta1_linear(dataclasses.replace(system, theta_set=th))
                       for th in theta_sets])
    if budget is not None and opts.K is None:
        # the design's own exact analysis: its relation shape and, with ε2 given, possibly a
        # smaller ε2 than allowed (a relation shrunk to keep K within the budget)
        _, st2 = feedback_gain_linear(system, grid, opts.eps2, budget, snap, opts.relation_D,
                                      opts.design)
    else:
        st2 = stage2_linear(system, grid, opts.eps2, snap=snap, K=opts.K, D=opts.relation_D,
                            budget=budget)
    eps, delta = compose(0.0, delta1, st2.eps2, st2.delta2)  # Thm 2 (ε1 = 0, Thm 3)
    # [B, 1, 1]: δ is a constant per uncertainty set for LTI models (broadcasts to [B, U, N])
    return _Bounds(delta1, st2, eps, torch.as_tensor(delta, dtype=torch.float64).reshape(-1, 1, 1))


def _nonlinear_bounds(system, grid, centres, inputs, theta_sets, opts: SsrOptions, budget,
                      snap) -> _Bounds:
    """Thm 4 per cell and input: δ1, δ2 over each cell's relation ball, by interval bounds."""
    Q = D = None
    fb = None
    eps2 = opts.eps2
    if budget is not None:
        fb = nonlinear_feedback(system, grid, centres, eps2, budget, snap, opts.relation_D,
                                opts.lqr_weight, opts.design)
        Q, D, rho, r, r_s, eps2 = fb.Q, fb.D, fb.rho, fb.r, fb.r_s, float(eps2)
    else:
        if opts.relation_D is not None:
            Q = relation_metric(system.noise.chol, opts.relation_D)[0]
            D = np.asarray(opts.relation_D, dtype=np.float64)
        rho, eps2, r, r_s = stage2_nonlinear_rho(system, grid, eps2, Q=Q, snap=snap)
    per_set = tuple(cell_bounds(dataclasses.replace(system, theta_set=th), grid, centres, inputs,
                                rho, r, r_s, opts.delta1_mode, opts.per_input_bounds, Q=Q,
                                K_cells=None if fb is None else fb.K_cells,
                                B=None if fb is None else fb.B) for th in theta_sets)
    st2 = Stage2(rho, eps2, float(per_set[0].delta2.max()), r, r_s,
                 float(per_set[0].kappa.max()), D=D, feedback=None if fb is None else fb.feedback)
    # Thm 2 per cell and set: δ = δ1 + δ2, [B, U or 1, N]; ε1 = 0 (Thm 4)
    delta = torch.stack([compose(0.0, cb.delta1, eps2, cb.delta2)[1] for cb in per_set])
    return _Bounds(np.array([float(cb.delta1.max()) for cb in per_set]), st2, st2.eps2, delta,
                   per_set, None if fb is None else fb.K_cells)


#: bytes of model temporaries per block of inputs while the nominal means are computed
_MEANS_BLOCK_BYTES = 2**28


def nominal_means(system, grid: Grid, centres: torch.Tensor, inputs: torch.Tensor) -> torch.Tensor:
    """f0(x̃_n, ũ_u) for every cell and input, [U, N, n]; refuses wrong shapes and NaN/inf.

    Computed over blocks of inputs, so the model's temporaries stay near ``_MEANS_BLOCK_BYTES``
    however large the grid.
    """
    U, N, n = inputs.shape[0], centres.shape[0], system.state_dim
    means = torch.empty(U, N, n, dtype=torch.float64, device=centres.device)
    step = max(1, _MEANS_BLOCK_BYTES // max(1, 8 * N * (n + inputs.shape[1])))
    for a in range(0, U, step):
        k = min(step, U - a)
        try:
            # full leading shapes: model code need not broadcast between its output components
            block = system.nominal_mean(centres[None].expand(k, N, n),
                                        inputs[a:a + k, None, :].expand(k, N, inputs.shape[1]))
        except Exception as err:  # user model code
            raise InputError("system.model", f"f failed on the grid: {err}") from None
        if not isinstance(block, torch.Tensor) or tuple(block.shape) != (k, N, n):
            shape = tuple(block.shape) if isinstance(block, torch.Tensor) else type(block).__name__
            raise InputError("system.model", f"f(x [1, {N}, {n}], u [{U}, 1, m], θ0) must return "
                             f"[{U}, {N}, {n}], got {shape}")
        means[a:a + k] = block
    if not bool(torch.isfinite(means).all()):  # locate the first bad row only then
        bad = ~torch.isfinite(means).all(dim=-1)
        ui, ni = (int(i) for i in torch.nonzero(bad)[0])
        raise InputError("system.model", f"f is not finite at cell {ni} (x = "
                         f"{centres[ni].tolist()}) with input u = {inputs[ui].tolist()}")
    return means


#: bytes per row of a chunk of the interval evaluations of a nonlinear model (f and its n × n
#: Jacobian over a box), BOUND_ROW_BYTES + BOUND_ROW_BYTES_N2 · n²: measured about 3.1 KB a row
#: for Van der Pol (n = 2) and 5.5 KB for the anaesthesia model (n = 3); a model with more
#: operations needs more
BOUND_ROW_BYTES, BOUND_ROW_BYTES_N2 = 1100, 500


def estimate_stages(n_cells: int, n_inputs: int, state_dim: int, dfa_states: int, *,
                    batch: int = 1, active_states: Optional[int] = None,
                    per_input_delta: bool = False, dtype_bytes: int = 8,
                    kernel: Optional[Mapping[str, int]] = None,
                    cell_bounds: bool = False, atoms: int = 0) -> Dict[str, int]:
    """Bytes each stage of a run holds at its peak, before anything large is allocated
    (DESIGN §6); :func:`estimate_bytes` is their maximum.

    * ``means``: the nominal means [U, N, n] float64 and one block of model temporaries;
    * ``stage1_stage2``: the means and δ ([B, U, N] or [B, 1, N]; with ``cell_bounds``, a
      nonlinear model's, also the δ1, δ2 and κ kept per set, each of δ's size, the rows of
      the interval evaluations and one chunk of ``similarity.BOUND_CHUNK`` rows of their
      temporaries, :data:`BOUND_ROW_BYTES` + :data:`BOUND_ROW_BYTES_N2` · n² each);
    * ``kernel``: the means, δ and the kernel's static bytes with its build temporaries
      (without ``kernel``, from :func:`ssr_torch.kernels.estimate_kernel`: only its gather
      index, 8 B per row, as before the means exist);
    * ``labels``: δ, the kernel, the letters [2^k, N] of k atoms with their temporary, and the
      successor masks [Q, Q, N];
    * ``value_iteration``: δ, the kernel, the labels and the iteration's state, one sweep's
      :meth:`Kernel.prepare` peak and the backup's blocks, as
      :func:`ssr_torch.synthesis.plan_memory` counts them with every input in one block.

    Args:
        n_cells, n_inputs, state_dim, dfa_states: N, U, n, Q.
        batch: B, the uncertainty sets solved together.
        active_states: the DFA states iterated (neither accepting nor the sink; default Q).
        atoms: k, the specification's atomic propositions.
        dtype_bytes: the value dtype's size.
    """
    N, U, Q, B = int(n_cells), int(n_inputs), int(dfa_states), int(batch)
    L = B * (Q if active_states is None else int(active_states))
    e = int(dtype_bytes)
    means = 8 * U * N * state_dim
    block = min(_MEANS_BLOCK_BYTES, 3 * means)
    static, build, prepared = ((8 * U * N, 0, 0) if kernel is None else
                               (kernel["static"], kernel["build"], kernel["prepared"]))
    delta = 8 * B * (U if per_input_delta else 1) * N * (4 if cell_bounds else 1)
    # the (cell, input) rows of the interval evaluations and one chunk of their temporaries
    bounds = (16 * U * N * state_dim
              + (BOUND_ROW_BYTES + BOUND_ROW_BYTES_N2 * state_dim ** 2) * min(U * N, BOUND_CHUNK)
              if cell_bounds else 0)
    labels = Q * Q * N
    C = min(N, CELL_CHUNK)
    state = (B * Q * N + 3 * L * N + L * Q * N) * e + 2 * L * N * 8 + B * U * N * e
    blocks = 3 * L * C * U * e
    return {"means": means + block,
            "stage1_stage2": means + delta + bounds,
            "kernel": means + delta + static + build,
            "labels": delta + static + 2 * (1 << int(atoms)) * N + labels,
            "value_iteration": delta + labels + static + state + prepared + blocks}


def estimate_bytes(*args, **kwargs) -> int:
    """The run's peak bytes, the largest of :func:`estimate_stages` (same arguments)."""
    return max(estimate_stages(*args, **kwargs).values())


#: knobs that shrink each backend's own memory, named in the refusal
_KERNEL_KNOBS = {
    "conv": "a smaller solver.snap (s^d phases), a larger solver.window_mass",
    "exact": "solver.backend=conv (the exact backend keeps one factor row per distinct mean)",
    "dense": "solver.backend=conv or exact (dense holds U·N² entries)",
}


def _check_memory(estimate: int, solver: SolverOptions, kernel: Optional[Mapping] = None,
                  backend: str = "") -> None:
    """Refuse a run whose estimate exceeds the budget or the machine's available memory, with
    the estimate, the kernel's share (when known) and the knobs that help."""
    budget, free = solver.budget_bytes, available_bytes()
    limit, what = ((budget, f"solver.memory_budget = {size_text(budget)}")
                   if budget is not None else (free, f"the {size_text(free)} of memory "
                                               "available" if free else ""))
    if limit is not None and estimate > limit:
        share, knobs = "", ""
        if kernel is not None:
            share = (f" (the {backend} kernel: {size_text(kernel['static'])} held, "
                     f"{size_text(kernel['build'])} to build, "
                     f"{size_text(kernel['prepared'])} per sweep)")
            knobs = f"{_KERNEL_KNOBS[backend]}, " if backend in _KERNEL_KNOBS else ""
        raise InputError("solver.memory_budget" if budget is not None else "grid.cells",
                         f"the run needs at least {size_text(estimate)}{share}, more than "
                         f"{what}; fewer cells (grid.cells), fewer inputs "
                         f"(grid.inputs_per_axis), {knobs}solver.dtype=float32 or a larger "
                         "solver.memory_budget help")


def synthesize(abstraction: Abstraction, solver: SolverOptions = SolverOptions(),
               callback=None) -> SynthesisResult:
    """Robust value iteration on an abstraction (Prop. 1).

    Args:
        abstraction: from :func:`build_abstraction`.
        solver: tol, max_iter, memory budget and progress bar (:class:`SolverOptions`).
        callback: called as ``callback(sweep, residual)`` after every sweep, or None; True
            from it stops the iteration with its sound iterate (as ``solver.time_budget``).
    Returns:
        a :class:`SynthesisResult` (the value, policy and satisfaction map in ``solution``).
    """
    dfa = abstraction.dfa
    seconds, peaks = dict(abstraction.seconds), dict(abstraction.peaks)
    with stage("value_iteration", seconds, peaks, log,
               f"{abstraction.grid.n_cells} cells × {len(abstraction.inputs)} inputs × "
               f"{dfa.n_states} DFA states × {len(abstraction.theta_sets)} Θ"):
        sol = robust_value_iteration(
            abstraction.kernel,
            abstraction.successors,
            torch.tensor(dfa.accepting),
            abstraction.delta,
            initial=dfa.initial,
            sink=dfa.sink,
            tol=solver.tol,
            max_iter=int(solver.max_iter),
            memory_budget=solver.budget_bytes,
            progress=solver.progress,
            callback=callback,
            time_budget=solver.time_budget,
        )
    return SynthesisResult(abstraction, sol, seconds, peaks)
