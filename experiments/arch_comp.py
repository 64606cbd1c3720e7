"""ARCH-COMP stochastic benchmarks, every row the package can pose, against the published numbers
(issues 12, 23, 24).

    python experiments/arch_comp.py                        # every case, SSR (about 20 min, 2 cores)
    python experiments/arch_comp.py --cases ic2 bas4       # some of them
    python experiments/arch_comp.py --quick                # coarse grids (a smoke run, ~1 min)
    python experiments/arch_comp.py --imdp                 # also the IMDP route (about 1 h more)
    python experiments/arch_comp.py --methods imdp --cases bas4 bas4-param   # IMDP rows only
    python experiments/arch_comp.py --all                  # every case × every route (~2 h)
    python experiments/arch_comp.py --methods openloop     # the open-loop rows (a few minutes)
    python experiments/arch_comp.py --table-only           # docs/arch-comp.md from the JSON

Each case runs ``ssr_torch.app.runner.run`` on its ``conf/system/*.yaml`` (plus overrides) in its
own process, with the Monte Carlo check enabled; an IMDP row is the same with
``certificate=imdp`` on the grid of ``IMDP_GRID``, so that its seconds (end to end, composing
the config to the last result file) and its peak RSS are its own. Per case: grid, inputs, ε, δ,
the certified maximum, the value at the named initial state (``tracking.points``), the mean
over the cells whose centre lies in the safe set (over the grid where the specification has no
``safe`` region), the slice metric of the integrator chain, the Monte Carlo check, seconds, peak
memory, the load, the commit, the reading of the benchmark's definition it follows and the
published numbers. A ``best`` row is ``certificate=best`` on the IMDP row's grid; an
``openloop`` row (linear Gaussian plants with timed specifications only) is
``certificate=openloop`` on ``OPENLOOP_GRID``'s cells (the chain's slice, BAS's x0). A row still
running after ``--timeout`` seconds is asked to stop (SIGTERM: it keeps the sound iterate it
has, marked "stopped at the time limit"); one that does not answer within ``--grace`` more
seconds keeps its failure reason. Prints a Markdown table, saves JSON (``--out``, default
``experiments/results/arch_comp/arch_comp.json``, merged row by row with the saved one;
``--quick`` writes ``arch_comp_quick.json`` instead) and writes the docs' table
``docs/arch-comp.md`` from the merged JSON (``--table``; not with ``--quick``).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Dict

sys.path.insert(0, str(Path(__file__).resolve().parent))  # the shared harness, also when imported
from harness import RESULTS, ROOT, loadavg, peak_mib, print_row, run_worker  # noqa: E402

#: the docs page the table goes to (generated: edit this script, not the page)
TABLE = ROOT / "docs" / "arch-comp.md"

#: published results (ARCH-COMP 2019/2020 stochastic category reports), quoted as given there
PUBLISHED = {
    "integrator": "SReachTools 0.9999 (open loop, a lower bound), 5.1 s (n = 2) – 12.0 s (n = 7); "
                  "share of the slice certified ≥ 0.8: 0.629 / 0.596 / 0.587 / 0.586 "
                  "(n = 2 / 3 / 4 / 5)",
    "bas4": "StocHy ≥ 0.99 (0.43 s); AMYTISS 0.99 (0.16 s); SReachTools 0.9978 (open loop, "
            "2.4 s: the largest lower bound on the slice x3 = x4 = 20 of the initial states, "
            "and 0.969 of that slice certified ≥ 0.8: case bas4-slice)",
    "anaesthesia": "none for this reading (the 2019 report's tools read the noise otherwise: "
                   "StocHy ≥ 0.994, 85.8 s, with G = 5 I; AMYTISS 0.99982, 2.3 s, with "
                   "covariance 0.2 I and another B; SReachTools 0.9999 through B, the next "
                   "table)",
    "anaesthesia_input_noise": "SReachTools 0.9999 (open loop, the largest lower bound over "
                               "the safe set, 7.9 s) and 0.704 of the safe set certified "
                               "≥ 0.99 (the volume of its polytope)",
    "patrol_robot": "none published (IntervalMDPAbstractions.jl poses it on 40² cells, 21² "
                    "inputs, horizon 10; IMPaCT 2025 a variant)",
    "package_delivery": "none published (IMPaCT 2025 and SySCoRe pose variants)",
    "vanderpol_arch": "none published (IntervalMDPAbstractions.jl poses a variant on 50² cells)",
    "vanderpol_2020": "none published (ARCH-COMP20: SReachTools, AMYTISS ran variants)",
    "bas7": "(ε, δ)-abstraction with truncated noise > 0.9994 (0.51 s); SReachTools 0.9999 "
            "(open loop); IMPaCT: 107 163 states, 92 GB, 3.5 h for the bounds alone",
}

#: the sources of PUBLISHED
SOURCES = {
    "integrator": "ARCH-COMP19 stochastic report, Tables 8–10",
    "bas4": "ARCH-COMP19 stochastic report, Tables 8–10; SReachTools: ARCH-COMP20, "
            "`sreachtools/ARCH2020` `code/buildingAutomationSystem4D.m` and its results table",
    "anaesthesia": "ARCH-COMP19 stochastic report, Tables 8–10; natchi92/stochy "
                   "`Main_ARCH.cpp`; pFaces-AMYTISS `examples/arch20_artifact`",
    "anaesthesia_input_noise": "ARCH-COMP20, `sreachtools/ARCH2020` "
                               "`code/automatedAnesthesiaDelivery3D.m` and its results table",
    "patrol_robot": "ArchCompStochasticModels.jl `patrol_robot.jl`",
    "package_delivery": "ArchCompStochasticModels.jl `package_delivery.jl`",
    "vanderpol_arch": "ArchCompStochasticModels.jl `van_der_pol.jl`",
    "vanderpol_2020": "ArchCompStochasticModels.jl `van_der_pol.jl` (the 2020 docstring)",
    "bas7": "ARCH-COMP19 stochastic report, Table 10; ARCH-COMP20 SReachTools; IMPaCT 2025",
}

#: the reading of each benchmark's definition the config follows (its header has the details)
READINGS = {
    "integrator": "covariance 0.01 I, τ = 0.1, N = 5, safe [−10, 10]ⁿ, target [−8, 8]ⁿ "
                  "(ARCH-COMP19)",
    "bas4": "Σ_w a gain, σ = 0.0774 on the zones (ARCH-COMP19, SReachTools, SySCoRe)",
    "anaesthesia": "covariance 10⁻³ I (ArchComp's 2025 \"fully automated\" variant), safe "
                   "[1, 6] × [0, 10]², N = 10 (ARCH-COMP19's set and horizon)",
    "anaesthesia_input_noise": "ARCH-COMP19 as SReachTools poses it: x⁺ = A x + B (u + v), "
                               "v ~ N(0, 5) (the rank-1 covariance 5 B Bᵀ), safe [1, 6] × "
                               "[0, 10]², N = 10; the open loop alone (a singular noise is "
                               "never gridded)",
    "patrol_robot": "ArchComp: variance 0.75, θ = 10, u ∈ [−1, 1]², target [5, 7]², avoid "
                    "[−2, 2]², infinite horizon",
    "package_delivery": "ArchComp: A = diag(0.9, 0.8), B = 1.4 I, variance 0.2; U = [−1, 1]² "
                        "(IMPaCT, SySCoRe)",
    "vanderpol_arch": "ArchComp's controlled Gaussian: +u on x2, variance 0.2, a U b; u ∈ "
                      "[−1, 1]; vdp-arch-uniform: the same with the 2020 uniform noise ±0.02 "
                      "(ArchComp's 2020 controlled form multiplies the noise by u and leaves U "
                      "unbounded: not posed)",
    "vanderpol_2020": "ARCH-COMP20: uncontrolled, τ = 0.1, uniform noise ±0.02, G a ∧ G F b, "
                      "a = [−5, 5]², b = [−1.2, −0.9] × [−2.9, −2.0]; almost-sure recurrence "
                      "(DESIGN §14): 1 on W, 0 elsewhere",
    "bas7": "ARCH-COMP19 CS2BAS, ArchComp's w ~ N(μ, diag(1, 1, 100, 100, 5, 5)) through B_w "
            "(rank 4), safe x1 ∈ [19.5, 20.5], N = 6, u ∈ [15, 22]; x0 the equilibrium with "
            "x1 = 20; certified through a 2-D reduced model (DESIGN §13)",
}

#: the SSR rows' grids and ε2 (the configs' defaults are the IMDP certificate on coarser grids
#: since 65dcfa9, where SSR certifies 0)
IC3 = ["grid.cells=[100,100,100]", "abstraction.eps2=0.35"]
IC4 = ["grid.cells=[32,32,32,32]", "abstraction.eps2=1.3"]
IC5 = ["grid.cells=[16,16,16,16,16]", "grid.lo=[-10,-10,-10,-10,-10]",
       "grid.hi=[10,10,10,10,10]", "abstraction.eps2=14"]
ANAESTHESIA = ["grid.cells=[100,100,100]", "abstraction.eps2=0.2"]
PATROL = ["grid.cells=[400,400]", "abstraction.eps2=0.08"]
PACKAGE = ["grid.cells=[480,480]", "abstraction.eps2=0.05"]
VDP_ARCH = ["grid.cells=[500,500]", "abstraction.eps2=0.1"]
#: BAS 4-D through a 2-D reduced model (issue 25): the zones' temperatures as its state
BAS4_REDUCED = ["abstraction.reduce_to=2", "abstraction.reduce_input_ref=[18.4]",
                "grid.lo=[19.5,19.5]", "grid.hi=[20.5,20.5]", "grid.cells=[200,200]",
                "abstraction.relation_D=null", "solver.backend=conv", "tracking.slice=null"]

#: (config or case, method) the route cannot pose, with the reason (a row without a run)
NOT_POSABLE = {
    "reduce_to": "a reduced-order relation is an SSR certificate: the interval MDP grids the "
                 "plant itself (BAS 7-D: ≈ 17·10⁹ cells by the ARCH-COMP19 report)",
}

#: name → (config, overrides, published key); the parametric versions add Θ
CASES = {
    "ic2": ("integrator2", ["grid.cells=[1000,1000]", "solver.snap=3", "abstraction.eps2=0.02"],
            "integrator"),
    "ic2-param": ("integrator2", ["grid.cells=[1000,1000]", "solver.snap=3",
                                  "abstraction.eps2=0.02", "system.theta_radius=0.05"],
                  "integrator"),
    "ic3": ("integrator3", IC3, "integrator"),
    "ic3-param": ("integrator3", IC3 + ["system.theta_radius=0.05"], "integrator"),
    "ic4": ("integrator4", IC4, "integrator"),
    "ic4-param": ("integrator4", IC4 + ["system.theta_radius=0.05"], "integrator"),
    "ic5": ("integrator5", IC5, "integrator"),
    "ic5-param": ("integrator5", IC5 + ["system.theta_radius=0.05"], "integrator"),
    # 6-D … 20-D: the open-loop bound alone (ONLY)
    "ic6": ("integrator6", [], "integrator"),
    "ic6-param": ("integrator6", ["system.theta_radius=0.05"], "integrator"),
    "ic7": ("integrator7", [], "integrator"),
    "ic7-param": ("integrator7", ["system.theta_radius=0.05"], "integrator"),
    "ic10": ("integrator10", [], "integrator"),
    "ic20": ("integrator20", [], "integrator"),
    "bas4": ("bas4", [], "bas4"),
    # SReachTools' metric (ARCH-COMP20): initial states on the slice x3 = x4 = 20, open loop
    "bas4-slice": ("bas4", [], "bas4"),
    "bas4-param": ("bas4", ["system.theta_radius=[0.1,0.1,0,0]"], "bas4"),
    "anaesthesia": ("anaesthesia", ANAESTHESIA, "anaesthesia"),
    "anaesthesia-param": ("anaesthesia", ANAESTHESIA + ["system.theta_radius=0.2"],
                          "anaesthesia"),
    # SReachTools' reading: the noise through B (rank 1), the open loop alone (ONLY)
    "anaesthesia-input": ("anaesthesia_input_noise", [], "anaesthesia_input_noise"),
    # issue 24: the rows of the 2025 scripts (no certified value published)
    "patrol-reach": ("patrol_robot", PATROL + ["spec.formula='F target'"], "patrol_robot"),
    "patrol-ra": ("patrol_robot", PATROL, "patrol_robot"),
    "patrol-ra-param": ("patrol_robot", PATROL + ["system.theta_radius=1"], "patrol_robot"),
    "package": ("package_delivery", PACKAGE, "package_delivery"),
    "package-param": ("package_delivery", PACKAGE + ["system.theta_radius=0.05"],
                      "package_delivery"),
    "vdp-arch": ("vanderpol_arch", VDP_ARCH, "vanderpol_arch"),
    "vdp-arch-param": ("vanderpol_arch", VDP_ARCH + ["system.theta_radius=0.3"],
                       "vanderpol_arch"),
    # the 2020 uniform noise ±0.02 on the controlled form (+u on x2): the interval MDP alone
    "vdp-arch-uniform": ("vanderpol_arch", ["system.noise_cov=null",
                                            "system.noise_radius=[0.02,0.02]"],
                         "vanderpol_arch"),
    # G a & G F b: certificate=recurrence alone (ONLY)
    "vdp-2020": ("vanderpol_2020", [], "vanderpol_2020"),
    "vdp-2020-param": ("vanderpol_2020", ["system.theta_lo=[0.99]", "system.theta_hi=[1.01]"],
                       "vanderpol_2020"),
    # issue 25: reduced-order relations (SSR only)
    "bas4-reduced": ("bas4", BAS4_REDUCED, "bas4"),
    "bas7": ("bas7", [], "bas7"),
    "bas7-param": ("bas7", ["system.theta_radius=[0.0001,0,0,0,0,0,0]"], "bas7"),
}

#: the IMDP route's grid per config (--imdp): the largest that ran in a few minutes and < 8 GB
#: on the loaded 2-core CPU (its cost grows with cells × window, DESIGN §10; the SSR grids
#: above are out of its reach)
IMDP_GRID = {"integrator2": ["grid.cells=[200,200]"],
             # x3 (x4) only where runs from the slice through 0 go in 5 steps, 0 inside a
             # cell, mean boxes on a lattice of 1 % of a cell (rows share their factors)
             "integrator3": ["grid.cells=[300,300,41]", "grid.lo=[-10,-10,-1.6]",
                             "grid.hi=[10,10,1.6]", "certificate.mean_quantum=0.01"],
             "integrator4": ["grid.cells=[130,130,15,15]", "grid.lo=[-10,-10,-1.5,-1.5]",
                             "grid.hi=[10,10,1.5,1.5]", "certificate.mean_quantum=0.01"],
             "integrator5": ["grid.cells=[40,40,11,11,11]", "grid.lo=[-10,-10,-1.5,-1.5,-1.5]",
                             "grid.hi=[10,10,1.5,1.5,1.5]"],
             "bas4": ["grid.cells=[60,60,9,9]", "grid.input_lo=[17.5]", "grid.input_hi=[20.5]",
                      "certificate.axis_orders=1", "certificate.mean_quantum=0.01"],
             "anaesthesia": ["grid.cells=[30,30,30]"],
             "patrol_robot": ["grid.cells=[40,40]"],
             "package_delivery": ["grid.cells=[48,48]"],
             "vanderpol_arch": ["grid.cells=[200,200]", "certificate.mean_quantum=0.5"]}

#: cells small against the uniform noise (2r = 0.04: a mean spread wider than a cell plus 2r
#: bounds no successor from below; 100² certifies only b itself)
IMDP_GRID["vdp-arch-uniform"] = ["grid.cells=[400,400]"]

#: the open-loop route's cells per case or config (DESIGN §15: the cells are initial states
#: only, so a grid can hold just what is reported): the chain's (x1, x2) slice through 0, one
#: cell of width 2·10⁻⁶ around 0 on every other axis; BAS 4-D: one cell of width 2·10⁻⁶ around
#: x0, and SReachTools' slice x3 = x4 = 20 (x1, x2 over the safe box, one cell of width 2·10⁻⁶
#: around 20 on x3, x4)
CHAINS = (2, 3, 4, 5, 6, 7, 10, 20)
_SLICE = {n: [f"grid.cells=[400,400{',1' * (n - 2)}]",
              f"grid.lo=[-10,-10{',-1e-6' * (n - 2)}]", f"grid.hi=[10,10{',1e-6' * (n - 2)}]"]
          for n in CHAINS}
OPENLOOP_GRID = {f"integrator{n}": _SLICE[n] for n in CHAINS}
OPENLOOP_GRID["bas4"] = ["grid.cells=[1,1,1,1]",
                         "grid.lo=[19.999999,19.999999,32.999999,32.999999]",
                         "grid.hi=[20.000001,20.000001,33.000001,33.000001]",
                         "tracking.slice=null"]
OPENLOOP_GRID["anaesthesia_input_noise"] = []  # its config's: the safe box, 50·100·100
OPENLOOP_GRID["bas4-slice"] = ["grid.cells=[400,400,1,1]",
                               "grid.lo=[19.5,19.5,19.999999,19.999999]",
                               "grid.hi=[20.5,20.5,20.000001,20.000001]",
                               "tracking.points=[[20.0,20.0,20.0,20.0]]", "tracking.slice=null"]

#: the cases with a slice metric: the other coordinates' value on it (the chain: 0; BAS 4-D:
#: SReachTools' x3 = x4 = 20)
SLICE_AT = {**{f"integrator{n}": (0.0,) * (n - 2) for n in CHAINS}, "bas4-slice": (20.0, 20.0)}

#: the cases whose metric is the share of the safe set certified ≥ a level (SReachTools' volume
#: ratio for anaesthesia at 0.99), with that level
SET_SHARE = {"anaesthesia_input_noise": 0.99}

#: --quick: coarse grids (a smoke run of the script)
QUICK = {"integrator2": ["grid.cells=[100,100]", "abstraction.eps2=0.3"],
         "integrator3": ["grid.cells=[20,20,20]", "abstraction.eps2=1.8"],
         "integrator4": ["grid.cells=[8,8,8,8]", "abstraction.eps2=5.0"],
         "integrator5": ["grid.cells=[40,40,7,7,7]", "grid.lo=[-10,-10,-1.5,-1.5,-1.5]",
                         "grid.hi=[10,10,1.5,1.5,1.5]", "abstraction.eps2=2.6"],
         "bas4": ["grid.cells=[16,16,4,4]"], "anaesthesia": ["grid.cells=[20,20,20]",
                                                           "abstraction.eps2=0.8"],
         "patrol_robot": ["grid.cells=[20,20]", "grid.inputs_per_axis=5",
                          "abstraction.eps2=1.5"],
         "package_delivery": ["grid.cells=[24,24]", "abstraction.eps2=0.75"],
         "vanderpol_arch": ["grid.cells=[60,60]", "abstraction.eps2=0.25"],
         "vanderpol_2020": [], "anaesthesia_input_noise": ["grid.cells=[10,20,20]"],
         "integrator6": [], "integrator7": [], "integrator10": [],
         "integrator20": []}

#: cases or configs whose specification, slice or size one certificate alone poses (its row
#: replaces the methods')
ONLY = {"bas4-slice": "openloop", "anaesthesia_input_noise": "openloop",
        # SSR's δ under a uniform noise of radius 0.02 is 1 at any ε2 above 0.04
        "vdp-arch-uniform": "imdp",
        "vanderpol_2020": "recurrence", "integrator6": "openloop",
        "integrator7": "openloop",
        "integrator10": "openloop", "integrator20": "openloop"}

#: --quick for the reduced-order rows (their grids are the reduced model's)
QUICK_REDUCED = {"bas4": ["grid.cells=[50,50]"], "bas7": ["grid.cells=[100,20]"]}

VALIDATE = ["validate.enabled=true", "validate.horizon=11", "validate.cells=20",
            "validate.trajectories=500", "validate.random_thetas=2"]


def _safe_cells(run_dir: Path, cfg):
    """(the certified map [N], [N] bool: the cell's centre's output lies in ``safe``; every cell
    where the specification has no region of that name)."""
    import numpy as np

    from ssr_torch.app.builders import plain, system_from_config
    from ssr_torch.grid import Grid

    sat = np.load(run_dir / "arrays.npz")["satisfaction"].reshape(-1)
    grid = Grid(plain(cfg.grid.lo), plain(cfg.grid.hi), plain(cfg.grid.cells))
    if cfg.abstraction.reduce_to is not None:  # the grid is the reduced model's
        from ssr_torch.app.builders import problem_from_config

        y = problem_from_config(cfg).system.output(grid.centres()).numpy()
    else:
        y = system_from_config(cfg).output(grid.centres()).numpy()
    reg = plain(cfg.spec.regions).get("safe")
    if reg is None:
        return sat, np.ones(len(sat), dtype=bool)
    return sat, np.all((y >= np.asarray(reg["lo"])) & (y <= np.asarray(reg["hi"])), axis=1)


def set_metrics(run_dir: Path, cfg, level: float) -> tuple:
    """(the share of the cells whose centre lies in ``safe`` certified ≥ ``level``, the largest
    bound among them): SReachTools' volume ratio of its underapproximation to the safe set."""
    sat, inside = _safe_cells(run_dir, cfg)
    return float((sat[inside] >= level).mean()), float(sat[inside].max())


