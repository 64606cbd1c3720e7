"""Banded products of an interval kernel's per-axis factor matrices (DESIGN §10).

A GEMM step of the contractions and of the ``product`` backup multiplies the factor matrix of
an axis, [R_d, n_d] with each axis-row's window of W_d cells and zeros elsewhere, by the value
columns [n_d, M]. Axis-rows come in the order of their window starts, so runs of consecutive
rows (a band) need only the columns between their first start and their last window end: the
products write straight into their rows, and the sums skip exact zeros only (they stay within
the n_d terms the rounding margins allow for). A cost model (multiply-adds plus a fixed cost a
call) picks the rows per band, or the dense product. The product backup stacks each band's
lower factors over its upper ones (one product per band, :func:`band_pairs`).

Everything is cached in the kernel's cache under its stamp (factors, starts, ō), like the
dense matrices.
"""

from __future__ import annotations

import itertools
import uuid
from typing import Optional, Union

import torch

__all__ = ["axis_matmul", "stacked_product", "band_pairs", "band_size", "band_runs",
           "band_blocks", "tensor_uid", "BAND_ROWS", "GEMM_CALL_MACS", "DENSE_CACHE",
           "CACHE_KEYS"]

#: elements up to which :meth:`~ssr_torch.imdp.kernel.IntervalKernel.dense_axis` keeps its
#: matrix between sweeps (and bands are made of it)
DENSE_CACHE = 1 << 22
#: the runs of axis-rows the bands try (rows per band)
BAND_ROWS = (32, 64, 128, 256)
#: a GEMM call's fixed cost in multiply-adds (about 25 µs on the 2-core CPU, float64: the
#: measured time of small band products beyond their multiply-adds at the dense rate)
GEMM_CALL_MACS = 1_000_000
#: the first items of the kernel cache's keys this module writes (they depend only on the
#: factor tables, so a policy's kernel sharing them may keep them)
CACHE_KEYS = ("bands", "band_blocks", "band_size", "band_pairs")

_UIDS = itertools.count()
_PROCESS = uuid.uuid4().hex  # a tensor pickled by another process keeps that one's numbers


def tensor_uid(t: torch.Tensor) -> tuple:
    """A number of the tensor's own for the kernels' cache stamps, given once and kept on it:
    unlike id(), which a new tensor takes over once the old one is freed (an ō replaced by
    a looser one then met the former's cached coefficients: 1.0 bounded where 0 holds)."""
    uid = getattr(t, "_ssr_uid", None)
    if uid is None:
        uid = t._ssr_uid = (_PROCESS, next(_UIDS))
    return uid


def axis_matmul(kernel, d: int, upper: Union[bool, str, None], X: torch.Tensor
                ) -> torch.Tensor:
    """The kernel's dense factor matrix of axis d (``upper``: False, True, "diff" for
    P̲ − P̄, None for both stacked) times X [n_d, M]: [R_d, M] (or [2 R_d, M]).

    Where the dense matrix is kept, in bands (:func:`band_size`): runs of consecutive
    axis-rows, each multiplied with only the rows of X between its first window start and
    its last window end (the other columns of the band are zeros)."""
    D = kernel.dense_axis(d, upper)
    M = X.shape[1]
    halves = 1 if upper is not None else 2
    best = band_size(kernel, d, M, rows=halves, calls=halves)
    if best is None:
        return D @ X
    blocks = band_blocks(kernel, d, upper, best)
    out = X.new_empty(D.shape[0], M)
    for (r0, r1, c0, c1), B in blocks:
        torch.matmul(B, X[c0:c1], out=out[r0:r1])
    return out


def band_pairs(kernel, d: int, M: int) -> Optional[tuple]:
    """The product step's bands for M columns (cached), or None where the dense product
    is cheaper: (blocks [(c0, c1, [2·rows, c1 − c0])], each a run of :func:`band_runs`
    with its lower factors over its upper ones and zero rows padding the last run to the
    others' length; the window starts [bands·rows] and c_lo, c_hi [bands, rows, 1] of
    the kernel's ``_robust_coefficients``, padded alike)."""
    best = band_size(kernel, d, M, rows=2, calls=1)
    if best is None:
        return None
    key = ("band_pairs", d, best) + kernel._stamp(d)  # one copy per band size, whatever M
    if key not in kernel._cache:
        kernel._cache[key] = _make_band_pairs(kernel, d, best)
    return kernel._cache[key]


