"""G a ∧ G F b under a bounded noise (DESIGN §14): the fixpoint against an independent exact one
in rationals, sure invariance against sampled successors, the closed loop, the 2020 Van der
Pol config, and the refusals."""

import dataclasses
from fractions import Fraction

import numpy as np
import pytest
import torch

from ssr_torch import (IMDP, SSR, Grid, InputError, LinearParametricSystem, ParameterSet,
                       Problem, Recurrence, UniformNoise, GaussianNoise, make_regions,
                       synthesize)
from ssr_torch.recurrence import (almost_sure_recurrence, parse_recurrence,
                                  recurrence_check)


def _line(a=0.9, c=0.35, r=0.23, theta=(-0.031, 0.047), lo=-2.0, hi=2.0, n=37):
    """x⁺ = a x + c u + θ + w on [lo, hi] (n cells), u ∈ {−1, 0, 1}, w ~ U[−r, r]."""
    system = LinearParametricSystem(A=[[a]], B=[[c]], noise=UniformNoise([r]),
                                    theta_set=ParameterSet.box([theta[0]], [theta[1]]),
                                    theta0=[sum(theta) / 2], input_lo=[-1.0], input_hi=[1.0])
    return system, Grid([lo], [hi], (n,))


def _exact_w(a, c, r, theta, lo, hi, n, safe, recur, inputs):
    """The fixpoint of DESIGN §14 for the 1-D affine line in rationals, written apart from the
    package: cells [e_j, e_{j+1}], mean interval [a e_j + c u + θ̲, a e_{j+1} + c u + θ̄] (a > 0),
    sure successors the cells touching it widened by r (escape beyond [lo, hi]), positive
    ones the cells meeting (m̄ − r, m̲ + r) with positive length."""
    F = Fraction
    a, c, r = F(a), F(c), F(r)
    t0, t1, lo, hi = F(theta[0]), F(theta[1]), F(lo), F(hi)
    e = [lo + (hi - lo) * k / n for k in range(n + 1)]
    sure, pos = {}, {}
    for j in range(n):
        for ui, u in enumerate(inputs):
            m0 = a * e[j] + c * F(u) + t0
            m1 = a * e[j + 1] + c * F(u) + t1
            s0, s1 = m0 - r, m1 + r
            sure[j, ui] = None if (s0 < lo or s1 > hi) else {
                k for k in range(n) if e[k] <= s1 and e[k + 1] >= s0}
            p0, p1 = m1 - r, m0 + r
            pos[j, ui] = {k for k in range(n) if p1 > p0 and e[k + 1] > p0 and e[k] < p1}
    Z = {j for j in range(n) if safe(e[j], e[j + 1])}
    B = {j for j in range(n) if recur(e[j], e[j + 1])}
    while True:
        while True:
            Zn = {j for j in Z if any(sure[j, u] is not None and sure[j, u] <= Z
                                      for u in range(len(inputs)))}
            if Zn == Z:
                break
            Z = Zn
        keep = {j: [u for u in range(len(inputs)) if sure[j, u] is not None and sure[j, u] <= Z]
                for j in Z}
        P = {j for j in B & Z if keep[j]}
        while True:
            new = {j for j in Z - P if any(pos[j, u] & P for u in keep[j])}
            if not new:
                break
            P |= new
        if P == Z:
            return Z, sure, pos, keep
        Z = P


@pytest.mark.parametrize("a, r, theta, size", [(0.9, 0.23, (-0.031, 0.047), 33),
                                               (1.2, 0.1, (0.0, 0.013), 22),
                                               (1.07, 0.31, (0.0, 0.013), 0),
                                               (0.6, 0.05, (-0.2, 0.2), 0)])
