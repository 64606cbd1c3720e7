"""One synthesis job from a composed configuration: the library call behind ``ssr-synth``.

:func:`run` builds the abstraction, runs the value iteration, the optional Monte Carlo check and
the diagnostics, and writes every result file atomically into a directory (README: "Results in
the run directory"). It is what a notebook calls with ``compose_config(overrides)``.
"""

from __future__ import annotations

import dataclasses
import logging
import time
from pathlib import Path

import numpy as np
import torch
from omegaconf import DictConfig

from . import __version__, tracking
from .builders import (abstraction_from_config, grid_from_config, imdp_from_config, plain,
                       regions_from_config, uncertainty_from_config)
from .certificates import BestCertificate, ImdpCertificate, SsrCertificate
from .imdp import mean_lattice
from .memory import resident_bytes
from .diagnostics import label_warnings, limits, output_box, zero_map_warning
from .errors import InputError
from .pipeline import SolverOptions, synthesize
from .refinement import BestOfController
from .results import staged_outputs, write_json
from .spec import parse
from .validate import apply_validation, check_validation_thetas, validate

__all__ = ["run", "SWEEP_KEYS"]

log = logging.getLogger("ssr_torch")

#: the per-Θ fields of a sweep listed in the top-level result.json
SWEEP_KEYS = ("delta1", "delta_max", "eps", "satisfaction_max", "satisfaction_mean",
              "satisfaction_at")


def _memory_fields(plan, estimate, peaks) -> dict:
    """result.json's ``memory``: the iteration's plan, the run's estimate (DESIGN §6, the run's
    own arrays) and the measured peak resident bytes per stage: the process's peak so far at
    each stage's end, interpreter and libraries included (``resident_at_start_bytes``, set by
    :func:`run`, is what the process held before; jobs of an in-process multirun inherit the
    peaks of the jobs before them)."""
    out = plan.as_dict() if plan is not None else {}
    out["run_estimate_bytes"] = estimate
    out["peak_resident_bytes"] = max(peaks.values()) if peaks else None
    out["peak_resident_by_stage"] = dict(peaks or {})
    return out


def _batch_summary(cfg, abstraction, sol, solver, b: int, peaks=None):
    """(result.json fields, arrays.npz arrays) of batch entry b (one uncertainty set);
    ``peaks``: the peak resident bytes per stage (:class:`SynthesisResult`)."""
    grid = abstraction.grid
    shape = grid.cells
    sat = sol.satisfaction[b].cpu().double().numpy().reshape(shape)
    value = sol.value[b].cpu().double().numpy().reshape(-1, *shape)
    policy = sol.policy[b].cpu().numpy().reshape(-1, *shape)
    n_in = len(abstraction.inputs)
    delta = np.broadcast_to(abstraction.delta[b].cpu().double().numpy(),
                            (n_in, grid.n_cells)).reshape(-1, *shape)
    if abstraction.bounds is None:  # LTI: constants
        d1 = np.full(shape, float(abstraction.delta1[b]))
        d2 = np.full(shape, abstraction.stage2.delta2)
        certified, method = True, "closed form (Thm 1)"
    else:  # the worst input per cell, for the maps
        cb = abstraction.bounds[b]
        d1 = cb.delta1.amax(0).numpy().reshape(shape)
        d2 = cb.delta2.amax(0).numpy().reshape(shape)
        certified, method = cb.certified, cb.method
    summary = {
        "version": __version__,
        "system": cfg.system.name,
        "formula": cfg.spec.formula,
        "method": "ssr",
        "certified": certified,
        "delta1": float(d1.max()),
        "delta1_mean": float(d1.mean()),
        "delta1_method": method,
        "delta1_certified": certified,
        "delta2_max": float(d2.max()),
        "delta2_mean": float(d2.mean()),
        "delta2_min": float(d2.min()),
        "delta2_certified": certified,
        "delta_max": float(delta.max()),
        "eps": abstraction.eps,
        "eps2": abstraction.stage2.eps2,
        "rho": abstraction.stage2.rho,
        "rounding_radius": abstraction.stage2.r,
        "contraction": abstraction.stage2.contraction,
        "grid_cells": list(shape),
        "n_states": grid.n_cells,
        "n_inputs": n_in,
        "dfa_states": abstraction.dfa.n_states,
        "iterations": sol.iterations,
        "residual": sol.residual,
        "converged": sol.converged,
        "interrupted": sol.interrupted,
        "memory": _memory_fields(sol.memory, abstraction.estimate_bytes, peaks),
        "snap": solver.snap_order,
        "snap_radius": abstraction.stage2.r_s,
        "interface": cfg.abstraction.interface,
        "design": cfg.abstraction.design if cfg.abstraction.interface == "feedback" else None,
        "relation_D": None if abstraction.stage2.D is None else abstraction.stage2.D.tolist(),
        "K": None if abstraction.stage2.K is None else abstraction.stage2.K.tolist(),
        "feedback_max": (None if abstraction.stage2.feedback is None
                         else abstraction.stage2.feedback.tolist()),
        "satisfaction_max": float(sat.max()),
        "satisfaction_mean": float(sat.mean()),
        "lost_mass_max": abstraction.kernel.lost_mass_max,
        "rounding_margin": abstraction.kernel.rounding_margin,
        "backend": solver.backend,
        "dtype": solver.dtype,
        "device": solver.device,
        "threads": torch.get_num_threads(),
    }
    _points(summary, cfg, grid, sat, abstraction.to_grid)
    if abstraction.provenance:
        summary["theta_learned"] = abstraction.provenance[b]
    if abstraction.to_grid is not None:  # a full Σ: the grid and the maps are over z = T x
        summary["grid_coordinates"] = {"z = T x, T": abstraction.to_grid.tolist(),
                                       "lo": abstraction.grid.lo.tolist(),
                                       "hi": abstraction.grid.hi.tolist()}
    arrays = dict(satisfaction=sat, value=value, policy=policy, delta=delta, delta1=d1, delta2=d2)
    return summary, arrays


