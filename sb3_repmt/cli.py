"""The sb3-repmt command (also python -m sb3_repmt).

    sb3-repmt train --algo repmt_sac --env MultiTaskQuad-v0 -n 5000 -f logs --seed 1
    sb3-repmt finetune MODEL.zip --task-set ood -n 25000
    sb3-repmt evaluate MODEL.zip --task-set source --task-set id
    sb3-repmt render MODEL.zip --task-set ood --out renders
    sb3-repmt reproduce --out results --seeds 3 --pretrain-steps 150000

train and enjoy are rl-zoo3's scripts with this package's algorithms added (train with its yaml
files as the default -conf); every rl-zoo3 flag passes through (sb3-repmt train -h).

    sb3-repmt enjoy --algo repmt_sac --env MultiTaskQuad-v0 -f logs --exp-id 1 -n 1000
    sb3-repmt push-to-hub MODEL.zip --repo-id ME/repmt_sac-MultiTaskQuad-v0

Model files are SB3 zips, which hold pickled Python objects: loading one runs code from it.
Only load model files you trust.
"""

from __future__ import annotations

import argparse
import inspect
import json
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from multitask_quad import ENV_ID
from multitask_quad.trajectories import TASK_SETS, validate_task, validate_task_set
from sb3_repmt import __version__, algorithms
from sb3_repmt.common.recipes import RECIPES

PICKLE_WARNING = (
    "MODEL is an SB3 zip, which holds pickled Python objects: loading it runs code from the "
    "file. Only load model files you trust."
)


# Commands that are rl-zoo3's own scripts with this package's algorithms (all their flags).
ZOO_COMMANDS = {"train": "train", "enjoy": "enjoy"}


class CLIError(Exception):
    """A user error: printed as one line, exit status 2."""


def _parse_tasks(text: str) -> list[list[float]]:
    """'c0,...,c6;c0,...,c6' -> list of coefficient vectors."""
    try:
        tasks = [[float(v) for v in chunk.split(",")] for chunk in text.split(";") if chunk.strip()]
        if not tasks:
            raise ValueError("no task given")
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


def _zoo_config_dir(model_path: Path) -> Path:
    """rl-zoo3's folder of a model's saved settings (config.yml, vecnormalize.pkl)."""
    return model_path.parent / ENV_ID


def _saved_env_kwargs(model_path: Path) -> dict[str, Any]:
    """The env kwargs stored beside a model: our ``<model>.env.json`` or rl-zoo's config.yml."""
    ours = model_path.with_suffix(".env.json")
    if ours.is_file():
        try:
            saved = json.loads(ours.read_text())
        except ValueError as error:
            raise CLIError(f"{ours} is not valid JSON ({error}); delete or fix it") from None
        if not isinstance(saved, dict):
            raise CLIError(f"{ours} must hold a JSON object of env kwargs")
        return saved
    zoo_config = _zoo_config_dir(model_path) / "config.yml"
    if zoo_config.is_file():
        from sb3_repmt.zoo import read_zoo_config

        try:
            config = read_zoo_config(zoo_config)
        except ValueError as error:
            raise CLIError(str(error)) from None
        env_kwargs = config.get("env_kwargs") or {}
        return dict(env_kwargs) if isinstance(env_kwargs, dict) else {}
    return {}


def _env_kwargs_for(model_path: Path, cli_items: Sequence[str] | None) -> dict[str, Any]:
    kwargs = _saved_env_kwargs(model_path)
    kwargs.update(_parse_env_kwargs(cli_items))
    for key in ("task_set", "tasks", "task_sampling"):
        kwargs.pop(key, None)
    return kwargs


