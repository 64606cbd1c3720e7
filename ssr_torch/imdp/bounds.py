"""The transition bounds of the IMDP (DESIGN §10): mean boxes, their lattice and the interval
kernel built from them.

For every cell n, input u and successor cell j the abstraction holds sound bounds

    P̲(j | n, u) ≤ P(x⁺ ∈ cell j | x, u, θ) ≤ P̄(j | n, u)    for all x ∈ cell n, θ ∈ Θ,

with x⁺ = f(x, u; θ) + w, w ~ N(0, Σ), Σ diagonal (or w uniform on a box, independent axes:
U[−r_d, r_d], with F_d its CDF in place of Φ). The mean f(x, u; θ) ranges over a box
[m̲, m̄] (:func:`mean_boxes`: over cell × bounding box of Θ, in closed form for affine f,
else by the interval arithmetic of :mod:`ssr_torch.intervals`), optionally widened outward to
a lattice (:func:`mean_lattice`), and P = ∏_d p_d(m_d) with
p_d(m) = Φ((b_{j,d} − m)/σ_d) − Φ((a_{j,d} − m)/σ_d). p_d is unimodal in m with its peak at the
centre of j's interval, so over [m̲_d, m̄_d] its minimum is at an end and its maximum at the
clamped centre; products of per-axis bounds bound the product. Per axis only a window of cells
around the mean range is kept; everything else (the rest of the grid and the outside of X) is
one absorbing *outside* state with value 0 and the interval [1 − P̄_R, 1 − P̲_R] ∩ [0, 1],
where P_R is the probability of the window box R (itself bounded per axis like a cell). With
``lump=True`` window slabs whose lower bound is 0 are lumped into the outside state as well
(their upper mass is added to its upper bound): then every listed transition has P̲ > 0, which
Storm's robust model checker needs, and the model solved here is the one exported by
:func:`ssr_torch.storm.export_imdp_drn` (which folds listed successors with P̲ = 0 into its fail
state: exporting a kept kernel gives the lumped model's value, a lower bound of the kept one).
Lumping is sound but loose (nature may send up to P̄ of a neighbour to the value-0 outside), so
the solver's default keeps them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import List, Optional

import numpy as np
import torch

from .. import intervals as I
from ..errors import InputError
from ..validation import number
from ..grid import Grid
from ..kernels.base import axis_noise, standard_mass
from ..kernels.exact import window_halfwidth
from ..memory import progress_range, size_text
from ..options import mean_quantum as mean_quantum_of
from ..synthesis import round_up
from ..systems import LinearDynamics
from .backups import allowed_bytes
from .kernel import IntervalKernel

__all__ = ["mean_boxes", "imdp_bounds", "mean_lattice", "bounds_bytes", "check_bounds_memory",
           "KernelLayout", "kernel_layout", "planning_kernel", "adopt_plans"]

#: elements ([axis-rows, W]) per block of the Gaussian-mass bounds of :func:`imdp_bounds`
BOUND_ELEMENTS = 1 << 20
#: rows per block of the interval evaluation of f
BOUND_CHUNK = 1 << 15


def mean_boxes(system, grid: Grid, inputs: torch.Tensor, *, chunk: int = BOUND_CHUNK):
    """Boxes enclosing f(cell n, u; Θ) for every input and cell: (lo, hi), each [U, N, n].

    Over the cell box, padded by a few ulps of |c| + h/2 + |lo| + |hi| to hold the exact cell,
    × the bounding box of Θ (sound for a polytope Θ too): an affine f in closed form
    (:func:`_affine_mean_boxes`), any other f by :func:`ssr_torch.intervals.bound` in rows of
    ``chunk`` (tight up to the padding where every variable appears once). ``inputs`` [U, m].
    """
    inputs = torch.as_tensor(inputs)
    _check_grid(system, grid)
    if inputs.dim() != 2 or inputs.shape[1] != system.input_dim or not inputs.shape[0]:
        raise InputError("inputs", f"must be [U, {system.input_dim}] (one input a row, U ≥ 1), "
                         f"got shape {tuple(inputs.shape)}")
    if _is_affine(system):
        boxes = _affine_mean_boxes(system, grid, inputs)
        if boxes is not None:
            return boxes
    U, N, n = inputs.shape[0], grid.n_cells, grid.dim
    centres = grid.centres(dtype=torch.float64)
    half = torch.as_tensor(grid.width / 2.0, dtype=torch.float64)
    th = I.Interval(torch.as_tensor(system.theta_set.lo, dtype=torch.float64),
                    torch.as_tensor(system.theta_set.hi, dtype=torch.float64))
    x_rows = centres[None].expand(U, N, n).reshape(U * N, n)
    u_rows = inputs.double().cpu()[:, None].expand(U, N, -1).reshape(U * N, -1)
    lo = torch.empty(U * N, n, dtype=torch.float64)
    hi = torch.empty(U * N, n, dtype=torch.float64)
    for s in range(0, U * N, chunk):
        xs = x_rows[s:s + chunk]
        pad = _cell_pad(grid, xs)
        box = I.Interval(xs - half - pad, xs + half + pad)
        try:
            out = I.bound(lambda x, u, t: system.mean(x, u, t), box, u_rows[s:s + chunk], th)
        except (TypeError, NotImplementedError, AttributeError, ValueError, RuntimeError) as err:
            raise InputError("system.model", "the IMDP abstraction needs f written with "
                             f"ssr_torch.intervals operations (interval evaluation failed: {err})"
                             ) from None
        if tuple(out.shape) != (xs.shape[0], n):
            raise InputError("system.model", f"f on intervals returned shape {tuple(out.shape)}")
        lo[s:s + chunk], hi[s:s + chunk] = out.lo, out.hi
    if not bool(torch.isfinite(lo).all() and torch.isfinite(hi).all()):
        raise InputError("system.model", "f is not finite on some cell (interval bound)")
    return lo.reshape(U, N, n), hi.reshape(U, N, n)


def _check_grid(system, grid: Grid) -> None:
    """Refuse a grid whose dimension is not the state's, by name."""
    if grid.dim != system.state_dim:
        raise InputError("grid.cells", f"has {grid.dim} axes but the state has dimension "
                         f"{system.state_dim}")


