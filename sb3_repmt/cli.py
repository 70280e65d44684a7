"""The plugin's commands, ``train``, ``finetune`` and ``enjoy``, and what every command of the
``sb3-repmt`` program shares: one-line user errors (:class:`CLIError`), argument types, loading a
model and checking it against the env, the parser built from tables of :class:`Command`, and
the runner (:func:`run_commands`).

    sb3-repmt train --algo repmt_sac --env MultiTaskQuad-v0 -n 5000 -f logs --seed 1
    sb3-repmt finetune MODEL.zip --task-set ood -n 25000
    sb3-repmt enjoy --algo repmt_sac --env MultiTaskQuad-v0 -f logs --exp-id 1 -n 1000 --trust-model

train and enjoy are rl-zoo3's scripts with this package's algorithms added (train with its yaml
files as the default -conf); every rl-zoo3 flag passes through (sb3-repmt train -h).

The program itself, these commands and the experiment harness's (``evaluate``, ``render``,
``push-to-hub``, ``reproduce``, ``report``), is :mod:`sb3_repmt.harness.cli`. 1.0's
``sb3_repmt.cli.main``, ``build_parser`` and ``cmd_evaluate``, ``cmd_render``,
``cmd_push_to_hub``, ``cmd_reproduce``, ``cmd_report`` are its names now; the old paths still
work for the 1.x series, with a ``DeprecationWarning``.

Model files are SB3 zips, which hold pickled Python objects: loading one runs code from it.
Only load model files you trust.
"""

from __future__ import annotations

import argparse
import inspect
import json
import sys
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from multitask_quad import ENV_ID
from multitask_quad.trajectories import TASK_SETS, validate_task, validate_task_set
from sb3_repmt import __version__, algorithms
from sb3_repmt._moved import moved_names
from sb3_repmt.common.recipes import RECIPES

PICKLE_WARNING = (
    "MODEL is an SB3 zip, which holds pickled Python objects: loading it runs code from the "
    "file. Only load model files you trust."
)


# Commands that are rl-zoo3's own scripts with this package's algorithms (all their flags).
ZOO_COMMANDS = {"train": "train", "enjoy": "enjoy"}


class CLIError(Exception):
    """A user error: printed as one line, exit status 2."""


# An argument: its flags and add_argument's keyword arguments.
Argument = tuple[tuple[str, ...], dict[str, Any]]

# --progress / --no-progress, for the commands that run for long: neither gives progress_default().
PROGRESS_ARGUMENT: Argument = (
    ("--progress",),
    dict(
        action=argparse.BooleanOptionalAction,
        default=None,
        help="show progress bars or not (default: when stdout and stderr are a terminal)",
    ),
)


def _is_terminal(stream: Any) -> bool:
    try:
        return bool(stream.isatty())
    except (AttributeError, ValueError):  # no isatty, or a closed stream
        return False


def _bars_installed() -> bool:
    """Whether tqdm and rich, which SB3's progress bar needs, can be imported."""
    import importlib.util

    return all(importlib.util.find_spec(name) is not None for name in ("tqdm", "rich"))


def progress_default(streams: Sequence[Any] | None = None) -> bool:
    """Whether long work shows progress bars when neither ``--progress`` nor ``--no-progress``
    is given: when ``streams`` (default: stdout and stderr) are all a terminal, and tqdm and
    rich are installed; not when the output goes to a log file or a CI job."""
    streams = (sys.stdout, sys.stderr) if streams is None else streams
    return all(_is_terminal(s) for s in streams) and _bars_installed()


def show_progress(choice: bool | None) -> bool:
    """``--progress`` (True), ``--no-progress`` (False) or neither (None:
    :func:`progress_default`).

    :raises CLIError: for ``--progress`` without tqdm and rich.
    """
    if choice is None:
        return progress_default()
    if choice and not _bars_installed():
        raise CLIError("--progress needs tqdm and rich: pip install tqdm rich")
    return choice


def train_progress_argv(argv: Sequence[str]) -> list[str]:
    """rl-zoo3 ``train`` arguments with the progress default applied: ``--no-progress`` (which
    rl-zoo3 lacks) is taken out, and ``--progress`` added when neither was given and
    :func:`progress_default` says so."""
    args = list(argv)
    if "--no-progress" in args:
        return [a for a in args if a != "--no-progress"]
    if not {"-P", "--progress"} & set(args) and progress_default():
        args.append("--progress")
    return args


# 1.0 names of this module that are the program's (the harness's CLI) now.
__getattr__ = moved_names(
    __name__,
    {
        name: f"sb3_repmt.harness.cli:{name}"
        for name in (
            "main",
            "build_parser",
            "cmd_evaluate",
            "cmd_render",
            "cmd_push_to_hub",
            "cmd_reproduce",
            "cmd_report",
        )
    },
)


