"""Robust value iteration against hand-solved MDPs, monotonicity and backend agreement."""

import numpy as np
import pytest
import torch

from ssr_torch import (Grid, formula_to_dfa, input_levels, make_kernel, parse,
                       robust_value_iteration)
from ssr_torch.kernels import Kernel
from ssr_torch.spec import Box, ap_status, letter_masks, successor_masks


class MatrixKernel(Kernel):
    """A test double: a kernel given by an explicit matrix P [U, N, N]."""

    def __init__(self, P, dtype=torch.float64, device="cpu"):
        P = torch.as_tensor(P, dtype=dtype, device=device)
        self.matrix = P
        self.n_inputs, self.n_cells = P.shape[0], P.shape[1]
        self.dtype, self.device = dtype, torch.device(device)
        self.lost_mass_max, self.terms_per_row = 0.0, self.n_cells

    def prepare(self, values):
        return values

    def gather(self, prepared, inputs, cells=slice(None)):
        return torch.einsum("unj,lj->lun", self.matrix[inputs, cells], prepared)


def reach_masks(target):
    """successors for `F p` with p true exactly on the cells in `target` (ε = 0)."""
    dfa = formula_to_dfa(parse("F p"), ["p"])
    status = torch.tensor([[2 if t else 0 for t in target]], dtype=torch.int8)
    return dfa, successor_masks(dfa, letter_masks(status))


# 3 cells: 0 start, 1 intermediate, 2 target (labelled p).
# input a: 0 → {0: ½, 2: ½};   1 → {1: 1}
# input b: 0 → {1: 1};         1 → {2: 0.9, lost: 0.1}
P3 = np.zeros((2, 3, 3))
P3[0, 0, 0] = P3[0, 0, 2] = 0.5
P3[0, 1, 1] = 1.0
P3[1, 0, 1] = 1.0
P3[1, 1, 2] = 0.9
P3[:, 2, 2] = 1.0


@pytest.mark.parametrize("delta", [0.0, 0.01, 0.05])
def test_three_state_closed_form(delta, dtype, device):
    dfa, succ = reach_masks([False, False, True])
    res = robust_value_iteration(MatrixKernel(P3, dtype, device), succ,
                                 torch.tensor(dfa.accepting), torch.tensor(delta, dtype=torch.float64),
                                 initial=dfa.initial, sink=dfa.sink, tol=1e-12 if dtype ==
                                 torch.float64 else 1e-7, max_iter=100_000)
    # V(1) = max(V(1) − δ [a], 0.9 − δ [b]) = 0.9 − δ
    # V(0) = max(½ + ½V(0) − δ [a] → 1 − 2δ,  V(1) − δ [b] → 0.9 − 2δ) = 1 − 2δ
    q0 = dfa.initial
    tol = 1e-9 if dtype == torch.float64 else 2e-5
    assert res.converged
    v = res.value[0, q0].double().cpu().numpy()
    assert v[0] == pytest.approx(1 - 2 * delta, abs=tol)
    assert v[1] == pytest.approx(0.9 - delta, abs=tol)
    assert res.policy[0, q0, 0].item() == 0 and res.policy[0, q0, 1].item() == 1
    # S reads the label of the initial cell: cell 2 is already accepting
    s = res.satisfaction[0].double().cpu().numpy()
    assert s[2] == 1.0
    assert s[0] == pytest.approx(1 - 2 * delta, abs=tol)
    # the bound never exceeds the true value (rounding margin included)
    assert v[0] <= 1 - 2 * delta + 1e-12 and v[1] <= 0.9 - delta + 1e-12


def test_float32_delta_is_rounded_up():
    """A float64 δ used by a float32 solver is rounded up, and the rounding margin covers the
    float32 sweeps: the bound stays below the true value 1 − 2δ."""
    dfa, succ = reach_masks([False, False, True])
    res = robust_value_iteration(MatrixKernel(P3, torch.float32), succ,
                                 torch.tensor(dfa.accepting), torch.tensor(0.01, dtype=torch.float64),
                                 tol=1e-9, max_iter=5000)
    assert res.value[0, 0, 0].item() <= 1 - 2 * 0.01
    assert res.value[0, 0, 0].item() > 1 - 2 * 0.01 - 1e-4


