"""Sound interval arithmetic on torch tensors, for bounds over boxes (DESIGN §3, stage 1).

Stage 1 of a nonlinear system needs, at every grid cell, a bound of sup ‖γ(x, u, θ)‖ over a box
of states and a box of parameters, and stage 2 needs bounds of Jacobian norms. This module runs
ordinary vectorised model code on *interval tensors* so that such bounds are guaranteed, not
sampled.

Model code
----------
Write the model once with ``+ - * / **``, indexing, and the functions of this module
(:func:`stack`, :func:`cat`, :func:`sin`, :func:`cos`, :func:`exp`, :func:`log`, :func:`tanh`,
:func:`sqrt`, :func:`abs`, :func:`square`, :func:`minimum`, :func:`maximum`,
:func:`matmul_const`). Each function dispatches on its argument: a :class:`torch.Tensor` gets the
torch op, an :class:`Interval` the interval op and a :class:`DualInterval` (used by
:func:`jacobian_bound`) the forward-mode derivative op, so the same ``f`` runs on all three::

    from ssr_torch import intervals as I

    def f(x, u, theta):                    # x [..., 2], u [..., 1], theta [..., 1]
        x1, x2 = x[..., 0], x[..., 1]
        tau = 0.1
        return I.stack([x1 + tau * x2,
                        x2 + (-x1 + theta[..., 0] * (1 - x1**2) * x2) * tau + u[..., 0]], dim=-1)

    box = I.Interval(lo, hi)               # lo, hi [..., 2]
    I.bound(f, box, u, theta_box)          # Interval [..., 2] enclosing f over the boxes
    I.jacobian_bound(f, box, u, theta_box) # Interval [..., 2, 2] enclosing ∂f/∂x over the boxes

Soundness
---------
Every result encloses the exact real result of the operation applied to every real point of the
(real) argument intervals; this is the *inclusion property*, and it composes, so any expression
built from these operations encloses the exact real expression (the usual interval-arithmetic
over-approximation from repeated variables aside).

Floating-point rounding is handled by *outward rounding*:

* ``+ - * /`` and ``sqrt`` use error-free transformations (Knuth's TwoSum, Dekker's TwoProduct
  with Veltkamp splitting, and the exact remainder of a quotient / square root) to learn the sign
  of the rounding error of each endpoint, then move the endpoint one ulp outward
  (``torch.nextafter(lo, -inf)`` / ``torch.nextafter(hi, +inf)``) only when the rounded value lies
  on the wrong side. This is exactly directed rounding: results that are exact in floating point
  stay exact (a degenerate interval stays degenerate), others are one ulp wide at most per
  endpoint. Where the transformations' preconditions fail (overflow, values near the underflow
  threshold, infinities) the endpoint is moved one ulp outward unconditionally — the standard
  simple trick, sound because IEEE round-to-nearest errs by at most half an ulp.
  This assumes IEEE-754 round-to-nearest ``+ - * / sqrt`` without flush-to-zero, which holds for
  torch's eager CPU and CUDA kernels (not under ``torch.compile`` fast-math or TF32 matmul; no
  matmul is used on intervals — reductions are done with elementwise ops and a pairwise tree).
* ``sum`` (and so :func:`matmul_const` and ``@``) adds pairwise in a tree with the directed
  additions above.
* ``exp log tanh sin cos`` are not correctly rounded in torch; their endpoint values are
  widened by ``8·eps·|value| + tiny`` (``tiny`` the smallest normal number) and then one ulp,
  which covers library errors of up to 8 ulp (SLEEF / CUDA libm are within 1–2 ulp). Integer
  powers ``x**n`` are computed by repeated directed multiplication (not ``torch.pow``), so they
  need no such assumption.
* Python float constants in model code (``tau = 0.1``) are taken as their exact double value;
  when the interval dtype is narrower the constant becomes the tightest enclosing interval of
  that dtype. A plain tensor operand is taken as exact. Arithmetic done on plain tensors/floats
  inside ``f`` before they meet an interval is ordinary rounded arithmetic and not tracked
  (:func:`bound` and :func:`jacobian_bound` turn every tensor argument into a point interval so
  that all arithmetic on arguments is tracked).

NaN never appears in a result: an operation that would produce NaN (``inf - inf``) gives the
endpoint ``-inf``/``+inf`` instead; ``0 · ∞`` in a product counts as 0 (the range of
``[0, 0]·[1, ∞]`` is ``{0}``).

Limitations
-----------
* No comparisons, no ``where``, no data-dependent branching: ``bool(interval)`` raises.
* ``/`` raises :class:`ValueError` when a divisor interval contains 0; :func:`log` and
  :func:`sqrt` raise when the argument has negative points; ``**`` takes non-negative integer
  exponents only.
* :func:`sin`/:func:`cos` return ``[-1, 1]`` for arguments beyond ``|x| > 2**20`` (where the
  endpoint values of torch's libm are not trusted) and for widths ≥ 6.28.
* float32 and float64 are tested; float16/bfloat16 are supported by the formulas but untested.
* Plain interval arithmetic suffers from the dependency problem: ``f(x, θ) − f(x, θ0)`` evaluated
  naively over a box of ``x`` does not cancel the terms that do not depend on θ. Use
  :func:`difference_bound` (a mean-value form) for such differences.
"""

from __future__ import annotations

import builtins
import functools
import math
from typing import Any, Callable, NamedTuple, Optional, Sequence, Tuple, Union

import torch
from torch import Tensor

__all__ = [
    "Interval",
    "DualInterval",
    "bound",
    "jacobian_bound",
    "difference_bound",
    "norm_upper",
    "spectral_norm_upper",
    "hull",
    "stack",
    "cat",
    "sin",
    "cos",
    "exp",
    "log",
    "tanh",
    "sqrt",
    "abs",
    "square",
    "minimum",
    "maximum",
    "matmul_const",
]

_INF = float("inf")
_TRIG_LIMIT = 2.0 ** 20      # beyond this |x| sin/cos give [-1, 1]
_LIB_ULPS = 8.0              # assumed worst error of torch's transcendental functions, in ulps


# --------------------------------------------------------------------------------------------
# Directed rounding primitives on plain tensors
# --------------------------------------------------------------------------------------------

class _Consts(NamedTuple):
    eps: float      # machine epsilon (ulp of 1)
    tiny: float     # smallest positive normal number
    max: float      # largest finite number
    factor: float   # Veltkamp splitting factor 2^ceil(p/2) + 1
    thr: float      # |a·b| at or above which Dekker's TwoProduct is exact (no underflow)


_PRECISION = {torch.float64: 53, torch.float32: 24, torch.float16: 11, torch.bfloat16: 8}


@functools.lru_cache(maxsize=None)
def _consts(dtype: torch.dtype) -> _Consts:
    if dtype not in _PRECISION:
        raise TypeError(f"intervals support real floating dtypes only, got {dtype}")
    fi = torch.finfo(dtype)
    p = _PRECISION[dtype]
    return _Consts(fi.eps, fi.tiny, fi.max, 2.0 ** math.ceil(p / 2) + 1.0, fi.tiny * 2.0 ** (2 * p))


def _down(t: Tensor) -> Tensor:
    """The next float below ``t`` (elementwise)."""
    return torch.nextafter(t, t.new_full((), -_INF))


def _up(t: Tensor) -> Tensor:
    """The next float above ``t`` (elementwise)."""
    return torch.nextafter(t, t.new_full((), _INF))


def _sanitize(lo: Tensor, hi: Tensor) -> Tuple[Tensor, Tensor]:
    """Replace NaN endpoints by -inf (lower) / +inf (upper): always a sound enclosure."""
    return (torch.where(torch.isnan(lo), -_INF, lo), torch.where(torch.isnan(hi), _INF, hi))


def _two_sum(a: Tensor, b: Tensor) -> Tuple[Tensor, Tensor]:
    """s = fl(a + b) and the exact error a + b − s (Knuth); err is non-finite on overflow."""
    s = a + b
    bb = s - a
    err = (a - (s - bb)) + (b - bb)
    return s, err


