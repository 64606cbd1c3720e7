"""The package as a user installs it: a wheel (not editable) in a fresh virtual environment."""

import json
import site
import subprocess
import sys
import sysconfig
import tomllib
import venv
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _dependency_dirs() -> list[str]:
    """The running interpreter's site-packages (venv or system, user site included), where the
    dependencies are; not the checkout."""
    dirs = list(site.getsitepackages())
    if site.ENABLE_USER_SITE:
        dirs.append(site.getusersitepackages())
    dirs += [sysconfig.get_paths()[k] for k in ("purelib", "platlib")]
    out = []
    for d in dirs:
        p = Path(d).resolve()
        if p.is_dir() and p != ROOT and ROOT not in p.parents and str(p) not in out:
            out.append(str(p))
    return out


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
    # ssr_torch from the wheel; the dependencies from this interpreter's site-packages, named in
    # a .pth file. Not system_site_packages=True: from inside a venv that would give the *base*
    # interpreter's site-packages (no torch there). A .pth file's plain lines are only added to
    # sys.path, the .pth files in those dirs are not run, so the checkout's editable hook is not
    # loaded either (it would find ssr_torch.conf in the checkout when the wheel lacks it).
    venv.create(env_dir, system_site_packages=False, with_pip=False)
    py = env_dir / "bin" / "python"
    env_site = subprocess.run([str(py), "-c",
                               "import sysconfig; print(sysconfig.get_path('purelib'))"],
                              capture_output=True, text=True, check=True).stdout.strip()
    deps = _dependency_dirs()
    assert deps, "no site-packages found for the running interpreter"
    (Path(env_site) / "_ssr_test_deps.pth").write_text("".join(d + "\n" for d in deps))
    proc = subprocess.run([sys.executable, "-m", "pip", "--python", str(py), "install", "--no-deps",
                           "--no-index", "-q", str(wheel)], capture_output=True, text=True,
                          timeout=300)
    assert proc.returncode == 0, proc.stderr
    work = tmp_path / "elsewhere"
    work.mkdir()
    proc = subprocess.run([str(py), "-c", "import ssr_torch, ssr_torch.app.config as c; "
                           "print(ssr_torch.__file__); print(c.CONF_DIR)"],
                          capture_output=True, text=True, cwd=work)
    assert proc.returncode == 0, proc.stderr  # e.g. torch missing, or conf/ not in the wheel
    pkg, conf = proc.stdout.split()
    # not the editable checkout: the package and its configs from the wheel
    assert str(env_dir) in pkg and str(env_dir.resolve()) in conf, proc.stdout
    assert (env_dir / "bin" / "ssr-synth").is_file(), "the wheel has no ssr-synth entry point"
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


def test_license_and_changelog_match_the_metadata():
    """pyproject says MIT: the LICENSE file is the MIT text; the CHANGELOG names the version."""
    meta = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    assert meta["license"]["text"] == "MIT"
    text = (ROOT / "LICENSE").read_text()
    assert text.startswith("MIT License") and "WITHOUT WARRANTY OF ANY KIND" in text
    assert meta["version"] in (ROOT / "CHANGELOG.md").read_text()
