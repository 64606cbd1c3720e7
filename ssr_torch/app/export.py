"""``ssr-export OUT [--max-size SIZE] [--parents] [overrides]``: a config's grid model × DFA for
Storm and PRISM.

Writes ``OUT.drn`` (Storm's explicit format) and ``OUT.tra``/``OUT.lab`` (PRISM's explicit
files) of the product MDP of :mod:`ssr_torch.storm`: the nominal grid model (the kernel of
``solver.backend``, exact or dense, over the inputs of ``grid.inputs_per_axis``) with labels at
the cell centres (ε = 0) and δ = 0, the state of x0 (the first ``tracking.points``, else the
grid's centre) labelled ``init``. That is the model a model checker can solve
(``storm --explicit-drn OUT.drn --prop 'Pmax=? [F "goal"]'``); it is **not** the certificate:
stages 1 and 2 (δ1, ε2, δ2) are not computed, so ``abstraction.eps2`` is not needed (a
nonlinear config with ``eps2: null`` or an ε2 below the grid's rounding error exports).

Before anything is written the files' size is bounded from the kernel's rows
(:func:`ssr_torch.storm.estimate_export_size`) and printed; above ``--max-size`` (default
1GiB) the export is refused. The files are written to temporary files in OUT's folder and
renamed into place once all three are complete; a missing folder is refused unless
``--parents`` is given. Bad input: one line on stderr, exit status 2, nothing written.
"""

from __future__ import annotations

import argparse
import math
import os
import secrets
import shutil
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Dict, Mapping, Optional

import numpy as np
import torch

from .builders import grid_from_config, plain, regions_from_config, uncertainty_from_config
from .config import compose_config
from ..coordinates import grid_coordinates
from ..errors import EXIT_INPUT, EXIT_INTERRUPTED, InputError
from ..grid import Grid, input_levels
from ..kernels import Kernel, make_kernel, options_of
from ..options import SsrOptions, SolverOptions, parse_bytes
from ..pipeline import nominal_means
from ..spec import MAY, DFA, Box, ap_status, letter_masks, spec_dfa, successor_masks
from ..storm import (ExportSize, estimate_export_size, kernel_row_counts, kernel_triplets,
                    product_model, write_drn, write_prism_files)

__all__ = ["export", "main", "NominalModel", "nominal_model", "output_paths",
           "DEFAULT_MAX_SIZE"]

#: ``--max-size`` when none is given: the most bytes the three files may take together
DEFAULT_MAX_SIZE = "1GiB"
#: the backends whose transitions can be listed (:func:`ssr_torch.storm.kernel_triplets`)
LISTABLE_BACKENDS = ("exact", "dense")
_EXTENSIONS = (".drn", ".tra", ".lab")


@dataclass
class NominalModel:
    """The nominal grid model of a config, without the certificate's stages 1 and 2.

    Attributes:
        system: the model (in z = L⁻¹x when Σ is full, as ``to_grid`` says).
        grid: its grid (whitened likewise); user_grid: the grid of ``grid.*`` as given.
        inputs: [U, m] the finite input set (a feedback interface's reserve taken off).
        kernel: the exact or dense kernel of f0(x̃, ũ) (θ = θ0, the nominal model).
        dfa: the specification automaton; regions: name → region.
        to_grid: [n, n] T with z = T x for a full Σ, else None.
        reduction: the reduced-order relation whose reduced model this is (DESIGN §13), or
            None; ``tracking.points`` are then plant states, mapped to reduced states.
    """

    system: object
    grid: Grid
    user_grid: Grid
    inputs: np.ndarray
    kernel: Kernel
    dfa: DFA
    regions: Mapping
    to_grid: Optional[np.ndarray]
    reduction: Optional[object] = None


