"""The transition bounds of the interval MDP (DESIGN §10, :mod:`ssr_torch.imdp.bounds`): they
contain sampled true probabilities, also with quantised mean boxes and lumping."""

import numpy as np
import pytest
import torch

from ssr_torch.grid import Grid, input_levels
from ssr_torch.errors import InputError
from ssr_torch.imdp import imdp_bounds, synthesize_imdp

from imdp_cases import (chain3_case, coupled3_case, linear_case, sampled_probabilities,
                        vanderpol_case)


def containment_violations(system, grid, kernel, seed=0, n_rows=40, samples=64):
    rng = np.random.default_rng(seed)
    rows = rng.choice(kernel.n_inputs * kernel.n_cells, size=n_rows, replace=False)
    _, lo, hi = kernel.row_successors(torch.as_tensor(rows))
    bad = 0
    for k, (P, out) in enumerate(sampled_probabilities(system, grid, kernel, rows, samples, rng)):
        l, h = lo[k].numpy(), hi[k].numpy()
        # with kernel.lumped, listed successors with P̲ = 0 are in the outside state (P̄ = 0)
        gone = (l == 0) & (h == 0) if kernel.lumped else np.zeros(len(l), dtype=bool)
        lumped = (P * gone[None]).sum(axis=1)
        listed = np.where(gone[None], 0.0, P)
        bad += int((listed < l[None]).sum() + (listed > h[None]).sum())
        o = out + lumped
        tol = 1e-13  # the test's own rounding of 1 − Σ P
        bad += int((o < float(kernel.out_lower[rows[k]]) - tol).sum()
                   + (o > float(kernel.out_upper[rows[k]]) + tol).sum())
    return bad


@pytest.mark.parametrize("case", [linear_case(10), linear_case(40), vanderpol_case(12),
                                  vanderpol_case(30), chain3_case(), coupled3_case()],
                         ids=["lin10", "lin40", "vdp12", "vdp30", "chain3", "coupled3"])
@pytest.mark.parametrize("lump", [False, True], ids=["kept", "lumped"])
def test_bounds_contain_sampled_probabilities(case, lump):
    system, grid, _, _, ipa = case
    k = imdp_bounds(system, grid, input_levels(system.input_lo, system.input_hi, ipa), lump=lump)
    assert containment_violations(system, grid, k) == 0
    # the bounds are not vacuous: most listed rows have real mass bounds
    assert float(k.lower[0].sum(dim=1).max()) > 0.3


@pytest.mark.parametrize("case, quantum", [(vanderpol_case(30), 1.5), (coupled3_case(), [0.5, 1, 2]),
                                           (linear_case(40), 3.0)],
                         ids=["vdp30", "coupled3", "lin40"])
def test_quantised_mean_boxes_contain_sampled_probabilities(case, quantum):
    """Mean boxes widened to a lattice (certificate.mean_quantum) still give bounds that
    contain the true transition probabilities, and rows then share axis-rows."""
    system, grid, _, _, ipa = case
    inputs = input_levels(system.input_lo, system.input_hi, ipa)
    k = imdp_bounds(system, grid, inputs, mean_quantum=quantum)
    assert containment_violations(system, grid, k) == 0
    exact = imdp_bounds(system, grid, inputs)
    assert sum(f.shape[0] for f in k.lower) < sum(f.shape[0] for f in exact.lower)
    assert k.mean_quantum == tuple(np.broadcast_to(np.asarray(quantum, float), (grid.dim,)))


