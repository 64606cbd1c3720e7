"""One synthesis job from a composed configuration: the library call behind ``ssr-synth``.

:func:`run` builds the abstraction, runs the value iteration, the optional Monte Carlo check and
the diagnostics, and writes every result file atomically into a directory (README: "Results in
the run directory"). It is what a notebook calls with ``compose_config(overrides)``.
"""

from __future__ import annotations

import logging
import time
from pathlib import Path

import numpy as np
import torch
from omegaconf import DictConfig

from . import __version__, tracking
from .builders import abstraction_from_config, plain
from .diagnostics import label_warnings, limits, zero_map_warning
from .errors import InputError
from .pipeline import SolverOptions, synthesize
from .refinement import Controller
from .results import staged_outputs, write_json
from .spec import parse
from .validate import apply_validation, validate

__all__ = ["run", "SWEEP_KEYS"]

log = logging.getLogger("ssr_torch")

#: the per-Θ fields of a sweep listed in the top-level result.json
SWEEP_KEYS = ("delta1", "delta_max", "eps", "satisfaction_max", "satisfaction_mean",
              "satisfaction_at")


def _batch_summary(cfg, abstraction, sol, solver, b: int):
    """(result.json fields, arrays.npz arrays) of batch entry b (one uncertainty set)."""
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
    points = plain(cfg.tracking.points) or []
    at = []
    for p in points:
        z = np.asarray([p], dtype=float)
        if abstraction.to_grid is not None and z.shape[1] == grid.dim:  # full Σ: z = T x
            z = z @ abstraction.to_grid.T
        cell = int(grid.locate(torch.as_tensor(z, dtype=torch.float64))[0])
        if cell < 0 or len(p) != grid.dim:
            raise InputError("tracking.points", f"{p} is not a point of the grid domain")
        at.append({"x": list(map(float, p)), "value": float(sat.reshape(-1)[cell])})
    summary = {
        "version": __version__,
        "system": cfg.system.name,
        "formula": cfg.spec.formula,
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
        "memory": sol.memory.as_dict(),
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
        "satisfaction_at": at,
        "lost_mass_max": abstraction.kernel.lost_mass_max,
        "rounding_margin": abstraction.kernel.rounding_margin,
        "backend": solver.backend,
        "dtype": solver.dtype,
        "device": solver.device,
        "threads": torch.get_num_threads(),
    }
    arrays = dict(satisfaction=sat, value=value, policy=policy, delta=delta, delta1=d1, delta2=d2)
    return summary, arrays


