"""Writing a run's results atomically into the hydra run directory.

Files are first written to a hidden staging folder and moved into place only when all of them
exist, ``result.json`` last: a run that fails half-way leaves no ``result.json`` behind.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator

__all__ = ["staged_outputs", "write_json", "interrupted_by_signal"]


def interrupted_by_signal(result: dict) -> bool:
    """Whether a run's ``result.json`` says a signal (Ctrl-C, SIGTERM) stopped one of its value
    iterations, of any Θ of a sweep, or its Monte Carlo check (exit status 130); a stop at
    ``solver.time_budget`` or by a callback was asked for and is not an interruption. Results
    from before ``stopped_by`` existed: ``interrupted`` alone."""
    reasons = [result.get("stopped_by", "signal" if result.get("interrupted") else None)]
    reasons += result.get("sweep_stopped_by") or []
    check = result.get("validation") or {}
    return "signal" in reasons or bool(check.get("interrupted") or
                                       check.get("sweep_interrupted"))


def write_json(path: Path, data) -> None:
    path.write_text(json.dumps(data, indent=2, sort_keys=True) + "\n")


@contextmanager
def staged_outputs(run_dir: Path, last: str = "result.json") -> Iterator[Path]:
    """Yield a staging folder; on success move its files into ``run_dir`` (``last`` last)."""
    run_dir.mkdir(parents=True, exist_ok=True)
    stage = Path(tempfile.mkdtemp(prefix=".partial-", dir=run_dir))
    try:
        yield stage
        names = sorted(p.name for p in stage.iterdir())
        for name in sorted(names, key=lambda n: n == last):
            if (run_dir / name).is_dir() and (stage / name).is_dir():  # a rewrite (theta_NN/)
                shutil.rmtree(run_dir / name)
            os.replace(stage / name, run_dir / name)
    finally:
        shutil.rmtree(stage, ignore_errors=True)
