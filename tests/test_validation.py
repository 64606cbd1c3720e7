"""Bad input to the Python API: one InputError naming the argument and why, before anything
runs (a review of the API, 2026-12-25, found these ending in AttributeError, TypeError,
IndexError or RuntimeError from deep inside, or accepted: a negative δ certified 1 everywhere,
inputs outside U were certified, a wrong-length bound refuted a certificate)."""

from __future__ import annotations

import dataclasses
import warnings

import numpy as np
import pytest
import torch

import ssr_torch as ssr
from ssr_torch import InputError
from ssr_torch.synthesis import robust_value_iteration
from ssr_torch.validation import number

REG = {"p1": {"lo": [4, -4], "hi": [10, 0]}, "p2": {"lo": [4, 0], "hi": [10, 4]}}
QUICK = ssr.SolverOptions(max_iter=50)


def _system():
    return ssr.LinearParametricSystem(
        A=0.9 * np.eye(2), B=0.7 * np.eye(2), noise=ssr.GaussianNoise(0.5 * np.eye(2)),
        theta_set=ssr.ParameterSet.box([-.09, -.09], [.09, .09]), theta0=[0, 0],
        input_lo=[-1, -1], input_hi=[1, 1])


@pytest.fixture(scope="module")
def case():
    system = _system()
    grid = ssr.Grid([-10, -10], [10, 10], (20, 20))
    problem = ssr.Problem(system, grid, "!p2 U p1", ssr.make_regions(REG, 2))
    cert = ssr.synthesize(problem, ssr.SSR(ssr.SsrOptions(eps2=1.0), QUICK))[0]
    return problem, cert, cert.controller()


def assert_refused(field, call, words=""):
    """Assert that ``call()`` raises one InputError, on ``field``, one line, with ``words``."""
    with pytest.raises(InputError) as err:
        call()
    assert err.value.field == field and words in str(err.value), str(err.value)
    assert "\n" not in str(err.value)


@pytest.mark.parametrize("make, field, words", [
    (lambda: ssr.SolverOptions(tol="1e-6"), "solver.tol", "'1e-6' (a str)"),
    (lambda: ssr.SolverOptions(tol=float("inf")), "solver.tol", "< 1"),
    (lambda: ssr.SolverOptions(max_iter="10"), "solver.max_iter", "(a str)"),
    (lambda: ssr.SolverOptions(max_iter=True), "solver.max_iter", "integer"),
    (lambda: ssr.SolverOptions(time_budget="abc"), "solver.time_budget", "(a str)"),
    (lambda: ssr.SolverOptions(window_mass=1.0), "solver.window_mass", "< 1"),
    (lambda: ssr.SolverOptions(window_mass="1e-9"), "solver.window_mass", "(a str)"),
    (lambda: ssr.SolverOptions(device="mps"), "solver.device", "'cpu' or 'cuda'"),
    (lambda: ssr.SolverOptions(device=None), "solver.device", "None"),
    (lambda: ssr.SsrOptions(eps2="abc"), "abstraction.eps2", "(a str)"),
    (lambda: ssr.SsrOptions(eps2=True), "abstraction.eps2", "number"),
    (lambda: ssr.SsrOptions(per_input_bounds="no"), "abstraction.per_input_bounds", "'no'"),
    (lambda: ssr.SsrOptions(lqr_weight=-1.0), "abstraction.lqr_weight", "> 0"),
    (lambda: ssr.SsrOptions(interface="feedback", feedback="a"), "abstraction.feedback", "'a'"),
    (lambda: ssr.ImdpOptions(levels="16"), "certificate.levels", "'16' (a str)"),
    (lambda: ssr.OpenLoopOptions(ascent_steps="5"), "certificate.ascent_steps", "(a str)"),
    (lambda: ssr.input_levels([1], [-1], 3), "system.input_hi", "input_lo ≤ input_hi"),
    (lambda: ssr.Grid([0, 0], [1, 1], (True, True)), "grid.cells", "(True, True)"),
])
def test_options_refuse_wrong_types_and_ranges(make, field, words):
    assert_refused(field, make, words)