def test_check_catches_a_wrong_delta():
    """The closed-form comparison above has teeth: ignoring δ changes the value."""
    dfa, succ = reach_masks([False, False, True])
    res = robust_value_iteration(MatrixKernel(P3), succ, torch.tensor(dfa.accepting),
                                 torch.tensor(0.0), tol=1e-12)
    assert abs(res.value[0, 0, 0].item() - (1 - 2 * 0.05)) > 0.05


def test_finite_horizon_values():
    """V_l is the l-step robust reachability value: hand-computed for l = 1, 2, 3."""
    dfa, succ = reach_masks([False, False, True])
    d = 0.01
    v1 = [0.5 - d, 0.9 - d]
    v2 = [max(0.5 + 0.5 * v1[0] - d, v1[1] - d), max(v1[1] - d, 0.9 - d)]
    v3 = [max(0.5 + 0.5 * v2[0] - d, v2[1] - d), max(v2[1] - d, 0.9 - d)]
    for l, expected in [(1, v1), (2, v2), (3, v3)]:
        res = robust_value_iteration(MatrixKernel(P3), succ, torch.tensor(dfa.accepting),
                                     torch.tensor(d, dtype=torch.float64), max_iter=l, tol=1e-300)
        assert res.iterations == l and not res.converged
        assert res.value[0, 0, :2].numpy() == pytest.approx(expected, abs=1e-12)


def small_problem(backend, cells=(14, 12), formula="!p2 U p1", eps=0.3):
    g = Grid([-3, -3], [3, 3], cells)
    U = torch.tensor([[-1.0, 0.0], [1.0, 0.0], [0.0, 1.0], [0.0, -1.0]], dtype=torch.float64)
    A = torch.tensor([[0.85, 0.1], [-0.1, 0.85]], dtype=torch.float64)
    x = g.centres()
    means = (x @ A.T)[None] + 0.6 * U[:, None, :]
    k = make_kernel(backend, g, means, [0.5, 0.4])
    regions = {"p1": Box((1.0, -2.0), (3.0, 0.0)), "p2": Box((1.0, 0.0), (3.0, 2.0))}
    dfa = formula_to_dfa(parse(formula), ["p1", "p2"])
    succ = successor_masks(dfa, letter_masks(ap_status(x, eps, regions, ["p1", "p2"])))
    return k, dfa, succ


def test_iterates_increase_monotonically():
    k, dfa, succ = small_problem("exact")
    prev = None
    for l in [1, 2, 3, 5, 8, 13, 40]:
        res = robust_value_iteration(k, succ, torch.tensor(dfa.accepting), torch.tensor(0.02),
                                     sink=dfa.sink, max_iter=l, tol=1e-300)
        if prev is not None:
            assert torch.all(res.value >= prev - 1e-15)
        prev = res.value
    assert prev.max() > 0.3


def test_dense_and_exact_backends_agree():
    out = []
    for backend in ["dense", "exact"]:
        k, dfa, succ = small_problem(backend)
        res = robust_value_iteration(k, succ, torch.tensor(dfa.accepting), torch.tensor(0.01),
                                     sink=dfa.sink, tol=1e-12)
        out.append(res)
    assert out[0].satisfaction.max() > 0.5
    assert torch.allclose(out[0].value, out[1].value, atol=1e-8)
    assert torch.equal(out[0].policy, out[1].policy) or (
        (out[0].value - out[1].value).abs().max() < 1e-8)


def test_batched_deltas_equal_separate_runs():
    k, dfa, succ = small_problem("exact")
    deltas = torch.tensor([0.0, 0.02, 0.05]).reshape(3, 1, 1)
    batch = robust_value_iteration(k, succ, torch.tensor(dfa.accepting), deltas, sink=dfa.sink,
                                   tol=1e-10)
    for b in range(3):
        single = robust_value_iteration(k, succ, torch.tensor(dfa.accepting), deltas[b],
                                        sink=dfa.sink, tol=1e-10)
        assert torch.allclose(batch.satisfaction[b], single.satisfaction[0], atol=1e-9)
    assert torch.all(batch.satisfaction[0] >= batch.satisfaction[1])
    assert torch.all(batch.satisfaction[1] >= batch.satisfaction[2])