def _add_down(a: Tensor, b: Tensor) -> Tensor:
    """Largest float ≤ a + b (exact sum), up to one ulp."""
    s, e = _two_sum(a, b)
    return torch.where(e >= 0, s, _down(s))


def _add_up(a: Tensor, b: Tensor) -> Tensor:
    """Smallest float ≥ a + b, up to one ulp."""
    s, e = _two_sum(a, b)
    return torch.where(e <= 0, s, _up(s))


def _split(a: Tensor, factor: float) -> Tuple[Tensor, Tensor]:
    """Veltkamp splitting a = hi + lo with hi, lo of half the precision."""
    c = a * factor
    hi = c - (c - a)
    return hi, a - hi


def _two_prod_split(a: Tensor, a_hi: Tensor, a_lo: Tensor,
                    b: Tensor, b_hi: Tensor, b_lo: Tensor, k: _Consts) -> Tuple[Tensor, Tensor, Tensor]:
    """p = fl(a·b), err = a·b − p (Dekker) and a mask where err is known exact."""
    p = a * b
    err = a_lo * b_lo - (((p - a_hi * b_hi) - a_lo * b_hi) - a_hi * b_lo)
    ok = torch.isfinite(err) & (p.abs() >= k.thr)
    return p, err, ok


def _prod_dir(a: Tensor, b: Tensor, k: _Consts,
              sa: Optional[Tuple[Tensor, Tensor]] = None,
              sb: Optional[Tuple[Tensor, Tensor]] = None) -> Tuple[Tensor, Tensor]:
    """(largest float ≤ a·b, smallest float ≥ a·b); 0·±inf gives (0, 0)."""
    a_hi, a_lo = sa if sa is not None else _split(a, k.factor)
    b_hi, b_lo = sb if sb is not None else _split(b, k.factor)
    p, err, ok = _two_prod_split(a, a_hi, a_lo, b, b_hi, b_lo, k)
    zero = (a == 0) | (b == 0)
    dn = torch.where((ok & (err >= 0)) | zero, p, _down(p))
    up = torch.where((ok & (err <= 0)) | zero, p, _up(p))
    nan = torch.isnan(p)            # only 0·inf (inputs never hold NaN)
    return torch.where(nan, 0.0, dn), torch.where(nan, 0.0, up)


def _mul_down(a: Tensor, b: Tensor) -> Tensor:
    return _prod_dir(a, b, _consts(a.dtype))[0]


def _mul_up(a: Tensor, b: Tensor) -> Tensor:
    return _prod_dir(a, b, _consts(a.dtype))[1]


def _quot_dir(a: Tensor, b: Tensor, k: _Consts) -> Tuple[Tensor, Tensor]:
    """(largest float ≤ a/b, smallest float ≥ a/b) for b ≠ 0."""
    q = a / b
    q_hi, q_lo = _split(q, k.factor)
    b_hi, b_lo = _split(b, k.factor)
    p, err, ok = _two_prod_split(q, q_hi, q_lo, b, b_hi, b_lo, k)
    r = (a - p) - err                         # exact remainder a − q·b has the sign of r
    d = r * torch.sign(b)                     # sign of a/b − q
    ok = ok & torch.isfinite(r) & (q.abs() >= k.tiny)
    exact0 = (a == 0) & torch.isfinite(b)
    dn = torch.where((ok & (d >= 0)) | exact0, q, _down(q))
    up = torch.where((ok & (d <= 0)) | exact0, q, _up(q))
    return dn, up


def _sqrt_dir(a: Tensor, k: _Consts) -> Tuple[Tensor, Tensor]:
    """(largest float ≤ √a, smallest float ≥ √a) for a ≥ 0 (IEEE sqrt is correctly rounded)."""
    s = torch.sqrt(a)
    s_hi, s_lo = _split(s, k.factor)
    p, err, ok = _two_prod_split(s, s_hi, s_lo, s, s_hi, s_lo, k)
    r = (a - p) - err                         # sign of a − s², i.e. of √a − s
    ok = ok & torch.isfinite(r)
    zero = a == 0
    dn = torch.where((ok & (r >= 0)) | zero, s, _down(s))
    up = torch.where((ok & (r <= 0)) | zero, s, _up(s))
    return dn, up


def _widen_lib(v: Tensor, k: _Consts) -> Tuple[Tensor, Tensor]:
    """Enclosure of the exact value of a library function whose computed value is ``v``.

    Assumes the library errs by at most ``_LIB_ULPS`` ulps: [v − δ, v + δ] with
    δ = 8·eps·|v| + tiny, each endpoint then moved one ulp outward. Infinite values: a computed
    +inf has a true value of at least max/2 (lower end max/2), a computed −inf at most −max/2.
    """
    delta = (_LIB_ULPS * k.eps) * v.abs() + k.tiny
    finite = torch.isfinite(v)
    lo = torch.where(finite, _down(v - delta), torch.where(v > 0, k.max / 2, v))
    hi = torch.where(finite, _up(v + delta), torch.where(v < 0, -k.max / 2, v))
    return _sanitize(lo, hi)


def _bracket(t: Tensor, dtype: torch.dtype) -> Tuple[Tensor, Tensor]:
    """Tightest [lo, hi] of ``dtype`` enclosing the exact values of tensor ``t``."""
    c = t.to(dtype)
    if t.dtype == dtype:
        return c, c
    common = torch.promote_types(t.dtype, dtype) if t.is_floating_point() else torch.float64
    back, ref = c.to(common), t.to(common)
    lo = torch.where(back > ref, _down(c), c)
    hi = torch.where(back < ref, _up(c), c)
    return lo, hi


# --------------------------------------------------------------------------------------------
# Interval
# --------------------------------------------------------------------------------------------

