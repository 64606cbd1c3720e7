"""One synthesis job from a composed configuration: the library call behind ``ssr-synth``.

:func:`run` builds the abstraction, runs the value iteration, the optional Monte Carlo check and
the diagnostics, and writes every result file atomically into a directory (docs/results.md: "Results in
the run directory"). It is what a notebook calls with ``compose_config(overrides)``.
"""

from __future__ import annotations

import logging
import time
from pathlib import Path

import numpy as np
import torch
from omegaconf import DictConfig

from . import tracking
from .builders import certificate_from_config, grid_from_config, plain, problem_from_config
from .config import RunConfig
from ..methods import synthesize
from ..memory import resident_bytes
from ..coordinates import locate_rounded
from ..errors import InputError
from .results import staged_outputs, write_json
from .validate import apply_validation, check_counts, check_validation_thetas, validate

__all__ = ["run", "SWEEP_KEYS"]

log = logging.getLogger("ssr_torch")

#: the per-Θ fields of a sweep listed in the top-level result.json
SWEEP_KEYS = ("delta1", "delta_max", "eps", "satisfaction_max", "satisfaction_mean",
              "satisfaction_at")


def run(cfg: DictConfig, run_dir: Path) -> dict:
    """Run one synthesis from a composed config and write its results into ``run_dir``.

    Every certificate is for the Θ it names: the config's Θ, a learned Θ̂
    (``system.theta_data``, one per ``system.theta_confidence``) or one set per
    ``sweep.theta_radii`` entry, the same sets for ``certificate=ssr``, ``imdp`` and ``best``
    (:func:`ssr_torch.app.builders.uncertainty_from_config`); the Monte Carlo check of each draws
    θ from its own set.

    Args:
        cfg: a composed configuration (:func:`ssr_torch.app.config.compose_config`).
        run_dir: where the result files go (docs/results.md); written
            atomically, nothing is left there when the run fails. A str or a Path.
    Returns:
        the contents of ``result.json``.
    Raises:
        InputError: any input that cannot be used, naming its field.
    """
    t0 = time.perf_counter()
    start_resident = resident_bytes()
    run_dir = Path(run_dir)
    how = RunConfig(**plain(cfg.run))  # run.threads, run.limits: the app's, not the library's
    if how.threads is not None:
        torch.set_num_threads(int(how.threads))
    certificate = certificate_from_config(cfg)
    if cfg.validate.enabled:
        check_counts(cfg.validate)  # before any solve
    certificate.check(grid_from_config(cfg))  # before any solve (best: the SSR one runs first)
    problem = problem_from_config(cfg)
    if cfg.validate.enabled:  # refuse bad validate.thetas before the long part
        check_validation_thetas(cfg.validate, problem.system, problem.sets)
    _check_points(cfg, problem, certificate)  # before the long part, where it can be decided
    synthesis = synthesize(problem, certificate)
    certificates = list(synthesis)
    seconds = dict(synthesis.seconds)
    first = certificates[0]
    sol = first.solution
    residuals = sol.residuals
    per_set = []
    for c in certificates:
        s_b, arr_b = c.summary(), c.arrays()
        if not np.isfinite(arr_b["satisfaction"]).all():  # never written as a certificate
            raise InputError("system", "the certified map holds NaN or infinite values: a "
                             "numerical failure, most likely magnitudes at the ends of the "
                             "float range in the model, its noise or Θ; nothing is written")
        _points(s_b, cfg, c.grid, arr_b["satisfaction"], c.to_grid, problem.reduction)
        # the box the finite inputs span (grid.input_lo/hi, else the system's U)
        s_b["input_box"] = {"lo": [float(v) for v in problem.system.input_lo],
                            "hi": [float(v) for v in problem.system.input_hi]}
        per_set.append((s_b, arr_b))
    for msg in first.warnings():
        log.warning(msg)
    if how.limits and not sol.interrupted:
        t = time.perf_counter()
        # capped: without δ the iteration converges far slower than the certificate's
        lim = first.limits(max(100, 3 * sol.iterations))
        if lim is not None:
            per_set[0][0]["limits"] = lim
            seconds["limits"] = time.perf_counter() - t
    maps, grid, regions = first.maps(), first.grid, problem.regions
    titles = [c.title() for c in certificates]  # a sweep's SSR sets: each its own δ
    key, levels = _sweep_levels(cfg, problem.provenance)
    # one result per Θ of a sweep (copies: the top-level summary gets more fields below)
    batch = [(dict(s_, **{key: v}), arr) for v, (s_, arr) in zip(levels, per_set)]
    for s_b, _ in per_set:
        s_b.setdefault("memory", {})["resident_at_start_bytes"] = start_resident
    summary, arrays = per_set[0]  # the top level (and the controller) is the first set's
    if len(per_set) > 1:  # why each set's iteration stopped early (a later one may have)
        summary["sweep_stopped_by"] = [s_.get("stopped_by") for s_, _ in per_set]
    controllers = [c.controller() for c in certificates]
    controller = controllers[0]
    traj = rows = None

    def sweep_list():
        if batch:
            summary["sweep"] = [dict({k: s_.get(k) for k in (key,) + SWEEP_KEYS},
                                     certified=s_["certified"]) for s_, _ in batch]

    sweep_list()
    if cfg.validate.enabled:  # the certificate is written first: a stopped check keeps it
        _write(run_dir, cfg, summary, arrays, controllers, grid, regions, residuals, titles,
               maps, None, None, batch, seconds, t0, first.to_grid)
        t = time.perf_counter()
        report, rows, traj = validate(cfg.validate, certificates[0], controller)
        apply_validation(summary, report)
        for b, (s_b, _) in enumerate(batch):  # every further set against its own Θ
            if b and report.get("interrupted"):
                break
            if b:
                report = validate(cfg.validate, certificates[b], controllers[b])[0]
            apply_validation(s_b, report)
        if report.get("interrupted") and not summary["validation"].get("interrupted"):
            # a later set's check was stopped (those after it were not run)
            summary["validation"]["sweep_interrupted"] = True
        seconds["validation"] = time.perf_counter() - t
        sweep_list()
    _write(run_dir, cfg, summary, arrays, controllers, grid, regions, residuals, titles, maps,
           rows, traj, batch, seconds, t0, first.to_grid)
    for b, (s_b, _) in enumerate(per_set):
        if s_b["interrupted"]:
            log.warning("%sstopped (%s) after %d sweeps: the stored iterate is still a sound "
                        "lower bound (converged: false)",
                        f"Θ {b + 1} of {len(per_set)}: " if len(per_set) > 1 else "",
                        s_b.get("stopped_by") or "interrupted", s_b["iterations"])
    both = first.headline()
    log.info("S max %.4f mean %.4f (%s) after %d sweeps (residual %.2e, converged %s) in "
             "%.2f s%s", summary["satisfaction_max"], summary["satisfaction_mean"],
             "certified" if summary["certified"] else "NOT certified", sol.iterations,
             sol.residual, sol.converged, seconds["total"], both and f" ({both})")
    return summary