def nominal_model(cfg) -> NominalModel:
    """The grid model M̃ of a composed config as :func:`ssr_torch.build_abstraction` builds it
    (same system, Θ̂-centred θ0 of ``system.theta_data``, whitening, inputs and kernel), but
    without δ1, ε2, δ2: nothing here reads ``abstraction.eps2``. With
    ``abstraction.reduce_to`` it is the reduced model's grid model (without ε_r, δ_r either).

    Raises:
        InputError: a backend other than exact or dense (checked first, before any work), or
            any invalid field of the system, grid, spec or solver.
    """
    solver = SolverOptions(**plain(cfg.solver))
    if solver.backend not in LISTABLE_BACKENDS:
        raise InputError("solver.backend", f"the export lists every transition, which the "
                         f"{solver.backend} backend does not hold: add solver.backend=exact (the "
                         "grid model without conv's snapping of the means, rows windowed at "
                         "solver.window_mass) or solver.backend=dense")
    options = SsrOptions(**plain(cfg.abstraction))  # the interface's input reserve
    reduction = None
    if cfg.abstraction.reduce_to is not None:  # the reduced model's grid model (DESIGN §13)
        from .builders import problem_from_config

        reduction = problem_from_config(cfg).reduction
        system = reduction.reduced
    else:
        system = uncertainty_from_config(cfg)[0]
    user_grid = grid = grid_from_config(cfg)
    if grid.dim != system.state_dim:
        raise InputError("grid.cells", f"has {grid.dim} axes but the state has dimension "
                         f"{system.state_dim}")
    system, grid, to_grid = grid_coordinates(system, grid)  # as build_abstraction
    regions = regions_from_config(cfg, system.output_dim)
    dfa = spec_dfa(cfg.spec.formula, regions)
    lo, hi = np.asarray(system.input_lo), np.asarray(system.input_hi)
    budget = options.budget((hi - lo) / 2.0)
    reserved = 0 if budget is None else budget
    inputs = input_levels(lo + reserved, hi - reserved, plain(cfg.grid.inputs_per_axis))
    dev = torch.device(solver.device)
    centres = grid.centres(dtype=torch.float64, device=dev)
    means = nominal_means(system, grid, centres,
                          torch.as_tensor(inputs, dtype=torch.float64, device=dev))
    knobs = {k: v for k, v in dict(window_mass=solver.window_mass).items()
             if k in options_of(solver.backend)}
    kernel = make_kernel(solver.backend, grid, means, system.noise,
                         dtype=solver.torch_dtype, device=dev, **knobs)
    return NominalModel(system, grid, user_grid, inputs, kernel, dfa, regions, to_grid,
                        reduction)


def _fmt(values) -> str:
    """A vector as ``[4.5, -3.5]`` (10 significant digits)."""
    return "[" + ", ".join(f"{float(v):.10g}" for v in np.atleast_1d(values)) + "]"


def _boundary_error(nm: NominalModel, status: torch.Tensor, bad: torch.Tensor,
                    y: torch.Tensor) -> InputError:
    """The refusal of cells whose centre lies on a region boundary: the first such cell, its
    centre (in the user's x and, where it differs, the output y), the region, the axis (box)
    or face (polytope) and its bound, and how far to shift."""
    n = int(bad[0])
    z = nm.grid.centres(dtype=torch.float64)[n].numpy()
    x = z if nm.to_grid is None else np.linalg.solve(nm.to_grid, z)
    yn = y[n].detach().cpu().double().numpy()
    where = f"the centre x = {_fmt(x)} of cell {n}"
    if x.shape != yn.shape or not np.allclose(x, yn, rtol=1e-12, atol=1e-12):
        where += f" (output y = {_fmt(yn)})"
    others = f" ({len(bad)} cells in all)" if len(bad) > 1 else ""
    may = [k for k in range(status.shape[0]) if int(status[k, n]) == MAY]
    if not may:  # cannot happen: without a MAY status the successors are deterministic
        return InputError("spec.regions", f"{where} has no exact label at ε = 0{others}")
    name = nm.dfa.aps[may[0]]
    region = nm.regions[name]
    identity = (nm.to_grid is None and yn.shape == x.shape
                and np.array_equal(np.asarray(nm.system.C, dtype=np.float64),
                                   np.eye(len(x))))
    if isinstance(region, Box):
        lo, hi = np.asarray(region.lo), np.asarray(region.hi)
        gap_lo, gap_hi = np.abs(yn - lo), np.abs(yn - hi)
        d = int(np.argmin(np.minimum(gap_lo, gap_hi)))
        side, bound = ("lo", lo[d]) if gap_lo[d] <= gap_hi[d] else ("hi", hi[d])
        what = (f"lies on the boundary of region {name}: on axis {d}, at "
                f"{name}.{side}[{d}] = {bound:.10g}")
        if identity:
            half = float(nm.user_grid.width[d]) / 2
            shift = (f"shift the grid (grid.lo[{d}] and grid.hi[{d}]) or the region "
                     f"({name}.{side}[{d}]) by a fraction of a cell, e.g. half a cell: "
                     f"{half:.6g} on axis {d}")
        else:
            shift = (f"shift the grid (grid.lo, grid.hi) or the region ({name}.{side}[{d}]) "
                     "by a fraction of a cell")
    else:  # a polytope {y : H y ≤ b}: the face nearest the centre
        H, b = (t.numpy() for t in region.matrices(torch.as_tensor(yn)))
        gap = np.abs(H @ yn - b) / np.maximum(np.linalg.norm(H, axis=1), 1e-300)
        i = int(np.argmin(gap))
        what = (f"lies on the boundary of region {name}: on its face {i}, H[{i}]·y = "
                f"b[{i}] = {float(b[i]):.10g}")
        shift = f"shift the grid (grid.lo, grid.hi) or the region's b[{i}] by a fraction of a cell"
    return InputError(f"spec.regions.{name}", f"{where} {what}, so its label is not exact at "
                      f"ε = 0, as the export needs{others}; {shift}")


