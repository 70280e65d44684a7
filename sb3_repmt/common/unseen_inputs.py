"""Input weights that training never moved: zero them before a model meets new tasks.

A network's first-layer weight on an input that was 0 in every training observation gets a zero
gradient at every step (d loss / d W[:, j] = delta * x_j), so it keeps its random initial value.
On the pretraining data that is harmless, since the input is 0 there; on a new task that switches
the input on (on MultiTaskQuad: task coefficients 3-6, which the source tasks P_0..P_2 never use
and the OOD tasks P_3..P_6 do), the network adds a random, never-trained term to its first
layer. :func:`zero_unseen_inputs` sets those columns to 0 in every network of a model that reads
the observation (actor, critics, target critics): the model stays the same function on every
observation whose unseen inputs are 0, exactly, and treats a new task's unseen inputs as absent
until fine-tuning trains their weights from 0. Measured on MultiTaskQuad:
``docs/results/unseen_task_inputs/``.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np
import torch as th
from stable_baselines3.common.buffers import DictReplayBuffer
from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm
from torch import nn

from sb3_repmt.common.networks import EnsembleLinear

__all__ = ["input_columns", "unseen_dims", "zero_unseen_inputs"]


def unseen_dims(
    seen: Mapping[str, Any] | DictReplayBuffer, atol: float = 0.0
) -> dict[str, np.ndarray]:
    """Per observation key, the indices of the flattened dimensions that are 0 (within ``atol``)
    in every observation of ``seen``.

    :param seen: observations the model was trained on: a mapping from Dict-observation keys
        to arrays of shape (n, *key_shape) (e.g. ``{"task": pretraining_task_vectors}``), or a
        ``DictReplayBuffer`` (its filled part, observations and next observations)
    :param atol: a value with ``|x| <= atol`` counts as 0
    """
    if isinstance(seen, DictReplayBuffer):
        end = seen.buffer_size if seen.full else seen.pos
        if end == 0:
            raise ValueError("the replay buffer is empty: it holds no observations to read")
        arrays: dict[str, np.ndarray] = {}
        for key, values in seen.observations.items():  # (buffer, n_envs, *shape)
            both = np.concatenate([values[:end], seen.next_observations[key][:end]])
            arrays[key] = both.reshape(-1, int(np.prod(values.shape[2:])))
    elif isinstance(seen, Mapping):
        arrays = {key: np.asarray(value, dtype=np.float64) for key, value in seen.items()}
    else:
        raise ValueError(
            "seen must map observation keys to arrays of observed values, or be a "
            f"DictReplayBuffer, not {type(seen).__name__}"
        )
    result = {}
    for key, values in arrays.items():
        if values.ndim < 1 or len(values) == 0:
            raise ValueError(f"seen[{key!r}] holds no observations (shape {values.shape})")
        flat = np.abs(values.reshape(len(values), -1))
        result[key] = np.flatnonzero(np.all(flat <= atol, axis=0))
    return result


def _linear_layers(module: nn.Module) -> list[tuple[str, nn.Module]]:
    return [(n, m) for n, m in module.named_modules() if isinstance(m, (nn.Linear, EnsembleLinear))]


def input_columns(
    model: OffPolicyAlgorithm, dims: Mapping[str, Any]
) -> dict[str, dict[tuple[str, int], int]]:
    """Where each observation dimension enters the model's networks directly.

    Probes the actor, the critic and the target critic (whichever the policy has) with an
    all-zero observation and with one observation per dimension of ``dims`` that is 1 there and
    0 elsewhere (the action 0), and records, for every linear layer, which input column moves
    by exactly 1 and no other: that column is the dimension's weight column in that layer (a
    layer further in sees it only through a hidden layer, where more than one input moves).

    :param model: an SB3 actor-critic model with Dict observations (SAC, TQC, RepMT-SAC,
        CTRL-SAC, ...)
    :param dims: per observation key, the flattened dimensions to locate
    :return: per layer (its name in ``model.policy``), ``{(key, dim): column}``
    """
    from gymnasium import spaces

    policy = model.policy
    space = model.observation_space
    if not isinstance(space, spaces.Dict):
        raise ValueError(
            "input_columns needs a model with Dict observations (the keys name the inputs), "
            f"not {type(space).__name__}"
        )
    for key in dims:
        if key not in space.spaces:
            raise ValueError(f"unknown observation key {key!r}; the model's: {list(space.spaces)}")
    networks = [name for name in ("actor", "critic", "critic_target") if hasattr(policy, name)]
    layers = [
        (f"{network}.{name}", module)
        for network in networks
        for name, module in _linear_layers(getattr(policy, network))
    ]
    seen_inputs: dict[str, th.Tensor] = {}

    def hook(name: str) -> Any:
        def record(_module: nn.Module, args: tuple[Any, ...]) -> None:
            x = args[0].detach()
            seen_inputs[name] = x[0] if x.dim() == 3 else x  # an ensemble's shared input

        return record

    def probe(observation: dict[str, np.ndarray]) -> dict[str, th.Tensor]:
        seen_inputs.clear()
        obs, _ = policy.obs_to_tensor(observation)
        action = th.zeros((1, *model.action_space.shape), device=policy.device)  # type: ignore[misc]
        with th.no_grad():
            for network in networks:
                net = getattr(policy, network)
                net(obs) if network == "actor" else net(obs, action)
        return dict(seen_inputs)

    zero = {key: np.zeros(sub.shape, dtype=np.float32) for key, sub in space.spaces.items()}
    handles = [module.register_forward_pre_hook(hook(name)) for name, module in layers]
    training = policy.training
    policy.set_training_mode(False)
    try:
        base = probe(zero)
        columns: dict[str, dict[tuple[str, int], int]] = {}
        for key, key_dims in dims.items():
            for dim in np.asarray(key_dims, dtype=int).ravel():
                observation = {k: v.copy() for k, v in zero.items()}
                observation[key].reshape(-1)[dim] = 1.0
                moved = probe(observation)
                for name, x in moved.items():
                    if name not in base or x.shape != base[name].shape:
                        continue
                    change = (x - base[name]).reshape(x.shape[0], -1)[0]
                    where = th.nonzero(change.abs() > 1e-6).flatten()
                    if len(where) == 1 and abs(float(change[where[0]]) - 1.0) < 1e-5:
                        columns.setdefault(name, {})[(key, int(dim))] = int(where[0])
    finally:
        for handle in handles:
            handle.remove()
        policy.set_training_mode(training)
    return columns


def zero_unseen_inputs(
    model: OffPolicyAlgorithm,
    seen: Mapping[str, Any] | DictReplayBuffer,
    atol: float = 0.0,
) -> dict[str, Any]:
    """Set to 0 the first-layer weights of every observation input that was 0 in all of ``seen``.

    Use it on a pretrained model before it meets new tasks (zero-shot or fine-tuning): on
    observations whose unseen inputs are 0 the model computes exactly what it did, and on new
    tasks the never-trained weights no longer add a random term. Only the keys of ``seen`` are
    examined; see the module docstring for why those weights are untrained.

    :param model: an SB3 actor-critic model with Dict observations
    :param seen: what the model was trained on, as in :func:`unseen_dims` (on MultiTaskQuad:
        ``{"task": evaluation_suite("source")}``, the pretraining tasks, or the pretraining
        replay buffer)
    :param atol: a value with ``|x| <= atol`` counts as 0
    :return: ``unseen`` (per key, the unseen dimensions) and ``zeroed`` (per layer, the number of
        weight columns set to 0)
    """
    dims = {key: idx for key, idx in unseen_dims(seen, atol).items() if len(idx)}
    columns = input_columns(model, dims) if dims else {}
    modules = dict(model.policy.named_modules())
    zeroed: dict[str, int] = {}
    with th.no_grad():
        for name, found in columns.items():
            module = modules[name]
            cols = sorted(set(found.values()))
            if isinstance(module, EnsembleLinear):
                module.weight[:, cols, :] = 0.0
            else:
                module.weight[:, cols] = 0.0
            zeroed[name] = len(cols)
    return {"unseen": {key: idx.tolist() for key, idx in dims.items()}, "zeroed": zeroed}
