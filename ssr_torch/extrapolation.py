"""Verified extrapolation of a value iteration from below (DESIGN §12): fewer sweeps on the
cyclic parts of the product, every returned value still a sound lower bound.

Value iteration from V_0 = 0 approaches the least fixed point V* of the robust operator T
from below, in the tail geometrically: the change of a sweep shrinks by a ratio ρ, and
V* − V_k ≈ ΔV_k · ρ/(1 − ρ). :class:`Extrapolation` proposes the jump

    W = V_k + c_s · ΔV_k,    c_s = min(c · ρ/(1 − ρ), κ/(1 − r_s))

once the last residual ratios agree on ρ (c ≤ 1 the *reach*; r_s = ΔV_k(s)/ΔV_{k−1}(s) the
state's own ratio, which caps the jump of states that converge faster than the residual:
for a linear T with one mode, W ≤ T(W) needs c_s ≤ 1/(1 − r_s)), and the iteration takes W
only if one backup of it proves it sound:

    W(s) ≤ B(W)(s) − m      on every state s that W raised above V_k,

with B the computed backup (B ≤ T: the backup's rounding margin m is already subtracted) and
m > 0 that margin. Then W ≤ V* for *every* fixed point V* of T: V_k ≤ V* already; where
W − V* is largest, M > 0, the state was raised, and W(s) ≤ T(W)(s) − m ≤ T(V*)(s) + M − m
= V*(s) + M − m (T is a max of minima of expectations, so T(V* + M) ≤ T(V*) + M; accepting
and failing states are fixed), a contradiction. The inputs of that backup raise every state
W raised (B(W) > W there), so the returned policy keeps V ≤ T^μ(V) as plain sweeps do, and
the iteration goes on from max(W, B(W)).

A check that fails on a few states (at most :data:`RETRY_SHARE`) is tried once more with
those states back at V_k; one that still fails costs its backups and is dropped, the reach
halves (a passed one raises it by a quarter) and the next proposal waits 2, 4, … up to
:data:`MOST_WAIT` sweeps after failures in a row.
"""

from __future__ import annotations

import math
from typing import Callable, Optional

import torch

__all__ = ["Extrapolation"]

#: residual ratios that must agree before a jump (fresh after every jump)
RATIO_SWEEPS = 3
#: the most relative spread (max/min − 1) of those ratios
RATIO_SPREAD = 0.1
#: κ: a state's jump is at most κ/(1 − r_s) times its last change
STATE_CAP = 0.8
#: the first reach c: the fraction of the predicted remaining gain a jump takes
FIRST_REACH = 0.5
#: the largest reach
MOST_REACH = 0.9
#: the smallest reach (halved from there, it stays there)
LEAST_REACH = 0.05
#: after k failed jumps in a row the next waits min(2^k, this) sweeps more (a failure
#: costs one or two backups, so at most a few per cent of them)
MOST_WAIT = 64
#: a check that fails on at most this share of the states is retried without them
RETRY_SHARE = 0.01
#: a state jumps only by more than this many margins (a tinier jump gains nothing, and its
#: check, W ≤ B(W) − m, fails on states that have about converged)
MIN_GAIN = 16.0
#: the largest factor c·ρ/(1 − ρ) of a jump (ρ → 1 would predict an unbounded gain)
MOST_FACTOR = 1e4

_RESTART = object()  # a key no caller passes