def exact_successors(nm: NominalModel) -> torch.Tensor:
    """τ(q, L(c_n)) at ε = 0: [Q, Q, N] bool with one successor per (q, n).

    Raises:
        InputError: a cell centre on a region boundary (its label is not exact), naming the
            region, the axis and bound, the centre, and the shift that helps.
    """
    y = nm.system.output(nm.grid.centres(dtype=torch.float64))
    status = ap_status(y, 0.0, nm.regions, nm.dfa.aps)
    succ = successor_masks(nm.dfa, letter_masks(status))
    bad = torch.nonzero((succ.sum(dim=1) != 1).any(dim=0)).flatten()
    if bad.numel():
        raise _boundary_error(nm, status, bad, y)
    return succ


def output_paths(out) -> Dict[str, Path]:
    """``{"drn": OUT.drn, "tra": OUT.tra, "lab": OUT.lab}`` of the prefix OUT; a prefix that
    already ends in .drn, .tra or .lab loses that ending (``m.drn`` → m.drn, m.tra, m.lab),
    any other dot stays (``run.v2`` → run.v2.drn).

    Raises:
        InputError: OUT is empty or an existing folder.
    """
    out = Path(out)
    name = out.name[: -len(out.suffix)] if out.suffix in _EXTENSIONS else out.name
    if not name or name in (".", ".."):
        raise InputError("OUT", f"{str(out)!r} names no file prefix; give one such as "
                         "results/model (writes results/model.drn, .tra, .lab)")
    if out.is_dir():
        raise InputError("OUT", f"{out} is a folder; give a file prefix inside it, such as "
                         f"{out / 'model'}")
    return {ext[1:]: out.with_name(name + ext) for ext in _EXTENSIONS}


def _check_folder(folder: Path, parents: bool) -> Path:
    """The existing ancestor of ``folder`` that will hold it; refuses a missing folder
    (unless ``parents``), a file in the way and a folder without write access."""
    folder = folder if str(folder) else Path(".")
    existing = folder
    while not existing.exists():
        existing = existing.parent
    if not existing.is_dir():
        raise InputError("OUT", f"{existing} is a file, not a folder")
    if existing != folder and not parents:
        missing = folder
        while missing.parent != existing:
            missing = missing.parent
        first = f" ({missing} is the first missing one)" if missing != folder else ""
        raise InputError("OUT", f"the folder {folder} does not exist{first}: create it, or "
                         "pass --parents to have ssr-export create it")
    if not os.access(existing, os.W_OK | os.X_OK):
        raise InputError("OUT", f"no permission to write in {existing}")
    return existing


def _new_temporary(dst: Path) -> Path:
    """A new empty file ``.NAME.<random>.partial`` beside ``dst`` (mode 0666 less the umask,
    as the file it will replace would get; ``mkstemp``'s 0600 would stay after the rename)."""
    for _ in range(100):
        path = dst.with_name(f".{dst.name}.{secrets.token_hex(4)}.partial")
        try:
            os.close(os.open(path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o666))
            return path
        except FileExistsError:
            continue
    raise FileExistsError(f"no free temporary name beside {dst}")


def _max_bytes(max_size) -> Optional[int]:
    """``--max-size`` in bytes (a size such as 500MB or 2GiB, or a number of bytes); None or
    ``none``: no limit."""
    if max_size is None or (isinstance(max_size, str) and max_size.strip().lower() == "none"):
        return None
    try:
        return int(parse_bytes(max_size))
    except InputError as err:  # parse_bytes names solver.memory_budget
        raise InputError("--max-size", err.reason) from None


