"""Configs, multirun sweeps with their summary, and rerun recordings read back."""

import csv
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from hydra import compose, initialize_config_dir

from ssr_torch.app.config import CONF_DIR, register_configs

ROOT = Path(__file__).resolve().parents[2]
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
    assert cfg.hydra.callbacks.summary._target_ == "ssr_torch.app.sweep.SummaryCallback"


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
    from ssr_torch.app.sweep import collect, write_summary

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
         "grid.cells=[60,60]", "tracking.enabled=false", "run.limits=false"],
        capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr
    threads = [json.loads((sweep / j / "result.json").read_text())["threads"] for j in "01"]
    assert threads == [max(1, (os.cpu_count() or 1) // 2)] * 2


# --- n-D figures: 2-D slices through chosen axes (issue 12 item 2) ---------------------------

def _grid_axes(cells, lo=0.0):
    """Cell centres lo + k + 0.5 per axis (unit cells)."""
    return [lo + np.arange(n) + 0.5 for n in cells]


def test_slice_picks_the_requested_cells_and_names_them():
    from ssr_torch.app import tracking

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
    from ssr_torch.app import tracking
    from ssr_torch.errors import InputError

    with pytest.raises(InputError, match=msg) as err:
        tracking.make_slice(_grid_axes((3, 4, 5, 6)), spec)
    assert err.value.field == "tracking.slice"


def test_plot_map_draws_the_slice_titled_with_its_coordinates(tmp_path, monkeypatch):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.axes

    from ssr_torch.app import tracking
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

    from ssr_torch.app import tracking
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
    from ssr_torch.app import tracking

    report = {"checks": 0, "violations": 0, "worst_margin": None, "per_theta": [],
              "note": "no cell has a positive bound", "passed": True}
    tracking.plot_validation(tmp_path / "v.png", [], report)
    assert (tmp_path / "v.png").stat().st_size > 1000


def test_plots_return_their_figure_and_leave_the_backend_alone(tmp_path):
    import matplotlib
    from matplotlib.figure import Figure

    from ssr_torch.app import tracking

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
@pytest.mark.parametrize("mode", ["-m", "hydra.mode=MULTIRUN"])
def test_ctrl_c_in_a_multirun_keeps_the_jobs_done(tmp_path, mode):
    """Issue 26 item 3: SIGINT during a sweep's second job stops it at its next check (the
    value iteration), ends the sweep without a traceback, leaves no empty hydra file and
    writes summary.csv for the jobs done; exit 130. A sweep asked for by
    ``hydra.mode=MULTIRUN`` as by ``-m`` (it ended in a KeyboardInterrupt traceback)."""
    import signal
    import time

    sweep = tmp_path / "sweep"
    proc = subprocess.Popen(
        [sys.executable, str(ROOT / "experiments" / "synthesize.py"), mode,
         f"hydra.sweep.dir={sweep}", "grid.cells=[40,40]", "abstraction.eps2=2.0",
         "solver.tol=0", "solver.max_iter=50,100000000,50",  # job 1 runs until stopped
         "tracking.enabled=false", "run.limits=false"],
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


# --- figures a user meets in the first hour ----------------------------------------------------

def test_diagnostic_map_colour_bar_spans_the_values(tmp_path):
    """delta2.png (vmax=None): the colour bar runs from the map's min to its max (it started
    at 0, so δ2 in 0.115–0.129 looked flat); a constant map gets a small range around its
    value and says it is constant; the 1-D plot likewise."""
    from ssr_torch.app import tracking

    ax = [np.linspace(-1, 1, 6), np.linspace(-1, 1, 5)]
    v = np.linspace(0.115, 0.129, 30).reshape(6, 5)
    fig = tracking.plot_map(tmp_path / "d.png", ax, v, {}, "δ2", label="delta2", vmax=None,
                            cmap="magma")
    im = fig.axes[0].images[0]
    assert im.get_clim() == pytest.approx((0.115, 0.129))
    assert (im.colorbar.vmin, im.colorbar.vmax) == pytest.approx((0.115, 0.129))
    assert "constant" not in fig.axes[0].get_title()
    fig = tracking.plot_map(tmp_path / "c.png", ax, np.full((6, 5), 0.12), {}, "δ2",
                            vmax=None)
    lo, hi = fig.axes[0].images[0].get_clim()
    assert lo < 0.12 < hi and hi - lo < 0.05
    assert "constant map: 0.12" in fig.axes[0].get_title()
    # a bound keeps [0, vmax]; a 1-D diagnostic map gets its range on the y axis
    fig = tracking.plot_map(tmp_path / "s.png", ax, v, {}, "S")
    assert fig.axes[0].images[0].get_clim() == (0.0, 1.0)
    fig = tracking.plot_map(tmp_path / "one.png", ax[:1], v[:, 0], {}, "δ2", vmax=None)
    assert fig.axes[0].get_ylim() == pytest.approx((v[:, 0].min(), v[:, 0].max()))
    assert tracking.colour_range(np.zeros(3), None) == (0.0, 1e-3, 0.0)


def test_recording_draws_diagnostic_maps_over_their_range(tmp_path):
    """run.rrd's δ images, like delta2.png, span min..max (the darkest pixel is the minimum,
    the brightest the maximum); a yes/no map keeps [0, 1]."""
    import matplotlib
    from rerun.chunk import RrdReader

    from ssr_torch.app import tracking
    from ssr_torch.grid import Grid

    g = Grid([0.0, 0.0], [6.0, 5.0], (6, 5))
    d2 = np.linspace(0.115, 0.129, 30).reshape(6, 5)
    yes = (np.arange(30).reshape(6, 5) % 2).astype(float)
    tracking.write_recording(tmp_path / "r.rrd", d2, d2[None], [0.1], grid=g,
                             maps={"delta/delta2": d2, "maps/use_imdp": yes})
    chunks = {str(c.entity_path): c for c in RrdReader(str(tmp_path / "r.rrd")).stream()}
    for entity, values, lo, hi in [("/delta/delta2", d2, 0.115, 0.129),
                                   ("/maps/use_imdp", yes, 0.0, 1.0)]:
        buf = chunks[entity].to_record_batch().column("Image:buffer").to_pylist()[0][0]
        img = np.asarray(buf, dtype=np.uint8).reshape(5, 6, 3)
        np.testing.assert_array_equal(img, tracking.to_image(values, "magma", hi, vmin=lo))
    ends = (np.array(matplotlib.colormaps["magma"]([0.0, 1.0]))[:, :3] * 255).astype(np.uint8)
    img = tracking.to_image(d2, "magma", 0.129, vmin=0.115)
    np.testing.assert_array_equal(img[-1, 0], ends[0])  # d2[0, 0], the minimum, bottom left
    np.testing.assert_array_equal(img[0, -1], ends[1])  # d2[5, 4], the maximum, top right


def test_yes_no_map_is_drawn_in_two_colours_named_by_the_bar(tmp_path):
    """use_imdp.png: two discrete colours, the colour bar's ticks SSR / IMDP (not a
    continuous 0–1 bar)."""
    from ssr_torch.app import tracking

    ax = [np.linspace(-1, 1, 6), np.linspace(-1, 1, 5)]
    use = (np.arange(30).reshape(6, 5) % 3 == 0).astype(float)
    fig = tracking.plot_map(tmp_path / "u.png", ax, use, {}, "which", label="higher bound",
                            categories=("SSR", "IMDP"))
    im = fig.axes[0].images[0]
    assert im.cmap.N == 2
    colours = {tuple(c) for c in im.to_rgba(use.T).reshape(-1, 4)}
    assert len(colours) == 2
    assert tuple(im.to_rgba(np.array([[0.0]]))[0, 0]) != tuple(im.to_rgba(np.array([[1.0]]))[0, 0])
    bar = im.colorbar
    assert list(bar.get_ticks()) == [0, 1]
    assert [t.get_text() for t in bar.ax.get_yticklabels()] == ["SSR", "IMDP"]
    fig = tracking.plot_map(tmp_path / "u1.png", ax[:1], use[:, 0], {}, "which",
                            categories=("SSR", "IMDP"))
    assert [t.get_text() for t in fig.axes[0].get_yticklabels()] == ["SSR", "IMDP"]


def test_trajectory_figure_names_theta_and_horizon(tmp_path):
    """trajectories.png says at which θ and for how many steps H the loops ran."""
    import torch

    from ssr_torch.app import tracking
    from ssr_torch.refinement import Trajectories

    ax = [np.linspace(-1, 1, 6), np.linspace(-1, 1, 5)]
    H, T = 7, 3
    x = torch.zeros(H + 1, T, 2, dtype=torch.float64)
    traj = Trajectories(x, torch.zeros(H, T, 1), torch.zeros(H + 1, T, dtype=torch.long),
                        torch.tensor([2, -1, 5]))
    fig = tracking.plot_trajectories(tmp_path / "t.png", ax, np.zeros((6, 5)), {}, traj,
                                     theta=[0.09, -0.09], horizon=H)
    title = fig.axes[0].get_title()
    assert "θ = (0.09, -0.09)" in title and f"H = {H}" in title
    # without them: H from the loops, no θ claimed
    fig = tracking.plot_trajectories(tmp_path / "t.png", ax, np.zeros((6, 5)), {}, traj)
    assert f"H = {H}" in fig.axes[0].get_title() and "θ" not in fig.axes[0].get_title()


def test_region_names_sit_inside_their_boxes_and_the_axes(tmp_path):
    """Each region's name lies inside its box (a few pixels from its edges, on a white
    background) and inside the axes, also for a box that reaches past the axes; it used to
    sit on the box's top-left corner, on the edges, and outside the axes for such a box."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.transforms import Bbox

    from ssr_torch.app import tracking
    from ssr_torch.spec import make_regions

    ax = [np.linspace(-0.9, 0.9, 10), np.linspace(-0.9, 0.9, 10)]  # the axes span [-1, 1]²
    regions = make_regions({"goal": {"lo": [0.0, -0.8], "hi": [0.9, 0.0]},
                            "wide": {"lo": [-5.0, 0.2], "hi": [-0.2, 5.0]},
                            "away": {"lo": [3.0, 3.0], "hi": [4.0, 4.0]}}, 2)
    fig = tracking.plot_map(tmp_path / "m.png", ax, np.zeros((10, 10)), regions, "S")
    FigureCanvasAgg(fig).draw()
    renderer = fig.canvas.get_renderer()
    axes = fig.axes[0]
    frame = axes.get_window_extent(renderer)
    texts = {t.get_text().strip(): t for t in axes.texts}
    for name in ("goal", "wide"):
        t = texts[name]
        reg = regions[name]
        lo = np.maximum(np.asarray(reg.lo, float), -1.0)
        hi = np.minimum(np.asarray(reg.hi, float), 1.0)
        box = Bbox(axes.transData.transform([lo, hi]))
        patch = t.get_bbox_patch()
        for ext in [t.get_window_extent(renderer)] + (
                [patch.get_window_extent(renderer)] if patch is not None else []):
            for outer in (box, frame):
                assert ext.x0 >= outer.x0 + 1 and ext.y1 <= outer.y1 - 1, (name, ext, outer)
                assert ext.x1 <= outer.x1 and ext.y0 >= outer.y0, (name, ext, outer)
        assert t.get_clip_on() and patch.get_facecolor()[:3] == (1.0, 1.0, 1.0)
    assert set(texts) == {"goal", "wide"}  # a box outside the axes gets no name


def test_maps_over_whitened_coordinates_say_so_and_draw_the_regions_images(tmp_path):
    """A map over z = T x (a full Σ): axes z1, z2, a title line naming T, each box region
    drawn as its image T·B (a parallelogram, not the box itself); with 3 state axes no region
    is drawn (a slice of T·B is not a box of the slice's axes). Without T, boxes and x."""
    from matplotlib.patches import Polygon, Rectangle

    from ssr_torch.app import tracking
    from ssr_torch.spec import make_regions

    T = np.linalg.inv(np.linalg.cholesky(np.array([[0.5, 0.3], [0.3, 0.5]])))
    ax = [np.linspace(-14, 14, 20), np.linspace(-28, 28, 20)]
    regions = make_regions({"p1": {"lo": [4.0, -4.0], "hi": [10.0, 0.0]}}, 2)
    fig = tracking.plot_map(tmp_path / "z.png", ax, np.zeros((20, 20)), regions, "S",
                            to_grid=T)
    a = fig.axes[0]
    assert (a.get_xlabel(), a.get_ylabel()) == ("z1", "z2") and "z = T x" in a.get_title()
    polys = [p for p in a.patches if isinstance(p, Polygon)]
    assert len(polys) == 1 and not [p for p in a.patches if isinstance(p, Rectangle)]
    want = np.array([[4.0, -4.0], [10.0, -4.0], [10.0, 0.0], [4.0, 0.0]]) @ T.T
    assert np.allclose(polys[0].get_xy()[:4], want)
    plain_fig = tracking.plot_map(tmp_path / "x.png", ax, np.zeros((20, 20)), regions, "S")
    b = plain_fig.axes[0]
    assert b.get_xlabel() == "x1" and [p for p in b.patches if isinstance(p, Rectangle)]
    ax3 = ax + [np.linspace(-1, 1, 3)]
    regions3 = make_regions({"p1": {"lo": [4.0, -4.0, -1.0], "hi": [10.0, 0.0, 1.0]}}, 3)
    fig3 = tracking.plot_map(tmp_path / "z3.png", ax3, np.zeros((20, 20, 3)), regions3, "S",
                             to_grid=np.eye(3))
    assert not fig3.axes[0].patches and fig3.axes[0].get_xlabel() == "z1"


def _fake_job(root: Path, num: int, radius: float, cells, x0, value: float) -> None:
    """A finished multirun job directory: .hydra files and a result.json."""
    job = root / str(num)
    (job / ".hydra").mkdir(parents=True)
    (job / ".hydra" / "overrides.yaml").write_text(f"- system.theta_radius={radius}\n")
    (job / ".hydra" / "config.yaml").write_text(f"system: {{theta_radius: {radius}}}\n")
    res = {"satisfaction_max": 0.9, "satisfaction_mean": value / 2, "delta_max": radius,
           "eps": 1.0, "converged": True, "iterations": 10, "grid_cells": list(cells),
           "seconds": {"total": 1}, "satisfaction_at": [{"x": list(x0), "value": value}]}
    (job / "result.json").write_text(json.dumps(res))


def test_sweep_summary_names_x0_and_keeps_each_series_colour(tmp_path):
    """summary.png names the x0 whose bound it plots, and a grid's series has one colour in
    all three panels (the first panel's three lines per grid shifted the colour cycle);
    summary.csv has the x0 column."""
    from ssr_torch.app import sweep

    jobs = [(0.0, (10, 10), 0.8), (0.05, (10, 10), 0.6), (0.0, (20, 20), 0.9),
            (0.05, (20, 20), 0.7)]
    for n, (radius, cells, value) in enumerate(jobs):
        _fake_job(tmp_path, n, radius, cells, (6, -6), value)
    rows = sweep.collect(tmp_path)
    assert [r["x0"] for r in rows] == ["(6, -6)"] * 4
    sweep.write_summary(tmp_path, rows)
    assert [r["x0"] for r in csv.DictReader(open(tmp_path / "summary.csv"))] == ["(6, -6)"] * 4
    fig = sweep._plot(tmp_path / "s.png", rows)
    assert "x0 = (6, -6)" in fig.axes[0].get_title()
    colours = {}
    for panel in fig.axes:
        for line in panel.get_lines():
            grid = line.get_label().split()[-1]
            colours.setdefault(grid, set()).add(line.get_color())
    assert set(colours) == {"10x10", "20x20"}
    assert all(len(c) == 1 for c in colours.values()), colours
    assert colours["10x10"] != colours["20x20"]
    # jobs with different x0: each x0 is named in the legend
    other = tmp_path / "other"
    _fake_job(other, 0, 0.0, (10, 10), (6, -6), 0.8)
    _fake_job(other, 1, 0.05, (10, 10), (0, 0), 0.5)
    fig = sweep._plot(other / "s.png", sweep.collect(other))
    labels = [t.get_text() for t in fig.axes[0].get_legend().get_texts()]
    assert "at x0 = (6, -6) 10x10" in labels and "at x0 = (0, 0) 10x10" in labels


def test_a_job_whose_check_was_interrupted_is_not_ok_in_the_summary(tmp_path):
    """A job whose Monte Carlo check a signal stopped (``validation.interrupted``, the value
    iteration converged) is ``interrupted`` in summary.csv, not ``ok`` (it read as a completed
    check; found by the review of issue 24); the same job without the flag is ``ok``."""
    from ssr_torch.app.sweep import _job_rows

    job = tmp_path / "0"
    (job / ".hydra").mkdir(parents=True)
    (job / ".hydra" / "overrides.yaml").write_text("- grid.cells=[20,20]\n")
    (job / ".hydra" / "config.yaml").write_text("system: {theta_radius: null}\n")
    res = {"grid_cells": [20, 20], "satisfaction_at": [], "satisfaction_max": 0.9,
           "satisfaction_mean": 0.5, "certified": True, "converged": True, "delta_max": 0.0,
           "eps": 0.0, "iterations": 5, "seconds": {"total": 1.0},
           "validation": {"checks": 0, "violations": 0, "passed": True, "interrupted": True,
                          "note": "interrupted before the first check"}}
    (job / "result.json").write_text(json.dumps(res))
    assert [r["status"] for r in _job_rows(job)] == ["interrupted"]
    res["validation"].pop("interrupted")
    (job / "result.json").write_text(json.dumps(res))
    assert [r["status"] for r in _job_rows(job)] == ["ok"]
