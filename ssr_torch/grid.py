"""Uniform grids of a box of states and finite input sets (stage 2, DESIGN §4).

The grid of X = ∏[lo_d, hi_d] has n_d cells of width h_d = (hi_d − lo_d)/n_d per axis; the
abstract states are the cell centres. Cells are numbered in C order (axis 0 slowest), so a
value tensor [..., N] reshapes to [..., n_0, ..., n_{d-1}]. Π maps a point to the centre of its
cell; a point outside X goes to the absorbing "outside" state, index −1, whose value is 0.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass
from fractions import Fraction
from typing import List, Sequence

import numpy as np
import torch

from .errors import InputError
from .systems import as_vector

__all__ = ["Grid", "input_levels"]


@dataclass(frozen=True)
class Grid:
    """A uniform grid of the box [lo, hi] with ``cells[d]`` cells along axis d."""

    lo: np.ndarray
    hi: np.ndarray
    cells: tuple

    def __post_init__(self) -> None:
        for name in ("lo", "hi", "cells"):  # torch tensors as their values (np.size of one is
            value = getattr(self, name)      # its .size method)
            if isinstance(value, torch.Tensor):
                object.__setattr__(self, name, value.detach().cpu().numpy())
        if any(isinstance(c, (bool, np.bool_)) for c in np.atleast_1d(np.asarray(self.cells,
                                                                              dtype=object))):
            raise InputError("grid.cells", f"must be positive integers, got {self.cells!r}")
        try:
            raw = np.atleast_1d(np.asarray(self.cells, dtype=np.float64))
        except (TypeError, ValueError):
            raise InputError("grid.cells", f"must be a list of positive integers, got {self.cells}") from None
        if raw.ndim != 1 or np.any(raw != np.round(raw)) or np.any(raw <= 0):
            raise InputError("grid.cells", f"every entry must be a positive integer, got {list(self.cells)}")
        cells = tuple(int(c) for c in raw)
        if np.size(self.lo) != len(cells) or np.size(self.hi) != len(cells):
            raise InputError("grid.cells", f"has {len(cells)} entries but grid.lo/grid.hi have "
                             f"{np.size(self.lo)}/{np.size(self.hi)}: one entry per state axis")
        lo = as_vector(self.lo, "grid.lo", len(cells))
        hi = as_vector(self.hi, "grid.hi", len(cells))
        if np.any(hi <= lo):
            d = int(np.nonzero(hi <= lo)[0][0])
            raise InputError("grid.hi", f"entry {d} ({hi[d]:g}) must exceed grid.lo[{d}] ({lo[d]:g})")
        # cells must be representable: a finite extent, and widths of normal floats well above
        # the spacing of the coordinates (else points cannot be told apart by cell)
        with np.errstate(over="ignore", invalid="ignore"):
            extent = hi - lo
            width = extent / np.asarray(cells, dtype=np.float64)
        scale = np.maximum(np.abs(lo), np.abs(hi))
        narrow = ~np.isfinite(extent) | (width < np.finfo(np.float64).tiny) | \
            (width < 64 * np.spacing(scale))
        if np.any(narrow):
            d = int(np.nonzero(narrow)[0][0])
            raise InputError("grid.cells", f"axis {d}: cells of width {width[d]:.3g} on "
                             f"[{lo[d]:.6g}, {hi[d]:.6g}] cannot be represented in float64 (the "
                             "extent must be finite and a cell wider than 64 ulps of its "
                             "coordinates)")
        object.__setattr__(self, "lo", lo)
        object.__setattr__(self, "hi", hi)
        object.__setattr__(self, "cells", cells)

    @property
    def dim(self) -> int:
        return len(self.cells)

    @property
    def n_cells(self) -> int:
        return int(np.prod(self.cells))

    @property
    def width(self) -> np.ndarray:
        """Cell widths h, [d]."""
        return (self.hi - self.lo) / np.asarray(self.cells, dtype=np.float64)

    def axis(self, d: int) -> np.ndarray:
        """Cell centres along axis d, [n_d]."""
        return self.lo[d] + (np.arange(self.cells[d]) + 0.5) * self.width[d]

    def edges(self, d: int) -> np.ndarray:
        """Cell edges along axis d as floats, [n_d + 1]: lo_d + k·h_d, the ends exactly lo_d
        and hi_d (within an ulp of :meth:`exact_edges`, which define the cells)."""
        e = self.lo[d] + np.arange(self.cells[d] + 1) * self.width[d]
        e[0], e[-1] = self.lo[d], self.hi[d]
        return e

    def exact_edges(self, d: int) -> List[Fraction]:
        """The cell edges along axis d exactly, e_k = lo_d + (hi_d − lo_d)·k/n_d (rationals):
        the cells that :meth:`locate` assigns points to and that the exact cell labels
        (:mod:`ssr_torch.spec.cells`) are decided on."""
        a, b, n = Fraction(float(self.lo[d])), Fraction(float(self.hi[d])), self.cells[d]
        return [a + (b - a) * k / n for k in range(n + 1)]

    def centres(self, dtype=torch.float64, device=None) -> torch.Tensor:
        """All cell centres in C order, [N, d]."""
        axes = [torch.as_tensor(self.axis(d), dtype=dtype, device=device) for d in range(self.dim)]
        mesh = torch.meshgrid(*axes, indexing="ij")
        return torch.stack([m.reshape(-1) for m in mesh], dim=-1)

    def locate(self, z: torch.Tensor) -> torch.Tensor:
        """Flat index of the cell holding each point (Π), −1 outside the box.

        Args:
            z: [..., d] points.
        Returns:
            LongTensor [...]. Cells are half open [e_k, e_{k+1}) between the
            :meth:`exact_edges`, except the last one along each axis, which is closed so that X
            itself is covered; decided exactly (float64, and rational arithmetic for the points
            within 10⁻¹² (1 + t) cell widths of an edge, t the point's index coordinate). So a
            point lies in the cell it is assigned to, which the labels of initial states rely
            on (:func:`ssr_torch.spec.cells.cell_status` with ``initial=True``).
        """
        z = torch.as_tensor(z)
        if z.ndim < 1 or z.shape[-1] != self.dim:
            raise InputError("z", f"must be points [..., {self.dim}] of the grid's space, got "
                             f"{list(z.shape)}")
        z64 = z.to(torch.float64)
        flat = torch.zeros(z.shape[:-1], dtype=torch.long, device=z.device)
        inside = torch.ones(z.shape[:-1], dtype=torch.bool, device=z.device)
        for d in range(self.dim):
            lo, hi, n = float(self.lo[d]), float(self.hi[d]), self.cells[d]
            zd = z64[..., d]
            t = (zd - lo) / float(self.width[d])
            k = torch.floor(t).long()
            # |t − t*| ≤ 4u·|t| (z − lo, hi − lo, its division by n and the quotient)
            near = ((t - torch.round(t)).abs() < 1e-12 * (1.0 + t.abs())) & (t > -1) & (t < n + 1)
            if bool(near.any()):  # within rounding of an edge: decide in rationals
                where = torch.nonzero(near, as_tuple=True)
                a, b = Fraction(lo), Fraction(hi)
                exact = [math.floor((Fraction(v) - a) * n / (b - a))
                         for v in zd[where].cpu().tolist()]
                k[where] = torch.as_tensor(exact, dtype=torch.long, device=z.device)
            inside &= (zd >= lo) & (zd <= hi)
            flat = flat * n + k.clamp(0, n - 1)  # z = hi belongs to the last cell
        return torch.where(inside, flat, torch.full_like(flat, -1))

    def as_dict(self) -> dict:
        """lo, hi and cells as lists (what a saved controller records of its grid)."""
        return {"lo": self.lo.tolist(), "hi": self.hi.tolist(), "cells": list(self.cells)}

    def locate_initial(self, x0) -> torch.Tensor:
        """:meth:`locate` for the initial states x0 [T, d] of closed loops: an InputError on
        ``x0`` for a wrong shape or a state outside the grid (a controller has no input for
        it), else the cells [T]."""
        from .errors import InputError

        x0 = torch.as_tensor(x0, dtype=torch.float64)
        if x0.ndim != 2 or x0.shape[1] != self.dim:
            raise InputError("x0", f"must be [T, {self.dim}], got {tuple(x0.shape)}")
        cell = self.locate(x0)
        if bool((cell < 0).any()):
            i = int(torch.nonzero(cell < 0)[0])
            raise InputError("x0", f"initial state {x0[i].tolist()} is outside the grid domain")
        return cell

    def rounding_vertices(self, fraction: float = 1.0) -> np.ndarray:
        """Corners of the rounding-error box [−f·h/2, f·h/2]^d, [2^d, d].

        f = 1 is the error of Π; f = 1/s that of snapping a mean to the lattice of spacing h/s.
        """
        half = fraction * self.width / 2.0
        return np.array(list(itertools.product(*[(-x, x) for x in half])), dtype=np.float64)


def input_levels(lo: Sequence[float], hi: Sequence[float], per_axis) -> np.ndarray:
    """The finite input set Ũ: ``per_axis`` levels per input axis including both bounds.

    Args:
        lo, hi: input box bounds, [m] each.
        per_axis: an int (same on every axis) or a list of m ints ≥ 1 (1 gives the midpoint).
    Returns:
        [U, m] inputs in C order (last input axis fastest).
    """
    lo = np.atleast_1d(np.asarray(lo, dtype=np.float64))
    hi = np.atleast_1d(np.asarray(hi, dtype=np.float64))
    if lo.ndim != 1 or lo.shape != hi.shape:
        raise InputError("system.input_hi", f"must have one entry per input axis like "
                         f"system.input_lo ({lo.size}), got {hi.size}")
    if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))) or np.any(hi < lo):
        raise InputError("system.input_hi", f"the input box must be finite with input_lo ≤ "
                         f"input_hi, got [{lo.tolist()}, {hi.tolist()}]")
    levels = np.atleast_1d(np.asarray(per_axis, dtype=object))
    if levels.ndim != 1 or levels.shape[0] not in (1, lo.shape[0]):
        raise InputError("grid.inputs_per_axis", f"must be a number or one per input axis "
                         f"({lo.shape[0]}), got {per_axis}")
    levels = np.broadcast_to(levels, lo.shape)
    if not all(isinstance(k, (int, float, np.integer, np.floating)) and not isinstance(k, bool)
               and math.isfinite(k) and k >= 1 and int(k) == k for k in levels):
        raise InputError("grid.inputs_per_axis", f"must be positive integers, got {per_axis!r}")
    axes = [
        np.array([(l + h) / 2.0]) if int(k) == 1 else np.linspace(l, h, int(k))
        for l, h, k in zip(lo, hi, levels)
    ]
    return np.array(list(itertools.product(*axes)), dtype=np.float64).reshape(-1, len(lo))
