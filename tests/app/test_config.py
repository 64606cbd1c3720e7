"""Composing the app's configuration: overrides do what a user types, unknown keys are refused."""

import pytest

from ssr_torch import InputError
from ssr_torch.app.builders import system_from_config
from ssr_torch.app.config import check_overrides, compose_config
from ssr_torch.systems import LinearParametricSystem, NonlinearParametricSystem

GOAL = "{goal:{lo:[4,-4],hi:[10,0]}}"


@pytest.mark.parametrize("override, field, nearest", [
    ("grid.cell=[10,10]", "grid.cell", "grid.cells"),
    ("+grid.cell=[10,10]", "grid.cell", "grid.cells"),  # hydra's own hint would run silently
    ("solver.tolerance=1e-3", "solver.tolerance", None),
    ("sovler.tol=1", "sovler", "solver"),
    ("abstraction.eps=0.1", "abstraction.eps", "abstraction.eps2"),
    ("validate.trajectory=5", "validate.trajectory", "validate.trajectories"),
])
def test_unknown_keys_are_refused_with_the_nearest_name(override, field, nearest):
    with pytest.raises(InputError) as err:
        check_overrides([override])
    assert err.value.field == field
    assert (f"did you mean {nearest}?" in str(err.value)) == (nearest is not None)


def test_known_keys_groups_flags_and_hydra_pass_through():
    args = ["-m", "system=vanderpol", "hydra/launcher=joblib", "hydra.run.dir=x",
            "grid.cells=[10,10]", "--config-name", "config", "+solver.tol=1e-3",
            "system.theta_radius=0,0.03"]
    assert check_overrides(args) == args


def test_regions_are_replaced_not_merged():
    for form in (f"spec.regions={GOAL}", f"+spec.regions={GOAL}"):
        cfg = compose_config([form, "spec.formula=F goal"])
        assert set(cfg.spec.regions) == {"goal"}, form
    cfg = compose_config(["spec.regions.goal={lo:[0,0],hi:[1,1]}"])  # one more region
    assert set(cfg.spec.regions) == {"p1", "p2", "goal"}


def test_params_can_be_cleared_and_replaced():
    assert compose_config(["system=vanderpol", "system.params=null"]).system.params is None
    cfg = compose_config(["system=vanderpol", "system.params={tau:0.05}"])
    assert dict(cfg.system.params) == {"tau": 0.05}


def test_the_system_kind_is_explicit():
    assert isinstance(system_from_config(compose_config()), LinearParametricSystem)
    vdp = system_from_config(compose_config(["system=vanderpol", "system.name=anything"]))
    assert isinstance(vdp, NonlinearParametricSystem)
    for overrides, field in [(["system.kind=nonlinear"], "system.kind"),
                             (["system.kind=model"], "system.model"),
                             (["system.kind=model", "system.model=vanderpol"], "system.A")]:
        with pytest.raises(InputError) as err:
            system_from_config(compose_config(overrides))
        assert err.value.field == field


@pytest.mark.parametrize("override, nearest", [
    ("sytem=vanderpol", "system=…"), ("system=vanderpl", "system=vanderpol"),
    ("system=linear,vanderpl", "system=vanderpol")])
def test_group_typos_are_one_line_with_the_nearest_name(override, nearest):
    """Issue 26 (minor): a config group typo, or an option the group lacks, was hydra's
    multi-line error and exit 1."""
    with pytest.raises(InputError) as err:
        check_overrides([override])
    assert err.value.field == override.split("=")[0]
    assert f"did you mean {nearest}" in str(err.value) and "\n" not in str(err.value)


def test_group_choices_that_exist_pass():
    assert check_overrides(["system=bas4"]) == ["system=bas4"]
    assert check_overrides(["-m", "system=linear,vanderpol"]) == ["-m", "system=linear,vanderpol"]
    assert check_overrides(["system=choice(linear,vanderpol)"]) == \
        ["system=choice(linear,vanderpol)"]


@pytest.mark.parametrize("old, new", [
    ("abstraction.method=imdp", "certificate=ssr|imdp|best"),
    ("+abstraction.method=best", "certificate=ssr|imdp|best"),
    ("abstraction.imdp_method=sort", "certificate.backup"),
    ("abstraction.imdp_levels=4", "certificate.levels"),
    ("abstraction.imdp_mean_quantum=0.5", "certificate.mean_quantum"),
    ("solver.threads=2", "run.threads"),
    ("+solver.limits=false", "run.limits")])
def test_renamed_keys_are_refused_naming_the_new_one(old, new):
    """Issue 22 item 2: the interval MDP's knobs left ``abstraction``, the app's threads and
    limits left ``solver`` (for ``run``); an old name is one line that names its replacement
    (not a silent default, not hydra's multi-line error)."""
    with pytest.raises(InputError) as err:
        check_overrides([old])
    assert err.value.field == old.lstrip("+").split("=")[0]
    assert f"use {new}" in str(err.value) and "\n" not in str(err.value)


