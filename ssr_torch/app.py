"""The ``ssr-synth`` hydra app (also ``python experiments/synthesize.py``).

With no arguments it runs the paper's linear case study. Results go to the hydra run directory:
``result.json``, ``arrays.npz``, ``satisfaction.png`` and ``run.rrd`` (see README.md).
"""

from __future__ import annotations

import importlib
import logging
import sys
import time
from pathlib import Path

import hydra
import numpy as np
import torch
from hydra.core.hydra_config import HydraConfig
from hydra.types import RunMode
from omegaconf import DictConfig, OmegaConf

from . import __version__
from .config import CONF_DIR, register_configs
from .errors import EXIT_INPUT, EXIT_INTERRUPTED, EXIT_REFUTED, InputError
from .grid import Grid
from .pipeline import SolverOptions, build_abstraction, synthesize
from .refinement import Controller
from .results import staged_outputs, write_json
from .validate import apply_validation, validate
from .spec import make_regions, parse
from .diagnostics import label_warnings, limits, zero_map_warning
from .models import get_model
from .systems import GaussianNoise, LinearParametricSystem, NonlinearParametricSystem, ParameterSet
from . import tracking

__all__ = ["main", "run", "system_from_config", "abstraction_from_config", "compose_config"]

log = logging.getLogger("ssr_torch")


def _plain(node):
    return OmegaConf.to_container(node, resolve=True) if OmegaConf.is_config(node) else node


def _theta_set(s, radius=None) -> ParameterSet:
    """Θ from the config: a radius around θ0 (``system.theta_radius`` or a sweep entry), the
    vertices, the halfspaces or the box, in this order of precedence."""
    radius = s.theta_radius if radius is None else radius
    if radius is not None:
        if s.theta0 is None:
            raise InputError("system.theta0", "is required with system.theta_radius")
        th0 = np.asarray(_plain(s.theta0), dtype=float).reshape(-1)
        rad = np.broadcast_to(np.asarray(_plain(radius), dtype=float), th0.shape)
        if np.any(rad < 0) or not np.all(np.isfinite(rad)):
            raise InputError("system.theta_radius", f"must be finite and ≥ 0, got {_plain(radius)}")
        return ParameterSet.box(th0 - rad, th0 + rad)
    if s.theta_vertices is not None:
        return ParameterSet.from_vertices(_plain(s.theta_vertices))
    if s.theta_H is not None:
        return ParameterSet.from_halfspaces(_plain(s.theta_H), _plain(s.theta_b))
    if s.theta_lo is not None and s.theta_hi is not None:
        return ParameterSet.box(_plain(s.theta_lo), _plain(s.theta_hi))
    raise InputError("system.theta_lo", "Θ is required: give theta_lo/theta_hi, "
                     "theta_vertices or theta_H/theta_b")


def system_from_config(cfg):
    """Build the model of ``system=...`` from its config node, validating every field.

    ``system.name: linear`` gives a :class:`LinearParametricSystem` (A, B, E, C); any other name
    a :class:`NonlinearParametricSystem` whose f is the registered model ``system.model``
    (default: the name), after importing ``system.module`` if given.
    """
    s = cfg.system
    required = ["noise_cov", "theta0", "input_lo", "input_hi"]
    if s.name == "linear":
        required = ["A", "B"] + required
    for key in required:
        if s[key] is None:
            raise InputError(f"system.{key}", "is required")
    noise = GaussianNoise(_plain(s.noise_cov))
    theta = _theta_set(s)
    if s.name == "linear":
        return LinearParametricSystem(
            A=_plain(s.A), B=_plain(s.B), E=_plain(s.E), C=_plain(s.C), noise=noise,
            theta_set=theta, theta0=_plain(s.theta0), input_lo=_plain(s.input_lo),
            input_hi=_plain(s.input_hi))
    if s.module:
        try:
            importlib.import_module(s.module)
        except ImportError as err:
            raise InputError("system.module", f"cannot import {s.module!r}: {err}") from None
    spec = get_model(s.model or s.name)
    return NonlinearParametricSystem(
        f=spec.fn, state_dim=spec.state_dim, input_dim=spec.input_dim, noise=noise,
        theta_set=theta, theta0=_plain(s.theta0), input_lo=_plain(s.input_lo),
        input_hi=_plain(s.input_hi), C=_plain(s.C), params=_plain(s.params) or {}, name=spec.name)


