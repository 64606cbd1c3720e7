"""The value of data (issue 13, DESIGN §11): certificates on Θ̂ learned from N transitions.

For the linear case study (θ* = (0.03, −0.02)) and Van der Pol (θ* = 1.1): simulate N one-step
transitions (random states in X, random inputs in U), fit θ̂, build the χ² ellipsoids at
α = 0.05 and 0.01 (one abstraction, one batched value iteration per N: the sets share θ0 = θ̂
and the kernel) and record the certified mean satisfaction and the value at a named initial
state, next to the map for Θ = {θ*} (the limit N → ∞). Then coverage: 500 repetitions of the
learning at N = 100 (fraction with θ* ∈ Θ̂), and the Monte Carlo check of one certificate at θ*.

    python experiments/value_of_data.py --out results/value_of_data [--quick]

Writes value_of_data_<case>.json, value_of_data.png, coverage.json. Grids are coarse by default
(--cells-linear, --cells-vdp); the JSON records the grids used.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import time
from pathlib import Path

import numpy as np
import torch

from ssr_torch import SsrOptions, Grid, ParameterSet, SolverOptions, build_abstraction, \
    make_regions
from ssr_torch.pipeline import synthesize
from ssr_torch.app.builders import plain, system_from_config
from ssr_torch.app.config import compose_config
from ssr_torch.learn import confidence_sets, fit, simulate_transitions
from ssr_torch.refinement import Controller, clopper_pearson_upper, monte_carlo_check
from ssr_torch.synthesis import robust_value_iteration

CASES = {
    # x0s: named initial states (the plot shows the first with a positive value for Θ = {θ*})
    "linear": dict(overrides=["system=linear"], theta_star=[0.03, -0.02],
                   x0s=[[0.0, 0.0], [6.0, -6.0]]),
    "vanderpol": dict(overrides=["system=vanderpol"], theta_star=[1.1],
                      x0s=[[-1.0, 1.0], [1.0, 0.0], [1.5, -0.5]]),
}
ALPHAS = (0.05, 0.01)


def setting(case: str, cells):
    cfg = compose_config(CASES[case]["overrides"] + [f"grid.cells=[{cells},{cells}]"])
    system = system_from_config(cfg)
    grid = Grid(plain(cfg.grid.lo), plain(cfg.grid.hi), plain(cfg.grid.cells))
    regions = make_regions(plain(cfg.spec.regions), system.output_dim)
    return cfg, system, grid, regions


def solve(cfg, system, grid, regions, theta_sets):
    """Abstraction + batched value iteration for Θ's sharing θ0 = system.theta0."""
    solver = SolverOptions(**plain(cfg.solver))
    ab = build_abstraction(system, grid, cfg.spec.formula, regions,
                           inputs_per_axis=plain(cfg.grid.inputs_per_axis),
                           options=SsrOptions(**plain(cfg.abstraction)), solver=solver,
                           theta_sets=theta_sets)
    return ab, synthesize(ab, solver).solution, solver


def summary(ab, sol, x0s):
    sat = sol.satisfaction.cpu().double().numpy()  # [B, cells]
    cells = ab.grid.locate(torch.as_tensor(x0s, dtype=torch.float64)).tolist()
    return [{"delta1": float(ab.delta1[b]), "satisfaction_mean": float(sat[b].mean()),
             "value_at_x0s": [float(sat[b, c]) for c in cells]} for b in range(sat.shape[0])]


