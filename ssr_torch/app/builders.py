"""From a composed configuration to the library's objects: the system, Θ, the abstraction.

The command-line app, ``ssr-validate``, the experiments and notebooks all build through here
(DESIGN §8); nothing here writes files or parses the command line.
"""

from __future__ import annotations

import dataclasses
import importlib
import logging

import numpy as np
from omegaconf import OmegaConf

from ..errors import InputError
from ..grid import Grid
from ..models import get_model
from ..options import ImdpOptions, OpenLoopOptions, SolverOptions, SsrOptions
from ..problem import Problem
from ..spec import make_regions
from ..systems import (GaussianNoise, LinearParametricSystem, NonlinearParametricSystem,
                       ParameterSet, UniformNoise)

__all__ = ["system_from_config", "uncertainty_from_config", "problem_from_config",
           "reduction_from_config",
           "certificate_from_config", "abstraction_from_config", "imdp_from_config", "theta_set_from_config", "grid_from_config",
           "regions_from_config", "plain"]

log = logging.getLogger("ssr_torch")


def plain(node):
    """A config node as plain Python containers (other values unchanged)."""
    return OmegaConf.to_container(node, resolve=True) if OmegaConf.is_config(node) else node


def grid_from_config(cfg) -> Grid:
    """The state grid of ``grid.lo``, ``grid.hi``, ``grid.cells``."""
    return Grid(plain(cfg.grid.lo), plain(cfg.grid.hi), plain(cfg.grid.cells))


def regions_from_config(cfg, output_dim: int) -> dict:
    """The regions of ``spec.regions`` (name → :class:`~ssr_torch.spec.Box` or
    :class:`~ssr_torch.spec.Polytope`) in an output space of ``output_dim``."""
    return make_regions(plain(cfg.spec.regions) or {}, output_dim)


def theta_set_from_config(s, radius=None) -> ParameterSet:
    """Θ from the config: a radius around θ0 (``system.theta_radius`` or a sweep entry), the
    vertices, the halfspaces or the box, in this order of precedence."""
    radius = s.theta_radius if radius is None else radius
    if radius is not None:
        if s.theta0 is None:
            raise InputError("system.theta0", "is required with system.theta_radius")
        th0 = np.asarray(plain(s.theta0), dtype=float).reshape(-1)
        rad = np.broadcast_to(np.asarray(plain(radius), dtype=float), th0.shape)
        if np.any(rad < 0) or not np.all(np.isfinite(rad)):
            raise InputError("system.theta_radius", f"must be finite and ≥ 0, got {plain(radius)}")
        return ParameterSet.box(th0 - rad, th0 + rad)
    if s.theta_vertices is not None:
        return ParameterSet.from_vertices(plain(s.theta_vertices))
    if s.theta_H is not None:
        return ParameterSet.from_halfspaces(plain(s.theta_H), plain(s.theta_b))
    if s.theta_lo is not None and s.theta_hi is not None:
        return ParameterSet.box(plain(s.theta_lo), plain(s.theta_hi))
    raise InputError("system.theta_lo", "Θ is required: give theta_lo/theta_hi, "
                     "theta_vertices or theta_H/theta_b")


