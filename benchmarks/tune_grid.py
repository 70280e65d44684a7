"""The same small hyperparameter grid for every method, scored on the source tasks only.

    python benchmarks/tune_grid.py --out runs/tune_grid                 # run (resumable)
    python benchmarks/tune_grid.py --out runs/tune_grid --report        # markdown table

Each method (RepMT-SAC, SAC, CTRL-SAC by default) trains from its shipped yaml with each
setting of :data:`GRID` (the learning rate and the target-network EMA, the two settings where
our yaml, rl-zoo3's tuned SAC values, and the paper authors' code differ most), for the same
seeds and the same number of env steps. So every method gets the same tuning budget.

A run is scored on the **source** tasks only, never on the in-distribution or OOD suites:
deterministic episodes of P_0, P_1, P_2 from other initial states than the protocol's source
suite (``EVAL_SEED``), every ``--eval-every`` steps. The score is the mean reward of the last
``SCORE_EVALS`` evaluations (so a setting that gets there and holds beats one that peaks and
falls). The report gives, per method and setting, the score of each seed, their mean, the final
source success and the first step at 90% source success, and marks each method's best setting.

Each run is a fresh worker process with one torch thread, and writes
``<out>/<method>/<setting>/seed<k>.json`` when it ends; a rerun skips the runs that have it.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import statistics
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path
from typing import Any

# name -> overrides of the shipped yaml. Every setting gives both values, so that the grid does
# not move with the yaml files: "shipped" is the common setting every method's yaml had when the
# grid ran (rl-zoo3's SAC values, still SAC's), before RepMT-SAC and CTRL-SAC moved to their
# best of this grid (lr3e-4_tau0.005); the name is kept so that earlier results folders resume.
GRID: dict[str, dict[str, float]] = {
    "shipped": {"learning_rate": 7.3e-4, "tau": 0.02},
    "lr3e-4": {"learning_rate": 3e-4, "tau": 0.02},
    "tau0.005": {"learning_rate": 7.3e-4, "tau": 0.005},
    "lr3e-4_tau0.005": {"learning_rate": 3e-4, "tau": 0.005},
}
DEFAULT_METHODS = ("repmt_sac", "sac", "ctrl_sac")
EVAL_SEED = 50_000  # the protocol's suites start at seed 0: other initial states here
EPISODES_PER_TASK = 2
SCORE_EVALS = 3


def run_path(out: Path, method: str, setting: str, seed: int) -> Path:
    """The result file of one run."""
    return out / method / setting / f"seed{seed}.json"


def make_model(
    method: str, overrides: dict[str, Any], seed: int, n_envs: int | None = None
) -> tuple[Any, dict[str, Any]]:
    """The method's model from its shipped yaml with ``overrides``, on the source tasks, and the
    model arguments it was built with."""
    from stable_baselines3.common.env_util import make_vec_env

    from sb3_repmt import algorithms
    from sb3_repmt.harness.protocol import ENV_ID
    from sb3_repmt.zoo import model_settings

    spec = algorithms.get(method)
    settings = model_settings(method)
    env = make_vec_env(
        ENV_ID,
        n_envs=n_envs or settings["n_envs"],
        seed=seed,
        env_kwargs=settings["env_kwargs"],
        wrapper_class=spec.env_wrapper(),
    )
    kwargs = apply_overrides(settings["model_kwargs"], overrides)
    model = spec.algorithm_class()(settings["policy"], env, seed=seed, device="cpu", **kwargs)
    return model, kwargs


def train_and_score(
    out: str,
    method: str,
    setting: str,
    overrides: dict[str, Any],
    seed: int,
    steps: int,
    eval_every: int,
    learning_starts: int | None = None,
) -> dict[str, Any]:
    """Train one method with one grid setting and seed; write and return its result."""
    import torch as th
    from stable_baselines3.common.callbacks import BaseCallback

    from sb3_repmt.harness.evaluation import evaluate_quad_suites
    from sb3_repmt.harness.protocol import write_json

    th.set_num_threads(1)
    if learning_starts is not None:
        overrides = {**overrides, "learning_starts": learning_starts}
    model, kwargs = make_model(method, overrides, seed)
    env = model.get_env()
    curve: list[dict[str, float]] = []
    start = time.time()

    class SourceScore(BaseCallback):
        next_eval = eval_every

        def _on_step(self) -> bool:
            steps_now = self.num_timesteps
            if steps_now >= self.next_eval or steps_now >= steps:
                self.next_eval += eval_every
                source = evaluate_quad_suites(
                    self.model, "source", episodes_per_task=EPISODES_PER_TASK, seed=EVAL_SEED
                )["source"]
                curve.append(
                    {
                        "steps": steps_now,
                        "wall_s": time.time() - start,
                        "mean_reward": source["mean_reward"],
                        "success_rate": source["success_rate"],
                    }
                )
            return True

    model.learn(steps, callback=SourceScore())
    env.close()
    scored = curve[-SCORE_EVALS:]
    result = {
        "method": method,
        "setting": setting,
        "overrides": overrides,
        "hyperparameters": {
            key: repr(value) if key == "policy_kwargs" else value for key, value in kwargs.items()
        },
        "seed": seed,
        "steps": steps,
        "wall_s": time.time() - start,
        "curve": curve,
        "score": statistics.fmean(row["mean_reward"] for row in scored),
        "final_success": curve[-1]["success_rate"],
        "first_90": next((row["steps"] for row in curve if row["success_rate"] >= 0.9), None),
    }
    path = run_path(Path(out), method, setting, seed)
    path.parent.mkdir(parents=True, exist_ok=True)
    write_json(path, result)
    return result


def apply_overrides(model_kwargs: dict[str, Any], overrides: dict[str, Any]) -> dict[str, Any]:
    """The yaml's model kwargs with ``overrides``; ``policy_kwargs`` entries are merged into the
    yaml's ``policy_kwargs``, not replacing it."""
    kwargs = {**model_kwargs, **overrides}
    if "policy_kwargs" in overrides:
        kwargs["policy_kwargs"] = {
            **(model_kwargs.get("policy_kwargs") or {}),
            **overrides["policy_kwargs"],
        }
    return kwargs


