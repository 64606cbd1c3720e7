"""The robust value iteration (:mod:`ssr_torch.imdp.iteration`): the product iteration certifies
its policy, refines its levels and hands over when it stalls; values agree with Storm."""

import functools
import importlib.util

import numpy as np
import pytest
import torch

from ssr_torch.imdp import imdp_value_iteration, synthesize_imdp

from imdp_cases import chain3_case, coupled3_case, linear_case, nested_exact_2d, vanderpol_case

requires_storm = pytest.mark.skipif(importlib.util.find_spec("stormpy") is None,
                                    reason="stormpy is not installed")


def exact_policy_backup(kernel, successors, accepting, sink, value, policy):
    """T^μ(V) with the nested exact product minimum (2-D), for checking certificates."""
    from ssr_torch.synthesis import worst_successor

    acc = torch.as_tensor(accepting)
    active = ~acc
    if sink is not None:
        active[sink] = False
    act = torch.nonzero(active).flatten()
    W = worst_successor(successors[act], value)[0]  # [Qa, N]
    U, N = kernel.n_inputs, kernel.n_cells
    out = torch.empty(len(act), N, dtype=value.dtype)
    for i in range(len(act)):
        E = nested_exact_2d(kernel, W[i]).reshape(U, N)
        out[i] = E.gather(0, policy[0, act[i]].clamp(min=0)[None])[0]
    return (out - kernel.product_margin).clamp(0.0, 1.0), act


@pytest.mark.parametrize("n", [12, 30])
def test_product_iteration_certifies_its_policy(n):
    """V ≤ T^μ(V) for the returned policy μ with the exact (nested) product operator — what the
    certificate rests on, although the K-level backup is not monotone — and the bound is
    below the exact fixed point (the sort iteration's on the joint polytope is below it too)."""
    system, grid, f, regions, ipa = linear_case(n)
    r = synthesize_imdp(system, grid, f, regions, inputs_per_axis=ipa, backup="product",
                        tol=1e-7)
    assert r.backup == "product" and r.solution.converged
    T, act = exact_policy_backup(r.kernel, r.successors, r.dfa.accepting, r.dfa.sink,
                                 r.solution.value, r.solution.policy)
    V = r.solution.value[0, act]
    assert (V <= T + 1e-12).all()
    assert float(V.max()) > 0.5  # not vacuous


def test_product_refines_its_levels_where_two_are_loose():
    """On a coarse grid (intervals wide against the noise) K = 2 alone is loose and the
    iteration goes on with ``levels``; refine = 1 keeps K = 2; both are sound (≤ the exact
    product fixed point reached by many exact-level sweeps is not computed here, but the
    refined map is higher)."""
    system, grid, f, regions, ipa = linear_case(20)
    two = synthesize_imdp(system, grid, f, regions, inputs_per_axis=ipa, backup="product",
                          levels=16, tol=1e-7)
    assert two.solution.levels == 16
    k = two.kernel
    only2 = imdp_value_iteration(k, two.successors, torch.tensor(two.dfa.accepting),
                                 initial=two.dfa.initial, sink=two.dfa.sink, tol=1e-7,
                                 backup="product", levels=16, refine=1.0,
                                 initial_successors=two.initial_successors)
    assert only2.levels == 2
    assert (two.satisfaction_map.reshape(-1) >= only2.satisfaction[0].numpy() - 1e-12).all()
    assert float(two.satisfaction_map.mean()) > float(only2.satisfaction[0].mean()) + 1e-3


def test_stall_detection_hands_over():
    """A phase whose residual does not halve within a chunk stalls; one that converges does not."""
    from ssr_torch.imdp.iteration import STALL_CHUNK, _iterate_until_stall

    creep = lambda v: v + 1e-4  # noqa: E731  (constant residual: a stall)
    V, it, conv, intr, stalled = _iterate_until_stall(creep, torch.zeros(3), True, 1e-6, 10_000,
                                                      False, None, [])
    assert stalled and not conv and it == STALL_CHUNK
    halve = lambda v: v + (1.0 - v) * 0.5  # noqa: E731  (geometric: converges)
    V, it, conv, intr, stalled = _iterate_until_stall(halve, torch.zeros(3), True, 1e-6, 10_000,
                                                      False, None, [])
    assert conv and not stalled and it < STALL_CHUNK


