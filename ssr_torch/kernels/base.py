"""The kernel interface, the registry of backends and the rounding bounds they share (the
package :mod:`ssr_torch.kernels` imports the backends, which register themselves here).
"""

from __future__ import annotations

import functools
import math
import inspect
from abc import ABC, abstractmethod
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Callable, Dict, Iterable, Iterator, Type

import numpy as np
import torch

from ..errors import InputError
from ..grid import Grid

__all__ = ["Kernel", "AxisNoise", "axis_noise", "uniform_mass", "standard_mass", "register",
           "make_kernel", "estimate_kernel", "options_of", "available", "axis_factors",
           "full_fp32", "unit_roundoff", "gamma", "factor_error", "edge_error", "compose_errors",
           "AXIS_FACTOR_TEMPS", "axis_factor_temporaries"]

#: absolute error of one float64 ``torch.special.ndtr`` evaluation, in units of u64 = 2^-53:
#: measured ≤ 1 against mpmath on z ∈ [−40, 40] (tests/kernels/test_rounding.py) — torch's ndtr is
#: *absolutely*, not relatively, accurate in the left tail — plus ≤ ½ for the rounding of
#: z = (edge − m)/σ (|Δz| ≤ 2u|z| moves Φ by ≤ 2u·|z|φ(z) ≤ ½u), doubled for safety.
NDTR_ERROR_ULPS = 3.0

#: (backend, op) pairs of the fp32-precision API whose TF32/BF16 modes ``full_fp32`` turns off
_FP32_OPS = (("cuda", "matmul"), ("cuda", "conv"), ("cuda", "rnn"), ("mkldnn", "matmul"),
             ("mkldnn", "conv"))


@contextmanager
def full_fp32() -> Iterator[None]:
    """Run float32 matmuls and convolutions in full IEEE float32 (no TF32, no BF16), then restore.

    The rounding margins (:attr:`Kernel.rounding_margin`) assume IEEE arithmetic; PyTorch runs
    cuDNN convolutions in TF32 by default (10-bit mantissa) and a user may have asked for TF32 or
    BF16 matmuls. Both APIs are set so that they agree (torch ≥ 2.9 raises on a mix):
    the legacy ``torch.set_float32_matmul_precision("highest")`` (= ``cuda.matmul.allow_tf32 =
    False``) and ``cudnn.allow_tf32 = False``, and the per-op ``fp32_precision = "ieee"`` of
    cuda/mkldnn matmul, conv and rnn. On exit every value read on entry is written back (a legacy
    flag that cannot be read because the caller mixed the APIs is left at its full-precision
    value; the per-op values are restored all the same).
    """
    C = torch._C
    get = getattr(C, "_get_fp32_precision_getter", None)
    put = getattr(C, "_set_fp32_precision_setter", None)

    def read(fn):
        try:
            return fn()
        except RuntimeError:  # the caller mixed legacy and per-op settings
            return None

    matmul = read(torch.get_float32_matmul_precision)
    cudnn = read(C._get_cudnn_allow_tf32)
    ops = [get(b, o) for b, o in _FP32_OPS] if get is not None else []
    try:
        torch.set_float32_matmul_precision("highest")
        C._set_cudnn_allow_tf32(False)
        if put is not None:
            for b, o in _FP32_OPS:
                put(b, o, "ieee")
        yield
    finally:
        if matmul is not None:
            torch.set_float32_matmul_precision(matmul)
        if cudnn is not None:
            C._set_cudnn_allow_tf32(cudnn)
        for (b, o), value in zip(_FP32_OPS, ops):
            put(b, o, "none")  # inherit when that reproduces the value read (the default)
            if get(b, o) != value:
                put(b, o, value)


def _in_full_fp32(fn: Callable) -> Callable:
    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        with full_fp32():
            return fn(*args, **kwargs)

    wrapper._full_fp32 = True
    return wrapper


def unit_roundoff(dtype: torch.dtype) -> float:
    """u = 2^-t of a floating dtype (2^-24 for float32, 2^-53 for float64)."""
    return torch.finfo(dtype).eps / 2.0


def gamma(k: int, u: float) -> float:
    """Higham's γ_k = k·u / (1 − k·u) (∞ when k·u ≥ 1): a sum of k products of non-negative
    numbers, in any order and with or without FMA, errs by at most γ_k times its exact value
    (Higham, Accuracy and Stability of Numerical Algorithms, 2nd ed., §3.1, eq. (3.5))."""
    return math.inf if k * u >= 1.0 else k * u / (1.0 - k * u)


