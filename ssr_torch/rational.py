"""Exact rational helpers for the bounds that must not trust float64 linear algebra: directed
rounding of rationals to floats, square-root brackets, small exact solves (Fractions).

Used where a float computation's error grows with a condition number the inputs may have:
the open-loop rows (DESIGN §15), an ellipsoid Θ's bounding box and a halfspace Θ's vertices
(DESIGN §11).
"""

from __future__ import annotations

import math
import sys
from fractions import Fraction
from typing import List, Optional, Sequence, Tuple

__all__ = ["up", "down", "sqrt_bounds", "fractions", "dot", "vec_mat", "solve"]


def up(q: Fraction) -> float:
    """The least float ≥ q (inf above the float range)."""
    try:
        f = float(q)
    except OverflowError:
        return math.inf if q > 0 else -sys.float_info.max
    return f if Fraction(f) >= q else math.nextafter(f, math.inf)


def down(q: Fraction) -> float:
    """The largest float ≤ q (−inf below the float range)."""
    return -up(-q)


def sqrt_bounds(q: Fraction) -> Tuple[float, float]:
    """Floats [s̲, s̄] with s̲ ≤ √q ≤ s̄, from an integer square root (exact for every q ≥ 0,
    subnormal and huge ones included; within an ulp or two of each other)."""
    if q <= 0:
        return 0.0, 0.0
    a, b = q.numerator, q.denominator
    k = max(0, 64 + b.bit_length() - (a.bit_length() - b.bit_length()) // 2)
    r = math.isqrt(a * b * 4 ** k)  # r ≤ √(ab)·2^k < r + 1
    return down(Fraction(r, b * 2 ** k)), up(Fraction(r + 1, b * 2 ** k))


def fractions(M) -> List[List[Fraction]]:
    """A float matrix (or vector, as one row) as exact Fractions."""
    rows = M if hasattr(M, "__len__") and len(M) and hasattr(M[0], "__len__") else [M]
    return [[Fraction(float(v)) for v in row] for row in rows]


def dot(a: Sequence[Fraction], b: Sequence[Fraction]) -> Fraction:
    """a·b exactly."""
    return sum((x * y for x, y in zip(a, b)), Fraction(0))


def vec_mat(v: Sequence[Fraction], M: Sequence[Sequence[Fraction]]) -> List[Fraction]:
    """The row vector v M exactly."""
    return [sum((v[i] * M[i][j] for i in range(len(v))), Fraction(0)) for j in range(len(M[0]))]


def solve(A: Sequence[Sequence[Fraction]], b: Sequence[Fraction]) -> Optional[List[Fraction]]:
    """x with A x = b exactly (A square, Fractions), or None when A is singular."""
    n = len(A)
    M = [list(A[i]) + [b[i]] for i in range(n)]
    for col in range(n):
        piv = next((r for r in range(col, n) if M[r][col] != 0), None)
        if piv is None:
            return None
        M[col], M[piv] = M[piv], M[col]
        p = M[col][col]
        for r in range(n):
            if r != col and M[r][col] != 0:
                f = M[r][col] / p
                M[r] = [x - f * y for x, y in zip(M[r], M[col])]
    return [M[i][n] / M[i][i] for i in range(n)]
