"""The ``ssr-synth`` hydra app (also ``python experiments/synthesize.py``).

With no arguments it runs the paper's linear case study. Results go to the hydra run directory:
``result.json``, ``arrays.npz``, ``satisfaction.png`` and ``run.rrd`` (see docs/results.md). The work
is :func:`ssr_torch.app.runner.run`; this module only reads the command line and maps outcomes to
exit codes. ``ssr-synth --help`` describes every knob (:func:`help_text`, from the docstrings of
the schema in :mod:`ssr_torch.app.config` and the options classes); ``--hydra-help`` is hydra's.
"""

from __future__ import annotations

import dataclasses
import inspect
import os
import re
import logging
import shutil
import sys
import textwrap
import typing
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence, Tuple

import hydra
import torch
from hydra.core.config_store import ConfigStore
from hydra.core.hydra_config import HydraConfig
from hydra.errors import HydraException
from hydra.types import RunMode
from omegaconf import DictConfig, OmegaConf
from omegaconf.errors import OmegaConfBaseException

from .config import (CONF_DIR, Config, _FLAGS_WITH_VALUE, check_overrides, compose_config,
                     config_groups, register_configs)
from ..errors import EXIT_INPUT, EXIT_INTERRUPTED, EXIT_REFUTED, InputError
from ..interrupts import stop_on_signals, stop_requested
from .results import interrupted_by_signal, write_json
from .runner import run
from .sweep import summarise

__all__ = ["main", "help_text", "field_docs"]

register_configs()


@hydra.main(version_base="1.3", config_path=CONF_DIR, config_name="config")
def _hydra_main(cfg: DictConfig) -> None:
    hc = HydraConfig.get()
    run_dir = Path(hc.runtime.output_dir)
    multirun = hc.mode == RunMode.MULTIRUN
    if multirun and cfg.run.threads is None:
        _share_cores(hc)
    try:
        summary = run(cfg, run_dir)
    except InputError as err:
        print(f"ssr-synth: error: {err}", file=sys.stderr)
        _to_log_file(f"error: {err}")
        if multirun:  # keep the other jobs going; the summary reports it
            write_json(run_dir / "error.json", {"error": str(err), "field": err.field})
            if stop_requested():
                summarise(Path(hc.sweep.dir), stopped=True)
            return
        sys.exit(EXIT_INPUT)
    except KeyboardInterrupt as err:  # outside the sweeps and the check (they stop and write)
        done = (run_dir / "result.json").exists()
        where = getattr(err, "stage", None)
        said = (f"interrupted{f' in stage {where}' if where else ''}"
                f"{' (before an iterate to write)' if where == 'value_iteration' else ''}; "
                + ("the certificate written before is kept" if done else "no results written"))
        print("ssr-synth: " + said, file=sys.stderr)
        _to_log_file(said)
        if multirun:
            summarise(Path(hc.sweep.dir), stopped=True)
        sys.exit(EXIT_INTERRUPTED)
    print(f"ssr-synth: results in {run_dir}", file=sys.stderr)
    if multirun:  # the sweep summary reports refuted and interrupted jobs
        if stop_requested():  # Ctrl-C or SIGTERM: no further job; the summary of those done
            summarise(Path(hc.sweep.dir), stopped=True)
        return
    # a stop at solver.time_budget or by a callback is asked for: the run ends normally
    if interrupted_by_signal(summary):
        print("ssr-synth: interrupted; the results written are sound (see result.json: "
              "interrupted, validation.interrupted)", file=sys.stderr)
        sys.exit(EXIT_INTERRUPTED)
    if not summary.get("validation", {}).get("passed", True):
        print(f"ssr-synth: the Monte Carlo check refuted the certificate "
              f"({summary['validation']['violations']} violations); certified: false",
              file=sys.stderr)
        sys.exit(EXIT_REFUTED)


def _to_log_file(message: str) -> None:
    """``message`` into the run's log file (``app.log``) only: the console has its own line."""
    record = logging.LogRecord("ssr_torch", logging.ERROR, __file__, 0, message, None, None)
    for handler in logging.getLogger().handlers:
        if isinstance(handler, logging.FileHandler):
            handler.handle(record)


