"""SSR certificate vs interval-MDP certificate on the linear case study, in one process.

    python experiments/compare_methods.py [--cells 150] [--levels 16] [--method dual]
                                          [--threads 2] [--out compare_methods.json]

Both run on the same machine and thread count: the SSR route through
``ssr_torch.pipeline.build_abstraction`` / ``synthesize`` (exact backend, the defaults of
conf/system/linear.yaml) and the IMDP route through ``ssr_torch.imdp.synthesize_imdp``
(DESIGN §10). Prints seconds (abstraction, value iteration), sweeps, satisfaction max/mean
and the pointwise best of both (``best_of``), and saves them as JSON.
"""

from __future__ import annotations

import argparse
import json
import platform
import time

import numpy as np
import torch

from ssr_torch.grid import Grid
from ssr_torch.imdp import best_of, synthesize_imdp
from ssr_torch.pipeline import SolverOptions, build_abstraction, synthesize
from ssr_torch.spec import Box
from ssr_torch.systems import GaussianNoise, LinearParametricSystem, ParameterSet


def linear_case(n: int):
    """conf/system/linear.yaml on an n × n grid."""
    system = LinearParametricSystem(0.9 * np.eye(2), 0.7 * np.eye(2),
                                    GaussianNoise(0.5 * np.eye(2)),
                                    ParameterSet.box([-0.09] * 2, [0.09] * 2), [0, 0],
                                    [-1, -1], [1, 1])
    regions = {"p1": Box((4.0, -4.0), (10.0, 0.0)), "p2": Box((4.0, 0.0), (10.0, 4.0))}
    return system, Grid([-10, -10], [10, 10], (n, n)), "!p2 U p1", regions


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cells", type=int, default=150)
    ap.add_argument("--levels", type=int, default=16)
    ap.add_argument("--method", default="auto", choices=["auto", "sort", "dual"])
    ap.add_argument("--threads", type=int, default=None)
    ap.add_argument("--tol", type=float, default=1e-6)
    ap.add_argument("--out", default="compare_methods.json")
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    system, grid, formula, regions = linear_case(args.cells)

    t = time.perf_counter()
    ab = build_abstraction(system, grid, formula, regions, inputs_per_axis=3)
    t_ab = time.perf_counter() - t
    ssr = synthesize(ab, SolverOptions(tol=args.tol))
    t_ssr = ssr.solution.seconds
    s_ssr = ssr.solution.satisfaction[0].double().numpy()

    imdp = synthesize_imdp(system, grid, formula, regions, inputs_per_axis=3, tol=args.tol,
                           method=args.method, levels=args.levels)
    s_imdp = imdp.satisfaction_map.reshape(-1)
    best = best_of(ssr, imdp)

    report = {
        "grid_cells": [args.cells, args.cells], "inputs": 9, "threads": torch.get_num_threads(),
        "machine": f"{platform.processor() or platform.machine()}, torch {torch.__version__}",
        "ssr": {"abstraction_s": t_ab, "value_iteration_s": t_ssr,
                "sweeps": ssr.solution.iterations, "converged": ssr.solution.converged,
                "satisfaction_max": float(s_ssr.max()), "satisfaction_mean": float(s_ssr.mean())},
        "imdp": {"method": imdp.method, "levels": args.levels if imdp.method == "dual" else None,
                 "window": list(imdp.kernel.window), "bounds_s": imdp.seconds["bounds"],
                 "value_iteration_s": imdp.solution.seconds,
                 "sweeps": imdp.solution.iterations, "converged": imdp.solution.converged,
                 "rounding_margin": imdp.kernel.rounding_margin,
                 "satisfaction_max": float(s_imdp.max()),
                 "satisfaction_mean": float(s_imdp.mean())},
        "best_of": {"satisfaction_mean": float(best.satisfaction.mean()),
                    "imdp_cells": int(best.use_imdp.sum())},
        "value_iteration_ratio_imdp_over_ssr": imdp.solution.seconds / max(t_ssr, 1e-12),
    }
    print(json.dumps(report, indent=2))
    with open(args.out, "w") as fh:
        json.dump(report, fh, indent=2)


if __name__ == "__main__":
    main()
