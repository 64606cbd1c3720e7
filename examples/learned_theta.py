"""Θ learned from data: recorded transitions of the plant give a confidence ellipsoid Θ̂ that
holds the true parameter θ* with probability ≥ 1 − α over the data (DESIGN §11), and the
certificate then holds for every θ ∈ Θ̂, hence for θ*.

    python examples/learned_theta.py [--cells 40] [--transitions 400]

The linear case study with an unknown drift θ*: 400 one-step transitions from uniform states
and inputs give the χ² ellipsoid at 95 %, which the interval MDP certifies; the closed loop at
θ* (which the certificate never saw) is simulated beside the bound.
"""

import argparse
import dataclasses

import numpy as np
import torch

import ssr_torch as ssr
from ssr_torch.learn import confidence_sets, fit, simulate_transitions

THETA_STAR = np.array([0.05, -0.03])


def main(cells: int = 40, transitions: int = 400) -> dict:
    system = ssr.LinearParametricSystem(
        A=0.9 * np.eye(2), B=0.7 * np.eye(2), noise=ssr.GaussianNoise(0.5 * np.eye(2)),
        theta_set=ssr.ParameterSet.box([-0.5, -0.5], [0.5, 0.5]), theta0=[0.0, 0.0],
        input_lo=[-1.0, -1.0], input_hi=[1.0, 1.0])
    data, _ = simulate_transitions(system, THETA_STAR, transitions, [-10, -10], [10, 10], seed=0)
    estimate = fit(data, system)
    learned = confidence_sets(estimate, [0.05])[0]  # χ² ellipsoid, confidence 95 %
    plant = dataclasses.replace(system, theta_set=learned, theta0=learned.center)
    grid = ssr.Grid([-10.0, -10.0], [10.0, 10.0], (cells, cells))
    regions = ssr.make_regions({"p1": {"lo": [4, -4], "hi": [10, 0]},
                                "p2": {"lo": [4, 0], "hi": [10, 4]}}, 2)
    cert = ssr.synthesize(ssr.Problem(plant, grid, "!p2 U p1", regions), ssr.IMDP())[0]
    x0 = torch.tensor([[6.0, -6.0]], dtype=torch.float64)
    bound = float(cert.satisfaction.reshape(-1)[int(grid.locate(x0)[0])])
    loops = ssr.simulate(plant, cert.controller(), x0.repeat(2000, 1),
                         torch.as_tensor(THETA_STAR), horizon=40, seed=0)
    out = dict(theta_hat=estimate.theta_hat.tolist(), contains=bool(learned.contains(THETA_STAR)),
               mean=float(cert.satisfaction.mean()), at_x0=bound,
               simulated=float(loops.accepted.double().mean()))
    print(f"θ̂ = {np.round(estimate.theta_hat, 4).tolist()} from {transitions} transitions; "
          f"Θ̂ (95 %) holds θ* = {THETA_STAR.tolist()}: {out['contains']}")
    print(f"certified for every θ ∈ Θ̂: mean {out['mean']:.3f}, at x0 = (6, -6) {bound:.3f}; "
          f"simulated at θ*: {out['simulated']:.3f}")
    return out


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--cells", type=int, default=40, help="cells per axis")
    ap.add_argument("--transitions", type=int, default=400, help="recorded transitions")
    args = ap.parse_args()
    main(args.cells, args.transitions)
