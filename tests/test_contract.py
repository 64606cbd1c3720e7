"""Contract tests over every certificate method (issue 22 item 1): the same checks, run on
``ssr_torch.SSR``, ``ssr_torch.IMDP`` and ``ssr_torch.Best`` (as diffrax runs one suite over
all its solvers).

The contract, for the certificate ``cert = synthesize(problem, method)[0]`` of each method:

1. **Protocol.** ``cert`` is a :class:`ssr_torch.Certificate`; its satisfaction map has the
   grid's shape and values in [0, 1]; ``summary()`` has the common ``result.json`` keys, with
   ``satisfaction_max``/``satisfaction_mean`` those of the map; ``arrays()["satisfaction"]``
   is the map; ``cert.plant.theta_set`` is the problem's Θ (every Θ of a sweep its own).
2. **Monotone iterates.** Value iteration from 0 gives increasing lower bounds: the maps after
   3 sweeps, 6 sweeps and at convergence are pointwise non-decreasing (and do increase).
3. **Stopping.** A callback returning True at sweep 3 stops with ``interrupted``,
   ``stopped_by == "callback"`` and the map of the 3-sweep run (bit for bit: one iterate);
   a time budget stops with ``stopped_by == "time_budget"`` and a map below the converged one.
4. **Soundness.** For cells with a clearly positive bound (≥ 0.1, off the target region),
   the H-step bound of the certified controller is at most a Clopper–Pearson upper confidence
   bound on the success frequency of closed loops at the vertices of Θ; and the same check
   does catch a plant with θ far outside Θ.
5. **Controller files.** The controller saved and loaded back gives the same inputs from the
   same states (best of both: both halves, rebuilt into a ``BestOfController``).
6. **The horizon bound reaches the certificate.** The H-step bound of the certificate's own
   controller, for a large H, is at least the certified map (up to rounding) and at most 1.

The case: the linear case study (``tests/cases.py``) on a 24 × 24 grid, ``!p2 U p1``; SSR with
ε2 = 1 (with ε2 ≥ 1.5 on 20 × 20 cells, p1 shrunk by ε holds no cell: 0 everywhere), the
interval MDP with the ``dual`` backup (one phase, so stops are bit-identical; fast), best of
both with an interval MDP on a coarser mean lattice, so that each half's controller runs from
some cells. "Converged" means the residual fell below :data:`TOL` (the interval MDP creeps
towards its fixed point over thousands of sweeps here). The ``product`` backup, which
``auto`` picks here, runs in phases: its stops are checked on their own (its probe sweep is
reported to the callback, and a stop asked at the sweep its first phase converges holds).
"""

import dataclasses
import json

import numpy as np
import pytest
import torch

import ssr_torch
from ssr_torch import (IMDP, SSR, SsrOptions, BestOfController, Best, Controller,
                       ImdpOptions, ParameterSet, Problem, SolverOptions, make_regions,
                       simulate, synthesize)
from ssr_torch.refinement import clopper_pearson_upper

from cases import LINEAR_REGIONS, linear_grid, linear_system

#: the whole contract runs in the full suite (its fixtures solve each method several times:
#: about 10 s a worker); the fast tier keeps the unit tests of each piece
pytestmark = pytest.mark.slow

METHODS = ["ssr", "imdp", "best"]
CELLS = 24
FORMULA = "!p2 U p1"
EPS2 = 1.0
TOL = 1e-3
BEST_QUANTUM = 0.5  # best of both: the IMDP half's mean lattice (cell widths)
COMMON_KEYS = {"method", "certified", "grid_cells", "iterations", "residual", "converged",
               "interrupted", "stopped_by", "satisfaction_max", "satisfaction_mean"}
H_CHECK = 15  # closed loops simulated for the Monte Carlo check
H_LONG = 200  # the horizon bound that must reach the certified map


def method(name: str, backup: str = "dual", **solver):
    """The certificate method ``name`` with ``SolverOptions(**solver)`` (tol TOL by default)."""
    opts = SolverOptions(**{"tol": TOL, "progress": False, **solver})
    ssr = SSR(SsrOptions(eps2=EPS2), opts)
    if name == "best":  # a coarser mean lattice: from some cells the SSR controller runs
        return Best(ssr, IMDP(ImdpOptions(backup=backup, mean_quantum=BEST_QUANTUM), opts))
    return {"ssr": ssr, "imdp": IMDP(ImdpOptions(backup=backup), opts)}[name]


def halves(cert) -> tuple:
    """The certificates a certificate is made of: (SSR, IMDP) for best of both, else itself."""
    return (cert.first, cert.second) if cert.method == "best" else (cert,)


