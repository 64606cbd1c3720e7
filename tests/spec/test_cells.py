"""Exact cell letters (issue 21 items 4, 5): every letter a point of a cell can have is allowed,
on open cells (successors) and on cells as located (initial states); and no looseness where the
answer is decidable: C that selects axes, region edges on cell edges."""

import itertools
from fractions import Fraction

import numpy as np
import pytest
import torch

from ssr_torch.grid import Grid
from ssr_torch.spec import MAY, MUST, NONE, Box, Polytope, make_regions
from ssr_torch.spec.cells import cell_status

from cases import LINEAR_REGIONS, linear_grid, linear_system


def _corners_and_samples(grid, cell_idx, rng, interior_only):
    """Points of one cell: its corners, edge midpoints and random points (interior_only: random
    interior points only)."""
    lo = np.array([grid.edges(d)[k] for d, k in enumerate(cell_idx)])
    hi = np.array([grid.edges(d)[k + 1] for d, k in enumerate(cell_idx)])
    pts = [lo + rng.uniform(0.01, 0.99, size=lo.shape) * (hi - lo) for _ in range(20)]
    if not interior_only:
        for choice in itertools.product(*[(0, 1, 2)] * grid.dim):
            pts.append(np.where(np.array(choice) == 0, lo,
                                np.where(np.array(choice) == 1, hi, (lo + hi) / 2)))
    return np.array(pts)


def _brute_force_check(C, grid, regions, aps, initial, seed=0, st=None):
    """Sampled points never contradict a status: MUST ⇒ every sampled point of the cell is in
    the region, NONE ⇒ none is. For ``initial`` the points include the cell's edges and corners
    and are kept only where Grid.locate assigns them to that cell. ``st``: the status to check
    (default: :func:`cell_status`'s)."""
    if st is None:
        st = cell_status(C, grid, regions, aps, initial=initial)
    rng = np.random.default_rng(seed)
    C = torch.as_tensor(np.asarray(C, dtype=float))
    for flat in range(grid.n_cells):
        idx = np.unravel_index(flat, grid.cells)
        pts = torch.as_tensor(_corners_and_samples(grid, idx, rng, not initial))
        if initial:
            pts = pts[grid.locate(pts) == flat]
        y = pts @ C.T
        for i, a in enumerate(aps):
            inside = regions[a].contains(y)
            if st[i, flat] == MUST:
                assert bool(inside.all()), (a, idx, pts[~inside])
            if st[i, flat] == NONE:
                assert not bool(inside.any()), (a, idx, pts[inside])
    return st


def test_x0_on_a_region_edge_gets_the_letter_of_the_region():
    """Item 4: x0 = (6, 4) lies on p2's top edge; the cell that holds it may have p2."""
    grid = Grid([-10, -10], [10, 10], [40, 40])
    regions = {"p2": Box([4.0, 0.0], [10.0, 4.0])}
    cell = int(grid.locate(torch.tensor([[6.0, 4.0]], dtype=torch.float64))[0])
    assert regions["p2"].contains(torch.tensor([[6.0, 4.0]])).item()
    initial = cell_status(np.eye(2), grid, regions, ["p2"], initial=True)
    interior = cell_status(np.eye(2), grid, regions, ["p2"])
    assert initial[0, cell] == MAY  # the point (6, 4) has p2, the rest of the cell not
    assert interior[0, cell] == NONE  # the open cell misses p2 (successors: a null set)
    # the cell below the edge lies in p2 as a whole, either way
    below = int(grid.locate(torch.tensor([[6.0, 3.9]], dtype=torch.float64))[0])
    assert initial[0, below] == MUST and interior[0, below] == MUST
    # the lower edge y = 0: the cell below it is [−0.5, 0) as located and does not touch p2
    under = int(grid.locate(torch.tensor([[6.0, -0.1]], dtype=torch.float64))[0])
    assert initial[0, under] == NONE


@pytest.mark.parametrize("initial", [False, True])
def test_boxes_on_and_off_cell_edges_against_sampled_points(initial):
    grid = Grid([-2, -1], [2, 1], [8, 4])  # edges on multiples of 0.5: exact floats
    regions = {"a": Box([-1.0, -0.5], [0.5, 0.5]),  # on edges
               "b": Box([-0.77, -0.31], [1.13, 1.0]),  # off edges, touching the grid's top
               "c": Box([1.5, 0.5], [2.0, 1.0]),  # the last cells (closed) on both axes
               "d": Box([-0.6, -0.6], [0.2, 0.2])}  # decimals: not the rationals 3/5, 1/5
    st = _brute_force_check(np.eye(2), grid, regions, ["a", "b", "c", "d"], initial)
    # exact, not just sound: a's cells are decided; both letters only where a located cell
    # starts on a's upper edge (x = 0.5 for y in a's range, y = 0.5 for x in it)
    a = st[0].reshape(8, 4)
    assert int((a == MUST).sum()) == 3 * 2  # x ∈ [−1, 0.5): cells 2..4, y ∈ [−0.5, 0.5): 1..2
    assert int((a == MAY).sum()) == ((2 + 3 + 1) if initial else 0)
    c = st[2].reshape(8, 4)
    # its lower edges x = 1.5, y = 0.5 start located cells: the cells below do not touch it
    assert c[7, 3] == MUST and c[7, 2] == NONE and c[6, 3] == NONE


