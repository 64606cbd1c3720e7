"""The package's layout (issue 22 item 3): no import cycles between the modules of ssr_torch,
the library never imports the app layer (ssr_torch.app), and no module of the interval-MDP
package is a monolith again."""

import ast
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1] / "ssr_torch"
#: the most lines a module of ssr_torch/imdp/ may have (imdp.py had 1606 before the split)
IMDP_MODULE_LINES = 800


def import_graph(root: Path = PACKAGE) -> dict:
    """module → the modules of the package it imports (relative imports, at any depth of the
    code: a function-level import closes a cycle as well). ``from . import __version__`` is
    not an edge (a constant of the package, not a module)."""
    mods = {}
    for p in root.rglob("*.py"):
        parts = p.relative_to(root.parent).with_suffix("").parts
        name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
        mods[name] = p
    graph = {}
    for name, p in mods.items():
        pkg = name if p.name == "__init__.py" else name.rpartition(".")[0]
        deps = set()
        for node in ast.walk(ast.parse(p.read_text(encoding="utf-8"))):
            if not (isinstance(node, ast.ImportFrom) and node.level):
                continue
            base = pkg.split(".")[:len(pkg.split(".")) - (node.level - 1)]
            target = ".".join(base + ([node.module] if node.module else []))
            subs = {f"{target}.{a.name}" for a in node.names} & set(mods)
            if subs:
                deps |= subs
            elif target in mods and not all(a.name.startswith("__") for a in node.names):
                deps.add(target)
        graph[name] = deps
    return graph


def cycles(graph: dict) -> list:
    """The strongly connected components with more than one module (Tarjan)."""
    index, low, stack, on, out = {}, {}, [], set(), []

    def visit(v):
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in graph.get(v, ()):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def test_no_import_cycles():
    assert cycles(import_graph()) == []


def test_the_library_never_imports_the_app_layer():
    bad = sorted((a, b) for a, deps in import_graph().items() for b in deps
                 if not a.startswith("ssr_torch.app") and b.startswith("ssr_torch.app"))
    assert bad == []


def test_the_checks_catch_a_cycle_and_a_library_to_app_import(tmp_path):
    """The two checks above are not vacuous: a package with a → b → a and lib → app fails."""
    pkg = tmp_path / "ssr_torch"
    (pkg / "app").mkdir(parents=True)
    (pkg / "__init__.py").write_text("")
    (pkg / "a.py").write_text("from .b import x\n")
    (pkg / "b.py").write_text("def f():\n    from .a import y\n")
    (pkg / "lib.py").write_text("from .app.runner import run\n")
    (pkg / "app" / "__init__.py").write_text("")
    (pkg / "app" / "runner.py").write_text("from ..lib import thing\n")
    g = import_graph(pkg)
    assert sorted(map(tuple, cycles(g))) == [("ssr_torch.a", "ssr_torch.b"),
                                            ("ssr_torch.app.runner", "ssr_torch.lib")]
    assert "ssr_torch.app.runner" in g["ssr_torch.lib"]


def test_imdp_modules_stay_small():
    sizes = {p.name: len(p.read_text(encoding="utf-8").splitlines())
             for p in (PACKAGE / "imdp").glob("*.py")}
    assert sizes and max(sizes.values()) <= IMDP_MODULE_LINES, sizes