def _human(n: float) -> str:
    """Bytes with a binary unit: 812 B, 3.4 KiB, 12.3 MiB, 1.84 GiB."""
    for unit, size in (("TiB", 2**40), ("GiB", 2**30), ("MiB", 2**20), ("KiB", 2**10)):
        if n >= size:
            return f"{n / size:.3g} {unit}"
    return f"{int(n)} B"


def _raise_size(size: ExportSize, limit: int, limit_text: str, n_inputs: int,
                backend: str) -> None:
    """Refuse an export whose bound exceeds ``--max-size`` (``limit`` bytes, as the user wrote
    it: ``limit_text``), with the option that raises the limit and the knobs that shrink the
    files."""
    unit, scale = ("GiB", 2**30) if size.total >= 2**30 else ("MiB", 2**20)
    window = ("a larger solver.window_mass (narrower windows)" if backend == "exact" else
              "solver.backend=exact (windowed rows: dense lists every positive entry)")
    raise InputError("--max-size", f"the export would write up to {_human(size.total)} "
                     f"({size.states} states × {n_inputs} inputs, at most "
                     f"{size.transitions:,} transitions), above the limit of "
                     f"{limit_text}: raise it (--max-size "
                     f"{math.ceil(size.total / scale)}{unit}) or shrink the export with a "
                     f"coarser grid (grid.cells), fewer inputs (grid.inputs_per_axis), {window} "
                     "or a formula with fewer automaton states")


def _header(cfg, nm: NominalModel, x0, cell: int) -> list:
    """The DRN header comments: what the model is (and is not), and where ``init`` is."""
    k = nm.kernel
    window = (f", window_mass {cfg.solver.window_mass:g}"
              if k.name == "exact" else "")
    return [f"formula: {cfg.spec.formula}; grid {list(nm.grid.cells)} cells, "
            f"{k.n_inputs} inputs, backend {k.name}{window}, dtype {cfg.solver.dtype}",
            "this model: delta = 0 and labels at the cell centres (eps = 0): the nominal grid "
            "model, NOT the certificate (ssr-synth's result.json records its eps and delta)",
            f"init: the state of x0 = {list(x0)} (cell {cell})"]


