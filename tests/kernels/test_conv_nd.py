"""The conv backend on n-D grids: the computed index range, the pass order and the memory
estimate (issue 12 item 4), against scipy's normal CDF on the snapped means."""

import dataclasses

import numpy as np
import pytest
import torch
from scipy.stats import norm

import ssr_torch.kernels.conv as conv_mod
from ssr_torch import Grid, input_levels, make_kernel
from ssr_torch.kernels import estimate_kernel
from ssr_torch.kernels.conv import snap_means


def scipy_expect(g, means, sigma, V):
    """E[V(x⁺) | row] = Σ_j ∏_a (Φ(b_{j_a}) − Φ(a_{j_a})) V_j with scipy (numpy, vectorised
    per axis; independent of the kernels). means [R, d], V [L, N] → [L, R]."""
    R, d = means.shape
    P = np.ones((R, 1))
    for a in range(d):
        e = np.asarray(g.edges(a))
        cdf = norm.cdf((e[None, :] - means[:, a:a + 1]) / sigma[a])  # [R, n_a + 1]
        F = cdf[:, 1:] - cdf[:, :-1]
        P = (P[:, :, None] * F[:, None, :]).reshape(R, -1)  # C order = the grid's flat order
    return V @ P.T


# (cells, A, offset, sigma): a contracting system whose means hit a sub-box of the padded range;
# an expanding one whose means leave the grid by more than the window (rows with no mass left)
CASES = {
    "3d-contracting": ((7, 6, 5), np.diag([0.3, 0.5, 0.2]) + 0.05, [0.4, -0.3, 0.1],
                       [0.15, 0.2, 0.1]),
    "4d-contracting": ((5, 6, 4, 5), np.diag([0.4, 0.3, 0.6, 0.2]) + 0.05,
                       [0.2, 0.0, -0.5, 0.3], [0.2, 0.25, 0.15, 0.3]),
    "3d-edges": ((6, 5, 7), np.diag([2.5, 1.8, 3.0]), [0.0, 0.5, -0.4], [0.1, 0.15, 0.2]),
}


def build(case, snap, method, **kw):
    cells, A, offset, sigma = CASES[case]
    d = len(cells)
    g = Grid([-2.0] * d, [2.0] * d, cells)
    U = torch.tensor(input_levels([-1.0] * d, [1.0] * d, 2))[:3]
    x = g.centres()
    means = (x @ torch.tensor(A, dtype=torch.float64).T + torch.tensor(offset))[None] \
        + 0.3 * U[:, None, :]
    k = make_kernel("conv", g, means, sigma, snap=snap, method=method, window_mass=1e-13, **kw)
    return g, k, means, np.asarray(sigma)


@pytest.mark.parametrize("case", list(CASES))
@pytest.mark.parametrize("snap", [1, 2])
@pytest.mark.parametrize("method", ["direct", "fft"])
def test_conv_matches_scipy_on_snapped_means(case, snap, method):
    g, k, means, sigma = build(case, snap, method)
    V = torch.rand(3, g.n_cells, dtype=torch.float64)
    snapped = snap_means(g, means, snap)[0].reshape(-1, g.dim).numpy()
    want = scipy_expect(g, snapped, sigma, V.numpy()).reshape(3, k.n_inputs, g.n_cells)
    got = k.expect(V).numpy()
    assert np.abs(got - want).max() < 1e-10


@pytest.mark.parametrize("case", list(CASES))
def test_computed_range_is_the_hit_range(case):
    """The layout's range per axis is exactly [min, max] of the rows' padded indices j + w
    (brute force over the rows), clipped to the padded range; the contracting cases compute
    less than the padded range, the edge case sends rows to the zero slot."""
    g, k, means, _ = build(case, 2, "direct")
    _, j, _ = snap_means(g, means.reshape(-1, g.dim), 2)
    lay = k.layout
    for a in range(g.dim):
        pos = (j[:, a] + lay.halfwidth[a]).clamp(0, lay.padded[a] - 1)
        assert lay.start[a] == int(pos.min())
        assert lay.start[a] + lay.extent[a] == int(pos.max()) + 1
    if case.endswith("contracting"):
        assert all(r < p for r, p in zip(lay.extent, lay.padded))
        assert k.prepare(torch.rand(1, g.n_cells, dtype=torch.float64)).shape[1] < \
            2 ** g.dim * np.prod(lay.padded) / 4
    else:
        assert bool((k.index == k.zero_slot).any())
    # the shrinking passes first
    ratio = [2 * r / n for r, n in zip(lay.extent, g.cells)]
    assert [ratio[a] for a in lay.order] == sorted(ratio)


def test_check_catches_a_range_cut_short(monkeypatch):
    """The scipy comparison has teeth: a layout that drops the last computed index of axis 0
    (its rows then read the zero slot) is caught."""
    real = conv_mod.conv_layout

    def short(*args, **kwargs):
        lay = real(*args, **kwargs)
        return dataclasses.replace(lay, extent=(lay.extent[0] - 1,) + lay.extent[1:])

    monkeypatch.setattr(conv_mod, "conv_layout", short)
    g, k, means, sigma = build("3d-contracting", 1, "direct")
    V = torch.ones(1, g.n_cells, dtype=torch.float64)
    want = scipy_expect(g, snap_means(g, means, 1)[0].reshape(-1, 3).numpy(), sigma, V.numpy())
    assert np.abs(k.expect(V).numpy().reshape(1, -1) - want).max() > 0.5


@pytest.mark.parametrize("method", ["direct", "fft"])
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_memory_estimate_covers_the_passes(method, dtype, monkeypatch):
    """The estimate before the build equals the built kernel's accounting, and it covers every
    tensor that a sweep's ``prepare`` holds: each pass's input and output (measured by wrapping
    the pass) and the prepared result; the static part covers the tables the kernel holds."""
    cells, A, offset, sigma = CASES["4d-contracting"]
    g = Grid([-2.0] * 4, [2.0] * 4, cells)
    means = (g.centres() @ torch.tensor(A, dtype=torch.float64).T + torch.tensor(offset))[None]
    L = 3
    est = estimate_kernel("conv", g, means, sigma, L, dtype=dtype, snap=2, method=method,
                          device="cpu")
    k = make_kernel("conv", g, means, sigma, snap=2, method=method, dtype=dtype)
    assert est["static"] == k.static_bytes() and est["prepared"] == k.prepared_bytes(L)
    held = k.index.numel() * 8 + sum(
        t.numel() * t.element_size() for group in (k.toeplitz, k.spectra, k.half_mass, k.taps)
        for t in group if t is not None)
    assert held <= est["static"]
    seen = []
    real = conv_mod.ConvKernel._axis_pass

    def spy(self, X, a):
        Y = real(self, X, a)
        seen.append((X.numel() + Y.numel()) * Y.element_size())
        return Y

    monkeypatch.setattr(conv_mod.ConvKernel, "_axis_pass", spy)
    P = k.prepare(torch.rand(L, g.n_cells, dtype=dtype))
    assert len(seen) == 4 and max(seen) <= est["prepared"]
    assert P.numel() * P.element_size() <= est["prepared"]