def test_quantised_boxes_are_lattice_hulls():
    """_quantise_outward: contains the box exactly (also for points on the lattice and float
    noise around it), lies on the lattice, is at most one step wider per side than needed,
    and leaves axes with quantum 0 alone; in chunks of rows (7: the last one short) the same
    tensors as in one."""
    from ssr_torch.imdp.bounds import _quantise_outward

    grid = Grid([-3.0, -1.0], [3.0, 2.0], (7, 9))
    q = np.array([0.7, 0.0])
    step = torch.as_tensor(grid.width * q)
    g = torch.Generator().manual_seed(3)
    a = torch.rand(4000, 2, generator=g, dtype=torch.float64) * 8 - 4
    w = torch.rand(4000, 2, generator=g, dtype=torch.float64) * 0.5
    lattice = -3.0 + torch.randint(-10, 40, (1000,), generator=g).double() * step[0]
    a[:1000, 0] = lattice  # exactly on the lattice (as computed) and a few ulps either side
    a[1000:2000, 0] = torch.nextafter(lattice, torch.full_like(lattice, 9.0))
    a[2000:3000, 0] = torch.nextafter(lattice, torch.full_like(lattice, -9.0))
    lo, hi = a, a + w
    qlo, qhi = _quantise_outward(lo, hi, grid, q, chunk=1 << 20)
    clo, chi = _quantise_outward(lo, hi, grid, q, chunk=7)
    assert torch.equal(clo, qlo) and torch.equal(chi, qhi)
    for bad in (0, -3):
        with pytest.raises(ValueError, match="chunk"):
            _quantise_outward(lo, hi, grid, q, chunk=bad)
    assert (qlo <= lo).all() and (qhi >= hi).all()
    k = (qlo[:, 0] + 3.0) / step[0]
    assert torch.allclose(k, k.round(), atol=1e-9)
    assert ((lo[:, 0] - qlo[:, 0]) < step[0] * (1 + 1e-9)).all()
    assert ((qhi[:, 0] - hi[:, 0]) < step[0] * (1 + 1e-9)).all()
    assert torch.equal(qlo[:, 1], lo[:, 1]) and torch.equal(qhi[:, 1], hi[:, 1])


def test_containment_catches_inward_quantisation(monkeypatch):
    """The containment check sees a lattice rounding that is not outward (to the nearest
    lattice point: it can cut a mean box)."""
    import ssr_torch.imdp.bounds as M

    def nearest(lo, hi, grid, quantum):
        base = torch.as_tensor(grid.lo, dtype=torch.float64)
        qd = torch.as_tensor(grid.width * quantum, dtype=torch.float64)
        return (base + torch.round((lo - base) / qd) * qd,
                base + torch.round((hi - base) / qd) * qd)

    system, grid, _, _, ipa = vanderpol_case(30)
    monkeypatch.setattr(M, "_quantise_outward", nearest)
    k = imdp_bounds(system, grid, input_levels(system.input_lo, system.input_hi, ipa),
                    mean_quantum=2.0)
    assert containment_violations(system, grid, k) > 0


def test_mean_quantum_is_checked():
    from ssr_torch.options import ImdpOptions

    for bad in (-1.0, [1.0, float("nan")], "coarse", "1.5", True, [1.0, False], [[1.0]]):
        with pytest.raises(InputError, match="certificate.mean_quantum"):
            ImdpOptions(mean_quantum=bad)
    system, grid, _, _, ipa = vanderpol_case(12)
    inputs = input_levels(system.input_lo, system.input_hi, ipa)
    with pytest.raises(InputError, match="certificate.mean_quantum.*3 entries.*2 axes"):
        imdp_bounds(system, grid, inputs, mean_quantum=[1.0, 1.0, 1.0])
    # a lattice step wider than the grid, or too fine to be represented beside the coordinates
    for bad in (1e308, 13.0, 1e-310, [1.0, 1e-14]):
        with pytest.raises(InputError, match="certificate.mean_quantum.*lattice step"):
            imdp_bounds(system, grid, inputs, mean_quantum=bad)


def test_containment_catches_a_smaller_theta():
    """An IMDP built for Θ = {0} does not contain the transitions of θ ∈ [−0.09, 0.09]²."""
    system, grid, *_ = linear_case(40)
    small, *_ = linear_case(40, radius=0.0)
    k = imdp_bounds(small, grid, input_levels(system.input_lo, system.input_hi, 3))
    assert containment_violations(system, grid, k) > 0