def factor_error(k: int) -> float:
    """Bound on Σ_j |F̂_j − F_j| over a row of k float64 factors F̂_j = Φ(b_j) − Φ(a_j).

    Each factor is the difference of two ndtr values, each off by ≤ NDTR_ERROR_ULPS·u64
    absolutely, and the difference is rounded (relative u64, Σ_j F_j ≤ 1); the clamp at 0 and the
    zeros outside a window only move factors towards their exact value or remove mass.
    """
    u64 = unit_roundoff(torch.float64)
    return (2.0 * NDTR_ERROR_ULPS * k + 1.0) * u64


def edge_error(grid: Grid, d: int, scale: float, uniform: bool = False) -> float:
    """Bound on the mass one cell edge of axis d moves in a factor computed on the float edges
    lo + k·h (:meth:`Grid.edges`) instead of the exact lo + (hi − lo)·k/n that define the cells
    (:meth:`Grid.exact_edges`, where Π puts a point): |Δe| ≤ 5u·(|lo| + |hi|) (h, k·h and the
    sum each rounded), and the standardised mass has density ≤ 1/√(2π) (Gaussian) or ½
    (uniform) per unit of z = e/σ. A row of k factors has k + 1 edges."""
    u = unit_roundoff(torch.float64)
    de = 5.0 * u * (abs(float(grid.lo[d])) + abs(float(grid.hi[d])))
    return (0.5 if uniform else 0.3989422804014327) * de / float(scale)


def compose_errors(stages: Iterable[float]) -> float:
    """Error of a chain of contractions X_a = K_a ⋆ X_{a−1} of values in [0, 1].

    If stage a, applied to computed inputs bounded by 1 + E_{a−1}, errs by at most
    s_a·(1 + E_{a−1}) (its rounding and the error of its factors) and its exact factors sum to
    at most 1 (so input errors pass through unamplified), then 1 + E_a ≤ (1 + E_{a−1})(1 + s_a):
    the expectation errs by at most ∏_a (1 + s_a) − 1.
    """
    out = 1.0
    for s in stages:
        out *= 1.0 + s
    return out - 1.0

_REGISTRY: Dict[str, Type["Kernel"]] = {}


def register(name: str) -> Callable[[Type["Kernel"]], Type["Kernel"]]:
    """Class decorator adding a backend to the registry under ``name``."""

    def deco(cls: Type["Kernel"]) -> Type["Kernel"]:
        _REGISTRY[name] = cls
        cls.name = name
        return cls

    return deco


def available() -> tuple:
    """Names of the registered backends."""
    return tuple(sorted(_REGISTRY))


@dataclass(frozen=True)
class AxisNoise:
    """The grid model's noise, independent per axis: w_d = scale_d · v_d with v_d ~ N(0, 1)
    (Gaussian: scale = σ) or v_d ~ U[−1, 1] (``uniform``: scale = the radius r).

    Attributes: scale [d] float64, every entry positive; uniform: the family.
    """

    scale: np.ndarray
    uniform: bool = False

    def __getitem__(self, a: int) -> float:
        return float(self.scale[a])

    def __len__(self) -> int:
        return len(self.scale)

    def mass(self, lo: torch.Tensor, hi: torch.Tensor) -> torch.Tensor:
        """P(lo ≤ v ≤ hi) elementwise for the standardised v (lo ≤ hi): :func:`standard_mass`."""
        return standard_mass(self.uniform)(lo, hi)


def axis_noise(noise) -> AxisNoise:
    """The :class:`AxisNoise` of per-axis standard deviations σ [d] (a Gaussian noise; what
    kernels took before uniform noise), of an :class:`AxisNoise`, of a
    :class:`~ssr_torch.systems.GaussianNoise` with a diagonal Σ, or of a
    :class:`~ssr_torch.systems.UniformNoise`."""
    if isinstance(noise, AxisNoise):
        return noise
    radius = getattr(noise, "radius", None)
    if radius is not None:
        return AxisNoise(np.asarray(radius, dtype=np.float64), True)
    if hasattr(noise, "cov"):
        if not noise.is_diagonal:
            raise ValueError("a kernel's noise has independent axes: whiten a full Σ first "
                             "(ssr_torch.coordinates.grid_coordinates)")
        return AxisNoise(np.asarray(noise.sigma, dtype=np.float64))
    return AxisNoise(np.asarray(noise, dtype=np.float64))


