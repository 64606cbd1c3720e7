"""Verified extrapolation (:mod:`ssr_torch.extrapolation`, DESIGN §12): a jump that passes the
check lies below every fixed point of the operator; the margin is what refuses a spurious
fixed point; a failing check leaves the iteration as it was."""

import numpy as np
import pytest
import torch

from ssr_torch import extrapolation as ex
from ssr_torch.errors import InputError
from ssr_torch.extrapolation import Extrapolation
from ssr_torch.options import SolverOptions

M = 1e-9  # the margin of these tests' backups


def random_mdp(seed, n=40, actions=3):
    """Sub-stochastic P_a (each row loses 2–30 % to failure), rewards b_a ≥ 0 (mass into an
    accepting state): T(V) = max_a (P_a V + b_a), its least fixed point V* by long iteration."""
    g = np.random.default_rng(seed)
    P = g.random((actions, n, n)) ** 4
    keep = g.uniform(0.7, 0.98, (actions, n, 1))
    goal = np.zeros((actions, n))
    goal[:, :3] = g.uniform(0.05, 0.3, (actions, 3))  # three states next to the target
    P = P / P.sum(axis=2, keepdims=True) * (keep - goal[..., None])
    P, b = torch.tensor(P), torch.tensor(goal)

    def T(V):
        return (torch.einsum("aij,j->ai", P, V) + b).max(dim=0).values

    V = torch.zeros(n, dtype=torch.float64)
    for _ in range(3_000):  # contraction ≤ 0.98: 0.98^3000 ≈ 1e-26
        V = T(V)
    return T, V


def backup(T):
    """The computed backup B = T − m, clamped to [0, 1] (what the IMDP iteration hands over)."""
    return lambda V: (T(V) - M).clamp(0.0, 1.0)


@pytest.mark.parametrize("seed", range(4))
def test_a_passing_jump_is_below_the_fixed_point(seed):
    """Random jumps from iterates of random MDPs: every one the check passes is ≤ V*, and
    the sample holds jumps above V* (all refused) and jumps that pass."""
    T, Vstar = random_mdp(seed)
    B = backup(T)
    jumper = Extrapolation(M)
    g = torch.Generator().manual_seed(seed)
    passed = above = 0
    V = torch.zeros_like(Vstar)
    for k in range(60):
        V = torch.maximum(V, B(V))
        for scale in (1e-4, 1e-2, 1e-1, 1.0):
            W = torch.maximum(V, (V + scale * torch.rand(V.shape, generator=g,
                                                        dtype=V.dtype)).clamp(max=1.0))
            ok = not bool(jumper.failing(W, B(W), V).any())
            over = bool((W > Vstar + 1e-12).any())
            above += over
            passed += ok
            assert not (ok and over), f"a jump above V* passed (sweep {k}, scale {scale})"
    assert passed > 10 and above > 10


def test_the_margin_refuses_a_spurious_fixed_point():
    """Two states that swap forever (an end component, no way to the target): V* = 0, yet
    W = 1 is a fixed point of T. W ≤ T(W) holds; the check's W ≤ B(W) − m does not, even
    where rounding used up the backup's own margin (B(W) = T(W))."""
    P = torch.tensor([[0.0, 1.0], [1.0, 0.0]], dtype=torch.float64)

    def T(V):
        return P @ V

    W, base = torch.ones(2, dtype=torch.float64), torch.zeros(2, dtype=torch.float64)
    assert bool((W <= T(W)).all())  # a post-fixed point above V* = 0
    assert bool(Extrapolation(M).failing(W, backup(T)(W), base).all())
    assert bool(Extrapolation(M).failing(W, T(W), base).all())


def test_unraised_states_need_no_strict_gain():
    """States a jump left at the sound iterate pass whatever their backup (they are below
    V* already), so converged states do not block a jump elsewhere."""
    W = torch.tensor([0.5, 0.7], dtype=torch.float64)
    base = torch.tensor([0.5, 0.6], dtype=torch.float64)
    backed = torch.tensor([0.5, 0.7 + 2 * M], dtype=torch.float64)  # no gain on state 0, gain > m on state 1
    assert not Extrapolation(M).failing(W, backed, base).any()
    backed[1] = 0.7 + 0.5 * M  # a raised state must gain more than m
    assert Extrapolation(M).failing(W, backed, base).tolist() == [False, True]


def _iterate(T, jumper, sweeps):
    B = backup(T)
    V = torch.zeros(40, dtype=torch.float64)
    taken = 0
    for _ in range(sweeps):
        got = jumper.attempt(V, lambda w: (B(w), None))
        if got is not None:
            w, best, _ = got
            V = torch.maximum(w, best)
            taken += 1
        else:
            new = torch.maximum(V, B(V))
            jumper.record(V, new)
            V = new
    return V, taken


def test_attempt_jumps_ahead_and_stays_below():
    """On a random MDP the jumps of :meth:`Extrapolation.attempt` bring the iterate closer to
    V* than plain sweeps in the same number of backups, and never above it."""
    T, Vstar = random_mdp(7)
    B = backup(T)
    jumper = Extrapolation(M)
    V, taken = _iterate(T, jumper, 40)
    plain = torch.zeros_like(V)
    for _ in range(40 + jumper.failed + jumper.retries):
        plain = torch.maximum(plain, B(plain))
    assert taken >= 1 and jumper.jumps == taken
    assert bool((V <= Vstar + 1e-12).all())
    assert float((Vstar - V).max()) < 0.5 * float((Vstar - plain).max())


def test_a_check_that_passes_everything_is_caught(monkeypatch):
    """The same iteration with a check that refuses nothing and a reach of 20 ends above V*:
    the comparison with V* in the tests above would catch a wrong check."""
    T, Vstar = random_mdp(7)
    monkeypatch.setattr(Extrapolation, "failing", lambda self, w, b, base: torch.zeros_like(
        w, dtype=torch.bool))
    monkeypatch.setattr(ex, "MOST_REACH", 20.0)
    monkeypatch.setattr(ex, "STATE_CAP", 20.0)
    V, taken = _iterate(T, Extrapolation(M, reach=20.0), 40)
    assert taken >= 1 and bool((V > Vstar + 1e-6).any())


def test_history_is_per_key():
    """Another key (another DFA component) starts afresh: no jump from a mixed history."""
    jumper = Extrapolation(M)
    a, b = object(), object()
    V = torch.zeros(3, dtype=torch.float64)
    for k in range(6):
        jumper.record(V, V + 0.5 ** k, a)
        V = V + 0.5 ** k
    assert jumper.propose(V, a) is not None
    assert jumper.propose(V, b) is None  # b resets the history
    assert jumper.propose(V, b) is None  # and b has none yet
    jumper.restart()
    assert jumper.propose(V, a) is None


def test_options():
    assert SolverOptions().extrapolate is True
    with pytest.raises(InputError, match="solver.extrapolate"):
        SolverOptions(extrapolate="yes")
    with pytest.raises(ValueError):
        Extrapolation(0.0)
