"""The scripts of examples/ run and what they print holds: each certified bound at x0 is below
a Clopper–Pearson upper confidence bound on its own closed loops' success frequency, best-of
is at least either certificate, and the own model is certified."""

import importlib.util
from pathlib import Path

import pytest

from ssr_torch.refinement import clopper_pearson_upper

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"
LOOPS = 2000  # closed loops per example (as the scripts simulate them)


def load(name: str):
    spec = importlib.util.spec_from_file_location(name, EXAMPLES / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def below_closed_loops(bound: float, simulated: float, alpha: float = 1e-3) -> bool:
    return bound <= clopper_pearson_upper(round(simulated * LOOPS), LOOPS, alpha)


@pytest.mark.slow
def test_compare_certificates():
    out = load("compare_certificates").main(cells=24)
    assert set(out) == {"ssr", "imdp", "best"}
    for name, r in out.items():
        assert 0 <= r["at_x0"] <= 1 and below_closed_loops(r["at_x0"], r["simulated"]), name
    assert out["best"]["mean"] >= max(out["ssr"]["mean"], out["imdp"]["mean"]) - 1e-12
    assert out["imdp"]["mean"] > 0.5  # not a vacuous map


@pytest.mark.slow
def test_own_model():
    r = load("own_model").main(cells=20)
    assert r["certified"] is True and r["at_x0"] > 0
    assert below_closed_loops(r["at_x0"], r["simulated"])


def test_the_closed_loop_check_can_fail():
    assert not below_closed_loops(0.9, 0.5) and below_closed_loops(0.5, 0.5)


@pytest.mark.slow
def test_learned_theta():
    r = load("learned_theta").main(cells=24)
    assert r["contains"] and r["at_x0"] > 0  # Θ̂ holds θ* here (95 %, seed 0)
    assert below_closed_loops(r["at_x0"], r["simulated"])


@pytest.mark.slow
def test_arch_benchmark():
    r = load("arch_benchmark").main(cells=30)
    assert r["method"] == "imdp" and r["at_x0"] > 0.9  # the config's certificate, not vacuous
    assert below_closed_loops(r["at_x0"], r["simulated"])
