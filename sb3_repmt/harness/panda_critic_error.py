"""Why a method transfers or not on the panda benchmark: how well each pretrained critic
predicts the return of its own policy on the source goals and on the new (OOD) goals.

    python benchmarks/panda_critic_error.py --runs runs/panda_transfer \
        [--methods repmt_sac sac tqc] [--seeds 0 1 2 3 4] [--out DIR]

For every ``runs/<method>_seed<k>/pretrained.zip`` of a ``benchmarks/panda_transfer.py``
folder, the pretrained policy runs one deterministic episode per goal of the source and of the
OOD suite (the benchmark's fixed goals), and at every step the critic's value of the state and
the action taken, Q(s_t, a_t), is compared with the discounted return that followed,
G_t = r_t + gamma r_{t+1} + ... (gamma as the model's; an episode that ends at its time limit
is bootstrapped with the critic's own Q at its last state, one that ends at success is not).
The error is reported as the mean of |Q - G| over the steps of a suite and its mean Q - G
(the bias: positive when the critic expects more than the policy gets). A critic that is
accurate on the source goals and not on the OOD ones has not learned values it can carry to
the new goals; the actor, trained to climb that critic, then acts on wrong values there.

The actions of this env move the end effector, so the best action points from the end
effector x to the goal g. Over the steps farther than 5 cm from the goal, the mean cosine
between g - x and the action taken says whether the actor heads for the new goals, and the
mean cosine between g - x and the critic's best action (the highest Q among 512 fixed random
actions of the box) whether the critic would send the actor there (1: straight at the goal,
0: sideways); the mean y components of both say whether they pull towards the source region
(y < 0) or the OOD one (y > 0).

Q is the minimum over SAC's and RepMT-SAC's twin critics (what their actors maximise) and the
mean over TQC's quantiles and critics. Output: ``<out>/critic_error.json`` and
``<out>/critic_error.md`` (mean ± std over seeds).
"""

from __future__ import annotations

import argparse
import json
import statistics
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch as th

from sb3_repmt.harness import panda_tasks, panda_transfer

SUITES = ("source", "ood")


def returns_to_go(rewards: Sequence[float], gamma: float, bootstrap: float = 0.0) -> np.ndarray:
    """G_t = r_t + gamma G_{t+1} for each step of an episode, with G_T = ``bootstrap`` after
    its last step (0 for an episode that ended in a terminal state)."""
    out = np.empty(len(rewards))
    running = float(bootstrap)
    for t in range(len(rewards) - 1, -1, -1):
        running = float(rewards[t]) + gamma * running
        out[t] = running
    return out


def critic_value(model: Any, observations: Any, actions: np.ndarray) -> np.ndarray:
    """Q(s, a) of a batch: the minimum over the critics (SAC, RepMT-SAC), or the mean over
    TQC's critics and quantiles."""
    obs_tensor, _ = model.policy.obs_to_tensor(observations)
    act_tensor = th.as_tensor(model.policy.scale_action(actions), device=model.device).float()
    with th.no_grad():
        values = model.critic(obs_tensor, act_tensor)
    if isinstance(values, th.Tensor):  # TQC: (batch, n_critics, n_quantiles)
        return values.mean(dim=(1, 2)).cpu().numpy()
    return th.min(th.cat(values, dim=1), dim=1).values.cpu().numpy()


#: Candidate actions for the critic's preferred action: uniform in panda-gym's [-1, 1]^3 box.
CANDIDATES = 512
CANDIDATE_SEED = 0


def critic_best_action(model: Any, observations: dict[str, np.ndarray]) -> np.ndarray:
    """Per observation, the action of highest Q (as :func:`critic_value`) among
    :data:`CANDIDATES` fixed random actions of the action box: where the critic would send the
    arm, whatever the actor does."""
    low, high = model.action_space.low, model.action_space.high
    rng = np.random.default_rng(CANDIDATE_SEED)
    candidates = rng.uniform(low, high, size=(CANDIDATES, low.shape[0])).astype(np.float32)
    best = []
    for k in range(len(next(iter(observations.values())))):
        repeated = {key: np.repeat(v[k : k + 1], CANDIDATES, 0) for key, v in observations.items()}
        best.append(candidates[int(np.argmax(critic_value(model, repeated, candidates)))])
    return np.stack(best)


