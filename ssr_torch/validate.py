"""The Monte Carlo check of a run's certificate: ``validate.enabled=true`` or ``ssr-validate RUN_DIR``.

For the vertices of Θ, ``validate.random_thetas`` random interior θ and any ``validate.thetas``,
closed loops of the refined controller with M(θ) start in cells with a positive bound; the
empirical P(accept within H steps) is checked against the H-step bound V_H (DESIGN §7,
:func:`ssr_torch.refinement.monte_carlo_check`).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import sys
from pathlib import Path

import numpy as np
import torch

from .errors import EXIT_INPUT, EXIT_REFUTED, InputError
from .imdp import ImdpSynthesis, imdp_value_iteration
from .refinement import BestOfController, Controller, monte_carlo_check, sample_thetas, simulate
from .synthesis import robust_value_iteration

__all__ = ["validation_thetas", "validate", "apply_validation", "main"]

log = logging.getLogger("ssr_torch")


def validation_thetas(vcfg, system):
    """θ to test: vertices of Θ and random interior points (an ellipsoid: its axes' ends and
    random points of its boundary), extra ones; and whether each is in Θ."""
    ts = system.theta_set
    if ts.kind == "ellipsoid":  # no vertices: the 2k ends of its axes, then boundary points
        thetas = list(sample_thetas(ts, 2 * ts.dim + int(vcfg.random_thetas), vcfg.seed))
    else:
        thetas = list(ts.vertices) + list(sample_thetas(ts, int(vcfg.random_thetas), vcfg.seed))
    extra = [] if vcfg.thetas is None else [np.asarray(t, dtype=float) for t in vcfg.thetas]
    for t in extra:
        if t.shape != (ts.dim,):
            raise InputError("validate.thetas", f"each θ needs {ts.dim} entries, got {t.tolist()}")
        if not ts.contains(t) and not vcfg.allow_outside:
            raise InputError("validate.thetas", f"{t.tolist()} is outside Θ: the certificate does "
                             "not cover it (set validate.allow_outside=true to simulate anyway)")
    thetas += extra
    inside = [True] * (len(thetas) - len(extra)) + [bool(ts.contains(t)) for t in extra]
    return np.array(thetas, dtype=float).reshape(len(thetas), ts.dim), inside


def horizon_bound(certificate, controller, H: int) -> np.ndarray:
    """[N] the H-step robust value of the controller's own stationary policy (not of the H-step
    optimal, time-varying one): what the closed loop is guaranteed within H steps.

    Args:
        certificate: an SSR :class:`~ssr_torch.pipeline.Abstraction`, an
            :class:`~ssr_torch.imdp.ImdpSynthesis`, or both as a pair (``abstraction.method=best``).
        controller: its controller (a :class:`~ssr_torch.refinement.BestOfController` for a pair).
        H: the horizon.
    """
    if isinstance(controller, BestOfController):
        first = horizon_bound(certificate[0], controller.first, H)
        second = horizon_bound(certificate[1], controller.second, H)
        return np.where(controller.use_second.numpy(), second, first)
    dfa, policy = certificate.dfa, controller.policy[None]
    if isinstance(certificate, ImdpSynthesis):
        # the certificate's own backup (and the levels its iteration ended with)
        levels = certificate.levels
        sol = imdp_value_iteration(certificate.kernel, certificate.successors, dfa.accepting,
                                   initial=dfa.initial, sink=dfa.sink, tol=0.0, max_iter=H,
                                   progress=False, policy=policy, method=certificate.method,
                                   levels=levels)
    else:
        sol = robust_value_iteration(certificate.kernel, certificate.successors,
                                     torch.tensor(dfa.accepting), certificate.delta[:1],
                                     initial=dfa.initial, sink=dfa.sink, tol=0.0, max_iter=H,
                                     progress=False, policy=policy)
    return sol.satisfaction[0].cpu().double().numpy()


def validate(vcfg, system, abstraction, controller: Controller):
    """Run the check; returns (report for result.json, rows for the plot, sample trajectories).

    Args:
        vcfg: the ``validate`` config node.
        system: the plant M(θ).
        abstraction: the certificate (see :func:`horizon_bound`).
        controller: its controller.
    """
    H = int(vcfg.horizon)
    if H < 1:
        raise InputError("validate.horizon", f"must be a positive integer, got {vcfg.horizon}")
    thetas, inside = validation_thetas(vcfg, system)
    bound_H = horizon_bound(abstraction, controller, H)
    report = monte_carlo_check(system, controller, bound_H, thetas, horizon=H,
                               cells=int(vcfg.cells), trajectories=int(vcfg.trajectories),
                               alpha=float(vcfg.alpha), seed=int(vcfg.seed), inside=inside)
    rows = report.pop("_rows", [])
    report["passed"] = report["violations"] == 0
    # a few loops from the vertex θ of the first check, to draw
    traj = None
    if report["checks"] and vcfg.plot_trajectories:
        grid = controller.grid
        cells = np.array(report["cells"])[: int(vcfg.plot_trajectories)]
        x0 = controller.plant_state(grid.centres()[torch.as_tensor(cells)])
        traj = simulate(system, controller, x0, torch.as_tensor(thetas[0]), H, seed=vcfg.seed)
        if controller.to_grid is not None:  # drawn over the grid's coordinates
            traj = dataclasses.replace(traj, x=controller.grid_state(
                traj.x.reshape(-1, grid.dim)).reshape(traj.x.shape))
    log.info("validation: %d checks, %d violations, worst margin %s (upper confidence bound − "
             "certified bound; < 0 refutes) (H = %d, %d θ)",
             report["checks"], report["violations"], report["worst_margin"], H, len(thetas))
    if not report["passed"]:
        log.warning("the Monte Carlo check REFUTES the certificate: %d of %d checks violated "
                    "(confidence 1 − %g); the result is marked certified: false",
                    report["violations"], report["checks"], report["alpha"])
    return report, rows, traj


def apply_validation(summary: dict, report: dict) -> None:
    """Record a check in a result: ``validation``, and ``certified: false`` if it failed."""
    summary["validation"] = report
    if not report["passed"]:
        summary["certified"] = False


def main(argv=None) -> None:
    """``ssr-validate RUN_DIR``: check a finished run's certificate by Monte Carlo."""
    from omegaconf import OmegaConf

    from . import tracking
    from .builders import abstraction_from_config
    from .results import staged_outputs, write_json

    ap = argparse.ArgumentParser(prog="ssr-validate", description=main.__doc__)
    ap.add_argument("run_dir", type=Path)
    ap.add_argument("overrides", nargs="*", help="validate.* settings, e.g. validate.trajectories=2000")
    args = ap.parse_args(argv)
    run_dir = args.run_dir
    try:
        cfg_path = run_dir / ".hydra" / "config.yaml"
        for need in (cfg_path, run_dir / "result.json", run_dir / "controller.npz"):
            if not need.exists():
                raise InputError("run_dir", f"{run_dir} is not a complete ssr-synth run: "
                                 f"{need.name} is missing")
        cfg = OmegaConf.load(cfg_path)
        for o in args.overrides:
            if not o.startswith("validate."):
                raise InputError(o.split("=")[0], "only validate.* may be overridden here")
            key, _, val = o.partition("=")
            OmegaConf.update(cfg, key, OmegaConf.create({"v": val})["v"] if val else None,
                             force_add=True)
        result = json.loads((run_dir / "result.json").read_text())
        from . import __version__

        if result.get("version") != __version__:
            raise InputError("run_dir", f"the run was made by ssr_torch {result.get('version')}, "
                             f"this is {__version__}: synthesize again")
        if cfg.abstraction.get("method", "ssr") != "ssr":
            raise InputError("abstraction.method", f"ssr-validate checks ssr runs; check a "
                             f"{cfg.abstraction.method} run with validate.enabled=true")
        system, abstraction, _ = abstraction_from_config(cfg)  # imports system.module first
        controller = Controller.load(run_dir / "controller.npz")
        report, rows, traj = validate(cfg.validate, system, abstraction, controller)
        apply_validation(result, report)
        with staged_outputs(run_dir) as stage:
            tracking.plot_validation(stage / "validation.png", rows, report)
            write_json(stage / "result.json", result)
    except InputError as err:
        print(f"ssr-validate: error: {err}", file=sys.stderr)
        sys.exit(EXIT_INPUT)
    print(f"{report['checks']} checks, {report['violations']} violations, worst margin "
          "(upper confidence bound − certified bound; < 0 refutes) "
          f"{report['worst_margin']}")
    sys.exit(EXIT_REFUTED if not report["passed"] else 0)


if __name__ == "__main__":
    main()