def test_lumping_is_sound_but_looser():
    """Keeping the P̲ = 0 slabs (the default) gives bounds at least as high as lumping them into
    the outside state, and much higher on a grid coarse against the noise."""
    system, grid, _, regions, ipa = chain3_case(6, cov=0.01)  # σ = 0.1, cells 1 wide
    kept = synthesize_imdp(system, grid, "G[<=3] safe", regions, inputs_per_axis=ipa,
                           backup="sort", tol=1e-8).satisfaction_map
    lumped = synthesize_imdp(system, grid, "G[<=3] safe", regions, inputs_per_axis=ipa,
                             backup="sort", tol=1e-8, lump=True).satisfaction_map
    assert (kept >= lumped - 1e-9).all()
    assert kept.max() > 0.5 and lumped.max() < 0.1


@pytest.mark.parametrize("path", ["affine", "intervals"])
def test_mean_boxes_hold_the_exact_cells_image_near_zero(path, monkeypatch):
    """An affine f over cells of [−5, 5]² (100²): every cell's mean box holds the exact image of
    the exact cell (edges lo + k·(hi − lo)/n in rationals). The float centres' error scales with
    |lo| + |hi|, not with |x|: near 0 a padding of a few ulps of |x| + h/2 missed it by 7·10⁻¹⁶
    (an independent review, on Van der Pol's x1 + τ x2)."""
    from fractions import Fraction as F

    from ssr_torch import GaussianNoise, LinearParametricSystem, ParameterSet
    from ssr_torch.imdp import bounds
    from ssr_torch.imdp.bounds import mean_boxes

    if path == "intervals":  # the interval evaluation that nonlinear models take
        monkeypatch.setattr(bounds, "_is_affine", lambda system: False)
    A = [[1.0, 0.1], [0.0, 1.0]]
    system = LinearParametricSystem(A=A, B=[[0.0], [1.0]], noise=GaussianNoise(np.eye(2)),
                                    theta_set=ParameterSet.box([0.0], [0.0]), theta0=[0.0],
                                    input_lo=[0.0], input_hi=[0.0], E=[[0.0], [0.0]])
    grid = Grid([-5.0, -5.0], [5.0, 5.0], (100, 100))
    lo, hi = mean_boxes(system, grid, torch.zeros(1, 1, dtype=torch.float64))
    e = [grid.exact_edges(d) for d in range(2)]
    Aq = [[F(a) for a in row] for row in A]
    checked = 0
    for i in list(range(40, 60)) + [0, 99]:
        for j in list(range(40, 80)) + [0, 99]:
            n = i * 100 + j
            for d in range(2):
                lows = [Aq[d][0] * (e[0][i] if Aq[d][0] >= 0 else e[0][i + 1])
                        + Aq[d][1] * (e[1][j] if Aq[d][1] >= 0 else e[1][j + 1])]
                highs = [Aq[d][0] * (e[0][i + 1] if Aq[d][0] >= 0 else e[0][i])
                         + Aq[d][1] * (e[1][j + 1] if Aq[d][1] >= 0 else e[1][j])]
                assert F(float(lo[0, n, d])) <= lows[0], (i, j, d)
                assert F(float(hi[0, n, d])) >= highs[0], (i, j, d)
                checked += 1
    assert checked == 2 * 22 * 42


def _affine_system(seed: int):
    """A coupled affine plant with negative and mixed entries, an offset and a lopsided Θ."""
    from ssr_torch import GaussianNoise, LinearParametricSystem, ParameterSet

    rng = np.random.default_rng(seed)
    A = rng.uniform(-1.3, 1.3, (3, 3))
    A[0, 2] = 0.0  # a zero entry: its term must still be handled
    return LinearParametricSystem(
        A=A, B=rng.uniform(-0.8, 0.8, (3, 2)), noise=GaussianNoise(np.eye(3)),
        theta_set=ParameterSet.box([-0.3, 0.05], [0.1, 0.45]), theta0=[0.0, 0.2],
        E=rng.uniform(-1.0, 1.0, (3, 2)), offset=rng.uniform(-2.0, 2.0, 3),
        input_lo=[-1.0, -0.5], input_hi=[1.0, 0.5])


