"""Hydra multirun support: the end-of-sweep summary (``summary.csv``, ``summary.png``,
``summary.rrd``) collected from every job's ``result.json``.

``conf/config.yaml`` registers :class:`SummaryCallback`; it runs after every multirun, e.g.

    ssr-synth -m system.theta_radius=0.0,0.03,0.06,0.09 grid.cells=[100,100],[150,150]

A job that failed on bad input leaves ``error.json`` (field, reason) instead of a result; the
summary lists it as failed, keeps the other jobs, and the command exits 1. A job whose Monte
Carlo check refuted its certificate is listed as ``refuted`` (exit 3 when no job failed), an
interrupted one as ``interrupted`` (exit 130).
"""

from __future__ import annotations

import csv
import json
import logging
import sys
from pathlib import Path
from typing import Any, List, Sequence

import yaml
from hydra.experimental.callback import Callback

from ..errors import EXIT_INTERRUPTED, EXIT_REFUTED
from .results import interrupted_by_signal

__all__ = ["SummaryCallback", "collect", "write_summary", "summarise"]

log = logging.getLogger("ssr_torch")

COLUMNS = ["job", "overrides", "status", "theta_radius", "theta_confidence", "grid_cells",
           "x0", "satisfaction_at_x0",
           "satisfaction_max", "satisfaction_mean", "delta_max", "eps", "converged", "iterations",
           "seconds", "error"]


def _point_text(x: Sequence[float]) -> str:
    """A point as summary.csv and summary.png write it, e.g. ``(6, -6)``."""
    return "(" + ", ".join(f"{float(v):g}" for v in x) + ")"


def _job_rows(job: Path) -> List[dict]:
    """The summary rows of one job directory: one, or one per Θ of a batched sweep."""
    hydra_dir = job / ".hydra"
    overrides = yaml.safe_load((hydra_dir / "overrides.yaml").read_text()) or []
    cfg = yaml.safe_load((hydra_dir / "config.yaml").read_text()) or {}
    system = cfg.get("system") or {}
    confidence = system.get("theta_confidence") if system.get("theta_data") else None
    base = {"job": job.name, "overrides": " ".join(overrides),
            "theta_radius": system.get("theta_radius"),
            "theta_confidence": None if isinstance(confidence, list) else confidence}
    res_path, err_path = job / "result.json", job / "error.json"
    if not res_path.exists():
        err = json.loads(err_path.read_text()) if err_path.exists() else {"error": "no result"}
        return [dict(base, status="failed", error=err.get("error"))]
    res = json.loads(res_path.read_text())
    entries = [({}, res)]
    if res.get("sweep"):  # a batched Θ sweep inside the job: one row per uncertainty set
        entries = [({k: s[k] for k in ("theta_radius", "theta_confidence") if k in s},
                    dict(res, **s)) for s in res["sweep"]]
    status = "ok"
    if not (res.get("validation") or {}).get("passed", True):
        status = "refuted"
    elif interrupted_by_signal(res):
        status = "interrupted"
    rows = []
    for level, r in entries:
        at = r.get("satisfaction_at") or []
        rows.append(dict(base, **level, status=status,
                         grid_cells="x".join(map(str, r["grid_cells"])),
                         x0=_point_text(at[0]["x"]) if at else None,
                         satisfaction_at_x0=at[0]["value"] if at else None,
                         satisfaction_max=r["satisfaction_max"],
                         satisfaction_mean=r["satisfaction_mean"], delta_max=r["delta_max"],
                         eps=r["eps"], converged=r["converged"], iterations=r["iterations"],
                         seconds=r["seconds"]["total"], error=None))
    return rows


def collect(sweep_dir: Path) -> List[dict]:
    """One row per job (per uncertainty set for batched jobs), in job order."""
    jobs = sorted((p for p in Path(sweep_dir).iterdir() if (p / ".hydra").is_dir()),
                  key=lambda p: (len(p.name), p.name))
    return [row for job in jobs for row in _job_rows(job)]


