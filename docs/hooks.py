"""mkdocs hook (``hooks:`` in mkdocs.yml): the generated tables of ``configuration.md``.

The page's hand-written prose stays as it is; the block between ``<!-- options:begin -->`` and
``<!-- options:end -->`` is replaced, at build time, by a table of the config groups' options and
one table per config section of every field with its default and the first sentence of its
documentation. Both come from ``ssr-synth --help`` (``help_text``), which reads them from the
schema in ``ssr_torch.app.config`` and the options classes' docstrings, so the page cannot drift from
the code: a field added to an options class appears here at the next build.

The pages show the repository's figures by their paths from ``docs/`` (``../figures/…``), so
that they also render on GitHub; the hook adds those image files to the site and points the
built pages at the copies.
"""

from __future__ import annotations

import html
import importlib
import re
from pathlib import Path
from typing import Callable, Dict, List, Tuple

BEGIN, END = "<!-- options:begin -->", "<!-- options:end -->"
PAGE = "configuration.md"
#: where ``help_text`` lives (the ``ssr-synth`` command of the app layer)
HELP_MODULES = ("ssr_torch.app.synth",)


def _help_text() -> Callable[..., str]:
    for name in HELP_MODULES:
        try:
            module = importlib.import_module(name)
        except ImportError:
            continue
        if hasattr(module, "help_text"):
            return module.help_text
    raise ImportError(f"docs/hooks.py: no help_text in {', '.join(HELP_MODULES)}")


def parse_help(text: str) -> Tuple[List[Tuple[str, str]], List[Tuple[str, str, List[Tuple[str, str, str]]]]]:
    """``ssr-synth --help`` (printed wide enough that nothing wraps) as data: the group options
    [(``group=option``, title)] and the sections [(name, summary, [(key, value, meaning)])]."""
    lines = text.splitlines()
    groups: List[Tuple[str, str]] = []
    sections: List[Tuple[str, str, List[Tuple[str, str, str]]]] = []
    i = lines.index("config groups (group=option):") + 1
    while lines[i].strip():
        choice, _, title = lines[i].strip().partition(" ")
        groups.append((choice, title.strip()))
        i += 1
    i = next(k for k in range(i, len(lines)) if lines[k].startswith("fields ("))
    for line in lines[i + 1:]:
        if not line.strip():
            continue
        if not line.startswith(" "):  # "name: summary"
            name, _, summary = line.partition(": ")
            sections.append((name, summary, []))
        elif line.startswith("      "):  # the field's documentation
            key, value, meaning = sections[-1][2][-1]
            sections[-1][2][-1] = (key, value, (meaning + " " + line.strip()).strip())
        else:  # "  section.field = value"
            key, _, value = line.strip().partition(" = ")
            sections[-1][2].append((key, value, ""))
    return groups, sections


def _text(s: str) -> str:
    """Plain text in a Markdown table cell: no markup, no stray HTML, no column breaks."""
    s = html.escape(s, quote=False)
    return re.sub(r"([\\`*_\[\]|])", r"\\\1", s)


def _code(s: str) -> str:
    """A value as inline code in a table cell (a ``|`` escaped for the table)."""
    s = s.replace("|", "\\|")
    fence = "``" if "`" in s else "`"
    return f"{fence}{s}{fence}" if s else ""


def options_tables(help_text: Callable[..., str] = None) -> str:
    """The Markdown that replaces the marked block of the configuration page."""
    text = (help_text or _help_text())(width=100_000)
    groups, sections = parse_help(text)
    out = ["### Config groups", "",
           "`group=option` picks a whole case study (its model, specification, grid and some "
           "abstraction and solver choices); a launcher applies to sweeps (`-m`).", "",
           "| option | what it is |", "| --- | --- |"]
    out += [f"| {_code(choice)} | {_text(title)} |" for choice, title in groups]
    out += ["", "### Fields", "",
            "Each field with its value in the default config (`ssr-synth` with no overrides, "
            "i.e. `system=linear`) and the first sentence of its documentation; "
            "`ssr-synth [overrides] --help` prints the values a command line gives.", ""]
    for name, summary, fields in sections:
        out += [f"#### `{name}`", "", _text(summary), "",
                "| field | default | meaning |", "| --- | --- | --- |"]
        out += [f"| {_code(key)} | {_code(value)} | {_text(meaning)} |"
                for key, value, meaning in fields]
        out.append("")
    return "\n".join(out)


_cache: Dict[str, str] = {}


def on_page_markdown(markdown: str, page, config, files) -> str:
    markdown = _images(markdown)
    if page.file.src_uri != PAGE:
        return markdown
    start, stop = markdown.find(BEGIN), markdown.find(END)
    if start < 0 or stop < start:
        raise ValueError(f"docs/{PAGE}: the markers {BEGIN} … {END} are missing")
    if "tables" not in _cache:
        _cache["tables"] = options_tables()
    return markdown[:start] + _cache["tables"] + markdown[stop + len(END):]


ROOT = Path(__file__).resolve().parents[1]
#: an image of the repository outside docs/: ``![alt](../path)``
_OUTSIDE_IMAGE = re.compile(r"(!\[[^\]]*\]\()\.\./([^)\s]+)\)")


def on_files(files, config):
    """Add every image that a page shows from outside ``docs/`` to the site, at its path from the
    repository root (``figures/compare_linear.png``)."""
    from mkdocs.structure.files import File

    for page in Path(config["docs_dir"]).glob("*.md"):
        for _, target in _OUTSIDE_IMAGE.findall(page.read_text(encoding="utf-8")):
            if files.get_file_from_path(target) is None and (ROOT / target).is_file():
                files.append(File.generated(config, target, abs_src_path=str(ROOT / target)))
    return files


def _images(markdown: str) -> str:
    """``![alt](../figures/x.png)`` → ``![alt](figures/x.png)``: the copy ``on_files`` added."""
    return _OUTSIDE_IMAGE.sub(lambda m: f"{m.group(1)}{m.group(2)})", markdown)