def compose_config(overrides=()) -> DictConfig:
    """The app's composed config for a list of overrides (for scripts and notebooks)."""
    from hydra import compose, initialize_config_dir

    with initialize_config_dir(config_dir=CONF_DIR, version_base="1.3"):
        return compose("config", overrides=list(overrides))


def abstraction_from_config(cfg):
    """(system, abstraction, regions) of a composed config: everything before the iteration.

    With ``sweep.theta_radii`` the abstraction carries one uncertainty set per radius (boxes
    around θ0), solved together by the batched value iteration.
    """
    system = system_from_config(cfg)
    radii = _plain(cfg.sweep.theta_radii)
    theta_sets = None if not radii else [_theta_set(cfg.system, r) for r in radii]
    grid = Grid(_plain(cfg.grid.lo), _plain(cfg.grid.hi), _plain(cfg.grid.cells))
    regions = make_regions(_plain(cfg.spec.regions) or {}, system.output_dim)
    solver = SolverOptions(**_plain(cfg.solver))
    abstraction = build_abstraction(system, grid, cfg.spec.formula, regions,
                                    _plain(cfg.grid.inputs_per_axis), cfg.abstraction.eps2, solver,
                                    theta_sets=theta_sets,
                                    delta1_mode=cfg.abstraction.delta1_mode,
                                    per_input_bounds=cfg.abstraction.per_input_bounds,
                                    interface=cfg.abstraction.interface,
                                    feedback=_plain(cfg.abstraction.feedback),
                                    K=_plain(cfg.abstraction.K),
                                    relation_D=_plain(cfg.abstraction.relation_D),
                                    lqr_weight=cfg.abstraction.lqr_weight,
                                    design=cfg.abstraction.design)
    return system, abstraction, regions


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
    points = _plain(cfg.tracking.points) or []
    at = []
    for p in points:
        cell = int(grid.locate(torch.as_tensor([p], dtype=torch.float64))[0])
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
    }
    arrays = dict(satisfaction=sat, value=value, policy=policy, delta=delta, delta1=d1, delta2=d2)
    return summary, arrays


def run(cfg: DictConfig, run_dir: Path) -> dict:
    """Run one synthesis from a composed config and write its results into ``run_dir``."""
    t0 = time.perf_counter()
    system, abstraction, regions = abstraction_from_config(cfg)
    grid = abstraction.grid
    solver = SolverOptions(**_plain(cfg.solver))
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

    radii = _plain(cfg.sweep.theta_radii) or []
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
                              f"δ ≤ {float(delta.max()):.4f}{note}")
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


register_configs()


@hydra.main(version_base="1.3", config_path=CONF_DIR, config_name="config")
def _hydra_main(cfg: DictConfig) -> None:
    hc = HydraConfig.get()
    run_dir = Path(hc.runtime.output_dir)
    multirun = hc.mode == RunMode.MULTIRUN
    try:
        summary = run(cfg, run_dir)
    except InputError as err:
        print(f"ssr-synth: error: {err}", file=sys.stderr)
        if multirun:  # keep the other jobs going; the summary reports it
            write_json(run_dir / "error.json", {"error": str(err), "field": err.field})
            return
        sys.exit(EXIT_INPUT)
    except KeyboardInterrupt:  # before or after the value iteration: nothing was written
        print("ssr-synth: interrupted before the value iteration finished its setup; "
              "no results written", file=sys.stderr)
        sys.exit(EXIT_INTERRUPTED)
    print(f"ssr-synth: results in {run_dir}", file=sys.stderr)
    if multirun:  # the sweep summary reports refuted and interrupted jobs
        return
    if summary.get("interrupted"):
        sys.exit(EXIT_INTERRUPTED)
    if not summary.get("validation", {}).get("passed", True):
        print(f"ssr-synth: the Monte Carlo check refuted the certificate "
              f"({summary['validation']['violations']} violations); certified: false",
              file=sys.stderr)
        sys.exit(EXIT_REFUTED)


def main() -> None:
    """Console entry point ``ssr-synth``."""
    _hydra_main()
