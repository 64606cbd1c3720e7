"""Tests of ssr_torch.spec.dfa against an independent LTL semantics on lasso words."""

import itertools

import pytest
import torch

from ssr_torch.errors import InputError
from ssr_torch.spec.dfa import MAX_APS, formula_to_dfa
from ssr_torch.spec.formula import And, Const, Next, NotProp, Or, Prop, Until, parse

FORMULAS = [
    "!p2 U p1",
    "p1 U p2",
    "F a & F b",
    "X a",
    "X X a | b",
    "(a U b) U c",
    "a U (b U c)",
    "F (a & X b)",
    "!a U (b & X c)",
    "F a | F b",
    "a & !a",
    "true U a",
    "X true",
    "false",
    "true",
    "(a U b) U (c U a)",
    "X a | X !a",
    "F (a & F (b & X c))",
    "(X a U X b) U X X c",
    "!b U (a & (!c U a))",
]


def lasso_holds(f, prefix, loop, aps):
    """Truth of f at position 0 of prefix·loop^ω, by the paper's semantics (independent of dfa).

    Positions 0..n-1 of the lasso, succ(n-1) = len(prefix). Until is the least fixpoint of
    S = right ∪ (left ∩ pre(S)) over the finite position set.
    """
    word = list(prefix) + list(loop)
    n = len(word)
    succ = [i + 1 if i + 1 < n else len(prefix) for i in range(n)]
    bit = {p: i for i, p in enumerate(aps)}

    def ev(g):
        if isinstance(g, Const):
            return [g.value] * n
        if isinstance(g, Prop):
            return [bool(word[i] >> bit[g.name] & 1) for i in range(n)]
        if isinstance(g, NotProp):
            return [not bool(word[i] >> bit[g.name] & 1) for i in range(n)]
        if isinstance(g, And):
            vals = [ev(x) for x in g.args]
            return [all(v[i] for v in vals) for i in range(n)]
        if isinstance(g, Or):
            vals = [ev(x) for x in g.args]
            return [any(v[i] for v in vals) for i in range(n)]
        if isinstance(g, Next):
            v = ev(g.arg)
            return [v[succ[i]] for i in range(n)]
        if isinstance(g, Until):
            left, right = ev(g.left), ev(g.right)
            s = list(right)
            for _ in range(n + 1):
                s = [right[i] or (left[i] and s[succ[i]]) for i in range(n)]
            return s
        raise TypeError(g)

    return ev(f)[0]


def lassos(n_letters, max_prefix=2, max_loop=2):
    letters = range(n_letters)
    for lp in range(max_prefix + 1):
        for lv in range(1, max_loop + 1):
            for u in itertools.product(letters, repeat=lp):
                for v in itertools.product(letters, repeat=lv):
                    yield u, v


def test_evaluator_sanity():
    # hand-checked values, so that a broken evaluator cannot make the comparison vacuous
    aps = ("a", "b")
    A, B = 1, 2
    assert lasso_holds(parse("F b"), (A, A), (B,), aps)
    assert not lasso_holds(parse("F b"), (), (A,), aps)
    assert lasso_holds(parse("a U b"), (A, A), (B,), aps)
    assert not lasso_holds(parse("a U b"), (A, 0), (B,), aps)
    assert lasso_holds(parse("X X b"), (A, 0), (B,), aps)
    assert not lasso_holds(parse("X b"), (A, 0), (B,), aps)
    assert lasso_holds(parse("F (a & X b)"), (0,), (A, B), aps)


@pytest.mark.parametrize("text", FORMULAS)
def test_against_semantics(text):
    f = parse(text)
    aps = ("a", "b", "c") if "p1" not in text else ("p1", "p2")
    dfa = formula_to_dfa(f, aps)
    n_true = 0
    for u, v in lassos(1 << len(aps)):
        expected = lasso_holds(f, u, v, aps)
        assert dfa.accepts_lasso(u, v) == expected, (text, u, v)
        n_true += expected
    # finite-word acceptance implies satisfaction of every continuation
    for w in itertools.product(range(1 << len(aps)), repeat=2):
        if dfa.accepts(w):
            assert all(lasso_holds(f, w, (x,), aps) for x in range(1 << len(aps)))