def value_of_data(case, cells, ns, seed):
    cfg, system, grid, regions = setting(case, cells)
    th_star = np.asarray(CASES[case]["theta_star"])
    x0 = CASES[case]["x0s"]
    lo, hi = plain(cfg.grid.lo), plain(cfg.grid.hi)
    rows = []
    point = ParameterSet.box(th_star, th_star)
    limit_sys = dataclasses.replace(system, theta_set=point, theta0=th_star)
    t = time.perf_counter()
    ab, sol, _ = solve(cfg, limit_sys, grid, regions, None)
    limit = summary(ab, sol, x0)[0]
    print(f"{case}: Θ = {{θ*}}: mean {limit['satisfaction_mean']:.4f}, S(x0s) "
          f"{limit['value_at_x0s']} ({time.perf_counter() - t:.1f} s)", flush=True)
    for N in ns:
        t = time.perf_counter()
        data, _ = simulate_transitions(system, th_star, N, lo, hi, seed=seed + N)
        est = fit(data, system)
        sets = confidence_sets(est, ALPHAS)
        sys_ = dataclasses.replace(system, theta_set=sets[0], theta0=sets[0].center)
        ab, sol, _ = solve(cfg, sys_, grid, regions, sets)
        for a, ts, s in zip(ALPHAS, sets, summary(ab, sol, x0)):
            rows.append(dict(N=N, alpha=a, theta_hat=est.theta_hat.tolist(),
                             contains_theta_star=bool(ts.contains(th_star, tol=0.0)),
                             radius2=ts.radius2, **s))
            print(f"{case}: N = {N:6d}, α = {a}: δ1 {s['delta1']:.4f}, mean "
                  f"{s['satisfaction_mean']:.4f}, S(x0s) {np.round(s['value_at_x0s'], 4).tolist()}, θ* ∈ Θ̂: "
                  f"{rows[-1]['contains_theta_star']} ({time.perf_counter() - t:.1f} s)", flush=True)
    return {"grid_cells": [cells, cells], "x0s": x0, "theta_star": th_star.tolist(),
            "eps2": plain(cfg.abstraction.eps2), "limit": limit, "rows": rows}


def coverage(case, reps, N, seed):
    _, system, _, _ = setting(case, 10)
    th_star = np.asarray(CASES[case]["theta_star"])
    cfg = compose_config(CASES[case]["overrides"])
    lo, hi = plain(cfg.grid.lo), plain(cfg.grid.hi)
    hits = np.zeros(len(ALPHAS), dtype=int)
    for r in range(reps):
        data, _ = simulate_transitions(system, th_star, N, lo, hi, seed=seed + r)
        sets = confidence_sets(fit(data, system), ALPHAS)
        hits += [ts.contains(th_star, tol=0.0) for ts in sets]
    out = []
    for a, h in zip(ALPHAS, hits):
        from scipy.stats import beta
        cp_lo = float(beta.ppf(0.025, h, reps - h + 1)) if h > 0 else 0.0
        out.append(dict(alpha=a, N=N, repetitions=reps, covered=int(h), fraction=h / reps,
                        binomial_se=math.sqrt(a * (1 - a) / reps),
                        clopper_pearson_95=[cp_lo, float(clopper_pearson_upper(h, reps, 0.025))]))
    return out


def monte_carlo_at_theta_star(case, cells, N, seed, horizon=20):
    """Learn Θ̂ (α = 0.05) from N transitions, synthesise, simulate the closed loop at θ*.

    The data seed is the first ≥ ``seed`` whose Θ̂ holds θ*: the certificate's statement is
    conditional on that event (probability ≥ 1 − α, see the coverage run)."""
    cfg, system, grid, regions = setting(case, cells)
    th_star = np.asarray(CASES[case]["theta_star"])
    for s in range(seed, seed + 100):
        data, _ = simulate_transitions(system, th_star, N, plain(cfg.grid.lo),
                                       plain(cfg.grid.hi), seed=s)
        ts = confidence_sets(fit(data, system), [0.05])[0]
        if ts.contains(th_star, tol=0.0):
            break
    sys_ = dataclasses.replace(system, theta_set=ts, theta0=ts.center)
    ab, sol, _ = solve(cfg, sys_, grid, regions, None)
    dfa = ab.dfa
    solH = robust_value_iteration(ab.kernel, ab.successors, torch.tensor(dfa.accepting),
                                  ab.delta[:1], initial=dfa.initial, sink=dfa.sink, tol=0.0,
                                  max_iter=horizon, policy=sol.policy[:1])
    ctl = Controller.from_abstraction(ab, sol, cfg.spec.formula, regions)
    res = monte_carlo_check(sys_, ctl, solH.satisfaction[0].cpu().double().numpy(),
                            th_star[None], horizon=horizon, cells=20, trajectories=500,
                            inside=[bool(ts.contains(th_star, tol=0.0))])
    keep = {f"mc_{k}": v for k, v in res.items() if isinstance(v, (int, float, bool, str))}
    return dict(case=case, N=N, alpha=0.05, data_seed=s, grid_cells=[cells, cells], horizon=horizon,
                theta_star_in_set=bool(ts.contains(th_star, tol=0.0)), **keep)