def system_from_config(cfg):
    """Build the model of ``system=...`` from its config node, validating every field.

    ``system.kind: linear`` gives a :class:`LinearParametricSystem` (A, B, E, C);
    ``system.kind: model`` a :class:`NonlinearParametricSystem` whose f is the registered model
    ``system.model``, after importing ``system.module`` if given.

    Args:
        cfg: a composed configuration (its ``system`` node is read).
    """
    s = cfg.system
    if s.kind not in ("linear", "model"):
        raise InputError("system.kind", f"must be linear (A, B, E, C) or model (a registered f, "
                         f"system.model), got {s.kind!r}")
    reduce = cfg.abstraction.reduce_to is not None
    if reduce and s.kind != "linear":
        raise InputError("abstraction.reduce_to", "reduced-order relations are for linear "
                         "plants (system.kind=linear)")
    openloop = cfg.certificate.method == "openloop"
    if s.noise_gain is not None:
        if not (reduce or openloop):
            raise InputError("system.noise_gain", "a noise gain (whose covariance may be "
                             "singular) is for abstraction.reduce_to or certificate=openloop; "
                             "otherwise give system.noise_cov")
        if s.kind != "linear":
            raise InputError("system.noise_gain", "a noise gain is for linear plants "
                             "(system.kind=linear)")
    uniform = s.noise_radius is not None
    if uniform:
        for key, why in (("noise_cov", "a uniform noise replaces the Gaussian one: also give "
                                       "system.noise_cov=null"),
                         ("noise_gain", "a uniform noise has no gain")):
            if s[key] is not None:
                raise InputError(f"system.{key}", why)
        if reduce:
            raise InputError("system.noise_radius", "reduced-order relations (DESIGN §13) "
                             "need Gaussian noise (system.noise_cov)")
        if s.theta_data is not None:
            raise InputError("system.noise_radius", "Θ learned from data (system.theta_data) "
                             "needs Gaussian noise (system.noise_cov)")
    required = ["theta0", "input_lo", "input_hi"] + ([] if s.noise_gain is not None or uniform
                                                     else ["noise_cov"])
    required = (["A", "B"] if s.kind == "linear" else ["model"]) + required
    for key in required:
        if s[key] is None:
            raise InputError(f"system.{key}", f"is required with system.kind={s.kind}")
    if s.kind == "model":
        for key in ("A", "B", "E"):
            if s[key] is not None:
                raise InputError(f"system.{key}", "is for system.kind=linear; a model's dynamics "
                                 "are its registered f")
    theta = theta_set_from_config(s)
    if reduce or s.noise_gain is not None:
        # the n-dimensional plant of a reduced-order run (DESIGN §13), or an open-loop one
        # whose noise enters through a gain (DESIGN §15)
        from ..reduction import FullOrderPlant, NoiseGain

        if s.noise_gain is None:
            noise = GaussianNoise(plain(s.noise_cov))
        else:  # w = G v, v ~ N(0, noise_cov) (N(0, I) without it): the factor G·chol
            noise = NoiseGain.of(plain(s.noise_gain),
                                 None if s.noise_cov is None else plain(s.noise_cov))
        return FullOrderPlant(A=plain(s.A), B=plain(s.B), E=plain(s.E), C=plain(s.C),
                              noise=noise, theta_set=theta, theta0=plain(s.theta0),
                              input_lo=plain(s.input_lo), input_hi=plain(s.input_hi),
                              name=s.name)
    noise = UniformNoise(plain(s.noise_radius)) if uniform else GaussianNoise(plain(s.noise_cov))
    if s.kind == "linear":
        return LinearParametricSystem(
            A=plain(s.A), B=plain(s.B), E=plain(s.E), C=plain(s.C), noise=noise,
            theta_set=theta, theta0=plain(s.theta0), input_lo=plain(s.input_lo),
            input_hi=plain(s.input_hi))
    if s.module:
        try:
            importlib.import_module(s.module)
        except ImportError as err:
            raise InputError("system.module", f"cannot import {s.module!r}: {err}") from None
    spec = get_model(s.model)
    return NonlinearParametricSystem(
        f=spec.fn, state_dim=spec.state_dim, input_dim=spec.input_dim, noise=noise,
        theta_set=theta, theta0=plain(s.theta0), input_lo=plain(s.input_lo),
        input_hi=plain(s.input_hi), C=plain(s.C), params=plain(s.params) or {}, name=spec.name)


