"""The dense backend: the explicit transition matrix P [U, N, N] (small grids, reference)."""

from __future__ import annotations

import math

import torch

from .base import (Kernel, axis_factor_temporaries, axis_factors, edge_error, factor_error, gamma,
                   register, unit_roundoff)

__all__ = ["DenseKernel"]

#: Refuse matrices above this many entries (U·N²); the exact backend handles larger grids.
MAX_ENTRIES = 200_000_000


@register("dense")
class DenseKernel(Kernel):
    """P(j | n, u) as a full product over axes of CDF differences, no truncation at all.

    ``self.matrix`` is [U, N, N]; ``expect`` is one batched matrix product.
    """

    def __init__(self, grid, means, sigma, *, dtype=torch.float64, device=None) -> None:
        super().__init__(grid, means, sigma, dtype=dtype, device=device)
        U, N, d = means.shape
        if U * N * N > MAX_ENTRIES:
            from ..errors import InputError

            raise InputError("solver.backend", f"dense needs U·N² = {U * N * N:.3g} entries "
                             f"(limit {MAX_ENTRIES:.1g}); use solver.backend=exact")
        flat = means.reshape(U * N, d).to(self.device)
        P = torch.ones(U * N, 1, dtype=torch.float64, device=self.device)
        for ax in range(d):
            F = axis_factors(grid, ax, flat[:, ax], float(self.sigma[ax]),
                             self.noise.uniform)  # [UN, n_ax]
            P = (P[:, :, None] * F[:, None, :]).reshape(U * N, -1)
        self.matrix = P.reshape(U, N, N).to(dtype)
        self.terms_per_row = N

    @classmethod
    def estimate(cls, grid, means, sigma, L, *, dtype=torch.float64) -> dict:
        """The matrix U·N² in the dtype (static); while it is built, the float64 product of
        the first d − 1 axes [U·N, N/n_last], the last axis' factors [U·N, n_last] and, for a
        dtype other than float64, the float64 matrix before the cast (build)."""
        U, N = int(means.shape[0]), grid.n_cells
        e = torch.empty((), dtype=dtype).element_size()
        last = grid.cells[-1]
        build = 8 * U * N * (N // last + last) + (0 if e == 8 else 8 * U * N * N) \
            + axis_factor_temporaries(U * N, max(grid.cells))
        return dict(static=U * N * N * e, build=build, prepared=0)

    @property
    def expectation_error(self) -> float:
        """Rounding bound of ``einsum(P, v)`` with P built as ∏_d F_d in float64 (DESIGN §6).

        A row of float64 factors of axis d errs by e_d = ``factor_error(n_d)`` in ℓ1 (no window:
        all n_d computed), plus :func:`edge_error` for each of its n_d + 1 float edges; the
        product over axes adds d − 1 float64 roundings and the cast one rounding of the dtype, so Σ_j |P̂_j − P_j| ≤ e_P = ∏_d (1 + e_d)·(1 + u64)^{d−1}·(1 + u) − 1
        (u = 0 for float64). The sum of N non-negative products then errs by ≤ γ_N·(1 + e_P).
        """
        u, u64 = unit_roundoff(self.dtype), unit_roundoff(torch.float64)
        d = self.grid.dim
        e_P = math.prod(1.0 + factor_error(n) + (n + 1) * edge_error(self.grid, a, self.sigma[a],
                                                                     self.noise.uniform)
                        for a, n in enumerate(self.grid.cells)) * (1.0 + u64) ** (d - 1)
        e_P = e_P * (1.0 + (0.0 if self.dtype == torch.float64 else u)) - 1.0
        return e_P + gamma(self.n_cells, u) * (1.0 + e_P)

    def static_bytes(self) -> int:
        return self.matrix.numel() * self.element_size

    def prepare(self, values: torch.Tensor) -> torch.Tensor:
        return values

    def gather(self, prepared: torch.Tensor, inputs: slice, cells: slice = slice(None)) -> torch.Tensor:
        return torch.einsum("unj,lj->lun", self.matrix[inputs, cells], prepared)