def plot(results, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, len(results), figsize=(5 * len(results), 7), squeeze=False)
    for j, (case, res) in enumerate(results.items()):
        lim = res["limit"]["value_at_x0s"]
        p = next((i for i, v in enumerate(lim) if v > 0), 0)
        get = [lambda r: r["satisfaction_mean"], lambda r: r["value_at_x0s"][p]]
        for i in range(2):
            ax = axes[i, j]
            for a in ALPHAS:
                rows = [r for r in res["rows"] if r["alpha"] == a]
                ax.semilogx([r["N"] for r in rows], [get[i](r) for r in rows], "o-",
                            label=f"Θ̂, 1 − α = {1 - a:g}")
            ax.axhline(get[i](res["limit"]), color="k", ls="--", label="Θ = {θ*}")
            ax.set_xlabel("N transitions")
            ax.set_ylabel("certified mean S" if i == 0 else f"certified S(x0), x0 = {res['x0s'][p]}")
            ax.set_title(f"{case} ({res['grid_cells'][0]}² cells)")
            ax.set_ylim(0, 1.02)
            ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", default="results/value_of_data")
    ap.add_argument("--cells-linear", type=int, default=100)
    ap.add_argument("--cells-vdp", type=int, default=200)
    ap.add_argument("--ns", type=int, nargs="+", default=[10, 100, 1000, 10000, 100000])
    ap.add_argument("--reps", type=int, default=500)
    ap.add_argument("--cases", nargs="+", default=list(CASES))
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--skip-value", action="store_true")
    ap.add_argument("--skip-coverage", action="store_true")
    args = ap.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    cells = {"linear": args.cells_linear, "vanderpol": args.cells_vdp}
    if not args.skip_coverage:
        cov = {c: coverage(c, args.reps, 100, args.seed) for c in args.cases}
        for c, rows in cov.items():
            for r in rows:
                print(f"coverage {c} α = {r['alpha']}: {r['covered']}/{r['repetitions']} = "
                      f"{r['fraction']:.3f} (1 − α = {1 - r['alpha']:g}, SE {r['binomial_se']:.3f})")
        mc = monte_carlo_at_theta_star("linear", cells["linear"], 100, args.seed)
        print("Monte Carlo at θ*:", mc, flush=True)
        (out / "coverage.json").write_text(json.dumps({"coverage": cov, "monte_carlo": mc}, indent=2))
    if args.skip_value:
        return
    for c in args.cases:  # one JSON per case; the figure shows every case computed so far
        res = value_of_data(c, cells[c], args.ns, args.seed)
        (out / f"value_of_data_{c}.json").write_text(json.dumps(res, indent=2))
    results = {c: json.loads((out / f"value_of_data_{c}.json").read_text())
               for c in CASES if (out / f"value_of_data_{c}.json").exists()}
    plot(results, out / "value_of_data.png")
    print(f"wrote {out}: value_of_data_*.json, value_of_data.png, coverage.json")

if __name__ == "__main__":
    main()
