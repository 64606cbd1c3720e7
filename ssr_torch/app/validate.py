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

from ..errors import EXIT_INPUT, EXIT_REFUTED, InputError
from ..interrupts import stop_on_signals
from ..refinement import monte_carlo_check, sample_thetas, simulate

__all__ = ["validation_thetas", "check_validation_thetas", "validate", "apply_validation",
           "saved_certificate", "main"]

log = logging.getLogger("ssr_torch")


def validation_thetas(vcfg, system, refuse_outside: bool = True):
    """θ to test: vertices of Θ and random interior points (an ellipsoid: its axes' ends and
    random points of its boundary), extra ones; and whether each is in Θ.

    Args:
        vcfg: the ``validate`` config node.
        system: the plant whose ``theta_set`` is the Θ of the certificate.
        refuse_outside: refuse a ``validate.thetas`` entry outside Θ (unless
            ``validate.allow_outside``); False: simulate it, reported but not counted.
    """
    ts = system.theta_set
    if ts.kind == "ellipsoid":  # no vertices: the 2k ends of its axes, then boundary points
        thetas = list(sample_thetas(ts, 2 * ts.dim + int(vcfg.random_thetas), vcfg.seed))
    else:
        thetas = list(ts.vertices) + list(sample_thetas(ts, int(vcfg.random_thetas), vcfg.seed))
    extra = [] if vcfg.thetas is None else [np.asarray(t, dtype=float) for t in vcfg.thetas]
    for t in extra:
        if t.shape != (ts.dim,):
            raise InputError("validate.thetas", f"each θ needs {ts.dim} entries, got {t.tolist()}")
        if refuse_outside and not ts.contains(t) and not vcfg.allow_outside:
            raise InputError("validate.thetas", f"{t.tolist()} is outside Θ: the certificate does "
                             "not cover it (set validate.allow_outside=true to simulate anyway)")
    thetas += extra
    inside = [True] * (len(thetas) - len(extra)) + [bool(ts.contains(t)) for t in extra]
    return np.array(thetas, dtype=float).reshape(len(thetas), ts.dim), inside


def check_validation_thetas(vcfg, system, sets) -> None:
    """Refuse bad ``validate.thetas`` before any solve: each must have Θ's dimension and lie in
    at least one of the certified ``sets`` (unless ``validate.allow_outside``).

    Args:
        vcfg: the ``validate`` config node.
        system: the plant (its Θ when ``sets`` is empty).
        sets: the Θ the run certifies.
    """
    validation_thetas(vcfg, system, refuse_outside=False)
    if vcfg.thetas is None or vcfg.allow_outside:
        return
    sets = list(sets) or [system.theta_set]
    for t in vcfg.thetas:
        t = np.asarray(t, dtype=float)
        if not any(ts.contains(t) for ts in sets):
            raise InputError("validate.thetas", f"{t.tolist()} is outside every Θ certified "
                             "here: no certificate covers it (set validate.allow_outside=true "
                             "to simulate anyway)")


def horizon_bound(certificate, controller, H: int) -> np.ndarray:
    """[N] the H-step robust value of the controller's own stationary policy (not of the H-step
    optimal, time-varying one): what the closed loop is guaranteed within H steps.

    Args:
        certificate: a certificate of :mod:`ssr_torch.certificates`.
        controller: its controller.
        H: the horizon.
    """
    return certificate.horizon_bound(controller, H)


def _integer(value):
    """``value`` as an int when it is one or the text of one (ssr-validate's overrides arrive
    as text), else None."""
    if isinstance(value, bool):
        return None
    if isinstance(value, int):
        return value
    try:
        return int(str(value).strip())
    except ValueError:
        return None


def check_counts(vcfg) -> None:
    """Refuse, before anything runs, a check that would simulate nothing or could not run:
    validate.horizon, cells and trajectories positive integers (a check of 0 loops passed,
    writing NaN shares), random_thetas a non-negative integer, seed an integer, alpha in
    (0, 1)."""
    for key, least in (("horizon", 1), ("cells", 1), ("trajectories", 1), ("random_thetas", 0),
                       ("seed", None)):
        value = getattr(vcfg, key, None)
        if value is None and key in ("random_thetas", "seed"):
            continue
        n = _integer(value)
        if n is None or (least is not None and n < least):
            what = "an integer" if least is None else (
                "a positive integer" if least == 1 else "a non-negative integer")
            raise InputError(f"validate.{key}", f"must be {what}, got {value!r}")
    alpha = getattr(vcfg, "alpha", None)
    try:
        ok = alpha is not None and 0.0 < float(alpha) < 1.0
    except (TypeError, ValueError):
        ok = False
    if not ok:
        raise InputError("validate.alpha", f"must be a number in (0, 1), got {alpha!r}")


