"""The ε–δ trade-off of stage 2: sweep ε2, plot δ2 (max, mean) and the satisfaction bound at the
case study's ``tracking.points``, with and without the feedback interface.

    python experiments/tradeoff.py [--out tradeoff] [overrides ...] [--eps2 0.2 0.4 0.8 1.2]
    python experiments/tradeoff.py system=vanderpol grid.cells=[300,300] solver.snap=2 --eps2 0.1 0.2

Writes OUT/tradeoff.png, OUT/tradeoff.json and OUT/tradeoff.rrd (one time series per
interface, on the timeline ``eps2_index``). ε2 values that the grid cannot support (below its
rounding error) are skipped with a message.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch
from ssr_torch.app.builders import abstraction_from_config
from ssr_torch.app.config import compose_config
from ssr_torch.errors import InputError
from ssr_torch.pipeline import SolverOptions, synthesize


def point_values(ab, sat, points):
    out = []
    for p in points:
        cell = int(ab.grid.locate(torch.as_tensor([p], dtype=torch.float64))[0])
        out.append(float(sat[cell]) if cell >= 0 else float("nan"))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--eps2", type=float, nargs="+", default=None)
    ap.add_argument("--out", type=Path, default=Path("tradeoff"))
    ap.add_argument("--no-feedback", action="store_true")
    ap.add_argument("overrides", nargs="*")
    args = ap.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    base = compose_config(args.overrides)
    eps_list = args.eps2 or ([0.2, 0.4, 0.6, 0.8, 1.0, 1.2, 1.5] if base.system.name == "linear"
                             else [0.06, 0.08, 0.1, 0.15, 0.2, 0.3])
    interfaces = ["direct"] if args.no_feedback else ["direct", "feedback"]
    points = [list(p) for p in (base.tracking.points or [])]
    rows = []
    for iface in interfaces:
        for e in eps_list:
            cfg = compose_config(args.overrides + [f"abstraction.eps2={e}",
                                                   f"abstraction.interface={iface}"])
            try:
                system, ab, _ = abstraction_from_config(cfg)
            except InputError as err:
                print(f"{iface:8s} ε2 = {e:g}: skipped ({err})")
                continue
            sol = synthesize(ab, SolverOptions(**cfg.solver)).solution
            d2 = (ab.bounds[0].delta2 if ab.bounds is not None else
                  torch.tensor([[ab.stage2.delta2]])).double()
            sat = sol.satisfaction[0].double()
            d1 = (ab.bounds[0].delta1 if ab.bounds is not None else
                  torch.tensor([[float(ab.delta1[0])]])).double()
            row = {"interface": iface, "eps2": e, "eps2_used": float(ab.eps),
                   "delta1_mean": float(d1.mean()), "delta2_min": float(d2.min()),
                   "delta2_max": float(d2.max()), "delta2_mean": float(d2.mean()),
                   "satisfaction_max": float(sat.max()), "satisfaction_mean": float(sat.mean()),
                   "satisfaction_at": point_values(ab, sat, points),
                   "seconds": round(sum(ab.seconds.values()), 2)}
            rows.append(row)
            print(f"{iface:8s} ε2 = {e:<5g} (used {row['eps2_used']:.4g}) δ1 mean "
                  f"{row['delta1_mean']:.4f} δ2 min/mean/max {row['delta2_min']:.4f}/"
                  f"{row['delta2_mean']:.4f}/{row['delta2_max']:.4f}  S max "
                  f"{row['satisfaction_max']:.4f} mean {row['satisfaction_mean']:.4f}  "
                  f"S at points {np.round(row['satisfaction_at'], 4).tolist()}")
    (args.out / "tradeoff.json").write_text(json.dumps({"points": points, "rows": rows}, indent=2))
    _plot(args.out / "tradeoff.png", rows, points)
    _record(args.out / "tradeoff.rrd", rows)
    print(f"wrote {args.out}/tradeoff.png, tradeoff.json, tradeoff.rrd")


def _plot(path, rows, points) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (a1, a2) = plt.subplots(1, 2, figsize=(11, 4))
    for iface in sorted({r["interface"] for r in rows}):
        rr = [r for r in rows if r["interface"] == iface]
        e = [r["eps2"] for r in rr]
        a1.plot(e, [r["delta2_max"] for r in rr], "-o", label=f"δ2 max ({iface})")
        a1.plot(e, [r["delta2_mean"] for r in rr], "--s", label=f"δ2 mean ({iface})")
        a2.plot(e, [r["satisfaction_mean"] for r in rr], "-o", label=f"mean ({iface})")
        for i, p in enumerate(points):
            a2.plot(e, [r["satisfaction_at"][i] for r in rr], ":^", label=f"x0 = {p} ({iface})")
    a1.set_xlabel("ε2")
    a1.set_ylabel("δ2")
    a1.legend(fontsize=7)
    a2.set_xlabel("ε2")
    a2.set_ylabel("satisfaction lower bound")
    a2.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _record(path, rows) -> None:
    import rerun as rr

    rec = rr.RecordingStream("ssr_torch_tradeoff")
    rec.save(str(path))
    for iface in sorted({r["interface"] for r in rows}):
        for i, r in enumerate([r for r in rows if r["interface"] == iface]):
            rec.set_time("eps2_index", sequence=i)
            for key in ("eps2", "delta2_max", "delta2_mean", "satisfaction_mean"):
                rec.log(f"tradeoff/{iface}/{key}", rr.Scalars(float(r[key])))
    rec.flush()
    rec.disconnect()


if __name__ == "__main__":
    main()