def _sweep_levels(cfg, records):
    """(result key, values) of a batched sweep: over box radii (``sweep.theta_radii``) or over
    the confidence levels of a learned Θ (``system.theta_confidence=[…]``); none: no values."""
    radii = plain(cfg.sweep.theta_radii) or []
    if radii:
        return "theta_radius", radii
    if records and len(records) > 1:
        return "theta_confidence", [r["confidence"] for r in records]
    return "theta_radius", []


def _write(run_dir, cfg, summary, arrays, controllers, grid, regions, residuals, titles, maps,
           rows, traj, batch, seconds, t0, to_grid=None) -> None:
    """Every result file, atomically (docs/results.md); ``titles``: the
    satisfaction map's title per certificate (the top level's is the first); ``to_grid``:
    the certificate's T where its grid is over z = T x (the figures say so)."""
    inputs = controllers[0].inputs
    with staged_outputs(run_dir) as stage:
        t = time.perf_counter()
        controllers[0].save_run(stage)
        axes = {f"axis{d}": grid.axis(d) for d in range(grid.dim)}
        np.savez_compressed(stage / "arrays.npz", inputs=inputs.numpy(), **arrays, **axes)
        for b, (s_b, arr_b) in enumerate(batch):  # one result per Θ of the sweep
            sub = stage / f"theta_{b:02d}"
            sub.mkdir()
            np.savez_compressed(sub / "arrays.npz", inputs=inputs.numpy(), **arr_b, **axes)
            controllers[b].save_run(sub)
            write_json(sub / "result.json", s_b)
        if cfg.tracking.enabled:
            ax = list(axes.values())
            sat = arrays["satisfaction"]
            sl = plain(cfg.tracking.slice)
            first = _level_text(batch[0][0]) if batch else ""  # the top level is the first Θ's
            _write_maps(stage, cfg, ax, summary, arrays, regions, titles[0] + first, maps, sl,
                        own=False, to_grid=to_grid)
            for b, (s_b, arr_b) in enumerate(batch):  # and each Θ's maps in its own folder
                _write_maps(stage / f"theta_{b:02d}", cfg, ax, s_b, arr_b, regions,
                            titles[b] + _level_text(s_b), maps, sl, own=True, to_grid=to_grid)
            if rows is not None:
                tracking.plot_validation(stage / "validation.png", rows, summary["validation"])
            if traj is not None:
                theta, horizon = _trajectory_setting(summary)
                tracking.plot_trajectories(stage / "trajectories.png", ax, sat, regions, traj,
                                           slice_spec=sl, theta=theta, horizon=horizon,
                                           to_grid=to_grid)
            tracking.write_recording(stage / cfg.tracking.rrd, sat, arrays["value"], residuals,
                                     maps={k: v for k, (v, _) in maps.items()},
                                     trajectories=traj, grid=grid, regions=regions,
                                     spawn=cfg.tracking.spawn, slice_spec=sl)
        seconds["outputs"] = time.perf_counter() - t
        seconds["total"] = time.perf_counter() - t0
        summary["seconds"] = seconds
        write_json(stage / "result.json", summary)


