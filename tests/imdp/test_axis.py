"""The exact per-axis backup (:meth:`~ssr_torch.imdp.kernel.IntervalKernel.axis_columns`,
backup ``axis``; DESIGN §10, issue 23) against linear programs, the other backups, sampled true
transitions and closed loops."""

import numpy as np
import pytest
import torch
from scipy.optimize import linprog

from ssr_torch.grid import input_levels
from ssr_torch.imdp import imdp_bounds, synthesize_imdp
from ssr_torch.imdp.plan import contraction_plan

from imdp_cases import (bas_like_case, chain3_case, coupled3_case, linear_case,
                        sampled_probabilities)


def kernel_of(case, quantum=0.0):
    system, grid, *_, ipa = case
    return imdp_bounds(system, grid, input_levels(system.input_lo, system.input_hi, ipa),
                       mean_quantum=quantum)


def nested_lp(kernel, values, r, order):
    """The nested minimum of row r (axes contracted in ``order``, innermost first), every
    1-D step a linear program min p·x over {P̲ ≤ p ≤ P̄ on the window, 0 ≤ p_out ≤ ō,
    Σ p = 1} (scipy's HiGHS), values [N] → a number. Independent of O-maximisation."""
    V = values.reshape(kernel.grid.cells).numpy()
    axes = list(range(kernel.grid.dim))
    for k in order:
        a = int(kernel.rows[k][r])
        s0 = int(kernel.starts[k][a])
        lo = kernel.lower[k][a].numpy()
        hi = kernel.upper[k][a].numpy()
        ou = float(kernel.axis_outside(k)[a])
        W = lo.shape[0]
        X = np.moveaxis(V, axes.index(k), -1)[..., s0:s0 + W]
        out = np.empty(X.shape[:-1])
        for idx in np.ndindex(*X.shape[:-1]):
            c = np.r_[X[idx], 0.0]
            res = linprog(c, A_eq=np.ones((1, W + 1)), b_eq=[1.0],
                          bounds=list(zip(lo, hi)) + [(0.0, ou)], method="highs")
            assert res.status == 0, res.message
            out[idx] = res.fun
        V = out
        axes.remove(k)
    return float(V)


CASES = [("lin6", linear_case(6), 0.0),
         pytest.param("chain3", chain3_case(4), 0.0, marks=pytest.mark.slow),
         ("coupled3", coupled3_case(3), 0.0),
         pytest.param("bas4", bas_like_case(), 0.0, marks=pytest.mark.slow),
         ("lin8-quantised", linear_case(8), 0.5)]


@pytest.mark.parametrize("small", [0, 64], ids=["sorted", "pairwise"])
@pytest.mark.parametrize("name, case, quantum", CASES,
                         ids=["lin6", "chain3", "coupled3", "bas4", "lin8-quantised"])
def test_axis_columns_equal_nested_linear_programs(name, case, quantum, small, monkeypatch):
    """Both 1-D O-maximisations (a sort of each window; pairwise comparisons for short ones)
    against linear programs."""
    import ssr_torch.imdp.kernel as kmod

    monkeypatch.setattr(kmod, "SMALL_WINDOW", small)
    k = kernel_of(case, quantum)
    g = torch.Generator().manual_seed(1)
    values = torch.rand(k.n_cells, 2, dtype=torch.float64, generator=g)
    plan = k.axis_plan()
    assert plan.box is None and len(plan.steps) == k.grid.dim
    order = [st.axis for st in plan.steps]
    out = k.axis_columns(values)
    rows = torch.randperm(k.n_inputs * k.n_cells, generator=g)[:12]
    for r in rows.tolist():
        for col in range(2):
            ref = nested_lp(k, values[:, col], r, order)
            assert abs(float(out[plan.ids[r], col]) - ref) <= 1e-9, (name, r, col)


