"""Closed-loop simulation speed: steps per second of T parallel loops (controller + plant).

    python experiments/benchmark_closed_loop.py [--loops 100000] [--steps 50] [overrides ...]

Synthesizes the case study (default: the linear one), then times the refined controller
against M(θ) at a vertex of Θ. Prints loop-steps per second and saves JSON (``--out``).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch
from ssr_torch.app.builders import abstraction_from_config
from ssr_torch.app.config import compose_config
from ssr_torch.pipeline import SolverOptions, synthesize
from ssr_torch.refinement import Controller, simulate


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--loops", type=int, default=100_000)
    ap.add_argument("--steps", type=int, default=50)
    ap.add_argument("--out", default="benchmark_closed_loop.json")
    ap.add_argument("overrides", nargs="*")
    args = ap.parse_args()
    cfg = compose_config(args.overrides)
    system, ab, regions = abstraction_from_config(cfg)
    sol = synthesize(ab, SolverOptions(**cfg.solver)).solution
    ctl = Controller.from_abstraction(ab, sol, cfg.spec.formula, regions)
    rng = np.random.default_rng(0)
    x0 = torch.as_tensor(rng.uniform(ab.grid.lo, ab.grid.hi, size=(args.loops, ab.grid.dim)))
    theta = torch.as_tensor(system.theta_set.vertices[0])
    simulate(system, ctl, x0[:1000], theta, 2)  # warm-up
    t = time.perf_counter()
    tr = simulate(system, ctl, x0, theta, args.steps, seed=1)
    secs = time.perf_counter() - t
    rate = args.loops * args.steps / secs
    report = {"system": cfg.system.name, "grid": list(ab.grid.cells), "loops": args.loops,
              "steps": args.steps, "seconds": secs, "loop_steps_per_second": rate,
              "accepted_fraction": float(tr.accepted.float().mean()),
              "threads": torch.get_num_threads()}
    print(f"{cfg.system.name} {ab.grid.cells}: {args.loops} loops × {args.steps} steps in "
          f"{secs:.2f} s = {rate:.3g} loop-steps/s ({rate / args.loops:.1f} steps/s of all loops)")
    Path(args.out).write_text(json.dumps(report, indent=2) + "\n")


if __name__ == "__main__":
    main()
