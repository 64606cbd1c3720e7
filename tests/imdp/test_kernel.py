"""The interval kernel (:mod:`ssr_torch.imdp.kernel`): sliding extremes and the product-set
bound :meth:`~ssr_torch.imdp.kernel.IntervalKernel.robust_columns` against exact and sampled
oracles."""

import numpy as np
import pytest
import torch

from ssr_torch.grid import input_levels
from ssr_torch.imdp import imdp_bounds, o_maximise

from imdp_cases import (bas_like_case, chain3_case, coupled3_case, leaves, linear_case,
                        nested_exact_2d, sampled_probabilities, vanderpol_case)


def test_sliding_extremes_against_unfold():
    from ssr_torch.imdp.kernel import _sliding

    g = torch.Generator().manual_seed(0)
    for n in (1, 2, 3, 7, 16, 31, 150):
        X = torch.randn(2, n, 3, generator=g, dtype=torch.float64)
        for W in range(1, n + 1):
            win = X.unfold(1, W, 1)  # [2, n − W + 1, 3, W]
            assert torch.equal(_sliding(X, W, largest=False), win.amin(dim=-1)), (n, W)
            assert torch.equal(_sliding(X, W, largest=True), win.amax(dim=-1)), (n, W)


@pytest.mark.parametrize("case, quantum", [(linear_case(10), 0), (linear_case(24), 0),
                                           (vanderpol_case(16), 1.0)],
                         ids=["lin10", "lin24", "vdp16-quantised"])
def test_product_backup_below_the_product_minimum(case, quantum):
    """robust_columns ≤ the nested exact minimum over the product set, which is ≥ the joint
    polytope's minimum (every product distribution lies in the joint polytope); more levels
    come close to it."""
    system, grid, *_ , ipa = case
    n = grid.cells[0]
    k = imdp_bounds(system, grid, input_levels(system.input_lo, system.input_hi, ipa),
                    mean_quantum=quantum)
    rows = torch.arange(k.n_inputs * k.n_cells)
    idx, lo, hi = k.row_successors(rows)
    g = torch.Generator().manual_seed(n)
    smooth = torch.rand(grid.cells, generator=g, dtype=torch.float64)
    for v in (torch.rand(k.n_cells, generator=g, dtype=torch.float64),
              (smooth.cumsum(0).cumsum(1) / smooth.sum()).reshape(-1)):  # rough and smooth
        exact = nested_exact_2d(k, v)
        joint = o_maximise(v[idx][None], lo, hi, k.out_lower, k.out_upper)[0]
        assert (exact >= joint - 1e-12).all()
        got = {}
        for K in (2, 3, 5, 9, 17):
            got[K] = k.robust_columns(v[:, None], levels=K)[k.tuple_ids, 0]
            assert (got[K] <= exact + 1e-12).all(), K
        # (one step's levels are nested, but the next step's levels follow its inputs, so
        # more levels raise the bound on the whole, not at every row)
        assert float(got[17].mean()) > float(got[2].mean())
        assert float((exact - got[17]).max()) < 0.05  # 17 levels come close


@pytest.mark.parametrize("case, quantum", [(linear_case(20), 0), (vanderpol_case(16), 0),
                                           (chain3_case(), 0), (coupled3_case(), 0),
                                           (bas_like_case(), 0), (vanderpol_case(30), 1.5)],
                         ids=["lin20", "vdp16", "chain3", "coupled3", "bas4",
                              "vdp30-quantised"])
def test_product_backup_below_sampled_true_expectations(case, quantum):
    """For x in the cell and θ ∈ Θ (random and vertices), the true E[v(x⁺)] (scipy normal
    CDFs, mass off the listed successors worth 0) is never below the product bound, for the
    plan's axis steps and its window-box gather alike (and with quantised mean boxes)."""
    system, grid, *_ , ipa = case
    k = imdp_bounds(system, grid, input_levels(system.input_lo, system.input_hi, ipa),
                    mean_quantum=quantum)
    assert product_violations(system, grid, k) == 0


