"""Training checkpoints that resume bit for bit: the model, its replay buffer, the envs and every
random generator, so that a long run stopped half-way (a crash, a kill, a job's time limit)
continues from its last checkpoint instead of from the beginning.

``model.save()`` alone is not enough to resume an off-policy run as if it had not stopped: SB3
saves the networks and optimizers but neither the replay buffer's transitions (its
``save_replay_buffer`` pickles the whole preallocated buffer) nor the training envs' episodes in
progress nor the global random generators (action sampling, minibatch sampling). A checkpoint
here holds all of it:

- ``model.zip``: :meth:`model.save` (networks, optimizers, entropy coefficient, step counters,
  the last observation);
- ``replay.npz``: the filled part of the replay buffer (``ReplayBuffer`` or ``DictReplayBuffer``);
- ``state.json`` and ``state.npz``: every training env's state (each wrapper's attributes, and
  the base env's ``get_state()`` snapshot, which :class:`~multitask_quad.env.MultiTaskQuadEnv`
  provides, or that of the outermost wrapper with ``get_state()`` / ``set_state()``, which then
  covers the layers inside it), the ``DummyVecEnv``'s buffers and its VecEnv wrappers'
  attributes (``VecNormalize``'s running statistics), the values the logger recorded since its
  last dump, the python / numpy / torch random generators, and ``extra``, what the caller wants
  back (a callback's state). They are JSON and numpy arrays, not a pickle: loading them runs
  nothing from the files. They hold plain values (None, numbers, strings, bytes, lists, tuples,
  dicts, deques), numpy arrays and scalars, tensors, numpy ``Generator`` objects, and instances
  of two listed classes (SB3's ``RunningMeanStd``, the quadrotor's ``Reference``). Wrapper
  attributes of other types (functions their constructors made, spaces) are not saved: the
  rebuilt env has them; anything else of another type is refused when saving.

Resuming is :func:`load_checkpoint` then ``model.learn(remaining, reset_num_timesteps=False)``;
the continuation is the uninterrupted run's, bit for bit, when the training is deterministic on
the device (CPU is; see ``tests/test_checkpoint.py``). Save from inside a callback is not
supported: call :func:`save_checkpoint` between two ``learn()`` calls, when the last step's
transition is stored and its gradient steps are done::

    model.learn(25_000)
    save_checkpoint(model, "ckpt")
    ...  # later, in a new process, with the env built as before
    model, extra = load_checkpoint(SAC, "ckpt", make_env())
    model.learn(75_000, reset_num_timesteps=False)
"""

from __future__ import annotations

import importlib
import json
import os
import random
import shutil
from collections import OrderedDict, deque
from pathlib import Path
from typing import Any

import numpy as np
import torch as th
from stable_baselines3.common.buffers import DictReplayBuffer, ReplayBuffer
from stable_baselines3.common.vec_env import DummyVecEnv, VecEnv

__all__ = [
    "CHECKPOINT_VERSION",
    "checkpoint_steps",
    "has_checkpoint",
    "load_checkpoint",
    "save_checkpoint",
]

CHECKPOINT_VERSION = 2
_FILES = ("model.zip", "replay.npz", "state.json", "state.npz", "meta.json")
# Version 1 kept the state in a pickle: still recognised, to be refused with the reason.
_FILES_V1 = ("model.zip", "replay.npz", "state.pkl", "meta.json")
# DummyVecEnv's attributes that change while it runs (the rest is set at construction).
_VEC_ENV_ATTRIBUTES = (
    "buf_obs",
    "buf_dones",
    "buf_rews",
    "buf_infos",
    "reset_infos",
    "_seeds",
    "_options",
)
# Replay buffer arrays, one row per buffer position.
_BUFFER_ARRAYS = ("observations", "next_observations", "actions", "rewards", "dones", "timeouts")


# The state files: JSON for the structure, an .npz (read without pickles) for the arrays. A
# tagged JSON object stands for what JSON has no type for; the classes it may name are these,
# restored without running anything from the file: a listed class's instance gets the file's
# attributes, a bit generator one of numpy's own by name.
_KIND = "__kind__"
_OBJECT_CLASSES = (
    ("stable_baselines3.common.running_mean_std", "RunningMeanStd"),
    ("multitask_quad.trajectories", "Reference"),
)
_BIT_GENERATORS = ("PCG64", "PCG64DXSM", "MT19937", "Philox", "SFC64")


class _Unsaved(TypeError):
    """A value of a type the state files do not hold."""