def _make_env(env_kwargs: dict[str, Any], **extra: Any) -> Any:
    """A MultiTaskQuad env, with a one-line error for unknown or invalid ``--env-kwargs``."""
    from multitask_quad.config import QuadConfig
    from multitask_quad.env import MultiTaskQuadEnv

    accepted = [p for p in inspect.signature(MultiTaskQuadEnv.__init__).parameters][1:-1]
    accepted += list(QuadConfig.__dataclass_fields__)
    unknown = sorted(set(env_kwargs) - set(accepted))
    if unknown:
        raise CLIError(f"--env-kwargs: unknown field(s) {unknown}; accepted: {sorted(accepted)}")
    try:
        return MultiTaskQuadEnv(**env_kwargs, **extra)
    except (TypeError, ValueError) as error:
        raise CLIError(f"--env-kwargs {env_kwargs}: {error}") from None


def _check_spaces(
    algo: str, model: Any, env: Any, model_path: Path, env_kwargs: dict[str, Any]
) -> None:
    """Refuse a model whose observation or action space is not the env's (flattened for the
    algorithms that learn on flat observations)."""
    wrapper = algorithms.get(algo).env_wrapper()
    spaces = {"observation_space": env.observation_space, "action_space": env.action_space}
    if wrapper is not None:
        spaces["observation_space"] = wrapper(env).observation_space
    for name, expected in spaces.items():
        if getattr(model, name) != expected:
            raise CLIError(
                f"{model_path} expects the {name.replace('_', ' ')} {getattr(model, name)}, but "
                f"{ENV_ID} with env kwargs {env_kwargs} gives {expected}; pass the env kwargs "
                "the model was trained with (--env-kwargs KEY:VALUE)"
            )


def _load(path: str, **kwargs: Any) -> tuple[str, Any]:
    try:
        return algorithms.load_model(path, **kwargs)
    except (FileNotFoundError, ValueError) as error:
        raise CLIError(str(error)) from None
    except Exception as error:
        raise CLIError(
            f"{path!r} could not be loaded ({type(error).__name__}: {error}); is it a model "
            "saved by this package's version of SB3?"
        ) from None


def _model_and_env(args: argparse.Namespace) -> tuple[str, Any, dict[str, Any]]:
    """Load ``args.model``; check it against the env its saved and given env kwargs make."""
    model_path = Path(args.model)
    env_kwargs = _env_kwargs_for(model_path, args.env_kwargs)
    probe = _make_env(env_kwargs)
    try:
        algo, model = _load(args.model, device=args.device)
        _check_spaces(algo, model, probe, model_path, env_kwargs)
    finally:
        probe.close()
    return algo, model, env_kwargs


def vecnormalize_path(model_path: Path) -> Path | None:
    """The VecNormalize statistics saved beside a model, if any: ``<model>.vecnormalize.pkl``
    (this package's fine-tuning) or rl-zoo3's ``<env id>/vecnormalize.pkl``."""
    for path in (
        model_path.with_suffix(".vecnormalize.pkl"),
        _zoo_config_dir(model_path) / "vecnormalize.pkl",
    ):
        if path.is_file():
            return path
    return None


def _load_vecnormalize(
    path: Path, env_kwargs: dict[str, Any], training: bool, venv: Any = None
) -> Any:
    from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

    if venv is None:
        venv = DummyVecEnv([lambda: _make_env(env_kwargs)])
    try:
        normalizer = VecNormalize.load(str(path), venv)
    except Exception as error:
        raise CLIError(f"{path} could not be loaded as VecNormalize statistics ({error})") from None
    normalizer.training = training
    if not training:
        normalizer.norm_reward = False
    return normalizer


class NormalizedPolicy:
    """A model whose ``predict`` first normalizes observations with saved VecNormalize
    statistics, as the model saw them in training (what rl-zoo3's enjoy does)."""

    def __init__(self, model: Any, normalizer: Any) -> None:
        self.model = model
        self.normalizer = normalizer
        self.observation_space = getattr(model, "observation_space", None)
        self.policy = getattr(model, "policy", None)

    def predict(self, observation: Any, deterministic: bool = True) -> Any:
        """SB3's ``predict`` on the normalized observation."""
        return self.model.predict(
            self.normalizer.normalize_obs(observation), deterministic=deterministic
        )


