"""Three certificates of the same problem, side by side: the paper's sub-simulation relations
(SSR), the interval MDP (IMDP) and the best of both, each checked against closed loops.

    python examples/compare_certificates.py [--cells 40]

The linear case study of the paper (Sec. V-A): x⁺ = 0.9 x + 0.7 u + θ + w, θ ∈ [−0.09, 0.09]²,
"reach p1 while avoiding p2" (``!p2 U p1``). Each certificate is a lower bound, for every
θ ∈ Θ, on the probability that its controller's closed loop satisfies the specification from
the initial cell; the simulation at a vertex of Θ must not fall below it (up to sampling).
"""

import argparse

import numpy as np
import torch

import ssr_torch as ssr


def main(cells: int = 40) -> dict:
    system = ssr.LinearParametricSystem(
        A=0.9 * np.eye(2), B=0.7 * np.eye(2), noise=ssr.GaussianNoise(0.5 * np.eye(2)),
        theta_set=ssr.ParameterSet.box([-0.09, -0.09], [0.09, 0.09]), theta0=[0.0, 0.0],
        input_lo=[-1.0, -1.0], input_hi=[1.0, 1.0])
    grid = ssr.Grid([-10.0, -10.0], [10.0, 10.0], (cells, cells))
    regions = ssr.make_regions({"p1": {"lo": [4, -4], "hi": [10, 0]},
                                "p2": {"lo": [4, 0], "hi": [10, 4]}}, 2)
    problem = ssr.Problem(system, grid, "!p2 U p1", regions, inputs_per_axis=3)
    # SSR pays ε (labels shrunk) and δ per step: ε2 = 1 allows δ2 > 0 on a coarse grid
    methods = {"ssr": ssr.SSR(ssr.SsrOptions(eps2=1.0)),
               "imdp": ssr.IMDP(ssr.ImdpOptions(backup="product")),
               "best": ssr.Best(ssr.SSR(ssr.SsrOptions(eps2=1.0)),
                                ssr.IMDP(ssr.ImdpOptions(backup="product")))}
    x0 = torch.tensor([[6.0, -6.0]], dtype=torch.float64)
    cell = int(grid.locate(x0)[0])
    theta = torch.tensor([0.09, -0.09], dtype=torch.float64)  # a vertex of Θ
    out = {}
    for name, method in methods.items():
        cert = ssr.synthesize(problem, method)[0]
        controller = cert.controller()
        loops = ssr.simulate(system, controller, x0.repeat(2000, 1), theta, horizon=40, seed=0)
        bound = float(cert.satisfaction.reshape(-1)[cell])
        out[name] = dict(mean=float(cert.satisfaction.mean()), at_x0=bound,
                         simulated=float(loops.accepted.double().mean()))
        print(f"{name:5s} certified mean {out[name]['mean']:.3f}, at x0 = (6, -6): "
              f"{bound:.3f}; simulated at θ = (0.09, -0.09): {out[name]['simulated']:.3f}")
    return out


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--cells", type=int, default=40, help="cells per axis")
    main(ap.parse_args().cells)
