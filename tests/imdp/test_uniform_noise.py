"""The uniform noise family (w_d ~ U[−r_d, r_d], independent axes) on the interval-MDP route
(DESIGN §10): per-axis mass bounds against dense sampling of the mean, a one-step certificate
against the exact minimum over the cell and Θ, the closed loop by Monte Carlo, and what the
reduced-order plant and the config refuse (the SSR relations: tests/test_uniform_relations.py)."""

import dataclasses

import numpy as np
import pytest
import torch

from cases import LINEAR_REGIONS, check_closed_loop, linear_system
from ssr_torch import (IMDP, Grid, InputError, Problem, SolverOptions, UniformNoise,
                       make_regions, synthesize)
from ssr_torch.imdp import synthesize_imdp
from ssr_torch.imdp.bounds import _mass_bounds
from ssr_torch.kernels import interval_mass, uniform_mass


def _exact_mass(a, b, m, r):
    """|[a, b] ∩ [m − r, m + r]| / 2r, written independently of the package."""
    return np.clip(np.minimum(b, m + r) - np.maximum(a, m - r), 0.0, None) / (2 * r)


def test_mass_bounds_enclose_and_attain_the_sampled_extremes():
    """Over random cells [a, b], mean ranges [lo, hi] and radii: the bounds enclose the mass
    at 2001 means of the range and are attained by them (to the sampling step); a Gaussian of
    the same variance gives other masses, and the maximum is not always at an end."""
    rng = np.random.default_rng(0)
    R = 400
    a = rng.uniform(-2, 2, R)
    b = a + rng.uniform(0.01, 1.5, R)
    lo = rng.uniform(-3, 3, R)
    hi = lo + rng.uniform(0.0, 2.0, R)
    r = 0.8
    slack = torch.tensor(1e-12, dtype=torch.float64)
    t = torch.as_tensor
    low, up = _mass_bounds(t(a), t(b), t(lo), t(hi), r, slack, uniform=True)
    m = lo[:, None] + (hi - lo)[:, None] * np.linspace(0, 1, 2001)
    p = _exact_mass(a[:, None], b[:, None], m, r)
    step = (hi - lo) / 2000 / (2 * r)  # the mass is 1/(2r)-Lipschitz in m
    assert np.all(low.numpy() <= p.min(1) + 1e-15) and np.all(up.numpy() >= p.max(1) - 1e-15)
    assert np.all(low.numpy() >= p.min(1) - step - 2e-12)
    assert np.all(up.numpy() <= p.max(1) + step + 2e-12)
    inner = p.max(1) > np.maximum(p[:, 0], p[:, -1]) + 0.05  # the peak inside the range
    assert inner.sum() > 10 and np.all(up.numpy()[inner] >= p.max(1)[inner] - 1e-15)
    gauss = interval_mass((t(a) - t(lo)) / (r / np.sqrt(3)), (t(b) - t(lo)) / (r / np.sqrt(3)))
    assert float((gauss - uniform_mass((t(a) - t(lo)) / r, (t(b) - t(lo)) / r)).abs().max()) > 0.05


def _one_step_system(radius):
    return dataclasses.replace(linear_system(radius=0.1), noise=UniformNoise([radius, radius]))


