import itertools

import numpy as np
import pytest
import torch
from scipy.stats import norm

from ssr_torch import Grid, InputError, input_levels, make_kernel
from ssr_torch.kernels.exact import window_halfwidth

COUPLED = np.array([[0.9, 0.25], [-0.15, 0.8]])


def setup(A, cells=(6, 7), sigma=(0.5, 0.35), lo=(-2, -1.5), hi=(2, 1.5)):
    g = Grid(lo, hi, cells)
    U = input_levels([-1, -1], [1, 1], 3)
    x = g.centres().numpy()
    means = (x @ np.asarray(A).T)[None] + 0.4 * U[:, None, :]
    return g, U, torch.tensor(means), np.asarray(sigma)


def scipy_matrix(g, means, sigma):
    """P[u, n, j] cell by cell with scipy's normal CDF (independent of the kernels)."""
    U, N, d = means.shape
    P = np.zeros((U, N, N))
    cells = list(itertools.product(*[range(c) for c in g.cells]))
    for u in range(U):
        for n in range(N):
            for j, idx in enumerate(cells):
                p = 1.0
                for a in range(d):
                    e = g.edges(a)
                    p *= norm.cdf(e[idx[a] + 1], means[u, n, a], sigma[a]) - norm.cdf(
                        e[idx[a]], means[u, n, a], sigma[a])
                P[u, n, j] = p
    return P


@pytest.mark.slow
@pytest.mark.parametrize("A", [np.eye(2) * 0.9, COUPLED], ids=["diagonal", "coupled"])
def test_dense_rows_match_scipy(A, dtype):
    g, U, means, sigma = setup(A)
    k = make_kernel("dense", g, means, sigma, dtype=dtype)
    want = scipy_matrix(g, means.numpy(), sigma)
    tol = 1e-12 if dtype == torch.float64 else 1e-6
    assert np.abs(k.matrix.double().numpy() - want).max() < tol
    # expect() of indicator vectors reads columns of P
    eye = torch.eye(g.n_cells, dtype=dtype)
    got = k.expect(eye)  # [N(j), U, N(n)]
    assert np.abs(got.permute(1, 2, 0).double().numpy() - want).max() < tol


@pytest.mark.parametrize("A", [np.eye(2) * 0.9, COUPLED], ids=["diagonal", "coupled"])
def test_exact_agrees_with_dense(A, dtype, device):
    g, U, means, sigma = setup(A, cells=(9, 11))
    kd = make_kernel("dense", g, means, sigma, dtype=torch.float64, device=device)
    ke = make_kernel("exact", g, means, sigma, dtype=dtype, device=device)
    V = torch.rand(2, 3, g.n_cells, dtype=dtype, device=device, generator=None)
    diff = (kd.expect(V.double()) - ke.expect(V).double()).abs().max().item()
    tol = (1e-12 if dtype == torch.float64 else 1e-5) + ke.lost_mass_max
    assert diff < tol
    # the exact kernel never adds mass: with V ≡ 1 it is below dense (up to rounding)
    ones = torch.ones(1, g.n_cells, dtype=dtype, device=device)
    assert (ke.expect(ones).double() - kd.expect(ones.double())).max().item() <= ke.rounding_margin


def test_window_truncation_is_sound_and_reported():
    # a wide grid so the window really cuts: σ/h = 4
    g = Grid([-30.0], [30.0], (240,))
    means = torch.linspace(-20, 20, 50, dtype=torch.float64).reshape(1, 50, 1)
    means = means.expand(1, 50, 1).reshape(1, 50, 1)
    g50 = Grid([-30.0], [30.0], (50,))
    for window_mass in [1e-3, 1e-9]:
        k = make_kernel("exact", g50, means, [10.0], window_mass=window_mass)
        kd = make_kernel("dense", g50, means, [10.0])
        ones = torch.ones(g50.n_cells, dtype=torch.float64)
        lost = (kd.expect(ones) - k.expect(ones)).max().item()
        assert 0.0 <= k.lost_mass_max <= window_mass
        assert lost <= k.lost_mass_max + 1e-12
    w = window_halfwidth(1.0, 0.1, 1e-9)
    assert 2 * norm.sf(w * 0.1) <= 1e-9 < 2 * norm.sf((w - 1) * 0.1)
    del g


