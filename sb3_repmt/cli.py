"""The ``sb3-repmt`` command (also ``python -m sb3_repmt``).

    sb3-repmt train --algo repmt_sac --env MultiTaskQuad-v0 -n 600 -f logs --seed 1
    sb3-repmt finetune MODEL.zip --task-set ood -n 25000
    sb3-repmt evaluate MODEL.zip --task-set source --task-set id
    sb3-repmt render MODEL.zip --task-set ood --out renders
    sb3-repmt reproduce --out results --seeds 3 --pretrain-steps 150000

``train`` is rl-zoo3's trainer with ``repmt_sac`` and ``ctrl_sac`` added and this package's
yaml files as the default ``-conf``; every rl-zoo3 flag passes through (``sb3-repmt train -h``).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from multitask_quad import ENV_ID
from multitask_quad.trajectories import TASK_SETS, validate_task, validate_task_set


class CLIError(Exception):
    """A user error: printed as one line, exit status 2."""


def _parse_tasks(text: str) -> list[list[float]]:
    """'c0,...,c6;c0,...,c6' -> list of coefficient vectors."""
    try:
        tasks = [[float(v) for v in chunk.split(",")] for chunk in text.split(";") if chunk]
        for task in tasks:
            validate_task(task)
    except ValueError as error:
        raise CLIError(
            f"--tasks {text!r}: {error}; give 7 comma-separated coefficients per task, tasks "
            "separated by ';'"
        ) from None
    return tasks


def _parse_env_kwargs(items: Sequence[str] | None) -> dict[str, Any]:
    """KEY:VALUE pairs; VALUE is parsed as JSON when it can be (numbers, true, lists)."""
    kwargs: dict[str, Any] = {}
    for item in items or []:
        if ":" not in item:
            raise CLIError(f"--env-kwargs {item!r}: expected KEY:VALUE")
        key, value = item.split(":", 1)
        try:
            kwargs[key] = json.loads(value)
        except json.JSONDecodeError:
            kwargs[key] = value
    return kwargs


def _saved_env_kwargs(model_path: Path) -> dict[str, Any]:
    """The env kwargs stored beside a model: our ``<model>.env.json`` or rl-zoo's config.yml."""
    ours = model_path.with_suffix(".env.json")
    if ours.is_file():
        return dict(json.loads(ours.read_text()))
    zoo_config = model_path.parent / ENV_ID / "config.yml"
    if zoo_config.is_file():
        import yaml

        # rl-zoo writes an OrderedDict with Python tags; the file sits beside the model the
        # user chose to load, which is code anyway (SB3 zips are unpickled).
        config = dict(yaml.load(zoo_config.read_text(), Loader=yaml.UnsafeLoader))
        env_kwargs = config.get("env_kwargs") or {}
        return dict(env_kwargs) if isinstance(env_kwargs, dict) else {}
    return {}


def _env_kwargs_for(model_path: Path, cli_items: Sequence[str] | None) -> dict[str, Any]:
    kwargs = _saved_env_kwargs(model_path)
    kwargs.update(_parse_env_kwargs(cli_items))
    for key in ("task_set", "tasks", "task_sampling"):
        kwargs.pop(key, None)
    return kwargs


def _load(path: str, **kwargs: Any) -> tuple[str, Any]:
    from sb3_repmt.evaluation import load_model

    try:
        return load_model(path, **kwargs)
    except FileNotFoundError as error:
        raise CLIError(str(error)) from None
    except ValueError as error:
        raise CLIError(str(error)) from None


def _task_sets(values: Sequence[str] | None) -> list[str]:
    names = list(values or ["source"])
    for name in names:
        try:
            validate_task_set(name)
        except ValueError as error:
            raise CLIError(f"--task-set: {error}") from None
    return names


def _non_negative_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        value = -1
    if value < 0:
        raise argparse.ArgumentTypeError(f"expected a non-negative integer, got {text!r}")
    return value


