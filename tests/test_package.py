"""The shape of the package: the plugin and the experiment harness apart (the harness imports the
plugin, never the reverse), no import circle, short functions (a newcomer reads them).

The import graph has an edge from a module to every package module it imports, at module level or
inside a function; to the parent packages of each (importing ``a.b.c`` runs ``a/__init__`` and
``a/b/__init__`` first); and to the modules it imports lazily by name: the ``"module:attribute"`` of
the registry's ``AlgorithmSpec(class_path=...)`` and of gymnasium's ``register(entry_point=...)``,
and the values of a ``_LAZY`` table. A module's edges to its own packages are left out: Python has
imported those first.

A forward is where a 1.0 name that moved now lives: a shim's ``moved_module(...)``, a
``moved_names(...)`` table, the package's ``_MOVED`` table. The module asked for the old name does
not use it itself, so forwards are no edges of the graph the circles are looked for in; they are
edges of the graph that says who reaches the harness.
"""

from __future__ import annotations

import ast
import re
from collections.abc import Iterator
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = {"sb3_repmt": ROOT / "sb3_repmt", "multitask_quad": ROOT / "envs" / "multitask_quad"}
MAX_FUNCTION_LINES = 80
MAX_TRAIN_LINES = 130  # an algorithm's ``train`` method: the update step, read in one piece

HARNESS = "sb3_repmt.harness"
# The program's entry point (``python -m sb3_repmt``): it runs the harness's CLI, and is no
# library module, so it may import the harness.
ENTRY_POINT = "sb3_repmt.__main__"
# The 1.0 paths of the modules that moved to the harness: each only re-exports (see
# test_the_shims_only_re_export).
SHIMS = {
    "sb3_repmt.protocol": "sb3_repmt.harness.protocol",
    "sb3_repmt.reproduce": "sb3_repmt.harness.reproduce",
    "sb3_repmt.report": "sb3_repmt.harness.report",
    "sb3_repmt.report_figures": "sb3_repmt.harness.report_figures",
    "sb3_repmt.evaluation": "sb3_repmt.harness.evaluation",
    "sb3_repmt.common.checkpoint": "sb3_repmt.harness.checkpoint",
}
# Plugin modules that keep their own names and forward a few 1.0 names that moved to the harness
# (``sb3_repmt.evaluate``, ``sb3_repmt.cli.main``, ...): the harness modules they may reach, and
# only through those tables.
MOVED_NAME_TABLES = {
    "sb3_repmt": {HARNESS, "sb3_repmt.harness.evaluation"},
    "sb3_repmt.cli": {HARNESS, "sb3_repmt.harness.cli"},
}
# The algorithms themselves: what the registry, rl-zoo3's integration, the CLI and the harness
# build on.
ALGORITHM_LAYER = ("sb3_repmt.repmt_sac", "sb3_repmt.ctrl_sac", "sb3_repmt.common")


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


MODULE_PATH = re.compile(r"([A-Za-z_][\w.]*):\w*")  # "module:attribute", or its f-string head
LAZY_KEYWORDS = ("class_path", "entry_point")  # "module:attribute" imported when first used
FORWARDERS = ("moved_module", "moved_names")


