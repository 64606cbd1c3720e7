"""The snapped-convolution backend (``solver.backend=conv``, order ``solver.snap`` = s ≥ 1).

DESIGN §4: the mean m = f0(x̃, ũ) is first rounded to the lattice c_0 + k·h/s (c_0 the centre of
cell 0). Write k = s·j + φ with phase φ ∈ {0, …, s−1}: the snapped mean sits φh/s beyond the
centre of cell j, so the per-axis probability of landing in cell j + δ depends only on (δ, φ):

    K_φ[δ] = Φ((δh + h/2 − φh/s)/σ) − Φ((δh − h/2 − φh/s)/σ),   |δ| ≤ w

(a uniform noise: the overlap of its support with that cell, :func:`uniform_taps`).

E[V(x̃⁺) | x̃, ũ] is then the correlation C_φ(j) = Σ_δ ∏_d K_{φ_d}[δ_d] V(j + δ) of V with one of
s^d separable kernels, read at the snapped index j of the row. Each sweep computes the C_φ
axis by axis and then gathers one entry per (input, cell). Values outside the grid are 0 (the
outside state), so C_φ(j) is only non-zero for −w ≤ j < n + w (the padded range).

Only the indices that some row reads are computed: per axis a, the snapped indices of all rows
lie in [j_lo, j_hi] (rounding is monotone, so these are the indices of the extreme means), and
pass a produces C along axis a on that sub-range only, R_a = j_hi − j_lo + 1 entries (clipped to
the padded range) per phase. The means of a bounded or contracting system hit a small part of
the padded range (BAS at 50·50·20·20 cells: R = 85·85·6·9 of 102·102·48·42). Pass a is either
a GEMM with the banded Toeplitz matrix T_a [s·R_a, n_a] (``direct``: exact sums of the window's
non-negative products) or an FFT correlation computed in chunks of lines (``fft``: long
windows); ``auto`` picks the cheaper by a measured cost model. The prepared tensor is
[L, ∏_a s·R_a] with axis a's coordinate φ_a·R_a + (j_a + w_a − r0_a).

The snapping moves the mean by at most h/(2s) per axis; that error, r_s in the whitened norm,
enters ε2/δ2 (``similarity.stage2_linear(..., snap=s)``), so the certificate stays sound.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from fractions import Fraction
from typing import List, Optional, Tuple

import torch

from ..errors import InputError
from .base import (Kernel, axis_noise, factor_error, gamma, interval_mass, register,
                   take_rows, unit_roundoff)
from .exact import window_halfwidth

__all__ = ["ConvKernel", "snap_means", "fft_error", "ConvLayout", "conv_layout", "uniform_taps"]

#: rows (input × cell pairs) per chunk when building the gather index
INDEX_CHUNK = 1 << 19
#: bytes of FFT temporaries per chunk of lines in an FFT axis pass
FFT_CHUNK_BYTES = 1 << 27
#: cost model of ``auto`` (nanoseconds per line of an axis; timed per line on the 2-core CPU,
#: float64, load ~4, for n = 50…2000 and w = 5…285): a GEMM pass costs about
#: GEMM_NS_PER_FMA·n·s·R (0.05 ns per multiply-add for n ≥ 400, up to 0.3 for n = 50), an FFT
#: pass FFT_NS_PER_POINT·(1 + s)·L·log2(L) (one forward, s inverse transforms of length L);
#: the GEMM wins up to n ≈ 1000 at σ/h ≈ 45, the FFT for long axes with short windows
GEMM_NS_PER_FMA = 0.06
FFT_NS_PER_POINT = 2.0
#: assumed accuracy of the FFT libraries' twiddle factors, in units of u (``fft_error``)
TWIDDLE_ULPS = 8.0
#: γ_c of one radix-2 level of the FFT error bound (Higham's butterfly needs c = 4; ``fft_error``)
BUTTERFLY_GAMMA = 10


def fft_error(L: int, dtype: torch.dtype) -> float:
    """Relative 2-norm error ε_L of a length-L FFT (or inverse) computed in ``dtype``.

    Higham, Accuracy and Stability of Numerical Algorithms (2nd ed.), Thm 24.2: radix-2
    Cooley–Tukey satisfies ‖ŷ − y‖₂ ≤ ε_L‖y‖₂ with ε_L = log2(L)·η / (1 − log2(L)·η),
    η = µ + γ_4(√2 + µ), µ the error of the computed twiddle factors. Assumptions for pocketfft
    (CPU) and cuFFT (CUDA) on our lengths 2^a·3^b·5^c: each radix-r pass counts as log2(r)
    levels with γ_4 widened to γ_10 — a radix-r pass computed as r-point DFTs of r products errs
    by ≤ √r·γ_{r+2} in the 2-norm, ≤ log2(r)·γ_10·√2 for r ≤ 5 — and twiddles are accurate
    to µ = 8u (pocketfft computes them in higher precision, µ ≈ u). The real transforms
    (rfft/irfft) are assumed to obey the same bound; experiments/gpu_check.py measures cuFFT.
    """
    u = unit_roundoff(dtype)
    mu = TWIDDLE_ULPS * u
    x = math.log2(max(L, 2)) * (mu + gamma(BUTTERFLY_GAMMA, u) * (math.sqrt(2.0) + mu))
    return math.inf if x >= 1.0 else x / (1.0 - x)


def _lattice(grid, means: torch.Tensor, snap: int) -> Tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """k = round((m − c_0)/(h/s)) as float64 (exact integers), with c_0 and h/s, [..., d].

    The one formula of the snapping: :func:`snap_means` (and so the controller's coupling,
    :mod:`ssr_torch.refinement`) and the kernel's gather index both use it. Every step
    (subtraction, division by a positive constant, rounding) is monotone in m.
    """
    h = torch.as_tensor(grid.width, dtype=torch.float64, device=means.device)
    c0 = torch.as_tensor(grid.lo, dtype=torch.float64, device=means.device) + h / 2
    return torch.round((means.to(torch.float64) - c0) / (h / snap)), c0, h


def snap_means(grid, means: torch.Tensor, snap: int) -> tuple:
    """Round means to the lattice c_0 + k·h/s.

    Args:
        means: [..., d].
    Returns:
        (snapped means [..., d] float64, cell index j [..., d] long, phase φ [..., d] long).
    """
    kf, c0, h = _lattice(grid, means, snap)
    k = kf.long()
    j = torch.div(k, snap, rounding_mode="floor")
    phase = k - snap * j
    return c0 + k.to(torch.float64) * (h / snap), j, phase


def uniform_taps(w: int, s: int, h: float, r: float) -> Tuple[torch.Tensor, torch.Tensor]:
    """The taps K_φ[δ] of a uniform noise U[−r, r] (|δ| ≤ w, φ < s) and each phase's window
    mass, float64 [s, 2w + 1] and [s], from exact rational arithmetic: K_φ[δ] is the length of
    [(δ − ½ − φ/s)h, (δ + ½ − φ/s)h] ∩ [−r, r] over 2r, rounded once to nearest (each tap off
    by ≤ u relative, so a row's ℓ1 error is below :func:`factor_error`). Computing the cell
    offsets in floats instead would err relative to their size, not to the overlap's."""
    H, R = Fraction(h), Fraction(r)
    taps, window = [], []
    for phi in range(s):
        row = []
        for delta in range(-w, w + 1):
            a = (delta - Fraction(1, 2) - Fraction(phi, s)) * H
            row.append(max(Fraction(0), min(a + H, R) - max(a, -R)) / (2 * R))
        taps.append([float(t) for t in row])
        window.append(float(sum(row)))
    return (torch.tensor(taps, dtype=torch.float64), torch.tensor(window, dtype=torch.float64))


def _fast_length(n: int) -> int:
    """Smallest 2^a·3^b·5^c ≥ n (FFT-friendly)."""
    best = 1 << max(0, (n - 1).bit_length())
    p5 = 1
    while p5 < best:
        p35 = p5
        while p35 < best:
            p = p35
            while p < n:
                p *= 2
            best = min(best, p)
            p35 *= 3
        p5 *= 5
    return best


@dataclass(frozen=True)
class ConvLayout:
    """Sizes of a conv kernel, known before anything large is allocated (:func:`conv_layout`).

    Attributes (one entry per axis a):
        halfwidth: w_a; padded: n_a + 2w_a; start: r0_a, the first padded index computed;
        extent: R_a, the padded indices computed per phase; methods: ``direct`` or ``fft``;
        nfft: FFT length of the axis.
    """

    cells: tuple
    snap: int
    halfwidth: tuple
    padded: tuple
    start: tuple
    extent: tuple
    methods: tuple
    nfft: tuple
    n_rows: int
    order: tuple

    @property
    def out_sizes(self) -> list:
        """[d + 1] sizes per value vector of X_i, the tensor after the first i passes in
        ``order`` (X_0 = the values)."""
        sizes = list(self.cells)
        out = [math.prod(sizes)]
        for a in self.order:
            sizes[a] = self.snap * self.extent[a]
            out.append(math.prod(sizes))
        return out

    def prepared_entries(self) -> int:
        """Entries per value vector of the prepared tensor: ∏ s·R_a plus the zero slot."""
        return self.out_sizes[-1] + 1

    def pass_peak_entries(self) -> int:
        """The most entries per value vector alive during :meth:`ConvKernel.prepare`: input and
        output of a pass (FFT passes: plus their transposed copies; the chunked transforms'
        temporaries are counted by :meth:`ConvKernel.prepared_bytes`), then X_d and the
        prepared copy."""
        X = self.out_sizes
        peak = X[-1] + self.prepared_entries()
        for i, a in enumerate(self.order):
            peak = max(peak, (2 if self.methods[a] == "fft" else 1) * (X[i] + X[i + 1]))
        return peak


def conv_layout(grid, means: torch.Tensor, sigma, *, snap: int = 1, window_mass: float = 1e-9,
                method: str = "auto") -> ConvLayout:
    """The window, the computed index range and the method of every axis (cheap: one min and
    max over the means, [U, N, d]); :class:`ConvKernel` and the memory estimate share it."""
    if int(snap) != snap or snap < 1:
        raise InputError("solver.snap", f"must be a positive integer, got {snap}")
    if not (0.0 < window_mass < 1.0):
        raise InputError("solver.window_mass", f"must lie in (0, 1), got {window_mass}")
    if method not in ("auto", "fft", "direct"):
        raise InputError("solver.conv_method", f"must be auto, fft or direct, got {method!r}")
    s = int(snap)
    U, N, d = means.shape
    h = grid.width
    # +1: the snapped mean may sit up to h(s−1)/s beyond the centre of its cell
    noise = axis_noise(sigma)
    halfwidth = [window_halfwidth(noise[a], float(h[a]), window_mass / d, noise.uniform) + 1
                 for a in range(d)]
    padded = [n + 2 * w for n, w in zip(grid.cells, halfwidth)]
    flat = means.reshape(-1, d)
    ext = torch.stack([flat.amin(0), flat.amax(0)]) if flat.shape[0] else torch.zeros(2, d)
    kf, _, _ = _lattice(grid, ext, s)
    jlo, jhi = torch.floor(kf / s).tolist()  # exact: |k| < 2^52
    start, extent, methods, nfft = [], [], [], []
    for a in range(d):
        P, w, n = padded[a], halfwidth[a], grid.cells[a]
        r0 = int(min(max(jlo[a] + w, 0), P - 1))
        r1 = int(max(min(jhi[a] + w, P - 1), r0)) + 1
        start.append(r0)
        extent.append(r1 - r0)
        L = _fast_length(n + 2 * w)
        nfft.append(L)
        if method != "auto":
            methods.append(method)
        else:
            gemm = GEMM_NS_PER_FMA * n * s * (r1 - r0)
            fft = FFT_NS_PER_POINT * (1 + s) * L * math.log2(max(L, 2))
            methods.append("direct" if gemm <= fft else "fft")
    # the passes that shrink the tensor most (s·R_a / n_a smallest) first: every later pass
    # then works on fewer lines (BAS 50·50·20·20: x3, x4 first, 20× less work than in order)
    order = sorted(range(d), key=lambda a: (s * extent[a] / grid.cells[a], a))
    return ConvLayout(tuple(grid.cells), s, tuple(halfwidth), tuple(padded), tuple(start),
                      tuple(extent), tuple(methods), tuple(nfft), U * N, tuple(order))


@register("conv")
class ConvKernel(Kernel):
    """Snapped-convolution kernel. Options: ``snap`` (s, default 1), ``window_mass`` (default
    1e-9), ``method`` (``auto`` | ``fft`` | ``direct``)."""

    def __init__(self, grid, means, sigma, *, dtype=torch.float64, device=None, snap: int = 1,
                 window_mass: float = 1e-9, method: str = "auto") -> None:
        super().__init__(grid, means, sigma, dtype=dtype, device=device)
        lay = conv_layout(grid, means, self.noise, snap=snap, window_mass=window_mass,
                          method=method)
        self.layout = lay
        self.snap = s = lay.snap
        U, N, d = means.shape
        h = grid.width
        self.halfwidth, self.padded = list(lay.halfwidth), list(lay.padded)
        self.methods: List[str] = list(lay.methods)
        self.nfft: List[int] = list(lay.nfft)
        self.taps: List[torch.Tensor] = []  # per axis [s, 2w+1]: K_φ[δ], δ = −w..w
        self.toeplitz: List[Optional[torch.Tensor]] = []  # direct axes: [s·R, n]
        self.spectra: List[Optional[torch.Tensor]] = []  # FFT axes: [s, nfft//2+1]
        self.half_mass: List[Optional[torch.Tensor]] = []  # FFT axes: [s, R], ½·(K_φ ⋆ 1_grid)
        kept = 1.0
        for a in range(d):
            w, sig, n = self.halfwidth[a], float(self.sigma[a]), grid.cells[a]
            r0, R = lay.start[a], lay.extent[a]
            if self.noise.uniform:
                K, window = uniform_taps(w, s, float(h[a]), sig)
                K, window = K.to(self.device), window.to(self.device)
            else:
                delta = torch.arange(-w, w + 1, dtype=torch.float64, device=self.device)
                phi = torch.arange(s, dtype=torch.float64, device=self.device)[:, None]
                lo_z = (delta * h[a] - h[a] / 2 - phi * h[a] / s) / sig
                K = interval_mass(lo_z, lo_z + h[a] / sig)  # [s, 2w+1]
                window = interval_mass((-w * h[a] - h[a] / 2 - phi[:, 0] * h[a] / s) / sig,
                                       (w * h[a] + h[a] / 2 - phi[:, 0] * h[a] / s) / sig)
            kept *= float(window.min())
            Kd = K.to(dtype)
            self.taps.append(Kd)
            if self.methods[a] == "fft":
                L = self.nfft[a]
                # full convolution with g[t] = K[w − t]: y[m] = C(m − w), m = 0 .. n+2w−1
                self.spectra.append(torch.fft.rfft(K.flip(-1), n=L).to(
                    torch.complex128 if dtype == torch.float64 else torch.complex64))
                # the FFT correlates x − ½ (half the 2-norm, so half the FFT error bound) and
                # adds back ½ times the correlation of the grid's indicator (a direct float64
                # sum, on the CPU: cuDNN might pick an FFT algorithm)
                ones = torch.ones(1, 1, n, dtype=torch.float64)
                B = torch.nn.functional.conv1d(torch.nn.functional.pad(ones, (2 * w, 2 * w)),
                                               K.cpu()[:, None, :])[0]
                self.half_mass.append((0.5 * B[:, r0:r0 + R]).to(device=self.device, dtype=dtype))
                self.toeplitz.append(None)
            else:
                # T[φ, m, i] = K_φ[i − (r0 + m) + 2w]: output m (padded index r0 + m) sums the
                # window's values V[i], i ∈ [r0 + m − 2w, r0 + m] ∩ [0, n) (zeros elsewhere)
                t = (torch.arange(n, device=self.device)[None, :]
                     - torch.arange(r0, r0 + R, device=self.device)[:, None] + 2 * w)
                inside = (t >= 0) & (t <= 2 * w)
                T = torch.where(inside[None], Kd[:, t.clamp(0, 2 * w)], Kd.new_zeros(()))
                self.toeplitz.append(T.reshape(s * R, n))
                self.spectra.append(None)
                self.half_mass.append(None)
        self.lost_mass_max = max(0.0, 1.0 - kept)
        self.terms_per_row = math.prod(min(n, 2 * w + 1) for n, w in zip(grid.cells, self.halfwidth))
        self._build_index(means)

    def _build_index(self, means: torch.Tensor) -> None:
        """Gather index [U·N]: the flat position of each row's (phase, snapped index) in the
        prepared tensor, or the zero slot (value 0) when the window misses the grid. Built in
        chunks of rows so that its temporaries stay small."""
        lay, s, d = self.layout, self.snap, self.grid.dim
        U, N = means.shape[0], means.shape[1]
        f = dict(dtype=torch.float64, device=self.device)
        shift = torch.as_tensor([w - r0 for w, r0 in zip(lay.halfwidth, lay.start)], **f)
        R = torch.as_tensor(lay.extent, **f)
        sizes = [s * r for r in lay.extent]
        strides = torch.as_tensor([math.prod(sizes[a + 1:]) for a in range(d)], **f)
        self.zero_slot = math.prod(sizes)
        flat = means.reshape(U * N, d)
        self.index = torch.empty(U * N, dtype=torch.long, device=self.device)
        top = R - 1
        for r0 in range(0, U * N, INDEX_CHUNK):
            kf, _, _ = _lattice(self.grid, flat[r0:r0 + INDEX_CHUNK].to(self.device), s)
            if s > 1:
                j = torch.floor(kf / s)  # exact (|k| < 2^52), the same j as snap_means
                coord = kf.sub_(j * s).mul_(R)  # φ·R (in place of k)
            else:
                j, coord = kf, None
            pos = j.add_(shift)  # position in the computed range of each axis, valid in [0, R)
            outside = torch.maximum(pos.neg(), pos - top).amax(dim=-1) > 0
            coord = pos if coord is None else coord.add_(pos)  # φ·R + pos, exact integers
            flat_idx = coord @ strides  # < 2^53: exact in float64
            self.index[r0:r0 + INDEX_CHUNK] = flat_idx.masked_fill_(
                outside, float(self.zero_slot)).long()

    @classmethod
    def estimate(cls, grid, means, sigma, L: int, *, dtype=torch.float64, snap: int = 1,
                 window_mass: float = 1e-9, method: str = "auto") -> dict:
        """Bytes of the kernel before it is built: ``static`` (index, Toeplitz matrices,
        spectra), ``build`` (temporaries of the constructor beyond the static part) and
        ``prepared`` (:meth:`prepared_bytes` for L value vectors)."""
        lay = conv_layout(grid, means, sigma, snap=snap, window_mass=window_mass, method=method)
        e = torch.empty((), dtype=dtype).element_size()
        return dict(static=_static_bytes(lay, e), build=_build_bytes(lay, len(grid.cells)),
                    prepared=_prepared_bytes(lay, L, e))

    def static_bytes(self) -> int:
        return _static_bytes(self.layout, self.element_size)

    def prepared_bytes(self, L: int) -> int:
        return _prepared_bytes(self.layout, L, self.element_size)

    @property
    def expectation_error(self) -> float:
        """Rounding bound from the axis passes of :meth:`prepare` (DESIGN §6).

        Pass a correlates each line x (n_a entries with |x − x*| ≤ E, x* ∈ [0, 1] the exact
        values) with the float64 taps g of one phase (2w_a + 1 masses, ℓ1 error
        e = ``factor_error(2w_a + 1)`` against the exact ones, ‖g‖₁ ≤ 1 + e). The exact taps
        sum to ≤ 1, so the input error passes through unamplified: E_a = E + (error of the
        pass), composed in the order the passes run (``layout.order``). The gather is exact,
        and so is computing only a sub-range of the outputs.

        Direct pass (a GEMM with the banded Toeplitz matrix T_a of the taps rounded to the
        dtype, e' = e + u(1 + e)): each output is a dot product over n_a entries of which at
        most k = min(n_a, 2w_a + 1) are non-zero; the exact zeros add nothing in any order,
        blocking or FMA (0·x + y = y exactly), so it errs by ≤ γ_k·Σ|T̂||x̂| (Higham §3.1):
        E_a = E + (1 + E)·(γ_k·(1 + e') + e').

        FFT pass: x' = fl(x − ½) (error ≤ u(½ + E)), z = IFFT(X ⊙ Ĝ) with X = FFT(x') of
        length L and Ĝ the spectrum of g computed in float64 and rounded to the dtype, then
        y = fl(z + ½B̂) with B̂ = g ⋆ 1_grid from a float64 direct sum, rounded to the dtype
        (|B̂ − g ⋆ 1_grid| ≤ dB = γ_{2w+1}(u64)(1 + e) + u(1 + e)(1 + γ)). With ε = ``fft_error(L, dtype)``, ε64 its float64
        value, ‖G‖∞ ≤ ‖g‖₁ = g1, ‖ΔĜ‖∞ ≤ ‖ΔĜ‖₂ ≤ ε64·√L·g1 (+ u·|Ĝ| from the cast) =: dG,
        Gm = g1 + dG, c = √2·γ_2 (a complex product, Higham Lemma 3.5), ‖IFFT(v)‖∞ ≤
        ‖v‖₂/√L and ‖X‖₂ = √L‖x'‖₂:

            ‖ẑ − g ⋆ x'‖∞ ≤ ‖x'‖₂·[(ε + u(1 + ε))(1 + c)·Gm(1 + ε) + c·Gm(1 + ε) + Gm·ε + dG]

        (inverse transform with its 1/L scaling; product; forward transform; spectrum) and
        ‖x'‖₂ ≤ √n_a·(½ + E)(1 + u): a per-entry bound from Higham's 2-norm bound. Adding
        the taps' error e(1 + E), ½dB, the error of x' through g and the rounding of the
        final sum (≤ 2u(1 + E)) gives E_a. The output length n_a + 2w_a ≤ L, so the circular
        correlation does not wrap.
        """
        u, u64 = unit_roundoff(self.dtype), unit_roundoff(torch.float64)
        f64 = self.dtype == torch.float64
        c = math.sqrt(2.0) * gamma(2, u)
        E = 0.0
        for a in self.layout.order:  # the passes' bounds compose in the order they run
            n, w, L, m = self.grid.cells[a], self.halfwidth[a], self.nfft[a], self.methods[a]
            e = factor_error(2 * w + 1)
            g1 = 1.0 + e
            if m == "fft":
                eps, eps64 = fft_error(L, self.dtype), fft_error(L, torch.float64)
                dG = eps64 * math.sqrt(L) * g1
                dG = dG if f64 else dG + u * (g1 + dG)
                Gm = g1 + dG
                per_norm = ((eps + u * (1.0 + eps)) * (1.0 + c) * Gm * (1.0 + eps)
                            + c * Gm * (1.0 + eps) + Gm * eps + dG)
                gam = gamma(2 * w + 1, u64)
                dB = gam * g1 + (0.0 if f64 else u * g1 * (1.0 + gam))
                E = (E + e * (1.0 + E) + 2.0 * u * (1.0 + E) + 0.5 * dB
                     + (0.5 + E) * ((1.0 + u) * math.sqrt(n) * per_norm + g1 * u))
            else:
                e = e if f64 else e + u * (1.0 + e)
                E = E + (1.0 + E) * (gamma(min(n, 2 * w + 1), u) * (1.0 + e) + e)
        return E

    def _axis_pass(self, X: torch.Tensor, a: int) -> torch.Tensor:
        """Correlate axis ``a + 1`` of X with the s phase kernels of axis a, on the computed
        range: X [L, M_0.., n_a, ..M_{d−1}] → [L, M_0.., s·R_a, ..M_{d−1}], M_b = s·R_b for
        the axes done before (``layout.order``), n_b for the others."""
        n, s, R = self.grid.cells[a], self.snap, self.layout.extent[a]
        lead, tail = X.shape[:a + 1], X.shape[a + 2:]
        A, Bt = math.prod(lead), math.prod(tail)
        if self.methods[a] == "direct":
            T = self.toeplitz[a]
            if Bt == 1:
                Y = X.reshape(A, n) @ T.T  # [A, s·R]
            else:
                Y = T @ X.reshape(A, n, Bt)  # [A, s·R, Bt] (T broadcast over A)
            return Y.reshape(*lead, s * R, *tail)
        L, r0 = self.nfft[a], self.layout.start[a]
        lines = X.reshape(A, n, Bt).transpose(1, 2).reshape(A * Bt, n)  # a copy unless Bt = 1
        out = X.new_empty(A * Bt, s, R)
        per_line = (L // 2 + 1) * 16 * (1 + s) + s * L * 8 + n * 8  # x − ½, X̂, X̂·Ĝ, y
        step = max(1, FFT_CHUNK_BYTES // per_line)
        spec, half = self.spectra[a], self.half_mass[a]
        for c0 in range(0, A * Bt, step):
            Z = torch.fft.rfft(lines[c0:c0 + step] - 0.5, n=L)  # zeros beyond n: outside state
            Yc = torch.fft.irfft(Z[:, None, :] * spec[None], n=L)
            torch.add(Yc[..., r0:r0 + R], half, out=out[c0:c0 + step])
        out = out.reshape(A, Bt, s * R)
        return (out if Bt == 1 else out.transpose(1, 2).contiguous()).reshape(*lead, s * R, *tail)

    def prepare(self, values: torch.Tensor) -> torch.Tensor:
        """All s^d correlations C_φ on the computed ranges, flattened, plus a zero slot:
        [L, ∏_a s·R_a + 1]."""
        L = values.shape[0]
        X = values.reshape(L, *self.grid.cells)
        for a in self.layout.order:
            X = self._axis_pass(X, a)
        out = values.new_empty(L, self.zero_slot + 1)
        out[:, -1] = 0.0  # the outside state
        out[:, :-1].copy_(X.reshape(L, -1))
        return out

    def gather(self, prepared: torch.Tensor, inputs: slice, cells: slice = slice(None)) -> torch.Tensor:
        return take_rows(prepared, self.index, inputs, self.n_inputs, self.n_cells, cells)


def _static_bytes(lay: ConvLayout, e: int) -> int:
    """Index (8 B per row) and the per-axis tables (Toeplitz, spectra, half masses, taps)."""
    s = lay.snap
    tables = 0
    for n, w, R, m, L in zip(lay.cells, lay.halfwidth, lay.extent, lay.methods, lay.nfft):
        tables += s * (2 * w + 1) * e + (s * R * n * e if m == "direct"
                                         else s * (L // 2 + 1) * 2 * e + s * R * e)
    return 8 * lay.n_rows + tables


def _build_bytes(lay: ConvLayout, d: int) -> int:
    """Temporaries of the constructor: the index chunks (about six [chunk, d] float64 tensors)
    and the Toeplitz construction (long offsets, mask and gathered taps per entry)."""
    chunk = min(INDEX_CHUNK, lay.n_rows)
    toe = max([lay.snap * R * n * 17 for R, n, m in zip(lay.extent, lay.cells, lay.methods)
               if m == "direct"] + [0])
    return 6 * 8 * chunk * d + toe


def _prepared_bytes(lay: ConvLayout, L: int, e: int) -> int:
    """Peak bytes of :meth:`ConvKernel.prepare` for L value vectors (the values themselves
    not counted): the largest pass (input, output and, for FFT passes, the transposed copies)
    plus one chunk of FFT temporaries."""
    fft = FFT_CHUNK_BYTES if "fft" in lay.methods else 0
    if e == 4 and fft:
        fft //= 2
    return L * lay.pass_peak_entries() * e + fft
