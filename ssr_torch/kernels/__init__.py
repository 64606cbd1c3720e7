"""Transition kernels of the gridded nominal model: one ``expect`` interface, several backends.

A kernel stands for P(j | x̃_n, ũ_u), the probability that x̃⁺ = Π(f0(x̃_n, ũ_u) + w̃) lands in
cell j (DESIGN §4, diagonal Σ):

    P(j | n, u) = ∏_d [Φ((b_{j,d} − m_d)/σ_d) − Φ((a_{j,d} − m_d)/σ_d)],  m = f0(x̃_n, ũ_u).

Mass that leaves the grid goes to the absorbing outside state, whose value is 0, so it simply
does not appear: ``expect`` returns a sub-stochastic expectation, which is sound for lower bounds.

Backends are picked by name from a registry (``make_kernel("exact", ...)``), like torchdiffeq's
solvers. Add one by subclassing :class:`Kernel` and decorating it with :func:`register`.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import Callable, Dict, Type

import numpy as np
import torch

from ..errors import InputError
from ..grid import Grid

__all__ = ["Kernel", "register", "make_kernel", "available", "axis_factors"]

_REGISTRY: Dict[str, Type["Kernel"]] = {}


def register(name: str) -> Callable[[Type["Kernel"]], Type["Kernel"]]:
    """Class decorator adding a backend to the registry under ``name``."""

    def deco(cls: Type["Kernel"]) -> Type["Kernel"]:
        _REGISTRY[name] = cls
        cls.name = name
        return cls

    return deco


def available() -> tuple:
    """Names of the registered backends."""
    return tuple(sorted(_REGISTRY))


class Kernel(ABC):
    """Expectation operator of the gridded nominal model.

    Args:
        grid: the state grid (N cells, dimension d).
        means: nominal successor means f0(x̃_n, ũ_u), [U, N, d] (float64 recommended).
        sigma: per-axis noise standard deviations, [d].
        dtype, device: where the value tensors live.

    Attributes:
        n_inputs (U), n_cells (N).
        lost_mass_max: the largest probability mass per row dropped by numerical truncation
            (windows), not counting mass that leaves the grid. Dropping mass is sound.
        terms_per_row: the number of non-zero products summed per expectation, K, used for the
            rounding margin.
    """

    name: str = "?"

    def __init__(self, grid: Grid, means: torch.Tensor, sigma, *, dtype=torch.float64,
                 device=None, **options) -> None:
        if means.ndim != 3 or means.shape[1] != grid.n_cells or means.shape[2] != grid.dim:
            raise ValueError(f"means must be [U, {grid.n_cells}, {grid.dim}], got {tuple(means.shape)}")
        self.grid = grid
        self.sigma = np.asarray(sigma, dtype=np.float64)
        self.dtype = dtype
        self.device = torch.device(device) if device is not None else means.device
        self.n_inputs = int(means.shape[0])
        self.n_cells = grid.n_cells
        self.lost_mass_max = 0.0
        self.terms_per_row = grid.n_cells

    @property
    def rounding_margin(self) -> float:
        """A bound on the floating-point error of one expectation of values in [0, 1].

        A sum of K products of numbers in [0, 1], each factor carrying a relative error of a few
        units of round-off u, errs by at most about K·u; we use 4·K·u, subtracted from every
        backup so that rounding cannot overstate a bound (DESIGN §6).
        """
        u = torch.finfo(self.dtype).eps / 2.0
        return 4.0 * self.terms_per_row * u

    @property
    def element_size(self) -> int:
        return torch.empty((), dtype=self.dtype).element_size()

    def static_bytes(self) -> int:
        """Bytes held by the kernel itself (factors, indices, matrices)."""
        return 0

    def prepared_bytes(self, L: int) -> int:
        """Bytes of :meth:`prepare`'s result (and its peak temporaries) for L value vectors."""
        return 2 * L * self.n_cells * self.element_size

    @abstractmethod
    def prepare(self, values: torch.Tensor):
        """The work of one sweep that all inputs share.

        Args:
            values: [L, N] values on the grid cells, in the kernel's dtype and device.
        Returns:
            an object that :meth:`gather` reads (backend specific).
        """

    @abstractmethod
    def gather(self, prepared, inputs: slice, cells: slice = slice(None)) -> torch.Tensor:
        """Expectations for a contiguous range of inputs and of cells.

        Returns:
            [L, len(inputs), len(cells)]: E[values(x̃⁺) | x̃_n, ũ_u] for u in ``inputs``, n in
            ``cells``.
        """

    def expect(self, values: torch.Tensor, inputs: slice = slice(None)) -> torch.Tensor:
        """E[values(x̃⁺) | x̃_n, ũ_u] (0 is implied for the outside state).

        Args:
            values: [..., N].
            inputs: which inputs (default all).
        Returns:
            [..., U', N] with U' the number of inputs selected.
        """
        lead = values.shape[:-1]
        flat = values.reshape(-1, self.n_cells).to(device=self.device, dtype=self.dtype)
        out = self.gather(self.prepare(flat), inputs, slice(None))
        return out.reshape(*lead, out.shape[-2], self.n_cells)


def take_rows(prepared: torch.Tensor, index: torch.Tensor, inputs: slice, n_inputs: int,
              n_cells: int, cells: slice = slice(None)) -> torch.Tensor:
    """The gather shared by backends whose ``prepare`` yields one value per distinct row.

    Args:
        prepared: [L, S] per value vector; index: [U·N] position in S of every (input, cell) row
            (input-major).
    Returns:
        [L, u1 − u0, c1 − c0] for the inputs in ``inputs`` and the cells in ``cells``.
    """
    u0, u1, _ = inputs.indices(n_inputs)
    c0, c1, _ = cells.indices(n_cells)
    idx = index.view(n_inputs, n_cells)[u0:u1, c0:c1]
    out = prepared.new_empty(prepared.shape[0], u1 - u0, c1 - c0)
    for row, dst in zip(prepared, out):  # one flat take per value vector: fastest on CPU
        torch.take(row, idx, out=dst)
    return out


def make_kernel(name: str, grid: Grid, means: torch.Tensor, sigma, **kwargs) -> Kernel:
    """Build the backend registered as ``name`` (``solver.backend``)."""
    if name not in _REGISTRY:
        raise InputError("solver.backend", f"unknown backend {name!r}; choose one of {list(available())}")
    return _REGISTRY[name](grid, means, sigma, **kwargs)


def interval_mass(lo: torch.Tensor, hi: torch.Tensor) -> torch.Tensor:
    """Φ(hi) − Φ(lo) elementwise for lo ≤ hi, accurate in both tails."""
    upper = torch.special.ndtr(-lo) - torch.special.ndtr(-hi)  # right tail: no cancellation
    lower = torch.special.ndtr(hi) - torch.special.ndtr(lo)
    return torch.where(lo > 0, upper, lower).clamp_(min=0.0)


def axis_factors(grid: Grid, d: int, mu: torch.Tensor, sigma: float) -> torch.Tensor:
    """Per-axis factors F[i, j] = Φ((b_j − μ_i)/σ) − Φ((a_j − μ_i)/σ), [M, n_d] in float64."""
    edges = torch.as_tensor(grid.edges(d), dtype=torch.float64, device=mu.device)
    z = (edges[None, :] - mu.to(torch.float64)[:, None]) / sigma
    return interval_mass(z[:, :-1], z[:, 1:])


from . import conv, dense, exact  # noqa: E402,F401  (registers the backends)
