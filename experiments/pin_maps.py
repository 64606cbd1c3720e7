"""Pin the maps of the README's commands, the case studies and every shipped config: the SHA-256
of each array of ``arrays.npz`` (satisfaction, value, policy, δ, …) and of the saved
controllers, so that a behaviour-preserving refactor can show it is one (issue 22: bit-identical
maps before and after).

    python experiments/pin_maps.py --write            # record experiments/results/pin_maps/pinned.json
    python experiments/pin_maps.py --check            # rerun every case, compare, exit 1 on a change
    python experiments/pin_maps.py --check --quick    # only the small cases (minutes)

Every case runs in its own process with ``run.threads=2`` (a reduction's order, hence its
last bit, may depend on the thread count), validation, tracking, the progress bar and the
``limits`` diagnostics off (none of them enters a map). The full cases are the README's main job,
the shipped defaults (``system=NAME``, its own grid and certificate), an interval MDP of Van der
Pol and best-of on the linear case study; the quick ones are small grids of every certificate,
backend and uncertainty kind. The pins were taken before the refactor of issue 22 (3e7bd59;
the overrides then used ``abstraction.method`` and ``abstraction.imdp_*``, and the quiet
settings ``solver.threads=2``, ``solver.limits=false``: the same settings as ``run.*`` now).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PINNED = ROOT / "experiments" / "results" / "pin_maps" / "pinned.json"
QUIET = ["validate.enabled=false", "tracking.enabled=false", "solver.progress=false",
         "run.limits=false", "run.threads=2"]

#: (name, overrides): small and fast (``--quick``)
QUICK = [
    ("linear-100-ssr-exact", "system=linear grid.cells=[100,100]"),
    ("linear-100-ssr-conv", "system=linear grid.cells=[100,100] solver.backend=conv solver.snap=2"),
    ("linear-60-ssr-dense", "system=linear grid.cells=[60,60] solver.backend=dense"),
    ("linear-80-ssr-float32", "system=linear grid.cells=[80,80] solver.dtype=float32"),
    ("linear-80-ssr-sweep", "system=linear grid.cells=[80,80] sweep.theta_radii=[0.0,0.05]"),
    ("linear-40-ssr-feedback", "system=linear grid.cells=[40,40] abstraction.interface=feedback"),
    ("linear-40-imdp", "system=linear grid.cells=[40,40] certificate=imdp"),
    ("linear-40-imdp-sort", "system=linear grid.cells=[40,40] certificate=imdp "
     "certificate.backup=sort solver.max_iter=100"),  # sort: minutes a 100 sweeps
    ("linear-40-imdp-dual", "system=linear grid.cells=[40,40] certificate=imdp "
     "certificate.backup=dual certificate.levels=4"),
    ("linear-40-imdp-quantum", "system=linear grid.cells=[40,40] certificate=imdp "
     "certificate.mean_quantum=0.5"),
    ("linear-40-best", "system=linear grid.cells=[40,40] certificate=best"),
    ("linear-40-imdp-sweep", "system=linear grid.cells=[40,40] certificate=imdp "
     "sweep.theta_radii=[0.0,0.05]"),
    ("vanderpol-40-ssr", "system=vanderpol grid.cells=[40,40] abstraction.eps2=0.3"),
    ("vanderpol-40-imdp", "system=vanderpol grid.cells=[40,40] certificate=imdp"),
    ("vanderpol-40-best", "system=vanderpol grid.cells=[40,40] certificate=best "
     "abstraction.eps2=0.3"),
    ("integrator2-30", "system=integrator2 grid.cells=[30,30]"),
    ("integrator3-10", "system=integrator3 grid.cells=[10,10,10]"),
    ("anaesthesia-8", "system=anaesthesia grid.cells=[8,8,8]"),
    ("bas4-20", "system=bas4 grid.cells=[20,20,6,6]"),
]

#: (name, overrides): the README's main job, the case studies and every shipped default
#: (minutes each)
FULL = [
    ("readme-main-job", ""),
    ("linear-default", "system=linear"),
    ("vanderpol-default", "system=vanderpol"),
    ("integrator2-default", "system=integrator2"),
    ("integrator3-default", "system=integrator3"),
    ("integrator4-default", "system=integrator4"),
    ("anaesthesia-default", "system=anaesthesia"),
    ("bas4-default", "system=bas4"),
    # (600², the case study's grid, took over an hour of bounds on the loaded 2-core machine)
    ("vanderpol-imdp-200", "system=vanderpol grid.cells=[200,200] certificate=imdp "
     "certificate.mean_quantum=1"),
    ("linear-best-150", "system=linear certificate=best"),
]

_CHILD = r"""
import hashlib, json, sys, tempfile
from pathlib import Path
import numpy as np
import ssr_torch
from ssr_torch.app.config import compose_config
cfg = compose_config(sys.argv[1:])
with tempfile.TemporaryDirectory() as d:
    ssr_torch.run(cfg, Path(d) / "run")
    out = {}
    for npz in sorted(Path(d).rglob("*.npz")):
        rel = npz.relative_to(Path(d) / "run").as_posix()
        with np.load(npz) as z:
            for k in sorted(z.files):
                a = np.ascontiguousarray(z[k])
                h = hashlib.sha256(str((a.dtype.str, a.shape)).encode() + a.tobytes()).hexdigest()
                out[f"{rel}:{k}"] = h[:20]
    res = json.loads((Path(d) / "run" / "result.json").read_text())