def test_input_chunks_give_identical_results():
    k, dfa, succ = small_problem("exact")
    args = (k, succ, torch.tensor(dfa.accepting), torch.tensor(0.01, dtype=torch.float64))
    whole = robust_value_iteration(*args, sink=dfa.sink, tol=1e-10)
    from ssr_torch.synthesis import plan_memory

    plan = plan_memory(k, 1, dfa.n_states, 1)
    budget = plan.fixed + plan.per_input  # room for one input at a time
    chunked = robust_value_iteration(*args, sink=dfa.sink, tol=1e-10, memory_budget=budget)
    assert chunked.memory.input_chunk == 1 and whole.memory.input_chunk == k.n_inputs
    assert torch.equal(whole.value, chunked.value)
    assert torch.equal(whole.policy, chunked.policy)


@pytest.mark.parametrize("backend", ["exact", "conv", "dense"])
def test_cell_blocks_give_identical_results(backend, monkeypatch):
    """Backups over blocks of cells (uneven last block, per-input δ, the policy and the
    policy-evaluation mode) equal the one-block backup exactly."""
    import ssr_torch.synthesis as syn

    k, dfa, succ = small_problem(backend)
    delta = torch.rand(1, k.n_inputs, k.n_cells, dtype=torch.float64,
                       generator=torch.Generator().manual_seed(0)) * 0.02
    args = (k, succ, torch.tensor(dfa.accepting), delta)
    whole = robust_value_iteration(*args, sink=dfa.sink, tol=1e-10)
    evaluated = robust_value_iteration(*args, sink=dfa.sink, tol=0, max_iter=7,
                                       policy=whole.policy)
    monkeypatch.setattr(syn, "CELL_CHUNK", 37)
    blocks = robust_value_iteration(*args, sink=dfa.sink, tol=1e-10)
    assert blocks.memory.cell_chunk == 37 and whole.memory.cell_chunk == k.n_cells
    again = robust_value_iteration(*args, sink=dfa.sink, tol=0, max_iter=7, policy=whole.policy)
    if backend == "dense":  # a matrix product over a slice may sum in another order
        assert torch.allclose(whole.value, blocks.value, rtol=0, atol=1e-13)
        assert torch.allclose(evaluated.value, again.value, rtol=0, atol=1e-13)
        return
    assert torch.equal(whole.value, blocks.value) and torch.equal(whole.policy, blocks.policy)
    assert torch.equal(evaluated.value, again.value)


def test_memory_budget_too_small_is_a_clear_error():
    from ssr_torch import InputError

    k, dfa, succ = small_problem("exact")
    with pytest.raises(InputError, match="KiB.* the budget is 1000 B") as err:  # not 0.0 MiB
        robust_value_iteration(k, succ, torch.tensor(dfa.accepting), torch.tensor(0.0),
                               sink=dfa.sink, memory_budget=1000)
    assert err.value.field == "solver.memory_budget"
    from ssr_torch.memory import size_text

    assert [size_text(n) for n in (1023, 1024, 2**20 - 1, 2**20, 3 * 2**30)] == [
        "1023 B", "1.0 KiB", "1.0 MiB", "1.0 MiB", "3.00 GiB"]


def test_memory_estimate_linear_in_cells_not_inputs():
    from ssr_torch.synthesis import plan_memory

    est = {}
    for cells in [(20, 20), (40, 40)]:
        for u in [4, 16]:
            g = Grid([-3, -3], [3, 3], cells)
            # the same input box for 4 and 16 inputs: the conv kernel computes its correlations
            # on the hull of the means, which then does not depend on the number of inputs
            U = torch.tensor(input_levels([-1, -1], [1, 1], int(u ** 0.5)))
            means = (0.9 * g.centres())[None] + 0.3 * U[:, None, :]
            k = make_kernel("conv", g, means, [0.5, 0.5])
            est[cells, u] = plan_memory(k, 1, 3, 1, budget=None).fixed - k.static_bytes()
    # per-sweep memory: ~linear in cells (the padding adds a little), independent of inputs
    # beyond the O(cells × inputs) δ tensor
    growth = est[(40, 40), 4] / est[(20, 20), 4]
    assert 1.5 < growth < 4.5
    extra_inputs = est[(40, 40), 16] - est[(40, 40), 4]
    assert extra_inputs <= 12 * 1600 * 8 + 1  # the δ tensor only