#: yes/no maps drawn with one colour per class: PNG name → (title, class names of 0, 1)
_CATEGORICAL = {"use_imdp": ("which certificate gives the higher bound (ties: SSR)",
                             ("SSR", "IMDP"))}


def _write_maps(folder: Path, cfg, ax: list, summary: dict, arrays: dict, regions, title: str,
                maps: dict, sl, own: bool, to_grid=None) -> None:
    """The map figures of one result into ``folder``: the satisfaction map
    (``tracking.figure``) and a PNG per diagnostic map of ``maps`` that has a figure title
    (δ1, δ2 over their own range; ``use_imdp`` in two colours, SSR / IMDP).

    Args:
        folder: the run directory's stage, or a ``theta_NN/`` folder in it.
        cfg: the run's config (``tracking.figure``).
        ax: the grid's cell centres per axis.
        summary: the result of this folder (``certified``).
        arrays: its arrays (``satisfaction``; with ``own``, the diagnostic maps by PNG name).
        regions: the regions outlined.
        title: the satisfaction map's title.
        maps: rerun entity path → (values, figure title or None: recorded only), of the first Θ.
        sl: ``tracking.slice``.
        own: draw each diagnostic map from ``arrays`` (a Θ of a sweep: its own δ), skipping
            one it lacks; otherwise from ``maps``.
        to_grid: T where the maps are over z = T x (:func:`ssr_torch.app.tracking.plot_map`).
    """
    note = "" if summary["certified"] else "  (NOT certified)"
    tracking.plot_map(folder / cfg.tracking.figure, ax, arrays["satisfaction"], regions,
                      title + note, slice_spec=sl, to_grid=to_grid)
    for path, (values, label) in maps.items():  # rerun entity path → PNG name
        name = path.rpartition("/")[2]
        if label is None or (own and name not in arrays):
            continue
        values = np.asarray(arrays[name] if own else values, dtype=float)
        if name in _CATEGORICAL:
            text, classes = _CATEGORICAL[name]
            tracking.plot_map(folder / f"{name}.png", ax, values, regions, text + note,
                              label="higher bound", categories=classes, slice_spec=sl,
                              to_grid=to_grid)
        else:
            tracking.plot_map(folder / f"{name}.png", ax, values, regions, label + note,
                              label=name, vmax=None, cmap="magma", slice_spec=sl,
                              to_grid=to_grid)