def _policy_for_rollouts(model: Any, model_path: Path, env_kwargs: dict[str, Any]) -> Any:
    from sb3_repmt.harness.evaluation import as_dict_observation_policy

    path = vecnormalize_path(model_path)
    if path is not None:
        print(f"normalizing observations with {path}")
        model = NormalizedPolicy(model, _load_vecnormalize(path, env_kwargs, training=False))
    return as_dict_observation_policy(model)  # flattens for models trained on flat observations


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        value = 0
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}")
    return value


def _non_negative_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        value = -1
    if value < 0:
        raise argparse.ArgumentTypeError(f"expected a non-negative integer, got {text!r}")
    return value


def _task_sets(values: Sequence[str] | None) -> list[str]:
    names = list(values or ["source"])
    for name in names:
        try:
            validate_task_set(name)
        except ValueError as error:
            raise CLIError(f"--task-set: {error}") from None
    return names


def _output_file(path: str, option: str) -> Path:
    """A file to write: its folder is created; an existing folder is refused."""
    output = Path(path)
    if output.is_dir():
        raise CLIError(f"{option} {path!r} is a folder; give a file name")
    output.parent.mkdir(parents=True, exist_ok=True)
    return output


def _output_folder(path: str, option: str) -> Path:
    """A folder to write into (created); an existing file is refused."""
    out = Path(path)
    if out.exists() and not out.is_dir():
        raise CLIError(f"{option} {path!r} is a file, not a folder")
    out.mkdir(parents=True, exist_ok=True)
    return out


def _finetune_target(
    args: argparse.Namespace, settings: dict[str, Any], env_kwargs: dict[str, Any]
) -> str:
    """Put the fine-tuning tasks (``--tasks``, else ``--task-set``, else the yaml's) into
    ``env_kwargs``; return their name for the output file."""
    if args.tasks:
        env_kwargs["tasks"] = _parse_tasks(args.tasks)
        return "tasks"
    task_set = args.task_set or settings["env_kwargs"].get("task_set", "ood")
    env_kwargs["task_set"] = _task_sets([task_set])[0]
    return str(task_set)


def _finetune_output(args: argparse.Namespace, model_path: Path, target: str) -> Path:
    """Where the fine-tuned model goes (``--output``, a file or a folder; else beside MODEL)."""
    default_name = f"{model_path.stem}_finetuned_{target}.zip"
    if args.output:
        output = Path(args.output)
        if output.is_dir():  # a folder: save into it under the default name
            output = output / default_name
    else:
        output = model_path.with_name(default_name)
    if output.suffix != ".zip":  # what SB3's save does; say the real name
        output = output.with_name(output.name + ".zip")
    output.parent.mkdir(parents=True, exist_ok=True)
    return output