def cmd_finetune(args: argparse.Namespace) -> None:
    """Load, freeze the representation (RepMT-SAC, CTRL-SAC), train on new tasks, save."""
    from stable_baselines3.common.env_util import make_vec_env

    from sb3_repmt.common.finetune import fine_tune
    from sb3_repmt.zoo import model_settings

    model_path = Path(args.model)
    algo, model = _load(args.model, device=args.device)
    settings = model_settings(algo, ENV_ID, finetune=True)
    env_kwargs = _env_kwargs_for(model_path, args.env_kwargs)
    if args.tasks:
        env_kwargs["tasks"] = _parse_tasks(args.tasks)
        target = "tasks"
    else:
        task_set = args.task_set or settings["env_kwargs"].get("task_set", "ood")
        env_kwargs["task_set"] = _task_sets([task_set])[0]
        target = task_set
    steps = args.n_timesteps if args.n_timesteps > 0 else settings["n_timesteps"]
    learning_starts = args.learning_starts
    if learning_starts < 0:
        learning_starts = int(settings["model_kwargs"].get("learning_starts", 0))
    env = make_vec_env(ENV_ID, n_envs=settings["n_envs"], seed=args.seed, env_kwargs=env_kwargs)
    if args.tensorboard_log:
        model.tensorboard_log = args.tensorboard_log
    freeze = algo != "sac" and not args.no_freeze
    options = dict(settings["fine_tune_kwargs"])
    if args.critic_warmup:
        options["critic_warmup_updates"] = args.critic_warmup
    if args.actor_loss is not None:
        options["actor_loss"] = args.actor_loss
    if args.fit_heads is not None:
        options["fit_heads"] = args.fit_heads
    if algo == "sac" and (options.get("actor_loss") or options.get("fit_heads")):
        raise CLIError(
            "--actor-loss and --fit-heads apply to repmt_sac and ctrl_sac models, not sac"
        )
    print(
        f"fine-tuning {algo} from {model_path} on {target} for {steps} steps "
        f"({learning_starts} warm-up, representation {'frozen' if freeze else 'trained'})"
    )
    fine_tune(
        model,
        env,
        total_timesteps=steps,
        learning_starts=learning_starts,
        freeze=freeze,
        progress_bar=args.progress,
        **options,
    )
    output = (
        Path(args.output)
        if args.output
        else model_path.with_name(f"{model_path.stem}_finetuned_{target}.zip")
    )
    model.save(output)
    saved_kwargs = {k: v for k, v in env_kwargs.items() if k not in ("task_set", "tasks")}
    output.with_suffix(".env.json").write_text(json.dumps(saved_kwargs))
    print(f"saved fine-tuned model to {output}")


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
    from sb3_repmt.evaluation import evaluate

    task_sets = _task_sets(args.task_set)
    model_path = Path(args.model)
    algo, model = _load(args.model, device=args.device)
    env_kwargs = _env_kwargs_for(model_path, args.env_kwargs)
    metrics, episodes = evaluate(
        model,
        task_sets,
        episodes_per_task=args.episodes_per_task,
        seed=args.seed,
        env_kwargs=env_kwargs,
        return_episodes=True,
    )
    _print_metrics(f"{algo} model {model_path}", metrics)
    output = Path(args.json) if args.json else model_path.with_name(f"{model_path.stem}_eval.json")
    result = {"model": str(model_path), "algo": algo, "env_kwargs": env_kwargs, "metrics": metrics}
    output.write_text(json.dumps(result, indent=2))
    print(f"metrics written to {output}")
    if args.plot:
        from multitask_quad.plotting import plot_episodes

        for name, eps in episodes.items():
            path = Path(args.plot) / f"{model_path.stem}_{name}.png"
            plot_episodes(eps, path, title=f"{algo}: {name} suite")
            print(f"plot written to {path}")


