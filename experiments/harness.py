"""The worker harness the experiments share: each configuration runs in its own process (its
peak memory and its failure are its own), its row is the JSON of its last stdout line, a
failure is kept as a row with a one-line reason, and every timing carries the load average.
Results go under ``experiments/results/<script>/`` unless the script is told otherwise.

    row = run_worker(__file__, "--worker", job, timeout=600)   # {"failed": why} on failure
    ...
    if args.worker:                                             # in the script's main
        print_row(worker(json.loads(args.worker)))
"""

from __future__ import annotations

import json
import os
import re
import resource
import subprocess
import sys
import time
from pathlib import Path
from typing import List, Optional

ROOT = Path(__file__).resolve().parents[1]
#: the one results folder of the experiments (a subfolder per script)
RESULTS = ROOT / "experiments" / "results"


def results_dir(name: str) -> Path:
    """``experiments/results/<name>/``, created."""
    out = RESULTS / name
    out.mkdir(parents=True, exist_ok=True)
    return out


def loadavg() -> Optional[List[float]]:
    """The 1, 5 and 15-minute load averages (None where /proc is missing)."""
    try:
        return [float(v) for v in Path("/proc/loadavg").read_text().split()[:3]]
    except OSError:
        return None


def peak_mib() -> float:
    """This process's peak resident memory so far, MiB."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def limit_memory(gigabytes: Optional[float]) -> None:
    """Cap this process's address space: an allocation past it fails with a message instead
    of the kernel's OOM killer ending the whole machine's work."""
    if gigabytes:
        lim = int(float(gigabytes) * 2**30)
        resource.setrlimit(resource.RLIMIT_AS, (lim, lim))


#: the prefix of the row line a worker prints (other output of the worker is ignored)
ROW = "ROW "


def print_row(row: dict) -> None:
    """A worker's result, as the line :func:`run_worker` reads."""
    print(ROW + json.dumps(row), flush=True)


def run_worker(script, flag: str, job: dict, *, timeout: Optional[float] = None,
               grace: Optional[float] = None) -> dict:
    """``python script flag JSON(job)`` in a fresh process (``PYTHONPATH`` = the repository):
    the row it printed with :func:`print_row`, or ``{"failed": reason}`` (the last line of its
    stderr; a signal, -9 the kernel's OOM killer; an allocation refused under
    :func:`limit_memory`; a timeout), with ``wall_s`` and the ``loadavg`` at its start.

    With ``grace``, a worker still running after ``timeout`` seconds gets SIGTERM (the runner
    stops its value iteration there and writes the sound iterate it has, ``interrupted`` in
    result.json) and ``grace`` seconds more to print its row, which then carries
    ``timed_out: True``; without it, or past the grace, it is killed and the row is a failure."""
    load, t = loadavg(), time.perf_counter()
    proc = subprocess.Popen([sys.executable, str(script), flag, json.dumps(job)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env=dict(os.environ, PYTHONPATH=str(ROOT)))
    timed_out = False
    try:
        out, err = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        timed_out, answered = True, False
        if grace:
            proc.terminate()
            try:
                out, err = proc.communicate(timeout=grace)
                answered = True
            except subprocess.TimeoutExpired:
                pass
        if not answered:
            proc.kill()
            proc.communicate()
            why = f" and did not stop within {grace:.0f} s more (killed)" if grace else ""
            return {"failed": f"timed out after {timeout:.0f} s{why}",
                    "wall_s": time.perf_counter() - t, "loadavg": load}
    wall = time.perf_counter() - t
    rows = [ln[len(ROW):] for ln in out.splitlines() if ln.startswith(ROW)]
    if not rows or (proc.returncode != 0 and not timed_out):
        lines = err.strip().splitlines()
        why = lines[-1] if lines else ""
        if timed_out:
            why = (f"timed out after {timeout:.0f} s and stopped without a result "
                   f"({why or f'exit {proc.returncode}'})")
        elif proc.returncode < 0:
            why = f"killed by signal {-proc.returncode} (-9: out of memory?) {why}".strip()
        m = re.search(r"tried to allocate (\d+) bytes", why)
        if m:  # the allocator's message, short: what one allocation asked past the limit
            why = (f"out of memory: an allocation of {int(m.group(1)) / 2**30:.1f} GiB failed "
                   f"under the {job.get('memory_limit_gb') or 0:.0f} GiB address-space limit")
        return {"failed": why or f"exit {proc.returncode}", "wall_s": wall, "loadavg": load}
    row = dict(json.loads(rows[-1]), wall_s=wall, loadavg=load)
    return dict(row, timed_out=True) if timed_out else row
