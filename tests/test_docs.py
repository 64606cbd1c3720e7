"""The documentation site (mkdocs.yml, docs/) and the README as its landing page (issue 22 item 4).

- the site builds with ``mkdocs build --strict`` (broken links between pages, missing anchors,
  an API name mkdocstrings cannot find: each fails the build);
- every field of every config section (the options classes behind the config groups) is in the
  built configuration page, which docs/hooks.py generates from ``ssr-synth --help``;
- every "DESIGN §N" of the code names a section of docs/design.md;
- every relative link of README.md and docs/*.md names a file that exists (and, into a page, a
  heading of it);
- README.md stays a landing page (≤ 200 lines), and the copies of its install commands and its
  Python example in docs/getting-started.md are the same text.
"""

from __future__ import annotations

import dataclasses
import html
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"
README_MAX_LINES = 200

#: "DESIGN §4", "DESIGN §3–§4", "DESIGN §5, §9", "DESIGN §4.2" (a subsection resolves to §4)
_DESIGN_REF = re.compile(r"DESIGN\s*((?:§\s*\d+(?:\.\d+)*(?:\s*(?:–|-|,|and)\s*)?)+)")
#: a Markdown link or image target: [text](target) (not inside code; see _prose)
_LINK = re.compile(r"!?\[[^\]]*\]\(([^)\s]+)\)")


def _site(tmp_dir: Path) -> Path:
    """``mkdocs build --strict`` into ``tmp_dir``; fails the test with mkdocs' output if not."""
    mkdocs = shutil.which("mkdocs") or f"{sys.executable} -m mkdocs"
    proc = subprocess.run(f"{mkdocs} build --strict --site-dir {tmp_dir}".split(), cwd=ROOT,
                          capture_output=True, text=True,
                          env={**os.environ, "NO_MKDOCS_2_WARNING": "1"})  # material's banner
    assert proc.returncode == 0, proc.stdout[-4000:] + proc.stderr[-8000:]
    return tmp_dir


@pytest.fixture(scope="module")
def site(tmp_path_factory) -> Path:
    return _site(tmp_path_factory.mktemp("site"))


def _config_fields():
    """Every ``section.field`` of the composed config (the schema that the options classes
    ``SsrOptions``, ``SolverOptions`` and the other sections' dataclasses define), and
    the options classes' own fields under their sections."""
    import ssr_torch as ssr
    from omegaconf import OmegaConf

    cfg = OmegaConf.to_container(ssr.compose_config([]), resolve=False)
    keys = {f"{section}.{field}" for section, fields in cfg.items() if isinstance(fields, dict)
            for field in fields}
    for section, cls in (("abstraction", ssr.SsrOptions), ("solver", ssr.SolverOptions)):
        keys |= {f"{section}.{f.name}" for f in dataclasses.fields(cls)}
    return keys


# --- (a), (b): the built site ---------------------------------------------------------------


@pytest.mark.slow  # about 10–15 s on 2 cores (mkdocstrings imports ssr_torch to render the API)
def test_site_builds_strictly(site):
    for page in ("index", "getting-started", "configuration", "results", "certificates",
                 "feedback", "learning-theta", "storm-export", "gpu", "benchmarks", "design",
                 "api"):
        assert (site / ("index.html" if page == "index" else f"{page}/index.html")).is_file(), page
    api = (site / "api" / "index.html").read_text(encoding="utf-8")
    assert 'id="ssr_torch.Grid"' in api and 'id="ssr_torch.compose_config"' in api
    # the images the pages show from outside docs/ are in the site
    assert (site / "figures" / "compare_linear.png").is_file()


@pytest.mark.slow
def test_every_option_is_in_the_built_configuration_page(site):
    page = html.unescape((site / "configuration" / "index.html").read_text(encoding="utf-8"))
    shown = set(re.findall(r"<tr>\s*<td><code>([\w.]+)</code></td>", page))  # a table's first column
    missing = sorted(_config_fields() - shown)
    assert not missing, f"fields missing from the configuration page: {missing}"


def test_the_hook_documents_every_option():
    """The fast tier's version of the check above: the generated tables themselves."""
    sys.path.insert(0, str(DOCS))
    try:
        import hooks
    finally:
        sys.path.remove(str(DOCS))
    tables = hooks.options_tables()
    shown = set(re.findall(r"^\| `([\w.]+)` \|", tables, re.M))
    missing = sorted(_config_fields() - shown)
    assert not missing, f"fields missing from the generated tables: {missing}"
    for line in tables.splitlines():  # every field row has a default and a meaning
        if line.startswith("| `") and "=" not in line.split("|")[1]:
            cells = [c.strip() for c in line.strip("|").split(" | ")]
            assert len(cells) == 3 and cells[1] and cells[2], line


# --- (c) DESIGN § references ----------------------------------------------------------------


