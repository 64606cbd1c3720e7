"""Scale benchmark of the robust value iteration: exact vs conv backends, and Storm.

    python experiments/benchmark.py                      # the full table (about 15 min on 2 cores)
    python experiments/benchmark.py --grids 150 600 --inputs 9 --ratios 5 45 --storm-grids 20
    python experiments/benchmark.py --device cuda --dtype float32   # what gpu_check.py runs
    python experiments/benchmark.py --nd --out experiments/results/benchmark/benchmark_nd.json  # n = 2, 3, 4
    python experiments/benchmark.py --imdp --out experiments/results/benchmark/benchmark_imdp.json

Problem: the linear case study's dynamics (x⁺ = 0.9x + 0.7u + w on [−10, 10]², `!p2 U p1`),
with σ = ratio · h so that σ/h is the same on every grid. Each configuration runs in its own
subprocess so that its peak memory (RSS, or CUDA max allocated) is its own. Reported per
configuration: kernel build time, median seconds per Bellman sweep, the share of a conv sweep
spent in the bare FFT correlations, sweeps to converge (tol 1e-6, capped by
``--converge-seconds``), peak memory and the solver's own estimate. Then, for small grids, the
same abstraction (ε = 0, δ = 0 labels and operator) solved by us (exact backend) and by Storm
(stormpy: load the exported DRN file and solve Pmax=? [F "goal"]).

``--imdp``: the interval-MDP row of issue 14 — the linear case study (conf/system/linear.yaml,
150² by default), its SSR value iteration and its IMDP value iteration (DESIGN §10) timed in
one process, alternating (median of ``--imdp-repeats`` each), and their ratio (the median of
the pairs'; target: IMDP within 10×); one row
per backup of ``--imdp-methods`` (``product``, the default one, and ``dual`` at each of
``--imdp-levels``).

Prints a table and saves everything as JSON (``--out``, default
``experiments/results/benchmark/benchmark.json``).
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))  # the shared harness, also when imported
from harness import RESULTS, loadavg, peak_mib, print_row, run_worker  # noqa: E402


def problem(n: int, inputs: int, ratio: float, backend: str, device: str, dtype: str,
            eps: float = None):
    """Kernel, DFA and successor masks of the benchmark problem on an n × n grid."""
    from ssr_torch import Grid, formula_to_dfa, input_levels, make_kernel, parse
    from ssr_torch.spec import ap_status, letter_masks, make_regions, successor_masks

    g = Grid([-10.0, -10.0], [10.0, 10.0], (n, n))
    h = 20.0 / n
    levels = int(round(math.sqrt(inputs)))
    U = torch.tensor(input_levels([-1, -1], [1, 1], levels), dtype=torch.float64, device=device)
    x = g.centres(device=device)
    means = 0.9 * x[None] + 0.7 * U[:, None, :]
    dt = {"float64": torch.float64, "float32": torch.float32}[dtype]
    t = time.perf_counter()
    k = make_kernel(backend, g, means, [ratio * h] * 2, dtype=dt, device=device)
    build = time.perf_counter() - t
    regions = make_regions({"p1": {"lo": [4, -4], "hi": [10, 0]}, "p2": {"lo": [4, 0], "hi": [10, 4]}}, 2)
    dfa = formula_to_dfa(parse("!p2 U p1"), ["p1", "p2"])
    if eps is None:
        eps = 0.5 * math.sqrt(2) * h  # a relation of radius ~ one cell
    succ = successor_masks(dfa, letter_masks(ap_status(x, eps, regions, ["p1", "p2"])))
    return k, dfa, succ, build


def run_case(flag: str, cfg: dict, timeout: float = None):
    """This script with ``flag`` (``--worker``, ``--nd-worker``, ``--imdp-worker``) on ``cfg``
    in its own process (:func:`harness.run_worker`: its peak memory is its own): (row, None),
    or (None, the one-line reason it failed)."""
    row = run_worker(__file__, flag, cfg, timeout=timeout)
    return (None, row["failed"]) if "failed" in row else (row, None)


def _sync(device: str) -> None:
    if device.startswith("cuda"):
        torch.cuda.synchronize()


def worker(cfg: dict) -> dict:
    """One configuration, in this (fresh) process."""
    from ssr_torch import robust_value_iteration
    from ssr_torch.synthesis import plan_memory

    dev = cfg["device"]
    k, dfa, succ, build = problem(cfg["n"], cfg["inputs"], cfg["ratio"], cfg["backend"], dev,
                                  cfg["dtype"])
    acc = torch.tensor(dfa.accepting)
    delta = torch.tensor(0.01, dtype=torch.float64)
    # seconds per sweep: (time of k + 1 sweeps − time of 1 sweep) / k, so that the one-off set-up
    # of a call (memory plan, masks) is not counted; median over three tries
    def run(n):
        _sync(dev)
        t = time.perf_counter()
        robust_value_iteration(k, succ, acc, delta, sink=dfa.sink, tol=0.0, max_iter=n,
                               progress=False)
        _sync(dev)
        return time.perf_counter() - t

    run(1)  # warm-up
    per_sweep = statistics.median(
        (run(cfg["sweeps"] + 1) - run(1)) / cfg["sweeps"] for _ in range(3))
    # the bare correlations a conv sweep is built from
    bare = None
    if cfg["backend"] == "conv":
        W = torch.rand(1, k.n_cells, dtype=k.dtype, device=dev)
        ts = []
        for _ in range(cfg["sweeps"] + 1):
            _sync(dev)
            t = time.perf_counter()
            k.prepare(W)
            _sync(dev)
            ts.append(time.perf_counter() - t)
        bare = statistics.median(ts[1:])
    max_iter = max(1, min(5000, int(cfg["converge_seconds"] / max(per_sweep, 1e-6))))
    t = time.perf_counter()
    res = robust_value_iteration(k, succ, acc, delta, sink=dfa.sink, tol=1e-6, max_iter=max_iter,
                                 progress=False)
    solve = time.perf_counter() - t
    plan = plan_memory(k, 1, dfa.n_states, 1)
    if dev.startswith("cuda"):
        peak = torch.cuda.max_memory_allocated() / 2**20
    else:
        peak = peak_mib()
    return dict(cfg, build_s=build, sweep_s=per_sweep, bare_fft_s=bare,
                overhead=None if bare is None else per_sweep / bare,
                sweeps=res.iterations, converged=res.converged, solve_s=solve,
                peak_mib=peak, estimate_mib=plan.estimate / 2**20,
                lost_mass_max=k.lost_mass_max)


#: --nd: the integrator chain at a fixed cell width h = 0.5 (40 cells per axis on [−10, 10]),
#: n = 2, 3, 4, and the two ≥ 10⁶-cell targets of issue 12 item 4 (chain n = 3, BAS 4-D)
ND_CASES = [
    ("integrator2", [40, 40], ["abstraction.eps2=3.0"]),
    ("integrator3", [40, 40, 40], ["abstraction.eps2=3.5"]),
    ("integrator4", [40, 40, 40, 40], ["abstraction.eps2=4.0"]),
    ("integrator3", [100, 100, 100], ["abstraction.eps2=0.35"]),
    ("bas4", [50, 50, 20, 20], []),
]


def nd_worker(cfg: dict) -> dict:
    """One n-D configuration in this (fresh) process: the abstraction from its config, seconds
    per sweep of its own product (DFA × grid, its δ), the full solve, peak RSS."""
    from ssr_torch import robust_value_iteration
    from ssr_torch.app.builders import abstraction_from_config
    from ssr_torch.app.config import compose_config

    t0 = time.perf_counter()
    conf = compose_config([f"system={cfg['config']}", f"grid.cells={cfg['cells']}",
                           f"solver.dtype={cfg['dtype']}", f"solver.device={cfg['device']}"]
                          + cfg["overrides"])
    t = time.perf_counter()
    _, ab, _ = abstraction_from_config(conf)
    build = time.perf_counter() - t
    dfa = ab.dfa
    acc = torch.tensor(dfa.accepting)

    def run(n, tol=0.0):
        t = time.perf_counter()
        r = robust_value_iteration(ab.kernel, ab.successors, acc, ab.delta, initial=dfa.initial,
                                   sink=dfa.sink, tol=tol, max_iter=n, progress=False)
        return time.perf_counter() - t, r

    run(1)
    per_sweep = statistics.median((run(cfg["sweeps"] + 1)[0] - run(1)[0]) / cfg["sweeps"]
                                  for _ in range(3))
    # the correlations alone (conv: the axis passes), for L = the active DFA states
    Qa = dfa.n_active
    W = torch.rand(max(1, Qa) * ab.delta.shape[0], ab.kernel.n_cells, dtype=ab.kernel.dtype)
    ts = []
    for _ in range(4):
        t = time.perf_counter()
        ab.kernel.prepare(W)
        ts.append(time.perf_counter() - t)
    solve, res = run(10_000, 1e-6)
    lay = getattr(ab.kernel, "layout", None)
    return dict(cfg, n_cells=ab.grid.n_cells, inputs=len(ab.inputs), dfa_states=dfa.n_states,
                build_s=build, kernel_s=ab.seconds.get("kernel"), sweep_s=per_sweep,
                prepare_s=statistics.median(ts[1:]),
                sweeps=res.iterations, solve_s=solve, total_s=time.perf_counter() - t0,
                padded=getattr(ab.kernel, "padded", None),
                computed=None if lay is None else list(lay.extent),
                methods=getattr(ab.kernel, "methods", None), eps=ab.eps,
                delta=float(ab.delta.max()), s_max=float(res.satisfaction.max()),
                estimate_gb=res.memory.estimate / 2**30 if res.memory else None,
                peak_gb=peak_mib() / 1024.0,
                load=(loadavg() or [None])[0])


def nd_table(args) -> list:
    """The --nd rows: each configuration in its own process (peak memory of its own)."""
    rows = []
    print(f"{'config':<12} {'grid':>16} {'cells':>9} {'U':>2} {'build s':>8} {'sweep s':>8} "
          f"{'corr s':>7} {'sweeps':>6} {'solve s':>8} {'total s':>8} {'peak GB':>8} {'load':>5}"
          f"  padded → computed")
    picked = ND_CASES if args.nd_rows is None else [ND_CASES[i] for i in args.nd_rows]
    for config, cells, overrides in picked:
        cfg = dict(config=config, cells=cells, overrides=overrides, sweeps=args.sweeps,
                   device=args.device, dtype=args.dtype)
        r, err = run_case("--nd-worker", cfg, timeout=args.nd_timeout)
        grid = "×".join(map(str, cells))
        if err is not None:
            rows.append(dict(cfg, failed=err))
            print(f"{config:<12} {grid:>16}   failed: {err[:150]}")
            continue
        rows.append(r)
        print(f"{config:<12} {grid:>16} {r['n_cells']:>9} {r['inputs']:>2} {r['build_s']:8.2f} "
              f"{r['sweep_s']:8.3f} {r['prepare_s']:7.3f} {r['sweeps']:>6} {r['solve_s']:8.2f} "
              f"{r['total_s']:8.2f} {r['peak_gb']:8.2f} {r['load']:>5}  {r['padded']} → "
              f"{r['computed']}", flush=True)
    return rows


def imdp_worker(cfg: dict) -> dict:
    """--imdp: the linear case study (conf/system/linear.yaml) on an n × n grid in this (fresh)
    process: the SSR value iteration and the IMDP value iteration (DESIGN §10, its config's
    backup and levels), each run ``repeats`` times from V_0 = 0 to the config's tol; medians,
    their ratio (issue 14's target: IMDP within 10× of SSR), sweeps and S means."""
    from ssr_torch.app.builders import abstraction_from_config, plain
    from ssr_torch.app.config import compose_config
    from ssr_torch.imdp import (imdp_bounds, imdp_successors, imdp_value_iteration,
                                 initial_successors, plan_backup)
    from ssr_torch.grid import Grid, input_levels
    from ssr_torch.pipeline import synthesize
    from ssr_torch.options import SolverOptions
    from ssr_torch.spec import spec_dfa

    if cfg.get("threads"):
        torch.set_num_threads(int(cfg["threads"]))
    conf = compose_config(["system=linear", f"grid.cells=[{cfg['n']},{cfg['n']}]",
                           "run.limits=false", "tracking.enabled=false",
                           "solver.progress=false", f"certificate.levels={cfg['levels']}",
                           f"certificate.backup={cfg.get('method', 'auto')}"])
    solver = SolverOptions(**plain(conf.solver))
    t = time.perf_counter()
    system, ab, regions = abstraction_from_config(conf)
    ssr_build = time.perf_counter() - t
    grid = Grid(plain(conf.grid.lo), plain(conf.grid.hi), plain(conf.grid.cells))
    t = time.perf_counter()
    dfa = spec_dfa(conf.spec.formula, regions)
    succ = imdp_successors(system, grid, regions, dfa)
    first = initial_successors(system, grid, regions, dfa)  # the letters of x0 (edges included)
    U = input_levels(system.input_lo, system.input_hi, plain(conf.grid.inputs_per_axis))
    kernel = imdp_bounds(system, grid, U, window_mass=solver.window_mass)
    imdp_build = time.perf_counter() - t
    # SSR and IMDP alternate, so that both see the same phases of a shared machine (its
    # speed moves by 1.3–2× within a minute); the ratio is the median of the pairs' ratios
    ssr_t, imdp_t, ssr, res = [], [], None, None
    for _ in range(cfg["repeats"]):
        ssr = synthesize(ab, solver)
        ssr_t.append(ssr.seconds["value_iteration"])
        t = time.perf_counter()
        res = imdp_value_iteration(kernel, succ, torch.tensor(dfa.accepting),
                                   initial=dfa.initial, sink=dfa.sink, tol=solver.tol,
                                   max_iter=int(solver.max_iter),
                                   backup=conf.certificate.backup,
                                   levels=int(conf.certificate.levels), progress=False,
                                   initial_successors=first,
                                   extrapolate=bool(cfg.get("extrapolate", True)))
        imdp_t.append(time.perf_counter() - t)
    s_ssr, s_imdp = statistics.median(ssr_t), statistics.median(imdp_t)
    backup = plan_backup(kernel, dfa.n_active, backup=conf.certificate.backup,
                         levels=int(conf.certificate.levels)).backup  # as the solver does
    return dict(cfg, threads_used=torch.get_num_threads(), imdp_backup=backup,
                window=list(kernel.window),
                ssr_build_s=ssr_build, ssr_iteration_s=ssr_t, ssr_sweeps=ssr.solution.iterations,
                ssr_s_mean=float(ssr.solution.satisfaction[0].double().mean()),
                imdp_build_s=imdp_build, imdp_iteration_s=imdp_t, imdp_sweeps=res.iterations,
                imdp_jumps=res.jumps,
                imdp_converged=res.converged,
                imdp_s_mean=float(res.satisfaction[0].double().mean()),
                ssr_sweep_s=s_ssr / max(1, ssr.solution.iterations),
                imdp_sweep_s=s_imdp / max(1, res.iterations),
                ratio=statistics.median(i / s for i, s in zip(imdp_t, ssr_t)),
                ratio_of_medians=s_imdp / s_ssr,
                ratio_per_sweep=(s_imdp / max(1, res.iterations))
                / (s_ssr / max(1, ssr.solution.iterations)),
                peak_mib=peak_mib(),
                loadavg=loadavg())


def imdp_table(args) -> list:
    """The --imdp rows: one process per (grid, backup), the SSR and IMDP iterations in it."""
    rows = []
    runs = [(m, K, e) for m in args.imdp_methods
            for K in (args.imdp_levels if m == "dual" else [args.imdp_levels[0]])
            for e in ([True, False] if args.imdp_plain else [True])]
    print(f"{'grid':>6} {'backup':>13} {'SSR iter s':>10} {'sweeps':>6} {'IMDP iter s':>11} "
          f"{'sweeps':>6} {'ratio':>6} {'per sweep':>9} {'S SSR':>6} {'S IMDP':>6}  load")
    for n in args.imdp_cells:
        for method, levels, jumps in runs:
            cfg = dict(n=n, method=method, levels=levels, repeats=args.imdp_repeats,
                       threads=args.imdp_threads, extrapolate=jumps)
            name = (f"dual{levels}" if method == "dual" else method) + ("" if jumps else "-plain")
            r, err = run_case("--imdp-worker", cfg)
            if err is not None:
                rows.append(dict(cfg, failed=err))
                print(f"{n:>5}² {name:>13}   failed: {err}")
                continue
            rows.append(r)
            conv = "" if r["imdp_converged"] else "+"
            print(f"{n:>5}² {name:>13} {statistics.median(r['ssr_iteration_s']):10.3f} "
                  f"{r['ssr_sweeps']:>6} {statistics.median(r['imdp_iteration_s']):11.3f} "
                  f"{r['imdp_sweeps']:>5}{conv:1} {r['ratio']:5.1f}x {r['ratio_per_sweep']:8.1f}x "
                  f"{r['ssr_s_mean']:6.3f} {r['imdp_s_mean']:6.3f}  {r['loadavg']}", flush=True)
    return rows


def storm_compare(n: int, ratio: float, inputs: int) -> dict:
    """Our exact backend vs Storm on the same abstraction (ε = 0, δ = 0)."""
    import stormpy

    from ssr_torch import robust_value_iteration
    from ssr_torch.storm import export_drn, kernel_triplets

    t = time.perf_counter()
    k, dfa, succ, _ = problem(n, inputs, ratio, "exact", "cpu", "float64", eps=0.0)
    res = robust_value_iteration(k, succ, torch.tensor(dfa.accepting),
                                 torch.tensor(0.0, dtype=torch.float64), sink=dfa.sink, tol=1e-6,
                                 progress=False)
    ours = time.perf_counter() - t
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "product.drn"
        trip = kernel_triplets(k)
        t = time.perf_counter()
        active = export_drn(path, trip, k.n_inputs, k.n_cells, succ, dfa.accepting, dfa.sink)
        export = time.perf_counter() - t
        t = time.perf_counter()
        model = stormpy.build_model_from_drn(str(path))
        load = time.perf_counter() - t
        prop = stormpy.parse_properties('Pmax=? [F "goal"]')[0]
        t = time.perf_counter()
        out = stormpy.model_checking(model, prop, only_initial_states=False)
        solve = time.perf_counter() - t
        storm = np.array(out.get_value_vector())[: len(active) * k.n_cells]
    ours_v = res.value[0, torch.as_tensor(active)].reshape(-1).numpy()
    return dict(n=n, ratio=ratio, inputs=inputs, transitions=int(len(trip[0])),
                ours_s=ours, storm_load_s=load, storm_solve_s=solve, export_s=export,
                speedup=(load + solve) / ours, max_abs_diff=float(np.abs(storm - ours_v).max()))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--grids", type=int, nargs="+", default=[150, 600, 1000, 2000])
    ap.add_argument("--inputs", type=int, nargs="+", default=[9, 49])
    ap.add_argument("--ratios", type=float, nargs="+", default=[5, 15, 45], help="σ/h")
    ap.add_argument("--backends", nargs="+", default=["exact", "conv"])
    ap.add_argument("--sweeps", type=int, default=5, help="timed sweeps per configuration")
    ap.add_argument("--converge-seconds", type=float, default=60.0)
    ap.add_argument("--exact-max-rows", type=float, default=2e7,
                    help="skip the exact backend above this many rows (U·N)")
    ap.add_argument("--storm-grids", type=int, nargs="*", default=[20, 40, 60])
    ap.add_argument("--storm-ratio", type=float, default=1.0)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--dtype", default="float64")
    ap.add_argument("--out", default=str(RESULTS / "benchmark" / "benchmark.json"))
    ap.add_argument("--nd", action="store_true",
                    help="only the n-D rows (integrator chain n = 2, 3, 4 at h = 0.5; 10⁶-cell "
                         "chain n = 3 and BAS 4-D)")
    ap.add_argument("--nd-timeout", type=float, default=600.0, help="seconds per n-D row")
    ap.add_argument("--nd-rows", type=int, nargs="*", help="indices into ND_CASES (default all)")
    ap.add_argument("--imdp", action="store_true",
                    help="only the IMDP row: linear case study, IMDP vs SSR value iteration in "
                         "one process (issue 14 target: within 10x)")
    ap.add_argument("--imdp-cells", type=int, nargs="+", default=[150])
    ap.add_argument("--imdp-methods", nargs="+", default=["product", "dual"],
                    help="IMDP backups to time (product, dual, sort, auto)")
    ap.add_argument("--imdp-levels", type=int, nargs="+", default=[16],
                    help="levels K of the dual backup (one row each)")
    ap.add_argument("--imdp-repeats", type=int, default=3, help="timed solves (median)")
    ap.add_argument("--imdp-plain", action="store_true",
                    help="also time each IMDP backup without verified jumps (solver.extrapolate)")
    ap.add_argument("--imdp-threads", type=int, default=None, help="torch threads")
    ap.add_argument("--imdp-worker", help=argparse.SUPPRESS)
    ap.add_argument("--worker", help=argparse.SUPPRESS)
    ap.add_argument("--nd-worker", help=argparse.SUPPRESS)
    args = ap.parse_args()

    if args.worker:
        print_row(worker(json.loads(args.worker)))
        return
    if args.nd_worker:
        print_row(nd_worker(json.loads(args.nd_worker)))
        return
    if args.imdp_worker:
        print_row(imdp_worker(json.loads(args.imdp_worker)))
        return
    if args.imdp:
        rows = imdp_table(args)
        report = dict(device="cpu", dtype="float64", torch=torch.__version__, imdp=rows)
        Path(args.out).write_text(json.dumps(report, indent=2) + "\n")
        print(f"\nsaved {args.out} ('+' after sweeps: not converged)")
        return
    if args.nd:
        rows = nd_table(args)
        report = dict(device=args.device, dtype=args.dtype, threads=torch.get_num_threads(),
                      torch=torch.__version__, nd=rows)
        Path(args.out).write_text(json.dumps(report, indent=2) + "\n")
        print(f"\nsaved {args.out}")
        return

    rows = []
    print(f"{'backend':<7} {'grid':>6} {'U':>3} {'σ/h':>4} {'build s':>8} {'sweep s':>9} "
          f"{'fft share':>9} {'sweeps':>7} {'peak MiB':>9} {'est MiB':>8}")
    for n in args.grids:
        for inputs in args.inputs:
            for ratio in args.ratios:
                for backend in args.backends:
                    cfg = dict(n=n, inputs=inputs, ratio=ratio, backend=backend,
                               device=args.device, dtype=args.dtype, sweeps=args.sweeps,
                               converge_seconds=args.converge_seconds)
                    if backend == "exact" and n * n * inputs > args.exact_max_rows:
                        rows.append(dict(cfg, skipped="exact backend: too many rows"))
                        print(f"{backend:<7} {n:>5}² {inputs:>3} {ratio:>4g}   skipped (rows > "
                              f"{args.exact_max_rows:.0e})")
                        continue
                    r, err = run_case("--worker", cfg)
                    if err is not None:
                        rows.append(dict(cfg, failed=err))
                        print(f"{backend:<7} {n:>5}² {inputs:>3} {ratio:>4g}   failed: {err}")
                        continue
                    rows.append(r)
                    share = "" if r["bare_fft_s"] is None else f"{r['bare_fft_s'] / r['sweep_s']:.0%}"
                    conv = "" if r["converged"] else "+"
                    print(f"{backend:<7} {n:>5}² {inputs:>3} {ratio:>4g} {r['build_s']:8.2f} "
                          f"{r['sweep_s']:9.4f} {share:>9} {r['sweeps']:>6}{conv:1} "
                          f"{r['peak_mib']:9.0f} {r['estimate_mib']:8.0f}")
    storm = []
    if args.storm_grids:
        print(f"\nStorm on the same abstraction (ε = 0, δ = 0, σ/h = {args.storm_ratio:g}, 9 inputs)")
        print(f"{'grid':>6} {'transitions':>12} {'ours s':>8} {'storm load':>10} {'storm solve':>11} "
              f"{'speed-up':>8} {'max |Δ|':>9}")
        for n in args.storm_grids:
            r = storm_compare(n, args.storm_ratio, 9)
            storm.append(r)
            print(f"{n:>5}² {r['transitions']:>12} {r['ours_s']:8.3f} {r['storm_load_s']:10.3f} "
                  f"{r['storm_solve_s']:11.3f} {r['speedup']:7.1f}x {r['max_abs_diff']:9.1e}")
    report = dict(device=args.device, dtype=args.dtype, threads=torch.get_num_threads(),
                  torch=torch.__version__, rows=rows, storm=storm)
    Path(args.out).write_text(json.dumps(report, indent=2) + "\n")
    print(f"\nsaved {args.out} ('+' after sweeps: not converged within --converge-seconds)")


if __name__ == "__main__":
    main()
