"""The ``ssr-synth`` hydra app (also ``python experiments/synthesize.py``).

With no arguments it runs the paper's linear case study. Results go to the hydra run directory:
``result.json``, ``arrays.npz``, ``satisfaction.png`` and ``run.rrd`` (see README.md). The work
is :func:`ssr_torch.runner.run`; this module only reads the command line and maps outcomes to
exit codes.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

import hydra
import torch
from hydra.core.hydra_config import HydraConfig
from hydra.types import RunMode
from omegaconf import DictConfig

from .config import CONF_DIR, check_overrides, register_configs
from .errors import EXIT_INPUT, EXIT_INTERRUPTED, EXIT_REFUTED, InputError
from .interrupts import stop_on_signals, stop_requested
from .results import write_json
from .runner import run
from .sweep import summarise

__all__ = ["main"]

register_configs()


@hydra.main(version_base="1.3", config_path=CONF_DIR, config_name="config")
def _hydra_main(cfg: DictConfig) -> None:
    hc = HydraConfig.get()
    run_dir = Path(hc.runtime.output_dir)
    multirun = hc.mode == RunMode.MULTIRUN
    if multirun and cfg.solver.threads is None:
        _share_cores(hc)
    try:
        summary = run(cfg, run_dir)
    except InputError as err:
        print(f"ssr-synth: error: {err}", file=sys.stderr)
        if multirun:  # keep the other jobs going; the summary reports it
            write_json(run_dir / "error.json", {"error": str(err), "field": err.field})
            if stop_requested():
                summarise(Path(hc.sweep.dir), stopped=True)
            return
        sys.exit(EXIT_INPUT)
    except KeyboardInterrupt:  # outside the value iteration and the check (they stop and write)
        done = (run_dir / "result.json").exists()
        print("ssr-synth: interrupted; " + ("the certificate written before is kept"
                                            if done else "no results written"), file=sys.stderr)
        if multirun:
            summarise(Path(hc.sweep.dir), stopped=True)
        sys.exit(EXIT_INTERRUPTED)
    print(f"ssr-synth: results in {run_dir}", file=sys.stderr)
    if multirun:  # the sweep summary reports refuted and interrupted jobs
        if stop_requested():  # Ctrl-C or SIGTERM: no further job; the summary of those done
            summarise(Path(hc.sweep.dir), stopped=True)
        return
    check = summary.get("validation", {})
    if summary.get("interrupted") or check.get("interrupted") or check.get("sweep_interrupted"):
        print("ssr-synth: interrupted; the results written are sound (see result.json: "
              "interrupted, validation.interrupted)", file=sys.stderr)
        sys.exit(EXIT_INTERRUPTED)
    if not summary.get("validation", {}).get("passed", True):
        print(f"ssr-synth: the Monte Carlo check refuted the certificate "
              f"({summary['validation']['violations']} violations); certified: false",
              file=sys.stderr)
        sys.exit(EXIT_REFUTED)


def _share_cores(hc) -> None:
    """Parallel sweep jobs (joblib launcher): torch threads per job = cores // parallel jobs, so
    that jobs do not oversubscribe the cores (solver.threads overrides it)."""
    n_jobs = (hc.launcher.get("n_jobs") if "n_jobs" in hc.launcher else None) or 1
    cores = os.cpu_count() or 1
    n_jobs = cores if n_jobs < 0 else min(n_jobs, cores)
    if n_jobs > 1:
        torch.set_num_threads(max(1, cores // n_jobs))


def main() -> None:
    """Console entry point ``ssr-synth``."""
    try:
        sys.argv[1:] = check_overrides(sys.argv[1:])
    except InputError as err:
        print(f"ssr-synth: error: {err}", file=sys.stderr)
        sys.exit(EXIT_INPUT)
    if {"-m", "--multirun"} & set(sys.argv[1:]):
        # a sweep: a signal stops the job under way at its next check (the value iteration
        # or the Monte Carlo check; hydra's own files are never cut half-written), then the
        # sweep ends with the summary of the jobs done; a second signal stops at once
        with stop_on_signals():
            _hydra_main()
    else:
        _hydra_main()