def only(synthesis):
    assert len(synthesis) == 1
    return synthesis[0]


@pytest.fixture(scope="module", autouse=True)
def one_thread():
    # small tensors on a shared machine: more threads only add contention
    old = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(old)


@pytest.fixture(scope="module")
def problem():
    return Problem(linear_system(), linear_grid(CELLS), FORMULA, make_regions(LINEAR_REGIONS, 2))


@pytest.fixture(scope="module", params=METHODS)
def name(request):
    return request.param


@pytest.fixture(scope="module")
def cert(name, problem):
    """The converged certificate of each method; it certifies something off the target."""
    c = only(synthesize(problem, method(name)))
    assert c.method == name
    for part in halves(c):
        assert part.solution.converged and not part.interrupted
        assert part.satisfaction.max() > 0
        assert len(off_target_cells(problem, part.satisfaction.reshape(-1))) >= 4
    if name == "best":  # each half's controller runs from some of the cells checked below
        use = np.asarray(c.use_second).reshape(-1)[off_target_cells(problem,
                                                                    c.satisfaction.reshape(-1))]
        assert use.sum() >= 3 and (~use).sum() >= 3
    return c


@pytest.fixture(scope="module")
def iterates(name, problem):
    """k → the certificate after exactly k sweeps (tol 0)."""
    return {k: only(synthesize(problem, method(name, tol=0, max_iter=k))) for k in (3, 6)}


@pytest.fixture(scope="module")
def stopped(name, problem):
    """The certificate a callback stopped at sweep 3, and the (sweep, residual) it saw."""
    calls = []

    def callback(sweep, residual):
        calls.append((sweep, residual))
        return sweep >= 3

    return only(synthesize(problem, method(name), callback=callback)), calls


def off_target_cells(problem, bound, least=0.1) -> np.ndarray:
    """Cells with a bound of at least ``least`` that do not touch p1: a loop from them must
    still get there (from a cell inside p1 every loop succeeds at once, whatever the
    controller)."""
    grid, p1 = problem.grid, problem.regions["p1"]
    centres = grid.centres().numpy()
    lo, hi = centres - grid.width / 2, centres + grid.width / 2
    touches = np.all((hi >= np.asarray(p1.lo)) & (lo <= np.asarray(p1.hi)), axis=1)
    return np.nonzero((bound >= least) & ~touches)[0]


def refuted_cells(plant, controller, bound, cells, thetas, *, horizon=H_CHECK, loops=300,
                  alpha=0.01, seed=0) -> np.ndarray:
    """[len(cells)] bool: where, at some θ of ``thetas``, the one-sided Clopper–Pearson upper
    bound (level α over all the checks, Bonferroni) on the frequency of closed loops from
    uniform points of the cell that satisfy the formula within ``horizon`` steps lies below
    the cell's bound: the data refute the bound with confidence 1 − α."""
    grid = controller.grid
    rng = np.random.default_rng(seed)
    level = alpha / (len(cells) * len(thetas))
    centres = grid.centres().numpy()[cells]
    refuted = np.zeros(len(cells), dtype=bool)
    for i, th in enumerate(thetas):
        z0 = centres[:, None] + rng.uniform(-0.5, 0.5, (len(cells), loops, grid.dim)) * grid.width
        x0 = controller.plant_state(z0.reshape(-1, grid.dim))
        tr = simulate(plant, controller, x0, torch.as_tensor(th, dtype=torch.float64),
                      horizon=horizon, seed=seed + 101 * i)
        successes = tr.accepted.numpy().reshape(len(cells), loops).sum(axis=1)
        refuted |= clopper_pearson_upper(successes, loops, level) < bound[cells]
    return refuted


def some_cells(problem, cert, bound, count=6, seed=0) -> np.ndarray:
    """Up to ``count`` random :func:`off_target_cells`; best of both: half of them where the
    SSR controller runs, half where the interval MDP's does."""
    cells = off_target_cells(problem, bound)
    rng = np.random.default_rng(seed)
    groups = [cells]
    if cert.method == "best":
        use = np.asarray(cert.use_second).reshape(-1)[cells]
        groups, count = [cells[~use], cells[use]], count // 2
    return np.sort(np.concatenate([rng.choice(g, size=min(count, len(g)), replace=False)
                                   for g in groups]))


# --------------------------------------------------------------------------------------------
# 1. the protocol
# --------------------------------------------------------------------------------------------