def _cell_pad(grid: Grid, xs: torch.Tensor) -> torch.Tensor:
    """[..., n] the few ulps by which :func:`mean_boxes` widens the float cell c ± h/2 around
    the centres ``xs`` to hold the exact cell: c and h are rounded, the true edges are
    lo + k·(hi − lo)/n, and c's rounding follows |lo| + |hi| (not |c|: near 0 a pad of
    |c| + h/2 missed the exact cell by 7·10⁻¹⁶ on [−5, 5]²)."""
    half = torch.as_tensor(grid.width / 2.0, dtype=torch.float64)
    span = torch.as_tensor(np.abs(grid.lo) + np.abs(grid.hi), dtype=torch.float64)
    return 8 * torch.finfo(torch.float64).eps * (xs.abs() + half + span)


def _is_affine(system) -> bool:
    """f = A x + B u + E θ + c (:class:`~ssr_torch.systems.LinearDynamics`, its mean not
    overridden, on the class or the instance): :func:`mean_boxes` then takes
    :func:`_affine_mean_boxes`."""
    return (isinstance(system, LinearDynamics) and type(system).mean is LinearDynamics.mean
            and "mean" not in getattr(system, "__dict__", {}))


def _gamma(k: int) -> float:
    """γ_k = k·u / (1 − k·u), u = 2⁻⁵³: a float64 sum of k products errs by at most γ_k times
    the sum of their magnitudes, in any order of summation, with or without FMA."""
    u = 2.0 ** -53
    return k * u / (1.0 - k * u)