def _design_sections() -> set:
    text = (DOCS / "design.md").read_text(encoding="utf-8")
    return {int(n) for n in re.findall(r"^## (\d+)\. ", text, re.M)}


def test_every_design_reference_of_the_code_resolves():
    sections = _design_sections()
    assert sections, "docs/design.md has no numbered sections"
    bad, seen = [], 0
    for path in sorted((ROOT / "ssr_torch").rglob("*.py")):
        for lineno, line in enumerate(path.read_text(encoding="utf-8").splitlines(), 1):
            for group in _DESIGN_REF.findall(line):
                for n in re.findall(r"§\s*(\d+)", group):
                    seen += 1
                    if int(n) not in sections:
                        bad.append(f"{path.relative_to(ROOT)}:{lineno}: DESIGN §{n}")
    assert seen > 0, "no DESIGN § reference found in ssr_torch/ (the pattern is wrong)"
    assert not bad, "DESIGN § references without a section in docs/design.md:\n" + "\n".join(bad)


# --- (d) relative links ---------------------------------------------------------------------


def _prose(text: str) -> str:
    """The Markdown without its fenced code blocks and inline code (links there are text)."""
    text = re.sub(r"^```.*?^```", "", text, flags=re.S | re.M)
    return re.sub(r"`[^`\n]*`", "", text)


def _slug(heading: str) -> str:
    """The anchor of a heading, as both mkdocs' toc and GitHub write it for these pages."""
    heading = re.sub(r"[`*]", "", heading).strip().lower()
    heading = re.sub(r"[^\w\- ]", "", heading)
    return re.sub(r"[\s]+", "-", heading)


def _anchors(page: Path) -> set:
    text = re.sub(r"^```.*?^```", "", page.read_text(encoding="utf-8"), flags=re.S | re.M)
    return {_slug(h) for h in re.findall(r"^#{1,6} (.+?)\s*#*$", text, re.M)}


def _documents():
    return [ROOT / "README.md", *sorted(DOCS.glob("*.md"))]


@pytest.mark.parametrize("doc", _documents(), ids=lambda p: str(p.relative_to(ROOT)))
def test_relative_links_point_to_files_that_exist(doc):
    bad = []
    for target in _LINK.findall(_prose(doc.read_text(encoding="utf-8"))):
        if re.match(r"^[a-z][a-z0-9+.-]*:", target) or target.startswith("/"):
            continue  # http:, mailto: …: not relative
        path, _, anchor = target.partition("#")
        dest = (doc.parent / path).resolve() if path else doc
        if not dest.exists():
            bad.append(f"{target}: no file {dest}")
        elif anchor and dest.suffix == ".md" and anchor not in _anchors(dest):
            bad.append(f"{target}: no heading with the anchor #{anchor} in {dest.name}")
    assert not bad, f"{doc.name}: " + "; ".join(bad)


# --- (e) the README is a landing page -------------------------------------------------------


def test_readme_is_a_landing_page():
    lines = (ROOT / "README.md").read_text(encoding="utf-8").splitlines()
    assert len(lines) <= README_MAX_LINES, f"README.md has {len(lines)} lines (at most " \
                                           f"{README_MAX_LINES}: the rest belongs in docs/)"


def test_getting_started_repeats_the_readme_verbatim():
    """docs/getting-started.md shows the README's two install commands and its Python example
    (which tests/test_readme.py runs): the same text, so that the copy cannot drift."""
    readme = (ROOT / "README.md").read_text(encoding="utf-8")
    guide = (DOCS / "getting-started.md").read_text(encoding="utf-8")
    quick = re.search(r"^## Quick start\n(.*?)(?=^## |\Z)", readme, re.S | re.M).group(1)
    installs = [b for b in re.findall(r"^```bash\n(.*?)^```", quick, re.S | re.M)
                if "pip install " in b]
    assert len(installs) == 2
    python = re.search(r"```python\n(.*?)```", readme[readme.index("## From Python"):], re.S)
    for block in installs + [python.group(1)]:
        assert block in guide, "docs/getting-started.md differs from the README:\n" + block


def test_ci_finds_the_two_install_commands_in_the_readme(tmp_path):
    """``.ci/run`` reads its two commands from the README's Quick start (its own parser, run as
    it is): the landing page keeps both, verbatim and alone in their blocks."""
    script = (ROOT / ".ci" / "run").read_text(encoding="utf-8")
    parser = script.split("<<'EOF'\n", 1)[1].split("\nEOF\n", 1)[0]
    proc = subprocess.run([sys.executable, "-", str(ROOT / "README.md"), str(tmp_path)],
                          input=parser, capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    assert (tmp_path / "main.cmd").read_text().endswith("&& ssr-synth")
    assert (tmp_path / "tests.cmd").read_text().endswith("&& python -m pytest -q")
