"""Bounded operators F[<=k], G[<=k], U[<=k], X[k] (DESIGN §9): parser, DFA and value iteration.

The reference is an independent semantics evaluator on lasso words u·v^ω written from the
definitions (not from the unrolling that the DFA uses).
"""

import itertools
import re

import numpy as np
import pytest
import torch

from ssr_torch import robust_value_iteration
from ssr_torch.errors import InputError
from ssr_torch.kernels import Kernel
from ssr_torch.spec import letter_masks, successor_masks
from ssr_torch.spec.dfa import formula_to_dfa
from ssr_torch.spec.formula import (TRUE, And, Const, Globally, Next, NotProp, Or, Prop, Until,
                                    parse)

APS = ("a", "b")


def holds(f, prefix, loop, aps=APS):
    """Truth of f at position 0 of prefix·loop^ω (letters are bitmasks over aps)."""
    word = list(prefix) + list(loop)
    n = len(word)
    succ = [i + 1 if i + 1 < n else len(prefix) for i in range(n)]

    def later(i, k):  # the position k steps after i
        for _ in range(k):
            i = succ[i]
        return i

    def ev(g):
        if isinstance(g, Const):
            return [g.value] * n
        if isinstance(g, (Prop, NotProp)):
            has = [bool(word[i] >> aps.index(g.name) & 1) for i in range(n)]
            return has if isinstance(g, Prop) else [not h for h in has]
        if isinstance(g, (And, Or)):
            vals = [ev(x) for x in g.args]
            comb = all if isinstance(g, And) else any
            return [comb(v[i] for v in vals) for i in range(n)]
        if isinstance(g, Next):
            v = ev(g.arg)
            return [v[later(i, g.steps)] for i in range(n)]
        if isinstance(g, Globally):
            v = ev(g.arg)
            return [all(v[later(i, j)] for j in range(g.bound + 1)) for i in range(n)]
        if isinstance(g, Until):
            left, right = ev(g.left), ev(g.right)
            # j ranges over 0..bound, or over n + len(loop) steps (enough on a lasso) if unbounded
            top = g.bound if g.bound is not None else 2 * n
            return [any(right[later(i, j)] and all(left[later(i, l)] for l in range(j))
                        for j in range(top + 1)) for i in range(n)]
        raise TypeError(g)

    return ev(f)[0]


def horizon(f):
    """Positions beyond which a bounded formula's truth does not look (None if unbounded)."""
    if isinstance(f, (Const, Prop, NotProp)):
        return 0
    if isinstance(f, (And, Or)):
        hs = [horizon(x) for x in f.args]
        return None if None in hs else max(hs)
    inner = [horizon(x) for x in ((f.left, f.right) if isinstance(f, Until) else (f.arg,))]
    k = f.steps if isinstance(f, Next) else f.bound
    return None if None in inner or k is None else k + max(inner)


def test_evaluator_by_hand():
    A, B = 1, 2
    assert holds(parse("F[<=2] b"), (A, A, B), (0,))
    assert not holds(parse("F[<=1] b"), (A, A, B), (0,))
    assert holds(parse("G[<=2] a"), (A, A, A), (0,))
    assert not holds(parse("G[<=3] a"), (A, A, A), (0,))
    assert holds(parse("a U[<=2] b"), (A, A, B), (0,))
    assert not holds(parse("a U[<=2] b"), (A, 0, B), (0,))
    assert holds(parse("X[3] b"), (0, 0, 0, B), (0,)) and not holds(parse("X[2] b"), (0, 0, 0, B), (0,))
    assert holds(parse("a U b"), (A,), (A, B)) and not holds(parse("F b"), (), (A,))


BOUNDED = [
    "F[<=2] a",
    "G[<=2] a",
    "a U[<=2] b",
    "X[2] a",
    "X[0] a",
    "F[<=0] a | G[<=0] b",
    "G[<=3] !b",
    "F[<=1] a & G[<=2] b",
    "G[<=2] (a | X b)",
    "!a U[<=3] (b & X a)",
    "G[<=1] F[<=1] a",
    "F[<=1] G[<=1] a",
    "X[2] a | X[2] !a",  # valid: accepted before any letter
    "(a U[<=1] b) U[<=2] X[1] a",
]


