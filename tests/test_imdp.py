"""The interval-MDP certificate (DESIGN §10): bounds, adversary, Storm, closed loop."""

import numpy as np
import pytest
import torch
from scipy.optimize import linprog
from scipy.stats import norm

from ssr_torch.grid import Grid, input_levels
from ssr_torch.errors import InputError
from ssr_torch.imdp import (best_of, cell_status, closed_loop, imdp_bounds, imdp_successors,
                            imdp_value_iteration, o_maximise, plan_backup, synthesize_imdp)
from ssr_torch.spec import spec_dfa
from ssr_torch.refinement import Controller, clopper_pearson_upper, simulate
from ssr_torch.spec import MAY, MUST, NONE, Box, make_regions
from ssr_torch.systems import GaussianNoise, LinearParametricSystem, ParameterSet

from cases import (LINEAR_REGIONS, VDP_REGIONS, linear_grid, linear_system, vanderpol_grid,
                   vanderpol_system)


@pytest.fixture(autouse=True)
def one_thread():
    # small tensors: a second thread only adds contention on a shared machine
    old = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(old)


def linear_case(n, radius=0.09):
    """conf/system/linear.yaml on an n × n grid (region bounds on cell edges for n = 10, 20)."""
    return linear_system(radius), linear_grid(n), "!p2 U p1", make_regions(LINEAR_REGIONS, 2), 3


def vanderpol_case(n):
    """conf/system/vanderpol.yaml on an n × n grid."""
    return vanderpol_system(), vanderpol_grid(n), "p1 U p2", make_regions(VDP_REGIONS, 2), 5


def chain3_case(n=6, drift=0.05, cov=0.25):
    """A 3-D integrator chain (τ = 0.2, shared axis-rows: the contraction steps) with a drift
    θ ∈ [−drift, drift] on the last integrator, on [−3, 3]³."""
    t = 0.2
    A = np.array([[1, t, t * t / 2], [0, 1, t], [0, 0, 1]])
    B = np.array([[t ** 3 / 6], [t * t / 2], [t]])
    s = LinearParametricSystem(A, B, GaussianNoise(cov * np.eye(3)),
                               ParameterSet.box([-drift], [drift]), [0.0], [-1.0], [1.0],
                               E=np.array([[0.0], [0.0], [1.0]]))
    regions = {"safe": Box((-3.0,) * 3, (3.0,) * 3), "goal": Box((-1.0,) * 3, (1.0,) * 3)}
    return s, Grid([-3] * 3, [3] * 3, (n, n, n)), "safe U goal", regions, 3


def coupled3_case(n=6):
    """A 3-D system whose every mean coordinate depends on every state coordinate (no shared
    axis-rows: the window-box gather), Θ a box on all axes."""
    A = np.array([[0.8, 0.1, 0.05], [0.05, 0.85, 0.1], [0.1, 0.05, 0.8]])
    s = LinearParametricSystem(A, np.ones((3, 1)), GaussianNoise(0.25 * np.eye(3)),
                               ParameterSet.box([-0.05] * 3, [0.05] * 3), [0.0] * 3, [-0.5],
                               [0.5])
    regions = {"safe": Box((-3.0,) * 3, (3.0,) * 3), "goal": Box((-1.0,) * 3, (1.0,) * 3)}
    return s, Grid([-3] * 3, [3] * 3, (n, n, n)), "safe U goal", regions, 3


def bas_like_case():
    """4-D, axes coupled in pairs (x1, x3) and (x2, x4) like BAS: the greedy axis order."""
    A = np.array([[0.67, 0, 0.03, 0], [0, 0.68, 0, 0.02], [0.9, 0, 0.05, 0], [0, 0.8, 0, 0.2]])
    s = LinearParametricSystem(A, np.array([[0.13], [0.14], [0.0], [0.0]]),
                               GaussianNoise(np.diag([0.04, 0.04, 0.09, 0.09])),
                               ParameterSet.box([-0.05] * 4, [0.05] * 4), [0.0] * 4, [-1.0],
                               [1.0])
    regions = {"safe": Box((-1.0,) * 4, (1.0,) * 4)}
    return s, Grid([-1, -1, -1, -1], [1, 1, 1, 1], (5, 5, 3, 3)), "G[<=3] safe", regions, 3