@dataclass(frozen=True)
class Command:
    """One subcommand of the program: its parser (``help`` in the list of commands,
    ``description`` atop its own help, its ``arguments``) and the ``handler`` that runs it
    (returns the exit status, None for 0).

    :param reads_model: it takes a ``MODEL`` zip first, and :data:`MODEL_ARGUMENTS`.
    :param zoo: it is rl-zoo3's own script (:data:`ZOO_COMMANDS`): its arguments go to rl-zoo3
        unparsed, and it has no handler here.
    """

    name: str
    help: str
    description: str = ""
    arguments: Sequence[Argument] = field(default_factory=tuple)
    handler: Callable[[argparse.Namespace], int | None] | None = None
    reads_model: bool = False
    zoo: bool = False


def model_command(
    name: str,
    text: str,
    arguments: Sequence[Argument],
    handler: Callable[[argparse.Namespace], int | None],
) -> Command:
    """A command that reads a ``MODEL`` file: ``text`` is its description (and, up to a
    parenthesis, its help); the pickle warning is added to the description."""
    short = text.split(" (")[0]
    return Command(
        name,
        help=short[0].lower() + short[1:],
        description=f"{text}. {PICKLE_WARNING}",
        arguments=arguments,
        handler=handler,
        reads_model=True,
    )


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


def make_env(env_kwargs: dict[str, Any], **extra: Any) -> Any:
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


def model_and_env(args: argparse.Namespace) -> tuple[str, Any, dict[str, Any]]:
    """Load ``args.model``; check it against the env its saved and given env kwargs make."""
    model_path = Path(args.model)
    env_kwargs = _env_kwargs_for(model_path, args.env_kwargs)
    probe = make_env(env_kwargs)
    try:
        algo, model = _load(args.model, device=args.device, trusted=args.trust_model)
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


def load_vecnormalize(
    path: Path, env_kwargs: dict[str, Any], training: bool, venv: Any = None, trusted: bool = False
) -> Any:
    """SB3's ``VecNormalize`` statistics from ``path`` around ``venv`` (default: one MultiTaskQuad
    env of ``env_kwargs``); ``training`` says whether they keep updating (and, when not, rewards
    are left unnormalized).

    The statistics file is a pickle, and unpickling it runs code from it: it is refused in one
    line unless ``trusted`` (``--trust-model``)."""
    from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

    if not trusted:
        raise CLIError(
            f"{path} (VecNormalize statistics found beside the model) is a pickle, and loading "
            "it runs code from the file; pass --trust-model if you trust it, or move it away"
        )

    if venv is None:
        venv = DummyVecEnv([lambda: make_env(env_kwargs)])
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


def positive_int(text: str) -> int:
    """An argparse ``type``: an integer of at least 1."""
    try:
        value = int(text)
    except ValueError:
        value = 0
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}")
    return value


def non_negative_int(text: str) -> int:
    """An argparse ``type``: an integer of at least 0."""
    try:
        value = int(text)
    except ValueError:
        value = -1
    if value < 0:
        raise argparse.ArgumentTypeError(f"expected a non-negative integer, got {text!r}")
    return value


def checked_task_sets(values: Sequence[str] | None) -> list[str]:
    """The ``--task-set`` values (default ``["source"]``), each a known task set, else a
    :class:`CLIError`."""
    names = list(values or ["source"])
    for name in names:
        try:
            validate_task_set(name)
        except ValueError as error:
            raise CLIError(f"--task-set: {error}") from None
    return names


def output_file(path: str, option: str) -> Path:
    """A file to write: its folder is created; an existing folder is refused."""
    output = Path(path)
    if output.is_dir():
        raise CLIError(f"{option} {path!r} is a folder; give a file name")
    output.parent.mkdir(parents=True, exist_ok=True)
    return output


def output_folder(path: str, option: str) -> Path:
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
    env_kwargs["task_set"] = checked_task_sets([task_set])[0]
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
    algo, model, env_kwargs = model_and_env(args)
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
        env = load_vecnormalize(
            normalizer_file, env_kwargs, training=True, venv=env, trusted=args.trust_model
        )
    if args.tensorboard_log:
        model.tensorboard_log = args.tensorboard_log
    print(
        f"fine-tuning {algo} from {model_path} on {target} for {steps} steps "
        f"({learning_starts} warm-up, recipe {recipe.name}: {recipe.summary})"
    )
    progress = show_progress(args.progress)
    fine_tune(model, env, steps, recipe.name, learning_starts, progress_bar=progress)
    model.save(output)
    saved_kwargs = {k: v for k, v in env_kwargs.items() if k not in ("task_set", "tasks")}
    output.with_suffix(".env.json").write_text(json.dumps(saved_kwargs))
    if normalizer_file is not None:
        env.save(str(output.with_suffix(".vecnormalize.pkl")))
    print(f"saved fine-tuned model to {output}")