class Interval:
    """An interval tensor: elementwise real intervals ``[lo, hi]``.

    ``lo`` and ``hi`` are float tensors of one shape, dtype and device with ``lo ≤ hi``
    (±inf allowed, NaN not). Instances are immutable. Operators ``+ - * / ** @``, unary ``-``,
    indexing and the shape methods behave like the tensor ones, with broadcasting, and accept
    tensors and Python numbers on either side (a number or tensor is an exact point).

    Args:
        lo: lower ends, tensor or array-like (shape [...]).
        hi: upper ends (broadcast against ``lo``); ``None`` gives the point interval ``[lo, lo]``.
        check: verify ``lo ≤ hi`` and no NaN (raises :class:`ValueError`).
    """

    __slots__ = ("lo", "hi")
    lo: Tensor
    hi: Tensor

    def __init__(self, lo: Any, hi: Any = None, *, check: bool = True) -> None:
        lo_t = lo if isinstance(lo, Tensor) else torch.as_tensor(lo)
        hi_t = lo_t if hi is None else (hi if isinstance(hi, Tensor) else torch.as_tensor(hi))
        dt = torch.promote_types(lo_t.dtype, hi_t.dtype)
        if not dt.is_floating_point:
            dt = torch.get_default_dtype()
        if dt not in _PRECISION:
            raise TypeError(f"Interval needs a real floating dtype, got {dt}")
        if hi_t.device != lo_t.device:
            hi_t = hi_t.to(lo_t.device)
        # Exact or outward conversion to the common dtype.
        lo_t = _bracket(lo_t, dt)[0]
        hi_t = _bracket(hi_t, dt)[1]
        if lo_t.shape != hi_t.shape:
            lo_t, hi_t = torch.broadcast_tensors(lo_t, hi_t)
        if check and not bool((lo_t <= hi_t).all()):
            raise ValueError("Interval needs lo <= hi everywhere (and no NaN)")
        object.__setattr__(self, "lo", lo_t)
        object.__setattr__(self, "hi", hi_t)

    @classmethod
    def _make(cls, lo: Tensor, hi: Tensor) -> "Interval":
        """Internal constructor without checks (lo, hi already sound and of one shape)."""
        obj = object.__new__(cls)
        object.__setattr__(obj, "lo", lo)
        object.__setattr__(obj, "hi", hi)
        return obj

    @classmethod
    def around(cls, center: Any, radius: Any) -> "Interval":
        """``[center − radius, center + radius]`` rounded outward (radius ≥ 0)."""
        c = center if isinstance(center, Tensor) else torch.as_tensor(center)
        if not c.is_floating_point():
            c = c.to(torch.get_default_dtype())
        r = radius if isinstance(radius, Tensor) else torch.as_tensor(radius, dtype=c.dtype)
        if bool((r < 0).any()) or bool(torch.isnan(r).any()):
            raise ValueError("Interval.around needs radius >= 0")
        return Interval.point(c) + Interval(-r, r)

    @classmethod
    def point(cls, t: Any) -> "Interval":
        """The degenerate interval ``[t, t]`` (exact; a non-float tensor is bracketed)."""
        return cls(t, None)

    def __setattr__(self, name: str, value: Any) -> None:
        raise AttributeError("Interval is immutable")

    # -- tensor-like attributes -------------------------------------------------------------
    @property
    def shape(self) -> torch.Size:
        return self.lo.shape

    @property
    def ndim(self) -> int:
        return self.lo.ndim

    @property
    def dtype(self) -> torch.dtype:
        return self.lo.dtype

    @property
    def device(self) -> torch.device:
        return self.lo.device

    def dim(self) -> int:
        return self.lo.ndim

    def size(self, d: Optional[int] = None):
        return self.lo.size() if d is None else self.lo.size(d)

    def numel(self) -> int:
        return self.lo.numel()

    def __len__(self) -> int:
        return len(self.lo)

    def __bool__(self) -> bool:
        raise TypeError("an Interval has no truth value (interval code must not branch on data)")

    def __repr__(self) -> str:
        return f"Interval(lo={self.lo!r},\n         hi={self.hi!r})"

    # -- derived quantities -----------------------------------------------------------------
    @property
    def width(self) -> Tensor:
        """Upper bound of ``hi − lo`` (rounded up), shape [...]."""
        return torch.where(self.hi == self.lo, torch.zeros_like(self.lo), _add_up(self.hi, -self.lo))

    @property
    def mid(self) -> Tensor:
        """A float point inside the interval, ≈ (lo + hi)/2 (shape [...])."""
        m = 0.5 * self.lo + 0.5 * self.hi
        m = torch.where(torch.isfinite(m), m, torch.where(torch.isfinite(self.lo), self.lo, self.hi))
        m = torch.where(torch.isnan(m), torch.zeros_like(m), m)
        return torch.minimum(torch.maximum(m, self.lo), self.hi)

    @property
    def mag(self) -> Tensor:
        """Magnitude max(|lo|, |hi|) = sup |x| over the interval (exact), shape [...]."""
        return torch.maximum(self.lo.abs(), self.hi.abs())

    @property
    def mig(self) -> Tensor:
        """Mignitude inf |x| over the interval (exact), shape [...]."""
        z = torch.zeros_like(self.lo)
        return torch.where(self.lo > 0, self.lo, torch.where(self.hi < 0, -self.hi, z))

    def contains(self, t: Any) -> Tensor:
        """Elementwise ``lo ≤ t ≤ hi`` (bool tensor, broadcast); an Interval ``t``: subset test."""
        if isinstance(t, Interval):
            dt = _common(self, t)
            return (self.lo.to(dt) <= t.lo.to(dt)) & (t.hi.to(dt) <= self.hi.to(dt))
        tt = t if isinstance(t, Tensor) else torch.as_tensor(t, device=self.device)
        dt = torch.promote_types(self.dtype, tt.dtype) if tt.is_floating_point() else torch.float64
        tt = tt.to(self.device, dt)
        return (self.lo.to(dt) <= tt) & (tt <= self.hi.to(dt))

    def to(self, dtype: Optional[torch.dtype] = None, device: Any = None) -> "Interval":
        """Convert, rounding outward when ``dtype`` is narrower."""
        lo, hi = self.lo, self.hi
        if device is not None:
            lo, hi = lo.to(device), hi.to(device)
        if dtype is not None and dtype != self.dtype:
            lo, hi = _bracket(lo, dtype)[0], _bracket(hi, dtype)[1]
        return Interval._make(lo, hi)

    # -- shape operations (exact) -----------------------------------------------------------
    def _map(self, fn: Callable[[Tensor], Tensor]) -> "Interval":
        return Interval._make(fn(self.lo), fn(self.hi))

    def __getitem__(self, key: Any) -> "Interval":
        return self._map(lambda t: t[key])

    def reshape(self, *shape: Any) -> "Interval":
        return self._map(lambda t: t.reshape(*shape))

    def flatten(self, start_dim: int = 0, end_dim: int = -1) -> "Interval":
        return self._map(lambda t: t.flatten(start_dim, end_dim))

    def unsqueeze(self, dim: int) -> "Interval":
        return self._map(lambda t: t.unsqueeze(dim))

    def squeeze(self, dim: Optional[int] = None) -> "Interval":
        return self._map(lambda t: t.squeeze() if dim is None else t.squeeze(dim))

    def expand(self, *sizes: Any) -> "Interval":
        return self._map(lambda t: t.expand(*sizes))

    def broadcast_to(self, shape: Sequence[int]) -> "Interval":
        return self._map(lambda t: t.broadcast_to(shape))

    def transpose(self, dim0: int, dim1: int) -> "Interval":
        return self._map(lambda t: t.transpose(dim0, dim1))

    @property
    def mT(self) -> "Interval":
        return self._map(lambda t: t.mT)

    def diagonal(self, offset: int = 0, dim1: int = -2, dim2: int = -1) -> "Interval":
        return self._map(lambda t: t.diagonal(offset, dim1, dim2))

    def unbind(self, dim: int = 0) -> Tuple["Interval", ...]:
        return tuple(Interval._make(a, b) for a, b in zip(self.lo.unbind(dim), self.hi.unbind(dim)))

    def sum(self, dim: Union[int, Sequence[int], None] = None, keepdim: bool = False) -> "Interval":
        """Enclosure of the sum over ``dim`` (pairwise tree of directed additions)."""
        nd = self.ndim
        if dim is None:
            dims = tuple(range(nd))
        elif isinstance(dim, int):
            dims = (dim % builtins.max(nd, 1),)
        else:
            dims = tuple(sorted(d % nd for d in dim))
        if nd == 0 or not dims:
            return self
        kept = [s for i, s in enumerate(self.shape) if i not in dims]
        dest = tuple(range(nd - len(dims), nd))
        lo = self.lo.movedim(dims, dest).reshape(*kept, -1)
        hi = self.hi.movedim(dims, dest).reshape(*kept, -1)
        lo, hi = _sanitize(_tree_sum(lo, _add_down), _tree_sum(hi, _add_up))
        out = Interval._make(lo, hi)
        if keepdim:
            for d in dims:
                out = out.unsqueeze(d)
        return out

    # -- arithmetic -------------------------------------------------------------------------
    def __neg__(self) -> "Interval":
        return Interval._make(-self.hi, -self.lo)

    def __pos__(self) -> "Interval":
        return self

    def __add__(self, other: Any) -> "Interval":
        pr = _pair(self, other)
        if pr is NotImplemented:
            return NotImplemented
        a, b = pr
        return Interval._make(*_sanitize(_add_down(a.lo, b.lo), _add_up(a.hi, b.hi)))

    __radd__ = __add__

    def __sub__(self, other: Any) -> "Interval":
        pr = _pair(self, other)
        if pr is NotImplemented:
            return NotImplemented
        a, b = pr
        return Interval._make(*_sanitize(_add_down(a.lo, -b.hi), _add_up(a.hi, -b.lo)))

    def __rsub__(self, other: Any) -> "Interval":
        pr = _pair(self, other)
        if pr is NotImplemented:
            return NotImplemented
        a, b = pr
        return b - a

    def __mul__(self, other: Any) -> "Interval":
        pr = _pair(self, other)
        if pr is NotImplemented:
            return NotImplemented
        return _imul(*pr)

    __rmul__ = __mul__

    def __truediv__(self, other: Any) -> "Interval":
        pr = _pair(self, other)
        if pr is NotImplemented:
            return NotImplemented
        return _idiv(*pr)

    def __rtruediv__(self, other: Any) -> "Interval":
        pr = _pair(self, other)
        if pr is NotImplemented:
            return NotImplemented
        return _idiv(pr[1], pr[0])

    def __pow__(self, n: Any) -> "Interval":
        return _ipow(self, _int_exponent(n))

    def __matmul__(self, other: Any) -> "Interval":
        if not isinstance(other, (Tensor, Interval)):
            return NotImplemented
        return _generic_matmul(self, other)

    def __rmatmul__(self, other: Any) -> "Interval":
        if not isinstance(other, Tensor):
            return NotImplemented
        return _generic_matmul(other, self)


