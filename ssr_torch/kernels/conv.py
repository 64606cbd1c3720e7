"""The snapped-convolution backend (``solver.backend=conv``, order ``solver.snap`` = s ≥ 1).

DESIGN §4: the mean m = f0(x̃, ũ) is first rounded to the lattice c_0 + k·h/s (c_0 the centre of
cell 0). Write k = s·j + φ with phase φ ∈ {0, …, s−1}: the snapped mean sits φh/s beyond the
centre of cell j, so the per-axis probability of landing in cell j + δ depends only on (δ, φ):

    K_φ[δ] = Φ((δh + h/2 − φh/s)/σ) − Φ((δh − h/2 − φh/s)/σ),   |δ| ≤ w.

E[V(x̃⁺) | x̃, ũ] is then the correlation C_φ(j) = Σ_δ ∏_d K_{φ_d}[δ_d] V(j + δ) of V with one of
s^d separable kernels, read at the snapped index j of the row. Each sweep computes every C_φ
once, axis by axis (by FFT or direct 1-D convolution, whichever the window size favours), on
the grid padded by w cells of zeros (the outside state), and then gathers one entry per
(input, cell). The cost per sweep is O(s^d · N log n) plus the O(U · N) gather.

The snapping moves the mean by at most h/(2s) per axis; that error, r_s in the whitened norm,
enters ε2/δ2 (``similarity.stage2_linear(..., snap=s)``), so the certificate stays sound.
"""

from __future__ import annotations

import math
from typing import List

import torch

from ..errors import InputError
from . import (Kernel, factor_error, gamma, interval_mass, register, take_rows,
               unit_roundoff)
from .exact import window_halfwidth

__all__ = ["ConvKernel", "snap_means", "fft_error"]

#: direct 1-D convolution when the window has at most this many taps, FFT above
DIRECT_MAX_TAPS = 48
#: rows (input × cell pairs) per chunk when building the gather index
INDEX_CHUNK = 1 << 21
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


def snap_means(grid, means: torch.Tensor, snap: int) -> tuple:
    """Round means to the lattice c_0 + k·h/s.

    Args:
        means: [..., d].
    Returns:
        (snapped means [..., d] float64, cell index j [..., d] long, phase φ [..., d] long).
    """
    h = torch.as_tensor(grid.width, dtype=torch.float64, device=means.device)
    c0 = torch.as_tensor(grid.lo, dtype=torch.float64, device=means.device) + h / 2
    k = torch.round((means.to(torch.float64) - c0) / (h / snap)).long()
    j = torch.div(k, snap, rounding_mode="floor")
    phase = k - snap * j
    return c0 + k.to(torch.float64) * (h / snap), j, phase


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