def cmd_finetune(args: argparse.Namespace) -> None:
    """Load, train on new tasks with a fine-tuning recipe, save."""

    from sb3_repmt.common.finetune import fine_tune, model_recipe
    from sb3_repmt.zoo import model_settings

    model_path = Path(args.model)
    algo, model, env_kwargs = _model_and_env(args)
    settings = model_settings(algo, ENV_ID, finetune=True)
    target = _finetune_target(args, settings, env_kwargs)
    steps = args.n_timesteps if args.n_timesteps is not None else settings["n_timesteps"]
    learning_starts = args.learning_starts
    if learning_starts is None:
        learning_starts = int(settings["model_kwargs"].get("learning_starts", 0))
    if steps <= learning_starts:
        raise CLIError(
            f"-n {steps} is not more than the {learning_starts} warm-up steps, so fine-tuning "
            "would make no update; give a larger -n or a smaller --learning-starts"
        )
    try:
        recipe = model_recipe(model, args.recipe or settings["recipe"])
    except ValueError as error:
        raise CLIError(str(error)) from None
    output = _finetune_output(args, model_path, target)
    env = algorithms.get(algo).make_env(ENV_ID, settings["n_envs"], args.seed, env_kwargs)
    normalizer_file = vecnormalize_path(model_path)
    if normalizer_file is not None:
        print(f"normalizing observations with {normalizer_file} (statistics keep updating)")
        env = _load_vecnormalize(normalizer_file, env_kwargs, training=True, venv=env)
    if args.tensorboard_log:
        model.tensorboard_log = args.tensorboard_log
    print(
        f"fine-tuning {algo} from {model_path} on {target} for {steps} steps "
        f"({learning_starts} warm-up, recipe {recipe.name}: {recipe.summary})"
    )
    fine_tune(model, env, steps, recipe.name, learning_starts, progress_bar=args.progress)
    model.save(output)
    saved_kwargs = {k: v for k, v in env_kwargs.items() if k not in ("task_set", "tasks")}
    output.with_suffix(".env.json").write_text(json.dumps(saved_kwargs))
    if normalizer_file is not None:
        env.save(str(output.with_suffix(".vecnormalize.pkl")))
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
    from sb3_repmt.harness.evaluation import evaluate_quad_suites
    from sb3_repmt.harness.protocol import json_safe

    task_sets = _task_sets(args.task_set)
    model_path = Path(args.model)
    output = _output_file(
        args.json or str(model_path.with_name(f"{model_path.stem}_eval.json")), "--json"
    )
    algo, model, env_kwargs = _model_and_env(args)
    metrics, episodes = evaluate_quad_suites(
        _policy_for_rollouts(model, model_path, env_kwargs),
        task_sets,
        episodes_per_task=args.episodes_per_task,
        seed=args.seed,
        env_kwargs=env_kwargs,
        return_episodes=True,
    )
    _print_metrics(f"{algo} model {model_path}", metrics)
    result = {"model": str(model_path), "algo": algo, "env_kwargs": env_kwargs, "metrics": metrics}
    output.write_text(json.dumps(json_safe(result), indent=2, allow_nan=False))
    print(f"metrics written to {output}")
    if args.plot:
        from multitask_quad.plotting import plot_episodes

        folder = _output_folder(args.plot, "--plot")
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
    task_set = _task_sets([args.task_set])[0]
    model_path = Path(args.model)
    out = _output_folder(args.out, "--out")
    algo, model, env_kwargs = _model_and_env(args)
    policy = _policy_for_rollouts(model, model_path, env_kwargs)
    env = _make_env(env_kwargs, render_mode="rgb_array")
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
    task_set = _task_sets([args.task_set])[0]
    model_path = Path(args.model)
    algo, model, env_kwargs = _model_and_env(args)
    env = algorithms.get(algo).make_env(
        ENV_ID, 1, args.seed, {**env_kwargs, "task_set": task_set, "render_mode": "rgb_array"}
    )
    normalizer_file = vecnormalize_path(model_path)
    if normalizer_file is not None:
        env = _load_vecnormalize(normalizer_file, env_kwargs, training=False, venv=env)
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


def _parse_seeds(values: Sequence[str] | None) -> int | list[int] | None:
    """``--seeds 5`` (a number of seeds) or ``--seeds 0 3 7`` / ``--seeds 3,4`` (a list)."""
    if not values:
        return None
    items = [item for value in values for item in value.split(",") if item != ""]
    try:
        seeds = [int(item) for item in items]
    except ValueError:
        raise CLIError(f"--seeds {' '.join(values)!r}: expected integers") from None
    if len(values) == 1 and "," not in values[0]:
        return seeds[0]
    return seeds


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
            "seeds": _parse_seeds(args.seeds),
            "pretrain_steps": args.pretrain_steps,
            "finetune_steps": args.finetune_steps,
            "eval_every": args.eval_every,
            "finetune_eval_every": args.finetune_eval_every,
            "episodes_per_task": args.episodes_per_task,
            "workers": args.workers,
            "conf_dir": args.conf_dir,
            "checkpoint_every": args.checkpoint_every,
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
        run_protocol(config, backend=args.backend, address=args.address)
    except (ValueError, ProtocolBusy, ImportError) as error:
        raise CLIError(str(error)) from None
    except ProtocolInterrupted as interrupt:
        print(f"sb3-repmt: {interrupt}", file=sys.stderr)
        return 128 + interrupt.signal_number
    except RuntimeError as error:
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
    _output_folder(out, "--out")
    try:
        results = merge_reports(args.folders, out)
    except ValueError as error:
        raise CLIError(str(error)) from None
    methods = sorted({r["method"] for r in results["runs"]})
    print(f"{len(results['runs'])} runs of {methods} in {out}/ (table.md, results.json, *.png)")


