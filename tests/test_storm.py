"""Cross-check of the value iteration with Storm (via stormpy) on an exported product MDP."""

import numpy as np
import pytest
import torch

from ssr_torch import Grid, formula_to_dfa, make_kernel, parse, robust_value_iteration
from ssr_torch.spec import Box, ap_status, letter_masks, successor_masks
from ssr_torch.storm import export_drn, kernel_triplets

stormpy = pytest.importorskip("stormpy")


def problem(formula, backend="dense"):
    # grid edges at multiples of 0.5 and region bounds on edges: ε = 0 labels are exact
    g = Grid([-3, -3], [3, 3], (12, 12))
    U = torch.tensor([[-1.0, 0.0], [1.0, 0.0], [0.0, 1.0], [0.0, -1.0], [0.0, 0.0]],
                     dtype=torch.float64)
    A = torch.tensor([[0.9, 0.15], [-0.1, 0.85]], dtype=torch.float64)
    x = g.centres()
    means = (x @ A.T)[None] + 0.6 * U[:, None, :]
    k = make_kernel(backend, g, means, [0.45, 0.35])
    regions = {"p1": Box((1.0, -2.0), (3.0, 0.0)), "p2": Box((1.0, 0.0), (3.0, 2.0)),
               "p3": Box((-3.0, -3.0), (-1.0, -1.0))}
    aps = ["p1", "p2", "p3"]
    dfa = formula_to_dfa(parse(formula), aps)
    succ = successor_masks(dfa, letter_masks(ap_status(x, 0.0, regions, aps)))
    return g, k, dfa, succ


def storm_values(path):
    model = stormpy.build_model_from_drn(str(path))
    prop = stormpy.parse_properties('Pmax=? [F "goal"]')[0]
    env = stormpy.Environment()
    minmax = env.solver().min_max()  # a reference into env (stormpy 2.0)
    minmax.method = stormpy.developer._core.MinMaxMethod.POLICY_ITERATION
    result = stormpy.model_checking(model, prop, environment=env, only_initial_states=False)
    return np.array(result.get_value_vector())


@pytest.mark.parametrize("formula, backend", [("!p2 U p1", "dense"), ("F p1 & F p3", "dense"),
                                             ("(!p2 U p1) | X p3", "dense"),
                                             ("!p2 U p1", "exact")])
def test_agrees_with_storm(tmp_path, formula, backend):
    g, k, dfa, succ = problem(formula, backend)
    assert bool(torch.all(succ.sum(dim=1) == 1)), "labels must be exact for this test"
    res = robust_value_iteration(k, succ, torch.tensor(dfa.accepting), torch.tensor(0.0),
                                 initial=dfa.initial, sink=dfa.sink, tol=1e-13, max_iter=100_000)
    active = export_drn(tmp_path / "product.drn", kernel_triplets(k), k.n_inputs, k.n_cells, succ,
                        dfa.accepting, dfa.sink)
    storm = storm_values(tmp_path / "product.drn")
    N = g.n_cells
    ours = res.value[0, torch.as_tensor(active)].reshape(-1).numpy()
    assert ours.max() > 0.2  # the problem is not trivial
    assert np.abs(storm[: len(active) * N] - ours).max() < 1e-6


def test_check_catches_a_wrong_kernel(tmp_path):
    """Storm on the true model disagrees with our iteration on a perturbed one."""
    g, k, dfa, succ = problem("!p2 U p1")
    export_drn(tmp_path / "product.drn", kernel_triplets(k), k.n_inputs, k.n_cells, succ,
               dfa.accepting, dfa.sink)
    storm = storm_values(tmp_path / "product.drn")
    x = g.centres()
    U = torch.tensor([[-1.0, 0.0], [1.0, 0.0], [0.0, 1.0], [0.0, -1.0], [0.0, 0.0]],
                     dtype=torch.float64)
    A = torch.tensor([[0.9, 0.15], [-0.1, 0.85]], dtype=torch.float64)
    wrong = make_kernel("dense", g, (x @ A.T)[None] + 0.5 * U[:, None, :], [0.45, 0.35])
    res = robust_value_iteration(wrong, succ, torch.tensor(dfa.accepting), torch.tensor(0.0),
                                 sink=dfa.sink, tol=1e-12)
    ours = res.value[0, 0].numpy()
    assert np.abs(storm[: g.n_cells] - ours).max() > 1e-3
