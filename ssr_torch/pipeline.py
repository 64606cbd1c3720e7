"""The whole pipeline of DESIGN §1 as one function: model, grid, spec → certified satisfaction map.

    M(θ) --(Thm 1: δ1, ε1 = 0)--> M̂ --(grid: ε2, δ2)--> M̃;  scLTL → DFA;  ε-labels;
    robust value iteration with ε = ε1 + ε2, δ = δ1 + δ2 (Thm 3, Prop. 1).
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass, field
from typing import Dict, Mapping, Optional, Sequence, Union

import numpy as np
import torch

from .errors import InputError
from .coordinates import whiten, whitened_grid
from .grid import Grid, input_levels
from .kernels import Kernel, make_kernel
from .feedback import feedback_gain_linear, nonlinear_feedback
from .similarity import (Stage2, cell_bounds, compose, delta1_linear, relation_metric,
                         stage2_linear, stage2_nonlinear_rho)
from .spec import DFA, ap_status, atoms, formula_to_dfa, letter_masks, parse, successor_masks
from .synthesis import ValueIterationResult, robust_value_iteration
from .systems import LinearParametricSystem, NonlinearParametricSystem, ParameterSet

System = Union[LinearParametricSystem, NonlinearParametricSystem]

__all__ = ["SolverOptions", "Abstraction", "SynthesisResult", "build_abstraction", "synthesize"]

_DTYPES = {"float64": torch.float64, "float32": torch.float32}


@dataclass(frozen=True)
class SolverOptions:
    """Knobs of the robust value iteration (``solver.*``)."""

    backend: str = "exact"
    tol: float = 1e-6
    max_iter: int = 10_000
    device: str = "cpu"
    dtype: str = "float64"
    window_mass: float = 1e-9
    snap: int = 1
    conv_method: str = "auto"
    memory_budget: Optional[str] = None
    progress: Optional[bool] = None
    limits: bool = True
    threads: Optional[int] = None

    def __post_init__(self) -> None:
        parse_bytes(self.memory_budget)
        if self.dtype not in _DTYPES:
            raise InputError("solver.dtype", f"must be one of {list(_DTYPES)}, got {self.dtype!r}")
        if not (self.tol >= 0):
            raise InputError("solver.tol", f"must be ≥ 0 (0: run exactly max_iter sweeps), got {self.tol}")
        if self.threads is not None and (int(self.threads) != self.threads or self.threads < 1):
            raise InputError("solver.threads", f"must be a positive integer or null, got "
                             f"{self.threads}")
        if int(self.max_iter) != self.max_iter or self.max_iter < 1:
            raise InputError("solver.max_iter", f"must be a positive integer, got {self.max_iter}")
        try:
            dev = torch.device(self.device)
        except RuntimeError:
            raise InputError("solver.device", f"unknown device {self.device!r}") from None
        if dev.type == "cuda" and not torch.cuda.is_available():
            raise InputError("solver.device", "CUDA was asked for but no GPU is available")

    @property
    def torch_dtype(self) -> torch.dtype:
        return _DTYPES[self.dtype]

    @property
    def budget_bytes(self) -> Optional[int]:
        return parse_bytes(self.memory_budget)

    @property
    def snap_order(self) -> Optional[int]:
        """The snapping order s of the kernel (None for unsnapped backends)."""
        return int(self.snap) if self.backend == "conv" else None


_UNITS = {"": 1, "B": 1, "KB": 10**3, "MB": 10**6, "GB": 10**9, "TB": 10**12,
          "KIB": 2**10, "MIB": 2**20, "GIB": 2**30, "TIB": 2**40}


def parse_bytes(text) -> Optional[int]:
    """'4GiB', '500MB', 1e9 or None → bytes (``solver.memory_budget``)."""
    if text is None:
        return None
    if isinstance(text, (int, float)):
        value, unit = float(text), ""
    else:
        import re

        m = re.fullmatch(r"\s*([0-9.]+(?:[eE][0-9]+)?)\s*([A-Za-z]*)\s*", str(text))
        if not m or m.group(2).upper() not in _UNITS:
            raise InputError("solver.memory_budget", f"must be a size such as 4GiB or 500MB, got {text!r}")
        value, unit = float(m.group(1)), m.group(2).upper()
    if not value > 0:
        raise InputError("solver.memory_budget", f"must be positive, got {text!r}")
    return int(value * _UNITS[unit])


@dataclass
class Abstraction:
    """The grid model M̃ with its DFA product structure and certificate (ε, δ).

    Attributes:
        inputs: [U, m] the finite input set Ũ.
        kernel: expectation operator of M̃.
        dfa: the specification automaton.
        successors: [Q, Q, N] bool, τ̄(q, x̃) from the ε-inflated labels.
        delta1: [B] δ1 per uncertainty set of the batch (Thm 1).
        delta: δ(x̃, ũ) = δ1 + δ2 used by the robust operator, broadcastable to [B, U, N]
            ([B, 1, 1] when it is a constant per uncertainty set).
        eps: ε = ε1 + ε2.
        theta_sets: the B uncertainty sets; they share the kernel, only δ differs.
        bounds: per uncertainty set, the :class:`CellBounds` (δ1/δ2 maps) of a nonlinear
            system (None for LTI: constants).
        feedback_gains: [N, m, n] the gain per cell of a nonlinear feedback interface (LTI
            models use the single ``stage2.K``).
        label_status: [k, N] int8 status (NONE/MAY/MUST) of each atom of ``dfa.aps`` per cell.
        to_grid: [n, n] T with z = T x when Σ is full: then ``system`` and ``grid`` are those
            of the whitened coordinates z = L⁻¹x (:mod:`ssr_torch.coordinates`); None otherwise.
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


