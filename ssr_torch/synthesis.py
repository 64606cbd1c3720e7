"""Robust value iteration on the product of the grid model and the DFA (paper Prop. 1, DESIGN §6).

For DFA states q that are neither accepting nor the sink, with V_0 = 0:

    W(q, x')       = min_{q' ∈ τ̄(q, x')} max(1_F(q'), V(q', x'))
    V_{l+1}(q, x̃) = max_ũ clamp(E[W(q, ·) | x̃, ũ] − δ(x̃, ũ) − m, 0, 1)

where τ̄(q, x') holds the successors under every letter of the ε-ball around the output of x'
and m is the kernel's floating-point rounding margin. The operator is monotone and V_0 = 0 is
below its fixed point, so the iterates increase and every V_l is a sound lower bound: a run
stopped by ``max_iter`` or interrupted (SIGINT) still certifies its last iterate.

Satisfaction from x0 in cell n: S(n) = min_{q̄ ∈ τ̄(q0, n)} max(1_F(q̄), V(q̄, n)).

Shapes: batch B (uncertainty sets sharing one kernel, only δ differs) × DFA states Q × inputs U
× cells N. Each backup runs over blocks of cells × inputs sized to ``memory_budget``.
"""

from __future__ import annotations

import math
import numbers
import sys
import time
from dataclasses import dataclass, field
from typing import Callable, List, Optional, Tuple

import torch

from .errors import InputError
from .interrupts import stop_on_signals
from .kernels import Kernel
from .memory import size_text