# An argument: its flags and add_argument's keyword arguments.
Argument = tuple[tuple[str, ...], dict[str, Any]]

# Arguments of the commands that read a MODEL file.
_MODEL_ARGUMENTS: list[Argument] = [
    (("--seed",), dict(type=int, default=0, help="seed of the envs (and of the episodes)")),
    (("--device",), dict(default="auto", help="torch device (auto, cpu, cuda)")),
    (
        ("--env-kwargs",),
        dict(
            nargs="*",
            metavar="KEY:VALUE",
            help="MultiTaskQuad keyword arguments (default: those saved beside the model)",
        ),
    ),
]


def _recipe_help() -> str:
    listed = "; ".join(f"{name}: {recipe.summary}" for name, recipe in RECIPES.items())
    return f"fine-tuning recipe (default: the fine-tuning yaml's). {listed}"


def _model_commands() -> list[tuple[str, str, list[Argument], str]]:
    """(name, description, arguments, handler) of each command that reads a MODEL file."""
    sets = list(TASK_SETS)
    return [
        (
            "finetune",
            "Fine-tune a model on a task set or on user tasks",
            [
                (("--task-set",), dict(help=f"one of {sets} (default: the yaml's, ood)")),
                (("--tasks",), dict(help="user tasks instead: 'c0,...,c6;c0,...,c6'")),
                (
                    ("-n", "--n-timesteps"),
                    dict(type=_positive_int, help="env steps, warm-up included (default: yaml)"),
                ),
                (
                    ("--learning-starts",),
                    dict(type=_non_negative_int, help="warm-up steps (default: yaml)"),
                ),
                (("--recipe",), dict(choices=list(RECIPES), help=_recipe_help())),
                (("--output",), dict(help="file or folder (default: MODEL_finetuned_<set>.zip)")),
                (("--progress",), dict(action="store_true", help="show a progress bar")),
                (("-tb", "--tensorboard-log"), dict(default="", help="TensorBoard log folder")),
            ],
            "cmd_finetune",
        ),
        (
            "evaluate",
            "Evaluate a model on the fixed task suites",
            [
                (("--task-set",), dict(action="append", help=f"{sets}, repeatable")),
                (
                    ("--episodes-per-task",),
                    dict(type=_positive_int, default=1, help="episodes per suite task"),
                ),
                (("--json",), dict(help="where to write the metrics (default: MODEL_eval.json)")),
                (("--plot",), dict(metavar="DIR", help="also save path-versus-reference plots")),
            ],
            "cmd_evaluate",
        ),
        (
            "render",
            "Save a GIF/MP4 of episodes and the path-versus-reference plot",
            [
                (("--task-set",), dict(default="source", help=f"one of {sets}")),
                (("--out",), dict(default="renders", help="output folder")),
                (("--max-tasks",), dict(type=_positive_int, default=3, help="suite tasks")),
                (
                    ("--frame-skip",),
                    dict(type=_positive_int, default=2, help="keep every k-th frame (k >= 1)"),
                ),
                (("--format",), dict(choices=["gif", "mp4"], default="gif", help="video format")),
            ],
            "cmd_render",
        ),
        (
            "push-to-hub",
            "Upload a model to the Hugging Face Hub with its evaluation, model card and replay "
            "video (log in first: huggingface-cli login)",
            [
                (("--repo-id",), dict(required=True, help="ORGANIZATION/NAME of the repository")),
                (("--task-set",), dict(default="source", help=f"one of {sets}")),
                (
                    ("--n-eval-episodes",),
                    dict(type=_positive_int, default=10, help="episodes of the evaluation"),
                ),
                (("--video-length",), dict(type=_positive_int, default=500, help="env steps")),
                (
                    ("--commit-message",),
                    dict(default="Upload a sb3-repmt model", help="the Hub commit message"),
                ),
                (("--logs",), dict(metavar="DIR", help="a TensorBoard log folder to upload too")),
            ],
            "cmd_push_to_hub",
        ),
    ]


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
                help="a number of seeds (0..N-1, default 5), or a list: --seeds 0 3 7 or "
                "--seeds 3,",
            ),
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
        (
            ("--conf-dir",),
            dict(help="folder of <method>[_finetune].yml files replacing the shipped ones"),
        ),
        (
            ("--checkpoint-every",),
            dict(
                type=_non_negative_int,
                metavar="STEPS",
                help="pretraining steps between two checkpoints, from which an interrupted run "
                "resumes bit for bit (default 25000; 0: none)",
            ),
        ),
    ]