def test_one_step_certificate_is_below_the_exact_minimum():
    """F[<=1] goal from outside the goal: the certified value of a cell is at most
    max_u min over the cell and Θ of P(x⁺ ∈ goal), and it is the interval MDP's own value
    max_u max(Σ_goal P̲, 1 − Σ_rest P̄ − P̄_outside) recomputed from per-axis masses sampled
    over the cell and Θ (the exact uniform box mass, written here); with the noise twice as
    wide the certificate differs."""
    grid = Grid([-4.0, -4.0], [4.0, 4.0], (16, 16))
    goal = {"lo": [0.0, 0.0], "hi": [2.0, 2.0]}
    regions = make_regions({"goal": goal}, 2)
    r = 0.75
    res = synthesize_imdp(_one_step_system(r), grid, "F[<=1] goal", regions, backup="sort",
                          progress=False, inputs_per_axis=3)
    sat = res.satisfaction_map.reshape(-1)
    inputs = np.asarray(res.inputs)
    centres = grid.centres().numpy()
    h = grid.width
    edges = [np.asarray(grid.edges(d)) for d in range(2)]
    s = np.linspace(-0.5, 0.5, 9)
    th = np.linspace(-0.1, 0.1, 5)
    in_goal = [(edges[d][:-1] >= 0.0) & (edges[d][1:] <= 2.0) for d in range(2)]
    exact = np.zeros(len(centres))
    imdp = np.zeros(len(centres))
    for c, x in enumerate(centres):
        best_exact = best_imdp = 0.0
        for u in inputs:
            # per axis: the means over the cell and Θ (decoupled axes: the box is a product)
            means = [(0.9 * (x[d] + s * h[d])[:, None] + 0.7 * u[d] + th[None]).reshape(-1)
                     for d in range(2)]
            p_goal = [_exact_mass(0.0, 2.0, m, r) for m in means]
            best_exact = max(best_exact, float(np.multiply.outer(p_goal[0], p_goal[1]).min()))
            cell = [_exact_mass(edges[d][:-1, None], edges[d][1:, None], means[d][None], r)
                    for d in range(2)]  # [cells of axis d, means]
            lo_d = [m.min(1) for m in cell]
            hi_d = [m.max(1) for m in cell]
            stay = [m.sum(0).min() for m in cell]  # the mass left in the grid, per axis
            low = np.outer(lo_d[0], lo_d[1])
            up = np.outer(hi_d[0], hi_d[1])
            mask = np.outer(in_goal[0], in_goal[1])
            out_up = 1.0 - stay[0] * stay[1]
            value = max(low[mask].sum(), 1.0 - up[~mask].sum() - out_up)
            best_imdp = max(best_imdp, min(1.0, max(0.0, value)))
        exact[c], imdp[c] = best_exact, best_imdp
    outside = ~((centres >= 0) & (centres <= 2)).all(1)  # x0 itself not in the goal
    assert np.all(sat[outside] <= exact[outside] + 1e-9), (sat - exact)[outside].max()
    assert sat[outside].max() > 0.3
    assert np.all(sat[outside] <= imdp[outside] + 1e-9), (sat - imdp)[outside].max()
    assert np.all(sat[outside] >= imdp[outside] - 0.03), (imdp - sat)[outside].max()
    wide = synthesize_imdp(_one_step_system(2 * r), grid, "F[<=1] goal", regions,
                           backup="sort", progress=False, inputs_per_axis=3)
    assert np.any(np.abs(wide.satisfaction_map.reshape(-1) - sat)[outside] > 0.05)


def _uniform_problem() -> Problem:
    system = dataclasses.replace(linear_system(), noise=UniformNoise([1.2, 1.2]))
    return Problem(system, Grid([-10.0, -10.0], [10.0, 10.0], (40, 40)), "!p2 U p1",
                   make_regions(LINEAR_REGIONS, 2))


def test_the_closed_loop_keeps_the_bound_and_a_bound_of_one_is_refuted():
    """The linear case study with w ~ U[−1.2, 1.2]² (variance 0.48, near its Gaussian's 0.5):
    no Monte Carlo check refutes the H-step bound over Θ's vertices and centre, while a bound
    of 1 is refuted (the check's power)."""
    problem = _uniform_problem()
    cert = synthesize(problem, IMDP(solver=SolverOptions(progress=False)))[0]
    assert cert.summary()["satisfaction_max"] == pytest.approx(1.0)
    check_closed_loop(cert, horizon=30, seed=5)