def test_sigint_stops_with_a_sound_iterate():
    import os
    import signal

    k, dfa, succ = small_problem("exact")
    args = (k, succ, torch.tensor(dfa.accepting), torch.tensor(0.01, dtype=torch.float64))

    def interrupt(l, res):
        if l == 3:
            os.kill(os.getpid(), signal.SIGINT)

    res = robust_value_iteration(*args, sink=dfa.sink, tol=1e-300, max_iter=1000,
                                 callback=interrupt)
    assert res.interrupted and not res.converged and res.iterations == 3
    three = robust_value_iteration(*args, sink=dfa.sink, tol=1e-300, max_iter=3)
    assert torch.equal(res.value, three.value)
    # the handler is gone afterwards
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler


def test_policy_evaluation_mode():
    """With a fixed policy the iteration evaluates it: hand-computed for the 3-state MDP."""
    dfa, succ = reach_masks([False, False, True])
    d = 0.01
    acc = torch.tensor(dfa.accepting)
    delta = torch.tensor(d, dtype=torch.float64)
    # always input b: V(1) = 0.9 − δ, V(0) = V(1) − δ, whatever the horizon ≥ 2
    pol_b = torch.ones(1, dfa.n_states, 3, dtype=torch.long)
    res = robust_value_iteration(MatrixKernel(P3), succ, acc, delta, tol=1e-300, max_iter=5,
                                 policy=pol_b)
    assert res.value[0, 0, :2].numpy() == pytest.approx([0.9 - 2 * d, 0.9 - d], abs=1e-12)
    # the optimal policy evaluated equals the optimal value iteration
    opt = robust_value_iteration(MatrixKernel(P3), succ, acc, delta, tol=1e-13)
    ev = robust_value_iteration(MatrixKernel(P3), succ, acc, delta, tol=1e-13, policy=opt.policy)
    assert torch.allclose(ev.value, opt.value, atol=1e-10)
    # and any fixed policy is never better than the optimum
    assert torch.all(res.value <= opt.value + 1e-12)


@pytest.mark.parametrize("with_start", [False, True])
def test_worst_successor_is_the_masked_min(with_start):
    """min over q' with successors[q, q', n] of vt[b, q', n] (and of start), against a
    brute-force masked min over the full [B, Qs, Q, N] tensor; rows without successors
    keep the "none" value 2 (or start)."""
    from ssr_torch.synthesis import worst_successor

    gen = torch.Generator().manual_seed(0)
    B, Qs, Q, N = 3, 4, 5, 37
    succ = torch.rand(Qs, Q, N, generator=gen) < 0.3
    succ[1] = False  # a DFA state with no successor anywhere
    succ[2, :, :5] = False  # cells without successors
    vt = torch.rand(B, Q, N, generator=gen, dtype=torch.float64)
    start = torch.rand(Qs, N, generator=gen, dtype=torch.float64) if with_start else None
    masked = torch.where(succ[None], vt[:, None], torch.tensor(2.0, dtype=torch.float64))
    want = masked.amin(dim=2)
    if with_start:
        want = torch.minimum(want, start[None])
    got = worst_successor(succ, vt, start=start)
    assert got.shape == (B, Qs, N) and torch.equal(got, want)
    assert bool((got[:, 1] == (start[1] if with_start else 2.0)).all())