def validate(vcfg, certificate, controller):
    """Run the check at θ of the certificate's own Θ; returns (report for result.json, rows for
    the plot, sample trajectories).

    Args:
        vcfg: the ``validate`` config node.
        certificate: a certificate of :mod:`ssr_torch.certificates`; the closed loops run its
            ``plant`` at the vertices (an ellipsoid: boundary points) and random points of
            ``plant.theta_set``, the Θ the certificate names.
        controller: its controller.
    """
    check_counts(vcfg)
    H = int(vcfg.horizon)
    if hasattr(certificate, "check_closed_loop"):  # a certificate with its own claim's check
        thetas, inside = validation_thetas(vcfg, certificate.plant, refuse_outside=False)
        report = certificate.check_closed_loop(controller, thetas, inside, horizon=H,
                                               cells=int(vcfg.cells),
                                               trajectories=int(vcfg.trajectories),
                                               seed=int(vcfg.seed), alpha=float(vcfg.alpha))
        report["passed"] = report["violations"] == 0
        report["theta_set"] = _theta_set_record(certificate.plant.theta_set)
        log.info("validation: %d checks, %d violations (%s; H = %d)", report["checks"],
                 report["violations"], report.get("claim", ""), report.get("horizon", H))
        if not report["passed"]:
            log.warning("the Monte Carlo check REFUTES the certificate: %d of %d checks "
                        "violated; the result is marked certified: false",
                        report["violations"], report["checks"])
        return report, None, None
    system = certificate.plant
    thetas, inside = validation_thetas(vcfg, system, refuse_outside=False)
    with stop_on_signals():  # one flag: a signal in the H-step iteration stops the check too
        bound_H = horizon_bound(certificate, controller, H)
        report = monte_carlo_check(system, controller, bound_H, thetas, horizon=H,
                                   cells=int(vcfg.cells), trajectories=int(vcfg.trajectories),
                                   alpha=float(vcfg.alpha), seed=int(vcfg.seed), inside=inside)
    rows = report.pop("_rows", [])
    report["passed"] = report["violations"] == 0
    report["theta_set"] = _theta_set_record(system.theta_set)
    # a few loops from the vertex θ of the first check, to draw
    traj = None
    if report.get("interrupted") and not report["checks"]:
        log.warning("the Monte Carlo check was interrupted before its first check: the "
                    "certificate stands, validation.interrupted: true")
    elif report.get("interrupted"):
        log.warning("the Monte Carlo check was interrupted after %d of %d checks: the "
                    "certificate stands, validation.interrupted: true", report["checks"],
                    report["planned_checks"])
    elif report["checks"] and vcfg.plot_trajectories:
        grid = controller.grid
        cells = np.array(report["cells"])[: int(vcfg.plot_trajectories)]
        x0 = controller.plant_state(grid.centres()[torch.as_tensor(cells)])
        traj = simulate(system, controller, x0, torch.as_tensor(thetas[0]), H, seed=vcfg.seed)
        if controller.to_grid is not None:  # drawn over the grid's coordinates
            traj = dataclasses.replace(traj, x=controller.grid_state(
                traj.x.reshape(-1, traj.x.shape[-1])).reshape(*traj.x.shape[:-1], grid.dim))
    log.info("validation: %d checks, %d violations, worst margin %s (upper confidence bound − "
             "certified bound; < 0 refutes) (H = %d, %d θ of the certificate's %s Θ)",
             report["checks"], report["violations"], report["worst_margin"], H, len(thetas),
             system.theta_set.kind)
    if not report["passed"]:
        log.warning("the Monte Carlo check REFUTES the certificate: %d of %d checks violated "
                    "(confidence 1 − %g); the result is marked certified: false",
                    report["violations"], report["checks"], report["alpha"])
    return report, rows, traj


def _theta_set_record(ts) -> dict:
    """The Θ a check drew from, for result.json: kind and bounding box (an ellipsoid also its
    centre, shape M and r², {θ : (θ − c)ᵀ M (θ − c) ≤ r²})."""
    out = {"kind": ts.kind, "lo": np.asarray(ts.lo).tolist(), "hi": np.asarray(ts.hi).tolist()}
    if ts.kind == "ellipsoid":
        out.update(center=ts.center.tolist(), shape=ts.shape.tolist(), radius2=ts.radius2)
    return out


def apply_validation(summary: dict, report: dict) -> None:
    """Record a check in a result: ``validation``, and ``certified: false`` if it failed."""
    summary["validation"] = report
    if not report["passed"]:
        summary["certified"] = False


