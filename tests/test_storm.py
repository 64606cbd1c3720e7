"""Cross-check of the value iteration with Storm (via stormpy) on an exported product MDP."""

from pathlib import Path

import numpy as np
import pytest
import torch

from ssr_torch import Grid, formula_to_dfa, make_kernel, parse, robust_value_iteration
from ssr_torch.spec import Box, ap_status, letter_masks, successor_masks
from ssr_torch.storm import export_drn, kernel_triplets, product_model, to_stormpy

stormpy = pytest.importorskip("stormpy")
ROOT = Path(__file__).resolve().parents[1]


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


def storm_values(path_or_model, only_initial=False):
    model = (stormpy.build_model_from_drn(str(path_or_model))
             if isinstance(path_or_model, (str, type(ROOT))) else path_or_model)
    prop = stormpy.parse_properties('Pmax=? [F "goal"]')[0]
    env = stormpy.Environment()
    minmax = env.solver().min_max()  # a reference into env (stormpy 2.0)
    minmax.method = stormpy.developer._core.MinMaxMethod.POLICY_ITERATION
    result = stormpy.model_checking(model, prop, environment=env, only_initial_states=False)
    values = np.array(result.get_value_vector())
    if only_initial:
        (init,) = model.initial_states
        return float(values[init])
    return values


@pytest.mark.parametrize("formula, backend", [("!p2 U p1", "dense"), ("F p1 & F p3", "dense"),
                                             ("(!p2 U p1) | X p3", "dense"),
                                             ("!p2 U p1", "exact")])
def test_agrees_with_storm(tmp_path, formula, backend):
    g, k, dfa, succ = problem(formula, backend)
    assert bool(torch.all(succ.sum(dim=1) == 1)), "labels must be exact for this test"
    res = robust_value_iteration(k, succ, torch.tensor(dfa.accepting), torch.tensor(0.0),
                                 initial=dfa.initial, sink=dfa.sink, tol=1e-13, max_iter=100_000)
    if backend == "dense":  # built in memory with stormpy's sparse builder
        model = product_model(kernel_triplets(k), k.n_inputs, k.n_cells, succ, dfa.accepting,
                              dfa.sink)
        active, storm = model.active, storm_values(to_stormpy(model))
    else:  # through the DRN text Storm's own command line reads
        active = export_drn(tmp_path / "product.drn", kernel_triplets(k), k.n_inputs,
                            k.n_cells, succ, dfa.accepting, dfa.sink)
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


def test_ssr_export_writes_drn_and_prism_with_the_initial_state(tmp_path):
    """ssr-export of the linear case study: Storm's Pmax=? [F "goal"] at the ``init`` state, read
    from the DRN and from PRISM's explicit files, equals our δ = 0, ε = 0 value at x0."""
    from ssr_torch import compose_config
    from ssr_torch.app.builders import abstraction_from_config
    from ssr_torch.app.export import export

    overrides = ["grid.cells=[16,16]", "tracking.points=[[6.0,-6.0]]"]
    info = export(compose_config(overrides), tmp_path / "lin")
    text = (tmp_path / "lin.drn").read_text()
    assert "NOT the certificate" in text.split("@type")[0]
    assert info["bytes"] <= info["estimate"]
    _, ab, regions = abstraction_from_config(compose_config(overrides))
    dfa, g = ab.dfa, ab.grid
    succ = successor_masks(dfa, letter_masks(ap_status(g.centres(), 0.0, regions, dfa.aps)))
    res = robust_value_iteration(ab.kernel, succ, torch.tensor(dfa.accepting), torch.tensor(0.0),
                                 initial=dfa.initial, sink=dfa.sink, tol=1e-13, max_iter=100_000)
    cell = int(g.locate(torch.tensor([[6.0, -6.0]]))[0])
    ours = float(res.satisfaction[0, cell])
    assert ours > 0.05
    assert storm_values(tmp_path / "lin.drn", only_initial=True) == pytest.approx(ours, abs=1e-6)
    # PRISM's .tra opens with "states choices transitions"; Storm's explicit format with the
    # model type: the same transition lines read by Storm
    head, *rows = (tmp_path / "lin.tra").read_text().splitlines()
    n_states, n_choices, n_trans = map(int, head.split())
    assert n_states == info["states"] and n_trans == len(rows) == info["transitions"]
    (tmp_path / "storm.tra").write_text("\n".join(["mdp", *rows]) + "\n")
    lab = (tmp_path / "lin.lab").read_text().splitlines()
    names = dict(item.split("=") for item in lab[0].split())
    storm_lab = ["#DECLARATION", " ".join(v.strip('"') for v in names.values()), "#END"]
    storm_lab += [f"{st.rstrip(':')} " + " ".join(names[i].strip('"') for i in ids)
                  for st, *ids in (line.split() for line in lab[1:])]
    (tmp_path / "storm.lab").write_text("\n".join(storm_lab) + "\n")
    prism = stormpy.build_model_from_explicit(tmp_path / "storm.tra", tmp_path / "storm.lab")
    assert storm_values(prism, only_initial=True) == pytest.approx(ours, abs=1e-6)
    assert info["initial"] is not None


@pytest.mark.slow
def test_ssr_export_of_a_nonlinear_model_without_a_valid_eps2(tmp_path):
    """vanderpol on a 12×12 grid: the SSR route refuses its ε2 = 0.1 (below the grid's
    rounding error), the export does not need it, and Storm's value at ``init`` is our δ = 0,
    ε = 0 value at x0 on the same kernel."""
    from ssr_torch import InputError, compose_config
    from ssr_torch.app.builders import abstraction_from_config
    from ssr_torch.app.export import exact_successors, export, nominal_model

    overrides = ["system=vanderpol", "grid.cells=[12,12]", "solver.backend=exact"]
    with pytest.raises(InputError, match="abstraction.eps2"):
        abstraction_from_config(compose_config(overrides))
    info = export(compose_config(overrides), tmp_path / "vdp")
    nm = nominal_model(compose_config(overrides))
    succ, dfa = exact_successors(nm), nm.dfa
    res = robust_value_iteration(nm.kernel, succ, torch.tensor(dfa.accepting), torch.tensor(0.0),
                                 initial=dfa.initial, sink=dfa.sink, tol=1e-13, max_iter=100_000)
    cell = int(nm.grid.locate(torch.tensor([[-1.0, 1.0]]))[0])  # vanderpol's tracking.points
    ours = float(res.satisfaction[0, cell])
    assert 0.05 < ours < 0.999
    assert storm_values(tmp_path / "vdp.drn", only_initial=True) == pytest.approx(ours, abs=1e-6)
    assert info["bytes"] <= info["estimate"]