def test_mass_leaving_the_grid_is_lost():
    g = Grid([0.0], [1.0], (10,))
    means = torch.tensor([[[0.0], [0.5], [2.0]]], dtype=torch.float64).reshape(1, 3, 1)
    # three rows only exist for a grid of 3 cells; use a 3-cell grid
    g = Grid([0.0], [1.5], (3,))
    k = make_kernel("exact", g, means, [0.2])
    row = k.expect(torch.ones(3, dtype=torch.float64))[0]
    want = [norm.cdf(1.5, m, 0.2) - norm.cdf(0.0, m, 0.2) for m in (0.0, 0.5, 2.0)]
    assert np.allclose(row.numpy(), want, atol=1e-12)


def test_unknown_backend_and_dense_limit():
    g, U, means, sigma = setup(np.eye(2))
    with pytest.raises(InputError) as err:
        make_kernel("nope", g, means, sigma)
    assert err.value.field == "solver.backend"
    with pytest.raises(InputError) as err:
        make_kernel("exact", g, means, sigma, window_mass=0.0)
    assert err.value.field == "solver.window_mass"


@pytest.mark.slow
def test_check_catches_a_wrong_kernel():
    """The scipy comparison has teeth: a kernel built with the wrong σ fails it."""
    g, U, means, sigma = setup(np.eye(2) * 0.9)
    wrong = make_kernel("dense", g, means, sigma * 1.01)
    want = scipy_matrix(g, means.numpy(), sigma)
    assert np.abs(wrong.matrix.numpy() - want).max() > 1e-4


def test_exact_row_factors_rebuild_the_rows():
    g, U, means, sigma = setup(COUPLED, cells=(9, 11))
    ke = make_kernel("exact", g, means, sigma)
    kd = make_kernel("dense", g, means, sigma)
    idx, val = ke.row_factors()
    P = np.zeros((len(U) * g.n_cells, g.n_cells))
    np.add.at(P, (np.repeat(np.arange(P.shape[0]), idx.shape[1]), idx.reshape(-1)), val.reshape(-1))
    assert np.abs(P - kd.matrix.numpy().reshape(P.shape)).max() <= ke.lost_mass_max + 1e-13


def test_unknown_kernel_options_are_refused():
    """A typo (windw_mass) or an option of another backend is refused, not silently ignored."""
    from ssr_torch import InputError
    from ssr_torch.kernels import options_of

    g = Grid([0.0], [1.0], (4,))
    means = g.centres()[None].double()
    assert "window_mass" in options_of("exact") and "snap" in options_of("conv")
    for name, bad in [("exact", "windw_mass"), ("exact", "snap"), ("dense", "window_mass")]:
        with pytest.raises(InputError) as err:
            make_kernel(name, g, means, [0.3], **{bad: 1e-6})
        assert err.value.field == f"solver.{bad}"
    make_kernel("exact", g, means, [0.3], window_mass=1e-6)  # a real option still works


@pytest.mark.parametrize("n_second,top", [(7, 5), (3000, 3000), (2 ** 40, 2 ** 23)])
def test_unique_pairs_is_the_row_wise_unique(n_second, top):
    """The exact backend's stage tuples: one 1-D unique of a combined key gives the same heads,
    tails and inverse as ``unique(dim=0)`` of the stacked pairs, also where the key would
    overflow int64 (the last case takes the row-wise fallback)."""
    from ssr_torch.kernels.exact import _unique_pairs

    g = torch.Generator().manual_seed(n_second)
    first = torch.randint(0, top, (5000,), generator=g)
    second = torch.randint(0, min(n_second, 2 ** 62), (5000,), generator=g)
    second[:100] = second[100:200]  # repeated pairs
    first[:100] = first[100:200]
    uniq, inv = torch.unique(torch.stack([first, second], 1), dim=0, return_inverse=True)
    heads, tails, ids = _unique_pairs(first, second, n_second)
    assert torch.equal(heads, uniq[:, 0]) and torch.equal(tails, uniq[:, 1])
    assert torch.equal(ids, inv)
    assert len(heads) < 5000  # the repeats were merged
