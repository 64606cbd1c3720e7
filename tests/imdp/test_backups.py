"""The robust backups and their memory plan (:mod:`ssr_torch.imdp.backups`): O-maximisation
against an LP and vertex enumeration, the dual levels, a backup iteration against an LP per row."""

import os
import subprocess
import sys

import numpy as np
import pytest
import torch
from scipy.optimize import linprog

from ssr_torch.grid import input_levels
from ssr_torch.errors import InputError
from ssr_torch.imdp import (imdp_bounds, imdp_successors, imdp_value_iteration, o_maximise,
                            plan_backup, synthesize_imdp)
from ssr_torch.spec import spec_dfa

from imdp_cases import bas_like_case, chain3_case, coupled3_case, linear_case


def lp_minimum(v, lo, hi, olo, ohi):
    c = np.concatenate([v, [0.0]])
    res = linprog(c, A_eq=np.ones((1, len(c))), b_eq=[1.0],
                  bounds=list(zip(np.r_[lo, olo], np.r_[hi, ohi])), method="highs")
    assert res.status == 0
    return res.fun


def test_o_maximise_against_lp():
    rng = np.random.default_rng(1)
    for _ in range(200):
        S = int(rng.integers(1, 9))
        p = rng.dirichlet(np.ones(S + 1))  # a feasible point: bounds around it
        lo = np.clip(p[:-1] - rng.uniform(0, 0.3, S), 0, 1)
        hi = np.clip(p[:-1] + rng.uniform(0, 0.3, S), 0, 1)
        olo, ohi = max(0.0, p[-1] - rng.uniform(0, 0.2)), min(1.0, p[-1] + rng.uniform(0, 0.2))
        v = rng.uniform(0, 1, S)
        v[rng.uniform(size=S) < 0.2] = 0.0  # ties with the outside state
        got = o_maximise(torch.tensor(v)[None, None], torch.tensor(lo)[None],
                         torch.tensor(hi)[None], torch.tensor([olo]), torch.tensor([ohi]))
        assert abs(float(got) - lp_minimum(v, lo, hi, olo, ohi)) < 1e-9


def test_o_maximise_against_vertex_enumeration():
    """Brute force: the minimum of a linear function over {P̲ ≤ p ≤ P̄, Σp = 1} is at a vertex,
    where all but one coordinate sit at a bound."""
    import itertools

    rng = np.random.default_rng(2)
    for _ in range(50):
        S = 4
        p = rng.dirichlet(np.ones(S + 1))
        lo = np.clip(p - rng.uniform(0, 0.4, S + 1), 0, 1)
        hi = np.clip(p + rng.uniform(0, 0.4, S + 1), 0, 1)
        v = np.r_[rng.uniform(0, 1, S), 0.0]  # the last one is the outside state
        best = np.inf
        for free in range(S + 1):
            others = [i for i in range(S + 1) if i != free]
            for pick in itertools.product((0, 1), repeat=S):
                q = np.empty(S + 1)
                q[others] = np.where(np.array(pick) == 0, lo[others], hi[others])
                q[free] = 1.0 - q[others].sum()
                if lo[free] - 1e-12 <= q[free] <= hi[free] + 1e-12:
                    best = min(best, float(q @ v))
        got = o_maximise(torch.tensor(v[:S])[None, None], torch.tensor(lo[:S])[None],
                         torch.tensor(hi[:S])[None], torch.tensor(lo[S:]), torch.tensor(hi[S:]))
        assert abs(float(got) - best) < 1e-9


@pytest.mark.slow
def test_dual_levels_below_exact_and_tight_with_many_levels():
    system, grid, f, regions, ipa = linear_case(20)
    exact = synthesize_imdp(system, grid, f, regions, inputs_per_axis=ipa, backup="sort",
                            tol=0, max_iter=15).satisfaction_map
    few = synthesize_imdp(system, grid, f, regions, inputs_per_axis=ipa, backup="dual",
                          levels=4, tol=0, max_iter=15).satisfaction_map
    many = synthesize_imdp(system, grid, f, regions, inputs_per_axis=ipa, backup="dual",
                           levels=4000, tol=0, max_iter=15).satisfaction_map
    assert (few <= exact + 1e-12).all() and (many <= exact + 1e-12).all()
    assert (exact - few).max() > 1e-3  # few levels do lose something
    assert (exact - many).max() < 1e-3


