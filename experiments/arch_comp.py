"""ARCH-COMP stochastic benchmarks (integrator chain, building automation, anaesthesia) against
the published numbers (issue 12 item 3).

    python experiments/arch_comp.py                        # every case (about 10–15 min, 2 cores)
    python experiments/arch_comp.py --cases ic2 bas4       # some of them
    python experiments/arch_comp.py --quick                # coarse grids (a smoke run, ~1 min)
    python experiments/arch_comp.py --imdp                 # also the IMDP route (about 1 h more)
    python experiments/arch_comp.py --methods imdp --cases bas4 bas4-param   # IMDP rows only

Each case runs ``ssr_torch.app.runner.run`` on its ``conf/system/*.yaml`` (plus overrides) in its
own process, with the Monte Carlo check enabled; an IMDP row is the same with
``certificate=imdp`` on the grid of ``IMDP_GRID``, so that its seconds (end to end, composing
the config to the last result file) and its peak RSS are its own. Per case: grid, inputs, ε, δ,
the certified maximum, the value at the named initial state (``tracking.points``), the mean
over the cells whose centre lies in the safe set, the Monte Carlo check, seconds, peak memory,
and the published numbers. Prints a Markdown table and saves JSON (``--out``, default
``experiments/results/arch_comp/arch_comp.json``).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))  # the shared harness, also when imported
from harness import RESULTS, ROOT, loadavg, peak_mib, print_row, run_worker  # noqa: E402

#: published results (ARCH-COMP 2019/2020 stochastic category reports), quoted as given there
PUBLISHED = {
    "integrator": "SReachTools 0.9999 (open loop, a lower bound), 5.1 s (n = 2) – 12.0 s (n = 7); "
                  "share of the slice certified ≥ 0.8: 0.629 / 0.596 / 0.587 (n = 2 / 3 / 4)",
    "bas4": "StocHy ≥ 0.99 (0.43 s); AMYTISS 0.99 (0.16 s); SReachTools 0.9978",
    "anaesthesia": "StocHy ≥ 0.994 (85.8 s); AMYTISS 0.99982 (2.3 s); SReachTools 0.9999",
}

#: the SSR rows' grids and ε2 (the configs' defaults are the IMDP certificate on coarser grids
#: since 65dcfa9, where SSR certifies 0)
IC3 = ["grid.cells=[100,100,100]", "abstraction.eps2=0.35"]
IC4 = ["grid.cells=[32,32,32,32]", "abstraction.eps2=1.3"]
ANAESTHESIA = ["grid.cells=[100,100,100]", "abstraction.eps2=0.2"]

#: name → (config, overrides, published key); the parametric versions add Θ
CASES = {
    "ic2": ("integrator2", ["grid.cells=[1000,1000]", "solver.snap=3", "abstraction.eps2=0.02"],
            "integrator"),
    "ic2-param": ("integrator2", ["grid.cells=[1000,1000]", "solver.snap=3",
                                  "abstraction.eps2=0.02", "system.theta_radius=0.05"],
                  "integrator"),
    "ic3": ("integrator3", IC3, "integrator"),
    "ic3-param": ("integrator3", IC3 + ["system.theta_radius=0.05"], "integrator"),
    "ic4": ("integrator4", IC4, "integrator"),
    "ic4-param": ("integrator4", IC4 + ["system.theta_radius=0.05"], "integrator"),
    "bas4": ("bas4", [], "bas4"),
    "bas4-param": ("bas4", ["system.theta_radius=[0.1,0.1,0,0]"], "bas4"),
    "anaesthesia": ("anaesthesia", ANAESTHESIA, "anaesthesia"),
    "anaesthesia-param": ("anaesthesia", ANAESTHESIA + ["system.theta_radius=0.2"],
                          "anaesthesia"),
}

#: the IMDP route's grid per config (--imdp): the largest that ran in a few minutes and < 8 GB
#: on the loaded 2-core CPU (its cost grows with cells × window, DESIGN §10; the SSR grids
#: above are out of its reach)
IMDP_GRID = {"integrator2": ["grid.cells=[200,200]"],
             # x3 (x4) only where runs from the slice through 0 go in 5 steps, 0 inside a
             # cell, mean boxes on a lattice of 1 % of a cell (rows share their factors)
             "integrator3": ["grid.cells=[300,300,41]", "grid.lo=[-10,-10,-1.6]",
                             "grid.hi=[10,10,1.6]", "certificate.mean_quantum=0.01"],
             "integrator4": ["grid.cells=[130,130,15,15]", "grid.lo=[-10,-10,-1.5,-1.5]",
                             "grid.hi=[10,10,1.5,1.5]", "certificate.mean_quantum=0.01"],
             "bas4": ["grid.cells=[60,60,9,9]", "grid.input_lo=[17.5]", "grid.input_hi=[20.5]",
                      "certificate.axis_orders=1", "certificate.mean_quantum=0.01"],
             "anaesthesia": ["grid.cells=[20,20,20]"]}

#: --quick: coarse grids (a smoke run of the script)
QUICK = {"integrator2": ["grid.cells=[100,100]", "abstraction.eps2=0.3"],
         "integrator3": ["grid.cells=[20,20,20]", "abstraction.eps2=1.8"],
         "integrator4": ["grid.cells=[8,8,8,8]", "abstraction.eps2=5.0"],
         "bas4": ["grid.cells=[16,16,4,4]"], "anaesthesia": ["grid.cells=[20,20,20]",
                                                           "abstraction.eps2=0.8"]}

VALIDATE = ["validate.enabled=true", "validate.horizon=11", "validate.cells=20",
            "validate.trajectories=500", "validate.random_thetas=2"]


def safe_mean(run_dir: Path, cfg) -> float:
    """Mean of the certified map over the cells whose centre's output lies in ``safe``."""
    import numpy as np

    from ssr_torch.app.builders import plain, system_from_config
    from ssr_torch.grid import Grid

    arr = np.load(run_dir / "arrays.npz")
    sat = arr["satisfaction"].reshape(-1)
    grid = Grid(plain(cfg.grid.lo), plain(cfg.grid.hi), plain(cfg.grid.cells))
    y = system_from_config(cfg).output(grid.centres()).numpy()
    reg = plain(cfg.spec.regions)["safe"]
    inside = np.all((y >= np.asarray(reg["lo"])) & (y <= np.asarray(reg["hi"])), axis=1)
    return float(sat[inside].mean())


