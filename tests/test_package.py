"""The shape of the package: no import circle, short functions (a newcomer reads them)."""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = {"sb3_repmt": ROOT / "sb3_repmt", "multitask_quad": ROOT / "envs" / "multitask_quad"}
MAX_FUNCTION_LINES = 80
# An update reads top to bottom in one method, as SAC's does: train() may take up to this many.
MAX_TRAIN_LINES = 130


def _modules() -> dict[str, Path]:
    """Every module of both packages, by dotted name."""
    modules = {}
    for package, root in PACKAGES.items():
        for path in root.rglob("*.py"):
            parts = [package, *path.relative_to(root).with_suffix("").parts]
            if parts[-1] == "__init__":
                parts.pop()
            modules[".".join(parts)] = path
    return modules


def import_graph() -> dict[str, set[str]]:
    """Module -> the package modules it imports, at module level or inside a function."""
    modules = _modules()
    graph: dict[str, set[str]] = {name: set() for name in modules}
    for name, path in modules.items():
        for node in ast.walk(ast.parse(path.read_text())):
            targets: list[str] = []
            if isinstance(node, ast.Import):
                targets = [alias.name for alias in node.names]
            elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                targets = [node.module, *(f"{node.module}.{a.name}" for a in node.names)]
            for target in targets:
                while target and target not in modules:
                    target = target.rpartition(".")[0]
                # (a module importing its own package's __init__ is Python's import order)
                if target and target != name and not name.startswith(f"{target}."):
                    graph[name].add(target)
    return graph


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One import circle of ``graph`` (its modules in order), or None."""
    state: dict[str, int] = {}  # 1: on the current path, 2: done
    path: list[str] = []

    def visit(node: str) -> list[str] | None:
        state[node] = 1
        path.append(node)
        for target in sorted(graph[node]):
            if state.get(target) == 1:
                return [*path[path.index(target) :], target]
            if target not in state and (cycle := visit(target)):
                return cycle
        path.pop()
        state[node] = 2
        return None

    for node in sorted(graph):
        if node not in state and (cycle := visit(node)):
            return cycle
    return None


def test_find_cycle_finds_a_circle_and_accepts_a_tree():
    """The checker itself: a circle is found, a tree is not one."""
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert find_cycle({"a": {"b", "c"}, "b": {"c"}, "c": set()}) is None


def test_no_import_circle_in_the_packages():
    """No module imports, even inside a function, a module that imports it back."""
    graph = import_graph()
    assert "sb3_repmt.common.representation_sac" in graph
    assert find_cycle(graph) is None


def _function_lengths(path: Path) -> list[tuple[str, int]]:
    """(name, lines without the docstring) of every function and method in ``path``."""
    lengths = []
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
            assert node.end_lineno is not None
            lines = node.end_lineno - node.lineno + 1
            first = node.body[0]
            if isinstance(first, ast.Expr) and isinstance(first.value, ast.Constant):
                assert first.end_lineno is not None
                lines -= first.end_lineno - first.lineno + 1
            lengths.append((f"{path.name}:{node.lineno} {node.name}", lines))
    return lengths


def test_no_function_longer_than_80_lines():
    """Every function of both packages fits a screen or two (its docstring aside)."""
    too_long = [
        (name, lines)
        for path in _modules().values()
        for name, lines in _function_lengths(path)
        if lines > (MAX_TRAIN_LINES if name.endswith(" train") else MAX_FUNCTION_LINES)
    ]
    assert too_long == []