def _level_text(summary: dict) -> str:
    """A title line naming the Θ of one set of a sweep, e.g. ``(Θ radius 0.03)``; "" if none."""
    if summary.get("theta_radius") is not None:
        return f"\n(Θ radius {summary['theta_radius']:g})"
    if summary.get("theta_confidence") is not None:
        return f"\n(learned Θ, confidence {summary['theta_confidence']:g})"
    return ""


def _trajectory_setting(summary: dict) -> tuple:
    """(θ, H) of the closed loops drawn in trajectories.png: the check
    (:func:`ssr_torch.app.validate.validate`) simulates them at the first θ it checks
    (``validation.per_theta[0]``) for ``validation.horizon`` steps; None where not recorded."""
    report = summary.get("validation") or {}
    per_theta = report.get("per_theta") or []
    return (per_theta[0]["theta"] if per_theta else None), report.get("horizon")


def _check_points(cfg, problem, certificate) -> None:
    """Refuse a ``tracking.points`` entry outside the grid before anything is solved, where the
    certificate's grid is the problem's own (no reduced-order relation, no whitened grid of a
    full Σ: :func:`_points` decides those after the solve, on the certificate's grid)."""
    whitened = certificate.method in ("ssr", "imdp", "best") and \
        not getattr(problem.system.noise, "is_diagonal", True)
    if problem.reduction is not None or whitened:
        return
    grid = problem.grid
    for p in plain(cfg.tracking.points) or []:
        z = torch.as_tensor(np.asarray([p], dtype=float), dtype=torch.float64)
        if z.ndim != 2 or z.shape[1] != grid.dim or int(grid.locate(z)[0]) < 0:
            raise _off_grid(p)


def _off_grid(p, where: str = "") -> InputError:
    """The error for a ``tracking.points`` entry ``p`` outside the grid's domain."""
    return InputError("tracking.points", f"{p} is not a point of the grid domain{where}")


def _points(summary, cfg, grid, sat, to_grid, reduction=None) -> None:
    """``satisfaction_at``: the bound at each ``tracking.points`` (given in x; with a
    reduced-order relation, plant states: the bound of the reduced state related to each,
    DESIGN §13)."""
    at = []
    for p in plain(cfg.tracking.points) or []:
        z = np.asarray([p], dtype=float)
        if reduction is not None:
            z = reduction.related_point(p)[None]
        z = torch.as_tensor(z, dtype=torch.float64)
        if z.shape[1] != grid.dim:
            cell = -1
        elif to_grid is not None:  # full Σ: z = T x, rounded and located as the controller does
            x = z
            z = z @ torch.as_tensor(np.asarray(to_grid), dtype=torch.float64).T
            cell = int(locate_rounded(grid, z, x, to_grid)[0])
        else:
            cell = int(grid.locate(z)[0])
        if cell < 0:
            where = "" if reduction is None else f" (its reduced state {z[0].tolist()} is " \
                "outside the reduced grid)"
            raise _off_grid(p, where)
        at.append({"x": list(map(float, p)), "value": float(sat.reshape(-1)[cell])})
    summary["satisfaction_at"] = at

