"""Your own nonlinear model: a pendulum written with ``ssr_torch.intervals`` operations (so its
δ are certified over boxes), registered, and certified by the interval MDP for every mass
parameter θ ∈ [0.8, 1.2].

    python examples/own_model.py [--cells 30]

f receives x [..., n], u [..., m], θ [..., k] and returns [..., n]; the same code runs on
interval tensors, which is how the certificate bounds f over each cell and all of Θ.
"""

import argparse

import numpy as np
import torch

import ssr_torch as ssr
from ssr_torch import intervals as I
from ssr_torch.models import get_model, register_model


@register_model("pendulum", state_dim=2, input_dim=1, param_dim=1)
def pendulum(x, u, theta, tau=0.05):
    x1, x2 = x[..., 0], x[..., 1]
    return I.stack([x1 + tau * x2, x2 + tau * (-theta[..., 0] * I.sin(x1) + u[..., 0])], dim=-1)


def main(cells: int = 30) -> dict:
    system = ssr.NonlinearParametricSystem(
        get_model("pendulum").fn, state_dim=2, input_dim=1,
        noise=ssr.GaussianNoise(0.01 * np.eye(2)),
        theta_set=ssr.ParameterSet.box([0.8], [1.2]), theta0=[1.0],
        input_lo=[-1.0], input_hi=[1.0], params={"tau": 0.05}, name="pendulum")
    grid = ssr.Grid([-1.0, -1.0], [1.0, 1.0], (cells, cells))
    # stay in the box around the bottom for 10 steps
    regions = ssr.make_regions({"safe": {"lo": [-0.8, -0.8], "hi": [0.8, 0.8]}}, 2)
    problem = ssr.Problem(system, grid, "G[<=10] safe", regions, inputs_per_axis=5)
    cert = ssr.synthesize(problem, ssr.IMDP())[0]
    x0 = torch.tensor([[0.3, 0.0]], dtype=torch.float64)
    bound = float(cert.satisfaction.reshape(-1)[int(grid.locate(x0)[0])])
    loops = ssr.simulate(system, cert.controller(), x0.repeat(2000, 1),
                         torch.tensor([1.2], dtype=torch.float64), horizon=11, seed=0)
    simulated = float(loops.accepted.double().mean())
    summary = cert.summary()
    print(f"certified {summary['certified']}: mean {summary['satisfaction_mean']:.3f}, at "
          f"x0 = (0.3, 0): {bound:.3f}; simulated at θ = 1.2: {simulated:.3f}")
    return dict(certified=summary["certified"], at_x0=bound, simulated=simulated,
                mean=summary["satisfaction_mean"])


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--cells", type=int, default=30, help="cells per axis")
    main(ap.parse_args().cells)