print(json.dumps({"hashes": out, "satisfaction_mean": res["satisfaction_mean"]}))
"""


def pin(overrides: str) -> dict:
    """{hashes: {npz:array → sha256[:20]}, satisfaction_mean, seconds} of one case, in a fresh
    process."""
    t = time.perf_counter()
    out = subprocess.run([sys.executable, "-c", _CHILD, *QUIET, *overrides.split()],
                         capture_output=True, text=True, cwd=tempfile.gettempdir())
    if out.returncode:
        raise RuntimeError(f"{overrides!r} failed:\n{out.stderr[-3000:]}")
    rec = json.loads(out.stdout.strip().splitlines()[-1])
    rec["seconds"] = round(time.perf_counter() - t, 1)
    return rec


def diff(old: dict, new: dict) -> list:
    """The arrays whose hashes differ (or that appear on one side only)."""
    a, b = old["hashes"], new["hashes"]
    return sorted(k for k in set(a) | set(b) if a.get(k) != b.get(k))


def _save(pinned: dict) -> None:
    """Write the pins with the commit they were taken at."""
    pinned["commit"] = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT,
                                      capture_output=True, text=True).stdout.strip()
    PINNED.parent.mkdir(parents=True, exist_ok=True)
    PINNED.write_text(json.dumps(pinned, indent=1, sort_keys=True) + "\n")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    g = ap.add_mutually_exclusive_group(required=True)
    g.add_argument("--write", action="store_true", help="record the pins")
    g.add_argument("--check", action="store_true", help="compare with the recorded pins")
    ap.add_argument("--quick", action="store_true", help="only the small cases")
    ap.add_argument("--case", action="append", help="only these case names (repeatable)")
    args = ap.parse_args(argv)
    cases = QUICK if args.quick else QUICK + FULL
    if args.case:
        cases = [c for c in QUICK + FULL if c[0] in args.case]
    pinned = json.loads(PINNED.read_text()) if PINNED.exists() else {"cases": {}}
    changed = []
    for name, overrides in cases:
        try:
            rec = pin(overrides)
        except RuntimeError as err:  # the others still run; the case counts as changed
            print(f"{name:28s} FAILED: {str(err)[-400:]}", flush=True)
            changed.append(name)
            continue
        rec["overrides"] = overrides
        if args.write:  # saved after each case: a stopped run keeps the cases done
            pinned["cases"][name] = rec
            _save(pinned)
            status = "pinned"
        else:
            old = pinned["cases"].get(name)
            bad = ["(not pinned)"] if old is None else diff(old, rec)
            status = "same" if not bad else "CHANGED: " + ", ".join(bad)
            if bad:
                changed.append(name)
        print(f"{name:28s} {rec['seconds']:7.1f} s  mean {rec['satisfaction_mean']:.6f}  {status}",
              flush=True)
    if changed:
        print(f"{len(changed)} case(s) changed: {', '.join(changed)}")
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
