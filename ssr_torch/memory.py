"""The process's memory, as the operating system sees it, and the stages of a run (DESIGN §6).

The memory plans (:func:`ssr_torch.pipeline.estimate_stages`,
:func:`ssr_torch.synthesis.plan_memory`, :func:`ssr_torch.imdp.plan_backup`) count the tensors a
run allocates; this module measures what it actually holds, so that each stage can log its start and the peak so far, and result.json can
set the estimate beside the measurement.

glibc keeps freed blocks of up to its dynamic mmap threshold (32 MiB) in its heap and arenas
rather than returning them, so a stage's temporaries stay resident after the stage unless they
are handed back: :func:`release_freed` does that between stages (``malloc_trim``).
"""

from __future__ import annotations

import contextlib
import ctypes
import ctypes.util
import logging
import time
from typing import Dict, Iterator, Optional

__all__ = ["resident_bytes", "peak_bytes", "available_bytes", "release_freed", "stage",
           "progress_range", "size_text"]

_LIBC = None


def _status(key: str) -> Optional[int]:
    """A ``/proc/self/status`` size field in bytes (Linux), or None where there is none."""
    try:
        with open("/proc/self/status") as fh:
            for line in fh:
                if line.startswith(key + ":"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    return None


def resident_bytes() -> Optional[int]:
    """The process's resident set size now (VmRSS), or None where unknown."""
    return _status("VmRSS")


def peak_bytes() -> Optional[int]:
    """The process's largest resident set size so far (VmHWM, what ``/usr/bin/time`` reports
    as the maximum resident set size), or None where unknown."""
    return _status("VmHWM")


def available_bytes() -> Optional[int]:
    """The machine's available memory (Linux /proc/meminfo), or None where unknown."""
    try:
        with open("/proc/meminfo") as fh:
            for line in fh:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    return None


def release_freed() -> None:
    """Return the heap's freed blocks to the operating system (glibc ``malloc_trim(0)``);
    nothing elsewhere. Costs milliseconds; called between the stages of a run."""
    global _LIBC
    if _LIBC is None:
        name = ctypes.util.find_library("c")
        try:
            _LIBC = ctypes.CDLL(name) if name else False
        except OSError:
            _LIBC = False
        if _LIBC is not False and not hasattr(_LIBC, "malloc_trim"):
            _LIBC = False  # not glibc (musl, macOS)
    if _LIBC:
        _LIBC.malloc_trim(0)


def size_text(n: float) -> str:
    """A size in bytes for a message, in the unit that shows it (``512 B``, ``1.5 KiB``,
    ``3.2 MiB``, ``1.86 GiB``): a budget of a few KiB is not "0.00 GiB"."""
    if n < 1024:
        return f"{int(n)} B"
    for unit, scale, digits in (("KiB", 2**10, 1), ("MiB", 2**20, 1)):
        if round(n / scale, digits) < 1024:
            return f"{n / scale:.{digits}f} {unit}"
    return f"{n / 2**30:.2f} GiB"


def _gib(n: Optional[int]) -> str:
    return "?" if n is None else f"{n / 2**30:.2f} GiB"


@contextlib.contextmanager
def stage(name: str, seconds: Optional[Dict[str, float]] = None,
          peaks: Optional[Dict[str, int]] = None, log: Optional[logging.Logger] = None,
          detail: str = "") -> Iterator[None]:
    """One stage of a run: log its start, then its time and the peak resident memory so far.

    Args:
        name: the stage's key in ``seconds`` and ``peaks`` (e.g. ``"kernel"``).
        seconds: gets ``seconds[name]``, the stage's wall time.
        peaks: gets ``peaks[name]``, VmHWM in bytes at the end of the stage (the process's
            peak so far: a stage whose value exceeds the previous stage's set the new peak).
        log: the logger for the two lines (debug level at the end); None: no lines.
        detail: appended to the start line (sizes, the estimate).

    A KeyboardInterrupt that ends the stage carries its name (``err.stage``, the innermost
    stage's), so that the app can say where a run was stopped.
    """
    if log is not None:
        log.info("stage %s: starting%s (resident %s)", name, f", {detail}" if detail else "",
                 _gib(resident_bytes()))
    t = time.perf_counter()
    try:
        yield
    except KeyboardInterrupt as err:  # the innermost stage under way, for the app's message
        if getattr(err, "stage", None) is None:
            err.stage = name
        raise
    finally:
        release_freed()
        if seconds is not None:
            seconds[name] = time.perf_counter() - t
        peak = peak_bytes()
        if peaks is not None and peak is not None:
            peaks[name] = peak
        if log is not None:
            log.debug("stage %s: %.2f s, peak resident so far %s", name,
                      time.perf_counter() - t, _gib(peak))


def progress_range(starts: range, desc: str, unit: str):
    """``starts`` (the blocks of a long stage) with a progress bar on a terminal; plain when
    stderr is not a terminal or there is only one block."""
    import sys

    from tqdm.auto import tqdm

    return tqdm(starts, desc=desc, unit=unit, leave=False,
                disable=len(starts) < 2 or not sys.stderr.isatty())
