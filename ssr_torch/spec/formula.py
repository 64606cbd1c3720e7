"""scLTL formulas: abstract syntax and a parser (DESIGN §5; paper, "Temporal logic specification").

Grammar (loosest binding first)::

    formula := or
    or      := and  (('|' | '||') and)*
    and     := until (('&' | '&&') until)*
    until   := unary [('U' | 'U[<=k]') until]         (right-associative)
    unary   := ('!' | '~') unary | ('X' | 'X[k]' | 'F' | 'F[<=k]' | 'G[<=k]') unary | primary
    primary := AP | 'true' | 'false' | '(' formula ')'

Bounded operators (DESIGN §9), k a non-negative integer (at most :data:`MAX_BOUND`), positions
counted from the current one: ``F[<=k] a`` — a within the next k steps (a | X F[<=k-1] a);
``G[<=k] a`` — a at the current and the next k positions (a & X G[<=k-1] a);
``a U[<=k] b`` — b within k steps, a until then (b | (a & X (a U[<=k-1] b))); at k = 0 they are
``a``, ``a`` and ``b``. ``X[k] a`` is k nested X (``X[0] a`` is ``a``). All are co-safe.

An atomic proposition (AP) is an identifier ``[A-Za-z_][A-Za-z0-9_]*`` other than the keywords
``true false U X F G R W`` (so ``Fa`` and ``Xp`` are APs, not ``F a`` / ``X p``).
``F a`` is parsed as ``Until(TRUE, a)`` (paper: "F ψ is a shorthand for true U ψ").

Everything outside the syntactically co-safe fragment is refused with
:class:`~ssr_torch.errors.InputError` on field ``spec.formula``; the one-line reason names the
1-based column (character offset + 1) and quotes the text, e.g.
``"G (globally) is not co-safe at column 1 in 'G p1'"``. Refused: unbounded ``G``, ``R``, ``W``,
``->``/``=>``/``<->``/``<=>``, negation of a compound formula (``!(a & b)``, ``!X a``), unbalanced
parentheses, trailing input, an empty formula, unknown characters, and a bound that is
missing, negative, not an integer, too large or of the wrong form (``F[3]``, ``X[<=3]``).

Negation of a literal or a constant simplifies: ``!true`` → ``false``, ``!false`` → ``true``,
``!!p`` → ``p``, ``!(p)`` → ``!p``.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from typing import Optional, Union

from ssr_torch.errors import InputError

__all__ = [
    "Formula",
    "Const",
    "Prop",
    "NotProp",
    "And",
    "Or",
    "Until",
    "Next",
    "Globally",
    "TRUE",
    "FALSE",
    "KEYWORDS",
    "MAX_BOUND",
    "parse",
    "parse_ltl",
    "atoms",
    "is_ap_name",
]

FIELD = "spec.formula"
MAX_BOUND = 1_000_000

#: Identifiers that are not atomic propositions.
KEYWORDS = frozenset({"true", "false", "U", "X", "F", "G", "R", "W"})

_IDENT = re.compile(r"[A-Za-z_][A-Za-z0-9_]*")


def is_ap_name(name: str) -> bool:
    """True iff ``name`` is a valid atomic-proposition name (identifier, not a keyword)."""
    return isinstance(name, str) and _IDENT.fullmatch(name) is not None and name not in KEYWORDS


# --------------------------------------------------------------------------------------------
# Abstract syntax. Binding strength used by __str__: 0 = or, 1 = and, 2 = until, 3 = unary/atom.


@dataclass(frozen=True)
class Const:
    """The constant ``true`` or ``false``. Use :data:`TRUE` / :data:`FALSE`."""

    value: bool

    def __str__(self) -> str:
        return "true" if self.value else "false"


@dataclass(frozen=True)
class Prop:
    """Atomic proposition ``p``: holds at position i iff p ∈ ω_i."""

    name: str

    def __str__(self) -> str:
        return self.name


@dataclass(frozen=True)
class NotProp:
    """Negated atomic proposition ``!p`` (the only negation scLTL allows)."""

    name: str

    def __str__(self) -> str:
        return f"!{self.name}"


@dataclass(frozen=True)
class And:
    """Conjunction of ``args`` (a tuple of ≥ 2 formulas, in source order)."""

    args: tuple["Formula", ...]

    def __str__(self) -> str:
        return " & ".join(_wrap(a, 2) for a in self.args)


@dataclass(frozen=True)
class Or:
    """Disjunction of ``args`` (a tuple of ≥ 2 formulas, in source order)."""

    args: tuple["Formula", ...]

    def __str__(self) -> str:
        return " | ".join(_wrap(a, 1) for a in self.args)


@dataclass(frozen=True)
class Until:
    """``left U right``: right holds at some j ≥ i and left at every l ∈ {i, …, j−1}.

    With ``bound`` k (``left U[<=k] right``, ``F[<=k] right`` if left is true): also j ≤ i + k.
    """

    left: "Formula"
    right: "Formula"
    bound: Optional[int] = None

    def __str__(self) -> str:
        b = "" if self.bound is None else f"[<={self.bound}]"
        if self.left == TRUE:
            return f"F{b} {_wrap(self.right, 3)}"
        return f"{_wrap(self.left, 3)} U{b} {_wrap(self.right, 2)}"


@dataclass(frozen=True)
class Next:
    """``X arg`` (steps = 1) or ``X[steps] arg``: arg holds ``steps`` ≥ 1 positions later."""

    arg: "Formula"
    steps: int = 1

    def __str__(self) -> str:
        return f"X {_wrap(self.arg, 3)}" if self.steps == 1 else \
            f"X[{self.steps}] {_wrap(self.arg, 3)}"


@dataclass(frozen=True)
class Globally:
    """``G[<=bound] arg``: arg holds at positions i, i+1, …, i+bound (bounded, so co-safe);
    ``bound`` None (unbounded, not co-safe) only from :func:`parse_ltl`."""

    arg: "Formula"
    bound: Optional[int]

    def __str__(self) -> str:
        if self.bound is None:
            return f"G {_wrap(self.arg, 3)}"
        return f"G[<={self.bound}] {_wrap(self.arg, 3)}"


Formula = Union[Const, Prop, NotProp, And, Or, Until, Next, Globally]

TRUE = Const(True)
FALSE = Const(False)


def _strength(f: Formula) -> int:
    if isinstance(f, Or):
        return 0
    if isinstance(f, And):
        return 1
    if isinstance(f, Until) and f.left != TRUE:
        return 2
    return 3  # atoms, constants, !p, X a, F a, G[<=k] a


def _wrap(f: Formula, need: int) -> str:
    """``str(f)``, parenthesised unless f binds at least as tightly as ``need``."""
    return str(f) if _strength(f) >= need else f"({f})"


def atoms(formula: Formula) -> tuple[str, ...]:
    """Sorted unique names of the atomic propositions occurring in ``formula``."""
    found: set[str] = set()
    stack = [formula]
    while stack:
        f = stack.pop()
        if isinstance(f, (Prop, NotProp)):
            found.add(f.name)
        elif isinstance(f, (And, Or)):
            stack.extend(f.args)
        elif isinstance(f, Until):
            stack.extend((f.left, f.right))
        elif isinstance(f, (Next, Globally)):
            stack.append(f.arg)
    return tuple(sorted(found))


# --------------------------------------------------------------------------------------------
# Tokeniser and recursive-descent parser.

# (regex, kind); longest operators first.
_TOKENS = [
    (re.compile(r"<->|<=>"), "IFF"),
    (re.compile(r"->|=>"), "IMPLIES"),
    (re.compile(r"&&|&"), "AND"),
    (re.compile(r"\|\||\|"), "OR"),
    (re.compile(r"[!~]"), "NOT"),
    (re.compile(r"\("), "LPAR"),
    (re.compile(r"\)"), "RPAR"),
    (re.compile(r"\[[^\]]*\]?"), "BOUND"),  # checked by the operator it follows
    (_IDENT, "IDENT"),
]

_KEYWORD_KIND = {"true": "TRUE", "false": "FALSE", "U": "U", "X": "X", "F": "F",
                 "G": "G", "R": "R", "W": "W"}

_REFUSED = {
    "G": "G (globally) is not co-safe",
    "R": "R (release) is not co-safe",
    "W": "W (weak until) is not co-safe",
    "IMPLIES": "implication is not co-safe in general (write !a | b with a atomic)",
    "IFF": "equivalence is not co-safe in general",
}


@dataclass(frozen=True)
class _Tok:
    kind: str
    text: str
    col: int  # 1-based


class _Parser:
    def __init__(self, text: str, unbounded_g: bool = False) -> None:
        self.text = text
        self.toks = self._tokenise(text)
        self.i = 0
        self.unbounded_g = unbounded_g

    def fail(self, what: str, col: int) -> InputError:
        return InputError(FIELD, f"{what} at column {col} in {self.text!r}")

    def _tokenise(self, text: str) -> list[_Tok]:
        toks: list[_Tok] = []
        pos = 0
        while pos < len(text):
            if text[pos].isspace():
                pos += 1
                continue
            for rx, kind in _TOKENS:
                m = rx.match(text, pos)
                if m:
                    word = m.group(0)
                    if kind == "IDENT":
                        kind = _KEYWORD_KIND.get(word, "IDENT")
                    toks.append(_Tok(kind, word, pos + 1))
                    pos = m.end()
                    break
            else:
                raise self.fail(f"unknown character {text[pos]!r}", pos + 1)
        toks.append(_Tok("EOF", "", len(text) + 1))
        return toks

    @property
    def tok(self) -> _Tok:
        return self.toks[self.i]

    def unexpected(self, expecting: str) -> InputError:
        t = self.tok
        if t.kind in _REFUSED:
            return self.fail(_REFUSED[t.kind], t.col)
        if t.kind == "EOF":
            return self.fail(f"expected {expecting} but the input ended", t.col)
        return self.fail(f"expected {expecting} but found {t.text!r}", t.col)

    def parse(self) -> Formula:
        if not self.text.strip():
            raise self.fail("empty formula", 1)
        f = self.parse_or()
        if self.tok.kind == "RPAR":
            raise self.fail("unbalanced ')'", self.tok.col)
        if self.tok.kind != "EOF":
            if self.tok.kind in _REFUSED:
                raise self.unexpected("")
            raise self.fail(f"unexpected {self.tok.text!r} after a complete formula", self.tok.col)
        return f

    def parse_or(self) -> Formula:
        args = [self.parse_and()]
        while self.tok.kind == "OR":
            self.i += 1
            args.append(self.parse_and())
        return args[0] if len(args) == 1 else Or(tuple(args))

    def parse_and(self) -> Formula:
        args = [self.parse_until()]
        while self.tok.kind == "AND":
            self.i += 1
            args.append(self.parse_until())
        return args[0] if len(args) == 1 else And(tuple(args))

    def bound(self, op: _Tok, upto: bool) -> Optional[int]:
        """The bound after operator ``op``, if a ``[...]`` follows: ``[<=k]`` (upto) or ``[k]``."""
        t = self.tok
        if t.kind != "BOUND":
            return None
        self.i += 1
        form = f"{op.text}[<=k]" if upto else f"{op.text}[k]"
        if not t.text.endswith("]"):
            raise self.fail(f"unclosed '[' in the bound of {op.text}", t.col)
        inner = t.text[1:-1]
        body = inner.lstrip()
        if not body:
            raise self.fail(f"missing bound in {form}", t.col)
        if upto != body.startswith("<="):
            raise self.fail(f"the bound of {op.text} must have the form {form}", t.col)
        if upto:
            body = body[2:].lstrip()
        value = body.rstrip()
        col = t.col + 1 + len(inner) - len(body)  # column of the value (or of ']')
        if not value:
            raise self.fail(f"missing bound in {form}", col)
        if re.fullmatch(r"-\d+", value):
            raise self.fail(f"the bound k of {form} must be non-negative, got {value}", col)
        if not re.fullmatch(r"\d+", value):
            raise self.fail(f"the bound k of {form} must be a non-negative integer, "
                            f"got {value!r}", col)
        if len(value.lstrip("0")) > 7 or int(value) > MAX_BOUND:
            raise self.fail(f"the bound k of {form} exceeds {MAX_BOUND}", col)
        return int(value)

    def parse_until(self) -> Formula:
        left = self.parse_unary()
        if self.tok.kind == "U":
            op = self.tok
            self.i += 1
            k = self.bound(op, upto=True)
            right = self.parse_until()
            return right if k == 0 else Until(left, right, k)
        return left

    def parse_unary(self) -> Formula:
        t = self.tok
        if t.kind == "NOT":
            self.i += 1
            arg = self.parse_unary()
            if isinstance(arg, Prop):
                return NotProp(arg.name)
            if isinstance(arg, NotProp):
                return Prop(arg.name)
            if isinstance(arg, Const):
                return Const(not arg.value)
            raise self.fail(
                "negation of a compound formula is not co-safe (negate atomic propositions only)",
                t.col)
        if t.kind in ("X", "F", "G"):
            self.i += 1
            k = self.bound(t, upto=t.kind != "X")
            if t.kind == "G" and k is None and not self.unbounded_g:
                raise self.fail(_REFUSED["G"] + " (a bounded G[<=k] is; G a & G F b under a "
                                "bounded noise: certificate=recurrence)", t.col)
            arg = self.parse_unary()
            if t.kind == "G" and k is None:
                return Globally(arg, None)
            if k == 0:
                return arg
            if t.kind == "X":
                return Next(arg, 1 if k is None else k)
            return Until(TRUE, arg, k) if t.kind == "F" else Globally(arg, k)
        return self.parse_primary()

    def parse_primary(self) -> Formula:
        t = self.tok
        if t.kind == "IDENT":
            self.i += 1
            return Prop(t.text)
        if t.kind == "TRUE":
            self.i += 1
            return TRUE
        if t.kind == "FALSE":
            self.i += 1
            return FALSE
        if t.kind == "LPAR":
            self.i += 1
            f = self.parse_or()
            if self.tok.kind != "RPAR":
                if self.tok.kind == "EOF":
                    raise self.fail("unbalanced '(' (never closed)", t.col)
                raise self.unexpected("')'")
            self.i += 1
            return f
        if t.kind == "RPAR":
            raise self.fail("unbalanced ')' (or a missing operand)", t.col)
        raise self.unexpected("a formula")


def parse(text: str) -> Formula:
    """Parse scLTL text (DESIGN §5); raises ``InputError("spec.formula", …)`` if refused."""
    if not isinstance(text, str):
        raise InputError(FIELD, f"a formula must be a string, got {type(text).__name__}")
    return _Parser(text).parse()


def parse_ltl(text: str) -> Formula:
    """Parse with the grammar of :func:`parse` and unbounded G besides (``Globally`` with bound
    None): the tree the recurrence fragment G a ∧ G F b is read from (DESIGN §14). Not for the
    DFA routes, which take co-safe formulas only."""
    if not isinstance(text, str):
        raise InputError(FIELD, f"a formula must be a string, got {type(text).__name__}")
    return _Parser(text, unbounded_g=True).parse()
