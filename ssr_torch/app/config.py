"""Structured configuration of the ``ssr-synth`` hydra app (schema for ``conf/``).

Each section of the config (certificate, system, spec, grid, abstraction, solver, run, tracking,
validate, sweep) is typed by one dataclass here; hydra checks overrides against it before the run starts. Each dataclass
documents its fields under ``Attributes:`` (``abstraction``, ``certificate``, ``solver``: the
options classes' docstrings): ``ssr-synth --help`` prints those descriptions
(:func:`ssr_torch.app.synth.help_text`). ``abstraction`` and ``certificate`` are the two
certificates' knobs (:class:`~ssr_torch.options.SsrOptions`,
:class:`~ssr_torch.options.ImdpOptions`), ``solver`` the kernel and iteration options they share
(:class:`~ssr_torch.options.SolverOptions`), ``run`` the app's own (:class:`RunConfig`: threads,
the limits diagnostics), which the library never reads.
"""

from __future__ import annotations

import dataclasses
import difflib
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, List, Optional, Sequence

from hydra.core.config_store import ConfigStore
from hydra.core.override_parser.overrides_parser import OverridesParser
from hydra.errors import HydraException
from omegaconf import OmegaConf
from omegaconf.errors import OmegaConfBaseException

from ..errors import InputError
from ..options import ImdpOptions, OpenLoopOptions, SolverOptions, SsrOptions

__all__ = ["CONF_DIR", "compose_config", "check_overrides", "config_groups", "SystemConfig",
           "SpecConfig", "GridConfig", "CertificateConfig", "AbstractionConfig", "SolverConfig",
           "RunConfig", "TrackingConfig", "ValidateConfig", "SweepConfig", "Config",
           "register_configs", "RENAMED", "override_value"]