def run(cfg: DictConfig, run_dir: Path) -> dict:
    """Run one synthesis from a composed config and write its results into ``run_dir``.

    Every certificate is for the Θ it names: the config's Θ, a learned Θ̂
    (``system.theta_data``, one per ``system.theta_confidence``) or one set per
    ``sweep.theta_radii`` entry, the same sets for ``abstraction.method`` ssr, imdp and best
    (:func:`ssr_torch.builders.uncertainty_from_config`); the Monte Carlo check of each draws
    θ from its own set.

    Args:
        cfg: a composed configuration (:func:`ssr_torch.config.compose_config`).
        run_dir: where the result files go (README: Results in the run directory); written
            atomically, nothing is left there when the run fails. A str or a Path.
    Returns:
        the contents of ``result.json``.
    Raises:
        InputError: any input that cannot be used, naming its field.
    """
    t0 = time.perf_counter()
    start_resident = resident_bytes()
    run_dir = Path(run_dir)
    if cfg.solver.threads is not None:
        torch.set_num_threads(int(cfg.solver.threads))
    method = cfg.abstraction.method
    solver = SolverOptions(**plain(cfg.solver))
    if cfg.validate.enabled and int(cfg.validate.horizon) < 1:
        raise InputError("validate.horizon", f"must be a positive integer, got "
                         f"{cfg.validate.horizon}")
    if method in ("imdp", "best"):  # before any solve (best: the SSR one runs first)
        grid = grid_from_config(cfg)
        mean_lattice(grid, plain(cfg.abstraction.imdp_mean_quantum))
    if method == "imdp":
        system, theta_sets, records = uncertainty_from_config(cfg)
        regions = regions_from_config(cfg, system.output_dim)
        sets = list(theta_sets or [system.theta_set])
        if cfg.validate.enabled:  # refuse bad validate.thetas before the long part
            check_validation_thetas(cfg.validate, system, sets)
        per_set, certificates, seconds = [], [], {}
        for b, th in enumerate(sets):
            if len(sets) > 1:
                log.info("interval MDP %d of %d (Θ ⊂ [%s, %s])", b + 1, len(sets),
                         np.asarray(th.lo).tolist(), np.asarray(th.hi).tolist())
            imdp = imdp_from_config(cfg, dataclasses.replace(system, theta_set=th), grid,
                                    regions, solver)
            _add_seconds(seconds, imdp.seconds)
            s_b, arr_b = _imdp_summary(cfg, imdp, imdp.solution)
            if records:
                s_b["theta_learned"] = records[b]
            per_set.append((s_b, arr_b))
            certificates.append(ImdpCertificate(imdp))
            if imdp.solution.interrupted:  # the sets after it are not solved
                if b + 1 < len(sets):
                    log.warning("interrupted: the interval MDPs of the %d Θ after the %d-th are "
                                "not solved", len(sets) - b - 1, b + 1)
                break
        sol = certificates[0].synthesis.solution
        residuals = sol.residuals
        interrupted = any(c.synthesis.solution.interrupted for c in certificates)
        maps, title = {}, f"{cfg.spec.formula}:  interval MDP"
        zero_of = certificates[0].synthesis
    else:
        system, abstraction, regions = abstraction_from_config(cfg)
        records = abstraction.provenance
        grid = abstraction.grid
        most = "" if abstraction.bounds is None else "max "  # nonlinear: maps, their maxima
        log.info("%sδ1 = %.6g, ε2 = %.6g (ρ = %.4g), %sδ2 = %.3g; %d cells, %d inputs, %d DFA "
                 "states", most, float(abstraction.delta1[0]), abstraction.stage2.eps2,
                 abstraction.stage2.rho, most, abstraction.stage2.delta2, grid.n_cells,
                 len(abstraction.inputs), abstraction.dfa.n_states)
        for msg in label_warnings(parse(cfg.spec.formula), abstraction.label_status,
                                  abstraction.dfa.aps, regions, abstraction.eps,
                                  output_box(abstraction.system.C, abstraction.grid)):
            log.warning(msg)
        if cfg.validate.enabled:  # refuse bad validate.thetas before the long part
            check_validation_thetas(cfg.validate, system, abstraction.theta_sets)
        result = synthesize(abstraction, solver)
        sol = result.solution
        residuals, interrupted = sol.residuals, sol.interrupted
        seconds = dict(result.seconds)
        per_set = [_batch_summary(cfg, abstraction, sol, solver, b, result.peaks)
                   for b in range(len(abstraction.theta_sets))]
        certificates = [SsrCertificate(abstraction, sol, b, plant=system)
                        for b in range(len(abstraction.theta_sets))]
        # (values, figure title or None: recorded only); LTI δ are constants: no figure
        figure = abstraction.bounds is not None
        first = per_set[0]
        why = _not_certified(first[0])
        if why:
            log.warning(why)
        maps = {"delta/delta1": (first[1]["delta1"],
                                 f"δ1 ({first[0]['delta1_method']})" if figure else None),
                "delta/delta2": (first[1]["delta2"],
                                 f"δ2 at ε2 = {abstraction.stage2.eps2:g}" if figure else None)}
        title = (f"{cfg.spec.formula}:  ε = {abstraction.eps:.3f}, "
                 f"max δ = {float(first[1]['delta'].max()):.4f}")
        if cfg.solver.limits and not sol.interrupted:
            t = time.perf_counter()
            # capped: without δ the iteration converges far slower than the certificate's
            first[0]["limits"] = limits(abstraction, solver, abstraction.dfa.aps, regions,
                                        max_iter=max(100, 3 * sol.iterations), certified=sol)
            seconds["limits"] = time.perf_counter() - t
            log.info("why the bound is low (limits, not certificates): mean %.4f %s, "
                     "%.4f with δ = 0, %.4f with ε = 0", first[0]["satisfaction_mean"],
                     "certified" if first[0]["certified"] else "(NOT certified)",
                     first[0]["limits"]["mean_delta0"], first[0]["limits"]["mean_eps0"])
        zero_of = abstraction
        if method == "best":  # both certificates, each for its own Θ; per x0 the higher one
            for b, ssr_b in enumerate(certificates):
                imdp = imdp_from_config(cfg, ssr_b.plant, grid, regions, solver)
                _add_seconds(seconds, imdp.seconds, "imdp_")
                s_b, arr_b = per_set[b]
                use_imdp = _best_of(cfg, s_b, arr_b, imdp, grid, abstraction.to_grid)
                certificates[b] = BestCertificate(ssr_b, ImdpCertificate(imdp), use_imdp)
                interrupted = interrupted or imdp.solution.interrupted
            title = f"{cfg.spec.formula}:  best of SSR and IMDP"
            maps["maps/use_imdp"] = (per_set[0][1]["use_imdp"].astype(float),
                                     "IMDP's bound is higher (1)")
            zero_of = None
    key, levels = _sweep_levels(cfg, records)
    # one result per Θ of a sweep (copies: the top-level summary gets more fields below)
    batch = [(dict(s_, **{key: v}), arr) for v, (s_, arr) in zip(levels, per_set)]
    for s_b, _ in per_set:
        s_b.setdefault("memory", {})["resident_at_start_bytes"] = start_resident
    summary, arrays = per_set[0]  # the top level (and the controller) is the first set's
    controllers = [c.controller(cfg.spec.formula, regions) for c in certificates]
    controller = controllers[0]
    zero = zero_map_warning(float(arrays["satisfaction"].max()), zero_of)
    if zero:
        log.warning(zero)
    traj = rows = None

    def sweep_list():
        if batch:
            summary["sweep"] = [dict({k: s_.get(k) for k in (key,) + SWEEP_KEYS},
                                     certified=s_["certified"]) for s_, _ in batch]

    sweep_list()
    if cfg.validate.enabled:  # the certificate is written first: a stopped check keeps it
        _write(run_dir, cfg, summary, arrays, controllers, grid, regions, residuals, title,
               maps, None, None, batch, seconds, t0)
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
    _write(run_dir, cfg, summary, arrays, controllers, grid, regions, residuals, title, maps,
           rows, traj, batch, seconds, t0)
    if interrupted:
        log.warning("interrupted after %d sweeps: the stored iterate is still a sound lower bound "
                    "(converged: false)", sol.iterations)
    both = (f" (SSR mean {summary['satisfaction_ssr_mean']:.4f}, IMDP mean "
            f"{summary['satisfaction_imdp_mean']:.4f} after {summary['imdp_iterations']} sweeps, "
            f"residual {summary['imdp_residual']:.2e})") if method == "best" else ""
    log.info("S max %.4f mean %.4f (%s) after %d sweeps (residual %.2e, converged %s) in "
             "%.2f s%s", summary["satisfaction_max"], summary["satisfaction_mean"],
             "certified" if summary["certified"] else "NOT certified", sol.iterations,
             sol.residual, sol.converged, seconds["total"], both)
    return summary