def sampled_probabilities(system, grid, kernel, rows, samples, rng):
    """Exact P(x⁺ ∈ cell j) (scipy normal CDFs) for x uniform in the row's cell and θ uniform in
    Θ's box and at its vertices, for the listed successors j of each row, plus the outside."""
    N = kernel.n_cells
    idx, _, _ = kernel.row_successors(torch.as_tensor(rows))
    centres = grid.centres().numpy()
    sigma = system.noise.sigma
    ts = system.theta_set
    out = []
    for k, r in enumerate(rows):
        u, n = divmod(int(r), N)
        x = centres[n] + (rng.uniform(-0.5, 0.5, (samples, grid.dim)) * grid.width)
        th = np.concatenate([rng.uniform(ts.lo, ts.hi, (samples - len(ts.vertices), ts.dim)),
                             ts.vertices])
        m = system.mean(torch.as_tensor(x), torch.as_tensor(kernel.inputs[u]).expand(samples, -1),
                        torch.as_tensor(th)).numpy()  # [samples, n]
        j = idx[k].numpy()
        P = np.ones((samples, len(j)))
        for d in range(grid.dim):
            jd = (j // int(np.prod(grid.cells[d + 1:]))) % grid.cells[d]
            e = grid.edges(d)
            P *= (norm.cdf((e[jd + 1][None] - m[:, d:d + 1]) / sigma[d])
                  - norm.cdf((e[jd][None] - m[:, d:d + 1]) / sigma[d]))
        out.append((P, 1.0 - P.sum(axis=1)))
    return out


def containment_violations(system, grid, kernel, seed=0, n_rows=40, samples=64):
    rng = np.random.default_rng(seed)
    rows = rng.choice(kernel.n_inputs * kernel.n_cells, size=n_rows, replace=False)
    _, lo, hi = kernel.row_successors(torch.as_tensor(rows))
    bad = 0
    for k, (P, out) in enumerate(sampled_probabilities(system, grid, kernel, rows, samples, rng)):
        l, h = lo[k].numpy(), hi[k].numpy()
        # with kernel.lumped, listed successors with P̲ = 0 are in the outside state (P̄ = 0)
        gone = (l == 0) & (h == 0) if kernel.lumped else np.zeros(len(l), dtype=bool)
        lumped = (P * gone[None]).sum(axis=1)
        listed = np.where(gone[None], 0.0, P)
        bad += int((listed < l[None]).sum() + (listed > h[None]).sum())
        o = out + lumped
        tol = 1e-13  # the test's own rounding of 1 − Σ P
        bad += int((o < float(kernel.out_lower[rows[k]]) - tol).sum()
                   + (o > float(kernel.out_upper[rows[k]]) + tol).sum())
    return bad


@pytest.mark.parametrize("case", [linear_case(10), linear_case(40), vanderpol_case(12),
                                  vanderpol_case(30), chain3_case(), coupled3_case()],
                         ids=["lin10", "lin40", "vdp12", "vdp30", "chain3", "coupled3"])
@pytest.mark.parametrize("lump", [False, True], ids=["kept", "lumped"])
def test_bounds_contain_sampled_probabilities(case, lump):
    system, grid, _, _, ipa = case
    k = imdp_bounds(system, grid, input_levels(system.input_lo, system.input_hi, ipa), lump=lump)
    assert containment_violations(system, grid, k) == 0
    # the bounds are not vacuous: most listed rows have real mass bounds
    assert float(k.lower[0].sum(dim=1).max()) > 0.3


@pytest.mark.parametrize("case, quantum", [(vanderpol_case(30), 1.5), (coupled3_case(), [0.5, 1, 2]),
                                           (linear_case(40), 3.0)],
                         ids=["vdp30", "coupled3", "lin40"])
def test_quantised_mean_boxes_contain_sampled_probabilities(case, quantum):
    """Mean boxes widened to a lattice (abstraction.imdp_mean_quantum) still give bounds that
    contain the true transition probabilities, and rows then share axis-rows."""
    system, grid, _, _, ipa = case
    inputs = input_levels(system.input_lo, system.input_hi, ipa)
    k = imdp_bounds(system, grid, inputs, mean_quantum=quantum)
    assert containment_violations(system, grid, k) == 0
    exact = imdp_bounds(system, grid, inputs)
    assert sum(f.shape[0] for f in k.lower) < sum(f.shape[0] for f in exact.lower)
    assert k.mean_quantum == tuple(np.broadcast_to(np.asarray(quantum, float), (grid.dim,)))


def test_quantised_boxes_are_lattice_hulls():
    """_quantise_outward: contains the box exactly (also for points on the lattice and float
    noise around it), lies on the lattice, is at most one step wider per side than needed,
    and leaves axes with quantum 0 alone."""
    from ssr_torch.imdp import _quantise_outward

    grid = Grid([-3.0, -1.0], [3.0, 2.0], (7, 9))
    q = np.array([0.7, 0.0])
    step = torch.as_tensor(grid.width * q)
    g = torch.Generator().manual_seed(3)
    a = torch.rand(4000, 2, generator=g, dtype=torch.float64) * 8 - 4
    w = torch.rand(4000, 2, generator=g, dtype=torch.float64) * 0.5
    lattice = -3.0 + torch.randint(-10, 40, (1000,), generator=g).double() * step[0]
    a[:1000, 0] = lattice  # exactly on the lattice (as computed) and a few ulps either side
    a[1000:2000, 0] = torch.nextafter(lattice, torch.full_like(lattice, 9.0))
    a[2000:3000, 0] = torch.nextafter(lattice, torch.full_like(lattice, -9.0))
    lo, hi = a, a + w
    qlo, qhi = _quantise_outward(lo, hi, grid, q)
    assert (qlo <= lo).all() and (qhi >= hi).all()
    k = (qlo[:, 0] + 3.0) / step[0]
    assert torch.allclose(k, k.round(), atol=1e-9)
    assert ((lo[:, 0] - qlo[:, 0]) < step[0] * (1 + 1e-9)).all()
    assert ((qhi[:, 0] - hi[:, 0]) < step[0] * (1 + 1e-9)).all()
    assert torch.equal(qlo[:, 1], lo[:, 1]) and torch.equal(qhi[:, 1], hi[:, 1])


def test_containment_catches_inward_quantisation(monkeypatch):
    """The containment check sees a lattice rounding that is not outward (to the nearest
    lattice point: it can cut a mean box)."""
    import ssr_torch.imdp as M

    def nearest(lo, hi, grid, quantum):
        base = torch.as_tensor(grid.lo, dtype=torch.float64)
        qd = torch.as_tensor(grid.width * quantum, dtype=torch.float64)
        return (base + torch.round((lo - base) / qd) * qd,
                base + torch.round((hi - base) / qd) * qd)

    system, grid, _, _, ipa = vanderpol_case(30)
    monkeypatch.setattr(M, "_quantise_outward", nearest)
    k = imdp_bounds(system, grid, input_levels(system.input_lo, system.input_hi, ipa),
                    mean_quantum=2.0)
    assert containment_violations(system, grid, k) > 0


def test_mean_quantum_is_checked():
    from ssr_torch.options import AbstractionOptions

    for bad in (-1.0, [1.0, float("nan")], "coarse", "1.5", True, [1.0, False], [[1.0]]):
        with pytest.raises(InputError, match="imdp_mean_quantum"):
            AbstractionOptions(imdp_mean_quantum=bad)
    system, grid, _, _, ipa = vanderpol_case(12)
    inputs = input_levels(system.input_lo, system.input_hi, ipa)
    with pytest.raises(InputError, match="imdp_mean_quantum.*3 entries.*2 axes"):
        imdp_bounds(system, grid, inputs, mean_quantum=[1.0, 1.0, 1.0])
    # a lattice step wider than the grid, or too fine to be represented beside the coordinates
    for bad in (1e308, 13.0, 1e-310, [1.0, 1e-14]):
        with pytest.raises(InputError, match="imdp_mean_quantum.*lattice step"):
            imdp_bounds(system, grid, inputs, mean_quantum=bad)


def test_containment_catches_a_smaller_theta():
    """An IMDP built for Θ = {0} does not contain the transitions of θ ∈ [−0.09, 0.09]²."""
    system, grid, *_ = linear_case(40)
    small, *_ = linear_case(40, radius=0.0)
    k = imdp_bounds(small, grid, input_levels(system.input_lo, system.input_hi, 3))
    assert containment_violations(system, grid, k) > 0


def test_exact_cell_labels():
    system, grid, _, regions, _ = linear_case(10)  # h = 2: region bounds on cell edges
    st = cell_status(system, grid, regions, ["p1"]).reshape(10, 10)
    # p1 = [4, 10] × [−4, 0]: cells 7..9 along axis 0, 3..4 along axis 1 lie inside
    want = torch.full((10, 10), NONE, dtype=torch.int8)
    want[7:, 3:5] = MUST
    assert torch.equal(st, want)
    g2 = Grid([-10, -10], [10, 10], (15, 15))  # edges off the region bounds: partial cells
    st2 = cell_status(system, g2, regions, ["p1"]).reshape(15, 15)
    c = g2.centres().reshape(15, 15, 2)
    inside = (c[..., 0] > 4) & (c[..., 1] < 0) & (c[..., 1] > -4)
    assert bool((st2[~inside] != MUST).all())
    assert int((st2 == MAY).sum()) > 0 and int((st2 == MUST).sum()) > 0


def lp_minimum(v, lo, hi, olo, ohi):
    c = np.concatenate([v, [0.0]])
    res = linprog(c, A_eq=np.ones((1, len(c))), b_eq=[1.0],
                  bounds=list(zip(np.r_[lo, olo], np.r_[hi, ohi])), method="highs")
    assert res.status == 0
    return res.fun


def test_o_maximise_against_lp():
    rng = np.random.default_rng(1)
    for _ in range(200):
        S = int(rng.integers(1, 9))
        p = rng.dirichlet(np.ones(S + 1))  # a feasible point: bounds around it
        lo = np.clip(p[:-1] - rng.uniform(0, 0.3, S), 0, 1)
        hi = np.clip(p[:-1] + rng.uniform(0, 0.3, S), 0, 1)
        olo, ohi = max(0.0, p[-1] - rng.uniform(0, 0.2)), min(1.0, p[-1] + rng.uniform(0, 0.2))
        v = rng.uniform(0, 1, S)
        v[rng.uniform(size=S) < 0.2] = 0.0  # ties with the outside state
        got = o_maximise(torch.tensor(v)[None, None], torch.tensor(lo)[None],
                         torch.tensor(hi)[None], torch.tensor([olo]), torch.tensor([ohi]))
        assert abs(float(got) - lp_minimum(v, lo, hi, olo, ohi)) < 1e-9


def test_o_maximise_against_vertex_enumeration():
    """Brute force: the minimum of a linear function over {P̲ ≤ p ≤ P̄, Σp = 1} is at a vertex,
    where all but one coordinate sit at a bound."""
    import itertools

    rng = np.random.default_rng(2)
    for _ in range(50):
        S = 4
        p = rng.dirichlet(np.ones(S + 1))
        lo = np.clip(p - rng.uniform(0, 0.4, S + 1), 0, 1)
        hi = np.clip(p + rng.uniform(0, 0.4, S + 1), 0, 1)
        v = np.r_[rng.uniform(0, 1, S), 0.0]  # the last one is the outside state
        best = np.inf
        for free in range(S + 1):
            others = [i for i in range(S + 1) if i != free]
            for pick in itertools.product((0, 1), repeat=S):
                q = np.empty(S + 1)
                q[others] = np.where(np.array(pick) == 0, lo[others], hi[others])
                q[free] = 1.0 - q[others].sum()
                if lo[free] - 1e-12 <= q[free] <= hi[free] + 1e-12:
                    best = min(best, float(q @ v))
        got = o_maximise(torch.tensor(v[:S])[None, None], torch.tensor(lo[:S])[None],
                         torch.tensor(hi[:S])[None], torch.tensor(lo[S:]), torch.tensor(hi[S:]))
        assert abs(float(got) - best) < 1e-9


@pytest.mark.slow
def test_dual_levels_below_exact_and_tight_with_many_levels():
    system, grid, f, regions, ipa = linear_case(20)
    exact = synthesize_imdp(system, grid, f, regions, inputs_per_axis=ipa, method="sort",
                            tol=0, max_iter=15).satisfaction_map
    few = synthesize_imdp(system, grid, f, regions, inputs_per_axis=ipa, method="dual",
                          levels=4, tol=0, max_iter=15).satisfaction_map
    many = synthesize_imdp(system, grid, f, regions, inputs_per_axis=ipa, method="dual",
                           levels=4000, tol=0, max_iter=15).satisfaction_map
    assert (few <= exact + 1e-12).all() and (many <= exact + 1e-12).all()
    assert (exact - few).max() > 1e-3  # few levels do lose something
    assert (exact - many).max() < 1e-3


def explicit_contraction(kernel, values, which):
    """Σ_j P(j | r) values[l, j] row by row from the explicit successor lists."""
    idx, lo, hi = kernel.row_successors(torch.arange(kernel.n_inputs * kernel.n_cells))
    P = lo if which == "lower" else hi
    return (values[:, idx] * P[None]).sum(dim=-1)


@pytest.mark.parametrize("make, quantum", [(chain3_case, 0), (coupled3_case, 0), (bas_like_case, 0),
                                           (lambda: linear_case(12), 0),
                                           (lambda: vanderpol_case(40), 1.0)],
                         ids=["chain3", "coupled3", "bas4", "lin12", "vdp40-quantised"])
def test_contraction_plans_match_explicit_rows(make, quantum):
    """Every split of the contraction (t axis steps, then the window-box gather of the axes
    left) gives Σ_j P̲_j v_j and Σ_j P̄_j v_j of the explicit rows (the quantised Van der Pol
    kernel: a last step that is one GEMM over all pairs, few of them used)."""
    system, grid, _, _, ipa = make()
    k = imdp_bounds(system, grid, input_levels(system.input_lo, system.input_hi, ipa),
                    mean_quantum=quantum)
    if quantum:  # the last step: a GEMM that computes > 8× the outputs it keeps
        first, last = k.plan(split=grid.dim)["steps"]
        pairs = k.lower[last["axis"]].shape[0] * first["heads"].shape[0]
        assert isinstance(last["dense"], torch.Tensor) and 8 * last["heads"].shape[0] < pairs
    v = torch.rand(5, grid.n_cells, generator=torch.Generator().manual_seed(0),
                   dtype=torch.float64)
    want = {w: explicit_contraction(k, v, w) for w in ("lower", "upper")}
    chosen = k.plan()
    for t in range(grid.dim + 1):
        k._plan = k.plan(split=t)
        assert len(k._plan["steps"]) == t
        for w in ("lower", "upper"):
            got = k.contract(v, w, budget=2 * k._plan["bytes_per_column"])  # column blocks
            assert torch.allclose(got, want[w], rtol=1e-12, atol=1e-14), (t, w)
    k._plan = chosen
    # the check is not vacuous: the upper factors do not give the lower sums
    assert (k.contract(v, "upper") - want["lower"]).abs().max() > 1e-3


def lp_backup_iteration(kernel, succ, dfa, sweeps):
    """Robust value iteration with an LP (scipy) per row and DFA state: independent of
    o_maximise and of the contraction plans."""
    acc = np.asarray(dfa.accepting)
    active = [q for q in range(dfa.n_states) if not acc[q] and q != dfa.sink]
    U, N = kernel.n_inputs, kernel.n_cells
    idx, lo, hi = (t.numpy() for t in kernel.row_successors(torch.arange(U * N)))
    olo, ohi = kernel.out_lower.numpy(), kernel.out_upper.numpy()
    s = succ.numpy()
    V = np.zeros((dfa.n_states, N))
    V[acc] = 1.0
    for _ in range(sweeps):
        # W(q, j) = min over q' ∈ τ̄(q, j) of max(1_F(q'), V(q', j))
        Wv = {q: np.min(np.where(s[q], np.maximum(acc[:, None], V), np.inf), axis=0)
              for q in active}
        new = V.copy()
        for q in active:
            # all-zero rows have minimum 0 (values ≥ 0); every other row is an LP
            E = np.array([lp_minimum(Wv[q][idx[r]], lo[r], hi[r], olo[r], ohi[r])
                          if Wv[q][idx[r]].any() else 0.0 for r in range(U * N)]).reshape(U, N)
            new[q] = np.clip(E.max(axis=0) - kernel.rounding_margin, 0.0, 1.0)
        V = new
    return V


@pytest.mark.parametrize("make, sweeps", [(lambda: chain3_case(5, cov=0.04), 1),
                                          (lambda: coupled3_case(4), 2)],
                         ids=["chain3", "coupled3"])
def test_3d_backups_against_lp_iteration(make, sweeps):
    """n = 3: the sort iteration equals an LP-per-row iteration (brute force); the dual one
    stays below it and is close with many levels."""
    system, grid, _, regions, ipa = make()
    dfa = spec_dfa("G[<=2] safe", regions)
    active = [q for q in range(dfa.n_states) if not dfa.accepting[q] and q != dfa.sink]
    U = input_levels(system.input_lo, system.input_hi, ipa)
    k = imdp_bounds(system, grid, U)
    succ = imdp_successors(system, grid, regions, dfa)
    acc = torch.tensor(dfa.accepting)
    want = lp_backup_iteration(k, succ, dfa, sweeps)
    sort = imdp_value_iteration(k, succ, acc, initial=dfa.initial, sink=dfa.sink, tol=0,
                                max_iter=sweeps, method="sort").value[0].numpy()
    assert want[active].max() > 0.1  # not trivial
    assert np.abs(sort - want).max() < 1e-6  # HiGHS' feasibility tolerance is 1e-7
    for K, close in ((4, None), (2000, 2e-3)):
        dual = imdp_value_iteration(k, succ, acc, initial=dfa.initial, sink=dfa.sink, tol=0,
                                    max_iter=sweeps, method="dual", levels=K).value[0].numpy()
        assert (dual <= sort + 1e-12).all()
        if close:
            assert np.abs(dual - sort).max() < close


def test_memory_plan_refuses_before_allocating():
    system, grid, f, regions, ipa = chain3_case(8)
    k = imdp_bounds(system, grid, input_levels(system.input_lo, system.input_hi, ipa))
    with pytest.raises(InputError, match="solver.memory_budget.*GiB"):
        plan_backup(k, 2, method="dual", memory_budget=10_000)
    with pytest.raises(InputError, match="solver.memory_budget"):
        synthesize_imdp(system, grid, f, regions, inputs_per_axis=ipa, method="sort",
                        memory_budget=10_000)
    p = plan_backup(k, 2, method="auto", memory_budget=2**30)
    assert p.method in ("sort", "product") and p.bytes <= 2**30


def test_lumping_is_sound_but_looser():
    """Keeping the P̲ = 0 slabs (the default) gives bounds at least as high as lumping them into
    the outside state, and much higher on a grid coarse against the noise."""
    system, grid, _, regions, ipa = chain3_case(6, cov=0.01)  # σ = 0.1, cells 1 wide
    kept = synthesize_imdp(system, grid, "G[<=3] safe", regions, inputs_per_axis=ipa,
                           method="sort", tol=1e-8).satisfaction_map
    lumped = synthesize_imdp(system, grid, "G[<=3] safe", regions, inputs_per_axis=ipa,
                             method="sort", tol=1e-8, lump=True).satisfaction_map
    assert (kept >= lumped - 1e-9).all()
    assert kept.max() > 0.5 and lumped.max() < 0.1


stormpy = pytest.importorskip("stormpy")


@pytest.mark.parametrize("case", [linear_case(10), vanderpol_case(12), coupled3_case(6)],
                         ids=["lin10", "vdp12", "coupled3"])
def test_agrees_with_storm(tmp_path, case):
    from ssr_torch.storm import export_imdp_drn, storm_imdp_values

    system, grid, f, regions, ipa = case
    r = synthesize_imdp(system, grid, f, regions, inputs_per_axis=ipa, method="sort",
                        tol=1e-10, max_iter=100_000, lump=True)  # the export needs P̲ > 0
    assert r.solution.converged
    active = export_imdp_drn(tmp_path / "imdp.drn", r.kernel, r.successors, r.dfa.accepting,
                             r.dfa.sink)
    storm = storm_imdp_values(tmp_path / "imdp.drn")
    ours = r.solution.value[0, torch.as_tensor(active)].reshape(-1).numpy()
    assert ours.max() > 0.1  # not trivial
    assert np.abs(storm[: len(ours)] - ours).max() < 1e-6


def test_storm_export_of_a_kept_kernel_is_a_lower_bound(tmp_path):
    """A kernel with P̲ = 0 < P̄ successors (the solver's default, lump=False) exports with
    those successors folded into fail: Storm's value is the lumped kernel's (sound, below the
    kept one's), never above what the kept kernel certifies."""
    from ssr_torch.storm import export_imdp_drn, storm_imdp_values

    system, grid, _, regions, ipa = chain3_case(6, cov=0.01)  # kept ≫ lumped here
    kw = dict(inputs_per_axis=ipa, method="sort", tol=1e-10, max_iter=100_000)
    kept = synthesize_imdp(system, grid, "G[<=3] safe", regions, **kw)
    lumped = synthesize_imdp(system, grid, "G[<=3] safe", regions, lump=True, **kw)
    assert not kept.kernel.lumped and any(bool((lo == 0).any()) for lo in kept.kernel.lower)
    active = export_imdp_drn(tmp_path / "kept.drn", kept.kernel, kept.successors,
                             kept.dfa.accepting, kept.dfa.sink)
    storm = storm_imdp_values(tmp_path / "kept.drn")
    v_kept = kept.solution.value[0, torch.as_tensor(active)].reshape(-1).numpy()
    v_lumped = lumped.solution.value[0, torch.as_tensor(active)].reshape(-1).numpy()
    assert v_kept.max() > 0.5 and v_lumped.max() < 0.1  # the two kernels differ
    assert np.abs(storm[: len(v_kept)] - v_lumped).max() < 1e-6
    assert (storm[: len(v_kept)] <= v_kept + 1e-9).all()


@pytest.mark.slow
def test_storm_catches_a_wrong_kernel(tmp_path):
    """Storm on the IMDP for Θ = [−0.09, 0.09]² disagrees with our iteration for Θ = {0}."""
    from ssr_torch.storm import export_imdp_drn, storm_imdp_values

    system, grid, f, regions, ipa = linear_case(10)
    small, *_ = linear_case(10, radius=0.0)
    r = synthesize_imdp(system, grid, f, regions, inputs_per_axis=ipa, method="sort", tol=1e-10,
                        lump=True)
    wrong = synthesize_imdp(small, grid, f, regions, inputs_per_axis=ipa, method="sort", tol=1e-10,
                            lump=True)
    active = export_imdp_drn(tmp_path / "imdp.drn", r.kernel, r.successors, r.dfa.accepting,
                             r.dfa.sink)
    storm = storm_imdp_values(tmp_path / "imdp.drn")
    ours = wrong.solution.value[0, torch.as_tensor(active)].reshape(-1).numpy()
    assert np.abs(storm[: len(ours)] - ours).max() > 1e-3


def monte_carlo(certified_for, plant, thetas, H=20, cells=12, loops=400, alpha=0.01, seed=0,
                method="sort"):
    """(violations, checks): Clopper–Pearson upper bounds of P(accept within H) below V_H."""
    system, grid, f, regions, ipa = certified_for
    r = synthesize_imdp(system, grid, f, regions, inputs_per_axis=ipa, method=method, tol=1e-6,
                        max_iter=60)
    ev = imdp_value_iteration(r.kernel, r.successors, torch.tensor(r.dfa.accepting),
                              initial=r.dfa.initial, sink=r.dfa.sink, tol=0, max_iter=H,
                              method=method, policy=r.solution.policy)
    bound = ev.satisfaction[0].numpy()
    rng = np.random.default_rng(seed)
    chosen = rng.choice(np.nonzero(bound > 0.05)[0], size=cells, replace=False)
    level = alpha / (cells * len(thetas))
    centres = grid.centres().numpy()[chosen]
    violations = 0
    for i, th in enumerate(thetas):
        x0 = (centres[:, None] + rng.uniform(-0.5, 0.5, (cells, loops, 2)) * grid.width)
        acc = closed_loop(r, regions, torch.as_tensor(x0.reshape(-1, 2)), th, H,
                          seed=seed + i).reshape(cells, loops).numpy()
        upper = clopper_pearson_upper(acc.sum(axis=1), loops, level)
        violations += int((upper < bound[chosen]).sum())
    return violations, cells * len(thetas)


def test_monte_carlo_linear_controller():
    case = linear_case(20)
    thetas = list(case[0].theta_set.vertices) + [np.zeros(2)]
    violations, checks = monte_carlo(case, case[0], thetas)
    assert checks == 60 and violations == 0


def test_monte_carlo_catches_a_plant_outside_theta():
    """A certificate for Θ = {0} fails on plants with θ far outside it."""
    case = linear_case(20, radius=0.0)
    thetas = [np.array([-1.5, 1.5]), np.array([-1.5, -1.5])]
    violations, _ = monte_carlo(case, case[0], thetas)
    assert violations > 0


def test_best_of_takes_the_higher_bound():
    from ssr_torch.pipeline import build_abstraction, synthesize

    system, grid, f, regions, ipa = linear_case(20)
    ssr = synthesize(build_abstraction(system, grid, f, regions, inputs_per_axis=ipa))
    imdp = synthesize_imdp(system, grid, f, regions, inputs_per_axis=ipa, method="sort",
                           tol=0, max_iter=30)
    b = best_of(ssr, imdp)
    s = ssr.solution.satisfaction[0].numpy().reshape(grid.cells)
    assert np.array_equal(b.satisfaction, np.maximum(s, imdp.satisfaction_map))
    assert np.array_equal(b.use_imdp, imdp.satisfaction_map > s)


# ------------------------------------------------------------------ the product backup

def test_sliding_extremes_against_unfold():
    from ssr_torch.imdp import _sliding

    g = torch.Generator().manual_seed(0)
    for n in (1, 2, 3, 7, 16, 31, 150):
        X = torch.randn(2, n, 3, generator=g, dtype=torch.float64)
        for W in range(1, n + 1):
            win = X.unfold(1, W, 1)  # [2, n − W + 1, 3, W]
            assert torch.equal(_sliding(X, W, largest=False), win.amin(dim=-1)), (n, W)
            assert torch.equal(_sliding(X, W, largest=True), win.amax(dim=-1)), (n, W)


def axis_o_max(kernel, d, a, x):
    """Exact 1-D robust expectations min over {P̲_d ≤ p ≤ P̄_d, 0 ≤ p_out ≤ ō_d, Σ = 1} of
    p·x (x_out = 0) for axis-rows a [M] and window values x [L, M, W] (o_maximise)."""
    o = kernel.axis_outside(d)[a]
    return o_maximise(x, kernel.lower[d][a], kernel.upper[d][a], torch.zeros_like(o), o)


def nested_exact_2d(kernel, values):
    """The exact minimum over the *product* set, by nested 1-D O-maximisation in the plan's
    axis order (the inner minimiser chosen per outer cell): values [N] → [U·N]."""
    plan = kernel.plan()
    assert plan["box"] is None and len(plan["steps"]) == 2
    k0, k1 = plan["steps"][0]["axis"], plan["steps"][1]["axis"]
    n = kernel.grid.cells
    V = values.reshape(n)
    R0 = kernel.lower[k0].shape[0]
    W0 = kernel.lower[k0].shape[1]
    # inner: for every axis-row a0 of k0 and every cell j1 of k1
    a0 = torch.arange(R0).repeat_interleave(n[k1])
    j1 = torch.arange(n[k1]).repeat(R0)
    col = kernel.starts[k0][a0][:, None] + torch.arange(W0)
    x = V[col, j1[:, None]] if k0 == 0 else V[j1[:, None], col]
    inner = axis_o_max(kernel, k0, a0, x[None])[0].reshape(R0, n[k1])
    # outer: per row, along k1 over the window of its axis-row, values inner[a0(r), ·]
    r = torch.arange(kernel.n_inputs * kernel.n_cells)
    b0, b1 = kernel.rows[k0][r], kernel.rows[k1][r]
    W1 = kernel.lower[k1].shape[1]
    col = kernel.starts[k1][b1][:, None] + torch.arange(W1)
    return axis_o_max(kernel, k1, b1, inner[b0[:, None], col][None])[0]


@pytest.mark.parametrize("case, quantum", [(linear_case(10), 0), (linear_case(24), 0),
                                           (vanderpol_case(16), 1.0)],
                         ids=["lin10", "lin24", "vdp16-quantised"])
def test_product_backup_below_the_product_minimum(case, quantum):
    """robust_columns ≤ the nested exact minimum over the product set, which is ≥ the joint
    polytope's minimum (every product distribution lies in the joint polytope); more levels
    come close to it."""
    system, grid, *_ , ipa = case
    n = grid.cells[0]
    k = imdp_bounds(system, grid, input_levels(system.input_lo, system.input_hi, ipa),
                    mean_quantum=quantum)
    rows = torch.arange(k.n_inputs * k.n_cells)
    idx, lo, hi = k.row_successors(rows)
    g = torch.Generator().manual_seed(n)
    smooth = torch.rand(grid.cells, generator=g, dtype=torch.float64)
    for v in (torch.rand(k.n_cells, generator=g, dtype=torch.float64),
              (smooth.cumsum(0).cumsum(1) / smooth.sum()).reshape(-1)):  # rough and smooth
        exact = nested_exact_2d(k, v)
        joint = o_maximise(v[idx][None], lo, hi, k.out_lower, k.out_upper)[0]
        assert (exact >= joint - 1e-12).all()
        got = {}
        for K in (2, 3, 5, 9, 17):
            got[K] = k.robust_columns(v[:, None], levels=K)[k.tuple_ids, 0]
            assert (got[K] <= exact + 1e-12).all(), K
        # (one step's levels are nested, but the next step's levels follow its inputs, so
        # more levels raise the bound on the whole, not at every row)
        assert float(got[17].mean()) > float(got[2].mean())
        assert float((exact - got[17]).max()) < 0.05  # 17 levels come close


@pytest.mark.parametrize("case, quantum", [(linear_case(20), 0), (vanderpol_case(16), 0),
                                           (chain3_case(), 0), (coupled3_case(), 0),
                                           (bas_like_case(), 0), (vanderpol_case(30), 1.5)],
                         ids=["lin20", "vdp16", "chain3", "coupled3", "bas4",
                              "vdp30-quantised"])
def test_product_backup_below_sampled_true_expectations(case, quantum):
    """For x in the cell and θ ∈ Θ (random and vertices), the true E[v(x⁺)] (scipy normal
    CDFs, mass off the listed successors worth 0) is never below the product bound, for the
    plan's axis steps and its window-box gather alike (and with quantised mean boxes)."""
    system, grid, *_ , ipa = case
    k = imdp_bounds(system, grid, input_levels(system.input_lo, system.input_hi, ipa),
                    mean_quantum=quantum)
    assert product_violations(system, grid, k) == 0


def test_product_check_catches_inflated_lower_bounds():
    """The check above is not vacuous: lower bounds raised by 30 % claim mass the plant does
    not have, and the bound then exceeds true expectations."""
    system, grid, *_ , ipa = linear_case(20)
    k = imdp_bounds(system, grid, input_levels(system.input_lo, system.input_hi, ipa))
    k.lower = [(f * 1.3).clamp(max=1.0) for f in k.lower]
    k.upper = [torch.maximum(u, l) for u, l in zip(k.upper, k.lower)]
    assert product_violations(system, grid, k) > 0


def product_violations(system, grid, kernel, seed=0, n_rows=30, samples=48):
    rng = np.random.default_rng(seed)
    rows = rng.choice(kernel.n_inputs * kernel.n_cells, size=n_rows, replace=False)
    idx, _, _ = kernel.row_successors(torch.as_tensor(rows))
    bad = 0
    for trial in range(3):
        v = torch.as_tensor(rng.uniform(0, 1, kernel.n_cells))
        if trial == 1:  # a sharp front, where the window extremes differ most
            v = (torch.as_tensor(grid.centres()[:, 0].numpy()) > 0).double()
        for K in (2, 16):
            bound = kernel.robust_columns(v[:, None], levels=K)[kernel.tuple_ids, 0][rows]
            probs = sampled_probabilities(system, grid, kernel, rows, samples, rng)
            for i, (P, _) in enumerate(probs):
                true = P @ v[idx[i]].numpy()  # [samples]
                bad += int((true < float(bound[i]) - 1e-12).sum())
    return bad


def exact_policy_backup(kernel, successors, accepting, sink, value, policy):
    """T^μ(V) with the nested exact product minimum (2-D), for checking certificates."""
    from ssr_torch.synthesis import _worst_successor

    acc = torch.as_tensor(accepting)
    active = ~acc
    active[sink] = False
    act = torch.nonzero(active).flatten()
    W = _worst_successor(successors[act], value)[0]  # [Qa, N]
    U, N = kernel.n_inputs, kernel.n_cells
    out = torch.empty(len(act), N, dtype=value.dtype)
    for i in range(len(act)):
        E = nested_exact_2d(kernel, W[i]).reshape(U, N)
        out[i] = E.gather(0, policy[0, act[i]].clamp(min=0)[None])[0]
    return (out - kernel.product_margin).clamp(0.0, 1.0), act


@pytest.mark.parametrize("n", [12, 30])
def test_product_iteration_certifies_its_policy(n):
    """V ≤ T^μ(V) for the returned policy μ with the exact (nested) product operator — what the
    certificate rests on, although the K-level backup is not monotone — and the bound is
    below the exact fixed point (the sort iteration's on the joint polytope is below it too)."""
    system, grid, f, regions, ipa = linear_case(n)
    r = synthesize_imdp(system, grid, f, regions, inputs_per_axis=ipa, method="product",
                        tol=1e-7)
    assert r.method == "product" and r.solution.converged
    T, act = exact_policy_backup(r.kernel, r.successors, r.dfa.accepting, r.dfa.sink,
                                 r.solution.value, r.solution.policy)
    V = r.solution.value[0, act]
    assert (V <= T + 1e-12).all()
    assert float(V.max()) > 0.5  # not vacuous


def test_product_refines_its_levels_where_two_are_loose():
    """On a coarse grid (intervals wide against the noise) K = 2 alone is loose and the
    iteration goes on with ``levels``; refine = 1 keeps K = 2; both are sound (≤ the exact
    product fixed point reached by many exact-level sweeps is not computed here, but the
    refined map is higher)."""
    system, grid, f, regions, ipa = linear_case(20)
    two = synthesize_imdp(system, grid, f, regions, inputs_per_axis=ipa, method="product",
                          levels=16, tol=1e-7)
    assert two.solution.levels == 16
    k = two.kernel
    only2 = imdp_value_iteration(k, two.successors, torch.tensor(two.dfa.accepting),
                                 initial=two.dfa.initial, sink=two.dfa.sink, tol=1e-7,
                                 method="product", levels=16, refine=1.0,
                                 initial_successors=two.initial_successors)
    assert only2.levels == 2
    assert (two.satisfaction_map.reshape(-1) >= only2.satisfaction[0].numpy() - 1e-12).all()
    assert float(two.satisfaction_map.mean()) > float(only2.satisfaction[0].mean()) + 1e-3


def test_monte_carlo_product_controller():
    case = linear_case(20)
    thetas = list(case[0].theta_set.vertices) + [np.zeros(2)]
    violations, checks = monte_carlo(case, case[0], thetas, method="product")
    assert checks == 60 and violations == 0


def test_product_memory_plan_counts_the_levels():
    system, grid, *_ , ipa = linear_case(20)
    k = imdp_bounds(system, grid, input_levels(system.input_lo, system.input_hi, ipa))
    few = plan_backup(k, 1, method="product", levels=2, memory_budget=2**30)
    many = plan_backup(k, 1, method="product", levels=16, memory_budget=2**30)
    assert many.bytes > few.bytes and many.seconds_product > few.seconds_product
    with pytest.raises(InputError, match="solver.memory_budget.*product"):
        plan_backup(k, 1, method="product", memory_budget=10_000)
    with pytest.raises(InputError, match="imdp_method"):
        plan_backup(k, 1, method="products")


def test_stall_detection_hands_over():
    """A phase whose residual does not halve within a chunk stalls; one that converges does not."""
    from ssr_torch.imdp import STALL_CHUNK, _iterate_until_stall

    creep = lambda v: v + 1e-4  # noqa: E731  (constant residual: a stall)
    V, it, conv, intr, stalled = _iterate_until_stall(creep, torch.zeros(3), True, 1e-6, 10_000,
                                                      False, None, [])
    assert stalled and not conv and it == STALL_CHUNK
    halve = lambda v: v + (1.0 - v) * 0.5  # noqa: E731  (geometric: converges)
    V, it, conv, intr, stalled = _iterate_until_stall(halve, torch.zeros(3), True, 1e-6, 10_000,
                                                      False, None, [])
    assert conv and not stalled and it < STALL_CHUNK


@pytest.mark.parametrize("make", [lambda: linear_case(12), chain3_case, coupled3_case,
                                  bas_like_case], ids=["lin12", "chain3", "coupled3", "bas4"])
def test_product_columns_are_independent(make):
    """Several value vectors at once (DFA states), in budget-sized chunks or not, give each
    vector's own bound (steps, GEMMs, box and levels treat columns separately)."""
    system, grid, *_ , ipa = make()
    k = imdp_bounds(system, grid, input_levels(system.input_lo, system.input_hi, ipa))
    g = torch.Generator().manual_seed(3)
    V = torch.rand(k.n_cells, 3, generator=g, dtype=torch.float64)
    V[:, 2] = (V[:, 2] > 0.5).double()
    for K in (2, 5):
        one = torch.cat([k.robust_columns(V[:, j:j + 1].contiguous(), levels=K)
                         for j in range(3)], dim=1)
        together = k.robust_columns(V, levels=K)
        chunked = k.robust_columns(V, levels=K, budget=1)
        assert torch.allclose(together, one, rtol=0, atol=1e-13)
        assert torch.allclose(chunked, one, rtol=0, atol=1e-13)


def test_product_caches_follow_a_changed_kernel():
    """A kernel changed after its first use (here ō = 1: looser, still valid) is bounded with
    its new factors, not cached ones (reviewer's reproducer: 0.92 against an exact 0.12)."""
    system, grid, *_ , ipa = linear_case(10)
    k = imdp_bounds(system, grid, input_levels(system.input_lo, system.input_hi, ipa))
    v = torch.ones(k.n_cells, 1, dtype=torch.float64)
    before = k.robust_columns(v)
    for o in k.axis_out_upper:
        o.fill_(1.0)  # in place
    after = k.robust_columns(v)
    assert float(before.max()) > 0.5 and float(after.max()) < 1e-12
    k.lower = [f.clone() for f in k.lower]  # replaced tensors
    k.lower[0].mul_(0.0)
    k.axis_out_upper = None  # the fallback 1 − Σ P̲: axis 0 has nothing left
    assert float(k.robust_columns(v).max()) < 1e-12


def test_initial_state_on_a_region_edge_is_not_overstated():
    """Issue 21 item 4: x0 = (6, 4) lies on p2's top edge, so ``!p2 U p1`` fails at t = 0 from
    it (x0 ∈ p2, x0 ∉ p1); its cell was certified 0.485 (IMDP, 40²). The bound of the cell
    that Grid.locate assigns x0 to must be 0, and the closed loop from x0 never succeeds."""
    system, grid, f, regions, ipa = linear_case(40)
    r = synthesize_imdp(system, grid, f, regions, inputs_per_axis=ipa, method="product")
    x0 = torch.tensor([[6.0, 4.0]], dtype=torch.float64)
    cell = int(grid.locate(x0)[0])
    assert float(r.solution.satisfaction[0, cell]) == 0.0
    ctl = Controller.from_imdp(r, f, regions)
    tr = simulate(system, ctl, x0.expand(200, 2), torch.zeros(2), 10, seed=0)
    assert not bool(tr.accepted.any())
    # the interior of that cell is fine: its successors' letters are those of open cells
    inner = torch.tensor([[6.0, 4.05]], dtype=torch.float64)
    assert int(grid.locate(inner)[0]) == cell
    assert float(r.solution.value[0, r.dfa.initial, cell]) > 0.3