def _conf_dir() -> str:
    """``conf/``: inside the package in a wheel (``ssr_torch/conf``), beside it in a checkout."""
    here = Path(__file__).resolve().parents[1]  # the package ssr_torch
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
    registered model ``system.model``, x⁺ = f(x, u; θ) + w, y = C x.

    Attributes:
        kind: ``linear`` (A, B, E, C) or ``model`` (a registered f, ``system.model``).
        name: a label for results and summaries.
        A: linear: the state matrix [n, n].
        B: linear: the input matrix [n, m].
        E: linear: the parameter matrix of x⁺ = … + E θ [n, p]; null: the identity.
        C: the output map y = C x [q, n] (regions live in y); null: the identity.
        noise_cov: Σ, the covariance of the Gaussian noise w [n, n] (positive definite).
        noise_gain: w = G v with this G [n, q] and v ~ N(0, noise_cov) (N(0, I) when
            noise_cov is null; noise_cov is then q × q): a covariance of w that may be
            singular (only with abstraction.reduce_to, DESIGN §13, or certificate=openloop,
            DESIGN §15).
        noise_radius: a uniform noise instead, w_d ~ U[−r_d, r_d] with independent axes [n]
            (every r_d > 0; noise_cov must then be null): both certificates take it
            (DESIGN §2, §10); reduce_to and theta_data need Gaussian noise.
        theta_lo, theta_hi: Θ as the box [theta_lo, theta_hi] ([p] each).
        theta_vertices: Θ as the convex hull of these points [V, p] (before the box).
        theta_H, theta_b: Θ = {θ : theta_H θ ≤ theta_b} (before the box).
        theta0: the nominal parameter θ0 ∈ Θ the abstraction is built at [p].
        theta_radius: Θ = θ0 ± radius (a scalar or one per axis); overrides the Θ fields above.
        theta_data: Θ̂ learned from this transitions file (CSV/NPZ, see ``ssr-learn``); replaces
            the Θ and θ0 above.
        theta_confidence: with theta_data: the confidence 1 − α, or a list (a batch of Θ̂ in one
            run).
        theta_radius_kind: with theta_data: ``auto`` (by the file), ``chi2`` (one-step
            transitions, exact) or ``martingale`` (trajectories).
        theta_lambda: martingale radius: the regulariser λ > 0.
        theta_prior_center: martingale radius: the prior centre θ_p [p]; null: zeros.
        theta_prior_radius: martingale radius: S ≥ ‖θ* − θ_p‖₂ (required there).
        input_lo, input_hi: the input box U = [input_lo, input_hi] ([m] each).
        model: kind=model: the registered model's name.
        module: kind=model: a module to import first (it registers user models).
        params: kind=model: keyword arguments of f, a mapping (``system.params=…`` replaces it).
    """

    kind: str = "linear"
    name: str = "linear"
    A: Any = None
    B: Any = None
    E: Any = None
    C: Any = None
    noise_cov: Any = None
    noise_gain: Any = None
    noise_radius: Any = None
    theta_lo: Any = None
    theta_hi: Any = None
    theta_vertices: Any = None
    theta_H: Any = None
    theta_b: Any = None
    theta0: Any = None
    theta_radius: Any = None
    theta_data: Optional[str] = None
    theta_confidence: Any = 0.95
    theta_radius_kind: str = "auto"
    theta_lambda: float = 1.0
    theta_prior_center: Any = None
    theta_prior_radius: Optional[float] = None
    input_lo: Any = None
    input_hi: Any = None
    model: Optional[str] = None
    module: Optional[str] = None
    params: Any = None


@dataclass
class SpecConfig:
    """The specification: a co-safe LTL formula over named regions of the output space.

    Attributes:
        formula: scLTL over the region names, e.g. ``!p2 U p1`` or ``F[<=10] goal`` (docs/configuration.md;
            on the command line, quote the whole override and the formula inside it:
            ``"spec.formula='G[<=5] safe'"``).
        regions: name → ``{lo: [...], hi: [...]}`` (a box) or ``{H: [[...]], b: [...]}`` (a
            polytope) in y; ``spec.regions={…}`` replaces them all, ``spec.regions.NAME={…}``
            adds or replaces one (a box by a polytope too), ``spec.regions.NAME.lo=[…]`` sets
            one bound of it.
    """

    formula: str = "!p2 U p1"
    regions: Any = None


@dataclass
class GridConfig:
    """The grid of the abstraction: cells over a box of states, levels over the input box.

    Attributes:
        lo, hi: the gridded box of states ([n] each).
        cells: the number of cells per state axis [n].
        inputs_per_axis: the input levels per input axis, both bounds included (a number or one
            per axis).
        input_lo, input_hi: the box the levels span ([m] each; None: the system's input box):
            a sub-box of U where the inputs are used (every certificate stays sound for U).
    """

    lo: Any = None
    hi: Any = None
    cells: Any = None
    inputs_per_axis: Any = 3
    input_lo: Any = None
    input_hi: Any = None


def _schema_of(options_cls, name: str, first=(), doc: Optional[str] = None):
    """A hydra schema with the fields, types and defaults of a library options class (the one
    source of those defaults; the class validates, the schema only types the config), after
    the ``first`` fields (name, type, default) of the config's own."""
    hints = typing.get_type_hints(options_cls)
    fields = [(n, tp, field(default=d)) for n, tp, d in first]
    fields += [(f.name, hints[f.name], field(default=f.default))
               for f in dataclasses.fields(options_cls)]
    schema = dataclasses.make_dataclass(name, fields)
    schema.__doc__ = doc or options_cls.__doc__  # the fields' documentation (``--help``)
    return schema


#: ``certificate.*``: the method (the group choice ``certificate=ssr|imdp|best|recurrence|openloop``),
#: the open-loop knob (:class:`ssr_torch.options.OpenLoopOptions`) and the interval-MDP knobs
#: (:class:`ssr_torch.options.ImdpOptions`; imdp and best only)
CertificateConfig = _schema_of(
    ImdpOptions, "CertificateConfig",
    first=[("method", str, "ssr"), ("ascent_steps", int, OpenLoopOptions.ascent_steps)],
    doc="""The certificate: ``certificate=ssr`` (sub-simulation relations, the paper),
    ``certificate=imdp`` (an interval MDP, DESIGN §10), ``certificate=best`` (both; from each
    x0 the one whose bound is higher), ``certificate=recurrence`` (G a & G F b under a
    bounded noise, almost surely, DESIGN §14) or ``certificate=openloop`` (timed atoms of a
    linear Gaussian plant, open loop, DESIGN §15), and the knobs of the interval MDP and the
    open-loop bound.

    Attributes:
        method: ``ssr``, ``imdp``, ``best``, ``recurrence`` or ``openloop``: set by the group
            choice ``certificate=…``.
""" + OpenLoopOptions.__doc__.split("Attributes:\n", 1)[1].rstrip() + "\n"
    + ImdpOptions.__doc__.split("Attributes:\n", 1)[1].replace(
        "        backup: the", "        backup: imdp/best: the", 1))


#: ``abstraction.*`` (:class:`ssr_torch.options.SsrOptions`)
AbstractionConfig = _schema_of(SsrOptions, "AbstractionConfig")
#: ``solver.*`` (:class:`ssr_torch.options.SolverOptions`)
SolverConfig = _schema_of(SolverOptions, "SolverConfig")


@dataclass
class RunConfig:
    """``run.*``: how the app runs a job, apart from the kernel and the iteration (the library
    never reads these; :func:`ssr_torch.app.runner.run` does).

    Attributes:
        threads: torch threads for the run (None: torch's default, or in a parallel sweep the
            job's share of the cores, cores // jobs).
        limits: also solve with δ = 0 and with ε = 0 (``ssr_torch.diagnostics.limits``;
            result.json's ``limits``), diagnostics, not certificates.
    """

    threads: Optional[int] = None
    limits: bool = True

    def __post_init__(self) -> None:
        if self.threads is not None and (int(self.threads) != self.threads or self.threads < 1):
            raise InputError("run.threads", f"must be a positive integer or null, got "
                             f"{self.threads}")


@dataclass
class TrackingConfig:
    """``tracking.*``: what a run records beside result.json (no yaml: these are the defaults).

    Attributes:
        enabled: write the rerun recording and the PNG figure.
        rrd, figure: the file names of the recording and the figure in the run directory.
        spawn: also open a live rerun viewer (needs a display).
        points: initial states whose certified bound result.json reports, e.g. ``[[-1, 1]]``.
        slice: for n > 2 the 2-D slice drawn, ``{axes: [i, j], at: [values of the other
            axes]}``; null: the central one.
    """

    enabled: bool = True
    rrd: str = "run.rrd"
    figure: str = "satisfaction.png"
    spawn: bool = False
    points: Any = None
    slice: Any = None


@dataclass
class ValidateConfig:
    """Monte Carlo check of the certificate after synthesis (DESIGN §7).

    Attributes:
        enabled: run the check after synthesis.
        horizon: H: the check compares P(accept within H steps) with the H-step bound.
        random_thetas: interior θ to test in addition to the vertices of Θ.
        thetas: extra θ to test, a list of points (outside Θ only with allow_outside).
        allow_outside: allow ``validate.thetas`` outside Θ (reported as outside the certificate).
        cells: initial cells (with a positive bound) per θ.
        trajectories: closed loops per cell and θ.
        alpha: the overall confidence 1 − α of the check (Bonferroni over all checks).
        seed: the random seed of the check.
        plot_trajectories: closed loops drawn in trajectories.png (from the first θ checked;
            0: none).
    """

    enabled: bool = False
    horizon: int = 30
    random_thetas: int = 4
    thetas: Any = None
    allow_outside: bool = False
    cells: int = 20
    trajectories: int = 500
    alpha: float = 0.01
    seed: int = 0
    plot_trajectories: int = 20


@dataclass
class SweepConfig:
    """Uncertainty sets solved together by the batched value iteration, in one run.

    Attributes:
        theta_radii: radii r, e.g. ``[0,0.03,0.09]``: boxes θ0 ± r sharing one abstraction.
    """

    theta_radii: Any = None


@dataclass
class Config:
    """The whole configuration: one section per group of ``conf/`` (``ssr-synth --help``)."""

    system: SystemConfig = field(default_factory=SystemConfig)
    spec: SpecConfig = field(default_factory=SpecConfig)
    grid: GridConfig = field(default_factory=GridConfig)
    certificate: CertificateConfig = field(default_factory=CertificateConfig)
    abstraction: AbstractionConfig = field(default_factory=AbstractionConfig)
    solver: SolverConfig = field(default_factory=SolverConfig)
    run: RunConfig = field(default_factory=RunConfig)
    tracking: TrackingConfig = field(default_factory=TrackingConfig)
    validate: ValidateConfig = field(default_factory=ValidateConfig)
    sweep: SweepConfig = field(default_factory=SweepConfig)


def register_configs() -> None:
    """Register the schema as ``base_config`` (first entry of ``conf/config.yaml``'s defaults)."""
    ConfigStore.instance().store(name="base_config", node=Config)


#: fields whose value is a mapping the user owns: sub-keys are free, and assigning the field
#: (``spec.regions={goal: …}``) replaces it instead of merging into the case study's
_FREE_MAPPINGS = ("spec.regions", "system.params")
#: override keys of earlier versions → what replaced them (refused with one line naming it)
RENAMED = {"abstraction.method": "certificate=ssr|imdp|best",
           "abstraction.imdp_method": "certificate.backup",
           "abstraction.imdp_levels": "certificate.levels",
           "abstraction.imdp_mean_quantum": "certificate.mean_quantum",
           "solver.threads": "run.threads",
           "solver.limits": "run.limits"}
#: command-line flags of hydra that take a value (the value is not an override)
_FLAGS_WITH_VALUE = {"-cn", "--config-name", "-cp", "--config-path", "-cd", "--config-dir",
                     "--experimental-rerun", "-c", "--cfg", "-p", "--package", "--info",
                     "-sc", "--shell-completion"}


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
    raise InputError(key, f"unknown configuration key{hint} (ssr-synth --help, docs/configuration.md)")


def _parsed(arg: str, key: str):
    """``arg`` (``key=value``) parsed as hydra parses it (a ``+`` prefix dropped).

    Raises:
        InputError: ``key``, for a value hydra cannot read, with the quoting that helps.
    """
    try:
        return OverridesParser.create().parse_override(arg.lstrip("+"))
    except HydraException:
        value = arg.partition("=")[2]
        hint = (f"quote the override and the text inside it: \"{key}='G[<=5] safe'\""
                if key == "spec.formula" else "a list is [a,b], a mapping {k:v}; quote text "
                f"with spaces or brackets inside the quoted override: \"{key}='…'\"")
        raise InputError(key, f"hydra cannot parse the value {value!r}: {hint} "
                         f"(docs/configuration.md)") from None


def _typed_values(ov, key: str) -> Optional[list]:
    """The values of the parsed override ``ov`` (a sweep's comma list or range included) as
    the schema holds a ``section.field`` key, so that hydra's own refusals
    (``solver.tol=abc``, exit 1 without the one-line error) are an :class:`InputError` naming
    the field; a boolean field takes true/false (or 1/0), not 2. None where the schema does
    not type the key (entries of the free mappings, fields typed ``Any``: the library's to
    check) or hydra expands a sweep function itself."""
    section, _, name = key.partition(".")
    cls = typing.get_type_hints(Config).get(section)
    if cls is None or "." in name or name not in {f.name for f in dataclasses.fields(cls)}:
        return None
    hint = typing.get_type_hints(cls)[name]
    if hint is Any:
        return None
    try:
        values = list(ov.sweep_iterator()) if ov.is_sweep_override() else [ov.value()]
    except (HydraException, TypeError, ValueError):
        return None
    node = OmegaConf.structured(cls)
    boolean = hint in (bool, Optional[bool])
    typed = []
    for v in values:
        if boolean and not isinstance(v, bool) and isinstance(v, (int, float)) \
                and v not in (0, 1):
            raise InputError(key, f"must be true or false, got {v!r}")
        try:
            setattr(node, name, v)
        except OmegaConfBaseException as err:
            raise InputError(key, str(err).strip().splitlines()[0]) from None
        typed.append(OmegaConf.to_container(node, resolve=False)[name])  # ${…} kept as text
    return typed


def override_value(arg: str) -> Any:
    """The value of one ``key=value`` override as hydra reads it for a run (quotes removed,
    ``1_0`` an int, ``[[1.0]]`` a list) and the schema types it (``'100'`` an int for an int
    field), for the tools that apply overrides themselves (``ssr-validate``); a sweep is
    refused.

    Raises:
        InputError: the key, for a value hydra cannot read or a sweep.
    """
    key = arg.partition("=")[0].lstrip("+~")
    ov = _parsed(arg, key)
    if ov.is_sweep_override():
        raise InputError(key, "takes one value here, not a sweep")
    typed = _typed_values(ov, key)
    return ov.value() if typed is None else typed[0]


def config_groups() -> dict:
    """The config groups of ``conf/`` (not hydra's): name → its options (the file names,
    sorted), e.g. ``{"system": ["linear", "vanderpol", …]}``."""
    root = Path(CONF_DIR)
    return {d.name: sorted(p.stem for p in d.glob("*.yaml")) for d in root.iterdir()
            if d.is_dir() and d.name != "hydra"}


def _check_group(key: str, value: str) -> None:
    """``key=value`` without a dot: ``key`` must be a config group and each value (a sweep's
    comma list) one of its options; hydra's sweep functions (choice(…), glob(…)) pass."""
    groups = config_groups()
    if key not in groups:
        near = difflib.get_close_matches(key, list(groups), n=1, cutoff=0.6)
        hint = f"; did you mean {near[0]}=…?" if near else ""
        raise InputError(key, f"unknown configuration group or key{hint} (groups: "
                         f"{', '.join(sorted(groups))}; ssr-synth --help)")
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
      of merging into the case study's; ``spec.regions.NAME=…`` adds or replaces one region
      (a polytope ``{H: …, b: …}`` in place of a box too), ``spec.regions.NAME.lo=…`` sets
      one key of it.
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
            if bare in config_groups() or bare not in known:  # a group (system=…): one of its files
                _check_group(bare, value)
            out.append(arg)
            continue
        if bare in RENAMED:
            raise InputError(bare, f"was renamed: use {RENAMED[bare]} (docs/configuration.md)")
        _check_key(bare, known)
        assigns = bool(eq) and not key.startswith("~")
        if assigns:
            _typed_values(_parsed(arg, bare), bare)
        # the mapping, or one entry of it, replaced: set to null, then to the value, under two
        # keys ("++k" and "k"), since a sweep keeps one override per key
        if assigns and (bare in _FREE_MAPPINGS
                        or any(bare.rpartition(".")[0] == m for m in _FREE_MAPPINGS)):
            out += [f"++{bare}=null", f"{bare}={value}"]
        elif any(bare.startswith(m + ".") for m in _FREE_MAPPINGS) and eq:
            out.append(f"++{bare}={value}")  # a key inside an entry: set, the others kept
        else:
            out.append(arg)
    return out


def compose_config(overrides: Sequence[str] = ()):
    """The app's composed config for a list of overrides (for scripts and notebooks)."""
    from hydra import compose, initialize_config_dir

    register_configs()
    with initialize_config_dir(config_dir=CONF_DIR, version_base="1.3"):
        return compose("config", overrides=check_overrides(list(overrides)))