def _not_certified(summary: dict) -> str:
    """The one warning of an SSR result whose δ are estimates, naming why; "" if certified."""
    if summary["certified"]:
        return ""
    how = summary.get("delta1_method")
    return (f"NOT CERTIFIED: δ1 and δ2 are {how} estimates, not bounds, because the model's f "
            "does not run on intervals (write it with ssr_torch.intervals operations, README "
            "'Your own nonlinear model'); every number of this run is an estimate"
            if how == "sampled" else
            f"NOT CERTIFIED: δ1 is the {how} value at the cell centres "
            "(abstraction.delta1_mode=cell gives the bound); every number of this run is an "
            "estimate")


def _sweep_levels(cfg, records):
    """(result key, values) of a batched sweep: over box radii (``sweep.theta_radii``) or over
    the confidence levels of a learned Θ (``system.theta_confidence=[…]``); none: no values."""
    radii = plain(cfg.sweep.theta_radii) or []
    if radii:
        return "theta_radius", radii
    if records and len(records) > 1:
        return "theta_confidence", [r["confidence"] for r in records]
    return "theta_radius", []


def _add_seconds(total: dict, more: dict, prefix: str = "") -> None:
    """Add one certificate's seconds per stage to the run's (a sweep sums its sets)."""
    for k, v in more.items():
        total[prefix + k] = total.get(prefix + k, 0.0) + v


