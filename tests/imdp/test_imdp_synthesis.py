"""The IMDP route (:mod:`ssr_torch.imdp.synthesis`): its controllers in closed loop (Monte
Carlo), the best of both bounds, an initial state on a region's edge."""

import warnings

import numpy as np
import pytest
import torch

from ssr_torch.imdp import imdp_value_iteration, synthesize_imdp
from ssr_torch.refinement import Controller, clopper_pearson_upper, simulate

from imdp_cases import linear_case


def monte_carlo(certified_for, plant, thetas, H=20, cells=12, loops=400, alpha=0.01, seed=0,
                backup="sort"):
    """(violations, checks): Clopper–Pearson upper bounds of P(accept within H) below V_H."""
    system, grid, f, regions, ipa = certified_for
    r = synthesize_imdp(system, grid, f, regions, inputs_per_axis=ipa, backup=backup, tol=1e-6,
                        max_iter=60)
    ev = imdp_value_iteration(r.kernel, r.successors, torch.tensor(r.dfa.accepting),
                              initial=r.dfa.initial, sink=r.dfa.sink, tol=0, max_iter=H,
                              backup=backup, policy=r.solution.policy)
    bound = ev.satisfaction[0].numpy()
    rng = np.random.default_rng(seed)
    chosen = rng.choice(np.nonzero(bound > 0.05)[0], size=cells, replace=False)
    level = alpha / (cells * len(thetas))
    centres = grid.centres().numpy()[chosen]
    violations = 0
    ctl = Controller.from_imdp(r, f, regions)
    for i, th in enumerate(thetas):
        x0 = (centres[:, None] + rng.uniform(-0.5, 0.5, (cells, loops, 2)) * grid.width)
        with warnings.catch_warnings():  # θ outside Θ on purpose (the check must fail)
            warnings.filterwarnings("ignore", "θ = .* lies outside")
            tr = simulate(plant, ctl, torch.as_tensor(x0.reshape(-1, 2)), torch.as_tensor(th),
                          H, seed=seed + i)
        acc = tr.accepted.reshape(cells, loops).numpy()
        upper = clopper_pearson_upper(acc.sum(axis=1), loops, level)
        violations += int((upper < bound[chosen]).sum())
    return violations, cells * len(thetas)


@pytest.mark.parametrize("backup", ["sort", "axis"])
def test_monte_carlo_linear_controller(backup):
    case = linear_case(20)
    thetas = list(case[0].theta_set.vertices) + [np.zeros(2)]
    violations, checks = monte_carlo(case, case[0], thetas, backup=backup)
    assert checks == 60 and violations == 0


def test_monte_carlo_catches_a_plant_outside_theta():
    """A certificate for Θ = {0} fails on plants with θ far outside it."""
    case = linear_case(20, radius=0.0)
    thetas = [np.array([-1.5, 1.5]), np.array([-1.5, -1.5])]
    violations, _ = monte_carlo(case, case[0], thetas)
    assert violations > 0


def test_monte_carlo_product_controller():
    case = linear_case(20)
    thetas = list(case[0].theta_set.vertices) + [np.zeros(2)]
    violations, checks = monte_carlo(case, case[0], thetas, backup="product")
    assert checks == 60 and violations == 0


def test_best_of_takes_the_higher_bound():
    """ssr_torch.Best: per cell the higher of the SSR and the IMDP map, each computed on its
    own by SSR and IMDP, and the controller of the higher one."""
    from ssr_torch import IMDP, SSR, Best, ImdpOptions, Problem, SolverOptions, synthesize

    system, grid, f, regions, ipa = linear_case(20)
    problem = Problem(system, grid, f, regions, inputs_per_axis=ipa)
    imdp = IMDP(ImdpOptions(backup="sort"), SolverOptions(tol=0, max_iter=30))
    s = synthesize(problem, SSR())[0].satisfaction
    i = synthesize(problem, imdp)[0].satisfaction
    assert (i > s).any() and not (i > s).all()  # each controller acts somewhere
    b = synthesize(problem, Best(SSR(), imdp))[0]
    assert np.array_equal(b.satisfaction, np.maximum(s, i))
    use = np.asarray(b.use_second).reshape(grid.cells)
    assert np.array_equal(use, i > s)
    # from each cell the controller of the higher bound acts
    x = grid.centres()
    ctl, first, second = b.controller(), b.first.controller(), b.second.controller()
    for c in (ctl, first, second):
        c.reset(x)
    pick = torch.as_tensor(use.reshape(-1))[:, None]
    assert torch.equal(ctl.step(x), torch.where(pick, second.step(x), first.step(x)))


def test_initial_state_on_a_region_edge_is_not_overstated():
    """Issue 21 item 4: x0 = (6, 4) lies on p2's top edge, so ``!p2 U p1`` fails at t = 0 from
    it (x0 ∈ p2, x0 ∉ p1); its cell was certified 0.485 (IMDP, 40²). The bound of the cell
    that Grid.locate assigns x0 to must be 0, and the closed loop from x0 never succeeds."""
    system, grid, f, regions, ipa = linear_case(40)
    r = synthesize_imdp(system, grid, f, regions, inputs_per_axis=ipa, backup="product")
    x0 = torch.tensor([[6.0, 4.0]], dtype=torch.float64)
    cell = int(grid.locate(x0)[0])
    assert float(r.solution.satisfaction[0, cell]) == 0.0
    ctl = Controller.from_imdp(r, f, regions)
    tr = simulate(system, ctl, x0.expand(200, 2), torch.zeros(2), 10, seed=0)
    assert not bool(tr.accepted.any())
    # the interior of that cell is fine: its successors' letters are those of open cells
    inner = torch.tensor([[6.0, 4.05]], dtype=torch.float64)
    assert int(grid.locate(inner)[0]) == cell
    assert float(r.solution.value[0, r.dfa.initial, cell]) > 0.3
