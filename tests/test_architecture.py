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


# ------------------------------------------------------------------------------ import circles


def module_name(path: Path) -> str:
    rel = path.relative_to(ROOT).with_suffix("")
    parts = rel.parts[:-1] if rel.name == "__init__" else rel.parts
    return ".".join(parts)


def module_imports(path: Path, known: set[str]) -> set[str]:
    """The project modules `path` imports anywhere (function bodies and TYPE_CHECKING blocks included):
    `from a.b import c` names a.b.c when that is a module, else a.b."""
    name = module_name(path)
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    out = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            out |= {alias.name for alias in node.names}
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")[: len(package.split(".")) - (node.level - 1)]
                base = ".".join(anchor + ([base] if base else []))
            for alias in node.names:
                full = f"{base}.{alias.name}"
                out.add(full if full in known else base)
    return {m for m in out if m in known and m != name}


def import_graph() -> dict[str, set[str]]:
    paths = [p for package in PACKAGES for p in modules(package)]
    known = {module_name(p) for p in paths}
    return {module_name(p): module_imports(p, known) for p in paths}


def circles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan's algorithm), each sorted."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    out: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph.get(v, ())):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            part = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                part.append(w)
                if w == v:
                    break
            if len(part) > 1:
                out.append(sorted(part))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def test_no_import_circles():
    assert circles(import_graph()) == []


def test_the_circle_finder_sees_a_circle(tmp_path):
    a = tmp_path / "pkg" / "a.py"
    a.parent.mkdir()
    a.write_text("from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    from pkg.b import B\n")
    b = tmp_path / "pkg" / "b.py"
    b.write_text("def f():\n    from pkg import a\n")
    known = {"pkg", "pkg.a", "pkg.b"}
    global ROOT
    root, ROOT = ROOT, tmp_path
    try:
        graph = {"pkg.a": module_imports(a, known), "pkg.b": module_imports(b, known), "pkg.c": {"pkg.a"}}
    finally:
        ROOT = root
    assert graph["pkg.a"] == {"pkg.b"} and graph["pkg.b"] == {"pkg.a"}
    assert circles(graph) == [["pkg.a", "pkg.b"]]


def test_tests_share_helpers_only_through_support():
    """A test module imports no other test module (shared helpers live in tests/support/), and no benchmark
    imports the tests at all (what benchmarks share with tests is product code)."""
    test_names = {p.stem for p in (ROOT / "tests").glob("test_*.py")} | {"conftest"}
    wrong = {str(p.relative_to(ROOT)): sorted(imported_packages(p) & test_names) for p in (ROOT / "tests").glob("*.py")}
    wrong |= {str(p.relative_to(ROOT)): sorted(imported_packages(p) & (test_names | {"support", "tests"}))
              for p in (ROOT / "benchmarks").glob("*.py")}
    assert {k: v for k, v in wrong.items() if v} == {}


def test_the_supervisor_plans_a_swarm_without_torch():
    """`maic swarm`'s supervisor plans (options, graph, plan file, a checkpoint's config) and starts processes:
    none of it imports torch (2-3 s of CPU and ~280 MB per swarm); nor do `maic watch` and `maic train --nproc`'s
    parent. Their modules, and planning an evaluation of a shipped model and a training, in a fresh interpreter;
    tests/test_swarm.py, tests/test_watch.py and tests/test_distributed.py read the live processes' maps."""
    import subprocess
    import sys

    code = (
        "import sys\n"
        "import deploy.cli, deploy.swarm, deploy.swarm_cli, deploy.run_folder, deploy.plan, learner.launch\n"
        "import deploy.watch.cli, deploy.watch.observer, deploy.watch.server, deploy.watch.state\n"
        "from deploy.swarm_cli import plan_of\n"
        "p = deploy.cli.build_parser()\n"
        "plan_of(p.parse_args(['swarm', '--eval', 'mnist-f4t7', '--agents', '2']))\n"
        "plan_of(p.parse_args(['swarm', '--train', '--agents', '3', '--graph', 'directed-ring']))\n"
        "print('torch' in sys.modules)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.strip() == "False"
