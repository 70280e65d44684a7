"""Does the critic rank the policy's own actions the way the simulator does?

    python benchmarks/advantage_probe.py runs/toh_250k [--stages pretrained finetuned] \
        [--seeds 0 1] [--states-per-task 4] [--actions 4] [--horizon 100] [--out probe.json]

An actor step on a frozen representation (SAC's or AWAC's) can only improve the policy if the
critic orders the actions near the policy correctly: AWAC weighs the replay actions (samples of
the policy) by exp(A / temperature), with ``A`` from the critic. ``feature_probe.py`` asks
whether a linear head on frozen phi can represent the policy's *value*; this asks the question the
policy step depends on, the *advantage* between nearby actions, against ground truth.

For every ``<stage>.zip`` of the protocol folder's RepMT-SAC / CTRL-SAC runs, the deterministic
policy flies one episode of each task of the source evaluation suite and of the validation OOD
tasks of ``finetune_ablation.py`` (never the OOD evaluation suite). At ``--states-per-task``
evenly spaced steps the simulator is snapshotted (``MultiTaskQuadEnv.get_state``); from the
snapshot, each of ``--actions`` samples of the stochastic policy and its deterministic action is
taken once, then the deterministic policy flies ``--horizon`` steps (or to the end of the episode),
restoring the snapshot before each. The simulator is deterministic, so the discounted return of
each branch is the exact (``horizon``-truncated) Q^pi_det(s, a) of that action; the truncation
and the common tail are the same for every action of a state, so they cancel in the advantages.

Per stage and task set, over the probed states (advantages centred within each state):

- ``corr``: Pearson correlation of the critic's advantages with the simulator's, pooled;
- ``pair_agree``: fraction of action pairs of a state that the critic orders as the simulator
  does (0.5 is chance), over pairs whose true returns differ by more than ``--tie`` (0.01);
- ``best_hit``: fraction of states where the critic's best action is the simulator's best
  (chance: 1 / (actions + 1));
- ``dir_cos``: mean cosine between the critic's and the simulator's first-order improvement
  directions sum_i A_i (a_i - mean a) (what the advantage weights push the policy mean towards);
- ``adv_std_mc`` / ``adv_std_q``: the spread of the true and of the critic's advantages;
- ``corr_nstep<n>`` (``--nsteps``): the correlation of the true advantages with what an n-step
  replay sample would say: n rewards of one branch in which the *stochastic* policy acts after the
  first step (as in the replay data), then gamma^n times the critic's value of the state reached;
- ``corr_refit``: what the best linear head on frozen phi could reach: the correlation with the
  true advantages of a ridge fit of them on phi(s, a) (both centred within each state), fitted on
  half of the probed states and scored on the other half.

The table goes to stdout (markdown) and, with ``--out``, as JSON.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

import numpy as np

RIDGE = 1e-3  # relative to the number of samples, as in feature_probe.py


def branch(
    model: Any,
    env: Any,
    snapshot: dict[str, Any],
    action: np.ndarray,
    steps: int,
    gamma: float,
    stochastic_after: bool = False,
) -> tuple[float, float, Any, bool]:
    """Take ``action`` from ``snapshot``, then the policy (deterministic, or stochastic as in the
    replay data) for at most ``steps`` steps in all (fewer where the episode ends): the
    discounted reward sum, gamma^(steps taken), the last observation and whether it terminated."""
    env.set_state(snapshot)
    total, discount = 0.0, 1.0
    for _ in range(steps):
        obs, reward, terminated, truncated, _ = env.step(action)
        total += discount * float(reward)
        discount *= gamma
        if terminated or truncated:
            return total, discount, obs, bool(terminated)
        action, _ = model.predict(obs, deterministic=not stochastic_after)
    return total, discount, obs, False


def branch_return(
    model: Any, env: Any, snapshot: dict[str, Any], action: np.ndarray, horizon: int, gamma: float
) -> float:
    """sum_k gamma^k r_k of ``action`` from ``snapshot``, then the deterministic policy, for at
    most ``horizon`` steps (fewer where the episode ends)."""
    return branch(model, env, snapshot, action, horizon, gamma)[0]


def nstep_estimate(
    model: Any, env: Any, snapshot: dict[str, Any], action: np.ndarray, n: int, gamma: float
) -> float:
    """What an n-step replay sample says about ``action``: sum_{k<n} gamma^k r_k with the
    *stochastic* policy after the first step (as in the replay data), plus gamma^n V(s_n), with
    V(s) = min_i Q_i(s, pi_det(s)) from the critic (0 after a termination)."""
    total, discount, obs, terminated = branch(
        model, env, snapshot, action, n, gamma, stochastic_after=True
    )
    if terminated:
        return total
    deterministic, _ = model.predict(obs, deterministic=True)
    value, _ = critic_values(model, obs, deterministic[None])
    return total + discount * float(value[0])


def critic_values(
    model: Any, obs: dict[str, np.ndarray], actions: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """min_i Q_i(s, a) of one observation for every row of ``actions`` (env units), and phi of
    critic 0 on the same (s, a)."""
    import torch as th

    batch = {k: np.repeat(v[None], len(actions), axis=0) for k, v in obs.items()}
    obs_t, _ = model.policy.obs_to_tensor(batch)
    scaled = th.as_tensor(model.policy.scale_action(actions), dtype=th.float32).to(model.device)
    with th.no_grad():
        q = th.cat(model.critic(obs_t, scaled), dim=1).min(dim=1).values
        if not hasattr(model.critic, "phi"):  # an MLP critic (plain SAC)
            return q.cpu().numpy().astype(np.float64), np.zeros((len(actions), 0))
        phi = model.critic.phi(obs_t, scaled)[0]
    return q.cpu().numpy().astype(np.float64), phi.cpu().numpy().astype(np.float64)


def probe_states(
    model: Any,
    tasks: np.ndarray,
    states_per_task: int,
    n_actions: int,
    horizon: int,
    seed: int,
    noise: float | None = None,
    nsteps: tuple[int, ...] = (),
) -> list[dict[str, Any]]:
    """The true and the critic's Q of ``n_actions`` policy samples (or, with ``noise``, of the
    deterministic action plus Gaussian noise of that std in the policy's [-1, 1] units) and of the
    deterministic action, at ``states_per_task`` states of one deterministic episode per task."""
    from multitask_quad.env import MultiTaskQuadEnv

    env = MultiTaskQuadEnv(task_set="ood")  # the task is given at reset
    model.set_random_seed(seed)  # the policy samples
    rng = np.random.default_rng(seed)  # the noise of ``noise``
    gamma = float(model.gamma)
    n_steps = env.config.episode_steps
    last_start = n_steps - horizon  # branches of full length only
    probe_at = set(np.linspace(0, max(last_start, 0), states_per_task).round().astype(int))
    out = []
    try:
        for k, task in enumerate(tasks):
            obs, _ = env.reset(seed=100 * k, options={"task": task})
            for t in range(n_steps):
                deterministic, _ = model.predict(obs, deterministic=True)
                if t in probe_at:
                    snapshot = env.get_state()
                    if noise is None:
                        samples = [
                            model.predict(obs, deterministic=False)[0] for _ in range(n_actions)
                        ]
                    else:
                        scaled = model.policy.scale_action(deterministic)
                        perturbed = scaled + noise * rng.standard_normal((n_actions, len(scaled)))
                        samples = list(model.policy.unscale_action(np.clip(perturbed, -1, 1)))
                    actions = np.stack([deterministic, *samples])
                    q_mc = np.array(
                        [branch_return(model, env, snapshot, a, horizon, gamma) for a in actions]
                    )
                    q_nstep = {
                        n: np.array(
                            [nstep_estimate(model, env, snapshot, a, n, gamma) for a in actions]
                        )
                        for n in nsteps
                    }
                    env.set_state(snapshot)
                    q_critic, phi = critic_values(model, obs, actions)
                    out.append(
                        {
                            "task": k,
                            "step": t,
                            "actions": model.policy.scale_action(actions),
                            "q_mc": q_mc,
                            "q_critic": q_critic,
                            "phi": phi,
                            "q_nstep": q_nstep,
                        }
                    )
                obs, _, terminated, truncated, _ = env.step(deterministic)
                if terminated or truncated:
                    break
    finally:
        env.close()
    return out


def refit_corr(states: list[dict[str, Any]]) -> float:
    """The correlation of the true advantages with the best linear advantage model on frozen
    phi: ridge regression of A_mc on phi(s, a) - mean_a phi(s, .) (both centred within each
    state), fitted on the even-numbered probed states and scored on the odd-numbered ones."""

    def centred(subset: list[dict[str, Any]]) -> tuple[np.ndarray, np.ndarray]:
        x = np.concatenate([s["phi"] - s["phi"].mean(axis=0) for s in subset])
        y = np.concatenate([s["q_mc"] - s["q_mc"].mean() for s in subset])
        return x, y

    fit, test = states[0::2], states[1::2]
    if not fit or not test or states[0]["phi"].shape[1] == 0:
        return float("nan")
    x, y = centred(fit)
    theta = np.linalg.solve(x.T @ x + RIDGE * len(x) * np.eye(x.shape[1]), x.T @ y)
    xt, yt = centred(test)
    return float(np.corrcoef(xt @ theta, yt)[0, 1])


def summarize(states: list[dict[str, Any]], tie: float) -> dict[str, float]:
    """The module docstring's statistics over the probed states."""
    a_mc_all, a_q_all, agree, pairs, hits, cosines = [], [], 0, 0, 0, []
    for s in states:
        a_mc = s["q_mc"] - s["q_mc"].mean()
        a_q = s["q_critic"] - s["q_critic"].mean()
        a_mc_all.append(a_mc)
        a_q_all.append(a_q)
        n = len(a_mc)
        for i in range(n):
            for j in range(i + 1, n):
                if abs(a_mc[i] - a_mc[j]) > tie:
                    pairs += 1
                    agree += (a_mc[i] - a_mc[j]) * (a_q[i] - a_q[j]) > 0
        hits += int(np.argmax(a_mc) == np.argmax(a_q))
        centred = s["actions"] - s["actions"].mean(axis=0)
        g_mc, g_q = a_mc @ centred, a_q @ centred
        norm = np.linalg.norm(g_mc) * np.linalg.norm(g_q)
        if norm > 0:
            cosines.append(float(g_mc @ g_q / norm))
    a_mc_flat, a_q_flat = np.concatenate(a_mc_all), np.concatenate(a_q_all)
    nstep_corr = {}
    for n in states[0]["q_nstep"]:
        estimates = np.concatenate([s["q_nstep"][n] - s["q_nstep"][n].mean() for s in states])
        nstep_corr[f"corr_nstep{n}"] = float(np.corrcoef(a_mc_flat, estimates)[0, 1])
    return {
        **nstep_corr,
        "corr_refit": refit_corr(states),
        "states": len(states),
        "corr": float(np.corrcoef(a_mc_flat, a_q_flat)[0, 1]),
        "pair_agree": agree / pairs if pairs else float("nan"),
        "pairs": pairs,
        "best_hit": hits / len(states),
        "dir_cos": float(np.mean(cosines)) if cosines else float("nan"),
        "adv_std_mc": float(a_mc_flat.std()),
        "adv_std_q": float(a_q_flat.std()),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("protocol", help="a finished `sb3-repmt reproduce` folder")
    parser.add_argument("--methods", nargs="+", default=["repmt_sac"], help="also: sac, ...")
    parser.add_argument("--stages", nargs="+", default=["pretrained", "finetuned"])
    parser.add_argument("--seeds", type=int, nargs="+", default=None)
    parser.add_argument("--states-per-task", type=int, default=4)
    parser.add_argument("--actions", type=int, default=4, help="policy samples per state")
    parser.add_argument("--horizon", type=int, default=100, help="steps per branch")
    parser.add_argument("--tie", type=float, default=0.01)
    parser.add_argument(
        "--nsteps",
        type=int,
        nargs="*",
        default=[],
        help="also score n-step estimates (n rewards of the stochastic policy, then the critic's "
        "V) of each action, for these n",
    )
    parser.add_argument(
        "--noise",
        type=float,
        default=None,
        help="probe the deterministic action plus Gaussian noise of this std ([-1, 1] units) "
        "instead of samples of the policy",
    )
    parser.add_argument("--out", default=None, help="also write the rows here as JSON")
    args = parser.parse_args()
    for name in ("states_per_task", "actions", "horizon"):
        if getattr(args, name) < 1:
            parser.error(f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")
    if any(n < 1 for n in args.nsteps):
        parser.error(f"--nsteps must be integers >= 1, got {args.nsteps}")
    bad = sorted(set(args.stages) - {"pretrained", "finetuned"})
    if bad:
        parser.error(f"unknown stage(s) {bad}; accepted: pretrained, finetuned")
    import torch as th
    from finetune_ablation import load_config, validation_tasks

    from multitask_quad.trajectories import evaluation_suite
    from sb3_repmt.evaluation import algorithm_classes
    from sb3_repmt.reproduce import run_dir

    th.set_num_threads(1)
    config = load_config(args.protocol)
    seeds = config.seed_list() if args.seeds is None else args.seeds
    sets = {"source": evaluation_suite("source"), "ood_validation": validation_tasks()}
    rows = []
    for method in args.methods:
        for seed in seeds:
            for stage in args.stages:
                path = run_dir(config, method, seed) / f"{stage}.zip"
                if not path.is_file():
                    print(f"skipping {path}: not there", flush=True)
                    continue
                model = algorithm_classes()[method].load(path, device="cpu")
                for name, tasks in sets.items():
                    states = probe_states(
                        model,
                        tasks,
                        args.states_per_task,
                        args.actions,
                        args.horizon,
                        seed,
                        args.noise,
                        tuple(args.nsteps),
                    )
                    row = {"method": method, "seed": seed, "stage": stage, "set": name}
                    row["noise"] = args.noise
                    row.update(summarize(states, args.tie))
                    rows.append(row)
                    print(json.dumps(row), flush=True)
    print(
        "\n| method | seed | stage | set | states | corr | pair agree | best hit | dir cos "
        "| adv std (sim) | adv std (critic) | corr, refitted head |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(
            f"| {r['method']} | {r['seed']} | {r['stage']} | {r['set']} | {r['states']} "
            f"| {r['corr']:.2f} | {r['pair_agree']:.2f} | {r['best_hit']:.2f} "
            f"| {r['dir_cos']:.2f} | {r['adv_std_mc']:.3f} | {r['adv_std_q']:.3f} "
            f"| {r['corr_refit']:.2f} |"
        )
    if args.nsteps:
        header = " | ".join(f"corr, {n}-step" for n in args.nsteps)
        print(f"\n| method | seed | stage | set | {header} |")
        print("|---|---|---|---|" + "---|" * len(args.nsteps))
        for r in rows:
            cells = " | ".join(f"{r[f'corr_nstep{n}']:.2f}" for n in args.nsteps)
            print(f"| {r['method']} | {r['seed']} | {r['stage']} | {r['set']} | {cells} |")
    if args.out:
        Path(args.out).write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
