"""The hydra app end to end (a coarse case study) and its answers to bad input."""

import json
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[2]


def run_app(tmp_path, *overrides):
    out = tmp_path / "run"
    proc = subprocess.run(
        [sys.executable, str(ROOT / "experiments" / "synthesize.py"), f"hydra.run.dir={out}",
         *overrides], capture_output=True, text=True, timeout=300)
    return proc, out


@pytest.fixture(scope="module")
def coarse_run(tmp_path_factory):
    proc, out = run_app(tmp_path_factory.mktemp("coarse"), "grid.cells=[100,100]")
    assert proc.returncode == 0, proc.stderr
    return out


@pytest.mark.slow
def test_coarse_case_study_outputs(coarse_run):
    res = json.loads((coarse_run / "result.json").read_text())
    for key in ["delta1", "delta2_max", "delta_max", "eps", "grid_cells", "n_states", "n_inputs",
                "dfa_states", "iterations", "residual", "converged", "satisfaction_max",
                "satisfaction_mean", "seconds", "lost_mass_max"]:
        assert key in res, key
    # independent closed forms: δ1 for Σ = 0.5 I, Θ = [−0.09, 0.09]², and ε2 for δ2 = 0
    from scipy.stats import norm

    g = np.hypot(0.09, 0.09) / np.sqrt(0.5)
    assert res["delta1"] == pytest.approx(1 - 2 * norm.cdf(-g / 2), abs=1e-12)
    h = 20 / 100
    r = 0.5 * np.sqrt(2) * h / np.sqrt(0.5)
    assert res["eps"] == pytest.approx(r / 0.1 * np.sqrt(0.5))
    assert res["delta2_max"] == 0 and res["delta_max"] == pytest.approx(res["delta1"])
    assert res["grid_cells"] == [100, 100] and res["n_states"] == 10000 and res["n_inputs"] == 9
    assert res["dfa_states"] == 3 and res["converged"] and res["residual"] < 1e-6
    assert res["lost_mass_max"] <= 1e-9
    assert 0.0 < res["satisfaction_mean"] < res["satisfaction_max"] <= 1.0

    arr = np.load(coarse_run / "arrays.npz")
    assert arr["satisfaction"].shape == (100, 100)
    assert arr["value"].shape == (3, 100, 100) and arr["policy"].shape == (3, 100, 100)
    assert arr["inputs"].shape == (9, 2)
    assert np.allclose(arr["axis0"], np.linspace(-10 + h / 2, 10 - h / 2, 100))
    assert arr["satisfaction"].max() == pytest.approx(res["satisfaction_max"])
    # inside p1 = [4, 10] × [−4, 0] the specification already holds
    x0, x1 = np.meshgrid(arr["axis0"], arr["axis1"], indexing="ij")
    inside = (x0 > 4 + res["eps"]) & (x0 < 10 - res["eps"]) & (x1 > -4 + res["eps"]) & (
        x1 < 0 - res["eps"])
    assert np.all(arr["satisfaction"][inside] == 1.0)
    # inside p2 (the avoid region, deeper than ε) it fails
    bad = (x0 > 4 + res["eps"]) & (x0 < 10 - res["eps"]) & (x1 > res["eps"]) & (x1 < 4 - res["eps"])
    assert np.all(arr["satisfaction"][bad] == 0.0)
    pol = arr["policy"][0]
    assert pol.min() >= 0 and pol.max() < 9
    assert (coarse_run / "satisfaction.png").stat().st_size > 1000


@pytest.mark.slow
def test_recording_holds_the_satisfaction_map(coarse_run):
    from rerun.chunk import RrdReader

    res = json.loads((coarse_run / "result.json").read_text())
    chunks = list(RrdReader(str(coarse_run / "run.rrd")).stream())
    paths = {str(c.entity_path) for c in chunks}
    assert {"/satisfaction", "/satisfaction/raw", "/value/q0", "/solver/residual"} <= paths
    rows = sum(c.num_rows for c in chunks if str(c.entity_path) == "/solver/residual")
    assert rows == res["iterations"]


BAD = [
    ("system.noise_cov=[[1,2],[2,1]]", "system.noise_cov"),
    ("system.noise_cov=[[1,0,0],[0,1,0]]", "system.noise_cov"),
    ("system.theta_lo=[0.1,0.1]", "system.theta_lo"),
    ("system.theta0=[0.5,0]", "system.theta0"),
    ("grid.cells=[0,10]", "grid.cells"),
    ("grid.cells=[-3,10]", "grid.cells"),
    ("spec.formula='p1 U (p2'", "spec.formula"),
    ("spec.formula='G p1'", "spec.formula"),
    ("spec.formula='!(p1 & p2)'", "spec.formula"),
    ("spec.formula='p1 U p3'", "spec.regions"),
    ("system.A=[[1.1,0],[0,1.1]]", "abstraction.eps2"),
    ("abstraction.eps2=0.01", "abstraction.eps2"),
    ("abstraction.design=simplex", "abstraction.design"),
    ("certificate.mean_quantum=-1", "certificate.mean_quantum"),
    ("run.threads=0", "run.threads"),
]


def run_in_process(tmp_path, *overrides):
    """compose + run as the CLI does, without a subprocess: (InputError or None, run dir)."""
    from ssr_torch import InputError, compose_config, run

    out = tmp_path / "run"
    try:
        run(compose_config(list(overrides)), out)
    except InputError as err:
        return err, out
    return None, out


def assert_no_results(out):
    assert not (out / "result.json").exists()
    assert not (out / "arrays.npz").exists() and not (out / "run.rrd").exists()