def cmd_render(args: argparse.Namespace) -> None:
    """Save a GIF (or MP4) of one episode per suite task and the path-versus-reference plot."""
    import numpy as np

    from multitask_quad.env import MultiTaskQuadEnv
    from multitask_quad.plotting import plot_episodes
    from multitask_quad.rollout import run_episode
    from multitask_quad.trajectories import evaluation_suite

    try:
        import imageio.v2 as imageio
    except ImportError:
        raise CLIError("render needs imageio: pip install 'sb3-repmt[plots]'") from None
    task_set = _task_sets([args.task_set])[0]
    model_path = Path(args.model)
    algo, model = _load(args.model, device=args.device)
    env_kwargs = _env_kwargs_for(model_path, args.env_kwargs)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    env = MultiTaskQuadEnv(render_mode="rgb_array", **env_kwargs)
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
            return model.predict(observation, deterministic=deterministic)

    episodes = []
    for i, task in enumerate(tasks):
        recorder = Recorder()
        episodes.append(run_episode(env, recorder, task=task, seed=args.seed + i))
        frames = recorder.frames
        path = out / f"{model_path.stem}_{task_set}_{i}.{args.format}"
        fps = env.metadata["render_fps"] / args.frame_skip
        if args.format == "gif":
            imageio.mimsave(path, frames, duration=1.0 / fps, loop=0)
        else:
            imageio.mimsave(path, frames, fps=fps)
        print(f"video written to {path}")
    env.close()
    plot = out / f"{model_path.stem}_{task_set}_paths.png"
    plot_episodes(episodes, plot, title=f"{algo}: {task_set} suite")
    print(f"plot written to {plot}")