def _encode(value: Any, arrays: dict[str, np.ndarray], where: str) -> Any:
    """``value`` as JSON, its arrays (and bytes, numpy scalars, tensors) moved into ``arrays``.

    :raises _Unsaved: for a type the state files do not hold, naming ``where`` it is.
    """
    if value is None or isinstance(value, (bool, int, float, str)):
        return value

    def array(data: np.ndarray, kind: str, **fields: Any) -> dict[str, Any]:
        if data.dtype.hasobject:
            raise _Unsaved(f"{where}: an array of Python objects")
        key = f"a{len(arrays)}"
        arrays[key] = data
        return {_KIND: kind, "array": key, **fields}

    if isinstance(value, np.ndarray):
        return array(value, "ndarray")
    if isinstance(value, np.generic):
        return array(np.asarray(value), "scalar")
    if isinstance(value, bytes):
        return array(np.frombuffer(value, dtype=np.uint8), "bytes")
    if isinstance(value, th.Tensor):
        return array(value.detach().cpu().numpy(), "tensor")
    if isinstance(value, np.random.Generator):
        state = value.bit_generator.state
        return {_KIND: "generator", "state": _encode(state, arrays, f"{where}.bit_generator")}
    if type(value) in (list, tuple) or isinstance(value, deque):
        items = [_encode(item, arrays, f"{where}[{i}]") for i, item in enumerate(value)]
        if type(value) is list:
            return items
        if type(value) is tuple:
            return {_KIND: "tuple", "items": items}
        return {_KIND: "deque", "items": items, "maxlen": value.maxlen}
    if type(value) in (dict, OrderedDict):
        items = [
            [_encode(k, arrays, f"{where} key"), _encode(v, arrays, f"{where}[{k!r}]")]
            for k, v in value.items()
        ]
        if type(value) is dict and all(type(k) is str and k != _KIND for k in value):
            return {k: v for (k, _), (_, v) in zip(value.items(), items, strict=True)}
        return {_KIND: type(value).__name__, "items": items}
    name = (type(value).__module__, type(value).__qualname__)
    if name in _OBJECT_CLASSES:
        return {
            _KIND: "object",
            "class": ".".join(name),
            "attributes": _encode(dict(vars(value)), arrays, where),
        }
    raise _Unsaved(f"{where}: a {type(value).__module__}.{type(value).__qualname__}")


def _decode(value: Any, arrays: Any) -> Any:
    """What :func:`_encode` wrote, back (``arrays``: the opened .npz).

    :raises ValueError: for a tagged object that :func:`_encode` does not write.
    """
    if isinstance(value, list):
        return [_decode(item, arrays) for item in value]
    if not isinstance(value, dict):
        return value
    kind = value.get(_KIND)
    if kind is None:
        return {k: _decode(v, arrays) for k, v in value.items()}
    if kind in ("ndarray", "scalar", "bytes", "tensor"):
        data = arrays[value["array"]]
        if kind == "scalar":
            return data[()]
        if kind == "bytes":
            return data.tobytes()
        return th.from_numpy(data.copy()) if kind == "tensor" else data
    if kind == "generator":
        state = _decode(value["state"], arrays)
        name = state.get("bit_generator") if isinstance(state, dict) else None
        if name not in _BIT_GENERATORS:
            raise ValueError(f"a bit generator {name!r}; the state files hold {_BIT_GENERATORS}")
        generator = np.random.Generator(getattr(np.random, name)())
        generator.bit_generator.state = state
        return generator
    if kind in ("tuple", "deque"):
        items = [_decode(item, arrays) for item in value["items"]]
        return tuple(items) if kind == "tuple" else deque(items, maxlen=value["maxlen"])
    if kind in ("dict", "OrderedDict"):
        pairs = [(_decode(k, arrays), _decode(v, arrays)) for k, v in value["items"]]
        return dict(pairs) if kind == "dict" else OrderedDict(pairs)
    if kind == "object":
        module, _, name = str(value.get("class")).rpartition(".")
        if (module, name) not in _OBJECT_CLASSES:
            raise ValueError(
                f"an object of class {value.get('class')!r}; the state files hold "
                f"{['.'.join(c) for c in _OBJECT_CLASSES]}"
            )
        cls = getattr(importlib.import_module(module), name)
        instance = object.__new__(cls)
        instance.__dict__.update(_decode(value["attributes"], arrays))
        return instance
    raise ValueError(f"a value of kind {kind!r}, which the state files do not hold")


