"""The house rules of flexctrl/, read off its source (issue 23): short functions, no reaching into privates,
imports down the pipeline only."""

import ast
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "flexctrl"
MODULES = sorted(PACKAGE.glob("*.py"))
#: The longest function body a reader should have to hold at once (docstring included) [lines].
MAX_FUNCTION_LINES = 120


def _tree(path: Path) -> ast.Module:
    return ast.parse(path.read_text(), filename=str(path))


def _functions(tree: ast.Module):
    for node in ast.walk(tree):
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
            yield node


@pytest.mark.parametrize("path", MODULES, ids=lambda p: p.name)
def test_no_function_is_longer_than_the_limit(path):
    long = [f"{node.name} ({node.end_lineno - node.lineno + 1} lines, line {node.lineno})"
            for node in _functions(_tree(path)) if node.end_lineno - node.lineno + 1 > MAX_FUNCTION_LINES]
    assert long == [], f"{path.name}: functions over {MAX_FUNCTION_LINES} lines: {', '.join(long)}"


def _private_imports(tree: ast.Module) -> list[str]:
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.level >= 1:  # from .module import name (package-relative)
            for alias in node.names:
                if alias.name.startswith("_") and not alias.name.startswith("__"):
                    found.append(f"from {'.' * node.level}{node.module or ''} import {alias.name} (line {node.lineno})")
    return found


@pytest.mark.parametrize("path", MODULES, ids=lambda p: p.name)
def test_no_module_imports_another_modules_private_name(path):
    assert _private_imports(_tree(path)) == []


def test_the_private_import_check_can_fail():
    # the rule's own check on a line that breaks it (so the test above cannot pass by reading nothing)
    assert _private_imports(ast.parse("from .plant import _output_row\nfrom . import __version__")) == [
        "from .plant import _output_row (line 1)"]


def test_the_length_check_can_fail():
    body = "\n".join(f"    x{i} = {i}" for i in range(MAX_FUNCTION_LINES))
    (node,) = _functions(ast.parse(f"def f():\n{body}\n"))
    assert node.end_lineno - node.lineno + 1 == MAX_FUNCTION_LINES + 1