@pytest.mark.parametrize("initial", [False, True])
def test_output_maps_and_polytopes_against_sampled_points(initial):
    grid = Grid([0.0, 0.0, 0.0], [3.0, 2.0, 1.0], [6, 4, 2])
    C_sel = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 2.0]])  # y = (x1, 2 x3)
    C_mix = np.array([[1.0, 1.0, 0.0], [0.0, 1.0, -1.0]])  # y = (x1 + x2, x2 − x3)
    regions = {"box": Box([0.5, 0.0], [2.0, 1.0]),
               "poly": Polytope([[1.0, 1.0], [-1.0, 0.0], [0.0, -1.0]], [2.5, -0.5, -0.25])}
    for C in (C_sel, C_mix):
        _brute_force_check(C, grid, regions, ["box", "poly"], initial, seed=3)


def test_selection_of_axes_is_exact_bas():
    """Item 5: BAS's y = (x1, x2) and a grid over exactly the safe box: every cell is safe
    (the slack test left 960 of 4096 cells MAY)."""
    grid = Grid([19.5, 19.5, 31.0, 31.0], [20.5, 20.5, 35.0, 35.0], [16, 16, 4, 4])
    C = np.array([[1.0, 0, 0, 0], [0, 1.0, 0, 0]])
    regions = {"safe": Box([19.5, 19.5], [20.5, 20.5])}
    for initial in (False, True):
        st = cell_status(C, grid, regions, ["safe"], initial=initial)
        assert bool((st == MUST).all())


def test_a_plane_through_cell_corners_is_decided_exactly():
    """Rows with several entries, exactly on cell corners (x1 + x2 ≤ 0 on a symmetric grid):
    the float test cannot decide them, the rational one does; compared with an independent
    exact answer from the cells' corners in Fractions."""
    grid = Grid([-1.0, -1.0], [1.0, 1.0], [10, 10])
    region = Polytope([[1.0, 1.0]], [0.0])
    e = [grid.exact_edges(d) for d in range(2)]
    for initial in (False, True):
        st = cell_status(np.eye(2), grid, {"p": region}, ["p"], initial=initial).reshape(10, 10)
        for i, j in itertools.product(range(10), range(10)):
            hi, lo = e[0][i + 1] + e[1][j + 1], e[0][i] + e[1][j]
            want = MUST if hi <= 0 else (NONE if (lo > 0 if initial else lo >= 0) else MAY)
            assert st[i, j] == want, (i, j, initial)


def test_status_rejects_a_wrong_output_map():
    from ssr_torch.errors import InputError

    grid = Grid([0.0, 0.0], [1.0, 1.0], [2, 2])
    with pytest.raises(InputError):
        cell_status(np.eye(3), grid, {"p": Box([0.0, 0.0], [1.0, 1.0])}, ["p"])


def test_a_wrong_status_is_caught_by_the_brute_force_check():
    """The sampled check can fail: the open-cell letters (yesterday's, for every use) are
    refuted for initial states, at the points on the region's upper edges."""
    grid = Grid([-2, -1], [2, 1], [8, 4])
    regions = {"a": Box([-1.0, -0.5], [0.5, 0.5])}
    wrong = cell_status(np.eye(2), grid, regions, ["a"], initial=False)
    with pytest.raises(AssertionError):
        _brute_force_check(np.eye(2), grid, regions, ["a"], True, st=wrong)