def parse_variants(pairs: list[list[str]]) -> dict[str, dict[str, Any]]:
    """``--variant NAME JSON`` pairs as settings; a bad pair raises ``ValueError``."""
    variants: dict[str, dict[str, Any]] = {}
    for name, text in pairs:
        if name in GRID or name in variants:
            raise ValueError(f"--variant {name}: that setting name is already taken")
        try:
            overrides = json.loads(text)
        except json.JSONDecodeError as error:
            raise ValueError(f"--variant {name}: {text!r} is not JSON ({error})") from None
        if not isinstance(overrides, dict):
            raise ValueError(
                f"--variant {name}: give a JSON object of model arguments, e.g. "
                '\'{"policy_kwargs": {"feature_dim": 64}}\', not ' + repr(text)
            )
        variants[name] = overrides
    return variants


def pending_runs(
    out: Path, methods: list[str], settings: list[str], seeds: list[int]
) -> list[tuple[str, str, int]]:
    """The (method, setting, seed) runs without a result file, seed by seed."""
    return [
        (m, g, s)
        for s in seeds
        for g in settings
        for m in methods
        if not run_path(out, m, g, s).exists()
    ]


def load_results(out: Path) -> list[dict[str, Any]]:
    """Every finished run under ``out``."""
    return [json.loads(p.read_text()) for p in sorted(out.glob("*/*/seed*.json"))]