def _affine_mean_boxes(system, grid: Grid, inputs: torch.Tensor):
    """:func:`mean_boxes` of an affine f = A x + B u + E θ + c in closed form, (lo, hi) each
    [U, N, n], or None where it overflows (the interval evaluation then takes the case): over
    the padded cell box c ± r (r = h/2 + the pad of :func:`mean_boxes`) and Θ's bounding box
    θ_c ± r_θ the range is A c + B u + E θ_c + c ± (|A| r + |E| r_θ) exactly (every variable
    appears once), here evaluated in float64 and widened by an a-priori bound of its rounding,
    2·γ_{K+3}·(|A||c| + |B||u| + |E||θ_c| + |c| + |A| r + |E| r_θ) with K the terms of one
    sum, then an ulp outward (DESIGN §10). A, B, E, c, u and the centres are floats, taken as
    exact (as the interval evaluation takes them); the bound assumes IEEE float64 sums,
    fused or not, without flush-to-zero (which the package never sets). A few GEMMs instead of
    the error-free products of :mod:`ssr_torch.intervals` (docs/benchmarks.md)."""
    f64 = torch.float64
    A, B, E = (torch.as_tensor(np.asarray(m, dtype=np.float64)) for m in
               (system.A, system.B, system.E))
    c = torch.as_tensor(np.asarray(system.offset, dtype=np.float64))
    U, N, n = inputs.shape[0], grid.n_cells, grid.dim
    xs = grid.centres(dtype=f64)
    half = torch.as_tensor(grid.width / 2.0, dtype=f64)
    inf = torch.tensor(math.inf, dtype=f64)
    up = lambda t: torch.nextafter(t, inf)  # noqa: E731
    # the interval path's box, xs ± (half + pad); r ≥ half + pad exactly (rounded up twice)
    r = up(up(half + _cell_pad(grid, xs)))
    t_lo = torch.as_tensor(np.asarray(system.theta_set.lo, dtype=np.float64))
    t_hi = torch.as_tensor(np.asarray(system.theta_set.hi, dtype=np.float64))
    t_c = t_lo / 2.0 + t_hi / 2.0  # halves first: no overflow
    r_t = up(torch.maximum(up(t_hi - t_c), up(t_c - t_lo)))  # [t_c ± r_t] ⊇ [t_lo, t_hi]
    u = inputs.double().cpu()
    K = n + u.shape[1] + t_c.shape[0] + 1  # terms of one output's sum
    gain = 2.0 * _gamma(K + 3)
    tiny = 8.0 * (K + 3) * 2.0 ** -1074  # products below the normal range err absolutely
    centre_x, size_x = xs @ A.T, xs.abs() @ A.abs().T  # [N, n]
    radius = r @ A.abs().T + (r_t @ E.abs().T)[None]  # [N, n]
    centre_u = u @ B.T + (t_c @ E.T + c)[None]  # [U, n]
    size_u = u.abs() @ B.abs().T + (t_c.abs() @ E.abs().T + c.abs())[None]
    lo = torch.empty(U, N, n, dtype=f64)
    hi = torch.empty(U, N, n, dtype=f64)
    for k in range(U):
        m = centre_x + centre_u[k]
        err = (size_x + size_u[k] + radius) * gain + tiny
        lo[k] = torch.nextafter(m - radius - err, -inf)
        hi[k] = torch.nextafter(m + radius + err, inf)
    if not bool(torch.isfinite(lo).all() and torch.isfinite(hi).all()):
        return None  # a magnitude sum or the rounding term overflowed
    return lo, hi


def _mass_bounds(a: torch.Tensor, b: torch.Tensor, lo: torch.Tensor, hi: torch.Tensor,
                 sigma: float, slack: torch.Tensor, uniform: bool = False):
    """min and max over m ∈ [lo, hi] of Φ((b − m)/σ) − Φ((a − m)/σ) (``uniform``: of the mass
    of [a, b] under U[m − σ, m + σ], σ the radius), widened by ``slack``.

    Unimodal in m with its peak at (a + b)/2 (for the uniform noise a trapezoid, symmetric
    about it): the minimum is at an end, the maximum at the centre clamped to [lo, hi]
    (a, b [R, W] or [R]; lo, hi broadcastable).
    """
    mass = standard_mass(uniform)

    def p(m):
        return mass((a - m) / sigma, (b - m) / sigma)

    p_lo, p_hi = p(lo), p(hi)
    p_c = p(torch.minimum(torch.maximum((a + b) / 2.0, lo), hi))
    low = (torch.minimum(p_lo, p_hi) - slack).clamp_(min=0.0)
    up = (torch.maximum(torch.maximum(p_lo, p_hi), p_c) + slack).clamp_(max=1.0)
    return low, up


#: float64 numbers per (input, cell) row and state axis that :func:`imdp_bounds` holds at its
#: peak (the mean boxes and their uniques, the window starts, the outside-mass products), and
#: per row besides: measured 290 B a row on linear 300², 243 B on 600² (2 axes)
BOUNDS_PER_AXIS, BOUNDS_PER_ROW = 4, 28
#: float64 temporaries of :data:`BOUND_ELEMENTS` each that one block of :func:`_mass_bounds`
#: holds at its peak (the edges, the three masses with ``ndtr``'s temporaries, the bounds)
BOUND_BLOCK_TEMPS = 20