def _best_of(cfg, summary, arrays, imdp, grid, to_grid) -> np.ndarray:
    """Fold an IMDP certificate into one set's SSR summary and arrays (``method=best``): the
    per-cell maximum of the two maps; returns use_imdp [N] bool."""
    s_imdp = imdp.solution.satisfaction[0].cpu().double().numpy().reshape(grid.cells)
    use_imdp = s_imdp > arrays["satisfaction"]
    arrays.update(satisfaction_ssr=arrays["satisfaction"], satisfaction_imdp=s_imdp,
                  use_imdp=use_imdp, satisfaction=np.maximum(arrays["satisfaction"], s_imdp))
    summary.update(method="best", satisfaction_ssr_mean=summary["satisfaction_mean"],
                   interrupted=summary["interrupted"] or imdp.solution.interrupted,
                   imdp_iterations=imdp.solution.iterations,
                   imdp_residual=imdp.solution.residual, imdp_converged=imdp.solution.converged,
                   **_imdp_fields(imdp),
                   satisfaction_imdp_mean=float(s_imdp.mean()),
                   share_imdp_higher=float(use_imdp.mean()),
                   share_ssr_higher=float((arrays["satisfaction_ssr"] > s_imdp).mean()),
                   satisfaction_max=float(arrays["satisfaction"].max()),
                   satisfaction_mean=float(arrays["satisfaction"].mean()))
    _points(summary, cfg, grid, arrays["satisfaction"], to_grid)
    return use_imdp.reshape(-1)