@register("conv")
class ConvKernel(Kernel):
    """Snapped-convolution kernel. Options: ``snap`` (s, default 1), ``window_mass`` (default
    1e-9), ``method`` (``auto`` | ``fft`` | ``direct``)."""

    def __init__(self, grid, means, sigma, *, dtype=torch.float64, device=None, snap: int = 1,
                 window_mass: float = 1e-9, method: str = "auto") -> None:
        super().__init__(grid, means, sigma, dtype=dtype, device=device)
        if int(snap) != snap or snap < 1:
            raise InputError("solver.snap", f"must be a positive integer, got {snap}")
        if not (0.0 < window_mass < 1.0):
            raise InputError("solver.window_mass", f"must lie in (0, 1), got {window_mass}")
        if method not in ("auto", "fft", "direct"):
            raise InputError("solver.conv_method", f"must be auto, fft or direct, got {method!r}")
        self.snap = s = int(snap)
        U, N, d = means.shape
        h = grid.width
        # +1: the snapped mean may sit up to h(s−1)/s beyond the centre of its cell
        self.halfwidth = [window_halfwidth(float(self.sigma[a]), float(h[a]), window_mass / d) + 1
                          for a in range(d)]
        self.padded = [n + 2 * w for n, w in zip(grid.cells, self.halfwidth)]
        self.methods: List[str] = []
        self.taps: List[torch.Tensor] = []  # per axis [s, 2w+1]: K_φ[δ], δ = −w..w
        self.spectra: List[torch.Tensor] = []  # per axis [s, nfft//2+1] (FFT axes only)
        self.half_mass: List[torch.Tensor] = []  # per axis [s, n+2w]: ½·(K_φ ⋆ 1_grid) (FFT axes)
        self.nfft: List[int] = []
        kept = 1.0
        for a in range(d):
            w, sig = self.halfwidth[a], float(self.sigma[a])
            delta = torch.arange(-w, w + 1, dtype=torch.float64, device=self.device)
            phi = torch.arange(s, dtype=torch.float64, device=self.device)[:, None]
            lo_z = (delta * h[a] - h[a] / 2 - phi * h[a] / s) / sig
            K = interval_mass(lo_z, lo_z + h[a] / sig)  # [s, 2w+1]
            window = interval_mass((-w * h[a] - h[a] / 2 - phi[:, 0] * h[a] / s) / sig,
                                   (w * h[a] + h[a] / 2 - phi[:, 0] * h[a] / s) / sig)
            kept *= float(window.min())
            taps = 2 * w + 1
            m = method if method != "auto" else ("direct" if taps <= DIRECT_MAX_TAPS else "fft")
            self.methods.append(m)
            self.taps.append(K.to(dtype))
            L = _fast_length(grid.cells[a] + 2 * w)
            self.nfft.append(L)
            if m == "fft":
                # full convolution with g[t] = K[w − t]: y[m] = C(m − w), m = 0 .. n+2w−1
                self.spectra.append(torch.fft.rfft(K.flip(-1), n=L).to(
                    torch.complex128 if dtype == torch.float64 else torch.complex64))
                # the FFT correlates x − ½ (half the 2-norm, so half the FFT error bound) and
                # adds back ½ times the correlation of the grid's indicator (a direct float64
                # sum, on the CPU: cuDNN might pick an FFT algorithm)
                ones = torch.ones(1, 1, grid.cells[a], dtype=torch.float64)
                B = torch.nn.functional.conv1d(torch.nn.functional.pad(ones, (2 * w, 2 * w)),
                                               K.cpu()[:, None, :])[0]
                self.half_mass.append((0.5 * B).to(device=self.device, dtype=dtype))
            else:
                self.spectra.append(None)
                self.half_mass.append(None)
        self.lost_mass_max = max(0.0, 1.0 - kept)
        self.terms_per_row = math.prod(min(n, 2 * w + 1) for n, w in zip(grid.cells, self.halfwidth))

        # the gather index, built in chunks of rows so that its temporaries stay small
        w_t = torch.as_tensor(self.halfwidth, device=self.device)
        P_t = torch.as_tensor(self.padded, device=self.device)
        strides = torch.as_tensor([math.prod(self.padded[a + 1:]) for a in range(d)],
                                  device=self.device)
        phase_w = torch.as_tensor([s ** (d - 1 - a) for a in range(d)], device=self.device)
        size = math.prod(self.padded)
        self.phase_count = s ** d
        self.zero_slot = self.phase_count * size
        flat = means.reshape(U * N, d)
        self.index = torch.empty(U * N, dtype=torch.long, device=self.device)
        for r0 in range(0, U * N, INDEX_CHUNK):
            rows = flat[r0:r0 + INDEX_CHUNK].to(self.device)
            _, j, phase = snap_means(grid, rows, s)
            pos = j + w_t  # index into the padded output, valid in [0, n + 2w)
            valid = ((pos >= 0) & (pos < P_t)).all(dim=-1)
            flat_idx = (phase * phase_w).sum(-1) * size + (pos.clamp(min=0) * strides).sum(-1)
            self.index[r0:r0 + INDEX_CHUNK] = torch.where(valid, flat_idx, self.zero_slot)

    def static_bytes(self) -> int:
        return 8 * self.index.numel()

    def prepared_bytes(self, L: int) -> int:
        out = L * self.phase_count * math.prod(self.padded)
        # peak of the axis passes: complex spectra of the widest pass (16 B per complex128)
        peak = max(L * self.snap ** (a + 1) * math.prod(self.padded[:a]) *
                   math.prod(self.grid.cells[a + 1:]) * (self.nfft[a] // 2 + 1) * 2
                   for a in range(self.grid.dim))
        return (out + peak) * self.element_size

    @property
    def expectation_error(self) -> float:
        """Rounding bound from the axis passes of :meth:`prepare` (DESIGN §6).

        Pass a correlates each line x (n_a entries with |x − x*| ≤ E, x* ∈ [0, 1] the exact
        values) with the float64 taps g of one phase (2w_a + 1 masses, ℓ1 error
        e = ``factor_error(2w_a + 1)`` against the exact ones, ‖g‖₁ ≤ 1 + e). The exact taps
        sum to ≤ 1, so the input error passes through unamplified: E_a = E + (error of the
        pass). The gather is exact.

        Direct pass: taps rounded to the dtype (e' = e + u(1 + e)), each output a sum of
        k = min(n_a, 2w_a + 1) non-negative products (padding zeros are exact):
        E_a = E + (1 + E)·(γ_k·(1 + e') + e'). On CUDA the sum is done tap by tap (not by cuDNN,
        whose FFT and Winograd algorithms would break this componentwise bound).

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
        for n, w, L, m in zip(self.grid.cells, self.halfwidth, self.nfft, self.methods):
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
        """Full 1-D convolution of X along axis ``a + 2`` with the s phase kernels of axis a.

        X: [L, F, P_0..P_{a-1}, n_a, n_{a+1}..]  →  [L, F, s, P_0..P_a, n_{a+1}..] (a view:
        the caller merges F and s, copying once).
        """
        n, w, s = self.grid.cells[a], self.halfwidth[a], self.snap
        ax = a + 2
        Xm = X.movedim(ax, -1)
        shape = Xm.shape
        rows = Xm.reshape(-1, n)
        if self.methods[a] == "fft":
            L = self.nfft[a]
            X = torch.fft.rfft(rows - 0.5, n=L)  # zero padding beyond n: the outside state
            Y = torch.fft.irfft(X[:, None, :] * self.spectra[a][None], n=L)[..., : n + 2 * w]
            Y.add_(self.half_mass[a])
        elif rows.is_cuda:  # tap by tap: a known order of summation (see expectation_error)
            padded = torch.nn.functional.pad(rows, (2 * w, 2 * w))[:, None, :]
            K, m = self.taps[a], n + 2 * w
            Y = padded[..., :m] * K[:, :1]
            for t in range(1, 2 * w + 1):
                Y.add_(padded[..., t:t + m] * K[:, t:t + 1])
        else:
            padded = torch.nn.functional.pad(rows, (2 * w, 2 * w))[:, None, :]
            Y = torch.nn.functional.conv1d(padded, self.taps[a][:, None, :])
        Y = Y.reshape(*shape[:-1], s, n + 2 * w)  # [L, F, ..., (rest), s, P_a]
        return Y.movedim(-1, ax).movedim(-1, 2)  # [L, F, s, P.., P_a, rest..]

    def prepare(self, values: torch.Tensor) -> torch.Tensor:
        """All s^d correlations C_φ on the padded grid, flattened, plus a zero slot: [L, S + 1]."""
        L, d = values.shape[0], self.grid.dim
        X = values.reshape(L, 1, *self.grid.cells)
        for a in range(d - 1):
            Y = self._axis_pass(X, a)
            X = Y.reshape(L, Y.shape[1] * Y.shape[2], *Y.shape[3:])
        Y = self._axis_pass(X, d - 1)  # [L, F, s, P_0..P_{d-1}]
        out = values.new_empty(L, self.zero_slot + 1)
        out[:, -1] = 0.0  # the outside state
        out[:, :-1].view(Y.shape).copy_(Y)  # one copy into the flat layout of the index
        return out

    def gather(self, prepared: torch.Tensor, inputs: slice, cells: slice = slice(None)) -> torch.Tensor:
        return take_rows(prepared, self.index, inputs, self.n_inputs, self.n_cells, cells)
