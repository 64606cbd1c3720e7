"""Every certificate holds for the Θ it names (issue 21 items 1–3): learned Θ̂ and swept Θ reach
the interval-MDP route, and each Monte Carlo check draws θ from its own certificate's set."""

import dataclasses
import json

import numpy as np
import pytest

from ssr_torch import compose_config, run
from ssr_torch.app.builders import (grid_from_config, regions_from_config,
                                system_from_config, uncertainty_from_config)
from ssr_torch.certificates import BestCertificate, ImdpCertificate
from ssr_torch.imdp import synthesize_imdp
from ssr_torch.learn import simulate_transitions, write_transitions
from ssr_torch.refinement import Controller, monte_carlo_check
from ssr_torch.systems import ParameterSet

THETA_STAR = (0.0, 2.0)  # far outside the linear case study's placeholder Θ = [−0.09, 0.09]²
QUIET = ["tracking.enabled=false", "run.limits=false", "solver.progress=false"]
CHECK = ["validate.enabled=true", "validate.cells=10", "validate.trajectories=300",
         "validate.horizon=25", "validate.random_thetas=1"]


@pytest.fixture(scope="module")
def data_file(tmp_path_factory):
    """1000 one-step transitions of the linear case study at θ* = (0, 2) (the review's
    reproducer: ``ssr-learn simulate --theta-star 0.0 2.0 --n 1000 --seed 7``)."""
    cfg = compose_config([])
    system = system_from_config(cfg)
    data, _ = simulate_transitions(system, THETA_STAR, 1000, list(cfg.grid.lo),
                                   list(cfg.grid.hi), seed=7)
    path = tmp_path_factory.mktemp("data") / "d.csv"
    write_transitions(path, data)
    return path


def _imdp_map(overrides, theta_set):
    """The IMDP map computed directly for Θ = theta_set (independent of the runner's wiring)."""
    cfg = compose_config(overrides)
    system = system_from_config(cfg)
    theta0 = theta_set.center if theta_set.kind == "ellipsoid" else system.theta0
    system = dataclasses.replace(system, theta_set=theta_set, theta0=theta0)
    grid, regions = grid_from_config(cfg), regions_from_config(cfg, 2)
    r = synthesize_imdp(system, grid, cfg.spec.formula, regions,
                        inputs_per_axis=cfg.grid.inputs_per_axis, progress=False)
    return r


def test_the_check_at_theta_star_refutes_a_certificate_for_the_wrong_theta():
    """The bug of item 1, shown by the check that now guards it: the IMDP certificate of the
    placeholder Θ = [−0.09, 0.09]², run at the true θ* = (0, 2), is refuted by Monte Carlo."""
    cfg = compose_config(["grid.cells=[40,40]"])
    r = _imdp_map(["grid.cells=[40,40]"], system_from_config(cfg).theta_set)
    regions = regions_from_config(cfg, 2)
    cert = ImdpCertificate(r)
    ctl = cert.controller(cfg.spec.formula, regions)
    bound = cert.horizon_bound(ctl, 25)
    # θ* lies outside the placeholder Θ, so it counts only when asked to (by default a θ
    # outside Θ is reported, not counted)
    rep = monte_carlo_check(r.system, ctl, bound, np.array([THETA_STAR]), horizon=25, cells=20,
                            trajectories=300, alpha=0.001, seed=1, inside=[True])
    assert rep["violations"] > 0
    with pytest.warns(UserWarning, match="not counted"):
        rep = monte_carlo_check(r.system, ctl, bound, np.array([THETA_STAR]), horizon=25,
                                cells=20, trajectories=300, alpha=0.001, seed=1)
    assert rep["checks"] == 0 and not rep["per_theta"][0]["inside"]


@pytest.mark.slow  # 3–5 s: the fast tier's budget (90 s)
def test_imdp_route_certifies_the_learned_theta(tmp_path, data_file):
    """Item 1: method=imdp with system.theta_data certifies Θ̂ (it names it in result.json) and
    passes its Monte Carlo check at θ* and at Θ̂'s boundary; its map is the one computed
    directly for Θ̂ and differs from the placeholder Θ's."""
    common = ["grid.cells=[40,40]", "certificate=imdp", *QUIET]
    learned = common + [f"system.theta_data={data_file}"]
    res = run(compose_config(learned + CHECK + [f"validate.thetas=[{list(THETA_STAR)}]"]),
              tmp_path / "learned")
    assert res["theta_learned"]["radius_kind"] == "chi2" and res["theta_learned"]["confidence"] == 0.95
    assert res["validation"]["theta_set"]["kind"] == "ellipsoid"
    assert res["validation"]["passed"] and res["validation"]["checks"] > 0
    at_star = [p for p in res["validation"]["per_theta"]
               if np.allclose(p["theta"], THETA_STAR)]
    assert at_star and at_star[0]["inside"] and at_star[0]["violations"] == 0
    _, sets, _ = uncertainty_from_config(compose_config(learned))
    direct = _imdp_map(common, sets[0]).satisfaction_map
    got = np.load(tmp_path / "learned" / "arrays.npz")["satisfaction"]
    assert np.array_equal(got, direct)
    placeholder = run(compose_config(common), tmp_path / "placeholder")
    assert placeholder["satisfaction_mean"] != res["satisfaction_mean"]
    assert "theta_learned" not in placeholder


