"""Configs, multirun sweeps with their summary, and rerun recordings read back."""

import csv
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from hydra import compose, initialize_config_dir

from ssr_torch.config import CONF_DIR, register_configs

ROOT = Path(__file__).resolve().parents[1]
register_configs()  # the schema (base_config) that conf/config.yaml builds on


@pytest.mark.parametrize("overrides", [
    [], ["system=linear"], ["system=vanderpol"], ["solver.backend=conv"],
    ["tracking.enabled=false", "tracking.slice={axes: [0, 1], at: []}"], ["validate.enabled=true"],
    ["sweep.theta_radii=[0,0.05]"], ["system.theta_radius=0.03"],
])
def test_every_config_group_composes(overrides):
    """(solver.*, validate.* and tracking.* have no yaml: their schema is the one source of
    their defaults)"""
    with initialize_config_dir(config_dir=CONF_DIR, version_base="1.3"):
        cfg = compose("config", overrides=overrides)
    assert cfg.system.name in ("linear", "vanderpol")
    assert cfg.solver.backend in ("exact", "conv", "dense")
    assert cfg.spec.formula and cfg.grid.cells


@pytest.mark.parametrize("launcher, target", [
    ("basic", "hydra._internal.core_plugins.basic_launcher.BasicLauncher"),
    ("joblib", "hydra_plugins.hydra_joblib_launcher.joblib_launcher.JoblibLauncher"),
    ("slurm", "hydra_plugins.hydra_submitit_launcher.submitit_launcher.SlurmLauncher"),
])
def test_launchers_compose(launcher, target):
    with initialize_config_dir(config_dir=CONF_DIR, version_base="1.3"):
        cfg = compose("config", overrides=[f"hydra/launcher={launcher}"], return_hydra_config=True)
    assert cfg.hydra.launcher._target_ == target
    if launcher == "slurm":
        assert cfg.hydra.launcher.timeout_min > 0 and cfg.hydra.launcher.gpus_per_node == 1
    # the callback that writes the sweep summary is registered
    assert cfg.hydra.callbacks.summary._target_ == "ssr_torch.sweep.SummaryCallback"


def test_vanderpol_config_overrides_solver_defaults():
    with initialize_config_dir(config_dir=CONF_DIR, version_base="1.3"):
        cfg = compose("config", overrides=["system=vanderpol"])
        cli = compose("config", overrides=["system=vanderpol", "solver.backend=exact"])
    assert cfg.solver.backend == "conv" and cli.solver.backend == "exact"
    assert list(cfg.grid.cells) == [600, 600] and cfg.abstraction.eps2 == 0.1


@pytest.mark.slow
def test_multirun_writes_a_summary_and_survives_a_failing_job(tmp_path):
    sweep = tmp_path / "sweep"
    proc = subprocess.run(
        [sys.executable, str(ROOT / "experiments" / "synthesize.py"), "-m",
         f"hydra.sweep.dir={sweep}", "system.theta_radius=0.0,0.09,-1", "grid.cells=[100,100]",
         "tracking.enabled=false", "tracking.points=[[6,-6]]"],
        capture_output=True, text=True, timeout=600)
    assert proc.returncode == 1, proc.stderr  # one job failed
    assert "1 of 3 sweep jobs failed" in proc.stderr
    rows = list(csv.DictReader(open(sweep / "summary.csv")))
    assert [r["status"] for r in rows] == ["ok", "ok", "failed"]
    assert "system.theta_radius" in rows[2]["error"]
    ok = [json.loads((sweep / r["job"] / "result.json").read_text()) for r in rows[:2]]
    # the summary holds what the jobs wrote, and more uncertainty means a lower bound
    for r, res in zip(rows, ok):
        assert float(r["satisfaction_mean"]) == pytest.approx(res["satisfaction_mean"])
        assert float(r["satisfaction_at_x0"]) == pytest.approx(res["satisfaction_at"][0]["value"])
    assert float(rows[0]["satisfaction_at_x0"]) > float(rows[1]["satisfaction_at_x0"])
    assert (sweep / "summary.png").stat().st_size > 1000
    from rerun.chunk import RrdReader

    paths = {str(c.entity_path) for c in RrdReader(str(sweep / "summary.rrd")).stream()}
    assert "/sweep/100x100/satisfaction_mean" in paths


