"""SSR certificates (direct and feedback interface) beside the interval-MDP one, side by side.

    python experiments/compare_methods.py                       # the whole study (long)
    python experiments/compare_methods.py --cases linear --cells 40 --theta-scales 1
    python experiments/compare_methods.py --cases vanderpol --cells 200 400 --timeout 1800

For each case study (``conf/system/linear.yaml`` at 150², ``conf/system/vanderpol.yaml`` at
200², 400², 600²) and each Θ = θ0 ± scale · r0, with r0 the half-width of the paper's Θ
(scales 0.5, 1, 2 by default: linear r0 = 0.09 per axis, Van der Pol r0 = 0.3), three
certificates of the same specification on the same grid, each computed in its own subprocess
(so that its peak RSS is its own):

- ``ssr_direct``: the SSR certificate of the case study's config (û = ũ; the paper's setting);
- ``ssr_feedback``: the README's feedback setting of that case study (``FEEDBACK`` below:
  linear ``abstraction.feedback=0.1`` with δ2 = 0, the best S mean of the README's feedback
  table; Van der Pol ``solver.snap=3 abstraction.eps2=0.08 abstraction.feedback=0.15``, its
  "tighter certified maps" setting);
- ``imdp``: the interval MDP of DESIGN §10 (:func:`ssr_torch.imdp.synthesize_imdp`, mean
  boxes from ``ssr_torch.intervals`` over cell × Θ, the config's ``certificate.backup`` /
  ``imdp_levels``).

The best-of map is the pointwise maximum of the three (each is a sound lower bound for its own
controller; choosing the controller at t = 0 from x0 certifies the maximum, DESIGN §10 last
line; ``certificate=best`` does this for one SSR interface and the IMDP). Reported per
configuration: mean and max of S, seconds (abstraction = everything before the iteration;
iteration), sweeps and convergence, peak RSS; per (case, grid, Θ): the best-of mean and max and
the share of cells where each certificate is the strictly highest. A configuration that fails
(time limit, memory) is kept in the table with its reason. The saved maps (``--out`` dir,
``maps/*.npy``) let anyone recompute the best-of; one figure per case (SSR = the higher of
direct and feedback, IMDP, and their difference; paper's Θ, the largest grid run) goes to
``--figures`` as ``compare_<case>.png``.

Saves ``compare_methods.json`` and the table as ``compare_methods.md`` in ``--out`` (default
``experiments/results/compare_methods/``; the harness: ``experiments/harness.py``).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from datetime import datetime, timezone
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))  # the shared harness, also when imported
from harness import RESULTS, limit_memory, loadavg, peak_mib, print_row, run_worker  # noqa: E402

#: the case studies: config, default grids (cells per axis)
CASES = {"linear": {"config": "linear", "cells": [150]},
         "vanderpol": {"config": "vanderpol", "cells": [200, 400, 600]}}
#: the README's feedback settings ("Feedback interface") per case study
FEEDBACK = {"linear": ["abstraction.interface=feedback", "abstraction.feedback=0.1"],
            "vanderpol": ["abstraction.interface=feedback", "abstraction.feedback=0.15",
                          "solver.snap=3", "abstraction.eps2=0.08"]}
METHODS = ("ssr_direct", "ssr_feedback", "imdp")
LOAD_START = None


def paper_theta(case: str):
    """(θ0, r0): the centre and half-width of the case study's Θ box (its config)."""
    from ssr_torch.app.builders import plain
    from ssr_torch.app.config import compose_config

    s = compose_config([f"system={CASES[case]['config']}"]).system
    lo, hi = np.asarray(plain(s.theta_lo), float), np.asarray(plain(s.theta_hi), float)
    th0 = np.asarray(plain(s.theta0), float)
    if not np.allclose((lo + hi) / 2, th0):
        raise ValueError(f"{case}: Θ is not centred at θ0; scale it by hand")
    return th0, (hi - lo) / 2


def mean_quantum(case: str, cells: int, step: float) -> list:
    """``certificate.mean_quantum`` (cell widths per axis) of a lattice ``step`` in state
    units on the case study's grid with ``cells`` per axis."""
    from ssr_torch.app.builders import plain
    from ssr_torch.app.config import compose_config

    g = compose_config([f"system={CASES[case]['config']}"]).grid
    width = (np.asarray(plain(g.hi), float) - np.asarray(plain(g.lo), float)) / cells
    return [float(f"{v:.12g}") for v in step / width]