def uncertainty_from_config(cfg):
    """(system, theta_sets, records): the system and every Θ a run certifies, the one source
    of Θ for every certificate (ssr, imdp, best) and for their Monte Carlo checks.

    * ``system.theta_data``: Θ̂ learned from the data, one per ``system.theta_confidence``
      (DESIGN §11); the system's Θ and θ0 are the first Θ̂ and its centre; records are their
      :func:`ssr_torch.learn.confidence_record` (for result.json);
    * ``sweep.theta_radii``: one box θ0 ± r per radius (records None);
    * otherwise the config's Θ: theta_sets and records None.

    Args:
        cfg: a composed configuration.
    """
    system = system_from_config(cfg)
    radii = plain(cfg.sweep.theta_radii)
    if cfg.abstraction.reduce_to is not None:
        # ε_r depends on Θ (its offsets enter the error dynamics): one Θ per run
        if radii:
            raise InputError("sweep.theta_radii", "is not available with abstraction.reduce_to "
                             "(the reduced-order relation's ε depends on Θ): run one job per "
                             "radius, ssr-synth -m system.theta_radius=…")
        if cfg.system.theta_data:
            raise InputError("system.theta_data", "is not available with "
                             "abstraction.reduce_to yet")
        return system, None, None  # grid.input_lo/hi are the reduced inputs' box
    theta_sets = None if not radii else [theta_set_from_config(cfg.system, r) for r in radii]
    records = None
    if cfg.system.theta_data:
        if radii:
            raise InputError("sweep.theta_radii", "a learned Θ (system.theta_data) batches over "
                             "system.theta_confidence instead")
        system, theta_sets, records = theta_from_data(cfg.system, system)
        for r in records:
            log.info("Θ̂ from %s (%d transitions): θ̂ = %s; the %g%% %s confidence set lies in "
                     "[%s, %s]", r["data"]["path"], r["data"]["transitions"],
                     _short(r["theta_hat"]), 100 * r["confidence"], r["radius_kind"],
                     _short(r["bounding_box"]["lo"]), _short(r["bounding_box"]["hi"]))
    return inputs_within(system, cfg.grid), theta_sets, records


def inputs_within(system, g):
    """``system`` with its input box narrowed to ``grid.input_lo`` … ``grid.input_hi`` (each
    None: the system's own bound): the box the finite inputs Ũ are spread over. A controller
    whose inputs lie in a sub-box of U is a controller of the system, so every certificate
    stays sound for the system's U; denser levels where the inputs are used can raise the
    bound (BAS, DESIGN §10).

    Raises:
        InputError: ``grid.input_lo``/``input_hi`` of the wrong length, not finite, or outside
            the system's input box, or lo above hi.
    """
    lo, hi = plain(g.input_lo), plain(g.input_hi)
    if lo is None and hi is None:
        return system
    m = len(system.input_lo)
    box = {}
    for key, val, own in (("input_lo", lo, system.input_lo), ("input_hi", hi, system.input_hi)):
        if val is None:
            box[key] = np.asarray(own, dtype=np.float64)
            continue
        what = f"must be a list of {m} finite number{'s' if m != 1 else ''} (the input's " \
               f"dimension), got {val!r}"
        items = val if isinstance(val, (list, tuple)) else [val]
        if any(isinstance(x, (bool, list, tuple, dict)) for x in items):
            raise InputError(f"grid.{key}", what)
        try:
            v = np.asarray(items, dtype=np.float64)
        except (TypeError, ValueError):
            raise InputError(f"grid.{key}", what) from None
        if v.shape != (m,) or not np.all(np.isfinite(v)):
            raise InputError(f"grid.{key}", what)
        box[key] = v
    ulo, uhi = np.asarray(system.input_lo, dtype=np.float64), np.asarray(system.input_hi,
                                                                         dtype=np.float64)
    for key in ("input_lo", "input_hi"):
        bad = (box[key] < ulo) | (box[key] > uhi)
        if bad.any():
            i = int(np.argmax(bad))
            raise InputError(f"grid.{key}", f"entry {i} ({box[key][i]:g}) lies outside the "
                             f"system's input box [{ulo[i]:g}, {uhi[i]:g}] (system.input_lo, "
                             "system.input_hi): the inputs must be ones the plant accepts")
    if (box["input_lo"] > box["input_hi"]).any():
        i = int(np.argmax(box["input_lo"] > box["input_hi"]))
        raise InputError("grid.input_lo", f"entry {i} exceeds grid.input_hi")
    return dataclasses.replace(system, **box)