def safe_mean(run_dir: Path, cfg) -> float:
    """Mean of the certified map over the cells whose centre's output lies in ``safe`` (over
    every cell where the specification has no region of that name)."""
    sat, inside = _safe_cells(run_dir, cfg)
    return float(sat[inside].mean())


def slice_metrics(run_dir: Path, cfg, at, level: float = 0.8) -> tuple:
    """On the (x1, x2) slice where every other coordinate d ≥ 2 equals ``at[d − 2]``: the share
    certified ≥ ``level`` and the largest certified bound (the field's metrics: SReachTools'
    0.629 / 0.596 / 0.587 for the chain through 0, 0.969 and 0.9978 for BAS 4-D at
    x3 = x4 = 20). Along every other axis the cells whose closed interval holds the value, the
    smaller bound where it is on an edge (two cells); over the cells of the slice whose centre
    (with the other coordinates at ``at``) lies in ``safe``."""
    from fractions import Fraction

    import numpy as np
    import torch

    from ssr_torch.app.builders import plain, system_from_config
    from ssr_torch.grid import Grid

    grid = Grid(plain(cfg.grid.lo), plain(cfg.grid.hi), plain(cfg.grid.cells))
    if len(at) != grid.dim - 2:
        raise ValueError(f"the slice needs {grid.dim - 2} values, got {len(at)}")
    sat = np.load(run_dir / "arrays.npz")["satisfaction"].reshape(grid.cells)
    sl = sat
    for d in range(grid.dim - 1, 1, -1):
        e = grid.exact_edges(d)  # exact rationals: a value on an edge is found as one
        a = Fraction(at[d - 2])
        holds = [c for c in range(grid.cells[d]) if e[c] <= a <= e[c + 1]]
        if not holds:
            raise ValueError(f"axis {d} of the grid does not hold {at[d - 2]}")
        sl = np.take(sl, holds, axis=d).min(axis=d)
    centres = grid.centres().numpy().reshape(*grid.cells, grid.dim)
    c2 = centres[(slice(None), slice(None)) + (0,) * (grid.dim - 2)].copy()  # [n1, n2, d]
    c2[..., 2:] = np.asarray(at, dtype=float)
    y = system_from_config(cfg).output(torch.as_tensor(c2.reshape(-1, grid.dim))).numpy()
    reg = plain(cfg.spec.regions)["safe"]
    inside = np.all((y >= np.asarray(reg["lo"])) & (y <= np.asarray(reg["hi"])), axis=1)
    on = sl.reshape(-1)[inside]
    return float((on >= level).mean()), float(on.max())


