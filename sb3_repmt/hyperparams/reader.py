"""Reading configuration text without running it: rl-zoo yaml and ``policy_kwargs`` strings.

rl-zoo3 writes ``policy_kwargs`` as Python text (``"dict(net_arch=[256, 256])"``) and ``eval``s
it, and saves ``config.yml`` files with Python tags that only yaml's unsafe loader reads. A yaml
file given with ``--conf-dir`` or found beside a model is data, not code: here it is read with
yaml's safe loader (plus the two tags rl-zoo3 writes, ``OrderedDict`` and ``tuple``), and
``policy_kwargs`` are evaluated by a small interpreter that knows literals, ``dict(...)``,
arithmetic and ``nn.*`` / ``th.*`` / ``np.*`` names, and refuses everything else.
"""

from __future__ import annotations

import ast
import operator
from pathlib import Path
from typing import Any

import yaml

_BINARY_OPERATORS = {
    ast.Add: operator.add,
    ast.Sub: operator.sub,
    ast.Mult: operator.mul,
    ast.Div: operator.truediv,
    ast.FloorDiv: operator.floordiv,
    ast.Pow: operator.pow,
}
_UNARY_OPERATORS = {ast.USub: operator.neg, ast.UAdd: operator.pos}
_ACCEPTED = (
    "accepted: literals (numbers, strings, True/False/None, lists, tuples, {...}), dict(...), "
    "arithmetic on numbers, and nn.* / th.* classes (modules, optimizers, dtypes)"
)


class UnsafeConfigError(ValueError):
    """Configuration text asks for something the safe reader does not run."""


def _roots() -> dict[str, Any]:
    import numpy as np
    import torch as th
    from torch import nn

    return {"nn": nn, "th": th, "torch": th, "np": np, "numpy": np}


def _allowed_value(value: Any) -> bool:
    """Names may resolve to network modules, optimizers, torch dtypes or numbers only."""
    import torch as th

    if isinstance(value, bool | int | float | th.dtype):
        return True
    return isinstance(value, type) and issubclass(value, th.nn.Module | th.optim.Optimizer)


class _Interpreter:
    def __init__(self) -> None:
        self.roots = _roots()

    def eval(self, node: ast.AST) -> Any:
        method = getattr(self, f"_{type(node).__name__}", None)
        if method is None:
            raise UnsafeConfigError(f"{type(node).__name__} expressions are not allowed")
        return method(node)

    def _Constant(self, node: ast.Constant) -> Any:
        if not isinstance(node.value, bool | int | float | str | type(None)):
            raise UnsafeConfigError(f"the constant {node.value!r} is not allowed")
        return node.value

    def _List(self, node: ast.List) -> list[Any]:
        return [self.eval(e) for e in node.elts]

    def _Tuple(self, node: ast.Tuple) -> tuple[Any, ...]:
        return tuple(self.eval(e) for e in node.elts)

    def _Dict(self, node: ast.Dict) -> dict[Any, Any]:
        if any(k is None for k in node.keys):
            raise UnsafeConfigError("'**' unpacking is not allowed")
        return {self.eval(k): self.eval(v) for k, v in zip(node.keys, node.values, strict=True)}  # type: ignore[arg-type]

    def _Call(self, node: ast.Call) -> dict[str, Any]:
        if not (isinstance(node.func, ast.Name) and node.func.id == "dict") or node.args:
            raise UnsafeConfigError(
                f"the call {ast.unparse(node)!r} is not allowed (only dict(k=v))"
            )
        if any(k.arg is None for k in node.keywords):
            raise UnsafeConfigError("'**' unpacking is not allowed")
        return {k.arg: self.eval(k.value) for k in node.keywords}  # type: ignore[misc]

    def _Attribute(self, node: ast.Attribute) -> Any:
        parts = []
        current: ast.AST = node
        while isinstance(current, ast.Attribute):
            parts.append(current.attr)
            current = current.value
        if not isinstance(current, ast.Name) or current.id not in self.roots:
            raise UnsafeConfigError(f"the name {ast.unparse(node)!r} is not allowed")
        value = self.roots[current.id]
        for part in reversed(parts):
            if part.startswith("_") or not hasattr(value, part):
                raise UnsafeConfigError(f"the name {ast.unparse(node)!r} is not allowed")
            value = getattr(value, part)
        if not _allowed_value(value):
            raise UnsafeConfigError(
                f"{ast.unparse(node)!r} is not a network module, optimizer, dtype or number"
            )
        return value

    def _Name(self, node: ast.Name) -> Any:
        raise UnsafeConfigError(f"the name {node.id!r} is not allowed")

    def _UnaryOp(self, node: ast.UnaryOp) -> Any:
        operand = self.eval(node.operand)
        if type(node.op) not in _UNARY_OPERATORS or not isinstance(operand, int | float):
            raise UnsafeConfigError(f"{ast.unparse(node)!r} is not arithmetic on a number")
        return _UNARY_OPERATORS[type(node.op)](operand)

    def _BinOp(self, node: ast.BinOp) -> Any:
        left, right = self.eval(node.left), self.eval(node.right)
        numbers = all(isinstance(v, int | float) and not isinstance(v, bool) for v in (left, right))
        if type(node.op) not in _BINARY_OPERATORS or not numbers:
            raise UnsafeConfigError(f"{ast.unparse(node)!r} is not arithmetic on numbers")
        if isinstance(node.op, ast.Pow) and abs(right) > 64:
            raise UnsafeConfigError(f"the exponent of {ast.unparse(node)!r} is too large")
        return _BINARY_OPERATORS[type(node.op)](left, right)


