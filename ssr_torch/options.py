"""Options objects of the pipeline: one immutable dataclass per config group, with its checks.

These are the single source of the defaults: the hydra schema (``ssr_torch.app.config``) is derived
from them, so ``solver.*``, ``abstraction.*`` and ``certificate.*`` default to exactly what the
library does. One options class per certificate (:class:`SsrOptions`, :class:`ImdpOptions`) beside
the kernel and iteration options they share (:class:`SolverOptions`); how the app runs a job
(its torch threads, the limits diagnostics: ``run.*``) is the app's own
(``ssr_torch.app.config.RunConfig``).
"""

from __future__ import annotations

import functools
import re
from dataclasses import dataclass
from typing import Any, Optional

import numpy as np
import torch

from .errors import InputError
from .validation import _DTYPES, device_of, dtype_name, number

__all__ = ["SolverOptions", "SsrOptions", "AbstractionOptions", "ImdpOptions", "OpenLoopOptions",
           "parse_bytes", "mean_quantum"]


@dataclass(frozen=True)
class SolverOptions:
    """Knobs of the kernel and the robust value iteration (``solver.*``; docs/configuration.md).

    Attributes:
        backend: the kernel, ``exact``, ``conv`` or ``dense`` (:func:`ssr_torch.make_kernel`).
        tol: stop when max |V_{l+1} − V_l| < tol (0: run exactly ``max_iter`` sweeps).
        max_iter: the most sweeps.
        device: ``cpu``, ``cuda``, ``cuda:1`` …
        dtype: ``float64`` or ``float32`` (the kernel's rounding margin covers either).
        window_mass: exact/conv: the most probability mass a row's window may drop (sound).
        snap: conv: the snapping order s (means rounded to the lattice h/s).
        conv_method: conv: ``fft``, ``direct`` or ``auto``.
        memory_budget: e.g. ``"4GiB"``: the iteration works in chunks that fit; None: no limit.
        progress: show a progress bar (None: when stderr is a terminal).
        time_budget: seconds one value iteration may run (None: no limit); past them it stops
            after the current sweep and keeps its iterate, a sound lower bound (result.json:
            ``converged`` false, ``stopped_by`` time_budget).
        extrapolate: the interval MDP's value iteration jumps ahead along the residual's
            geometric decay on cyclic parts of the DFA where one backup verifies the jump
            (sound: :class:`ssr_torch.extrapolation.Extrapolation`); False: plain sweeps.
    """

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
    time_budget: Optional[float] = None
    extrapolate: bool = True

    def __post_init__(self) -> None:
        parse_bytes(self.memory_budget)
        if not isinstance(self.extrapolate, bool):
            raise InputError("solver.extrapolate", f"must be true or false, got "
                             f"{self.extrapolate!r}")
        put = functools.partial(object.__setattr__, self)  # plain numbers kept (result.json)
        if self.time_budget is not None:
            put("time_budget", number("solver.time_budget", self.time_budget, lo=0.0,
                                      lo_open=True))
        # a torch dtype or device is kept as its text (result.json writes the options)
        object.__setattr__(self, "dtype", dtype_name("solver.dtype", self.dtype))
        # a residual is at most 1 (values lie in [0, 1]), so a tol of 1 or more stops at once
        put("tol", number("solver.tol", self.tol, lo=0.0, hi=1.0, hi_open=True))
        put("max_iter", number("solver.max_iter", self.max_iter, integer=True, lo=1))
        put("window_mass", number("solver.window_mass", self.window_mass, lo=0.0, hi=1.0,
                                  lo_open=True, hi_open=True))
        put("snap", number("solver.snap", self.snap, integer=True, lo=1))
        for name in ("backend", "conv_method"):
            if not isinstance(getattr(self, name), str):
                raise InputError(f"solver.{name}", f"must be text, got "
                                 f"{type(getattr(self, name)).__name__}")
        if self.progress is not None and not isinstance(self.progress, bool):
            raise InputError("solver.progress", f"must be true, false or null, got "
                             f"{self.progress!r}")
        device_of("solver.device", self.device)
        if isinstance(self.device, torch.device):
            object.__setattr__(self, "device", str(self.device))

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
        m = re.fullmatch(r"\s*([0-9.]+(?:[eE][0-9]+)?)\s*([A-Za-z]*)\s*", str(text))
        if not m or m.group(2).upper() not in _UNITS:
            raise InputError("solver.memory_budget", f"must be a size such as 4GiB or 500MB, got {text!r}")
        value, unit = float(m.group(1)), m.group(2).upper()
    if not value > 0:
        raise InputError("solver.memory_budget", f"must be positive, got {text!r}")
    return int(value * _UNITS[unit])



