"""Open-loop chance bounds for linear Gaussian systems: time-indexed conjunctions (DESIGN §15).

The specifications of the ARCH-COMP integrator chain, BAS and anaesthesia benchmarks are
conjunctions of *timed* atoms: ``G[<=4] safe & X[5] target`` asks x_k ∈ safe for k = 0 … 4 and
x_5 ∈ target. For a linear plant x⁺ = A x + B u + E θ + c + w, w ~ N(0, Σ), and an input
sequence U = (u_0, …, u_{N−1}) fixed at t = 0 (open loop), every x_k is Gaussian with mean
μ_k = A^k x0 + Σ_{j<k} A^{k−1−j}(B u_j + E θ + c) and covariance Σ_k = Σ_{i<k} A^i Σ A^iᵀ. A
region is closed, {y : H y ≤ b} with y = C x; each of its rows is g·x ≤ β with g = H_i C. By
Boole's inequality

    P(some timed row fails) ≤ Σ_rows P(g·x_k > β) = Σ_rows Φ((g·μ_k − β) / √(g Σ_k gᵀ)),

and each term grows with g·μ_k, so its supremum over a cell of x0 and over θ ∈ Θ is the term at
the supremum of the affine g·μ_k: Σ_d max(a_d lo_d, a_d hi_d) over the cell and the support
function of Θ (its vertices; an ellipsoid through its bounding box). Hence, for every x0 in the
cell and every θ ∈ Θ, with the same U (it does not read θ):

    P(the specification holds) ≥ 1 − Σ_rows Φ((sup g·μ_k − β) / s_k)           (DESIGN §15)

and the atoms at k = 0 must hold on the whole cell (x0 is not random): a cell where they do not
gets 0. This is SReachTools' "chance-open" bound; here every cell has its own U, chosen by a
batched projected descent on the smooth sum (any U gives a sound bound: the descent only
tightens it), and the bound is evaluated with the coefficients computed in rational
arithmetic, rounded outward, the float evaluation's rounding bounded and Φ raised by a relative
margin (module constants).

The fragment: atoms (positive), ``true``, ``&``, ``X``/``X[k]`` and ``G[<=k]``; disjunctions,
``U``/``F`` (a choice of time), negated atoms (non-convex sets) and unbounded ``G`` are refused
by name. The certificate covers the grid's cells as initial states only (the trajectory is
judged on the continuous state, nothing is gridded after t = 0).
"""

from __future__ import annotations

import dataclasses
import logging
import math
import time
from dataclasses import dataclass
from fractions import Fraction
from pathlib import Path
from typing import Mapping, Optional, Tuple

import numpy as np
import torch

from .errors import InputError
from .grid import Grid
from .rational import dot, down, fractions, sqrt_bounds, up, vec_mat
from .refinement import GridStateController
from .spec.cells import cell_status, region_rows
from .spec.formula import And, Const, Globally, Next, NotProp, Or, Prop, Until, parse
from .spec.labels import MUST
from .systems import GaussianNoise, LinearParametricSystem

__all__ = ["TimedSpec", "parse_timed", "ChanceRows", "chance_rows", "risk_bound",
           "OpenLoopResult", "open_loop_bound", "OpenLoopController", "open_loop_check",
           "require_linear_gaussian"]

log = logging.getLogger("ssr_torch")

