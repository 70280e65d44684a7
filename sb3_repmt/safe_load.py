"""Loading an SB3 model file without unpickling anything.

SB3's format stores every attribute that is not plain JSON (the policy class, the spaces, the
learning-rate schedule, ...) as a cloudpickle, and ``load`` unpickles them: a crafted file runs
code when it is loaded. The weights are safe already (SB3 reads them with
``torch.load(weights_only=True)``). :func:`safe_custom_objects` rebuilds each pickled attribute
from what is readable without running it: the file's plain JSON fields (SB3 writes a readable
copy of each pickled object's fields beside it), the algorithm class, the env, and for two small
values (``train_freq``, the frequency and unit of a ``TrainFreq``) the pickle's opcodes, read
with :mod:`pickletools` and never executed. They go to SB3's ``load`` as ``custom_objects``,
which then unpickles nothing.

Rebuilt: ``policy_class`` (one of the algorithm's own policy classes, matched by module and
name), ``replay_buffer_class`` (SB3's plain buffers and this package's n-step one),
``observation_space`` and ``action_space`` (``Box`` and ``Discrete`` and a ``Dict`` of them,
from their readable fields; checked against the env's when one is given), ``lr_schedule``
(SB3 rebuilds it from ``learning_rate``), a ``learning_rate`` in SB3's ``ConstantSchedule`` or
``LinearSchedule`` (rl-zoo3's, from their numbers), ``train_freq`` and numpy scalars (TQC's
``target_entropy``; from the pickle's opcodes, not run), ``policy_kwargs`` with an activation
or optimizer class (torch's own, by name). Reset, since they are run-time caches and not part
of the model: ``_last_obs``, ``_last_original_obs``, ``_last_episode_starts`` (the next
``learn()`` resets the env, as after ``load(env=...)``), ``ep_info_buffer`` and
``ep_success_buffer`` (the rollout statistics start empty). Anything else that is pickled (a
learning-rate schedule function, action noise, a custom class) cannot be rebuilt: the load is
refused in one line naming the attribute; ``trusted=True`` (``--trust-model`` on the command
line) loads it with SB3's unpickling, for files you trust.
"""

from __future__ import annotations

import base64
import pickletools
import re
from pathlib import Path
from typing import Any

import numpy as np
from gymnasium import spaces

__all__ = ["UnsafeModelError", "safe_custom_objects"]

# Run-time caches: reset on a safe load.
_RESET = ("_last_obs", "_last_original_obs", "_last_episode_starts")
_EMPTY = ("ep_info_buffer", "ep_success_buffer")
_REPLAY_BUFFERS = {
    "stable_baselines3.common.buffers": ("ReplayBuffer", "DictReplayBuffer", "NStepReplayBuffer"),
    "sb3_repmt.common.buffers": ("DictNStepReplayBuffer",),
}
_TORCH_CLASS = re.compile(r"^<class '(torch\.(?:nn|optim)\.[\w.]+)'>$")
_BOX = re.compile(
    r"Box\((?P<low>.+?), (?P<high>.+?), \((?P<shape>[\d, ]*)\), (?P<dtype>\w+)\)", re.S
)
_DISCRETE = re.compile(r"Discrete\((?P<n>\d+)(?:, start=(?P<start>-?\d+))?\)")


class UnsafeModelError(ValueError):
    """A model file holds a pickled attribute that cannot be rebuilt without running it."""


def _refuse(path: Path, name: str, why: str) -> UnsafeModelError:
    return UnsafeModelError(
        f"{str(path)!r}: the attribute {name!r} ({why}) can only be loaded by unpickling it, "
        "which runs code from the file; load it only if you trust the file: trusted=True "
        "(sb3_repmt.load_model) or --trust-model (sb3-repmt commands)"
    )


def _qualname(fields: dict[str, Any]) -> str | None:
    """A class's name from the readable copy of its ``__init__`` (``<function Name.__init__ at
    0x...>``), None without one."""
    match = re.match(r"<function ([\w.]+)\.__init__ at ", str(fields.get("__init__", "")))
    return match.group(1) if match else None


def _policy_class(path: Path, fields: dict[str, Any], algorithm: type[Any]) -> type[Any]:
    candidates = {cls for cls in algorithm.policy_aliases.values()}
    module, name = fields.get("__module__"), _qualname(fields)
    found = [c for c in candidates if c.__module__ == module and c.__qualname__ == name]
    if not found:  # a class without its own __init__: its docstring tells it apart
        found = [
            c for c in candidates if c.__module__ == module and c.__doc__ == fields.get("__doc__")
        ]
    if len(found) != 1:
        raise _refuse(
            path, "policy_class", f"a policy of {module!r}, not one of {algorithm.__name__}'s"
        )
    return found[0]