@requires_storm
@pytest.mark.parametrize("case", [linear_case(10), vanderpol_case(12), coupled3_case(6)],
                         ids=["lin10", "vdp12", "coupled3"])
def test_agrees_with_storm(tmp_path, case):
    from ssr_torch.storm import export_imdp_drn, storm_imdp_values

    system, grid, f, regions, ipa = case
    r = synthesize_imdp(system, grid, f, regions, inputs_per_axis=ipa, backup="sort",
                        tol=1e-10, max_iter=100_000, lump=True)  # the export needs P̲ > 0
    assert r.solution.converged
    active = export_imdp_drn(tmp_path / "imdp.drn", r.kernel, r.successors, r.dfa.accepting,
                             r.dfa.sink)
    storm = storm_imdp_values(tmp_path / "imdp.drn")
    ours = r.solution.value[0, torch.as_tensor(active)].reshape(-1).numpy()
    assert ours.max() > 0.1  # not trivial
    assert np.abs(storm[: len(ours)] - ours).max() < 1e-6


@requires_storm
def test_storm_export_of_a_kept_kernel_is_a_lower_bound(tmp_path):
    """A kernel with P̲ = 0 < P̄ successors (the solver's default, lump=False) exports with
    those successors folded into fail: Storm's value is the lumped kernel's (sound, below the
    kept one's), never above what the kept kernel certifies."""
    from ssr_torch.storm import export_imdp_drn, storm_imdp_values

    system, grid, _, regions, ipa = chain3_case(6, cov=0.01)  # kept ≫ lumped here
    kw = dict(inputs_per_axis=ipa, backup="sort", tol=1e-10, max_iter=100_000)
    kept = synthesize_imdp(system, grid, "G[<=3] safe", regions, **kw)
    lumped = synthesize_imdp(system, grid, "G[<=3] safe", regions, lump=True, **kw)
    assert not kept.kernel.lumped and any(bool((lo == 0).any()) for lo in kept.kernel.lower)
    active = export_imdp_drn(tmp_path / "kept.drn", kept.kernel, kept.successors,
                             kept.dfa.accepting, kept.dfa.sink)
    storm = storm_imdp_values(tmp_path / "kept.drn")
    v_kept = kept.solution.value[0, torch.as_tensor(active)].reshape(-1).numpy()
    v_lumped = lumped.solution.value[0, torch.as_tensor(active)].reshape(-1).numpy()
    assert v_kept.max() > 0.5 and v_lumped.max() < 0.1  # the two kernels differ
    assert np.abs(storm[: len(v_kept)] - v_lumped).max() < 1e-6
    assert (storm[: len(v_kept)] <= v_kept + 1e-9).all()


@pytest.mark.slow
@requires_storm
def test_storm_catches_a_wrong_kernel(tmp_path):
    """Storm on the IMDP for Θ = [−0.09, 0.09]² disagrees with our iteration for Θ = {0}."""
    from ssr_torch.storm import export_imdp_drn, storm_imdp_values

    system, grid, f, regions, ipa = linear_case(10)
    small, *_ = linear_case(10, radius=0.0)
    r = synthesize_imdp(system, grid, f, regions, inputs_per_axis=ipa, backup="sort", tol=1e-10,
                        lump=True)
    wrong = synthesize_imdp(small, grid, f, regions, inputs_per_axis=ipa, backup="sort", tol=1e-10,
                            lump=True)
    active = export_imdp_drn(tmp_path / "imdp.drn", r.kernel, r.successors, r.dfa.accepting,
                             r.dfa.sink)
    storm = storm_imdp_values(tmp_path / "imdp.drn")
    ours = wrong.solution.value[0, torch.as_tensor(active)].reshape(-1).numpy()
    assert np.abs(storm[: len(ours)] - ours).max() > 1e-3


