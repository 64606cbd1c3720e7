"""``ssr-learn``: Θ̂ from a transitions file, or transitions simulated from a model (DESIGN §11;
the mathematics is :mod:`ssr_torch.learn`).
"""

from __future__ import annotations

import argparse
import json
import math
import re
import shlex
import sys
from pathlib import Path
from typing import List, Optional, Sequence, Tuple

import numpy as np

from ..errors import EXIT_INPUT, InputError
from ..learn import (Estimate, Transitions, confidence_record, confidence_set, fit,
                     read_transitions, simulate_transitions, write_transitions)
from ..systems import ParameterSet

__all__ = ["main"]


#: the ``ssr-learn`` argument that sets each field that learn's errors name
_CLI_NAMES = {"system.theta_data": "DATA", "system.theta_confidence": "--alpha",
              "system.theta_radius_kind": "--kind", "system.theta_lambda": "--lam",
              "system.theta_prior_center": "--prior-center",
              "system.theta_prior_radius": "--prior-radius", "theta_star": "--theta-star",
              "n": "--n", "trajectory_length": "--trajectory-length"}
#: a hydra override: ``key=value``, ``+key=value``, ``++key=value``, ``~key``, ``~key=value``
_OVERRIDE = re.compile(r"(?:[+~]{0,2}[A-Za-z_][\w.@/-]*=.*|~[A-Za-z_][\w.@/-]*)", re.S)


def _overrides_help() -> str:
    """The epilog shared by ``ssr-learn`` and its subcommands: the overrides, with examples."""
    import textwrap

    from .config import config_groups

    systems = textwrap.fill(f"a case study, NAME one of {', '.join(config_groups()['system'])} "
                            "(default: linear)", 79, initial_indent=" " * 23,
                            subsequent_indent=" " * 23).lstrip()
    return (
        "overrides, in any position, pick the system as for ssr-synth:\n"
        f"  system=NAME          {systems}\n"
        "  section.field=VALUE  one field, e.g. system.noise_cov=[[0.1,0],[0,0.1]] or\n"
        "                       grid.lo=[-2,-2] (ssr-synth --help lists them all)\n"
        "θ can be learned for models linear in θ: linear systems and the registered models\n"
        "that declare theta_linear (vanderpol). A DATA path that looks like key=value goes\n"
        "after --.\n\n"
        "examples:\n"
        "  ssr-learn simulate --theta-star 1.1 --n 1000 --out data.csv system=vanderpol\n"
        "  ssr-learn fit data.csv --alpha 0.05 0.01 system=vanderpol\n"
        "  ssr-synth system=vanderpol system.theta_data=data.csv "
        "'system.theta_confidence=[0.95,0.99]'")


