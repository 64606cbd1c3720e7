import numpy as np
import pytest
import torch

from ssr_torch import GaussianNoise, InputError, LinearParametricSystem, ParameterSet


def make(**kw):
    args = dict(A=np.eye(2) * 0.9, B=np.eye(2) * 0.7, noise=GaussianNoise(np.eye(2) * 0.5),
                theta_set=ParameterSet.box([-0.1, -0.1], [0.1, 0.1]), theta0=[0.0, 0.0],
                input_lo=[-1, -1], input_hi=[1, 1])
    args.update(kw)
    return LinearParametricSystem(**args)


def test_mean_matches_formula():
    s = make(E=[[1.0, 0.0], [0.5, 1.0]], theta0=[0.05, 0.0])
    x = torch.tensor([[1.0, 2.0]], dtype=torch.float64)
    u = torch.tensor([[0.5, -1.0]], dtype=torch.float64)
    th = torch.tensor([[0.1, -0.1]], dtype=torch.float64)
    want = s.A @ x[0].numpy() + s.B @ u[0].numpy() + s.E @ th[0].numpy()
    assert np.allclose(s.mean(x, u, th)[0].numpy(), want)
    assert np.allclose(s.nominal_mean(x, u)[0].numpy(), s.A @ x[0].numpy() + s.B @ u[0].numpy()
                       + s.E @ np.array([0.05, 0.0]))


@pytest.mark.parametrize("cov, why", [
    ([[1.0, 2.0], [2.0, 1.0]], "positive definite"),
    ([[1.0, 0.1], [0.0, 1.0]], "symmetric"),
    ([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]], "square"),
    ([1.0, 1.0], "matrix"),
    ([[1.0, float("nan")], [float("nan"), 1.0]], "finite"),
])
def test_bad_noise_cov(cov, why):
    with pytest.raises(InputError, match=why) as err:
        GaussianNoise(cov)
    assert err.value.field == "system.noise_cov"


def test_noise_dimension_mismatch():
    with pytest.raises(InputError) as err:
        make(noise=GaussianNoise(np.eye(3)))
    assert err.value.field == "system.noise_cov"


def test_theta_box_order_and_theta0():
    with pytest.raises(InputError) as err:
        ParameterSet.box([0.1, 0.0], [0.0, 0.1])
    assert err.value.field == "system.theta_lo"
    with pytest.raises(InputError) as err:
        make(theta0=[0.2, 0.0])
    assert err.value.field == "system.theta0"


def test_halfspace_vertices_of_a_triangle():
    # θ1 ≥ 0, θ2 ≥ 0, θ1 + θ2 ≤ 1
    H = [[-1, 0], [0, -1], [1, 1]]
    P = ParameterSet.from_halfspaces(H, [0, 0, 1])
    got = sorted(map(tuple, np.round(P.vertices, 9)))
    assert got == [(0.0, 0.0), (0.0, 1.0), (1.0, 0.0)]
    assert P.contains([0.2, 0.2]) and not P.contains([0.8, 0.8])
    with pytest.raises(InputError, match="empty"):
        ParameterSet.from_halfspaces([[1.0], [-1.0]], [0.0, -1.0])  # θ ≤ 0 and θ ≥ 1
    with pytest.raises(InputError, match="bounded"):
        ParameterSet.from_halfspaces([[1.0, 0.0]], [1.0])


def test_vertex_set_membership():
    P = ParameterSet.from_vertices([[0, 0], [1, 0], [0, 1]])
    assert P.contains([0.3, 0.3])
    assert not P.contains([0.6, 0.6])
