"""The paper's two case studies as the tests build them: one definition, shared by every test file.

``tests/test_cases.py`` checks that these agree with the shipped configs
(``conf/system/linear.yaml``, ``conf/system/vanderpol.yaml``), so a test cannot drift from the
model a user runs. Import with ``from cases import ...`` (``tests/`` is on the path through
``conftest.py``).
"""

from __future__ import annotations

import numpy as np

from ssr_torch import GaussianNoise, Grid, LinearParametricSystem, ParameterSet
from ssr_torch.models import get_model
from ssr_torch.systems import NonlinearParametricSystem

#: Regions of the linear case study (paper Sec. V-A), in make_regions' dict form.
LINEAR_REGIONS = {"p1": {"lo": [4, -4], "hi": [10, 0]}, "p2": {"lo": [4, 0], "hi": [10, 4]}}
#: Regions of the Van der Pol case study (paper Sec. V-B).
VDP_REGIONS = {"p1": {"lo": [-3, -3], "hi": [3, 3]}, "p2": {"lo": [2, -1], "hi": [3, 1]}}
#: Noise variance of the Van der Pol case study (Σ = 0.2 I).
VDP_SIGMA2 = 0.2


def linear_system(radius: float = 0.09, cov=0.5, *, A=None, B=None, E=None,
                  theta_set: ParameterSet | None = None, theta0=None) -> LinearParametricSystem:
    """The linear case study x⁺ = Ax + Bu + Eθ + w (paper Sec. V-A).

    Args:
        radius: Θ = [−radius, radius]² (ignored when ``theta_set`` is given).
        cov: Σ as a scalar (Σ = cov·I), a vector (its diagonal) or a 2 × 2 matrix.
        A, B, E: the matrices (default 0.9 I, 0.7 I, I).
        theta_set: Θ itself (a box, polytope or ellipsoid).
        theta0: the nominal θ0 (default: the centre of Θ's bounding box, an ellipsoid's centre).
    """
    cov = np.asarray(cov, dtype=float)
    cov = cov * np.eye(2) if cov.ndim == 0 else (np.diag(cov) if cov.ndim == 1 else cov)
    ts = theta_set or ParameterSet.box([-radius] * 2, [radius] * 2)
    if theta0 is None:
        theta0 = ts.center if ts.kind == "ellipsoid" else 0.5 * (ts.lo + ts.hi)
    return LinearParametricSystem(A=np.eye(2) * 0.9 if A is None else A,
                                  B=np.eye(2) * 0.7 if B is None else B, E=E,
                                  noise=GaussianNoise(cov), theta_set=ts, theta0=theta0,
                                  input_lo=[-1, -1], input_hi=[1, 1])


def linear_grid(n: int = 150) -> Grid:
    """The linear case study's grid, [−10, 10]² with n × n cells."""
    return Grid([-10, -10], [10, 10], (n, n))


def vanderpol_system(theta=(0.7, 1.3), theta0: float = 1.0, *,
                     theta_set: ParameterSet | None = None, **kw) -> NonlinearParametricSystem:
    """The Van der Pol case study (paper Sec. V-B), τ = 0.1, Σ = 0.2 I, u ∈ [−1, 1].

    Args:
        theta: Θ = [theta[0], theta[1]] (ignored when ``theta_set`` is given).
        theta0: the nominal θ0 (the centre of ``theta_set`` when that is given).
        theta_set: Θ itself (a box or an ellipsoid).
        **kw: passed on to :class:`NonlinearParametricSystem` (``params`` default τ = 0.1,
            ``name`` default ``vanderpol``, the registered model that :mod:`ssr_torch.learn` looks up).
    """
    ts = theta_set or ParameterSet.box([theta[0]], [theta[1]])
    if theta_set is not None:
        theta0 = float(np.asarray(ts.center if ts.kind == "ellipsoid"
                                  else 0.5 * (np.asarray(ts.lo) + np.asarray(ts.hi))).reshape(-1)[0])
    kw.setdefault("params", {"tau": 0.1})
    kw.setdefault("name", "vanderpol")
    return NonlinearParametricSystem(get_model("vanderpol").fn, 2, 1,
                                     GaussianNoise(np.eye(2) * VDP_SIGMA2), ts, [theta0], [-1], [1],
                                     **kw)


def vanderpol_grid(n: int = 600) -> Grid:
    """The Van der Pol case study's grid, [−3, 3]² with n × n cells."""
    return Grid([-3, -3], [3, 3], (n, n))


def check_closed_loop(cert, horizon, seed=0, cells=12, trajectories=400):
    """The Monte Carlo check of a certificate's controller on its plant (x coordinates) over
    Θ's box vertices and centre: no check refutes the H-step bound, and a claimed bound of 1
    on the same cells is refuted (the check has the power to fail here)."""
    from ssr_torch.refinement import monte_carlo_check
    from ssr_torch.systems import box_vertices

    ctrl = cert.controller()
    bound = cert.horizon_bound(ctrl, horizon)
    ts = cert.plant.theta_set
    thetas = np.vstack([box_vertices(ts.lo, ts.hi), 0.5 * (ts.lo + ts.hi)[None]])
    kw = dict(horizon=horizon, cells=cells, trajectories=trajectories, seed=seed)
    rep = monte_carlo_check(cert.plant, ctrl, bound, thetas, **kw)
    assert rep["checks"] > 0 and rep["violations"] == 0, rep
    bad = monte_carlo_check(cert.plant, ctrl, np.where(bound > 0, 1.0, 0.0), thetas, **kw)
    assert bad["violations"] > 0, bad
    return ctrl
