"""One import style in the tests (read from the AST): helpers come from the ``tests`` package by
absolute name, nothing edits ``sys.path``, and no test imports a private name of the library."""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
LIBRARY = ("cameras", "dem", "lunar_satnerf", "cli")


def _private(name: str) -> bool:
    return any(p.startswith("_") and not p.startswith("__") for p in name.split("."))


def problems(tests_dir: Path) -> list[str]:
    """Every breach of the rules in the ``.py`` files under ``tests_dir``."""
    helpers = {f.stem for f in tests_dir.rglob("*.py")}
    out = []
    for f in sorted(tests_dir.rglob("*.py")):
        rel = f.relative_to(tests_dir.parent).as_posix()
        for node in ast.walk(ast.parse(f.read_text())):
            where = f"{rel}:{getattr(node, 'lineno', 0)}"
            if isinstance(node, ast.Attribute) and node.attr == "path" and getattr(node.value, "id", "") == "sys":
                out.append(f"{where} uses sys.path: import helpers as tests.<package>.<module>")
            elif isinstance(node, ast.ImportFrom):
                if node.level:
                    out.append(f"{where} relative import: write from tests.<package>.<module> import ...")
                    continue
                top = node.module.split(".")[0]
                if top in helpers:
                    out.append(f"{where} imports {node.module} by a bare name: write tests.<package>.{node.module}")
                if top in LIBRARY:
                    for a in node.names:
                        name = f"{node.module}.{a.name}"
                        if _private(name):
                            out.append(f"{where} imports the private {name}")
            elif isinstance(node, ast.Import):
                for a in node.names:
                    top = a.name.split(".")[0]
                    if top in helpers:
                        out.append(f"{where} imports {a.name} by a bare name")
                    if top in LIBRARY and _private(a.name):
                        out.append(f"{where} imports the private module {a.name}")
    return out


def test_tests_follow_one_import_style():
    assert problems(ROOT / "tests") == []


def test_the_rules_fire(tmp_path):
    tests = tmp_path / "tests"
    tests.mkdir()
    (tests / "synthetic.py").write_text("def make():\n    pass\n")
    (tests / "test_a.py").write_text(
        "import sys\nsys.path.insert(0, '.')\nfrom synthetic import make\nfrom .synthetic import make\n"
        "from cameras.bundle import _Problem\nimport cameras._checks\nfrom tests.synthetic import make\n"
        "from numpy import _globals\n")
    found = problems(tests)
    assert sorted(p.split(" ", 1)[0] for p in found) == ["tests/test_a.py:2", "tests/test_a.py:3", "tests/test_a.py:4",
                                                    "tests/test_a.py:5", "tests/test_a.py:6"], found
