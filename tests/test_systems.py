import math

import numpy as np
import pytest
import torch

from ssr_torch import GaussianNoise, InputError, LinearParametricSystem, ParameterSet


def make(**kw):
    args = dict(A=np.eye(2) * 0.9, B=np.eye(2) * 0.7, noise=GaussianNoise(np.eye(2) * 0.5),
                theta_set=ParameterSet.box([-0.1, -0.1], [0.1, 0.1]), theta0=[0.0, 0.0],
                input_lo=[-1, -1], input_hi=[1, 1])
    args.update(kw)
    return LinearParametricSystem(**args)


def test_mean_matches_formula():
    s = make(E=[[1.0, 0.0], [0.5, 1.0]], theta0=[0.05, 0.0])
    x = torch.tensor([[1.0, 2.0]], dtype=torch.float64)
    u = torch.tensor([[0.5, -1.0]], dtype=torch.float64)
    th = torch.tensor([[0.1, -0.1]], dtype=torch.float64)
    want = s.A @ x[0].numpy() + s.B @ u[0].numpy() + s.E @ th[0].numpy()
    assert np.allclose(s.mean(x, u, th)[0].numpy(), want)
    assert np.allclose(s.nominal_mean(x, u)[0].numpy(), s.A @ x[0].numpy() + s.B @ u[0].numpy()
                       + s.E @ np.array([0.05, 0.0]))


@pytest.mark.parametrize("cov, why", [
    ([[1.0, 2.0], [2.0, 1.0]], "positive definite"),
    ([[1.0, 0.1], [0.0, 1.0]], "symmetric"),
    ([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]], "square"),
    ([1.0, 1.0], "matrix"),
    ([[1.0, float("nan")], [float("nan"), 1.0]], "finite"),
])
def test_bad_noise_cov(cov, why):
    with pytest.raises(InputError, match=why) as err:
        GaussianNoise(cov)
    assert err.value.field == "system.noise_cov"


def test_noise_dimension_mismatch():
    with pytest.raises(InputError) as err:
        make(noise=GaussianNoise(np.eye(3)))
    assert err.value.field == "system.noise_cov"


def test_theta_box_order_and_theta0():
    with pytest.raises(InputError) as err:
        ParameterSet.box([0.1, 0.0], [0.0, 0.1])
    assert err.value.field == "system.theta_lo"
    with pytest.raises(InputError) as err:
        make(theta0=[0.2, 0.0])
    assert err.value.field == "system.theta0"


def test_halfspace_vertices_of_a_triangle():
    # θ1 ≥ 0, θ2 ≥ 0, θ1 + θ2 ≤ 1
    H = [[-1, 0], [0, -1], [1, 1]]
    P = ParameterSet.from_halfspaces(H, [0, 0, 1])
    got = sorted(map(tuple, np.round(P.vertices, 9)))
    assert got == [(0.0, 0.0), (0.0, 1.0), (1.0, 0.0)]
    assert P.contains([0.2, 0.2]) and not P.contains([0.8, 0.8])
    with pytest.raises(InputError, match="empty"):
        ParameterSet.from_halfspaces([[1.0], [-1.0]], [0.0, -1.0])  # θ ≤ 0 and θ ≥ 1
    with pytest.raises(InputError, match="bounded"):
        ParameterSet.from_halfspaces([[1.0, 0.0]], [1.0])


def test_vertex_set_membership():
    P = ParameterSet.from_vertices([[0, 0], [1, 0], [0, 1]])
    assert P.contains([0.3, 0.3])
    assert not P.contains([0.6, 0.6])


def test_halfspace_vertices_do_not_depend_on_row_scaling():
    # [−1, 1]² with rows scaled by 1e-6 and 1e-7: the old absolute determinant cutoff (1e-12)
    # dropped (±1, 1) and gave δ1 = 0.5205
    from ssr_torch.similarity import delta1_linear

    H = [[1e-6, 0], [-1e-6, 0], [0, 1e-7], [0, -1]]
    P = ParameterSet.from_halfspaces(H, [1e-6, 1e-6, 1e-7, 1])
    assert sorted(map(tuple, P.vertices.round(12))) == [(-1, -1), (-1, 1), (1, -1), (1, 1)]
    assert np.allclose(P.lo, [-1, -1], rtol=0, atol=1e-12)
    assert np.allclose(P.hi, [1, 1], rtol=0, atol=1e-12)
    s = make(theta_set=P, theta0=[0.0, -1.0])
    # worst vertex (±1, 1): ‖(±1, 2)‖/√0.5 = √10, tv = erf(√10 / (2√2))
    assert delta1_linear(s) == pytest.approx(math.erf(math.sqrt(10) / (2 * math.sqrt(2))), abs=1e-12)
    assert delta1_linear(s) == pytest.approx(0.88615, abs=1e-5)


def test_halfspace_vertices_of_random_polytopes_with_random_scales():
    from scipy.spatial import ConvexHull

    rng = np.random.default_rng(0)
    for trial in range(20):
        k = 2 + trial % 2
        pts = rng.normal(size=(12, k)) * 10.0 ** rng.uniform(-6, 3, size=k)  # axes of any length
        hull = ConvexHull(pts)
        H, b = hull.equations[:, :-1], -hull.equations[:, -1]
        scale = 10.0 ** rng.uniform(-9, 4, size=len(b))  # rows of any scale
        P = ParameterSet.from_halfspaces(H * scale[:, None], b * scale)
        want = pts[hull.vertices]
        size = np.abs(pts).max(0)
        d = np.abs((P.vertices[:, None] - want[None]) / size).max(-1)  # to the axis' scale
        assert d.min(0).max() < 1e-9  # every true vertex is found
        assert d.min(1).max() < 1e-9  # and nothing else (up to copies of a vertex)
        assert np.allclose(P.lo, want.min(0), rtol=1e-9, atol=0)
        assert np.allclose(P.hi, want.max(0), rtol=1e-9, atol=0)