def mean_quantum(value, dim: Optional[int] = None) -> np.ndarray:
    """``certificate.mean_quantum`` as an array of finite numbers ≥ 0 (one, or one per
    state axis; with ``dim``, broadcast to [dim])."""
    items = value if isinstance(value, (list, tuple)) else [value]
    try:
        if any(isinstance(v, (bool, str, bytes)) for v in items):
            raise TypeError
        q = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise InputError("certificate.mean_quantum", f"must be a number or one per state "
                         f"axis, got {value!r}") from None
    if q.ndim > 1 or not np.all(np.isfinite(q)) or np.any(q < 0):
        raise InputError("certificate.mean_quantum", f"must be finite numbers ≥ 0 (cell "
                         f"widths; 0: exact mean boxes), got {value!r}")
    if dim is not None:
        if q.ndim == 1 and q.shape[0] not in (1, dim):
            raise InputError("certificate.mean_quantum", f"has {q.shape[0]} entries but "
                             f"the state has {dim} axes")
        q = np.broadcast_to(q, (dim,)).copy()
    return q


@dataclass(frozen=True)
class SsrOptions:
    """How the SSR certificate's grid model and its relation are built (``abstraction.*``;
    docs/configuration.md).

    Attributes:
        eps2: ε2 to allow (then δ2 follows); None: the smallest ε2 with δ2 = 0 (LTI only).
        delta1_mode: nonlinear: ``cell`` (sound sup over each cell's relation ball) or
            ``pointwise`` (centre only, uncertified); see :func:`ssr_torch.similarity.cell_bounds`.
        per_input_bounds: nonlinear: bound δ per (cell, input) instead of once per cell.
        interface: ``direct`` (û = ũ) or ``feedback`` (û = ũ + K(x̂ − x̃)).
        feedback: with the feedback interface, the fraction of each input's half range reserved
            for K(x̂ − x̃) (a number or one per input axis, in (0, 1)).
        K: a given gain [m, n] (LTI, feedback interface); None: designed.
        relation_D: the relation's shape D in whitened coordinates; None: the ball (or the
            design's shape with the feedback interface).
        design: how K (and D) are chosen: ``lmi``, ``pinv`` (LTI) or ``lqr`` (nonlinear).
        lqr_weight: nonlinear feedback with ``design="lqr"``: the LQR input weight.
        reduce_to: a linear plant of dimension n certified through a reduced model of this
            dimension k < n (DESIGN §13; the grid then has k axes, the first ones the outputs);
            None: the plant itself is gridded.
        reduce_delta: with reduce_to: δ_r, the per-step probability that the plant's noise
            leaves the truncation ball that the reduced-order relation is invariant for.
        reduce_weight: with reduce_to: the LQR input weight of the error feedback K of the
            interface u = û + Q(x̂ − x̂_r) + K e (smaller: a smaller ε_r, more of U for K e).
        reduce_balance_weight: with reduce_to: the LQR input weight of the loop that is
            balanced and truncated (null: the open loop).
        reduce_input_ref: with reduce_to: the input u_r of the equilibrium the reduced model
            is built around (null: the centre of the input box); the reduced inputs Û are
            centred there.
    """

    eps2: Optional[float] = None
    delta1_mode: str = "cell"
    per_input_bounds: bool = False
    interface: str = "direct"
    feedback: Any = 0.4
    K: Any = None
    relation_D: Any = None
    design: str = "lmi"
    lqr_weight: float = 1000.0
    reduce_to: Optional[int] = None
    reduce_delta: float = 1e-5
    reduce_weight: float = 0.001
    reduce_balance_weight: Optional[float] = 0.3
    reduce_input_ref: Any = None

    def __post_init__(self) -> None:
        if self.eps2 is not None:
            number("abstraction.eps2", self.eps2, lo=0.0, lo_open=True)
        if not isinstance(self.per_input_bounds, bool):
            raise InputError("abstraction.per_input_bounds", f"must be true or false, got "
                             f"{self.per_input_bounds!r}")
        number("abstraction.lqr_weight", self.lqr_weight, lo=0.0, lo_open=True)
        number("abstraction.reduce_delta", self.reduce_delta, lo=0.0, hi=1.0, lo_open=True,
               hi_open=True)
        number("abstraction.reduce_weight", self.reduce_weight, lo=0.0, lo_open=True)
        if self.reduce_balance_weight is not None:
            number("abstraction.reduce_balance_weight", self.reduce_balance_weight, lo=0.0,
                   lo_open=True)
        if self.design not in ("lmi", "pinv", "lqr"):
            raise InputError("abstraction.design", f"must be lmi, pinv (linear) or lqr "
                             f"(nonlinear), got {self.design!r}")
        if self.interface not in ("direct", "feedback"):
            raise InputError("abstraction.interface", f"must be direct or feedback, got "
                             f"{self.interface!r}")
        if self.interface == "feedback":
            try:
                frac = np.asarray(self.feedback, dtype=np.float64)
            except (TypeError, ValueError):
                raise InputError("abstraction.feedback", f"must be a number or one per input "
                                 f"axis, got {self.feedback!r}") from None
            if frac.ndim > 1 or np.any(np.isnan(frac)) or np.any(frac <= 0) or np.any(frac >= 1):
                raise InputError("abstraction.feedback", f"must lie strictly between 0 and 1 "
                                 f"(a fraction of each input's half range), got {self.feedback}: "
                                 "1 leaves no abstract inputs")
        elif self.K is not None:
            raise InputError("abstraction.K", "a gain needs abstraction.interface=feedback")
        if self.reduce_to is not None and (isinstance(self.reduce_to, bool)
                                           or int(self.reduce_to) != self.reduce_to
                                           or self.reduce_to < 1):
            raise InputError("abstraction.reduce_to", f"must be a positive integer (the reduced "
                             f"dimension) or null, got {self.reduce_to!r}")

    def budget(self, half_range: np.ndarray) -> Optional[np.ndarray]:
        """[m] the part of each input's half range reserved for K(x̂ − x̃) (None: direct)."""
        if self.interface != "feedback":
            return None
        return np.broadcast_to(np.asarray(self.feedback, dtype=np.float64),
                               half_range.shape) * half_range