@pytest.mark.parametrize("seed", [0, 1])
def test_affine_mean_boxes_hold_the_exact_range(seed):
    """The closed-form boxes of an affine f (:func:`~ssr_torch.imdp.bounds._affine_mean_boxes`)
    hold the exact range of A x + B u + E θ + c over the exact cell (edges in rationals) and Θ's
    box, computed in rationals from the extreme corners, and are wider by at most 5·10⁻¹³ (the
cell pad of :func:`~ssr_torch.imdp.bounds.mean_boxes`, a few ulps of |lo| + |hi|, times |A|): on
    a grid with awkward edges, every input level, 150 cells each. It fails on an inward box
    (radius h/2, no rounding term); h/2 alone with the rounding term kept fails the near-zero
    check above."""
    from fractions import Fraction as F

    from ssr_torch.imdp import bounds

    system = _affine_system(seed)
    assert bounds._is_affine(system)
    grid = Grid([-3.3, -7.1, 0.7], [4.9, 2.3, 1.9], (17, 23, 5))
    u = torch.as_tensor(input_levels(system.input_lo, system.input_hi, 3), dtype=torch.float64)
    lo, hi = bounds.mean_boxes(system, grid, u)
    e = [grid.exact_edges(d) for d in range(3)]
    t_lo, t_hi = system.theta_set.lo, system.theta_set.hi
    rng = np.random.default_rng(seed)
    cells = rng.choice(grid.n_cells, size=150, replace=False)
    idx = np.stack(np.unravel_index(cells, grid.cells), axis=1)
    worst = 0.0
    for k in range(u.shape[0]):
        for n, ijk in zip(cells, idx):
            for d in range(3):
                fixed = sum(F(float(system.B[d, j])) * F(float(u[k, j])) for j in range(2)) \
                    + F(float(system.offset[d]))
                low = high = fixed
                for j in range(3):
                    a, (e0, e1) = F(float(system.A[d, j])), (e[j][ijk[j]], e[j][ijk[j] + 1])
                    low += a * (e0 if a >= 0 else e1)
                    high += a * (e1 if a >= 0 else e0)
                for j in range(2):
                    a, (e0, e1) = F(float(system.E[d, j])), (F(float(t_lo[j])), F(float(t_hi[j])))
                    low += a * (e0 if a >= 0 else e1)
                    high += a * (e1 if a >= 0 else e0)
                b_lo, b_hi = F(float(lo[k, n, d])), F(float(hi[k, n, d]))
                assert b_lo <= low and b_hi >= high, (k, n, d)
                worst = max(worst, float((b_hi - b_lo) - (high - low)))
    assert worst < 5e-13


def test_affine_mean_boxes_agree_with_the_interval_evaluation(monkeypatch):
    """The closed form and the interval evaluation of the same affine plant give boxes within
    5·10⁻¹⁴ of each other (the closed form's rounding term is a few ulps wide)."""
    from ssr_torch.imdp import bounds

    system = _affine_system(2)
    grid = Grid([-2.0, -2.0, -1.0], [2.0, 2.0, 1.0], (9, 8, 7))
    u = torch.as_tensor(input_levels(system.input_lo, system.input_hi, 2), dtype=torch.float64)
    lo, hi = bounds.mean_boxes(system, grid, u)
    monkeypatch.setattr(bounds, "_is_affine", lambda s: False)
    lo0, hi0 = bounds.mean_boxes(system, grid, u)
    assert float((lo - lo0).abs().max()) < 5e-14 and float((hi - hi0).abs().max()) < 5e-14
    assert not torch.equal(lo, lo0)  # the two paths were both taken


def test_affine_mean_boxes_fall_back_where_they_overflow_and_check_the_inputs():
    """Where a magnitude sum of the closed form overflows (Θ near the float64 maximum, seen
    through a tiny E: an independent review's case), the interval evaluation takes the plant
    instead of a refusal; inputs of the wrong shape are refused by name."""
    from ssr_torch import GaussianNoise, LinearParametricSystem, ParameterSet
    from ssr_torch.imdp.bounds import mean_boxes

    system = LinearParametricSystem(
        A=[[0.5]], B=[[1.0]], noise=GaussianNoise(np.eye(1)), E=[[1e-300]],
        theta_set=ParameterSet.box([1e308], [1.5e308]), theta0=[1.2e308],
        input_lo=[0.0], input_hi=[0.0])
    grid = Grid([-1.0], [1.0], (3,))
    lo, hi = mean_boxes(system, grid, torch.zeros(1, 1, dtype=torch.float64))
    assert torch.isfinite(lo).all() and torch.isfinite(hi).all()
    assert float(lo.min()) <= 1e8 - 0.5 and float(hi.max()) >= 1.5e8 + 0.5
    with pytest.raises(InputError, match="inputs"):
        mean_boxes(system, grid, torch.zeros(1, 2, dtype=torch.float64))
    with pytest.raises(InputError, match="inputs"):
        mean_boxes(system, grid, torch.zeros(3, dtype=torch.float64))
    with pytest.raises(InputError, match="grid.cells"):
        mean_boxes(system, Grid([-1.0, -1.0], [1.0, 1.0], (3, 3)),
                   torch.zeros(1, 1, dtype=torch.float64))


