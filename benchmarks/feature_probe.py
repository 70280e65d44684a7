"""What the pretrained features phi(s, a) can represent on tasks they were not trained on.

    python benchmarks/feature_probe.py docs/results/tuned_150k runs/ln_all [--episodes 2]

For every RepMT-SAC / CTRL-SAC ``pretrained.zip`` of the given protocol folders, the pretrained
policy flies ``--episodes`` deterministic episodes (different start seeds) of each task of two
sets: the source evaluation suite (the tasks phi was trained on) and the validation OOD tasks of
``finetune_ablation.py`` (drawn with another seed than the OOD evaluation suite, so that nothing
here looks at the suite). On the visited (s, a) it reports, per set:

- ``q_gap``: the critic's Q(s_0, pi(s_0)) minus the Monte-Carlo discounted return (the
  pretrained critic's zero-shot value error on the first states);
- ``erank``: the effective rank of phi's features (exp of the entropy of the normalised singular
  values of the centred feature matrix, Roy & Vetterli 2007), out of ``feature_dim``;
- ``r2_per_task`` / ``r2_shared``: how well a linear function of frozen phi predicts the
  Monte-Carlo discounted return-to-go G_t: ridge regression fitted on the first episode of each
  task and scored (R^2) on the others, with one weight vector per task or one for all tasks of
  the set. This is the best a linear head on frozen phi can do for the pretrained policy's own
  value on a new task; a low value says phi does not carry what the new tasks' values need.

The table goes to stdout (markdown) and, with ``--out``, as JSON.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

import numpy as np

RIDGE = 1e-3


def rollout(model: Any, env: Any, task: np.ndarray, seed: int) -> dict[str, Any]:
    """One deterministic episode of ``env`` (a MultiTaskQuad env): the observations, the actions
    in [-1, 1] and the rewards."""
    obs, _ = env.reset(seed=seed, options={"task": task})
    observations, actions, rewards = [], [], []
    while True:
        action, _ = model.predict(obs, deterministic=True)
        observations.append(obs)
        actions.append(model.policy.scale_action(action))
        obs, reward, terminated, truncated, _ = env.step(action)
        rewards.append(float(reward))
        if terminated or truncated:
            break
    return {"observations": observations, "actions": np.asarray(actions), "rewards": rewards}


def returns_to_go(rewards: list[float], gamma: float) -> np.ndarray:
    """G_t = sum_k gamma^k r_{t+k} for every step of an episode."""
    out = np.zeros(len(rewards))
    running = 0.0
    for t in range(len(rewards) - 1, -1, -1):
        running = rewards[t] + gamma * running
        out[t] = running
    return out


def features(model: Any, episode: dict[str, Any]) -> tuple[np.ndarray, float]:
    """phi of critic 0 on every (s, a) of the episode, and min_i Q_i(s_0, a_0)."""
    import torch as th

    observations = episode["observations"]
    batch = {k: np.stack([o[k] for o in observations]) for k in observations[0]}
    obs, _ = model.policy.obs_to_tensor(batch)
    actions = th.as_tensor(episode["actions"], dtype=th.float32, device=model.device)
    with th.no_grad():
        phi = model.critic.phi(obs, actions)[0]
        q = th.cat(model.critic(obs, actions), dim=1).min(dim=1).values
    return phi.cpu().numpy().astype(np.float64), float(q[0])


def effective_rank(x: np.ndarray) -> float:
    """exp(entropy) of the normalised singular values of the centred rows of ``x``."""
    singular = np.linalg.svd(x - x.mean(axis=0), compute_uv=False)
    p = singular / singular.sum()
    p = p[p > 0]
    return float(np.exp(-(p * np.log(p)).sum()))


def ridge_r2(
    train: list[tuple[np.ndarray, np.ndarray]], test: list[tuple[np.ndarray, np.ndarray]]
) -> float:
    """R^2 on ``test`` of a ridge fit [phi; 1] -> G on ``train`` (lists of (phi, G) pairs)."""
    x = np.concatenate([np.c_[p, np.ones(len(p))] for p, _ in train])
    y = np.concatenate([g for _, g in train])
    theta = np.linalg.solve(x.T @ x + RIDGE * len(x) * np.eye(x.shape[1]), x.T @ y)
    xt = np.concatenate([np.c_[p, np.ones(len(p))] for p, _ in test])
    yt = np.concatenate([g for _, g in test])
    residual = ((xt @ theta - yt) ** 2).sum()
    return float(1.0 - residual / ((yt - yt.mean()) ** 2).sum())


def probe(model: Any, tasks: np.ndarray, episodes: int) -> dict[str, float]:
    """The module docstring's quantities for one model on one task set."""
    from multitask_quad.env import MultiTaskQuadEnv

    per_task = []  # per task: list of (phi, G) per episode
    gaps = []
    env = MultiTaskQuadEnv(task_set="ood")  # one simulator for every episode (reset per episode)
    try:
        for k, task in enumerate(tasks):
            runs = []
            for e in range(episodes):
                episode = rollout(model, env, task, seed=100 * k + e)
                phi, q0 = features(model, episode)
                g = returns_to_go(episode["rewards"], model.gamma)
                gaps.append(q0 - g[0])
                runs.append((phi, g))
            per_task.append(runs)
    finally:
        env.close()
    every = np.concatenate([p for runs in per_task for p, _ in runs])
    r2_task = [ridge_r2(runs[:1], runs[1:]) for runs in per_task]
    r2_shared = ridge_r2([runs[0] for runs in per_task], [r for runs in per_task for r in runs[1:]])
    return {
        "q_gap": float(np.mean(gaps)),
        "erank": effective_rank(every),
        "r2_per_task": float(np.median(r2_task)),
        "r2_shared": r2_shared,
        "steps": float(len(every)),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("protocols", nargs="+", help="finished `sb3-repmt reproduce` folders")
    parser.add_argument("--methods", nargs="+", default=["repmt_sac"])
    parser.add_argument("--episodes", type=int, default=2, help="episodes per task (>= 2)")
    parser.add_argument("--out", default=None, help="also write the rows here as JSON")
    args = parser.parse_args()
    if args.episodes < 2:
        parser.error("--episodes must be >= 2 (one to fit, the others to score)")
    import torch as th
    from finetune_ablation import load_config, validation_tasks

    from multitask_quad.trajectories import evaluation_suite
    from sb3_repmt.evaluation import algorithm_classes
    from sb3_repmt.reproduce import run_dir

    th.set_num_threads(1)
    sets = {"source": evaluation_suite("source"), "ood_validation": validation_tasks()}
    rows = []
    for protocol in args.protocols:
        config = load_config(protocol)
        for method in args.methods:
            for seed in config.seed_list():
                path = run_dir(config, method, seed) / "pretrained.zip"
                if not path.is_file():
                    print(f"skipping {path}: not there")
                    continue
                model = algorithm_classes()[method].load(path, device="cpu")
                for name, tasks in sets.items():
                    row = {"protocol": protocol, "method": method, "seed": seed, "set": name}
                    row.update(probe(model, tasks, args.episodes))
                    rows.append(row)
                    print(json.dumps(row), flush=True)
    print("\n| protocol | method | seed | set | Q(s0) - MC | erank | R^2 per task | R^2 shared |")
    print("|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(
            f"| {r['protocol']} | {r['method']} | {r['seed']} | {r['set']} | {r['q_gap']:+.1f} "
            f"| {r['erank']:.1f} | {r['r2_per_task']:.2f} | {r['r2_shared']:.2f} |"
        )
    if args.out:
        Path(args.out).write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