@pytest.mark.slow
def test_best_with_learned_theta_combines_the_certificates_of_that_theta(tmp_path, data_file):
    """Item 1 for method=best: the IMDP half is the one of Θ̂, not of the placeholder."""
    common = ["grid.cells=[40,40]", *QUIET, "abstraction.eps2=2.0"]
    learned = common + [f"system.theta_data={data_file}"]
    res = run(compose_config(learned + ["certificate=best"] + CHECK), tmp_path / "best")
    _, sets, _ = uncertainty_from_config(compose_config(learned))
    direct = _imdp_map(common, sets[0]).satisfaction_map
    arr = np.load(tmp_path / "best" / "arrays.npz")
    assert np.array_equal(arr["satisfaction_imdp"], direct)
    assert res["theta_learned"]["radius_kind"] == "chi2" and res["validation"]["passed"]


@pytest.mark.slow  # 3–5 s: the fast tier's budget (90 s)
def test_imdp_sweep_certifies_each_radius(tmp_path):
    """Item 2 (method=imdp): one certificate per swept radius, each equal to the IMDP computed
    directly for that box, each with its own files and a check at that box's vertices
    (item 3)."""
    radii = [0.05, 1.0]
    common = ["grid.cells=[30,30]", *QUIET]
    res = run(compose_config(common + ["certificate=imdp", f"sweep.theta_radii={radii}"]
                             + CHECK), tmp_path / "sweep")
    assert [s["theta_radius"] for s in res["sweep"]] == radii
    for b, r in enumerate(radii):
        sub = tmp_path / "sweep" / f"theta_{b:02d}"
        s_b = json.loads((sub / "result.json").read_text())
        box = ParameterSet.box([-r, -r], [r, r])
        direct = _imdp_map(common, box).satisfaction_map
        assert np.array_equal(np.load(sub / "arrays.npz")["satisfaction"], direct)
        assert s_b["satisfaction_mean"] == pytest.approx(float(direct.mean()), abs=0)
        v = s_b["validation"]
        assert v["theta_set"] == {"kind": "box", "lo": [-r, -r], "hi": [r, r]}
        vertices = {tuple(t) for t in box.vertices.tolist()}
        assert vertices <= {tuple(p["theta"]) for p in v["per_theta"]}
        assert v["passed"] and s_b["certified"]
        assert (sub / "controller.npz").exists()
    # the top level is the first radius's certificate
    assert res["validation"]["theta_set"]["hi"] == [radii[0]] * 2
    # a wider Θ can only lower the exact-backup bound: here it does, clearly
    m0, m1 = (s["satisfaction_mean"] for s in res["sweep"])
    assert m1 < m0 - 0.05


@pytest.mark.slow
def test_best_sweep_uses_the_imdp_of_the_swept_theta(tmp_path):
    """Item 2 (method=best, the review's reproducer at radius 2): the IMDP part is built for
    ±2, not for the config's ±0.09, and the check draws θ from ±2 (item 3)."""
    common = ["grid.cells=[30,30]", *QUIET, "abstraction.eps2=2.0"]
    res = run(compose_config(common + ["certificate=best", "sweep.theta_radii=[2.0]"]
                             + CHECK), tmp_path / "best")
    box = ParameterSet.box([-2.0, -2.0], [2.0, 2.0])
    direct = _imdp_map(common, box).satisfaction_map
    arr = np.load(tmp_path / "best" / "theta_00" / "arrays.npz")
    assert np.array_equal(arr["satisfaction_imdp"], direct)
    assert np.array_equal(np.load(tmp_path / "best" / "arrays.npz")["satisfaction_imdp"], direct)
    assert res["validation"]["theta_set"]["hi"] == [2.0, 2.0]
    assert res["validation"]["passed"] and res["sweep"][0]["theta_radius"] == 2.0


@pytest.mark.slow  # 3–5 s: the fast tier's budget (90 s)
def test_ssr_sweep_checks_every_radius_against_its_own_set(tmp_path):
    """Item 3 on the SSR route: before, every swept map was checked at the config's Θ."""
    radii = [0.0, 0.5]
    res = run(compose_config(["grid.cells=[100,100]", *QUIET, f"sweep.theta_radii={radii}"]
                             + CHECK), tmp_path / "ssr")
    assert [s["theta_radius"] for s in res["sweep"]] == radii
    for b, r in enumerate(radii):
        s_b = json.loads((tmp_path / "ssr" / f"theta_{b:02d}" / "result.json").read_text())
        assert s_b["validation"]["theta_set"]["hi"] == [r, r]
        thetas = np.array([p["theta"] for p in s_b["validation"]["per_theta"]])
        assert np.all(np.abs(thetas) <= r + 1e-12) and np.abs(thetas).max() == pytest.approx(r)
        assert s_b["validation"]["passed"]
        c = Controller.load(tmp_path / "ssr" / f"theta_{b:02d}" / "controller.npz")
        assert c.policy.shape[1] == 100 * 100