class Kernel(ABC):
    """Expectation operator of the gridded nominal model.

    Args:
        grid: the state grid (N cells, dimension d).
        means: nominal successor means f0(x̃_n, ũ_u), [U, N, d] (float64 recommended).
        sigma: per-axis noise standard deviations [d] (Gaussian), or an :class:`AxisNoise`
            (:func:`axis_noise`: a uniform noise's radii).
        dtype, device: where the value tensors live.

    Attributes:
        n_inputs (U), n_cells (N).
        lost_mass_max: the largest probability mass per row dropped by numerical truncation
            (windows), not counting mass that leaves the grid. Dropping mass is sound.
        terms_per_row: the number of non-zero products summed per expectation, K (the default
            :attr:`expectation_error` of a kernel given by exact matrix entries).

    Every subclass's ``prepare`` and ``gather`` run inside :func:`full_fp32` (wrapped when the
    class is defined), so no matmul or convolution behind a certificate uses TF32.
    """

    name: str = "?"

    def __init_subclass__(cls, **kwargs) -> None:
        super().__init_subclass__(**kwargs)
        for attr in ("prepare", "gather"):
            fn = cls.__dict__.get(attr)
            if fn is not None and not getattr(fn, "__isabstractmethod__", False) \
                    and not getattr(fn, "_full_fp32", False):
                setattr(cls, attr, _in_full_fp32(fn))

    def __init__(self, grid: Grid, means: torch.Tensor, sigma, *, dtype=torch.float64,
                 device=None, **options) -> None:
        if means.ndim != 3 or means.shape[1] != grid.n_cells or means.shape[2] != grid.dim:
            raise ValueError(f"means must be [U, {grid.n_cells}, {grid.dim}], got {tuple(means.shape)}")
        self.grid = grid
        self.noise = axis_noise(sigma)
        self.sigma = self.noise.scale  # per-axis scale: σ, or the radius of a uniform noise
        self.dtype = dtype
        self.device = torch.device(device) if device is not None else means.device
        self.n_inputs = int(means.shape[0])
        self.n_cells = grid.n_cells
        self.lost_mass_max = 0.0
        self.terms_per_row = grid.n_cells

    @property
    def expectation_error(self) -> float:
        """Bound on |computed − exact| of one expectation of values in [0, 1] (exact: the kernel
        of exact Gaussian masses at the float64 means, DESIGN §4).

        Default, for a kernel given by exact entries in its dtype whose rows sum to ≤ 1:
        γ_K with K = ``terms_per_row`` (a sum of K non-negative products, :func:`gamma`).
        Backends override it from their own order of operations.
        """
        return gamma(self.terms_per_row, unit_roundoff(self.dtype))

    @property
    def rounding_margin(self) -> float:
        """m subtracted from every backup, clamp(E − δ − m, 0, 1) (DESIGN §6), so that rounding
        cannot overstate a bound: the expectation error E_err plus the rounding of the
        subtraction itself.

        The backup computes fl(Ê − p) with p = δ + m rounded up in the kernel's dtype. When
        Ê − p ≤ 0 the rounded difference is ≤ 0 too and the clamp gives 0 (sound); otherwise
        0 < Ê − p < Ê ≤ 1 + E_err, so rounding adds at most u·(1 + E_err). The clamp and the max
        over inputs are exact. The sum δ + m is formed in float64 before the upward cast, which
        may lose u64·(δ + m) ≤ 2·u64 (δ ≤ 1; for δ > 1 the backup is 0 anyway). Hence
        m = E_err + u·(1 + E_err) + 2·u64.
        """
        e = self.expectation_error
        return e + unit_roundoff(self.dtype) * (1.0 + e) + 2.0 * unit_roundoff(torch.float64)

    @property
    def element_size(self) -> int:
        return torch.empty((), dtype=self.dtype).element_size()

    @classmethod
    def estimate(cls, grid: Grid, means: torch.Tensor, sigma, L: int, *, dtype=torch.float64,
                 **options) -> Dict[str, int]:
        """Bytes of a kernel of this backend, before it is built (the memory check of
        :func:`ssr_torch.pipeline.build_abstraction` refuses a grid that cannot fit with it).

        Returns:
            ``static`` (what the kernel holds: :meth:`static_bytes`), ``build`` (temporaries of
            the constructor on top of that) and ``prepared`` (:meth:`prepared_bytes` for L
            value vectors). Backends override it; this default counts two value-sized tensors.
        """
        e = torch.empty((), dtype=dtype).element_size()
        return dict(static=0, build=0, prepared=2 * int(L) * grid.n_cells * e)

    def static_bytes(self) -> int:
        """Bytes held by the kernel itself (factors, indices, matrices)."""
        return 0

    def prepared_bytes(self, L: int) -> int:
        """Bytes of :meth:`prepare`'s result (and its peak temporaries) for L value vectors."""
        return 2 * L * self.n_cells * self.element_size

    @abstractmethod
    def prepare(self, values: torch.Tensor):
        """The work of one sweep that all inputs share.

        Args:
            values: [L, N] values on the grid cells, in the kernel's dtype and device.
        Returns:
            an object that :meth:`gather` reads (backend specific).
        """

    @abstractmethod
    def gather(self, prepared, inputs: slice, cells: slice = slice(None)) -> torch.Tensor:
        """Expectations for a contiguous range of inputs and of cells.

        Returns:
            [L, len(inputs), len(cells)]: E[values(x̃⁺) | x̃_n, ũ_u] for u in ``inputs``, n in
            ``cells``.
        """

    def expect(self, values: torch.Tensor, inputs: slice = slice(None)) -> torch.Tensor:
        """E[values(x̃⁺) | x̃_n, ũ_u] (0 is implied for the outside state).

        Args:
            values: [..., N].
            inputs: which inputs (default all).
        Returns:
            [..., U', N] with U' the number of inputs selected.
        """
        lead = values.shape[:-1]
        flat = values.reshape(-1, self.n_cells).to(device=self.device, dtype=self.dtype)
        out = self.gather(self.prepare(flat), inputs, slice(None))
        return out.reshape(*lead, out.shape[-2], self.n_cells)