def test_lattice_rows_group_the_boxes_as_the_uniques_do(monkeypatch):
    """:func:`~ssr_torch.imdp.bounds._lattice_rows` gives every lattice box its axis-row by
    integer codes: the same groups (boxes of one lattice box, one of them an ulp off), hulls
    and (m̲, m̄) order as a dictionary of the exact lattice indices, and on real kernels
    (the integrator chain, BAS, Van der Pol on their lattices) the same kernel, bit for bit,
    as the sorting uniques; a code range beyond the cap falls back to those."""
    from ssr_torch.imdp import bounds

    rng = np.random.default_rng(3)
    base, step = -1.7, 0.013
    k = rng.integers(-40, 400, size=5000)
    w = rng.integers(0, 9, size=5000)
    lo = torch.as_tensor(base + k * step)
    hi = torch.as_tensor(base + (k + w) * step)
    off = torch.as_tensor(rng.random(5000) < 0.1)
    lo = torch.where(off, torch.nextafter(lo, torch.tensor(-np.inf, dtype=torch.float64)), lo)
    inv, m_lo, m_hi = bounds._lattice_rows(lo, hi, base, step)
    groups = {}
    for i, key in enumerate(zip(k.tolist(), (k + w).tolist())):
        groups.setdefault(key, []).append(i)
    assert m_lo.shape[0] == len(groups)
    for j, (key, members) in enumerate(sorted(groups.items())):
        assert set(torch.nonzero(inv == j).flatten().tolist()) == set(members)
        assert float(m_lo[j]) == float(lo[members].min())
        assert float(m_hi[j]) == float(hi[members].max())
    assert bounds._lattice_rows(torch.tensor([0.0, 1e6]), torch.tensor([0.0, 1e6]), 0.0,
                                1e-3) is None  # 10⁹ codes for two boxes
    # positions beyond 2⁵² steps (an independent review: int64 codes wrapped, a crash)
    assert bounds._lattice_rows(torch.tensor([-1e7, 0.0]), torch.tensor([0.5, 0.5]), -1.0,
                                5e-13) is None
    from ssr_torch import GaussianNoise, LinearParametricSystem, ParameterSet
    far = LinearParametricSystem(A=[[0.5]], B=[[1.0]], noise=GaussianNoise(np.eye(1)),
                                 E=[[1.0]], theta_set=ParameterSet.box([-1e7], [0.0]),
                                 theta0=[0.0], input_lo=[0.0], input_hi=[0.0])
    line = Grid([-1.0], [1.0], (4,))
    assert imdp_bounds(far, line, np.zeros((1, 1)), mean_quantum=1e-12).lower[0].shape[0] == 4
    for make, quantum in ((chain3_case, 0.01), (lambda: vanderpol_case(30), 0.5)):
        system, grid, _, _, ipa = make()
        u = input_levels(system.input_lo, system.input_hi, ipa)
        k1 = imdp_bounds(system, grid, u, mean_quantum=quantum)
        with monkeypatch.context() as m:
            m.setattr(bounds, "_lattice_rows", lambda *a: None)
            k0 = imdp_bounds(system, grid, u, mean_quantum=quantum)
        for a, b in zip(k1.rows + k1.starts + k1.lower + k1.upper,
                        k0.rows + k0.starts + k0.lower + k0.upper):
            assert torch.equal(a, b)
        assert torch.equal(k1.out_lower, k0.out_lower) and torch.equal(k1.out_upper, k0.out_upper)
