"""Soundness and tightness of the interval evaluator (ssr_torch.intervals).

References are computed in numpy long double (64-bit mantissa on x86-64), which is exact enough
to tell a float64 enclosure that is one ulp too tight; rounding to nearest is monotone, so a
long-double reference of a point inside the real range lies inside any float enclosure of it.
"""

from fractions import Fraction

import numpy as np
import pytest
import torch

from ssr_torch import intervals as I
from ssr_torch.intervals import Interval

LD = np.longdouble
PI = LD(4) * np.arctan(LD(1))
TAU = 0.1
THETA0 = 1.0


# ------------------------------------------------------------------------------------------
# helpers
# ------------------------------------------------------------------------------------------

def ld(t):
    """Tensor → long-double numpy array (exact for float32/float64)."""
    if isinstance(t, (int, float)):
        return LD(t)
    return t.detach().cpu().to(torch.float64).numpy().astype(LD)


def assert_encloses(iv: Interval, ref, what: str = ""):
    """Every value of ``ref`` (long double, broadcast against iv) lies in ``iv``."""
    lo, hi = ld(iv.lo), ld(iv.hi)
    ref = np.asarray(ref, dtype=LD)
    assert np.all(np.isfinite(ref)), "reference must be finite"
    bad = (ref < lo) | (ref > hi)
    if np.any(bad):
        idx = np.argwhere(bad)[0]
        r = ref[tuple(idx)]
        lo_b = np.broadcast_to(lo, ref.shape)[tuple(idx)]
        hi_b = np.broadcast_to(hi, ref.shape)[tuple(idx)]
        raise AssertionError(f"{what}: {int(bad.sum())} values outside, e.g. {r!r} not in "
                             f"[{lo_b!r}, {hi_b!r}] at {tuple(idx)}")


def assert_tight(iv: Interval, true_lo, true_hi, eps: float, ulps: float = 2.0, what: str = ""):
    """Enclosure width ≤ true width (1 + 1e-6) + ulps·eps·(|lo| + |hi|) + tiny."""
    w = ld(iv.hi) - ld(iv.lo)
    tw = np.asarray(true_hi, dtype=LD) - np.asarray(true_lo, dtype=LD)
    mag = np.abs(np.asarray(true_lo, dtype=LD)) + np.abs(np.asarray(true_hi, dtype=LD))
    tol = tw * LD(1e-6) + LD(ulps * eps) * mag + LD(1e-300)
    bad = w > tw + tol
    assert not np.any(bad), f"{what}: too wide, e.g. width {w[bad][0]!r} vs true {tw[bad][0]!r}"


def shrink(iv: Interval, frac: float = 0.1) -> Interval:
    """A deliberately wrong enclosure: shrunk by ``frac`` of the width about the midpoint."""
    d = (iv.hi - iv.lo) * (frac / 2)
    return Interval(iv.lo + d, iv.hi - d)


def random_intervals(dtype, seed: int, n: int = 60, scale: float = 3.0, kinds=None) -> Interval:
    """A mix of intervals: containing 0, negative, positive, wide, narrow, points."""
    rng = np.random.default_rng(seed)
    kinds = kinds or ["mixed", "neg", "pos", "wide", "narrow", "point"]
    lo, hi = [], []
    for i in range(n):
        k = kinds[i % len(kinds)]
        if k == "mixed":
            a, b = -rng.uniform(0, scale), rng.uniform(0, scale)
        elif k == "neg":
            b = -rng.uniform(0.01, scale)
            a = b - rng.uniform(0, scale)
        elif k == "pos":
            a = rng.uniform(0.01, scale)
            b = a + rng.uniform(0, scale)
        elif k == "wide":
            a = rng.uniform(-4 * scale, 0)
            b = a + rng.uniform(scale, 8 * scale)
        elif k == "narrow":
            a = rng.uniform(-scale, scale)
            b = a + rng.uniform(0, 1e-4)
        else:
            a = b = rng.uniform(-scale, scale)
        lo.append(a)
        hi.append(b)
    lo_t = torch.tensor(lo, dtype=torch.float64).to(dtype)
    hi_t = torch.tensor(hi, dtype=torch.float64).to(dtype)
    return Interval(torch.minimum(lo_t, hi_t), torch.maximum(lo_t, hi_t))


def samples(iv: Interval, m: int = 2000):
    """[m, ...] long-double points inside iv, endpoints included."""
    lo, hi = ld(iv.lo), ld(iv.hi)
    t = np.linspace(0, 1, m).astype(LD).reshape((m,) + (1,) * lo.ndim)
    s = lo + t * (hi - lo)
    s[0], s[-1] = lo, hi
    return np.clip(s, lo, hi)


def grid2(a: Interval, b: Interval, m: int = 45):
    """Pairs of points over a × b (m × m per pair, endpoints included): ([m, m, K], [m, m, K])."""
    sa, sb = samples(a, m), samples(b, m)
    return sa[:, None], sb[None, :]


def eps_of(dtype) -> float:
    return torch.finfo(dtype).eps


# ------------------------------------------------------------------------------------------
# construction and basic behaviour
# ------------------------------------------------------------------------------------------