def _save_controller(controller, folder: Path) -> None:
    """controller.npz (and controller_imdp.npz for the IMDP half of a best-of) in folder."""
    if isinstance(controller, BestOfController):
        controller.first.save(folder / "controller.npz")
        controller.second.save(folder / "controller_imdp.npz")
    else:
        controller.save(folder / "controller.npz")


def _write(run_dir, cfg, summary, arrays, controllers, grid, regions, residuals, title, maps,
           rows, traj, batch, seconds, t0) -> None:
    """Every result file, atomically (README: Results in the run directory)."""
    controller = controllers[0]
    inputs = controller.first.inputs if isinstance(controller, BestOfController) \
        else controller.inputs
    with staged_outputs(run_dir) as stage:
        t = time.perf_counter()
        _save_controller(controller, stage)
        axes = {f"axis{d}": grid.axis(d) for d in range(grid.dim)}
        np.savez_compressed(stage / "arrays.npz", inputs=inputs.numpy(), **arrays, **axes)
        for b, (s_b, arr_b) in enumerate(batch):  # one result per Θ of the sweep
            sub = stage / f"theta_{b:02d}"
            sub.mkdir()
            np.savez_compressed(sub / "arrays.npz", inputs=inputs.numpy(), **arr_b, **axes)
            _save_controller(controllers[b], sub)
            write_json(sub / "result.json", s_b)
        if cfg.tracking.enabled:
            ax = list(axes.values())
            sat = arrays["satisfaction"]
            sl = plain(cfg.tracking.slice)
            first = _level_text(batch[0][0]) if batch else ""  # the top level is the first Θ's
            _write_maps(stage, cfg, ax, summary, arrays, regions, title + first, maps, sl,
                        own=False)
            for b, (s_b, arr_b) in enumerate(batch):  # and each Θ's maps in its own folder
                _write_maps(stage / f"theta_{b:02d}", cfg, ax, s_b, arr_b, regions,
                            _set_title(title, s_b) + _level_text(s_b), maps, sl, own=True)
            if rows is not None:
                tracking.plot_validation(stage / "validation.png", rows, summary["validation"])
            if traj is not None:
                theta, horizon = _trajectory_setting(summary)
                tracking.plot_trajectories(stage / "trajectories.png", ax, sat, regions, traj,
                                           slice_spec=sl, theta=theta, horizon=horizon)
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
                maps: dict, sl, own: bool) -> None:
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
    """
    note = "" if summary["certified"] else "  (NOT certified)"
    tracking.plot_map(folder / cfg.tracking.figure, ax, arrays["satisfaction"], regions,
                      title + note, slice_spec=sl)
    for path, (values, label) in maps.items():  # rerun entity path → PNG name
        name = path.rpartition("/")[2]
        if label is None or (own and name not in arrays):
            continue
        values = np.asarray(arrays[name] if own else values, dtype=float)
        if name in _CATEGORICAL:
            text, classes = _CATEGORICAL[name]
            tracking.plot_map(folder / f"{name}.png", ax, values, regions, text + note,
                              label="higher bound", categories=classes, slice_spec=sl)
        else:
            tracking.plot_map(folder / f"{name}.png", ax, values, regions, label + note,
                              label=name, vmax=None, cmap="magma", slice_spec=sl)


def _set_title(title: str, summary: dict) -> str:
    """The satisfaction map's title for one Θ of a sweep: the run's ``title`` (the first Θ's)
    with this Θ's own max δ for SSR (ε is the same for every Θ); IMDP and best titles name no
    per-Θ number."""
    if summary.get("method") != "ssr":
        return title
    return (f"{summary['formula']}:  ε = {summary['eps']:.3f}, "
            f"max δ = {summary['delta_max']:.4f}")


def _level_text(summary: dict) -> str:
    """A title line naming the Θ of one set of a sweep, e.g. ``(Θ radius 0.03)``; "" if none."""
    if summary.get("theta_radius") is not None:
        return f"\n(Θ radius {summary['theta_radius']:g})"
    if summary.get("theta_confidence") is not None:
        return f"\n(learned Θ, confidence {summary['theta_confidence']:g})"
    return ""


def _trajectory_setting(summary: dict) -> tuple:
    """(θ, H) of the closed loops drawn in trajectories.png: the check
    (:func:`ssr_torch.validate.validate`) simulates them at the first θ it checks
    (``validation.per_theta[0]``) for ``validation.horizon`` steps; None where not recorded."""
    report = summary.get("validation") or {}
    per_theta = report.get("per_theta") or []
    return (per_theta[0]["theta"] if per_theta else None), report.get("horizon")


def _imdp_fields(imdp) -> dict:
    """result.json fields of the IMDP certificate's own knobs (``imdp`` and ``best`` runs)."""
    return {"imdp_method": imdp.method, "imdp_levels": imdp.solution.levels,
            "imdp_mean_quantum": list(imdp.kernel.mean_quantum)}


def _imdp_summary(cfg, imdp, sol):
    """(result.json fields, arrays.npz arrays) of an IMDP run."""
    grid = imdp.grid
    sat = imdp.satisfaction_map
    summary = {"version": __version__, "system": cfg.system.name, "formula": cfg.spec.formula,
               "method": "imdp", **_imdp_fields(imdp), "certified": True,
               "delta_max": 0.0, "eps": 0.0, "grid_cells": list(grid.cells),
               "n_states": grid.n_cells, "n_inputs": len(imdp.inputs),
               "dfa_states": imdp.dfa.n_states, "iterations": sol.iterations,
               "residual": sol.residual, "converged": sol.converged,
               "interrupted": sol.interrupted,
               "rounding_margin": imdp.kernel.margin(imdp.method),
               "memory": _memory_fields(None, imdp.estimate_bytes, imdp.peaks),
               "satisfaction_max": float(sat.max()), "satisfaction_mean": float(sat.mean()),
               "dtype": cfg.solver.dtype, "device": cfg.solver.device,
               "threads": torch.get_num_threads()}
    _points(summary, cfg, grid, sat, None)
    shape = grid.cells
    arrays = dict(satisfaction=sat,
                  value=sol.value[0].cpu().double().numpy().reshape(-1, *shape),
                  policy=sol.policy[0].cpu().numpy().reshape(-1, *shape))
    return summary, arrays


def _points(summary, cfg, grid, sat, to_grid) -> None:
    """``satisfaction_at``: the bound at each ``tracking.points`` (given in x)."""
    at = []
    for p in plain(cfg.tracking.points) or []:
        z = np.asarray([p], dtype=float)
        if to_grid is not None and z.shape[1] == grid.dim:  # full Σ: z = T x
            z = z @ to_grid.T
        cell = int(grid.locate(torch.as_tensor(z, dtype=torch.float64))[0]) \
            if z.shape[1] == grid.dim else -1
        if cell < 0:
            raise InputError("tracking.points", f"{p} is not a point of the grid domain")
        at.append({"x": list(map(float, p)), "value": float(sat.reshape(-1)[cell])})
    summary["satisfaction_at"] = at