def test_progress_total_is_steady_and_continues_across_chunks(capsys):
    """Issue 26 item 6: the predicted number of sweeps follows the residual's decay over a
    window (not one noisy ratio, whose total jumped between 24 and 100), and an iteration run
    in chunks (the IMDP's stall detection) continues its count."""
    import math

    from ssr_torch.synthesis import _advance, _progress

    rng = np.random.default_rng(0)
    want = math.log(1e-6) / math.log(0.95)  # sweeps to reach tol at a decay of 0.95
    res, totals = [], []
    with _progress(10_000, True) as bar:
        for i in range(200):
            res.append(0.95 ** i * (1 + 0.3 * rng.random()))
            _advance(bar, res, 1e-6, 10_000)
            totals.append(bar.total)
    assert all(abs(t - want) < 0.1 * want for t in totals[40:]), totals[40:]
    with _progress(10_000, True, done=200) as bar:
        assert bar.n == 200
    capsys.readouterr()


def test_the_progress_bar_names_each_dfa_component(capsys):
    """A bar per DFA component, named by its place and whether it is one backup (a counter
    state) or iterated, and the one-backup bar keeps no fitted total."""
    from ssr_torch.synthesis import iterate_components

    comps = [(torch.tensor([0]), False), (torch.tensor([1]), True)]

    def step_on(V, states):
        W = V.clone()
        W[states] = 0.5 * W[states] + 0.5
        return W

    V, sweeps, conv, why = iterate_components(step_on, torch.zeros(2), comps, 1e-3, 100, True,
                                              None, [])
    err = capsys.readouterr().err
    assert "DFA component 1 of 2 (one backup)" in err
    assert "DFA component 2 of 2" in err and "2 of 2 (one backup)" not in err
    assert conv and why is None and sweeps == 1 + 10 and float(V[0]) == 0.5


def test_dfa_components_in_solving_order():
    """A hand-made DFA graph: 0 → 1 → 2 (2 loops), 3 ↔ 4 → 0, 5 alone: every component comes
    after those it leads to, with the right cycle flags."""
    from ssr_torch.synthesis import dfa_components

    edges = [(0, 1), (1, 2), (2, 2), (3, 4), (4, 3), (4, 0)]
    A = torch.zeros(6, 6, 3, dtype=torch.bool)
    for q, r in edges:
        A[q, r, 1] = True
    comps = dfa_components(A)
    pos = {}
    for i, (states, cyclic) in enumerate(comps):
        for q in states.tolist():
            pos[q] = i
    assert sorted(pos) == list(range(6)) and len(comps) == 5
    for q, r in edges:
        assert pos[r] <= pos[q]
    flags = {tuple(sorted(s.tolist())): c for s, c in comps}
    assert flags == {(0,): False, (1,): False, (2,): True, (3, 4): True, (5,): False}


@pytest.mark.parametrize("formula", ["!p2 U[<=6] p1", "G[<=5] !p2"])
def test_dfa_order_is_backward_induction_on_bounded_specs(formula):
    """DESIGN §12: a bounded operator's DFA is a counter without cycles, so one backup per
    active DFA state in reverse order gives the exact finite-horizon value — the value that
    whole sweeps reach once they have run the horizon (then nothing changes); fewer sweeps
    of either are lower."""
    k, dfa, succ = small_problem("exact", formula=formula)
    acc = torch.tensor(dfa.accepting)
    kw = dict(sink=dfa.sink, tol=1e-300)
    dfa_run = robust_value_iteration(k, succ, acc, torch.tensor(0.01), max_iter=1000, **kw)
    Qa = int((~acc).sum()) - (dfa.sink is not None)
    assert dfa_run.iterations == Qa and dfa_run.converged
    sweeps = robust_value_iteration(k, succ, acc, torch.tensor(0.01), max_iter=1000,
                                    order="sweeps", **kw)
    assert sweeps.converged and sweeps.iterations > Qa
    assert torch.allclose(dfa_run.value, sweeps.value, atol=1e-14, rtol=0)
    assert float(dfa_run.satisfaction.max()) > 0.3
    short = robust_value_iteration(k, succ, acc, torch.tensor(0.01), max_iter=Qa - 1, **kw)
    assert not short.converged and float((dfa_run.value - short.value).max()) > 0.1
    assert (short.value <= dfa_run.value + 1e-15).all()


