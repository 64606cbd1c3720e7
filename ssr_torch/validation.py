"""Checks of user input shared by the options, the entry points and the public functions.

Each raises :class:`~ssr_torch.errors.InputError` naming the field (the configuration's dotted
name, or the Python argument) and why, before anything is computed or written (python-control
validates its inputs the same way). A number given as text, or a bool where a number goes, is
refused with its type (``got '3' (a str)``): the config layer types its values, the Python API
does not.
"""

from __future__ import annotations

import math
import numbers
from typing import Optional

import numpy as np
import torch

from .errors import InputError

__all__ = ["expect", "number", "device_of", "dtype_of", "dtype_name"]


def _shown(value) -> str:
    """The value as a message shows it: text quoted with its type, so that '3' and 3 differ."""
    if isinstance(value, str):
        return f"{value!r} (a str)"
    return repr(value) if not isinstance(value, (bool, numbers.Number)) else f"{value}"


def expect(field: str, value, cls, what: Optional[str] = None) -> None:
    """Refuse ``value`` unless it is an instance of ``cls`` (a class or a tuple of them);
    ``what`` names the expected kind in the message (default: the class names)."""
    if not isinstance(value, cls):
        names = what or " or ".join(f"ssr_torch.{c.__name__}" if c.__module__.startswith(
            "ssr_torch") else c.__name__ for c in (cls if isinstance(cls, tuple) else (cls,)))
        raise InputError(field, f"must be {names}, got {type(value).__name__}")


def number(field: str, value, *, integer: bool = False, lo: Optional[float] = None,
           hi: Optional[float] = None, lo_open: bool = False, hi_open: bool = False):
    """``value`` as an int (``integer``) or a float, refused unless it is a real number (not
    text, not a bool, not NaN) within [lo, hi] (an end open where ``lo_open``/``hi_open``;
    None: unbounded). Returns the number."""
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        if isinstance(value, (torch.Tensor, np.ndarray)) and value.ndim == 0 and \
                value.dtype not in (torch.bool, np.bool_) and not (
                    value.dtype.is_complex if isinstance(value, torch.Tensor)
                    else np.iscomplexobj(value)):
            value = value.item()
        else:
            kind = "an integer" if integer else "a number"
            raise InputError(field, f"must be {kind}, got {_shown(value)}")
    x = float(value)
    if math.isnan(x):
        raise InputError(field, "must be a number, got nan")
    if integer and (not math.isfinite(x) or x != round(x)):
        raise InputError(field, f"must be an integer, got {value}")
    below = lo is not None and (x <= lo if lo_open else x < lo)
    above = hi is not None and (x >= hi if hi_open else x > hi)
    if below or above:
        left = "" if lo is None else f"{'>' if lo_open else '≥'} {lo:g}"
        right = "" if hi is None else f"{'<' if hi_open else '≤'} {hi:g}"
        raise InputError(field, f"must be {' and '.join(s for s in (left, right) if s)}, "
                         f"got {value}")
    if integer:  # an int as given (a float's round trip would change one above 2⁵³)
        return int(value) if isinstance(value, numbers.Integral) else int(round(x))
    return x


def device_of(field: str, device) -> torch.device:
    """``device`` (text or a torch.device) as a torch.device this machine has: the CPU, or a
    CUDA GPU where one is available."""
    if not isinstance(device, (str, torch.device)):
        raise InputError(field, f"must be a device such as 'cpu' or 'cuda', got "
                         f"{_shown(device)}")
    try:
        dev = torch.device(device)
    except (RuntimeError, ValueError):
        raise InputError(field, f"unknown device {device!r}") from None
    if dev.type not in ("cpu", "cuda"):
        raise InputError(field, f"{device!r}: the package runs on 'cpu' or 'cuda'")
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise InputError(field, "CUDA was asked for but no GPU is available")
    return dev


#: the floating-point types the kernels and their rounding margins are written for
_DTYPES = {"float32": torch.float32, "float64": torch.float64}


def dtype_name(field: str, dtype) -> str:
    """``dtype`` as the text ``float32`` or ``float64`` (:func:`dtype_of`'s refusals)."""
    dt = dtype_of(field, dtype)
    return next(k for k, v in _DTYPES.items() if v == dt)


def dtype_of(field: str, dtype) -> torch.dtype:
    """``dtype`` (``"float32"``, ``"float64"`` or the torch dtype) as a torch dtype; others are
    refused (the rounding margins are derived for those two)."""
    if isinstance(dtype, str) and dtype in _DTYPES:
        return _DTYPES[dtype]
    if isinstance(dtype, torch.dtype) and dtype in _DTYPES.values():
        return dtype
    raise InputError(field, f"must be float32 or float64 (text or torch dtype), got "
                     f"{_shown(dtype)}")