FIELD = "spec.formula"
_U = float(np.finfo(np.float64).eps) / 2
#: Φ(z) is evaluated as erfc(−z/√2)/2 (torch's ndtr is (1 + erf)/2, which cancels to 0 below
#: z ≈ −8.3) and raised by this relative margin (its error grows like z²u: 2·10⁻¹³ at
#: z = −37.5, tests/test_openloop.py against mpmath) and by TINY absolute (Φ < 10⁻³⁰⁰ below
#: z = −37.5, where the float result is subnormal)
PHI_MARGIN = 1e-10
TINY = 1e-300
#: a cell's float edges lo + k·h are widened by this fraction of |lo| + |hi| + h per axis
#: (16u): they lie within 4u (|lo| + |hi|) of the exact edges Grid.locate decides with (h
#: rounded once, k·h and lo + k·h once each); 10⁻¹² made cells of 2·10⁻⁸ at 10⁶ vacuous
EDGE_PAD = 16 * _U
#: the descent stops a cell whose step is below this fraction of the input box, or whose
#: smooth risk is below SATURATED
MIN_STEP = 1e-4
SATURATED = 1e-17


@dataclass(frozen=True)
class TimedSpec:
    """A specification that is a conjunction of timed atoms: ``atoms[k]`` must hold at x_k.

    Attributes:
        atoms: per time k = 0 … N, the atom names that must hold at x_k (sorted).
        text: the formula as given.
    """

    atoms: Tuple[Tuple[str, ...], ...]
    text: str

    @property
    def horizon(self) -> int:
        """N: the last time an atom is asked for (the inputs u_0 … u_{N−1} matter)."""
        return len(self.atoms) - 1


def parse_timed(formula: str) -> TimedSpec:
    """The timed atoms of ``formula`` (module doc's fragment), or an InputError on
    ``spec.formula`` naming what the fragment does not take."""
    tree = parse(formula)
    need: dict = {}

    def walk(f, t: int) -> None:
        if isinstance(f, Prop):
            need.setdefault(t, set()).add(f.name)
        elif isinstance(f, Const):
            if not f.value:
                raise InputError(FIELD, f"{formula!r}: 'false' cannot hold: nothing to certify")
        elif isinstance(f, And):
            for a in f.args:
                walk(a, t)
        elif isinstance(f, Next):
            walk(f.arg, t + f.steps)
        elif isinstance(f, Globally):
            for s in range(f.bound + 1):
                walk(f.arg, t + s)
        elif isinstance(f, NotProp):
            raise InputError(FIELD, f"{formula!r}: certificate=openloop takes positive atoms "
                             f"(a region's complement, '!{f.name}', is not convex); "
                             "certificate=imdp or ssr takes it")
        elif isinstance(f, (Or, Until)):
            what = "a disjunction" if isinstance(f, Or) else \
                "F/U (a choice of the time at which an atom holds)"
            raise InputError(FIELD, f"{formula!r}: certificate=openloop takes conjunctions of "
                             f"atoms at fixed times (&, X, X[k], G[<=k]); {what} is for "
                             "certificate=imdp, ssr or best")
        else:  # pragma: no cover - the grammar has no other node
            raise InputError(FIELD, f"{formula!r}: {type(f).__name__} is not in the fragment")

    walk(tree, 0)
    if not need:
        raise InputError(FIELD, f"{formula!r} asks nothing of the state (always true)")
    N = max(need)
    if N == 0:
        raise InputError(FIELD, f"{formula!r} constrains only x0: nothing is random to certify")
    return TimedSpec(tuple(tuple(sorted(need.get(k, ()))) for k in range(N + 1)), formula)


def require_linear_gaussian(system, grid: Optional[Grid] = None) -> None:
    """Refuse by name a plant the open-loop bound does not take: not linear, a noise that is
    not Gaussian (a covariance Σ, or a gain w = G v whose G V Gᵀ may be singular), a grid whose
    axes are not the state's."""
    from .reduction import FullOrderPlant, NoiseGain

    if not isinstance(system, (LinearParametricSystem, FullOrderPlant)):
        raise InputError("system.kind", "certificate=openloop needs a linear system "
                         "(x⁺ = A x + B u + E θ + c + w): the means must be affine in x0, U and θ")
    if not isinstance(system.noise, (GaussianNoise, NoiseGain)):
        raise InputError("system.noise_radius", "certificate=openloop needs a Gaussian noise "
                         "(its bound is the Gaussian tail Φ); a uniform noise is for "
                         "certificate=imdp, ssr or recurrence")
    if grid is not None and grid.dim != system.state_dim:
        raise InputError("grid.cells", f"has {grid.dim} axes but the state has dimension "
                         f"{system.state_dim}")


