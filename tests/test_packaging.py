"""The package as a user installs it: a wheel (not editable) in a fresh virtual environment."""

import json
import subprocess
import sys
import tomllib
import venv
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def test_every_subpackage_is_listed_in_pyproject():
    listed = set(tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"])
    found = {".".join(p.parent.relative_to(ROOT).parts) for p in (ROOT / "ssr_torch").rglob("__init__.py")}
    assert found <= listed, f"add {sorted(found - listed)} to [tool.setuptools] packages"
    assert "ssr_torch.conf" in listed


def test_requires_python_agrees_with_stormpy():
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    assert project["requires-python"] == ">=3.11"  # stormpy 2.0 (the test extra) needs 3.11


@pytest.mark.slow
def test_wheel_installs_and_runs_the_case_study(tmp_path):
    dist = tmp_path / "dist"
    subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation",
                    "-q", "-w", str(dist), str(ROOT)], check=True, capture_output=True,
                   timeout=300, cwd=tmp_path)
    wheel = next(dist.glob("ssr_torch-*.whl"))
    env_dir = tmp_path / "venv"
    # the dependencies come from this interpreter's site-packages; ssr_torch from the wheel
    venv.create(env_dir, system_site_packages=True, with_pip=False)
    py = env_dir / "bin" / "python"
    subprocess.run([sys.executable, "-m", "pip", "--python", str(py), "install", "--no-deps",
                    "-q", str(wheel)], check=True, capture_output=True, timeout=300)
    work = tmp_path / "elsewhere"
    work.mkdir()
    where = subprocess.run([str(py), "-c", "import ssr_torch; print(ssr_torch.__file__)"],
                           capture_output=True, text=True, cwd=work, check=True).stdout
    assert str(env_dir) in where, where  # not the editable checkout
    out = work / "run"
    proc = subprocess.run([str(env_dir / "bin" / "ssr-synth"), f"hydra.run.dir={out}",
                           "grid.cells=[40,40]", "tracking.enabled=false"],
                          capture_output=True, text=True, cwd=work, timeout=300)
    assert proc.returncode == 0, proc.stderr
    res = json.loads((out / "result.json").read_text())
    assert res["grid_cells"] == [40, 40] and res["converged"]
    # at 40² ε = 3.5 swallows p1: the run says so before the iteration, and why the map is 0
    log = proc.stdout + proc.stderr
    assert "region 'p1'" in log and "0 everywhere" in log
    assert res["satisfaction_max"] == 0 and res["limits"]["mean_eps0"] > 0