def test_construction_and_shape_ops(dtype):
    lo = torch.arange(24, dtype=dtype).reshape(2, 3, 4)
    iv = Interval(lo, lo + 1)
    assert iv.shape == (2, 3, 4) and iv.ndim == 3 and iv.dtype == dtype
    assert torch.equal(iv[..., 0].lo, lo[..., 0]) and torch.equal(iv[1, :, 2:].hi, lo[1, :, 2:] + 1)
    assert iv.reshape(6, 4).shape == (6, 4) and iv.unsqueeze(0).shape == (1, 2, 3, 4)
    assert iv[:, :1].expand(2, 5, 4).shape == (2, 5, 4)
    assert iv.transpose(0, 2).shape == (4, 3, 2) and iv.mT.shape == (2, 4, 3)
    assert len(iv.unbind(-1)) == 4 and iv.flatten(1).shape == (2, 12)
    assert torch.equal(iv.width, torch.ones_like(lo)) and torch.equal(iv.mid, lo + 0.5)
    assert bool(iv.contains(lo + 0.25).all()) and not bool(iv.contains(lo - 0.25).any())
    assert bool(iv.contains(Interval(lo + 0.1, lo + 0.9)).all())
    p = Interval.point(lo)
    assert torch.equal(p.lo, p.hi)
    with pytest.raises(ValueError):
        Interval(lo + 1, lo)
    with pytest.raises(ValueError):
        Interval(torch.tensor([float("nan")], dtype=dtype))
    with pytest.raises(TypeError):
        bool(iv)
    with pytest.raises(AttributeError):
        iv.lo = lo


def test_outward_conversion_of_constants():
    x = Interval(torch.ones(3, dtype=torch.float32))
    y = x * 0.1                                  # 0.1 (a double) is not a float32 number
    assert bool((y.lo < y.hi).all())
    assert_encloses(y, np.full(3, LD(0.1)), "0.1 bracket")
    z = Interval(torch.ones(3, dtype=torch.float32)) + torch.full((3,), 0.1, dtype=torch.float64)
    assert z.dtype == torch.float64              # promotion like torch
    assert_encloses(z, np.full(3, LD(1.0) + LD(0.1)), "promotion")
    d = Interval(torch.tensor([0.1], dtype=torch.float64)).to(torch.float32)
    assert d.dtype == torch.float32
    assert_encloses(d, np.array([LD(0.1)]), "to()")
    # exact operations keep degenerate intervals degenerate
    e = Interval(torch.tensor([1.5, -2.0, 0.25])) * 2 + 1 - torch.tensor([0.5, 0.0, 0.0])
    assert torch.equal(e.lo, e.hi) and torch.equal(e.lo, torch.tensor([3.5, -3.0, 1.5]))


def test_errors(dtype):
    x = Interval(torch.tensor([-1.0, 1.0], dtype=dtype), torch.tensor([1.0, 2.0], dtype=dtype))
    with pytest.raises(ValueError):
        1.0 / x
    with pytest.raises(ValueError):
        x / torch.tensor([1.0, 0.0], dtype=dtype)
    with pytest.raises(ValueError):
        x / 0
    with pytest.raises(ValueError):
        I.log(x)
    with pytest.raises(ValueError):
        I.sqrt(x)
    with pytest.raises(ValueError):
        x ** 0.5
    with pytest.raises(ValueError):
        x ** -1
    with pytest.raises(ValueError):
        x ** x
    assert torch.equal((x ** 2.0).hi, (x ** 2).hi)


@pytest.mark.parametrize("emax", [20, 2000])
def test_directed_rounding_primitives_against_exact_rationals(dtype, device, emax):
    """dn ≤ exact ≤ up for + × ÷ √ on random floats of many magnitudes (incl. over/underflow);
    in the normal range (emax=20) dn and up are the two floats around the exact value."""
    from ssr_torch.intervals import _add_down, _add_up, _consts, _prod_dir, _quot_dir, _sqrt_dir
    rng = np.random.default_rng(12)
    k = _consts(dtype)
    n = 400
    top = 1024 if dtype == torch.float64 else 128            # |x| < 2**top: finite in dtype
    lo_e, hi_e = (-emax, emax) if emax < top else (-top - 20, top)   # incl. subnormals
    def rnd():
        x = np.ldexp(rng.uniform(-1, 1, n), rng.integers(lo_e, hi_e, n))
        x[:20] = 0.0
        x[20:40] = rng.integers(-5, 5, 20)
        return torch.tensor(x).to(dtype).to(device)
    a, b = rnd(), rnd()
    b = torch.where(b == 0, torch.ones_like(b), b)
    res = {"add": ((_add_down(a, b), _add_up(a, b)), lambda x, y: Fraction(x) + Fraction(y)),
           "mul": (_prod_dir(a, b, k), lambda x, y: Fraction(x) * Fraction(y)),
           "div": (_quot_dir(a, b, k), lambda x, y: Fraction(x) / Fraction(y))}
    inf = float("inf")
    for name, ((dn, up), exact) in res.items():
        dn_l, up_l, a_l, b_l = dn.cpu().tolist(), up.cpu().tolist(), a.cpu().tolist(), b.cpu().tolist()
        nxt = torch.nextafter(dn, torch.full_like(dn, inf)).cpu().tolist()
        for d, u, x, y, nx in zip(dn_l, up_l, a_l, b_l, nxt):
            ex = exact(x, y)
            assert (d == -inf or Fraction(d) <= ex) and (u == inf or Fraction(u) >= ex), (name, x, y, d, u)
            if emax == 20:
                assert u == d or u == nx, (name, x, y, d, u)
                assert (u == d) == (Fraction(d) == ex), (name, x, y)
    dn, up = _sqrt_dir(a.abs(), k)
    for d, u, x in zip(dn.cpu().tolist(), up.cpu().tolist(), a.abs().cpu().tolist()):
        assert (d <= 0 or Fraction(d) ** 2 <= Fraction(x)) and (u == inf or Fraction(u) ** 2 >= Fraction(x))