@pytest.mark.parametrize("text", FORMULAS)
def test_structure(text):
    aps = ("a", "b", "c", "p1", "p2")
    dfa = formula_to_dfa(text, aps)
    delta = dfa.delta_tensor()
    assert delta.shape == (dfa.n_states, 1 << len(aps)) and delta.dtype == torch.long
    assert dfa.initial == 0 and len(dfa.accepting) == len(dfa.labels) == dfa.n_states
    assert int(delta.min()) >= 0 and int(delta.max()) < dfa.n_states
    assert sum(dfa.accepting) <= 1
    for q in range(dfa.n_states):
        if dfa.accepting[q]:
            assert (delta[q] == q).all()
    if dfa.sink is not None:
        assert not dfa.accepting[dfa.sink]
        assert (delta[dfa.sink] == dfa.sink).all()
        assert dfa.labels[dfa.sink] == "false"
    # every state is reachable from q0, and every non-sink state can reach acceptance
    reach, frontier = {0}, [0]
    while frontier:
        q = frontier.pop()
        for t in delta[q].tolist():
            if t not in reach:
                reach.add(t)
                frontier.append(t)
    assert reach == set(range(dfa.n_states))
    good = {q for q in range(dfa.n_states) if dfa.accepting[q]}
    changed = True
    while changed:
        changed = False
        for q in range(dfa.n_states):
            if q not in good and any(t in good for t in delta[q].tolist()):
                good.add(q)
                changed = True
    traps = set(range(dfa.n_states)) - good
    assert traps == ({dfa.sink} if dfa.sink is not None else set())


@pytest.mark.parametrize("text, n_states, has_sink", [
    ("!p2 U p1", 3, True),
    ("F a & F b", 4, False),
    ("a & !a", 1, True),
    ("X true", 1, False),
    ("F a | X F a", 2, False),  # language-equivalent states are merged
    ("X a", 4, True),
])
def test_state_counts(text, n_states, has_sink):
    dfa = formula_to_dfa(text)
    assert dfa.n_states == n_states
    assert (dfa.sink is not None) == has_sink
    # the states a value iteration updates: by their definition, state by state
    active = [q for q in range(dfa.n_states) if not dfa.accepting[q] and q != dfa.sink]
    assert dfa.n_active == len(active)


def test_reach_avoid_transitions():
    dfa = formula_to_dfa("!p2 U p1", ["p1", "p2"])
    acc, sink = dfa.accepting.index(True), dfa.sink
    # letters: 0 = {}, 1 = {p1}, 2 = {p2}, 3 = {p1, p2}
    assert [dfa.step(0, x) for x in range(4)] == [0, acc, sink, acc]
    assert dfa.labels[0] == "!p2 U p1"
    assert dfa.accepts([0, 0, 1]) and not dfa.accepts([0, 2, 1]) and not dfa.accepts([])


def test_sink_at_start():
    dfa = formula_to_dfa("a & !a")
    assert dfa.sink == 0 and dfa.accepting == (False,)


def test_extra_aps_are_ignored_and_bit_order_respected():
    small = formula_to_dfa("!p2 U p1", ["p1", "p2"])
    big = formula_to_dfa("!p2 U p1", ["p2", "z", "p1"])  # bits: p2=1, z=2, p1=4
    for letter in range(8):
        p2, p1 = letter & 1, letter >> 2 & 1
        assert small.accepting[small.step(0, p1 | p2 << 1)] == big.accepting[big.step(0, letter)]
        assert (small.sink == small.step(0, p1 | p2 << 1)) == (big.sink == big.step(0, letter))


def test_errors():
    with pytest.raises(InputError, match="spec.formula") as info:
        formula_to_dfa("a U b", ["a"])
    assert "b" in info.value.reason
    with pytest.raises(InputError, match="spec.formula"):
        formula_to_dfa("a", ["a", "a"])
    with pytest.raises(InputError, match="spec.formula"):
        formula_to_dfa("a", [f"p{i}" for i in range(MAX_APS)] + ["a"])
    with pytest.raises(InputError, match="spec.formula"):
        formula_to_dfa("G a")
    dfa = formula_to_dfa("a")
    with pytest.raises(InputError):
        dfa.step(0, 2)
    with pytest.raises(InputError):
        dfa.accepts_lasso([1], [])