def test_the_certificate_group_and_a_case_study_default():
    """``certificate=…`` picks the method; a case study may default to another
    (anaesthesia: imdp) and the command line still wins; the knobs compose beside it."""
    from ssr_torch.app.builders import certificate_from_config
    from ssr_torch.methods import IMDP, SSR, Best

    def method(*overrides):
        return certificate_from_config(compose_config(list(overrides)))

    assert type(method()) is SSR
    assert type(method("system=anaesthesia")) is IMDP
    assert type(method("system=anaesthesia", "certificate=ssr")) is SSR
    best = method("certificate=best", "certificate.backup=sort", "certificate.levels=4")
    assert type(best) is Best and best.imdp.options.backup == "sort"
    assert best.imdp.options.levels == 4
    with pytest.raises(InputError) as err:
        method("certificate.backup=fastest")
    assert err.value.field == "certificate.backup"


def test_solver_holds_only_kernel_and_iteration_options_and_run_the_apps():
    """Certificates as peers, item 1: ``solver.*`` is what the library's kernels and iterations
    read; the app's threads and limits are ``run.*``, checked with one line naming the field."""
    import dataclasses

    from ssr_torch.app.config import RunConfig
    from ssr_torch.options import SolverOptions

    assert {f.name for f in dataclasses.fields(SolverOptions)} == {
        "backend", "tol", "max_iter", "device", "dtype", "window_mass", "snap", "conv_method",
        "memory_budget", "progress", "time_budget", "extrapolate"}
    cfg = compose_config(["run.threads=1", "run.limits=false"])
    assert cfg.run.threads == 1 and cfg.run.limits is False
    assert compose_config([]).run.threads is None and compose_config([]).run.limits is True
    for bad in (0, -2):
        with pytest.raises(InputError) as err:
            RunConfig(threads=bad)
        assert err.value.field == "run.threads" and "\n" not in str(err.value)


def test_the_old_names_of_the_ssr_options_still_work():
    """``AbstractionOptions`` is the old name of ``SsrOptions`` (an alias, not in __all__)."""
    import ssr_torch
    from ssr_torch.options import AbstractionOptions, SsrOptions
    from ssr_torch.pipeline import AbstractionOptions as from_pipeline

    assert AbstractionOptions is SsrOptions and from_pipeline is SsrOptions
    assert ssr_torch.AbstractionOptions is SsrOptions
    assert "SsrOptions" in ssr_torch.__all__ and "AbstractionOptions" not in ssr_torch.__all__


def test_a_saved_config_with_the_old_solver_fields_still_validates():
    """``ssr-validate`` of a run saved before ``run.*`` existed: its ``solver.threads`` and
    ``solver.limits`` move to ``run`` (neither enters the certificate) and the options classes
    take the config."""
    from omegaconf import OmegaConf

    from ssr_torch.app.builders import certificate_from_config
    from ssr_torch.app.validate import upgrade_saved_config

    cfg = OmegaConf.create(OmegaConf.to_container(compose_config([]), resolve=False))
    del cfg["run"]
    cfg.solver.threads, cfg.solver.limits = 2, False
    upgrade_saved_config(cfg)
    assert "threads" not in cfg.solver and "limits" not in cfg.solver
    assert cfg.run.threads == 2 and cfg.run.limits is False
    assert certificate_from_config(cfg).solver.backend == "exact"
    upgrade_saved_config(cfg)  # a current config is left as it is
    assert cfg.run.threads == 2


def test_the_input_box_of_the_levels_narrows_the_system_and_is_checked():
    """``grid.input_lo``/``input_hi`` spread the finite inputs over a sub-box of U (each bound
    on its own); a box outside U, of the wrong length or upside down is refused by field."""
    import numpy as np

    from ssr_torch.app.builders import uncertainty_from_config
    from ssr_torch.grid import input_levels

    base = uncertainty_from_config(compose_config(["system=bas4"]))[0]
    assert base.input_lo.tolist() == [15.0] and base.input_hi.tolist() == [22.0]
    s = uncertainty_from_config(compose_config(["system=bas4", "grid.input_lo=[17.5]",
                                                "grid.input_hi=[20.5]"]))[0]
    assert s.input_lo.tolist() == [17.5] and s.input_hi.tolist() == [20.5]
    assert np.allclose(input_levels(s.input_lo, s.input_hi, 4).ravel(), [17.5, 18.5, 19.5, 20.5])
    half = uncertainty_from_config(compose_config(["system=bas4", "grid.input_hi=[19]"]))[0]
    assert half.input_lo.tolist() == [15.0] and half.input_hi.tolist() == [19.0]
    for overrides, field in [(["grid.input_lo=[14]"], "grid.input_lo"),
                             (["grid.input_hi=[23]"], "grid.input_hi"),
                             (["grid.input_lo=[16,17]"], "grid.input_lo"),
                             (["grid.input_lo=[20]", "grid.input_hi=[18]"], "grid.input_lo"),
                             (["grid.input_hi=[nan]"], "grid.input_hi"),
                             (["grid.input_lo=[[17.5]]"], "grid.input_lo"),
                             (["grid.input_hi=[true]"], "grid.input_hi")]:
        with pytest.raises(InputError) as err:
            uncertainty_from_config(compose_config(["system=bas4"] + overrides))
        assert err.value.field == field, overrides