@pytest.mark.parametrize("backup", ["axis", "sort"])
def test_dfa_order_is_backward_induction(backup):
    """DESIGN §12 on the interval MDP: ``G[<=3] safe`` on a 4-D case is solved by one backup
    per counter state (4), with the values whole sweeps converge to (exactly: both are the
    finite-horizon value)."""
    from imdp_cases import bas_like_case

    system, grid, f, regions, ipa = bas_like_case()
    r = synthesize_imdp(system, grid, f, regions, inputs_per_axis=ipa, backup=backup,
                        tol=1e-12, progress=False)
    Qa = int((~torch.tensor(r.dfa.accepting)).sum()) - (r.dfa.sink is not None)
    assert r.solution.iterations == Qa == 4 and r.solution.converged
    s = imdp_value_iteration(r.kernel, r.successors, torch.tensor(r.dfa.accepting),
                             initial=r.dfa.initial, sink=r.dfa.sink, tol=1e-12, max_iter=100,
                             backup=backup, order="sweeps")
    assert s.iterations == Qa + 1 and s.converged
    assert torch.allclose(s.value, r.solution.value, atol=1e-15, rtol=0)
    # the nested per-axis bound is much the tighter here (4-D: the joint polytope's slack)
    assert float(r.solution.satisfaction.max()) > {"axis": 0.5, "sort": 0.2}[backup]


def test_policy_evaluation_on_a_bounded_spec_takes_the_components():
    """The H-step value of the returned policy (H ≥ the active DFA states, acyclic DFA) by
    components equals the whole-sweeps one and the certificate."""
    from imdp_cases import bas_like_case

    system, grid, f, regions, ipa = bas_like_case()
    r = synthesize_imdp(system, grid, f, regions, inputs_per_axis=ipa, backup="axis",
                        tol=1e-12, progress=False)
    args = (r.kernel, r.successors, torch.tensor(r.dfa.accepting))
    kw = dict(initial=r.dfa.initial, sink=r.dfa.sink, tol=0.0, max_iter=6, backup="axis",
              policy=r.solution.policy)
    a = imdp_value_iteration(*args, **kw)
    b = imdp_value_iteration(*args, order="sweeps", **kw)
    assert a.iterations == 4 and b.iterations == 6
    assert torch.allclose(a.value, b.value, atol=1e-15, rtol=0)
    assert torch.allclose(a.satisfaction, r.solution.satisfaction, atol=1e-15, rtol=0)


# --------------------------------------------------------------------------------------------
# Verified jumps on cyclic parts (solver.extrapolate, :mod:`ssr_torch.extrapolation`)
# --------------------------------------------------------------------------------------------

@requires_storm
@pytest.mark.parametrize("case", [pytest.param(linear_case(10), marks=pytest.mark.slow),
                                  vanderpol_case(12)], ids=["lin10", "vdp12"])
def test_jumps_stay_below_storm(tmp_path, case):
    """With jumps, the sort iteration (the joint polytope, Storm's model) stays ≤ Storm's
    robust value in every state and reaches it; the jumps were taken."""
    from ssr_torch.storm import export_imdp_drn, storm_imdp_values

    system, grid, f, regions, ipa = case
    r = synthesize_imdp(system, grid, f, regions, inputs_per_axis=ipa, backup="sort",
                        tol=1e-10, max_iter=100_000, lump=True, extrapolate=True)
    assert r.solution.jumps["taken"] >= 1
    active = export_imdp_drn(tmp_path / "imdp.drn", r.kernel, r.successors, r.dfa.accepting,
                             r.dfa.sink)
    storm = storm_imdp_values(tmp_path / "imdp.drn")
    ours = r.solution.value[0, torch.as_tensor(active)].reshape(-1).numpy()
    assert ours.max() > 0.1
    assert (ours <= storm[: len(ours)] + 1e-9).all()
    assert np.abs(storm[: len(ours)] - ours).max() < 1e-6


@functools.lru_cache(maxsize=None)
def _linear20_axis(tol: float, extrapolate: bool, order: str):
    system, grid, f, regions, ipa = linear_case(20)
    r = synthesize_imdp(system, grid, f, regions, inputs_per_axis=ipa, backup="axis",
                        tol=tol, extrapolate=extrapolate, max_iter=20_000)
    if order == "sweeps":  # the same kernel through whole sweeps
        r.solution = imdp_value_iteration(r.kernel, r.successors, r.dfa.accepting,
                                          initial=r.dfa.initial, sink=r.dfa.sink, tol=tol,
                                          backup="axis", order="sweeps",
                                          extrapolate=extrapolate, max_iter=20_000)
    return r


