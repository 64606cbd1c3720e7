"""Every shipped config (conf/system/*.yaml) certifies something by default, or says why not.

The issue: ``system=integrator2`` certified 0 everywhere by default, and its warning suggested a
smaller ε2 that was then refused. So, per file of conf/system/:

- the default run (its own grid, certificate and solver knobs; only validation, tracking, the
  progress bar and the ``limits`` diagnostics off, none of which changes the certificate)
  certifies a positive bound somewhere: ``satisfaction_max > 0``;
- a default measured slower than ``MAX_DEFAULT_SECONDS`` (25 s at load ~5) runs here on a
  smaller grid (``REDUCED``: the same certificate and knobs, only ``grid.cells``); the default
  itself was measured (``DEFAULT_SECONDS``; docs/benchmarks.md: the shipped defaults);
- a config that genuinely cannot certify anything at an affordable size says so in its header:
  a comment line ``# no certificate: <why>`` among the leading comment lines; its run must
  then give 0, and its final warning must not suggest ``abstraction.eps2``.

A config added to conf/system/ later is picked up by the parametrisation; the fast test
:func:`test_every_shipped_config_is_measured` fails until its default has been measured and
recorded in ``DEFAULT_SECONDS`` (and, if slower than 25 s, given a ``REDUCED`` grid).
"""

import json
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
CONFIGS = sorted(p.stem for p in (ROOT / "conf" / "system").glob("*.yaml"))

#: seconds of the default run (``ssr-synth system=NAME validate.enabled=false
#: tracking.enabled=false solver.progress=false``), measured 2026-12-21 at commit 65dcfa9 on the
#: 2-core CPU at load average 4.6–5.8 from other jobs (docs/benchmarks.md: the shipped defaults, with each
#: run's load); all but ``linear`` run here on a smaller grid
DEFAULT_SECONDS = {
    "anaesthesia": 68.9,
    "bas4": 51.1,
    "integrator2": 35.5,
    "integrator3": 79.8,
    "integrator4": 168.9,
    "linear": 20.9,
    "vanderpol": 202.0,
    # issue 24, measured 2026-12-24 at commit 8d8db0b + the configs, load 1.5–1.8
    "integrator5": 23.7,  # 2026-12-24, commit 25b1b3e + the config, load 1.3
    "package_delivery": 25.1,
    "patrol_robot": 5.3,
    "vanderpol_arch": 59.4,
    "bas7": 3.0,  # issue 25, 2026-12-24, commit 4df3034 + the reduction, load 1.0
    "vanderpol_2020": 11.1,  # issue 24, 2026-12-24, commit 58311b4 + recurrence, load 1.4
    # issue 24, the open-loop bound on the slice, 2026-12-24, commit d7b0aea + openloop, load 1.0
    "integrator6": 12.4,
    "integrator7": 13.3,
    "integrator10": 12.7,  # 2026-12-24, commit 668de8d + the config, load 1.4
    "integrator20": 24.2,
    # issue 24, SReachTools' anaesthesia, 2026-12-24, commit 57d616e + the gain, load 0.7
    "anaesthesia_input_noise": 14.7,
}

#: defaults over 25 s: the same config on a smaller grid (nothing else changed), each the
#: smallest tried that still certifies something: the IMDP of the chain gives 0 at 8⁴ (10⁴:
#: 0.21), BAS at 20·20·8·8 only 0.002 (30·30·8·8: 0.076); seconds of the command, load 4–5
REDUCED = {
    "anaesthesia": ["grid.cells=[10,10,10]"],  # 14 s, max 0.027
    "bas4": ["grid.cells=[30,30,8,8]"],  # 5 s, max 0.076
    "integrator2": ["grid.cells=[30,30]"],  # 7 s, max 1
    "integrator3": ["grid.cells=[14,14,14]"],  # 16 s, max 0.94
    "integrator4": ["grid.cells=[10,10,10,10]"],  # 43 s, max 0.21
    "vanderpol": ["grid.cells=[100,100]"],  # 13 s, max 1
    "package_delivery": ["grid.cells=[24,24]"],  # 23 s at load 1.1, max 1
    "vanderpol_arch": ["grid.cells=[60,60]"],  # 18 s at load 1.8, max 1 (40²: 0)
    # the open loop's slice (cells only where reported): fewer cells, the same rows
    "integrator10": ["grid.cells=[100,100,1,1,1,1,1,1,1,1]"],
    "integrator20": ["grid.cells=[100,100" + ",1" * 18 + "]"],
}

#: a default measured slower than this (at load ~5: the idle machine is several times faster)
#: must have a REDUCED grid; the others run here as shipped
MAX_DEFAULT_SECONDS = 25.0

#: what the test turns off: none of it enters the certificate
QUIET = ["validate.enabled=false", "tracking.enabled=false", "solver.progress=false",
         "run.limits=false"]


def header(name: str) -> list:
    """The leading comment lines of conf/system/NAME.yaml (hydra reads ``# @package`` there)."""
    lines = []
    for line in (ROOT / "conf" / "system" / f"{name}.yaml").read_text().splitlines():
        if not line.startswith("#"):
            break
        lines.append(line)
    return lines