@pytest.mark.parametrize("text", BOUNDED)
def test_finite_words_against_brute_force(text):
    """dfa.accepts(w) ⇔ every continuation satisfies f, for all words of length ≤ horizon + 2.

    The truth of f depends only on the first horizon + 1 letters, so "every continuation" is
    a finite enumeration of the missing letters (the tail after them is irrelevant).
    """
    f = parse(text)
    h = horizon(f)
    assert h is not None and h <= 4
    dfa = formula_to_dfa(f, APS)
    for n in range(h + 3):
        for w in itertools.product(range(4), repeat=n):
            good = all(holds(f, w + u, (0,))
                       for u in itertools.product(range(4), repeat=max(0, h + 1 - n)))
            assert dfa.accepts(w) == good, (text, w)


@pytest.mark.parametrize("text", BOUNDED + ["F (a & G[<=2] b)", "G[<=2] a U b",
                                             "F[<=2] a | F b", "a U (X[2] b)"])
def test_lassos_against_semantics(text):
    f = parse(text)
    dfa = formula_to_dfa(f, APS)
    for lp in range(3):
        for lv in (1, 2):
            for u in itertools.product(range(4), repeat=lp):
                for v in itertools.product(range(4), repeat=lv):
                    assert dfa.accepts_lasso(u, v) == holds(f, u, v), (text, u, v)


def same_language(f, g, length=5):
    d1, d2 = formula_to_dfa(f, APS), formula_to_dfa(g, APS)
    return all(d1.accepts(w) == d2.accepts(w)
               for n in range(length + 1) for w in itertools.product(range(4), repeat=n))


def test_design_unrolling():
    # DESIGN §9's equivalences, X[k] as k nested X, and the bound-0 cases
    assert same_language("F[<=2] a", "a | X (a | X a)")
    assert same_language("G[<=2] a", "a & X (a & X a)")
    assert same_language("a U[<=2] b", "b | (a & X (b | (a & X b)))")
    assert same_language("X[3] a", "X X X a") and same_language("X[2] X[1] a", "X[3] a")
    assert parse("X[0] a") == Prop("a") and parse("X[0] (a U b)") == parse("a U b")
    assert parse("F[<=0] a") == Prop("a") and parse("G[<=0] a") == Prop("a")
    assert parse("a U[<=0] b") == Prop("b")
    assert parse("X[1] a") == parse("X a") == Next(Prop("a"))
    assert parse("F[<=3] a") == Until(TRUE, Prop("a"), 3)
    # G[<=k] needs k + 1 letters: G[<=2] a accepts aaa, not aa
    dfa = formula_to_dfa("G[<=2] a")
    assert dfa.accepts([1, 1, 1]) and not dfa.accepts([1, 1]) and not dfa.accepts([1, 0, 1])
    assert formula_to_dfa("F[<=3] a").n_states == 6  # 4 counters, true, sink


@pytest.mark.parametrize("text", ["F[<=3] a", "G[<=5] safe", "a U[<=2] b", "X[4] a",
                                  "F[<=2] (a & G[<=1] b) | X[2] c", "a U[<=1] b U[<=2] c"])
def test_round_trip(text):
    f = parse(text)
    assert str(f) == text and parse(str(f)) == f


# (text, column, words of the reason)
BAD_BOUNDS = [
    ("F[<=-1] a", 5, "non-negative"),
    ("G[<=-3] a", 5, "non-negative"),
    ("F[<=1.5] a", 5, "non-negative integer"),
    ("a U[<=k] b", 7, "non-negative integer"),
    ("X[2.0] a", 3, "non-negative integer"),
    ("X[-1] a", 3, "non-negative"),
    ("F[<=] a", 5, "missing bound"),
    ("G[] a", 2, "missing bound"),
    ("a U[ <=  ] b", 10, "missing bound"),
    ("F[3] a", 2, "F[<=k]"),
    ("X[<=3] a", 2, "X[k]"),
    ("F[<=3 a", 2, "unclosed"),
    ("F[<=99999999] a", 5, "exceeds"),
    ("G a", 1, "not co-safe"),
    ("a & G (b)", 5, "not co-safe"),
    ("a [2]", 3, "unexpected"),
]