@pytest.mark.parametrize("override, field", BAD, ids=[b[0] for b in BAD])
def test_bad_input_is_refused_naming_the_field(tmp_path, override, field):
    err, out = run_in_process(tmp_path, "grid.cells=[20,20]" if "grid.cells" not in override
                              else "solver.tol=1e-6", override)
    assert err is not None and err.field == field, err
    assert "\n" not in str(err)
    assert_no_results(out)


def synth_exit(monkeypatch, capsys, *argv):
    """ssr-synth's main() in this process on ``argv``, which must exit: (exit code, the
    non-empty lines it wrote to stderr)."""
    from ssr_torch.app import synth

    monkeypatch.setattr(sys, "argv", ["ssr-synth", *argv])
    with pytest.raises(SystemExit) as code:
        synth.main()
    return code.value.code, [l for l in capsys.readouterr().err.strip().splitlines() if l.strip()]


#: bad inputs that once ended in a stack trace or hydra's own message (a user-journey review)
BAD_MORE = [
    (["grid.inputs_per_axis=[3,3,3]"], "grid.inputs_per_axis"),  # one more than the inputs
    (["system=vanderpol", "system.params=notamapping"], "system.params"),
    (["system.theta_vertices=[[0.1,0,0],[0,0.1,0]]"], "system.theta"),  # Θ 3-D, E 2 columns
    (["solver.tol=abc"], "solver.tol"),
    (["solver.snap=1.5"], "solver.snap"),
    (["validate.enabled=maybe"], "validate.enabled"),
    (["solver.extrapolate=2"], "solver.extrapolate"),
    (["spec.formula=G[<=5] safe"], "spec.formula"),  # what the shell leaves of 'G[<=5] safe'
]


@pytest.mark.parametrize("overrides, field", BAD_MORE, ids=[b[1] for b in BAD_MORE])
def test_more_bad_input_is_refused_naming_the_field(tmp_path, overrides, field):
    err, out = run_in_process(tmp_path, "grid.cells=[20,20]", *overrides)
    assert err is not None and err.field == field, err
    assert "\n" not in str(err)
    assert_no_results(out)


def test_values_hydra_would_refuse_are_one_line_and_exit_2_before_any_job(tmp_path, capsys,
                                                                         monkeypatch):
    """A value of the wrong type, also inside a sweep's comma list, an output directory that
    cannot be created, and what only composing shows: one line naming the field, exit 2, no
    job run and no run or sweep directory (hydra's own refusals exit 1 with its text or a
    trace). ssr-synth's main() in this process (the checks run before hydra); one command
    line in a subprocess for the console as a user sees it."""
    from ssr_torch.app import synth

    sweep, out = tmp_path / "sweep", tmp_path / "run"
    (tmp_path / "file").write_text("")
    for extra, field in ((["solver.tol=abc"], "solver.tol"),
                         (["-m", "solver.tol=1e-6,abc", f"hydra.sweep.dir={sweep}"],
                          "solver.tol"),
                         ([f"hydra.run.dir={tmp_path / 'file' / 'run'}"], "hydra.run.dir"),
                         (["grid.lo={a:1}"], "grid.lo"),  # composed once before hydra
                         (["~solver.tol"], "solver.tol"),
                         (["solver.tol=${nope}"], "solver.tol"),  # resolved once too
                         (["+system=vanderpol"], "system"),  # the key from hydra's message
                         (["solver.tol=range(1,4)"], "solver.tol")):
        code, lines = synth_exit(monkeypatch, capsys, f"hydra.run.dir={out}",
                                 "grid.cells=[20,20]", *extra)
        assert code == 2 and len(lines) == 1, (extra, lines)
        assert lines[0].startswith(f"ssr-synth: error: {field}:"), lines[0]
        assert not out.exists() and not sweep.exists()
    synth._check_composes(["--cfg", "job", "solver.tol=${nope}"])  # hydra prints it as is
    proc, out = run_app(tmp_path, "grid.cells=[20,20]", "-m", "solver.tol=1e-6,abc",
                        f"hydra.sweep.dir={sweep}")
    lines = [l for l in proc.stderr.strip().splitlines() if l.strip()]
    assert proc.returncode == 2 and lines == [lines[0]] and "Traceback" not in proc.stderr
    assert lines[0].startswith("ssr-synth: error: solver.tol:") and not sweep.exists()


