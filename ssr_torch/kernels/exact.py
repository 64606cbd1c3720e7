"""The exact backend: per-axis Gaussian CDF differences over a window around each mean (a
uniform noise: the exact overlaps of its support with the cells, over a window holding it).

Rows r = (u, n) of the kernel are separable: P(j | r) = ∏_d F_d[r, j_d] (DESIGN §4). The factor
of axis d depends only on the mean's component m_d(r), so rows are deduplicated per axis and the
expectation is contracted one axis at a time:

    stage d-1:  T[..., j_0..j_{d-2}, g] = Σ_j F_{d-1}[g, j] · V[..., j_0..j_{d-2}, j]     (a GEMM)
    stage k:    T[..., j_0..j_{k-1}, g] = Σ_j F_k[a_k(g), j] · T[..., j_0..j_{k-1}, j, tail_k(g)]

where g runs over the distinct tuples (m_k(r), …, m_{d-1}(r)). When the dynamics are separable
per axis (A diagonal) only a few thousand tuples exist and a sweep costs milliseconds; in general
the cost is that of one GEMM of the N values with the distinct last-axis factors.

Each factor row keeps only the cells within ``w_d`` cells of the one holding the mean; the rest
is set to zero (mass lost, which is sound). ``w_d`` is the smallest window with two-sided tail
mass at most ``window_mass / d`` per axis, so the mass lost per row is below ``window_mass``.
"""

from __future__ import annotations

import math

import torch

from ..errors import InputError
from .base import (Kernel, axis_factor_temporaries, axis_factors, compose_errors, edge_error,
                   factor_error, gamma, register, take_rows, unit_roundoff)

__all__ = ["ExactKernel", "window_halfwidth"]


def window_halfwidth(sigma: float, h: float, tail: float, uniform: bool = False) -> int:
    """Smallest w with 2Φ(−w·h/σ) ≤ tail: the mean is at least w·h from each window edge.

    ``uniform`` (σ the radius r): ⌈r/h⌉ + 1, a window around the mean's cell that holds the
    whole support [m − r, m + r] (⌈r/h⌉ cells each side; one more for the rounding of the
    mean's cell), so nothing is lost.
    """
    if uniform:
        return max(1, int(math.ceil(sigma / h))) + 1
    z = -float(torch.special.ndtri(torch.tensor(tail / 2.0, dtype=torch.float64)))
    return max(1, int(math.ceil(z * sigma / h)))


def _unique_pairs(first: torch.Tensor, second: torch.Tensor, n_second: int):
    """The distinct pairs (first[r], second[r]) in lexicographic order, as (heads, tails,
    inverse): ``torch.unique(stack([first, second], 1), dim=0, return_inverse=True)`` unpacked.

    One 1-D ``unique`` of the key first·n_second + second (0 ≤ second < n_second), which gives
    the same order and indices as the row-wise ``unique(dim=0)`` in a tenth of its memory
    (that one sorts rows with ~280 B of temporaries per row: 2.5 GiB for 9·10⁶ rows).

    Args:
        first, second: [R] int64, non-negative; second < n_second.
    """
    top = int(first.max()) + 1 if first.numel() else 1
    if top * n_second >= 2 ** 62:  # the key would overflow: the row-wise unique
        uniq, inv = torch.unique(torch.stack([first, second], dim=1), dim=0, return_inverse=True)
        return uniq[:, 0], uniq[:, 1], inv
    keys, inv = torch.unique(first * n_second + second, return_inverse=True)
    return keys // n_second, keys % n_second, inv


def _stages(flat: torch.Tensor):
    """The distinct means and tuples of the rows ``flat`` [R, d] (float64): per axis a the
    distinct values [M_a] and each row's index into them [R]; per stage k < d − 1 the distinct
    tuples (m_k, …, m_{d−1}) as (head [G_k]: index into axis k's values, tail [G_k]: index into
    stage k + 1's tuples), tails[d − 1] None; and each row's stage-0 tuple [R].
    Returns (vals, inverses, heads, tails, row_ids)."""
    d = flat.shape[1]
    vals, inverses = [], []
    for a in range(d):
        v, i = torch.unique(flat[:, a], return_inverse=True)
        vals.append(v)
        inverses.append(i)
    heads, tails = [None] * d, [None] * d
    heads[d - 1] = torch.arange(vals[d - 1].shape[0], device=flat.device)
    ids = inverses[d - 1]
    for k in range(d - 2, -1, -1):
        heads[k], tails[k], ids = _unique_pairs(inverses[k], ids, int(heads[k + 1].shape[0]))
    return vals, inverses, heads, tails, ids