def test_the_fixpoint_is_the_exact_one_on_an_affine_line(a, r, theta, size):
    """On x⁺ = a x + 0.35 u + θ + w (stable: all of safe; unstable: part of it or nothing; a
    mean interval wider than 2r: no positive successor, nothing), W is the exact rational
    fixpoint's, and every policy input keeps its cell's sure successors in W and (off b) has a
    positive successor of lower rank, by the exact successor sets."""
    system, grid = _line(a=a, r=r, theta=theta)
    regions = make_regions({"safe": {"lo": [-1.9], "hi": [1.7]}, "goal": {"lo": [0.4], "hi": [0.9]}}, 1)
    inputs = np.array([[-1.0], [0.0], [1.0]])
    spec = parse_recurrence("G safe & G F goal")
    res = almost_sure_recurrence(system, grid, spec, regions, inputs)
    Z, sure, pos, _ = _exact_w(a, 0.35, r, theta, -2.0, 2.0, 37,
                               lambda x0, x1: x0 >= Fraction(-1.9) and x1 <= Fraction(1.7),
                               lambda x0, x1: x0 >= Fraction(0.4) and x1 <= Fraction(0.9),
                               [-1, 0, 1])
    win = set(np.nonzero(res.win.numpy())[0].tolist())
    assert win == Z
    for j in win:
        u, k = int(res.policy[j]), int(res.rank[j])
        assert sure[j, u] is not None and sure[j, u] <= win
        if k > 0:
            assert any(int(res.rank[i]) == k - 1 for i in pos[j, u])
    assert len(win) == size  # of the 33 cells where safe holds


def test_policy_cells_keep_every_sampled_successor_in_w():
    """2-D, x⁺ = 1.1 x + 0.5 u + θ + w with w ~ U[−0.3, 0.3]²: from sampled points of W's cells
    (corners included), every θ vertex and noise at the support's corners and inside, the
    policy's successor lies in a cell of W (the sure part, without interval arithmetic)."""
    system = LinearParametricSystem(A=1.1 * np.eye(2), B=0.5 * np.eye(2),
                                    noise=UniformNoise([0.3, 0.3]),
                                    theta_set=ParameterSet.box([-0.05, -0.05], [0.05, 0.05]),
                                    theta0=[0.0, 0.0], input_lo=[-1.0, -1.0], input_hi=[1.0, 1.0])
    grid = Grid([-2.0, -2.0], [2.0, 2.0], (40, 40))
    regions = make_regions({"a": {"lo": [-2.0, -2.0], "hi": [2.0, 2.0]},
                            "b": {"lo": [0.5, -0.5], "hi": [1.5, 0.5]}}, 2)
    inputs = np.array([[x, y] for x in (-1.0, 0.0, 1.0) for y in (-1.0, 0.0, 1.0)])
    res = almost_sure_recurrence(system, grid, parse_recurrence("G a & G F b"), regions, inputs)
    win = res.win
    assert 0.2 < float(win.double().mean()) < 0.9  # unstable: the inputs hold a part
    cells = torch.nonzero(win)[:, 0]
    lo = torch.as_tensor(grid.lo) + torch.stack(torch.unravel_index(cells, grid.cells), 1) * \
        torch.as_tensor(grid.width)
    gen = torch.Generator().manual_seed(0)
    corners = torch.tensor([[0.0, 0.0], [0.0, 1.0], [1.0, 0.0], [1.0, 1.0]], dtype=torch.float64)
    u = torch.as_tensor(inputs)[res.policy[cells]]
    for th in torch.as_tensor(system.theta_set.vertices):
        for k in range(12):
            frac = corners[k] if k < 4 else torch.rand(len(cells), 2, generator=gen,
                                                        dtype=torch.float64)
            x = lo + frac * torch.as_tensor(grid.width)
            w = (torch.randint(0, 2, (len(cells), 2), generator=gen) * 2 - 1) * 0.3
            if k % 2:
                w = (2 * torch.rand(len(cells), 2, generator=gen, dtype=torch.float64) - 1) * 0.3
            nxt = system.mean(x, u, th.expand(len(cells), -1)) + w
            c = grid.locate(nxt)
            assert bool(((c >= 0) & win[c.clamp(min=0)]).all())


def _vdp_2020(cells=1000):
    from ssr_torch.app.builders import problem_from_config
    from ssr_torch.app.config import compose_config

    return problem_from_config(compose_config(["system=vanderpol_2020",
                                               f"grid.cells=[{cells},{cells}]"]))