def _short(values) -> str:
    return "[" + ", ".join(f"{float(v):.4g}" for v in values) + "]"


def problem_from_config(cfg) -> Problem:
    """The :class:`ssr_torch.Problem` of a composed config: the system and every Θ it certifies
    (:func:`uncertainty_from_config`), the grid, the specification and its regions, the inputs.

    Args:
        cfg: a composed configuration (:func:`ssr_torch.app.config.compose_config`).
    """
    system, theta_sets, records = uncertainty_from_config(cfg)
    grid = grid_from_config(cfg)
    reduction = None
    if cfg.abstraction.reduce_to is not None:
        reduction = reduction_from_config(cfg, system, grid)
        system = reduction.reduced
    regions = regions_from_config(cfg, system.output_dim)
    return Problem(system, grid, cfg.spec.formula, regions,
                   inputs_per_axis=plain(cfg.grid.inputs_per_axis), theta_sets=theta_sets,
                   provenance=records, name=cfg.system.name, reduction=reduction)


def reduction_from_config(cfg, plant, grid):
    """The :class:`ssr_torch.reduction.ReducedOrder` of ``abstraction.reduce_*`` for the
    n-dimensional ``plant`` and the reduced model's ``grid`` (DESIGN §13); ``grid.input_lo``
    and ``grid.input_hi`` (if given) are the reduced inputs' box Û."""
    from ..reduction import reduce_for

    a, g = cfg.abstraction, cfg.grid
    lo, hi = plain(g.input_lo), plain(g.input_hi)
    if (lo is None) != (hi is None):
        raise InputError("grid.input_lo", "with abstraction.reduce_to give both grid.input_lo "
                         "and grid.input_hi (the reduced inputs' box) or neither")
    box = None
    if lo is not None:
        m = plant.input_dim
        box = tuple(np.asarray(v if isinstance(v, (list, tuple)) else [v], dtype=np.float64)
                    for v in (lo, hi))
        if any(b.shape != (m,) or not np.all(np.isfinite(b)) for b in box):
            raise InputError("grid.input_lo", f"must be lists of {m} finite numbers")
    return reduce_for(plant, int(a.reduce_to), grid, SsrOptions(**plain(a)),
                      SolverOptions(**plain(cfg.solver)).snap_order, delta=float(a.reduce_delta),
                      weight=float(a.reduce_weight),
                      balance_weight=None if a.reduce_balance_weight is None
                      else float(a.reduce_balance_weight),
                      u_ref=plain(a.reduce_input_ref), input_box=box)


def imdp_options_from_config(cfg) -> ImdpOptions:
    """``certificate.backup``, ``.levels``, ``.mean_quantum`` and ``.axis_orders`` as
    :class:`ImdpOptions`."""
    c = cfg.certificate
    return ImdpOptions(backup=c.backup, levels=c.levels, mean_quantum=plain(c.mean_quantum),
                       axis_orders=c.axis_orders)