def _add_arguments(parser: argparse.ArgumentParser, arguments: Sequence[Argument]) -> None:
    for flags, options in arguments:
        parser.add_argument(*flags, **options)


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of every command but ``train`` and ``enjoy`` (which are rl-zoo3's),
    built from the command tables above."""
    parser = argparse.ArgumentParser(
        prog="sb3-repmt", description=__doc__, formatter_class=argparse.RawTextHelpFormatter
    )
    parser.add_argument("--version", action="version", version=f"sb3-repmt {__version__}")
    sub = parser.add_subparsers(dest="command", required=True)
    sub.add_parser("train", help="rl-zoo3's trainer with this package's algorithms (all its flags)")
    sub.add_parser("enjoy", help="rl-zoo3's enjoy script with this package's algorithms")
    handlers = globals()
    for name, text, arguments, handler in _model_commands():
        short = text.split(" (")[0]
        p = sub.add_parser(
            name, help=short[0].lower() + short[1:], description=f"{text}. {PICKLE_WARNING}"
        )
        p.add_argument("model", help=f"an SB3 model zip of {', '.join(algorithms.names())}")
        _add_arguments(p, [*_MODEL_ARGUMENTS, *arguments])
        p.set_defaults(func=handlers[handler])
    p = sub.add_parser(
        "reproduce",
        help="the paper's protocol (Table 1, curves), resumable",
        description=_REPRODUCE_DESCRIPTION,
    )
    _add_arguments(p, _reproduce_arguments())
    p.set_defaults(func=cmd_reproduce)
    p = sub.add_parser(
        "report",
        help="one table and set of figures from protocol folders (merges machines' runs)",
        description=_REPORT_DESCRIPTION,
    )
    p.add_argument(
        "folders", nargs="+", metavar="DIR", help="protocol (--out) folders or report folders"
    )
    p.add_argument("--out", help="where the merged report goes (default: the one DIR)")
    p.set_defaults(func=cmd_report)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``sb3-repmt``; returns the exit status."""
    argv = list(sys.argv[1:] if argv is None else argv)
    try:
        if argv and argv[0] in ZOO_COMMANDS:
            from sb3_repmt import zoo

            try:
                getattr(zoo, ZOO_COMMANDS[argv[0]])(argv[1:])
            except (ValueError, FileNotFoundError, ImportError) as error:
                raise CLIError(str(error)) from None
            return 0
        args = build_parser().parse_args(argv)
        status = args.func(args)
    except CLIError as error:
        print(f"sb3-repmt: error: {' '.join(str(error).split())}", file=sys.stderr)
        return 2
    return int(status or 0)


if __name__ == "__main__":
    sys.exit(main())