@pytest.mark.slow
def test_the_2020_van_der_pol_certifies_one_on_most_of_a_and_the_check_passes():
    """The ARCH-COMP 2020 Van der Pol at 1000²: W holds the limit cycle's neighbourhood, the
    origin and b (tracked points), not the corner (4, 4) whose flow leaves a; no loop from W
    leaves it in 200 steps and about a tenth visit b in each half."""
    problem = _vdp_2020()
    cert = synthesize(problem, Recurrence())[0]
    sat = cert.satisfaction.reshape(-1)
    assert 0.55 < sat.mean() < 0.7
    at = problem.grid.locate(torch.tensor([[-1.0, 1.0], [0.0, 0.0], [-1.05, -2.45], [4.0, 4.0]]))
    assert sat[at.numpy()].tolist() == [1.0, 1.0, 1.0, 0.0]
    rep = recurrence_check(cert.plant, cert.controller(), cert.result, problem.regions,
                           cert.spec, np.array([[1.0]]), horizon=200, cells=10,
                           trajectories=200)
    assert rep["checks"] == 10 and rep["violations"] == 0
    assert rep["per_theta"][0]["visit_share_second_half"] > 0.5


def test_the_check_refutes_a_w_that_is_not_invariant():
    """The check has power: claiming W = all of a on the unstable line (the fixpoint keeps
    only part of it), loops leave W."""
    system, grid = _line(a=1.2, r=0.1, theta=(0.0, 0.013))
    regions = make_regions({"safe": {"lo": [-1.9], "hi": [1.7]}, "goal": {"lo": [0.4], "hi": [0.9]}}, 1)
    spec = parse_recurrence("G safe & G F goal")
    inputs = np.array([[-1.0], [0.0], [1.0]])
    res = almost_sure_recurrence(system, grid, spec, regions, inputs)
    from ssr_torch.recurrence import RecurrenceController

    ok = recurrence_check(system, RecurrenceController(grid, torch.as_tensor(inputs), res.policy,
                                                       res.win, spec.text),
                          res, regions, spec, np.array([[0.0], [0.013]]), horizon=60, cells=20,
                          trajectories=200)
    assert ok["checks"] > 0 and ok["violations"] == 0
    wrong = dataclasses.replace(res, win=res.safe.clone(),
                                policy=torch.where(res.policy >= 0, res.policy, 1))
    bad = recurrence_check(system, RecurrenceController(grid, torch.as_tensor(inputs),
                                                        wrong.policy, wrong.win, spec.text),
                           wrong, regions, spec, np.array([[0.0], [0.013]]), horizon=60,
                           cells=30, trajectories=200)
    assert bad["violations"] > 0


def _uniform_line_problem(formula, noise=None):
    system, grid = _line()
    if noise is not None:
        system = dataclasses.replace(system, noise=noise)
    regions = make_regions({"safe": {"lo": [-1.9], "hi": [1.7]}, "goal": {"lo": [0.4], "hi": [0.9]},
                            "c": {"lo": [0.0], "hi": [0.1]}}, 1)
    return Problem(system, grid, formula, regions)


@pytest.mark.parametrize("formula, noise, field, words", [
    ("F goal", None, "spec.formula", "certifies G a & G F b"),
    # the grammar's tree, not the text: a third conjunct, a disjunction, an atom named Fgoal
    ("G safe & G F goal & c", None, "spec.formula", "certifies G a & G F b"),
    ("G safe & G F goal | c", None, "spec.formula", "certifies G a & G F b"),
    ("G safe & G Fgoal", None, "spec.formula", "certifies G a & G F b"),
    ("G F goal & G F c", None, "spec.formula", "two recurrences"),
    ("G !c & G F goal", None, "spec.formula", "negated atom"),
    ("G (safe U c) & G F goal", None, "spec.formula", "propositional"),
    ("G safe & G F missing", None, "spec.regions", "missing"),
    ("G safe & G F goal", GaussianNoise([[0.1]]), "system.noise_cov", "bounded support"),
])
def test_recurrence_refuses_by_name(formula, noise, field, words):
    with pytest.raises(InputError) as err:
        synthesize(_uniform_line_problem(formula, noise), Recurrence())
    assert err.value.field == field and words in str(err.value), err.value


