"""sb3_repmt.harness.panda_critic_error (benchmarks/panda_critic_error.py): returns-to-go, the
critic's value and preferred action, and the diagnostic end to end on a saved model of the panda
benchmark's layout."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch as th
from gymnasium import spaces

pytest.importorskip("panda_gym")

from sb3_repmt.harness import (
    panda_critic_error,
    panda_tasks,
    panda_transfer,
)


def test_returns_to_go_discount_and_bootstrap_after_the_last_step():
    g = panda_critic_error.returns_to_go([1.0, 2.0, 3.0], gamma=0.5, bootstrap=4.0)
    np.testing.assert_allclose(g, [3.25, 4.5, 5.0])
    np.testing.assert_allclose(panda_critic_error.returns_to_go([1.0, 1.0], 0.9), [1.9, 1.0])


def test_cosine_is_row_wise_and_zero_for_a_zero_row():
    a = np.array([[1.0, 0.0, 0.0], [0.0, 2.0, 0.0], [0.0, 0.0, 0.0]])
    b = np.array([[3.0, 0.0, 0.0], [0.0, -1.0, 0.0], [1.0, 0.0, 0.0]])
    np.testing.assert_allclose(panda_critic_error.cosine(a, b), [1.0, -1.0, 0.0])


class _Policy:
    def obs_to_tensor(self, obs):
        return {k: th.as_tensor(v) for k, v in obs.items()}, True

    def scale_action(self, action):
        return action


class _Model:
    """A critic whose best action is the observation's "target": twin critics (a tuple, as
    SAC's) or TQC's (batch, critics, quantiles) tensor."""

    def __init__(self, tqc: bool):
        self.policy, self.device, self.tqc = _Policy(), "cpu", tqc
        self.action_space = spaces.Box(-1.0, 1.0, (3,), np.float32)

    def critic(self, obs, actions):
        q = -((actions - obs["target"].float()) ** 2).sum(dim=1, keepdim=True)
        if self.tqc:
            return q[:, None, :].expand(-1, 2, 5)
        return q, q + 1.0


@pytest.mark.parametrize("tqc", [False, True])
def test_the_critic_s_value_and_best_action_of_both_critic_shapes(tqc):
    model = _Model(tqc)
    targets = np.array([[0.5, -0.5, 0.2], [-0.8, 0.1, 0.9]], dtype=np.float32)
    obs = {"target": targets}
    value = panda_critic_error.critic_value(model, obs, targets)
    np.testing.assert_allclose(value, [0.0, 0.0], atol=1e-6)  # the min of q and q + 1
    best = panda_critic_error.critic_best_action(model, obs)
    assert best.shape == (2, 3)
    assert np.all(panda_critic_error.cosine(best, targets) > 0.9)
    assert np.all(np.linalg.norm(best - targets, axis=1) < 0.35)


def test_the_diagnostic_end_to_end_on_a_saved_model(tmp_path):
    from stable_baselines3 import SAC

    env = panda_tasks.make_env("source")
    model = SAC("MultiInputPolicy", env, buffer_size=1000, learning_starts=50, seed=0)
    model.learn(100)
    folder = panda_transfer.run_dir(tmp_path, "sac", 0)
    folder.mkdir(parents=True)
    model.save(folder / "pretrained.zip", exclude=["replay_buffer"])
    env.close()
    panda_critic_error.main(
        ["--runs", str(tmp_path), "--methods", "sac", "tqc", "--seeds", "0", "--suite-size", "2"]
    )
    (row,) = json.loads((tmp_path / "critic_error.json").read_text())
    assert (row["method"], row["seed"]) == ("sac", 0)
    for suite in ("source", "ood"):
        result = row[suite]
        assert len(result["goal_abs_error"]) == 2
        assert result["mean_abs_error"] >= abs(result["mean_error"]) - 1e-9
        assert -1.0 <= result["actor_cosine"] <= 1.0
        assert -1.0 <= result["critic_action_cosine"] <= 1.0
        assert -1.0 <= result["critic_action_y"] <= 1.0
    lines = (tmp_path / "critic_error.md").read_text().splitlines()
    assert lines[2].startswith("| sac | 1 | ")  # tqc has no pretrained.zip: skipped
    assert len(lines) == 3


def test_a_folder_without_runs_is_refused(tmp_path):
    with pytest.raises(SystemExit):
        panda_critic_error.parse_args(["--runs", str(tmp_path)])