def _statement_imports(tree: ast.AST) -> Iterator[str]:
    """The dotted names the import statements of ``tree`` import."""
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            yield from (alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            yield node.module
            yield from (f"{node.module}.{alias.name}" for alias in node.names)


def _table(node: ast.AST, name: str) -> ast.Dict | None:
    """The dict of ``node`` when it is the assignment ``name = {...}``."""
    if not isinstance(node, ast.Assign) or not isinstance(node.value, ast.Dict):
        return None
    named = any(isinstance(t, ast.Name) and t.id == name for t in node.targets)
    return node.value if named else None


def _imports_by_name(tree: ast.AST) -> Iterator[str]:
    """The modules ``tree`` names to import later: its ``class_path=`` and ``entry_point=``
    paths, and the values of its ``_LAZY`` table."""
    for node in ast.walk(tree):
        if isinstance(node, ast.keyword) and node.arg in LAZY_KEYWORDS:
            if isinstance(node.value, ast.Constant) and isinstance(node.value.value, str):
                yield node.value.value.partition(":")[0]
        elif (lazy := _table(node, "_LAZY")) is not None:
            yield from (v.value for v in lazy.values if isinstance(v, ast.Constant))


def _paths_in(node: ast.AST) -> Iterator[str]:
    """The module names, ``"module:attribute"`` strings and f-strings that start with one, in
    ``node`` (as modules)."""
    for sub in ast.walk(node):
        if isinstance(sub, ast.Constant) and isinstance(sub.value, str):
            if match := MODULE_PATH.fullmatch(sub.value):
                yield match.group(1)
            elif re.fullmatch(r"[A-Za-z_][\w]*(\.\w+)+", sub.value):
                yield sub.value
        elif isinstance(sub, ast.JoinedStr) and sub.values:
            head = sub.values[0]
            if isinstance(head, ast.Constant) and (match := MODULE_PATH.match(str(head.value))):
                yield match.group(1)


def _forwards(tree: ast.AST) -> Iterator[str]:
    """The modules ``tree`` forwards moved 1.0 names to (see the module docstring)."""
    for node in ast.walk(tree):
        if isinstance(node, ast.Call) and getattr(node.func, "id", None) in FORWARDERS:
            yield from _paths_in(node)
        elif (moved := _table(node, "_MOVED")) is not None:
            yield from _paths_in(moved)


def import_graph(lazy: bool = True, forwards: bool = False) -> dict[str, set[str]]:
    """Module -> the package modules it imports (see the module docstring): its import
    statements, with ``lazy`` its imports by name, with ``forwards`` its forwards; each with its
    parent packages."""
    modules = _modules()
    graph: dict[str, set[str]] = {name: set() for name in modules}
    for name, path in modules.items():
        tree = ast.parse(path.read_text())
        names = {
            *_statement_imports(tree),
            *(_imports_by_name(tree) if lazy else ()),
            *(_forwards(tree) if forwards else ()),
        }
        for target in names:
            while target and target not in modules:
                target = target.rpartition(".")[0]
            parts = target.split(".") if target else []
            for i in range(1, len(parts) + 1):  # the target and every package above it
                reached = ".".join(parts[:i])
                if reached != name and not name.startswith(f"{reached}."):
                    graph[name].add(reached)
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


def _is_harness(module: str) -> bool:
    return module == HARNESS or module.startswith(f"{HARNESS}.")


def _in(module: str, packages: tuple[str, ...]) -> bool:
    return any(module == p or module.startswith(f"{p}.") for p in packages)


def test_find_cycle_finds_a_circle_and_accepts_a_tree():
    """The checker itself: a circle is found, a tree is not one."""
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert find_cycle({"a": {"b", "c"}, "b": {"c"}, "c": set()}) is None


def test_the_graph_follows_class_paths_lazy_tables_shims_and_parent_packages():
    """The edges a plain import scan misses are there."""
    graph = import_graph()
    # the registry's class paths ("sb3_repmt.repmt_sac:RepMTSAC"), gymnasium's entry point
    assert {"sb3_repmt.repmt_sac", "sb3_repmt.ctrl_sac"} <= graph["sb3_repmt.algorithms"]
    assert "sb3_repmt.repmt_sac" not in import_graph(lazy=False)["sb3_repmt.algorithms"]
    assert "multitask_quad.env" in graph["multitask_quad"]
    # the package's _LAZY table; its moved names are forwards, not edges
    assert "sb3_repmt.common.finetune" in graph["sb3_repmt"]
    assert "sb3_repmt.harness.evaluation" not in graph["sb3_repmt"]
    forwarded = import_graph(forwards=True)
    assert "sb3_repmt.harness.evaluation" in forwarded["sb3_repmt"]
    assert "sb3_repmt.harness.cli" in forwarded["sb3_repmt.cli"]  # an f-string's module
    # a shim's new module and its renamed names' modules
    assert {"sb3_repmt.harness.reproduce", "sb3_repmt.harness.workers"} <= forwarded[
        "sb3_repmt.reproduce"
    ]
    # importing sb3_repmt.common.utils runs sb3_repmt/common/__init__.py first
    assert {"sb3_repmt.common.utils", "sb3_repmt.common"} <= graph["sb3_repmt.harness.protocol"]
    # and a module's own packages are not edges
    assert "sb3_repmt.harness" not in graph["sb3_repmt.harness.protocol"]


def test_no_import_circle_in_the_packages():
    """No module imports, even inside a function or by name (the registry's class paths), a
    module that imports it back, the parent packages' ``__init__`` included."""
    graph = import_graph()
    assert "sb3_repmt.common.representation_sac" in graph
    assert find_cycle(graph) is None


def test_no_plugin_module_imports_the_harness():
    """Outside sb3_repmt.harness, only the entry point, the shims and the moved-name tables reach
    the harness, each only the modules it forwards to; the env imports nothing of sb3_repmt."""
    graph = import_graph(forwards=True)
    for module, targets in graph.items():
        reached = {t for t in targets if _is_harness(t)}
        if module.startswith("multitask_quad"):
            assert not {t for t in targets if t.startswith("sb3_repmt")}, module
        elif _is_harness(module) or module == ENTRY_POINT:
            continue
        elif module in SHIMS:
            assert SHIMS[module] in reached, module
        else:
            assert reached == MOVED_NAME_TABLES.get(module, set()), module
    assert graph[ENTRY_POINT] & {"sb3_repmt.harness.cli"}


def _shim_call(path: Path) -> ast.Call:
    """The ``moved_module(...)`` call of a shim, after checking the shim holds nothing else."""
    body = ast.parse(path.read_text()).body
    assert len(body) == 3, f"{path}: a docstring, one import, one assignment"
    doc, imported, assigned = body
    assert isinstance(doc, ast.Expr) and isinstance(doc.value, ast.Constant)
    assert ast.unparse(imported) == "from sb3_repmt._moved import moved_module"
    assert isinstance(assigned, ast.Assign) and isinstance(assigned.value, ast.Call)
    assert ast.unparse(assigned.targets[0]) == "(__getattr__, __dir__)"
    return assigned.value


def test_the_shims_only_re_export():
    """Each shim is its docstring, the import of ``moved_module`` and the one call that forwards
    every name to its new module (renamed names to ``"module:name"`` paths), and no other module
    of the plugin is one."""
    modules = _modules()
    for shim, new in SHIMS.items():
        call = _shim_call(modules[shim])
        assert ast.unparse(call.func) == "moved_module"
        assert [ast.unparse(a) for a in call.args[:2]] == ["__name__", repr(new)]
        if len(call.args) == 3:
            renamed = ast.literal_eval(call.args[2])
            for path in renamed.values():
                module, _, name = path.partition(":")
                assert name and (_is_harness(module) or module == "sb3_repmt.algorithms"), path
        assert len(call.args) <= 3 and not call.keywords
    calling = {
        name
        for name, path in modules.items()
        if "moved_module(" in path.read_text() and name != "sb3_repmt._moved"
    }
    assert calling == set(SHIMS)


def _algorithm_layer_imports(forbidden: tuple[str, ...]) -> dict[str, set[str]]:
    """Per module of the algorithm layer (but the shim), the ``forbidden`` modules it reaches."""
    graph = import_graph(forwards=True)
    found = {}
    for module, targets in graph.items():
        if _in(module, ALGORITHM_LAYER) and module not in SHIMS:
            bad = {t for t in targets if _in(t, forbidden)}
            if bad:
                found[module] = bad
    return found


def test_the_algorithm_layer_imports_neither_the_harness_nor_the_cli():
    """The algorithms (sb3_repmt.repmt_sac, .ctrl_sac, .common) import nothing of the harness and
    not the command line."""
    assert _algorithm_layer_imports((HARNESS, "sb3_repmt.cli")) == {}


def test_the_algorithm_layer_imports_neither_the_registry_nor_the_zoo():
    """The algorithms import neither the registry (sb3_repmt.algorithms) nor the rl-zoo3
    integration (sb3_repmt.zoo): both are built on the algorithms."""
    assert _algorithm_layer_imports(("sb3_repmt.algorithms", "sb3_repmt.zoo")) == {}


def _function_lengths(path: Path) -> list[tuple[str, int, bool]]:
    """(name, lines without the docstring, whether it is a method named ``train``) of every
    function and method in ``path``."""
    tree = ast.parse(path.read_text())
    train_methods = {
        id(item)
        for node in ast.walk(tree)
        if isinstance(node, ast.ClassDef)
        for item in node.body
        if isinstance(item, ast.FunctionDef) and item.name == "train"
    }
    lengths = []
    for node in ast.walk(tree):
        if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
            assert node.end_lineno is not None
            lines = node.end_lineno - node.lineno + 1
            first = node.body[0]
            if isinstance(first, ast.Expr) and isinstance(first.value, ast.Constant):
                assert first.end_lineno is not None
                lines -= first.end_lineno - first.lineno + 1
            lengths.append(
                (f"{path.name}:{node.lineno} {node.name}", lines, id(node) in train_methods)
            )
    return lengths


def test_no_function_longer_than_80_lines_and_no_train_method_longer_than_130():
    """Every function of both packages fits a screen or two (its docstring aside); an
    algorithm's ``train`` method, the update step read in one piece, up to 130 lines."""
    lengths = [entry for path in _modules().values() for entry in _function_lengths(path)]
    assert any(is_train for *_, is_train in lengths)  # the exemption has something to exempt
    too_long = [
        (name, lines)
        for name, lines, is_train in lengths
        if lines > (MAX_TRAIN_LINES if is_train else MAX_FUNCTION_LINES)
    ]
    assert too_long == []