def export(cfg, out, *, max_size=DEFAULT_MAX_SIZE, parents: bool = False,
           say: Optional[Callable[[str], None]] = None) -> dict:
    """Write ``out``.drn/.tra/.lab for a composed config; returns what was written.

    Every check runs before anything is written; the files go to temporary files in the
    target folder and are renamed into place once all three are complete (an error or an
    interrupt removes them).

    Args:
        cfg: a composed configuration (:func:`ssr_torch.app.config.compose_config`).
        out: the output prefix (:func:`output_paths`).
        max_size: the most bytes the three files may take together (``500MB``, ``2GiB``, a
            number; None or ``none``: no limit); the bound of
            :func:`ssr_torch.storm.estimate_export_size` is compared.
        parents: create the missing folders of ``out`` (else they are refused).
        say: called with the size bound before the files are written (None: silent).
    Returns:
        the paths written (``drn``, ``tra``, ``lab``), ``states``, ``transitions``,
        ``initial`` (the ``init`` state), ``estimate`` (the bound, bytes of all three files),
        ``bytes`` (the files' actual bytes) and ``estimate_files`` (the bound per file).
    Raises:
        InputError: a backend that cannot list its transitions (conv), a cell centre on a
            region boundary (labels at ε = 0 must be exact), x0 outside the grid, a missing
            folder without ``parents``, a bound above ``max_size`` or less free disk space
            than the bound, a failed write.
    """
    paths = output_paths(out)
    limit = _max_bytes(max_size)
    folder = paths["drn"].parent
    existing = _check_folder(folder, parents)
    nm = nominal_model(cfg)
    succ = exact_successors(nm)
    grid, dfa, k = nm.grid, nm.dfa, nm.kernel
    points = plain(cfg.tracking.points) or [((nm.user_grid.lo + nm.user_grid.hi) / 2).tolist()]
    x0 = np.asarray(points[0], dtype=np.float64).reshape(-1)
    if nm.reduction is not None and cfg.tracking.points:  # a plant state: its reduced state
        x0 = nm.reduction.related_point(x0)
    if x0.shape[0] != grid.dim:
        raise InputError("tracking.points", f"{points[0]} has {x0.shape[0]} entries but the "
                         f"state has {grid.dim}")
    z0 = x0 if nm.to_grid is None else nm.to_grid @ x0
    cell = int(grid.locate(torch.as_tensor(z0[None]))[0])
    if cell < 0:
        raise InputError("tracking.points", f"{points[0]} is outside the grid")
    header = _header(cfg, nm, x0.tolist(), cell)
    size = estimate_export_size(kernel_row_counts(k), k.n_inputs, k.n_cells, succ,
                                dfa.accepting, dfa.sink, initial_cell=cell,
                                initial_q=dfa.initial, header=header)
    if say is not None:
        say(f"at most {_human(size.total)} to write (drn {_human(size.drn)}, tra "
            f"{_human(size.tra)}): {size.states} states, {size.choices} choices, at most "
            f"{size.transitions:,} transitions (a bound from the kernel's rows)")
    if limit is not None and size.total > limit:
        shown = _human(limit) if not isinstance(max_size, str) else (
            f"{max_size.strip()} ({_human(limit)})"
            if _human(limit).replace(" ", "") != max_size.strip()
            else max_size.strip())
        _raise_size(size, limit, shown, k.n_inputs, k.name)
    free = shutil.disk_usage(existing).free
    if size.total > free:
        raise InputError("OUT", f"the export would write up to {_human(size.total)} but "
                         f"{existing} has {_human(free)} free")
    model = product_model(kernel_triplets(k), k.n_inputs, k.n_cells, succ, dfa.accepting,
                          dfa.sink, initial_cell=cell, initial_q=dfa.initial)
    if existing != folder:
        try:
            folder.mkdir(parents=True, exist_ok=True)
        except OSError as err:
            raise InputError("OUT", f"cannot create the folder {folder}: "
                             f"{err.strerror or err}") from None
    tmp: Dict[str, Path] = {}
    try:
        for ext, dst in paths.items():
            tmp[ext] = _new_temporary(dst)
        write_drn(tmp["drn"], model, header)
        write_prism_files(tmp["tra"], tmp["lab"], model)
        written = sum(p.stat().st_size for p in tmp.values())
        for ext, src in tmp.items():  # all files complete: move them into place
            os.replace(src, paths[ext])
    except OSError as err:
        raise InputError("OUT", f"cannot write {err.filename or folder}: "
                         f"{err.strerror or err}") from None
    finally:
        for src in tmp.values():
            if src.exists():
                src.unlink()
    return dict({ext: str(p) for ext, p in paths.items()}, states=model.n_states,
                transitions=len(model.prob), initial=model.initial, estimate=size.total,
                bytes=written, estimate_files=dict(drn=size.drn, tra=size.tra, lab=size.lab))


def main(argv=None) -> None:
    """Console entry point ``ssr-export OUT [--max-size SIZE] [--parents] [overrides]``."""
    ap = argparse.ArgumentParser(prog="ssr-export", description=__doc__.split("\n\n")[0])
    ap.add_argument("out", type=Path, help="output prefix: OUT.drn, OUT.tra, OUT.lab")
    ap.add_argument("overrides", nargs="*", help="hydra overrides, as for ssr-synth")
    ap.add_argument("--max-size", default=DEFAULT_MAX_SIZE, metavar="SIZE",
                    help="refuse an export whose three files could exceed SIZE together, "
                         f"e.g. 500MB or 2GiB, or none (default {DEFAULT_MAX_SIZE})")
    ap.add_argument("--parents", action="store_true",
                    help="create OUT's missing folders (default: refuse them)")
    args = ap.parse_intermixed_args(argv)
    from hydra.errors import HydraException

    try:
        cfg = compose_config(args.overrides)
        info = export(cfg, args.out, max_size=args.max_size, parents=args.parents,
                      say=lambda line: print(f"ssr-export: {line}", flush=True))
    except HydraException as err:  # a malformed override or value hydra cannot merge
        cause = f": {err.__cause__}" if err.__cause__ else ""
        line = " ".join(f"{str(err).strip()}{cause}".split())
        print(f"ssr-export: error: overrides: {line}", file=sys.stderr)
        sys.exit(EXIT_INPUT)
    except InputError as err:
        print(f"ssr-export: error: {' '.join(str(err).split())}", file=sys.stderr)
        sys.exit(EXIT_INPUT)
    except KeyboardInterrupt:  # the temporary files are gone already (export's finally)
        print("ssr-export: interrupted; nothing written", file=sys.stderr)
        sys.exit(EXIT_INTERRUPTED)
    print(f"ssr-export: {info['states']} states, {info['transitions']} transitions, "
          f"{_human(info['bytes'])} → {info['drn']}, {info['tra']}, {info['lab']}")


if __name__ == "__main__":
    main()
