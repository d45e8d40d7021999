"""Layers import downward only: no module of ``materials`` imports ``scenes`` or ``fitting``.

Parsed with ``ast`` rather than imported, so an import inside a function (the kind that hides
from an import-time check) is found too.
"""
import ast
from pathlib import Path

import pytest

MATERIALS = Path(__file__).resolve().parents[2] / "materials"
HIGHER_LAYERS = ("scenes", "fitting")


def imported_modules(tree: ast.AST):
    """(line, absolute module name) of every import statement in ``tree``, at any depth."""
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                yield node.lineno, alias.name
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            yield node.lineno, node.module


def upward_imports(source: str):
    return [(line, name) for line, name in imported_modules(ast.parse(source))
            if name.split(".")[0] in HIGHER_LAYERS]


@pytest.mark.parametrize("module", sorted(MATERIALS.glob("*.py")), ids=lambda p: p.name)
def test_materials_module_imports_no_higher_layer(module):
    found = upward_imports(module.read_text())
    assert not found, f"materials/{module.name} imports a higher layer: " + \
        ", ".join(f"line {line}: {name}" for line, name in found)


def test_the_check_sees_imports_inside_functions():
    """The check itself: a function-level ``from scenes.images import ...`` is caught."""
    source = "import numpy\n\ndef f():\n    from scenes.images import read_image\n    import fitting.cli\n"
    assert upward_imports(source) == [(4, "scenes.images"), (5, "fitting.cli")]


def test_every_materials_module_is_checked():
    names = {p.name for p in MATERIALS.glob("*.py")}
    assert {"cubemap.py", "cubefaces.py", "image_io.py", "errors.py", "__init__.py"} <= names