def test_product_check_catches_inflated_lower_bounds():
    """The check above is not vacuous: lower bounds raised by 30 % claim mass the plant does
    not have, and the bound then exceeds true expectations."""
    system, grid, *_ , ipa = linear_case(20)
    k = imdp_bounds(system, grid, input_levels(system.input_lo, system.input_hi, ipa))
    k.lower = [(f * 1.3).clamp(max=1.0) for f in k.lower]
    k.upper = [torch.maximum(u, l) for u, l in zip(k.upper, k.lower)]
    assert product_violations(system, grid, k) > 0


def product_violations(system, grid, kernel, seed=0, n_rows=30, samples=48):
    rng = np.random.default_rng(seed)
    rows = rng.choice(kernel.n_inputs * kernel.n_cells, size=n_rows, replace=False)
    idx, _, _ = kernel.row_successors(torch.as_tensor(rows))
    bad = 0
    for trial in range(3):
        v = torch.as_tensor(rng.uniform(0, 1, kernel.n_cells))
        if trial == 1:  # a sharp front, where the window extremes differ most
            v = (torch.as_tensor(grid.centres()[:, 0].numpy()) > 0).double()
        for K in (2, 16):
            bound = kernel.robust_columns(v[:, None], levels=K)[kernel.tuple_ids, 0][rows]
            probs = sampled_probabilities(system, grid, kernel, rows, samples, rng)
            for i, (P, _) in enumerate(probs):
                true = P @ v[idx[i]].numpy()  # [samples]
                bad += int((true < float(bound[i]) - 1e-12).sum())
    return bad


@pytest.mark.parametrize("make", [lambda: linear_case(12), chain3_case, coupled3_case,
                                  bas_like_case], ids=["lin12", "chain3", "coupled3", "bas4"])
def test_product_columns_are_independent(make):
    """Several value vectors at once (DFA states), in budget-sized chunks or not, give each
    vector's own bound (steps, GEMMs, box and levels treat columns separately)."""
    system, grid, *_ , ipa = make()
    k = imdp_bounds(system, grid, input_levels(system.input_lo, system.input_hi, ipa))
    g = torch.Generator().manual_seed(3)
    V = torch.rand(k.n_cells, 3, generator=g, dtype=torch.float64)
    V[:, 2] = (V[:, 2] > 0.5).double()
    for K in (2, 5):
        one = torch.cat([k.robust_columns(V[:, j:j + 1].contiguous(), levels=K)
                         for j in range(3)], dim=1)
        together = k.robust_columns(V, levels=K)
        chunked = k.robust_columns(V, levels=K, budget=1)
        assert torch.allclose(together, one, rtol=0, atol=1e-13)
        assert torch.allclose(chunked, one, rtol=0, atol=1e-13)


@pytest.mark.parametrize("gemm", [True, False], ids=["plan", "gathers"])
@pytest.mark.parametrize("make", [lambda: linear_case(12), chain3_case, coupled3_case,
                                  bas_like_case, lambda: vanderpol_case(16)],
                         ids=["lin12", "chain3", "coupled3", "bas4", "vdp16"])
def test_interior_levels_by_the_difference(make, gemm, monkeypatch):
    """From DIFF_LEVELS levels on, each interior level is one contraction with P̲ − P̄ beside
    Σ P̄ x (D(λ) = Σ (P̲ − P̄)(x − λ)⁺ + Σ P̄ x + λ(1 − ō − Σ P̄)) instead of two: the same
    bounds to rounding on GEMM steps (the plans), gather steps and window-box gathers (the
    plans of chain3, coupled3, vdp16); the check catches the identity without its − P̄."""
    import ssr_torch.imdp.kernel as km
    from ssr_torch.imdp.plan import contraction_plan

    system, grid, *_ , ipa = make()
    U = input_levels(system.input_lo, system.input_hi, ipa)
    g = torch.Generator().manual_seed(7)
    V = torch.rand(grid.n_cells, 2, generator=g, dtype=torch.float64)
    V[:, 1] = (V[:, 1] > 0.6).double()

    def bounds(K):
        k = imdp_bounds(system, grid, U)
        if not gemm:
            k._plan = contraction_plan(k, grid.dim, gemm=False)
            assert not any(st.gemm for st in k.plan().steps)
        return k.robust_columns(V, levels=K), k

    for K in (4, 9):
        new, k = bounds(K)
        assert any(key[:2] == ("coef", "diff") for key in k._cache)  # the difference taken
        with monkeypatch.context() as m:
            m.setattr(km, "DIFF_LEVELS", 10**9)
            old, k = bounds(K)
            assert not any(key[:2] == ("coef", "diff") for key in k._cache)
            m.setattr(km, "DIFF_LEVELS", 4)
            table = km.IntervalKernel._table
            m.setattr(km.IntervalKernel, "_table",  # "diff" gives P̲: the − P̄ dropped
                      lambda self, d, upper: table(self, d, False if upper == "diff" else upper))
            wrong, _ = bounds(K)
        assert torch.allclose(new, old, rtol=0, atol=1e-14), K
        assert not torch.allclose(wrong, old, rtol=0, atol=1e-6), K