#: the name of :class:`SsrOptions` before the certificates' options became peers (kept so that
#: code written for it runs unchanged; new code names :class:`SsrOptions`)
AbstractionOptions = SsrOptions


@dataclass(frozen=True)
class ImdpOptions:
    """Knobs of the interval-MDP certificate (DESIGN §10; ``certificate.*`` in the config).

    Attributes:
        backup: the robust backup: ``axis`` (exact 1-D O-maximisations axis by axis over the
            product of the axis polytopes: the tightest, at about the cost of ``product``),
            ``sort`` (exact O-maximisation over the joint interval polytope), ``dual`` (a
            sound LP-dual bound with ``levels`` levels), ``product`` (per-axis LP-dual steps
            with ``levels``) or ``auto`` (``axis`` where the DFA has no cycle and its backups
            are affordable by the solver's cost model, else the cheaper of sort and product).
        levels: the levels K of the ``dual`` backup, and of the ``product`` backup where its
            probe sweep shows they matter (it starts with 2).
        mean_quantum: widen every mean box outward to a lattice of this many cell widths (a
            number, or one per state axis; 0: the exact boxes). Sound; rows then share their
            factors (fewer, larger GEMMs, less memory) at the price of looser intervals.
        axis_orders: the axis orders the ``axis`` backup takes the larger bound of: 2 (the
            contraction plan's and a second one, :meth:`IntervalKernel.axis_plans`; at least
            the ``product`` bound) or 1 (only the order of fewest window values: the cheapest,
            as sound, possibly looser).
    """

    backup: str = "auto"
    levels: int = 16
    mean_quantum: Any = 0.0
    axis_orders: int = 2

    def __post_init__(self) -> None:
        if self.backup not in BACKUPS:
            raise InputError("certificate.backup", f"must be one of {', '.join(BACKUPS)}, got "
                             f"{self.backup!r}")
        number("certificate.levels", self.levels, integer=True, lo=1)
        mean_quantum(self.mean_quantum)
        if self.axis_orders not in (1, 2) or isinstance(self.axis_orders, bool):
            raise InputError("certificate.axis_orders", f"must be 1 or 2, got "
                             f"{self.axis_orders!r}")


@dataclass(frozen=True)
class OpenLoopOptions:
    """Knobs of the open-loop chance certificate (DESIGN §15; ``certificate.*``).

    Attributes:
        ascent_steps: openloop: the projected descent steps that choose each cell's input
            sequence (any sequence gives a sound bound; more steps, a tighter one).
    """

    ascent_steps: int = 200

    def __post_init__(self) -> None:
        number("certificate.ascent_steps", self.ascent_steps, integer=True, lo=0)


#: the robust backups of the interval-MDP certificate (``certificate.backup``)
BACKUPS = ("auto", "axis", "sort", "dual", "product")
