"""The layout the README's 'Layout' section promises: each module of harness/ imports only
those above it in harness/__init__.py's list, none imports cli, and man.py and envs.py import
nothing of the rest (read from the sources with ast, not by importing them)."""

from __future__ import annotations

import ast
import re
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
PROJECT = {"man", "envs", "cli", "harness"}


def imported(path: Path) -> set[str]:
    """The project's modules that ``path`` imports, as dotted names (``harness.display``)."""
    names = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module)
    return {name for name in names if name.split(".")[0] in PROJECT}


def layers() -> list[str]:
    """harness/__init__.py's list of its modules, in order."""
    return re.findall(r"^- ``(\w+)``:", (ROOT / "harness" / "__init__.py").read_text(), flags=re.M)


def test_every_module_of_the_harness_is_in_the_list():
    assert sorted(layers()) == sorted(p.stem for p in (ROOT / "harness").glob("*.py") if p.stem != "__init__")


def test_each_module_imports_only_those_above_it():
    order = layers()
    for i, name in enumerate(order):
        for module in imported(ROOT / "harness" / f"{name}.py"):
            assert module in ("man", "envs") or (module.startswith("harness.") and module.split(".")[1] in order[:i]), \
                f"harness/{name}.py imports {module}, which is not above it"


def test_the_algorithm_and_the_envs_import_nothing_of_the_rest():
    assert imported(ROOT / "man.py") == set()
    assert imported(ROOT / "envs.py") == set()