def _vec_env_layers(env: Any) -> tuple[list[Any], DummyVecEnv]:
    """The VecEnv wrappers of ``env`` (VecNormalize, ...), outermost first, and its DummyVecEnv."""
    if not isinstance(env, VecEnv):
        raise TypeError(f"a checkpoint needs the model's VecEnv, got {type(env).__name__}")
    wrappers, inner = [], env
    while not isinstance(inner, DummyVecEnv):
        if not hasattr(inner, "venv"):
            raise TypeError(
                f"checkpoints support a DummyVecEnv (what make_vec_env builds by default), not "
                f"{type(inner).__name__}: its envs live in other processes, where their state "
                "cannot be read"
            )
        wrappers.append(inner)
        inner = inner.venv
    return wrappers, inner


def _layers(env: Any) -> list[Any]:
    """The wrapper chain of one env, outermost first, ending with the base env."""
    layers = [env]
    while hasattr(layers[-1], "env") and layers[-1].env is not layers[-1]:
        layers.append(layers[-1].env)
    return layers


def _state_layer(layers: list[Any]) -> int:
    """The index of the outermost layer with ``get_state()`` / ``set_state()`` (usually the base
    env; a wrapper that has them covers the layers inside it, e.g. by replaying the episode)."""
    for index, layer in enumerate(layers):
        if all(callable(getattr(layer, name, None)) for name in ("get_state", "set_state")):
            return index
    raise TypeError(
        f"{type(layers[-1]).__name__} has no get_state() / set_state(), nor has any wrapper "
        "around it; a checkpoint needs them to save the episodes in progress (MultiTaskQuadEnv "
        "has them)"
    )


def _env_state(env: Any, arrays: dict[str, np.ndarray], where: str) -> list[Any]:
    layers = _layers(env)
    index = _state_layer(layers)
    states = [
        _wrapper_attributes(vars(layer), arrays, f"{where} {type(layer).__name__}")
        for layer in layers[:index]
    ]
    base = _encode(layers[index].get_state(), arrays, f"{where} get_state()")
    return [*states, {"base": base}]


def _wrapper_attributes(
    attributes: dict[str, Any], arrays: dict[str, np.ndarray], where: str
) -> dict[str, Any]:
    """A wrapper's attributes, encoded, but its inner env and what the state files do not hold:
    functions made in its constructor (FlattenObservation's), its spaces, which the rebuilt
    wrapper has already."""
    kept = {}
    for key, value in attributes.items():
        if key in ("env", "venv"):
            continue
        before = set(arrays)
        try:
            kept[key] = _encode(value, arrays, f"{where}.{key}")
        except _Unsaved:
            for name in set(arrays) - before:
                del arrays[name]
    return kept


def _set_env_state(env: Any, states: list[dict[str, Any]]) -> None:
    layers = _layers(env)
    layers = layers[: _state_layer(layers) + 1]
    kinds = [type(layer).__name__ for layer in layers]
    if len(states) != len(layers):
        raise ValueError(
            f"the checkpoint's env has {len(states)} layers, this one {len(layers)} ({kinds}): "
            "build the env as the checkpointed run did"
        )
    for layer, state in zip(layers[:-1], states[:-1], strict=True):
        layer.__dict__.update(state)
    layers[-1].set_state(states[-1]["base"])


# SB3's Logger keeps what was recorded since its last dump in these (a dump writes a CSV row).
_LOGGER_PENDING = ("name_to_value", "name_to_count", "name_to_excluded")


def _pending_logs(model: Any) -> dict[str, Any] | None:
    logger = getattr(model, "_logger", None)
    if logger is None:
        return None
    return {name: dict(getattr(logger, name)) for name in _LOGGER_PENDING}


def _buffer_arrays(buffer: ReplayBuffer) -> dict[str, np.ndarray]:
    """The buffer's arrays, flattened to ``name`` or ``name/key`` (dict observations)."""
    arrays: dict[str, np.ndarray] = {}
    for name in _BUFFER_ARRAYS:
        value = getattr(buffer, name, None)
        if isinstance(value, dict):
            arrays.update({f"{name}/{key}": array for key, array in value.items()})
        elif isinstance(value, np.ndarray):
            arrays[name] = value
    return arrays


def _check_buffer(buffer: Any) -> ReplayBuffer:
    if type(buffer) not in (ReplayBuffer, DictReplayBuffer):
        raise TypeError(
            f"checkpoints save SB3's ReplayBuffer or DictReplayBuffer, not {type(buffer).__name__}"
        )
    return buffer


def has_checkpoint(path: str | os.PathLike[str]) -> bool:
    """Whether ``path`` holds a complete checkpoint (or one left by a save that was killed)."""
    return _complete(Path(path)) or _complete(_old(Path(path)))


