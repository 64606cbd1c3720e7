"""Benchmark of a case study end to end: seconds per stage, peak memory.

    python experiments/benchmark_core.py [--repeats 3] [--out benchmark_core.json] [overrides ...]
    python experiments/benchmark_core.py --repeats 1 system=vanderpol     # Van der Pol 600×600

Runs the pipeline in-process (median over repeats, per stage) and once more as the real
``ssr-synth`` command (wall time including interpreter start-up and result files). Prints a
table and saves it as JSON. Extra arguments are hydra overrides (e.g. ``grid.cells=[300,300]``).
"""

from __future__ import annotations

import argparse
import json
import platform
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import torch
from omegaconf import OmegaConf

from ssr_torch.app.builders import abstraction_from_config
from ssr_torch.app.config import compose_config
from ssr_torch.pipeline import SolverOptions, synthesize

ROOT = Path(__file__).resolve().parents[1]


def once(cfg) -> dict:
    t0 = time.perf_counter()
    _, ab, _ = abstraction_from_config(cfg)
    res = synthesize(ab, SolverOptions(**OmegaConf.to_container(cfg.solver, resolve=True)))
    out = dict(res.seconds)
    out["pipeline_total"] = time.perf_counter() - t0
    out["iterations"] = res.solution.iterations
    out["per_sweep"] = out["value_iteration"] / max(1, res.solution.iterations)
    out["satisfaction_mean"] = float(res.solution.satisfaction.mean())
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--out", default="benchmark_core.json")
    ap.add_argument("overrides", nargs="*")
    args = ap.parse_args()
    cfg = compose_config(args.overrides)
    runs = [once(cfg) for _ in range(args.repeats)]
    stages = {k: statistics.median(r[k] for r in runs) for k in runs[0]}
    peak_mib = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0

    with tempfile.TemporaryDirectory() as tmp:
        t = time.perf_counter()
        proc = subprocess.run([sys.executable, str(ROOT / "experiments" / "synthesize.py"),
                               f"hydra.run.dir={tmp}/run", *args.overrides],
                              capture_output=True, text=True)
        cli_wall = time.perf_counter() - t
        if proc.returncode != 0:
            sys.exit(f"ssr-synth failed: {proc.stderr.strip()}")

    report = {
        "overrides": args.overrides,
        "grid_cells": OmegaConf.to_container(cfg.grid.cells),
        "backend": cfg.solver.backend,
        "dtype": cfg.solver.dtype,
        "threads": torch.get_num_threads(),
        "machine": f"{platform.processor() or platform.machine()}, torch {torch.__version__}",
        "median_seconds": stages,
        "peak_rss_mib": peak_mib,
        "cli_wall_seconds": cli_wall,
    }
    print(f"case study {cfg.system.name} {report['grid_cells']} backend={report['backend']} dtype={report['dtype']} "
          f"threads={report['threads']}")
    for k in ["spec", "stage1", "stage2", "stage1_stage2", "kernel", "labels", "value_iteration",
              "pipeline_total"]:
        if k in stages:
            print(f"  {k:<16} {stages[k]:8.3f} s")
    print(f"  {'sweeps':<16} {int(stages['iterations']):8d}   ({stages['per_sweep'] * 1e3:.2f} ms each)")
    print(f"  {'peak RSS':<16} {peak_mib:8.0f} MiB")
    print(f"  {'ssr-synth wall':<16} {cli_wall:8.3f} s  (start-up, synthesis, figures, run.rrd)")
    Path(args.out).write_text(json.dumps(report, indent=2) + "\n")
    print(f"saved {args.out}")


if __name__ == "__main__":
    main()
