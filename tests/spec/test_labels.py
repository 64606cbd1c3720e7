"""Tests of ssr_torch.spec.labels: soundness of ε-inflated letter sets (DESIGN §5)."""

import itertools

import numpy as np
import pytest
import torch

import ssr_torch.spec.labels as labels_mod
from ssr_torch.errors import InputError
from ssr_torch.spec.dfa import formula_to_dfa
from ssr_torch.spec.labels import MAY, MUST, NONE, ap_status, letter_masks, successor_masks
from ssr_torch.spec.regions import Box, Polytope

DTYPES = [torch.float32, torch.float64]


def ball_samples(y, eps, n_samples, gen):
    """Points of the closed ε-balls around y [N, p]: half on the sphere, half inside. [N, S, p]."""
    n, p = y.shape
    d = torch.randn(n, n_samples, p, generator=gen, dtype=torch.float64)
    d = d / torch.linalg.vector_norm(d, dim=-1, keepdim=True)
    r = torch.rand(n, n_samples, 1, generator=gen, dtype=torch.float64) ** (1.0 / p)
    r[:, : n_samples // 2] = 1.0
    return y.double()[:, None, :] + eps * (1 - 1e-12) * r * d


def check_sound(status, y, eps, region, gen, n_samples=400):
    """MUST ⇒ every sample in the region; NONE ⇒ no sample in it. Returns the status counts."""
    inside = region.contains(ball_samples(y, eps, n_samples, gen))  # [N, S]
    assert inside[status == MUST].all()
    assert not inside[status == NONE].any()
    if eps == 0:
        inside = region.contains(y.double())
        assert inside[status == MUST].all() and not inside[status == NONE].any()
    return [(status == s).sum().item() for s in (NONE, MAY, MUST)]


def random_polytope(p, m, gen):
    H = torch.randn(m, p, generator=gen, dtype=torch.float64)
    scale = 0.5 + torch.rand(m, 1, generator=gen, dtype=torch.float64)
    H = H / torch.linalg.vector_norm(H, dim=1, keepdim=True) * scale
    b = (0.8 + 0.4 * torch.rand(m, generator=gen, dtype=torch.float64)) * scale[:, 0]
    # the polytope contains the ball of radius 0.8 around 0
    return Polytope(H.tolist(), b.tolist())


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("p", [1, 2, 3])
def test_box_sound_by_sampling(dtype, p):
    gen = torch.Generator().manual_seed(p)
    box = Box([-0.5] * p, [0.3 + 0.2 * d for d in range(p)])
    y = (torch.rand(500, p, generator=gen, dtype=torch.float64) * 3 - 1.5).to(dtype)
    for eps in (0.0, 0.05, 0.3):
        st = ap_status(y, eps, {"a": box}, ["a"])
        assert st.shape == (1, 500) and st.dtype == torch.int8
        counts = check_sound(st[0], y, eps, box, gen)
        assert counts[0] > 0 and counts[2] > 0  # the check is not vacuous


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("p", [2, 3])
def test_box_exact_in_the_bulk(dtype, p):
    """Away from the thresholds the box status equals the exact answer (numpy float64)."""
    gen = torch.Generator().manual_seed(10 + p)
    lo, hi = np.array([-0.5] * p), np.array([0.4] * p)
    y = (torch.rand(4000, p, generator=gen, dtype=torch.float64) * 3 - 1.5).to(dtype)
    yn = y.double().numpy()
    eps = 0.2
    margin = np.minimum(yn - lo, hi - yn).min(axis=1) - eps  # ≥ 0 ⇔ ball inside
    dist = np.linalg.norm(np.maximum(np.maximum(lo - yn, yn - hi), 0), axis=1) - eps  # > 0 ⇔ miss
    exact = np.where(margin >= 0, MUST, np.where(dist > 0, NONE, MAY))
    away = (np.abs(margin) > 1e-4) & (np.abs(dist) > 1e-4)
    st = ap_status(y, eps, {"a": Box(lo.tolist(), hi.tolist())}, ["a"])[0].numpy()
    assert away.sum() > 3000
    assert (st[away] == exact[away]).all()
    # Euclidean, not per-axis: some points are NONE although each axis gap is below ε
    axis_close = (np.maximum(np.maximum(lo - yn, yn - hi), 0) <= eps).all(axis=1)
    assert ((st == NONE) & axis_close).any()


@pytest.mark.parametrize("dtype", DTYPES)
def test_box_hand_cases(dtype):
    box = {"a": Box([0, 0], [1, 1])}
    pts = torch.tensor([[0.5, 0.5], [0.2, 0.5], [1.2, 0.5], [1.3, 0.5], [1.2, 1.2], [0.3, 0.7]],
                       dtype=dtype)
    assert ap_status(pts, 0.25, box, ["a"])[0].tolist() == [MUST, MAY, MAY, NONE, NONE, MUST]
    # ε = 0: inside / outside exact, a point on the boundary is MAY (tolerant, sound)
    pts0 = torch.tensor([[0.5, 0.5], [1.5, 0.5], [1.0, 0.5], [0.0, 0.0]], dtype=dtype)
    assert ap_status(pts0, 0.0, box, ["a"])[0].tolist() == [MUST, NONE, MAY, MAY]
    # a ball exactly touching the boundary from inside/outside: MAY either way
    pts1 = torch.tensor([[0.25, 0.5], [1.25, 0.5]], dtype=dtype)
    assert ap_status(pts1, 0.25, box, ["a"])[0].tolist() == [MAY, MAY]


@pytest.mark.parametrize("dtype", DTYPES)
def test_polytope_hand_cases(dtype):
    tri = {"t": Polytope([[-1, 0], [0, -1], [1, 1]], [0, 0, 1])}
    y = torch.tensor([[0.25, 0.25], [0.25, 0.25], [1.0, 1.0], [1.0, 1.0], [-1.0, -1.0]],
                     dtype=dtype)
    got = [ap_status(y[i:i + 1], e, tri, ["t"]).item()
           for i, e in enumerate([0.1, 0.3, 0.5, 0.8, 1.2])]
    # last: each half-space alone is met, but the distance √2 exceeds 1.2: NONE
    assert got == [MUST, MAY, NONE, MAY, NONE]
    # near the vertex (0, 0): distance exactly 1 touches (MAY), 0.999 misses (NONE)
    y = torch.tensor([[-0.6, -0.8]], dtype=dtype)
    assert ap_status(y, 1.0, tri, ["t"]).item() == MAY
    assert ap_status(y, 0.999, tri, ["t"]).item() == NONE


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("p", [2, 3])
def test_polytope_sound_by_sampling(dtype, p):
    gen = torch.Generator().manual_seed(20 + p)
    poly = random_polytope(p, 2 * p + 1, gen)
    y = (torch.rand(500, p, generator=gen, dtype=torch.float64) * 4 - 2).to(dtype)
    for eps in (0.0, 0.1, 0.3):
        st = ap_status(y, eps, {"q": poly}, ["q"])[0]
        counts = check_sound(st, y, eps, poly, gen)
        assert counts[0] > 0 and counts[2] > 0
    # MUST is exact for polytopes: compare with H y + ε‖H‖ ≤ b away from the threshold
    H, b = np.array(poly.H), np.array(poly.b)
    yn = y.double().numpy()
    slack = (b - yn @ H.T - 0.1 * np.linalg.norm(H, axis=1)).min(axis=1)
    st = ap_status(y, 0.1, {"q": poly}, ["q"])[0].numpy()
    away = np.abs(slack) > 1e-4
    assert ((st[away] == MUST) == (slack[away] > 0)).all()


def test_float32_on_boundary_is_may():
    # a float32 point within rounding of the boundary must not be MUST nor NONE
    box = {"a": Box([0.0], [0.1])}
    y = torch.tensor([[0.1]], dtype=torch.float32)  # float32(0.1) > 0.1 by ~1.5e-9
    assert ap_status(y, 0.0, box, ["a"]).item() == MAY


def test_status_several_aps_and_missing():
    regs = {"a": Box([0, 0], [1, 1]), "b": Polytope([[1, 0]], [0.5])}
    y = torch.tensor([[0.2, 0.2], [0.8, 0.5], [3.0, 3.0]], dtype=torch.float64)
    st = ap_status(y, 0.1, regs, ["b", "a"])
    assert st.tolist() == [[MUST, NONE, NONE], [MUST, MUST, NONE]]
    with pytest.raises(InputError, match="spec.regions"):
        ap_status(y, 0.1, regs, ["a", "c"])
    with pytest.raises(InputError, match="spec.eps"):
        ap_status(y, -0.1, regs, ["a"])
    with pytest.raises(InputError, match="spec.eps"):
        ap_status(y, float("nan"), regs, ["a"])
    with pytest.raises(InputError, match="spec.points"):
        ap_status(torch.tensor([[float("inf"), 0.0]]), 0.1, regs, ["a"])
    with pytest.raises(InputError, match="spec.regions.a"):
        ap_status(torch.zeros(2, 3), 0.1, regs, ["a"])


def test_chunking_matches(monkeypatch):
    gen = torch.Generator().manual_seed(3)
    regs = {"a": Box([0, 0], [1, 1]), "b": random_polytope(2, 4, gen)}
    y = torch.rand(103, 2, generator=gen, dtype=torch.float64) * 3 - 1
    dfa = formula_to_dfa("!b U a", ["a", "b"])
    st = ap_status(y, 0.2, regs, dfa.aps)
    succ = successor_masks(dfa, letter_masks(st))
    monkeypatch.setattr(labels_mod, "_CHUNK_POINTS", 10)
    monkeypatch.setattr(labels_mod, "_CHUNK_ELEMS", 50)
    assert torch.equal(ap_status(y, 0.2, regs, dfa.aps), st)
    assert torch.equal(successor_masks(dfa, letter_masks(st)), succ)


# ---- letter and successor masks against brute force -------------------------------------------


def brute_letters(status):
    k, n = status.shape
    out = torch.zeros(1 << k, n, dtype=torch.bool)
    for j in range(n):
        for a in range(1 << k):
            ok = True
            for i in range(k):
                has = bool(a >> i & 1)
                if status[i, j] == MUST and not has or status[i, j] == NONE and has:
                    ok = False
            out[a, j] = ok
    return out


def brute_successors(dfa, letters):
    q_count, n = dfa.n_states, letters.shape[1]
    out = torch.zeros(q_count, q_count, n, dtype=torch.bool)
    for q in range(q_count):
        for j in range(n):
            for a in range(letters.shape[0]):
                if letters[a, j]:
                    out[q, dfa.step(q, a), j] = True
    return out


def masks_agree(status, letters):
    """The comparison helper: True iff ``letters`` are the brute-force letter masks of status."""
    return torch.equal(letters, brute_letters(status))


@pytest.mark.parametrize("dtype", DTYPES)
def test_masks_against_brute_force(dtype):
    gen = torch.Generator().manual_seed(7)
    regs = {"p1": Box([0, 0], [1, 1]), "p2": Polytope([[1, -1], [-1, -1]], [0.3, -0.8])}
    y = (torch.rand(20, 2, generator=gen, dtype=torch.float64) * 2 - 0.5).to(dtype)
    dfa = formula_to_dfa("!p2 U p1", ["p1", "p2"])
    for eps in (0.0, 0.3):
        st = ap_status(y, eps, regs, dfa.aps)
        lm = letter_masks(st)
        assert lm.shape == (4, 20) and lm.dtype == torch.bool
        assert masks_agree(st, lm)
        assert lm.any(dim=0).all()  # some letter always possible
        succ = successor_masks(dfa, lm)
        assert succ.shape == (3, 3, 20) and succ.dtype == torch.bool
        assert torch.equal(succ, brute_successors(dfa, lm))
        if eps == 0.0:  # no point of this seed lies on a boundary: exactly one letter
            assert (lm.sum(dim=0) == 1).all()
    assert ((st == MAY).sum() > 0) and ((st == MUST).sum() > 0)


def test_helper_catches_wrong_input():
    st = torch.tensor([[MUST, NONE, MAY], [MAY, MUST, NONE]], dtype=torch.int8)
    lm = letter_masks(st)
    assert masks_agree(st, lm)
    wrong = st.clone()
    wrong[0, 0] = NONE
    assert not masks_agree(wrong, lm)
    broken = lm.clone()
    broken[0, 2] = ~broken[0, 2]
    assert not masks_agree(st, broken)
    # and by hand: point 0 (a MUST, b MAY) allows {a} = 1 and {a, b} = 3
    assert lm[:, 0].tolist() == [False, True, False, True]


def test_mask_input_checks():
    dfa = formula_to_dfa("a")
    with pytest.raises(InputError):
        letter_masks(torch.tensor([[3]]))
    with pytest.raises(InputError):
        letter_masks(torch.zeros(2, 2))
    with pytest.raises(InputError):
        successor_masks(dfa, torch.ones(4, 3, dtype=torch.bool))
    empty = successor_masks(dfa, torch.ones(2, 0, dtype=torch.bool))
    assert empty.shape == (dfa.n_states, dfa.n_states, 0)
    assert letter_masks(torch.zeros(0, 5, dtype=torch.int8)).tolist() == [[True] * 5]


def test_all_status_combinations_two_aps():
    # exhaustive over the 9 per-point status pairs: number of letters = 2^(#MAY)
    combos = list(itertools.product((NONE, MAY, MUST), repeat=2))
    st = torch.tensor(combos, dtype=torch.int8).T
    lm = letter_masks(st)
    assert lm.sum(dim=0).tolist() == [2 ** sum(s == MAY for s in c) for c in combos]
    assert torch.equal(lm, brute_letters(st))


# ---- polytopes decided exactly: against an independent distance ------------------------------


def primal_distance(y, H, b):
    """dist(y, {Hz ≤ b}) [N] by brute force: the projection of y is the projection onto the
    affine hull {H_S z = b_S} of some face (|S| ≤ p independent rows) that lies in the polytope,
    so the distance is the least ‖y − z‖ over those candidates z that are feasible."""
    m, p = H.shape
    best = np.full(len(y), np.inf)
    for t in range(1, p + 1):
        for S in itertools.combinations(range(m), t):
            hs = H[list(S)]
            G = hs @ hs.T
            if np.linalg.matrix_rank(G) < t:
                continue
            z = y - np.linalg.solve(G, (y @ hs.T - b[list(S)]).T).T @ hs
            feasible = (z @ H.T <= b + 1e-12).all(axis=1)
            best = np.where(feasible, np.minimum(best, np.linalg.norm(z - y, axis=1)), best)
    return np.where((y @ H.T <= b).all(axis=1), 0.0, best)


def test_primal_distance_against_a_qp():
    """The brute-force distance agrees with a convex QP (cvxpy), so it can referee below."""
    cp = pytest.importorskip("cvxpy")
    gen = torch.Generator().manual_seed(5)
    poly = random_polytope(3, 7, gen)
    H, b = np.array(poly.H), np.array(poly.b)
    y = np.random.default_rng(5).uniform(-2, 2, size=(40, 3))
    z, yp = cp.Variable(3), cp.Parameter(3)
    prob = cp.Problem(cp.Minimize(cp.sum_squares(z - yp)), [H @ z <= b])
    ref = []
    for yi in y:
        yp.value = yi
        prob.solve()
        ref.append(np.linalg.norm(z.value - yi))
    assert np.allclose(primal_distance(y, H, b), ref, atol=1e-5)


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("p, m", [(2, 5), (2, 7), (3, 7)])
def test_polytope_none_is_exact(dtype, p, m):
    """4000 random balls: NONE ⇔ dist(y, P) > ε outside a 1e-9 band, and never NONE when met.

    The old test (one separating half-space) left 3–27 missing balls per case MAY.
    """
    gen = torch.Generator().manual_seed(100 + 10 * p + m)
    poly = random_polytope(p, m, gen)
    y = (torch.rand(4000, p, generator=gen, dtype=torch.float64) * 4 - 2).to(dtype)
    H, b = np.array(poly.H), np.array(poly.b)
    for eps in (0.1, 0.3, 0.7):
        st = ap_status(y, eps, {"q": poly}, ["q"])[0].numpy()
        d = primal_distance(y.double().numpy(), H, b)
        assert not ((st == NONE) & (d <= eps)).any()  # sound
        miss = d > eps + 1e-9
        assert miss.sum() > 500
        assert (st[miss] == NONE).all()  # exact


def test_polytope_thin_wedge_and_cap(monkeypatch):
    """A thin wedge (ill-conditioned vertex), and the fallback above MAX_FACE_SETS."""
    wedge = Polytope([[0.01, -1.0], [0.01, 1.0], [-1.0, 0.0]], [0.0, 0.0, 1.0])
    y = torch.tensor(np.random.default_rng(1).uniform(-1.5, 1.5, size=(3000, 2)))
    d = primal_distance(y.numpy(), np.array(wedge.H), np.array(wedge.b))
    st = ap_status(y, 0.2, {"w": wedge}, ["w"])[0].numpy()
    assert not ((st == NONE) & (d <= 0.2)).any()
    assert (st[d > 0.2 + 1e-9] == NONE).all()
    monkeypatch.setattr(labels_mod, "MAX_FACE_SETS", 5)  # the wedge has 6 row sets
    capped = ap_status(y, 0.2, {"w": wedge}, ["w"])[0].numpy()
    assert ((capped == MAY) & (st == NONE)).any()  # falls back to single half-spaces: sound
    assert ((capped == NONE) <= (st == NONE)).all() and (capped[st == MUST] == MUST).all()