def bounds_bytes(n_inputs: int, n_cells: int, dim: int) -> int:
    """Estimated peak bytes of :func:`imdp_bounds` (before it allocates anything): the rows'
    arrays and one block of window masses."""
    return 8 * int(n_inputs) * int(n_cells) * (BOUNDS_PER_AXIS * int(dim) + BOUNDS_PER_ROW) \
        + 8 * BOUND_BLOCK_TEMPS * BOUND_ELEMENTS


def check_bounds_memory(n_inputs: int, n_cells: int, dim: int,
                         memory_budget: Optional[int]) -> int:
    """Refuse an IMDP whose transition bounds alone exceed the budget (None: 3/4 of the
    available memory), before they are computed; returns the estimate."""
    need, budget = bounds_bytes(n_inputs, n_cells, dim), allowed_bytes(memory_budget)
    if budget is not None and need > budget:
        raise InputError("solver.memory_budget" if memory_budget is not None else "grid.cells",
                         f"the IMDP's transition bounds need about {size_text(need)} "
                         f"({n_inputs} inputs × {n_cells} cells), more than the "
                         f"{size_text(budget)} allowed; fewer cells (grid.cells), fewer "
                         "inputs (grid.inputs_per_axis) or a larger solver.memory_budget help")
    return need


@dataclass(frozen=True, eq=False)
class KernelLayout:
    """What :func:`imdp_bounds` fixes before it computes a mass (DESIGN §10): the mean boxes
    and, per axis, the axis-row of every (input, cell) row, the windows' starts and width and
    the axis-rows' mean ranges. It is all that :func:`~ssr_torch.imdp.backups.plan_backup`
    reads (:func:`planning_kernel`), so a value iteration that cannot fit is refused before the
    masses are computed.

    Attributes:
        inputs: [U, m] the finite inputs.
        lo, hi: [U·N, n] the mean boxes (on the lattice of ``quantum`` where it is > 0).
        quantum: [n] the lattice in cell widths (0: exact boxes).
        rows: per axis, LongTensor [U·N] → axis-row.
        starts: per axis, LongTensor [R_d] the first window cell of each axis-row.
        windows: per axis, W_d.
        mean_lo, mean_hi: per axis, [R_d] each axis-row's mean range.
        window_mass: the Gaussian mass per axis the windows may leave out.
    """

    inputs: np.ndarray
    lo: torch.Tensor
    hi: torch.Tensor
    quantum: np.ndarray
    rows: List[torch.Tensor]
    starts: List[torch.Tensor]
    windows: List[int]
    mean_lo: List[torch.Tensor]
    mean_hi: List[torch.Tensor]
    window_mass: float


#: rows of mean boxes widened to the lattice at a time (:func:`_quantise_outward`)
QUANTISE_ROWS = 1 << 16


