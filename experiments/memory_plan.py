"""The memory plan against the measured peak: each case in a fresh process, the estimate the run
checks before it allocates (DESIGN §6) beside the peak resident memory above the process's
baseline (VmHWM, what ``/usr/bin/time -v`` reports), per stage.

    python experiments/memory_plan.py                 # the default cases, a table
    python experiments/memory_plan.py --case "system=linear grid.cells=[1000,1000] solver.backend=exact"
    python experiments/memory_plan.py --json out.json

The SSR route's estimate is :func:`ssr_torch.pipeline.estimate_bytes`; the IMDP route's
(``certificate=imdp``) the larger of its transition bounds' (:func:`ssr_torch.imdp.bounds_bytes`)
and its iteration's plan (:func:`ssr_torch.imdp.plan_backup`). Linux only (reads /proc/self/status).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

#: (label, overrides): sizes where the run's arrays dominate the interpreter's baseline
CASES = [
    ("linear 1000² exact", "system=linear grid.cells=[1000,1000] solver.backend=exact"),
    ("linear 1000² conv", "system=linear grid.cells=[1000,1000] solver.backend=conv"),
    ("linear 60² dense", "system=linear grid.cells=[60,60] solver.backend=dense"),
    ("vanderpol 600² conv", "system=vanderpol grid.cells=[600,600]"),
    ("linear 600² imdp", "system=linear grid.cells=[600,600] certificate=imdp"),
]

_CHILD = r"""
import json, sys
import torch
from ssr_torch import memory
from ssr_torch.app import builders, config
from ssr_torch.options import SolverOptions
torch.set_num_threads(2)
cfg = config.compose_config(["solver.progress=false", "solver.max_iter=3"] + sys.argv[1:])
memory.release_freed()
base = memory.resident_bytes()
if cfg.certificate.method == "imdp":
    system, _, _ = builders.uncertainty_from_config(cfg)
    grid = builders.grid_from_config(cfg)
    regions = builders.regions_from_config(cfg, system.output_dim)
    res = builders.imdp_from_config(cfg, system, grid, regions,
                                    SolverOptions(**builders.plain(cfg.solver)))
    stages = {"bounds": res.estimate_bytes if res.estimate_bytes > res.plan.bytes else 0,
              "value_iteration": res.plan.bytes}
    estimate, peaks = res.estimate_bytes, res.peaks
else:
    from ssr_torch.pipeline import synthesize
    system, ab, _ = builders.abstraction_from_config(cfg)
    res = synthesize(ab, SolverOptions(**builders.plain(cfg.solver)))
    estimate, stages, peaks = ab.estimate_bytes, ab.estimate_stages, res.peaks
print(json.dumps({"baseline": base, "peak": memory.peak_bytes() - base, "estimate": estimate,
                  "stages": stages, "peaks": {k: v - base for k, v in peaks.items()}}))
"""


def measure(overrides: str) -> dict:
    """One case in a fresh interpreter: {baseline, peak (above it), estimate, stages, peaks}."""
    out = subprocess.run([sys.executable, "-c", _CHILD, *overrides.split()], check=True,
                         capture_output=True, text=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--case", action="append", help="overrides of one case (repeatable)")
    ap.add_argument("--json", type=Path, help="write the measurements here")
    args = ap.parse_args(argv)
    cases = [(c, c) for c in args.case] if args.case else CASES
    rows = []
    gib = 2.0 ** 30
    print(f"{'case':28s} {'estimate':>9s} {'peak':>9s} {'ratio':>6s}  stage of the peak")
    for label, overrides in cases:
        m = measure(overrides)
        top = max(m["peaks"], key=m["peaks"].get) if m["peaks"] else "?"
        ratio = m["estimate"] / m["peak"]
        print(f"{label:28s} {m['estimate'] / gib:8.3f}G {m['peak'] / gib:8.3f}G {ratio:6.2f}  "
              f"{top}")
        rows.append(dict(m, case=label, overrides=overrides, ratio=ratio))
    if args.json:
        args.json.write_text(json.dumps(rows, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