def test_protocol(cert, problem, name):
    assert isinstance(cert, ssr_torch.Certificate)
    sat = cert.satisfaction
    assert isinstance(sat, np.ndarray) and sat.dtype == np.float64
    assert sat.shape == tuple(problem.grid.cells) == tuple(cert.grid.cells)
    assert np.all(np.isfinite(sat)) and sat.min() >= 0.0 and sat.max() <= 1.0
    s = cert.summary()
    assert COMMON_KEYS <= set(s)
    assert s["method"] == name and s["certified"] is True
    assert s["grid_cells"] == list(problem.grid.cells)
    assert s["satisfaction_max"] == float(sat.max())
    assert s["satisfaction_mean"] == float(sat.mean())
    assert s["converged"] is True and s["interrupted"] is False and s["stopped_by"] is None
    assert s["iterations"] == cert.solution.iterations
    assert s["residual"] == cert.solution.residual < TOL
    json.dumps(s)  # result.json
    arrays = cert.arrays()
    assert np.array_equal(arrays["satisfaction"], sat)
    assert all(a.shape[-sat.ndim:] == sat.shape for a in arrays.values())
    if name == "best":  # its map is the higher of its halves', each controller where higher
        s1, s2 = cert.first.satisfaction, cert.second.satisfaction
        assert np.array_equal(sat, np.maximum(s1, s2))
        assert np.array_equal(np.asarray(cert.use_second).reshape(sat.shape), s2 > s1)
    th, want = cert.plant.theta_set, problem.system.theta_set
    assert th.kind == want.kind
    assert np.array_equal(th.lo, want.lo) and np.array_equal(th.hi, want.hi)
    assert np.array_equal(np.unique(th.vertices, axis=0), np.unique(want.vertices, axis=0))


def test_every_theta_of_a_sweep_has_its_own_certificate(name, problem):
    """Item 1 for several Θ: one certificate per set, in order, each naming its own Θ."""
    sets = [ParameterSet.box([-0.05] * 2, [0.05] * 2), ParameterSet.box([-0.3] * 2, [0.3] * 2)]
    swept = dataclasses.replace(problem, theta_sets=sets)
    result = synthesize(swept, method(name, tol=0, max_iter=3))
    assert len(result) == len(sets)
    for c, th in zip(result, sets):
        assert isinstance(c, ssr_torch.Certificate)
        for part in halves(c):
            assert np.array_equal(part.plant.theta_set.lo, th.lo)
            assert np.array_equal(part.plant.theta_set.hi, th.hi)
    # a larger Θ cannot raise the bound
    assert np.all(result[1].satisfaction <= result[0].satisfaction)


# --------------------------------------------------------------------------------------------
# 2. monotone iterates
# --------------------------------------------------------------------------------------------

def test_iterates_increase(cert, iterates):
    maps = [iterates[3].satisfaction, iterates[6].satisfaction, cert.satisfaction]
    for k, c in iterates.items():
        for part in halves(c):
            assert part.solution.iterations == k
            assert not part.solution.converged and not part.interrupted
            assert part.solution.stopped_by is None
    for lower, upper in zip(maps, maps[1:]):
        assert np.all(lower <= upper)
        assert np.any(lower < upper)


# --------------------------------------------------------------------------------------------
# 3. stopping
# --------------------------------------------------------------------------------------------

def test_callback_stops_at_its_sweep(stopped, iterates):
    c, calls = stopped
    assert c.interrupted and c.solution.stopped_by == "callback"
    s = c.summary()
    assert s["interrupted"] is True and s["stopped_by"] == "callback" and s["converged"] is False
    for part, ref in zip(halves(c), halves(iterates[3])):
        assert part.interrupted and part.solution.stopped_by == "callback"
        assert part.solution.iterations == 3
        assert np.array_equal(part.satisfaction, ref.satisfaction)  # bit for bit
        assert part.solution.residuals == ref.solution.residuals
    assert np.array_equal(c.satisfaction, iterates[3].satisfaction)
    # the callback saw every sweep and its residual (best: SSR's, then the interval MDP's)
    assert calls == [(k, r) for part in halves(c)
                     for k, r in enumerate(part.solution.residuals, start=1)]


def test_time_budget_stops_with_a_lower_bound(name, problem, cert):
    c = only(synthesize(problem, method(name, time_budget=1e-9)))
    assert c.interrupted and c.solution.stopped_by == "time_budget"
    assert c.summary()["stopped_by"] == "time_budget" and c.summary()["interrupted"] is True
    for part in halves(c):
        assert part.solution.stopped_by == "time_budget" and not part.solution.converged
    assert c.satisfaction.shape == cert.satisfaction.shape
    assert np.all(c.satisfaction <= cert.satisfaction)