def kernel_layout(system, grid: Grid, inputs, *, window_mass: float = 1e-9, device=None,
                  means: Optional[tuple] = None, mean_quantum=0.0) -> KernelLayout:
    """The :class:`KernelLayout` of :func:`imdp_bounds` (arguments as there): the mean boxes
    (:func:`mean_boxes`, then the lattice) and per axis the distinct (m̲_d, m̄_d) pairs, each an
    axis-row whose window holds the cells within the noise's reach of its mean range."""
    noise = system.noise
    if not noise.is_diagonal:
        raise InputError("system.noise_cov", "the IMDP bounds need a diagonal covariance "
                         "(synthesize_imdp builds those of a full Σ in z = L⁻¹x)")
    _check_grid(system, grid)
    number("solver.window_mass", window_mass, lo=0.0, hi=1.0, lo_open=True, hi_open=True)
    dev = torch.device(device) if device is not None else torch.device("cpu")
    u = torch.as_tensor(np.asarray(inputs), dtype=torch.float64)
    U, N, n = u.shape[0], grid.n_cells, grid.dim
    lo, hi = mean_boxes(system, grid, u) if means is None else means
    lo = lo.reshape(U * N, n).to(dev, torch.float64)
    hi = hi.reshape(U * N, n).to(dev, torch.float64)
    quantum = mean_lattice(grid, mean_quantum)
    if np.any(quantum > 0):
        lo, hi = _quantise_outward(lo, hi, grid, quantum)
    axes = axis_noise(noise)
    sigma, uniform = axes.scale, axes.uniform
    h = grid.width
    rows, starts, windows, m_lo, m_hi = [], [], [], [], []
    for d in range(n):
        found = _lattice_rows(lo[:, d], hi[:, d], float(grid.lo[d]),
                              float(grid.width[d] * quantum[d])) if quantum[d] > 0 else None
        if found is None:
            # distinct (m̲_d, m̄_d) pairs: two 1-D uniques and one of the combined code
            vlo, ilo = torch.unique(lo[:, d], return_inverse=True)
            vhi, ihi = torch.unique(hi[:, d], return_inverse=True)
            code, inv = torch.unique(ilo * len(vhi) + ihi, return_inverse=True)
            mlo, mhi = vlo[code // len(vhi)], vhi[code % len(vhi)]
        else:
            inv, mlo, mhi = found
        nd = grid.cells[d]
        # a uniform noise's window holds its whole support [m̲ − r, m̄ + r] (one cell spare),
        # capped at the axis (a huge radius)
        w = min(nd, window_halfwidth(float(sigma[d]), float(h[d]), window_mass / n, uniform))
        k_lo = torch.floor((mlo - grid.lo[d]) / h[d]).long() - w
        k_hi = torch.floor((mhi - grid.lo[d]) / h[d]).long() + w
        W = int(min(nd, max(1, int((k_hi - k_lo).max()) + 1)))
        rows.append(inv)
        starts.append(k_lo.clamp(min=0, max=nd - W))
        windows.append(W)
        m_lo.append(mlo)
        m_hi.append(mhi)
    return KernelLayout(np.asarray(inputs, dtype=np.float64), lo, hi, quantum, rows, starts,
                        windows, m_lo, m_hi, float(window_mass))


#: the most codes (lattice positions × box widths) :func:`_lattice_rows` marks, as a multiple
#: of the rows (beyond it the sorting uniques are cheaper)
LATTICE_CODES = 4


def _lattice_rows(lo: torch.Tensor, hi: torch.Tensor, base: float, step: float):
    """The distinct boxes of one axis on the lattice base + k·step (:func:`_quantise_outward`),
    as :func:`kernel_layout`'s uniques give them but without a sort: (inverse [R], m̲ [R_d],
    m̄ [R_d]) in the order of (m̲, m̄), from the boxes' integer codes (k̲, k̄ − k̲) marked in a
    mask of at most :data:`LATTICE_CODES`·R entries; None where that is more. Boxes with one
    code share an axis-row with their hull (the same lattice box, computed once as
    base + k·step and once as a step below: an ulp apart). Lattice positions beyond 2⁵² steps
    (means far off a fine lattice, where its points are not floats) take the uniques too."""
    if not lo.numel():
        return None
    t_lo, t_hi = (lo - base) / step, (hi - base) / step
    if not bool(torch.isfinite(t_lo).all() and torch.isfinite(t_hi).all()) or \
            max(float(t_lo.abs().max()), float(t_hi.abs().max())) > 2.0 ** 52:
        return None
    k_lo, k_hi = torch.round(t_lo).long(), torch.round(t_hi).long()
    width = k_hi - k_lo
    k0, D = int(k_lo.min()), int(width.max()) + 1
    size = (int(k_lo.max()) - k0 + 1) * D
    if size > LATTICE_CODES * lo.numel() + (1 << 16):
        return None
    code = (k_lo - k0) * D + width
    seen = torch.zeros(size, dtype=torch.bool, device=lo.device)
    seen[code] = True
    codes = torch.nonzero(seen).flatten()
    inv = torch.searchsorted(codes, code)
    m_lo = torch.full((codes.shape[0],), math.inf, dtype=lo.dtype, device=lo.device)
    m_hi = torch.full((codes.shape[0],), -math.inf, dtype=lo.dtype, device=lo.device)
    return inv, m_lo.scatter_reduce_(0, inv, lo, "amin"), m_hi.scatter_reduce_(0, inv, hi, "amax")


def planning_kernel(layout: KernelLayout, grid: Grid, *, dtype: torch.dtype = torch.float64,
                    lump: bool = False, axis_orders: int = 2) -> IntervalKernel:
    """An :class:`IntervalKernel` of ``layout`` whose factors and outside bounds are zeros of
    their shapes that hold no memory (stride-0 views of one element): what
    :func:`~ssr_torch.imdp.backups.plan_backup` needs (shapes, window starts, axis-rows; it
    counts tensors by their shapes) before :func:`imdp_bounds` computes the masses. Not a
    kernel to back anything up with. Its contraction plans carry over to the kernel of the
    same layout (:func:`adopt_plans`)."""
    dev = layout.lo.device
    zero = torch.zeros((), dtype=dtype, device=dev)
    UN = layout.lo.shape[0]
    U, n = layout.inputs.shape[0], grid.dim
    factors = [zero.expand(int(s.shape[0]), W) for s, W in zip(layout.starts, layout.windows)]
    return IntervalKernel(grid, layout.inputs, layout.rows, layout.starts, factors, factors,
                          zero.expand(UN), zero.expand(UN), layout.lo.reshape(U, -1, n),
                          layout.hi.reshape(U, -1, n), layout.window_mass, lumped=lump,
                          axis_out_upper=[zero.expand(int(s.shape[0])) for s in layout.starts],
                          mean_quantum=tuple(float(v) for v in layout.quantum),
                          axis_orders=axis_orders)


#: the kernel cache's keys that depend on the rows, starts and windows alone (the tuples of
#: axis-rows and the contraction plans of :func:`~ssr_torch.imdp.plan.contraction_plan`)
LAYOUT_KEYS = (("tuple_counts",), ("axis_plan",), ("axis_plans",))


def adopt_plans(kernel: IntervalKernel, planned: IntervalKernel) -> None:
    """Give ``kernel`` the contraction plans and tuple counts that ``planned`` (its
    :func:`planning_kernel`, same layout and axis orders) has made, instead of remaking
    them (tens of seconds on 10⁷ rows)."""
    if planned._plan is not None:
        kernel._plan = planned._plan
    for key in LAYOUT_KEYS:
        if key in planned._cache:
            kernel._cache[key] = planned._cache[key]


def imdp_bounds(system, grid: Grid, inputs, *, window_mass: float = 1e-9,
                dtype: torch.dtype = torch.float64, device=None,
                means: Optional[tuple] = None, lump: bool = False,
                mean_quantum=0.0, layout: Optional[KernelLayout] = None) -> IntervalKernel:
    """The IMDP abstraction of ``system`` on ``grid`` with inputs [U, m] (DESIGN §10).

    Args:
        system: a linear or nonlinear parametric system with diagonal Σ or a
            :class:`~ssr_torch.systems.UniformNoise`.
        inputs: [U, m] the finite inputs (e.g. :func:`ssr_torch.grid.input_levels`).
        window_mass: the most Gaussian mass per axis (two tails together, split over the d
            axes) that a window may leave out around the mean range; what it leaves out goes to
            the outside state (sound whatever its value). A uniform noise's windows hold its
            whole support instead.
        means: optional (lo, hi) [U, N, n] mean boxes (default :func:`mean_boxes`).
        lump: move the window slabs whose lower bound is 0 into the outside state (their upper
            mass is added to its upper bound), so that every listed transition has P̲ > 0, as
            Storm's robust model checker needs (:func:`ssr_torch.storm.export_imdp_drn` folds
            them into its fail state itself, so a kept kernel exports as the lumped one).
            Sound but loose: nature may then send that mass to the value-0 outside state
            instead of the neighbouring cells (on the integrator chain at 20³ it turns every
            bound into 0). Off by default; on for the Storm cross-checks.
        mean_quantum: widen each mean box outward to the lattice grid.lo + k·q_d with
            q_d = mean_quantum · h_d (a number or one per axis; 0: exact boxes). Sound, since a
            wider mean range only widens every interval; rows whose widened boxes agree share
            one axis-row, which makes the product backup a few GEMMs (Van der Pol 200²: one
            K = 2 sweep 1.1 s exact, 0.1 s at 1, 0.01 s at 2) and the factors small, at the
            price of looser bounds (Van der Pol 100²: S mean 0.770 exact, 0.721 / 0.673 /
            0.555 at 0.5 / 1 / 2).
        layout: the :func:`kernel_layout` of these arguments, when made already (then
            ``window_mass``, ``device``, ``means`` and ``mean_quantum`` are its).
    Returns:
        the :class:`IntervalKernel`; the bounds are computed in float64 and stored in ``dtype``
        (lower bounds rounded down, upper bounds up).
    """
    if layout is None:
        layout = kernel_layout(system, grid, inputs, window_mass=window_mass, device=device,
                               means=means, mean_quantum=mean_quantum)
    dev = layout.lo.device
    U, N, n = layout.inputs.shape[0], grid.n_cells, grid.dim
    lo, hi, quantum = layout.lo, layout.hi, layout.quantum
    axes = axis_noise(system.noise)  # the per-axis scale (σ, or a uniform noise's radius)
    sigma, uniform = axes.scale, axes.uniform
    eps = torch.finfo(torch.float64).eps
    rows, starts, lowers, uppers, axis_out = [], [], [], [], []
    out_lo_prod = torch.ones(U * N, dtype=torch.float64, device=dev)  # ∏_d max P_R,d
    out_hi_prod = torch.ones(U * N, dtype=torch.float64, device=dev)  # ∏_d min P_R,d
    kept_hi = torch.ones(U * N, dtype=torch.float64, device=dev)  # ∏_d Σ upper (after lumping)
    full_hi = torch.ones(U * N, dtype=torch.float64, device=dev)  # ∏_d Σ upper (before)
    for d in range(n):
        inv, start, W = layout.rows[d], layout.starts[d], layout.windows[d]
        mlo, mhi = layout.mean_lo[d], layout.mean_hi[d]
        edges = torch.as_tensor(grid.edges(d), dtype=torch.float64, device=dev)
        # rounding of the edges, of the means and of Φ: absolute slack on each factor
        scale = float(edges.abs().max()) + float(torch.maximum(mlo.abs(), mhi.abs()).max())
        slack = torch.tensor(eps * (16.0 + 4.0 * scale / float(sigma[d])), dtype=torch.float64)
        R_d = mlo.shape[0]
        low = torch.empty(R_d, W, dtype=dtype, device=dev)  # stored rounded down
        up = torch.empty(R_d, W, dtype=dtype, device=dev)  # stored rounded up
        up_sum = torch.empty(R_d, dtype=torch.float64, device=dev)  # Σ_w P̄ before lumping
        kept_sum = torch.empty(R_d, dtype=torch.float64, device=dev)  # and after
        lumped_d = torch.zeros_like(mlo)
        step = max(1, BOUND_ELEMENTS // W)  # axis-rows per block: the Φ temporaries stay small
        for a0 in progress_range(range(0, R_d, step), f"IMDP bounds, axis {d + 1} of {n}",
                                 "block"):
            a1 = min(R_d, a0 + step)
            col = start[a0:a1, None] + torch.arange(W, device=dev)
            lo_b, up_b = _mass_bounds(edges[col], edges[col + 1], mlo[a0:a1, None],
                                      mhi[a0:a1, None], float(sigma[d]), slack, uniform)
            up_sum[a0:a1] = up_b.sum(dim=1)
            if lump:  # lump P̲ = 0 slabs into outside
                lumped_d[a0:a1] = torch.where(lo_b > 0, torch.zeros_like(up_b), up_b).sum(dim=1)
                up_b = torch.where(lo_b > 0, up_b, torch.zeros_like(up_b))
            kept_sum[a0:a1] = up_b.sum(dim=1)
            low[a0:a1] = _round_down(lo_b, dtype)
            up[a0:a1] = round_up(up_b, dtype)
        full_hi = full_hi * up_sum[inv]
        kept_hi = kept_hi * kept_sum[inv]
        r_lo, r_hi = _mass_bounds(edges[start], edges[start + W], mlo, mhi, float(sigma[d]),
                                  slack, uniform)
        out_hi_prod = out_hi_prod * r_lo[inv]
        out_lo_prod = out_lo_prod * r_hi[inv]
        # ō_d per axis-row: 1 − (lower bound of the window mass) + the lumped slabs, rounded up
        tiny_d = 8 * (W + 2) * eps
        axis_out.append(round_up((1.0 - r_lo + lumped_d * (1 + tiny_d) + tiny_d).clamp(0.0, 1.0),
                                 dtype))
        rows.append(inv)
        starts.append(start)
        lowers.append(low)
        uppers.append(up)
    tiny = 8 * n * eps
    out_lo = (1.0 - out_lo_prod - tiny).clamp(0.0, 1.0)
    # the lumped slabs' upper mass, rounded up
    lumped = ((full_hi - kept_hi) * (1 + tiny) + tiny).clamp(min=0.0)
    out_hi = (1.0 - out_hi_prod + tiny + lumped).clamp(0.0, 1.0)
    return IntervalKernel(grid, layout.inputs, rows, starts, lowers,
                          uppers, _round_down(out_lo, dtype), round_up(out_hi, dtype),
                          lo.reshape(U, N, n), hi.reshape(U, N, n), layout.window_mass, lumped=lump,
                          axis_out_upper=axis_out, mean_quantum=tuple(float(v) for v in quantum))


def mean_lattice(grid: Grid, mean_quantum) -> np.ndarray:
    """``certificate.mean_quantum`` checked against ``grid``: [n] cell widths per axis.

    Raises:
        InputError: not numbers ≥ 0, the wrong number of entries, or a lattice step too fine
            to be represented beside the grid's coordinates (below 10³ ulps of them) or wider
            than the grid (every box would span it).
    """
    quantum = mean_quantum_of(mean_quantum, grid.dim)
    step = grid.width * quantum
    extent = np.asarray(grid.hi, dtype=np.float64) - np.asarray(grid.lo, dtype=np.float64)
    scale = max(float(np.abs(grid.lo).max()), float(np.abs(grid.hi).max()), 1.0)
    tiny = 1e3 * np.finfo(np.float64).eps * scale
    if not np.all(np.isfinite(step)) or np.any((quantum > 0) & ((step < tiny) | (step > extent))):
        raise InputError("certificate.mean_quantum", f"gives a lattice step of "
                         f"{step.tolist()} (cell widths {grid.width.tolist()}); where not 0 it "
                         f"must lie between {tiny:.3g} (representable beside the grid's "
                         f"coordinates) and the grid's extent {extent.tolist()}")
    return quantum


def _quantise_outward(lo: torch.Tensor, hi: torch.Tensor, grid: Grid, quantum: np.ndarray,
                      chunk: int = QUANTISE_ROWS):
    """The mean boxes [lo, hi] [R, n] widened outward to the lattice grid.lo_d + k·q_d,
    q_d = quantum_d · h_d (``quantum`` from :func:`mean_lattice`; axes with quantum_d = 0 are
    left as they are): the smallest lattice box containing each, up to one lattice step where
    the rounded arithmetic misplaces a point. A last min/max with the input makes containment
    exact whatever the rounding. New tensors, computed ``chunk`` rows at a time."""
    if chunk < 1:
        raise ValueError(f"chunk must be a positive number of rows, got {chunk}")
    base = torch.as_tensor(grid.lo, dtype=torch.float64, device=lo.device)
    q = torch.as_tensor(grid.width * quantum, dtype=torch.float64, device=lo.device)
    on = q > 0
    qs = torch.where(on, q, torch.ones_like(q))
    out_lo, out_hi = torch.empty_like(lo), torch.empty_like(hi)
    # in chunks: full-size temporaries of 10⁷ rows spend most of their time in page faults
    for s in range(0, lo.shape[0], chunk):
        l, h = lo[s:s + chunk], hi[s:s + chunk]
        qlo = torch.floor((l - base) / qs).mul_(qs).add_(base)
        qlo = torch.where(qlo > l, qlo - qs, qlo)
        torch.where(on, torch.minimum(qlo, l), l, out=out_lo[s:s + chunk])
        qhi = torch.ceil((h - base) / qs).mul_(qs).add_(base)
        qhi = torch.where(qhi < h, qhi + qs, qhi)
        torch.where(on, torch.maximum(qhi, h), h, out=out_hi[s:s + chunk])
    return out_lo, out_hi


def _round_down(x: torch.Tensor, dtype: torch.dtype) -> torch.Tensor:
    """Cast to ``dtype`` rounding downwards (lower bounds): the downward twin of
    :func:`ssr_torch.synthesis.round_up`, which rounds the upper bounds."""
    y = x.to(dtype)
    if dtype == x.dtype:
        return y
    bad = y.double() > x
    return torch.where(bad, torch.nextafter(y, torch.full_like(y, -math.inf)), y)
