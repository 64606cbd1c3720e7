"""Structured configuration of the ``ssr-synth`` hydra app (schema for ``conf/``).

Each group of ``conf/`` (system, spec, grid, abstraction, solver, tracking) is typed by one
dataclass here; hydra checks overrides against it before the run starts.
"""

from __future__ import annotations

import dataclasses
import difflib
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, List, Optional, Sequence

from hydra.core.config_store import ConfigStore

from .errors import InputError
from .options import AbstractionOptions, SolverOptions

__all__ = ["CONF_DIR", "compose_config", "check_overrides", "SystemConfig", "SpecConfig", "GridConfig", "AbstractionConfig", "SolverConfig",
           "TrackingConfig", "ValidateConfig", "SweepConfig", "Config", "register_configs"]



def _conf_dir() -> str:
    """``conf/``: inside the package in a wheel (``ssr_torch/conf``), beside it in a checkout."""
    here = Path(__file__).resolve().parent
    for cand in (here / "conf", here.parent / "conf"):
        if (cand / "config.yaml").is_file():
            return str(cand)
    raise RuntimeError(f"ssr_torch's configs (conf/config.yaml) are missing next to {here}: "
                       "reinstall the package")


#: the directory of the app's hydra configs
CONF_DIR = _conf_dir()


@dataclass
class SystemConfig:
    """``system.kind=linear``: x⁺ = A x + B u + E θ + w, y = C x; ``system.kind=model``: the
    registered model ``system.model``, x⁺ = f(x, u; θ) + w, y = C x."""

    kind: str = "linear"  # linear: A, B, E, C | model: a registered f (system.model)
    name: str = "linear"  # a label for results and summaries
    A: Any = None
    B: Any = None
    E: Any = None  # default: identity
    C: Any = None  # default: identity
    noise_cov: Any = None
    theta_lo: Any = None  # Θ as a box [theta_lo, theta_hi] ...
    theta_hi: Any = None
    theta_vertices: Any = None  # ... or as the convex hull of vertices ...
    theta_H: Any = None  # ... or as {θ : theta_H θ ≤ theta_b}
    theta_b: Any = None
    theta0: Any = None
    theta_radius: Any = None  # Θ = θ0 ± radius (a scalar or per axis); overrides the others
    theta_data: Optional[str] = None  # Θ̂ learned from this transitions file (CSV/NPZ); overrides
    theta_confidence: Any = 0.95  # with theta_data: 1 − α, or a list (a batch of Θ̂)
    theta_radius_kind: str = "auto"  # with theta_data: auto | chi2 | martingale
    theta_lambda: float = 1.0  # martingale radius: the regulariser λ
    theta_prior_center: Any = None  # martingale radius: θ_p (null: zeros)
    theta_prior_radius: Optional[float] = None  # martingale radius: S ≥ ‖θ* − θ_p‖ (required)
    input_lo: Any = None
    input_hi: Any = None
    model: Optional[str] = None  # kind=model: the registered model's name
    module: Optional[str] = None  # nonlinear: module to import first (registers user models)
    params: Any = None  # nonlinear: keyword arguments of f (a mapping)


@dataclass
class SpecConfig:
    formula: str = "!p2 U p1"
    regions: Any = None


@dataclass
class GridConfig:
    lo: Any = None
    hi: Any = None
    cells: Any = None
    inputs_per_axis: Any = 3


def _schema_of(options_cls, name: str):
    """A hydra schema with the fields, types and defaults of a library options class (the one
    source of those defaults; the class validates, the schema only types the config)."""
    hints = typing.get_type_hints(options_cls)
    return dataclasses.make_dataclass(name, [(f.name, hints[f.name], field(default=f.default))
                                             for f in dataclasses.fields(options_cls)])


#: ``abstraction.*`` (:class:`ssr_torch.options.AbstractionOptions`)
AbstractionConfig = _schema_of(AbstractionOptions, "AbstractionConfig")
#: ``solver.*`` (:class:`ssr_torch.options.SolverOptions`)
SolverConfig = _schema_of(SolverOptions, "SolverConfig")


@dataclass
class TrackingConfig:
    """``tracking.*``: what a run records beside result.json (no yaml: these are the defaults).

    enabled: write the rerun recording and the PNG figure; rrd, figure: their file names in the
    run directory; spawn: also open a live rerun viewer (needs a display); points: initial
    states whose certified bound result.json reports, e.g. ``[[-1, 1]]``; slice: for n > 2 the
    2-D slice drawn, ``{axes: [i, j], at: [values of the other axes]}`` (null: the central one).
    """

    enabled: bool = True
    rrd: str = "run.rrd"
    figure: str = "satisfaction.png"
    spawn: bool = False
    points: Any = None
    slice: Any = None


@dataclass
class ValidateConfig:
    """Monte Carlo check of the certificate (DESIGN §7)."""

    enabled: bool = False
    horizon: int = 30  # H: the check compares P(accept within H steps) with the H-step bound
    random_thetas: int = 4  # interior θ in addition to the vertices of Θ
    thetas: Any = None  # extra θ to test (outside Θ only with allow_outside)
    allow_outside: bool = False
    cells: int = 20  # initial cells (with positive bound) per θ
    trajectories: int = 500  # closed loops per cell and θ
    alpha: float = 0.01  # overall confidence 1 − α (Bonferroni over all checks)
    seed: int = 0
    plot_trajectories: int = 20


@dataclass
class SweepConfig:
    """Uncertainty sets solved together by the batched value iteration, in one run."""

    theta_radii: Any = None  # boxes θ0 ± r sharing one abstraction