def checkpoint_steps(path: str | os.PathLike[str]) -> int:
    """The env steps the checkpoint in ``path`` was taken at (``FileNotFoundError`` if none)."""
    return int(json.loads((_readable(Path(path)) / "meta.json").read_text())["num_timesteps"])


def _readable(path: Path) -> Path:
    """The complete checkpoint folder of ``path``: itself, or the one a killed save left."""
    if _complete(path):
        return path
    if _complete(_old(path)):
        return _old(path)  # a save was killed between its two renames
    raise FileNotFoundError(f"{path} holds no complete checkpoint (needs {list(_FILES)})")


def _complete(path: Path) -> bool:
    return any(all((path / name).is_file() for name in files) for files in (_FILES, _FILES_V1))


def _old(path: Path) -> Path:
    return path.with_name(f".{path.name}.old")


def save_checkpoint(
    model: Any, path: str | os.PathLike[str], extra: dict[str, Any] | None = None
) -> None:
    """Write a checkpoint of ``model`` (an off-policy SB3 algorithm) into the folder ``path``.

    The folder is replaced atomically: a kill at any moment leaves the previous checkpoint or
    this one. ``extra`` (of the types the state files hold, see the module's docstring) comes back
    from :func:`load_checkpoint`.

    :raises TypeError: for an env that is not a ``DummyVecEnv`` of envs with ``get_state()`` /
        ``set_state()``, a replay buffer other than SB3's plain ones, or a state (an env's
        snapshot, ``extra``) of a type the state files do not hold.
    :raises OSError: when a file cannot be written (a full disk): the message names the
        checkpoint's folder; the previous checkpoint is kept and nothing half-written is left.
    """
    path = Path(path)
    wrappers, vec_env = _vec_env_layers(model.get_env())
    buffer = _check_buffer(model.replay_buffer)
    filled = buffer.buffer_size if buffer.full else buffer.pos
    state_arrays: dict[str, np.ndarray] = {}
    try:
        state = {
            "envs": [
                _env_state(env, state_arrays, f"env {i}") for i, env in enumerate(vec_env.envs)
            ],
            "vec_env": _encode(
                {name: getattr(vec_env, name) for name in _VEC_ENV_ATTRIBUTES},
                state_arrays,
                "vec_env",
            ),
            "vec_env_wrappers": [
                _wrapper_attributes(vars(wrapper), state_arrays, type(wrapper).__name__)
                for wrapper in wrappers
            ],
            "buffer": {"pos": int(buffer.pos), "full": bool(buffer.full)},
            "rng": _encode(
                {
                    "python": random.getstate(),
                    "numpy": np.random.get_state(),
                    "torch": th.get_rng_state(),
                    "cuda": th.cuda.get_rng_state_all() if th.cuda.is_initialized() else None,
                },
                state_arrays,
                "rng",
            ),
            "extra": _encode(extra or {}, state_arrays, "extra"),
            "logger": _encode(_pending_logs(model), state_arrays, "logger"),
        }
    except _Unsaved as error:
        raise TypeError(
            f"a checkpoint cannot save {error}: it holds None, bool, int, float, str, bytes, "
            "lists, tuples, dicts, deques, numpy arrays and scalars, tensors, numpy generators "
            f"and {['.'.join(c) for c in _OBJECT_CLASSES]}"
        ) from None
    partial = path.with_name(f".{path.name}.partial")
    shutil.rmtree(partial, ignore_errors=True)
    try:
        partial.mkdir(parents=True)
        model.save(partial / "model.zip")
        arrays = {name: array[:filled] for name, array in _buffer_arrays(buffer).items()}
        with open(partial / "replay.npz", "wb") as f:
            np.savez(f, **arrays)
        (partial / "state.json").write_text(json.dumps(state))
        with open(partial / "state.npz", "wb") as f:
            np.savez(f, **state_arrays)
        meta = {
            "version": CHECKPOINT_VERSION,
            "algorithm": type(model).__name__,
            "num_timesteps": int(model.num_timesteps),
            "replay_transitions": int(filled * buffer.n_envs),
        }
        (partial / "meta.json").write_text(json.dumps(meta, indent=2))
        old = _old(path)
        shutil.rmtree(old, ignore_errors=True)
        if path.exists():
            os.replace(path, old)
        os.replace(partial, path)
        shutil.rmtree(old, ignore_errors=True)
    except OSError as error:  # a full disk: one line naming the folder, the last one kept
        from sb3_repmt.harness.protocol import write_failed

        raise write_failed(path, error, kept="the previous checkpoint") from error
    finally:
        shutil.rmtree(partial, ignore_errors=True)