@pytest.mark.slow
@pytest.mark.parametrize("order", ["dfa", "sweeps"])
def test_jumps_cut_sweeps_and_stay_below_the_fixed_point(order):
    """Linear 20², axis backup (about 2 350 sweeps to tol 1e-7 without jumps): with jumps far
    fewer backups (those of failed checks counted) reach at least the same bound, and no
    state exceeds the plain iteration run to 1e-12 (a lower bound just below the fixed
    point); both through the DFA components and whole sweeps."""
    jumped = _linear20_axis(1e-7, True, order)
    plain = _linear20_axis(1e-7, False, "dfa")
    deep = _linear20_axis(1e-12, False, "dfa")
    j, p, d = (x.solution.value[0] for x in (jumped, plain, deep))
    info = jumped.solution.jumps
    assert info["taken"] >= 5 and plain.solution.jumps is None and deep.solution.converged
    assert jumped.solution.iterations + info["failed"] + info["retried"] \
        < 0.5 * plain.solution.iterations
    assert float((j - d).max()) <= 1e-10
    assert float((p - j).max()) <= 1e-6
    assert float(j.max()) > 0.5


def test_jumps_keep_the_policy_certified():
    """After jumps, V ≤ T^μ(V) for the returned policy with the exact nested product operator
    (what the controller's certificate rests on)."""
    system, grid, f, regions, ipa = linear_case(30)
    r = synthesize_imdp(system, grid, f, regions, inputs_per_axis=ipa, backup="product",
                        levels=2, tol=1e-8)
    assert r.solution.jumps["taken"] >= 1
    T, act = exact_policy_backup(r.kernel, r.successors, r.dfa.accepting, r.dfa.sink,
                                 r.solution.value, r.solution.policy)
    V = r.solution.value[0, act]
    assert (V <= T + 1e-12).all() and float(V.max()) > 0.5


def test_no_jumps_for_a_fixed_policy_or_exact_sweeps():
    """A fixed policy's H-step value and a run of exactly max_iter sweeps (tol = 0) take no
    jumps: their values are defined by the sweeps."""
    system, grid, f, regions, ipa = linear_case(10)
    r = synthesize_imdp(system, grid, f, regions, inputs_per_axis=ipa, backup="axis", tol=0.0,
                        max_iter=40)
    assert r.solution.jumps is None and r.solution.iterations == 40
    ev = imdp_value_iteration(r.kernel, r.successors, r.dfa.accepting, initial=r.dfa.initial,
                              sink=r.dfa.sink, tol=1e-9, max_iter=200, backup="axis",
                              policy=r.solution.policy)
    assert ev.jumps is None


@pytest.mark.parametrize("case, backup, H", [(linear_case(10), "product", 12),
                                             (linear_case(10), "sort", 12),
                                             (chain3_case(), "axis", 8)],
                         ids=["linear-product", "linear-sort", "chain3-axis"])
def test_policy_value_reads_only_the_policy_rows(case, backup, H, monkeypatch):
    """The H-step value of a fixed policy (the Monte Carlo check's bound), which backs up the
    policy's N rows per DFA state, equals an independent H-sweep iteration that backs up all
    U·N rows with the whole kernel and takes the policy's; and a different policy's value
    differs (the check can fail)."""
    from ssr_torch.imdp.backups import product_backup, sort_backup, axis_backup
    from ssr_torch.synthesis import worst_successor

    system, grid, f, regions, ipa = case
    r = synthesize_imdp(system, grid, f, regions, inputs_per_axis=ipa, backup=backup,
                        progress=False)
    k, dfa = r.kernel, r.dfa
    acc = torch.tensor(dfa.accepting)
    kw = dict(initial=dfa.initial, sink=dfa.sink, tol=0.0, max_iter=H, backup=backup,
              levels=r.solution.levels or 16, order="sweeps")
    import ssr_torch.imdp.iteration as it

    monkeypatch.setattr(it, "POLICY_ROWS", 100)  # the policy's rows, whatever Qa / U
    ev = imdp_value_iteration(k, r.successors, acc, policy=r.solution.policy, **kw)
    # the reference: whole-kernel backups, the policy's input gathered, H sweeps
    active = ~acc
    if dfa.sink is not None:
        active[dfa.sink] = False
    act = torch.nonzero(active).flatten()
    vt = torch.zeros(1, *r.successors.shape[1:], dtype=torch.float64)
    vt[:, acc] = 1.0
    mu = r.solution.policy[0, act].clamp(min=0)
    m = k.margin(backup)
    for _ in range(H):
        W = worst_successor(r.successors[act], vt)[0]
        E = {"product": lambda: product_backup(k, W, kw["levels"], len(act)),
             "sort": lambda: sort_backup(k, W, 64),
             "axis": lambda: axis_backup(k, W, len(act))}[backup]()
        B = (E.gather(1, mu[:, None])[:, 0] - m).clamp(0.0, 1.0)
        vt[0, act] = torch.maximum(vt[0, act], B)
    assert torch.allclose(ev.value, vt, atol=1e-12, rtol=0)
    assert float(vt[0, act].max()) > 0.05
    # more DFA states than POLICY_ROWS·U: the whole kernel's backup and a gather, the same
    monkeypatch.setattr(it, "POLICY_ROWS", 0)
    whole = imdp_value_iteration(k, r.successors, acc, policy=r.solution.policy, **kw)
    assert torch.allclose(whole.value, vt, atol=1e-12, rtol=0)
    monkeypatch.undo()
    worse = imdp_value_iteration(k, r.successors, acc,
                                 policy=(r.solution.policy + 1) % k.n_inputs, **kw)
    assert float((ev.value - worse.value).abs().max()) > 1e-3