def _common(a: Interval, b: Interval) -> torch.dtype:
    return torch.promote_types(a.dtype, b.dtype)


def _tree_sum(t: Tensor, add: Callable[[Tensor, Tensor], Tensor]) -> Tensor:
    """Reduce the last axis of ``t`` by a pairwise tree of ``add`` (log2(n) vectorised steps)."""
    if t.shape[-1] == 0:
        return t.new_zeros(t.shape[:-1])
    while t.shape[-1] > 1:
        if t.shape[-1] % 2:
            t = torch.cat([t, t.new_zeros(*t.shape[:-1], 1)], dim=-1)
        t = add(t[..., 0::2], t[..., 1::2])
    return t[..., 0]


def _to_interval(x: Any, dtype: torch.dtype, device: torch.device) -> Interval:
    """An Interval of ``dtype`` on ``device`` enclosing ``x`` (Interval, tensor or number)."""
    if isinstance(x, Interval):
        if x.device != device:
            x = x.to(device=device)
        return x if x.dtype == dtype else x.to(dtype)
    if isinstance(x, Tensor):
        if x.is_complex():
            raise TypeError("intervals do not support complex tensors")
        lo, hi = _bracket(x.to(device), dtype)
        return Interval._make(lo, hi)
    if isinstance(x, (int, float)):
        lo, hi = _bracket(torch.tensor(float(x), dtype=torch.float64, device=device), dtype)
        return Interval._make(lo, hi)
    raise TypeError(f"cannot use {type(x).__name__} as an interval operand")


def _pair(a: Interval, b: Any):
    """(a, b) as Intervals of one dtype/device, or NotImplemented for foreign types."""
    if isinstance(b, Interval):
        dt = _common(a, b)
    elif isinstance(b, Tensor):
        if b.is_complex():
            return NotImplemented
        dt = torch.result_type(a.lo, b)
        if not dt.is_floating_point:
            dt = a.dtype
    elif isinstance(b, (int, float)):
        dt = a.dtype
    else:
        return NotImplemented
    return _to_interval(a, dt, a.device), _to_interval(b, dt, a.device)


def _imul(a: Interval, b: Interval) -> Interval:
    k = _consts(a.dtype)
    s_al, s_ah = _split(a.lo, k.factor), _split(a.hi, k.factor)
    s_bl, s_bh = _split(b.lo, k.factor), _split(b.hi, k.factor)
    d1, u1 = _prod_dir(a.lo, b.lo, k, s_al, s_bl)
    d2, u2 = _prod_dir(a.lo, b.hi, k, s_al, s_bh)
    d3, u3 = _prod_dir(a.hi, b.lo, k, s_ah, s_bl)
    d4, u4 = _prod_dir(a.hi, b.hi, k, s_ah, s_bh)
    lo = torch.minimum(torch.minimum(d1, d2), torch.minimum(d3, d4))
    hi = torch.maximum(torch.maximum(u1, u2), torch.maximum(u3, u4))
    return Interval._make(*_sanitize(lo, hi))


def _idiv(a: Interval, b: Interval) -> Interval:
    if bool(((b.lo <= 0) & (b.hi >= 0)).any()):
        raise ValueError("interval division by an interval (or value) that contains 0")
    k = _consts(a.dtype)
    d1, u1 = _quot_dir(a.lo, b.lo, k)
    d2, u2 = _quot_dir(a.lo, b.hi, k)
    d3, u3 = _quot_dir(a.hi, b.lo, k)
    d4, u4 = _quot_dir(a.hi, b.hi, k)
    lo = torch.minimum(torch.minimum(d1, d2), torch.minimum(d3, d4))
    hi = torch.maximum(torch.maximum(u1, u2), torch.maximum(u3, u4))
    return Interval._make(*_sanitize(lo, hi))


def _int_exponent(n: Any) -> int:
    if isinstance(n, bool) or not isinstance(n, (int, float)) or (isinstance(n, float) and not n.is_integer()):
        raise ValueError(f"interval power needs a non-negative integer exponent, got {n!r}")
    n = int(n)
    if n < 0:
        raise ValueError(f"interval power needs a non-negative integer exponent, got {n}")
    return n


def _pow_nonneg(m: Tensor, n: int, up: bool) -> Tensor:
    """Directed m**n for m ≥ 0 by binary exponentiation (monotone, so directed steps compose)."""
    k = _consts(m.dtype)
    pick = 1 if up else 0
    result = torch.ones_like(m)
    base = m
    first = True
    while n:
        if n & 1:
            result = base if first else _prod_dir(result, base, k)[pick]
            first = False
        n >>= 1
        if n:
            base = _prod_dir(base, base, k)[pick]
    return result


def _ipow(x: Interval, n: int) -> Interval:
    if n == 0:
        return Interval._make(torch.ones_like(x.lo), torch.ones_like(x.hi))
    if n == 1:
        return x
    if n % 2 == 0:
        return Interval._make(_pow_nonneg(x.mig, n, up=False), _pow_nonneg(x.mag, n, up=True))
    lo = torch.where(x.lo >= 0, _pow_nonneg(x.lo.abs(), n, up=False), -_pow_nonneg(x.lo.abs(), n, up=True))
    hi = torch.where(x.hi >= 0, _pow_nonneg(x.hi.abs(), n, up=True), -_pow_nonneg(x.hi.abs(), n, up=False))
    return Interval._make(lo, hi)


def _generic_matmul(a: Any, b: Any) -> Any:
    """torch.matmul semantics for any mix of Tensor / Interval / DualInterval operands."""
    a1, b1 = a.ndim == 1, b.ndim == 1
    if a1:
        a = a.unsqueeze(0)
    if b1:
        b = b.unsqueeze(-1)
    r = (a.unsqueeze(-1) * b.unsqueeze(-3)).sum(-2)
    if a1:
        r = r.squeeze(-2)
    if b1:
        r = r.squeeze(-1)
    return r


# --------------------------------------------------------------------------------------------
# Elementary functions on intervals
# --------------------------------------------------------------------------------------------

def _iv_monotone(x: Interval, fn: Callable[[Tensor], Tensor]) -> Tuple[Tensor, Tensor]:
    """Enclosure of an increasing library function over x (endpoint values widened)."""
    k = _consts(x.dtype)
    lo = _widen_lib(fn(x.lo), k)[0]
    hi = _widen_lib(fn(x.hi), k)[1]
    return lo, hi


def _iv_exp(x: Interval) -> Interval:
    lo, hi = _iv_monotone(x, torch.exp)
    return Interval._make(lo.clamp_min(0.0), hi)


def _iv_log(x: Interval) -> Interval:
    if bool((x.lo < 0).any()):
        raise ValueError("log of an interval with negative points")
    lo, hi = _iv_monotone(x, torch.log)
    return Interval._make(lo, hi)


def _iv_tanh(x: Interval) -> Interval:
    lo, hi = _iv_monotone(x, torch.tanh)
    return Interval._make(lo.clamp(-1.0, 1.0), hi.clamp(-1.0, 1.0))