def overrides(case: str, cells: int, scale: float, method: str, extra=()) -> list:
    """The hydra overrides of one configuration (``extra``: the user's ``--set``, last)."""
    _, r0 = paper_theta(case)
    rad = [float(f"{v:.12g}") for v in scale * r0]
    out = [f"system={CASES[case]['config']}", f"grid.cells=[{cells},{cells}]",
           f"system.theta_radius={rad}", "run.limits=false", "tracking.enabled=false",
           "solver.progress=false"]
    out.append("certificate=imdp" if method == "imdp" else "certificate=ssr")
    if method == "ssr_feedback":
        out += FEEDBACK[case]
    return out + list(extra)


def worker(job: dict) -> dict:
    """One configuration in this (fresh) process, through the one entry point
    (``synthesize(problem, certificate)``, the certificate of its ``certificate=…``); saves its
    map to job["map"]."""
    import torch

    from ssr_torch import synthesize
    from ssr_torch.app.builders import certificate_from_config, problem_from_config
    from ssr_torch.app.config import compose_config

    if job.get("threads"):
        torch.set_num_threads(int(job["threads"]))
    limit_memory(job.get("memory_limit_gb"))
    extra = [f"solver.max_iter={job['max_iter']}"] if job.get("max_iter") else []
    cfg = compose_config(job["overrides"] + extra)
    t_job = time.perf_counter()
    budget = job.get("budget_s")

    def stop_when_over_budget(sweep, residual):
        """After a sweep: past the job's budget (its abstraction included), True stops the
        iteration there with its sound iterate (``converged`` false, ``interrupted`` true)."""
        return bool(budget) and time.perf_counter() - t_job > budget

    base_mib = peak_mib()
    method, problem = certificate_from_config(cfg), problem_from_config(cfg)
    t = time.perf_counter()
    synthesis = synthesize(problem, method, callback=stop_when_over_budget)
    total = time.perf_counter() - t
    cert = synthesis[0]
    s, sat = cert.summary(), cert.satisfaction
    iteration = synthesis.seconds.get("value_iteration", 0.0)
    out = dict(abstraction_s=total - iteration, iteration_s=iteration, n_inputs=s["n_inputs"])
    if s["method"] == "imdp":
        out.update({k: s[k] for k in ("imdp_backup", "imdp_levels", "imdp_mean_quantum",
                                      "imdp_window")})
        if s["imdp_backup"] == "sort":
            out["imdp_levels"] = None
    else:
        out.update(eps=s["eps"], delta_max=s["delta_max"], backend=s["backend"], snap=s["snap"])
    np.save(job["map"], sat)
    out.update(sweeps=s["iterations"], converged=bool(s["converged"]), residual=s["residual"],
               interrupted=bool(s["interrupted"]), budget_s=budget,
               s_mean=float(sat.mean()), s_max=float(sat.max()),
               peak_mib=peak_mib(),
               baseline_mib=base_mib, threads=torch.get_num_threads())
    return out


def run_job(job: dict, timeout: float, lock: str = None) -> dict:
    """``worker(job)`` in a subprocess: its result, or {"failed": reason}. With ``lock`` (a
    file path) the subprocess runs under an exclusive flock of that file, so that timed runs of
    several users of one machine do not overlap (one configuration per lock)."""
    if job.get("in_process"):  # one process for all: quick, but peak RSS is not its own
        t = time.perf_counter()
        try:
            return dict(worker(job), wall_s=time.perf_counter() - t, loadavg=loadavg())
        except Exception as err:  # kept in the table like a failed subprocess
            return {"failed": f"{type(err).__module__}.{type(err).__name__}: {err}",
                    "wall_s": time.perf_counter() - t, "loadavg": loadavg()}
    if lock:
        import fcntl

        with open(lock, "a") as fh:
            fcntl.flock(fh, fcntl.LOCK_EX)
            try:
                return run_job(job, timeout)
            finally:
                fcntl.flock(fh, fcntl.LOCK_UN)
    return run_worker(__file__, "--worker", job, timeout=timeout)


