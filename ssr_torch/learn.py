"""Θ from data: least squares and confidence ellipsoids (DESIGN §11; the ``ssr-learn`` command
is :mod:`ssr_torch.app.learn`).

For a model linear in θ, x⁺ = f0(x, u) + G(x, u) θ + w with w ~ N(0, Σ) known, N recorded
transitions (x_k, u_k, x_k⁺) give the information matrix and the generalised least-squares
estimate

    M = Σ_k G_kᵀ Σ⁻¹ G_k  [p, p],     θ̂ = M⁻¹ b,   b = Σ_k G_kᵀ Σ⁻¹ (x_k⁺ − f0(x_k, u_k))  [p].

Two confidence sets Θ̂ ∋ θ* with probability ≥ 1 − α (over the data) are offered:

* ``chi2`` — {θ : (θ − θ̂)ᵀ M (θ − θ̂) ≤ χ²_p(1 − α)}. Exact when the regressors G_k are
  independent of the noise (one-step transitions from independently drawn states and inputs):
  then θ̂ − θ* ~ N(0, M⁻¹) given the regressors.
* ``martingale`` — the self-normalised bound of Abbasi-Yadkori, Pál, Szepesvári (2011), Thm 2,
  valid along trajectories (regressors that depend on past noise), uniformly over N. Whitening
  makes each of the n components of x_k⁺ a scalar observation y = (L⁻¹G_k)_i θ + η with η
  N(0, 1) given the past (1-sub-Gaussian, R = 1); with a regulariser λ > 0 towards a prior centre
  θ_p and an assumed bound ‖θ* − θ_p‖₂ ≤ S:

      V = M + λI,   θ̂_λ = V⁻¹(b + λθ_p) = V⁻¹(Mθ̂ + λθ_p),
      Θ̂ = {θ : (θ − θ̂_λ)ᵀ V (θ − θ̂_λ) ≤ β²},  β = √(2 log(det(V)^{1/2} λ^{-p/2} / α)) + √λ S.

  Its centre is the χ² case's θ̂ shifted by the regularisation, θ̂_λ − θ̂ = λV⁻¹(θ_p − θ̂), and
  it is a confidence set for that regularised estimate (the theorem is stated for θ̂_λ, V).
  The set is only as valid as the assumption ‖θ* − θ_p‖ ≤ S, which the user states.

Either set becomes an ellipsoidal :class:`~ssr_torch.systems.ParameterSet` whose centre is the
nominal parameter θ0 (θ̂ or θ̂_λ). A certificate built on it reads (see :data:`CERTIFICATE`):
with probability ≥ 1 − α over the recorded data, for the true θ*, P(φ | x0, θ*) ≥ S(x0) for
every x0 at once.

Data files: one row per transition with columns ``x0..x{n-1}, u0..u{m-1}, x0_next..x{n-1}_next``
(CSV with a header, or NPZ with one 1-D array per column or 2-D arrays ``x``, ``u``, ``x_next``);
or a trajectory with columns ``t, x0.., u0..`` (NPZ: ``t``, ``x``, ``u``), rows in time order, t
increasing by 1 and restarting at 0 for a new trajectory (the last row's u is unused).
"""

from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Dict, List, Optional, Sequence, Tuple

import numpy as np
import torch

from .errors import InputError
from .systems import LinearParametricSystem, ParameterSet, require_gaussian

__all__ = ["Transitions", "Estimate", "read_transitions", "write_transitions", "theta_linear_form",
           "fit", "learn_theta", "confidence_set", "confidence_sets", "confidence_record", "theta_set_from_record",
           "simulate_transitions", "CERTIFICATE", "FIELD"]

#: the certificate's wording for docs/learning-theta.md and result.json ({conf} = 1 − α, in percent)
CERTIFICATE = (
    "With probability at least {conf} over the recorded data (the noise in the N transitions "
    "used to learn Θ̂), the true parameter θ* lies in Θ̂, and then for every initial state x0 "
    "the closed loop satisfies φ with probability at least S(x0) (over the process noise). The "
    "confidence is about the data set, not about a run: it is not a probability over θ (θ* is "
    "fixed, not random), it does not hold for a θ* outside the model class (wrong f0, G or Σ, "
    "non-Gaussian or correlated noise), and it is not a per-trajectory probability mixed with "
    "S(x0): for a given data set the statement is either true for all x0 or it fails.")