def certificate_from_config(cfg):
    """The method of ``certificate=ssr|imdp|best|recurrence|openloop`` with the config's
    options: :class:`ssr_torch.SSR`, :class:`ssr_torch.IMDP`, :class:`ssr_torch.Best`,
    :class:`ssr_torch.Recurrence` or :class:`ssr_torch.OpenLoop`.

    Args:
        cfg: a composed configuration (its ``certificate``, ``abstraction`` and ``solver``
            nodes are read).
    """
    from ..methods import IMDP, SSR, Best, OpenLoop, Recurrence

    method = cfg.certificate.method
    if method not in CERTIFICATES:
        raise InputError("certificate.method", f"must be one of {', '.join(CERTIFICATES)} "
                         f"(certificate=…), got {method!r}")
    if cfg.abstraction.reduce_to is not None and method != "ssr":
        raise InputError("certificate.method", "abstraction.reduce_to (a reduced-order "
                         "relation, DESIGN §13) is an SSR certificate: use certificate=ssr")
    solver = SolverOptions(**plain(cfg.solver))
    ssr = SSR(SsrOptions(**plain(cfg.abstraction)), solver)
    imdp = IMDP(imdp_options_from_config(cfg), solver)
    if method == "openloop":
        return OpenLoop(OpenLoopOptions(ascent_steps=cfg.certificate.ascent_steps), solver)
    return {"ssr": ssr, "imdp": imdp, "best": Best(ssr, imdp),
            "recurrence": Recurrence(solver)}[method]


#: the certificates of ``certificate=…`` (the files of conf/certificate/)
CERTIFICATES = ("ssr", "imdp", "best", "recurrence", "openloop")


def abstraction_from_config(cfg):
    """(system, abstraction, regions) of a composed config: everything before the iteration.

    Args:
        cfg: a composed configuration (:func:`ssr_torch.app.config.compose_config`).

    With ``sweep.theta_radii`` the abstraction carries one uncertainty set per radius (boxes
    around θ0), solved together by the batched value iteration.
    """
    from ..methods import SSR

    problem = problem_from_config(cfg)
    ssr = SSR(SsrOptions(**plain(cfg.abstraction)), SolverOptions(**plain(cfg.solver)))
    return problem.system, ssr.abstraction(problem), problem.regions


def imdp_from_config(cfg, system, grid, regions, solver, *, progress=None, callback=None,
                     solve: bool = True, backup=None, levels=None):
    """The interval-MDP synthesis (:class:`ssr_torch.imdp.ImdpSynthesis`) of a composed config
    for ``system``'s Θ: :meth:`ssr_torch.IMDP.solve_set` with ``certificate.*``,
    ``grid.inputs_per_axis`` and the ``solver`` options; ``progress`` None:
    ``solver.progress``; ``callback(sweep, residual)`` after each sweep. ``solve=False``: the
    abstraction only, with the ``backup`` and ``levels`` a saved certificate used."""
    import dataclasses

    from ..methods import IMDP

    SsrOptions(**plain(cfg.abstraction))  # checks every abstraction.* field
    if progress is not None:
        solver = dataclasses.replace(solver, progress=progress)
    problem = Problem(system, grid, cfg.spec.formula, regions,
                      inputs_per_axis=plain(cfg.grid.inputs_per_axis), name=cfg.system.name)
    imdp = IMDP(imdp_options_from_config(cfg), solver)
    return imdp.solve_set(problem, system, callback=callback, solve=solve, backup=backup,
                          levels=levels).synthesis


def theta_from_data(s, system):
    """Θ̂ from ``system.theta_data`` (DESIGN §11, :func:`ssr_torch.learn.learn_theta`): the
    system with Θ = Θ̂ of the first confidence and θ0 its centre, the Θ̂ per confidence (a
    batch), and their records for result.json. The config's own Θ and θ0 are replaced.

    Args:
        s: the ``system`` config node.
        system: the system built from it (its Θ is a placeholder here).
    """
    from ..learn import learn_theta

    levels = plain(s.theta_confidence)
    levels = [levels] if np.ndim(levels) == 0 else list(levels)
    for c in levels:
        if not 0 < float(c) < 1:
            raise InputError("system.theta_confidence", f"must lie strictly between 0 and 1, "
                             f"got {c}")
    return learn_theta(system, s.theta_data, [float(c) for c in levels], s.theta_radius_kind,
                       lam=float(s.theta_lambda), prior_center=plain(s.theta_prior_center),
                       prior_radius=s.theta_prior_radius, field="system.theta_data")


#: the per-Θ fields of a sweep listed in the top-level result.json
