"""An ARCH-COMP benchmark from its shipped configuration: the integrator chain n = 2 (ARCH-COMP
2020 stochastic category), reach-avoid with a terminal time, certified by the interval MDP, as
``ssr-synth system=integrator2`` runs it, here through the Python API.

    python examples/arch_benchmark.py [--cells 60]

``ssr.compose_config`` applies the same overrides as the command line; ``problem_from_config``
and ``certificate_from_config`` turn the composed config into the problem and the method of its
``certificate=…`` (imdp for this case study), and ``ssr.run`` would also write every result file.
The published value (SReachTools, open loop) is 0.9999 from x0 = 0.
"""

import argparse

import torch

import ssr_torch as ssr


def main(cells: int = 60) -> dict:
    cfg = ssr.compose_config(["system=integrator2", f"grid.cells=[{cells},{cells}]"])
    problem = ssr.problem_from_config(cfg)
    method = ssr.certificate_from_config(cfg)
    cert = ssr.synthesize(problem, method)[0]
    x0 = torch.zeros(1, 2, dtype=torch.float64)
    bound = float(cert.satisfaction.reshape(-1)[int(problem.grid.locate(x0)[0])])
    loops = ssr.simulate(cert.plant, cert.controller(), x0.repeat(2000, 1),
                         torch.as_tensor(cert.plant.theta0), horizon=6, seed=0)
    out = dict(method=cert.method, formula=problem.formula, at_x0=bound,
               simulated=float(loops.accepted.double().mean()))
    print(f"{problem.name}, {problem.formula!r}, {cells}² cells, {cert.method}: certified "
          f"{bound:.4f} at x0 = 0 (published: 0.9999); simulated {out['simulated']:.4f}")
    return out


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--cells", type=int, default=60, help="cells per axis")
    main(ap.parse_args().cells)