@pytest.mark.parametrize("small", [0, 64], ids=["sorted", "pairwise"])
def test_the_linear_program_check_catches_a_wrong_pour(small, monkeypatch):
    """The same comparison fails for an O-maximisation that pours the free mass in the wrong
    order (descending values: nature maximising)."""
    import ssr_torch.imdp.kernel as kmod
    from ssr_torch.imdp.omax import o_maximise, o_maximise_small

    monkeypatch.setattr(kmod, "SMALL_WINDOW", small)
    k = kernel_of(linear_case(6))
    g = torch.Generator().manual_seed(1)
    values = torch.rand(k.n_cells, 1, dtype=torch.float64, generator=g)
    good = k.axis_columns(values)
    monkeypatch.setattr(kmod, "o_maximise", lambda x, lo, hi, olo, ohi:
                        -o_maximise(-x, lo, hi, olo, ohi))
    monkeypatch.setattr(kmod, "o_maximise_small", lambda x, lo, hi, ohi:
                        -o_maximise_small(-x, lo, hi, ohi))
    bad = k.axis_columns(values)
    order = [st.axis for st in k.axis_plan().steps]
    diffs = [abs(float(bad[k.axis_plan().ids[r], 0]) - nested_lp(k, values[:, 0], r, order))
             for r in range(0, k.n_inputs * k.n_cells, 37)]
    assert max(diffs) > 1e-3
    assert float((bad - good).abs().max()) > 1e-3


@pytest.mark.parametrize("case", [linear_case(20), chain3_case(6)], ids=["lin20", "chain3"])
def test_axis_between_the_level_bounds_and_the_truth(case):
    """axis ≥ product with K = 2 and K = 16 (their steps are lower bounds of the same exact
    1-D minima), and ≤ Σ_j P(j) v_j for sampled true transition probabilities."""
    system, grid, *_ = case
    k = kernel_of(case)
    g = torch.Generator().manual_seed(2)
    values = torch.rand(k.n_cells, 3, dtype=torch.float64, generator=g)
    axis = k.axis_columns(values)[k.axis_plan().ids]  # [U·N, 3]
    for K in (2, 16):
        prod = k.robust_columns(values, levels=K)[k.tuple_ids]
        assert (axis >= prod - 1e-12).all(), K
    assert float((axis - k.robust_columns(values, levels=2)[k.tuple_ids]).max()) > 1e-3
    rng = np.random.default_rng(0)
    rows = rng.choice(k.n_inputs * k.n_cells, size=20, replace=False)
    idx, _, _ = k.row_successors(torch.as_tensor(rows))
    for i, (P, _) in enumerate(sampled_probabilities(system, grid, k, rows, 30, rng)):
        truth = P @ values[idx[i]].numpy()  # [samples, 3]
        assert (truth >= axis[rows[i]].numpy() - 1e-12).all()


def test_axis_order_is_a_choice_both_sound():
    """Another axis order is another sound nested bound (checked against the LPs too)."""
    k = kernel_of(linear_case(6))
    g = torch.Generator().manual_seed(3)
    values = torch.rand(k.n_cells, 1, dtype=torch.float64, generator=g)
    for order in ((0, 1), (1, 0)):
        k._cache[("axis_plan",)] = contraction_plan(k, 2, order=order)
        out = k.axis_columns(values)
        for r in range(0, k.n_inputs * k.n_cells, 41):
            ref = nested_lp(k, values[:, 0], r, order)
            assert abs(float(out[k.axis_plan().ids[r], 0]) - ref) <= 1e-9
    with pytest.raises(ValueError, match="distinct axes"):
        contraction_plan(k, 2, order=(0, 0))


@pytest.mark.slow
def test_axis_iteration_dominates_the_others():
    """The certificate of the axis backup is at least those of sort and product (up to the
    iterations' tolerance) on the linear case (16²: means 0.158, 0.064, 0.086). Its
    specification is cyclic, so ``auto`` keeps the cheaper sort or product there."""
    system, grid, f, regions, ipa = linear_case(16)
    kw = dict(inputs_per_axis=ipa, tol=1e-6, progress=False)
    maps = {b: synthesize_imdp(system, grid, f, regions, backup=b, **kw)
            for b in ("axis", "sort", "product", "auto")}
    assert maps["auto"].backup in ("sort", "product")
    S = {b: r.solution.satisfaction[0] for b, r in maps.items()}
    for b in ("sort", "product"):
        assert (S["axis"] >= S[b] - 1e-6).all(), b
    assert float(S["axis"].mean()) > float(S["product"].mean()) + 0.05