def worker(spec: dict) -> dict:
    """One case in this (fresh) process: the runner end to end, then the summary row."""
    t0 = time.perf_counter()
    from ssr_torch.app.config import compose_config
    from ssr_torch.app.runner import run
    from ssr_torch.interrupts import stop_on_signals

    cfg = compose_config([f"system={spec['config']}"] + spec["overrides"] + VALIDATE)
    run_dir = Path(spec["out"])
    with stop_on_signals():  # the parent's SIGTERM at the time limit: keep the sound iterate
        res = run(cfg, run_dir)
    wall = time.perf_counter() - t0
    v = res.get("validation", {})
    row = {
        "case": spec["name"], "method": spec.get("method", "ssr"), "config": spec["config"],
        "overrides": spec["overrides"],
        "grid": res["grid_cells"], "cells": res["n_states"], "inputs": res["n_inputs"],
        "eps": res["eps"], "delta1": res.get("delta1", 0.0),
        "delta2": res.get("delta2_max", 0.0), "delta": res["delta_max"],
        "eps_r": res.get("eps_reduction"), "delta_r": res.get("delta_reduction"),
        "certified": res["certified"], "max": res["satisfaction_max"],
        "at": res["satisfaction_at"][0] if res["satisfaction_at"] else None,
        "safe_mean": safe_mean(run_dir, cfg), "iterations": res["iterations"],
        "slice_share": None, "slice_max": None,
        "mean_over": "safe" if "safe" in cfg.spec.regions else "grid",
        "converged": res.get("converged"), "interrupted": bool(res.get("interrupted")),
        "stopped_by": res.get("stopped_by"),
        "imdp_backup": res.get("imdp_backup"),
        "mc_checks": v.get("checks"), "mc_violations": v.get("violations"),
        "mc_interrupted": bool(v.get("interrupted")),
        "seconds_run": res["seconds"]["total"], "seconds_process": wall,
        "seconds": {k: round(x, 3) for k, x in res["seconds"].items()},
        "peak_rss_gb": peak_mib() / 1024.0, "loadavg": loadavg(),
        "memory_estimate": res.get("memory"),
        "date": time.strftime("%Y-%m-%d"), "commit": spec.get("commit"),
    }
    at = SLICE_AT.get(spec["name"], SLICE_AT.get(spec["config"]))
    if at is not None:
        row["slice_share"], row["slice_max"] = slice_metrics(run_dir, cfg, at)
    level = SET_SHARE.get(spec["config"])
    if level is not None:
        row["set_level"] = level
        row["set_share"], row["slice_max"] = set_metrics(run_dir, cfg, level)
    return row