def _nearest(q: Fraction, k: int) -> float:
    """float(q) for a coefficient of x_k, or a clear error where it leaves the float range."""
    try:
        return float(q)
    except OverflowError:
        raise InputError("system.A", f"a coefficient of x_{k} (g A^i B or g A^k) overflows "
                         "float64: the plant grows too fast over this horizon; shorten the "
                         "specification's horizon") from None


def _row_powers(g: list, beta: Fraction, A: list, Sig: list, N: int) -> tuple:
    """(g, β, w, wsum, qsum) of one region row: w_i = g A^i (i ≤ N) and the prefix sums
    wsum[k] = Σ_{i<k} w_i, qsum[k] = Σ_{i<k} w_i Σ w_iᵀ (= s_k²), exact; computed once per row,
    whatever the times it is asked at."""
    w = [list(g)]
    for _ in range(N):
        w.append(vec_mat(w[-1], A))
    n = len(g)
    wsum, qsum = [[Fraction(0)] * n], [Fraction(0)]
    for i in range(N):
        wsum.append([x + y for x, y in zip(wsum[-1], w[i])])
        qsum.append(qsum[-1] + dot(vec_mat(w[i], Sig), w[i]))
    return g, beta, w, wsum, qsum


def _theta_fractions(theta_set) -> tuple:
    """(lo, hi, vertices or None, max(|lo|, |hi|)) of Θ as exact Fractions, once per
    :func:`chance_rows` (vertices None for a box or an ellipsoid: its bounding box is used)."""
    lo, hi = fractions(theta_set.lo)[0], fractions(theta_set.hi)[0]
    box = theta_set.kind == "ellipsoid" or theta_set.is_box
    verts = None if box else fractions(theta_set.vertices)
    return lo, hi, verts, [max(abs(a), abs(b)) for a, b in zip(lo, hi)]


def _support(theta_q: tuple, e: list) -> Fraction:
    """sup over θ ∈ Θ of e·θ, exactly (``theta_q`` from :func:`_theta_fractions`; a polytope:
    its vertices; an ellipsoid: its bounding box, rounded outwards — sound, not tight)."""
    if not any(e):
        return Fraction(0)
    lo, hi, verts, _ = theta_q
    if verts is None:
        return sum((max(ei * a, ei * b) for ei, a, b in zip(e, lo, hi)), Fraction(0))
    return max(dot(e, v) for v in verts)


@dataclass(frozen=True)
class ChanceRows:
    """The timed rows g·x_k ≤ β of a specification on a plant (R rows, k ≥ 1), each as

        sup_θ g·μ_k = a·x0 + Σ_j b_j·u_j + d,    s_k = √(g Σ_k gᵀ) ∈ [s_lo, s_hi].

    Attributes:
        time: [R] k of each row.
        a: [R, n] float64 (nearest to the exact rationals).
        b: [R, N, m] the coefficients of u_0 … u_{N−1} (0 for j ≥ k).
        d: [R] sup over Θ of the θ and offset terms, rounded up.
        dmag: [R] the magnitude of those terms (|e|·max|θ| + |Σ w_i|·|c|), for the rounding
            bound.
        beta: [R] β rounded down.
        s_lo, s_hi: [R] bounds on the standard deviation of g·x_k.
        never: some row has g = 0 and β < 0 (an atom that holds nowhere): the bound is 0.
        initial: the atoms asked of x0 (k = 0), decided on the cells.
    """

    time: torch.Tensor
    a: torch.Tensor
    b: torch.Tensor
    d: torch.Tensor
    dmag: torch.Tensor
    beta: torch.Tensor
    s_lo: torch.Tensor
    s_hi: torch.Tensor
    never: bool
    initial: Tuple[str, ...]

    @property
    def count(self) -> int:
        return int(self.time.numel())

    def to(self, device) -> "ChanceRows":
        """The same rows with their tensors on ``device``."""
        return dataclasses.replace(self, **{f.name: getattr(self, f.name).to(device)
                                            for f in dataclasses.fields(self)
                                            if isinstance(getattr(self, f.name), torch.Tensor)})