def test_state_cap(monkeypatch):
    import ssr_torch.spec.dfa as dfa_mod
    monkeypatch.setattr(dfa_mod, "MAX_STATES", 3)
    with pytest.raises(InputError, match="exceeds 3 states"):
        dfa_mod.formula_to_dfa("X X X a")


# ---- finite words: accepted ⇔ good prefix (every continuation satisfies) ---------------------

GOOD_PREFIX_FORMULAS = [
    "X a | X !a",  # valid: accepted before any letter
    "X X a | X X !a",
    "a U b | X !b",  # valid after one letter
    "X (a | !b) | X (b & !a)",
    "F a",
    "a U b",
    "X a & F b",
    "(a | X b) U X !a",
    "F (a & X !a) | X X a",
    "!a U (b | X a)",
    "a & X (b | X !b)",
    "X a | X X !a",
]


def lasso_witness(f, word, aps, max_prefix=2, max_loop=2):
    """A lasso continuation word·u·v^ω violating f, or None if none of the small ones does."""
    for u, v in lassos(1 << len(aps), max_prefix, max_loop):
        if not lasso_holds(f, tuple(word) + u, v, aps):
            return u, v
    return None


@pytest.mark.parametrize("text", GOOD_PREFIX_FORMULAS)
def test_finite_acceptance_is_good_prefix(text):
    """dfa.accepts(w) ⇔ w is a good prefix, by brute force over lasso continuations.

    Accepted: every small continuation satisfies f (a violating one would disprove it).
    Rejected: a violating continuation is exhibited (so w is provably not a good prefix; an
    automaton that accepts one step late fails here, e.g. on "X a | X !a").
    """
    f = parse(text)
    aps = ("a", "b")
    dfa = formula_to_dfa(f, aps)
    for n in range(4):
        for w in itertools.product(range(4), repeat=n):
            witness = lasso_witness(f, w, aps)
            assert dfa.accepts(w) == (witness is None), (text, w, witness)


def test_valid_states_accept_at_once():
    # after the letter {a}, "a U b | X !b" leaves "!b | a U b", which is valid: accepting
    dfa = formula_to_dfa("a U b | X !b", ["a", "b"])
    assert dfa.accepting[dfa.step(0, 1)] and dfa.labels[dfa.step(0, 1)] == "true"
    assert not dfa.accepting[0] and not dfa.accepting[dfa.step(0, 0)]  # {} leaves "!b"
    # the formula itself is valid: one accepting state, no sink
    dfa = formula_to_dfa("X a | X !a")
    assert dfa.n_states == 1 and dfa.accepting == (True,) and dfa.sink is None
    assert dfa.accepts([])


@pytest.mark.parametrize("text", FORMULAS + GOOD_PREFIX_FORMULAS
                         + ["F[<=3] a & F[<=2] b | G[<=2] c", "G[<=2] (a | b) & F[<=2] (a & b)",
                            "F[<=2] a | X F[<=1] a", "(a U[<=2] b) | X[2] (c U b)"])
def test_minimal(text):
    """Every two states are distinguished by some word (pair fixpoint), so Q is minimal."""
    aps = ("p1", "p2") if "p1" in text else ("a", "b", "c")
    dfa = formula_to_dfa(text, aps)
    n = dfa.n_states
    dist = {(p, q) for p in range(n) for q in range(n) if dfa.accepting[p] != dfa.accepting[q]}
    changed = True
    while changed:
        changed = False
        for p, q in itertools.product(range(n), repeat=2):
            if (p, q) not in dist and any((dfa.delta[p][x], dfa.delta[q][x]) in dist
                                          for x in range(dfa.n_letters)):
                dist.add((p, q))
                changed = True
    assert all((p, q) in dist for p in range(n) for q in range(n) if p != q)


def test_long_counter_chain():
    # F[<=2000] a: 2001 counter states, true and the sink (Moore's rounds were O(n²) here)
    dfa = formula_to_dfa("F[<=2000] a")
    assert dfa.n_states == 2003 and dfa.accepts([0] * 2000 + [1])
    assert not dfa.accepts([0] * 2001 + [1])