def _iv_sqrt(x: Interval) -> Interval:
    if bool((x.lo < 0).any()):
        raise ValueError("sqrt of an interval with negative points")
    k = _consts(x.dtype)
    return Interval._make(_sqrt_dir(x.lo, k)[0].clamp_min(0.0), _sqrt_dir(x.hi, k)[1])


def _iv_abs(x: Interval) -> Interval:
    return Interval._make(x.mig, x.mag)


def _contains_point(lo: Tensor, hi: Tensor, c: float, k: _Consts) -> Tensor:
    """Conservative test whether [lo, hi] contains some c + 2kπ (true when in doubt)."""
    two_pi = 2.0 * math.pi
    t_lo = (lo - c) / two_pi
    t_hi = (hi - c) / two_pi
    m = 64.0 * k.eps * (1.0 + t_lo.abs() + t_hi.abs())   # covers the rounding of t_lo, t_hi, c, π
    return torch.ceil(t_lo - m) <= t_hi + m


def _iv_trig(x: Interval, fn: Callable[[Tensor], Tensor], c_max: float) -> Interval:
    """sin (c_max = π/2) or cos (c_max = 0) over x: endpoint values plus interior extrema."""
    k = _consts(x.dtype)
    lo, hi = x.lo, x.hi
    full = ~torch.isfinite(lo) | ~torch.isfinite(hi) | ((hi - lo) >= 6.28) | \
        (torch.maximum(lo.abs(), hi.abs()) > _TRIG_LIMIT)
    lo_f = torch.where(full, torch.zeros_like(lo), lo)
    hi_f = torch.where(full, torch.zeros_like(hi), hi)
    a_lo, a_hi = _widen_lib(fn(lo_f), k)
    b_lo, b_hi = _widen_lib(fn(hi_f), k)
    r_lo = torch.minimum(a_lo, b_lo)
    r_hi = torch.maximum(a_hi, b_hi)
    has_max = _contains_point(lo_f, hi_f, c_max, k) | full
    has_min = _contains_point(lo_f, hi_f, c_max + math.pi, k) | full
    r_hi = torch.where(has_max, torch.ones_like(r_hi), r_hi)
    r_lo = torch.where(has_min, -torch.ones_like(r_lo), r_lo)
    return Interval._make(r_lo.clamp(-1.0, 1.0), r_hi.clamp(-1.0, 1.0))


def _iv_sin(x: Interval) -> Interval:
    return _iv_trig(x, torch.sin, math.pi / 2)


def _iv_cos(x: Interval) -> Interval:
    return _iv_trig(x, torch.cos, 0.0)


def hull(a: Any, b: Any) -> Interval:
    """Smallest interval containing both ``a`` and ``b`` (Intervals, tensors or numbers)."""
    if not isinstance(a, Interval):
        if not isinstance(b, Interval):
            a = Interval.point(a if isinstance(a, Tensor) else torch.as_tensor(a))
        else:
            a = _to_interval(a, b.dtype, b.device)
    pa, pb = _pair(a, b)
    return Interval._make(torch.minimum(pa.lo, pb.lo), torch.maximum(pa.hi, pb.hi))


def _intersect(a: Interval, b: Interval) -> Interval:
    """Intersection of two enclosures of one set (both sound, so it is non-empty and sound)."""
    pa, pb = _pair(a, b)
    lo, hi = torch.maximum(pa.lo, pb.lo), torch.minimum(pa.hi, pb.hi)
    return Interval._make(torch.minimum(lo, hi), torch.maximum(lo, hi))


def _iv_minimum(a: Interval, b: Interval) -> Interval:
    return Interval._make(torch.minimum(a.lo, b.lo), torch.minimum(a.hi, b.hi))


def _iv_maximum(a: Interval, b: Interval) -> Interval:
    return Interval._make(torch.maximum(a.lo, b.lo), torch.maximum(a.hi, b.hi))


# --------------------------------------------------------------------------------------------
# Forward-mode derivatives over intervals
# --------------------------------------------------------------------------------------------

def _unsq(c: Any) -> Any:
    """Append a trailing axis to a tensor/Interval operand (numbers pass through)."""
    return c.unsqueeze(-1) if isinstance(c, (Tensor, Interval)) else c