def test_validate_thetas_outside_every_swept_set_is_refused(tmp_path):
    from ssr_torch.errors import InputError

    with pytest.raises(InputError) as err:
        run(compose_config(["grid.cells=[30,30]", *QUIET, "certificate=imdp",
                            "sweep.theta_radii=[0.1,0.2]", *CHECK,
                            "validate.thetas=[[0.5,0.5]]"]), tmp_path / "bad")
    assert err.value.field == "validate.thetas"
    assert not (tmp_path / "bad").exists()


def test_best_certificate_refuses_two_different_thetas():
    from ssr_torch.imdp import imdp_abstraction

    cfg = compose_config(["grid.cells=[20,20]"])
    grid, regions = grid_from_config(cfg), regions_from_config(cfg, 2)
    r1, r2 = (imdp_abstraction(dataclasses.replace(system_from_config(cfg),
                                                   theta_set=ParameterSet.box([-r, -r], [r, r])),
                               grid, cfg.spec.formula, regions) for r in (0.1, 0.2))
    with pytest.raises(ValueError):
        BestCertificate(ImdpCertificate(r1), ImdpCertificate(r2), np.zeros(400, bool))


# 3 s and more: the slow tier (the fast one stays under 90 s)
@pytest.mark.slow
@pytest.mark.parametrize("method", ["imdp", "best"])
def test_ssr_validate_checks_imdp_and_best_runs_as_the_run_did(tmp_path, method):
    """Issue 26 item 7: ``ssr-validate RUN`` rebuilds the certificate from the run's config and
    saved controller(s) without solving again, and reproduces the run's own check exactly
    (same seeds: the same H-step bound and the same estimates)."""
    from omegaconf import OmegaConf

    from ssr_torch.app.validate import main

    out = tmp_path / method
    cfg = compose_config(["grid.cells=[24,24]", *QUIET, f"certificate={method}",
                          "abstraction.eps2=2.0", *CHECK])
    res = run(cfg, out)
    (out / ".hydra").mkdir()
    OmegaConf.save(cfg, out / ".hydra" / "config.yaml")
    with pytest.raises(SystemExit) as code:
        main([str(out)])
    assert code.value.code == 0
    again = json.loads((out / "result.json").read_text())["validation"]
    assert res["validation"]["checks"] > 0 and again == res["validation"]


def test_same_set_tells_ellipsoids_with_one_bounding_box_apart():
    """The review: two ellipsoids with the same box are not the same Θ."""
    from ssr_torch.certificates import same_set

    a = ParameterSet.ellipsoid([0.0, 0.0], [[1.0, 0.0], [0.0, 1.0]], 1.0)
    b = ParameterSet.ellipsoid([0.0, 0.0], [[1.0, 0.5], [0.5, 1.0]], 0.75)
    assert np.allclose(a.lo, b.lo) and not same_set(a, b) and same_set(a, a)
    box = ParameterSet.box([-1.0, -1.0], [1.0, 1.0])
    assert same_set(box, ParameterSet.box([-1.0, -1.0], [1.0, 1.0])) and not same_set(a, box)


def test_ssr_validate_refuses_typos_and_a_corrupted_result(tmp_path, capsys):
    """Issue 26 (minor): ``validate.trajectoriez=10`` was ignored, a corrupted result.json gave a
    traceback; both are one line and exit 2 now."""
    from omegaconf import OmegaConf

    from ssr_torch.app.validate import main

    out = tmp_path / "run"
    cfg = compose_config(["grid.cells=[20,20]", "certificate=imdp", *QUIET])
    run(cfg, out)
    (out / ".hydra").mkdir()
    OmegaConf.save(cfg, out / ".hydra" / "config.yaml")
    with pytest.raises(SystemExit) as code:
        main([str(out), "validate.trajectoriez=10"])
    assert code.value.code == 2
    assert "did you mean validate.trajectories" in capsys.readouterr().err
    # values as ssr-synth reads them: a list of θ and '20' (reached numpy as text before),
    # hydra's ${now:…} (an unsupported interpolation here before)
    with pytest.raises(SystemExit) as code:
        main([str(out), "validate.thetas=[[0.0,0.0]]", "validate.seed=${now:%S}",
              "validate.trajectories='20'", "validate.cells=3"])
    assert code.value.code == 0, capsys.readouterr().err
    thetas = [t["theta"] for t in json.loads((out / "result.json").read_text())
              ["validation"].get("per_theta", [])]
    assert [0.0, 0.0] in thetas, thetas
    with pytest.raises(SystemExit) as code:
        main([str(out), "validate.trajectories=50,60"])
    assert code.value.code == 2 and "not a sweep" in capsys.readouterr().err
    with pytest.raises(SystemExit) as code:  # it was a stack trace
        main([str(out), "validate.horizon=${nope}"])
    assert code.value.code == 2 and "validate.horizon: " in capsys.readouterr().err
    (out / "result.json").write_text("{not json")
    with pytest.raises(SystemExit) as code:
        main([str(out)])
    err = capsys.readouterr().err
    assert code.value.code == 2 and "not valid JSON" in err and "Traceback" not in err
