"""The pipeline as a library: batched uncertainty sets share one abstraction."""

import numpy as np
import pytest
import torch

from ssr_torch import (SsrOptions, GaussianNoise, Grid, LinearParametricSystem,
                       ParameterSet, SolverOptions, build_abstraction, delta1_linear, make_regions)
from ssr_torch.pipeline import synthesize
from ssr_torch.errors import InputError
from ssr_torch.pipeline import parse_bytes

from cases import LINEAR_REGIONS, linear_system


@pytest.mark.parametrize("backend", ["exact", "conv"])
def test_batched_theta_equals_separate_runs(backend):
    grid = Grid([-10, -10], [10, 10], (60, 60))
    regions = make_regions(LINEAR_REGIONS, 2)
    # a fixed number of sweeps: with a tolerance the batch stops on its largest residual
    solver = SolverOptions(backend=backend, tol=0.0, max_iter=60)
    radii = [0.0, 0.05, 0.15]
    sets = [ParameterSet.box([-r] * 2, [r] * 2) for r in radii]
    ab = build_abstraction(linear_system(), grid, "!p2 U p1", regions, inputs_per_axis=3,
                           options=SsrOptions(eps2=0.8), theta_sets=sets,
                           solver=solver)
    assert ab.delta.shape == (3, 1, 1)
    batch = synthesize(ab, solver).solution
    for b, r in enumerate(radii):
        one = build_abstraction(linear_system(r), grid, "!p2 U p1", regions, inputs_per_axis=3,
                                options=SsrOptions(eps2=0.8), solver=solver)
        assert ab.delta1[b] == pytest.approx(delta1_linear(linear_system(r)))
        single = synthesize(one, solver).solution
        assert torch.allclose(batch.satisfaction[b], single.satisfaction[0], atol=1e-12, rtol=0)
    # more uncertainty, lower bound
    assert torch.all(batch.satisfaction[0] >= batch.satisfaction[1])
    assert torch.all(batch.satisfaction[1] >= batch.satisfaction[2])
    assert batch.satisfaction[0].max() > batch.satisfaction[2].max() - 1e-12


def test_conv_backend_pays_snapping_in_eps():
    grid = Grid([-10, -10], [10, 10], (100, 100))
    regions = make_regions(LINEAR_REGIONS, 2)
    exact = build_abstraction(linear_system(), grid, "!p2 U p1", regions, inputs_per_axis=3,
                              solver=SolverOptions())
    for s in [1, 2]:
        conv = build_abstraction(linear_system(), grid, "!p2 U p1", regions, inputs_per_axis=3,
                                 solver=SolverOptions(backend="conv", snap=s))
        assert conv.eps == pytest.approx(exact.eps * (1 + 1 / s))


@pytest.mark.parametrize("text, want", [("4GiB", 4 * 2**30), ("500MB", 500 * 10**6),
                                        ("1e9", 10**9), (None, None), (2048, 2048)])
def test_parse_bytes(text, want):
    assert parse_bytes(text) == want


@pytest.mark.parametrize("text", ["lots", "-1GB", "4 parsecs"])
def test_parse_bytes_rejects(text):
    with pytest.raises(InputError):
        parse_bytes(text)


def test_a_run_that_cannot_fit_is_refused_before_allocation(monkeypatch):
    """5000² with a 2 GiB budget: the nominal means alone (9 × 25e6 × 2 × 8 B = 3.4 GiB) exceed
    it, so the run is refused with its estimate before the means are computed."""
    import re

    import ssr_torch.pipeline as pl

    regions = make_regions(LINEAR_REGIONS, 2)
    grid = Grid([-10, -10], [10, 10], (5000, 5000))
    called = []
    monkeypatch.setattr(pl, "nominal_means", lambda *a: called.append(1))
    with pytest.raises(InputError) as err:
        build_abstraction(linear_system(), grid, "!p2 U p1", regions,
                          solver=SolverOptions(memory_budget="2GiB"))
    assert err.value.field == "solver.memory_budget" and not called
    need = float(re.search(r"at least ([0-9.]+) GiB", str(err.value)).group(1))
    assert need * 2**30 >= 9 * 5000**2 * 2 * 8 and "grid.cells" in str(err.value)
    # without a budget, the machine's available memory is the limit
    monkeypatch.setattr(pl, "available_bytes", lambda: 2**30)
    with pytest.raises(InputError) as err:
        build_abstraction(linear_system(), grid, "!p2 U p1", regions)
    assert err.value.field == "grid.cells" and not called


