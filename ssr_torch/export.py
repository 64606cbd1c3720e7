"""``ssr-export OUT [overrides]``: the grid model × DFA of a composed config for Storm and PRISM.

Writes ``OUT.drn`` (Storm's explicit format) and ``OUT.tra``/``OUT.lab`` (PRISM's explicit
files) of the product MDP of :mod:`ssr_torch.storm`: the nominal grid model with labels at the
cell centres (ε = 0) and δ = 0, the state of x0 (the first ``tracking.points``, else the grid's
centre) labelled ``init``. That is the model a model checker can solve
(``storm --explicit-drn OUT.drn --prop 'Pmax=? [F "goal"]'``); it is **not** the certificate,
whose ε and δ the header comment records.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

import numpy as np
import torch

from .builders import abstraction_from_config, plain
from .config import compose_config
from .errors import EXIT_INPUT, InputError
from .spec import ap_status, letter_masks, successor_masks
from .storm import kernel_triplets, product_model, write_drn, write_prism

__all__ = ["export", "main"]


def export(cfg, out: Path) -> dict:
    """Write ``out``.drn/.tra/.lab for a composed config; returns what was written.

    Args:
        cfg: a composed configuration (:func:`ssr_torch.config.compose_config`).
        out: the output prefix.
    Raises:
        InputError: a backend that cannot list its transitions (conv), or a cell centre on a
            region boundary (labels at ε = 0 must be exact).
    """
    system, ab, regions = abstraction_from_config(cfg)
    if ab.kernel.name not in ("exact", "dense"):
        raise InputError("solver.backend", f"the export lists every transition: use exact or "
                         f"dense, not {ab.kernel.name}")
    grid, dfa = ab.grid, ab.dfa
    status = ap_status(ab.system.output(grid.centres()), 0.0, regions, dfa.aps)
    succ = successor_masks(dfa, letter_masks(status))
    if not bool(torch.all(succ.sum(dim=1) == 1)):
        raise InputError("spec.regions", "a cell centre lies on a region boundary, so its label "
                         "is not exact at ε = 0: move the region or the grid by part of a cell")
    points = plain(cfg.tracking.points) or [((grid.lo + grid.hi) / 2).tolist()]
    x0 = np.asarray([points[0]], dtype=np.float64)
    z0 = x0 if ab.to_grid is None else x0 @ ab.to_grid.T
    cell = int(grid.locate(torch.as_tensor(z0))[0])
    if cell < 0:
        raise InputError("tracking.points", f"{points[0]} is outside the grid")
    model = product_model(kernel_triplets(ab.kernel), ab.kernel.n_inputs, ab.kernel.n_cells,
                          succ, dfa.accepting, dfa.sink, initial_cell=cell,
                          initial_q=dfa.initial)
    header = [f"formula: {cfg.spec.formula}; grid {list(grid.cells)} cells, "
              f"{ab.kernel.n_inputs} inputs, backend {ab.kernel.name}",
              "this model: delta = 0 and labels at the cell centres (eps = 0): the nominal grid "
              "model, NOT the certificate",
              f"the certificate of this abstraction: eps = {ab.eps:.17g}, "
              f"delta max = {float(ab.delta.max()):.17g}",
              f"init: the state of x0 = {points[0]} (cell {cell})"]
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.name}.partial")
    write_drn(tmp.with_suffix(".drn"), model, header)
    tra, lab = write_prism(tmp, model)
    written = {}
    for src in (tmp.with_suffix(".drn"), tra, lab):  # all files exist: move them into place
        dst = out.with_suffix(src.suffix)
        os.replace(src, dst)
        written[src.suffix[1:]] = str(dst)
    return dict(written, states=model.n_states, transitions=len(model.prob),
                initial=model.initial)


def main(argv=None) -> None:
    """Console entry point ``ssr-export OUT [overrides]``."""
    ap = argparse.ArgumentParser(prog="ssr-export", description=__doc__.split("\n\n")[0])
    ap.add_argument("out", type=Path, help="output prefix: OUT.drn, OUT.tra, OUT.lab")
    ap.add_argument("overrides", nargs="*", help="hydra overrides, as for ssr-synth")
    args = ap.parse_args(argv)
    try:
        info = export(compose_config(args.overrides), args.out)
    except InputError as err:
        print(f"ssr-export: error: {err}", file=sys.stderr)
        sys.exit(EXIT_INPUT)
    print(f"ssr-export: {info['states']} states, {info['transitions']} transitions → "
          f"{info['drn']}, {info['tra']}, {info['lab']}")


if __name__ == "__main__":
    main()
