import math

import numpy as np
import pytest
from scipy import integrate
from scipy.stats import norm

from ssr_torch import (GaussianNoise, Grid, InfeasibleError, InputError, LinearParametricSystem,
                       ParameterSet, delta1_linear, stage2_linear, tv_gaussian)


def system(cov, theta, E=None, A=None, theta0=None):
    n = len(cov)
    return LinearParametricSystem(
        A=np.eye(n) * 0.9 if A is None else A, B=np.eye(n), E=E, noise=GaussianNoise(cov),
        theta_set=theta, theta0=np.zeros(theta.dim) if theta0 is None else theta0,
        input_lo=-np.ones(n), input_hi=np.ones(n))


@pytest.mark.parametrize("g", [0.0, 0.05, 0.3, 1.0, 3.0])
def test_tv_matches_numerical_integral(g):
    # TV of N(0,1) and N(g,1) in 1-D: ½∫|p − q|
    val, _ = integrate.quad(lambda x: 0.5 * abs(norm.pdf(x) - norm.pdf(x - g)), -12, 12 + g,
                            points=[g / 2], limit=200)
    assert tv_gaussian(g) == pytest.approx(val, abs=1e-9)


def test_tv_on_arrays_matches_the_closed_form():
    g = np.linspace(0.0, 30.0, 301).reshape(7, 43)
    got = tv_gaussian(g)
    assert got.shape == g.shape and isinstance(got, np.ndarray)
    assert np.allclose(got, 1 - 2 * norm.cdf(-g / 2), rtol=0, atol=1e-15)
    assert isinstance(tv_gaussian(np.float64(0.3)), float)


def mahalanobis(d, cov):
    return math.sqrt(d @ np.linalg.solve(cov, d))


@pytest.mark.parametrize("cov", [np.eye(2), np.eye(2) * 0.5, np.diag([0.2, 2.0]),
                                 np.array([[1.0, 0.6], [0.6, 0.8]])])
@pytest.mark.parametrize("lo, hi, th0", [([-0.09, -0.09], [0.09, 0.09], [0, 0]),
                                         ([-0.1, 0.0], [0.3, 0.2], [0.1, 0.05])])
def test_delta1_is_the_max_over_theta(cov, lo, hi, th0):
    s = system(cov, ParameterSet.box(lo, hi), theta0=np.array(th0, float))
    d1 = delta1_linear(s)
    # independent: 1 − 2Φ(−½·Mahalanobis) over a dense grid of Θ (not only the vertices)
    g = np.stack(np.meshgrid(np.linspace(lo[0], hi[0], 41), np.linspace(lo[1], hi[1], 41)), -1)
    vals = [1 - 2 * norm.cdf(-0.5 * mahalanobis(t - np.array(th0), cov)) for t in g.reshape(-1, 2)]
    assert d1 >= max(vals) - 1e-12
    assert d1 == pytest.approx(max(vals), abs=1e-12)  # the max sits at a grid corner = vertex


def test_delta1_paper_numbers():
    theta = ParameterSet.box([-0.09, -0.09], [0.09, 0.09])
    # Σ = I reproduces the paper's 0.051; the stated Σ = 0.5 I gives more
    assert delta1_linear(system(np.eye(2), theta)) == pytest.approx(0.0508, abs=1e-4)
    assert delta1_linear(system(np.eye(2) * 0.5, theta)) == pytest.approx(0.07171, abs=1e-4)


def test_delta1_with_input_matrix_and_polytope():
    E = np.array([[2.0], [1.0]])
    theta = ParameterSet.from_vertices([[-0.1], [0.2]])
    s = system(np.eye(2), theta, E=E, theta0=np.array([0.0]))
    want = 1 - 2 * norm.cdf(-0.5 * 0.2 * math.sqrt(5))
    assert delta1_linear(s) == pytest.approx(want, abs=1e-12)


def case_study(cov=np.eye(2) * 0.5, A=None):
    return system(cov, ParameterSet.box([-0.09] * 2, [0.09] * 2), A=A), Grid([-10, -10], [10, 10],
                                                                           (150, 150))


def test_stage2_delta2_zero_closed_form():
    s, g = case_study()
    st = stage2_linear(s, g, None)
    h, sigma = 20 / 150, math.sqrt(0.5)
    r = 0.5 * math.sqrt(2) * h / sigma
    assert st.r == pytest.approx(r)
    assert st.contraction == pytest.approx(0.9)
    assert st.rho == pytest.approx(r / 0.1)
    assert st.eps2 == pytest.approx(r / 0.1 * sigma)
    assert st.delta2 == 0.0


def test_stage2_given_eps2_closed_form_and_monotone():
    s, g = case_study()
    r = 0.5 * math.sqrt(2) * (20 / 150) / math.sqrt(0.5)
    prev = 1.0
    for eps2 in [0.2, 0.4, 0.8]:
        st = stage2_linear(s, g, eps2)
        rho = eps2 / math.sqrt(0.5)
        assert st.delta2 == pytest.approx(tv_gaussian(max(0.0, 0.9 * rho - (rho - r))))
        assert st.delta2 <= prev
        prev = st.delta2


def test_stage2_mismatch_bound_holds_on_samples():
    A = np.array([[0.8, 0.3], [-0.2, 0.7]])
    cov = np.array([[0.4, 0.1], [0.1, 0.3]])
    s, g = case_study(cov=np.diag(np.diag(cov)), A=A)
    st = stage2_linear(s, g, 0.5)
    rng = np.random.default_rng(0)
    L = s.noise.chol
    z = rng.normal(size=(20000, 2))
    z = z / np.linalg.norm(z, axis=1, keepdims=True) * st.rho  # whitened offsets on the sphere
    dx = z @ L.T
    assert np.all(s.noise.norm(dx) <= st.rho * (1 + 1e-9))
    assert np.all(s.noise.norm(dx @ A.T) <= st.contraction * st.rho * (1 + 1e-9))
    # the output error ‖x̂ − x̃‖₂ never exceeds ε2 on the relation
    assert np.linalg.norm(dx, axis=1).max() <= st.eps2 * (1 + 1e-9)


def test_stage2_errors():
    s, g = case_study(A=np.eye(2) * 1.05)
    with pytest.raises(InfeasibleError) as err:
        stage2_linear(s, g, None)
    assert err.value.field == "abstraction.eps2"
    s, g = case_study()
    with pytest.raises(InputError, match="rounding") as err:
        stage2_linear(s, g, 0.05)
    assert err.value.field == "abstraction.eps2"


def test_the_cell_boxes_of_the_nonlinear_bounds_hold_the_exact_boxes():
    """The boxes x ± half over which δ1 and κ are bounded (``similarity._outward_box``) hold
    the exact real boxes, though x − half and x + half are rounded (plain float subtraction
    falls inside them about half the time)."""
    from fractions import Fraction as F

    import torch

    from ssr_torch.similarity import _outward_box

    rng = np.random.default_rng(3)
    x = torch.as_tensor(rng.uniform(-1e3, 1e3, (600, 2)) * 10.0 ** rng.integers(-3, 3, (600, 2)))
    h = torch.as_tensor(rng.uniform(1e-6, 1.0, 2))
    box = _outward_box(x, h)
    plain_inside = 0
    for i in range(x.shape[0]):
        for d in range(2):
            lo, hi = F(float(x[i, d])) - F(float(h[d])), F(float(x[i, d])) + F(float(h[d]))
            assert F(float(box.lo[i, d])) <= lo and F(float(box.hi[i, d])) >= hi
            plain_inside += F(float(x[i, d] - h[d])) > lo
    assert plain_inside > 30  # the unpadded box misses the exact one often