def test_number_helper_bounds_and_types():
    assert number("f", 3, integer=True, lo=1) == 3 and isinstance(number("f", 2.0), float)
    assert number("f", torch.tensor(0.5), lo=0, hi=1) == 0.5
    assert number("seed", 2**60 + 1, integer=True) == 2**60 + 1  # not through a float
    assert number("f", np.array(7), integer=True) == 7 and number("f", np.int64(3)) == 3.0
    for bad in ("3", True, float("nan"), [1.0], None):
        with pytest.raises(InputError):
            number("f", bad)
    with pytest.raises(InputError, match="> 0"):
        number("f", 0.0, lo=0.0, lo_open=True)
    with pytest.raises(InputError, match="integer"):
        number("f", 2.5, integer=True)


def test_grid_takes_torch_tensors():
    """np.size of a tensor is its .size method: a grid of tensors was refused, its message
    showing '<built-in method size …>'."""
    g = ssr.Grid(torch.tensor([-10., -10.]), torch.tensor([10., 10.]), torch.tensor([20, 20]))
    assert g.cells == (20, 20) and g.lo.tolist() == [-10.0, -10.0]


@pytest.mark.parametrize("make, field, words", [
    (lambda: ssr.SSR(QUICK), "SSR.options", "the relation's options first"),
    (lambda: ssr.SSR({"eps2": 1.0}, QUICK), "SSR.options", "got dict"),
    (lambda: ssr.SSR(ssr.SsrOptions(), ssr.SsrOptions()), "SSR.solver", "SolverOptions"),
    (lambda: ssr.IMDP(ssr.SsrOptions()), "IMDP.options", "ImdpOptions"),
    (lambda: ssr.Best(ssr.IMDP(), ssr.SSR()), "Best.ssr", "the SSR method first"),
    (lambda: ssr.Recurrence(None), "Recurrence.solver", "NoneType"),
    (lambda: ssr.OpenLoop(ssr.SsrOptions(), QUICK), "OpenLoop.options", "OpenLoopOptions"),
])
def test_methods_refuse_options_of_the_wrong_class(make, field, words):
    assert_refused(field, make, words)


def test_problem_checks_its_parts_and_takes_region_specs():
    system, grid = _system(), ssr.Grid([-10, -10], [10, 10], (20, 20))
    assert_refused("system", lambda: ssr.Problem("linear", grid, "F p1", REG), "LinearParametricSystem")
    assert_refused("spec.regions.p1", lambda: ssr.Problem(system, grid, "F p1", {"p1": 5}), "lo/hi")
    assert_refused("spec.regions", lambda: ssr.Problem(system, grid, "F p1", [1, 2]), "mapping")
    assert_refused("theta_sets", lambda: ssr.Problem(system, grid, "F p1", REG,
                                               theta_sets=system.theta_set), "a list")
    assert_refused("theta_sets[0]", lambda: ssr.Problem(system, grid, "F p1", REG,
                                                  theta_sets=[[-.1, .1]]), "ParameterSet")
    assert_refused("reduction", lambda: ssr.Problem(system, grid, "F p1", REG, reduction="abc"))
    # {lo, hi} as the config writes them: the regions make_regions makes (SSR crashed on them)
    raw = ssr.Problem(system, grid, "!p2 U p1", REG)
    assert raw.regions == ssr.make_regions(REG, 2)


def test_synthesize_refuses_a_callback_that_is_not_callable(case):
    problem, _, _ = case
    assert_refused("callback", lambda: ssr.synthesize(problem, ssr.SSR(ssr.SsrOptions(eps2=1.0),
                                                                 QUICK), callback=5))


def test_controller_is_for_the_problems_specification(case):
    """Another formula or other regions ran the certificate's policy on another task (and a
    saved controller of another formula was refused on loading); the same ones pass."""
    problem, cert, _ = case
    assert cert.controller("(!p2) U p1", REG).formula == problem.formula
    assert_refused("formula", lambda: cert.controller("F p1"), "not the problem's specification")
    assert_refused("spec.formula", lambda: cert.controller("F ("))
    assert_refused("regions.p1", lambda: cert.controller(None, {"p1": problem.regions["p2"],
                                                         "p2": problem.regions["p1"]}))
    # regions as the config holds them (an OmegaConf mapping), and unused ones beside them
    from omegaconf import OmegaConf

    extra = dict(REG, unused={"lo": [0, 0], "hi": [1, 1]})
    assert cert.controller(None, OmegaConf.create(extra)).regions == dict(problem.regions)
    assert_refused("regions.p2", lambda: cert.controller(None, {"p1": REG["p1"]}), "missing")


