"""The import graph is a line, cameras -> dem -> lunar_satnerf -> cli, without cycles (read from the AST).

Every ``import`` statement counts, also those inside functions (deferred imports still tie the
layers together). A ``from package import name`` of a lazily exported name counts as an import
of the submodule that defines it (:mod:`cameras.lazy` tables). Each checker is also run on a
small synthetic tree that breaks its rule, so a checker that stopped looking would fail.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

from cameras.lazy import parse_exports

ROOT = Path(__file__).resolve().parents[1]
#: the layers, lowest first: a module may import its own layer and the ones before it
LAYERS = ("cameras", "dem", "lunar_satnerf", "cli")
#: heavy libraries a layer must not import (DESIGN.md: torch lives above dem)
FORBIDDEN = {"cameras": {"torch", "matplotlib"}, "dem": {"torch"}}


def modules(root: Path) -> dict[str, Path]:
    """``{dotted module name: file}`` of the layer packages under ``root``."""
    out = {}
    for pkg in LAYERS:
        for f in sorted((root / pkg).rglob("*.py")):
            parts = list(f.relative_to(root).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts = parts[:-1]
            out[".".join(parts)] = f
    return out


def _lazy_table(f: Path) -> dict[str, str]:
    for node in ast.walk(ast.parse(f.read_text())):
        if isinstance(node, ast.Call) and getattr(node.func, "id", None) == "lazy_package":
            return parse_exports(node.args[1].value)
    return {}


def imports(root: Path) -> dict[str, list[tuple[str, int, bool]]]:
    """``{module: [(imported name, line, at module level)]}``; names resolved to modules where
    they are ours (absolute dotted names otherwise)."""
    mods = modules(root)
    tables = {m: _lazy_table(f) for m, f in mods.items() if f.name == "__init__.py"}

    def resolve(name: str, attr: str | None = None) -> str:
        if attr and f"{name}.{attr}" in mods:
            return f"{name}.{attr}"
        if attr and attr in tables.get(name, {}):
            return f"{name}.{tables[name][attr]}"
        return name

    out = {}
    for m, f in mods.items():
        tree = ast.parse(f.read_text())
        top = {id(n) for n in tree.body}
        found = []
        for node in ast.walk(tree):
            if isinstance(node, ast.Import):
                found += [(resolve(a.name), node.lineno, id(node) in top) for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                if node.level:
                    base = m.split(".") if f.name == "__init__.py" else m.split(".")[:-1]
                    base = base[: len(base) - node.level + 1]
                    name = ".".join(base + ([node.module] if node.module else []))
                else:
                    name = node.module
                found += [(resolve(name, a.name), node.lineno, id(node) in top) for a in node.names]
        out[m] = found
    return out


def layer_violations(graph) -> list[str]:
    """Imports that climb the line or load a library a layer must not use."""
    bad = []
    for m, found in graph.items():
        layer = m.split(".")[0]
        allowed = set(LAYERS[: LAYERS.index(layer) + 1])
        for name, line, _ in found:
            top = name.split(".")[0]
            if top in LAYERS and top not in allowed:
                bad.append(f"{m}:{line} imports {name} ({layer} may import only {', '.join(sorted(allowed))})")
            if top in FORBIDDEN.get(layer, ()):
                bad.append(f"{m}:{line} imports {name} ({layer} must not load {top})")
    return bad


def cycles(graph, module_level_only: bool) -> list[set]:
    """The strongly connected components (more than one module) of the module graph (Tarjan)."""
    edges = {m: {n for n, _, top in found if n in graph and n != m and (top or not module_level_only)}
             for m, found in graph.items()}
    index, low, stack, on, out = {}, {}, [], set(), []

    def visit(v):
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in sorted(edges[v]):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = set()
            while True:
                w = stack.pop()
                on.discard(w)
                comp.add(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(comp)

    for v in sorted(edges):
        if v not in index:
            visit(v)
    return out


@pytest.fixture(scope="module")
def graph():
    return imports(ROOT)


def test_every_layer_imports_only_itself_and_the_layers_below(graph):
    assert len(graph) > 90  # the packages were found
    assert layer_violations(graph) == []


def test_no_import_cycles_at_import_time(graph):
    assert cycles(graph, module_level_only=True) == []


def test_no_import_cycles_counting_deferred_imports(graph):
    found = cycles(graph, module_level_only=False)
    assert found == []


def _tree(tmp_path, files: dict[str, str]) -> Path:
    for pkg in LAYERS:
        (tmp_path / pkg).mkdir()
        (tmp_path / pkg / "__init__.py").write_text("")
    for rel, text in files.items():
        (tmp_path / rel).write_text(text)
    return tmp_path


def test_the_checkers_see_a_climbing_import_a_forbidden_library_and_a_cycle(tmp_path):
    root = _tree(tmp_path, {
        "cameras/a.py": "def f():\n    from dem.b import g\n",            # deferred, still a climb
        "cameras/c.py": "import torch\n",
        "dem/b.py": "from . import d\n\ndef g():\n    pass\n",
        "dem/d.py": "from .b import g\n",                                  # b <-> d at import time
        "lunar_satnerf/__init__.py": "from cameras.lazy import lazy_package\n"
                                     "__all__ = lazy_package(__name__, 'e: thing')\n",
        "lunar_satnerf/e.py": "thing = 1\n",
        "lunar_satnerf/f.py": "def h():\n    from lunar_satnerf import thing\n",  # via the lazy table
        "cli/x.py": "from lunar_satnerf.e import thing\n",
    })
    g = imports(root)
    assert ("lunar_satnerf.e", 2, False) in g["lunar_satnerf.f"]
    bad = layer_violations(g)
    assert len(bad) == 2 and "cameras.a:2 imports dem.b" in bad[0] and "must not load torch" in bad[1]
    assert cycles(g, module_level_only=True) == [{"dem.b", "dem.d"}]