def test_config_flags_that_name_nothing_are_one_line_and_exit_2(tmp_path, capsys, monkeypatch):
    """-cn, -cp and -cd naming a config or directory that does not exist: one line naming the
    flag, exit 2, before hydra (which printed its search path, exit 1); a relative -cp is
    explained (hydra reads it as a module); configs that exist pass the check, each flag's
    last value counting as for hydra (a review: earlier values were checked too), the schema
    in the config store included. Two run modes at once (-m --cfg job) were hydra's ValueError
    and a stack trace."""
    from ssr_torch import InputError
    from ssr_torch.app import synth

    out = tmp_path / "run"
    for extra, flag, why in ((["-cn", "nosuch"], "--config-name", "no config 'nosuch'"),
                             (["--config-name=nosuch"], "--config-name", "no config 'nosuch'"),
                             (["-cp", str(tmp_path / "none")], "--config-path", "no directory"),
                             (["-cp", "cfgs"], "--config-path", "beside ssr_torch.app"),
                             (["-cd", str(tmp_path / "none")], "--config-dir", "no directory"),
                             (["-cn"], "--config-name", "no config name given"),
                             (["-cp", str(tmp_path)], "--config-path", "no config 'config'"),
                             (["-cn", "config", "-cn", "nosuch"], "--config-name", "'nosuch'"),
                             (["-m", "--cfg", "job"], "flags", "--multirun and --cfg")):
        code, lines = synth_exit(monkeypatch, capsys, f"hydra.run.dir={out}", *extra)
        assert code == 2 and len(lines) == 1, (extra, lines)
        assert lines[0].startswith(f"ssr-synth: error: {flag}:") and why in lines[0], lines[0]
        assert not out.exists()
    mine = tmp_path / "cfgs"
    mine.mkdir()
    (mine / "other.yaml").write_text("defaults:\n  - config\n")
    for ok in (["-cn", "config"], ["-cn", "config.yaml"], ["-cd", str(mine), "-cn", "other"],
               ["-cp", str(mine), "-cn", "other"], ["--config-path=pkg://elsewhere"],
               ["-cp", "pkg://elsewhere", "-cd", str(mine), "-cn", "config"],
               ["-cn", "nosuch", "-cn", "config"], ["-cd", str(tmp_path / "none"), "-cd",
                                                    str(mine), "-cn", "other"],
               ["-cn", "base_config", "--cfg", "job"], ["--hydra-help", "-cn", "nosuch"],
               ["-cdnone", "-cn", "nosuch"]):  # hydra's parser decides the last two
        synth._check_config_flags(ok)
    with pytest.raises(InputError, match="config-name"):  # hydra reads the last -cd only
        synth._check_config_flags(["-cd", str(mine), "-cd", str(tmp_path), "-cn", "other"])


def test_interpolations_pass_the_value_checks_unresolved():
    """The schema's type check of a value keeps an interpolation as text (resolving it in the
    section alone raised InterpolationKeyError: a stack trace for a valid line)."""
    from ssr_torch import compose_config
    from ssr_torch.app.config import override_value

    cfg = compose_config(["solver.tol=${solver.window_mass}", "validate.horizon=${validate.cells}"])
    assert cfg.solver.tol == cfg.solver.window_mass and cfg.validate.horizon == cfg.validate.cells
    assert override_value("validate.horizon=${validate.cells}") == "${validate.cells}"
    assert override_value("validate.trajectories='100'") == 100


def test_the_output_directory_check_leaves_nothing_behind(tmp_path, monkeypatch):
    """The check of a named output directory creates nothing (a review: it made outputs/ in
    the working directory, and quoted names as typed, quotes included); a directory from the
    config files is not checked at all; an uncreatable one is refused."""
    from ssr_torch import InputError
    from ssr_torch.app.synth import _check_output_dir

    monkeypatch.chdir(tmp_path)
    _check_output_dir([f"hydra.run.dir='{tmp_path}/a b/c'", "grid.cells=[20,20]"])
    _check_output_dir([])
    _check_output_dir(["-m", f"hydra.sweep.dir={tmp_path}/s/${{now:%H}}"])
    assert sorted(p.name for p in tmp_path.iterdir()) == []
    (tmp_path / "file").write_text("")
    for args in ([f"hydra.run.dir={tmp_path}/file/x"],
                 ["hydra.mode=MULTIRUN", f"hydra.sweep.dir={tmp_path}/file/x_${{now:%H}}"]):
        with pytest.raises(InputError) as err:
            _check_output_dir(args)
        assert err.value.field == args[-1].partition("=")[0] and "not a directory" in str(err)


def test_a_region_replaced_in_a_sweep_is_replaced_in_every_job():
    """A sweep keeps one override per key, so the replacement's null and value go under two
    (``++k=null``, ``k=value``): every job gets the region as given (the review: under -m the
    null was dropped and the polytope merged into the box)."""
    from hydra import compose, initialize_config_dir
    from hydra._internal.core_plugins.basic_sweeper import BasicSweeper
    from hydra.core.override_parser.overrides_parser import OverridesParser
    from omegaconf import OmegaConf

    from ssr_torch.app.config import CONF_DIR, check_overrides, register_configs

    args = check_overrides(["spec.regions.p1={H:[[1,0],[-1,0]],b:[10,-4]},{lo:[5,-4],hi:[9,0]}"])
    jobs = BasicSweeper.split_arguments(OverridesParser.create().parse_overrides(args), None)[0]
    assert len(jobs) == 2
    register_configs()
    got = []
    with initialize_config_dir(config_dir=CONF_DIR, version_base="1.3"):
        for job in jobs:
            got.append(OmegaConf.to_container(compose("config", overrides=job).spec.regions)["p1"])
        whole = check_overrides(["spec.regions={p1:{lo:[4,-4],hi:[10,0]},p3:{lo:[0,0],hi:[1,1]}}"])
        jobs = BasicSweeper.split_arguments(OverridesParser.create().parse_overrides(whole),
                                            None)[0]
        assert [sorted(OmegaConf.to_container(compose("config", overrides=j).spec.regions))
                for j in jobs] == [["p1", "p3"]]
    assert got == [{"H": [[1, 0], [-1, 0]], "b": [10, -4]}, {"lo": [5, -4], "hi": [9, 0]}]