def combine(maps: dict) -> dict:
    """Best-of and shares of the maps {method: [*grid]} that exist (DESIGN §10).

    ``best`` = pointwise max; ``share_<m>_highest`` = cells where m is strictly above every
    other map; ``share_equal`` = cells where the top value is attained by several maps;
    ``share_imdp_above_ssr`` / ``share_ssr_above_imdp``: IMDP against the higher SSR map.
    """
    names = [m for m in METHODS if m in maps]
    if not names:
        return {}
    stack = np.stack([maps[m] for m in names])
    best = stack.max(axis=0)
    top = stack == best[None]
    out = {"best_mean": float(best.mean()), "best_max": float(best.max()),
           "share_equal": float((top.sum(axis=0) > 1).mean())}
    for i, m in enumerate(names):
        out[f"share_{m}_highest"] = float((top[i] & (top.sum(axis=0) == 1)).mean())
    ssr = [maps[m] for m in ("ssr_direct", "ssr_feedback") if m in maps]
    if ssr and "imdp" in maps:
        s = np.maximum.reduce(ssr)
        out["share_imdp_above_ssr"] = float((maps["imdp"] > s).mean())
        out["share_ssr_above_imdp"] = float((s > maps["imdp"]).mean())
    return out


def figure(path: Path, case: str, cells: int, scale: float, maps: dict, extra=(),
           imdp_note: str = "") -> None:
    """SSR (higher of direct and feedback), IMDP and IMDP − SSR on the grid (object API)."""
    from matplotlib.figure import Figure

    from ssr_torch.app.builders import plain
    from ssr_torch.app.config import compose_config
    from ssr_torch.grid import Grid
    from ssr_torch.app.tracking import _draw_regions  # the outline style of the run figures
    from ssr_torch.spec import make_regions

    cfg = compose_config(overrides(case, cells, scale, "ssr_direct", extra))
    grid = Grid(plain(cfg.grid.lo), plain(cfg.grid.hi), plain(cfg.grid.cells))
    regions = make_regions(plain(cfg.spec.regions) or {}, 2)
    ssr_names = [m for m in ("ssr_direct", "ssr_feedback") if m in maps]
    ssr = np.maximum.reduce([maps[m] for m in ssr_names])
    imdp = maps["imdp"]
    ext = [grid.lo[0], grid.hi[0], grid.lo[1], grid.hi[1]]
    fig = Figure(figsize=(15, 4.6))
    axes = fig.subplots(1, 3)
    diff = imdp - ssr
    lim = max(float(np.abs(diff).max()), 1e-12)
    label = " / ".join(m.replace("ssr_", "") for m in ssr_names)
    panels = [(ssr, f"SSR (max of {label}), mean {ssr.mean():.3f}", "viridis", 0.0, 1.0),
              (imdp, f"IMDP{imdp_note}, mean {imdp.mean():.3f}", "viridis", 0.0, 1.0),
              (diff, "IMDP − SSR", "RdBu", -lim, lim)]
    for ax, (v, title, cmap, lo, hi) in zip(axes, panels):
        im = ax.imshow(v.T, origin="lower", extent=ext, vmin=lo, vmax=hi, cmap=cmap,
                       aspect="auto", interpolation="nearest")
        fig.colorbar(im, ax=ax)
        _draw_regions(ax, regions, names=True)
        ax.set_title(title, fontsize=10)
        ax.set_xlabel("x1")
        ax.set_ylabel("x2")
    fig.suptitle(f"{case}, {cells}², Θ = θ0 ± {scale:g}·r0: lower bounds on "
                 f"P({cfg.spec.formula})", fontsize=11)
    fig.tight_layout()
    fig.savefig(path, dpi=100)