def take_rows(prepared: torch.Tensor, index: torch.Tensor, inputs: slice, n_inputs: int,
              n_cells: int, cells: slice = slice(None)) -> torch.Tensor:
    """The gather shared by backends whose ``prepare`` yields one value per distinct row.

    Args:
        prepared: [L, S] per value vector; index: [U·N] position in S of every (input, cell) row
            (input-major).
    Returns:
        [L, u1 − u0, c1 − c0] for the inputs in ``inputs`` and the cells in ``cells``.
    """
    u0, u1, _ = inputs.indices(n_inputs)
    c0, c1, _ = cells.indices(n_cells)
    idx = index.view(n_inputs, n_cells)[u0:u1, c0:c1]
    out = prepared.new_empty(prepared.shape[0], u1 - u0, c1 - c0)
    # one flat take per value vector: on the 2-core CPU at load 1.5 it beats one index_select
    # over all vectors (chain 100³, L = 6: 0.063 vs 0.112 s per sweep; BAS 10⁶: 0.20 vs 0.29 s)
    for row, dst in zip(prepared, out):
        torch.take(row, idx, out=dst)
    return out


def options_of(name: str) -> tuple:
    """The keyword options the backend ``name`` takes (besides dtype and device)."""
    params = inspect.signature(_REGISTRY[name].__init__).parameters
    return tuple(p for p, v in params.items()
                 if v.kind == v.KEYWORD_ONLY and p not in ("dtype", "device"))


def _check_options(name: str, kwargs) -> None:
    if name not in _REGISTRY:
        raise InputError("solver.backend", f"unknown backend {name!r}; choose one of {list(available())}")
    takes = options_of(name)
    for key in kwargs:
        if key not in takes and key not in ("dtype", "device"):
            raise InputError(f"solver.{key}", f"is not an option of the {name} backend "
                             f"(it takes {', '.join(takes) or 'none'})")


def estimate_kernel(name: str, grid: Grid, means: torch.Tensor, sigma, L: int,
                    **kwargs) -> Dict[str, int]:
    """:meth:`Kernel.estimate` of the backend ``name``: bytes (``static``, ``build``,
    ``prepared`` for L value vectors) of the kernel :func:`make_kernel` would build from the
    same arguments (``device`` is accepted and ignored)."""
    _check_options(name, kwargs)
    kwargs = {k: v for k, v in kwargs.items() if k != "device"}
    return _REGISTRY[name].estimate(grid, means, axis_noise(sigma), int(L), **kwargs)


def make_kernel(name: str, grid: Grid, means: torch.Tensor, sigma, **kwargs) -> Kernel:
    """Build the backend registered as ``name`` (``solver.backend``).

    Args:
        name: ``exact``, ``conv``, ``dense`` or another registered backend.
        grid: the state grid (N cells).
        means: [U, N, d] nominal successor means f0(x̃_n, ũ_u).
        sigma: [d] per-axis noise standard deviations, or an :class:`AxisNoise`.
        kwargs: ``dtype``, ``device`` and the backend's own options (:func:`options_of`);
            an option the backend does not take is refused, not ignored.
    """
    _check_options(name, kwargs)
    return _REGISTRY[name](grid, means, sigma, **kwargs)


