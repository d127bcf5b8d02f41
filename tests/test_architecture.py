"""The house rules, checked: import arrows point one way, modules stay small, long functions say why.

bus/ is Zenoh and msgpack only; agents/ is what an agent is; learner/ turns experience into weights;
deploy/ is how maic is run. Each may import the ones to its right, never to its left:
deploy → learner → agents → bus.
"""
from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("bus", "agents", "learner", "deploy")
FORBIDDEN = {"bus": {"agents", "learner", "deploy"}, "agents": {"learner", "deploy"}, "learner": {"deploy"}, "deploy": set()}
MAX_MODULE_LINES = 400
MAX_FUNCTION_LINES = 60
WHY = "# long because"  # a function over the limit carries this comment with its reason


def modules(package: str) -> list[Path]:
    return sorted((ROOT / package).rglob("*.py"))


def imported_packages(path: Path) -> set[str]:
    """Top-level names imported anywhere in the module, function bodies included."""
    out = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            out |= {alias.name.split(".")[0] for alias in node.names}
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            out.add(node.module.split(".")[0])
    return out


@pytest.mark.parametrize("package", PACKAGES)
def test_import_arrows_point_one_way(package):
    wrong = {str(p.relative_to(ROOT)): sorted(imported_packages(p) & FORBIDDEN[package]) for p in modules(package)}
    assert {k: v for k, v in wrong.items() if v} == {}


def test_the_checker_sees_a_wrong_arrow(tmp_path):
    bad = tmp_path / "m.py"
    bad.write_text("def f():\n    from learner import train\n    import deploy.cli\n")
    assert imported_packages(bad) == {"learner", "deploy"}


@pytest.mark.parametrize("package", PACKAGES)
def test_modules_are_small(package):
    big = {str(p.relative_to(ROOT)): n for p in modules(package) if (n := len(p.read_text().splitlines())) > MAX_MODULE_LINES}
    assert big == {}


def long_functions(path: Path) -> dict[str, int]:
    """Functions over MAX_FUNCTION_LINES lines whose source gives no reason (WHY)."""
    text = path.read_text()
    lines = text.splitlines()
    out = {}
    for node in ast.walk(ast.parse(text, str(path))):
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
            n = node.end_lineno - node.lineno + 1
            if n > MAX_FUNCTION_LINES and not any(WHY in line for line in lines[node.lineno - 1 : node.end_lineno]):
                out[f"{path.relative_to(ROOT)}:{node.name}"] = n
    return out


@pytest.mark.parametrize("package", PACKAGES)
def test_long_functions_say_why(package):
    assert {k: v for p in modules(package) for k, v in long_functions(p).items()} == {}
