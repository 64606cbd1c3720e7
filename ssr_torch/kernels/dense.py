"""The dense backend: the explicit transition matrix P [U, N, N] (small grids, reference)."""

from __future__ import annotations

import torch

from . import Kernel, axis_factors, register

__all__ = ["DenseKernel"]

#: Refuse matrices above this many entries (U·N²); the exact backend handles larger grids.
MAX_ENTRIES = 200_000_000


@register("dense")
class DenseKernel(Kernel):
    """P(j | n, u) as a full product over axes of CDF differences, no truncation at all.

    ``self.matrix`` is [U, N, N]; ``expect`` is one batched matrix product.
    """

    def __init__(self, grid, means, sigma, *, dtype=torch.float64, device=None, **options) -> None:
        super().__init__(grid, means, sigma, dtype=dtype, device=device)
        U, N, d = means.shape
        if U * N * N > MAX_ENTRIES:
            from ..errors import InputError

            raise InputError("solver.backend", f"dense needs U·N² = {U * N * N:.3g} entries "
                             f"(limit {MAX_ENTRIES:.1g}); use solver.backend=exact")
        flat = means.reshape(U * N, d).to(self.device)
        P = torch.ones(U * N, 1, dtype=torch.float64, device=self.device)
        for ax in range(d):
            F = axis_factors(grid, ax, flat[:, ax], float(self.sigma[ax]))  # [UN, n_ax]
            P = (P[:, :, None] * F[:, None, :]).reshape(U * N, -1)
        self.matrix = P.reshape(U, N, N).to(dtype)
        self.terms_per_row = N

    def static_bytes(self) -> int:
        return self.matrix.numel() * self.element_size

    def prepare(self, values: torch.Tensor) -> torch.Tensor:
        return values

    def gather(self, prepared: torch.Tensor, inputs: slice, cells: slice = slice(None)) -> torch.Tensor:
        return torch.einsum("unj,lj->lun", self.matrix[inputs, cells], prepared)