# ------------------------------------------------------------------------------------------
# binary operations
# ------------------------------------------------------------------------------------------

BINARY = {
    "add": (lambda a, b: a + b, lambda a, b: a + b),
    "sub": (lambda a, b: a - b, lambda a, b: a - b),
    "mul": (lambda a, b: a * b, lambda a, b: a * b),
    "div": (lambda a, b: a / b, lambda a, b: a / b),
}


def _true_range(name, a: Interval, b: Interval):
    al, ah, bl, bh = ld(a.lo), ld(a.hi), ld(b.lo), ld(b.hi)
    if name == "add":
        return al + bl, ah + bh
    if name == "sub":
        return al - bh, ah - bl
    op = BINARY[name][1]
    c = np.stack([op(al, bl), op(al, bh), op(ah, bl), op(ah, bh)])
    return c.min(0), c.max(0)


@pytest.mark.parametrize("name", list(BINARY))
def test_binary_interval_interval(name, dtype, device):
    a = random_intervals(dtype, 1).to(device=device)
    kinds = ["pos", "neg", "narrow", "point"] if name == "div" else None
    b = random_intervals(dtype, 2, kinds=kinds).to(device=device)
    if name == "div":                            # keep divisors away from 0
        b = Interval(torch.where(b.lo.abs() < 0.01, b.lo + 0.05, b.lo),
                     torch.where(b.lo.abs() < 0.01, b.hi + 0.05, b.hi))
    iv_op, ld_op = BINARY[name]
    r = iv_op(a, b)
    xa, xb = grid2(a, b)
    assert_encloses(r, ld_op(xa, xb), name)
    tl, th = _true_range(name, a, b)
    assert_tight(r, tl, th, eps_of(dtype), what=name)


@pytest.mark.parametrize("name", list(BINARY))
def test_binary_with_tensors_and_scalars(name, dtype):
    a = random_intervals(dtype, 3)
    rng = np.random.default_rng(4)
    c_np = rng.uniform(0.2, 3.0, a.shape) * rng.choice([-1, 1], a.shape)
    c = torch.tensor(c_np, dtype=dtype)
    iv_op, ld_op = BINARY[name]
    sa = samples(a)
    assert_encloses(iv_op(a, c), ld_op(sa, ld(c)), name + " (tensor right)")
    assert_encloses(iv_op(a, 0.7), ld_op(sa, LD(0.7)), name + " (scalar right)")
    # tensor and scalar on the left
    if name != "div":
        assert_encloses(iv_op(c, a), ld_op(ld(c), sa), name + " (tensor left)")
        assert_encloses(iv_op(-1.3, a), ld_op(LD(-1.3), sa), name + " (scalar left)")
    else:
        pos = Interval(a.mag + 0.5, a.mag + 1.0)
        assert_encloses(iv_op(c, pos), ld_op(ld(c), samples(pos)), "tensor / interval")
        assert_encloses(iv_op(2.5, pos), ld_op(LD(2.5), samples(pos)), "scalar / interval")
    # tightness against a constant tensor (exact per endpoint up to rounding)
    r = iv_op(a, c)
    tl, th = _true_range(name, a, Interval(c))
    assert_tight(r, tl, th, eps_of(dtype), what=name)


def test_neg_and_extreme_values(dtype):
    k = torch.finfo(dtype)
    a = Interval(torch.tensor([-k.max, k.tiny, 0.0, -1.0], dtype=dtype),
                 torch.tensor([k.max, 2 * k.tiny, 0.0, float("inf")], dtype=dtype))
    n = -a
    assert torch.equal(n.lo, -a.hi) and torch.equal(n.hi, -a.lo)
    s = a + a                                    # overflow → ±inf, never NaN
    assert s.lo[0] == -float("inf") and s.hi[0] == float("inf") and s.hi[3] == float("inf")
    p = a * Interval(torch.tensor([0.0, k.tiny, 1.0, 0.0], dtype=dtype))
    assert not bool(torch.isnan(p.lo).any() | torch.isnan(p.hi).any())
    assert p.lo[3] == 0 and p.hi[3] == 0         # 0 · [−1, ∞] = {0}
    assert p.lo[1] <= 0 <= p.hi[1] or p.lo[1] > 0  # underflow: a sound (nextafter) bracket
    assert_encloses(p[1:2], np.array([ld(k.tiny) * ld(k.tiny)]), "underflow")


# ------------------------------------------------------------------------------------------
# unary operations and functions
# ------------------------------------------------------------------------------------------