def test_banded_axis_products_equal_the_dense_ones(monkeypatch):
    """axis_matmul's bands (runs of axis-rows times the columns their windows cover) give the
    dense factor matrix's product to rounding, and so do the product backup's bounds built on
    its stacked bands; a band one column short (the last window cell left out) is caught."""
    import ssr_torch.imdp.bands as km

    system, grid, *_ , ipa = linear_case(60)
    k = imdp_bounds(system, grid, input_levels(system.input_lo, system.input_hi, ipa))
    g = torch.Generator().manual_seed(5)
    X = torch.rand(60, 2000, generator=g, dtype=torch.float64)
    for d in range(2):
        assert torch.equal(k.dense_axis(d, "diff"),
                           k.dense_axis(d, False) - k.dense_axis(d, True))
        for upper in (False, True, None, "diff"):
            dense = k.dense_axis(d, upper) @ X
            assert torch.allclose(k.axis_matmul(d, upper, X), dense, rtol=0, atol=1e-13)
            Xt = X.T.contiguous().T  # the same values in a transposed layout
            assert torch.allclose(k.axis_matmul(d, upper, Xt), dense, rtol=0, atol=1e-13)
        used = [v for key, v in k._cache.items() if key[:3] == ("band_size", d, 2000)]
        assert used and used[0] is not None  # bands were taken, not the dense product
    V = torch.rand(k.n_cells, 16, generator=g, dtype=torch.float64)
    banded = k.robust_columns(V, levels=2)
    # the product step's stacked bands (lower over upper factors, the last run padded)
    assert any(v is not None for key, v in k._cache.items() if key[0] == "band_pairs")
    monkeypatch.setattr(km, "BAND_ROWS", ())
    plain = imdp_bounds(system, grid, input_levels(system.input_lo, system.input_hi, ipa))
    assert torch.allclose(banded, plain.robust_columns(V, levels=2), rtol=0, atol=1e-13)
    # the check can fail: bands that drop each run's last window column
    monkeypatch.setattr(km, "BAND_ROWS", (32,))
    short = imdp_bounds(system, grid, input_levels(system.input_lo, system.input_hi, ipa))
    runs = km.band_runs(short, 0, 32)
    key = next(key for key in short._cache if key[:3] == ("bands", 0, 32))
    short._cache[key] = [(r0, r1, c0, c1 - 1) for r0, r1, c0, c1 in runs]
    assert not torch.allclose(short.axis_matmul(0, None, X), k.dense_axis(0, None) @ X,
                              rtol=0, atol=1e-6)


def test_cache_stamps_survive_a_reused_id():
    """A tensor that replaces a freed one at the same id() (CPython reuses them) is still a new
    tensor to the kernel's caches (an independent review's reproducer: ō set to 1 after a first
    use was bounded with the former ō's coefficients, 1.0 where 0 holds)."""
    from ssr_torch.imdp.bands import tensor_uid

    uids, ids = set(), set()
    for _ in range(20):
        t = torch.ones(3)
        ids.add(id(t))
        uids.add(tensor_uid(t))
        del t
    assert len(uids) == 20 and len(ids) < 20  # ids were reused, the stamps' numbers not
    system, grid, *_ , ipa = linear_case(10)
    k = imdp_bounds(system, grid, input_levels(system.input_lo, system.input_hi, ipa))
    v = torch.ones(k.n_cells, 1, dtype=torch.float64)
    assert float(k.robust_columns(v).max()) > 0.5
    reused = []
    for d in range(grid.dim):
        n, before = k.axis_out_upper[d].shape[0], id(k.axis_out_upper[d])
        k.axis_out_upper[d] = None
        k.axis_out_upper[d] = torch.ones(n, dtype=torch.float64)  # nothing stays in a window
        reused.append(id(k.axis_out_upper[d]) == before)
    assert float(k.robust_columns(v).max()) < 1e-12, reused