def test_means_in_blocks_equal_one_block(monkeypatch):
    import ssr_torch.pipeline as pl

    g = Grid([-10, -10], [10, 10], (30, 30))
    u = torch.tensor([[-1.0, 0.0], [0.0, 1.0], [1.0, 1.0]], dtype=torch.float64)
    whole = pl.nominal_means(linear_system(), g, g.centres(), u)
    monkeypatch.setattr(pl, "_MEANS_BLOCK_BYTES", 1)  # one input per block
    assert torch.equal(pl.nominal_means(linear_system(), g, g.centres(), u), whole)
    assert torch.allclose(whole[2], 0.9 * g.centres().double() + 0.7 * u[2])


def test_a_kernel_that_cannot_fit_is_refused_before_it_is_built(monkeypatch):
    """4-D, conv with s = 4: the means and the iteration fit the budget but the kernel's s^4
    phases of correlations do not. The check (kernel estimate from the means) refuses the run
    before the kernel is built, naming the kernel's share and solver.snap; with s = 1 the same
    budget is enough (the check does not refuse everything)."""
    import ssr_torch.pipeline as pl
    from ssr_torch.kernels import estimate_kernel

    sys4 = LinearParametricSystem(
        A=np.eye(4) * 0.6, B=np.ones((4, 1)) * 0.2, noise=GaussianNoise(np.eye(4) * 0.02),
        theta_set=ParameterSet.box([0.0], [0.0]), theta0=[0.0], E=np.zeros((4, 1)),
        input_lo=[-1], input_hi=[1])
    grid = Grid([-1.0] * 4, [1.0] * 4, (12, 12, 12, 12))
    regions = make_regions({"p": {"lo": [0.0] * 4, "hi": [0.5] * 4}}, 4)
    U = torch.tensor([[-1.0], [0.0], [1.0]], dtype=torch.float64)
    means = pl.nominal_means(sys4, grid, grid.centres(), U)
    k4 = estimate_kernel("conv", grid, means, sys4.noise.sigma, 1, snap=4)
    k1 = estimate_kernel("conv", grid, means, sys4.noise.sigma, 1, snap=1)
    assert k4["prepared"] > 100 * k1["prepared"]  # 4^4 phases
    args = (grid.n_cells, 3, 4, 2)
    budget = pl.estimate_bytes(*args, active_states=1, kernel=k4) - k4["prepared"] // 2
    assert pl.estimate_bytes(*args, active_states=1, kernel=k1) <= budget
    built = []
    real = pl.make_kernel
    monkeypatch.setattr(pl, "make_kernel", lambda *a, **kw: built.append(1) or real(*a, **kw))
    solver = SolverOptions(backend="conv", snap=4, memory_budget=budget)
    with pytest.raises(InputError) as err:
        build_abstraction(sys4, grid, "F p", regions, solver=solver)
    assert err.value.field == "solver.memory_budget" and not built
    assert "conv kernel" in str(err.value) and "solver.snap" in str(err.value)
    ab = build_abstraction(sys4, grid, "F p", regions, solver=SolverOptions(
        backend="conv", snap=1, memory_budget=budget))
    assert built and ab.kernel.prepared_bytes(1) == k1["prepared"]


@pytest.mark.parametrize("per_input", [False, True])
def test_the_estimate_counts_the_cell_bounds_a_nonlinear_abstraction_keeps(per_input):
    """δ and the per-set δ1, δ2, κ of a nonlinear model are all in the estimate (the δ term
    alone would miss three of the four arrays)."""
    import ssr_torch.pipeline as pl
    from cases import VDP_REGIONS, vanderpol_grid, vanderpol_system

    grid = vanderpol_grid(24)
    sets = [ParameterSet.box([0.9], [1.1]), ParameterSet.box([0.7], [1.3])]
    ab = build_abstraction(vanderpol_system(), grid, "p1 U p2", make_regions(VDP_REGIONS, 2),
                           inputs_per_axis=3, theta_sets=sets,
                           options=SsrOptions(eps2=0.3, per_input_bounds=per_input))
    held = ab.delta.numel() * 8 + sum(8 * (cb.delta1.numel() + cb.delta2.numel()
                                           + cb.kappa.numel()) for cb in ab.bounds)
    U, N, B = len(ab.inputs), grid.n_cells, len(sets)
    args = (N, U, 2, ab.dfa.n_states)
    kw = dict(batch=B, per_input_delta=per_input)
    counted = pl.estimate_bytes(*args, **kw, cell_bounds=True) - pl.estimate_bytes(*args, **kw)
    delta_only = 8 * B * (U if per_input else 1) * N
    assert held > delta_only  # what the estimate missed before
    assert counted + delta_only >= held
