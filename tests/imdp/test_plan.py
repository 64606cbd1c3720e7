"""The contraction plans of the interval kernel (:mod:`ssr_torch.imdp.plan`): every split gives
the explicit rows' sums."""

import pytest
import torch

from ssr_torch.grid import input_levels
from ssr_torch.imdp import imdp_bounds

from imdp_cases import (bas_like_case, chain3_case, coupled3_case, leaves, linear_case,
                        vanderpol_case)


def explicit_contraction(kernel, values, which):
    """Σ_j P(j | r) values[l, j] row by row from the explicit successor lists."""
    idx, lo, hi = kernel.row_successors(torch.arange(kernel.n_inputs * kernel.n_cells))
    P = lo if which == "lower" else hi
    return (values[:, idx] * P[None]).sum(dim=-1)


@pytest.mark.parametrize("make, quantum", [(chain3_case, 0), (coupled3_case, 0), (bas_like_case, 0),
                                           (lambda: linear_case(12), 0),
                                           pytest.param(lambda: vanderpol_case(40), 1.0,
                                                        marks=pytest.mark.slow)],
                         ids=["chain3", "coupled3", "bas4", "lin12", "vdp40-quantised"])
def test_contraction_plans_match_explicit_rows(make, quantum):
    """Every split of the contraction (t axis steps, then the window-box gather of the axes
    left) gives Σ_j P̲_j v_j and Σ_j P̄_j v_j of the explicit rows (the quantised Van der Pol
    kernel: a last step that is one GEMM over all pairs, few of them used)."""
    system, grid, _, _, ipa = make()
    k = imdp_bounds(system, grid, input_levels(system.input_lo, system.input_hi, ipa),
                    mean_quantum=quantum)
    if quantum:  # the last step: a GEMM that computes > 8× the outputs it keeps
        first, last = k.plan(split=grid.dim).steps
        pairs = k.lower[last.axis].shape[0] * first.heads.shape[0]
        assert last.gemm and isinstance(last.pairs, torch.Tensor) and 8 * last.heads.shape[0] < pairs
    v = torch.rand(5, grid.n_cells, generator=torch.Generator().manual_seed(0),
                   dtype=torch.float64)
    want = {w: explicit_contraction(k, v, w) for w in ("lower", "upper")}
    chosen = k.plan()
    for t in range(grid.dim + 1):
        k._plan = k.plan(split=t)
        assert len(k._plan.steps) == t
        for w in ("lower", "upper"):
            got = k.contract(v, w, budget=2 * k._plan.bytes_per_column)  # column blocks
            assert torch.allclose(got, want[w], rtol=1e-12, atol=1e-14), (t, w)
    k._plan = chosen
    # the check is not vacuous: the upper factors do not give the lower sums
    assert (k.contract(v, "upper") - want["lower"]).abs().max() > 1e-3


@pytest.mark.parametrize("make", [bas_like_case, chain3_case, lambda: linear_case(12)],
                         ids=["bas4", "chain3", "lin12"])
