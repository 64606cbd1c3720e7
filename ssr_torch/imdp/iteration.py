"""The robust value iteration of the IMDP × DFA product (DESIGN §6, §10).

:func:`imdp_value_iteration` runs one of the backups of :mod:`ssr_torch.imdp.backups` from
V_0 = 0 with the SSR route's loop (:func:`ssr_torch.synthesis.iterate`), keeping
V_{l+1} = max(V_l, B(V_l)) and the input that last raised each state; the ``product`` backup
starts with K = 2 levels and hands over to more when that converges loosely or stalls
(:func:`_iterate_until_stall`).
"""

from __future__ import annotations

import time
from typing import Callable, List, Optional

import torch

from ..errors import InputError
from ..extrapolation import Extrapolation
from ..synthesis import (ValueIterationResult, check_product, deadline_of, iterate,
                         iterate_components, solving_order, worst_successor)
from .backups import (BACKUPS, SORT_BLOCK, allowed_bytes, axis_backup, dual_backup,
                      outside_upper_per_tuple, plan_backup, policy_kernel_bytes, product_backup,
                      sort_backup)
from .kernel import IntervalKernel

__all__ = ["imdp_value_iteration"]

#: a fixed policy's repeated sweeps back up its rows alone (:meth:`IntervalKernel.for_policy`,
#: one kernel per active DFA state, kept) while Qa ≤ POLICY_ROWS·U, i.e. while those kernels'
#: per-row tensors and plans are at most POLICY_ROWS times the kernel's (at 4 the Monte Carlo
#: check of the integrator chain 300·300·41, Qa = 6, U = 5, peaked at 10.4 GB, the iteration
#: at 5.8); one backup per DFA state (no cycle) reads its rows alone whatever Qa, through a
#: kernel built for it and dropped
POLICY_ROWS = 1