def stacked_product(kernel, d: int, X: torch.Tensor) -> tuple:
    """The product step's factor products for X [n_d, M]: (ab [bands, 2, rows, M], each
    band's lower factors times X over its upper ones; the window starts [bands·rows] and
    c_lo, c_hi [bands, rows, 1] of the kernel's ``_robust_coefficients``, padded as the
    bands are), in the bands of :func:`band_pairs`, or as one band of every row (the dense
    stacked matrix) where those do not pay."""
    M = X.shape[1]
    pair = band_pairs(kernel, d, M)
    if pair is None:
        R = kernel.starts[d].shape[0]
        c_lo, c_hi, _ = kernel._robust_coefficients(d)
        ab = (kernel.dense_axis(d, None) @ X).view(1, 2, R, M)
        return ab, kernel.starts[d], c_lo.view(1, R, 1), c_hi.view(1, R, 1)
    blocks, s_pad, lo_pad, hi_pad = pair
    nb, size = len(blocks), s_pad.shape[0] // len(blocks)
    ab = X.new_empty(nb, 2, size, M)
    for i, (c0, c1, B) in enumerate(blocks):
        torch.matmul(B, X[c0:c1], out=ab[i].view(2 * size, M))
    return ab, s_pad, lo_pad, hi_pad


def band_size(kernel, d: int, M: int, *, rows: int, calls: int) -> Optional[int]:
    """The rows per band (one of :data:`BAND_ROWS`) for products of ``rows`` stacked
    factor matrices of axis d with M columns, ``calls`` products per band (cached); None
    where no band size costs less than 0.9 of the dense product (multiply-adds, plus
    :data:`GEMM_CALL_MACS` a call) or the dense matrix is not kept between sweeps."""
    key = ("band_size", d, M, rows, calls) + kernel._stamp(d)
    if key not in kernel._cache:
        R, n = kernel.starts[d].shape[0], kernel.grid.cells[d]
        best, cost = None, rows * R * n * M + GEMM_CALL_MACS
        if rows * R * n <= DENSE_CACHE:  # as dense_axis: kept between sweeps
            for size in BAND_ROWS:
                if size >= R:
                    break
                runs = band_runs(kernel, d, size)
                c = rows * size * M * sum(c1 - c0 for _, _, c0, c1 in runs) \
                    + calls * len(runs) * GEMM_CALL_MACS
                if c < 0.9 * cost:
                    best, cost = size, c
        kernel._cache[key] = best
    return kernel._cache[key]


def _make_band_pairs(kernel, d: int, best: int) -> tuple:
    """The blocks, starts and coefficients of :func:`band_pairs` for bands of ``best``
    rows."""
    R = kernel.starts[d].shape[0]
    runs = band_runs(kernel, d, best)
    lo, hi = kernel._dense_axis(d, False), kernel._dense_axis(d, True)
    blocks = []
    for r0, r1, c0, c1 in runs:
        B = lo.new_zeros(2, best, c1 - c0)
        B[0, :r1 - r0] = lo[r0:r1, c0:c1]
        B[1, :r1 - r0] = hi[r0:r1, c0:c1]
        blocks.append((c0, c1, B.view(2 * best, c1 - c0)))
    pad = len(runs) * best - R
    s = kernel.starts[d]
    s_pad = torch.cat([s, s[-1:].expand(pad)])
    c_lo, c_hi, _ = kernel._robust_coefficients(d)
    shape = (len(runs), best, 1)
    lo_pad = torch.cat([c_lo, c_lo.new_zeros(pad)]).view(shape)
    hi_pad = torch.cat([c_hi, c_hi.new_zeros(pad)]).view(shape)
    return blocks, s_pad, lo_pad, hi_pad


def band_runs(kernel, d: int, size: int) -> list:
    """[(r0, r1, c0, c1)]: axis-rows r0…r1 − 1 of axis d (runs of ``size``) and the
    columns c0…c1 − 1 their windows cover (cached)."""
    key = ("bands", d, size) + kernel._stamp(d)  # the starts and W it was made from
    if key not in kernel._cache:
        s = kernel.starts[d]
        R, W, n = s.shape[0], int(kernel.lower[d].shape[1]), kernel.grid.cells[d]
        nb = -(-R // size)
        runs_s = torch.cat([s, s[-1:].expand(nb * size - R)]).view(nb, size)  # last run padded
        c0 = runs_s.amin(dim=1).tolist()
        c1 = (runs_s.amax(dim=1) + W).clamp(max=n).tolist()
        kernel._cache[key] = [(r0, min(R, r0 + size), a, b)
                              for r0, a, b in zip(range(0, R, size), c0, c1)]
    return kernel._cache[key]


def band_blocks(kernel, d: int, upper: Union[bool, str, None], size: int) -> list:
    """[((r0, r1, c0, c1), block)] of :func:`band_runs`, each block the contiguous
    [r1 − r0, c1 − c0] part of the dense factor matrix (both halves of a stacked one;
    cached with it)."""
    key = ("band_blocks", d, upper, size) + kernel._stamp(d)
    if key not in kernel._cache:
        D = kernel.dense_axis(d, upper)
        R = kernel.starts[d].shape[0]
        runs = band_runs(kernel, d, size)
        offsets = (0,) if upper is not None else (0, R)
        kernel._cache[key] = [((o + r0, o + r1, c0, c1),
                               D[o + r0:o + r1, c0:c1].contiguous())
                              for o in offsets for r0, r1, c0, c1 in runs]
    return kernel._cache[key]
