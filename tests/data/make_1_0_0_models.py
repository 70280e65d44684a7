"""Writes the 1.0.0 model files of tests/test_compat.py: run at commit 785e5cd (version 1.0.0).

    git worktree add /tmp/v100 785e5cd && cd /tmp/v100 && pip install -e . \
        && python /path/to/tests/data/make_1_0_0_models.py --out /path/to/tests/data

A RepMTSAC and a CTRLSAC on MultiTaskQuad-v0 with tiny networks, 300 steps of training, no
observation keys given (1.0.0 did not write its default keys into the file), saved without the
replay buffer; beside each, ``<name>_expected.npz`` holds 16 observations of the env and the
model's deterministic actions on them at 1.0.0.
"""

import argparse
from pathlib import Path

import gymnasium as gym
import numpy as np

import sb3_repmt  # noqa: F401  (registers MultiTaskQuad-v0)
from sb3_repmt import CTRLSAC, RepMTSAC


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--out", required=True)
    out = Path(parser.parse_args().out)
    for name, algo in (("repmt_sac_1.0.0", RepMTSAC), ("ctrl_sac_1.0.0", CTRLSAC)):
        env = gym.make("MultiTaskQuad-v0")
        model = algo(
            "MultiInputPolicy",
            env,
            learning_starts=100,
            batch_size=32,
            buffer_size=1000,
            seed=0,
            device="cpu",
            policy_kwargs={"net_arch": [4], "feature_dim": 4},
        )
        model.learn(300)
        model.save(out / f"{name}.zip", exclude=["replay_buffer"])
        space = env.observation_space
        space.seed(1)
        samples = [space.sample() for _ in range(16)]
        obs = {key: np.stack([s[key] for s in samples]) for key in space.spaces}
        actions, _ = model.predict(obs, deterministic=True)
        np.savez(
            out / f"{name}_expected.npz", actions=actions, **{f"obs_{k}": v for k, v in obs.items()}
        )


if __name__ == "__main__":
    main()