class DualInterval:
    """A value interval and an interval enclosure of its derivative w.r.t. n_in inputs.

    ``val``: Interval [...]; ``der``: Interval [..., n_in] with ``der[..., k]`` enclosing
    ∂val/∂x_k over the box. Supports ``+ - * / **`` (int ≥ 0), indexing, the shape methods and
    every function of this module; non-dual operands are constants. Derivatives of ``abs``,
    ``minimum`` and ``maximum`` at their kinks are enclosed by the hull of the one-sided
    derivatives (a Clarke generalised gradient), which is what Lipschitz bounds need.
    Created by :func:`jacobian_bound`.
    """

    __slots__ = ("val", "der")
    val: Interval
    der: Interval

    def __init__(self, val: Interval, der: Interval) -> None:
        if tuple(der.shape[:-1]) != tuple(val.shape):
            raise ValueError(f"DualInterval: der shape {tuple(der.shape)} does not extend val "
                             f"shape {tuple(val.shape)} by one axis")
        object.__setattr__(self, "val", val)
        object.__setattr__(self, "der", der)

    def __setattr__(self, name: str, value: Any) -> None:
        raise AttributeError("DualInterval is immutable")

    def __bool__(self) -> bool:
        raise TypeError("a DualInterval has no truth value")

    def __repr__(self) -> str:
        return f"DualInterval(val={self.val!r},\n             der={self.der!r})"

    @property
    def shape(self) -> torch.Size:
        return self.val.shape

    @property
    def ndim(self) -> int:
        return self.val.ndim

    @property
    def dtype(self) -> torch.dtype:
        return self.val.dtype

    @property
    def device(self) -> torch.device:
        return self.val.device

    @property
    def n_in(self) -> int:
        return self.der.shape[-1]

    def dim(self) -> int:
        return self.val.ndim

    def __len__(self) -> int:
        return len(self.val)

    # -- helpers ----------------------------------------------------------------------------
    def _expand_der(self, der: Interval, shape: Sequence[int]) -> Interval:
        if tuple(der.shape[:-1]) != tuple(shape):
            der = der.expand(*shape, der.shape[-1])
        return der

    def _const(self, c: Any) -> "DualInterval":
        """A constant operand as a DualInterval with zero derivative."""
        v = _to_interval(c, self._dtype_with(c), self.device)
        z = torch.zeros(*v.shape, self.n_in, dtype=v.dtype, device=v.device)
        return DualInterval(v, Interval._make(z, z))

    def _dtype_with(self, c: Any) -> torch.dtype:
        if isinstance(c, (Interval, DualInterval)):
            return torch.promote_types(self.dtype, c.dtype)
        if isinstance(c, Tensor):
            dt = torch.result_type(self.val.lo, c)
            return dt if dt.is_floating_point else self.dtype
        return self.dtype

    def _nd(self, d: int, extra: int = 0) -> int:
        """Normalise a dim of val (of a result with ``extra`` more axes) to a non-negative one."""
        n = self.ndim + extra
        return d + n if d < 0 else d

    # -- shape operations -------------------------------------------------------------------
    def __getitem__(self, key: Any) -> "DualInterval":
        val = self.val[key]
        k = key if isinstance(key, tuple) else (key,)
        if builtins.any(e is Ellipsis for e in k):
            k = k + (slice(None),)
        return DualInterval(val, self.der[k])

    def reshape(self, *shape: Any) -> "DualInterval":
        val = self.val.reshape(*shape)
        return DualInterval(val, self.der.reshape(*val.shape, self.n_in))

    def flatten(self, start_dim: int = 0, end_dim: int = -1) -> "DualInterval":
        return self.reshape(*self.val.lo.flatten(start_dim, end_dim).shape)

    def unsqueeze(self, dim: int) -> "DualInterval":
        d = self._nd(dim, 1)
        return DualInterval(self.val.unsqueeze(d), self.der.unsqueeze(d))

    def squeeze(self, dim: Optional[int] = None) -> "DualInterval":
        if dim is None:
            return self.reshape(*[s for s in self.shape if s != 1])
        d = self._nd(dim)
        return DualInterval(self.val.squeeze(d), self.der.squeeze(d))

    def expand(self, *sizes: Any) -> "DualInterval":
        val = self.val.expand(*sizes)
        return DualInterval(val, self._expand_der(self.der, val.shape))

    def broadcast_to(self, shape: Sequence[int]) -> "DualInterval":
        return self.expand(*shape)

    def transpose(self, dim0: int, dim1: int) -> "DualInterval":
        d0, d1 = self._nd(dim0), self._nd(dim1)
        return DualInterval(self.val.transpose(d0, d1), self.der.transpose(d0, d1))

    @property
    def mT(self) -> "DualInterval":
        return self.transpose(-2, -1)

    def unbind(self, dim: int = 0) -> Tuple["DualInterval", ...]:
        d = self._nd(dim)
        return tuple(self[(slice(None),) * d + (i,)] for i in range(self.shape[d]))

    def sum(self, dim: Union[int, Sequence[int], None] = None, keepdim: bool = False) -> "DualInterval":
        if dim is None:
            dims: Tuple[int, ...] = tuple(range(self.ndim))
        elif isinstance(dim, int):
            dims = (self._nd(dim),)
        else:
            dims = tuple(self._nd(d) for d in dim)
        if not dims:
            return self
        return DualInterval(self.val.sum(dims, keepdim), self.der.sum(dims, keepdim))

    # -- arithmetic -------------------------------------------------------------------------
    def __neg__(self) -> "DualInterval":
        return DualInterval(-self.val, -self.der)

    def __pos__(self) -> "DualInterval":
        return self

    def __add__(self, other: Any) -> "DualInterval":
        if isinstance(other, DualInterval):
            return DualInterval(self.val + other.val, self._expand_der(
                self.der + other.der, torch.broadcast_shapes(self.shape, other.shape)))
        if not isinstance(other, (Interval, Tensor, int, float)):
            return NotImplemented
        val = self.val + other
        return DualInterval(val, self._expand_der(self.der, val.shape))

    __radd__ = __add__

    def __sub__(self, other: Any) -> "DualInterval":
        if not isinstance(other, (DualInterval, Interval, Tensor, int, float)):
            return NotImplemented
        return self + (-other)

    def __rsub__(self, other: Any) -> "DualInterval":
        if not isinstance(other, (Interval, Tensor, int, float)):
            return NotImplemented
        return (-self) + other

    def __mul__(self, other: Any) -> "DualInterval":
        if isinstance(other, DualInterval):
            val = self.val * other.val
            der = self.der * _unsq(other.val) + _unsq(self.val) * other.der
            return DualInterval(val, self._expand_der(der, val.shape))
        if not isinstance(other, (Interval, Tensor, int, float)):
            return NotImplemented
        val = self.val * other
        return DualInterval(val, self._expand_der(self.der * _unsq(other), val.shape))

    __rmul__ = __mul__

    def __truediv__(self, other: Any) -> "DualInterval":
        if isinstance(other, DualInterval):
            q = self.val / other.val
            der = (self.der - _unsq(q) * other.der) / _unsq(other.val)
            return DualInterval(q, self._expand_der(der, q.shape))
        if not isinstance(other, (Interval, Tensor, int, float)):
            return NotImplemented
        val = self.val / other
        return DualInterval(val, self._expand_der(self.der / _unsq(other), val.shape))

    def __rtruediv__(self, other: Any) -> "DualInterval":
        if not isinstance(other, (Interval, Tensor, int, float)):
            return NotImplemented
        val = other / self.val
        der = -_unsq(val / self.val) * self.der
        return DualInterval(val, self._expand_der(der, val.shape))

    def __pow__(self, n: Any) -> "DualInterval":
        n = _int_exponent(n)
        if n == 0:
            return self._const(self.val ** 0)
        if n == 1:
            return self
        return DualInterval(self.val ** n, _unsq(n * self.val ** (n - 1)) * self.der)

    def __matmul__(self, other: Any) -> "DualInterval":
        if not isinstance(other, (Tensor, Interval, DualInterval)):
            return NotImplemented
        return _generic_matmul(self, other)

    def __rmatmul__(self, other: Any) -> "DualInterval":
        if not isinstance(other, (Tensor, Interval)):
            return NotImplemented
        return _generic_matmul(other, self)

    # -- elementary functions (chain rule) --------------------------------------------------
    def _chain(self, val: Interval, dval: Interval) -> "DualInterval":
        return DualInterval(val, _unsq(dval) * self.der)

    def _sin(self) -> "DualInterval":
        return self._chain(_iv_sin(self.val), _iv_cos(self.val))

    def _cos(self) -> "DualInterval":
        return self._chain(_iv_cos(self.val), -_iv_sin(self.val))

    def _exp(self) -> "DualInterval":
        e = _iv_exp(self.val)
        return self._chain(e, e)

    def _log(self) -> "DualInterval":
        return DualInterval(_iv_log(self.val), self.der / _unsq(self.val))

    def _tanh(self) -> "DualInterval":
        t = _iv_tanh(self.val)
        return self._chain(t, 1 - t ** 2)

    def _sqrt(self) -> "DualInterval":
        s = _iv_sqrt(self.val)
        return DualInterval(s, self.der / _unsq(2 * s))

    def _abs(self) -> "DualInterval":
        lo = torch.where(self.val.lo > 0, 1.0, -1.0).to(self.dtype)
        hi = torch.where(self.val.hi < 0, -1.0, 1.0).to(self.dtype)
        return self._chain(_iv_abs(self.val), Interval._make(lo, hi))

    def _square(self) -> "DualInterval":
        return self ** 2


def _dual_select(a: DualInterval, b: DualInterval, take_min: bool) -> DualInterval:
    """minimum/maximum of duals: the derivative of the selected one, the hull where unsure."""
    val = (_iv_minimum if take_min else _iv_maximum)(a.val, b.val)
    shape = val.shape
    da, db = a._expand_der(a.der, shape), b._expand_der(b.der, shape)
    a_below = a.val.hi <= b.val.lo           # a ≤ b on the whole box
    b_below = b.val.hi <= a.val.lo
    sel_a = (a_below if take_min else b_below).expand(shape).unsqueeze(-1)
    sel_b = (b_below if take_min else a_below).expand(shape).unsqueeze(-1)
    h = hull(da, db)
    lo = torch.where(sel_a, da.lo, torch.where(sel_b, db.lo, h.lo))
    hi = torch.where(sel_a, da.hi, torch.where(sel_b, db.hi, h.hi))
    return DualInterval(val, Interval._make(lo, hi))


# --------------------------------------------------------------------------------------------
# Public functions that dispatch on type
# --------------------------------------------------------------------------------------------

def _make_unary(name: str, torch_fn: Callable, iv_fn: Callable, num_fn: Callable, doc: str):
    def fn(x):
        if isinstance(x, DualInterval):
            return getattr(x, "_" + name)()
        if isinstance(x, Interval):
            return iv_fn(x)
        if isinstance(x, Tensor):
            return torch_fn(x)
        return num_fn(x)
    fn.__name__ = name
    fn.__qualname__ = name
    fn.__doc__ = doc
    return fn


sin = _make_unary("sin", torch.sin, _iv_sin, math.sin,
                  "sin of a tensor / Interval / DualInterval (sound over intervals of any width).")
cos = _make_unary("cos", torch.cos, _iv_cos, math.cos,
                  "cos of a tensor / Interval / DualInterval (sound over intervals of any width).")
exp = _make_unary("exp", torch.exp, _iv_exp, math.exp, "exp of a tensor / Interval / DualInterval.")
log = _make_unary("log", torch.log, _iv_log, math.log,
                  "Natural log; an Interval must have lo ≥ 0 (ValueError otherwise; log 0 = −inf).")
