"""Parametric stochastic models x⁺ = f(x, u; θ) + w, their noise and their parameter sets.

The paper (Sec. IV-A, eq. (lti_uncertain)) writes the linear model as x⁺ = Ax + Bu + w + θ;
this module allows a general input matrix E for θ (x⁺ = Ax + Bu + Eθ + w, E = I by default).
Noise is w ~ N(0, Σ) with Σ = L Lᵀ; every δ is computed in the whitened norm ‖v‖_Σ = ‖L⁻¹v‖₂
(DESIGN §2). :class:`UniformNoise` (independent axes, w_d ~ U[−r_d, r_d]) is the bounded
family: the interval MDP bounds it (DESIGN §10) and the SSR relations take it with its own total
variation of shifted boxes (DESIGN §2, L = diag(r)).
"""

from __future__ import annotations

import itertools
import math
from fractions import Fraction
from dataclasses import dataclass, field
from typing import Any, Callable, Mapping, Optional, Sequence

import numpy as np
import torch

from .errors import InputError

__all__ = [
    "sample_thetas",
    "GaussianNoise",
    "UniformNoise",
    "ParameterSet",
    "LinearParametricSystem",
    "NonlinearParametricSystem",
    "as_matrix",
    "as_vector",
    "box_vertices",
]


def as_matrix(value, name: str, shape: Optional[tuple] = None) -> np.ndarray:
    """A finite 2-D float64 array from nested lists, or an :class:`InputError` naming ``name``."""
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise InputError(name, "must be a matrix of numbers (a list of equal-length rows)") from None
    if arr.ndim != 2:
        raise InputError(name, f"must be a matrix (list of rows), got an array of shape {arr.shape}")
    if shape is not None:
        want = tuple(arr.shape[i] if s is None else s for i, s in enumerate(shape))
        if arr.shape != want:
            raise InputError(name, f"must have shape {want}, got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise InputError(name, "must contain only finite numbers")
    return arr


def as_vector(value, name: str, length: Optional[int] = None) -> np.ndarray:
    """A finite 1-D float64 array (a scalar is a vector of length 1)."""
    try:
        arr = np.atleast_1d(np.asarray(value, dtype=np.float64))
    except (TypeError, ValueError):
        raise InputError(name, "must be a list of numbers") from None
    if arr.ndim != 1:
        raise InputError(name, f"must be a list of numbers, got an array of shape {arr.shape}")
    if length is not None and arr.shape[0] != length:
        raise InputError(name, f"must have {length} entries, got {arr.shape[0]}")
    if not np.all(np.isfinite(arr)):
        raise InputError(name, "must contain only finite numbers")
    return arr


@dataclass(frozen=True)
class GaussianNoise:
    """Additive noise w ~ N(0, Σ).

    Attributes:
        cov: Σ, [n, n], symmetric positive definite.
        chol: L with Σ = L Lᵀ (lower triangular), [n, n].
    """

    cov: np.ndarray
    chol: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        cov = as_matrix(self.cov, "system.noise_cov")
        n = cov.shape[0]
        if cov.shape != (n, n):
            raise InputError("system.noise_cov", f"must be square, got shape {cov.shape}")
        # relative to Σ's own scale (an absolute 1e-12 let [[1e-12, 1e-12], [0, 1e-12]] pass);
        # then symmetrised, so that every bound (Σ) and the simulation (its Cholesky factor,
        # which reads one triangle) describe the same noise
        if not np.allclose(cov, cov.T, rtol=0.0, atol=1e-12 * np.abs(cov).max()):
            raise InputError("system.noise_cov", "must be symmetric (|Σ_ij − Σ_ji| at most "
                             "1e-12 of its largest entry)")
        cov = (cov + cov.T) / 2
        try:
            chol = np.linalg.cholesky(cov)
        except np.linalg.LinAlgError:
            raise InputError("system.noise_cov", "must be positive definite") from None
        eig = np.linalg.eigvalsh(cov)
        if not eig.min() > 1e-12 * eig.max():  # Cholesky succeeds on rounding: L_nn ≈ 1e-8
            raise InputError("system.noise_cov", f"must be positive definite: its smallest "
                             f"eigenvalue {eig.min():.3g} is at most 1e-12 of its largest "
                             f"{eig.max():.3g} (singular up to rounding); a noise that is "
                             "singular is system.noise_gain with abstraction.reduce_to")
        object.__setattr__(self, "cov", cov)
        object.__setattr__(self, "chol", chol)

    @property
    def dim(self) -> int:
        return self.cov.shape[0]

    @property
    def is_diagonal(self) -> bool:
        return bool(np.all(self.cov == np.diag(np.diag(self.cov))))

    @property
    def sigma(self) -> np.ndarray:
        """Per-axis standard deviations √Σ_dd, [n]."""
        return np.sqrt(np.diag(self.cov))

    def whiten(self, v: np.ndarray) -> np.ndarray:
        """L⁻¹ v for v of shape [..., n]."""
        v = np.asarray(v, dtype=np.float64)
        sol = np.linalg.solve(self.chol, v.reshape(-1, self.dim).T).T
        return sol.reshape(v.shape)

    def norm(self, v: np.ndarray) -> np.ndarray:
        """Whitened norm ‖L⁻¹v‖₂ over the last axis, [...]."""
        return np.linalg.norm(self.whiten(v), axis=-1)

    def tv_shift(self, s) -> np.ndarray:
        """Total variation of w and w + s for shifts s [..., n]: tv(‖L⁻¹s‖₂), [...]
        (:func:`tv_ball`)."""
        return tv_ball_gaussian(self.norm(s))

    def tv_ball(self, g):
        """sup of the total variation of w and w + s over ‖L⁻¹s‖₂ ≤ g: erf(g / (2√2)) (paper
        eq. (global_delta)); floats or arrays."""
        return tv_ball_gaussian(g)

    def sample(self, count: int, generator: torch.Generator) -> torch.Tensor:
        """``count`` draws of w, [count, n] float64 (a simulation's; never a bound's)."""
        L = torch.as_tensor(self.chol, dtype=torch.float64)
        return torch.randn(count, L.shape[1], generator=generator, dtype=torch.float64) @ L.T


@dataclass(frozen=True)
class UniformNoise:
    """Additive noise with independent axes, w_d ~ U[−r_d, r_d] (a bounded disturbance).

    The interval MDP bounds each axis' mass exactly like a Gaussian one (the mass of a cell is
    unimodal in the mean, DESIGN §10), with windows that hold the whole support. The SSR
    relations (Thms 1–4) measure shifts in ‖L⁻¹s‖₂ with L = diag(r) (v = L⁻¹w is uniform on
    [−1, 1]ⁿ) and bound δ with the total variation of two shifted boxes (:meth:`tv_shift`,
    :meth:`tv_ball`, DESIGN §2).

    Attributes:
        radius: r [n], every entry positive.
        chol: L = diag(r) [n, n], the scale of the relations' metric (not a covariance factor).
    """

    radius: np.ndarray
    chol: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        r = as_vector(self.radius, "system.noise_radius")
        if not np.all(r > 0):
            raise InputError("system.noise_radius", f"every radius must be positive, got "
                             f"{r.tolist()}")
        object.__setattr__(self, "radius", r)
        object.__setattr__(self, "chol", np.diag(r))

    def whiten(self, v: np.ndarray) -> np.ndarray:
        """L⁻¹ v = v / r for v of shape [..., n]."""
        return np.asarray(v, dtype=np.float64) / self.radius

    def norm(self, v: np.ndarray) -> np.ndarray:
        """‖L⁻¹v‖₂ over the last axis, [...]."""
        return np.linalg.norm(self.whiten(v), axis=-1)

    def tv_shift(self, s) -> np.ndarray:
        """Total variation of w and w + s for shifts s [..., n]: one minus the overlap of the
        two boxes, 1 − ∏_d (1 − |s_d| / (2 r_d))⁺, [...], raised by :func:`_tv_margin` (the
        float64 evaluation errs by less) so that a bound stays a bound.

        It is quasi-convex in s (the overlap is a product of concave factors, so log-concave):
        its sup over a polytope of shifts sits at a vertex (Thm 3's δ1).
        """
        a = np.clip(np.abs(np.asarray(s, dtype=np.float64)) / (2.0 * self.radius), 0.0, 1.0)
        tv = 1.0 - np.prod(1.0 - a, axis=-1)
        # a zero shift is exact (0); any other gets the margin (a tiny a_d may round 1 − a_d to 1)
        return np.where(np.any(a > 0, axis=-1), np.minimum(1.0, tv + _tv_margin(self.dim)), 0.0)

    def tv_ball(self, g):
        """sup of :meth:`tv_shift` over ‖L⁻¹s‖₂ ≤ g, floats or arrays.

        With a_d = |s_d| / (2r_d), Σ a_d² ≤ g²/4 and tv = 1 − ∏(1 − a_d). For g ≤ 1 every
        a_d ≤ ½, where t ↦ log(1 − √t) is convex, so by Jensen the product is least at equal
        a_d = g / (2√n): tv ≤ 1 − (1 − g/(2√n))ⁿ, attained. For g > 1 the union bound
        tv ≤ Σ a_d ≤ √n·g/2 (capped at 1). Rounded up like :meth:`tv_shift` (g = 0 gives 0).
        """
        n = self.dim
        g = np.maximum(np.asarray(g, dtype=np.float64), 0.0)
        a = np.minimum(g / (2.0 * math.sqrt(n)), 1.0)
        small = 1.0 - (1.0 - a) ** n
        tv = np.where(g <= 1.0, small, np.minimum(1.0, math.sqrt(n) * g / 2.0))
        tv = np.where(g > 0, np.minimum(1.0, tv + _tv_margin(n)), 0.0)
        return float(tv) if tv.ndim == 0 else tv

    @property
    def dim(self) -> int:
        return self.radius.shape[0]

    @property
    def is_diagonal(self) -> bool:
        return True  # independent axes

    @property
    def cov(self) -> np.ndarray:
        """The covariance diag(r²/3) (a moment, for reports; no bound uses it)."""
        return np.diag(self.radius ** 2 / 3.0)

    def sample(self, count: int, generator: torch.Generator) -> torch.Tensor:
        """``count`` draws of w, [count, n] float64 (a simulation's; never a bound's)."""
        r = torch.as_tensor(self.radius, dtype=torch.float64)
        u = torch.rand(count, self.dim, generator=generator, dtype=torch.float64)
        return (2.0 * u - 1.0) * r


def _tv_margin(n: int) -> float:
    """(4n + 8)·u64: above the absolute rounding error of 1 − ∏_d (1 − a_d) in float64 (each
    a_d ∈ [0, 1] off by ≤ 2u relative, each 1 − a_d by ≤ 3u absolute, the product of n factors
    in [0, 1] by ≤ 3nu + nu, the last subtraction by u; ``power`` by a few u more)."""
    return (4 * n + 8) * float(np.finfo(np.float64).eps) / 2


def tv_ball_gaussian(g):
    """Total-variation distance of N(m1, Σ) and N(m2, Σ) with g = ‖m1 − m2‖_Σ:
    tv(g) = 1 − 2Φ(−g/2) = erf(g / (2√2)) (paper eq. (global_delta)); floats and arrays."""
    g = np.asarray(g, dtype=np.float64)
    if g.ndim == 0:
        return math.erf(float(g) / (2.0 * math.sqrt(2.0)))
    # torch's erf (already loaded) rather than scipy.special, whose import costs ~0.3 s
    return torch.special.erf(torch.from_numpy(g / (2.0 * math.sqrt(2.0)))).numpy()


def noise_field(noise) -> str:
    """The config field a noise comes from (for errors): noise_radius, noise_gain, noise_cov."""
    if isinstance(noise, UniformNoise):
        return "system.noise_radius"
    return "system.noise_cov" if isinstance(noise, GaussianNoise) else "system.noise_gain"


def require_gaussian(noise, what: str) -> None:
    """Refuse a noise that is not Gaussian where ``what`` (a method) needs one, naming the
    field and the route that takes it."""
    if isinstance(noise, UniformNoise):
        raise InputError("system.noise_radius", f"{what} needs Gaussian noise "
                         "(system.noise_cov); a uniform noise is taken by the grid routes "
                         "themselves (certificate=ssr, imdp or best)")


def _ellipsoid_box(c: np.ndarray, M: np.ndarray, r2: float) -> tuple:
    """The bounding box c ± r·√diag(M⁻¹) of {θ : (θ − c)ᵀ M (θ − c) ≤ r²}, exact in rationals
    and rounded outward."""
    from .rational import down, fractions, solve, sqrt_bounds, up

    k = len(c)
    Mf = fractions(M)
    R2 = Fraction(float(r2))
    lo, hi = np.empty(k), np.empty(k)
    for d in range(k):
        col = solve(Mf, [Fraction(int(i == d)) for i in range(k)])  # column d of M⁻¹
        if col is None:
            raise InputError("system.theta_shape", "is singular")
        half = Fraction(sqrt_bounds(R2 * col[d])[1])
        lo[d], hi[d] = down(Fraction(float(c[d])) - half), up(Fraction(float(c[d])) + half)
    return lo, hi


def _halfspace_vertices(H: np.ndarray, b: np.ndarray, name: str) -> tuple:
    """(vertices [V, k], lo, hi) of the bounded {θ : Hθ ≤ b} for the given floats, sound: every
    vertex solved and tested in rational arithmetic, then each replaced by the corners of its
    outward float rounding (so that their hull contains the set), lo/hi rounded outward."""
    from .rational import dot, down, fractions, solve, up

    m, k = H.shape
    combos = math.comb(m, k)
    if combos > MAX_VERTEX_SUBSETS:
        raise InputError(f"{name}_H", f"{m} rows in {k} dimensions ({combos} row subsets) are "
                         "too many to enumerate vertices exactly; give Θ by "
                         "system.theta_vertices")
    Hf, bf = fractions(H), fractions(b)[0]
    exact = set()
    for rows in itertools.combinations(range(m), k):
        v = solve([Hf[i] for i in rows], [bf[i] for i in rows])
        if v is None:
            continue
        if all(dot(Hf[j], v) <= bf[j] for j in range(m)):
            exact.add(tuple(v))
    if not exact:
        raise InputError(f"{name}_H", "no vertex of Θ = {θ : Hθ ≤ b} was found")
    corners = set()
    for v in exact:
        choices = [sorted({down(x), up(x)}) for x in v]
        corners.update(itertools.product(*choices))
    verts = np.array(sorted(corners), dtype=np.float64)
    lo = np.array([min(down(v[d]) for v in exact) for d in range(k)])
    hi = np.array([max(up(v[d]) for v in exact) for d in range(k)])
    return verts, lo, hi


#: the most k-row subsets of a halfspace Θ whose vertices are solved exactly
MAX_VERTEX_SUBSETS = 50_000
#: the relative margin of bounds through an ellipsoid's float half axes W = r·M^{-1/2}
#: (eigh's relative error is about cond(M)·u, cond(M) ≤ 1e8 by ParameterSet.ellipsoid)
HALF_AXES_MARGIN = 1e-6


@dataclass(frozen=True)
class ParameterSet:
    """A bounded convex set Θ ⊂ R^k: a polytope stored by its vertices, or an ellipsoid.

    Build it with :meth:`box`, :meth:`from_vertices`, :meth:`from_halfspaces` or
    :meth:`ellipsoid` (Θ = {θ : (θ − c)ᵀ M (θ − c) ≤ r²}, the confidence sets of DESIGN §11).

    Attributes:
        vertices: [V, m] points whose convex hull is Θ (for a box, its 2^m corners). An
            ellipsoid has none: reading it raises, so that no bound silently uses sample points.
        lo, hi: the bounding box of Θ, [m] each (for an ellipsoid rounded outwards).
        is_box: whether Θ is exactly the box [lo, hi].
        center, shape, radius2: an ellipsoid's c [k], M [k, k] (symmetric positive definite)
            and r² ≥ 0; None for a polytope.
    """

    _vertices: Optional[np.ndarray]
    lo: np.ndarray
    hi: np.ndarray
    is_box: bool = False
    center: Optional[np.ndarray] = None
    shape: Optional[np.ndarray] = None
    radius2: Optional[float] = None

    @property
    def dim(self) -> int:
        return self.lo.shape[0]

    @property
    def kind(self) -> str:
        """``box``, ``polytope`` or ``ellipsoid``."""
        return "ellipsoid" if self.shape is not None else ("box" if self.is_box else "polytope")

    @property
    def vertices(self) -> np.ndarray:
        if self.shape is not None:
            raise InputError("system.theta", "an ellipsoidal Θ has no vertices (use its "
                             "half_axes for bounds, sample_thetas for Monte Carlo)")
        return self._vertices

    @property
    def half_axes(self) -> np.ndarray:
        """An ellipsoid's W = r·M^{-1/2} [k, k] (symmetric): Θ = {c + W z : ‖z‖₂ ≤ 1}."""
        if self.shape is None:
            raise InputError("system.theta", f"a {self.kind} Θ has no half axes")
        w, V = np.linalg.eigh(self.shape)
        return (V * np.sqrt(self.radius2 / w)) @ V.T

    @staticmethod
    def ellipsoid(center, M, radius2, name: str = "system.theta") -> "ParameterSet":
        """Θ = {θ : (θ − c)ᵀ M (θ − c) ≤ r²} with c [k], M [k, k] symmetric positive definite,
        r² = ``radius2`` ≥ 0 (DESIGN §11), M's eigenvalues within a ratio of 1e8 (the float
        half axes' relative error is then far below their 1e-6 margin). Its bounding box
        c ± r·√diag(M⁻¹) is computed in rational arithmetic and rounded outward (a float
        inverse missed a half axis by 8 of 678 893 at a ratio of 1e12)."""
        c = as_vector(center, f"{name}_center")
        M = as_matrix(M, f"{name}_shape", (len(c), len(c)))
        if not np.allclose(M, M.T, rtol=1e-10, atol=1e-12 * max(1.0, np.abs(M).max())):
            raise InputError(f"{name}_shape", "must be symmetric")
        M = (M + M.T) / 2
        w = np.linalg.eigvalsh(M)
        if w.min() <= 1e-12 * w.max() or w.min() <= 0:
            raise InputError(f"{name}_shape", "must be positive definite (a bounded ellipsoid); "
                             f"its eigenvalues span [{w.min():.3g}, {w.max():.3g}]")
        r2 = float(radius2)
        if not math.isfinite(r2) or r2 < 0:
            raise InputError(f"{name}_radius2", f"must be finite and ≥ 0, got {radius2}")
        if w.max() > 1e8 * w.min():
            raise InputError(f"{name}_shape", f"is too ill-conditioned for sound float bounds: "
                             f"its eigenvalues span [{w.min():.3g}, {w.max():.3g}] (a ratio "
                             "above 1e8); rescale θ's coordinates or give Θ as a box")
        lo, hi = _ellipsoid_box(c, M, r2)
        return ParameterSet(None, lo, hi, False, c, M, r2)

    @staticmethod
    def box(lo, hi, name: str = "system.theta") -> "ParameterSet":
        lo = as_vector(lo, f"{name}_lo")
        hi = as_vector(hi, f"{name}_hi", len(lo))
        bad = np.nonzero(lo > hi)[0]
        if bad.size:
            i = int(bad[0])
            raise InputError(
                f"{name}_lo", f"entry {i} is {lo[i]:g} > {name}_hi[{i}] = {hi[i]:g}: Θ would be empty"
            )
        return ParameterSet(np.unique(box_vertices(lo, hi), axis=0), lo, hi, True)

    @staticmethod
    def from_vertices(vertices, name: str = "system.theta_vertices") -> "ParameterSet":
        v = as_matrix(vertices, name)
        if v.shape[0] == 0:
            raise InputError(name, "needs at least one vertex: Θ would be empty")
        return ParameterSet(v, v.min(axis=0), v.max(axis=0), False)

    @staticmethod
    def from_halfspaces(H, b, name: str = "system.theta") -> "ParameterSet":
        """Θ = {θ : Hθ ≤ b}; its vertices are enumerated (small k only).

        LPs on the normalised rows refuse an empty or unbounded Θ. The vertices are then solved
        in rational arithmetic from every k-row subset of the given floats and kept where every
        row holds exactly (lower-dimensional Θ too: every vertex of a bounded polyhedron is the
        solution of k linearly independent active rows); each is stored as the corners of its
        outward float rounding, so that the hull of the stored vertices contains Θ (float
        solves missed a sliver's vertex by far more than the bounds' rounding margins).
        """
        from scipy.optimize import linprog  # imported on use: it is slow to import

        H = as_matrix(H, f"{name}_H")
        b = as_vector(b, f"{name}_b", H.shape[0])
        k = H.shape[1]
        norms = np.linalg.norm(H, axis=1)
        H0, b0 = H[norms > 0], b[norms > 0]  # the set as given (zero rows hold or are refused)
        if np.any((norms == 0) & (b < 0)):
            raise InputError(f"{name}_H", "Hθ ≤ b has no solution: Θ is empty (a zero row with b < 0)")
        keep = norms > 0
        H, b = H[keep] / norms[keep, None], b[keep] / norms[keep]

        def lp_box(Hs, bs):
            lo, hi = np.empty(k), np.empty(k)
            for i in range(k):
                for sign, out in ((1.0, lo), (-1.0, hi)):
                    c = np.zeros(k)
                    c[i] = sign
                    res = linprog(c, A_ub=Hs, b_ub=bs, bounds=[(None, None)] * k, method="highs")
                    if res.status == 2:
                        raise InputError(f"{name}_H", "Hθ ≤ b has no solution: Θ is empty")
                    if res.status == 3 or (res.status == 0 and not np.isfinite(res.fun)):
                        raise InputError(f"{name}_H", "Hθ ≤ b is unbounded: Θ must be bounded")
                    if res.status != 0:
                        raise InputError(f"{name}_H", f"the LP for Θ's bounding box failed: {res.message}")
                    out[i] = sign * res.fun
            return lo, hi

        if H.shape[0] < k:
            raise InputError(f"{name}_H", "Hθ ≤ b is unbounded: Θ must be bounded")
        # the LPs refuse an empty or unbounded Θ: once on the normalised rows, once more in the
        # unit coordinates φ of that box, θ = c + s·φ (s > 0 even on a degenerate axis), where
        # HiGHS' absolute tolerances fit; the vertices themselves are exact
        lo, hi = lp_box(H, b)
        c = (lo + hi) / 2
        s = np.maximum((hi - lo) / 2, 1e-9 * max(1.0, float(np.abs(c).max())) + 1e-300)
        Hp, bp = H * s, b - H @ c
        n2 = np.linalg.norm(Hp, axis=1)
        lp_box(Hp / n2[:, None], bp / n2)
        verts, lo, hi = _halfspace_vertices(H0, b0, name)
        return ParameterSet(verts, lo, hi, False)

    def contains(self, theta, tol: float = 1e-9) -> bool:
        """Whether θ ∈ Θ: the box test, (θ − c)ᵀM(θ − c) ≤ r²(1 + tol) + tol for an ellipsoid,
        or LP feasibility of a convex combination of the vertices."""
        theta = np.asarray(theta, dtype=np.float64)
        if self.is_box:
            return bool(np.all(theta >= self.lo - tol) and np.all(theta <= self.hi + tol))
        if self.shape is not None:
            d = theta - self.center
            return bool(d @ self.shape @ d <= self.radius2 * (1 + tol) + tol)
        from scipy.optimize import linprog

        V = self.vertices
        A_eq = np.vstack([V.T, np.ones((1, V.shape[0]))])
        b_eq = np.concatenate([theta, [1.0]])
        res = linprog(np.zeros(V.shape[0]), A_eq=A_eq, b_eq=b_eq, bounds=[(0, None)] * V.shape[0],
                      method="highs")
        return res.status == 0


class LinearDynamics:
    """f(x, u; θ) = A x + B u + E θ + c and y = C x, for a class with the fields A, B, E, C,
    θ0 (``theta0``) and c (``offset``): :class:`LinearParametricSystem` and the plant of a
    reduced-order run (:class:`ssr_torch.reduction.FullOrderPlant`)."""

    @property
    def state_dim(self) -> int:
        return self.A.shape[0]

    @property
    def input_dim(self) -> int:
        return self.B.shape[1]

    @property
    def output_dim(self) -> int:
        return self.C.shape[0]

    def nominal_mean(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """f(x, u; θ0) for x [..., n] and u [..., m] (broadcast), returns [..., n]."""
        A = torch.as_tensor(self.A, dtype=x.dtype, device=x.device)
        B = torch.as_tensor(self.B, dtype=x.dtype, device=x.device)
        c = torch.as_tensor(self.E @ self.theta0 + self.offset, dtype=x.dtype, device=x.device)
        return x @ A.T + u @ B.T + c

    def mean(self, x: torch.Tensor, u: torch.Tensor, theta: torch.Tensor) -> torch.Tensor:
        """f(x, u; θ) for x [..., n], u [..., m], θ [..., k] (broadcast), returns [..., n]."""
        A = torch.as_tensor(self.A, dtype=x.dtype, device=x.device)
        B = torch.as_tensor(self.B, dtype=x.dtype, device=x.device)
        E = torch.as_tensor(self.E, dtype=x.dtype, device=x.device)
        c = torch.as_tensor(self.offset, dtype=x.dtype, device=x.device)
        return x @ A.T + u @ B.T + theta @ E.T + c

    def output(self, x: torch.Tensor) -> torch.Tensor:
        """y = C x for x [..., n], returns [..., p]."""
        return x @ torch.as_tensor(self.C, dtype=x.dtype, device=x.device).T



@dataclass(frozen=True)
class LinearParametricSystem(LinearDynamics):
    """x⁺ = A x + B u + E θ + c + w,  y = C x,  w ~ N(0, Σ),  θ ∈ Θ,  u ∈ [u_lo, u_hi].

    Shapes: A [n, n], B [n, m], E [n, k] (default I, then k = n), C [p, n] (default I),
    θ0 [k], input bounds [m], c [n] (default 0). The nominal model (stage 1) uses θ0 (paper
    eq. (lti_nom)).

    Args:
        A, B, E, C: the matrices above.
        offset: the constant c (a reduced model's, DESIGN §13; None: 0).
        noise: the :class:`GaussianNoise` w ~ N(0, Σ).
        theta_set: Θ (:class:`ParameterSet`); theta0: the nominal θ0 ∈ Θ.
        input_lo, input_hi: the input box U.
    """

    A: np.ndarray
    B: np.ndarray
    noise: GaussianNoise
    theta_set: ParameterSet
    theta0: np.ndarray
    input_lo: np.ndarray
    input_hi: np.ndarray
    E: Optional[np.ndarray] = None
    C: Optional[np.ndarray] = None
    offset: Optional[np.ndarray] = None

    def __post_init__(self) -> None:
        A = as_matrix(self.A, "system.A")
        n = A.shape[0]
        if A.shape != (n, n):
            raise InputError("system.A", f"must be square, got shape {A.shape}")
        B = as_matrix(self.B, "system.B", (n, None))
        E = np.eye(n) if self.E is None else as_matrix(self.E, "system.E", (n, None))
        C = np.eye(n) if self.C is None else as_matrix(self.C, "system.C", (None, n))
        if self.noise.dim != n:
            raise InputError(noise_field(self.noise), f"must be {n}-dimensional to match "
                             f"system.A, got {self.noise.dim}")
        if self.theta_set.dim != E.shape[1]:
            raise InputError("system.theta", f"Θ has dimension {self.theta_set.dim} (its "
                             f"theta_radius, theta_vertices, theta_H/theta_b or theta_lo/"
                             f"theta_hi), but system.E takes {E.shape[1]} parameters")
        theta0 = as_vector(self.theta0, "system.theta0", E.shape[1])
        if not self.theta_set.contains(theta0):
            raise InputError("system.theta0", f"{theta0.tolist()} is outside Θ")
        ulo = as_vector(self.input_lo, "system.input_lo", B.shape[1])
        uhi = as_vector(self.input_hi, "system.input_hi", B.shape[1])
        bad = np.nonzero(ulo > uhi)[0]
        if bad.size:
            raise InputError("system.input_lo", f"entry {int(bad[0])} exceeds system.input_hi")
        offset = np.zeros(n) if self.offset is None else as_vector(self.offset, "system.offset", n)
        for k, v in dict(A=A, B=B, E=E, C=C, theta0=theta0, input_lo=ulo, input_hi=uhi,
                         offset=offset).items():
            object.__setattr__(self, k, v)


def box_vertices(lo: Sequence[float], hi: Sequence[float]) -> np.ndarray:
    """The 2^d corners of the box [lo, hi], [2^d, d]."""
    return np.array(list(itertools.product(*zip(lo, hi))), dtype=np.float64)


@dataclass(frozen=True)
class NonlinearParametricSystem:
    """x⁺ = f(x, u; θ) + w,  y = C x,  w ~ N(0, Σ),  θ ∈ Θ,  u ∈ [u_lo, u_hi] (paper eq. (nonlinear_sys)).

    ``f`` is a vectorised function f(x [..., n], u [..., m], θ [..., k]) → [..., n] written so
    that it also runs on :class:`ssr_torch.intervals.Interval` arguments (see
    :mod:`ssr_torch.models`); ``params`` are passed to it as keyword arguments. The nominal
    model (stage 1) uses θ0 (paper eq. (nonlinear_nom)).

    Args:
        f: the model; state_dim, input_dim: n and m.
        noise: the :class:`GaussianNoise` w ~ N(0, Σ).
        theta_set: Θ (:class:`ParameterSet`); theta0: the nominal θ0 ∈ Θ.
        input_lo, input_hi: the input box U.
        C: the output matrix [p, n] (default I).
        params: keyword arguments of f.
        name: a label (the registered model's name).
    """

    f: Callable
    state_dim: int
    input_dim: int
    noise: GaussianNoise
    theta_set: ParameterSet
    theta0: np.ndarray
    input_lo: np.ndarray
    input_hi: np.ndarray
    C: Optional[np.ndarray] = None
    params: Mapping[str, Any] = field(default_factory=dict)
    name: str = "nonlinear"

    def __post_init__(self) -> None:
        n, m = int(self.state_dim), int(self.input_dim)
        if self.noise.dim != n:
            raise InputError(noise_field(self.noise), f"must be {n}-dimensional for a "
                             f"{n}-state model, got {self.noise.dim}")
        C = np.eye(n) if self.C is None else as_matrix(self.C, "system.C", (None, n))
        theta0 = as_vector(self.theta0, "system.theta0", self.theta_set.dim)
        if not self.theta_set.contains(theta0):
            raise InputError("system.theta0", f"{theta0.tolist()} is outside Θ")
        ulo = as_vector(self.input_lo, "system.input_lo", m)
        uhi = as_vector(self.input_hi, "system.input_hi", m)
        if np.any(ulo > uhi):
            raise InputError("system.input_lo", f"entry {int(np.argmax(ulo > uhi))} exceeds system.input_hi")
        if not isinstance(self.params, Mapping):
            raise InputError("system.params", f"must be a mapping of the model's keyword "
                             f"arguments ({{name: value, …}}), got {self.params!r}")
        for k, v in dict(C=C, theta0=theta0, input_lo=ulo, input_hi=uhi, params=dict(self.params),
                         state_dim=n, input_dim=m).items():
            object.__setattr__(self, k, v)
        # probe: f must map [2, n], [2, m], [2, k] to [2, n]
        x = torch.zeros(2, n, dtype=torch.float64)
        u = torch.as_tensor(np.stack([ulo, uhi]), dtype=torch.float64)
        th = torch.as_tensor(np.stack([theta0, theta0]), dtype=torch.float64)
        try:
            out = self.mean(x, u, th)
        except Exception as err:  # user code: report, do not crash with a trace
            raise InputError("system.model", f"f(x, u, θ) failed on a probe input: {err}") from None
        if not isinstance(out, torch.Tensor) or tuple(out.shape) != (2, n):
            shape = tuple(out.shape) if isinstance(out, torch.Tensor) else type(out).__name__
            raise InputError("system.model", f"f(x [2, {n}], u [2, {m}], θ [2, {th.shape[1]}]) must "
                             f"return a tensor [2, {n}], got {shape}")

    @property
    def output_dim(self) -> int:
        return self.C.shape[0]

    def mean(self, x, u, theta):
        """f(x, u; θ) (tensors or intervals, broadcast over leading dims), [..., n]."""
        return self.f(x, u, theta, **self.params)

    def nominal_mean(self, x, u):
        """f(x, u; θ0), [..., n]."""
        th = torch.as_tensor(self.theta0, dtype=torch.float64)
        if isinstance(x, torch.Tensor):
            th = th.to(dtype=x.dtype, device=x.device)
        return self.mean(x, u, th)

    def output(self, x: torch.Tensor) -> torch.Tensor:
        """y = C x for x [..., n], returns [..., p]."""
        return x @ torch.as_tensor(self.C, dtype=x.dtype, device=x.device).T


def sample_thetas(theta_set, count: int, seed: int = 0) -> np.ndarray:
    """Random points of Θ for the Monte Carlo check, [count, k].

    Polytope: interior points, Dirichlet(1) combinations of its vertices. Ellipsoid
    {c + W z : ‖z‖ ≤ 1} (DESIGN §11): points of its boundary, where the worst θ lies — first the
    2k ends of the principal axes c ± W e_i (the eigenvectors of M scaled), then c + W z for z
    uniform on the unit sphere. Samples test a certificate; they never enter a bound.
    """
    rng = np.random.default_rng(seed)
    if theta_set.kind == "ellipsoid":
        k = theta_set.dim
        w, V = np.linalg.eigh(theta_set.shape)
        axes = np.concatenate([V.T, -V.T])[:count]  # ±eigenvectors, [≤2k, k]
        z = rng.standard_normal((max(count - len(axes), 0), k))
        z /= np.maximum(np.linalg.norm(z, axis=1, keepdims=True), 1e-300)
        return theta_set.center + np.concatenate([axes, z]) @ theta_set.half_axes.T
    w = rng.dirichlet(np.ones(len(theta_set.vertices)), size=count)
    return w @ theta_set.vertices