def slice_share(run_dir: Path, cfg, level: float = 0.8) -> float:
    """The share of the (x1, x2) slice through 0 of the other coordinates certified ≥ ``level``
    (the integrator chain's metric in the field's reports, SReachTools' 0.629 / 0.596 / 0.587):
    along every other axis the cells whose closed interval holds 0, the smaller bound where
    0 is on an edge (two cells), over the cells of the slice whose centre lies in ``safe``."""
    import numpy as np
    import torch

    from ssr_torch.app.builders import plain, system_from_config
    from ssr_torch.grid import Grid

    grid = Grid(plain(cfg.grid.lo), plain(cfg.grid.hi), plain(cfg.grid.cells))
    sat = np.load(run_dir / "arrays.npz")["satisfaction"].reshape(grid.cells)
    sl = sat
    for d in range(grid.dim - 1, 1, -1):
        e = grid.exact_edges(d)  # exact rationals: an edge at 0 is found as one
        holds = [c for c in range(grid.cells[d]) if e[c] <= 0 <= e[c + 1]]
        if not holds:
            raise ValueError(f"axis {d} of the grid does not hold 0")
        sl = np.take(sl, holds, axis=d).min(axis=d)
    centres = grid.centres().numpy().reshape(*grid.cells, grid.dim)
    c2 = centres[(slice(None), slice(None)) + (0,) * (grid.dim - 2)].copy()  # [n1, n2, d]
    c2[..., 2:] = 0.0
    y = system_from_config(cfg).output(torch.as_tensor(c2.reshape(-1, grid.dim))).numpy()
    reg = plain(cfg.spec.regions)["safe"]
    inside = np.all((y >= np.asarray(reg["lo"])) & (y <= np.asarray(reg["hi"])), axis=1)
    return float((sl.reshape(-1)[inside] >= level).mean())


def worker(spec: dict) -> dict:
    """One case in this (fresh) process: the runner end to end, then the summary row."""
    t0 = time.perf_counter()
    from ssr_torch.app.config import compose_config
    from ssr_torch.app.runner import run

    cfg = compose_config([f"system={spec['config']}"] + spec["overrides"] + VALIDATE)
    run_dir = Path(spec["out"])
    res = run(cfg, run_dir)
    wall = time.perf_counter() - t0
    v = res.get("validation", {})
    row = {
        "case": spec["name"], "method": spec.get("method", "ssr"), "config": spec["config"],
        "overrides": spec["overrides"],
        "grid": res["grid_cells"], "cells": res["n_states"], "inputs": res["n_inputs"],
        "eps": res["eps"], "delta1": res.get("delta1", 0.0),
        "delta2": res.get("delta2_max", 0.0), "delta": res["delta_max"],
        "certified": res["certified"], "max": res["satisfaction_max"],
        "at": res["satisfaction_at"][0] if res["satisfaction_at"] else None,
        "safe_mean": safe_mean(run_dir, cfg), "iterations": res["iterations"],
        "slice_share": (slice_share(run_dir, cfg) if spec["config"].startswith("integrator")
                        else None),
        "converged": res.get("converged"), "imdp_backup": res.get("imdp_backup"),
        "mc_checks": v.get("checks"), "mc_violations": v.get("violations"),
        "seconds_run": res["seconds"]["total"], "seconds_process": wall,
        "seconds": {k: round(x, 3) for k, x in res["seconds"].items()},
        "peak_rss_gb": peak_mib() / 1024.0, "loadavg": loadavg(),
        "memory_estimate": res.get("memory"),
    }
    return row


