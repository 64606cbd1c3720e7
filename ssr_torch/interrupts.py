"""SIGINT and SIGTERM as a flag that long loops check between steps.

The value iteration (between sweeps) and the Monte Carlo check (between simulation steps)
stop at the next check and return what they have: a sound iterate, or the checks completed so
far. SIGTERM (``timeout``, Slurm's time limit) is treated like Ctrl-C.
"""

from __future__ import annotations

import signal
import threading
from contextlib import contextmanager
from typing import Iterator, Optional

__all__ = ["stop_on_signals", "stop_requested", "SIGNALS"]

#: the signals turned into a stop flag
SIGNALS = (signal.SIGINT, signal.SIGTERM)


_active: Optional[dict] = None  # the flag of the outermost block under way


@contextmanager
def stop_on_signals() -> Iterator[dict]:
    """Yield a flag ``{"set": bool, "signal": int or None}`` that SIGINT or SIGTERM set while
    the block runs (main thread only; elsewhere the flag stays unset). Nested blocks share the
    outer block's flag, so a signal that stops an inner loop (the H-step value iteration of
    the Monte Carlo check) also stops the outer one. The previous handlers are restored on
    exit; a signal that arrived is not re-raised (the caller reports it). A second signal
    raises KeyboardInterrupt (stop at once)."""
    global _active
    if _active is not None:
        yield _active
        return
    flag = {"set": False, "signal": None}
    if threading.current_thread() is not threading.main_thread():
        yield flag
        return

    def handler(signum, frame):
        if flag["set"]:  # a second one: stop now (KeyboardInterrupt at the next bytecode)
            raise KeyboardInterrupt
        flag["set"], flag["signal"] = True, signum

    old = {s: signal.signal(s, handler) for s in SIGNALS}
    _active = flag
    try:
        yield flag
    finally:
        _active = None
        for s, h in old.items():
            signal.signal(s, h)


def stop_requested() -> bool:
    """Whether a signal has set the flag of the block under way (False outside one)."""
    return bool(_active is not None and _active["set"])