def _replay_buffer_class(path: Path, fields: dict[str, Any]) -> type[Any]:
    import importlib

    module, name = fields.get("__module__"), _qualname(fields)
    if name not in _REPLAY_BUFFERS.get(str(module), ()):
        raise _refuse(path, "replay_buffer_class", f"{module}.{name}")
    return getattr(importlib.import_module(str(module)), str(name))  # type: ignore[no-any-return]


def _bounds(text: str, shape: tuple[int, ...], dtype: np.dtype) -> np.ndarray:
    """A Box bound from its printed form: one number, or a printed array of ``shape``."""
    text = text.strip()
    if "..." in text:
        raise ValueError("a bound printed in part")
    values = np.array(text.replace("[", " ").replace("]", " ").split(), dtype=np.float64)
    if values.size == 1:
        return np.full(shape, values[0], dtype=dtype)
    if values.size != int(np.prod(shape)):
        raise ValueError(f"a bound of {values.size} numbers for the shape {shape}")
    return values.reshape(shape).astype(dtype)


def _space_from_text(text: str) -> spaces.Space[Any]:
    """``Box(...)`` or ``Discrete(...)`` from their printed form."""
    text = text.strip()
    box = _BOX.fullmatch(text)
    if box is not None:
        shape = tuple(int(n) for n in box["shape"].replace(" ", "").split(",") if n)
        dtype = np.dtype(box["dtype"])
        low, high = (_bounds(box[key], shape, dtype) for key in ("low", "high"))
        return spaces.Box(low, high, shape, dtype)  # type: ignore[arg-type]
    discrete = _DISCRETE.fullmatch(text)
    if discrete is not None:
        return spaces.Discrete(int(discrete["n"]), start=int(discrete["start"] or 0))
    raise ValueError(f"a space printed as {text[:60]!r}")


def _split_dict_text(text: str) -> dict[str, str]:
    """``{'a': Box(...), 'b': Discrete(3)}`` (a Dict space's printed ``spaces``) by key."""
    parts, depth, key, start = {}, 0, None, 0
    body = text.strip()
    if not (body.startswith("{") and body.endswith("}")):
        raise ValueError("not a printed dict")
    body = body[1:-1]
    for match in re.finditer(r"'([^']+)': |[()\[\]]|, (?=')", body):
        token = match.group(0)
        if token in "([":
            depth += 1
        elif token in ")]":
            depth -= 1
        elif depth == 0 and match.group(1) is not None:
            if key is not None:
                parts[key] = body[start : match.start()].rstrip(", ")
            key, start = match.group(1), match.end()
    if key is not None:
        parts[key] = body[start:].rstrip(", ")
    return parts


def _space(path: Path, name: str, fields: dict[str, Any], kind: str) -> spaces.Space[Any]:
    try:
        if kind.endswith("Dict'>"):
            return spaces.Dict(
                {k: _space_from_text(v) for k, v in _split_dict_text(fields["spaces"]).items()}
            )
        if kind.endswith("Box'>"):
            shape, dtype = tuple(fields["_shape"]), np.dtype(fields["dtype"])
            low = _bounds(str(fields.get("low") or fields["low_repr"]), shape, dtype)
            high = _bounds(str(fields.get("high") or fields["high_repr"]), shape, dtype)
            return spaces.Box(low, high, shape, dtype)  # type: ignore[arg-type]
        if kind.endswith("Discrete'>"):
            return spaces.Discrete(int(fields["n"]), start=int(fields.get("start", 0)))
    except (KeyError, ValueError, TypeError) as error:
        raise _refuse(path, name, f"a {kind} whose fields do not rebuild it: {error}") from None
    raise _refuse(path, name, f"a {kind}")


def _train_freq(path: Path, serialized: str) -> tuple[int, str]:
    """A ``TrainFreq``'s frequency and unit, read from the pickle's opcodes (not run)."""
    ints, strings = [], []
    for opcode, arg, _ in pickletools.genops(base64.b64decode(serialized)):
        if opcode.name in ("BININT", "BININT1", "BININT2", "INT", "LONG1") and not isinstance(
            arg, bool
        ):
            ints.append(int(arg))
        elif opcode.name in ("SHORT_BINUNICODE", "BINUNICODE", "UNICODE") and arg in (
            "step",
            "episode",
        ):
            strings.append(str(arg))
    if len(ints) != 1 or len(strings) != 1:
        raise _refuse(path, "train_freq", "a TrainFreq whose frequency and unit are not readable")
    return ints[0], strings[0]