def chance_rows(system, spec: TimedSpec, regions: Mapping) -> ChanceRows:
    """The rows of ``spec`` on ``system`` (a :class:`LinearParametricSystem` with a Gaussian
    noise, or a :class:`~ssr_torch.FullOrderPlant` whose noise is a gain, and its Θ), their
    coefficients exact in rational arithmetic and rounded once."""
    require_linear_gaussian(system)
    A, B, E = fractions(system.A), fractions(system.B), fractions(system.E)
    # Σ as the user gave it: a covariance, or G V Gᵀ of a gain (which may be singular: a row
    # without noise at time k then has s_k = 0 and is decided by its mean, risk_bound)
    noise = system.noise
    Sig = noise.exact_cov() if hasattr(noise, "exact_cov") else fractions(noise.cov)
    c = [Fraction(float(v)) for v in system.offset]
    theta_q = _theta_fractions(system.theta_set)
    n, m, N = len(A), len(B[0]), spec.horizon
    times, a_, b_, d_, dmag_, beta_, slo, shi = [], [], [], [], [], [], [], []
    never = False
    powers: dict = {}  # atom → its rows' _row_powers, once whatever the times asked
    for k in range(1, N + 1):
        for name in spec.atoms[k]:
            if name not in regions:
                raise InputError("spec.regions", f"no region for atomic proposition {name!r}")
            if name not in powers:
                powers[name] = [_row_powers(g, beta, A, Sig, N)
                                for g, beta in region_rows(regions[name], system.C, name)]
            for g, beta, w, wsum, qsum in powers[name]:
                if not any(g):  # 0 ≤ β everywhere or nowhere
                    never |= beta < 0
                    continue
                csum = wsum[k]
                b = np.zeros((N, m))
                for j in range(k):
                    b[j] = [_nearest(q, k) for q in vec_mat(w[k - 1 - j], B)]
                e = vec_mat(csum, E)
                d = _support(theta_q, e) + dot(csum, c)
                # |e|·|θ| + |csum|·|c|: the θ and offset terms may cancel in d, while the
                # float evaluation's error follows their magnitude
                mag = dot([abs(x) for x in e], theta_q[3]) \
                    + dot([abs(x) for x in csum], [abs(y) for y in c])
                lo, hi = sqrt_bounds(qsum[k])
                times.append(k)
                a_.append([_nearest(q, k) for q in w[k]])
                b_.append(b)
                d_.append(up(d))
                dmag_.append(up(mag))
                beta_.append(down(beta))
                slo.append(lo)
                shi.append(hi)
    f64 = dict(dtype=torch.float64)
    return ChanceRows(torch.tensor(times, dtype=torch.long),
                      torch.tensor(np.reshape(a_, (-1, n)), **f64),
                      torch.tensor(np.reshape(b_, (-1, N, m)), **f64),
                      torch.tensor(d_, **f64), torch.tensor(dmag_, **f64),
                      torch.tensor(beta_, **f64),
                      torch.tensor(slo, **f64), torch.tensor(shi, **f64), bool(never),
                      spec.atoms[0])


def _phi(z: torch.Tensor) -> torch.Tensor:
    """Φ(z), accurate in the lower tail (:data:`PHI_MARGIN`)."""
    return 0.5 * torch.special.erfc(z * (-1.0 / math.sqrt(2.0)))