def _full_products(M, G) -> list:
    """Per stage k < d − 1 whether one GEMM over all (axis value, tuple) pairs beats a gather:
    the pairs M_k·G_{k+1} are not much more than the tuples used G_k (False for the last)."""
    return [M[k] * G[k + 1] <= 8 * G[k] for k in range(len(M) - 1)] + [False]


def _structure(flat: torch.Tensor):
    """(M, G, full) of the rows ``flat`` [R, d] of means, as :class:`ExactKernel` builds them
    (:func:`_stages`, :func:`_full_products`)."""
    vals, _, heads, _, _ = _stages(flat)
    M, G = [int(v.shape[0]) for v in vals], [int(h.shape[0]) for h in heads]
    return M, G, _full_products(M, G)


def _static_bytes(cells, M, G, full, R: int, e: int) -> int:
    """What :class:`ExactKernel` keeps: the factors [M_a, n_a] (dtype), the row and per-axis
    indices (8 B per row each), per stage k < d − 1 the pair index [G_k] (full) or the heads,
    tails and gathered factors [n_k, G_k] (gather)."""
    d = len(cells)
    out = sum(m * n for m, n in zip(M, cells)) * e + 8 * R * (d + 1) + 8 * M[-1]
    for k in range(d - 1):
        out += 8 * G[k] if full[k] else 16 * G[k] + cells[k] * G[k] * e
    return out


def _prepare_peak(cells, M, G, full, chunk: int, L: int, e: int) -> int:
    """Peak bytes of :meth:`ExactKernel.prepare` for L value vectors: the last axis' GEMM
    output [L·N/n_{d−1}, M_{d−1}], then per stage k (outermost last) the input T beside the
    full product [.., M_k, G_{k+1}] and its selection [.., G_k], or beside the output and one
    chunk of gathered columns with its elementwise product (einsum)."""
    lead = lambda k: L * math.prod(cells[:k])  # noqa: E731
    peak = T = lead(len(cells) - 1) * G[-1] * e
    for k in range(len(cells) - 2, -1, -1):
        out = lead(k) * G[k] * e
        extra = (lead(k) * M[k] * G[k + 1] * e if full[k]
                 else 2 * lead(k + 1) * min(chunk, G[k]) * e)  # the chunk and its product
        peak = max(peak, T + out + extra)
        T = out
    return peak


