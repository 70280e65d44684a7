"""The sb3-repmt command (also python -m sb3_repmt).

    sb3-repmt train --algo repmt_sac --env MultiTaskQuad-v0 -n 5000 -f logs --seed 1
    sb3-repmt finetune MODEL.zip --task-set ood -n 25000
    sb3-repmt evaluate MODEL.zip --task-set source --task-set id
    sb3-repmt render MODEL.zip --task-set ood --out renders
    sb3-repmt reproduce --out results --num-seeds 3 --pretrain-steps 150000

train and enjoy are rl-zoo3's scripts with this package's algorithms added (train with its yaml
files as the default -conf); every rl-zoo3 flag passes through (sb3-repmt train -h).

    sb3-repmt enjoy --algo repmt_sac --env MultiTaskQuad-v0 -f logs --exp-id 1 -n 1000 --trust-model
    sb3-repmt push-to-hub MODEL.zip --repo-id ME/repmt_sac-MultiTaskQuad-v0

Model files are SB3 zips, which hold pickled Python objects: loading one runs code from it.
Only load model files you trust.

train, finetune and enjoy are the plugin's commands (sb3_repmt.cli); evaluate, render,
push-to-hub, reproduce and report are the experiment harness's (sb3_repmt.harness).
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from multitask_quad import ENV_ID
from multitask_quad.trajectories import TASK_SETS
from sb3_repmt import algorithms
from sb3_repmt.cli import (
    PROGRESS_ARGUMENT,
    Argument,
    CLIError,
    Command,
    NormalizedPolicy,
    checked_task_sets,
    command_parser,
    load_vecnormalize,
    make_env,
    model_and_env,
    model_command,
    non_negative_int,
    output_file,
    output_folder,
    plugin_commands,
    positive_int,
    run_commands,
    show_progress,
    vecnormalize_path,
)


def _policy_for_rollouts(
    model: Any, model_path: Path, env_kwargs: dict[str, Any], trusted: bool = False
) -> Any:
    from sb3_repmt.harness.evaluation import as_dict_observation_policy

    path = vecnormalize_path(model_path)
    if path is not None:
        print(f"normalizing observations with {path}")
        normalizer = load_vecnormalize(path, env_kwargs, training=False, trusted=trusted)
        model = NormalizedPolicy(model, normalizer)
    return as_dict_observation_policy(model)  # flattens for models trained on flat observations


def _print_metrics(title: str, metrics: dict[str, dict[str, float]]) -> None:
    print(title)
    header = f"{'task set':<8} {'episodes':>8} {'reward':>18} {'success':>8} {'RMS err [m]':>11}"
    print(header)
    print("-" * len(header))
    for name, m in metrics.items():
        print(
            f"{name:<8} {int(m['episodes']):>8} {m['mean_reward']:>9.1f} +- {m['std_reward']:<6.1f}"
            f" {m['success_rate']:>8.0%} {m['mean_rms_error']:>11.3f}"
        )


def cmd_evaluate(args: argparse.Namespace) -> None:
    """Evaluate a model on the fixed suites, print the table and write JSON."""
    from sb3_repmt.harness.evaluation import evaluate_quad_suites
    from sb3_repmt.harness.protocol import json_safe

    task_sets = checked_task_sets(args.task_set)
    model_path = Path(args.model)
    output = output_file(
        args.json or str(model_path.with_name(f"{model_path.stem}_eval.json")), "--json"
    )
    algo, model, env_kwargs = model_and_env(args)
    metrics, episodes = evaluate_quad_suites(
        _policy_for_rollouts(model, model_path, env_kwargs, args.trust_model),
        task_sets,
        episodes_per_task=args.episodes_per_task,
        seed=args.seed,
        env_kwargs=env_kwargs,
        return_episodes=True,
        scoring=args.scoring,
    )
    _print_metrics(f"{algo} model {model_path} (scoring {args.scoring})", metrics)
    result = {
        "model": str(model_path),
        "algo": algo,
        "env_kwargs": env_kwargs,
        "scoring": args.scoring,
        "metrics": metrics,
    }
    output.write_text(json.dumps(json_safe(result), indent=2, allow_nan=False))
    print(f"metrics written to {output}")
    if args.plot:
        from multitask_quad.plotting import plot_episodes

        folder = output_folder(args.plot, "--plot")
        for name, eps in episodes.items():
            path = folder / f"{model_path.stem}_{name}.png"
            plot_episodes(eps, path, title=f"{algo}: {name} suite")
            print(f"plot written to {path}")


def cmd_render(args: argparse.Namespace) -> None:
    """Save a GIF (or MP4) of one episode per suite task and the path-versus-reference plot."""
    import numpy as np

    from multitask_quad.plotting import plot_episodes
    from multitask_quad.rollout import run_episode
    from multitask_quad.trajectories import evaluation_suite

    try:
        import imageio.v2 as imageio
    except ImportError:
        raise CLIError("render needs imageio: pip install 'sb3-repmt[plots]'") from None
    task_set = checked_task_sets([args.task_set])[0]
    model_path = Path(args.model)
    out = output_folder(args.out, "--out")
    algo, model, env_kwargs = model_and_env(args)
    policy = _policy_for_rollouts(model, model_path, env_kwargs, args.trust_model)
    env = make_env(env_kwargs, render_mode="rgb_array")
    tasks = evaluation_suite(task_set)[: args.max_tasks]

    class Recorder:
        """Wraps the model's predict to grab a frame before every action."""

        def __init__(self) -> None:
            self.frames: list[np.ndarray] = []
            self.steps = 0

        def predict(self, observation: Any, deterministic: bool = True) -> Any:
            if self.steps % args.frame_skip == 0:
                self.frames.append(env.render())
            self.steps += 1
            return policy.predict(observation, deterministic=deterministic)

    episodes = []
    try:
        for i, task in enumerate(tasks):
            recorder = Recorder()
            episodes.append(run_episode(env, recorder, task=task, seed=args.seed + i))
            path = out / f"{model_path.stem}_{task_set}_{i}.{args.format}"
            fps = env.metadata["render_fps"] / args.frame_skip
            if args.format == "gif":
                # imageio's GIF writer takes the frame duration in milliseconds.
                imageio.mimsave(path, recorder.frames, duration=1000.0 / fps, loop=0)
            else:
                imageio.mimsave(path, recorder.frames, fps=fps)
            print(f"video written to {path}")
    finally:
        env.close()
    plot = out / f"{model_path.stem}_{task_set}_paths.png"
    plot_episodes(episodes, plot, title=f"{algo}: {task_set} suite")
    print(f"plot written to {plot}")