def saved_certificate(cfg, result: dict, run_dir: Path):
    """(certificate, controller) of a finished run's top level (a sweep's first Θ, theta_00),
    rebuilt from its config without solving again: the abstraction (SSR) or the interval
    bounds (IMDP, with the backup and levels its result.json names), and the saved
    controller(s) (``controller.npz``, ``controller_imdp.npz`` and ``use_imdp`` for best).

    Args:
        cfg: the run's ``.hydra/config.yaml``.
        result: its result.json.
        run_dir: the run directory.
    """
    from .builders import certificate_from_config, problem_from_config

    method = certificate_from_config(cfg)
    return method.restore(problem_from_config(cfg), run_dir, result)


#: fields a saved run's config may hold under their earlier place (their new keys:
#: :data:`ssr_torch.app.config.RENAMED`)
MOVED = ("solver.threads", "solver.limits")


def upgrade_saved_config(cfg) -> None:
    """Move, in place, the fields of a run saved before ``run.*`` existed (its ``solver``
    section held ``threads`` and ``limits``; neither enters the certificate) where the schema
    has them now, so that its options classes take the config."""
    from omegaconf import OmegaConf

    from .config import RENAMED

    for old, new in ((k, RENAMED[k]) for k in MOVED):
        section, _, key = old.partition(".")
        node = cfg.get(section)
        if node is None or key not in node:
            continue
        value = node.pop(key)
        if OmegaConf.select(cfg, new) is None:
            OmegaConf.update(cfg, new, value, force_add=True)


def main(argv=None) -> None:
    """``ssr-validate RUN_DIR``: check a finished run's certificate by Monte Carlo (ssr, imdp
    and best runs; a sweep's top level, its first Θ)."""
    from omegaconf import OmegaConf
    from omegaconf.errors import OmegaConfBaseException

    from . import tracking
    from .results import staged_outputs, write_json

    ap = argparse.ArgumentParser(prog="ssr-validate", description=main.__doc__)
    ap.add_argument("run_dir", type=Path)
    ap.add_argument("overrides", nargs="*", help="validate.* settings, e.g. validate.trajectories=2000")
    args = ap.parse_args(argv)
    run_dir = args.run_dir
    try:
        cfg_path = run_dir / ".hydra" / "config.yaml"
        if not run_dir.is_dir():
            raise InputError("run_dir", f"{run_dir} is not a directory (an ssr-synth run's "
                             f"output directory, e.g. outputs/DATE/TIME)")
        for need in (cfg_path, run_dir / "result.json", run_dir / "controller.npz"):
            if not need.exists():
                raise InputError("run_dir", f"{run_dir} is not a complete ssr-synth run: "
                                 f"{need.name} is missing")
        cfg = OmegaConf.load(cfg_path)
        upgrade_saved_config(cfg)
        from hydra.core.utils import setup_globals

        from .config import ValidateConfig, check_overrides, override_value

        for o in args.overrides:
            if not o.startswith("validate."):
                raise InputError(o.split("=")[0], "only validate.* may be overridden here")
        check_overrides(args.overrides)  # a typo such as validate.trajectoriez: its nearest key
        for o in args.overrides:  # the values as ssr-synth reads them (hydra's parser)
            OmegaConf.update(cfg, o.partition("=")[0].lstrip("+"), override_value(o),
                             force_add=True)
        setup_globals()  # hydra's resolvers (${now:…}), as in an ssr-synth run
        try:  # resolved and typed as in a run (${now:%S} is text until the schema's int);
            # one that does not resolve or fit: one line, not a stack trace
            cfg.validate = OmegaConf.merge(OmegaConf.structured(ValidateConfig),
                                           OmegaConf.to_container(cfg.validate, resolve=True))
        except OmegaConfBaseException as err:
            raise InputError(f"validate.{getattr(err, 'key', None) or ''}".rstrip("."),
                             str(err).strip().splitlines()[0]) from None
        try:
            result = json.loads((run_dir / "result.json").read_text())
        except (json.JSONDecodeError, UnicodeDecodeError) as err:
            raise InputError("run_dir", f"{run_dir / 'result.json'} is not valid JSON ({err}): "
                             "synthesize again") from None
        from .. import __version__

        if result.get("version") != __version__:
            raise InputError("run_dir", f"the run was made by ssr_torch {result.get('version')}, "
                             f"this is {__version__}: synthesize again")
        check_counts(cfg.validate)  # before the certificate is rebuilt (a fixpoint reruns)
        certificate, controller = saved_certificate(cfg, result, run_dir)
        report, rows, traj = validate(cfg.validate, certificate, controller)
        apply_validation(result, report)
        with staged_outputs(run_dir) as stage:
            if rows is not None:  # a recurrence certificate's check has no rows to draw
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
