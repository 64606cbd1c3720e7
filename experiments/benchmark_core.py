"""Benchmark of a case study end to end: seconds per stage, peak memory.

    python experiments/benchmark_core.py [--repeats 3] [--out benchmark_core.json] [overrides ...]
    python experiments/benchmark_core.py --repeats 1 system=vanderpol     # Van der Pol 600×600

Runs the pipeline in-process (median over repeats, per stage) and once more as the real
``ssr-synth`` command (wall time including interpreter start-up and result files: the app's
``main`` in a fresh process, by the experiments' worker harness, ``experiments/harness.py``).
Prints a table and saves it as JSON, with the load averages at the start of both parts. Extra
arguments are hydra overrides (e.g. ``grid.cells=[300,300]``); the quickest run is
``--repeats 1 grid.cells=[40,40]``.
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import sys
import tempfile
import time
from pathlib import Path

import torch
from omegaconf import OmegaConf

sys.path.insert(0, str(Path(__file__).resolve().parent))  # the shared harness, also when imported
from harness import loadavg, peak_mib, print_row, run_worker  # noqa: E402

from ssr_torch.app.builders import abstraction_from_config  # noqa: E402
from ssr_torch.app.config import compose_config  # noqa: E402
from ssr_torch.pipeline import SolverOptions, synthesize  # noqa: E402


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


def cli_worker(job: dict) -> dict:
    """The ``ssr-synth`` command in this (fresh) process: its ``main`` on ``job["argv"]``, as
    ``experiments/synthesize.py`` runs it; a failure exits non-zero with its one-line error."""
    from ssr_torch.app.synth import main as ssr_synth

    sys.argv = ["ssr-synth", *job["argv"]]
    ssr_synth()
    return {"ok": True}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--out", default="benchmark_core.json")
    ap.add_argument("--cli-worker", help=argparse.SUPPRESS)
    ap.add_argument("overrides", nargs="*")
    args = ap.parse_args()
    if args.cli_worker:
        print_row(cli_worker(json.loads(args.cli_worker)))
        return
    cfg = compose_config(args.overrides)
    load = loadavg()
    runs = [once(cfg) for _ in range(args.repeats)]
    stages = {k: statistics.median(r[k] for r in runs) for k in runs[0]}
    peak = peak_mib()

    with tempfile.TemporaryDirectory() as tmp:
        row = run_worker(__file__, "--cli-worker",
                         {"argv": [f"hydra.run.dir={tmp}/run", *args.overrides]})
        if "failed" in row:
            sys.exit(f"ssr-synth failed: {row['failed']}")
        cli_wall = row["wall_s"]

    report = {
        "overrides": args.overrides,
        "grid_cells": OmegaConf.to_container(cfg.grid.cells),
        "backend": cfg.solver.backend,
        "dtype": cfg.solver.dtype,
        "threads": torch.get_num_threads(),
        "machine": f"{platform.processor() or platform.machine()}, torch {torch.__version__}",
        "median_seconds": stages,
        "peak_rss_mib": peak,
        "cli_wall_seconds": cli_wall,
        "loadavg": load,
        "cli_loadavg": row["loadavg"],
    }
    print(f"case study {cfg.system.name} {report['grid_cells']} backend={report['backend']} dtype={report['dtype']} "
          f"threads={report['threads']}")
    for k in ["spec", "stage1", "stage2", "stage1_stage2", "kernel", "labels", "value_iteration",
              "pipeline_total"]:
        if k in stages:
            print(f"  {k:<16} {stages[k]:8.3f} s")
    print(f"  {'sweeps':<16} {int(stages['iterations']):8d}   ({stages['per_sweep'] * 1e3:.2f} ms each)")
    print(f"  {'peak RSS':<16} {peak:8.0f} MiB")
    print(f"  {'ssr-synth wall':<16} {cli_wall:8.3f} s  (start-up, synthesis, figures, run.rrd)")
    Path(args.out).write_text(json.dumps(report, indent=2) + "\n")
    print(f"saved {args.out}")


if __name__ == "__main__":
    main()