def lp_backup_iteration(kernel, succ, dfa, sweeps):
    """Robust value iteration with an LP (scipy) per row and DFA state: independent of
    o_maximise and of the contraction plans."""
    acc = np.asarray(dfa.accepting)
    active = [q for q in range(dfa.n_states) if not acc[q] and q != dfa.sink]
    U, N = kernel.n_inputs, kernel.n_cells
    idx, lo, hi = (t.numpy() for t in kernel.row_successors(torch.arange(U * N)))
    olo, ohi = kernel.out_lower.numpy(), kernel.out_upper.numpy()
    s = succ.numpy()
    V = np.zeros((dfa.n_states, N))
    V[acc] = 1.0
    for _ in range(sweeps):
        # W(q, j) = min over q' ∈ τ̄(q, j) of max(1_F(q'), V(q', j))
        Wv = {q: np.min(np.where(s[q], np.maximum(acc[:, None], V), np.inf), axis=0)
              for q in active}
        new = V.copy()
        for q in active:
            # all-zero rows have minimum 0 (values ≥ 0); every other row is an LP
            E = np.array([lp_minimum(Wv[q][idx[r]], lo[r], hi[r], olo[r], ohi[r])
                          if Wv[q][idx[r]].any() else 0.0 for r in range(U * N)]).reshape(U, N)
            new[q] = np.clip(E.max(axis=0) - kernel.rounding_margin, 0.0, 1.0)
        V = new
    return V


@pytest.mark.parametrize("make, sweeps", [(lambda: chain3_case(5, cov=0.04), 1),
                                          (lambda: coupled3_case(4), 2)],
                         ids=["chain3", "coupled3"])
def test_3d_backups_against_lp_iteration(make, sweeps):
    """n = 3: the sort iteration equals an LP-per-row iteration (brute force; whole sweeps,
    like it); the dual one stays below it and is close with many levels."""
    system, grid, _, regions, ipa = make()
    dfa = spec_dfa("G[<=2] safe", regions)
    active = [q for q in range(dfa.n_states) if not dfa.accepting[q] and q != dfa.sink]
    U = input_levels(system.input_lo, system.input_hi, ipa)
    k = imdp_bounds(system, grid, U)
    succ = imdp_successors(system, grid, regions, dfa)
    acc = torch.tensor(dfa.accepting)
    want = lp_backup_iteration(k, succ, dfa, sweeps)
    sort = imdp_value_iteration(k, succ, acc, initial=dfa.initial, sink=dfa.sink, tol=0,
                                max_iter=sweeps, backup="sort", order="sweeps").value[0].numpy()
    assert want[active].max() > 0.1  # not trivial
    assert np.abs(sort - want).max() < 1e-6  # HiGHS' feasibility tolerance is 1e-7
    for K, close in ((4, None), (2000, 2e-3)):
        dual = imdp_value_iteration(k, succ, acc, initial=dfa.initial, sink=dfa.sink, tol=0,
                                    max_iter=sweeps, backup="dual", levels=K,
                                    order="sweeps").value[0].numpy()
        assert (dual <= sort + 1e-12).all()
        if close:
            assert np.abs(dual - sort).max() < close


def test_memory_plan_refuses_before_allocating():
    system, grid, f, regions, ipa = chain3_case(8)
    k = imdp_bounds(system, grid, input_levels(system.input_lo, system.input_hi, ipa))
    # the sizes in the unit that shows them (it said "0.00 GiB are allowed")
    with pytest.raises(InputError, match=r"solver.memory_budget.*MiB.* 9.8 KiB are allowed"):
        plan_backup(k, 2, backup="dual", memory_budget=10_000)
    with pytest.raises(InputError, match="solver.memory_budget"):
        synthesize_imdp(system, grid, f, regions, inputs_per_axis=ipa, backup="sort",
                        memory_budget=10_000)
    p = plan_backup(k, 2, backup="auto", memory_budget=2**30)
    assert p.backup in ("axis", "sort", "product") and p.bytes <= 2**30