HEADER = ("| case (route) | grid (cells, backup) | inputs | ε | δ1 + δ2 | value at x0 | "
          "mean (slice metric) | MC violations/checks | seconds end to end (in run) | "
          "peak RSS GB | load | measured |")

#: the benchmarks' titles in the docs' table, by PUBLISHED key
TITLES = {"integrator": "Integrator chain", "bas4": "Building automation 4-D (CS1BAS)",
          "bas7": "Building automation 7-D (CS2BAS)",
          "anaesthesia": "Anaesthesia 3-D",
          "anaesthesia_input_noise": "Anaesthesia 3-D, the noise through B (SReachTools)",
          "patrol_robot": "Patrol robot",
          "package_delivery": "Package delivery", "vanderpol_arch": "Van der Pol, controlled",
          "vanderpol_2020": "Van der Pol 2020, G a ∧ G F b"}


def fmt_row(r: dict) -> str:
    """One row of the Markdown table (``HEADER``'s columns)."""
    name = f"{r['case']} ({r.get('method') or 'ssr'})"
    when = f"{r.get('date') or 'before 2026-12-24'}, {r.get('commit') or '—'}"
    if "error" in r:
        secs = f"{r['wall_s']:.0f}" if r.get("wall_s") else "—"
        why = " ".join(str(r["error"]).split()).replace("|", "\\|")[:200]
        if not why.startswith("not posable"):
            why = f"failed: {why}"
        return (f"| {name} | {why} | | | | | | | {secs} | | {_load(r)} | {when} |")
    at = r["at"]
    at_s = f"{_prob(at['value'])} at {tuple(round(v, 2) for v in at['x'])}" if at else "—"
    if (r.get("timed_out") or r.get("stopped_by") == "signal") and not r.get("converged"):
        at_s += " (stopped at the time limit, not converged: a sound lower bound)"
    elif r.get("converged") is False:
        at_s += f" (not converged: {r.get('stopped_by') or 'iteration cap'})"
    mc = f"{r['mc_violations']}/{r['mc_checks']}" if r.get("mc_checks") else "— (no cell > 0)"
    if r.get("mc_interrupted"):
        mc = f"{r.get('mc_violations') or 0}/{r.get('mc_checks') or 0}, stopped at the time limit"
    grid = "×".join(map(str, r["grid"]))
    how = f", {r['imdp_backup']}" if r.get("imdp_backup") else ""
    share = (f" (slice ≥ 0.8: {r['slice_share']:.3f}" if r.get("slice_share") is not None
             else "")
    if share and r["case"] in SLICE_AT:  # a slice whose largest bound the field reports
        share += f"; largest {_prob(r['slice_max'])}"
    if r.get("set_share") is not None:
        share = (f" (safe set ≥ {r['set_level']:g}: {r['set_share']:.3f}; largest "
                 f"{_prob(r['slice_max'])}")
    share += ")" if share else ""
    over = " over X" if r.get("mean_over") == "grid" else ""
    eps = f"{r['eps']:.3g}"
    delta = f"{r['delta1']:.3g} + {r['delta2']:.3g}"
    if r.get("delta_r") is not None:  # a reduced-order relation's share (DESIGN §13)
        eps += f" (ε_r {r['eps_r']:.2g})"
        delta += f" + δ_r {r['delta_r']:.2g}"
    return (f"| {name} | {grid} ({r['cells']:.2g}{how}) | {r['inputs']} | "
            f"{eps} | {delta} | {at_s} | "
            f"{_prob(r['safe_mean'])}{over}{share} | {mc} | "
            f"{r['seconds_process']:.1f} ({r['seconds_run']:.1f}) | {r['peak_rss_gb']:.2f} | "
            f"{_load(r)} | {when} |")