def test_a_plan_without_gemm_counts_no_gemm_output(make):
    """The axis backup's plans (``gemm=False``) have no GEMM step, and their bytes per value
    vector are those of the gathered steps alone, recounted here from the distinct tuples of
    axis-rows (P·n_k·G·2 + P·G' per step; the GEMM plan of the same kernel holds more)."""
    import math

    from ssr_torch.imdp.plan import STEP_BLOCK, contraction_plan

    system, grid, _, _, ipa = make()
    k = imdp_bounds(system, grid, input_levels(system.input_lo, system.input_hi, ipa))
    p = contraction_plan(k, grid.dim, gemm=False)
    assert p.box is None and not any(st.gemm for st in p.steps)
    cells, rem, done, mem = list(grid.cells), list(range(grid.dim)), [], k.n_cells
    for st in p.steps:
        before = (torch.unique(torch.stack([k.rows[a] for a in done], 1), dim=0).shape[0]
                  if done else 1)
        done.append(st.axis)
        after = torch.unique(torch.stack([k.rows[a] for a in done], 1), dim=0).shape[0]
        P = math.prod(cells[a] for a in rem if a != st.axis)
        mem = max(mem, P * cells[st.axis] * before * 2 + P * after)
        rem.remove(st.axis)
    assert p.bytes_per_column == 8 * (mem + STEP_BLOCK // 64)
    with_gemm = contraction_plan(k, grid.dim, order=[st.axis for st in p.steps])
    if any(st.gemm for st in with_gemm.steps):
        assert with_gemm.bytes_per_column > p.bytes_per_column


@pytest.mark.parametrize("make", [bas_like_case, chain3_case, coupled3_case],
                         ids=["bas4", "chain3", "coupled3"])
def test_subset_counts_are_the_distinct_tuples(make):
    """The plan's distinct tuples of axis-rows per subset of axes (computed depth-first, each
    subset from its prefix) against a unique over the stacked rows of that subset."""
    from ssr_torch.imdp.plan import _subset_counts

    system, grid, _, _, ipa = make()
    k = imdp_bounds(system, grid, input_levels(system.input_lo, system.input_hi, ipa))
    count, final_ids = _subset_counts(k)
    every = torch.stack(k.rows, 1)
    want_ids = torch.unique(every, dim=0, return_inverse=True)[1]
    # the same partition of the rows (numbered in another order)
    pairs = torch.unique(torch.stack([final_ids, want_ids], 1), dim=0)
    assert pairs.shape[0] == int(final_ids.max()) + 1 == int(want_ids.max()) + 1
    assert sorted(count) == list(range(1 << grid.dim))
    for mask in range(1, 1 << grid.dim):
        axes = [a for a in range(grid.dim) if mask >> a & 1]
        if len(axes) == 1:
            assert count[mask] == k.lower[axes[0]].shape[0]
        else:
            want = torch.unique(torch.stack([k.rows[a] for a in axes], 1), dim=0).shape[0]
            assert count[mask] == want, axes


@pytest.mark.parametrize("n, size", [(0, 4), (1, 1), (7, 3), (2000, 64), (2000, 1 << 21),
                                     (5000, 5000), (3, (1 << 20) + 50)])
def test_unique_codes_is_torch_unique(n, size):
    """unique_codes gives torch.unique's sorted values and inverse (same dtypes), on the table
    where the codes' range is small and by the sort where it is not, int64 and int32 codes."""
    from ssr_torch.imdp.plan import unique_codes

    g = torch.Generator().manual_seed(n + size)
    for dtype in (torch.int64, torch.int32):
        code = torch.randint(0, size, (n,), generator=g).to(dtype)
        want, got = torch.unique(code, return_inverse=True), unique_codes(code, size)
        for w, v in zip(want, got):
            assert w.dtype == v.dtype and torch.equal(w, v), (n, size, dtype)


@pytest.mark.parametrize("make, quantum", [(chain3_case, 0), (coupled3_case, 0),
                                           (bas_like_case, 0), (lambda: vanderpol_case(12), 1.0)],
                         ids=["chain3", "coupled3", "bas4", "vdp12-quantised"])
def test_plans_are_the_same_by_table_or_sort(monkeypatch, make, quantum):
    """The tuple counts and every plan's tensors are the same whether unique_codes numbers the
    codes by its table or by torch.unique's sort (DENSE_CODES so low that it always sorts)."""
    import ssr_torch.imdp.plan as P

    system, grid, _, _, ipa = make()
    U = input_levels(system.input_lo, system.input_hi, ipa)

    def plans():
        k = imdp_bounds(system, grid, U, mean_quantum=quantum)
        return leaves([P._subset_counts(k), k.plan(), *k.axis_plans()])

    table = plans()
    monkeypatch.setattr(P, "DENSE_CODES", -(1 << 40))
    sort = plans()
    assert len(table) == len(sort) and len(table) > 10
    for a, b in zip(table, sort):
        assert (torch.equal(a, b) and a.dtype == b.dtype) if isinstance(a, torch.Tensor) \
            else a == b