@pytest.mark.parametrize("method", [SSR(), IMDP()])
def test_the_dfa_routes_point_a_recurrence_to_its_certificate(method):
    with pytest.raises(InputError) as err:
        synthesize(_uniform_line_problem("G safe & G F goal"), method)
    assert err.value.field == "spec.formula" and "certificate=recurrence" in str(err.value)


def test_the_cli_writes_the_recurrence_result(tmp_path):
    """ssr-synth system=vanderpol_2020 on a coarse grid: a complete run directory whose map is
    0 (cells too wide for the noise: the warning says so) — and at 1000² (slow test) W."""
    from ssr_torch.app.config import compose_config
    from ssr_torch.app.runner import run

    cfg = compose_config(["system=vanderpol_2020", "grid.cells=[100,100]",
                          "validate.enabled=true", "tracking.enabled=false"])
    out = run(cfg, tmp_path)
    assert out["method"] == "recurrence" and out["recurrence"]["cells_in_W"] == 0
    assert out["satisfaction_max"] == 0.0 and out["validation"]["checks"] == 0
    assert (tmp_path / "controller.npz").exists() and (tmp_path / "result.json").exists()


def test_successor_ranges_over_the_memory_budget_are_refused_before_they_exist():
    from ssr_torch import SolverOptions
    from ssr_torch.recurrence import recurrence_bytes

    problem = dataclasses.replace(_uniform_line_problem("G safe & G F goal"),
                                  grid=Grid([-2.0], [2.0], (100_000,)))
    need = recurrence_bytes(3, 100_000, 1)
    with pytest.raises(InputError) as err:
        synthesize(problem, Recurrence(SolverOptions(memory_budget=str(need // 2))))
    assert err.value.field == "solver.memory_budget" and "grid.cells" in str(err.value)


@pytest.mark.parametrize("formula, safe, recur", [
    ("G a & G F b", "a", "b"), ("G F b & G a", "a", "b"),
    ("G (a & c) & G F (b | d)", "a & c", "b | d"), ("F b", None, None), ("G a", None, None)])
def test_the_fragment_is_recognised_in_either_order(formula, safe, recur):
    spec = parse_recurrence(formula)
    assert (spec is None) == (safe is None)
    if spec is not None:
        assert (str(spec.safe), str(spec.recur)) == (safe, recur)


@pytest.mark.parametrize("key", ["trajectories", "cells", "horizon"])
def test_a_check_that_would_simulate_nothing_is_refused_before_the_run(key, tmp_path):
    from ssr_torch.app.config import compose_config
    from ssr_torch.app.runner import run

    cfg = compose_config(["system=vanderpol_2020", "grid.cells=[100,100]",
                          "validate.enabled=true", f"validate.{key}=0"])
    with pytest.raises(InputError) as err:
        run(cfg, tmp_path / "run")
    assert err.value.field == f"validate.{key}" and not (tmp_path / "run").exists()


@pytest.mark.slow
def test_ssr_validate_rechecks_a_recurrence_run(tmp_path):
    """ssr-validate on a finished ssr-synth recurrence run (it crashed on the check's missing
    rows): the fixpoint is rerun, the check passes and result.json keeps its validation."""
    import json
    import subprocess
    import sys
    from pathlib import Path

    out = tmp_path / "run"
    synth = Path(__file__).resolve().parents[1] / "experiments" / "synthesize.py"
    proc = subprocess.run([sys.executable, str(synth), "system=vanderpol_2020",
                           "tracking.enabled=false", f"hydra.run.dir={out}"],
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr
    proc = subprocess.run([sys.executable, "-m", "ssr_torch.app.validate", str(out),
                           "validate.horizon=50", "validate.cells=5", "validate.trajectories=50"],
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr
    res = json.loads((out / "result.json").read_text())
    v = res["validation"]
    assert v["passed"] and v["checks"] == 5 * len(v["per_theta"]) > 0


@pytest.mark.parametrize("key, value, ok", [
    ("trajectories", "50", True), ("trajectories", " 7 ", True), ("trajectories", "1e3", False),
    ("trajectories", "2.0", False), ("trajectories", "inf", False), ("cells", "0", False),
    ("horizon", True, False), ("random_thetas", "0", True), ("random_thetas", "-1", False),
    ("seed", "abc", False), ("alpha", "abc", False), ("alpha", "1.5", False),
    ("alpha", "0.05", True)])
def test_check_counts_takes_integers_as_text_and_names_the_rest(key, value, ok):
    """ssr-validate's overrides arrive as text: integers as text pass, anything the check
    could not run with (1e3, 2.0, inf crashed it after the check) is refused by name."""
    from types import SimpleNamespace

    from ssr_torch.app.validate import check_counts

    vcfg = SimpleNamespace(horizon=10, cells=5, trajectories=100, random_thetas=2, seed=0,
                           alpha=0.01)
    setattr(vcfg, key, value)
    if ok:
        check_counts(vcfg)
    else:
        with pytest.raises(InputError) as err:
            check_counts(vcfg)
        assert err.value.field == f"validate.{key}"


def test_an_unbounded_g_has_no_dfa_and_says_so():
    from ssr_torch.spec import formula_to_dfa
    from ssr_torch.spec.formula import parse_ltl

    for text in ("G a", "F G a", "a U G b"):
        with pytest.raises(InputError) as err:
            formula_to_dfa(parse_ltl(text))
        assert err.value.field == "spec.formula" and "certificate=recurrence" in str(err.value)


def test_the_certificate_protocol_and_the_saved_controller(tmp_path):
    """The protocol of tests/test_contract.py's item 1 for recurrence (its iteration items do
    not apply): a ssr_torch.Certificate whose map is W (0/1) on the grid, result.json's common
    keys matching it, arrays.npz's map and ranks, the saved controller's policy and W."""
    from ssr_torch import Certificate

    from test_contract import COMMON_KEYS

    system, grid = _line(a=0.9, r=0.23)
    regions = make_regions({"safe": {"lo": [-1.9], "hi": [1.7]}, "goal": {"lo": [0.4], "hi": [0.9]}}, 1)
    cert = synthesize(Problem(system, grid, "G safe & G F goal", regions), Recurrence())[0]
    assert isinstance(cert, Certificate) and cert.plant.theta_set is system.theta_set
    sat = cert.satisfaction
    assert sat.shape == grid.cells and set(np.unique(sat)) <= {0.0, 1.0} and sat.max() == 1
    s = cert.summary()
    assert COMMON_KEYS <= set(s) and s["method"] == "recurrence"
    assert s["recurrence"]["cells_in_W"] == int(sat.sum())
    assert s["satisfaction_mean"] == pytest.approx(float(sat.mean()), rel=1e-12)
    arr = cert.arrays()
    np.testing.assert_array_equal(arr["satisfaction"], sat)
    assert arr["rank"].shape == grid.cells and not cert.interrupted and cert.warnings() == []
    cert.controller().save_run(tmp_path)
    saved = np.load(tmp_path / "controller.npz")
    np.testing.assert_array_equal(saved["win"], cert.result.win.numpy())
    np.testing.assert_array_equal(saved["policy"], cert.result.policy.numpy())


def test_a_goal_outside_the_grid_is_named(caplog):
    """As the SSR route names it (the fixpoint gave an empty W and nothing said why)."""
    import logging

    system, grid = _line(a=0.9, r=0.23)
    regions = make_regions({"safe": {"lo": [-1.9], "hi": [1.7]},
                            "goal": {"lo": [40.0], "hi": [50.0]}}, 1)
    with caplog.at_level(logging.WARNING, logger="ssr_torch"):
        cert = synthesize(Problem(system, grid, "G safe & G F goal", regions), Recurrence())[0]
    assert cert.satisfaction.max() == 0
    assert any("region 'goal' lies entirely outside the grid" in r.getMessage()
               for r in caplog.records)