FIELD = "system.theta_data"


@dataclass(frozen=True)
class Transitions:
    """Recorded transitions x⁺ = f(x, u; θ*) + w.

    Attributes: x [N, n], u [N, m], x_next [N, n]; source (file name or ``<memory>``), sha256
    of the file's bytes (None in memory), trajectory (whether consecutive rows share states, so
    that the regressors depend on past noise and only the martingale radius is valid).
    """

    x: np.ndarray
    u: np.ndarray
    x_next: np.ndarray
    source: str = "<memory>"
    sha256: Optional[str] = None
    trajectory: bool = False

    @property
    def size(self) -> int:
        return self.x.shape[0]


def _columns(n: int, m: int, trajectory: bool) -> List[str]:
    xs, us = [f"x{i}" for i in range(n)], [f"u{j}" for j in range(m)]
    return (["t"] + xs + us) if trajectory else (xs + us + [f"x{i}_next" for i in range(n)])


def _read_csv(path: Path, field: str) -> Tuple[List[str], np.ndarray, Callable[[int], str]]:
    """(header, values [R, C], where(r) naming data row r) of a CSV file with a header row."""
    where = lambda r: f"{path}, row {r + 1} (line {r + 2})"  # noqa: E731
    try:
        lines = path.read_text().splitlines()
    except (OSError, UnicodeDecodeError) as err:
        raise InputError(field, f"{path}: cannot read: {err}") from None
    lines = [ln for ln in lines if ln.strip()]
    if not lines:
        raise InputError(field, f"{path}: is empty (expected a header row of column names)")
    header = [h.strip() for h in lines[0].split(",")]
    rows = np.empty((len(lines) - 1, len(header)))
    for r, line in enumerate(lines[1:]):
        cells = line.split(",")
        if len(cells) != len(header):
            raise InputError(field, f"{where(r)}: has {len(cells)} columns, the header has "
                             f"{len(header)}")
        try:
            rows[r] = [float(c) for c in cells]
        except ValueError:
            bad = next(i for i, c in enumerate(cells) if not _is_float(c))
            raise InputError(field, f"{where(r)}: column {header[bad]} is {cells[bad].strip()!r}, "
                             "not a number") from None
    return header, rows, where


def _is_float(s: str) -> bool:
    try:
        float(s)
        return True
    except ValueError:
        return False


def _read_npz(path: Path, field: str, n: int) -> Tuple[List[str], np.ndarray, Callable[[int], str]]:
    """The same for an NPZ file (1-D arrays named like CSV columns, or 2-D x, u, x_next / t)."""
    where = lambda r: f"{path}, row {r + 1}"  # noqa: E731
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: np.asarray(z[k]) for k in z.files}
    except (OSError, ValueError) as err:
        raise InputError(field, f"{path}: cannot read as NPZ: {err}") from None
    cols: Dict[str, np.ndarray] = {}
    for key, a in arrays.items():
        if a.ndim == 2 and key in ("x", "u", "x_next"):
            for i in range(a.shape[1]):
                cols[f"{key[0]}{i}" + ("_next" if key == "x_next" else "")] = a[:, i]
        elif a.ndim == 1:
            cols[key] = a
        else:
            raise InputError(field, f"{path}: array {key!r} has shape {a.shape} (expected 1-D "
                             "columns, or 2-D x, u, x_next)")
    lengths = {k: len(v) for k, v in cols.items()}
    if len(set(lengths.values())) > 1:
        first = next(iter(lengths))
        bad = next(k for k in lengths if lengths[k] != lengths[first])
        raise InputError(field, f"{path}: column {bad} has {lengths[bad]} rows, {first} has "
                         f"{lengths[first]}")
    try:
        rows = np.stack([np.asarray(v, dtype=np.float64) for v in cols.values()], axis=1)
    except (TypeError, ValueError):
        raise InputError(field, f"{path}: every column must hold numbers") from None
    return list(cols), rows, where


