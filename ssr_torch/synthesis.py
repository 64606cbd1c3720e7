"""Robust value iteration on the product of the grid model and the DFA (paper Prop. 1, DESIGN §6).

For DFA states q that are neither accepting nor the sink, with V_0 = 0:

    W(q, x')       = min_{q' ∈ τ̄(q, x')} max(1_F(q'), V(q', x'))
    V_{l+1}(q, x̃) = max_ũ clamp(E[W(q, ·) | x̃, ũ] − δ(x̃, ũ) − m, 0, 1)

where τ̄(q, x') holds the successors under every letter of the ε-ball around the output of x'
and m is the kernel's floating-point rounding margin. The operator is monotone and V_0 = 0 is
below its fixed point, so the iterates increase and every V_l is a sound lower bound: a run
stopped by ``max_iter`` (or interrupted) still certifies its last iterate.

Satisfaction from x0 in cell n: S(n) = min_{q̄ ∈ τ̄(q0, n)} max(1_F(q̄), V(q̄, n)).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Callable, List, Optional

import torch

from .kernels import Kernel

__all__ = ["ValueIterationResult", "robust_value_iteration"]


@dataclass(frozen=True)
class ValueIterationResult:
    """Outcome of :func:`robust_value_iteration`.

    Attributes:
        value: [B, Q, N] V(q, x̃) per DFA state (1 on accepting states, 0 on the sink).
        policy: [B, Q, N] index of the maximising input, −1 where no input is chosen
            (accepting and sink states).
        satisfaction: [B, N] the certified lower bound S over initial cells.
        iterations: number of Bellman sweeps done.
        residual: max |V_l − V_{l−1}| of the last sweep.
        converged: whether the residual fell below ``tol``.
        residuals: the residual of every sweep.
        seconds: wall time of the iteration.
    """

    value: torch.Tensor
    policy: torch.Tensor
    satisfaction: torch.Tensor
    iterations: int
    residual: float
    converged: bool
    residuals: List[float] = field(default_factory=list)
    seconds: float = 0.0


def _round_up(x: torch.Tensor, dtype: torch.dtype) -> torch.Tensor:
    """Cast to ``dtype`` rounding upwards, so a cast never makes δ smaller (soundness)."""
    y = x.to(dtype)
    wide = torch.promote_types(x.dtype, dtype)
    low = y.to(wide) < x.to(wide)
    return torch.where(low, torch.nextafter(y, torch.full_like(y, float("inf"))), y)


def _worst_successor(successors: torch.Tensor, vt: torch.Tensor) -> torch.Tensor:
    """min over q' with successors[q, q', n] of vt[b, q', n].

    Args:
        successors: [Qs, Q, N] bool, every row has at least one True per n.
        vt: [B, Q, N] values with accepting states set to 1.
    Returns:
        [B, Qs, N].
    """
    big = torch.ones((), dtype=vt.dtype, device=vt.device) * 2.0
    masked = torch.where(successors[None], vt[:, None], big)  # [B, Qs, Q, N]
    return masked.amin(dim=2)


def robust_value_iteration(
    kernel: Kernel,
    successors: torch.Tensor,
    accepting: torch.Tensor,
    delta: torch.Tensor,
    *,
    initial: int = 0,
    sink: Optional[int] = None,
    tol: float = 1e-6,
    max_iter: int = 10_000,
    callback: Optional[Callable[[int, float], None]] = None,
) -> ValueIterationResult:
    """Iterate the (ε, δ)-robust operator from V_0 = 0.

    Args:
        kernel: expectation operator over N cells and U inputs.
        successors: [Q, Q, N] bool, successors[q, q', n] ⇔ q' ∈ τ̄(q, cell n) (ε-labels).
        accepting: [Q] bool.
        delta: δ(x̃, ũ) broadcastable to [B, U, N] (B = batch of uncertainty sets).
        initial: the DFA's initial state q0.
        sink: the rejecting trap state, if any (its value stays 0 and it is not iterated).
        tol, max_iter: stop when max |V_{l+1} − V_l| < tol or after max_iter sweeps.
        callback: called as ``callback(l, residual)`` after every sweep.
    """
    dev, dt = kernel.device, kernel.dtype
    Q, N, U = successors.shape[0], kernel.n_cells, kernel.n_inputs
    successors = successors.to(dev)
    accepting = accepting.to(dev).bool()
    delta = _round_up(torch.as_tensor(delta, device=dev), dt)
    while delta.ndim < 3:
        delta = delta.unsqueeze(0)
    delta = delta.expand(-1, U, N) if delta.shape[1:] != (U, N) else delta
    B = delta.shape[0]
    active = ~accepting
    if sink is not None:
        active[sink] = False
    act_idx = torch.nonzero(active).flatten()
    margin = kernel.rounding_margin

    vt = torch.zeros(B, Q, N, dtype=dt, device=dev)
    vt[:, accepting] = 1.0
    V = torch.zeros(B, len(act_idx), N, dtype=dt, device=dev)
    policy = torch.zeros(B, len(act_idx), N, dtype=torch.long, device=dev)
    succ_act = successors[act_idx]
    residuals: List[float] = []
    converged = False
    start = time.perf_counter()
    it = 0
    for it in range(1, max_iter + 1):
        if len(act_idx) == 0:
            converged = True
            it = 0
            break
        W = _worst_successor(succ_act, vt)  # [B, Qa, N]
        E = kernel.expect(W)  # [B, Qa, U, N]
        backup = (E - delta[:, None] - margin).clamp_(0.0, 1.0)
        V_new, policy = backup.max(dim=2)
        res = float((V_new - V).abs().max())
        V = V_new
        vt[:, act_idx] = V
        residuals.append(res)
        if callback is not None:
            callback(it, res)
        if res < tol:
            converged = True
            break
    seconds = time.perf_counter() - start

    value = vt.clone()
    pol_full = torch.full((B, Q, N), -1, dtype=torch.long, device=dev)
    pol_full[:, act_idx] = policy if len(act_idx) else pol_full[:, act_idx]
    sat = _worst_successor(successors[initial:initial + 1], vt)[:, 0]
    return ValueIterationResult(
        value=value, policy=pol_full, satisfaction=sat, iterations=it,
        residual=residuals[-1] if residuals else 0.0, converged=converged,
        residuals=residuals, seconds=seconds,
    )