def test_simulate_checks_its_arguments_and_warns_outside_theta(case):
    problem, cert, ctl = case
    system = problem.system
    x0 = torch.tensor([[6., -6.]]).repeat(10, 1)
    th = torch.tensor([.09, -.09])  # float32: 0.0900000036, inside up to THETA_SLACK
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        tr = ssr.simulate(system, ctl, x0, th, horizon=5)
    assert tr.x.shape == (6, 10, 2)
    assert_refused("x0", lambda: ssr.simulate(system, ctl, torch.tensor([6., -6.]), th, 5))
    assert_refused("theta", lambda: ssr.simulate(system, ctl, x0, torch.tensor([0.]), 5))
    assert_refused("theta", lambda: ssr.simulate(system, ctl, x0, torch.zeros(3, 2), 5), "T = 10")
    assert_refused("horizon", lambda: ssr.simulate(system, ctl, x0, th, horizon=0))
    assert_refused("seed", lambda: ssr.simulate(system, ctl, x0, th, 5, seed="abc"))
    assert_refused("controller", lambda: ssr.simulate(system, cert, x0, th, 5),
             "certificate.controller()")
    with pytest.warns(UserWarning, match="outside the Θ of the system passed"):
        ssr.simulate(system, ctl, x0, torch.tensor([5., 5.]), horizon=2)


def test_monte_carlo_check_checks_its_arguments(case):
    problem, cert, ctl = case
    system = problem.system
    bound = cert.horizon_bound(ctl, 10)
    T = np.array([[.09, -.09]])
    ok = ssr.monte_carlo_check(system, ctl, bound, T, horizon=10, cells=5, trajectories=50)
    assert ok["checks"] == 5 and ok["violations"] == 0
    kw = dict(horizon=10, cells=5, trajectories=20)
    # a bound of the wrong length was read as cells 0…6 and reported violations
    assert_refused("bound_H", lambda: ssr.monte_carlo_check(system, ctl, np.ones(7), T, **kw), "[400]")
    assert_refused("bound_H", lambda: ssr.monte_carlo_check(system, ctl, cert.satisfaction, T, **kw))
    assert_refused("thetas", lambda: ssr.monte_carlo_check(system, ctl, bound, np.zeros((1, 3)), **kw))
    for name, value in (("trajectories", 0), ("cells", 0), ("horizon", 0), ("chunk", 0),
                        ("alpha", 2.0), ("alpha", 0.0)):
        assert_refused(name, lambda: ssr.monte_carlo_check(system, ctl, bound, T,
                                                     **dict(kw, **{name: value})))
    assert_refused("inside", lambda: ssr.monte_carlo_check(system, ctl, bound, T, inside=[True, False],
                                                     **kw))
    # a θ outside Θ is reported, not counted against the certificate (unless said inside)
    with pytest.warns(UserWarning, match="not counted"):
        out = ssr.monte_carlo_check(system, ctl, bound, np.array([[5., 5.]]), **kw)
    assert out["checks"] == 0 and out["per_theta"][0]["inside"] is False
    counted = ssr.monte_carlo_check(system, ctl, bound, np.array([[5., 5.]]), inside=[True], **kw)
    assert counted["checks"] == 5


def test_value_iteration_refuses_a_negative_delta_and_bad_states(case):
    """δ = −0.5 gave a satisfaction of 1 everywhere: a negative penalty raises the bound."""
    problem, _, _ = case
    ab = ssr.build_abstraction(problem.system, problem.grid, problem.formula, problem.regions,
                               options=ssr.SsrOptions(eps2=1.0))
    acc = torch.tensor(ab.dfa.accepting)
    ok = robust_value_iteration(ab.kernel, ab.successors, acc, ab.delta, max_iter=5)
    assert float(ok.satisfaction.mean()) < 0.5  # (1 everywhere with δ = −0.5)
    for delta in (torch.tensor(-0.5), torch.tensor(float("nan"))):
        assert_refused("delta", lambda: robust_value_iteration(ab.kernel, ab.successors, acc, delta,
                                                         max_iter=5), "≥ 0")
    assert_refused("initial", lambda: robust_value_iteration(ab.kernel, ab.successors, acc, ab.delta,
                                                       initial=99))
    assert_refused("policy", lambda: robust_value_iteration(
        ab.kernel, ab.successors, acc, ab.delta, max_iter=5,
        policy=torch.full((1, ab.successors.shape[0], 400), 99)))
    assert_refused("order", lambda: robust_value_iteration(ab.kernel, ab.successors, acc, ab.delta,
                                                     order="xyz"))
    assert_refused("successors", lambda: robust_value_iteration(ab.kernel, ab.successors.double(),
                                                          acc, ab.delta))