def test_product_caches_follow_a_changed_kernel():
    """A kernel changed after its first use (here ō = 1: looser, still valid) is bounded with
    its new factors, not cached ones (reviewer's reproducer: 0.92 against an exact 0.12)."""
    system, grid, *_ , ipa = linear_case(10)
    k = imdp_bounds(system, grid, input_levels(system.input_lo, system.input_hi, ipa))
    v = torch.ones(k.n_cells, 1, dtype=torch.float64)
    before = k.robust_columns(v)
    for o in k.axis_out_upper:
        o.fill_(1.0)  # in place
    after = k.robust_columns(v)
    assert float(before.max()) > 0.5 and float(after.max()) < 1e-12
    k.lower = [f.clone() for f in k.lower]  # replaced tensors
    k.lower[0].mul_(0.0)
    k.axis_out_upper = None  # the fallback 1 − Σ P̲: axis 0 has nothing left
    assert float(k.robust_columns(v).max()) < 1e-12


# --------------------------------------------------------------------------------------------
# A policy's rows (IntervalKernel.for_policy): the fixed policy's H-step value reads N rows
# --------------------------------------------------------------------------------------------

def _policy_cases():
    from imdp_cases import bas_like_case, vanderpol_case
    return [("linear", linear_case(10), 0.0), ("chain3", chain3_case(), 0.0),
            ("coupled3", coupled3_case(), 0.0), ("bas_like", bas_like_case(), 0.0),
            ("vdp_lattice", vanderpol_case(12), 1.0)]


@pytest.mark.parametrize("name, case, quantum", _policy_cases(), ids=lambda v: v
                         if isinstance(v, str) else "")
def test_policy_rows_back_up_as_the_whole_kernel(name, case, quantum):
    """Every backup of ``for_policy(μ)`` equals the whole kernel's backup at μ's rows (a
    gather of the [Qa, U, N] expectations), for random values and a random policy; the
    policy kernel holds N rows, not U·N."""
    from ssr_torch.imdp.backups import (axis_backup, dual_backup, outside_upper_per_tuple,
                                        product_backup, sort_backup)

    system, grid, _, _, ipa = case
    k = imdp_bounds(system, grid, input_levels(system.input_lo, system.input_hi, ipa),
                    mean_quantum=quantum)
    g = torch.Generator().manual_seed(3)
    U, N = k.n_inputs, k.n_cells
    mu = torch.randint(0, U, (N,), generator=g)
    sub = k.for_policy(mu)
    assert sub.n_inputs == 1 and sub.rows[0].shape == (N,)
    Wv = torch.rand(2, N, generator=g, dtype=torch.float64)
    runs = {"sort": lambda kk: sort_backup(kk, Wv, 64),
            "dual": lambda kk: dual_backup(kk, Wv, 4, 2, outside_upper_per_tuple(kk)),
            "product2": lambda kk: product_backup(kk, Wv, 2, 2),
            "product6": lambda kk: product_backup(kk, Wv, 6, 2),
            "axis": lambda kk: axis_backup(kk, Wv, 2)}
    for label, run in runs.items():
        full = run(k).gather(1, mu.expand(2, 1, N))[:, 0]
        mine = run(sub)[:, 0]
        assert torch.allclose(mine, full, atol=1e-13, rtol=0), (name, label)
    # the check can fail: another policy's rows differ
    other = k.for_policy((mu + 1) % U)
    assert not torch.allclose(axis_backup(other, Wv, 2)[:, 0],
                              axis_backup(k, Wv, 2).gather(1, mu.expand(2, 1, N))[:, 0],
                              atol=1e-6, rtol=0)
    # made for one backup: only its plans, the same numbers; no mean boxes kept
    only = k.for_policy(mu, "axis")
    assert only._plan is None and only.mean_lo is None and only.mean_hi is None
    assert torch.allclose(axis_backup(only, Wv, 2)[:, 0], runs["axis"](k).gather(
        1, mu.expand(2, 1, N))[:, 0], atol=1e-13, rtol=0), name
    prod = k.for_policy(mu, "product")
    assert ("axis_plans",) not in prod._cache and prod._plan is not None
    assert torch.allclose(product_backup(prod, Wv, 6, 2)[:, 0], runs["product6"](k).gather(
        1, mu.expand(2, 1, N))[:, 0], atol=1e-13, rtol=0), name
    # one axis order: the policy kernel keeps it, and the parent's first plan as axis_plan
    k.axis_orders, k._cache = 1, {}
    one = k.for_policy(mu)
    assert len(one.axis_plans()) == 1 and one.axis_orders == 1
    assert [st.axis for st in one.axis_plan().steps] == [st.axis for st in k.axis_plan().steps]
    assert torch.allclose(axis_backup(one, Wv, 2)[:, 0],
                          axis_backup(k, Wv, 2).gather(1, mu.expand(2, 1, N))[:, 0],
                          atol=1e-13, rtol=0), name


