"""Prepared GPU check: run this (and only this) when a GPU machine is lent.

    python experiments/gpu_check.py            # ~5 minutes on one H100
    python experiments/gpu_check.py --quick    # ~1 minute

1. the test suite's CUDA cases (device fixtures) must pass;
2. the benchmark table of experiments/benchmark.py on the GPU, in float32 and float64, for the
   benchmark sizes (conv backend everywhere, exact where it fits), saved as
   gpu_benchmark_float32.json / gpu_benchmark_float64.json (in $OUT when set);
3. the linear case study end to end with solver.device=cuda, checked against the CPU result.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def sh(cmd, **kw) -> int:
    print("$", " ".join(map(str, cmd)), flush=True)
    return subprocess.call(cmd, cwd=ROOT, **kw)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    args = ap.parse_args()
    import torch

    if not torch.cuda.is_available():
        sys.exit("no CUDA device: nothing to check")
    print(torch.cuda.get_device_name(0), "torch", torch.__version__, flush=True)
    out = Path(os.environ.get("OUT", "."))
    rc = sh([sys.executable, "-m", "pytest", "-q", "-k", "cuda", "tests"])
    grids = ["150", "600"] if args.quick else ["150", "600", "1000", "2000"]
    for dtype in ["float32", "float64"]:
        rc |= sh([sys.executable, "experiments/benchmark.py", "--device", "cuda", "--dtype", dtype,
                  "--grids", *grids, "--storm-grids", "--converge-seconds", "20",
                  "--exact-max-rows", "4e7", "--out", str(out / f"gpu_benchmark_{dtype}.json")])
    results = {}
    for dev in ["cpu", "cuda"]:
        run_dir = out / f"case_study_{dev}"
        rc |= sh([sys.executable, "experiments/synthesize.py", f"hydra.run.dir={run_dir}",
                  f"solver.device={dev}", "tracking.enabled=false"])
        results[dev] = json.loads((run_dir / "result.json").read_text())
    diff = abs(results["cpu"]["satisfaction_mean"] - results["cuda"]["satisfaction_mean"])
    print(f"case study: satisfaction mean cpu {results['cpu']['satisfaction_mean']:.6f} "
          f"cuda {results['cuda']['satisfaction_mean']:.6f} (|Δ| = {diff:.1e}); "
          f"VI seconds cpu {results['cpu']['seconds']['value_iteration']:.3f} "
          f"cuda {results['cuda']['seconds']['value_iteration']:.3f}")
    rc |= int(diff > 1e-9)
    sys.exit(rc)


if __name__ == "__main__":
    main()