def _cell_sup(a: torch.Tensor, lo: torch.Tensor, hi: torch.Tensor) -> tuple:
    """sup over the boxes [lo, hi] ([C, n]) of a·x for rows a [R, n]: ([C, R], Σ|a||x| [C, R]),
    as products with the rows' positive and negative parts (a dot product of n terms in any
    summation order is within n·u·Σ|terms|, which the rounding bound covers)."""
    sup = hi @ a.clamp(min=0).T + lo @ a.clamp(max=0).T
    mag = torch.maximum(lo.abs(), hi.abs()) @ a.abs().T
    return sup, mag


def risk_bound(rows: ChanceRows, lo: torch.Tensor, hi: torch.Tensor, U: torch.Tensor
               ) -> torch.Tensor:
    """[C] a sound upper bound of Σ_rows sup_{x0 ∈ cell, θ ∈ Θ} P(g·x_k > β) under the input
    sequences U [C, N, m] from the cells [lo, hi] ([C, n] each, already padded): the float
    evaluation's rounding is bounded by γ·Σ|terms| (γ = 4 (n + N m + 4) u; the θ and offset
    terms by their magnitude before they cancel), the quotient and Φ
    rounded up (module doc)."""
    n = rows.a.shape[1]
    N, m = rows.b.shape[1], rows.b.shape[2]
    gamma = 4 * (n + N * m + 4) * _U
    sup, mag = _cell_sup(rows.a, lo, hi)
    bu = torch.einsum("rjm,cjm->cr", rows.b, U)
    bmag = torch.einsum("rjm,cjm->cr", rows.b.abs(), U.abs())
    tol = gamma * (mag + bmag + rows.d.abs() + rows.dmag + rows.beta.abs()) + TINY
    num = sup + bu + rows.d + tol - rows.beta
    z = torch.where(num <= 0, num / rows.s_hi, num / rows.s_lo)
    z = torch.where(torch.isfinite(z), z + 2 * _U * z.abs(), z)  # ±∞ (s tiny) stays
    # s_k = 0 (a singular noise gain): g·x_k is its mean, the row fails surely where num > 0
    # (z = +∞ above) and never where num ≤ 0 (0/0 there)
    z = torch.where((num <= 0) & (rows.s_hi == 0), torch.full_like(z, -math.inf), z)
    p = _phi(z) * (1 + PHI_MARGIN) + TINY
    R = rows.count
    return p.sum(-1) * (1 + 2 * (R + 2) * _U)


def _smooth(rows: ChanceRows, sup: torch.Tensor, U: torch.Tensor) -> tuple:
    """(S [C], ∂S/∂U [C, N, m]) of the descent's objective Σ Φ((sup + b·U + d − β)/s)."""
    s = ((rows.s_lo + rows.s_hi) / 2).clamp(min=1e-300)  # s_k = 0: a step, no gradient
    z = (sup + torch.einsum("rjm,cjm->cr", rows.b, U) + rows.d - rows.beta) / s
    S = _phi(z).sum(-1)
    dens = torch.where(rows.s_hi > 0, torch.exp(-0.5 * z * z) / (math.sqrt(2 * math.pi) * s),
                       torch.zeros_like(z))
    return S, torch.einsum("cr,rjm->cjm", dens, rows.b)