def _sincos_true(lo, hi, fn, c_max):
    vals = np.stack([fn(lo), fn(hi)])
    tlo, thi = vals.min(0), vals.max(0)
    def has(c):
        return np.ceil((lo - c) / (2 * PI)) <= (hi - c) / (2 * PI)
    thi = np.where(has(c_max), LD(1), thi)
    tlo = np.where(has(c_max + PI), LD(-1), tlo)
    return tlo, thi


UNARY = {
    # name: (interval fn, long-double fn, kinds/scale, true range(lo, hi) or None, ulps)
    "exp": (I.exp, np.exp, dict(scale=10.0), "inc", 20),
    "log": (I.log, np.log, dict(kinds=["pos", "narrow_pos"]), "inc", 20),
    "tanh": (I.tanh, np.tanh, dict(scale=4.0), "inc", 20),
    "sqrt": (I.sqrt, np.sqrt, dict(kinds=["pos", "narrow_pos", "zero_lo"]), "inc", 2),
    "abs": (I.abs, np.abs, {}, "abs", 0.5),
    "square": (I.square, np.square, {}, "sq", 2),
    "sin": (I.sin, np.sin, dict(scale=4.0), "sin", 20),
    "cos": (I.cos, np.cos, dict(scale=4.0), "cos", 20),
}


def _domain_intervals(name, dtype, seed, spec):
    kinds = spec.get("kinds")
    scale = spec.get("scale", 3.0)
    if kinds and "narrow_pos" in kinds:
        base = random_intervals(dtype, seed, kinds=["pos", "narrow", "point"], scale=scale)
        lo = base.lo.abs() + 1e-3
        hi = lo + (base.hi - base.lo)
        if "zero_lo" in kinds:
            lo = torch.where(torch.arange(lo.numel()) % 5 == 0, torch.zeros_like(lo), lo)
        return Interval(lo, hi)
    return random_intervals(dtype, seed, scale=scale)


@pytest.mark.parametrize("name", list(UNARY))
def test_unary(name, dtype, device):
    iv_fn, ld_fn, spec, kind, ulps = UNARY[name]
    x = _domain_intervals(name, dtype, 10 + len(name), spec).to(device=device)
    if name in ("sin", "cos"):                   # add very wide, large-argument and near-extremum ones
        extra_lo = torch.tensor([-100.0, 1e3, 1e3 + 0.5, np.pi / 2 - 1e-3, -np.pi, 0.0, 3 * np.pi / 2,
                                 -2 * np.pi, 5.0], dtype=torch.float64)
        extra_hi = extra_lo + torch.tensor([300.0, 6.3, 1.0, 2e-3, 1e-6, 6.2, 1e-7, 2e-2, 1.0],
                                           dtype=torch.float64)
        x = I.cat([x, Interval(extra_lo.to(dtype), extra_hi.to(dtype)).to(device=device)], 0)
    r = iv_fn(x)
    assert r.dtype == dtype and r.shape == x.shape
    s = samples(x)
    assert_encloses(r, ld_fn(s), name)
    lo, hi = ld(x.lo), ld(x.hi)
    if kind == "inc":
        tl, th = ld_fn(lo), ld_fn(hi)
    elif kind == "abs":
        tl = np.where(lo > 0, lo, np.where(hi < 0, -hi, LD(0)))
        th = np.maximum(np.abs(lo), np.abs(hi))
    elif kind == "sq":
        mig = np.where(lo > 0, lo, np.where(hi < 0, -hi, LD(0)))
        tl, th = mig ** 2, np.maximum(lo ** 2, hi ** 2)
    else:
        tl, th = _sincos_true(lo, hi, ld_fn, PI / 2 if kind == "sin" else LD(0))
    assert_tight(r, tl, th, eps_of(dtype), ulps=ulps, what=name)
    if name in ("sin", "cos", "tanh"):
        assert bool((r.lo >= -1).all() & (r.hi <= 1).all())
    if name in ("exp", "abs", "square", "sqrt"):
        assert bool((r.lo >= 0).all())


def test_sin_cos_wide_is_full_range(dtype):
    x = Interval(torch.tensor([-3.0, 10.0, 1e7], dtype=dtype), torch.tensor([3.3, 17.0, 1e7 + 1], dtype=dtype))
    for fn in (I.sin, I.cos):
        r = fn(x)
        assert torch.equal(r.lo, -torch.ones(3, dtype=dtype)) and torch.equal(r.hi, torch.ones(3, dtype=dtype))


@pytest.mark.parametrize("n", [0, 1, 2, 3, 4, 5, 7])
def test_integer_powers(n, dtype):
    x = random_intervals(dtype, 20 + n, scale=2.5)
    r = x ** n
    s = samples(x)
    assert_encloses(r, s ** n, f"pow {n}")
    lo, hi = ld(x.lo), ld(x.hi)
    if n % 2 == 0:
        mig = np.where(lo > 0, lo, np.where(hi < 0, -hi, LD(0)))
        tl, th = mig ** n, np.maximum(np.abs(lo), np.abs(hi)) ** n
        if n:
            assert bool((r.lo >= 0).all())
            contains0 = (x.lo <= 0) & (x.hi >= 0)
            assert bool((r.lo[contains0] == 0).all())      # tight: [0, max] around 0
    else:
        tl, th = lo ** n, hi ** n
    assert_tight(r, tl, th, eps_of(dtype), ulps=n + 1, what=f"pow {n}")
    # exact results stay exact
    p = Interval(torch.tensor([2.0, -3.0, 0.5], dtype=dtype)) ** 3
    assert torch.equal(p.lo, p.hi) and torch.equal(p.lo, torch.tensor([8.0, -27.0, 0.125], dtype=dtype))