def _numpy_scalar(path: Path, name: str, serialized: str) -> Any:
    """A numpy scalar (``np.float32(-2.0)``, as TQC's ``target_entropy``), read from the
    pickle's opcodes (its dtype code and raw bytes; nothing is run)."""
    codes, blobs = [], []
    for opcode, arg, _ in pickletools.genops(base64.b64decode(serialized)):
        if opcode.name in ("SHORT_BINUNICODE", "BINUNICODE") and re.fullmatch(
            r"[fiub]\d", str(arg)
        ):
            codes.append(str(arg))
        elif opcode.name in ("SHORT_BINBYTES", "BINBYTES"):
            blobs.append(bytes(arg))
    if len(codes) != 1 or len(blobs) != 1 or len(blobs[0]) != np.dtype(codes[0]).itemsize:
        raise _refuse(path, name, "a numpy scalar whose value is not readable")
    return np.frombuffer(blobs[0], dtype=np.dtype(codes[0]).newbyteorder("<"))[0]


_SCHEDULES = {
    "ConstantSchedule": ("val",),
    "LinearSchedule": ("start", "end", "end_fraction"),
}


def _schedule(path: Path, name: str, fields: dict[str, Any], kind: str) -> Any:
    """SB3's schedule classes (rl-zoo3 wraps a learning rate in ``ConstantSchedule``), from their
    numbers."""
    from stable_baselines3.common import utils

    match = re.fullmatch(r"<class 'stable_baselines3\.common\.utils\.(\w+)'>", kind)
    keys = _SCHEDULES.get(match.group(1), ()) if match else ()
    values = [fields.get(key) for key in keys]
    if not keys or not all(isinstance(v, int | float) and not isinstance(v, bool) for v in values):
        raise _refuse(path, name, kind or "a schedule")
    return getattr(utils, match.group(1))(*values)  # type: ignore[union-attr]


def _policy_kwargs(path: Path, fields: dict[str, Any]) -> dict[str, Any]:
    """policy_kwargs with classes of torch (an activation, an optimizer) among plain values."""
    import importlib

    rebuilt: dict[str, Any] = {}
    for key, value in fields.items():
        if key.startswith(":"):
            continue
        match = _TORCH_CLASS.match(value) if isinstance(value, str) else None
        if match is not None:
            module, _, name = match.group(1).rpartition(".")
            rebuilt[key] = getattr(importlib.import_module(module), name)
        elif isinstance(value, str) and value.startswith("<"):
            raise _refuse(path, f"policy_kwargs[{key!r}]", value[:60])
        else:
            rebuilt[key] = value
    return rebuilt


def safe_custom_objects(path: str | Path, algorithm: type[Any], env: Any = None) -> dict[str, Any]:
    """SB3 ``custom_objects`` that replace every pickled attribute of the model file ``path``,
    so that ``algorithm.load(path, custom_objects=...)`` unpickles nothing (see the module).

    :param algorithm: the SB3 algorithm class the file is loaded with
    :param env: the env the model will run on (None: the spaces come from the file's fields);
        its spaces must be the file's
    :raises UnsafeModelError: naming an attribute that cannot be rebuilt (one line)
    """
    from sb3_repmt.common.utils import read_saved_data

    path = Path(path)
    data = read_saved_data(path)
    objects: dict[str, Any] = {}
    for name, item in data.items():
        if not (isinstance(item, dict) and ":serialized:" in item):
            continue
        kind = str(item.get(":type:", ""))
        if name in _RESET or name in _EMPTY:
            objects[name] = None
        elif name == "policy_class":
            objects[name] = _policy_class(path, item, algorithm)
        elif name == "replay_buffer_class":
            objects[name] = _replay_buffer_class(path, item)
        elif name in ("observation_space", "action_space"):
            objects[name] = _space(path, name, item, kind)
        elif name == "learning_rate":
            objects[name] = _schedule(path, name, item, kind)
        elif name == "lr_schedule" and "learning_rate" in data:
            # SB3's _setup_model makes it from learning_rate (a number, or a schedule rebuilt
            # here or refused)
            objects[name] = None
        elif name == "train_freq":
            objects[name] = _train_freq(path, item[":serialized:"])
        elif name == "policy_kwargs":
            objects[name] = _policy_kwargs(path, item)
        elif kind.startswith("<class 'numpy.") and kind != "<class 'numpy.ndarray'>":
            objects[name] = _numpy_scalar(path, name, item[":serialized:"])
        else:
            raise _refuse(path, name, kind or "a pickled object")
    if env is not None:
        for name in ("observation_space", "action_space"):
            mine = getattr(env, name)
            if name in objects and objects[name] != mine:
                raise ValueError(
                    f"{str(path)!r}: its {name} {objects[name]} is not the env's {mine}"
                )
    return objects