__all__ = ["ValueIterationResult", "MemoryPlan", "plan_memory", "robust_value_iteration",
           "round_up", "worst_successor", "iterate", "check_product", "dfa_components", "dfa_acyclic",
           "solving_order", "iterate_components"]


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
        interrupted: whether it stopped before converging and before ``max_iter``: on
            SIGINT/SIGTERM, at the callback's request or at the time budget (the iterate is
            still a sound lower bound).
        residuals: the residual of every sweep.
        seconds: wall time of the iteration.
        memory: the :class:`MemoryPlan` used.
        levels: the levels of the IMDP ``product`` backup the iteration ended with (None
            elsewhere).
        stopped_by: why it stopped early: ``signal``, ``callback``, ``time_budget`` or None.
        jumps: the verified extrapolations it took, the ones that failed their check and the
            checks tried twice (each failure or retry one backup more),
            ``{"taken": …, "failed": …, "retried": …}``; None where off
            (:class:`ssr_torch.extrapolation.Extrapolation`).
    """

    value: torch.Tensor
    policy: torch.Tensor
    satisfaction: torch.Tensor
    iterations: int
    residual: float
    converged: bool
    interrupted: bool = False
    residuals: List[float] = field(default_factory=list)
    seconds: float = 0.0
    memory: Optional["MemoryPlan"] = None
    levels: Optional[int] = None
    stopped_by: Optional[str] = None
    jumps: Optional[dict] = None


#: cells per block of the backup on the CPU (the gathered expectations stay in cache until
#: their max is taken)
CELL_CHUNK = 1 << 17


@dataclass(frozen=True)
class MemoryPlan:
    """Estimated bytes of a run and the block of cells × inputs that fits the budget."""

    budget: Optional[int]
    estimate: int
    input_chunk: int
    fixed: int
    per_input: int
    cell_chunk: int = CELL_CHUNK

    def as_dict(self) -> dict:
        return {"budget_bytes": self.budget, "estimate_bytes": self.estimate,
                "input_chunk": self.input_chunk, "cell_chunk": self.cell_chunk,
                "fixed_bytes": self.fixed, "per_input_bytes": self.per_input}


def plan_memory(kernel: Kernel, B: int, Q: int, Qa: int,
                budget: Optional[int] = None) -> MemoryPlan:
    """Bytes needed by the iteration and the largest block within ``budget``.

    fixed: the kernel, the correlations of one sweep ([B·Qa] value vectors), the value, policy
    and successor tensors and δ; per input: the expectation and comparison buffers of one input
    for every (b, q) over a block of ``cell_chunk`` cells. Raises :class:`InputError` when even
    one input per block does not fit.
    """
    N, U, e = kernel.n_cells, kernel.n_inputs, kernel.element_size
    L = B * Qa
    # blocks help a CPU's caches; a GPU streams whole rows faster with fewer launches
    C = N if kernel.device.type == "cuda" else min(N, CELL_CHUNK)
    state = (B * Q * N + 3 * L * N + L * Q * N) * e + 2 * L * N * 8 + Q * Q * N + B * U * N * e
    fixed = kernel.static_bytes() + kernel.prepared_bytes(L) + state
    per_input = 3 * L * C * e
    if budget is None:
        chunk = U
    else:
        chunk = min(U, (int(budget) - fixed) // per_input) if budget > fixed else 0
        if chunk < 1:
            need = fixed + per_input
            raise InputError(
                "solver.memory_budget",
                f"the run needs at least {size_text(need)} ({size_text(fixed)} fixed + "
                f"{size_text(per_input)} per input chunk of one input) but the budget is "
                f"{size_text(budget)}; raise solver.memory_budget, coarsen grid.cells, "
                "use float32 or batch fewer Θ",
            )
    return MemoryPlan(None if budget is None else int(budget), fixed + chunk * per_input, chunk,
                      fixed, per_input, C)


def round_up(x: torch.Tensor, dtype: torch.dtype) -> torch.Tensor:
    """Cast to ``dtype`` rounding upwards, so a cast never makes δ smaller (soundness)."""
    y = x.to(dtype)
    wide = torch.promote_types(x.dtype, dtype)
    low = y.to(wide) < x.to(wide)
    return torch.where(low, torch.nextafter(y, torch.full_like(y, float("inf"))), y)


def worst_successor(successors: torch.Tensor, vt: torch.Tensor,
                    start: Optional[torch.Tensor] = None) -> torch.Tensor:
    """min over q' with successors[q, q', n] of vt[b, q', n], and of ``start`` when given.

    A loop over the (q, q') pairs that have a successor somewhere (BAS's counter DFA: 6 of
    49), in place on [B, N] slices: no [B, Qs, Q, N] or per-q' [B, Qs, N] temporary is built.

    Args:
        successors: [Qs, Q, N] bool.
        vt: [B, Q, N] values with accepting states set to 1.
        start: broadcastable to [B, Qs, N] (default 2: above every value, "no successor").
    Returns:
        [B, Qs, N].
    """
    B, (Qs, _, N) = vt.shape[0], successors.shape
    W = (torch.full((B, Qs, N), 2.0, dtype=vt.dtype, device=vt.device) if start is None
         else start.expand(B, Qs, N).clone())
    used = successors.any(dim=2).cpu()  # [Qs, Q]
    for q in range(Qs):
        Wq = W[:, q]
        for j in torch.nonzero(used[q]).flatten().tolist():
            torch.where(successors[q, j], torch.minimum(Wq, vt[:, j]), Wq, out=Wq)
    return W


def check_product(successors, accepting, N: int, initial: int, sink: Optional[int],
                  policy=None, U: int = 0):
    """The DFA part of a value iteration's input checked (:func:`robust_value_iteration`,
    :func:`ssr_torch.imdp.imdp_value_iteration`): successors [Q, Q, N] bool, accepting [Q]
    bool, the initial state and the sink among the Q states, and a ``policy`` to evaluate
    [B or 1, Q, N] of input indices −1…U − 1. Returns (successors, accepting) as bool
    tensors."""
    if not isinstance(successors, torch.Tensor) or successors.dtype != torch.bool or \
            successors.ndim != 3 or successors.shape[0] != successors.shape[1] or \
            successors.shape[2] != N:
        raise InputError("successors", f"must be a bool tensor [Q, Q, {N}], got "
                         f"{getattr(successors, 'dtype', type(successors).__name__)} "
                         f"{tuple(getattr(successors, 'shape', ()))}")
    Q = successors.shape[0]
    acc = torch.as_tensor(accepting)
    if acc.shape != (Q,) or acc.dtype not in (torch.bool, torch.uint8):
        raise InputError("accepting", f"must be a bool tensor [{Q}], got {acc.dtype} "
                         f"{tuple(acc.shape)}")
    for name, q in (("initial", initial), ("sink", sink)):
        if q is None and name == "sink":
            continue
        if isinstance(q, bool) or not isinstance(q, numbers.Integral) or not 0 <= q < Q:
            raise InputError(name, f"must be a DFA state in 0…{Q - 1}, got {q!r}")
    if policy is not None:
        pol = torch.as_tensor(policy)
        if pol.dtype.is_floating_point or pol.dtype == torch.bool or pol.ndim != 3 or \
                pol.shape[1:] != (Q, N) or bool(((pol < -1) | (pol >= U)).any()):
            raise InputError("policy", f"must be [B or 1, {Q}, {N}] input indices in −1…{U - 1}, "
                             f"got {pol.dtype} {tuple(pol.shape)}")
    return successors, acc.bool()


def iterate(step, V, active: bool, tol: float, max_iter: int, progress, callback,
            residuals: list, deadline: Optional[float] = None, desc: str = "value iteration"):
    """V ← step(V) until max|ΔV| < tol or max_iter sweeps (Prop. 1's iteration, shared by the
    SSR and IMDP solvers); appends each residual. A step may return (V', residual): after a
    verified jump W (:mod:`ssr_torch.extrapolation`) the residual is the sweep's change from W,
    not from V.

    It stops early, after the current sweep, on SIGINT/SIGTERM (``signal``), when
    ``callback(sweep, residual)`` returns True (``callback``; ``sweep`` counts the sweeps of
    every phase so far, ``len(residuals)``) or once ``time.monotonic()``
    passes ``deadline`` (``time_budget``). Every iterate is a sound lower bound, so a stopped
    iteration keeps its last one. ``desc`` names the progress bar.

    Returns:
        (V, sweeps, converged, stopped_by): ``stopped_by`` None or the reason above; a
        callback that asks to stop at the sweep that converges gives both (a caller with
        further phases, the IMDP ``product`` backup, then stops too).
    """
    it, converged, stopped_by = 0, False, None
    with stop_on_signals() as stop, _progress(max_iter, progress, len(residuals), desc) as bar:
        while active and it < max_iter:
            if stop["set"]:
                stopped_by = "signal"
                break
            if deadline is not None and time.monotonic() >= deadline:
                stopped_by = "time_budget"
                break
            best = step(V)
            if isinstance(best, tuple):  # a verified jump: the change from the jump's W
                best, res = best
            else:
                res = float((best - V).abs_().max())
            V = best
            it += 1
            residuals.append(res)
            _advance(bar, residuals, tol, max_iter)
            if callback is not None and callback(len(residuals), res) is True:
                stopped_by = "callback"
            if res < tol:
                converged = True
            if converged or stopped_by:
                break
        if stop["set"] and not converged:
            stopped_by = "signal"
    return V, it, converged, stopped_by


def dfa_components(active_successors: torch.Tensor) -> List[Tuple[torch.Tensor, bool]]:
    """The strongly connected components of the DFA among its active states, in the order
    they are solved (DESIGN §12): each after every component it can move to, with whether it
    has a cycle (a self-loop or two states that reach each other).

    Args:
        active_successors: [Qa, Qa, N] bool, q → q' on some cell (τ̄ restricted to the active
            states).
    Returns:
        [(states LongTensor [|C|] on the input's device, cyclic)], sinks of the DFA graph first.
    """
    from scipy.sparse.csgraph import connected_components

    adj = active_successors.any(dim=2).cpu().numpy()
    Qa = adj.shape[0]
    if Qa == 0:
        return []
    n, labels = connected_components(adj, directed=True, connection="strong")
    members = [[q for q in range(Qa) if labels[q] == c] for c in range(n)]
    succ = [set() for _ in range(n)]
    for q, r in zip(*adj.nonzero()):
        if labels[q] != labels[r]:
            succ[labels[q]].add(int(labels[r]))
    order, done = [], [False] * n

    def visit(c):  # depth-first: a component after all it leads to (n ≤ Qa, a small graph)
        stack = [(c, iter(sorted(succ[c])))]
        done[c] = True
        while stack:
            top, it = stack[-1]
            nxt = next((d for d in it if not done[d]), None)
            if nxt is None:
                order.append(top)
                stack.pop()
            else:
                done[nxt] = True
                stack.append((nxt, iter(sorted(succ[nxt]))))

    for c in range(n):
        if not done[c]:
            visit(c)
    dev = active_successors.device
    return [(torch.tensor(members[c], dtype=torch.long, device=dev),
             len(members[c]) > 1 or bool(adj[members[c][0], members[c][0]])) for c in order]


def dfa_acyclic(successors: torch.Tensor, accepting, sink: Optional[int]) -> Tuple[bool, int]:
    """(whether the DFA has no cycle among its active states, neither accepting nor the sink —
    a specification of bounded operators only, solved by one backup per active state —, the
    states of its largest component)."""
    active = ~torch.as_tensor(accepting, device=successors.device).bool()
    if sink is not None:
        active[sink] = False
    idx = torch.nonzero(active).flatten()
    comps = dfa_components(successors[idx][:, idx])
    return _no_cycle(comps), max((len(c) for c, _ in comps), default=0)


def _no_cycle(components) -> bool:
    """Whether the DFA of these components (:func:`dfa_components`) has any and no cycle."""
    return bool(components) and not any(c for _, c in components)


def solving_order(active_successors: torch.Tensor, order: str, *, evaluating: bool,
                  max_iter: int) -> Tuple[List[Tuple[torch.Tensor, bool]], bool]:
    """How a value iteration goes through the DFA (DESIGN §12), shared by both certificates.

    Args:
        active_successors: [Qa, Qa, N] bool, as :func:`dfa_components`.
        order: ``dfa`` (components in reverse topological order) or ``sweeps``.
        evaluating: a fixed policy's value is asked for (``max_iter`` = H steps).
    Returns:
        (the components for :func:`iterate_components`, or [] where the iteration is whole
        sweeps; whether the DFA has no cycle). Whole sweeps: ``order="sweeps"``, a single
        cyclic component (the same thing), and a fixed policy's H-step value unless the DFA
        has no cycle and H ≥ Qa (then every run is absorbed within Qa steps, so the H-step
        value is the value, which one backup per state computes).
    """
    if order not in ("dfa", "sweeps"):
        raise InputError("order", f"must be dfa or sweeps, got {order!r}")
    comps = dfa_components(active_successors) if order == "dfa" else []
    acyclic = _no_cycle(comps)
    if evaluating and not (acyclic and max_iter >= active_successors.shape[0]):
        comps = []
    if len(comps) == 1 and comps[0][1]:
        comps = []
    return comps, acyclic


def iterate_components(step_on, V, components, tol: float, max_iter: int, progress, callback,
                       residuals: list, deadline: Optional[float] = None):
    """:func:`iterate` component by component of the DFA (:func:`dfa_components`, DESIGN §12):
    ``step_on(V, states)`` backs up only ``states`` (the values of the others fixed); a
    component without a cycle takes one backup (every state it leads to is final, so that
    backup is its exact value: backward induction over the counters of bounded operators),
    a cyclic one is iterated to ``tol``. Iterates stay sound lower bounds: each backup reads
    values that are lower bounds of their fixed point, and the backups are monotone.

    The components share ``max_iter`` (each cyclic one leaves a sweep for every component
    after it, so that a cyclic part that does not converge does not leave the states before
    it at 0), the callback and the signals. Past ``deadline`` a cyclic component stops and the
    components after it take one backup each (``stopped_by`` time_budget). A signal or a
    callback stops at once.

    Returns:
        (V, sweeps, converged, stopped_by) as :func:`iterate`; ``converged`` when every cyclic
        component converged and every component was reached.
    """
    it, converged, stopped_by = 0, True, None
    last = len(components) - 1
    with stop_on_signals() as stop:
        for i, (states, cyclic) in enumerate(components):
            budget = max_iter - it - (last - i)
            if budget < 1:
                return V, it, False, stopped_by
            late = stopped_by == "time_budget"
            V, more, conv, why = iterate(lambda v, s=states: step_on(v, s), V, True,
                                         tol if cyclic and not late else math.inf,
                                         budget if cyclic and not late else 1, progress,
                                         callback, residuals, None if late else deadline,
                                         f"value iteration, DFA component {i + 1} of "
                                         f"{last + 1}" + ("" if cyclic else " (one backup)"))
            it += more
            if stop["set"]:  # also one that came during a one-backup component
                return V, it, False, "signal"
            if why == "callback":  # converged only if this was the last component, done
                return V, it, converged and conv and i == last, why
            if why == "time_budget":
                stopped_by, converged = why, False
            converged = converged and (conv or not cyclic) and not late
    return V, it, converged, stopped_by


def deadline_of(time_budget: Optional[float]) -> Optional[float]:
    """The ``time.monotonic()`` past which an iteration with ``time_budget`` seconds stops."""
    return None if time_budget is None else time.monotonic() + float(time_budget)


def _progress(max_iter: int, show: Optional[bool], done: int = 0,
              desc: str = "value iteration"):
    """The sweep counter; ``done`` sweeps of an iteration continued in chunks count already."""
    from tqdm.auto import tqdm  # a widget in Jupyter, text in a terminal

    if show is None:
        show = sys.stderr.isatty()
    return tqdm(total=None, initial=done, disable=not show, desc=desc,
                unit="sweep", leave=False)


#: sweeps over which :func:`_advance` fits the residual's decay
DECAY_WINDOW = 50


def _advance(bar, residuals: list, tol: float, max_iter: int) -> None:
    """One sweep done; size the bar by the sweeps that the residual's geometric decay predicts,
    fitted by least squares to log residual over the last :data:`DECAY_WINDOW` sweeps (one
    ratio of two sweeps made the total jump)."""
    bar.update(1)
    res = residuals[-1]
    bar.set_postfix(residual=f"{res:.2e}")
    window = [r for r in residuals[-DECAY_WINDOW:] if r > 0]
    if len(window) >= 3 and res > 0 and 0 < tol < math.inf:
        n = len(window)
        xs = range(n)
        ys = [math.log(r) for r in window]
        mx, my = (n - 1) / 2, sum(ys) / n
        slope = sum((x - mx) * (y - my) for x, y in zip(xs, ys)) / sum((x - mx) ** 2 for x in xs)
        if slope < 0:
            level = my + slope * (n - 1 - mx)  # the fitted log residual now
            left = (math.log(tol) - level) / slope if level > math.log(tol) else 0.0
            bar.total = min(max_iter, len(residuals) + max(0, math.ceil(left)))
            bar.refresh()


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
    memory_budget: Optional[int] = None,
    progress: Optional[bool] = None,
    callback: Optional[Callable[[int, float], Optional[bool]]] = None,
    policy: Optional[torch.Tensor] = None,
    time_budget: Optional[float] = None,
    order: str = "dfa",
) -> ValueIterationResult:
    """Iterate the (ε, δ)-robust operator from V_0 = 0.

    Args:
        kernel: expectation operator over N cells and U inputs.
        successors: [Q, Q, N] bool, successors[q, q', n] ⇔ q' ∈ τ̄(q, cell n) (ε-labels).
        accepting: [Q] bool.
        delta: δ(x̃, ũ) broadcastable to [B, U, N] (B = batch of uncertainty sets).
        initial: the DFA's initial state q0.
        sink: the rejecting trap state, if any (its value stays 0 and it is not iterated).
        tol, max_iter: stop when max |V_{l+1} − V_l| < tol or after max_iter sweeps
            (``tol=0`` runs exactly ``max_iter`` sweeps; with ``order="sweeps"``, or a given
            ``policy``, that is the max_iter-step bound V_H).
        memory_budget: bytes the iteration may use (None: no limit, all inputs at once).
        progress: show a progress bar (default: when stderr is a terminal).
        callback: called as ``callback(l, residual)`` after every sweep; returning True stops
            the iteration there (its iterate is sound: ``interrupted``, ``stopped_by``).
        policy: [B or 1, Q, N] a fixed stationary policy (input indices) to *evaluate* instead of
            maximising: V_l is then the l-step robust value of that policy (e.g. the H-step
            bound of a synthesised controller, which the Monte Carlo check compares against).
        time_budget: seconds the iteration may run; past them it stops after the current sweep
            with its sound iterate (None: no limit).
        order: ``dfa`` (DESIGN §12, :func:`iterate_components`): the DFA's strongly
            connected components in reverse topological order, one backup for each without a
            cycle (bounded operators: backward induction, the exact finite-horizon value), the
            cyclic ones to ``tol``; ``sweeps``: every active DFA state in every sweep. A given
            ``policy`` (the H-step evaluation) uses sweeps unless the DFA has no cycle and
            ``max_iter`` ≥ the active states (then the H-step value is the value).
    """
    dev, dt = kernel.device, kernel.dtype
    Q, N, U = successors.shape[0], kernel.n_cells, kernel.n_inputs
    successors, accepting = check_product(successors, accepting, N, initial, sink, policy, U)
    successors = successors.to(dev)
    accepting = accepting.to(dev)
    delta = torch.as_tensor(delta, dtype=torch.float64)
    # δ is subtracted from every backup: a negative one would raise the bound above the truth
    # (one above 1 only makes it 0)
    if delta.numel() == 0 or not bool((delta >= 0).all()):
        raise InputError("delta", "must be ≥ 0 (a probability subtracted from every backup), "
                         "got " + ("an empty tensor" if delta.numel() == 0 else
                                   "nan" if bool(delta.isnan().any()) else
                                   f"values down to {float(delta.min()):.3g}"))
    delta = round_up(delta.to(dev), dt)
    while delta.ndim < 3:
        delta = delta.unsqueeze(0)
    if delta.ndim != 3 or delta.shape[1] not in (1, U) or delta.shape[2] not in (1, N):
        raise InputError("delta", f"must broadcast to [B, {U}, {N}], got {tuple(delta.shape)}")
    B = delta.shape[0]
    active = ~accepting
    if sink is not None:
        active[sink] = False
    act_idx = torch.nonzero(active).flatten()
    Qa = len(act_idx)
    plan = plan_memory(kernel, B, Q, Qa, memory_budget)
    # δ + m, rounded up, broadcastable to [B, 1, U, N]; kept compact when δ is a constant
    penalty = round_up(delta.to(torch.float64) + kernel.rounding_margin, dt)[:, None]

    vt = torch.zeros(B, Q, N, dtype=dt, device=dev)
    vt[:, accepting] = 1.0
    V = torch.zeros(B, Qa, N, dtype=dt, device=dev)
    # W(q, ·) = min(fixed part over accepting (1) and sink (0) successors, min over active ones)
    succ_act = successors[act_idx]  # [Qa, Q, N]
    fixed = worst_successor(succ_act & ~active[None, :, None], vt[:1])[0]  # [Qa, N], 2 = none
    active_succ = succ_act[:, act_idx]  # [Qa, Qa, N]
    residuals: List[float] = []
    start = time.perf_counter()
    fixed_pol = None if policy is None else (
        torch.as_tensor(policy, device=dev).long()[:, act_idx].expand(B, Qa, N))

    def backup(V: torch.Tensor, with_policy: bool, states: Optional[torch.Tensor] = None):
        """T(V) (and its maximising inputs) of the DFA states ``states`` (None: all), in
        blocks of cells × inputs that fit the memory plan: the expectations of one block stay
        in cache between the gather and the max."""
        sel = slice(None) if states is None else states
        W = worst_successor(active_succ[sel], V, start=fixed[sel])
        Qs = W.shape[1]
        W = W.reshape(B * Qs, N)
        prepared = kernel.prepare(W)
        best = torch.empty(B, Qs, N, dtype=dt, device=dev)
        arg_best = (torch.empty(B, Qs, N, dtype=torch.long, device=dev) if with_policy
                    else None)
        for c0 in range(0, N, plan.cell_chunk):
            cs = slice(c0, min(N, c0 + plan.cell_chunk))
            pen = penalty if penalty.shape[3] == 1 else penalty[..., cs]
            blk = arg = None
            for u0 in range(0, U, plan.input_chunk):
                u1 = min(U, u0 + plan.input_chunk)
                E = kernel.gather(prepared, slice(u0, u1), cs).reshape(B, Qs, u1 - u0, -1)
                if pen.shape[2] != 1:
                    E.sub_(pen[:, :, u0:u1])
                if fixed_pol is not None:  # evaluate the given policy: pick its input, no max
                    fp = fixed_pol[:, sel][..., cs]
                    pick = E.gather(2, (fp - u0).clamp(0, u1 - u0 - 1)[:, :, None])[:, :, 0]
                    mine = (fp >= u0) & (fp < u1)
                    if pen.shape[2] == 1:
                        pick = pick - pen[:, :, 0]
                    blk = torch.where(mine, pick, blk if blk is not None else
                                      torch.full_like(pick, -1.0))
                    arg = fp
                    continue
                if with_policy:
                    val, a = E.max(dim=2)
                    a = a + u0
                else:
                    val, a = E.amax(dim=2), None
                if pen.shape[2] == 1:  # the same penalty for every input: subtract after the max
                    val = val.sub_(pen[:, :, 0])
                if blk is None:
                    blk, arg = val, a
                else:
                    better = val > blk
                    blk = torch.where(better, val, blk)
                    if with_policy:
                        arg = torch.where(better, a, arg)
            best[..., cs] = blk.clamp_(0.0, 1.0)  # the clamp commutes with the max
            if with_policy or fixed_pol is not None:
                if arg_best is None:
                    arg_best = torch.empty(B, Qs, N, dtype=torch.long, device=dev)
                arg_best[..., cs] = arg
        return best, arg_best

    def on_states(v: torch.Tensor, states: torch.Tensor) -> torch.Tensor:
        out = v.clone()
        out[:, states] = backup(v, False, states)[0]
        return out

    comps, _ = solving_order(active_succ, order, evaluating=fixed_pol is not None,
                             max_iter=max_iter)
    if comps:
        V, it, converged, stopped_by = iterate_components(on_states, V, comps, tol, max_iter,
                                                          progress, callback, residuals,
                                                          deadline_of(time_budget))
    else:
        V, it, converged, stopped_by = iterate(lambda v: backup(v, with_policy=False)[0], V,
                                               bool(Qa), tol, max_iter, progress, callback,
                                               residuals, deadline_of(time_budget))
    if converged:
        stopped_by = None  # converged at the sweep a callback asked to stop: nothing was cut
    chosen = torch.zeros(B, Qa, N, dtype=torch.long, device=dev)
    if Qa:
        # The stationary policy μ* = argmax of T(V) at the final iterate (Prop. 1); V itself is
        # kept as the bound. It certifies μ*: V ≤ T(V) = T^μ*(V), so V ≤ lim (T^μ*)^k(V), and
        # that limit is the robust value of μ* because T^μ* has a unique fixed point: every
        # backup subtracts a penalty δ + m > 0 (m the rounding margin), so no closed set of
        # cells can keep a positive value without reaching F.
        _, chosen = backup(V, with_policy=True)
    else:
        converged = True
    vt[:, act_idx] = V
    seconds = time.perf_counter() - start

    pol_full = torch.full((B, Q, N), -1, dtype=torch.long, device=dev)
    pol_full[:, act_idx] = chosen
    sat = worst_successor(successors[initial:initial + 1], vt)[:, 0]
    return ValueIterationResult(
        value=vt, policy=pol_full, satisfaction=sat, iterations=it,
        residual=residuals[-1] if residuals else 0.0, converged=converged,
        interrupted=stopped_by is not None, residuals=residuals, seconds=seconds, memory=plan,
        stopped_by=stopped_by,
    )