def test_sweep_summary_rows_name_the_swept_level(tmp_path):
    """A learned Θ swept over confidence levels fills `theta_confidence`, not `theta_radius`."""
    from ssr_torch.sweep import collect, write_summary

    job = tmp_path / "0"
    (job / ".hydra").mkdir(parents=True)
    (job / ".hydra" / "overrides.yaml").write_text("- system.theta_confidence=[0.9,0.99]\n")
    (job / ".hydra" / "config.yaml").write_text(
        "system: {theta_data: d.csv, theta_confidence: [0.9, 0.99], theta_radius: null}\n")
    entry = {"satisfaction_max": 0.9, "satisfaction_mean": 0.5, "delta_max": 0.1, "eps": 1.0,
             "converged": True, "iterations": 10, "grid_cells": [10, 10], "seconds": {"total": 1}}
    res = dict(entry, sweep=[dict(entry, theta_confidence=0.9),
                             dict(entry, theta_confidence=0.99, satisfaction_mean=0.4)])
    (job / "result.json").write_text(json.dumps(res))
    rows = collect(tmp_path)
    assert [(r["theta_confidence"], r["theta_radius"], r["satisfaction_mean"]) for r in rows] \
        == [(0.9, None, 0.5), (0.99, None, 0.4)]
    write_summary(tmp_path, rows)
    assert [r["theta_confidence"] for r in csv.DictReader(open(tmp_path / "summary.csv"))] \
        == ["0.9", "0.99"]


