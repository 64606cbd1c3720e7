"""scLTL → DFA by formula progression (DESIGN §5; paper Def. "Deterministic finite automaton").

A state is a normalised formula (what remains to be satisfied); reading letter α moves φ to
prog(φ, α). States are memoised in a canonical form, the minimal DNF over the temporal
subformulas of the input (Prop, !Prop, X·, ·U·, and the bounded X[k], U[<=k], G[<=k] with their
counters k decreasing), so the state set is finite. State 0 is the
formula itself, before any letter: the paper's DFA reads the label of x0 first
(S(x0) = min over q̄0 ∈ τ̄(q0, x0)). A state is accepting iff its formula is valid (equivalent
to ``true``: every path from it reaches ``true``, e.g. ``!a | a``), so a finite word is accepted
as soon as it is a good prefix; the accepting states are merged into one absorbing state. Every
non-accepting state that cannot reach it is merged into one absorbing ``sink``. Finally,
language-equivalent states are merged (Moore partition refinement), so Q is minimal.

The alphabet is 2^AP, a letter is an int bitmask over ``aps``: bit i set ⇔ ``aps[i]`` holds.
For a co-safe formula an infinite word satisfies φ iff some finite prefix drives the DFA to the
accepting state, so :meth:`DFA.accepts_lasso` decides ω-word satisfaction exactly.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional, Sequence, Union

import torch

from ssr_torch.errors import InputError
from ssr_torch.spec.formula import (FALSE, TRUE, And, Const, Formula, Globally, Next, NotProp, Or,
                                    Prop, Until, atoms, parse)

__all__ = ["DFA", "formula_to_dfa", "normalise", "progress", "MAX_STATES", "MAX_APS"]

FIELD = "spec.formula"
MAX_STATES = 10_000
MAX_APS = 16


# --------------------------------------------------------------------------------------------
# Normalisation and progression.


def _mk_junction(kind: type, args: Sequence[Formula]) -> Formula:
    """Normalised n-ary And / Or of already-normalised ``args``.

    Flattens nested same-kind nodes, drops units (true for And, false for Or), short-circuits
    on the zero, recognises complementary literals (p & !p = false, p | !p = true), removes
    duplicates, applies absorption (a & (a | b) = a; (a | b) & (a | b | c) = a | b, and duals)
    and sorts by ``str`` so equal sets give equal formulas.
    """
    unit, zero = (TRUE, FALSE) if kind is And else (FALSE, TRUE)
    dual = Or if kind is And else And
    flat: set[Formula] = set()
    for a in args:
        for b in (a.args if isinstance(a, kind) else (a,)):
            if b == zero:
                return zero
            if b != unit:
                flat.add(b)
    for b in flat:
        if isinstance(b, Prop) and NotProp(b.name) in flat:
            return zero
    # absorption: drop a dual node d if another member c satisfies c ∈ d.args or c.args ⊂ d.args
    kept = set(flat)
    for d in flat:
        if not isinstance(d, dual):
            continue
        dset = set(d.args)
        for c in flat:
            if c is d or c == d:
                continue
            if c in dset or (isinstance(c, dual) and set(c.args) < dset):
                kept.discard(d)
                break
    if not kept:
        return unit
    if len(kept) == 1:
        return next(iter(kept))
    return kind(tuple(sorted(kept, key=str)))


def normalise(f: Formula) -> Formula:
    """A simplified, semantically equivalent form of ``f`` (on infinite words).

    Besides the Boolean rules of :func:`_mk_junction`: a U true = true, a U false = false,
    false U b = b, a U a = a (bounded or not), X true = true, X false = false,
    X[j] X[k] a = X[j+k] a, G[<=k] true = true, G[<=k] false = false, and the bound-0 cases
    a U[<=0] b = b, G[<=0] a = a, X[0] a = a (DESIGN §9).
    """
    if isinstance(f, (Const, Prop, NotProp)):
        return f
    if isinstance(f, (And, Or)):
        return _mk_junction(type(f), [normalise(a) for a in f.args])
    if isinstance(f, Until):
        left, right = normalise(f.left), normalise(f.right)
        if right in (TRUE, FALSE) or left == FALSE or left == right or f.bound == 0:
            return right
        return Until(left, right, f.bound)
    if isinstance(f, Next):
        arg = normalise(f.arg)
        if isinstance(arg, Const) or f.steps == 0:
            return arg
        return Next(arg.arg, arg.steps + f.steps) if isinstance(arg, Next) else Next(arg, f.steps)
    if isinstance(f, Globally):
        arg = normalise(f.arg)
        return arg if isinstance(arg, Const) or f.bound == 0 else Globally(arg, f.bound)
    raise TypeError(f"not a formula: {f!r}")


# A progressed formula is kept in canonical form: a minimal DNF over "temporal atoms" (Prop,
# NotProp, Next, Until, Globally nodes of the normalised input), i.e. a frozenset of terms, each
# a frozenset of atoms.
# Every atom that progression creates is a subformula of the input, up to a smaller counter of a
# bounded operator, so there are finitely many
# minimal DNFs and the exploration terminates; equal Boolean functions of the atoms get equal keys.
Dnf = frozenset  # frozenset[frozenset[Formula]]
_D_TRUE: Dnf = frozenset({frozenset()})
_D_FALSE: Dnf = frozenset()


def _consistent(term: frozenset) -> bool:
    return not any(isinstance(a, Prop) and NotProp(a.name) in term for a in term)


def _minimal(terms: set) -> Dnf:
    """Drop contradictory terms (p & !p) and terms that contain another term (absorption)."""
    terms = {t for t in terms if _consistent(t)}
    return frozenset(t for t in terms if not any(o < t for o in terms))


def _d_or(a: Dnf, b: Dnf) -> Dnf:
    return _minimal(set(a) | set(b))


def _d_and(a: Dnf, b: Dnf) -> Dnf:
    return _minimal({s | t for s in a for t in b})


def to_dnf(f: Formula) -> Dnf:
    """Minimal DNF of ``f`` over its temporal atoms (And/Or/Const are expanded)."""
    if isinstance(f, Const):
        return _D_TRUE if f.value else _D_FALSE
    if isinstance(f, And):
        out = _D_TRUE
        for a in f.args:
            out = _d_and(out, to_dnf(a))
        return out
    if isinstance(f, Or):
        out = _D_FALSE
        for a in f.args:
            out = _d_or(out, to_dnf(a))
        return out
    return frozenset({frozenset({f})})


def from_dnf(d: Dnf) -> Formula:
    """The formula ``OR_terms AND_atoms`` of a DNF (deterministic order, by ``str``)."""
    terms = sorted((next(iter(t)) if len(t) == 1 else And(tuple(sorted(t, key=str))) for t in d),
                   key=str)
    if not terms:
        return FALSE
    if terms == [And(())]:
        return TRUE
    return terms[0] if len(terms) == 1 else Or(tuple(terms))


class _Progressor:
    """prog(·, α) on DNFs, memoised per (atom, letter)."""

    def __init__(self) -> None:
        self.memo: dict = {}

    def atom(self, f: Formula, letter: frozenset) -> Dnf:
        key = (f, letter)
        if key not in self.memo:
            if isinstance(f, Prop):
                out = _D_TRUE if f.name in letter else _D_FALSE
            elif isinstance(f, NotProp):
                out = _D_FALSE if f.name in letter else _D_TRUE
            elif isinstance(f, Next):
                out = to_dnf(f.arg if f.steps == 1 else Next(f.arg, f.steps - 1))
            elif isinstance(f, Until):
                # the bounded forms unroll their counter: the remainder has bound k − 1
                rest = f if f.bound is None else normalise(Until(f.left, f.right, f.bound - 1))
                out = _d_or(self.dnf(to_dnf(f.right), letter),
                            _d_and(self.dnf(to_dnf(f.left), letter), to_dnf(rest)))
            elif isinstance(f, Globally):
                rest = normalise(Globally(f.arg, f.bound - 1))
                out = _d_and(self.dnf(to_dnf(f.arg), letter), to_dnf(rest))
            else:
                raise TypeError(f"not a temporal atom: {f!r}")
            self.memo[key] = out
        return self.memo[key]

    def dnf(self, d: Dnf, letter: frozenset) -> Dnf:
        out = _D_FALSE
        for term in d:
            t = _D_TRUE
            for a in term:
                t = _d_and(t, self.atom(a, letter))
                if not t:
                    break
            out = _d_or(out, t)
            if out == _D_TRUE:
                break
        return out


def progress(f: Formula, letter: frozenset[str]) -> Formula:
    """prog(f, α), α the set of APs that hold; the result is normalised (minimal DNF).

    prog(p) = [p ∈ α]; prog(!p) = [p ∉ α]; prog distributes over & and |; prog(X a) = a,
    prog(X[k] a) = X[k-1] a; prog(a U b) = prog(b) | (prog(a) & (a U b)),
    prog(a U[<=k] b) = prog(b) | (prog(a) & a U[<=k-1] b), prog(G[<=k] a) = prog(a) & G[<=k-1] a
    (bound 0: see :func:`normalise`). Then w ⊨ f iff w[1:] ⊨ prog(f, w0).
    """
    return from_dnf(_Progressor().dnf(to_dnf(normalise(f)), frozenset(letter)))


# --------------------------------------------------------------------------------------------
# The automaton.


@dataclass(frozen=True)
class DFA:
    """Deterministic finite automaton A = (Q, q0, 2^AP, F, τ) (paper Def. DFA).

    Attributes:
        aps: atomic propositions; letter bit i ⇔ ``aps[i]`` holds.
        n_states: Q.
        initial: q0 (always 0, the formula before any letter).
        delta: τ as a tuple of Q rows of 2^len(aps) successor indices.
        accepting: length-Q flags of F (at most one state, absorbing, label "true").
        sink: index of the absorbing rejecting trap, or None if every state can still accept.
        labels: the remaining formula of each state, for display (sink: "false").
    """

    aps: tuple[str, ...]
    n_states: int
    initial: int
    delta: tuple[tuple[int, ...], ...]
    accepting: tuple[bool, ...]
    sink: Optional[int]
    labels: tuple[str, ...]

    @property
    def n_letters(self) -> int:
        """|Σ| = 2^len(aps)."""
        return 1 << len(self.aps)

    @property
    def n_active(self) -> int:
        """States that are neither accepting nor the sink: those a value iteration updates."""
        sink = self.sink is not None and not self.accepting[self.sink]
        return self.n_states - sum(self.accepting) - int(sink)

    def delta_tensor(self, device: Union[torch.device, str, None] = None) -> torch.Tensor:
        """τ as a LongTensor of shape [Q, 2^len(aps)] on ``device``."""
        return torch.tensor(self.delta, dtype=torch.long, device=device).reshape(
            self.n_states, self.n_letters)

    def accepting_tensor(self, device: Union[torch.device, str, None] = None) -> torch.Tensor:
        """1_F as a BoolTensor of shape [Q]."""
        return torch.tensor(self.accepting, dtype=torch.bool, device=device)

    def step(self, q: int, letter: int) -> int:
        """τ(q, letter)."""
        if not 0 <= q < self.n_states:
            raise InputError("spec.word", f"state {q} is not in 0..{self.n_states - 1}")
        if not 0 <= letter < self.n_letters:
            raise InputError("spec.word", f"letter {letter} is not in 0..{self.n_letters - 1}")
        return self.delta[q][letter]

    def run(self, word: Sequence[int], q: Optional[int] = None) -> int:
        """State reached from ``q`` (default q0) after reading ``word``."""
        q = self.initial if q is None else q
        for a in word:
            q = self.step(q, int(a))
        return q

    def accepts(self, word: Sequence[int]) -> bool:
        """Finite-word acceptance: the state reached after the whole word is accepting.

        Accepting states are absorbing, so this equals "some prefix reaches F"; it holds iff
        the word is a good prefix (every continuation satisfies the formula).
        """
        return self.accepting[self.run(word)]

    def accepts_lasso(self, prefix: Sequence[int], loop: Sequence[int]) -> bool:
        """Whether the ω-word prefix·loop^ω satisfies the formula (loop must be non-empty)."""
        if len(loop) == 0:
            raise InputError("spec.word", "the loop of a lasso word must not be empty")
        q = self.run(prefix)
        for _ in range(self.n_states + 1):
            q = self.run(loop, q)
        return self.accepting[q]


def _check_aps(formula: Formula, aps: Optional[Sequence[str]]) -> tuple[str, ...]:
    used = atoms(formula)
    if aps is None:
        aps = used
    if isinstance(aps, str):
        raise InputError(FIELD, "aps must be a sequence of names, not a string")
    aps = tuple(aps)
    if len(set(aps)) != len(aps):
        raise InputError(FIELD, f"duplicate atomic propositions in {list(aps)}")
    missing = [p for p in used if p not in aps]
    if missing:
        raise InputError(FIELD, f"atomic propositions {missing} have no region "
                                f"(known: {list(aps)})")
    if len(aps) > MAX_APS:
        raise InputError(FIELD, f"{len(aps)} atomic propositions exceed the limit of {MAX_APS}")
    return aps


def _explore(init: Formula, used: tuple[str, ...]) -> tuple[list[Dnf], list[list[int]]]:
    """BFS over progressed formulas (minimal DNFs) on 2^used; returns states and transitions."""
    letters = [frozenset(p for i, p in enumerate(used) if a >> i & 1)
               for a in range(1 << len(used))]
    prog = _Progressor()
    start = to_dnf(init)
    index = {start: 0}
    states, rows = [start], []
    while len(rows) < len(states):
        f = states[len(rows)]
        row = []
        for alpha in letters:
            g = prog.dnf(f, alpha)
            if g not in index:
                if len(states) >= MAX_STATES:
                    raise InputError(FIELD, f"the automaton exceeds {MAX_STATES} states")
                index[g] = len(states)
                states.append(g)
            row.append(index[g])
        rows.append(row)
    return states, rows


def _valid_states(rows: list[list[int]], accepting: list[bool]) -> list[bool]:
    """States from which every infinite path reaches an accepting state (least fixpoint).

    For a DFA by progression this is exactly "the remaining formula is valid" (every ω-word
    satisfies it), i.e. the prefix read so far is a good prefix: if every path reaches F, every
    word satisfies the formula; conversely a satisfying word progresses to ``true`` after finitely
    many letters. Such a state, e.g. ``!a | a``, is equivalent to ``true``: accepting it at once
    is exact, not an approximation, and saves the δ of the steps it would otherwise still pay.
    Computed as the attractor of F: a state joins once all its successors have.
    """
    n = len(rows)
    valid = list(accepting)
    succ = [set(r) for r in rows]
    waiting = [len(succ[q]) for q in range(n)]  # successors not (yet) known to be valid
    preds: list[list[int]] = [[] for _ in range(n)]
    for q in range(n):
        for t in succ[q]:
            preds[t].append(q)
    stack = [q for q in range(n) if valid[q]]
    while stack:
        t = stack.pop()
        for q in preds[t]:
            waiting[q] -= 1
            if not valid[q] and waiting[q] == 0:
                valid[q] = True
                stack.append(q)
    return valid


def _reachable(rows: list[list[int]]) -> list[int]:
    """States reachable from state 0, in BFS order."""
    order, seen = [0], {0}
    for q in order:
        for t in rows[q]:
            if t not in seen:
                seen.add(t)
                order.append(t)
    return order


def _minimise(rows: list[list[int]], accepting: list[bool], trap: list[bool]) -> list[int]:
    """Hopcroft's partition refinement (O(|Σ| n log n); a bounded operator's counter makes a
    chain that Moore's rounds would split one state at a time). Returns the block of every
    state, blocks numbered in BFS order from state 0 (which must reach every state).
    """
    n, n_letters = len(rows), len(rows[0])
    inv: list[list[list[int]]] = [[[] for _ in range(n)] for _ in range(n_letters)]
    for q, row in enumerate(rows):
        for a, t in enumerate(row):
            inv[a][t].append(q)
    groups: dict = {}
    for q in range(n):
        groups.setdefault((accepting[q], trap[q]), set()).add(q)
    blocks = list(groups.values())
    block = [0] * n
    for b, members in enumerate(blocks):
        for q in members:
            block[q] = b
    waiting, queued = list(range(len(blocks))), [True] * len(blocks)
    while waiting:
        splitter = list(blocks[waiting[-1]])
        queued[waiting.pop()] = False
        for a in range(n_letters):
            hit: dict[int, list[int]] = {}
            for t in splitter:
                for q in inv[a][t]:
                    hit.setdefault(block[q], []).append(q)
            for b, inside in hit.items():
                if len(inside) == len(blocks[b]):
                    continue
                new = set(inside)
                blocks[b] -= new
                blocks.append(new)
                nb = len(blocks) - 1
                for q in new:
                    block[q] = nb
                # keep both halves waiting if b was; otherwise the smaller one suffices
                c = nb if queued[b] or len(new) <= len(blocks[b]) else b
                queued.append(False)
                queued[c] = True
                waiting.append(c)
    # renumber in BFS order from state 0 so that q0 = 0 and the numbering is deterministic
    order: dict[int, int] = {block[0]: 0}
    queue = [0]
    for q in queue:
        for t in rows[q]:
            if block[t] not in order:
                order[block[t]] = len(order)
                queue.append(t)
    return [order[b] for b in block]


def _refuse_unbounded(f) -> None:
    """A tree of :func:`~ssr_torch.spec.formula.parse_ltl` with an unbounded G has no DFA."""
    if isinstance(f, Globally) and f.bound is None:
        raise InputError("spec.formula", f"{f}: G (globally) is not co-safe: no DFA (G a & G F b "
                         "under a bounded noise: certificate=recurrence)")
    for child in getattr(f, "args", ()) or ():
        _refuse_unbounded(child)
    for name in ("arg", "left", "right"):
        if hasattr(f, name):
            _refuse_unbounded(getattr(f, name))


def formula_to_dfa(formula: Union[Formula, str], aps: Optional[Sequence[str]] = None) -> DFA:
    """Translate an scLTL formula (or its text) to a :class:`DFA` over 2^aps (DESIGN §5).

    Args:
        formula: parsed formula or text for :func:`~ssr_torch.spec.formula.parse`.
        aps: the atomic propositions, in bit order; a superset of the formula's atoms
            (default: ``atoms(formula)``). At most :data:`MAX_APS`.

    Raises:
        InputError("spec.formula", …): unknown APs, too many APs or more than MAX_STATES states.
    """
    if isinstance(formula, str):
        formula = parse(formula)
    _refuse_unbounded(formula)
    aps = _check_aps(formula, aps)
    used = atoms(formula)
    states, rows = _explore(normalise(formula), used)
    accepting = _valid_states(rows, [f == _D_TRUE for f in states])
    # accepting states become absorbing; drop what is then unreachable
    rows = [[q] * len(row) if accepting[q] else row for q, row in enumerate(rows)]
    keep = _reachable(rows)
    renum = {q: i for i, q in enumerate(keep)}
    states = [states[q] for q in keep]
    accepting = [accepting[q] for q in keep]
    rows = [[renum[t] for t in rows[q]] for q in keep]
    n = len(states)
    # co-reachability of the accepting state: reverse graph search
    can_accept = list(accepting)
    preds: list[set[int]] = [set() for _ in range(n)]
    for q, row in enumerate(rows):
        for t in row:
            preds[t].add(q)
    stack = [q for q in range(n) if accepting[q]]
    while stack:
        t = stack.pop()
        for q in preds[t]:
            if not can_accept[q]:
                can_accept[q] = True
                stack.append(q)
    trap = [not c for c in can_accept]
    block = _minimise(rows, accepting, trap)
    q_count = max(block) + 1
    # project every letter over `aps` onto the letter over `used`
    pos = [aps.index(p) for p in used]
    proj = [sum(((a >> j) & 1) << i for i, j in enumerate(pos)) for a in range(1 << len(aps))]
    rep = [0] * q_count
    seen = [False] * q_count
    for q in range(n):
        if not seen[block[q]]:
            seen[block[q]], rep[block[q]] = True, q
    delta = tuple(tuple(block[rows[rep[b]][proj[a]]] for a in range(1 << len(aps)))
                  for b in range(q_count))
    sink_blocks = {block[q] for q in range(n) if trap[q]}
    sink = sink_blocks.pop() if sink_blocks else None
    labels = tuple("false" if b == sink else "true" if accepting[rep[b]]
                   else str(from_dnf(states[rep[b]])) for b in range(q_count))
    return DFA(aps=aps, n_states=q_count, initial=0, delta=delta,
               accepting=tuple(accepting[rep[b]] for b in range(q_count)), sink=sink,
               labels=labels)


def spec_dfa(formula: str, regions) -> DFA:
    """The DFA of a specification whose atoms all have a region (``spec.formula``, DESIGN §5).

    Args:
        formula: the scLTL text.
        regions: name → region; every atom of the formula needs one.
    Raises:
        InputError: a parse error (``spec.formula``) or an atom without a region
            (``spec.regions``).
    """
    from ssr_torch.spec.formula import atoms, parse

    ast = parse(formula)
    aps = atoms(ast)
    missing = [p for p in aps if p not in regions]
    if missing:
        raise InputError("spec.regions", f"atomic proposition {missing[0]!r} has no region "
                         f"(defined: {sorted(regions)})")
    return formula_to_dfa(ast, aps)