def write_summary(sweep_dir: Path, rows: List[dict]) -> None:
    sweep_dir = Path(sweep_dir)
    with open(sweep_dir / "summary.csv", "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=COLUMNS)
        w.writeheader()
        for r in rows:
            w.writerow({k: r.get(k) for k in COLUMNS})
    ok = [r for r in rows if r["status"] != "failed"]
    _plot(sweep_dir / "summary.png", ok)
    _record(sweep_dir / "summary.rrd", ok)


def _level_key(rows) -> str:
    """The swept Θ level: box radii, unless only learned-Θ confidences are given."""
    has = lambda k: any(r.get(k) is not None for r in rows)  # noqa: E731
    return "theta_confidence" if has("theta_confidence") and not has("theta_radius") \
        else "theta_radius"


def _series(rows):
    key, by_grid = _level_key(rows), {}
    for r in rows:
        x = r.get(key) if r.get(key) is not None else float("nan")
        by_grid.setdefault(r["grid_cells"], []).append((x, r))
    return {g: sorted(v, key=lambda t: t[0]) for g, v in by_grid.items()}


#: the quantities of the first panel: row key → (legend name, line style)
_BOUNDS = {"satisfaction_at_x0": ("at x0", "-o"), "satisfaction_max": ("max", ":^"),
           "satisfaction_mean": ("mean", "--s")}


def _plot(path: Path, rows: List[dict]) -> "matplotlib.figure.Figure":
    """summary.png: the satisfaction bound (at x0, max, mean), δ (max) and ε against the swept
    Θ level, one series per grid; returns the matplotlib Figure.

    A series has the same colour in every panel (C0, C1, … in grid order); the line style names
    the quantity. The first panel's title names x0 (the first ``tracking.points`` entry) when
    every job has the same one; otherwise each x0 gets its own line, named in the legend.
    """
    from matplotlib.figure import Figure

    fig = Figure(figsize=(14, 4))
    axes = fig.subplots(1, 3)
    points = sorted({r["x0"] for r in rows if r.get("x0") is not None})
    markers = "ovDPX*<>"
    for k, (grid, pts) in enumerate(_series(rows).items()):
        colour = f"C{k % 10}"
        x = [p[0] for p in pts]
        for key, (name, style) in _BOUNDS.items():
            if key == "satisfaction_at_x0":
                for m, x0 in enumerate(points):  # one line per x0 (one x0: named in the title)
                    sel = [p for p in pts if p[1].get("x0") == x0 and p[1].get(key) is not None]
                    if sel:
                        label = f"{name} {grid}" if len(points) == 1 else f"at x0 = {x0} {grid}"
                        axes[0].plot([p[0] for p in sel], [p[1][key] for p in sel],
                                     style[:-1] + markers[m % len(markers)], color=colour,
                                     label=label)
                continue
            y = [p[1][key] for p in pts]
            if all(v is not None for v in y):
                axes[0].plot(x, y, style, color=colour, label=f"{name} {grid}")
        axes[1].plot(x, [p[1]["delta_max"] for p in pts], "-o", color=colour, label=grid)
        axes[2].plot(x, [p[1]["eps"] for p in pts], "-o", color=colour, label=grid)
    bound = "satisfaction bound"
    if len(points) == 1:
        bound += f" (at x0 = {points[0]}, max, mean)"
    elif points:
        bound += " (at each x0 of the legend, max, mean)"
    for ax, title in zip(axes, [bound, "δ (max)", "ε"]):
        ax.set_xlabel({"theta_radius": "Θ radius", "theta_confidence": "Θ confidence 1 − α"}
                      [_level_key(rows)])
        ax.set_title(title)
        if ax.get_lines():
            ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    return fig


def _record(path: Path, rows: List[dict]) -> None:
    import rerun as rr

    rec = rr.RecordingStream("ssr_torch_sweep")
    rec.save(str(path))
    for grid, pts in _series(rows).items():
        for i, (radius, r) in enumerate(pts):
            rec.set_time("theta_radius_index", sequence=i)
            for key in ("satisfaction_mean", "satisfaction_max", "delta_max", "eps"):
                rec.log(f"sweep/{grid}/{key}", rr.Scalars(float(r[key])))
            if r["satisfaction_at_x0"] is not None:
                rec.log(f"sweep/{grid}/satisfaction_at_x0", rr.Scalars(float(r["satisfaction_at_x0"])))
    rec.flush()
    rec.disconnect()


class SummaryCallback(Callback):
    """Writes the sweep summary at the end of a multirun; exits non-zero if a job failed."""

    def on_multirun_end(self, config: Any, **kwargs: Any) -> None:
        summarise(Path(config.hydra.sweep.dir))


def summarise(sweep_dir: Path, stopped: bool = False) -> None:
    """Write the summary of every job finished in ``sweep_dir`` and exit non-zero if a job
    failed (1), was refuted (3) or interrupted (130); ``stopped``: the sweep was stopped by a
    signal before its last job (exit 130 unless a job failed)."""
    if not sweep_dir.exists():
        return
    rows = collect(sweep_dir)
    write_summary(sweep_dir, rows)
    bad = {s: [r for r in rows if r["status"] == s] for s in ("failed", "refuted",
                                                               "interrupted")}
    log.info("sweep summary: %d rows, %s → %s", len(rows),
             ", ".join(f"{len(v)} {k}" for k, v in bad.items()), sweep_dir / "summary.csv")
    for status, these in bad.items():
        if these:
            print(f"ssr-synth: {len(these)} of {len(rows)} sweep jobs {status} "
                  f"(see {sweep_dir / 'summary.csv'})", file=sys.stderr)
    if stopped:
        print(f"ssr-synth: sweep interrupted after {len(rows)} rows; the summary lists the "
              "jobs finished", file=sys.stderr)
    if bad["failed"]:
        sys.exit(1)
    if bad["refuted"] and not stopped:
        sys.exit(EXIT_REFUTED)
    if bad["interrupted"] or stopped:
        sys.exit(EXIT_INTERRUPTED)