# Arguments of the commands that read a MODEL file.
MODEL_ARGUMENTS: list[Argument] = [
    (("--seed",), dict(type=int, default=0, help="seed of the envs (and of the episodes)")),
    (("--device",), dict(default="auto", help="torch device (auto, cpu, cuda)")),
    (
        ("--trust-model",),
        dict(
            action="store_true",
            help="load the model and the VecNormalize statistics beside it with SB3's "
            "unpickling, which runs code from the files: only for files you trust (default: "
            "the model is loaded without unpickling anything, the statistics are refused)",
        ),
    ),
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


def plugin_commands() -> list[Command]:
    """The plugin's commands, in the program's order: ``train``, ``enjoy`` (rl-zoo3's) and
    ``finetune``."""
    sets = list(TASK_SETS)
    return [
        Command(
            "train",
            help="rl-zoo3's trainer with this package's algorithms (all its flags; a progress "
            "bar in a terminal, --no-progress for none)",
            zoo=True,
        ),
        Command("enjoy", help="rl-zoo3's enjoy script with this package's algorithms", zoo=True),
        model_command(
            "finetune",
            "Fine-tune a model on a task set or on user tasks",
            [
                (("--task-set",), dict(help=f"one of {sets} (default: the yaml's, ood)")),
                (("--tasks",), dict(help="user tasks instead: 'c0,...,c6;c0,...,c6'")),
                (
                    ("-n", "--n-timesteps"),
                    dict(type=positive_int, help="env steps, warm-up included (default: yaml)"),
                ),
                (
                    ("--learning-starts",),
                    dict(type=non_negative_int, help="warm-up steps (default: yaml)"),
                ),
                (("--recipe",), dict(choices=list(RECIPES), help=_recipe_help())),
                (("--output",), dict(help="file or folder (default: MODEL_finetuned_<set>.zip)")),
                PROGRESS_ARGUMENT,
                (("-tb", "--tensorboard-log"), dict(default="", help="TensorBoard log folder")),
            ],
            cmd_finetune,
        ),
    ]


def add_arguments(parser: argparse.ArgumentParser, arguments: Sequence[Argument]) -> None:
    """Add each (flags, keyword arguments) of ``arguments`` to ``parser``."""
    for flags, options in arguments:
        parser.add_argument(*flags, **options)


def command_parser(
    commands: Sequence[Command], description: str | None = None
) -> argparse.ArgumentParser:
    """The argument parser of ``commands`` (``sb3-repmt --version`` included), one subparser each
    in their order; a zoo command's subparser takes no arguments (rl-zoo3 parses them)."""
    parser = argparse.ArgumentParser(
        prog="sb3-repmt", description=description, formatter_class=argparse.RawTextHelpFormatter
    )
    parser.add_argument("--version", action="version", version=f"sb3-repmt {__version__}")
    sub = parser.add_subparsers(dest="command", required=True)
    for command in commands:
        p = sub.add_parser(command.name, help=command.help, description=command.description or None)
        if command.reads_model:
            p.add_argument("model", help=f"an SB3 model zip of {', '.join(algorithms.names())}")
            add_arguments(p, MODEL_ARGUMENTS)
        add_arguments(p, command.arguments)
        if command.handler is not None:
            p.set_defaults(func=command.handler)
    return parser


def run_commands(
    argv: Sequence[str] | None,
    parser: Callable[[], argparse.ArgumentParser],
    commands: Sequence[Command],
) -> int:
    """Run the command ``argv`` names (default: ``sys.argv[1:]``); returns the exit status. A
    zoo command's arguments go to rl-zoo3 as they are (``train``'s with the progress default,
    :func:`train_progress_argv`); any other is parsed by ``parser()`` and runs its handler. A
    :class:`CLIError` is printed as one line, exit status 2."""
    argv = list(sys.argv[1:] if argv is None else argv)
    zoo_names = {c.name for c in commands if c.zoo}
    try:
        if argv and argv[0] in zoo_names:
            from sb3_repmt import zoo

            rest = train_progress_argv(argv[1:]) if argv[0] == "train" else argv[1:]
            try:
                getattr(zoo, ZOO_COMMANDS[argv[0]])(rest)
            except (ValueError, FileNotFoundError, ImportError) as error:
                raise CLIError(str(error)) from None
            return 0
        args = parser().parse_args(argv)
        status = args.func(args)
    except CLIError as error:
        print(f"sb3-repmt: error: {' '.join(str(error).split())}", file=sys.stderr)
        return 2
    return int(status or 0)