def report(results: list[dict[str, Any]]) -> str:
    """A markdown table: per method and setting, the scores, marking each method's best grid
    setting (``--variant`` settings are listed, not ranked: they are not part of the grid)."""
    groups: dict[tuple[str, str], list[dict[str, Any]]] = {}
    for r in results:
        groups.setdefault((r["method"], r["setting"]), []).append(r)
    best: dict[str, tuple[float, str]] = {}  # among the grid's settings (not the variants)
    for (method, setting), runs in groups.items():
        if setting not in GRID:
            continue
        mean = statistics.fmean(r["score"] for r in runs)
        if method not in best or mean > best[method][0]:
            best[method] = (mean, setting)
    lines = [
        "| method | setting | seeds | score per seed | mean score | final source S (%) "
        "| first 90% (steps) |",
        "|---|---|---|---|---|---|---|",
    ]
    order = {name: k for k, name in enumerate(GRID)}
    for (method, setting), runs in sorted(
        groups.items(), key=lambda item: (item[0][0], order.get(item[0][1], len(order)))
    ):
        runs = sorted(runs, key=lambda r: r["seed"])
        mean = statistics.fmean(r["score"] for r in runs)
        per_seed = ", ".join(f"{r['score']:.0f}" for r in runs)
        success = statistics.fmean(100 * r["final_success"] for r in runs)
        first = ", ".join(str(r["first_90"] or "-") for r in runs)
        several = sum(1 for m, g in groups if m == method and g in GRID) > 1
        mark = " **best**" if several and best.get(method, (0, ""))[1] == setting else ""
        lines.append(
            f"| {method} | {setting}{mark} | {len(runs)} | {per_seed} | {mean:.1f} "
            f"| {success:.0f} | {first} |"
        )
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--out", required=True, help="results folder")
    parser.add_argument("--methods", nargs="+", default=list(DEFAULT_METHODS))
    parser.add_argument("--settings", nargs="+", default=None, help=f"of {list(GRID)}")
    parser.add_argument(
        "--variant",
        nargs=2,
        action="append",
        default=[],
        metavar=("NAME", "JSON"),
        help="an extra setting: model arguments as JSON (policy_kwargs are merged), e.g. "
        'fd64 \'{"policy_kwargs": {"feature_dim": 64}}\'',
    )
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1])
    parser.add_argument("--steps", type=int, default=50_000, help="env steps per run")
    parser.add_argument("--eval-every", type=int, default=10_000)
    parser.add_argument("--learning-starts", type=int, help="override the yaml's warm-up")
    parser.add_argument("--workers", type=int, default=2, help="parallel runs")
    parser.add_argument("--report", action="store_true", help="print the table and exit")
    args = parser.parse_args()
    out = Path(args.out)
    if args.report:
        print(report(load_results(out)))
        return

    from sb3_repmt import algorithms

    unknown = sorted(set(args.methods) - set(algorithms.names()))
    if unknown:
        parser.error(f"unknown method(s) {unknown}; accepted: {algorithms.names()}")
    if args.steps < args.eval_every * SCORE_EVALS:
        parser.error(
            f"--steps {args.steps} gives fewer than {SCORE_EVALS} evaluations every "
            f"--eval-every {args.eval_every} steps; give more steps or evaluate more often"
        )
    try:
        variants = parse_variants(args.variant)
    except ValueError as error:
        parser.error(str(error))
    settings = {**GRID, **variants}
    chosen = list(GRID) if args.settings is None else list(args.settings)
    chosen += [name for name in variants if name not in chosen]
    unknown = sorted(set(chosen) - set(settings))
    if unknown:
        parser.error(f"--settings: unknown {unknown}; accepted: {list(settings)}")
    for method in args.methods:  # a setting a method does not accept fails here, not in a run
        for name in chosen:
            try:
                make_model(method, settings[name], seed=0, n_envs=1)[0].get_env().close()
            except (TypeError, ValueError) as error:
                parser.error(
                    f"{method} does not accept the setting {name} {settings[name]}: {error}"
                )
    todo = pending_runs(out, args.methods, chosen, args.seeds)
    print(f"{len(todo)} runs to do in {out} ({args.workers} workers)", flush=True)
    # A fresh process per run: nothing (random state, torch flags) carries between runs.
    context = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(args.workers, mp_context=context, max_tasks_per_child=1) as pool:
        futures = {
            pool.submit(
                train_and_score,
                str(out),
                m,
                g,
                settings[g],
                s,
                args.steps,
                args.eval_every,
                args.learning_starts,
            ): (m, g, s)
            for m, g, s in todo
        }
        failed = 0
        for future in as_completed(futures):
            m, g, s = futures[future]
            try:
                r = future.result()
            except Exception as error:  # the others go on; a rerun retries this one
                failed += 1
                print(f"{m} {g} seed {s} FAILED: {error!r}", flush=True)
                continue
            print(
                f"{m} {g} seed {s}: score {r['score']:.1f}, final source success "
                f"{r['final_success']:.0%} ({r['wall_s']:.0f} s)",
                flush=True,
            )
    if failed:
        print(f"{failed} runs failed; run the same command again to retry them")
    print(report(load_results(out)))


if __name__ == "__main__":
    main()