def safe_policy_kwargs(text: str, where: str = "policy_kwargs") -> dict[str, Any]:
    """Evaluate a ``policy_kwargs`` string of an rl-zoo yaml entry without running code.

    :param text: e.g. ``"dict(net_arch=[256, 256], activation_fn=nn.ReLU)"``.
    :param where: what to name in the error (the file and key).
    :return: the keyword arguments.
    :raises UnsafeConfigError: (a ``ValueError``) naming ``where`` for anything else.
    """
    try:
        tree = ast.parse(text.strip(), mode="eval")
    except SyntaxError as error:
        raise UnsafeConfigError(
            f"{where}: {text!r} is not a Python expression ({error.msg})"
        ) from None
    try:
        value = _Interpreter().eval(tree.body)
    except UnsafeConfigError as error:
        raise UnsafeConfigError(f"{where}: {text!r}: {error}; {_ACCEPTED}") from None
    except (ArithmeticError, TypeError) as error:
        raise UnsafeConfigError(f"{where}: {text!r}: {error}") from None
    if not isinstance(value, dict):
        raise UnsafeConfigError(f"{where}: {text!r} must give a dict, not {type(value).__name__}")
    return value


class _ZooConfigLoader(yaml.SafeLoader):
    """yaml's safe loader plus the two Python tags rl-zoo3's ``config.yml`` holds."""


def _ordered_dict(loader: yaml.SafeLoader, node: yaml.Node) -> dict[Any, Any]:
    # rl-zoo3 dumps OrderedDict(pairs) as the apply-tag with the argument list [pairs].
    args = loader.construct_sequence(node, deep=True)  # type: ignore[arg-type]
    pairs = args[0] if args else []
    return {key: value for key, value in pairs}


def _tuple(loader: yaml.SafeLoader, node: yaml.Node) -> tuple[Any, ...]:
    return tuple(loader.construct_sequence(node, deep=True))  # type: ignore[arg-type]


_ZooConfigLoader.add_constructor(
    "tag:yaml.org,2002:python/object/apply:collections.OrderedDict", _ordered_dict
)
_ZooConfigLoader.add_constructor("tag:yaml.org,2002:python/tuple", _tuple)


def safe_load_yaml(text: str, where: str) -> Any:
    """Parse yaml with the safe loader (and rl-zoo3's ``OrderedDict``/``tuple`` tags).

    :raises UnsafeConfigError: for any other Python tag (the file would run code under yaml's
        unsafe loader) or a malformed file, naming ``where``.
    """
    try:
        return yaml.load(text, Loader=_ZooConfigLoader)
    except yaml.constructor.ConstructorError as error:
        raise UnsafeConfigError(
            f"{where}: {error.problem}{_at(error.problem_mark)}; only plain yaml and rl-zoo3's "
            "OrderedDict/tuple tags are read, never Python objects"
        ) from None
    except yaml.YAMLError as error:
        problem = getattr(error, "problem", None) or type(error).__name__
        raise UnsafeConfigError(
            f"{where} is not valid yaml: {problem}{_at(getattr(error, 'problem_mark', None))}"
        ) from None


def _at(mark: Any) -> str:
    return f" (line {mark.line + 1}, column {mark.column + 1})" if mark is not None else ""


def read_zoo_config(path: str | Path) -> dict[str, Any]:
    """rl-zoo3's ``config.yml`` saved beside a model, read without running anything."""
    path = Path(path)
    data = safe_load_yaml(path.read_text(), str(path))
    if isinstance(data, list):  # an OrderedDict at the top written as pairs
        data = dict(data)
    if not isinstance(data, dict):
        raise UnsafeConfigError(f"{path} must hold a mapping, not {type(data).__name__}")
    return data