@pytest.mark.slow
def test_batched_sweep_in_one_run(tmp_path):
    out = tmp_path / "run"
    proc = subprocess.run(
        [sys.executable, str(ROOT / "experiments" / "synthesize.py"), f"hydra.run.dir={out}",
         "sweep.theta_radii=[0,0.03,0.09]", "grid.cells=[100,100]", "tracking.points=[[6,-6]]"],
        capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr
    res = json.loads((out / "result.json").read_text())
    assert [s["theta_radius"] for s in res["sweep"]] == [0, 0.03, 0.09]
    vals = [s["satisfaction_at"][0]["value"] for s in res["sweep"]]
    assert vals[0] > vals[1] > vals[2]
    for b in range(3):
        sub = json.loads((out / f"theta_{b:02d}" / "result.json").read_text())
        assert sub["satisfaction_mean"] == pytest.approx(res["sweep"][b]["satisfaction_mean"])
        assert np.load(out / f"theta_{b:02d}" / "arrays.npz")["satisfaction"].shape == (100, 100)
    # the recording: entities, image and mesh shapes
    from rerun.chunk import RrdReader

    chunks = {str(c.entity_path): c for c in RrdReader(str(out / "run.rrd")).stream()}
    for e in ["/satisfaction", "/satisfaction/raw", "/satisfaction/regions", "/surface",
              "/value/q0", "/value/q0/regions", "/delta/delta1", "/delta/delta2",
              "/delta/delta1/regions", "/solver/residual"]:
        assert e in chunks, e
    fmt = chunks["/satisfaction"].to_record_batch().column("Image:format").to_pylist()[0][0]
    assert (fmt["width"], fmt["height"]) == (100, 100)
    verts = chunks["/surface"].to_record_batch().column("Mesh3D:vertex_positions").to_pylist()[0]
    assert len(verts) == 100 * 100 and len(verts[0]) == 3


@pytest.mark.slow
def test_paper_figures_script_quick(tmp_path):
    proc = subprocess.run([sys.executable, str(ROOT / "experiments" / "paper_figures.py"),
                           "--quick", "--out", str(tmp_path)], capture_output=True, text=True,
                          timeout=600)
    assert proc.returncode == 0, proc.stderr
    for fig in ["fig1_linear_satisfaction.png", "fig2_vanderpol_delta1.png",
                "fig2_vanderpol_delta2.png", "fig3_vanderpol_satisfaction.png"]:
        assert (tmp_path / fig).stat().st_size > 5000


@pytest.mark.slow
def test_parallel_sweep_jobs_share_the_cores(tmp_path):
    """hydra/launcher=local (joblib, 2 jobs): each job gets cores // 2 torch threads."""
    import os

    sweep = tmp_path / "sweep"
    proc = subprocess.run(
        [sys.executable, str(ROOT / "experiments" / "synthesize.py"), "-m",
         "hydra/launcher=local", f"hydra.sweep.dir={sweep}", "system.theta_radius=0.0,0.09",
         "grid.cells=[60,60]", "tracking.enabled=false", "solver.limits=false"],
        capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr
    threads = [json.loads((sweep / j / "result.json").read_text())["threads"] for j in "01"]
    assert threads == [max(1, (os.cpu_count() or 1) // 2)] * 2


# --- n-D figures: 2-D slices through chosen axes (issue 12 item 2) ---------------------------

def _grid_axes(cells, lo=0.0):
    """Cell centres lo + k + 0.5 per axis (unit cells)."""
    return [lo + np.arange(n) + 0.5 for n in cells]


def test_slice_picks_the_requested_cells_and_names_them():
    from ssr_torch import tracking

    cells = (3, 4, 5, 6)
    axes = _grid_axes(cells)
    v = np.random.default_rng(0).random(cells)
    # axes (1, 3) through x1 = 2.2 → centre 2.5 (index 2) and x3 = 0.9 → centre 0.5 (index 0)
    sl = tracking.make_slice(axes, {"axes": [1, 3], "at": [2.2, 0.9]})
    assert sl.axes == (1, 3) and sl.index == (2, None, 0, None)
    np.testing.assert_array_equal(tracking._slice2d(v, sl), v[2, :, 0, :])
    assert sl.suffix() == "  (x1 = 2.5, x3 = 0.5)"
    # reversed axes: columns are still axis i (here 3), rows axis j (here 1)
    sl = tracking.make_slice(axes, {"axes": [3, 1], "at": [2.2, 0.9]})
    np.testing.assert_array_equal(tracking._slice2d(v, sl), v[2, :, 0, :].T)
    # no spec: axes 0, 1 through the central cells, named too (no longer silent)
    sl = tracking.make_slice(axes)
    np.testing.assert_array_equal(tracking._slice2d(v, sl), v[:, :, 2, 3])
    assert sl.suffix() == "  (x3 = 2.5, x4 = 3.5)"
    # 2-D: nothing fixed; 1-D: one row
    assert tracking.make_slice(axes[:2]).suffix() == ""
    assert tracking._slice2d(v[:, 0, 0, 0]).shape == (3, 1)


@pytest.mark.parametrize("spec, msg", [
    ({"axes": [0, 0], "at": [0.5, 0.5]}, "distinct"),
    ({"axes": [0, 4], "at": [0.5, 0.5]}, "distinct"),
    ({"axes": [0, 1], "at": [0.5]}, "needs 2 values"),
    ({"axes": [0, 1], "at": [0.5, 9.0]}, "outside axis 3"),
    ({"axis": [0, 1]}, "unknown key"),
])
def test_bad_slice_is_refused_naming_the_field(spec, msg):
    from ssr_torch import tracking
    from ssr_torch.errors import InputError

    with pytest.raises(InputError, match=msg) as err:
        tracking.make_slice(_grid_axes((3, 4, 5, 6)), spec)
    assert err.value.field == "tracking.slice"


def test_plot_map_draws_the_slice_titled_with_its_coordinates(tmp_path, monkeypatch):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.axes

    from ssr_torch import tracking
    from ssr_torch.spec import make_regions

    seen = {}
    orig_imshow, orig_title = matplotlib.axes.Axes.imshow, matplotlib.axes.Axes.set_title
    monkeypatch.setattr(matplotlib.axes.Axes, "imshow",
                        lambda self, X, **kw: seen.setdefault("image", (X, kw)) and
                        orig_imshow(self, X, **kw))
    monkeypatch.setattr(matplotlib.axes.Axes, "set_title",
                        lambda self, t, **kw: seen.setdefault("title", t) and
                        orig_title(self, t, **kw))
    cells = (4, 5, 6)
    axes = _grid_axes(cells)
    v = np.random.default_rng(1).random(cells)
    # a region that the slice x2 = 1.5 meets (drawn) and one it misses (not drawn)
    regions = make_regions({"hit": {"lo": [0, 0, 0], "hi": [2, 2, 2]},
                            "miss": {"lo": [0, 3, 0], "hi": [2, 5, 2]}}, 3)
    tracking.plot_map(tmp_path / "m.png", axes, v, regions, "S",
                      slice_spec={"axes": [0, 2], "at": [1.4]})
    X, kw = seen["image"]
    np.testing.assert_array_equal(X, v[:, 1, :].T)  # imshow gets [rows = x3, cols = x1]
    assert kw["extent"] == [0.0, 4.0, 0.0, 6.0]
    assert seen["title"] == "S  (x2 = 1.5)"
    assert (tmp_path / "m.png").stat().st_size > 1000
    names = [n for n, _, _ in tracking._region_boxes(
        regions, tracking.make_slice(axes, {"axes": [0, 2], "at": [1.4]}))]
    assert names == ["hit"]


def test_recording_holds_the_full_tensor_with_named_dimensions(tmp_path):
    from rerun.chunk import RrdReader

    from ssr_torch import tracking
    from ssr_torch.grid import Grid
    from ssr_torch.spec import make_regions

    g = Grid([0.0, 0.0, 0.0, 0.0], [3.0, 4.0, 5.0, 6.0], (3, 4, 5, 6))
    sat = np.random.default_rng(2).random(g.cells)
    value = np.stack([sat, 1 - sat])
    regions = make_regions({"a": {"lo": [0, 0, 0, 0], "hi": [1, 2, 3, 4]}}, 4)
    tracking.write_recording(tmp_path / "r.rrd", sat, value, [0.5, 0.1], grid=g,
                             regions=regions, slice_spec={"axes": [1, 3], "at": [0.5, 2.5]})
    chunks = {str(c.entity_path): c for c in RrdReader(str(tmp_path / "r.rrd")).stream()}
    for entity, names, data in [("/satisfaction/raw", ["x1", "x2", "x3", "x4"], sat),
                                ("/value/raw", ["q", "x1", "x2", "x3", "x4"], value)]:
        t = chunks[entity].to_record_batch().column("Tensor:data").to_pylist()[0][0]
        assert list(t["shape"]) == list(data.shape) and list(t["names"]) == names
        buf = next(iter(t["buffer"].values())) if isinstance(t["buffer"], dict) else t["buffer"]
        np.testing.assert_array_equal(np.asarray(buf, dtype=np.float64).reshape(data.shape), data)
    # the image is the slice x1 = 0.5, x3 = 2.5 through axes (x2, x4): width n_x2, height n_x4
    fmt = chunks["/satisfaction"].to_record_batch().column("Image:format").to_pylist()[0][0]
    assert (fmt["width"], fmt["height"]) == (4, 6)
    np.testing.assert_array_equal(tracking.to_image(sat, sl=tracking.make_slice(
        [g.axis(d) for d in range(4)], {"axes": [1, 3], "at": [0.5, 2.5]})),
        tracking.to_image(sat[0, :, 2, :]))
    assert "/satisfaction/regions" in chunks  # region "a" contains x1 = 0.5, x3 = 2.5


def test_validation_plot_of_a_check_with_nothing_to_check(tmp_path):
    """A zero map gives a report with only a note (no horizon, no α): the figure still draws
    (it raised KeyError: 'horizon', failing the run after the synthesis)."""
    from ssr_torch import tracking

    report = {"checks": 0, "violations": 0, "worst_margin": None, "per_theta": [],
              "note": "no cell has a positive bound", "passed": True}
    tracking.plot_validation(tmp_path / "v.png", [], report)
    assert (tmp_path / "v.png").stat().st_size > 1000


def test_plots_return_their_figure_and_leave_the_backend_alone(tmp_path):
    import matplotlib
    from matplotlib.figure import Figure

    from ssr_torch import tracking

    before = matplotlib.get_backend()
    ax = [np.linspace(-1, 1, 5), np.linspace(-1, 1, 4)]
    long = " & ".join(f"F[<={k}] p{k}" for k in range(12))
    fig = tracking.plot_map(tmp_path / "m.png", ax, np.full((5, 4), 0.5), {}, long)
    assert isinstance(fig, Figure) and (tmp_path / "m.png").stat().st_size > 1000
    assert "\n" in fig.axes[0].get_title()  # the long formula is wrapped
    rows = [{"theta": 0, "bound": np.array([0.5]), "estimate": np.array([0.6]),
             "upper": np.array([0.7])}]
    fig = tracking.plot_validation(tmp_path / "v.png", rows, {
        "checks": 1, "violations": 0, "alpha": 0.01, "horizon": 5,
        "per_theta": [{"theta": [0.09, -0.09]}]})
    assert "θ = (0.09, -0.09)" in [t.get_text() for t in fig.axes[0].get_legend().get_texts()]
    assert matplotlib.get_backend() == before


@pytest.mark.slow
def test_ctrl_c_in_a_multirun_keeps_the_jobs_done(tmp_path):
    """Issue 26 item 3: SIGINT during a sweep's second job stops it at its next check (the
    value iteration), ends the sweep without a traceback, leaves no empty hydra file and
    writes summary.csv for the jobs done; exit 130."""
    import signal
    import time

    sweep = tmp_path / "sweep"
    proc = subprocess.Popen(
        [sys.executable, str(ROOT / "experiments" / "synthesize.py"), "-m",
         f"hydra.sweep.dir={sweep}", "grid.cells=[40,40]", "abstraction.eps2=2.0",
         "solver.tol=0", "solver.max_iter=50,100000000,50",  # job 1 runs until stopped
         "tracking.enabled=false", "solver.limits=false"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.time() + 300
        log = sweep / "1" / "app.log"
        while time.time() < deadline and not (log.exists() and "δ1 =" in log.read_text()):
            time.sleep(0.2)  # the second job's value iteration has started
        time.sleep(1.0)
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=300)
    finally:
        proc.kill()  # job 1 would iterate for ever
    assert proc.returncode == 130, err
    assert "Traceback" not in err
    rows = list(csv.DictReader(open(sweep / "summary.csv")))
    assert [(r["job"], r["status"]) for r in rows] == [("0", "ok"), ("1", "interrupted")]
    assert not (sweep / "2").exists()
    for f in sweep.rglob(".hydra/*.yaml"):
        assert f.stat().st_size > 0, f