def test_samples_lie_in_the_box_with_the_uniform_variance():
    noise = UniformNoise([0.5, 2.0])
    w = noise.sample(200_000, torch.Generator().manual_seed(0)).numpy()
    assert np.all(np.abs(w) <= [0.5, 2.0]) and np.allclose(w.var(0), [0.25 / 3, 4 / 3],
                                                          rtol=0.02)
    assert np.allclose(noise.cov, np.diag([0.25 / 3, 4 / 3]))


@pytest.mark.parametrize("radius, words", [([0.0, 1.0], "positive"), ([1.0, -1.0], "positive"),
                                           ([1.0, float("nan")], "finite")])
def test_a_bad_radius_is_refused_by_name(radius, words):
    with pytest.raises(InputError) as err:
        UniformNoise(radius)
    assert err.value.field == "system.noise_radius" and words in str(err.value)


def test_a_reduced_order_plant_refuses_a_uniform_noise_by_name():
    """Reduced-order relations (DESIGN §13) are Gaussian: a plant with a uniform noise is refused
    (its chol is the relations' scale diag(r), which a Gaussian gain would misread); so is a
    noise of the wrong dimension."""
    from ssr_torch.reduction import FullOrderPlant

    base = linear_system()
    with pytest.raises(InputError) as err:
        FullOrderPlant(A=base.A, B=base.B, noise=UniformNoise([1.0, 1.0]),
                       theta_set=base.theta_set, theta0=base.theta0, input_lo=base.input_lo,
                       input_hi=base.input_hi)
    assert err.value.field == "system.noise_radius" and "Gaussian" in str(err.value)
    with pytest.raises(InputError) as dim:
        dataclasses.replace(linear_system(), noise=UniformNoise([1.0, 1.0, 1.0]))
    assert dim.value.field == "system.noise_radius"


@pytest.mark.parametrize("extra, field", [
    (["system.noise_radius=[1,1]"], "system.noise_cov"),  # the config's Σ is still there
    (["system.noise_radius=[1,1]", "system.noise_cov=null", "abstraction.reduce_to=1"],
     "system.noise_radius"),
    (["system.noise_radius=[1,1]", "system.noise_cov=null", "system.theta_data=x.csv"],
     "system.noise_radius"),
])
def test_the_config_takes_one_noise_and_names_the_conflict(extra, field):
    from ssr_torch.app.builders import system_from_config
    from ssr_torch.app.config import compose_config

    with pytest.raises(InputError) as err:
        system_from_config(compose_config(["system=linear"] + extra))
    assert err.value.field == field, err.value
    ok = system_from_config(compose_config(["system=linear", "system.noise_radius=[1,2]",
                                            "system.noise_cov=null"]))
    assert isinstance(ok.noise, UniformNoise) and np.allclose(ok.noise.radius, [1, 2])


def test_learning_refuses_a_uniform_noise_and_a_huge_radius_spans_the_axis():
    """ssr-learn's library calls name the field (they were tracebacks); a radius far beyond
    the grid gives windows of the whole axis (the half-width used to overflow int64) and all
    mass outside: the bound of every cell is 0."""
    from ssr_torch import learn
    from ssr_torch.imdp.bounds import imdp_bounds

    system = _one_step_system(1.0)
    for call in (lambda: learn.simulate_transitions(system, [0.0, 0.0], 10, [-1, -1], [1, 1]),
                 lambda: learn.fit(learn.Transitions(np.zeros((3, 2)), np.zeros((3, 2)),
                                                     np.zeros((3, 2)), "x.csv"), system)):
        with pytest.raises(InputError) as err:
            call()
        assert err.value.field == "system.noise_radius"
    huge = _one_step_system(1e300)
    grid = Grid([-4.0, -4.0], [4.0, 4.0], (8, 8))
    k = imdp_bounds(huge, grid, np.zeros((1, 2)))
    assert list(k.window) == [8, 8]
    assert float(k.out_lower.min()) > 0.99 and float(k.upper[0].max()) < 1e-12