def run(cfg: DictConfig, run_dir: Path) -> dict:
    """Run one synthesis from a composed config and write its results into ``run_dir``.

    Args:
        cfg: a composed configuration (:func:`ssr_torch.config.compose_config`).
        run_dir: where the result files go (README: Results in the run directory); written
            atomically, nothing is left there when the run fails.
    Returns:
        the contents of ``result.json``.
    Raises:
        InputError: any input that cannot be used, naming its field.
    """
    t0 = time.perf_counter()
    if cfg.solver.threads is not None:
        torch.set_num_threads(int(cfg.solver.threads))
    system, abstraction, regions = abstraction_from_config(cfg)
    grid = abstraction.grid
    solver = SolverOptions(**plain(cfg.solver))
    log.info("δ1 = %.6g, ε2 = %.6g (ρ = %.4g), δ2 = %.3g; %d cells, %d inputs, %d DFA states",
             float(abstraction.delta1[0]), abstraction.stage2.eps2, abstraction.stage2.rho,
             abstraction.stage2.delta2, grid.n_cells, len(abstraction.inputs),
             abstraction.dfa.n_states)
    for msg in label_warnings(parse(cfg.spec.formula), abstraction.label_status,
                              abstraction.dfa.aps, regions, abstraction.eps):
        log.warning(msg)
    result = synthesize(abstraction, solver)
    sol = result.solution
    seconds = dict(result.seconds)
    zero = zero_map_warning(float(sol.satisfaction[0].max()), abstraction)
    if zero:
        log.warning(zero)

    radii = plain(cfg.sweep.theta_radii) or []
    per_set = [_batch_summary(cfg, abstraction, sol, solver, b)
               for b in range(len(abstraction.theta_sets))]
    # one result per Θ of a sweep (copies: the top-level summary gets more fields below)
    batch = [(dict(s_, theta_radius=r), arr) for r, (s_, arr) in zip(radii, per_set)]
    summary, arrays = per_set[0]  # the top level (and the controller) is the first set's
    if batch:
        summary["sweep"] = [{k: s_[k] for k in ("theta_radius",) + SWEEP_KEYS} for s_, _ in batch]
    sat, value, delta, d1, d2 = (arrays[k] for k in ("satisfaction", "value", "delta", "delta1",
                                                      "delta2"))
    controller = Controller.from_abstraction(abstraction, sol, cfg.spec.formula, regions)
    traj = rows = None
    if cfg.validate.enabled:
        t = time.perf_counter()
        report, rows, traj = validate(cfg.validate, system, abstraction, controller)
        apply_validation(summary, report)
        seconds["validation"] = time.perf_counter() - t
    if cfg.solver.limits and not sol.interrupted:
        t = time.perf_counter()
        summary["limits"] = limits(abstraction, solver, abstraction.dfa.aps, regions)
        seconds["limits"] = time.perf_counter() - t
        log.info("why the bound is low (limits, not certificates): mean %.4f certified, "
                 "%.4f with δ = 0, %.4f with ε = 0", summary["satisfaction_mean"],
                 summary["limits"]["mean_delta0"], summary["limits"]["mean_eps0"])
    certified, method = summary["certified"], summary["delta1_method"]
    with staged_outputs(run_dir) as stage:
        t = time.perf_counter()
        controller.save(stage / "controller.npz")
        axes = {f"axis{d}": grid.axis(d) for d in range(grid.dim)}
        np.savez_compressed(stage / "arrays.npz", inputs=abstraction.inputs, **arrays, **axes)
        for b, (s_b, arr_b) in enumerate(batch):  # one result per Θ of the sweep
            sub = stage / f"theta_{b:02d}"
            sub.mkdir()
            np.savez_compressed(sub / "arrays.npz", inputs=abstraction.inputs, **arr_b, **axes)
            write_json(sub / "result.json", s_b)
        if cfg.tracking.enabled:
            ax = list(axes.values())
            note = "" if certified else "  (NOT certified)"
            tracking.plot_map(stage / cfg.tracking.figure, ax, sat, regions,
                              f"{cfg.spec.formula}:  ε = {abstraction.eps:.3f}, "
                              f"max δ = {float(delta.max()):.4f}{note}")
            if abstraction.bounds is not None:
                tracking.plot_map(stage / "delta1.png", ax, d1, regions, f"δ1 ({method}){note}",
                                  label="δ1", vmax=None, cmap="magma")
                tracking.plot_map(stage / "delta2.png", ax, d2, regions,
                                  f"δ2 at ε2 = {abstraction.stage2.eps2:g}", label="δ2",
                                  vmax=None, cmap="magma")
            if rows is not None:
                tracking.plot_validation(stage / "validation.png", rows, summary["validation"])
            if traj is not None:
                tracking.plot_trajectories(stage / "trajectories.png", ax, sat, regions, traj)
            tracking.write_recording(stage / cfg.tracking.rrd, sat, value, sol.residuals,
                                     maps={"delta/delta1": d1, "delta/delta2": d2},
                                     trajectories=traj, grid=grid, regions=regions,
                                     spawn=cfg.tracking.spawn)
        seconds["outputs"] = time.perf_counter() - t
        seconds["total"] = time.perf_counter() - t0
        summary["seconds"] = seconds
        write_json(stage / "result.json", summary)
    if sol.interrupted:
        log.warning("interrupted after %d sweeps: the stored iterate is still a sound lower bound "
                    "(converged: false)", sol.iterations)
    log.info("S max %.4f mean %.4f after %d sweeps (residual %.2e, converged %s) in %.2f s",
             summary["satisfaction_max"], summary["satisfaction_mean"], sol.iterations,
             sol.residual, sol.converged, seconds["total"])
    return summary