def test_auto_takes_axis_on_bounded_specifications():
    """``G[<=3] safe`` (an acyclic DFA: 4 backups) gets the axis backup from ``auto``, and its
    bound is at least sort's and product's in every cell."""
    system, grid, f, regions, ipa = bas_like_case()
    kw = dict(inputs_per_axis=ipa, tol=1e-9, progress=False)
    maps = {b: synthesize_imdp(system, grid, f, regions, backup=b, **kw)
            for b in ("auto", "sort", "product")}
    assert maps["auto"].backup == "axis" and maps["auto"].solution.iterations == 4
    for b in ("sort", "product"):
        assert (maps["auto"].solution.satisfaction >= maps[b].solution.satisfaction
                - 1e-9).all(), b


@pytest.mark.parametrize("case", [linear_case(6), coupled3_case(3)], ids=["lin6", "coupled3"])
def test_one_axis_order_is_the_cheapest_and_a_sound_nested_bound(case):
    """``axis_orders=1``: one plan, the order of fewest window values (no costlier than either
    of the two orders' plans), equal to the nested linear programs of its order, at most the
    two orders' bound, and at most Σ_j P(j) v_j for sampled true transitions; the LPs of
    another order are a check that fails on it."""
    system, grid, *_ = case
    both = kernel_of(case)
    one = kernel_of(case)
    one.axis_orders = 1
    (plan,) = one.axis_plans()
    assert len(both.axis_plans()) == 2
    assert all(one.axis_cost(plan) <= both.axis_cost(p) for p in both.axis_plans())
    g = torch.Generator().manual_seed(4)
    values = torch.rand(one.n_cells, 1, dtype=torch.float64, generator=g)
    out = one.axis_columns(values, plan=plan)[plan.ids, 0]
    two = torch.stack([both.axis_columns(values, plan=p)[p.ids, 0]
                       for p in both.axis_plans()]).max(dim=0).values
    assert (out <= two + 1e-12).all()
    order = [st.axis for st in plan.steps]
    other = [st.axis for st in next(p for p in both.axis_plans()
                                    if [st.axis for st in p.steps] != order).steps]
    wrong = []
    for r in range(0, one.n_inputs * one.n_cells, 29):
        assert abs(float(out[r]) - nested_lp(one, values[:, 0], r, order)) <= 1e-9, r
        wrong.append(abs(float(out[r]) - nested_lp(one, values[:, 0], r, other)))
    assert max(wrong) > 1e-6
    rng = np.random.default_rng(1)
    rows = rng.choice(one.n_inputs * one.n_cells, size=15, replace=False)
    idx, _, _ = one.row_successors(torch.as_tensor(rows))
    for i, (P, _) in enumerate(sampled_probabilities(system, grid, one, rows, 30, rng)):
        assert (P @ values[idx[i], 0].numpy() >= float(out[rows[i]]) - 1e-12).all()


def test_one_axis_order_through_the_synthesis_and_its_options():
    """``axis_orders=1`` reaches the kernel of :func:`synthesize_imdp` (and its policy
    kernels), its certificate lies below the two orders' in every cell (both sound nested
    bounds), and ``certificate.axis_orders`` other than 1 or 2 is refused by field."""
    from ssr_torch.errors import InputError
    from ssr_torch.options import ImdpOptions

    system, grid, f, regions, ipa = bas_like_case()
    kw = dict(inputs_per_axis=ipa, tol=1e-9, progress=False, backup="axis")
    r1 = synthesize_imdp(system, grid, f, regions, axis_orders=1, **kw)
    r2 = synthesize_imdp(system, grid, f, regions, **kw)
    assert r1.kernel.axis_orders == 1 and len(r1.kernel.axis_plans()) == 1
    pol = r1.solution.policy[0, 0].clamp(min=0)
    assert len(r1.kernel.for_policy(pol).axis_plans()) == 1
    S1, S2 = r1.solution.satisfaction[0], r2.solution.satisfaction[0]
    assert (S1 <= S2 + 1e-12).all() and float(S1.max()) > 0.5
    for bad in (0, 3, True, 1.5):
        with pytest.raises(InputError, match="certificate.axis_orders"):
            ImdpOptions(axis_orders=bad)
