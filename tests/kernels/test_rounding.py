"""Rounding margins (DESIGN §6) against measured errors, and full float32 precision (no TF32)
during every kernel call (issue 11, items 3 and 5)."""

import numpy as np
import pytest
import torch

from ssr_torch import Grid, formula_to_dfa, make_kernel, parse, robust_value_iteration
from ssr_torch.kernels import NDTR_ERROR_ULPS, full_fp32
from ssr_torch.kernels.conv import snap_means
from ssr_torch.spec import letter_masks, successor_masks


def adversarial_values(cells, seed=0):
    """[L, N] value vectors in [0, 1]: ones, 0/1 checkerboards and stripes, random 0/1 and
    uniform, single spikes at a corner and in the middle, a half plane."""
    g = torch.Generator().manual_seed(seed)
    idx = torch.stack(torch.meshgrid(*[torch.arange(n) for n in cells], indexing="ij"), -1)
    N = int(np.prod(cells))
    s = idx.sum(-1)
    vs = [torch.ones(cells), (s % 2).float(), ((s // 3) % 2).float(), (idx[..., 0] % 2).float(),
          (torch.rand(cells, generator=g) < 0.5).float(), torch.rand(cells, generator=g),
          (idx[..., 0] >= cells[0] // 2).float()]
    for pos in [(0,) * len(cells), tuple(n // 2 for n in cells)]:
        v = torch.zeros(cells)
        v[pos] = 1.0
        vs.append(v)
    return torch.stack([v.reshape(N) for v in vs]).double()


CASES = {  # cells, A, σ: wide windows (σ/h up to 6) so that many terms are summed
    "1d": ((120,), [[0.95]], [0.5]),
    "2d": ((40, 36), [[0.9, 0.2], [-0.1, 0.85]], [0.6, 0.45]),
    # axes contracted differently: the conv passes run in a shrinking-first order, not 0, 1, 2
    "3d": ((10, 9, 8), [[0.9, 0.1, 0.0], [0.0, 0.3, 0.1], [0.05, 0.0, 0.6]], [0.5, 0.6, 0.4]),
}
BACKENDS = ["dense", "exact", "conv-fft", "conv-direct"]


def build(case, backend, snap, dtype, device="cpu"):
    cells, A, sigma = CASES[case]
    d = len(cells)
    g = Grid([-5.0] * d, [5.0] * d, cells)
    U = torch.tensor([[-1.0] * d, [0.0] * d, [0.7] * d], dtype=torch.float64)
    means = (g.centres() @ torch.tensor(A, dtype=torch.float64).T)[None] + 0.5 * U[:, None, :]
    if backend.startswith("conv"):
        k = make_kernel("conv", g, means, sigma, snap=snap, method=backend[5:], dtype=dtype,
                        device=device)
        means, _, _ = snap_means(g, means, snap)
    else:
        k = make_kernel(backend, g, means, sigma, dtype=dtype, device=device)
    ref = make_kernel("dense", g, means, sigma)  # float64 P of the same (snapped) means
    return g, k, ref


@pytest.mark.parametrize("case", list(CASES))
@pytest.mark.parametrize("backend,snap", [(b, s) for b in BACKENDS
                                          for s in ([1, 3] if b.startswith("conv") else [1])])
def test_measured_error_below_the_margin(case, backend, snap, dtype, device):
    """Every backend × dtype × snap order: |computed − reference| ≤ the backend's bound on
    adversarial values. Reference: Σ_j P_j v_j in extended precision with the dense float64
    matrix of the same means, itself within ``ref.expectation_error`` of the exact masses."""
    g, k, ref = build(case, backend, snap, dtype, device)
    V = adversarial_values(CASES[case][0])
    P = ref.matrix.numpy().astype(np.longdouble)  # [U, N, N]
    want = np.einsum("unj,lj->lun", P, V.numpy().astype(np.longdouble))
    got = k.expect(V.to(device=device, dtype=dtype)).cpu().double().numpy().astype(np.longdouble)
    # window truncation only removes mass: got ≤ want + rounding, want − got ≤ lost + rounding
    bound = k.expectation_error + ref.expectation_error
    over = float((got - want).max())
    under = float((want - got).max()) - k.lost_mass_max
    assert over <= bound, (over, bound)
    assert under <= bound, (under, bound)
    assert k.rounding_margin > k.expectation_error


def test_margins_are_sums_not_products():
    """Item 5: the float32 margin of Van der Pol's 600² conv kernel (σ/h = 44.7, 559² taps)
    is of order Σ_d, not ∏_d (2w_d + 1)·u: 0.0755 with the old 4·K·u rule."""
    g = Grid([-3.0, -3.0], [3.0, 3.0], (600, 600))
    means = g.centres()[None]
    k = make_kernel("conv", g, means, [0.2 ** 0.5] * 2, dtype=torch.float32, method="fft")
    assert k.methods == ["fft", "fft"]
    assert k.rounding_margin < 1e-3  # 6.7e-4: two FFT passes of ½·√600·(2ε + …)
    kd = make_kernel("conv", g, means, [0.2 ** 0.5] * 2, dtype=torch.float32, method="direct")
    assert kd.rounding_margin < 1e-4  # γ_559 per axis, ≈ 2·559·u


def test_ndtr_error_assumption():
    """NDTR_ERROR_ULPS assumes torch's float64 ndtr errs by ≤ 1.5 u64 absolutely (2× margin
    kept for the argument's rounding and safety): check against mpmath on z ∈ [−40, 40]."""
    mpmath = pytest.importorskip("mpmath")
    mpmath.mp.dps = 30
    z = np.concatenate([np.linspace(-40, 40, 8001),
                        np.random.default_rng(1).uniform(-8, 8, 4000)])
    got = torch.special.ndtr(torch.tensor(z, dtype=torch.float64)).numpy()
    want = np.array([float(mpmath.ncdf(mpmath.mpf(float(x)))) for x in z])
    err = np.abs(got - want).max() / 2.0 ** -53
    assert err <= (NDTR_ERROR_ULPS - 0.5) / 2 + 1e-9


def reach_problem(cells):
    g = Grid([-4.0, -4.0], [4.0, 4.0], cells)
    x = g.centres()
    U = torch.tensor([[-0.5, 0.0], [0.5, 0.0], [0.0, 0.5]], dtype=torch.float64)
    means = 0.9 * x[None] + U[:, None, :]
    target = ((x[:, 0] > 2.0) & (x[:, 1].abs() < 1.5)).tolist()
    dfa = formula_to_dfa(parse("F p"), ["p"])
    status = torch.tensor([[2 if t else 0 for t in target]], dtype=torch.int8)
    return g, means, dfa, successor_masks(dfa, letter_masks(status))


def test_float32_synthesis_tracks_float64():
    """Item 5's target on a small problem with FFT correlations (σ/h = 4.8, 63 taps per axis):
    the float32 bound never exceeds the float64 one and its mean is within 0.003 of it
    (float32 stops at tol 1e-6, the float64 residual is taken to 1e-7)."""
    g, means, dfa, succ = reach_problem((64, 64))
    S = {}
    for dt, tol in [(torch.float64, 1e-7), (torch.float32, 1e-6)]:
        k = make_kernel("conv", g, means, [0.6, 0.6], dtype=dt, method="fft")
        assert k.methods == ["fft", "fft"]
        res = robust_value_iteration(k, succ, torch.tensor(dfa.accepting),
                                     torch.tensor(1e-3, dtype=torch.float64), initial=dfa.initial,
                                     sink=dfa.sink, tol=tol, max_iter=3000)
        assert res.converged
        S[dt] = res.satisfaction[0].double()
    excess = (S[torch.float32] - S[torch.float64]).max().item()
    gap = (S[torch.float64] - S[torch.float32]).mean().item()
    assert excess <= 0.0
    assert 0.0 <= gap <= 3e-3, gap


# -- item 3: no TF32 during kernel calls ------------------------------------------------------

_OPS = (("generic", "all"), ("cuda", "all"), ("cuda", "matmul"), ("cuda", "conv"),
        ("cuda", "rnn"), ("mkldnn", "all"), ("mkldnn", "matmul"), ("mkldnn", "conv"))


def precision_state():
    """Everything that decides float32 matmul/conv precision, as PyTorch reports it."""
    def read(fn):
        try:
            return fn()
        except RuntimeError:  # a mixed legacy/new state reads as an error
            return "error"

    get = torch._C._get_fp32_precision_getter
    return (read(torch.get_float32_matmul_precision), read(torch._C._get_cudnn_allow_tf32),
            read(torch._C._get_cublas_allow_tf32)) + tuple(get(b, o) for b, o in _OPS)


def restore(state):
    """Write back a :func:`precision_state` (leaf ops last: the legacy setters touch them)."""
    torch.set_float32_matmul_precision(state[0])
    torch.backends.cudnn.allow_tf32 = state[1]
    for (b, o), v in zip(_OPS, state[3:]):
        torch._C._set_fp32_precision_setter(b, o, "none")
        if torch._C._get_fp32_precision_getter(b, o) != v:
            torch._C._set_fp32_precision_setter(b, o, v)
    assert precision_state() == state


def full_precision_now():
    """True when neither cuBLAS nor cuDNN nor oneDNN may use TF32/BF16 for float32."""
    mm = torch.backends.cuda.matmul
    return (not torch.backends.cudnn.allow_tf32 and not mm.allow_tf32
            and torch.get_float32_matmul_precision() == "highest"
            and mm.fp32_precision == "ieee" and torch.backends.cudnn.conv.fp32_precision == "ieee"
            and torch.backends.mkldnn.matmul.fp32_precision == "ieee"
            and torch.backends.mkldnn.conv.fp32_precision == "ieee")


@pytest.fixture
def user_allows_tf32():
    """The caller's state: TF32 allowed for cuBLAS and cuDNN (PyTorch's cuDNN default)."""
    before = precision_state()
    torch.backends.cuda.matmul.allow_tf32 = True
    torch.backends.cudnn.allow_tf32 = True
    yield precision_state()
    restore(before)


SPIES = {  # backend → the (module, attribute) doing its contraction
    "dense": (torch, "einsum"),
    "exact": (torch.Tensor, "__matmul__"),
    "conv-direct": (torch.Tensor, "__matmul__"),  # the banded Toeplitz GEMM
    "conv-fft": (torch.fft, "irfft"),
}


@pytest.mark.parametrize("backend", list(SPIES))
def test_kernel_calls_run_in_full_fp32(backend, user_allows_tf32, monkeypatch):
    g, k, _ = build("2d", backend, 1, torch.float32)
    owner, name = SPIES[backend]
    real = getattr(owner, name)
    seen = []

    def spy(*args, **kwargs):
        seen.append(full_precision_now())
        return real(*args, **kwargs)

    monkeypatch.setattr(owner, name, spy)
    V = adversarial_values(CASES["2d"][0]).float()
    k.expect(V)
    k.gather(k.prepare(V), slice(0, 1), slice(0, 5))
    monkeypatch.undo()
    assert seen and all(seen)
    assert precision_state() == user_allows_tf32  # the caller's setting is back


@pytest.mark.parametrize("setting", ["legacy-high", "new-tf32", "new-mixed", "medium"])
def test_full_fp32_restores_every_setting(setting):
    before = precision_state()
    try:
        if setting == "legacy-high":
            torch.set_float32_matmul_precision("high")
        elif setting == "medium":
            torch.set_float32_matmul_precision("medium")
        elif setting == "new-tf32":
            torch.backends.cuda.matmul.fp32_precision = "tf32"
            torch.backends.cudnn.conv.fp32_precision = "tf32"
        else:  # only conv set by the new API: the legacy cuDNN getter raises
            torch.backends.cudnn.conv.fp32_precision = "ieee"
        state = precision_state()
        with full_fp32():
            assert full_precision_now()
            x = torch.rand(3, 4)
            x @ x.T  # and no mixed-API error from a matmul
        assert precision_state() == state
    finally:
        restore(before)