def cmd_reproduce(args: argparse.Namespace) -> None:
    """The paper's protocol: pretrain, evaluate, fine-tune on OOD, evaluate; resumable."""
    from sb3_repmt.reproduce import ProtocolConfig, run_protocol

    overrides = {
        k: v
        for k, v in {
            "methods": args.methods,
            "seeds": args.seeds,
            "pretrain_steps": args.pretrain_steps,
            "finetune_steps": args.finetune_steps,
            "eval_every": args.eval_every,
            "finetune_eval_every": args.finetune_eval_every,
            "episodes_per_task": args.episodes_per_task,
            "workers": args.workers,
            "conf_dir": args.conf_dir,
            "finetune_critic_warmup": args.finetune_critic_warmup,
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
    except ValueError as error:
        raise CLIError(str(error)) from None
    run_protocol(config)
    print(f"results in {args.out}/ (table.md, results.json, *.png)")


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of every command but ``train`` (which is rl-zoo3's)."""
    parser = argparse.ArgumentParser(
        prog="sb3-repmt", description=__doc__, formatter_class=argparse.RawTextHelpFormatter
    )
    sub = parser.add_subparsers(dest="command", required=True)
    sub.add_parser("train", help="rl-zoo3's trainer with repmt_sac and ctrl_sac (all its flags)")

    def model_command(name: str, help_text: str) -> argparse.ArgumentParser:
        p = sub.add_parser(name, help=help_text)
        p.add_argument("model", help="an SB3 model zip of repmt_sac, ctrl_sac or sac")
        p.add_argument("--seed", type=int, default=0)
        p.add_argument("--device", default="auto", help="torch device (auto, cpu, cuda)")
        p.add_argument(
            "--env-kwargs",
            nargs="*",
            metavar="KEY:VALUE",
            help="MultiTaskQuad keyword arguments (default: those saved beside the model)",
        )
        return p

    p = model_command("finetune", "fine-tune a model on a task set or on user tasks")
    p.add_argument("--task-set", help=f"one of {list(TASK_SETS)} (default: the yaml's, ood)")
    p.add_argument("--tasks", help="user tasks instead: 'c0,...,c6;c0,...,c6'")
    p.add_argument("-n", "--n-timesteps", type=int, default=-1, help="steps (default: yaml)")
    p.add_argument("--learning-starts", type=int, default=-1, help="warm-up steps (default: yaml)")
    p.add_argument("--no-freeze", action="store_true", help="also train phi and mu")
    p.add_argument(
        "--critic-warmup",
        type=_non_negative_int,
        default=0,
        metavar="N",
        help="first N updates train only the critic (default 0)",
    )
    p.add_argument(
        "--actor-loss",
        choices=["sac", "awac"],
        help="RepMT/CTRL-SAC actor loss while fine-tuning (default: the fine-tuning yaml's)",
    )
    p.add_argument(
        "--fit-heads",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="fit the critic heads in closed form after the warm-up (default: the yaml's)",
    )
    p.add_argument("--output", help="where to save (default: MODEL_finetuned_<set>.zip)")
    p.add_argument("--progress", action="store_true", help="show a progress bar")
    p.add_argument("-tb", "--tensorboard-log", default="", help="TensorBoard log folder")
    p.set_defaults(func=cmd_finetune)

    p = model_command("evaluate", "evaluate a model on the fixed task suites")
    p.add_argument("--task-set", action="append", help=f"{list(TASK_SETS)}, repeatable")
    p.add_argument("--episodes-per-task", type=int, default=1)
    p.add_argument("--json", help="where to write the metrics (default: MODEL_eval.json)")
    p.add_argument("--plot", metavar="DIR", help="also save path-versus-reference plots here")
    p.set_defaults(func=cmd_evaluate)

    p = model_command("render", "a GIF/MP4 of episodes and the path-versus-reference plot")
    p.add_argument("--task-set", default="source", help=f"one of {list(TASK_SETS)}")
    p.add_argument("--out", default="renders", help="output folder")
    p.add_argument("--max-tasks", type=int, default=3, help="suite tasks to render")
    p.add_argument("--frame-skip", type=int, default=2, help="keep every k-th frame")
    p.add_argument("--format", choices=["gif", "mp4"], default="gif")
    p.set_defaults(func=cmd_render)

    p = sub.add_parser("reproduce", help="the paper's protocol (Table 1, curves), resumable")
    p.add_argument("--out", required=True, help="results folder (rerun to resume)")
    p.add_argument("--methods", nargs="+", help="default: repmt_sac ctrl_sac sac")
    p.add_argument("--seeds", type=int, help="number of seeds (default 5)")
    p.add_argument("--pretrain-steps", type=int, help="default 250000, as the paper")
    p.add_argument("--finetune-steps", type=int, help="default 25000 (10%% of pretraining)")
    p.add_argument("--eval-every", type=int, help="steps between learning-curve evaluations")
    p.add_argument("--finetune-eval-every", type=int, help="the same while fine-tuning")
    p.add_argument("--episodes-per-task", type=int, help="final evaluations (default 2)")
    p.add_argument("--workers", type=int, help="parallel runs (default: one per core)")
    p.add_argument("--smoke", action="store_true", help="a budget of a couple of minutes")
    p.add_argument(
        "--conf-dir", help="folder of <method>[_finetune].yml files replacing the shipped ones"
    )
    p.add_argument(
        "--finetune-critic-warmup",
        type=_non_negative_int,
        metavar="N",
        help="first N fine-tuning updates train only the critic (default 0)",
    )
    p.set_defaults(func=cmd_reproduce)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``sb3-repmt``; returns the exit status."""
    argv = list(sys.argv[1:] if argv is None else argv)
    try:
        if argv and argv[0] == "train":
            from sb3_repmt.zoo import train

            try:
                train(argv[1:])
            except (ValueError, FileNotFoundError, ImportError) as error:
                raise CLIError(str(error)) from None
            return 0
        args = build_parser().parse_args(argv)
        args.func(args)
    except CLIError as error:
        print(f"sb3-repmt: error: {error}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