@pytest.mark.parametrize("backup", ["auto", "product", "sort"])
def test_imdp_backups_stop_at_the_callback_sweep(problem, backup):
    """The ``product`` backup (what ``auto`` picks here) runs in phases (K = 2 levels, then
    more): a stop at sweep 3 lies in the first phase, and gives the 3-sweep map bit for bit."""
    c = only(synthesize(problem, method("imdp", backup), callback=lambda k, r: k >= 3))
    ref = only(synthesize(problem, method("imdp", backup, tol=0, max_iter=3)))
    assert c.synthesis.backup == ref.synthesis.backup
    assert c.solution.stopped_by == "callback" and c.solution.iterations == 3
    assert np.array_equal(c.satisfaction, ref.satisfaction)


@pytest.fixture(scope="module")
def product_run(problem):
    """The ``product`` backup to convergence, the sweeps its callback saw, and the sweep where
    its first phase (K = 2 levels) converged: the next sweep probes K = 16 levels."""
    seen = []
    c = only(synthesize(problem, method("imdp", "product"), callback=lambda k, r: seen.append(k)))
    hand_over = next(k for k, r in enumerate(c.solution.residuals, start=1) if r < TOL)
    assert c.solution.converged and hand_over + 1 < c.solution.iterations  # it went on
    return c, seen, hand_over


def test_product_backup_reports_every_sweep_to_the_callback(product_run):
    c, seen, hand_over = product_run
    assert seen == list(range(1, c.solution.iterations + 1)), f"sweep {hand_over + 1} missing"


def test_product_backup_stops_at_the_callback_sweep_of_its_hand_over(problem, product_run):
    _, _, hand_over = product_run
    c = only(synthesize(problem, method("imdp", "product"),
                        callback=lambda k, r: k >= hand_over))
    assert c.solution.stopped_by == "callback" and c.solution.iterations == hand_over


# --------------------------------------------------------------------------------------------
# 4. soundness against closed loops
# --------------------------------------------------------------------------------------------

def test_horizon_bound_holds_in_closed_loop(cert, problem):
    ctl = cert.controller()
    bound = cert.horizon_bound(ctl, H_CHECK)
    cells = some_cells(problem, cert, bound)
    assert len(cells) >= 6 and np.all(bound[cells] >= 0.1)
    refuted = refuted_cells(cert.plant, ctl, bound, cells, cert.plant.theta_set.vertices)
    assert not refuted.any(), f"closed loops refute the bound of cells {cells[refuted]}"


def test_closed_loop_check_catches_a_theta_outside(cert, problem):
    """The check above is not vacuous: at θ far outside Θ (20 times its radius) it refutes the
    certificate (best of both: from cells of either controller)."""
    ctl = cert.controller()
    bound = cert.horizon_bound(ctl, H_CHECK)
    cells = some_cells(problem, cert, bound)
    far = np.array([[-2.0, -2.0]])
    assert not cert.plant.theta_set.contains(far[0])
    with pytest.warns(UserWarning, match="outside the Θ"):  # simulate says so
        refuted = refuted_cells(cert.plant, ctl, bound, cells, far)
    if cert.method == "best":
        use = np.asarray(cert.use_second).reshape(-1)[cells]
        assert refuted[use].any() and refuted[~use].any()
    assert refuted.any()


# --------------------------------------------------------------------------------------------
# 5. controller files
# --------------------------------------------------------------------------------------------

def same_inputs(a, b, x0, steps=5, seed=0):
    """a and b give identical inputs from x0 and along random states of the grid."""
    gen = torch.Generator().manual_seed(seed)
    grid = a.grid
    lo, hi = torch.as_tensor(grid.lo), torch.as_tensor(grid.hi)
    a.reset(x0)
    b.reset(x0)
    x = x0
    for _ in range(steps):
        ua, ub = a.step(x), b.step(x)
        assert torch.equal(ua, ub)
        assert torch.equal(a.q, b.q)
        x = lo + (hi - lo) * torch.rand(x0.shape, generator=gen, dtype=torch.float64)