def _share_cores(hc) -> None:
    """Parallel sweep jobs (joblib launcher): torch threads per job = cores // parallel jobs, so
    that jobs do not oversubscribe the cores (run.threads overrides it)."""
    n_jobs = (hc.launcher.get("n_jobs") if "n_jobs" in hc.launcher else None) or 1
    cores = os.cpu_count() or 1
    n_jobs = cores if n_jobs < 0 else min(n_jobs, cores)
    if n_jobs > 1:
        torch.set_num_threads(max(1, cores // n_jobs))


#: the section headers of a docstring that document fields (Google style)
_DOC_SECTIONS = ("Attributes:", "Args:")
#: one entry of such a section: ``name: text`` or ``name, other: text`` (both get the text)
_DOC_ENTRY = re.compile(r"(?P<names>\w+(?:\s*,\s*\w+)*)\s*:(?:\s+(?P<text>.*))?$")


def field_docs(cls) -> Dict[str, str]:
    """Field name → its description in the ``Attributes:`` (or ``Args:``) section of ``cls``'s
    docstring, Google style: an entry ``name: text`` (``a, b: text`` documents both) with its
    more indented continuation lines joined. Fields without an entry are absent."""
    lines = inspect.cleandoc(cls.__doc__ or "").splitlines()
    out: Dict[str, str] = {}
    header: Optional[int] = None  # indentation of the section header while inside a section
    entry: Optional[int] = None  # indentation of its entries
    current: List[str] = []
    for line in lines:
        text, indent = line.strip(), len(line) - len(line.lstrip())
        if not text:
            continue
        if header is not None and indent <= header:
            header = None  # the section ends at a line no deeper than its header
        if header is None:
            if text in _DOC_SECTIONS:
                header, entry, current = indent, None, []
            continue
        entry = indent if entry is None else entry
        m = _DOC_ENTRY.match(text) if indent == entry else None
        if m:
            current = [n.strip() for n in m.group("names").split(",")]
            for name in current:
                out[name] = (m.group("text") or "").strip()
        elif indent > entry:
            for name in current:
                out[name] = f"{out[name]} {text}".strip()
    return out


def _plain(text: str) -> str:
    """reST markup of a docstring as plain text (``x`` → x, :func:`~a.b` → b)."""
    text = re.sub(r":\w+:`(~?)([^`]+)`",
                  lambda m: m.group(2).rsplit(".", 1)[-1] if m.group(1) else m.group(2), text)
    return re.sub(r"\s+", " ", text.replace("``", "")).strip()


def _first_sentence(text: str) -> str:
    """The text up to its first full stop outside brackets (not the one of e.g., i.e., cf.)."""
    depth = 0
    for i, ch in enumerate(text):
        if ch in "([{":
            depth += 1
        elif ch in ")]}":
            depth = max(0, depth - 1)
        elif (ch == "." and depth == 0 and (i + 1 == len(text) or text[i + 1].isspace())
              and not re.search(r"\b(e\.g|i\.e|cf|vs)$", text[:i])):
            return text[:i + 1]
    return text


def _summary(cls) -> str:
    """The first paragraph of ``cls``'s docstring, as plain text."""
    doc = inspect.cleandoc(cls.__doc__ or "")
    return _plain(doc.split("\n\n", 1)[0])


def _show(value: Any, limit: int) -> str:
    """A config value as an override writes it (``[1.0,2.0]``, ``{p1:{lo:[…]}}``, ``null``),
    cut to ``limit`` characters."""
    def flow(v: Any) -> str:
        if v is None:
            return "null"
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, (list, tuple)):
            return "[" + ",".join(flow(x) for x in v) + "]"
        if isinstance(v, dict):
            return "{" + ",".join(f"{k}:{flow(x)}" for k, x in v.items()) + "}"
        if isinstance(v, str):
            return v if re.fullmatch(r"[\w.+\-/:${}]+", v) else "'" + v.replace("'", "\\'") + "'"
        return repr(v)

    text = flow(value)
    return text if len(text) <= limit else text[:limit - 1] + "…"


def _yaml_title(path: Path) -> str:
    """What a config file says it is: its first comment line (not ``@package``) up to the
    first colon or bracket, e.g. ``Van der Pol case study of the paper``."""
    for line in path.read_text(encoding="utf-8").splitlines():
        if not line.startswith("#"):
            break
        text = line.lstrip("#").strip()
        if text and not text.startswith("@package"):
            return re.split(r"\s*[(:]", text, maxsplit=1)[0].rstrip(" .")
    return ""


def _group_choices() -> List[Tuple[str, str]]:
    """(``group=option``, its title) for every option of ``conf/``'s groups, then hydra's
    launchers of ``conf/hydra/launcher`` (for sweeps)."""
    root = Path(CONF_DIR)
    defaults = OmegaConf.load(root / "config.yaml").get("defaults", [])
    chosen = {k: v for d in defaults if isinstance(d, DictConfig) for k, v in d.items()}
    out = []
    for group, options in sorted(config_groups().items()):
        for opt in options:
            title = _yaml_title(root / group / f"{opt}.yaml")
            out.append((f"{group}={opt}", title + (" (the default)" if chosen.get(group) == opt
                                                   else "")))
    for path in sorted((root / "hydra" / "launcher").glob("*.yaml")):
        out.append((f"hydra/launcher={path.stem}", _yaml_title(path) + " (with -m)"))
    return out


def _sections() -> List[Tuple[str, type]]:
    """(name, schema class) of every section of the config, in the schema's order."""
    hints = typing.get_type_hints(Config)
    return [(f.name, hints[f.name]) for f in dataclasses.fields(Config)]


def _field_overrides(args: Sequence[str]) -> List[str]:
    """The overrides of a command line that set fields or groups (not flags, not hydra's)."""
    return [a for a in args if not a.startswith("-") and ("=" in a or a.startswith("~"))
            and not a.lstrip("+~").startswith("hydra")]


def _composed(overrides: Sequence[str]) -> Tuple[Any, str]:
    """(composed config, a note on where its values come from) for the help's values: the
    overrides that set fields or groups (not hydra's own); the default config when they do
    not compose for one run (e.g. a sweep's comma lists). Raises InputError as a run would."""
    sets = _field_overrides(overrides)
    if not sets:
        return compose_config([]), "the default config"
    try:
        return compose_config(sets), "the config of the overrides given"
    except (HydraException, OmegaConfBaseException) as err:
        first = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
        return compose_config([]), f"the default config (the overrides do not compose for one " \
                                   f"run: {first})"


_USAGE = """\
usage:
  ssr-synth [overrides]           one run; results in outputs/DATE/TIME/ (result.json, …)
  ssr-synth -m [overrides]        a sweep (multirun): one job per combination of the
                                  comma lists, under multirun/DATE/TIME/N/
  ssr-synth [overrides] --help    this text, with the values those overrides give
  ssr-synth --hydra-help          hydra's own flags (--cfg job prints the composed config,
                                  --info, -cn/-cp/-cd, …)

An override section.field=value sets a field (grid.cells=[200,200]); group=option picks a
case study (system=vanderpol: its model, specification, grid and some abstraction and solver
choices); ~key removes a key. Unknown keys are refused with the nearest valid name. Examples:
  ssr-synth system=vanderpol grid.cells=[300,300] validate.enabled=true
  ssr-synth -m system.theta_radius=0,0.03,0.09 grid.cells=[100,100],[150,150]
  ssr-synth -m hydra/launcher=local certificate=ssr,imdp
"""


def help_text(overrides: Sequence[str] = (), width: Optional[int] = None) -> str:
    """``ssr-synth --help``: the usage, the config groups' options and, per section of the
    config, every field with its value and the first sentence of its documentation (from the
    ``Attributes:`` of the schema's dataclasses in :mod:`ssr_torch.app.config`, which for
    ``abstraction``/``certificate``/``solver`` are those of
    :class:`~ssr_torch.options.SsrOptions`, :class:`~ssr_torch.options.ImdpOptions` and
    :class:`~ssr_torch.options.SolverOptions`, and for ``run`` those of
    :class:`~ssr_torch.app.config.RunConfig`).

    Args:
        overrides: the command line; its overrides choose the values shown (composed as for a
            run; bad ones raise :class:`InputError`).
        width: the line width (default: the terminal's, between 60 and 100 columns).
    """
    width = width or min(100, max(60, shutil.get_terminal_size((80, 24)).columns))
    cfg, source = _composed(overrides)
    wrap = textwrap.TextWrapper(width=width, initial_indent="      ", subsequent_indent="      ",
                                break_on_hyphens=False)
    out = ["ssr-synth: certified controllers for stochastic systems with parameter uncertainty "
           "θ ∈ Θ (docs: docs/index.md)", "", _USAGE, "config groups (group=option):"]
    choices = _group_choices()
    col = max(len(c) for c, _ in choices) + 2
    out += [f"  {c:<{col}}{title}" for c, title in choices]
    out += ["", textwrap.fill(f"fields (section.field = its value in {source}; "
                              "docs/configuration.md):", width), ""]
    for name, cls in _sections():
        values = OmegaConf.to_container(cfg[name], resolve=False)
        docs = field_docs(cls)
        out.append(textwrap.fill(f"{name}: {_summary(cls)}", width, subsequent_indent="  "))
        for f in dataclasses.fields(cls):
            key = f"{name}.{f.name}"
            out.append(f"  {key} = " + _show(values.get(f.name), max(12, width - len(key) - 5)))
            desc = _first_sentence(_plain(docs.get(f.name, "")))
            if desc:
                out += wrap.wrap(desc)
        out.append("")
    return "\n".join(out)


def _is_sweep(args: Sequence[str]) -> bool:
    """Whether the command line asks for a sweep (``-m``, ``--multirun``, hydra.mode=MULTIRUN)."""
    return bool({"-m", "--multirun"} & set(args)) or any(
        a.lstrip("+").replace(" ", "") == "hydra.mode=MULTIRUN" for a in args)


def _check_output_dir(args: Sequence[str]) -> None:
    """An output directory named on the command line (``hydra.run.dir``; ``hydra.sweep.dir``
    for a sweep) that cannot be created is an error naming the field, not hydra's stack trace
    from its mkdir: the nearest existing directory above the part before its first
    interpolation must be a directory in which one can be made (tried with a temporary one,
    removed at once; nothing is left behind). Directories from the config files are hydra's.

    Raises:
        InputError: ``hydra.run.dir`` (``hydra.sweep.dir``) and why it cannot be created.
    """
    import tempfile

    from hydra.core.override_parser.overrides_parser import OverridesParser

    key = "hydra.sweep.dir" if _is_sweep(args) else "hydra.run.dir"
    given = [a for a in args if a.partition("=")[0].lstrip("+") == key and "=" in a]
    if not given:
        return
    try:  # the value as hydra reads it: quotes and escapes removed
        value = OverridesParser.create().parse_override(given[-1].lstrip("+")).value()
    except HydraException:
        return  # hydra's own message
    if not isinstance(value, str):
        return
    fixed = value.split("${", 1)[0]
    if "${" in value:  # the directories before the one an interpolation names
        fixed = fixed.rpartition("/")[0]
    if not fixed.strip():
        return
    base = Path(fixed).absolute()
    while not base.exists() and base != base.parent:
        base = base.parent
    if not base.is_dir():
        raise InputError(key, f"cannot create {value!r}: {base} is not a directory")
    try:
        os.rmdir(tempfile.mkdtemp(dir=base, prefix=".ssr-check-"))
    except OSError as err:
        raise InputError(key, f"cannot create {value!r}: {err.strerror or err} "
                         f"(in {base})") from None


#: hydra's flags that choose other config files than the package's (no pre-composition then)
_OTHER_CONFIGS = ("-cn", "--config-name", "-cp", "--config-path", "-cd", "--config-dir")
#: hydra's flags that print and run nothing (it prints an unresolved config as it is)
_PRINT_ONLY = ("-c", "--cfg", "-i", "--info", "-sc", "--shell-completion")


def _flags(argv: Sequence[str]) -> List[str]:
    """The dash arguments of a command line, each as its flag (``-cn=X`` → ``-cn``), in order;
    the value after a flag that takes one (``-cn X``) is skipped."""
    out, skip = [], False
    for a in argv:
        if skip or not a.startswith("-"):
            skip = False
            continue
        flag = a.partition("=")[0]
        out.append(flag)
        skip = flag == a and flag in _FLAGS_WITH_VALUE
    return out


def _flag_value(argv: Sequence[str], names: Tuple[str, ...]) -> Optional[str]:
    """The value hydra takes for the flag ``names`` (``-cn X`` or ``-cn=X``; given twice, the
    last, as argparse keeps), or None where it is not given."""
    out, it = None, iter(argv)
    for a in it:
        flag, eq, value = a.partition("=")
        if flag in names:
            out = value if eq else next(it, "")
    return out


#: the flags where :func:`_check_config_flags` leaves the config files to hydra: they print
#: hydra's help or a completion script, whatever config is named
_NO_CONFIG = ("--hydra-help", "-sc", "--shell-completion")


def _check_config_flags(argv: Sequence[str]) -> None:
    """``-cp``, ``-cd`` and ``-cn`` name a directory and a config that exist, checked before
    hydra, so that a typo is one line naming the flag and exit 2 (hydra: its text, the whole
    search path for a config name, exit 1). Each flag's last value counts, as for hydra; the
    config store's entries (the schema ``base_config``) count as configs. A relative ``-cp``
    that is no directory beside ``ssr_torch.app`` (where hydra looks for it, as a module when
    run as ``ssr-synth``) is refused with that said. Not checked: a ``-cp pkg://…`` module,
    and lines with a dash argument hydra's parser decides (``-cdDIR``, an abbreviation), or
    ``--hydra-help``/``-sc``.

    Raises:
        InputError: the flag and the reason.
    """
    known = set(_FLAGS_WITH_VALUE) | set(_OTHER_CONFIGS + _PRINT_ONLY) | {
        "-m", "--multirun", "-h", "--help", "-r", "--run", "--version", "--resolve"}
    if any(f not in known or f in _NO_CONFIG for f in _flags(argv)):
        return  # hydra's parser decides (or prints without a config)
    here = Path(__file__).resolve().parent
    primary: Optional[Path] = Path(CONF_DIR)
    value = _flag_value(argv, ("-cp", "--config-path"))
    if value is not None:
        if not value:
            raise InputError("--config-path", "no directory given")
        path = Path(value)
        if value.startswith("pkg://"):
            primary = None  # a module: hydra finds the config in it or says so
        elif not path.is_absolute():
            if not (here / path).is_dir():
                raise InputError("--config-path", f"{value!r} is not an absolute path, and "
                                 "hydra looks for a relative one beside ssr_torch.app (as a "
                                 "module there when run as ssr-synth); give an absolute path, "
                                 "or add a directory with -cd DIR")
            primary = (here / path).resolve()
        elif not path.is_dir():
            raise InputError("--config-path", f"no directory {value!r}"
                             + (" (a file: -cn names the config)" if path.exists() else ""))
        else:
            primary = path
    dirs = [] if primary is None else [primary]
    value = _flag_value(argv, ("-cd", "--config-dir"))
    if value is not None:
        if not value or not Path(value).is_dir():
            raise InputError("--config-dir", f"no directory {value!r}")
        dirs.append(Path(value))
    value = _flag_value(argv, ("-cn", "--config-name"))
    if value == "":
        raise InputError("--config-name", "no config name given")
    name = "config" if value is None else value
    name = name[:-len(".yaml")] if name.endswith(".yaml") else name
    stored = f"{name}.yaml" in ConfigStore.instance().repo
    if primary is None or stored or any((d / f"{name}.yaml").is_file() for d in dirs):
        return
    there = sorted(p.stem for d in dirs for p in d.glob("*.yaml"))
    flag = "--config-name" if value is not None else "--config-path"
    raise InputError(flag, f"no config {name!r} in {', '.join(map(str, dirs))} "
                     f"(there: {', '.join(there) or 'none'})")


#: hydra's run modes, of which a command line may give one (hydra raised a ValueError)
_MODES = (("-r", "--run"), ("-m", "--multirun"), ("-c", "--cfg"), ("-i", "--info"),
          ("-sc", "--shell-completion"))


def _check_modes(argv: Sequence[str]) -> None:
    """At most one of hydra's run modes (``-m`` with ``--cfg`` was a stack trace).

    Raises:
        InputError: ``flags``, naming the modes given.
    """
    given = list(dict.fromkeys(names[1] for flag in _flags(argv) for names in _MODES
                               if flag in names))
    if len(given) > 1:
        raise InputError("flags", f"{' and '.join(given)} together: hydra runs one of --run, "
                         "--multirun, --cfg, --info and --shell-completion at a time")


#: where hydra's composition errors name the key: quoted and dotted, or a group's name
_ERROR_KEY = re.compile(r"Multiple values for (\w+)|'[~+]*([A-Za-z_]\w*\.[\w.]+)"
                        r"|(?:override|argument) [~+]*([A-Za-z_]\w*\.[\w.]+)")


def _check_composes(argv: Sequence[str]) -> None:
    """Compose a single run's config once before hydra does, so that what hydra would refuse
    after :func:`~ssr_torch.app.config.check_overrides` (a mapping for a list,
    ``~solver.tol``, ``+solver.tol=…`` for a key that exists, a comma list without ``-m``)
    and an interpolation that does not resolve (``${nope}``, text for a number) are one line
    naming the key and exit 2 instead of hydra's text (exit 1) or a stack trace. Not for sweeps
    (hydra composes each job) nor other config files (``-cn``, ``-cp``, ``-cd``).

    Raises:
        InputError: the key (or ``overrides``) and hydra's reason on one line.
    """
    if _is_sweep(argv) or any(f in _OTHER_CONFIGS + _PRINT_ONLY for f in _flags(argv)):
        return
    try:
        cfg = compose_config(_field_overrides(argv))
        try:  # interpolations as the run will read them (hydra's own resolve only in a run)
            OmegaConf.to_container(cfg, resolve=True)
        except OmegaConfBaseException as err:
            if "HydraConfig was not set" not in str(err):
                raise InputError(getattr(err, "full_key", None) or "overrides",
                                 str(err).strip().splitlines()[0]) from None
    except (HydraException, OmegaConfBaseException) as err:
        text = " ".join(line.strip() for line in str(err).splitlines() if line.strip())
        cause = err.__cause__
        key = getattr(cause, "full_key", None)
        if not key:
            m = _ERROR_KEY.search(text)
            key = next((g for g in m.groups() if g), "overrides") if m else "overrides"
        if cause is not None and str(cause).strip():
            text += ": " + str(cause).strip().splitlines()[0]
        raise InputError(key, text or type(err).__name__) from None


def main() -> None:
    """Console entry point ``ssr-synth`` (``-h``/``--help``: :func:`help_text`)."""
    try:
        args = check_overrides(sys.argv[1:])
        if {"-h", "--help"} & set(args):
            print(help_text(sys.argv[1:]))
            return
    except InputError as err:
        print(f"ssr-synth: error: {err}", file=sys.stderr)
        sys.exit(EXIT_INPUT)
    user = sys.argv[1:]
    sys.argv[1:] = args
    try:
        _check_modes(user)
        _check_config_flags(user)
        _check_composes(user)
        _check_output_dir(args)
    except InputError as err:
        print(f"ssr-synth: error: {err}", file=sys.stderr)
        sys.exit(EXIT_INPUT)
    if _is_sweep(sys.argv[1:]):
        # a sweep: a signal stops the job under way at its next check (the value iteration
        # or the Monte Carlo check; hydra's own files are never cut half-written), then the
        # sweep ends with the summary of the jobs done; a second signal stops at once
        with stop_on_signals():
            _hydra_main()
    else:
        _hydra_main()


if __name__ == "__main__":
    main()