def load_checkpoint(
    algo_class: Any,
    path: str | os.PathLike[str],
    env: VecEnv,
    device: str | th.device = "cpu",
    logger: Any = None,
) -> tuple[Any, dict[str, Any]]:
    """The model of a checkpoint, on ``env`` (built as the checkpointed run built its env), with
    its replay buffer, the envs' episodes and the random generators restored, and the checkpoint's
    ``extra``. Continue with ``model.learn(steps, reset_num_timesteps=False)``.

    :param logger: an SB3 ``Logger`` for the model to go on with (``model.set_logger``); the
        values the run had recorded since its last dump are put back into it, so that the
        next CSV row is the uninterrupted run's. None: SB3's default logger of ``learn()``,
        without them.

    :raises FileNotFoundError: if ``path`` holds no complete checkpoint.
    :raises ValueError: if the checkpoint does not fit ``algo_class`` or ``env``, is of version 1
        (its state a pickle, not loaded), or its state files name a class they do not hold.
    """
    path = _readable(Path(path))
    meta = json.loads((path / "meta.json").read_text())
    if meta.get("version") == 1:
        raise ValueError(
            f"{path} is a checkpoint of version 1, whose env states are a pickle (state.pkl), "
            "which is not loaded (unpickling runs code from the file); this version reads "
            f"version {CHECKPOINT_VERSION}: train anew"
        )
    if meta.get("version") != CHECKPOINT_VERSION:
        raise ValueError(
            f"{path} is a checkpoint of version {meta.get('version')}; this version reads "
            f"{CHECKPOINT_VERSION}"
        )
    if meta.get("algorithm") != algo_class.__name__:
        raise ValueError(
            f"{path} is a checkpoint of {meta.get('algorithm')}, not of {algo_class.__name__}"
        )
    _, vec_env = _vec_env_layers(env)
    with np.load(path / "state.npz", allow_pickle=False) as saved:
        state = _decode(json.loads((path / "state.json").read_text()), saved)
    if len(state["envs"]) != len(vec_env.envs):
        raise ValueError(
            f"the checkpoint ran {len(state['envs'])} envs, the env given has {len(vec_env.envs)}"
        )
    model = algo_class.load(path / "model.zip", env=env, device=device, force_reset=False)
    buffer = _check_buffer(model.replay_buffer)
    with np.load(path / "replay.npz") as saved:
        targets = _buffer_arrays(buffer)
        if set(saved.files) != set(targets):
            raise ValueError(
                f"the checkpoint's replay buffer holds {sorted(saved.files)}, the model's "
                f"{sorted(targets)}"
            )
        for name in saved.files:
            rows = saved[name]
            if rows.shape[1:] != targets[name].shape[1:] or len(rows) > len(targets[name]):
                raise ValueError(
                    f"the checkpoint's replay {name} has shape {rows.shape}, which does not fit "
                    f"the model's buffer {targets[name].shape}"
                )
            targets[name][: len(rows)] = rows
    buffer.pos = state["buffer"]["pos"]
    buffer.full = state["buffer"]["full"]
    for env_, env_state in zip(vec_env.envs, state["envs"], strict=True):
        _set_env_state(env_, env_state)
    for name, value in state["vec_env"].items():
        setattr(vec_env, name, value)
    wrappers = _vec_env_layers(model.get_env())[0]
    saved_wrappers = state["vec_env_wrappers"]
    if len(wrappers) != len(saved_wrappers):
        raise ValueError(
            f"the checkpoint's VecEnv had {len(saved_wrappers)} wrappers, this one has "
            f"{len(wrappers)} ({[type(w).__name__ for w in wrappers]})"
        )
    for wrapper, attributes in zip(wrappers, saved_wrappers, strict=True):
        wrapper.__dict__.update(attributes)  # VecNormalize's running statistics, ...
    if logger is not None:
        model.set_logger(logger)
        for name, values in (state["logger"] or {}).items():
            getattr(logger, name).update(values)
    # Last: loading the model reseeded the generators (SB3's _setup_model).
    rng = state["rng"]
    random.setstate(rng["python"])
    np.random.set_state(rng["numpy"])
    th.set_rng_state(rng["torch"])
    if rng["cuda"] is not None and th.cuda.is_available():
        th.cuda.set_rng_state_all(rng["cuda"])
    return model, state["extra"]