def test_ssr_labels_round_the_outputs_outward():
    """Item 5 on the SSR route: y = C x̃ is rounded; :func:`output_points` bounds that error, so
    a ball that the rounded y puts inside a region, but the exact y does not, gets MAY."""
    from types import SimpleNamespace

    from ssr_torch.pipeline import output_points
    from ssr_torch.spec import ap_status

    C = np.array([[0.1, -0.1]])
    rng = np.random.default_rng(5)
    x = torch.as_tensor(1e8 + rng.uniform(0, 1, size=(2000, 2)), dtype=torch.float64)
    system = SimpleNamespace(C=C, output=lambda z: z @ torch.as_tensor(C).T)
    y, r = output_points(system, x)
    exact = [Fraction(0.1) * Fraction(float(a)) - Fraction(0.1) * Fraction(float(b))
             for a, b in x.tolist()]
    err = np.array([float(Fraction(float(v)) - e) for v, e in zip(y[:, 0].tolist(), exact)])
    assert np.abs(err).max() <= r  # the bound holds ...
    assert np.abs(err).max() > 1e-3 * r  # ... and is not vacuous
    i = int(np.argmax(err))  # the rounded y lies above the exact one
    eps = 0.25
    lo = float(Fraction(float(y[i, 0])) - Fraction(eps) - Fraction(err[i] / 2))
    region = {"p": Box([lo], [lo + 10.0])}
    assert exact[i] - Fraction(eps) < Fraction(lo)  # the exact ball leaves the region below
    assert ap_status(y[i:i + 1], eps, region, ["p"])[0, 0] == MUST  # the rounded y: wrong
    assert ap_status(y[i:i + 1], eps + r, region, ["p"])[0, 0] == MAY
    ident = SimpleNamespace(C=np.eye(2), output=lambda z: z)
    assert output_points(ident, x)[1] == 0.0


@pytest.mark.parametrize("lo, hi, n, b, cell, initial, point", [
    # x0 = (0, 0) on the half-plane's edge, located in cell (17, 17): the float edges
    # lo + k·h are off by ulps of the grid's extent there, not of the edge (was NONE)
    (-3.1, 3.1, 34, 0.0, (17, 17), True, (0.0, 0.0)),
    # a float point of the located cell lies outside the region (was MUST)
    (-100.0, 100.0, 300, -1.3333333333333337, (148, 148), True,
     (-0.6666666666666667, -0.6666666666666667)),
    # the open cell (e_75, e_76)² with e_76 = 2/15 and x0 + x1 ≤ fl(4/15) < 4/15 (was MUST)
    (-10.0, 10.0, 150, float(Fraction(4, 15)), (75, 75), False, None),
])
def test_planes_near_cell_edges_found_by_the_review(lo, hi, n, b, cell, initial, point):
    """The independent review's counterexamples for rows with two entries: the status must
    allow the letter of a point that the reviewer exhibits, computed here in Fractions."""
    grid = Grid([lo, lo], [hi, hi], [n, n])
    st = int(cell_status(np.eye(2), grid, {"p": Polytope([[1.0, 1.0]], [b])}, ["p"],
                         initial=initial)[0, cell[0] * n + cell[1]])
    if point is None:  # a point of the open cell just below e_76, outside the region
        e = grid.exact_edges(0)[cell[0] + 1]
        p = [e - (Fraction(4, 15) - Fraction(b)) / 8] * 2
    else:
        assert int(grid.locate(torch.tensor([point], dtype=torch.float64))[0]) == \
            cell[0] * n + cell[1]
        p = [Fraction(v) for v in point]
    inside = p[0] + p[1] <= Fraction(b)
    assert st != (NONE if inside else MUST), (st, inside)


def test_output_rounding_bound_covers_underflow():
    """The review: subnormal entries of C (the products underflow; the relative bound is 0)."""
    from types import SimpleNamespace

    from ssr_torch.pipeline import output_points

    C = np.array([[1e-310, 1e-310, 3e-310]])
    x = torch.as_tensor(np.random.default_rng(0).uniform(-1, 1, size=(500, 3)))
    system = SimpleNamespace(C=C, output=lambda z: z @ torch.as_tensor(C).T)
    y, r = output_points(system, x)
    exact = [sum(Fraction(float(c)) * Fraction(float(v)) for c, v in zip(C[0], row))
             for row in x.tolist()]
    err = max(abs(Fraction(float(a)) - e) for a, e in zip(y[:, 0].tolist(), exact))
    assert err > 0 and err <= Fraction(r)


def test_exact_cell_labels():
    system, grid = linear_system(0.09), linear_grid(10)  # h = 2: region bounds on cell edges
    regions = make_regions(LINEAR_REGIONS, 2)
    st = cell_status(system.C, grid, regions, ["p1"]).reshape(10, 10)
    # p1 = [4, 10] × [−4, 0]: cells 7..9 along axis 0, 3..4 along axis 1 lie inside
    want = torch.full((10, 10), NONE, dtype=torch.int8)
    want[7:, 3:5] = MUST
    assert torch.equal(st, want)
    g2 = Grid([-10, -10], [10, 10], (15, 15))  # edges off the region bounds: partial cells
    st2 = cell_status(system.C, g2, regions, ["p1"]).reshape(15, 15)
    c = g2.centres().reshape(15, 15, 2)
    inside = (c[..., 0] > 4) & (c[..., 1] < 0) & (c[..., 1] > -4)
    assert bool((st2[~inside] != MUST).all())
    assert int((st2 == MAY).sum()) > 0 and int((st2 == MUST).sum()) > 0