@dataclass
class SynthesisResult:
    abstraction: Abstraction
    solution: ValueIterationResult
    seconds: Dict[str, float] = field(default_factory=dict)


def build_abstraction(
    system: System,
    grid: Grid,
    formula: str,
    regions: Mapping,
    inputs_per_axis=3,
    eps2: Optional[float] = None,
    solver: SolverOptions = SolverOptions(),
    theta_sets: Optional[Sequence[ParameterSet]] = None,
    delta1_mode: str = "cell",
    per_input_bounds: bool = False,
    interface: str = "direct",
    feedback=0.4,
    K=None,
    relation_D=None,
    lqr_weight: float = 1e3,
    design: str = "lmi",
) -> Abstraction:
    """Stages 1 and 2, the DFA and the ε-labels (everything but the value iteration).

    Args:
        system: a :class:`LinearParametricSystem` (Thm 1, constant δ) or a
            :class:`NonlinearParametricSystem` (Thm 2, δ per cell and input).
        theta_sets: a batch of uncertainty sets (default: ``[system.theta_set]``), each holding
            θ0. The nominal model, and so the kernel, is the same for all; δ1 differs, and one
            value iteration solves them all (δ has shape [B, U, N]).
        delta1_mode, per_input_bounds: nonlinear systems only, see
            :func:`ssr_torch.similarity.cell_bounds`.
        interface: ``direct`` (û = ũ) or ``feedback`` (û = ũ + K(x̂ − x̃)): the fraction
            ``feedback`` of each input's half range is reserved for K(x̂ − x̃) and the abstract
            inputs are gridded on the rest. LTI: one K, given or chosen
            (:func:`ssr_torch.feedback.feedback_gain_linear`); input-affine nonlinear models:
            a K per cell and a relation shape (:func:`ssr_torch.feedback.nonlinear_feedback`).
        relation_D: the shape D of the relation ‖x̂ − x̃‖_M ≤ ρ in whitened coordinates
            (None: the ball, or the design's shape with a feedback interface).
        lqr_weight: nonlinear feedback with ``design="lqr"``: the LQR input weight.
        design: how K (and D, unless given) are chosen: ``lmi`` (the convex program, default),
            ``pinv`` (LTI) or ``lqr`` (nonlinear); see :mod:`ssr_torch.feedback`.
    """
    seconds: Dict[str, float] = {}
    if grid.dim != system.state_dim:
        raise InputError("grid.cells", f"has {grid.dim} axes but the state has dimension "
                         f"{system.state_dim}")
    to_grid = None
    if not system.noise.is_diagonal:  # the grid and the model live in z = L⁻¹x (DESIGN §2)
        system, to_grid = whiten(system)
        grid = whitened_grid(grid, to_grid)
    dev, dt = torch.device(solver.device), solver.torch_dtype
    theta_sets = tuple(theta_sets) if theta_sets else (system.theta_set,)
    for b, th in enumerate(theta_sets):
        if not th.contains(system.theta0):
            raise InputError("sweep.theta", f"uncertainty set {b} does not contain θ0")

    t = time.perf_counter()
    formula_ast = parse(formula)
    aps = atoms(formula_ast)
    missing = [p for p in aps if p not in regions]
    if missing:
        raise InputError("spec.regions", f"atomic proposition {missing[0]!r} has no region "
                         f"(defined: {sorted(regions)})")
    dfa = formula_to_dfa(formula_ast, aps)
    seconds["spec"] = time.perf_counter() - t

    if design not in ("lmi", "pinv", "lqr"):
        raise InputError("abstraction.design", f"must be lmi, pinv (linear) or lqr (nonlinear), "
                         f"got {design!r}")
    if interface not in ("direct", "feedback"):
        raise InputError("abstraction.interface", f"must be direct or feedback, got {interface!r}")
    half = (np.asarray(system.input_hi) - np.asarray(system.input_lo)) / 2.0
    budget = None
    if interface == "feedback":
        frac = np.broadcast_to(np.asarray(feedback, dtype=np.float64), half.shape)
        if np.any(frac <= 0) or np.any(frac >= 1):
            raise InputError("abstraction.feedback", f"must lie strictly between 0 and 1 (a "
                             f"fraction of each input's half range), got {feedback}: "
                             "1 leaves no abstract inputs")
        budget = frac * half
    elif K is not None:
        raise InputError("abstraction.K", "a gain needs abstraction.interface=feedback")
    if K is not None and not isinstance(system, LinearParametricSystem):
        raise InputError("abstraction.K", "nonlinear systems get a gain per cell; a given K is "
                         "for linear systems")
    lo_u = np.asarray(system.input_lo) + (0 if budget is None else budget)
    hi_u = np.asarray(system.input_hi) - (0 if budget is None else budget)
    U = input_levels(lo_u, hi_u, inputs_per_axis)
    centres = grid.centres(dtype=torch.float64, device=dev)
    u = torch.as_tensor(U, dtype=torch.float64, device=dev)
    means = nominal_means(system, grid, centres, u)  # [U, N, n]

    snap = solver.snap_order
    if isinstance(system, LinearParametricSystem):
        t = time.perf_counter()
        delta1 = np.array([delta1_linear(dataclasses.replace(system, theta_set=th))
                           for th in theta_sets])
        seconds["stage1"] = time.perf_counter() - t
        t = time.perf_counter()
        if budget is not None and K is None:
            # the design's own exact analysis: its relation shape and, with ε2 given, possibly
            # a smaller ε2 than allowed (a relation shrunk to keep K within the budget)
            K, st2 = feedback_gain_linear(system, grid, eps2, budget, snap, relation_D, design)
        else:
            st2 = stage2_linear(system, grid, eps2, snap=snap, K=K, D=relation_D, budget=budget)
        seconds["stage2"] = time.perf_counter() - t
        eps, delta = compose(0.0, delta1, st2.eps2, st2.delta2)  # Thm 3 (ε1 = 0, Thm 1)
        # [B, 1, 1]: δ is a constant per uncertainty set for LTI models (broadcasts to [B, U, N])
        delta = torch.as_tensor(delta, dtype=torch.float64).reshape(-1, 1, 1)
        bounds = gains = None
    else:
        t = time.perf_counter()
        Q = K_cells = B_in = D = feedback_max = None
        if budget is not None:
            D, Q, K_cells, B_in, rho, r, r_s, feedback_max = nonlinear_feedback(
                system, grid, centres, eps2, budget, snap, relation_D, lqr_weight, design)
            eps2 = float(eps2)
        else:
            if relation_D is not None:
                Q = relation_metric(system.noise.chol, relation_D)[0]
                D = np.asarray(relation_D, dtype=np.float64)
            rho, eps2, r, r_s = stage2_nonlinear_rho(system, grid, eps2, Q=Q, snap=snap)
        per_set = [cell_bounds(dataclasses.replace(system, theta_set=th), grid, centres, u, rho,
                               r, r_s, delta1_mode, per_input_bounds, Q=Q, K_cells=K_cells,
                               B=B_in) for th in theta_sets]
        bounds = tuple(per_set)
        seconds["stage1_stage2"] = time.perf_counter() - t
        delta1 = np.array([float(cb.delta1.max()) for cb in per_set])
        st2 = Stage2(rho, eps2, float(per_set[0].delta2.max()), r, r_s,
                     float(per_set[0].kappa.max()), D=D, feedback=feedback_max)
        gains = K_cells
        eps = st2.eps2  # ε1 = 0 (Thm 2)
        # Thm 3 per cell and set: δ = δ1 + δ2, [B, U or 1, N]
        delta = torch.stack([compose(0.0, cb.delta1, eps2, cb.delta2)[1] for cb in per_set])

    t = time.perf_counter()
    kernel = make_kernel(solver.backend, grid, means, system.noise.sigma, dtype=dt, device=dev,
                         window_mass=solver.window_mass, snap=solver.snap,
                         method=solver.conv_method)
    seconds["kernel"] = time.perf_counter() - t

    t = time.perf_counter()
    outputs = system.output(centres)
    status = ap_status(outputs, eps, regions, aps)
    successors = successor_masks(dfa, letter_masks(status)).to(dev)
    seconds["labels"] = time.perf_counter() - t

    return Abstraction(system, grid, U, kernel, dfa, successors, delta1, st2, eps,
                       delta.to(dev), theta_sets, bounds, gains, seconds, label_status=status,
                       to_grid=to_grid)