def _prob(p: float) -> str:
    """A probability to 4 decimals, or 1 − (1 − p) to one digit where that would read 1.0000
    (a certified 1 − 6·10⁻⁶ is not 1)."""
    return f"{p:.4f}" if p < 0.99995 else ("1" if p >= 1 else f"1 − {1 - p:.1e}")


def _load(r: dict) -> str:
    load = r.get("loadavg")
    return f"{load[0]:.1f}" if load else "—"


def write_table(rows: list, path: Path) -> None:
    """The docs page of the table: every saved row, one table per benchmark with its reading
    and its published numbers, generated."""
    order = {k: i for i, k in enumerate(CASES)}
    meth = {"ssr": 0, "imdp": 1, "best": 2, "openloop": 3}
    rows = sorted(rows, key=lambda r: (order.get(r["case"], len(order)),
                                       meth.get(r.get("method") or "ssr", 3)))
    lines = [
        "# ARCH-COMP table",
        "",
        "<!-- generated by experiments/arch_comp.py from "
        "experiments/results/arch_comp/arch_comp.json: edit the script, not this page -->",
        "",
        "Every ARCH-COMP stochastic benchmark the package poses, by route (`ssr`: the paper's "
        "relations; `imdp`: the interval MDP; `best`: both on the IMDP row's grid, the higher "
        "per cell; `openloop`: an input sequence per initial cell and Boole's bound, for linear "
        "Gaussian plants with timed specifications, DESIGN §15, its cells only the reported "
        "initial states; `recurrence`: G a ∧ G F b almost surely, DESIGN §14), each row run end to end by `python experiments/arch_comp.py` (the config "
        "composed to the last result file, one process per row, the Monte Carlo check of the "
        "closed loop included: 20 cells, 500 closed loops each, H = 11, the vertices of Θ and "
        "2 random θ) on the 2-core CPU, float64, under a time limit (a row stopped there keeps "
        "its sound iterate and says so). *value at x0* is the certified lower bound at the "
        "benchmark's initial state (`tracking.points`); *mean* is the certified map's mean over "
        "the cells whose centre lies in the safe set (over X where the specification has none); "
        "the slice metric is the share of a 2-D slice of initial states certified ≥ 0.8, as "
        "the field reports it (the integrator chain: (x1, x2) through 0 of the other "
        "coordinates; BAS 4-D: SReachTools' (x1, x2) at x3 = x4 = 20, with the largest bound "
        "on it; anaesthesia through B: the share of the safe set certified ≥ 0.99 and the "
        "largest bound, SReachTools' volume ratio). *load* is the 1-minute "
        "load average at the row's start (the machine is shared: times vary 1.3–5× with load); "
        "*measured* the date and commit (`+changes`: the working tree differed from it in "
        "`ssr_torch/`, `conf/` or the script; `(saved with)`: a row from before this field, with "
        "the commit that saved it). Each benchmark's *reading* is the definition "
        "followed where the tools disagree; the config's header (`conf/system/*.yaml`) has "
        "the details, the overrides of each row are in the JSON. Rows that failed keep their "
        "reason. [Benchmarks](benchmarks.md) discusses the numbers; published numbers are "
        "quoted from their sources, on their machines.",
    ]
    groups: Dict[str, list] = {}
    for r in rows:
        groups.setdefault(r["published"], []).append(r)
    for key, rs in groups.items():
        configs = sorted({r.get("config") for r in rs if r.get("config")})
        lines += ["", f"## {TITLES.get(key, key)}", "",
                  f"Reading: {READINGS[key]}; config{'s' if len(configs) > 1 else ''} "
                  + ", ".join(f"`{c}`" for c in configs) + ".",
                  "", f"Published: {PUBLISHED[key]} ({SOURCES[key]}).", "",
                  HEADER, "| --- " * HEADER.count(" | ") + "| --- |"]
        lines += [fmt_row(r) for r in rs]
    path.write_text("\n".join(lines) + "\n")