def test_minimum_maximum(dtype):
    a, b = random_intervals(dtype, 30), random_intervals(dtype, 31)
    xa, xb = grid2(a, b)
    for fn, ref in ((I.minimum, np.minimum), (I.maximum, np.maximum)):
        r = fn(a, b)
        assert_encloses(r, ref(xa, xb), fn.__name__)
        tl, th = ref(ld(a.lo), ld(b.lo)), ref(ld(a.hi), ld(b.hi))
        assert_tight(r, tl, th, eps_of(dtype), ulps=0, what=fn.__name__)
        assert_encloses(fn(a, 0.5), ref(samples(a), LD(0.5)), fn.__name__ + " scalar")
    t = torch.tensor([1.0, -2.0], dtype=dtype)
    assert torch.equal(I.minimum(t, 0.0), torch.tensor([0.0, -2.0], dtype=dtype))


def test_sum_stack_cat_matmul(dtype, device):
    rng = np.random.default_rng(5)
    lo = torch.tensor(rng.uniform(-1, 1, (7, 1000)), dtype=dtype, device=device)
    iv = Interval(lo, lo + torch.tensor(rng.uniform(0, 0.1, (7, 1000)), dtype=dtype, device=device))
    s = iv.sum(-1)
    tl, th = ld(iv.lo).sum(-1), ld(iv.hi).sum(-1)
    assert_encloses(s, np.stack([tl, th]), "sum")
    assert iv.sum((0, 1)).shape == () and iv.sum(0, keepdim=True).shape == (1, 1000)
    # relative slack of a 1000-term sum is a few ulps of Σ|x|
    w_excess = (ld(s.hi) - ld(s.lo)) - (th - tl)
    assert np.all(w_excess <= LD(4 * eps_of(dtype)) * np.abs(ld(iv.mag)).sum(-1) + LD(1e-300))
    # degenerate sums of exactly representable values stay exact
    e = Interval(torch.full((5, 16), 0.25, dtype=dtype)).sum(-1)
    assert torch.equal(e.lo, e.hi) and torch.equal(e.lo, torch.full((5,), 4.0, dtype=dtype))
    # stack / cat with mixed tensors
    t = torch.zeros(7, dtype=dtype, device=device)
    st = I.stack([s, t, s], dim=-1)
    assert st.shape == (7, 3) and torch.equal(st.lo[:, 1], t)
    assert I.cat([iv, iv], dim=0).shape == (14, 1000)
    assert torch.equal(I.stack([t, t], 0), torch.stack([t, t], 0))
    # matmul_const: exact range per row
    M = torch.tensor(rng.normal(size=(4, 6)), dtype=dtype, device=device)
    box = Interval(lo[:5, :6], lo[:5, :6] + 0.3)                    # [5, 6]
    y = I.matmul_const(M, box)                                      # [5, 4]
    Ml, bl, bh = ld(M), ld(box.lo), ld(box.hi)
    tl = np.minimum(Ml * bl[:, None, :], Ml * bh[:, None, :]).sum(-1)
    th = np.maximum(Ml * bl[:, None, :], Ml * bh[:, None, :]).sum(-1)
    assert_tight(y, tl, th, eps_of(dtype), ulps=16, what="matmul_const")
    pts = ld(box.lo)[None] + rng.uniform(0, 1, (300, 5, 6)).astype(LD) * (bh - bl)[None]
    assert_encloses(y, np.einsum("ij,snj->sni", Ml, pts), "matmul_const")
    assert_encloses(box @ M.mT, np.einsum("ij,snj->sni", Ml, pts), "@")
    assert torch.allclose(I.matmul_const(M, lo[:5, :6]), lo[:5, :6] @ M.mT)


# ------------------------------------------------------------------------------------------
# the checks have teeth
# ------------------------------------------------------------------------------------------

def test_containment_check_catches_wrong_enclosures(dtype):
    a, b = random_intervals(dtype, 1), random_intervals(dtype, 2)
    xa, xb = grid2(a, b)
    good = a * b
    assert_encloses(good, xa * xb)
    with pytest.raises(AssertionError):
        assert_encloses(shrink(good), xa * xb)
    x = Interval(torch.tensor([-1.0, 2.0, -8.0], dtype=dtype), torch.tensor([1.5, 3.0, 4.0], dtype=dtype))
    with pytest.raises(AssertionError):
        assert_encloses(shrink(I.sin(x)), np.sin(samples(x)))
    with pytest.raises(AssertionError):                            # a widened result is not tight
        assert_tight(Interval(good.lo - 1e-3, good.hi), *_true_range("mul", a, b), eps_of(dtype))


# ------------------------------------------------------------------------------------------
# Van der Pol (DESIGN §3)
# ------------------------------------------------------------------------------------------

def vdp(x, u, theta):
    x1, x2 = x[..., 0], x[..., 1]
    tau = TAU
    return I.stack([x1 + tau * x2, x2 + (-x1 + theta[..., 0] * (1 - x1 ** 2) * x2) * tau + u[..., 0]], dim=-1)


