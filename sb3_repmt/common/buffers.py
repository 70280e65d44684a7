"""Replay buffers that SB3 lacks: n-step returns for Dict observations.

SB3's :class:`~stable_baselines3.common.buffers.NStepReplayBuffer` samples n-step returns for
Box observations only; :class:`DictNStepReplayBuffer` does the same for ``spaces.Dict``
observations (MultiTaskQuad's), with the same sample format: ``rewards`` holds
``sum_{k<m} gamma^k r_{t+k}``, ``next_observations`` the observation after the m-th step,
``discounts`` ``gamma^m`` and ``dones`` whether that step ended the episode by termination, where
``m <= n_steps`` stops at the first step that ends an episode (terminated or truncated) and at
the newest stored step (whose successor is not in the buffer yet).
"""

from __future__ import annotations

from typing import Any

import numpy as np
from stable_baselines3.common.buffers import DictReplayBuffer
from stable_baselines3.common.type_aliases import DictReplayBufferSamples
from stable_baselines3.common.vec_env import VecNormalize

from sb3_repmt.common.utils import check_float, check_int


class DictNStepReplayBuffer(DictReplayBuffer):
    """A :class:`~stable_baselines3.common.buffers.DictReplayBuffer` whose samples carry n-step
    returns (see the module docstring).

    :param n_steps: the most rewards summed per sample (1: a plain one-step sample)
    :param gamma: the discount of the summed rewards (the algorithm's ``gamma``)
    Other arguments: those of ``DictReplayBuffer`` (``optimize_memory_usage`` is not supported).
    """

    def __init__(self, *args: Any, n_steps: int = 3, gamma: float = 0.99, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        if self.optimize_memory_usage:
            raise ValueError("DictNStepReplayBuffer does not support optimize_memory_usage=True")
        self.n_steps = check_int("n_steps", n_steps, 1)
        self.gamma = check_float("gamma", gamma, 0.0, 1.0)

    def _get_samples(  # type: ignore[override]
        self, batch_inds: np.ndarray, env: VecNormalize | None = None
    ) -> DictReplayBufferSamples:
        n = len(batch_inds)
        env_inds = np.random.randint(0, high=self.n_envs, size=(n,))
        offsets = np.arange(self.n_steps)
        rows = (batch_inds[:, None] + offsets[None, :]) % self.buffer_size  # (batch, n_steps)
        cols = env_inds[:, None]
        # A window stops at the first step that ends an episode, at the newest stored step (what
        # follows it is unwritten, or the oldest data once the buffer is full), and at n_steps.
        stops = (self.dones[rows, cols] > 0) | (self.timeouts[rows, cols] > 0)
        stops |= rows == (self.pos - 1) % self.buffer_size
        stops[:, -1] = True
        last = stops.argmax(axis=1)  # index of the first stop in each window
        used = offsets[None, :] <= last[:, None]
        rewards = self._normalize_reward(self.rewards[rows, cols], env)
        returns = (rewards * self.gamma ** offsets[None, :] * used).sum(axis=1, keepdims=True)
        end_rows = rows[np.arange(n), last]
        terminated = self.dones[end_rows, env_inds] * (1 - self.timeouts[end_rows, env_inds])
        obs = self._normalize_obs(
            {k: v[batch_inds, env_inds] for k, v in self.observations.items()}, env
        )
        next_obs = self._normalize_obs(
            {k: v[end_rows, env_inds] for k, v in self.next_observations.items()}, env
        )
        assert isinstance(obs, dict) and isinstance(next_obs, dict)
        return DictReplayBufferSamples(
            observations={k: self.to_torch(v) for k, v in obs.items()},
            actions=self.to_torch(self.actions[batch_inds, env_inds]),
            next_observations={k: self.to_torch(v) for k, v in next_obs.items()},
            dones=self.to_torch(terminated.reshape(-1, 1)),
            rewards=self.to_torch(returns.astype(np.float32)),
            discounts=self.to_torch((self.gamma ** (last + 1)).reshape(-1, 1).astype(np.float32)),
        )