def _without(overrides: list, replacing: list) -> list:
    """``overrides`` without the SSR row's grid and ε2 and without any key ``replacing``
    sets (the IMDP's or --quick's grid), so that each key is given once."""
    keys = {"grid.cells", "abstraction.eps2", "solver.snap"} | {o.split("=")[0]
                                                               for o in replacing}
    return [o for o in overrides if o.split("=")[0] not in keys]


def _commit() -> str:
    import subprocess

    try:
        out = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--short", "HEAD"],
                             capture_output=True, text=True, timeout=10)
        dirty = subprocess.run(["git", "-C", str(ROOT), "status", "--porcelain", "--",
                                "ssr_torch", "conf", "experiments/arch_comp.py"],
                               capture_output=True, text=True, timeout=10).stdout.strip()
        return out.stdout.strip() + ("+changes" if dirty else "") if out.returncode == 0 else None
    except (OSError, subprocess.SubprocessError):
        return None


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cases", nargs="*", default=list(CASES), choices=list(CASES))
    ap.add_argument("--quick", action="store_true", help="coarse grids (smoke run)")
    ap.add_argument("--imdp", action="store_true",
                    help="also run the IMDP route (certificate=imdp) on each case, on "
                         "IMDP_GRID's grid")
    ap.add_argument("--all", action="store_true",
                    help="every route: ssr, imdp, best and openloop")
    ap.add_argument("--methods", nargs="*", default=None,
                    choices=["ssr", "imdp", "best", "openloop"],
                    help="which routes to run (default: ssr, plus imdp with --imdp; best is "
                         "certificate=best on the IMDP row's grid; openloop only on the "
                         "configs of OPENLOOP_GRID)")
    ap.add_argument("--timeout", type=float, default=600.0,
                    help="seconds per row before it is asked to stop (it keeps its sound "
                         "iterate)")
    ap.add_argument("--grace", type=float, default=120.0,
                    help="seconds a row asked to stop has to write its result")
    ap.add_argument("--out", default=None,
                    help="the JSON (default experiments/results/arch_comp/arch_comp.json; "
                         "with --quick arch_comp_quick.json, not merged)")
    ap.add_argument("--table", default=str(TABLE),
                    help="the docs page written from the merged JSON ('' for none)")
    ap.add_argument("--table-only", action="store_true",
                    help="only write --table from the saved --out")
    ap.add_argument("--runs", default=str(ROOT / "outputs" / "arch_comp"),
                    help="where each case's run directory goes")
    ap.add_argument("--worker", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.worker:
        print_row(worker(json.loads(args.worker)))
        return
    out = Path(args.out or RESULTS / "arch_comp" / ("arch_comp_quick.json" if args.quick
                                                     else "arch_comp.json"))
    if args.table_only:
        write_table(json.loads(out.read_text())["rows"], Path(args.table))
        print(f"wrote {args.table}")
        return
    rows = []
    print(HEADER)
    print("| --- " * HEADER.count(" | ") + "| --- |")
    methods = args.methods or (["ssr", "imdp", "best", "openloop"] if args.all else
                               ["ssr", "imdp"] if args.imdp else ["ssr"])
    for name in args.cases:
      for method in methods:
        commit = _commit()  # per row: each row's process imports the code as it is now
        config, overrides, pub = CASES[name]
        overrides = list(overrides)
        only = ONLY.get(name, ONLY.get(config))
        if only:  # one row, with its own certificate
            if method != methods[0]:
                continue
            method = only
        reduced = config == "bas7" or any(o.startswith("abstraction.reduce_to=")
                                          for o in overrides)
        if method in ("imdp", "best") and reduced:
            if config != "bas7":  # the benchmark has its own imdp/best rows (the full plant)
                continue
            row = {"case": name, "method": method, "error": "not posable: "
                   + NOT_POSABLE["reduce_to"], "date": time.strftime("%Y-%m-%d"),
                   "commit": commit, "config": config, "overrides": overrides,
                   "published": pub}
            rows.append(row)
            print(fmt_row(row), flush=True)
            continue
        ol_grid = OPENLOOP_GRID.get(name, OPENLOOP_GRID.get(config))
        if method == "openloop" and (ol_grid is None or reduced):
            continue  # not a linear Gaussian plant with a timed specification (or reduced)
        if method in ("imdp", "best"):
            grid = IMDP_GRID.get(name, IMDP_GRID[config])
            overrides = _without(overrides, grid) + grid + [f"certificate={method}"]
        if method == "openloop":
            overrides = _without(overrides, ol_grid) + ol_grid + ["certificate=openloop"]
        if args.quick:
            quick = QUICK_REDUCED[config] if reduced else QUICK[config]
            overrides = _without(overrides, quick) + quick
        if method == "ssr":  # whatever the config's default certificate is
            overrides.append("certificate=ssr")
        spec = {"name": name, "method": method, "config": config, "overrides": overrides,
                "out": str(Path(args.runs) / f"{name}-{method}"), "commit": commit}
        row = run_worker(__file__, "--worker", spec, timeout=args.timeout, grace=args.grace)
        if "failed" in row:
            row = {"case": name, "error": row["failed"], "wall_s": row.get("wall_s"),
                   "loadavg": row.get("loadavg"), "date": time.strftime("%Y-%m-%d"),
                   "commit": commit, "config": config, "overrides": overrides}
        row["published"] = pub
        row.setdefault("method", method)
        rows.append(row)
        print(fmt_row(row), flush=True)
    out.parent.mkdir(parents=True, exist_ok=True)
    # merge: a row replaces the saved row of the same case and method, the others stay
    old = json.loads(out.read_text())["rows"] if out.exists() and not args.quick else []
    key = lambda r: (r["case"], r.get("method") or "ssr")  # noqa: E731
    new = {key(r) for r in rows}
    merged = [r for r in old if key(r) not in new] + rows
    out.write_text(json.dumps({"rows": merged, "published": PUBLISHED, "sources": SOURCES,
                               "readings": READINGS}, indent=1))
    print(f"saved {out}")
    if args.table and not args.quick:
        write_table(merged, Path(args.table))
        print(f"wrote {args.table}")


if __name__ == "__main__":
    main()