def vdp_gamma_closed(x, theta):
    """γ = f(x, u; θ) − f(x, u; θ0) in closed form, written as model code."""
    x1, x2 = x[..., 0], x[..., 1]
    return I.stack([0.0 * x1, TAU * (theta[..., 0] - THETA0) * (1 - x1 ** 2) * x2], dim=-1)


def vdp_boxes(dtype, h: float = 0.05, lim: float = 3.0):
    edges = torch.arange(-lim, lim, h, dtype=torch.float64)
    g1, g2 = torch.meshgrid(edges, edges, indexing="ij")
    lo = torch.stack([g1.reshape(-1), g2.reshape(-1)], -1).to(dtype)
    hi = (torch.stack([g1.reshape(-1), g2.reshape(-1)], -1) + h).to(dtype)
    return Interval(lo, hi)                                        # [14400, 2]


THETA_BOX = (0.7, 1.3)


def _sampled_gamma_sup(box: Interval, theta: Interval, m: int = 11):
    """max over an m×m grid of each box (endpoints included) and θ ∈ Θ of |γ| (long double)."""
    lo, hi = ld(box.lo), ld(box.hi)                                # [K, 2]
    t = np.linspace(0, 1, m).astype(LD)
    x1 = lo[:, None, 0] + t[None] * (hi[:, None, 0] - lo[:, None, 0])   # [K, m]
    x2 = lo[:, None, 1] + t[None] * (hi[:, None, 1] - lo[:, None, 1])
    prod = np.abs((1 - x1[:, :, None] ** 2) * x2[:, None, :])      # [K, m, m]
    dth = max(abs(ld(theta.lo)[0] - LD(THETA0)), abs(ld(theta.hi)[0] - LD(THETA0)))
    return LD(TAU) * dth * prod.reshape(len(lo), -1).max(-1)       # |γ| is linear in |θ − θ0|


def test_vdp_gamma_norm_bound(dtype):
    box = vdp_boxes(dtype)
    theta = Interval(torch.tensor([THETA_BOX[0]], dtype=dtype), torch.tensor([THETA_BOX[1]], dtype=dtype))
    u = torch.zeros(1, dtype=dtype)
    sup_s = _sampled_gamma_sup(box, theta)
    # closed form γ, run on intervals
    b_cf = I.norm_upper(I.bound(vdp_gamma_closed, box, theta))
    # generic: mean-value form of f(x, u; θ) − f(x, u; θ0) in θ
    f_theta = lambda th, x, u_: vdp(x, u_, th)
    b_mv = I.norm_upper(I.difference_bound(f_theta, theta, torch.tensor([THETA0], dtype=dtype), box, u))
    # naive difference of the two enclosures: sound but loose (dependency problem)
    b_naive = I.norm_upper(I.bound(vdp, box, u, theta) - I.bound(vdp, box, u, torch.tensor([THETA0], dtype=dtype)))
    for b, nm in ((b_cf, "closed form"), (b_mv, "mean value"), (b_naive, "naive")):
        assert b.shape == (box.shape[0],)
        assert np.all(ld(b) >= sup_s), nm
    for b, nm in ((b_cf, "closed form"), (b_mv, "mean value")):
        assert np.all(ld(b) <= LD(1.5) * sup_s + LD(1e-12)), nm
        assert np.all(ld(b) <= sup_s * (1 + LD(64 * eps_of(dtype))) + LD(1e-30)), nm  # in fact exact
    assert np.max(ld(b_naive) / sup_s) > 2                          # documents the looseness
    with pytest.raises(AssertionError):                             # teeth: a 10 % smaller bound fails
        assert np.all(ld(b_cf * 0.9) >= sup_s)


def vdp_jac_closed(x1, x2, th):
    """Exact Jacobian ∂f/∂x (long double)."""
    t = LD(TAU)
    one = np.ones_like(x1)
    return np.stack([np.stack([one, t * one], -1),
                     np.stack([t * (-1 - 2 * th * x1 * x2), 1 + t * th * (1 - x1 ** 2)], -1)], -2)


def test_vdp_closed_jacobian_matches_autograd():
    rng = np.random.default_rng(7)
    x = torch.tensor(rng.uniform(-3, 3, (50, 2)), dtype=torch.float64, requires_grad=True)
    th = torch.tensor(rng.uniform(0.7, 1.3, (50, 1)), dtype=torch.float64)
    out = vdp(x, torch.zeros(50, 1, dtype=torch.float64), th)
    rows = [torch.autograd.grad(out[:, i].sum(), x, retain_graph=True)[0] for i in range(2)]
    J = torch.stack(rows, -2).numpy()
    xd = x.detach().numpy().astype(LD)
    Jc = vdp_jac_closed(xd[:, 0], xd[:, 1], th[:, 0].numpy().astype(LD))
    assert np.allclose(J, Jc.astype(np.float64), rtol=1e-14, atol=1e-15)