def markdown(rows: list, groups: list) -> str:
    """The side-by-side tables in Markdown, one line per (case, grid, Θ scale): the bounds
    (mean / max of S, best-of, shares of cells), then seconds, sweeps and peak RSS."""
    def cell(r, fmt):
        if r is None:
            return "—"
        if "failed" in r:
            return f"failed: {r['failed'][:90]}"
        return fmt(r) + ("" if r["converged"] else " (stopped)")

    head1 = ["| case, grid | Θ scale | SSR direct | SSR feedback | IMDP | best-of "
             "| cells IMDP > SSR / SSR > IMDP |", "|" + " --- |" * 7]
    head2 = ["| case, grid | Θ scale | SSR direct | SSR feedback | IMDP "
             "| peak RSS MiB direct / feedback / IMDP |", "|" + " --- |" * 6]
    for g in groups:
        by = {r["method"]: r for r in rows if (r["case"], r["cells"], r["theta_scale"])
              == (g["case"], g["cells"], g["theta_scale"])}
        key = f"| {g['case']} {g['cells']}² | {g['theta_scale']:g} | "
        s = [cell(by.get(m), lambda r: f"{r['s_mean']:.3f} / {r['s_max']:.3f}") for m in METHODS]
        t = [cell(by.get(m), lambda r: f"{r['abstraction_s']:.1f} + {r['iteration_s']:.1f} "
                                       f"({r['sweeps']})") for m in METHODS]
        mem = " / ".join(f"{by[m]['peak_mib']:.0f}" if m in by and "failed" not in by[m]
                         else "—" for m in METHODS)
        best = f"{g['best_mean']:.3f} / {g['best_max']:.3f}" if "best_mean" in g else "—"
        share = (f"{g['share_imdp_above_ssr']:.1%} / {g['share_ssr_above_imdp']:.1%}"
                 if "share_imdp_above_ssr" in g else "—")
        head1.append(key + " | ".join(s) + f" | {best} | {share} |")
        head2.append(key + " | ".join(t) + f" | {mem} |")
    return ("S mean / max\n\n" + "\n".join(head1) + "\n\nseconds: abstraction + iteration "
            "(sweeps)\n\n" + "\n".join(head2) + "\n")


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cases", nargs="+", default=list(CASES), choices=list(CASES))
    ap.add_argument("--cells", type=int, nargs="+", default=None,
                    help="cells per axis (default: linear 150, Van der Pol 200 400 600)")
    ap.add_argument("--theta-scales", type=float, nargs="+", default=[0.5, 1.0, 2.0],
                    help="Θ = θ0 ± scale · (the paper's half-width)")
    ap.add_argument("--methods", nargs="+", default=list(METHODS), choices=list(METHODS))
    ap.add_argument("--threads", type=int, default=None, help="torch threads per worker")
    ap.add_argument("--max-iter", type=int, default=None, help="sweeps cap (default config's)")
    ap.add_argument("--timeout", type=float, default=3600.0,
                    help="seconds per configuration before its process is killed (no map)")
    ap.add_argument("--budget", nargs="+", default=None, metavar="[METHOD=]S",
                    help="seconds per configuration after which its iteration stops at the next "
                         "sweep and keeps the iterate (a sound lower bound, marked not "
                         "converged), e.g. --budget imdp=600 or --budget 900")
    ap.add_argument("--set", nargs="+", default=[], metavar="OVERRIDE",
                    help="hydra overrides added to every configuration (e.g. solver.tol=1e-4)")
    ap.add_argument("--imdp-mean-lattice", type=float, default=None, metavar="STEP",
                    help="widen the IMDP's mean boxes outward to a lattice of this step (state "
                         "units, the same on every grid: certificate.mean_quantum = STEP "
                         "/ cell width); default: exact mean boxes")
    ap.add_argument("--in-process", action="store_true",
                    help="run every configuration in this process (quick look; peak memory is "
                         "then the whole run's)")
    ap.add_argument("--memory-limit-gb", type=float, default=None,
                    help="address-space limit of each worker (default: 80%% of the memory "
                         "available at the start); past it a configuration fails with the "
                         "allocator's message instead of being killed")
    ap.add_argument("--lock", default=None,
                    help="run each configuration under an exclusive flock of this file "
                         "(e.g. /tmp/ssr_timing.lock on a shared machine)")
    ap.add_argument("--out", default=str(RESULTS / "compare_methods"),
                    help="directory for JSON and maps (default experiments/results/compare_methods)")
    ap.add_argument("--figures", default=None, help="directory of the figures (default --out)")
    ap.add_argument("--worker", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.worker:
        print_row(worker(json.loads(args.worker)))
        return

    global LOAD_START
    LOAD_START = loadavg()
    budgets = {}
    for item in args.budget or []:
        key, _, val = item.rpartition("=")
        budgets[key or "*"] = float(val)
    from ssr_torch.memory import available_bytes

    mem_limit = args.memory_limit_gb or (available_bytes() or 20 * 2**30) / 2**30 * 0.8
    out = Path(args.out)
    (out / "maps").mkdir(parents=True, exist_ok=True)
    figdir = Path(args.figures) if args.figures else out
    figdir.mkdir(parents=True, exist_ok=True)
    rows, groups = [], []
    print(f"{'case':<10} {'grid':>5} {'Θ×':>4} {'method':<12} {'S mean':>7} {'S max':>6} "
          f"{'abstr s':>8} {'iter s':>8} {'sweeps':>6} {'peak MiB':>8}")
    for case in args.cases:
        th0, r0 = paper_theta(case)
        for cells in (args.cells or CASES[case]["cells"]):
            for scale in args.theta_scales:
                maps = {}
                for method in args.methods:
                    key = f"{case}_{cells}_{scale:g}_{method}"
                    extra = list(args.set)
                    if method == "imdp" and args.imdp_mean_lattice:
                        extra.insert(0, f"certificate.mean_quantum="
                                        f"{mean_quantum(case, cells, args.imdp_mean_lattice)}")
                    job = dict(method=method,
                               overrides=overrides(case, cells, scale, method, extra),
                               map=str(out / "maps" / f"{key}.npy"), threads=args.threads,
                               max_iter=args.max_iter, in_process=args.in_process,
                               memory_limit_gb=None if args.in_process else mem_limit,
                               budget_s=budgets.get(method, budgets.get("*")))
                    r = dict(case=case, cells=cells, theta_scale=scale,
                             theta_radius=(scale * r0).tolist(), method=method,
                             overrides=job["overrides"], map=f"maps/{key}.npy",
                             **run_job(job, args.timeout, args.lock))
                    rows.append(r)
                    head = f"{case:<10} {cells:>4}² {scale:>4g} {method:<12}"
                    if "failed" in r:
                        print(f"{head} failed: {r['failed'][:120]}", flush=True)
                        continue
                    maps[method] = np.load(job["map"])
                    conv = "" if r["converged"] else "!" if r.get("interrupted") else "+"
                    print(f"{head} {r['s_mean']:7.4f} {r['s_max']:6.3f} {r['abstraction_s']:8.2f} "
                          f"{r['iteration_s']:8.2f} {r['sweeps']:>5}{conv:1} "
                          f"{r['peak_mib']:8.0f}", flush=True)
                g = dict(case=case, cells=cells, theta_scale=scale, **combine(maps))
                groups.append(g)
                if "best_mean" in g:
                    shares = ", ".join(f"{m} {g[f'share_{m}_highest']:.1%}" for m in maps)
                    print(f"{'':<10} {'':>5} {'':>4} {'best-of':<12} {g['best_mean']:7.4f} "
                          f"{g['best_max']:6.3f}   highest: {shares}, equal "
                          f"{g['share_equal']:.1%}", flush=True)
        # the figure: the paper's Θ (else the first scale) on the largest grid run
        done = [(g["cells"], g["theta_scale"]) for g in groups if g["case"] == case]
        pick = [c for c in done if c[1] == 1.0] or done
        if pick:
            cells, scale = max(pick)
            maps = {m: np.load(out / "maps" / f"{case}_{cells}_{scale:g}_{m}.npy")
                    for m in METHODS
                    if (out / "maps" / f"{case}_{cells}_{scale:g}_{m}.npy").exists()
                    and any(r["case"] == case and r["cells"] == cells and r["method"] == m
                            and r["theta_scale"] == scale and "failed" not in r for r in rows)}
            if "imdp" in maps and len(maps) > 1:
                path = figdir / f"compare_{case}.png"
                stopped = any(r["case"] == case and r["cells"] == cells and r["method"] == "imdp"
                              and r["theta_scale"] == scale and not r.get("converged", True)
                              for r in rows)
                note = (f" (mean lattice {args.imdp_mean_lattice:g})"
                        if args.imdp_mean_lattice else "")
                figure(path, case, cells, scale, maps, args.set,
                       note + (" (iteration stopped: a lower bound)" if stopped else ""))
                print(f"figure {path}")
    import torch

    report = dict(date=datetime.now(timezone.utc).isoformat(timespec="seconds"),
                  machine=f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores",
                  torch=torch.__version__, threads=args.threads or torch.get_num_threads(),
                  loadavg_start=LOAD_START, feedback=FEEDBACK, extra_overrides=args.set,
                  in_process=args.in_process, lock=args.lock, memory_limit_gb=mem_limit,
                  imdp_mean_lattice=args.imdp_mean_lattice,
                  note="best = pointwise max of the certificates run; shares are of grid cells; "
                       "peak_mib is the worker's peak RSS (includes the interpreter + torch)",
                  rows=rows, groups=groups)
    report["loadavg_end"] = loadavg()
    (out / "compare_methods.json").write_text(json.dumps(report, indent=2) + "\n")
    (out / "compare_methods.md").write_text(markdown(rows, groups))
    print(f"saved {out / 'compare_methods.json'} (after sweeps: + the sweeps cap, ! the budget "
          "stopped the iteration; either way the stored iterate is a sound lower bound)")


if __name__ == "__main__":
    main()