def test_controller_save_load(cert, problem, tmp_path):
    c = cert.controller()
    gen = torch.Generator().manual_seed(1)
    grid = problem.grid
    x0 = torch.cat([grid.centres(), torch.as_tensor(grid.lo) + torch.as_tensor(
        grid.hi - grid.lo) * torch.rand(200, grid.dim, generator=gen, dtype=torch.float64)])
    if isinstance(c, BestOfController):
        c.save_run(tmp_path)
        assert (tmp_path / "controller.npz").exists()
        assert (tmp_path / "controller_imdp.npz").exists()
        first = Controller.load(tmp_path / "controller.npz")
        second = Controller.load(tmp_path / "controller_imdp.npz")
        for got, want in ((first, c.first), (second, c.second)):
            assert torch.equal(got.policy, want.policy) and torch.equal(got.inputs, want.inputs)
        use = torch.as_tensor(cert.arrays()["use_imdp"].reshape(-1))  # arrays.npz's map
        assert torch.equal(use, c.use_second)
        loaded = BestOfController(first, second, use)
    else:
        c.save(tmp_path / "c.npz")
        loaded = Controller.load(tmp_path / "c.npz")
        assert torch.equal(loaded.policy, c.policy) and torch.equal(loaded.inputs, c.inputs)
    same_inputs(c, loaded, x0)


# --------------------------------------------------------------------------------------------
# 6. the horizon bound reaches the certificate
# --------------------------------------------------------------------------------------------

def test_horizon_bound_reaches_the_certificate(cert):
    ctl = cert.controller()
    long = cert.horizon_bound(ctl, H_LONG)
    short = cert.horizon_bound(ctl, H_CHECK)
    sat = cert.satisfaction.reshape(-1)
    assert long.shape == sat.shape
    assert np.all(long <= 1.0) and np.all(short >= 0.0)
    assert np.all(short <= long + 1e-12)  # from 0, the bound grows with H
    assert np.all(long >= sat - 1e-9)


def test_stopped_certificate_certifies_its_controller(stopped):
    """Every iterate is sound and certifies its own controller (V ≤ T^μ V), so the horizon
    bound of the controller of a stopped run also reaches that run's map."""
    c, _ = stopped
    long = c.horizon_bound(c.controller(), H_LONG)
    assert np.all(long >= c.satisfaction.reshape(-1) - 1e-9)


# --------------------------------------------------------------------------------------------
# 7. early stops across several iterations (the independent review of the stop wiring)
# --------------------------------------------------------------------------------------------

def test_a_time_budget_holds_for_each_set_of_an_imdp_sweep(problem):
    """``solver.time_budget`` is per value iteration: an IMDP sweep over two Θ gives both
    certificates, each stopped at its own budget (it dropped the second set once)."""
    sets = (problem.system.theta_set, ParameterSet.box([-0.05, -0.05], [0.05, 0.05]))
    p = dataclasses.replace(problem, theta_sets=sets)
    syn = synthesize(p, IMDP(ImdpOptions(backup="dual", levels=4),
                             SolverOptions(time_budget=1e-9, progress=False)))
    assert len(syn) == 2
    assert [c.solution.stopped_by for c in syn] == ["time_budget", "time_budget"]
    assert [c.plant.theta_set for c in syn] == list(sets)


def test_best_stops_both_halves_when_the_user_stops_the_first(problem):
    """A signal (Ctrl-C) during the SSR half ends the IMDP half after its first (sound) sweep,
    and the best-of certificate says it was the signal (exit status 130)."""
    import os
    import signal

    sent = []

    def ctrl_c_at_sweep_2(sweep, residual):
        if sweep == 2 and not sent:
            sent.append(sweep)
            os.kill(os.getpid(), signal.SIGINT)  # caught by the iteration's handler

    best = Best(SSR(SsrOptions(eps2=1.0), SolverOptions(progress=False)),
                IMDP(ImdpOptions(backup="dual", levels=4), SolverOptions(progress=False)))
    c = only(synthesize(problem, best, callback=ctrl_c_at_sweep_2))
    assert c.first.solution.stopped_by == "signal" and c.first.solution.iterations == 2
    assert c.second.solution.iterations == 1 and c.second.solution.stopped_by == "callback"
    assert c.summary()["stopped_by"] == "signal" and c.interrupted


def test_the_reason_that_matters_most_is_reported():
    """Best's ``stopped_by``: a signal in either half wins over the other's time budget (the
    exit status follows it); the run's status reads every set of a sweep."""
    from ssr_torch.app.results import interrupted_by_signal
    from ssr_torch.certificates import _first_reason

    assert _first_reason("time_budget", "signal") == "signal"
    assert _first_reason(None, "time_budget") == "time_budget" and _first_reason(None) is None
    assert interrupted_by_signal({"interrupted": True, "stopped_by": "signal"})
    assert not interrupted_by_signal({"interrupted": True, "stopped_by": "time_budget"})
    assert interrupted_by_signal({"interrupted": False, "stopped_by": None,
                                  "sweep_stopped_by": [None, "signal"]})
    assert interrupted_by_signal({"interrupted": True})  # a result.json from before stopped_by
    assert not interrupted_by_signal({"interrupted": False})