def cmd_push_to_hub(args: argparse.Namespace) -> int:
    """Evaluate a model, write its model card and a replay video, upload it to the Hub."""

    try:
        from huggingface_sb3 import package_to_hub
    except ImportError:
        raise CLIError("push-to-hub needs huggingface_sb3: pip install 'sb3-repmt[zoo]'") from None
    if args.repo_id.count("/") != 1 or not all(args.repo_id.split("/")):
        raise CLIError(f"--repo-id {args.repo_id!r}: expected ORGANIZATION/NAME")
    task_set = checked_task_sets([args.task_set])[0]
    model_path = Path(args.model)
    algo, model, env_kwargs = model_and_env(args)
    env = algorithms.get(algo).make_env(
        ENV_ID, 1, args.seed, {**env_kwargs, "task_set": task_set, "render_mode": "rgb_array"}
    )
    normalizer_file = vecnormalize_path(model_path)
    if normalizer_file is not None:
        env = load_vecnormalize(
            normalizer_file, env_kwargs, training=False, venv=env, trusted=args.trust_model
        )
    try:
        package_to_hub(
            model=model,
            model_name=f"{algo}-{ENV_ID}",
            model_architecture=type(model).__name__,
            env_id=str(ENV_ID),
            eval_env=env,
            repo_id=args.repo_id,
            commit_message=args.commit_message,
            n_eval_episodes=args.n_eval_episodes,
            video_length=args.video_length,
            logs=args.logs,
        )
    except OSError as error:  # no network, no login, a refused upload
        print(f"sb3-repmt: push-to-hub failed: {error}", file=sys.stderr)
        return 1
    print(f"pushed {model_path} to https://huggingface.co/{args.repo_id}")
    return 0