def test_dfa_order_on_a_cyclic_part_stays_below_the_fixed_point():
    """A specification with a bounded and an unbounded part: the components in order reach
    the fixed point of whole sweeps (both to a tight tolerance) and never exceed it."""
    k, dfa, succ = small_problem("exact", formula="F[<=2] p1 | (!p2 U p1)")
    acc = torch.tensor(dfa.accepting)
    kw = dict(sink=dfa.sink, tol=1e-12, max_iter=5000)
    a = robust_value_iteration(k, succ, acc, torch.tensor(0.01), **kw)
    b = robust_value_iteration(k, succ, acc, torch.tensor(0.01), order="sweeps", **kw)
    assert a.converged and b.converged
    assert torch.allclose(a.value, b.value, atol=1e-9, rtol=0)
    with pytest.raises(ValueError, match="order"):
        robust_value_iteration(k, succ, acc, torch.tensor(0.01), order="gauss", **kw)


def test_policy_evaluation_on_a_bounded_spec_takes_the_components():
    """A fixed policy's H-step value with H ≥ the active DFA states on an acyclic DFA: the
    components give the whole-sweeps value (every run is absorbed within Qa steps); with
    H < Qa the sweeps are kept (the H-step value is lower)."""
    k, dfa, succ = small_problem("exact", formula="!p2 U[<=6] p1")
    acc = torch.tensor(dfa.accepting)
    kw = dict(sink=dfa.sink, tol=0.0)
    syn = robust_value_iteration(k, succ, acc, torch.tensor(0.01), max_iter=100, **kw)
    Qa = syn.iterations
    for H in (Qa, Qa + 5):
        a = robust_value_iteration(k, succ, acc, torch.tensor(0.01), max_iter=H,
                                   policy=syn.policy, **kw)
        b = robust_value_iteration(k, succ, acc, torch.tensor(0.01), max_iter=H,
                                   policy=syn.policy, order="sweeps", **kw)
        assert a.iterations == Qa and b.iterations == H
        assert torch.allclose(a.value, b.value, atol=1e-14, rtol=0)
        assert torch.allclose(a.value, syn.value, atol=1e-14, rtol=0)
    short = robust_value_iteration(k, succ, acc, torch.tensor(0.01), max_iter=Qa - 2,
                                   policy=syn.policy, **kw)
    assert short.iterations == Qa - 2 and float((syn.value - short.value).max()) > 0.05


def test_a_signal_during_a_one_backup_component_stops_the_iteration():
    """Review D1: SIGINT at the first backup of a counter (one-backup components) stops there
    (stopped_by signal) instead of being swallowed by the component's convergence."""
    import os
    import signal

    k, dfa, succ = small_problem("exact", formula="!p2 U[<=6] p1")
    acc = torch.tensor(dfa.accepting)

    def interrupt(l, res):
        if l == 1:
            os.kill(os.getpid(), signal.SIGINT)

    res = robust_value_iteration(k, succ, acc, torch.tensor(0.01), sink=dfa.sink, tol=1e-300,
                                 max_iter=1000, callback=interrupt)
    assert res.interrupted and res.stopped_by == "signal" and not res.converged
    assert res.iterations == 1
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler


def test_a_cyclic_component_out_of_sweeps_leaves_one_for_each_component_before_it():
    """Review D2: with too few sweeps for the cyclic part, the components solved after it
    (the initial state's among them) still get a backup, so the bound at x0 is not 0; it
    stays below the converged one."""
    k, dfa, succ = small_problem("exact", formula="F[<=2] p1 | (!p2 U p1)")
    acc = torch.tensor(dfa.accepting)
    kw = dict(sink=dfa.sink, tol=1e-300)
    short = robust_value_iteration(k, succ, acc, torch.tensor(0.01), max_iter=12, **kw)
    full = robust_value_iteration(k, succ, acc, torch.tensor(0.01), max_iter=5000,
                                  **dict(kw, tol=1e-12))
    assert short.iterations == 12 and not short.converged
    assert float(short.satisfaction.max()) > 0.3
    assert (short.value <= full.value + 1e-15).all()
    budget = robust_value_iteration(k, succ, acc, torch.tensor(0.01), max_iter=5000,
                                    time_budget=1e-9, **kw)
    assert budget.stopped_by == "time_budget" and not budget.converged
    assert (budget.value <= full.value + 1e-15).all()