def read_transitions(path, state_dim: int, input_dim: int, field: str = FIELD) -> Transitions:
    """Transitions from a CSV or NPZ file (column convention in the module docstring).

    Raises :class:`InputError` (``field``; the reason names the file and, where there is one,
    the row) for an unreadable file, missing/unknown columns, a wrong column count, a value
    that is not a finite number, or trajectory rows that are not consecutive in t.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(field, f"{path}: no such file")
    n, m = int(state_dim), int(input_dim)
    if path.suffix.lower() == ".npz":
        header, rows, where = _read_npz(path, field, n)
    else:
        header, rows, where = _read_csv(path, field)
    trajectory = "t" in header
    want = _columns(n, m, trajectory)
    dup = sorted({h for h in header if header.count(h) > 1})
    missing = [c for c in want if c not in header]
    unknown = [h for h in header if h not in want]
    if dup or missing or unknown:
        what = (f"column {dup[0]} appears twice" if dup else f"lacks column {missing[0]}"
                if missing else f"has an unknown column {unknown[0]!r}")
        raise InputError(field, f"{path}: {what}; expected the columns {','.join(want)} "
                         f"(state dimension {n}, input dimension {m})")
    vals = rows[:, [header.index(c) for c in want]]
    bad = np.argwhere(~np.isfinite(vals))
    if bad.size:
        r, c = bad[0]
        raise InputError(field, f"{where(int(r))}: column {want[c]} is {vals[r, c]} (every value "
                         "must be a finite number)")
    digest = hashlib.sha256(path.read_bytes()).hexdigest()
    if not trajectory:
        return Transitions(vals[:, :n], vals[:, n:n + m], vals[:, n + m:], str(path), digest, False)
    t = vals[:, 0]
    if np.any(t != np.round(t)):
        r = int(np.argmax(t != np.round(t)))
        raise InputError(field, f"{where(r)}: t = {t[r]} is not an integer time step")
    step = np.diff(t)
    jump = np.nonzero((step != 1) & (t[1:] != 0))[0]
    if jump.size:
        r = int(jump[0]) + 1
        raise InputError(field, f"{where(r)}: t goes from {t[r - 1]:g} to {t[r]:g}; rows of a "
                         "trajectory must be consecutive (t + 1), a new trajectory starts at t = 0")
    keep = np.nonzero(step == 1)[0]  # row k → row k + 1
    x, u = vals[:, 1:1 + n], vals[:, 1 + n:1 + n + m]
    return Transitions(x[keep], u[keep], x[keep + 1], str(path), digest, True)


def write_transitions(path, data: Transitions, trajectory_t: Optional[np.ndarray] = None) -> None:
    """Write transitions (CSV or NPZ by suffix). With ``trajectory_t`` [N] the rows are states
    of trajectories (columns t, x.., u..; data.x_next is then unused)."""
    path = Path(path)
    n, m = data.x.shape[1], data.u.shape[1]
    if trajectory_t is None:
        cols, vals = _columns(n, m, False), np.hstack([data.x, data.u, data.x_next])
    else:
        cols, vals = _columns(n, m, True), np.hstack([np.asarray(trajectory_t)[:, None], data.x, data.u])
    if path.suffix.lower() == ".npz":
        np.savez(path, **{c: vals[:, i] for i, c in enumerate(cols)})
    else:
        fmt = ["%d" if c == "t" else "%.17g" for c in cols]
        np.savetxt(path, vals, delimiter=",", header=",".join(cols), comments="", fmt=fmt)


def theta_linear_form(system) -> Tuple[Callable, Callable]:
    """(f0, G) with f(x, u; θ) = f0(x, u) + G(x, u) θ, on tensors x [N, n], u [N, m] →
    [N, n] and [N, n, p]. Linear systems: f0 = Ax + Bu + c, G = E. Models: their registered
    ``theta_linear`` (:mod:`ssr_torch.models`), else an :class:`InputError`."""
    if isinstance(system, LinearParametricSystem):
        A, B, E, c = (torch.as_tensor(a, dtype=torch.float64)
                      for a in (system.A, system.B, system.E, system.offset))
        return (lambda x, u: x @ A.T + u @ B.T + c,
                lambda x, u: E.expand(x.shape[0], *E.shape))
    from .models import get_model

    spec = get_model(system.name)
    if spec.fn is not system.f or spec.theta_linear is None:
        raise InputError("system.model", f"model {system.name!r} does not declare f = f0 + G θ "
                         "(register it with theta_linear=(f0, G) to learn θ from data)")
    f0, G = spec.theta_linear
    p = dict(system.params)
    return (lambda x, u: f0(x, u, **p), lambda x, u: G(x, u, **p))


@dataclass(frozen=True)
class Estimate:
    """Least-squares fit of θ (DESIGN §11).

    Attributes:
        theta_hat: θ̂ = M⁻¹ b [p]; M: information Σ G_kᵀ Σ⁻¹ G_k [p, p]; b [p].
        n: number of transitions; rss: whitened residual sum of squares at θ̂ (≈ dof = N·n − p
            for a correct Σ: a check of the noise model); trajectory, source, sha256: as the data.
    """

    theta_hat: np.ndarray
    M: np.ndarray
    b: np.ndarray
    n: int
    rss: float
    dof: int
    trajectory: bool
    source: str
    sha256: Optional[str]


def fit(data: Transitions, system, field: str = FIELD) -> Estimate:
    """Generalised least squares θ̂ = M⁻¹b for x⁺ = f0 + Gθ + w with the system's Σ.

    Shapes: data.x [N, n], data.u [N, m], data.x_next [N, n]. Refuses (InputError naming the
    file) data of the wrong dimensions, fewer scalar equations N·n than parameters p, and a
    singular design (M not positive definite: θ is not identifiable from these transitions).
    """
    require_gaussian(system.noise, "learning Θ (generalised least squares with Σ)")
    n, m = system.state_dim, system.input_dim
    src = data.source
    if data.x.shape[1:] != (n,) or data.u.shape[1:] != (m,) or data.x_next.shape != data.x.shape:
        raise InputError(field, f"{src}: transitions of shapes x {data.x.shape}, u {data.u.shape}, "
                         f"x_next {data.x_next.shape} do not fit a system with n = {n}, m = {m}")
    for name, a in (("x", data.x), ("u", data.u), ("x_next", data.x_next)):
        if not np.all(np.isfinite(a)):
            r = int(np.argwhere(~np.isfinite(a))[0, 0])
            raise InputError(field, f"{src}, row {r + 1}: {name} is not finite")
    f0, G = theta_linear_form(system)
    N = data.size
    x, u, xn = (torch.as_tensor(a, dtype=torch.float64) for a in (data.x, data.u, data.x_next))
    Gk = torch.as_tensor(G(x[:1], u[:1]) if N else G(torch.zeros(1, n, dtype=torch.float64),
                         torch.zeros(1, m, dtype=torch.float64)), dtype=torch.float64)
    p = int(Gk.shape[-1])  # from G, not from system.theta_set (a placeholder is fine)
    if N * n < p or N == 0:
        raise InputError(field, f"{src}: {N} transitions give {N * n} equations for {p} "
                         "parameters; record more rows")
    Linv = torch.linalg.inv(torch.as_tensor(system.noise.chol, dtype=torch.float64))
    Gw = Linv @ torch.as_tensor(G(x, u), dtype=torch.float64).reshape(N, n, p)  # L⁻¹G_k [N, n, p]
    yw = (xn - f0(x, u)) @ Linv.T  # L⁻¹(x⁺ − f0) [N, n]
    M = torch.einsum("kip,kiq->pq", Gw, Gw).numpy()
    b = torch.einsum("kip,ki->p", Gw, yw).numpy()
    M = (M + M.T) / 2
    w = np.linalg.eigvalsh(M)
    if w.min() <= 1e-10 * max(w.max(), 1e-300):
        raise InputError(field, f"{src}: the design is singular (the information matrix "
                         f"Σ GᵀΣ⁻¹G has eigenvalues down to {w.min():.3g}, largest {w.max():.3g}): "
                         "θ is not identifiable from these transitions; excite every parameter")
    theta = np.linalg.solve(M, b)
    res = yw - (Gw @ torch.as_tensor(theta)).reshape(N, n)
    return Estimate(theta, M, b, N, float((res ** 2).sum()), N * n - p, data.trajectory, src,
                    data.sha256)


def _check_alpha(alpha) -> float:
    a = float(alpha)
    if not (0.0 < a < 1.0):
        raise InputError("system.theta_confidence", f"1 − α must lie strictly between 0 and 1, "
                         f"got α = {alpha}")
    return a


def confidence_set(est: Estimate, alpha: float, kind: str = "chi2", *, lam: float = 1.0,
                   prior_center=None, prior_radius: Optional[float] = None) -> ParameterSet:
    """The ellipsoid Θ̂ ∋ θ* with probability ≥ 1 − α over the data (module docstring).

    kind ``chi2``: centre θ̂, shape M, r² = χ²_p(1 − α); refused for trajectory data (there it
    is only asymptotic). kind ``martingale``: centre θ̂_λ, shape M + λI, r² = β² (Abbasi-Yadkori
    et al. 2011, Thm 2, R = 1), needs ``prior_radius`` S ≥ ‖θ* − θ_p‖ (θ_p = ``prior_center``,
    default 0). Its centre is the nominal θ0 of a system built on it.
    """
    a = _check_alpha(alpha)
    p = est.M.shape[0]
    if kind == "chi2":
        if est.trajectory:
            raise InputError("system.theta_radius_kind", f"{est.source}: holds trajectories (the "
                             "regressors depend on past noise): the χ² radius is only asymptotic "
                             "there; use martingale")
        from scipy.stats import chi2

        return ParameterSet.ellipsoid(est.theta_hat, est.M, float(chi2.ppf(1.0 - a, p)))
    if kind != "martingale":
        raise InputError("system.theta_radius_kind", f"must be chi2 or martingale, got {kind!r}")
    lam = float(lam)
    if not (lam > 0 and math.isfinite(lam)):
        raise InputError("system.theta_lambda", f"must be a positive number, got {lam}")
    if prior_radius is None or not (float(prior_radius) >= 0 and math.isfinite(float(prior_radius))):
        raise InputError("system.theta_prior_radius", "the martingale radius needs S ≥ ‖θ* − θ_p‖₂, "
                         f"a finite number ≥ 0 (got {prior_radius})")
    if prior_center is not None and np.size(prior_center) != p:
        raise InputError("system.theta_prior_center", f"needs {p} entr{'y' if p == 1 else 'ies'} "
                         f"(one per parameter θ), got {np.size(prior_center)}")
    tp = np.zeros(p) if prior_center is None else np.asarray(prior_center, dtype=np.float64).reshape(p)
    V = est.M + lam * np.eye(p)
    centre = np.linalg.solve(V, est.b + lam * tp)
    logdet = np.linalg.slogdet(V)[1]
    beta = math.sqrt(2.0 * (0.5 * logdet - 0.5 * p * math.log(lam) + math.log(1.0 / a))) \
        + math.sqrt(lam) * float(prior_radius)
    return ParameterSet.ellipsoid(centre, V, beta ** 2)


def confidence_sets(est: Estimate, alphas: Sequence[float], kind: str = "chi2",
                    **kw) -> List[ParameterSet]:
    """One Θ̂ per α, all with the same centre (θ0) and shape: a batch for
    ``build_abstraction(theta_sets=...)`` (one kernel, one value iteration)."""
    return [confidence_set(est, a, kind, **kw) for a in alphas]


def confidence_record(est: Estimate, theta_set: ParameterSet, alpha: float, kind: str) -> dict:
    """What result.json should say about a learned Θ̂ (plain JSON types)."""
    return {"confidence": 1.0 - float(alpha), "alpha": float(alpha), "radius_kind": kind,
            "data": {"path": est.source, "sha256": est.sha256, "transitions": est.n,
                     "trajectory": est.trajectory},
            "theta_hat": est.theta_hat.tolist(), "theta0": theta_set.center.tolist(),
            "shape": theta_set.shape.tolist(), "radius2": theta_set.radius2,
            "bounding_box": {"lo": theta_set.lo.tolist(), "hi": theta_set.hi.tolist()},
            "residual_per_dof": est.rss / max(1, est.dof),
            "certificate": CERTIFICATE.format(conf=f"{100 * (1 - float(alpha)):g}%")}


def theta_set_from_record(rec: dict) -> ParameterSet:
    """The ellipsoid of a :func:`confidence_record` (or of ``ssr-learn fit``'s JSON)."""
    return ParameterSet.ellipsoid(rec["theta0"], rec["shape"], rec["radius2"])


def learn_theta(system, path, confidences: Sequence[float] = (0.95,), kind: str = "auto", *,
                lam: float = 1.0, prior_center=None, prior_radius: Optional[float] = None,
                field: str = FIELD):
    """Θ̂ from a data file in one call: (system with Θ = Θ̂ of the first confidence and θ0 its
    centre, [Θ̂ per confidence] — a batch for ``build_abstraction(theta_sets=...)`` —, [their
    :func:`confidence_record`]). ``system``'s own Θ and θ0 are ignored (a placeholder, e.g. a
    point box, is fine). kind ``auto``: chi2 for one-step transitions, martingale for
    trajectories."""
    import dataclasses

    data = read_transitions(path, system.state_dim, system.input_dim, field)
    est = fit(data, system, field)
    if kind == "auto":
        kind = "martingale" if data.trajectory else "chi2"
    alphas = [1.0 - float(c) for c in confidences]
    if not alphas:
        raise InputError("system.theta_confidence", "needs at least one confidence level")
    sets = confidence_sets(est, alphas, kind, lam=lam, prior_center=prior_center,
                           prior_radius=prior_radius)
    records = [confidence_record(est, ts, a, kind) for ts, a in zip(sets, alphas)]
    return dataclasses.replace(system, theta_set=sets[0], theta0=sets[0].center), sets, records


def simulate_transitions(system, theta_star, n: int, state_lo, state_hi, *, seed: int = 0,
                         trajectory_length: Optional[int] = None):
    """N transitions of x⁺ = f(x, u; θ*) + w under random excitation u ~ U[input_lo, input_hi].

    Without ``trajectory_length``: states x ~ U[state_lo, state_hi] drawn independently (the χ²
    radius is exact). With it: trajectories of that many steps from x_0 ~ U[state_lo,
    state_hi]; returns (Transitions, t [rows]) whose rows are the visited states (write them
    with ``write_transitions(path, data, t)``). Shapes: theta_star [p], state bounds [n].
    """
    require_gaussian(system.noise, "learning Θ (its transitions are drawn with Σ)")
    if int(n) < 1:
        raise InputError("n", f"must be a positive number of transitions, got {n}")
    rng = np.random.default_rng(seed)
    k, m = system.state_dim, system.input_dim
    th = torch.as_tensor(np.asarray(theta_star, dtype=np.float64).reshape(-1))
    if th.shape[0] != system.theta_set.dim:
        p = system.theta_set.dim
        raise InputError("theta_star", f"needs {p} entr{'y' if p == 1 else 'ies'}, got "
                         f"{th.shape[0]}")
    lo, hi = np.asarray(state_lo, dtype=float), np.asarray(state_hi, dtype=float)
    L = system.noise.chol
    ulo, uhi = system.input_lo, system.input_hi

    def step(x):
        u = rng.uniform(ulo, uhi, size=(x.shape[0], m))
        mean = system.mean(torch.as_tensor(x), torch.as_tensor(u), th.expand(x.shape[0], -1))
        return u, mean.numpy() + rng.standard_normal(x.shape) @ L.T

    if trajectory_length is None:
        x = rng.uniform(lo, hi, size=(int(n), k))
        u, xn = step(x)
        return Transitions(x, u, xn), None
    T = int(trajectory_length)
    if T < 1:  # 0 steps per trajectory would never use up the n transitions
        raise InputError("trajectory_length", f"must be a positive number of steps, got "
                         f"{trajectory_length}")
    xs, us, ts = [], [], []
    left = int(n)
    while left > 0:
        steps = min(T, left)
        x = rng.uniform(lo, hi, size=(1, k))
        for t in range(steps + 1):
            u, xn = step(x)
            xs.append(x[0]), us.append(u[0]), ts.append(t)
            x = xn
        left -= steps
    X, Uu, t = np.array(xs), np.array(us), np.array(ts)
    keep = np.nonzero(np.diff(t) == 1)[0]
    return Transitions(X[keep], Uu[keep], X[keep + 1], trajectory=True), (X, Uu, t)