def _single_number_error(text: str) -> str:
    """The error for ``--seeds N``: 1.0 read a single number as a count of seeds; now a count is
    ``--num-seeds``, and one seed alone is ``--seeds N,``."""
    n = int(text)
    forms = [f"--num-seeds {n} for the seeds 0-{n - 1}"] if n > 0 else []
    forms.append(f"--seeds {n}, for seed {n} alone")
    return f"--seeds {text}: a single number is no longer a number of seeds; give " + " or ".join(
        forms
    )


def _parse_seeds(values: Sequence[str] | None) -> list[int] | None:
    """The seeds of ``--seeds``: ``0 3 7``, ``3,4`` or one seed with a comma, ``4,``. A single
    bare number (``--seeds 4``, which 1.0 read as the seeds 0-3) is refused, naming both options,
    so that no 1.0 command silently runs other seeds."""
    if not values:
        return None
    items = [item for value in values for item in value.split(",") if item != ""]
    try:
        seeds = [int(item) for item in items]
    except ValueError:
        raise CLIError(f"--seeds {' '.join(values)!r}: expected integers") from None
    if len(values) == 1 and "," not in values[0]:
        raise CLIError(_single_number_error(values[0]))
    return seeds


def _seeds(args: argparse.Namespace) -> int | list[int] | None:
    """``ProtocolConfig.seeds`` from ``--seeds`` (a list) or ``--num-seeds`` (a number)."""
    if args.seeds is not None and args.num_seeds is not None:
        raise CLIError("give --seeds (a list of seeds) or --num-seeds (a number of them), not both")
    return _parse_seeds(args.seeds) if args.seeds is not None else args.num_seeds


def cmd_reproduce(args: argparse.Namespace) -> int:
    """The paper's protocol: pretrain, evaluate, fine-tune on OOD, evaluate; resumable."""
    import os

    from sb3_repmt.harness.reproduce import (
        ProtocolBusy,
        ProtocolConfig,
        ProtocolInterrupted,
        run_protocol,
    )

    overrides = {
        k: v
        for k, v in {
            "methods": args.methods,
            "seeds": _seeds(args),
            "pretrain_steps": args.pretrain_steps,
            "finetune_steps": args.finetune_steps,
            "eval_every": args.eval_every,
            "finetune_eval_every": args.finetune_eval_every,
            "episodes_per_task": args.episodes_per_task,
            "workers": args.workers,
            "conf_dir": args.conf_dir,
            "checkpoint_every": args.checkpoint_every,
            "suite_seed": args.suite_seed,
            "extra_suite_seeds": args.extra_suite_seeds,
            "per_task_finetune": args.per_task_finetune,
        }.items()
        if v is not None
    }
    if args.smoke:
        config = ProtocolConfig.smoke(args.out, **overrides)
    else:
        if "workers" not in overrides:
            overrides["workers"] = os.cpu_count() or 1
        config = ProtocolConfig(out=args.out, **overrides)
    try:
        config.validate()
        progress = show_progress(args.progress)
        run_protocol(config, backend=args.backend, address=args.address, progress=progress)
    except (ValueError, ProtocolBusy, ImportError) as error:
        raise CLIError(str(error)) from None
    except ProtocolInterrupted as interrupt:
        print(f"sb3-repmt: {interrupt}", file=sys.stderr)
        return 128 + interrupt.signal_number
    except (RuntimeError, OSError) as error:  # failed runs; a full disk (naming the path)
        print(f"sb3-repmt: {error}", file=sys.stderr)
        return 1
    print(f"results in {args.out}/ (table.md, results.json, *.png)")
    return 0