def test_one_region_is_replaced_and_one_bound_set():
    """``spec.regions.NAME={H, b}`` replaces a box region by a polytope (it merged into the
    box: a region with lo, hi, H and b, refused); ``spec.regions.NAME.lo=…`` keeps its hi."""
    from omegaconf import OmegaConf

    from ssr_torch import compose_config

    poly = {"H": [[1, 0], [-1, 0], [0, 1], [0, -1]], "b": [10, -4, 0, 4]}
    regions = OmegaConf.to_container(compose_config(
        ["spec.regions.p1={H:[[1,0],[-1,0],[0,1],[0,-1]],b:[10,-4,0,4]}"]).spec.regions)
    assert regions["p1"] == poly and set(regions["p2"]) == {"lo", "hi"}
    regions = OmegaConf.to_container(compose_config(["spec.regions.p1.lo=[5,-4]"]).spec.regions)
    assert regions["p1"]["lo"] == [5, -4] and regions["p1"]["hi"] == [10.0, 0.0]


@pytest.mark.parametrize("extra", [["system=linear"], ["system=bas4", "certificate=openloop",
                                                       "grid.cells=[2,2,1,1]"]])
def test_a_tracking_point_outside_the_grid_is_refused_before_the_solve(tmp_path, monkeypatch,
                                                                       extra):
    """``tracking.points`` outside the grid's box is refused before anything is solved (the
    certificate's grid is the problem's here): nothing written, and synthesize never called."""
    import ssr_torch.app.runner as runner

    def never(*a, **k):
        raise AssertionError("solved before refusing the point")

    monkeypatch.setattr(runner, "synthesize", never)
    far = "[[60,60]]" if extra == ["system=linear"] else "[[20,20,50,50]]"
    err, out = run_in_process(tmp_path, *extra, f"tracking.points={far}")
    assert err is not None and err.field == "tracking.points" and "grid domain" in str(err)
    assert_no_results(out)


def test_a_map_with_nan_is_never_written_as_a_certificate(tmp_path, monkeypatch):
    """A certificate whose map holds a NaN (a numerical failure) ends the run with an error
    naming it and writes nothing (it was written as certified)."""
    from ssr_torch.certificates import OpenLoopCertificate

    real = OpenLoopCertificate.arrays

    def broken(self):
        out = real(self)
        out["satisfaction"] = out["satisfaction"].copy()
        out["satisfaction"].reshape(-1)[0] = np.nan
        return out

    monkeypatch.setattr(OpenLoopCertificate, "arrays", broken)
    err, out = run_in_process(tmp_path, "system=integrator2", "certificate=openloop",
                              "grid.cells=[4,4]", "tracking.enabled=false")
    assert err is not None and err.field == "system" and "NaN" in str(err)
    assert_no_results(out)


@pytest.mark.slow  # three subprocesses; the same inputs are refused in-process above
@pytest.mark.parametrize("override, field", [BAD[0], BAD[7], ("grid.cell=[3,3]", "grid.cell")])
def test_bad_input_on_the_command_line_gives_one_line_and_exit_2(tmp_path, override, field):
    proc, out = run_app(tmp_path, "grid.cells=[20,20]", override)
    assert proc.returncode == 2
    lines = [l for l in proc.stderr.strip().splitlines() if l.strip()]
    assert len(lines) == 1, proc.stderr
    assert lines[0].startswith(f"ssr-synth: error: {field}:"), lines[0]
    assert "Traceback" not in proc.stderr + proc.stdout
    if field != "grid.cell":  # a run that got as far as its log says there why it ended
        assert lines[0].removeprefix("ssr-synth: ") in (out / "app.log").read_text()
    assert_no_results(out)