def fmt_row(r: dict) -> str:
    name = f"{r['case']} ({r.get('method', 'ssr')})"
    if "error" in r:
        return f"| {name} | — | failed: {r['error'][:200]} |"
    at = r["at"]
    at_s = f"{at['value']:.4f} at {tuple(round(v, 2) for v in at['x'])}" if at else "—"
    mc = f"{r['mc_violations']}/{r['mc_checks']}"
    grid = "×".join(map(str, r["grid"]))
    how = f", {r['imdp_backup']}" if r.get("imdp_backup") else ""
    share = (f" (slice ≥ 0.8: {r['slice_share']:.3f})" if r.get("slice_share") is not None
             else "")
    return (f"| {name} | {grid} ({r['cells']:.2g}{how}) | {r['inputs']} | {r['eps']:.3g} | "
            f"{r['delta1']:.3g} + {r['delta2']:.3g} | {r['max']:.4f} | {at_s} | "
            f"{r['safe_mean']:.4f}{share} | {mc} | {r['seconds_process']:.1f} ({r['seconds_run']:.1f}) | "
            f"{r['peak_rss_gb']:.2f} | {PUBLISHED[r['published']]} |")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cases", nargs="*", default=list(CASES), choices=list(CASES))
    ap.add_argument("--quick", action="store_true", help="coarse grids (smoke run)")
    ap.add_argument("--imdp", action="store_true",
                    help="also run the IMDP route (certificate=imdp) on each case, on "
                         "IMDP_GRID's grid")
    ap.add_argument("--methods", nargs="*", default=None, choices=["ssr", "imdp"],
                    help="which routes to run (default: ssr, plus imdp with --imdp)")
    ap.add_argument("--timeout", type=float, default=900.0, help="seconds per case")
    ap.add_argument("--out", default=str(RESULTS / "arch_comp" / "arch_comp.json"))
    ap.add_argument("--runs", default=str(ROOT / "outputs" / "arch_comp"),
                    help="where each case's run directory goes")
    ap.add_argument("--worker", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.worker:
        print_row(worker(json.loads(args.worker)))
        return
    rows = []
    print("| case | grid (cells) | inputs | ε | δ1 + δ2 | certified max | value at x0 | "
          "mean over safe set | MC violations/checks | seconds end to end (in run) | "
          "peak RSS GB | published |")
    print("| --- " * 12 + "|")
    methods = args.methods or (["ssr", "imdp"] if args.imdp else ["ssr"])
    for name in args.cases:
      for method in methods:
        config, overrides, pub = CASES[name]
        overrides = list(overrides)
        if method == "imdp":
            overrides = [o for o in overrides if not o.startswith(
                ("grid.cells", "abstraction.eps2", "solver.snap"))]
            overrides += IMDP_GRID[config] + ["certificate=imdp"]
        if args.quick:
            overrides = [o for o in overrides if not o.startswith(("grid.cells", "abstraction.eps2",
                                                                   "solver.snap"))]
            overrides += QUICK[config]
        if method == "ssr":  # whatever the config's default certificate is
            overrides.append("certificate=ssr")
        spec = {"name": name, "method": method, "config": config, "overrides": overrides,
                "out": str(Path(args.runs) / f"{name}-{method}")}
        row = run_worker(__file__, "--worker", spec, timeout=args.timeout)
        if "failed" in row:
            row = {"case": name, "error": row["failed"]}
        row["published"] = pub
        row.setdefault("method", method)
        rows.append(row)
        print(fmt_row(row), flush=True)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    # merge: a row replaces the saved row of the same case and method, the others stay
    old = json.loads(out.read_text())["rows"] if out.exists() and not args.quick else []
    key = lambda r: (r["case"], r.get("method", "ssr"))  # noqa: E731
    new = {key(r) for r in rows}
    merged = [r for r in old if key(r) not in new] + rows
    out.write_text(json.dumps({"rows": merged, "published": PUBLISHED}, indent=1))
    print(f"saved {args.out}")


if __name__ == "__main__":
    main()