def test_vdp_jacobian_enclosure_and_spectral_norm(dtype):
    rng = np.random.default_rng(8)
    box = vdp_boxes(dtype)[rng.choice(14400, 300, replace=False)]   # [300, 2]
    theta = Interval(torch.tensor([THETA_BOX[0]], dtype=dtype), torch.tensor([THETA_BOX[1]], dtype=dtype))
    J = I.jacobian_bound(vdp, box, torch.zeros(1, dtype=dtype), theta)
    assert J.shape == (300, 2, 2)
    m = 40
    lo, hi = ld(box.lo), ld(box.hi)
    tt = rng.uniform(0, 1, (m, 300, 2)).astype(LD)
    tt[:4] = np.array([[0, 0], [0, 1], [1, 0], [1, 1]], dtype=LD)[:, None, :]    # corners
    pts = lo[None] + tt * (hi - lo)[None]
    t_lo, t_hi = ld(theta.lo)[0], ld(theta.hi)[0]                # the dtype's Θ box
    ths = t_lo + rng.uniform(0, 1, (m, 300)).astype(LD) * (t_hi - t_lo)
    ths[:2] = [t_lo], [t_hi]
    Js = vdp_jac_closed(pts[..., 0], pts[..., 1], ths)              # [m, 300, 2, 2]
    assert_encloses(J, Js, "VdP Jacobian")
    with pytest.raises(AssertionError):
        assert_encloses(shrink(J[:, 1:, :1]), Js[:, :, 1:, :1], "shrunk")
    sn = I.spectral_norm_upper(J)
    assert sn.shape == (300,)
    s_max = np.linalg.norm(Js.astype(np.float64), ord=2, axis=(-2, -1)).max(0)
    assert np.all(sn.double().numpy() >= s_max * (1 + 1e-12))
    assert np.all(sn.double().numpy() <= 1.5 * s_max)


# ------------------------------------------------------------------------------------------
# linear maps, derivative rules, spectral norm bounds
# ------------------------------------------------------------------------------------------

def test_linear_map_exact(dtype):
    rng = np.random.default_rng(9)
    A = torch.tensor(rng.normal(size=(3, 3)), dtype=dtype)
    lo = torch.tensor(rng.uniform(-2, 2, (64, 3)), dtype=dtype)
    box = Interval(lo, lo + 0.25)
    for f in (lambda x: I.matmul_const(A, x), lambda x: x @ A.mT):
        J = I.jacobian_bound(f, box)
        assert J.shape == (64, 3, 3)
        assert torch.equal(J.lo, A.expand(64, 3, 3)) and torch.equal(J.hi, A.expand(64, 3, 3))
        nb = I.norm_upper(I.bound(f, box))                           # ‖·‖ of the exact row ranges
        Al, bl, bh = ld(A), ld(box.lo), ld(box.hi)
        rl = np.minimum(Al * bl[:, None], Al * bh[:, None]).sum(-1)
        rh = np.maximum(Al * bl[:, None], Al * bh[:, None]).sum(-1)
        exact = np.sqrt((np.maximum(rl ** 2, rh ** 2)).sum(-1))
        assert np.all(ld(nb) >= exact) and np.all(ld(nb) <= exact * (1 + LD(32 * eps_of(dtype))))
    true = np.linalg.norm(A.double().numpy(), 2)
    sn = I.spectral_norm_upper(Interval(A)).item()
    assert true * (1 - 1e-15) <= sn <= true * (1 + 64 * eps_of(dtype))
    assert I.spectral_norm_upper(A).item() == sn                    # a tensor is a point matrix


def test_spectral_norm_bounds(dtype):
    rng = np.random.default_rng(10)
    c = torch.tensor(rng.normal(size=(200, 3, 4)), dtype=dtype)
    r = torch.tensor(rng.uniform(0, 0.05, (200, 3, 4)), dtype=dtype)
    J = Interval(c - r, c + r)
    sn = I.spectral_norm_upper(J)
    assert sn.shape == (200,)
    # sampled matrices from the box, vertices included
    t = rng.uniform(-1, 1, (64, 200, 3, 4))
    t[:8] = np.sign(t[:8])
    Ms = c.double().numpy()[None] + t * r.double().numpy()[None]
    s_max = np.linalg.norm(Ms, ord=2, axis=(-2, -1)).max(0)
    assert np.all(sn.double().numpy() >= s_max)
    assert np.all(sn.double().numpy() <= 1.2 * s_max)
    # non-negative, diagonal and zero matrices
    D = Interval(torch.diag_embed(torch.tensor([[2.0, 1.0, 0.5], [0.0, 0.0, 0.0]], dtype=dtype)))
    snd = I.spectral_norm_upper(D)
    assert 2.0 <= snd[0].item() <= 2.0 * (1 + 16 * eps_of(dtype)) and snd[1].item() == 0.0
    inf = Interval(torch.tensor([[1.0, -float("inf")], [0.0, 1.0]], dtype=dtype),
                   torch.tensor([[1.0, 0.0], [0.0, 1.0]], dtype=dtype))
    assert I.spectral_norm_upper(inf).item() == float("inf")