@pytest.mark.parametrize("text, col, word", BAD_BOUNDS)
def test_bad_bounds(text, col, word):
    with pytest.raises(InputError) as info:
        parse(text)
    err = info.value
    assert err.field == "spec.formula" and "\n" not in str(err)
    assert word in err.reason
    assert re.search(r"at column (\d+)", err.reason).group(1) == str(col)


# ---- G[<=5] safe on a 1-D chain against the hand-computed product ----------------------------


class MatrixKernel(Kernel):
    """A test double: the kernel of an explicit matrix P [U, N, N] (as in test_synthesis)."""

    def __init__(self, P):
        self.matrix = torch.as_tensor(P, dtype=torch.float64)
        self.n_inputs, self.n_cells = self.matrix.shape[0], self.matrix.shape[1]
        self.dtype, self.device = torch.float64, torch.device("cpu")
        self.lost_mass_max, self.terms_per_row = 0.0, self.n_cells

    def prepare(self, values):
        return values

    def gather(self, prepared, inputs, cells=slice(None)):
        return torch.einsum("unj,lj->lun", self.matrix[inputs, cells], prepared)


# cells 0..6 safe, 7 unsafe (absorbing); from n ≤ 6 one input moves to n + 1 with probability
# p_n, the rest of the mass leaves the grid
P_MOVE = [0.9, 0.8, 0.95, 0.7, 0.85, 0.6, 0.75]


def chain(text):
    P = np.zeros((1, 8, 8))
    for n, pn in enumerate(P_MOVE):
        P[0, n, n + 1] = pn
    P[0, 7, 7] = 1.0
    dfa = formula_to_dfa(text, ["safe"])
    status = torch.tensor([[2] * 7 + [0]], dtype=torch.int8)  # ε = 0: MUST / NONE
    return MatrixKernel(P), dfa, successor_masks(dfa, letter_masks(status))


@pytest.mark.parametrize("delta", [0.0, 0.01])
def test_g5_safe_on_a_chain(delta):
    kernel, dfa, succ = chain("G[<=5] safe")
    res = robust_value_iteration(kernel, succ, torch.tensor(dfa.accepting),
                                 torch.tensor(delta, dtype=torch.float64), initial=dfa.initial,
                                 sink=dfa.sink, tol=1e-14, max_iter=100)
    assert res.converged and res.iterations <= 7  # a 5-step task
    s = res.satisfaction[0].numpy()
    # x0 = n is read first; x1..x5 = n+1..n+5 must be safe: 5 moves, δ paid at each
    for n in range(8):
        expected = 0.0
        if n + 5 <= 6:
            v = 1.0
            for pn in reversed(P_MOVE[n:n + 5]):
                v = max(pn * v - delta, 0.0)
            expected = v
        assert s[n] == pytest.approx(expected, abs=1e-12), n
    if delta == 0:
        assert s[0] == pytest.approx(0.9 * 0.8 * 0.95 * 0.7 * 0.85, abs=1e-12)
    # from cell 0, G[<=6] ends on cell 6 (safe); G[<=7] needs cell 7 to be safe
    for k, expected in ((6, float(np.prod(P_MOVE[:6]))), (7, 0.0)):
        kernel, dfa, succ = chain(f"G[<={k}] safe")
        res = robust_value_iteration(kernel, succ, torch.tensor(dfa.accepting),
                                     torch.tensor(0.0, dtype=torch.float64), initial=dfa.initial,
                                     sink=dfa.sink, tol=1e-14, max_iter=100)
        assert res.satisfaction[0, 0].item() == pytest.approx(expected, abs=1e-12)


def test_valid_formula_costs_no_delta():
    """Issue 11.7: "X safe | X !safe" holds on every path, so S = 1 (was P(stay) − δ)."""
    kernel, dfa, succ = chain("X safe | X !safe")
    res = robust_value_iteration(kernel, succ, torch.tensor(dfa.accepting),
                                 torch.tensor(0.05, dtype=torch.float64), initial=dfa.initial,
                                 sink=dfa.sink, tol=1e-14, max_iter=100)
    assert (res.satisfaction[0] == 1.0).all()