def no_certificate(name: str):
    """The config's one-line reason why its default certifies nothing, or None."""
    for line in header(name):
        m = re.match(r"#\s*no certificate:\s*(.+)", line)
        if m:
            return m.group(1).strip()
    return None


def test_configs_are_found():
    assert {"linear", "vanderpol", "integrator2", "bas4"} <= set(CONFIGS)


@pytest.mark.parametrize("name", CONFIGS)
def test_every_shipped_config_is_measured(name):
    """A new config fails here until its default run has been measured (DEFAULT_SECONDS) and,
    if slow, given a reduced grid; a reduced grid changes nothing but ``grid.cells``; the first
    line after ``# @package`` describes the config."""
    assert name in DEFAULT_SECONDS, (
        f"conf/system/{name}.yaml: run `ssr-synth system={name} validate.enabled=false "
        f"tracking.enabled=false`, check satisfaction_max > 0 in result.json (or add a "
        f"'# no certificate: <why>' header line) and record its seconds in DEFAULT_SECONDS")
    seconds = DEFAULT_SECONDS[name]
    assert seconds is not None and seconds > 0
    if seconds > MAX_DEFAULT_SECONDS:
        assert name in REDUCED, f"{name}: the default takes {seconds} s; give it a reduced grid"
    for o in REDUCED.get(name, []):
        assert o.startswith("grid.cells="), o
    lines = header(name)
    assert lines and lines[0].strip() == "# @package _global_"
    assert len(lines) >= 2 and len(lines[1]) > 10, f"{name}: describe the config in its header"
    assert set(REDUCED) <= set(CONFIGS) and set(DEFAULT_SECONDS) <= set(CONFIGS)


@pytest.mark.slow
@pytest.mark.parametrize("name", CONFIGS)
def test_shipped_config_certifies_something(tmp_path, name):
    """The default (or, where that takes > 20 s, the same config on a reduced grid) certifies a
    positive bound somewhere, or the config declares why it cannot and its warning does not
    point at ε2."""
    import logging

    from ssr_torch.app.config import compose_config
    from ssr_torch.app.runner import run

    cfg = compose_config([f"system={name}"] + QUIET + REDUCED.get(name, []))
    records = []
    handler = logging.Handler()
    handler.emit = records.append
    logger = logging.getLogger("ssr_torch")
    logger.addHandler(handler)
    try:
        run(cfg, tmp_path / "run")
    finally:
        logger.removeHandler(handler)
    res = json.loads((tmp_path / "run" / "result.json").read_text())
    assert res["certified"] is True
    assert res["method"] == cfg.certificate.method
    why = no_certificate(name)
    if why is None:
        assert res["satisfaction_max"] > 0, (
            f"{name}: the default certifies 0 everywhere; change its grid/solver/certificate "
            f"knobs or add '# no certificate: <why>' to its header")
        assert 0 < res["satisfaction_mean"] <= res["satisfaction_max"] <= 1
    else:
        assert res["satisfaction_max"] == 0, f"{name} declares '{why}' but certifies something"
        warnings = [r.getMessage() for r in records if r.levelno >= logging.WARNING]
        assert warnings and not any("abstraction.eps2" in w for w in warnings[-1:])


@pytest.mark.parametrize("name", CONFIGS)
def test_shipped_config_runs_ssr_and_best_on_its_default_grid(name):
    """``certificate=ssr`` or ``best`` on a config's own grid is not refused: its
    ``abstraction.eps2`` is at least the grid's rounding error r + r_s in the output
    (stage 2, DESIGN §3: the check the pipeline makes before any kernel; package_delivery's
    0.2 at 48² was refused, 0.354 needed). ε2 = null (the δ2 = 0 search of LTI models) is
    not checked here."""
    from ssr_torch.app.builders import plain, problem_from_config
    from ssr_torch.app.config import compose_config
    from ssr_torch.errors import InputError
    from ssr_torch.options import SolverOptions
    from ssr_torch.similarity import relation_metric, stage2_nonlinear_rho

    cfg = compose_config([f"system={name}", "certificate=ssr"] + QUIET)
    if cfg.abstraction.eps2 is None:
        pytest.skip("ε2 = null: the δ2 = 0 search")
    problem = problem_from_config(cfg)
    D = plain(cfg.abstraction.relation_D)
    Q = None if D is None else relation_metric(problem.system.noise.chol, D)[0]
    snap = SolverOptions(backend=cfg.solver.backend, snap=cfg.solver.snap).snap_order
    try:
        radii = stage2_nonlinear_rho(problem.system, problem.grid, cfg.abstraction.eps2, Q=Q,
                                     snap=snap)
    except InputError as err:
        pytest.fail(f"conf/system/{name}.yaml: certificate=ssr is refused on its grid: {err}")
    assert radii.eps2 == cfg.abstraction.eps2 and radii.rho >= radii.r + radii.r_s