def _elementary(x):
    x0, x1 = x[..., 0], x[..., 1]
    return I.stack([
        I.sin(x0) * I.exp(x1) - x0 / 3.0,
        I.cos(x0 * x1) + I.tanh(x1) / (2 + x0 ** 2),
        I.log(1.5 + x0) * I.sqrt(2 + x1) + (x1 - 0.3) ** 3,
        I.abs(x0 - 0.1) + I.maximum(x0, x1) - I.minimum(x0, 0.2 * x1),
        2.0 / (3 + x1) + I.square(x0) * I.sin(x1 * 4),
        I.stack([x0, x1], -1).sum(-1) * I.cat([x0.unsqueeze(-1), x1.unsqueeze(-1)], -1)[..., 1],
    ], dim=-1)


def test_dual_rules_contain_autograd(dtype):
    rng = np.random.default_rng(11)
    lo = torch.tensor(rng.uniform(-0.45, 0.35, (80, 2)), dtype=dtype)
    w = torch.tensor(rng.uniform(0, 0.1, (80, 2)), dtype=dtype)
    box = Interval(lo, lo + w)
    J = I.jacobian_bound(_elementary, box)
    assert J.shape == (80, 6, 2)
    V = I.bound(_elementary, box)
    pts = box.lo.double()[None] + torch.tensor(rng.uniform(0, 1, (30, 80, 2))) * (box.hi - box.lo).double()[None]
    pts = pts.reshape(-1, 2).requires_grad_(True)
    out = _elementary(pts)
    rows = [torch.autograd.grad(out[:, i].sum(), pts, retain_graph=True)[0] for i in range(6)]
    Js = torch.stack(rows, -2).detach().reshape(30, 80, 6, 2).numpy().astype(LD)
    vals = out.detach().reshape(30, 80, 6).numpy().astype(LD)
    # float64 references: allow their own rounding (a few ulps)
    tol = LD(1e-13)
    assert_encloses(Interval(J.lo.double() - 1e-13, J.hi.double() + 1e-13), Js, "dual derivative")
    assert_encloses(Interval(V.lo.double() - 1e-13, V.hi.double() + 1e-13), vals, "dual value")
    assert tol > 0
    with pytest.raises(AssertionError):
        assert_encloses(shrink(J), Js)


def test_dual_shape_ops_and_constants(dtype):
    box = Interval(torch.zeros(4, 3, dtype=dtype), torch.ones(4, 3, dtype=dtype) * 0.5)
    def f(x):
        y = x.reshape(4, 3, 1).expand(4, 3, 2).transpose(-1, -2)        # [4, 2, 3]
        z = y.sum(-2)                                                    # 2x
        a, b, c = z.unbind(-1)
        k = torch.tensor([1.0, -2.0, 3.0], dtype=dtype)
        return I.stack([a * b, c - 1.0, (x * k).sum(-1), 1.0 - x[:, 2], (x / 4.0)[..., 0]], -1)
    J = I.jacobian_bound(f, box)
    assert J.shape == (4, 5, 3)
    assert torch.equal(J.lo[:, 1], torch.tensor([0.0, 0.0, 2.0], dtype=dtype).expand(4, 3))
    assert torch.equal(J.lo[:, 2], torch.tensor([1.0, -2.0, 3.0], dtype=dtype).expand(4, 3))
    assert torch.equal(J.hi[:, 3], torch.tensor([0.0, 0.0, -1.0], dtype=dtype).expand(4, 3))
    assert torch.equal(J.hi[:, 4], torch.tensor([0.25, 0.0, 0.0], dtype=dtype).expand(4, 3))
    # ∂(4 x0 x1)/∂x0 = 4 x1 ∈ [0, 2]
    assert torch.equal(J.lo[:, 0, 0], torch.zeros(4, dtype=dtype)) and torch.equal(J.hi[:, 0, 0], torch.full((4,), 2.0, dtype=dtype))
    # a function that ignores x has a zero Jacobian
    Z = I.jacobian_bound(lambda x: torch.ones(4, 2, dtype=dtype), box)
    assert Z.shape == (4, 2, 3) and bool((Z.lo == 0).all() & (Z.hi == 0).all())
    with pytest.raises(ValueError):
        I.jacobian_bound(lambda x: 1.0 / (x - 0.25), box)


def test_spectral_norm_of_a_repeated_matrix_is_computed_once():
    """A batch of one repeated interval matrix (a model linear in x: one Jacobian for every
    cell) gets exactly the bound of the full batched computation; a batch with one different
    entry takes the full path and still bounds the brute-force norms of its vertices."""
    import itertools

    from ssr_torch.intervals import _spectral_norm_upper

    g = torch.Generator().manual_seed(3)
    lo = torch.rand(3, 3, generator=g, dtype=torch.float64) - 0.5
    J = Interval(lo.expand(50, 3, 3), (lo + 0.1).expand(50, 3, 3))
    fast = I.spectral_norm_upper(J)
    assert fast.shape == (50,) and torch.equal(fast, _spectral_norm_upper(J))
    other = Interval(J.lo.clone(), J.hi.clone())
    other.hi[7] += 0.5  # one cell differs: no shortcut
    out = I.spectral_norm_upper(other)
    assert torch.equal(out, _spectral_norm_upper(other)) and out[7] > out[0]
    signs = torch.tensor(list(itertools.product([0.0, 1.0], repeat=9)),
                         dtype=torch.float64).reshape(-1, 3, 3)
    verts = other.lo[7] + signs * (other.hi[7] - other.lo[7])  # the box's vertices
    assert torch.linalg.matrix_norm(verts, ord=2).max() <= out[7]
