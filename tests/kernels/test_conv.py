"""The snapped-convolution backend against the exact backend on snapped means."""

import math

import numpy as np
import pytest
import torch

from ssr_torch import GaussianNoise, Grid, LinearParametricSystem, ParameterSet, input_levels, make_kernel
from ssr_torch.kernels.conv import snap_means
from ssr_torch.similarity import rounding_radius, stage2_linear, tv_gaussian

CASES = {
    "1d": ((31,), [[1.05]], [0.35]),
    "2d-coupled": ((9, 11), [[0.9, 0.2], [-0.1, 0.8]], [0.4, 0.3]),
    "3d": ((5, 6, 4), [[0.8, 0.1, 0.0], [0.0, 0.9, 0.1], [0.1, 0.0, 0.7]], [0.5, 0.4, 0.6]),
}


def build(case, snap, method, dtype=torch.float64, device="cpu"):
    cells, A, sigma = CASES[case]
    d = len(cells)
    g = Grid([-2.0] * d, [2.0] * d, cells)
    U = torch.tensor(input_levels([-1.0] * d, [1.0] * d, 2))
    x = g.centres()
    means = (x @ torch.tensor(A, dtype=torch.float64).T)[None] + 0.6 * U[:, None, :]
    conv = make_kernel("conv", g, means, sigma, snap=snap, method=method, window_mass=1e-13,
                       dtype=dtype, device=device)
    snapped, _, _ = snap_means(g, means, snap)
    exact = make_kernel("exact", g, snapped, sigma, window_mass=1e-13, device=device)
    return g, conv, exact, means, snapped


@pytest.mark.parametrize("case", list(CASES))
@pytest.mark.parametrize("snap", [1, 2, 3])
@pytest.mark.parametrize("method", ["fft", "direct"])
def test_conv_equals_exact_on_snapped_means(case, snap, method, device):
    g, conv, exact, _, _ = build(case, snap, method, device=device)
    V = torch.rand(2, 3, g.n_cells, dtype=torch.float64, device=device)
    assert (conv.expect(V) - exact.expect(V)).abs().max().item() < 1e-10


def test_conv_float32_close_to_float64():
    g, conv64, _, _, _ = build("2d-coupled", 2, "fft")
    _, conv32, _, _, _ = build("2d-coupled", 2, "fft", dtype=torch.float32)
    V = torch.rand(1, g.n_cells, dtype=torch.float64)
    diff = (conv32.expect(V.float()).double() - conv64.expect(V)).abs().max().item()
    assert diff < 1e-5 and conv32.rounding_margin > diff


def test_snapping_error_is_bounded():
    g, _, _, means, snapped = build("3d", 3, "fft")
    err = (snapped - means.double()).abs()
    h = torch.as_tensor(g.width)
    assert torch.all(err <= h / 6 + 1e-12)
    assert torch.any(err > h / 12)  # the bound is not vacuous


def test_check_catches_unsnapped_means():
    """Comparing against exact on the raw means (not snapped) must fail: the test has teeth."""
    g, conv, _, means, _ = build("2d-coupled", 1, "fft")
    raw = make_kernel("exact", g, means, CASES["2d-coupled"][2], window_mass=1e-13)
    V = torch.rand(1, g.n_cells, dtype=torch.float64)
    assert (conv.expect(V) - raw.expect(V)).abs().max().item() > 1e-3


def test_stage2_pays_the_snapping_error():
    sys_ = LinearParametricSystem(A=np.eye(2) * 0.9, B=np.eye(2), noise=GaussianNoise(np.diag([0.5, 0.2])),
                                  theta_set=ParameterSet.box([0, 0], [0, 0]), theta0=[0, 0],
                                  input_lo=[-1, -1], input_hi=[1, 1])
    g = Grid([-10, -10], [10, 10], (150, 120))
    r = rounding_radius(g, sys_.noise.chol)
    for s in [1, 2, 4]:
        r_s = rounding_radius(g, sys_.noise.chol, 1.0 / s)
        assert r_s == pytest.approx(r / s)
        base, snapped = stage2_linear(sys_, g, None), stage2_linear(sys_, g, None, r_s=r_s)
        assert snapped.eps2 == pytest.approx(base.eps2 * (1 + 1 / s))  # ε2 grows by r_s/(1−κ)·‖L‖
        st = stage2_linear(sys_, g, 2.0, r_s=r_s)
        rho = 2.0 / math.sqrt(0.5)
        assert st.delta2 == pytest.approx(tv_gaussian(max(0.0, 0.9 * rho - (rho - r - r_s))))


def test_window_lost_mass_reported():
    g = Grid([-10.0], [10.0], (400,))
    means = torch.linspace(-9, 9, 400, dtype=torch.float64).reshape(1, 400, 1)
    k = make_kernel("conv", g, means, [1.0], snap=2, window_mass=1e-6)
    kd = make_kernel("dense", g, means, [1.0])
    assert 0 < k.lost_mass_max <= 1e-6
    ones = torch.ones(1, 400, dtype=torch.float64)
    snapped, _, _ = snap_means(g, means, 2)
    kd = make_kernel("dense", g, snapped, [1.0])
    assert (kd.expect(ones) - k.expect(ones)).max().item() <= k.lost_mass_max + 1e-12