tanh = _make_unary("tanh", torch.tanh, _iv_tanh, math.tanh, "tanh of a tensor / Interval / DualInterval.")
sqrt = _make_unary("sqrt", torch.sqrt, _iv_sqrt, math.sqrt,
                   "Square root; an Interval must have lo ≥ 0 (ValueError otherwise).")
abs = _make_unary("abs", torch.abs, _iv_abs, builtins.abs,
                  "Absolute value (exact range [mig, mag] on an Interval).")
square = _make_unary("square", torch.square, lambda x: x ** 2, lambda x: x * x,
                     "x**2 (tight: [0, mag²] when the interval contains 0).")


def _select(a: Any, b: Any, take_min: bool) -> Any:
    if isinstance(a, DualInterval) or isinstance(b, DualInterval):
        da = a if isinstance(a, DualInterval) else b._const(a)
        db = b if isinstance(b, DualInterval) else a._const(b)
        return _dual_select(da, db, take_min)
    if isinstance(a, Interval) or isinstance(b, Interval):
        ia = a if isinstance(a, Interval) else _pair(b, a)[1]
        pa, pb = _pair(ia, b)
        return (_iv_minimum if take_min else _iv_maximum)(pa, pb)
    if isinstance(a, Tensor) or isinstance(b, Tensor):
        ta = a if isinstance(a, Tensor) else torch.as_tensor(a, dtype=b.dtype, device=b.device)
        tb = b if isinstance(b, Tensor) else torch.as_tensor(b, dtype=a.dtype, device=a.device)
        return (torch.minimum if take_min else torch.maximum)(ta, tb)
    return builtins.min(a, b) if take_min else builtins.max(a, b)


def minimum(a: Any, b: Any) -> Any:
    """Elementwise minimum (exact on Intervals; broadcast)."""
    return _select(a, b, True)


def maximum(a: Any, b: Any) -> Any:
    """Elementwise maximum (exact on Intervals; broadcast)."""
    return _select(a, b, False)


def _seq_join(seq: Sequence[Any], dim: int, stack_: bool) -> Any:
    seq = list(seq)
    torch_fn = torch.stack if stack_ else torch.cat
    duals = [s for s in seq if isinstance(s, DualInterval)]
    if duals:
        ref = duals[0]
        ds = [s if isinstance(s, DualInterval) else ref._const(s) for s in seq]
        dt = functools.reduce(torch.promote_types, [d.dtype for d in ds])
        ds = [d if d.dtype == dt else DualInterval(d.val.to(dt), d.der.to(dt)) for d in ds]
        nd = ds[0].ndim + (1 if stack_ else 0)
        d = dim + nd if dim < 0 else dim
        val = _seq_join([x.val for x in ds], d, stack_)
        der = _seq_join([x.der for x in ds], d, stack_)
        return DualInterval(val, der)
    ivs = [s for s in seq if isinstance(s, Interval)]
    if ivs:
        dt = ivs[0].dtype
        for s in seq:
            if isinstance(s, Interval):
                dt = torch.promote_types(dt, s.dtype)
            elif isinstance(s, Tensor) and s.is_floating_point():
                dt = torch.promote_types(dt, s.dtype)
        dev = ivs[0].device
        xs = [_to_interval(s, dt, dev) for s in seq]
        return Interval._make(torch_fn([x.lo for x in xs], dim=dim), torch_fn([x.hi for x in xs], dim=dim))
    return torch_fn(seq, dim=dim)


def stack(seq: Sequence[Any], dim: int = 0) -> Any:
    """torch.stack for tensors / Intervals / DualIntervals (mixed sequences allowed)."""
    return _seq_join(seq, dim, True)


def cat(seq: Sequence[Any], dim: int = 0) -> Any:
    """torch.cat for tensors / Intervals / DualIntervals (mixed sequences allowed)."""
    return _seq_join(seq, dim, False)


def matmul_const(M: Tensor, x: Any) -> Any:
    """``M x`` over the last axis: M [..., m, n] constant tensor, x [..., n] → [..., m].

    On an Interval the result is the exact range per row (each x_j occurs once per row, and a
    constant times an interval is the positive/negative-part rule) up to directed rounding; on a
    DualInterval the derivative is ``M`` times the derivative. A tensor ``x`` gives ``M @ x``.
    """
    if isinstance(x, Tensor):
        return (M @ x.unsqueeze(-1)).squeeze(-1)
    if not isinstance(x, (Interval, DualInterval)):
        raise TypeError(f"matmul_const: x must be a tensor, Interval or DualInterval, not {type(x).__name__}")
    return (x.unsqueeze(-2) * M).sum(-1)


# --------------------------------------------------------------------------------------------
# Bounds
# --------------------------------------------------------------------------------------------

def _as_box(b: Any) -> Any:
    """Interval → itself; (lo, hi) pair → Interval; tensor → point Interval; number → itself."""
    if isinstance(b, (Interval, DualInterval)):
        return b
    if isinstance(b, tuple) and len(b) == 2:
        return Interval(b[0], b[1])
    if isinstance(b, Tensor):
        return Interval.point(b)
    return b


def bound(f: Callable[..., Any], *boxes: Any) -> Interval:
    """Evaluate ``f`` on interval arguments; returns an Interval enclosing f over the boxes.

    Each argument may be an :class:`Interval`, a ``(lo, hi)`` pair of tensors, a tensor (taken
    as an exact point and tracked as a point interval) or a Python number (passed unchanged).
    """
    out = f(*[_as_box(b) for b in boxes])
    if isinstance(out, Interval):
        return out
    if isinstance(out, DualInterval):
        return out.val
    return Interval.point(out if isinstance(out, Tensor) else torch.as_tensor(out))


def jacobian_bound(f: Callable[..., Any], x: Any, *args: Any) -> Interval:
    """Interval enclosure of ∂f/∂x over the box ``x`` (and the boxes of ``args``).

    Args:
        f: model function written with this module's operations, ``f(x, *args)``; its output
            has shape [..., n_out] (any shape works: the result has the output's shape + [n_in]).
        x: Interval (or ``(lo, hi)`` or tensor) of shape [..., n_in].
        args: further arguments as for :func:`bound` (boxes are held fixed, not differentiated).

    Returns:
        Interval [..., n_out, n_in] that contains the Jacobian of ``f`` at every point of the
        boxes. Computed by forward-mode dual numbers over intervals (:class:`DualInterval`).
    """
    xb = _as_box(x)
    if not isinstance(xb, Interval):
        raise TypeError("jacobian_bound: x must be an Interval, (lo, hi) pair or tensor")
    n = xb.shape[-1]
    eye = torch.eye(n, dtype=xb.dtype, device=xb.device).expand(*xb.shape, n)
    out = f(DualInterval(xb, Interval._make(eye, eye)), *[_as_box(a) for a in args])
    if isinstance(out, DualInterval):
        return out.der
    shape = out.shape if isinstance(out, (Interval, Tensor)) else ()
    z = torch.zeros(*shape, n, dtype=xb.dtype, device=xb.device)
    return Interval._make(z, z)


def difference_bound(f: Callable[..., Any], p: Any, p0: Any, *args: Any) -> Interval:
    """Enclosure of ``f(q, *args) − f(q0, *args)`` over q ∈ p, q0 ∈ p0 and the boxes of args.

    Mean-value form: f(q) − f(q0) ∈ J(hull(p, p0)) · (p − p0) with J the Jacobian enclosure of
    f w.r.t. its first argument, intersected with the naive difference of the two enclosures.
    Exact (up to rounding) when f is affine in its first argument with a coefficient that is a
    product of functions of separate variables — e.g. γ(x, θ) = f(x, u; θ) − f(x, u; θ0) for Van
    der Pol, with ``f_theta = lambda th, x, u: f(x, u, th)``.

    Args:
        f: ``f(q, *args)`` → [..., m].
        p: Interval [..., k] (the box of the first argument).
        p0: the reference point (tensor/number) or box, [..., k].
        args: further arguments as for :func:`bound`.

    Returns:
        Interval [..., m].
    """
    pb = _as_box(p)
    p0b = _as_box(p0) if not isinstance(p0, (int, float)) else _to_interval(p0, pb.dtype, pb.device)
    h = hull(pb, p0b)
    J = jacobian_bound(f, h, *args)                    # [..., m, k]
    mv = (J * (pb - p0b).unsqueeze(-2)).sum(-1)       # [..., m]
    naive = bound(f, pb, *args) - bound(f, p0b, *args)
    return _intersect(mv, naive)