@register("exact")
class ExactKernel(Kernel):
    """Windowed exact kernel. Options: ``window_mass`` (default 1e-9), ``chunk`` (columns per
    gather, default 2**16)."""

    def __init__(self, grid, means, sigma, *, dtype=torch.float64, device=None,
                 window_mass: float = 1e-9, chunk: int = 1 << 16) -> None:
        super().__init__(grid, means, sigma, dtype=dtype, device=device)
        if not (0.0 < window_mass < 1.0):
            raise InputError("solver.window_mass", f"must lie in (0, 1), got {window_mass}")
        U, N, d = means.shape
        self.chunk = int(chunk)
        flat = means.reshape(U * N, d).to(self.device, torch.float64)
        h = grid.width
        lo = torch.as_tensor(grid.lo, dtype=torch.float64, device=self.device)
        uni = self.noise.uniform
        self.halfwidth = [window_halfwidth(float(self.sigma[a]), float(h[a]), window_mass / d, uni)
                          for a in range(d)]

        values, inverses, self.heads, self.tails, self.row_ids = _stages(flat)
        kept = torch.ones(U * N, dtype=torch.float64, device=self.device)
        self.factors = []
        for a in range(d):
            vals, inv = values[a], inverses[a]
            F = axis_factors(grid, a, vals, float(self.sigma[a]), uni)  # [M_a, n_a]
            centre = torch.floor((vals - lo[a]) / h[a])
            w = self.halfwidth[a]
            j = torch.arange(grid.cells[a], device=self.device, dtype=torch.float64)
            F = torch.where((j[None, :] - centre[:, None]).abs() <= w, F, torch.zeros_like(F))
            # mass kept by the window (unclipped by the grid) for the lost-mass report
            a_edge = (lo[a] + (centre - w) * h[a] - vals) / self.sigma[a]
            b_edge = (lo[a] + (centre + w + 1) * h[a] - vals) / self.sigma[a]
            kept = kept * self.noise.mass(a_edge, b_edge)[inv]
            self.factors.append(F.to(dtype))
        del values
        self._axis_inverses = inverses
        self.lost_mass_max = float((1.0 - kept).max().clamp(min=0.0))
        self.terms_per_row = math.prod(min(n, 2 * w + 1) for n, w in zip(grid.cells, self.halfwidth))

        # distinct tuples (m_k, ..., m_{d-1}) per stage; row_ids: [U·N] → tuple of stage 0
        self.stage_sizes = [int(h_.shape[0]) for h_ in self.heads]
        self.full_product = _full_products([F.shape[0] for F in self.factors], self.stage_sizes)
        self.gathered = [None] * d
        self.pairs = [None] * d  # full-product stages: flat (head, tail) index into the GEMM
        for k in range(d - 1):
            if self.full_product[k]:
                # once here instead of two [R] temporaries in every sweep
                self.pairs[k] = self.heads[k] * self.stage_sizes[k + 1] + self.tails[k]
                self.heads[k] = self.tails[k] = None
            else:
                self.gathered[k] = self.factors[k][self.heads[k]].T.contiguous()  # [n_k, G_k]

    @property
    def expectation_error(self) -> float:
        """Rounding bound from the order of operations of :meth:`prepare` (DESIGN §6).

        Axis a is contracted by dot products over n_a entries of which at most
        k_a = min(n_a, 2w_a + 1) are non-zero (the window); the exact zeros add nothing, so in
        any order, GEMM blocking or FMA, an output errs by ≤ γ_{k_a}·Σ_j F̂[g, j]·|T̂_j|
        (Higham §3.1; all terms are non-negative). The factors F̂ are float64 masses off by
        ``factor_error(k_a)`` per row, then rounded to the dtype (relative u): a row of F̂
        differs from the exact one by e_a ≤ factor_error(k_a) + u·(1 + factor_error(k_a)) in
        ℓ1, so ‖F̂ row‖₁ ≤ 1 + e_a. Stage a thus errs by s_a·(1 + E_{a−1}) with
        s_a = γ_{k_a}·(1 + e_a) + e_a, and :func:`compose_errors` chains the d stages. The
        gather (``take``) and the selection of the used (head, tail) pairs are exact. The
        factors are computed on float edges: each of a row's k_a + 1 edges adds
        :func:`edge_error` to e_a.
        """
        u = unit_roundoff(self.dtype)
        cast = 0.0 if self.dtype == torch.float64 else u
        stages = []
        for a, (n, w) in enumerate(zip(self.grid.cells, self.halfwidth)):
            k = min(n, 2 * w + 1)
            e = factor_error(k) + (k + 1) * edge_error(self.grid, a, self.sigma[a],
                                                       self.noise.uniform)
            e = e + cast * (1.0 + e)
            stages.append(gamma(k, u) * (1.0 + e) + e)
        return compose_errors(stages)

    @classmethod
    def estimate(cls, grid, means, sigma, L, *, dtype=torch.float64, window_mass: float = 1e-9,
                 chunk: int = 1 << 16) -> dict:
        """Bytes of the kernel before it is built (DESIGN §6), from its exact stage structure
        (the distinct means per axis M_a and the distinct tuples per stage G_k, found by the
        ``unique`` calls the build makes, about 40 B per row for the estimate's duration):
        static, as :meth:`static_bytes`; build, the constructor's temporaries beyond the static
        part: the kept-mass vector, the uniques of the axes and of the pair keys (measured
        32 B per row at 9·10⁶ and 3.6·10⁷ rows) beside one block of the factors' temporaries
        (:func:`axis_factor_temporaries`), plus the float64 factors with their windowed copy;
        prepared, one sweep's peak of :meth:`prepare` for L value vectors
        (:func:`_prepare_peak`)."""
        U, N, d = (int(x) for x in means.shape)
        e = torch.empty((), dtype=dtype).element_size()
        M, G, full = _structure(means.reshape(-1, d))
        cells, R = grid.cells, U * N
        factors = max(axis_factor_temporaries(m, n) for m, n in zip(M, cells))
        build = 32 * R + factors + 2 * 8 * max(m * n for m, n in zip(M, cells))
        return dict(static=_static_bytes(cells, M, G, full, R, e), build=build,
                    prepared=_prepare_peak(cells, M, G, full, int(chunk), int(L), e))

    def static_bytes(self) -> int:
        n = sum(F.numel() for F in self.factors) + sum(
            g.numel() for g in self.gathered if g is not None)
        idx = self.row_ids.numel() + sum(
            t.numel() for t in (*self.heads, *self.tails, *self.pairs, *self._axis_inverses)
            if t is not None)
        return n * self.element_size + 8 * idx

    def prepared_bytes(self, L: int) -> int:
        M = [F.shape[0] for F in self.factors]
        return _prepare_peak(self.grid.cells, M, self.stage_sizes, self.full_product,
                             self.chunk, int(L), self.element_size)

    def prepare(self, values: torch.Tensor) -> torch.Tensor:
        """Contract every axis; returns [L, G_0], the expectation of each distinct row tuple."""
        grid, d = self.grid, self.grid.dim
        L = values.shape[0]
        V = values.reshape(L, *grid.cells)
        # stage d-1: GEMM over the last axis
        T = V.reshape(-1, grid.cells[-1]) @ self.factors[d - 1].T
        T = T.reshape(L, *grid.cells[:-1], -1)
        for k in range(d - 2, -1, -1):
            if self.full_product[k]:
                # [..., n_k, G_{k+1}] → [..., M_k, G_{k+1}] by one GEMM, then pick the pairs used
                P = torch.matmul(self.factors[k], T)
                T = P.reshape(*P.shape[:-2], -1)[..., self.pairs[k]]
                continue
            Fk = self.gathered[k]
            G = Fk.shape[1]
            out = T.new_empty(*T.shape[:-2], G)
            for s in range(0, G, self.chunk):
                e = min(G, s + self.chunk)
                out[..., s:e] = torch.einsum("...jg,jg->...g", T[..., self.tails[k][s:e]], Fk[:, s:e])
            T = out
        return T.reshape(L, -1)

    def row_factors(self):
        """Explicit windowed rows: (flat cell indices [R, W], probabilities [R, W]) as numpy,
        R = U·N rows in (u, n) order, W = ∏ window widths (entries outside the grid have p = 0).
        For exports and cross-checks of small grids only."""
        cells, d = self.grid.cells, self.grid.dim
        inverses = self._axis_inverses
        idx = torch.zeros(len(inverses[0]), 1, dtype=torch.long, device=self.device)
        val = torch.ones(len(inverses[0]), 1, dtype=torch.float64, device=self.device)
        for a in range(d):
            W = min(cells[a], 2 * self.halfwidth[a] + 1)
            F = self.factors[a].double()
            start = (F > 0).float().argmax(dim=1).clamp(max=cells[a] - W)  # first kept cell
            cols = start[:, None] + torch.arange(W, device=self.device)  # [M_a, W]
            vals = torch.gather(F, 1, cols)
            c, v = cols[inverses[a]], vals[inverses[a]]  # [R, W]
            idx = (idx[:, :, None] * cells[a] + c[:, None, :]).reshape(len(c), -1)
            val = (val[:, :, None] * v[:, None, :]).reshape(len(c), -1)
        return idx.cpu().numpy(), val.cpu().numpy()

    def gather(self, prepared: torch.Tensor, inputs: slice, cells: slice = slice(None)) -> torch.Tensor:
        return take_rows(prepared, self.row_ids, inputs, self.n_inputs, self.n_cells, cells)