def interval_mass(lo: torch.Tensor, hi: torch.Tensor) -> torch.Tensor:
    """Φ(hi) − Φ(lo) elementwise for lo ≤ hi (the difference of the two values nearer 0 in
    the right tail). Each term errs by ≤ ``NDTR_ERROR_ULPS``·u64 absolutely (torch's ndtr is not
    relatively accurate in the far left tail), which :func:`factor_error` accounts for."""
    upper = torch.special.ndtr(-lo) - torch.special.ndtr(-hi)  # right tail: no cancellation
    lower = torch.special.ndtr(hi) - torch.special.ndtr(lo)
    return torch.where(lo > 0, upper, lower).clamp_(min=0.0)


def uniform_mass(lo: torch.Tensor, hi: torch.Tensor) -> torch.Tensor:
    """F(hi) − F(lo) elementwise for the CDF of U[−1, 1] (lo ≤ hi): (clamp(hi) − clamp(lo))/2
    with clamp to [−1, 1]. The clamp is exact and 1-Lipschitz, so an edge z computed with
    |ẑ − z| ≤ 2u|z| moves the mass by ≤ u·(1 + 2u) (only |z| ≲ 1 matters), and the difference
    rounds by u relative: a row of k factors errs by ≤ (k + 1)·(1 + 2u)·u + u in ℓ1, below
    :func:`factor_error` (k). The shared per-axis bounds of the interval MDP use it too."""
    return ((hi.clamp(-1.0, 1.0) - lo.clamp(-1.0, 1.0)) * 0.5).clamp_(min=0.0)


def standard_mass(uniform: bool = False) -> Callable:
    """P(lo ≤ v ≤ hi) of the standardised noise, elementwise: :func:`interval_mass` (v ~ N(0, 1))
    or :func:`uniform_mass` (v ~ U[−1, 1]); both err by at most :func:`factor_error`'s share
    per edge."""
    return uniform_mass if uniform else interval_mass


#: float64 arrays of one block ([rows, n_d + 1], at most :data:`AXIS_FACTOR_BLOCK` elements)
#: that :func:`axis_factors` holds at its peak (the differences, ``ndtr``'s own temporaries,
#: four times its output, and the two tails), some of which the heap keeps after it returns:
#: 12 measured alone (0.19 GiB for M = 32400, n_d = 60); 8 fits the exact and dense builds'
#: peaks (linear 800²–2000² exact, 60² dense), where not all of them coexist with the rest
AXIS_FACTOR_TEMPS = 8
#: elements per block of :func:`axis_factors` (its temporaries stay bounded on large grids)
AXIS_FACTOR_BLOCK = 1 << 22


def axis_factor_temporaries(rows: int, n: int) -> int:
    """Peak bytes of :func:`axis_factors`' temporaries for ``rows`` means on an axis of n cells."""
    return AXIS_FACTOR_TEMPS * 8 * min(int(rows) * (int(n) + 1),
                                       max(int(n) + 1, AXIS_FACTOR_BLOCK))


def axis_factors(grid: Grid, d: int, mu: torch.Tensor, sigma: float,
                 uniform: bool = False) -> torch.Tensor:
    """Per-axis factors F[i, j] = Φ((b_j − μ_i)/σ) − Φ((a_j − μ_i)/σ), [M, n_d] in float64
    (``uniform``: the mass of [a_j, b_j] under U[μ_i − σ, μ_i + σ], :func:`uniform_mass`),
    in blocks of rows of at most :data:`AXIS_FACTOR_BLOCK` elements (elementwise: the same
    values as one block)."""
    mass = standard_mass(uniform)
    edges = torch.as_tensor(grid.edges(d), dtype=torch.float64, device=mu.device)
    mu = mu.to(torch.float64)
    n = edges.shape[0] - 1
    out = torch.empty(mu.shape[0], n, dtype=torch.float64, device=mu.device)
    step = max(1, AXIS_FACTOR_BLOCK // (n + 1))
    for s in range(0, mu.shape[0], step):
        z = (edges[None, :] - mu[s:s + step, None]) / sigma
        out[s:s + step] = mass(z[:, :-1], z[:, 1:])
    return out