def test_halfspace_point_and_segment():
    # the point (2e-13, 0): the old rounding to 12 decimals moved it to (0, 0), off Θ
    P = ParameterSet.from_halfspaces([[1, 0], [-1, 0], [0, 1], [0, -1]], [2e-13, -2e-13, 0, 0])
    assert P.vertices.shape == (1, 2) and P.vertices[0, 0] == pytest.approx(2e-13, rel=1e-9, abs=0)
    # the segment θ1 = θ2 ∈ [−1, 1] (lower dimensional: no interior point)
    P = ParameterSet.from_halfspaces([[1, -1], [-1, 1], [1, 0], [-1, 0]], [0, 0, 1, 1])
    assert sorted(map(tuple, P.vertices.round(12))) == [(-1, -1), (1, 1)]
    assert P.contains([0.5, 0.5]) and not P.contains([0.5, 0.4])


# -- Θ's bounds in rational arithmetic (found by review: float inverses and solves fell short) --


def _exact_support(H, b, e):
    """max e·θ over {Hθ ≤ b} by exact vertex enumeration, written apart from the package."""
    import itertools
    from fractions import Fraction as F

    Hf = [[F(float(v)) for v in row] for row in H]
    bf = [F(float(v)) for v in b]
    ef = [F(float(v)) for v in e]
    k, best = len(e), None
    for rows in itertools.combinations(range(len(Hf)), k):
        a = [Hf[i][:] + [bf[i]] for i in rows]
        for c in range(k):  # Gauss–Jordan on the k × (k + 1) block
            p = next((r for r in range(c, k) if a[r][c] != 0), None)
            if p is None:
                break
            a[c], a[p] = a[p], a[c]
            for r in range(k):
                if r != c and a[r][c] != 0:
                    f = a[r][c] / a[c][c]
                    a[r] = [x - f * y for x, y in zip(a[r], a[c])]
        else:
            v = [a[i][k] / a[i][i] for i in range(k)]
            if all(sum(h * x for h, x in zip(Hf[j], v)) <= bf[j] for j in range(len(Hf))):
                s = sum(x * y for x, y in zip(ef, v))
                best = s if best is None or s > best else best
    return best


def test_halfspace_vertices_contain_the_set_exactly():
    """A sliver triangle whose float vertex solve missed a vertex (the support fell 10⁻⁸ short,
    far beyond the bounds' margins): every direction's support over the stored vertices is at
    least the exact support of {Hθ ≤ b}, and lo/hi contain it."""
    from fractions import Fraction as F

    H = [[-2.7954907160046005, 0.9231666468755044], [3.0404336825995415e-09, 9.206901019354063e-09],
         [2.795490712964167, -0.9231666560824054]]
    b = [14.314268057440295, -3.757733231115086e-08, -14.314267991318328]
    ts = ParameterSet.from_halfspaces(H, b)
    rng = np.random.default_rng(3)
    dirs = np.vstack([np.eye(2), -np.eye(2), rng.standard_normal((40, 2))])
    for e in dirs:
        want = _exact_support(H, b, e)
        got = max(sum(F(float(x)) * F(float(y)) for x, y in zip(e, v)) for v in ts.vertices)
        assert got >= want, e
    for d in range(2):
        e = np.eye(2)[d]
        assert F(float(ts.hi[d])) >= _exact_support(H, b, e)
        assert -F(float(ts.lo[d])) >= _exact_support(H, b, -e)


def test_ellipsoid_box_contains_the_set_exactly_and_ill_conditioned_shapes_are_refused():
    from fractions import Fraction as F

    rng = np.random.default_rng(5)
    for _ in range(40):
        k = int(rng.integers(2, 4))
        Q, _ = np.linalg.qr(rng.standard_normal((k, k)))
        w = np.exp(rng.uniform(0, np.log(1e7), k))
        M = (Q * w) @ Q.T
        ts = ParameterSet.ellipsoid(rng.uniform(-1, 1, k), M, 10 ** rng.uniform(-2, 2))
        Mf = [[F(float(v)) for v in row] for row in ts.shape]
        for d in range(k):  # (M⁻¹)_dd exactly: solve M x = e_d by Cramer's rule on 2×2 / 3×3
            inv_dd = _inverse_diag(Mf, d)
            half2 = F(float(ts.radius2)) * inv_dd
            c = F(float(ts.center[d]))
            assert (F(float(ts.hi[d])) - c) ** 2 >= half2
            assert (c - F(float(ts.lo[d]))) ** 2 >= half2
    Q, _ = np.linalg.qr(rng.standard_normal((2, 2)))
    with pytest.raises(InputError) as err:  # eigenvalues 1 and 1.5e-12: a box 8 short before
        ParameterSet.ellipsoid([0.0, 0.0], (Q * [1.0, 1.5e-12]) @ Q.T, 1.0)
    assert "ill-conditioned" in str(err.value)


def _inverse_diag(M, d):
    """(M⁻¹)_dd of a 2×2 or 3×3 Fraction matrix by cofactors."""
    k = len(M)
    if k == 2:
        det = M[0][0] * M[1][1] - M[0][1] * M[1][0]
        return M[1 - d][1 - d] / det
    det = (M[0][0] * (M[1][1] * M[2][2] - M[1][2] * M[2][1])
           - M[0][1] * (M[1][0] * M[2][2] - M[1][2] * M[2][0])
           + M[0][2] * (M[1][0] * M[2][1] - M[1][1] * M[2][0]))
    i, j = [x for x in range(3) if x != d]
    return (M[i][i] * M[j][j] - M[i][j] * M[j][i]) / det