def _held(k) -> dict:
    """{storage pointer: bytes} of every tensor the kernel holds (factors, plans, caches)."""
    return {t.untyped_storage().data_ptr(): t.untyped_storage().nbytes()
            for t in leaves([k.rows, k.starts, k.lower, k.upper, k.out_lower, k.out_upper,
                             k.mean_lo, k.mean_hi, k.axis_out_upper, k._plan, k._cache])
            if isinstance(t, torch.Tensor)}


def _one_input_case():
    """2-D, 13 × 7 cells, one input, mean boxes on a lattice: the axis order of fewest window
    values is not the ``plan``'s (an independent review's case)."""
    from ssr_torch.grid import Grid
    from ssr_torch.systems import GaussianNoise, LinearParametricSystem, ParameterSet

    A = np.array([[0.899, 0.171], [0.011, 0.681]])
    s = LinearParametricSystem(A, np.ones((2, 1)) * 0.3, GaussianNoise(np.diag([0.276, 0.052])),
                               ParameterSet.box([-0.05] * 2, [0.05] * 2), [0.0] * 2, [-1.0],
                               [1.0])
    return s, Grid([-2, -2], [2, 2], (13, 7)), 1, 0.1


@pytest.mark.parametrize("make", [_one_input_case,
                                  lambda: (*linear_case(10)[:2], 3, 0.0),
                                  lambda: (*linear_case(10)[:2], 1, 0.0),
                                  lambda: (*chain3_case()[:2], 1, 0.0),
                                  lambda: (*bas_like_case()[:2], 1, 0.0)])
@pytest.mark.parametrize("orders", [1, 2])
@pytest.mark.parametrize("backup", ["axis", "sort", "dual", "product"])
def test_policy_kernel_bytes_bound_what_for_policy_allocates(make, orders, backup):
    """``policy_kernel_bytes`` is at least the bytes of the tensors a policy kernel allocates
    (storages it does not share with its kernel), and making one adds nothing to its kernel:
    with one axis order neither makes an ``axis_plan`` (the axis backup does not read it)."""
    from ssr_torch.imdp.backups import policy_kernel_bytes

    system, grid, ipa, quantum = make()
    k = imdp_bounds(system, grid, input_levels(system.input_lo, system.input_hi, ipa),
                    mean_quantum=quantum)
    k.axis_orders = orders
    estimate = policy_kernel_bytes(k, backup)  # makes the kernel's plans the backup reads
    before = _held(k)
    mu = torch.randint(0, k.n_inputs, (k.n_cells,), generator=torch.Generator().manual_seed(1))
    sub = k.for_policy(mu, backup)
    assert _held(k) == before  # nothing new in the kernel
    mine = sum(b for p, b in _held(sub).items() if p not in before)
    assert 0 < mine <= estimate, (mine, estimate)
    if backup == "axis" and orders == 1:
        assert ("axis_plan",) not in k._cache and ("axis_plan",) not in sub._cache


def test_policy_rows_refuse_a_wrong_policy():
    system, grid, _, _, ipa = linear_case(10)
    k = imdp_bounds(system, grid, input_levels(system.input_lo, system.input_hi, ipa))
    with pytest.raises(ValueError, match="indices"):
        k.for_policy(torch.full((k.n_cells,), k.n_inputs))
    with pytest.raises(ValueError, match="indices"):
        k.for_policy(torch.zeros(k.n_cells - 1, dtype=torch.long))