def _descend(rows: ChanceRows, sup: torch.Tensor, ulo: torch.Tensor, uhi: torch.Tensor,
             steps: int) -> torch.Tensor:
    """U [C, N, m] lowering the smooth risk: projected, normalised gradient steps with a step
    size per cell (a fraction of the input box: ×1.5 after a step that lowers the risk, ×0.5
    and the step undone otherwise), from the centre of the input box. A cell stops when its
    step falls below :data:`MIN_STEP` or its risk below :data:`SATURATED` (its bound is then
    the float below 1 whatever U does)."""
    C, N, m = sup.shape[0], rows.b.shape[1], rows.b.shape[2]
    width = (uhi - ulo).clamp_min(0)
    U = ((ulo + uhi) / 2).expand(C, N, m).clone()
    S, g = _smooth(rows, sup, U)
    eta = torch.full((C, 1, 1), 0.5, dtype=torch.float64, device=sup.device)
    live = torch.arange(C, device=sup.device)
    for _ in range(steps):
        keep = (eta[:, 0, 0] >= MIN_STEP) & (S >= SATURATED)
        if not bool(keep.all()):
            live, U_l, S, g, eta, sup = (live[keep], U[live[keep]], S[keep], g[keep],
                                         eta[keep], sup[keep])
        else:
            U_l = U[live]
        if not len(live):
            break
        g = torch.where(((U_l <= ulo) & (g > 0)) | ((U_l >= uhi) & (g < 0)), 0.0, g * width)
        scale = g.abs().amax((1, 2), keepdim=True)
        step = torch.where(scale > 0, g / scale.clamp_min(1e-300), 0.0)
        V = torch.minimum(torch.maximum(U_l - eta * step * width, ulo), uhi)
        S2, g2 = _smooth(rows, sup, V)
        ok = S2 < S
        U[live] = torch.where(ok[:, None, None], V, U_l)
        S, g = torch.where(ok, S2, S), torch.where(ok[:, None, None], g2, g)
        eta = torch.where(ok[:, None, None], eta * 1.5, eta * 0.5).clamp(max=1.0)
        eta = torch.where(scale > 0, eta, 0.0)  # no descent direction: a stationary point
    return U


@dataclass(frozen=True)
class OpenLoopResult:
    """The open-loop bound over a grid's cells (DESIGN §15).

    Attributes:
        value: [N_cells] float64, the certified lower bound per initial cell.
        inputs: [N_cells, N, m] the input sequence of each cell (u_k at step k).
        rows: the :class:`ChanceRows` the bound sums.
        initial_ok: [N_cells] bool, the atoms of x0 hold on the whole cell.
        steps: descent steps per cell; seconds: wall time.
    """

    value: torch.Tensor
    inputs: torch.Tensor
    rows: ChanceRows
    initial_ok: torch.Tensor
    steps: int
    seconds: float


def _cell_boxes(grid: Grid, idx, padded: bool = True) -> tuple:
    """([C, n], [C, n]) the boxes of the flat cells ``idx`` between their float edges, widened
    by :data:`EDGE_PAD` unless ``padded`` is False."""
    sub = np.unravel_index(np.asarray(idx), grid.cells)
    lo, hi = [], []
    for d in range(grid.dim):
        e = grid.edges(d)
        pad = EDGE_PAD * (abs(grid.lo[d]) + abs(grid.hi[d]) + grid.width[d]) if padded else 0.0
        lo.append(e[sub[d]] - pad)
        hi.append(e[sub[d] + 1] + pad)
    return (torch.as_tensor(np.stack(lo, -1), dtype=torch.float64),
            torch.as_tensor(np.stack(hi, -1), dtype=torch.float64))


