"""Tests of ssr_torch.spec.formula: the scLTL parser (DESIGN §5)."""

import re

import pytest

from ssr_torch.errors import InputError
from ssr_torch.spec.formula import (FALSE, TRUE, And, Next, NotProp, Or, Prop, Until, atoms,
                                    is_ap_name, parse)

a, b, c = Prop("a"), Prop("b"), Prop("c")

VALID = [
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
    "a && b || ~c",
    "((a))",
    "a & (b | c) & X (a U b)",
    "F F a",
    "false | x_1 & _y",
    "X !a U b",
    "Fa & Xb",
]


@pytest.mark.parametrize("text", VALID)
def test_round_trip(text):
    f = parse(text)
    assert parse(str(f)) == f


@pytest.mark.parametrize("text, expected", [
    ("!p2 U p1", Until(NotProp("p2"), Prop("p1"))),
    ("a | b & c", Or((a, And((b, c))))),
    ("a & b U c", And((a, Until(b, c)))),
    ("a U b U c", Until(a, Until(b, c))),  # right-associative
    ("(a U b) U c", Until(Until(a, b), c)),
    ("F a", Until(TRUE, a)),
    ("F a U b", Until(Until(TRUE, a), b)),  # unary binds tighter than U
    ("X a U b", Until(Next(a), b)),
    ("!a & b", And((NotProp("a"), b))),
    ("a & b & c", And((a, b, c))),
    ("a & (b & c)", And((a, And((b, c))))),
    ("a && b || c", Or((And((a, b)), c))),
    ("~a", NotProp("a")),
    ("!true", FALSE),
    ("!false", TRUE),
    ("!!a", a),  # documented: double negation of an AP simplifies
    ("!(a)", NotProp("a")),
    ("Fa", Prop("Fa")),  # identifiers are maximal munch
    ("X(a)", Next(a)),
])
def test_structure(text, expected):
    assert parse(text) == expected


def test_str_forms():
    assert str(parse("F a & (b | c)")) == "F a & (b | c)"
    assert str(parse("(a U b) U c")) == "(a U b) U c"
    assert str(parse("a U (b U c)")) == "a U b U c"
    assert str(parse("X (a & b)")) == "X (a & b)"


def test_atoms():
    assert atoms(parse("p2 U (p1 & X !p3) | F p1")) == ("p1", "p2", "p3")
    assert atoms(parse("true U X true")) == ()


def test_is_ap_name():
    assert is_ap_name("goal_1") and is_ap_name("_x")
    assert not is_ap_name("G") and not is_ap_name("true") and not is_ap_name("1a")


# (text, column of the offending token, a word the reason must contain)
REFUSED = [
    ("G p1", 1, "not co-safe"),
    ("p1 & G p2", 6, "not co-safe"),
    ("F G p", 3, "not co-safe"),
    ("p1 -> p2", 4, "implication"),
    ("p1 => p2", 4, "implication"),
    ("p1 <-> p2", 4, "equivalence"),
    ("(p1 -> p2)", 5, "implication"),
    ("p1 R p2", 4, "release"),
    ("p1 W p2", 4, "weak until"),
    ("!(p1 & p2)", 1, "negation of a compound"),
    ("a & !X b", 5, "negation of a compound"),
    ("!F a", 1, "negation of a compound"),
    ("(p1 & p2", 1, "unbalanced '('"),
    ("p1 & p2)", 8, "unbalanced ')'"),
    (")", 1, "unbalanced ')'"),
    ("p1 p2", 4, "unexpected"),
    ("p1 & $", 6, "unknown character"),
    ("p1 & ", 6, "input ended"),
    ("", 1, "empty"),
    ("   ", 1, "empty"),
    ("()", 2, "unbalanced ')'"),
    ("a U", 4, "input ended"),
    ("a & & b", 5, "expected a formula"),
    ("(a b)", 4, "expected ')'"),
    ("a\n-> b", 3, "implication"),
]


@pytest.mark.parametrize("text, col, word", REFUSED)
def test_refused(text, col, word):
    with pytest.raises(InputError) as info:
        parse(text)
    err = info.value
    assert err.field == "spec.formula"
    assert "\n" not in str(err)
    assert word in err.reason
    assert re.search(r"at column (\d+)", err.reason).group(1) == str(col)
    assert str(err).startswith("spec.formula: ")


def test_not_a_string():
    with pytest.raises(InputError, match="spec.formula"):
        parse(3)


def test_refused_is_value_error():
    with pytest.raises(ValueError):
        parse("G a")