class Extrapolation:
    """The jumps of one value iteration (see the module docstring).

    Use, per sweep: :meth:`attempt` (a verified jump, or None), else a plain backup followed
    by :meth:`record` of its input and output. ``key`` tells the states of a DFA component
    apart (:func:`ssr_torch.synthesis.iterate_components`): another key starts a fresh
    history.

    Attributes:
        margin: m > 0 of the check (the backup's rounding margin).
        reach: c now.
        jumps, failed, retries: jumps taken, jumps dropped, checks tried a second time.
    """

    def __init__(self, margin: float, reach: float = FIRST_REACH) -> None:
        if not margin > 0:
            raise ValueError(f"the check needs a margin > 0, got {margin}")
        self.margin = float(margin)
        self.reach = float(reach)
        self.jumps = 0
        self.failed = 0
        self.retries = 0
        self._streak = 0  # failed jumps in a row
        self._wait = 0  # sweeps before the next proposal
        self._reset(None)

    def _reset(self, key: object) -> None:
        self._key: object = key
        self._delta: Optional[torch.Tensor] = None  # the last sweep's change
        self._prev: Optional[torch.Tensor] = None  # the one before
        self._res: list = []  # the residuals since the last reset

    def restart(self) -> None:
        """Forget the history: the next sweep is a plain one, whatever its key."""
        self._reset(_RESTART)

    def propose(self, v: torch.Tensor, key: object = None) -> Optional[torch.Tensor]:
        """The candidate W ≥ v (same shape, values ≤ 1), or None while the residual's decay
        is not yet geometric or after a failure."""
        if key is not self._key:
            self._reset(key)
            return None
        if self._wait > 0:
            self._wait -= 1
            return None
        if self._prev is None or len(self._res) < RATIO_SWEEPS + 1:
            return None
        r = self._res[-(RATIO_SWEEPS + 1):]
        if min(r) <= 0.0:
            return None
        ratios = [b / a for a, b in zip(r[:-1], r[1:])]
        lo, hi = min(ratios), max(ratios)
        if not (0.0 < lo and hi < 1.0) or hi > lo * (1.0 + RATIO_SPREAD):
            return None
        rho = math.exp(sum(math.log(x) for x in ratios) / len(ratios))
        c = min(self.reach * rho / (1.0 - rho), MOST_FACTOR)
        d1, d0 = self._prev, self._delta
        r_s = torch.where(d1 > 0, d0 / d1.clamp(min=1e-300), torch.zeros_like(d0))
        gain = (STATE_CAP / (1.0 - r_s.clamp_(0.0, hi))).clamp_(max=c).mul_(d0)
        gain = torch.where(gain > MIN_GAIN * self.margin, gain, torch.zeros_like(gain))
        if not bool((gain > 0).any()):
            return None
        return torch.maximum(v, (v + gain).clamp_(max=1.0))

    def failing(self, w: torch.Tensor, backed: torch.Tensor, base: torch.Tensor) -> torch.Tensor:
        """The states where W fails the check against its backup B(W) (margin already
        subtracted, same shape): raised above ``base`` (the sound iterate it came from) but
        not below B(W) − m. Bool, the shape of W."""
        return (w > base) & (w > backed - self.margin)

    def attempt(self, base: torch.Tensor, backup: Callable, key: object = None):
        """One sweep by a jump, if one is proposed and passes: (W, B(W), inputs), else None
        (the caller then backs ``base`` up itself). ``backup(w)`` returns (B(w) with the
        margin subtracted, its inputs)."""
        w = self.propose(base, key)
        if w is None:
            return None
        best, arg = backup(w)
        bad = self.failing(w, best, base)
        if bool(bad.any()) and float(bad.double().mean()) <= RETRY_SHARE:
            self.retries += 1
            w = torch.where(bad, base, w)
            best, arg = backup(w)
            bad = self.failing(w, best, base)
        self._reset(key)
        if bool(bad.any()):
            self.failed += 1
            self._streak += 1
            self._wait = min(2 ** self._streak, MOST_WAIT)
            self.reach = max(LEAST_REACH, self.reach * 0.5)
            return None
        self.jumps += 1
        self._streak = 0
        self.reach = min(MOST_REACH, self.reach * 1.25)
        self.record(w, torch.maximum(w, best), key)
        return w, best, arg

    def record(self, before: torch.Tensor, after: torch.Tensor, key: object = None) -> None:
        """One sweep done: its input (W after a jump) and output, of the states backed up."""
        if key is not self._key:
            self._reset(key)
        self._prev = self._delta
        self._delta = after - before
        self._res.append(float(self._delta.abs().max()))
        del self._res[:-(RATIO_SWEEPS + 1)]