def cmd_report(args: argparse.Namespace) -> None:
    """Build one table and one set of figures from protocol folders (merged)."""
    from sb3_repmt.harness.report import merge_reports

    if len(args.folders) > 1 and args.out is None:
        raise CLIError("give --out MERGED to merge several protocol folders")
    out = args.out or args.folders[0]
    output_folder(out, "--out")
    try:
        results = merge_reports(args.folders, out, scoring=args.scoring)
    except ValueError as error:
        raise CLIError(str(error)) from None
    methods = sorted({r["method"] for r in results["runs"]})
    print(f"{len(results['runs'])} runs of {methods} in {out}/ (table.md, results.json, *.png)")


_REPRODUCE_DESCRIPTION = (
    "The paper's protocol: pretrain, evaluate, fine-tune on OOD, evaluate, for every method and "
    "seed, in parallel workers. Rerun the same command to resume: finished runs are kept, a "
    "pretraining goes on from its last checkpoint, a fine-tuning restarts, and the metrics are "
    "those of an uninterrupted run. One call per --out at a time (a file lock). SIGTERM or "
    "Ctrl-C stops every worker, keeps what finished and exits with status 143 or 130."
)
_REPORT_DESCRIPTION = (
    "Rebuild the report of a protocol folder, or merge several folders run on different "
    "machines (same budgets) into one table and one set of figures. A DIR may also be a report "
    "folder that holds only its results.json (one committed or copied from another machine). "
    "Trains nothing."
)


def _reproduce_arguments() -> list[Argument]:
    return [
        (("--out",), dict(required=True, help="results folder (rerun to resume)")),
        (("--methods",), dict(nargs="+", help=f"default: {' '.join(algorithms.names())}")),
        (
            ("--seeds",),
            dict(
                nargs="+",
                metavar="SEED",
                help="the seeds to run: --seeds 0 3 7, --seeds 3,4, or one seed with a comma, "
                "--seeds 4, (a single bare number is refused: 1.0 read it as a number of seeds)",
            ),
        ),
        (
            ("--num-seeds",),
            dict(type=int, metavar="N", help="run the seeds 0..N-1 (default 5)"),
        ),
        (("--pretrain-steps",), dict(type=int, help="default 250000, as the paper")),
        (("--finetune-steps",), dict(type=int, help="default 25000 (10%% of pretraining)")),
        (("--eval-every",), dict(type=int, help="steps between learning-curve evaluations")),
        (("--finetune-eval-every",), dict(type=int, help="the same while fine-tuning")),
        (("--episodes-per-task",), dict(type=int, help="final evaluations (default 2)")),
        (("--workers",), dict(type=int, help="parallel runs (default: one per core)")),
        (("--smoke",), dict(action="store_true", help="a budget of a couple of minutes")),
        (
            ("--backend",),
            dict(
                choices=["local", "ray"],
                default="local",
                help="local: worker processes here (default); ray: one Ray task per run "
                "(the ray extra)",
            ),
        ),
        (("--address",), dict(help="the Ray cluster (default: a local Ray of --workers CPUs)")),
        PROGRESS_ARGUMENT,
        (
            ("--conf-dir",),
            dict(help="folder of <method>[_finetune].yml files replacing the shipped ones"),
        ),
        (
            ("--checkpoint-every",),
            dict(
                type=non_negative_int,
                metavar="STEPS",
                help="pretraining steps between two checkpoints, from which an interrupted run "
                "resumes bit for bit (default 25000; 0: none)",
            ),
        ),
        (
            ("--suite-seed",),
            dict(
                type=non_negative_int,
                metavar="SEED",
                help="the draw of the ID and OOD evaluation suites (default 2024)",
            ),
        ),
        (
            ("--extra-suite-seeds",),
            dict(
                type=non_negative_int,
                nargs="+",
                metavar="SEED",
                help="further draws of the suites, evaluated too and reported beside",
            ),
        ),
        (
            ("--per-task-finetune",),
            dict(
                action=argparse.BooleanOptionalAction,
                default=None,
                help="also fine-tune one copy per task of the paper's OOD suite P3-P5, as the "
                "paper's authors did (default: on; --smoke: off)",
            ),
        ),
    ]


