"""Composing the app's configuration: overrides do what a user types, unknown keys are refused."""

import pytest

from ssr_torch import InputError
from ssr_torch.builders import system_from_config
from ssr_torch.config import check_overrides, compose_config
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