def test_interval_mdp_refuses_inputs_outside_u_and_other_dtypes(case):
    """Inputs outside U = [−1, 1]² were certified (the plant as posed cannot apply them);
    float16 gave a mean of 0.06 against 0.109, 'converged' after 2 sweeps."""
    problem, _, _ = case
    args = (problem.system, problem.grid, problem.formula, problem.regions)
    kw = dict(max_iter=5, progress=False)
    assert_refused("inputs", lambda: ssr.synthesize_imdp(*args, inputs=np.array([[5., 5.]]), **kw),
             "input box")
    assert_refused("inputs", lambda: ssr.synthesize_imdp(*args, inputs=np.array([1., 1.]), **kw))
    assert_refused("solver.dtype", lambda: ssr.synthesize_imdp(*args, dtype=torch.float16, **kw))
    assert_refused("solver.device", lambda: ssr.synthesize_imdp(*args, device="nonsense", **kw))
    r = ssr.synthesize_imdp(*args, inputs=np.array([[1., -1.], [-1., 1.]]), dtype="float32", **kw)
    assert r.kernel.dtype == torch.float32 and r.inputs.shape == (2, 2)


def test_an_iteration_cut_by_max_iter_warns(case):
    problem, cert, _ = case
    assert not any(w.startswith("not converged") for w in cert.warnings())
    for method in (ssr.SSR(ssr.SsrOptions(eps2=1.0), ssr.SolverOptions(max_iter=2)),
                   ssr.IMDP(solver=ssr.SolverOptions(max_iter=2))):
        short = ssr.synthesize(problem, method)[0]
        assert not short.solution.converged
        assert any(w.startswith("not converged") and "solver.max_iter" in w
                   for w in short.warnings()), short.warnings()
    # tol = 0 asks for exactly max_iter sweeps: no warning
    exact = ssr.synthesize(problem, ssr.SSR(ssr.SsrOptions(eps2=1.0),
                                            ssr.SolverOptions(max_iter=2, tol=0.0)))[0]
    assert not any(w.startswith("not converged") for w in exact.warnings())


def test_controller_files_damaged_or_unwritable(case, tmp_path):
    """A tampered file was a KeyError, a truncated policy loaded and failed at step() with an
    IndexError, a missing directory a FileNotFoundError."""
    _, _, ctl = case
    good = tmp_path / "c.npz"
    ctl.save(good)
    assert ssr.Controller.load(good).policy.shape == ctl.policy.shape
    assert_refused("path", lambda: ctl.save(tmp_path / "nodir" / "x" / "c.npz"), "cannot write")
    assert_refused("path", lambda: ctl.save(tmp_path), "cannot write")
    import json
    data = dict(np.load(good, allow_pickle=False))
    meta = json.loads(str(data["meta"]))
    for label, change in (("grid", lambda d, m: m.pop("grid")),
                          ("inputs", lambda d, m: d.pop("inputs")),
                          ("policy", lambda d, m: d.__setitem__("policy", d["policy"][:, :5])),
                          ("indices", lambda d, m: d.__setitem__("policy", d["policy"] + 99))):
        d, m = dict(data), json.loads(json.dumps(meta))
        change(d, m)
        d["meta"] = np.array(json.dumps(m))
        bad = tmp_path / f"{label}.npz"
        np.savez_compressed(bad, **d)
        assert_refused("controller", lambda: ssr.Controller.load(bad), str(bad))


def test_grid_locate_refuses_points_of_another_dimension():
    g = ssr.Grid([0, 0], [1, 1], (4, 4))
    assert g.locate(np.array([[0.1, 0.9]])).tolist() == [3]  # numpy points too
    assert_refused("z", lambda: g.locate(torch.zeros(1, 3)), "[..., 2]")


