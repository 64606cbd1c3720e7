"""Regenerate the paper's figures from the configs, as PNGs.

    python experiments/paper_figures.py [--out figures] [--quick]

Fig. 1: satisfaction map of the linear case study (`system=linear`, 150×150);
Figs. 2–3: Van der Pol δ1 and δ2 maps and satisfaction map (`system=vanderpol`, 600×600), with
the sound cell-wise δ1; `--pointwise` adds the paper's centre-only δ1 (not a certificate).
`--quick` uses coarser grids (a smoke test). Each run's full results stay in OUT/runs/.
"""

from __future__ import annotations

import argparse
import shutil
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

FIGURES = {
    "fig1_linear_satisfaction.png": ("linear", "satisfaction.png"),
    "fig2_vanderpol_delta1.png": ("vanderpol", "delta1.png"),
    "fig2_vanderpol_delta2.png": ("vanderpol", "delta2.png"),
    "fig3_vanderpol_satisfaction.png": ("vanderpol", "satisfaction.png"),
}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path("figures"))
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--pointwise", action="store_true")
    args = ap.parse_args()
    runs = {
        "linear": ["system=linear"] + (["grid.cells=[100,100]"] if args.quick else []),
        "vanderpol": ["system=vanderpol"] + (["grid.cells=[200,200]"] if args.quick else []),
    }
    if args.pointwise:
        runs["vanderpol_pointwise"] = runs["vanderpol"] + ["abstraction.delta1_mode=pointwise"]
        FIGURES["fig2_vanderpol_delta1_pointwise.png"] = ("vanderpol_pointwise", "delta1.png")
        FIGURES["fig3_vanderpol_satisfaction_pointwise.png"] = ("vanderpol_pointwise",
                                                                "satisfaction.png")
    args.out.mkdir(parents=True, exist_ok=True)
    for name, overrides in runs.items():
        run_dir = args.out / "runs" / name
        cmd = [sys.executable, str(ROOT / "experiments" / "synthesize.py"),
               f"hydra.run.dir={run_dir}", *overrides]
        print("$", " ".join(cmd), flush=True)
        if subprocess.call(cmd) != 0:
            sys.exit(f"run {name} failed")
    for fig, (run, png) in FIGURES.items():
        shutil.copyfile(args.out / "runs" / run / png, args.out / fig)
        print("wrote", args.out / fig)


if __name__ == "__main__":
    main()