#: ``--scoring`` of ``evaluate`` and ``report`` (:mod:`sb3_repmt.harness.scoring`; the report
#: prints the other scoring beside the chosen one, its figures draw ``tracking``).
SCORING_ARGUMENT: Argument = (
    ("--scoring",),
    dict(
        choices=["tracking", "paper"],
        default="tracking",
        help="tracking: no crash and RMS < 0.15 m (default); paper: survival in the altitude "
        "band, OOD suite P3-P5, no position-error termination (report: the scoring of the first "
        "tables, the other printed beside)",
    ),
)


def _report_arguments() -> list[Argument]:
    return [
        (
            ("folders",),
            dict(nargs="+", metavar="DIR", help="protocol (--out) folders or report folders"),
        ),
        (("--out",), dict(help="where the merged report goes (default: the one DIR)")),
        SCORING_ARGUMENT,
    ]


def harness_commands() -> list[Command]:
    """The experiment harness's commands, in the program's order."""
    sets = list(TASK_SETS)
    return [
        model_command(
            "evaluate",
            "Evaluate a model on the fixed task suites",
            [
                (("--task-set",), dict(action="append", help=f"{sets}, repeatable")),
                (
                    ("--episodes-per-task",),
                    dict(type=positive_int, default=1, help="episodes per suite task"),
                ),
                (("--json",), dict(help="where to write the metrics (default: MODEL_eval.json)")),
                (("--plot",), dict(metavar="DIR", help="also save path-versus-reference plots")),
                SCORING_ARGUMENT,
            ],
            cmd_evaluate,
        ),
        model_command(
            "render",
            "Save a GIF/MP4 of episodes and the path-versus-reference plot",
            [
                (("--task-set",), dict(default="source", help=f"one of {sets}")),
                (("--out",), dict(default="renders", help="output folder")),
                (("--max-tasks",), dict(type=positive_int, default=3, help="suite tasks")),
                (
                    ("--frame-skip",),
                    dict(type=positive_int, default=2, help="keep every k-th frame (k >= 1)"),
                ),
                (("--format",), dict(choices=["gif", "mp4"], default="gif", help="video format")),
            ],
            cmd_render,
        ),
        model_command(
            "push-to-hub",
            "Upload a model to the Hugging Face Hub with its evaluation, model card and replay "
            "video (log in first: huggingface-cli login)",
            [
                (("--repo-id",), dict(required=True, help="ORGANIZATION/NAME of the repository")),
                (("--task-set",), dict(default="source", help=f"one of {sets}")),
                (
                    ("--n-eval-episodes",),
                    dict(type=positive_int, default=10, help="episodes of the evaluation"),
                ),
                (("--video-length",), dict(type=positive_int, default=500, help="env steps")),
                (
                    ("--commit-message",),
                    dict(default="Upload a sb3-repmt model", help="the Hub commit message"),
                ),
                (("--logs",), dict(metavar="DIR", help="a TensorBoard log folder to upload too")),
            ],
            cmd_push_to_hub,
        ),
        Command(
            "reproduce",
            help="the paper's protocol (Table 1, curves), resumable",
            description=_REPRODUCE_DESCRIPTION,
            arguments=_reproduce_arguments(),
            handler=cmd_reproduce,
        ),
        Command(
            "report",
            help="one table and set of figures from protocol folders (merges machines' runs)",
            description=_REPORT_DESCRIPTION,
            arguments=_report_arguments(),
            handler=cmd_report,
        ),
    ]


def commands() -> list[Command]:
    """Every command of the program: the plugin's, then the harness's."""
    return [*plugin_commands(), *harness_commands()]


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of every command but ``train`` and ``enjoy`` (which are rl-zoo3's and
    parse their own arguments)."""
    return command_parser(commands(), __doc__)


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``sb3-repmt``; returns the exit status."""
    return run_commands(argv, build_parser, commands())


if __name__ == "__main__":
    sys.exit(main())