def cosine(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise cosine similarity (0 where a row is zero)."""
    norms = np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1)
    return np.where(norms > 0, np.sum(a * b, axis=1) / np.maximum(norms, 1e-12), 0.0)


def _stack(observations: list[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    return {key: np.stack([o[key] for o in observations]) for key in observations[0]}


def suite_errors(model: Any, env: Any, goals: Sequence[Any]) -> dict[str, Any]:
    """One deterministic episode per goal; the critic's error against the return that followed.

    :return: ``mean_abs_error`` and ``mean_error`` (Q - G) over every step of every episode,
        ``mean_q`` and ``mean_return_to_go``, per goal ``goal_abs_error``, and over the steps
        farther than 5 cm from the goal the mean cosine between the direction to the goal and
        the action taken (``actor_cosine``) and the critic's best action
        (``critic_action_cosine``, :func:`critic_best_action`), and the mean y components of
        both (``actor_action_y``, ``critic_action_y``: the regions differ in y, the source
        goals at y < 0, the OOD goals at y > 0)
    """
    gamma = float(model.gamma)
    task = env.unwrapped.task
    abs_errors, errors, qs, gs, per_goal = [], [], [], [], []
    actor_cos, critic_cos, actor_y, critic_y = [], [], [], []
    for goal in goals:
        observation, _ = env.reset(options={"goal": np.asarray(goal)})
        observations, actions, rewards, directions = [], [], [], []
        terminated = truncated = False
        while not (terminated or truncated):
            action, _ = model.predict(observation, deterministic=True)
            observations.append(observation)
            actions.append(action)
            directions.append(task.get_goal() - task.get_achieved_goal())
            observation, reward, terminated, truncated, _ = env.step(action)
            rewards.append(float(reward))
        bootstrap = 0.0
        if not terminated:
            last_action, _ = model.predict(observation, deterministic=True)
            bootstrap = float(critic_value(model, _stack([observation]), last_action[None])[0])
        g = returns_to_go(rewards, gamma, bootstrap)
        q = critic_value(model, _stack(observations), np.stack(actions))
        abs_errors.extend(np.abs(q - g))
        errors.extend(q - g)
        qs.extend(q)
        gs.extend(g)
        per_goal.append(float(np.mean(np.abs(q - g))))
        # The steps still away from the goal (farther than the 5 cm of success).
        far = np.linalg.norm(np.stack(directions), axis=1) > 0.05
        if far.any():
            towards = np.stack(directions)[far]
            batch = _stack([o for o, f in zip(observations, far, strict=True) if f])
            taken = np.stack(actions)[far]
            best = critic_best_action(model, batch)
            actor_cos.extend(cosine(taken, towards))
            critic_cos.extend(cosine(best, towards))
            actor_y.extend(taken[:, 1])
            critic_y.extend(best[:, 1])
    return {
        "mean_abs_error": float(np.mean(abs_errors)),
        "mean_error": float(np.mean(errors)),
        "mean_q": float(np.mean(qs)),
        "mean_return_to_go": float(np.mean(gs)),
        "goal_abs_error": per_goal,
        "actor_cosine": float(np.mean(actor_cos)) if actor_cos else None,
        "critic_action_cosine": float(np.mean(critic_cos)) if critic_cos else None,
        "actor_action_y": float(np.mean(actor_y)) if actor_y else None,
        "critic_action_y": float(np.mean(critic_y)) if critic_y else None,
    }


def measure(runs: str | Path, method: str, seed: int, suite_size: int) -> dict[str, Any] | None:
    """The critic errors of one pretrained model on both suites, or None when it has none."""
    path = panda_transfer.run_dir(runs, method, seed) / "pretrained.zip"
    if not path.is_file():
        return None
    model = panda_transfer.algorithm_class(method).load(path, device="cpu")
    env = panda_tasks.make_env("default")
    try:
        return {
            "method": method,
            "seed": seed,
            **{s: suite_errors(model, env, panda_tasks.suite_goals(s, suite_size)) for s in SUITES},
        }
    finally:
        env.close()


def _cell(rows: Sequence[dict[str, Any]], suite: str, key: str) -> str:
    values = [r[suite][key] for r in rows if r[suite][key] is not None]
    if not values:
        return "-"
    spread = statistics.stdev(values) if len(values) > 1 else 0.0
    return f"{statistics.fmean(values):.2f} ± {spread:.2f}"


def table(rows: Sequence[dict[str, Any]]) -> str:
    """Markdown: per method, mean ± std over seeds of the critic's mean |Q - G| and Q - G on
    each suite, the mean return-to-go it is compared with, and the cosines between the
    direction to the goal (g - x) and the action taken and the critic's best action."""
    keys = ("mean_abs_error", "mean_error", "mean_return_to_go")
    directions = ("actor_cosine", "critic_action_cosine", "actor_action_y", "critic_action_y")
    lines = [
        "| Method | seeds | source abs(Q - G) | source Q - G | source G "
        "| OOD abs(Q - G) | OOD Q - G | OOD G | source cos(a, g - x) | source cos(argmax Q, g - x) "
        "| source a_y | source (argmax Q)_y | OOD cos(a, g - x) | OOD cos(argmax Q, g - x) "
        "| OOD a_y | OOD (argmax Q)_y |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for method in dict.fromkeys(r["method"] for r in rows):
        mine = [r for r in rows if r["method"] == method]
        cells = [_cell(mine, suite, key) for suite in SUITES for key in keys]
        cells += [_cell(mine, suite, key) for suite in SUITES for key in directions]
        lines.append(f"| {method} | {len(mine)} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    """The command line, checked."""
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--runs", required=True, help="a benchmarks/panda_transfer.py --out folder")
    parser.add_argument("--methods", nargs="+", default=["repmt_sac", "sac", "tqc"])
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4])
    parser.add_argument("--out", default=None, help="where to write (default: --runs)")
    parser.add_argument("--suite-size", type=int, default=panda_tasks.SUITE_SIZE)
    args = parser.parse_args(argv)
    unknown = [m for m in args.methods if m not in panda_transfer.METHODS]
    if unknown:
        parser.error(f"unknown method(s) {unknown}; accepted: {list(panda_transfer.METHODS)}")
    if not (Path(args.runs) / "runs").is_dir():
        parser.error(f"{args.runs} has no runs/ folder: not a panda_transfer.py --out folder")
    if args.suite_size < 1:
        parser.error(f"--suite-size must be >= 1, got {args.suite_size}")
    return args


def main(argv: Sequence[str] | None = None) -> None:
    """The command line (``benchmarks/panda_critic_error.py``): measure every pretrained model
    found, write ``critic_error.json`` and ``critic_error.md``."""
    args = parse_args(argv)
    out = Path(args.out or args.runs)
    out.mkdir(parents=True, exist_ok=True)
    rows = []
    for method in args.methods:
        for seed in args.seeds:
            row = measure(args.runs, method, seed, args.suite_size)
            if row is None:
                print(f"note: {method} seed {seed} has no pretrained.zip: skipped", flush=True)
                continue
            rows.append(row)
            print(
                f"{method} seed {seed}: mean |Q - G| source {row['source']['mean_abs_error']:.2f}, "
                f"OOD {row['ood']['mean_abs_error']:.2f}",
                flush=True,
            )
    if not rows:
        raise SystemExit(f"no pretrained.zip of {args.methods} seeds {args.seeds} in {args.runs}")
    (out / "critic_error.json").write_text(json.dumps(rows, indent=1) + "\n")
    (out / "critic_error.md").write_text(table(rows))
    print(table(rows))


if __name__ == "__main__":
    main()