def test_policy_value_without_a_cycle_builds_one_policy_kernel_at_a_time(monkeypatch):
    """On a DFA without a cycle a fixed policy's H-step value takes one backup per DFA state:
    each backs up only the policy's N rows, through a policy kernel built for it and dropped
    before the next is built, whatever Qa / U; the value equals H sweeps of whole-kernel
    backups with the policy's inputs gathered (fails on the code before: no policy kernel
    was built with more DFA states than POLICY_ROWS·U; and with the recursive closure of the
    plan's tuple counts, a reference cycle, each stayed alive)."""
    import weakref

    import ssr_torch.imdp.iteration as it
    from ssr_torch.imdp.kernel import IntervalKernel

    system, grid, _, regions, ipa = chain3_case()
    r = synthesize_imdp(system, grid, "G[<=3] safe", regions, inputs_per_axis=ipa,
                        backup="axis", progress=False)
    k, dfa = r.kernel, r.dfa
    acc = torch.tensor(dfa.accepting)
    Qa = int((~acc).sum()) - (dfa.sink is not None)
    assert Qa > 1
    kw = dict(initial=dfa.initial, sink=dfa.sink, tol=0.0, max_iter=8, backup="axis",
              policy=r.solution.policy, progress=False)
    monkeypatch.setattr(it, "POLICY_ROWS", 0)  # more DFA states than POLICY_ROWS·U
    built = []
    make = IntervalKernel.for_policy

    def spy(self, *a, **kw_):
        assert all(ref() is None for ref in built), "a policy kernel outlived its backup"
        sub = make(self, *a, **kw_)
        built.append(weakref.ref(sub))
        return sub

    monkeypatch.setattr(IntervalKernel, "for_policy", spy)
    ev = imdp_value_iteration(k, r.successors, acc, **kw)
    assert len(built) == Qa
    whole = imdp_value_iteration(k, r.successors, acc, order="sweeps", **kw)
    assert len(built) == Qa  # H sweeps: the whole kernel's backups
    assert torch.allclose(ev.value, whole.value, atol=1e-12, rtol=0)
    assert float(ev.satisfaction.max()) > 0.05
    # a memory budget that holds the iteration's plan but not a policy kernel beside it: the
    # whole kernel's backups, the same value
    from ssr_torch.imdp.backups import plan_backup, policy_kernel_bytes

    plan = plan_backup(k, Qa, backup="axis", memory_budget=1 << 40, acyclic=True,
                       block_states=1)
    tight = plan.bytes + policy_kernel_bytes(k, "axis") // 2
    assert plan_backup(k, Qa, backup="axis", memory_budget=tight, acyclic=True,
                       block_states=1).bytes <= tight
    fallback = imdp_value_iteration(k, r.successors, acc, memory_budget=tight, **kw)
    assert len(built) == Qa
    assert torch.allclose(fallback.value, whole.value, atol=1e-12, rtol=0)