def test_ssr_refuses_reduce_to_without_a_reduction(case):
    """reduce_to in the Python API was ignored and the full-order certificate returned."""
    problem, _, _ = case
    assert_refused("abstraction.reduce_to", lambda: ssr.synthesize(
        problem, ssr.SSR(ssr.SsrOptions(eps2=1.0, reduce_to=1), QUICK)), "reduce_for")


def test_interval_mdp_names_a_region_outside_the_grid(caplog):
    """The SSR route named it; the interval MDP returned a zero map and advised a finer grid."""
    import logging

    system, grid = _system(), ssr.Grid([-10, -10], [10, 10], (12, 12))
    far = dict(REG, p1={"lo": [40, 40], "hi": [50, 50]})
    problem = ssr.Problem(system, grid, "!p2 U p1", ssr.make_regions(far, 2))
    with caplog.at_level(logging.WARNING, logger="ssr_torch"):
        cert = ssr.synthesize(problem, ssr.IMDP(solver=QUICK))[0]
    assert float(cert.satisfaction.max()) == 0.0
    assert any("region 'p1' lies entirely outside the grid" in r.getMessage()
               for r in caplog.records), [r.getMessage() for r in caplog.records]
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger="ssr_torch"):
        ssr.synthesize(ssr.Problem(system, grid, "!p2 U p1", ssr.make_regions(REG, 2)),
                       ssr.IMDP(solver=QUICK))
    assert not any("outside the grid" in r.getMessage() for r in caplog.records)


def test_warnings_name_the_region_outside_the_grid_not_a_finer_grid():
    system, grid = _system(), ssr.Grid([-10, -10], [10, 10], (12, 12))
    far = ssr.make_regions(dict(REG, p1={"lo": [40, 40], "hi": [50, 50]}), 2)
    problem = ssr.Problem(system, grid, "!p2 U p1", far)
    for method in (ssr.IMDP(solver=QUICK), ssr.SSR(ssr.SsrOptions(eps2=2.0), QUICK),
                   ssr.Best(ssr.SSR(ssr.SsrOptions(eps2=2.0), QUICK), ssr.IMDP(solver=QUICK))):
        w = ssr.synthesize(problem, method)[0].warnings()
        assert any("region 'p1' lies entirely outside the grid" in m for m in w), w
        assert not any("finer grid" in m for m in w), w


def test_monte_carlo_check_of_one_theta_among_several(case):
    """θ of a sweep's second Θ, judged against the system passed: the certificate's plant
    counts them; the problem's system (another Θ) reports them, with a warning."""
    problem, _, _ = case
    sets = [ssr.ParameterSet.box([-r, -r], [r, r]) for r in (0.0, 0.2)]
    multi = ssr.Problem(problem.system, problem.grid, problem.formula, problem.regions,
                        theta_sets=sets)
    c = ssr.synthesize(multi, ssr.IMDP(solver=QUICK))[1]
    ctl = c.controller()
    bound = c.horizon_bound(ctl, 5)
    kw = dict(horizon=5, cells=2, trajectories=10)
    assert ssr.monte_carlo_check(c.plant, ctl, bound, sets[1].vertices, **kw)["checks"] == 8
    with pytest.warns(UserWarning, match="certificate.plant"):
        r = ssr.monte_carlo_check(problem.system, ctl, bound, sets[1].vertices, **kw)
    assert r["checks"] == 0 and not any(t["inside"] for t in r["per_theta"])
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        ssr.simulate(c.plant, ctl, torch.zeros(3, 2), sets[1].vertices[0], horizon=2)
        # a float32 θ on the boundary of a single-point Θ far from 0
        far = ssr.ParameterSet.box([40.1, 40.1], [40.1, 40.1])
        plant = dataclasses.replace(c.plant, theta_set=far, theta0=[40.1, 40.1])
        ssr.simulate(plant, ctl, torch.zeros(3, 2), torch.tensor([40.1, 40.1]), horizon=1)
    gen = ssr.monte_carlo_check(c.plant, ctl, bound, sets[1].vertices,
                                inside=(True for _ in range(4)), **kw)
    assert gen["checks"] == 8
