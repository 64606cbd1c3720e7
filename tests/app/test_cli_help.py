"""``ssr-synth --help``: every knob with its documentation, the groups' options, the usage."""

import dataclasses
import re
import subprocess
import sys
import typing
from pathlib import Path

import pytest

from ssr_torch.app import synth as app
from ssr_torch.app.synth import field_docs, help_text
from ssr_torch.app.config import CONF_DIR, Config, RunConfig, SolverConfig
from ssr_torch.errors import EXIT_INPUT
from ssr_torch.options import ImdpOptions, SolverOptions, SsrOptions

ROOT = Path(__file__).resolve().parents[2]


def _described(text: str, key: str) -> str:
    """The description that the help prints under ``key`` ("" if it prints none): the lines
    indented deeper than the key's own line, which starts ``  key = value``."""
    m = re.search(rf"^  {re.escape(key)} = .*\n((?: {{4,}}\S.*\n?)*)", text, re.M)
    assert m, f"{key} is not listed"
    return " ".join(line.strip() for line in m.group(1).splitlines())


def _undocumented(text: str) -> list:
    """Every field of the schema whose help entry has no description."""
    hints = typing.get_type_hints(Config)
    keys = [f"{s.name}.{f.name}" for s in dataclasses.fields(Config)
            for f in dataclasses.fields(hints[s.name])]
    return [key for key in keys if not _described(text, key)]


@pytest.mark.parametrize("section, options", [("abstraction", SsrOptions),
                                              ("certificate", ImdpOptions),
                                              ("solver", SolverOptions), ("run", RunConfig)])
def test_every_field_of_the_options_classes_is_described(section, options):
    """A new field of SsrOptions, ImdpOptions, SolverOptions or RunConfig without an entry in
    its docstring's Attributes fails here."""
    text = help_text()
    for f in dataclasses.fields(options):
        desc = _described(text, f"{section}.{f.name}")
        assert len(desc) > 3, f"{section}.{f.name} has no description in ssr-synth --help"


def test_every_field_of_every_section_is_described():
    text = help_text()
    assert _undocumented(text) == []
    hints = typing.get_type_hints(Config)
    for s in dataclasses.fields(Config):  # each section has a header with its summary
        assert re.search(rf"^{s.name}: \S", text, re.M), s.name
        assert hints[s.name].__doc__ and "Attributes:" in hints[s.name].__doc__, s.name


def test_the_check_catches_an_undocumented_field(monkeypatch):
    doc = SolverConfig.__doc__
    monkeypatch.setattr(SolverConfig, "__doc__", re.sub(r"\n\s*snap:.*", "", doc))
    assert _undocumented(help_text()) == ["solver.snap"]
    monkeypatch.setattr(SolverConfig, "__doc__", doc)
    doc = RunConfig.__doc__
    monkeypatch.setattr(RunConfig, "__doc__", re.sub(r"\n\s*limits:.*(\n {12}.*)*", "", doc))
    assert _undocumented(help_text()) == ["run.limits"]


def test_help_documents_the_run_section():
    """``run.*`` (threads, limits) has its own section in the help, apart from ``solver.*``,
    which holds only the kernel and iteration options."""
    text = help_text()
    assert re.search(r"^run: \S", text, re.M)
    assert "  run.threads = null\n" in text and "  run.limits = true\n" in text
    assert "solver.threads" not in text and "solver.limits" not in text
    assert "torch threads" in _described(text, "run.threads")


def test_field_docs_parses_google_style_entries():
    @dataclasses.dataclass
    class Example:
        """Summary.

        Attributes:
            a, b: shared
                over two lines.
            c: ``x`` is: this.

        Note:
            d: not a field entry.
        """

        a: int = 0

    assert field_docs(Example) == {"a": "shared over two lines.", "b": "shared over two lines.",
                                   "c": "``x`` is: this."}


def test_help_names_the_usage_and_every_group_option():
    text = help_text()
    assert "ssr-synth [overrides]" in text and "ssr-synth -m [overrides]" in text
    assert "--hydra-help" in text
    for group in (p for p in Path(CONF_DIR).iterdir() if p.is_dir() and p.name != "hydra"):
        for option in group.glob("*.yaml"):
            assert re.search(rf"^  {group.name}={option.stem} +\S", text, re.M), option
    for launcher in (Path(CONF_DIR) / "hydra" / "launcher").glob("*.yaml"):
        assert f"hydra/launcher={launcher.stem}" in text
    assert re.search(r"^  system=linear .*\(the default\)$", text, re.M)


def test_help_shows_the_values_of_the_overrides_given():
    assert "  solver.backend = exact\n" in help_text()
    text = help_text(["system=vanderpol", "grid.cells=[40,40]"])
    assert "  solver.backend = conv\n" in text and "  grid.cells = [40,40]\n" in text
    # a sweep does not compose for one run: the default config's values, and a note
    text = help_text(["-m", "grid.cells=[40,40],[50,50]"])
    assert "do not compose for one run" in " ".join(text.split())
    assert "  grid.cells = [150,150]\n" in text


def test_main_prints_the_help_without_starting_hydra(monkeypatch, capsys):
    def no_hydra():
        raise AssertionError("--help must not run hydra")

    monkeypatch.setattr(app, "_hydra_main", no_hydra)
    for flag in ("--help", "-h"):
        monkeypatch.setattr(sys, "argv", ["ssr-synth", "system=vanderpol", flag])
        app.main()
        out = capsys.readouterr().out
        assert out.startswith("ssr-synth: ") and "  solver.backend = conv\n" in out
    monkeypatch.setattr(sys, "argv", ["ssr-synth", "grid.cell=3", "--help"])
    with pytest.raises(SystemExit) as stop:
        app.main()
    assert stop.value.code == EXIT_INPUT
    assert "did you mean grid.cells?" in capsys.readouterr().err


@pytest.mark.slow
def test_help_and_hydra_help_on_the_command_line():
    run = [sys.executable, str(ROOT / "experiments" / "synthesize.py")]
    ours = subprocess.run(run + ["--help"], capture_output=True, text=True, timeout=120)
    assert ours.returncode == 0, ours.stderr
    assert "  solver.tol = " in ours.stdout and "== Config ==" not in ours.stdout
    theirs = subprocess.run(run + ["--hydra-help"], capture_output=True, text=True, timeout=120)
    assert theirs.returncode == 0, theirs.stderr
    assert "Hydra (" in theirs.stdout and "--cfg" in theirs.stdout