def test_iteration_is_refused_before_the_masses(monkeypatch):
    """A run whose bounds fit the budget but whose value iteration does not is refused after
    the kernel's layout and the plan, before a mass is computed (issue 23: the integrator
    chain at 400·400·31 was refused after 92 s of bounds). Linear 20² with 4 000 levels:
    the bounds' estimate is 0.17 GiB, the iteration's at least 0.33."""
    from ssr_torch.imdp import synthesis as syn

    system, grid, f, regions, ipa = linear_case(20)

    def no_masses(*args, **kwargs):
        raise AssertionError("the masses were computed before the refusal")

    monkeypatch.setattr(syn, "imdp_bounds", no_masses)
    with pytest.raises(InputError, match="solver.memory_budget.*IMDP iteration"):
        synthesize_imdp(system, grid, f, regions, inputs_per_axis=ipa, backup="product",
                        levels=4000, memory_budget=250 * 2**20)


def test_the_python_api_names_a_bad_budget_axis_order_or_input_set():
    """``synthesize_imdp`` called from Python (not through the config) refuses by field a
    memory budget that is not a size, an axis order other than 1 or 2 and an empty input
    set (an independent review: a ValueError, silence and a RuntimeError before)."""
    system, grid, f, regions, ipa = linear_case(6)
    with pytest.raises(InputError, match="solver.memory_budget"):
        synthesize_imdp(system, grid, f, regions, inputs_per_axis=ipa, memory_budget="lots")
    for bad in (0, 3, 1.7, True):
        with pytest.raises(InputError, match="certificate.axis_orders"):
            synthesize_imdp(system, grid, f, regions, inputs_per_axis=ipa, axis_orders=bad)
    with pytest.raises(InputError, match="inputs"):
        synthesize_imdp(system, grid, f, regions, inputs=np.zeros((0, 2)))
    assert synthesize_imdp(system, grid, f, regions, inputs_per_axis=ipa,
                           memory_budget="1GiB", max_iter=3).solution is not None


def test_the_plan_made_before_the_masses_is_the_kernels():
    """The plan made on the layout (:func:`~ssr_torch.imdp.bounds.planning_kernel`) is the one
    a kernel with its masses gets: the same backup, bytes, blocks and contraction steps."""
    from ssr_torch.imdp.bounds import adopt_plans, kernel_layout, planning_kernel

    system, grid, f, regions, ipa = chain3_case(8)
    u = input_levels(system.input_lo, system.input_hi, ipa)
    layout = kernel_layout(system, grid, u)
    planned = planning_kernel(layout, grid)
    assert all(t.untyped_storage().nbytes() <= 8 for t in planned.lower + planned.upper)
    fresh = imdp_bounds(system, grid, u)
    for backup in ("auto", "product", "sort", "axis"):
        a = plan_backup(planned, 2, backup=backup, memory_budget=2**30)
        b = plan_backup(fresh, 2, backup=backup, memory_budget=2**30)
        assert (a.backup, a.bytes, a.sort_cells, a.dual_states) == \
            (b.backup, b.bytes, b.sort_cells, b.dual_states)
    kernel = imdp_bounds(system, grid, u, layout=layout)
    adopt_plans(kernel, planned)
    assert kernel.plan() is planned.plan()
    for s1, s2 in zip(kernel.plan().steps, fresh.plan().steps):
        assert s1.axis == s2.axis and torch.equal(s1.heads, s2.heads)
    assert torch.equal(kernel.lower[0], fresh.lower[0])