@dataclass
class Config:
    system: SystemConfig = field(default_factory=SystemConfig)
    spec: SpecConfig = field(default_factory=SpecConfig)
    grid: GridConfig = field(default_factory=GridConfig)
    abstraction: AbstractionConfig = field(default_factory=AbstractionConfig)
    solver: SolverConfig = field(default_factory=SolverConfig)
    tracking: TrackingConfig = field(default_factory=TrackingConfig)
    validate: ValidateConfig = field(default_factory=ValidateConfig)
    sweep: SweepConfig = field(default_factory=SweepConfig)


def register_configs() -> None:
    """Register the schema as ``base_config`` (first entry of ``conf/config.yaml``'s defaults)."""
    ConfigStore.instance().store(name="base_config", node=Config)


#: fields whose value is a mapping the user owns: sub-keys are free, and assigning the field
#: (``spec.regions={goal: …}``) replaces it instead of merging into the case study's
_FREE_MAPPINGS = ("spec.regions", "system.params")
#: command-line flags of hydra that take a value (the value is not an override)
_FLAGS_WITH_VALUE = {"-cn", "--config-name", "-cp", "--config-path", "-cd", "--config-dir",
                     "--experimental-rerun", "-c", "--cfg", "-p", "--package", "--info"}


def _schema_keys(cls=None, prefix: str = "") -> List[str]:
    """Every dotted key of the schema (``grid.cells``, ``solver.tol``, …)."""
    cls = cls or Config
    out = []
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        key = prefix + f.name
        out.append(key)
        if dataclasses.is_dataclass(hints[f.name]):
            out += _schema_keys(hints[f.name], key + ".")
    return out


def _check_key(key: str, known: Sequence[str]) -> None:
    if key in known or any(key.startswith(m + ".") for m in _FREE_MAPPINGS):
        return
    parent = key.rpartition(".")[0]
    if parent and parent not in known:  # report the first unknown component
        _check_key(parent, known)
    siblings = {k.rpartition(".")[2]: k for k in known if k.rpartition(".")[0] == parent}
    near = difflib.get_close_matches(key.rpartition(".")[2], list(siblings), n=1, cutoff=0.6)
    hint = f"; did you mean {siblings[near[0]]}?" if near else ""
    raise InputError(key, f"unknown configuration key{hint} (README: Configuration)")


def _groups() -> dict:
    """The config groups of ``conf/`` (not hydra's): name → the options (file names)."""
    root = Path(CONF_DIR)
    return {d.name: sorted(p.stem for p in d.glob("*.yaml")) for d in root.iterdir()
            if d.is_dir() and d.name != "hydra"}


def _check_group(key: str, value: str) -> None:
    """``key=value`` without a dot: ``key`` must be a config group and each value (a sweep's
    comma list) one of its options; hydra's sweep functions (choice(…), glob(…)) pass."""
    groups = _groups()
    if key not in groups:
        near = difflib.get_close_matches(key, list(groups), n=1, cutoff=0.6)
        hint = f"; did you mean {near[0]}=…?" if near else ""
        raise InputError(key, f"unknown configuration group or key{hint} (groups: "
                         f"{', '.join(sorted(groups))}; README: Configuration)")
    if "(" in value:
        return
    for v in (x.strip() for x in value.split(",")):
        if v not in groups[key]:
            near = difflib.get_close_matches(v, groups[key], n=1, cutoff=0.6)
            hint = f"; did you mean {key}={near[0]}?" if near else ""
            raise InputError(key, f"{v!r} is not one of {', '.join(groups[key])}{hint}")


def check_overrides(overrides: Sequence[str]) -> List[str]:
    """Validate command-line overrides against the schema; return them as hydra should see them.

    * Unknown keys are refused with the nearest valid name, with or without hydra's ``+`` (a
      typo such as ``+grid.cell=…`` would otherwise run the default grid silently).
    * ``spec.regions=…`` and ``system.params=…`` (also with ``+``) replace the mapping instead
      of merging into the case study's; ``spec.regions.NAME=…`` adds or replaces one region.
    * Group choices (``system=vanderpol``) must name a group and one of its options (a typo
      such as ``sytem=…`` or ``system=vanderpl`` gets one line and the nearest name);
      ``hydra.*`` and flags pass through unchanged.

    Raises:
        InputError: naming the key and the nearest valid one.
    """
    known = _schema_keys()
    out: List[str] = []
    skip = False
    for arg in overrides:
        if skip or arg.startswith("-"):
            skip = not skip and arg in _FLAGS_WITH_VALUE
            out.append(arg)
            continue
        key, eq, value = arg.partition("=")
        bare = key.lstrip("+~")
        if not eq and not key.startswith("~"):
            out.append(arg)
            continue
        if bare.startswith("hydra") or "/" in bare:
            out.append(arg)  # hydra's own settings and groups (hydra/launcher=…)
            continue
        if "." not in bare:
            if bare in _groups() or bare not in known:  # a group (system=…): one of its files
                _check_group(bare, value)
            out.append(arg)
            continue
        _check_key(bare, known)
        if bare in _FREE_MAPPINGS and eq and not key.startswith("~"):
            out += [f"{bare}=null", f"{bare}={value}"]
        elif any(bare.startswith(m + ".") for m in _FREE_MAPPINGS) and eq:
            out.append(f"++{bare}={value}")  # one entry of the mapping: add or replace it
        else:
            out.append(arg)
    return out


def compose_config(overrides: Sequence[str] = ()):
    """The app's composed config for a list of overrides (for scripts and notebooks)."""
    from hydra import compose, initialize_config_dir

    register_configs()
    with initialize_config_dir(config_dir=CONF_DIR, version_base="1.3"):
        return compose("config", overrides=check_overrides(list(overrides)))