@pytest.mark.slow
def test_sigint_writes_the_current_iterate(tmp_path):

    import time

    out = tmp_path / "run"
    proc = subprocess.Popen(
        [sys.executable, str(ROOT / "experiments" / "synthesize.py"), f"hydra.run.dir={out}",
         "grid.cells=[100,100]", "solver.tol=0", "solver.max_iter=10000000",
         "tracking.enabled=false"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    log = out / "app.log"
    deadline = time.time() + 120
    while time.time() < deadline:  # wait until the value iteration has started
        if log.exists() and "δ1 =" in log.read_text():
            break
        time.sleep(0.2)
    time.sleep(1.0)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err  # EXIT_INTERRUPTED, after writing the iterate
    res = json.loads((out / "result.json").read_text())
    assert res["interrupted"] is True and res["converged"] is False
    assert res["iterations"] > 0 and res["satisfaction_max"] > 0
    arr = np.load(out / "arrays.npz")
    assert arr["satisfaction"].max() == pytest.approx(res["satisfaction_max"])


@pytest.fixture(scope="module")
def vdp_run(tmp_path_factory):
    proc, out = run_app(tmp_path_factory.mktemp("vdp"), "system=vanderpol", "grid.cells=[60,60]",
                        "solver.backend=exact")
    assert proc.returncode == 0, proc.stderr
    return out


@pytest.mark.slow
def test_vanderpol_coarse_outputs(vdp_run):
    res = json.loads((vdp_run / "result.json").read_text())
    assert res["system"] == "vanderpol" and res["certified"] and res["delta1_certified"]
    assert res["delta1_method"] == "interval"
    assert res["eps"] == pytest.approx(0.1)
    arr = np.load(vdp_run / "arrays.npz")
    assert arr["delta1"].shape == (60, 60) and arr["delta2"].shape == (60, 60)
    assert arr["delta"].shape == (5, 60, 60)
    assert res["delta1"] == pytest.approx(arr["delta1"].max())
    assert res["delta2_min"] <= res["delta2_mean"] <= res["delta2_max"]
    # δ1 vanishes where (1 − x1²)x2 does not grow: small near the x2 = 0 axis, large at corners
    assert arr["delta1"][0, 0] > 0.4 and arr["delta1"][:, 29:31].max() < 0.05
    assert 0 < res["satisfaction_mean"] < res["satisfaction_max"] == 1.0
    for name in ["satisfaction.png", "delta1.png", "delta2.png", "run.rrd"]:
        assert (vdp_run / name).stat().st_size > 1000


@pytest.mark.slow
def test_vanderpol_pointwise_mode_is_labelled_uncertified(tmp_path, vdp_run):
    proc, out = run_app(tmp_path, "system=vanderpol", "grid.cells=[60,60]", "solver.backend=exact",
                        "abstraction.delta1_mode=pointwise", "tracking.enabled=false")
    assert proc.returncode == 0, proc.stderr
    res = json.loads((out / "result.json").read_text())
    cell = json.loads((vdp_run / "result.json").read_text())
    assert res["certified"] is False and res["delta1_certified"] is False
    assert res["delta1_mean"] < cell["delta1_mean"]
    assert res["satisfaction_mean"] >= cell["satisfaction_mean"]


@pytest.mark.parametrize("override, field", [
    ("system.theta0=[1.5]", "system.theta0"),
    ("abstraction.eps2=0.05", "abstraction.eps2"),
    ("system.model=nope", "system.model"),
    ("abstraction.delta1_mode=centre", "abstraction.delta1_mode"),
])
def test_vanderpol_bad_input(tmp_path, override, field):
    err, out = run_in_process(tmp_path, "system=vanderpol", "grid.cells=[60,60]",
                              "solver.backend=exact", override)
    assert err is not None and err.field == field, err
    assert_no_results(out)


@pytest.fixture(scope="module")
def validated_run(tmp_path_factory):
    proc, out = run_app(tmp_path_factory.mktemp("val"), "grid.cells=[100,100]",
                        "validate.enabled=true", "validate.trajectories=200", "validate.cells=10",
                        "validate.horizon=15", "validate.thetas=[[0.0,0.2]]",
                        "validate.allow_outside=true")
    assert proc.returncode == 0, proc.stderr
    return out


@pytest.mark.slow
def test_validation_in_the_run(validated_run):
    res = json.loads((validated_run / "result.json").read_text())
    v = res["validation"]
    assert v["checks"] == 10 * 8 and v["violations"] == 0 and v["worst_margin"] >= 0
    outside = [p for p in v["per_theta"] if not p["inside"]]
    assert len(outside) == 1 and outside[0]["theta"] == [0.0, 0.2]
    for name in ["validation.png", "trajectories.png", "controller.npz"]:
        assert (validated_run / name).stat().st_size > 1000
    from rerun.chunk import RrdReader

    paths = {str(c.entity_path) for c in RrdReader(str(validated_run / "run.rrd")).stream()}
    assert "/satisfaction/trajectories" in paths and "/trajectories/dfa_state/0" in paths


@pytest.mark.slow
def test_ssr_validate_cli(validated_run, tmp_path):
    import shutil

    run = tmp_path / "copy"
    shutil.copytree(validated_run, run)
    proc = subprocess.run([sys.executable, "-m", "ssr_torch.app.validate", str(run),
                           "validate.trajectories=100", "validate.cells=5", "validate.horizon=10"],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    res = json.loads((run / "result.json").read_text())
    assert res["validation"]["checks"] == 5 * 8 and res["validation"]["trajectories"] == 100
    (run / "controller.npz").unlink()
    proc = subprocess.run([sys.executable, "-m", "ssr_torch.app.validate", str(run)],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 2
    assert proc.stderr.strip().startswith("ssr-validate: error: run_dir:") and "Traceback" not in proc.stderr


@pytest.mark.slow
def test_theta_outside_needs_the_flag(tmp_path):
    proc, out = run_app(tmp_path, "grid.cells=[100,100]", "validate.enabled=true",
                        "validate.thetas=[[0.0,0.2]]")
    assert proc.returncode == 2
    assert proc.stderr.strip().startswith("ssr-synth: error: validate.thetas:")
    assert not (out / "result.json").exists()


@pytest.mark.slow
def test_sigint_before_the_iteration_is_one_line_and_130(tmp_path):
    """Van der Pol spends seconds on interval bounds before the iteration: interrupt there."""

    import time

    out = tmp_path / "run"
    proc = subprocess.Popen(
        [sys.executable, str(ROOT / "experiments" / "synthesize.py"), f"hydra.run.dir={out}",
         "system=vanderpol", "tracking.enabled=false"], stdout=subprocess.PIPE,
        stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 120
    while time.time() < deadline and not (out / "app.log").exists():
        time.sleep(0.05)
    time.sleep(0.3)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err
    lines = [l for l in err.strip().splitlines() if l.strip()]
    assert len(lines) == 1 and "interrupted" in lines[0], err
    assert "Traceback" not in err
    assert not (out / "result.json").exists()


@pytest.mark.slow
@pytest.mark.parametrize("sig", ["SIGINT", "SIGTERM"])
def test_a_signal_during_the_check_keeps_the_certificate(tmp_path, sig):
    """Issue 26 item 3: the certificate is written before the Monte Carlo check; SIGINT or
    SIGTERM (``timeout``, Slurm) stops the check within seconds, records
    validation.interrupted and exits 130."""
    import time

    out = tmp_path / "run"
    proc = subprocess.Popen(
        [sys.executable, str(ROOT / "experiments" / "synthesize.py"), f"hydra.run.dir={out}",
         "grid.cells=[60,60]", "abstraction.eps2=1.5", "tracking.enabled=false",
         "run.limits=false", "validate.enabled=true", "validate.trajectories=50000",
         "validate.horizon=60"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.time() + 240
        while time.time() < deadline and not (out / "result.json").exists():
            time.sleep(0.1)  # written before the check starts
        first = json.loads((out / "result.json").read_text())
        assert "validation" not in first and first["satisfaction_max"] > 0
        time.sleep(2.0)
        sent = time.time()
        proc.send_signal(getattr(signal, sig))
        _, err = proc.communicate(timeout=120)
    finally:
        proc.kill()  # never left running (it would simulate for minutes)
    assert time.time() - sent < 30, "the check did not stop promptly"
    assert proc.returncode == 130, err
    assert "Traceback" not in err
    res = json.loads((out / "result.json").read_text())
    assert res["validation"]["interrupted"] is True and res["certified"] is True
    assert res["validation"]["checks"] < res["validation"]["planned_checks"]
    assert res["satisfaction_max"] == first["satisfaction_max"]


# A wrong certificate, injected: δ forced to 0 while the plant's Θ is [−1, 1]² (the check's
# teeth in test_refinement); the run's own Monte Carlo check must refute it loudly.
_REFUTE = """
import sys, torch
import ssr_torch.methods as methods
from ssr_torch.app.synth import main
from ssr_torch.systems import ParameterSet
real = methods.SSR.abstraction
def wrong(self, problem):
    ab = real(self, problem)
    # a forged certificate: it claims Θ = [−1, 1]² with δ = 0 (the check draws from that Θ)
    ab.delta = torch.zeros_like(ab.delta)
    ab.theta_sets = (ParameterSet.box([-1.0, -1.0], [1.0, 1.0]),)
    return ab
methods.SSR.abstraction = wrong
sys.argv = ["ssr-synth"] + sys.argv[1:]
main()
"""


@pytest.mark.slow
def test_a_refuted_certificate_exits_3_and_says_so(tmp_path):
    out = tmp_path / "run"
    proc = subprocess.run(
        [sys.executable, "-c", _REFUTE, f"hydra.run.dir={out}", "grid.cells=[80,80]",
         "abstraction.eps2=1.0", "validate.enabled=true", "validate.cells=15",
         "validate.trajectories=300", "validate.horizon=20", "validate.random_thetas=0",
         "tracking.enabled=false"], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 3, proc.stderr  # EXIT_REFUTED
    assert "refuted" in proc.stderr
    res = json.loads((out / "result.json").read_text())
    assert res["validation"]["violations"] > 0 and res["validation"]["passed"] is False
    assert res["certified"] is False


@pytest.mark.slow
def test_imdp_and_best_of_both_from_the_config(tmp_path):
    """certificate=imdp and best: both pass their Monte Carlo check, and best's map is
    the pointwise maximum of the SSR and IMDP maps computed in separate runs."""
    from ssr_torch import compose_config, run

    common = ["grid.cells=[30,30]", "abstraction.eps2=1.5", "tracking.enabled=false",
              "solver.max_iter=60",  # a stopped iterate is still a sound bound
              "run.limits=false"]
    check = ["validate.enabled=true", "validate.cells=8", "validate.trajectories=200",
             "validate.horizon=20", "validate.random_thetas=1"]
    res = {m: run(compose_config(common + [f"certificate={m}"]
                                 + (check if m != "ssr" else [])), tmp_path / m)
           for m in ("ssr", "imdp", "best")}
    maps = {m: np.load(tmp_path / m / "arrays.npz")["satisfaction"] for m in res}
    assert np.array_equal(maps["best"], np.maximum(maps["ssr"], maps["imdp"]))
    for m in ("imdp", "best"):
        assert res[m]["method"] == m and res[m]["certified"]
        assert res[m]["validation"]["checks"] > 0 and res[m]["validation"]["violations"] == 0
    assert res["best"]["share_imdp_higher"] > 0 and (tmp_path / "best" / "controller_imdp.npz").exists()
    assert res["best"]["imdp_mean_quantum"] == [0.0, 0.0] and res["best"]["imdp_backup"]
    err, _ = run_in_process(tmp_path / "bad", "certificate=both")
    assert err.field == "certificate" and "imdp" in str(err)


@pytest.mark.slow
def test_quantised_imdp_run_from_the_config(tmp_path):
    """certificate.mean_quantum on Van der Pol: result.json names the lattice, the run's
    Monte Carlo check passes; a quantum per axis of the wrong length is refused naming the
    field, leaving no results."""
    from ssr_torch import compose_config, run

    res = run(compose_config(["system=vanderpol", "grid.cells=[24,24]", "certificate=imdp",
                              "certificate.mean_quantum=[1,2]", "tracking.enabled=false",
                              "run.limits=false", "validate.enabled=true", "validate.cells=6",
                              "validate.trajectories=200", "validate.horizon=20",
                              "validate.random_thetas=1"]), tmp_path / "ok")
    assert res["imdp_mean_quantum"] == [1.0, 2.0] and res["certified"]
    assert res["validation"]["checks"] > 0 and res["validation"]["violations"] == 0
    err, out = run_in_process(tmp_path, "system=vanderpol", "grid.cells=[12,12]",
                              "certificate=imdp", "certificate.mean_quantum=[1,1,1]",
                              "tracking.enabled=false", "run.limits=false")
    assert err is not None and err.field == "certificate.mean_quantum", err
    assert_no_results(out)


def test_best_refuses_a_bad_quantum_before_solving(tmp_path, monkeypatch):
    """certificate=best: a quantum per axis of the wrong length, or one whose lattice
    step is wider than the grid, is refused before the SSR solve (which would otherwise run
    first), naming the field."""
    import ssr_torch.app.runner as runner

    def no_solve(*args, **kwargs):
        raise AssertionError("the SSR iteration ran before the check")

    monkeypatch.setattr(runner, "synthesize", no_solve)
    for bad in ("[1,1,1]", "1000"):  # three entries for two axes; a step wider than the grid
        err, out = run_in_process(tmp_path, "grid.cells=[20,20]", "certificate=best",
                                  f"certificate.mean_quantum={bad}", "tracking.enabled=false")
        assert err is not None and err.field == "certificate.mean_quantum", err
        assert_no_results(out)


def test_imdp_run_keeps_to_the_memory_budget(tmp_path):
    """certificate=imdp plans its backup within solver.memory_budget: a budget too small
    for it is refused before the iteration, naming the field, and leaves no results."""
    err, out = run_in_process(tmp_path, "certificate=imdp", "grid.cells=[20,20]",
                              "solver.memory_budget=64KiB", "tracking.enabled=false",
                              "run.limits=false")
    assert err is not None and err.field == "solver.memory_budget", err
    assert_no_results(out)


def test_run_takes_a_str_and_the_face_lists_what_the_docs_use(tmp_path):
    """Issue 26 item 8: ``ssr.run(cfg, "out/")`` as the README writes it, and the names the
    docs use are in ``dir(ssr_torch)`` (lazy ones too) without importing hydra."""
    import ssr_torch as ssr

    out = tmp_path / "out"
    res = ssr.run(ssr.compose_config(["grid.cells=[20,20]", "tracking.enabled=false",
                                      "run.limits=false"]), str(out))
    assert json.loads((out / "result.json").read_text())["grid_cells"] == res["grid_cells"]
    for name in ("BestOfController", "run", "compose_config", "SsrCertificate",
                 "ImdpCertificate", "BestCertificate", "uncertainty_from_config"):
        assert name in dir(ssr) and name in ssr.__all__, name
    proc = subprocess.run([sys.executable, "-c", "import sys, ssr_torch; "
                           "print('hydra' in sys.modules, 'omegaconf' in sys.modules)"],
                          capture_output=True, text=True, check=True)
    assert proc.stdout.split() == ["False", "False"]


# --- the run's figures (first-hour user report) ------------------------------------------------

def _record_plots(monkeypatch, name: str) -> list:
    """Record every call of ``ssr_torch.app.tracking.<name>`` (it still draws): a list of
    (path, args, kwargs, returned Figure)."""
    from ssr_torch.app import tracking

    calls, real = [], getattr(tracking, name)

    def spy(path, *args, **kwargs):
        fig = real(path, *args, **kwargs)
        calls.append((Path(path), args, kwargs, fig))
        return fig

    monkeypatch.setattr(tracking, name, spy)
    return calls


def test_a_theta_folder_gets_the_maps_of_its_own_arrays(tmp_path, monkeypatch):
    """runner._write_maps for a theta_NN/ folder (own=True): satisfaction.png and each
    diagnostic PNG from that set's arrays, not the first set's; a map the set lacks is
    skipped, one recorded only (no title) is not drawn."""
    from ssr_torch import compose_config
    from ssr_torch.app import runner

    calls = _record_plots(monkeypatch, "plot_map")
    cfg = compose_config(["grid.cells=[6,5]"])
    ax = [np.linspace(-1, 1, 6), np.linspace(-1, 1, 5)]
    first = np.zeros((6, 5))
    own = {"satisfaction": np.full((6, 5), 0.5), "delta2": np.linspace(0.1, 0.2, 30).reshape(6, 5),
           "use_imdp": np.eye(6, 5, dtype=bool)}
    maps = {"delta/delta1": (first, None), "delta/delta2": (first, "δ2"),
            "maps/use_imdp": (first, "IMDP's bound is higher"), "maps/other": (first, "x")}
    runner._write_maps(tmp_path, cfg, ax, {"certified": False}, own, {}, "S", maps, None,
                       own=True)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["delta2.png", "satisfaction.png",
                                                           "use_imdp.png"]
    drawn = {p.stem: (args, kw, fig) for p, args, kw, fig in calls}
    for name in ("satisfaction", "delta2", "use_imdp"):
        np.testing.assert_array_equal(drawn[name][0][1], own[name].astype(float))
    assert tuple(drawn["use_imdp"][1]["categories"]) == ("SSR", "IMDP")
    assert drawn["delta2"][1]["vmax"] is None
    assert "NOT certified" in drawn["satisfaction"][2].axes[0].get_title()


@pytest.mark.slow
def test_each_theta_of_a_sweep_gets_its_own_map_figure(tmp_path, monkeypatch):
    """sweep.theta_radii: every theta_NN/ holds satisfaction.png of its own Θ (its map, its
    max δ, its radius in the title); only the first set had figures."""
    from ssr_torch import compose_config, run

    calls = _record_plots(monkeypatch, "plot_map")
    out = tmp_path / "run"
    run(compose_config(["grid.cells=[30,30]", "abstraction.eps2=1.5", "run.limits=false",
                        "sweep.theta_radii=[0,0.09]"]), out)
    by_folder = {p.parent.name: (args, fig) for p, args, _, fig in calls
                 if p.name == "satisfaction.png"}
    for b, radius in enumerate([0, 0.09]):
        sub = out / f"theta_{b:02d}"
        assert (sub / "satisfaction.png").stat().st_size > 1000
        args, fig = by_folder[sub.name]
        np.testing.assert_array_equal(args[1], np.load(sub / "arrays.npz")["satisfaction"])
        res = json.loads((sub / "result.json").read_text())
        title = fig.axes[0].get_title()
        assert f"Θ radius {radius:g}" in title and f"max δ = {res['delta_max']:.4f}" in title
    first, second = (np.load(out / f"theta_0{b}" / "arrays.npz")["satisfaction"] for b in (0, 1))
    assert not np.array_equal(first, second)  # the sets' maps differ: each drew its own


@pytest.mark.slow
def test_best_of_run_draws_use_imdp_in_two_colours_per_theta(tmp_path, monkeypatch):
    """certificate=best: use_imdp.png (top level and each theta_NN/) is a two-class
    map, SSR / IMDP, of that Θ's own use_imdp."""
    from ssr_torch import compose_config, run

    calls = _record_plots(monkeypatch, "plot_map")
    out = tmp_path / "run"
    run(compose_config(["grid.cells=[20,20]", "abstraction.eps2=1.5", "run.limits=false",
                        "certificate=best", "sweep.theta_radii=[0,0.05]"]), out)
    # (drawn into the run's staging folder, then moved: keyed by theta_NN/ and name)
    drawn = {Path(*([p.parent.name] if p.parent.name.startswith("theta_") else []), p.name):
             (args, kw, fig) for p, args, kw, fig in calls if p.name == "use_imdp.png"}
    assert set(drawn) == {Path("use_imdp.png"), Path("theta_00/use_imdp.png"),
                          Path("theta_01/use_imdp.png")}
    for rel, (args, kw, fig) in drawn.items():
        assert (out / rel).stat().st_size > 1000
        assert tuple(kw["categories"]) == ("SSR", "IMDP")
        bar = fig.axes[0].images[0].colorbar
        assert [t.get_text() for t in bar.ax.get_yticklabels()] == ["SSR", "IMDP"]
        own = np.load(out / rel.parent / "arrays.npz")["use_imdp"]
        np.testing.assert_array_equal(args[1], own.astype(float))


@pytest.mark.slow
def test_trajectory_figure_names_the_simulated_theta_and_horizon(tmp_path, monkeypatch):
    """trajectories.png's title names the θ and the horizon H the drawn loops were simulated
    with (the check's simulate call, recorded)."""
    import ssr_torch.app.validate as validate_module
    from ssr_torch import compose_config, run

    simulated, real = [], validate_module.simulate

    def spy(system, controller, x0, theta, horizon, **kw):
        simulated.append((np.asarray(theta, dtype=float).tolist(), int(horizon)))
        return real(system, controller, x0, theta, horizon, **kw)

    monkeypatch.setattr(validate_module, "simulate", spy)
    calls = _record_plots(monkeypatch, "plot_trajectories")
    run(compose_config(["grid.cells=[30,30]", "abstraction.eps2=1.5", "run.limits=false",
                        "validate.enabled=true", "validate.cells=4", "validate.trajectories=20",
                        "validate.horizon=12", "validate.random_thetas=0"]), tmp_path / "run")
    assert len(simulated) == 1 and len(calls) == 1
    theta, horizon = simulated[0]
    title = calls[0][3].axes[0].get_title()
    assert "θ = (" + ", ".join(f"{v:.3g}" for v in theta) + ")" in title, title
    assert f"H = {horizon}" in title and horizon == 12


def test_a_learned_theta_is_logged_with_its_confidence(tmp_path, caplog):
    """Before, a run with system.theta_data logged neither Θ̂ nor its confidence."""
    import logging

    from ssr_torch import compose_config
    from ssr_torch.app.builders import system_from_config, uncertainty_from_config
    from ssr_torch.learn import simulate_transitions, write_transitions

    system = system_from_config(compose_config([]))
    data, _ = simulate_transitions(system, [0.03, -0.02], 200, [-10, -10], [10, 10], seed=3)
    write_transitions(tmp_path / "d.csv", data)
    caplog.set_level(logging.INFO, logger="ssr_torch")
    _, sets, records = uncertainty_from_config(compose_config(
        [f"system.theta_data={tmp_path / 'd.csv'}", "system.theta_confidence=[0.9,0.99]"]))
    lines = [r.getMessage() for r in caplog.records if r.getMessage().startswith("Θ̂ from")]
    assert len(lines) == 2 and "90% chi2" in lines[0] and "99% chi2" in lines[1]
    assert "200 transitions" in lines[0] and str(tmp_path / "d.csv") in lines[0]
    hat = ", ".join(f"{v:.4g}" for v in records[0]["theta_hat"])
    lo = ", ".join(f"{v:.4g}" for v in sets[1].lo)
    assert f"θ̂ = [{hat}]" in lines[0] and f"[{lo}]" in lines[1]


def test_ctrl_c_before_the_first_sweep_names_the_stage(tmp_path):
    """Ctrl-C in the value iteration's stage before it has an iterate (here: its set-up)
    exits 130 saying so, not "interrupted" after the log's "stage value_iteration:
    starting" as if the iterate were lost (a user-journey review); nothing is written."""
    out = tmp_path / "run"
    code = ("import sys, ssr_torch.pipeline as p\n"
            "def stop(*a, **k):\n    raise KeyboardInterrupt\n"
            "p.robust_value_iteration = stop\n"
            "from ssr_torch.app.synth import main\n"
            f"sys.argv = ['ssr-synth', 'hydra.run.dir={out}', 'grid.cells=[20,20]', "
            "'tracking.enabled=false']\nmain()\n")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          timeout=300)
    assert proc.returncode == 130, proc.stderr
    last = proc.stderr.strip().splitlines()[-1]
    assert last == ("ssr-synth: interrupted in stage value_iteration (before an iterate to "
                    "write); no results written"), last
    assert_no_results(out)
