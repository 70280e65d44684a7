"""benchmarks/advantage_probe.py: the statistics it reports, on inputs whose answer is known,
and one probe of a real (tiny) model against the simulator."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
import advantage_probe


def synthetic_states(critic_sign: float, n_states: int = 40, seed: int = 0) -> list[dict]:
    """States whose true Q is linear in phi; the critic's Q is the truth times ``critic_sign``
    plus a state-dependent offset (which advantages must ignore)."""
    rng = np.random.default_rng(seed)
    theta = rng.normal(size=6)
    states = []
    for _ in range(n_states):
        phi = rng.normal(size=(5, 6))
        q = phi @ theta
        states.append(
            {
                "actions": rng.uniform(-1, 1, size=(5, 2)),
                "q_mc": q,
                "q_critic": critic_sign * q + rng.normal() * 10,
                "phi": phi,
                "q_nstep": {1: q + 0.01 * rng.normal(size=5)},
            }
        )
    return states


def test_a_critic_that_orders_actions_as_the_simulator_scores_one():
    summary = advantage_probe.summarize(synthetic_states(1.0), tie=0.0)
    assert summary["corr"] == pytest.approx(1.0)
    assert summary["pair_agree"] == 1.0 and summary["best_hit"] == 1.0
    assert summary["dir_cos"] == pytest.approx(1.0)
    assert summary["corr_refit"] > 0.99  # phi is linear in the truth here
    assert summary["corr_nstep1"] > 0.99


def test_a_reversed_critic_scores_zero_pairs_and_a_negative_correlation():
    summary = advantage_probe.summarize(synthetic_states(-1.0), tie=0.0)
    assert summary["corr"] == pytest.approx(-1.0)
    assert summary["pair_agree"] == 0.0
    assert summary["dir_cos"] == pytest.approx(-1.0)
    assert summary["adv_std_mc"] == pytest.approx(summary["adv_std_q"])


def test_the_probe_of_a_model_is_the_simulator_s_return_of_each_branch():
    # A tiny untrained RepMT-SAC: the probe's true Q of each action must be what flying that
    # action and then the deterministic policy from the episode's first state gives.
    from multitask_quad.env import MultiTaskQuadEnv
    from sb3_repmt import RepMTSAC

    env = MultiTaskQuadEnv(task_set="ood")
    model = RepMTSAC("RepMTPolicy", env, policy_kwargs={"net_arch": [16], "feature_dim": 8})
    task = np.zeros(7)
    task[1] = 0.3
    states = advantage_probe.probe_states(
        model, task[None], states_per_task=2, n_actions=2, horizon=5, seed=0, nsteps=(2,)
    )
    # (probed at steps 0 and episode_steps - 5; an untrained policy crashes before the second)
    last = env.config.episode_steps - 5
    assert states[0]["step"] == 0 and all(s["step"] in (0, last) for s in states)
    first = states[0]
    assert first["q_mc"].shape == (3,) and first["q_critic"].shape == (3,)
    assert first["phi"].shape == (3, 8) and first["q_nstep"][2].shape == (3,)
    for action, q in zip(first["actions"], first["q_mc"], strict=True):
        obs, _ = env.reset(seed=0, options={"task": task})  # the probe's first episode
        total, discount = 0.0, 1.0
        for _ in range(5):
            obs, reward, terminated, truncated, _ = env.step(action)
            total += discount * reward
            discount *= model.gamma
            if terminated or truncated:
                break
            action, _ = model.predict(obs, deterministic=True)
        assert total == pytest.approx(q, abs=1e-9)
    env.close()