def imdp_value_iteration(
    kernel: IntervalKernel,
    successors: torch.Tensor,
    accepting,
    *,
    initial: int = 0,
    sink: Optional[int] = None,
    tol: float = 1e-6,
    max_iter: int = 10_000,
    backup: str = "auto",
    levels: int = 16,
    block: int = SORT_BLOCK,
    progress: Optional[bool] = None,
    callback: Optional[Callable[[int, float], Optional[bool]]] = None,
    policy: Optional[torch.Tensor] = None,
    memory_budget: Optional[int] = None,
    refine: float = 1e-3,
    initial_successors: Optional[torch.Tensor] = None,
    time_budget: Optional[float] = None,
    order: str = "dfa",
    extrapolate: bool = True,
) -> ValueIterationResult:
    """Robust value iteration over the IMDP × DFA product from V_0 = 0 (DESIGN §6, §10).

        W(q, j)       = min_{q' ∈ τ̄(q, j)} max(1_F(q'), V(q', j)),   W(q, outside) = 0
        V_{l+1}(q, n) = max_u clamp(min_{p ∈ P(n, u)} Σ_j p_j W(q, j) − m, 0, 1)

    with P(n, u) the interval polytope of row (u, n) (``sort``, ``dual``) or the product of
    its axis polytopes (``product``, :meth:`IntervalKernel.robust_columns`), and m the
    rounding margin. The exact operator T is monotone and V_0 = 0 lies below its fixed point;
    the ``dual`` and ``product`` backups B are below T (B ≤ T), and their levels follow the
    values, so B itself need not be monotone. The iteration therefore keeps
    V_{l+1} = max(V_l, B(V_l)) and, per state, the input of the sweep that last raised it:
    then V_l ≤ T(V_l) ≤ T(V*) = V* by induction (each iterate is a sound lower bound), and
    V(n) ≤ T^μ(V)(n) for the returned policy μ at every state, since the value of n came from
    μ(n) applied to an earlier, smaller iterate (T^μ is monotone): μ is certified by V.

    (The margin m > 0 gives the exact T^μ a single fixed point: two would give, on the states
    where they differ most, a closed chain whose stationary average loses m per step; so
    V ≤ T^μ(V) implies V ≤ T^μ's fixed point, the robust value of μ.)

    The ``product`` backup starts with K = 2 levels (the window extremes: cheap, and tight
    when the intervals are narrow against the noise); once that converges, one sweep with
    ``levels`` shows what more levels would add, and if it raises the mean bound by more than
    ``refine``, the iteration goes on with ``levels`` from there, else the K = 2 iterate is
    returned (the probe sweep counts in ``iterations``) (linear case: not at 150²,
    mean +4·10⁻⁴; at 40² +1·10⁻², where K = 2 alone ends at 0.28 and K = 16 at 0.92). K = 2
    also hands over when it stalls (a chunk of :data:`STALL_CHUNK` sweeps that does not halve
    the residual: max(V, B(V)) with a non-monotone B can creep for thousands of sweeps; linear
    60²: 3184 sweeps at K = 2 alone, 401 with the hand-over).

    Args:
        kernel: the :class:`IntervalKernel`.
        successors: [Q, Q, N] bool τ̄ on whole cells (:func:`imdp_successors`).
        accepting: [Q] bool.
        backup: ``sort`` (exact O-maximisation, cost ∝ U·N·S·log S per DFA state and sweep),
            ``dual`` (levels; cost ∝ levels × :meth:`IntervalKernel.plan`'s multiply-adds),
            ``product`` (per-axis robust steps, :meth:`IntervalKernel.robust_columns`; cost
            ≈ 3 × the plan's multiply-adds with K = 2, 2K − 1 × with ``levels``) or ``auto``
            (the cheaper of sort and product by :func:`plan_backup`'s cost models).
        levels: number of levels λ of the dual backup (evenly spaced on [0, max W]).
        block: elements per temporary of the sort backup (at most; the memory plan may use
            fewer).
        policy: [1 or B, Q, N] a stationary policy to evaluate instead of maximising (for the
            H-step bound of a controller with ``tol=0, max_iter=H``).
        memory_budget: bytes the iteration may use (None: 3/4 of the available memory); a run
            that cannot fit is refused before the iteration (:func:`plan_backup`).
        refine: the mean raise of one ``levels`` sweep above which the ``product`` backup
            goes on with ``levels`` (above); 0 always does, 1 never.
        initial_successors: [Q, N] bool τ̄(q0, ·) for the initial letter
            (:func:`initial_successors`, cells as located); default ``successors[initial]``.
        callback, time_budget: stop early as :func:`ssr_torch.synthesis.robust_value_iteration`
            does (``callback(sweep, residual)`` returning True; seconds), keeping the iterate.
        extrapolate: on cyclic parts (``tol`` > 0, no ``policy``), jump ahead along the
            residual's geometric decay where one backup verifies the jump
            (:class:`ssr_torch.extrapolation.Extrapolation`: W ≤ B(W) − m, so W lies below the
            fixed point); False: plain sweeps only.
        order: ``dfa`` (DESIGN §12, :func:`~ssr_torch.synthesis.iterate_components`): the
            DFA's strongly connected components in reverse topological order, one backup for
            each without a cycle (bounded operators: backward induction, exact), the cyclic
            ones to ``tol``; ``sweeps``: every active DFA state in every sweep. The
            ``product`` backup (its level phases) always uses sweeps, and so does a given
            ``policy`` unless the DFA has no cycle and ``max_iter`` ≥ the active states
            (then every run is absorbed within them and the H-step value is the value).
    Returns:
        a :class:`ValueIterationResult` with B = 1 (value [1, Q, N], policy, satisfaction
        [1, N], ...), ``memory`` None.
    """
    dev, dt = kernel.device, kernel.dtype
    U, N = kernel.n_inputs, kernel.n_cells
    S = kernel.successors_per_row
    if backup not in BACKUPS:
        raise InputError("certificate.backup",
                         f"must be one of {', '.join(BACKUPS)}, got {backup!r}")
    if levels < 1:
        raise InputError("certificate.levels", f"must be ≥ 1, got {levels}")
    successors, accepting = check_product(successors, accepting, N, initial, sink, policy, U)
    successors = successors.to(dev)
    Q = successors.shape[0]
    accepting = accepting.to(dev)
    active = ~accepting
    if sink is not None:
        active[sink] = False
    act_idx = torch.nonzero(active).flatten()
    Qa = len(act_idx)
    comps, acyclic = solving_order(successors[act_idx][:, act_idx], order,
                                   evaluating=policy is not None, max_iter=max_iter)
    bplan = plan_backup(kernel, Qa, backup=backup, levels=levels, memory_budget=memory_budget,
                        acyclic=acyclic,
                        block_states=max((len(c) for c, _ in comps), default=None))
    backup = bplan.backup
    margin = kernel.margin(backup)
    vt = torch.zeros(1, Q, N, dtype=dt, device=dev)
    vt[:, accepting] = 1.0
    succ_act = successors[act_idx]
    fixed = worst_successor(succ_act & ~active[None, :, None], vt)[0]  # [Qa, N], 2 = none
    active_succ = succ_act[:, act_idx]
    fixed_pol = None if policy is None else (
        torch.as_tensor(policy, device=dev).long()[0, act_idx])  # [Qa, N]
    cells_per_block = max(1, min(bplan.sort_cells, block // max(1, U * S * Qa)))
    if backup == "dual":  # the outside upper bound per tuple (equal for rows of one tuple)
        out_hi_t = outside_upper_per_tuple(kernel)
    current = {"levels": levels}  # the product backup's levels now

    def expectations(k: IntervalKernel, Wv: torch.Tensor) -> torch.Tensor:
        """[Qs, U_k, N] the chosen backup's robust expectations of k's rows for Wv [Qs, N]."""
        if backup == "dual":
            return dual_backup(k, Wv, levels, bplan.dual_states,
                               out_hi_t if k is kernel else outside_upper_per_tuple(k))
        if backup == "product":
            return product_backup(k, Wv, current["levels"], bplan.dual_states)
        if backup == "axis":
            return axis_backup(k, Wv, bplan.dual_states)
        return sort_backup(k, Wv, cells_per_block)

    # a fixed policy's backups read only its rows (N per DFA state instead of U·N): one
    # kernel of them per state (IntervalKernel.for_policy). Where every DFA state takes one
    # backup (no cycle, components in order, not the ``product`` backup's sweeps: the H-step
    # value is the value), each is built for its backup and dropped, so that one exists at a
    # time whatever Qa, if one fits the memory budget beside the plan; else they are kept
    # between sweeps where their per-row tensors (Qa·N rows) are at most POLICY_ROWS times the
    # kernel's (U·N), and with more DFA states the whole kernel's backup and a gather, as
    # without a policy
    policy_kernels: dict = {}
    once = fixed_pol is not None and bool(comps) and acyclic and backup != "product"
    if once:
        budget = allowed_bytes(memory_budget)
        once = budget is None or bplan.bytes + policy_kernel_bytes(kernel, backup) <= budget
    keep = fixed_pol is not None and not once and Qa <= POLICY_ROWS * U
    by_rows = once or keep

    def policy_expectation(q: int, Wv: torch.Tensor) -> torch.Tensor:
        """[N] the backup of active DFA state q under the fixed policy (Wv [1, N])."""
        k = policy_kernels.get(q)
        if k is None:
            k = kernel.for_policy(fixed_pol[q].clamp(min=0), backup)
            if keep:
                policy_kernels[q] = k
        return expectations(k, Wv)[0, 0]

    def robust_backup(V: torch.Tensor, states: Optional[torch.Tensor] = None):
        """(bound [1, Qs, N], input [1, Qs, N]) of the states ``states`` (None: all)."""
        sel = slice(None) if states is None else states
        Wv = worst_successor(active_succ[sel], V, start=fixed[sel])[0]  # [Qs, N]
        if fixed_pol is None:
            best, arg = expectations(kernel, Wv).max(dim=1)
        elif by_rows:  # one row kernel per DFA state (a Python loop over states, not cells)
            arg = fixed_pol[sel]
            best = torch.cat([policy_expectation(q, Wv[i:i + 1])[None] for i, q in
                              enumerate(range(Qa) if states is None else states.tolist())])
        else:
            arg = fixed_pol[sel]
            best = expectations(kernel, Wv).gather(1, arg[:, None].clamp(min=0))[:, 0]
        return (best - margin).clamp_(0.0, 1.0)[None], arg[None]

    V = torch.zeros(1, Qa, N, dtype=dt, device=dev)
    # the input of the sweep that last raised each state: V ≤ T^chosen(V) (see above; the
    # margin m > 0 makes T^μ's fixed point unique, as in synthesis.robust_value_iteration)
    chosen = (torch.zeros(1, Qa, N, dtype=torch.long, device=dev) if fixed_pol is None
              else fixed_pol.clamp(min=0)[None].clone())

    # verified jumps on cyclic parts (DESIGN §12, :mod:`ssr_torch.extrapolation`): not for a
    # fixed policy's H-step value or a run of exactly max_iter sweeps
    jumper = (Extrapolation(margin) if extrapolate and fixed_pol is None and tol > 0
              and margin > 0 else None)

    def backed_up(v: torch.Tensor, states: Optional[torch.Tensor], cur: torch.Tensor):
        """(base, bound, input) of one sweep over ``states`` (None: all; ``cur`` v's values
        on them): base is ``cur`` (the same tensor), or a verified jump W above it, and
        bound its backup."""

        def at(w):
            if states is None:
                return robust_backup(w)
            vw = v.clone()
            vw[:, states] = w
            return robust_backup(vw, states)

        if jumper is not None:
            got = jumper.attempt(cur, at, states)
            if got is not None:
                return got
        best, arg = robust_backup(v, states)
        if jumper is not None:
            jumper.record(cur, torch.maximum(cur, best), states)
        return cur, best, arg

    def plain(v: torch.Tensor):
        base, best, arg = backed_up(v, None, v)
        raised = best > base
        torch.where(raised, arg, chosen, out=chosen)
        out = torch.where(raised, best, base)
        return out if base is v else (out, float((out - base).max()))

    def on_states(v: torch.Tensor, states: torch.Tensor):
        """:func:`plain` for the DFA states ``states`` only, the others' values fixed."""
        cur = v[:, states]
        base, best, arg = backed_up(v, states, cur)
        raised = best > base
        chosen[:, states] = torch.where(raised, arg, chosen[:, states])
        out = v.clone()
        out[:, states] = torch.where(raised, best, base)
        return out if base is cur else (out, float((out[:, states] - base).max()))

    residuals: List[float] = []
    start = time.perf_counter()
    deadline = deadline_of(time_budget)
    used_levels = None
    # DESIGN §12 (:func:`~ssr_torch.synthesis.solving_order`); the product backup's level
    # phases need whole sweeps
    if comps and backup != "product":
        V, it, converged, stopped_by = iterate_components(on_states, V, comps, tol, max_iter,
                                                          progress, callback, residuals,
                                                          deadline)
        if converged:
            stopped_by = None
    elif backup == "product" and levels > 2 and fixed_pol is None:
        # K = 2 until converged or stalled, then a probe sweep with ``levels``, and on with
        # ``levels`` if it raises the mean by more than ``refine`` or K = 2 stalled
        used_levels = current["levels"] = 2
        V, it, converged, stopped_by, stalled = _iterate_until_stall(
            plain, V, bool(Qa), tol, max_iter, progress, callback, residuals, deadline)
        if stopped_by is not None:
            converged = False  # stopped before the K = 16 probe: the iteration was cut short
        elif Qa and it < max_iter and (converged or stalled):
            current["levels"] = levels  # what more levels add, from the K = 2 iterate
            if jumper is not None:
                jumper.restart()  # the probe measures the levels' gain: no jump in it
            saved = chosen.clone()
            probe = plain(V)
            it += 1
            gain = probe - V
            res = float(gain.max())
            asked = callback is not None and callback(len(residuals) + 1, res) is True
            if stalled or float(gain.mean()) > refine:
                used_levels = levels
                residuals.append(res)
                if asked:
                    V, converged, stopped_by = probe, False, "callback"
                else:
                    V, more, converged, stopped_by = iterate(plain, probe, True, tol,
                                                             max_iter - it, progress, callback,
                                                             residuals, deadline)
                    it += more
            else:  # keep the converged K = 2 iterate (its residual, its levels)
                chosen.copy_(saved)
    else:
        V, it, converged, stopped_by = iterate(plain, V, bool(Qa), tol, max_iter, progress,
                                               callback, residuals, deadline)
        if converged:
            stopped_by = None  # converged at the sweep a callback asked to stop
        if backup == "product":
            used_levels = levels
    if not Qa:
        converged = True
    vt[:, act_idx] = V
    pol = torch.full((1, Q, N), -1, dtype=torch.long, device=dev)
    pol[:, act_idx] = chosen
    first = (successors[initial] if initial_successors is None
             else torch.as_tensor(initial_successors, device=dev).bool())
    sat = worst_successor(first[None], vt)[:, 0]
    return ValueIterationResult(
        value=vt, policy=pol, satisfaction=sat, iterations=it,
        residual=residuals[-1] if residuals else 0.0, converged=converged,
        interrupted=stopped_by is not None, residuals=residuals,
        seconds=time.perf_counter() - start, levels=used_levels, stopped_by=stopped_by,
        jumps=None if jumper is None else {"taken": jumper.jumps, "failed": jumper.failed,
                                           "retried": jumper.retries})


#: sweeps per chunk of :func:`_iterate_until_stall`: a chunk whose last residual is above
#: STALL_RATIO times its first ends the K = 2 phase of the product iteration (the
#: level-adaptive backups are not monotone, and max(V, B(V)) can creep up by tiny steps for
#: thousands of sweeps)
STALL_CHUNK, STALL_RATIO = 100, 0.5


def _iterate_until_stall(step, V, active, tol, max_iter, progress, callback, residuals,
                         deadline=None):
    """:func:`ssr_torch.synthesis.iterate` in chunks of :data:`STALL_CHUNK` sweeps, ending
    early when a chunk does not halve the residual. Returns (V, sweeps, converged,
    stopped_by, stalled)."""
    it, converged, stopped_by = 0, not active, None
    while active and it < max_iter:
        first = len(residuals)
        V, more, converged, stopped_by = iterate(step, V, True, tol,
                                                 min(STALL_CHUNK, max_iter - it), progress,
                                                 callback, residuals, deadline)
        it += more
        if converged or stopped_by is not None:
            return V, it, converged, stopped_by, False
        if more == STALL_CHUNK and residuals[-1] > STALL_RATIO * residuals[first]:
            return V, it, False, None, True
    return V, it, converged, stopped_by, False
