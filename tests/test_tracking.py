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
    [], ["system=linear"], ["system=vanderpol"], ["solver=default", "solver.backend=conv"],
    ["tracking=default", "tracking.enabled=false"], ["validate=default", "validate.enabled=true"],
    ["sweep.theta_radii=[0,0.05]"], ["system.theta_radius=0.03"],
])
def test_every_config_group_composes(overrides):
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


def test_paper_figures_script_quick(tmp_path):
    proc = subprocess.run([sys.executable, str(ROOT / "experiments" / "paper_figures.py"),
                           "--quick", "--out", str(tmp_path)], capture_output=True, text=True,
                          timeout=600)
    assert proc.returncode == 0, proc.stderr
    for fig in ["fig1_linear_satisfaction.png", "fig2_vanderpol_delta1.png",
                "fig2_vanderpol_delta2.png", "fig3_vanderpol_satisfaction.png"]:
        assert (tmp_path / fig).stat().st_size > 5000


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