def open_loop_bound(system, grid: Grid, spec: TimedSpec, regions: Mapping, *,
                    steps: int = 200, memory_budget: Optional[int] = None,
                    progress: bool = True, device="cpu") -> OpenLoopResult:
    """The certified open-loop bound of ``spec`` from every cell of ``grid``, for every θ of
    ``system.theta_set`` (module doc), in chunks of cells that fit ``memory_budget`` bytes
    (default 1 GiB), the descent and the bound on ``device`` (float64 always: the rounding
    bound is float64's); the result's tensors are on the CPU."""
    t0 = time.perf_counter()
    require_linear_gaussian(system, grid)
    dev = torch.device(device)
    rows = chance_rows(system, spec, regions).to(dev)
    Nc = grid.n_cells
    N, m = spec.horizon, system.input_dim
    ulo = torch.as_tensor(np.asarray(system.input_lo, dtype=np.float64), device=dev)
    uhi = torch.as_tensor(np.asarray(system.input_hi, dtype=np.float64), device=dev)
    if rows.initial:
        status = cell_status(system.C, grid, regions, rows.initial, initial=True)
        initial_ok = (status == MUST).all(0)
    else:
        initial_ok = torch.ones(Nc, dtype=torch.bool)
    value = torch.zeros(Nc, dtype=torch.float64)
    inputs = ((ulo + uhi) / 2).cpu().expand(Nc, N, m).clone()
    budget = int(memory_budget) if memory_budget else 1 << 30
    # the descent's and the bound's [C, R] temporaries (about 14), U and its gradients
    per_cell = 8 * (14 * max(rows.count, 1) + 8 * N * m + 4 * grid.dim)
    chunk = max(1, min(Nc, budget // per_cell))
    todo = torch.nonzero(initial_ok).reshape(-1) if not rows.never else \
        torch.zeros(0, dtype=torch.long)
    starts = range(0, len(todo), chunk)
    it = starts
    if progress and len(starts) > 1:
        from .memory import progress_range

        it = progress_range(starts, "open-loop bound", "chunk")
    for s in it:
        idx = todo[s:s + chunk]
        lo, hi = (t.to(dev) for t in _cell_boxes(grid, idx))
        if rows.count:
            sup = _cell_sup(rows.a, lo, hi)[0]
            U = _descend(rows, sup, ulo, uhi, int(steps))
            U = torch.where(torch.isnan(U), (ulo + uhi) / 2, U)
            # a NaN would be no bound at all: such a cell is certified 0 (never expected)
            risk = torch.nan_to_num(risk_bound(rows, lo, hi, U), nan=math.inf).cpu()
            U = U.cpu()
        else:
            U = inputs[idx]
            risk = torch.zeros(len(idx), dtype=torch.float64)
        # fl(1 − risk) may round up by half an ulp: one ulp down keeps it a lower bound
        value[idx] = torch.nextafter(1.0 - risk, torch.zeros(())).clamp(min=0.0)
        inputs[idx] = U
    return OpenLoopResult(value, inputs, rows, initial_ok, int(steps),
                          time.perf_counter() - t0)


class OpenLoopController(GridStateController):
    """The open-loop inputs of an :class:`OpenLoopResult` for T closed loops: u_k = U[cell of
    x0, k] for k < N, the centre of the input box after (the specification is decided at N).
    """

    format = "ssr_torch.openloop_controller/1"

    def __init__(self, grid: Grid, inputs: torch.Tensor, value: torch.Tensor, formula: str,
                 input_lo, input_hi) -> None:
        super().__init__(grid, formula)
        self.inputs, self.value = inputs, value
        self.fallback_input = torch.as_tensor((np.asarray(input_lo, dtype=np.float64)
                                               + np.asarray(input_hi, dtype=np.float64)) / 2)
        self.t = None

    def reset(self, x0: torch.Tensor) -> None:
        super().reset(x0)
        self.t = 0

    def step(self, x: torch.Tensor) -> torch.Tensor:
        t, self.t = self.t, self.t + 1
        if t >= self.inputs.shape[1]:
            return self.fallback_input.expand(len(self.cell), -1)
        return self.inputs[self.cell, t]

    def save_run(self, folder: Path) -> None:
        """``controller.npz``: the input sequence of every cell and the bound."""
        self._save(folder, inputs=self.inputs.numpy(), value=self.value.numpy())


def _holds_all(names, y: torch.Tensor, regions: Mapping) -> torch.Tensor:
    ok = torch.ones(y.shape[:-1], dtype=torch.bool)
    for name in names:
        ok &= regions[name].contains(y)
    return ok


def open_loop_check(system, controller: OpenLoopController, result: OpenLoopResult,
                    regions: Mapping, spec: TimedSpec, thetas: np.ndarray, *, cells: int = 20,
                    trajectories: int = 500, alpha: float = 0.01, seed: int = 0,
                    inside=None) -> dict:
    """The Monte Carlo check of an open-loop certificate: for each θ, ``trajectories`` loops
    from uniform points of each of ``cells`` cells with a positive bound (half spread over
    the quantiles of the bounds below 1 − 10⁻⁶, where a wrong claim shows in a few loops, the
    rest over all positive bounds), N steps of the true
    plant, every timed atom judged on the states; a check is violated when the one-sided
    (1 − α) Clopper–Pearson upper bound of the success rate is below the cell's bound."""
    from .refinement import clopper_pearson_upper, run_loops

    grid, value = controller.grid, result.value
    rng = np.random.default_rng(seed)
    inside = [True] * len(thetas) if inside is None else list(inside)
    pos = torch.nonzero(value > 0).reshape(-1)
    if len(pos) == 0:
        return {"checks": 0, "violations": 0, "worst_margin": None, "per_theta": [],
                "note": "no cell has a positive bound: nothing is claimed"}
    def spread(idx, k):  # k cells at evenly spaced quantiles of the bound over idx
        order = idx[torch.argsort(value[idx])].numpy()
        return order[np.unique(np.linspace(0, len(order) - 1, min(k, len(order))).round()
                               .astype(int))] if k and len(order) else order[:0]

    tight = pos[value[pos] < 1 - 1e-6]  # where a wrong bound would show in a few loops
    first = spread(tight, (cells + 1) // 2)
    rest = np.setdiff1d(pos.numpy(), first)
    chosen = np.concatenate([first, spread(torch.as_tensor(rest), cells - len(first))])
    # points of the cells themselves (not their padding), from their float lower edges
    lo = _cell_boxes(grid, chosen, padded=False)[0].numpy()
    N = spec.horizon
    per_theta, worst, bad_total = [], None, 0
    for i, th in enumerate(np.atleast_2d(thetas)):
        x0 = lo[:, None, :] + rng.uniform(0.0, 1.0, (len(chosen), trajectories, grid.dim)) \
            * grid.width
        x0 = np.minimum(x0, (lo + grid.width * (1 - 1e-12))[:, None, :])
        tr = run_loops(system, controller, torch.as_tensor(x0.reshape(-1, grid.dim)),
                       torch.as_tensor(th), N, seed=seed + 7919 * i)
        y = system.output(tr.x)  # [N + 1, T, p]
        ok = torch.ones(y.shape[1], dtype=torch.bool)
        for k, names in enumerate(spec.atoms):
            if names:
                ok &= _holds_all(names, y[k], regions)
        succ = ok.reshape(len(chosen), trajectories).sum(1).numpy()
        upper = clopper_pearson_upper(succ, trajectories, alpha)
        bound = value[torch.as_tensor(chosen)].numpy()
        margin = upper - bound
        bad = int((margin < 0).sum()) if inside[i] else 0
        bad_total += bad
        if inside[i]:
            worst = float(margin.min()) if worst is None else min(worst, float(margin.min()))
        per_theta.append({"theta": np.asarray(th).tolist(), "inside": bool(inside[i]),
                          "violations": bad, "worst_margin": float(margin.min()),
                          "mean_success": float(succ.mean() / trajectories)})
    counted = [p for p in per_theta if p["inside"]]
    return {"checks": len(counted) * len(chosen), "planned_checks": len(counted) * len(chosen),
            "interrupted": False, "violations": bad_total, "worst_margin": worst,
            "alpha": alpha, "horizon": N, "trajectories": trajectories,
            "cells": [int(c) for c in chosen], "per_theta": per_theta,
            "claim": "P(every timed atom holds) ≥ the cell's bound, for the cell's open-loop "
                     "inputs (Clopper–Pearson upper bound below it refutes)"}