class _Parser(argparse.ArgumentParser):
    """An argument parser whose usage errors are one line on stderr (exit status 2)."""

    def error(self, message: str):  # noqa: D102 (argparse's hook)
        self.exit(EXIT_INPUT, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def _parser() -> Tuple[argparse.ArgumentParser, set]:
    """(the ``ssr-learn`` parser, the option strings that take exactly one value)."""
    fmt = argparse.RawDescriptionHelpFormatter
    epilog = _overrides_help()
    ap = _Parser(prog="ssr-learn", epilog=epilog, formatter_class=fmt, allow_abbrev=False,
                 description="Learn the parameter set Θ from data: a least-squares θ̂ and "
                 "confidence ellipsoids Θ̂ ∋ θ* (DESIGN §11).")
    sub = ap.add_subparsers(dest="cmd", required=True, metavar="{fit,simulate}")
    f = sub.add_parser(
        "fit", help="confidence sets Θ̂ for θ from recorded transitions", epilog=epilog,
        formatter_class=fmt, allow_abbrev=False, description=(
            "Fit θ̂ by least squares to recorded transitions and print, per confidence level\n"
            "1 − α, the confidence set Θ̂ ∋ θ* (an ellipsoid: centre θ0, radius, half-widths\n"
            "along the axes). --json prints the machine-readable record instead."))
    f.add_argument("data", metavar="DATA", help="the transitions: CSV or NPZ with columns "
                   "x0..,u0..,x0_next.. (one-step transitions) or t,x0..,u0.. (trajectories)")
    f.add_argument("--alpha", type=float, nargs="+", default=[0.05], metavar="ALPHA",
                   help="one or more α: Θ̂ holds θ* with probability ≥ 1 − α over the data "
                   "(default: 0.05)")
    f.add_argument("--kind", choices=["chi2", "martingale"], default=None,
                   help="the radius: chi2 (exact for independent one-step transitions) or "
                   "martingale (valid along trajectories; needs --prior-radius); default: "
                   "chi2 for one-step transitions, martingale for trajectories")
    f.add_argument("--lam", type=float, default=None, metavar="λ",
                   help="martingale: the regulariser λ > 0 towards --prior-center (default: 1)")
    f.add_argument("--prior-center", type=float, nargs="+", default=None, metavar="θp",
                   help="martingale: the prior centre θ_p, one number per parameter "
                   "(default: zeros)")
    f.add_argument("--prior-radius", type=float, default=None, metavar="S",
                   help="martingale: the assumed bound S ≥ ‖θ* − θ_p‖₂ (required there)")
    f.add_argument("--json", action="store_true",
                   help="print the machine-readable JSON record instead of the summary")
    f.add_argument("--out", default=None, metavar="FILE",
                   help="also write the JSON record to FILE (ssr_torch.learn.theta_set_from_record "
                   "reads it)")
    s = sub.add_parser(
        "simulate", help="record transitions of a case study at a true θ*", epilog=epilog,
        formatter_class=fmt, allow_abbrev=False, description=(
            "Record transitions x⁺ = f(x, u; θ*) + w of the chosen system at a given θ*, with\n"
            "states (with --trajectory-length: initial states) drawn uniformly over its grid\n"
            "[grid.lo, grid.hi] and inputs uniformly over [system.input_lo, system.input_hi],\n"
            "to try ssr-learn fit on data whose θ* is known."))
    s.add_argument("--theta-star", type=float, nargs="+", required=True, metavar="θ",
                   help="the true parameter θ*, one number per parameter of the system's Θ")
    s.add_argument("--n", type=int, required=True, help="the number of transitions to record")
    s.add_argument("--out", required=True, metavar="FILE",
                   help="the file to write: NPZ for a .npz suffix, CSV otherwise")
    s.add_argument("--seed", type=int, default=0, help="the random seed (default: 0)")
    s.add_argument("--trajectory-length", type=int, default=None, metavar="T",
                   help="record trajectories of T steps from random initial states (rows "
                   "t,x0..,u0..; fit then uses the martingale radius) instead of independent "
                   "one-step transitions (the default)")
    one_value = {opt for p in (f, s) for a in p._actions if a.nargs is None
                 for opt in a.option_strings}
    return ap, one_value


def _split_argv(argv: Sequence[str], one_value: set) -> Tuple[List[str], List[str]]:
    """(arguments for argparse, hydra overrides): a token that looks like an override
    (``key=value``, ``+key=value``, ``~key``) is one wherever it stands, unless it is the value
    of an option that takes one (``--out a=b.csv``), names an existing file, or follows ``--``."""
    rest: List[str] = []
    overrides: List[str] = []
    value_next = False
    for i, tok in enumerate(argv):
        if tok == "--":
            rest += argv[i:]
            break
        if value_next or tok.startswith("-") or not _OVERRIDE.fullmatch(tok) or _is_file(tok):
            rest.append(tok)
            value_next = not value_next and tok in one_value
        else:
            overrides.append(tok)
    return rest, overrides


def _is_file(name: str) -> bool:
    """Whether ``name`` names an existing file or directory (False for an impossible name)."""
    try:
        return Path(name).exists()
    except (OSError, ValueError):  # e.g. a name longer than the file system allows
        return False


def _system(overrides: Sequence[str]):
    """(config, system) of the overrides, as ``ssr-synth`` composes them; refuses the fields
    that ``ssr-learn``'s own arguments set, and reports hydra's composition errors as
    :class:`InputError` (one line)."""
    from hydra.errors import HydraException
    from omegaconf.errors import OmegaConfBaseException

    from .builders import system_from_config
    from .config import compose_config

    for o in overrides:
        key = o.lstrip("+~").partition("=")[0]
        if key in _CLI_NAMES and key.startswith("system."):
            raise InputError(key, f"ssr-learn takes this from {_CLI_NAMES[key]}, not from an "
                             "override (the override is for ssr-synth)")
    try:
        cfg = compose_config(overrides)
    except (HydraException, OmegaConfBaseException) as err:
        raise _bad_override(overrides, err) from None
    return cfg, system_from_config(cfg)


def _bad_override(overrides: Sequence[str], err: Exception) -> InputError:
    """Hydra's composition error as one line naming the override it refused (the one its
    message names, or the first that does not parse) and hydra's reason."""
    from hydra.core.override_parser.overrides_parser import OverridesParser
    from hydra.errors import HydraException

    def first(e) -> str:
        return str(e).strip().splitlines()[0] if e is not None and str(e).strip() else ""

    msg = str(err)
    culprit = next((o for o in overrides if re.search(r"(?<![\w.])" + re.escape(o) + r"(?!\w)",
                                                      msg)), None)
    if culprit is None:
        parser = OverridesParser.create()
        for o in overrides:
            try:
                parser.parse_override(o)
            except HydraException:
                culprit = o
                break
    reason = (first(err.__cause__) if culprit and err.__cause__ else "") or first(err)
    return InputError(culprit or "overrides", reason or type(err).__name__)


def _vec(a) -> str:
    """A vector as ``[1.2, -0.03]`` (6 significant digits)."""
    return "[" + ", ".join(f"{float(v):.6g}" for v in np.ravel(a)) + "]"


def _describe_set(ts: ParameterSet, shape: str = "M") -> List[str]:
    """Lines that describe Θ̂: an ellipsoid by centre, radius, shape matrix (named ``shape``,
    e.g. ``M`` or ``V = M + λI``) and half-widths; a box or polytope by its bounding box."""
    if ts.kind != "ellipsoid":
        c, half = (ts.lo + ts.hi) / 2, (ts.hi - ts.lo) / 2
        return [f"  centre {_vec(c)}, half-widths {_vec(half)}",
                f"  bounding box {_vec(ts.lo)} … {_vec(ts.hi)}"]
    name = shape.split(" ", 1)[0]
    half = np.sqrt(ts.radius2 * np.diag(np.linalg.inv(ts.shape)))
    return [f"  centre θ0 = {_vec(ts.center)}",
            f"  radius r = {math.sqrt(ts.radius2):.6g} (r² = {ts.radius2:.6g}): "
            f"Θ̂ = {{θ : (θ − θ0)ᵀ {name} (θ − θ0) ≤ r²}}",
            f"  {shape} = [" + ", ".join(_vec(row) for row in ts.shape) + "]",
            f"  half-widths {_vec(half)} (per axis: Θ̂ lies within θ0 ± these)",
            f"  bounding box {_vec(ts.center - half)} … {_vec(ts.center + half)}"]


def _fit_summary(est: Estimate, sets: Sequence[ParameterSet], alphas: Sequence[float],
                 kind: str, system_name: str, synth: str) -> str:
    """The readable report of ``ssr-learn fit``: the data and θ̂, then per confidence level
    its set Θ̂; ``synth`` is the ``ssr-synth`` command line that certifies on it."""
    what = "transitions along trajectories" if est.trajectory else "one-step transitions"
    p = est.theta_hat.shape[0]
    out = [f"θ̂ from {est.source}: {est.n} {what}, system {system_name} ({p} parameter"
           f"{'s' if p > 1 else ''})",
           f"  θ̂ = {_vec(est.theta_hat)}",
           f"  residual per degree of freedom {est.rss / max(1, est.dof):.4g} (≈ 1 when the "
           "noise covariance Σ is right)"]
    shape = "V = M + λI" if kind == "martingale" else "M"  # M: the information Σ GᵀΣ⁻¹G
    for ts, a in zip(sets, alphas):
        out += ["", f"{100 * (1 - a):g}% confidence set Θ̂ (α = {a:g}; {kind} radius, "
                    f"{ts.kind}):"] + _describe_set(ts, shape)
    out += ["", "With probability ≥ 1 − α over the data, θ* ∈ Θ̂ (--json: the certificate's "
                "wording).", "Certify a controller on it:", f"  {synth}"]
    return "\n".join(out)


def _synth_command(args, overrides: Sequence[str], kind: str) -> str:
    """The ``ssr-synth`` command line that learns the same Θ̂ from the same file."""
    def num(v: float) -> str:
        return f"{v:.12g}"  # 1 − 0.07 as 0.93, not 0.9299999999999999

    conf = [num(1.0 - a) for a in args.alpha]
    conf_text = conf[0] if len(conf) == 1 else "[" + ",".join(conf) + "]"
    words = ["ssr-synth", *overrides, f"system.theta_data={args.data}",
             f"system.theta_confidence={conf_text}"]
    if args.kind:
        words.append(f"system.theta_radius_kind={kind}")
    if kind == "martingale":
        if args.lam is not None:
            words.append(f"system.theta_lambda={num(args.lam)}")
        if args.prior_center is not None:
            words.append("system.theta_prior_center=["
                         + ",".join(num(c) for c in args.prior_center) + "]")
        if args.prior_radius is not None:
            words.append(f"system.theta_prior_radius={num(args.prior_radius)}")
    return " ".join(shlex.quote(w) for w in words)


def _write(path: str, text: str) -> None:
    """Write ``text`` (UTF-8) to ``path``; an unwritable path is an InputError of --out."""
    try:
        Path(path).write_text(text, encoding="utf-8")
    except OSError as err:
        raise InputError("--out", f"{path}: cannot write: {err.strerror or err}") from None


def _fit(args, overrides: Sequence[str], cfg, system) -> int:
    """``ssr-learn fit``: the summary (or ``--json``) on stdout, the JSON also to ``--out``."""
    data = read_transitions(args.data, system.state_dim, system.input_dim)
    est = fit(data, system)
    kind = args.kind or ("martingale" if data.trajectory else "chi2")
    p = est.theta_hat.shape[0]
    if args.prior_center is not None and len(args.prior_center) != p:
        raise InputError("system.theta_prior_center", f"needs {p} number{'s' if p > 1 else ''} "
                         f"(one per parameter), got {len(args.prior_center)}")
    if kind == "chi2":
        unused = [o for o, v in (("--lam", args.lam), ("--prior-center", args.prior_center),
                                 ("--prior-radius", args.prior_radius)) if v is not None]
        if unused:
            print(f"ssr-learn: note: {', '.join(unused)} only enter the martingale radius; this "
                  "fit uses chi2 (--kind martingale to use them)", file=sys.stderr)
    lam = 1.0 if args.lam is None else args.lam
    sets = [confidence_set(est, a, kind, lam=lam, prior_center=args.prior_center,
                           prior_radius=args.prior_radius) for a in args.alpha]
    record = {"sets": [confidence_record(est, ts, a, kind) for ts, a in zip(sets, args.alpha)]}
    text = json.dumps(record, indent=2, ensure_ascii=False)
    if args.out:
        _write(args.out, text + "\n")
    if args.json:
        print(text)
    else:
        print(_fit_summary(est, sets, args.alpha, kind, str(cfg.system.name),
                           _synth_command(args, overrides, kind)))
        if args.out:
            print(f"(the JSON record is in {args.out})")
    return 0


def _simulate(args, cfg, system) -> int:
    """``ssr-learn simulate``: transitions at θ* written to ``--out``."""
    if args.trajectory_length is not None and args.trajectory_length < 1:
        raise InputError("--trajectory-length", f"must be a positive number of steps, got "
                         f"{args.trajectory_length}")
    data, traj = simulate_transitions(system, args.theta_star, args.n, list(cfg.grid.lo),
                                      list(cfg.grid.hi), seed=args.seed,
                                      trajectory_length=args.trajectory_length)
    try:
        if traj is None:
            write_transitions(args.out, data)
        else:
            X, Uu, t = traj
            write_transitions(args.out, Transitions(X, Uu, X), t)
    except OSError as err:
        raise InputError("--out", f"{args.out}: cannot write: {err.strerror or err}") from None
    print(f"wrote {data.size} transitions to {args.out}")
    return 0


def main(argv: Optional[Sequence[str]] = None) -> int:
    """``ssr-learn fit DATA [options] [overrides]`` and ``ssr-learn simulate [options]
    [overrides]`` (overrides, in any position, pick the system as for ``ssr-synth``, e.g.
    ``system=vanderpol``). Returns the exit status: 0, or 2 for bad input (one line on stderr
    naming the argument: ``ssr-learn: --prior-radius: …``, or the override)."""
    parser, one_value = _parser()
    rest, overrides = _split_argv(list(sys.argv[1:] if argv is None else argv), one_value)
    args = parser.parse_args(rest)
    try:
        cfg, system = _system(overrides)
    except InputError as err:  # an override: named as the user typed it
        print(f"ssr-learn: {err}", file=sys.stderr)
        return EXIT_INPUT
    try:
        if args.cmd == "simulate":
            return _simulate(args, cfg, system)
        return _fit(args, overrides, cfg, system)
    except InputError as err:  # a field that an argument of ssr-learn sets: named as that
        print(f"ssr-learn: {_CLI_NAMES.get(err.field, err.field)}: {err.reason}", file=sys.stderr)
        return EXIT_INPUT


if __name__ == "__main__":
    sys.exit(main())
