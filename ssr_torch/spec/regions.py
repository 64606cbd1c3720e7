"""Regions of the output space that name atomic propositions (DESIGN §5).

A region is a closed box ∏[lo_d, hi_d] or a closed H-polytope {y : H y ≤ b}. Bounds are stored
as tuples of Python floats (immutable, hashable, independent of dtype and device); tensors are
made on demand in the dtype/device of the points they are compared with.
"""

from __future__ import annotations

import math
import numbers
from dataclasses import dataclass
from typing import Any, Mapping, Union

import torch

from ssr_torch.errors import InputError
from ssr_torch.spec.formula import is_ap_name

__all__ = ["Box", "Polytope", "Region", "make_region", "make_regions"]

FIELD = "spec.regions"


def _as_list(values: Any) -> Any:
    """Tensors and numpy arrays as nested lists; anything else unchanged."""
    if hasattr(values, "tolist") and not isinstance(values, (list, tuple)):
        return values.tolist()
    return values


def _floats(values: Any, what: str, field: str) -> tuple[float, ...]:
    """A non-empty 1-D sequence of finite real numbers as a tuple of floats."""
    values = _as_list(values)
    if not isinstance(values, (list, tuple)):
        raise InputError(field, f"{what} must be a list of numbers, got {type(values).__name__}")
    out = []
    for v in values:
        if isinstance(v, bool) or not isinstance(v, numbers.Real):
            raise InputError(field, f"{what} must contain numbers only, got {v!r}")
        if not math.isfinite(v):
            raise InputError(field, f"{what} must be finite, got {v!r}")
        out.append(float(v))
    if not out:
        raise InputError(field, f"{what} must not be empty")
    return tuple(out)


@dataclass(frozen=True)
class Box:
    """Closed box {y : lo ≤ y ≤ hi} (per axis, lo_d ≤ hi_d, all finite)."""

    lo: tuple[float, ...]
    hi: tuple[float, ...]

    def __post_init__(self) -> None:
        lo = _floats(self.lo, "lo", FIELD)
        hi = _floats(self.hi, "hi", FIELD)
        if len(lo) != len(hi):
            raise InputError(FIELD, f"lo has {len(lo)} entries but hi has {len(hi)}")
        bad = [d for d in range(len(lo)) if lo[d] > hi[d]]
        if bad:
            d = bad[0]
            raise InputError(FIELD, f"lo[{d}] = {lo[d]} exceeds hi[{d}] = {hi[d]}")
        object.__setattr__(self, "lo", lo)
        object.__setattr__(self, "hi", hi)

    @property
    def dim(self) -> int:
        """Output dimension p."""
        return len(self.lo)

    def bounds(self, like: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """lo, hi as tensors of shape [p] with the dtype and device of ``like``."""
        return (torch.tensor(self.lo, dtype=like.dtype, device=like.device),
                torch.tensor(self.hi, dtype=like.dtype, device=like.device))

    def contains(self, y: torch.Tensor) -> torch.Tensor:
        """Membership of points y: Tensor[..., p] → BoolTensor[...]."""
        _check_points(y, self.dim)
        lo, hi = self.bounds(y)
        return ((y >= lo) & (y <= hi)).all(dim=-1)


@dataclass(frozen=True)
class Polytope:
    """Closed H-polytope {y : H y ≤ b}; H has m ≥ 1 non-zero rows of length p, b length m."""

    H: tuple[tuple[float, ...], ...]
    b: tuple[float, ...]

    def __post_init__(self) -> None:
        H = _as_list(self.H)
        if not isinstance(H, (list, tuple)) or len(H) == 0:
            raise InputError(FIELD, "H must be a non-empty list of rows")
        rows = tuple(_floats(r, f"H[{i}]", FIELD) for i, r in enumerate(H))
        if len({len(r) for r in rows}) != 1:
            raise InputError(FIELD, f"the rows of H have different lengths "
                                    f"{sorted({len(r) for r in rows})}")
        b = _floats(self.b, "b", FIELD)
        if len(b) != len(rows):
            raise InputError(FIELD, f"H has {len(rows)} rows but b has {len(b)} entries")
        for i, r in enumerate(rows):
            if all(v == 0.0 for v in r):
                raise InputError(FIELD, f"row {i} of H is zero")
        object.__setattr__(self, "H", rows)
        object.__setattr__(self, "b", b)

    @property
    def dim(self) -> int:
        """Output dimension p."""
        return len(self.H[0])

    def matrices(self, like: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """H: [m, p] and b: [m] with the dtype and device of ``like``."""
        return (torch.tensor(self.H, dtype=like.dtype, device=like.device),
                torch.tensor(self.b, dtype=like.dtype, device=like.device))

    def contains(self, y: torch.Tensor) -> torch.Tensor:
        """Membership of points y: Tensor[..., p] → BoolTensor[...]."""
        _check_points(y, self.dim)
        H, b = self.matrices(y)
        return (y @ H.T <= b).all(dim=-1)


Region = Union[Box, Polytope]


def _check_points(y: torch.Tensor, dim: int) -> None:
    if not isinstance(y, torch.Tensor) or not y.is_floating_point():
        raise InputError("spec.points", "points must be a floating-point tensor")
    if y.dim() == 0 or y.shape[-1] != dim:
        raise InputError("spec.points", f"points must have shape [..., {dim}], "
                                        f"got {tuple(y.shape)}")


def make_region(name: str, spec: Union[Mapping[str, Any], Region]) -> Region:
    """A region from config-like data: ``{"lo": [...], "hi": [...]}`` → :class:`Box`,
    ``{"H": [[...], ...], "b": [...]}`` → :class:`Polytope`; a Region passes through.

    Raises:
        InputError(f"spec.regions.{name}", …) for any malformed value.
    """
    field = f"{FIELD}.{name}"
    if isinstance(spec, (Box, Polytope)):
        return spec
    if not isinstance(spec, Mapping):
        raise InputError(field, f"a region must be a mapping with keys lo/hi or H/b, "
                                f"got {type(spec).__name__}")
    keys = set(spec)
    try:
        if keys == {"lo", "hi"}:
            return Box(spec["lo"], spec["hi"])
        if keys == {"H", "b"}:
            return Polytope(spec["H"], spec["b"])
    except InputError as e:
        raise InputError(field, e.reason) from None
    raise InputError(field, f"a region needs exactly the keys lo, hi (box) or H, b (polytope), "
                            f"got {sorted(map(str, keys))}")


def make_regions(mapping: Mapping[str, Any], dim: int) -> dict[str, Region]:
    """Regions by AP name, each of output dimension ``dim``.

    Args:
        mapping: name → ``{lo: [...], hi: [...]}`` (a box) or ``{H: [[...]], b: [...]}`` (a
            polytope), or a region object. Names must be valid atomic propositions
            (identifiers, not scLTL keywords).
        dim: the output dimension p.
    """
    if not isinstance(mapping, Mapping):
        raise InputError(FIELD, f"regions must be a mapping name -> region, "
                                f"got {type(mapping).__name__}")
    out: dict[str, Region] = {}
    for name, spec in mapping.items():
        field = f"{FIELD}.{name}"
        if not is_ap_name(name):
            raise InputError(field, f"{name!r} is not a valid atomic proposition name "
                                    f"(an identifier other than true, false, U, X, F, G, R, W)")
        region = make_region(name, spec)
        if region.dim != dim:
            raise InputError(field, f"the region has dimension {region.dim} but the output "
                                    f"has dimension {dim}")
        out[name] = region
    return out