def nominal_means(system, grid: Grid, centres: torch.Tensor, inputs: torch.Tensor) -> torch.Tensor:
    """f0(x̃_n, ũ_u) for every cell and input, [U, N, n]; refuses wrong shapes and NaN/inf."""
    U, N, n = inputs.shape[0], centres.shape[0], system.state_dim
    try:
        # full leading shapes: model code need not broadcast between its output components
        means = system.nominal_mean(centres[None].expand(U, N, n),
                                    inputs[:, None, :].expand(U, N, inputs.shape[1]))
    except Exception as err:  # user model code
        raise InputError("system.model", f"f failed on the grid: {err}") from None
    if not isinstance(means, torch.Tensor) or tuple(means.shape) != (U, N, n):
        shape = tuple(means.shape) if isinstance(means, torch.Tensor) else type(means).__name__
        raise InputError("system.model", f"f(x [1, {N}, {n}], u [{U}, 1, m], θ0) must return "
                         f"[{U}, {N}, {n}], got {shape}")
    bad = ~torch.isfinite(means).all(dim=-1)
    if bool(bad.any()):
        ui, ni = (int(i) for i in torch.nonzero(bad)[0])
        raise InputError("system.model", f"f is not finite at cell {ni} (x = "
                         f"{centres[ni].tolist()}) with input u = {inputs[ui].tolist()}")
    return means


def synthesize(abstraction: Abstraction, solver: SolverOptions = SolverOptions(),
               callback=None) -> SynthesisResult:
    """Robust value iteration on an abstraction (Prop. 1)."""
    t = time.perf_counter()
    dfa = abstraction.dfa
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
    )
    seconds = dict(abstraction.seconds)
    seconds["value_iteration"] = time.perf_counter() - t
    return SynthesisResult(abstraction, sol, seconds)