def norm_upper(iv: Any, dim: int = -1) -> Tensor:
    """Upper bound of sup ‖v‖₂ over the box ``iv`` (Euclidean norm over ``dim``).

    sqrt(Σ_dim max(lo², hi²)) rounded up; exact up to rounding. iv [..., n, ...] → [...].
    """
    box = _as_box(iv)
    if not isinstance(box, Interval):
        box = Interval.point(torch.as_tensor(box))
    return _iv_sqrt((_iv_abs(box) ** 2).sum(dim)).hi


def _nonneg_matmul_up(A: Tensor, v: Tensor) -> Tensor:
    """Upper bound of A v for A ≥ 0, v ≥ 0 (A [..., m, n], v [..., n] → [..., m])."""
    return matmul_const(A, Interval._make(v, v)).hi


def _cw_bound(A: Tensor, iters: int = 40) -> Tensor:
    """Upper bound of ‖A‖₂ for A ≥ 0 [..., m, n] by Collatz–Wielandt on AᵀA.

    For every positive vector v, ρ(AᵀA) ≤ max_i (AᵀA v)_i / v_i. v comes from power iteration
    (any v > 0 gives a sound bound; power iteration makes it tight); the bound is evaluated with
    directed rounding.
    """
    k = _consts(A.dtype)
    finite = torch.isfinite(A).flatten(-2).all(-1)                      # [...]
    A0 = torch.where(torch.isfinite(A), A, torch.zeros_like(A))
    v = torch.ones(*A.shape[:-2], A.shape[-1], dtype=A.dtype, device=A.device)
    for _ in range(iters):
        w = (A0.mT @ (A0 @ v.unsqueeze(-1))).squeeze(-1)
        wmax = w.amax(-1, keepdim=True)
        v = torch.where((wmax > 0) & torch.isfinite(wmax), w / wmax, torch.ones_like(w))
    v = torch.where(torch.isfinite(v), v, torch.ones_like(v))
    v = v.clamp_min(k.eps ** 2)
    z = _nonneg_matmul_up(A0.mT, _nonneg_matmul_up(A0, v))             # ≥ AᵀA v
    ratio = _quot_dir(z, v, k)[1].amax(-1)
    out = _sqrt_dir(ratio, k)[1]
    return torch.where(finite & ~torch.isnan(out), out, torch.full_like(out, _INF))


def _frobenius_up(A: Tensor) -> Tensor:
    """Upper bound of the Frobenius norm of A [..., m, n] → [...]."""
    return norm_upper(Interval._make(A, A).flatten(-2), -1)


def _point_norm_bound(C: Tensor) -> Tensor:
    """Rigorous upper bound of ‖C‖₂ for a float matrix C [..., m, n] (eigh + Ostrowski).

    B = CᵀC is enclosed with directed rounding; V = eigh(mid B) eigenvectors (any V works);
    λmax(VᵀBV) ≤ g by Gershgorin on the enclosure of VᵀBV, and by Ostrowski's theorem
    λmax(B) ≤ λmax(VᵀBV) / λmin(VᵀV) with λmin(VᵀV) ≥ 1 − ‖VᵀV − I‖₂.
    """
    k = _consts(C.dtype)
    finite = torch.isfinite(C).flatten(-2).all(-1)
    C0 = torch.where(torch.isfinite(C), C, torch.zeros_like(C))
    n = C.shape[-1]
    B = _generic_matmul(C0.mT, Interval._make(C0, C0))                  # [..., n, n]
    Bm = B.mid
    Bm = 0.5 * (Bm + Bm.mT)
    _, V = torch.linalg.eigh(Bm)
    W = _generic_matmul(V.mT, _generic_matmul(B, V))                    # ∋ VᵀBV
    eye = torch.eye(n, dtype=C.dtype, device=C.device)
    off = 1.0 - eye
    absW = W.mag
    off_sum = Interval._make(absW * off, absW * off).sum(-1).hi         # exact 0/1 masking
    diag_hi = W.hi.diagonal(dim1=-2, dim2=-1)
    g = _add_up(diag_hi, off_sum).amax(-1).clamp_min(0.0)
    E = _generic_matmul(V.mT, Interval._make(V, V)) - eye               # ∋ VᵀV − I
    Em = Interval._make(E.mag, E.mag)
    e = torch.maximum(Em.sum(-1).hi.amax(-1), Em.sum(-2).hi.amax(-1))   # ≥ ‖VᵀV − I‖₂
    den = _add_down(torch.ones_like(e), -e)
    good = den > 0
    lam = _quot_dir(g, torch.where(good, den, torch.ones_like(den)), k)[1]
    out = _sqrt_dir(lam, k)[1]
    return torch.where(finite & good & ~torch.isnan(out), out, torch.full_like(out, _INF))


def spectral_norm_upper(J: Any) -> Tensor:
    """Sound upper bound of sup ‖M‖₂ over all matrices M in the interval matrix ``J``.

    Same as :func:`_spectral_norm_upper` (below); when every matrix of the batch is the same
    interval matrix (a model linear in x has one Jacobian for all cells: anaesthesia), the bound
    is computed once and broadcast — each batch entry's bound depends on its own matrix only.
    """
    box = _as_box(J)
    if not isinstance(box, Interval):
        box = Interval.point(torch.as_tensor(box))
    lead, (m, n) = box.lo.shape[:-2], box.lo.shape[-2:]
    count = math.prod(lead)
    if count > 1:
        lo, hi = box.lo.reshape(count, m, n), box.hi.reshape(count, m, n)
        if bool((lo == lo[:1]).all()) and bool((hi == hi[:1]).all()):  # NaN: never equal
            one = _spectral_norm_upper(Interval._make(lo[:1], hi[:1]))  # [1]
            return one.expand(count).reshape(lead).clone()
    return _spectral_norm_upper(box)


def _spectral_norm_upper(J: Any) -> Tensor:
    """Sound upper bound of sup ‖M‖₂ over all matrices M in the interval matrix ``J``.

    J: Interval [..., m, n] (a tensor is a point). Returns [...]: a value ≥ ‖M‖₂ for *every*
    M with J.lo ≤ M ≤ J.hi, the minimum of four sound bounds, each evaluated with directed
    rounding (A = entrywise max |M| = J.mag):

    * Frobenius ‖A‖_F;
    * sqrt(‖A‖₁ ‖A‖∞);
    * ‖A‖₂ via Collatz–Wielandt (|M| ≤ A entrywise implies ‖M‖₂ ≤ ‖A‖₂);
    * midpoint–radius: ‖Mc‖₂ + ‖R‖₂ with Mc = mid J, R = |J − Mc| (‖Mc‖₂ bounded rigorously via
      an eigendecomposition and Ostrowski's theorem), exact up to rounding for point matrices.
    """
    box = _as_box(J)
    if not isinstance(box, Interval):
        box = Interval.point(torch.as_tensor(box))
    k = _consts(box.dtype)
    A = box.mag
    b_fro = _frobenius_up(A)
    Ai = Interval._make(A, A)
    col = Ai.sum(-2).hi.amax(-1)
    row = Ai.sum(-1).hi.amax(-1)
    b_1inf = _sqrt_dir(_prod_dir(col, row, k)[1], k)[1]
    b_cw = _cw_bound(A)
    Mc = box.mid
    R = (box - Mc).mag
    r_norm = torch.minimum(_cw_bound(R), _frobenius_up(R))
    b_mr = _add_up(_point_norm_bound(Mc), r_norm)
    out = torch.minimum(torch.minimum(b_fro, b_1inf), torch.minimum(b_cw, b_mr))
    return torch.where(torch.isnan(out), torch.full_like(out, _INF), out)