def test_product_memory_plan_counts_the_levels():
    system, grid, *_ , ipa = linear_case(20)
    k = imdp_bounds(system, grid, input_levels(system.input_lo, system.input_hi, ipa))
    few = plan_backup(k, 1, backup="product", levels=2, memory_budget=2**30)
    many = plan_backup(k, 1, backup="product", levels=16, memory_budget=2**30)
    assert many.bytes > few.bytes and many.seconds_product > few.seconds_product
    with pytest.raises(InputError, match="solver.memory_budget.*product"):
        plan_backup(k, 1, backup="product", memory_budget=10_000)
    with pytest.raises(InputError, match="certificate.backup"):
        plan_backup(k, 1, backup="products")


_PEAK = """
import sys, numpy as np, torch
torch.set_num_threads(1)
from ssr_torch.grid import Grid, input_levels
from ssr_torch.imdp import imdp_bounds, plan_backup
from ssr_torch.imdp.bands import DENSE_CACHE
from ssr_torch.systems import GaussianNoise, LinearParametricSystem, ParameterSet
s = LinearParametricSystem(np.array([[0.9]]), np.array([[0.5]]), GaussianNoise(0.2 * np.eye(1)),
                           ParameterSet.box([-0.05], [0.05]), [0.0], [-1.0], [1.0])
k = imdp_bounds(s, Grid([-3.0], [3.0], (1000,)), input_levels(s.input_lo, s.input_hi, 3))
assert 2 * k.starts[0].shape[0] * 1000 > DENSE_CACHE  # the stacked matrix is not kept
K = int(sys.argv[1])
est = plan_backup(k, 2, backup="product", levels=K).bytes
V = torch.rand(k.n_cells, 2, dtype=torch.float64)
rss = lambda key: next(int(l.split()[1]) * 1024 for l in open("/proc/self/status")
                       if l.startswith(key))
open("/proc/self/clear_refs", "w").write("5")  # the high-water mark from here
base, resident = rss("VmRSS:"), sum(t.numel() * t.element_size() for t in k.lower + k.upper)
for _ in range(2):
    k.robust_columns(V, levels=K)
print(est, resident + rss("VmHWM:") - base)
"""


@pytest.mark.slow
@pytest.mark.skipif(not os.path.exists("/proc/self/clear_refs"), reason="Linux /proc only")
@pytest.mark.parametrize("levels", [2, 16])
def test_product_estimate_bounds_the_peak_beyond_the_dense_cache(levels):
    """The iteration's estimate bounds a product backup's measured peak (the factor tables plus
    the resident-set high-water mark of a fresh process) also where the stacked dense factor
    matrix exceeds DENSE_CACHE and is built for every backup (1-D, 1000 cells, 3000
    axis-rows; an independent review: 3.8× the estimate before it counted that build)."""
    out = subprocess.run([sys.executable, "-c", _PEAK, str(levels)], capture_output=True,
                         text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    est, peak = map(int, out.stdout.split())
    assert peak <= est, (peak / 2**20, est / 2**20)


@pytest.mark.parametrize("make", [chain3_case, bas_like_case, lambda: linear_case(12)],
                         ids=["chain3", "bas4", "lin12"])
def test_auto_beyond_the_axis_cap_takes_the_cheapest(make, monkeypatch):
    """On an acyclic DFA past :data:`AXIS_SECONDS`, ``auto`` keeps the axis backup where the
    model has it cheaper than sort and product (the chain: it is also the tightest), and
    takes the cheaper of those otherwise (BAS-like, linear); within the cap it is axis."""
    import ssr_torch.imdp.backups as B

    system, grid, *_, ipa = make()
    k = imdp_bounds(system, grid, input_levels(system.input_lo, system.input_hi, ipa))
    assert plan_backup(k, 4, backup="auto", acyclic=True).backup == "axis"
    monkeypatch.setattr(B, "AXIS_SECONDS", 0.0)
    p = plan_backup(k, 4, backup="auto", acyclic=True)
    others = min(p.seconds_sort, p.seconds_product)
    want = "axis" if p.seconds_axis <= others else (
        "sort" if p.seconds_sort <= p.seconds_product else "product")
    assert p.backup == want
    assert plan_backup(k, 4, backup="auto", acyclic=False).backup in ("sort", "product")
