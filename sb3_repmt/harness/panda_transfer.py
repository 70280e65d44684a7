"""The second benchmark: transfer to new goals of a robot arm (panda-gym ``PandaReachDense-v3``).

    python benchmarks/panda_transfer.py --out DIR [--methods repmt_sac sac] [--seeds 0 1 2 3 4] \
        [--pretrain-steps 30000] [--finetune-steps 5000] [--workers 2]
    python benchmarks/panda_transfer.py --out DIR --report-only

Pre-registration: everything below was fixed before any run of this benchmark.

Environment. panda-gym's ``PandaReachDense-v3``: end-effector control (3-D action), 50-step
episodes, reward minus the distance of the end effector to the goal (an episode also ends at
success). A task is the goal position (the desired goal): the tasks share the dynamics and
differ in the reward. The env is wrapped with ``GoalConditionedToMultiTask`` (``state``:
observation + achieved goal, 9 entries; ``task``: desired goal, 3 entries); every method sees
this same observation.

Task sets, by goal region (panda-gym's default goal box is x in [-0.15, 0.15], y in
[-0.15, 0.15], z in [0, 0.3], metres): ``source``: y in [-0.15, -0.05]; ``ood``: y in
[0.05, 0.15]; x and z as the default box (``panda_tasks.REGIONS``).

Evaluation suites: 10 source goals and 10 OOD goals drawn uniformly from each region with the
fixed seed 2024 (``panda_tasks.suite_goals``), the same for every method and seed; one episode
per goal, deterministic actions. Success is ``info["is_success"]`` at the episode's last step
(distance < 5 cm); the episode return and the final distance are recorded too.

Methods, with equal budgets and the same settings wherever they share them; nothing is tuned on
the OOD tasks:

- ``repmt_sac``: RepMTSAC, fine-tuned with ``frozen_awac`` (its shipped recipe);
- ``repmt_sac_trained``: the same pretrained RepMTSAC models (the ``pretrained.zip`` of
  ``repmt_sac``'s run of the same seed, not pretrained again), fine-tuned with
  ``trained_awac``;
- ``sac``: SB3's SAC, fine-tuned with ``trained_sac``;
- ``tqc``: sb3-contrib's TQC, fine-tuned with ``trained_sac``.

(Added on 2026-12-24 for the factorial of ``docs/results/panda_factorial``, which has its own
pre-registered rule: RepMT-SAC with phi and mu seeing the desired goal too, ``*_goal*``; the
``tuned`` settings, learning_rate 3e-4 and tau 0.005, ``*_tuned``; ``sac_tuned``. See
:data:`METHODS` and :data:`SETTINGS`; the four methods above are unchanged.)

Settings of all: rl-zoo3's PandaReach TQC settings without HER: gamma 0.95, learning_rate
1e-3, batch_size 256, tau 0.05, buffer_size 1_000_000, learning_starts 1000, net_arch
[256, 256], ent_coef auto, train_freq 1, gradient_steps 1, one env. Policy
``MultiInputPolicy`` for SAC and TQC, ``RepMTPolicy`` for RepMTSAC (its own defaults for
feature_dim and the rest; keys from ``wrapper.policy_kwargs(net_arch=[256, 256])``). Seeds 0-4.
(A note on the source of these values: gamma, learning rate, batch size, buffer size, learning
starts and the entropy coefficient are those of rl-zoo3 2.9's ``PandaReach-v1`` entry of
``tqc.yml``; that entry also has net_arch [64, 64] with one critic, observation normalization
and TQC's default tau 0.005. The values here differ there as written: tau 0.05 (rl-zoo3's
defaults of the harder Fetch and Panda tasks), net_arch [256, 256], each algorithm's default
number of critics, no normalization.)

Budgets: pretraining 30,000 env steps on the source region; zero-shot evaluation on the OOD
suite; fine-tuning 5,000 env steps on the OOD region (``fine_tune(..., learning_starts=1000)``:
a fresh buffer, the pretrained policy acting for the first 1,000 steps); evaluations every
5,000 steps in pretraining (source suite and OOD suite) and every 1,000 steps in fine-tuning
(OOD suite) for the curves.

Decision rule. RepMT-SAC (``repmt_sac``) helps on this benchmark if the IQM of its OOD
success after fine-tuning (over seeds x suite goals) is above both SAC's and TQC's with the
95% stratified-bootstrap intervals not overlapping; it is even if the intervals overlap; it
hurts if it is below with no overlap. The same rule for the zero-shot OOD success (before
fine-tuning). The return is reported too. Where the rule's words do not settle a case, it is
settled so: the verdict against each baseline is helps / even / hurts as above; the overall
verdict is ``helps`` when it helps against both, ``hurts`` when it hurts against both,
``mixed`` when it helps against one and hurts against the other, and ``even`` otherwise; with
one seed there is no interval and the verdict is ``undecided``. ``repmt_sac_trained`` is
judged by the same rule as a second row (it is not the shipped method).

Seeds. Pretraining: the model and its env with the run's seed; fine-tuning: every random
generator with 2000 + seed, the OOD env with 1000 + seed (as ``sb3_repmt.harness.reproduce``). The
fine-tuning always starts from the saved ``pretrained.zip`` (with or without a crash between),
so that a resumed run gives what an uninterrupted one gives.

Output. Per (method, seed) ``DIR/runs/<method>_seed<k>/``: ``result.json`` (the metrics
``source``, ``ood_before``, ``ood_after`` with per-goal success, return and final distance;
the curves; wall times; settings; versions), written atomically last; ``pretrained.zip`` (an
SB3 zip without replay buffer) with ``pretrain.json`` (its curve and evaluations; for
``repmt_sac_trained`` these are in ``repmt_sac``'s folder); SB3's CSV logs. A rerun skips the
runs with a ``result.json`` and resumes the others from their ``pretrained.zip`` when there is
one, else from their pretraining checkpoint (``checkpoint/``, every :data:`CHECKPOINT_EVERY`
steps, removed when the pretraining ends: added on 2026-12-24, the same updates as before).
Then ``DIR/results.json``, ``DIR/table.md`` and ``DIR/curves.png``; ``--report-only``
rebuilds these from the run folders.

The harder task (added on 2026-12-24 for ``docs/results/panda_push``, which has its own
pre-registered rule): ``--task push`` runs the same methods, budgets, evaluation and rule on
``PandaPushDense-v3`` (the arm pushes a cube on the table; reward minus the cube's distance to
the goal), the task being the cube's goal, split along y as above at the cube's resting height
(``panda_tasks.PUSH_REGIONS``); the cube starts where panda-gym samples it (uniform over x, y
in [-0.15, 0.15] m), drawn from the env's seeded generator, and each suite goal has its own
fixed start (``panda_tasks.suite_objects``). A folder holds runs of one task.

``--learning-starts``, ``--finetune-learning-starts``, ``--pretrain-eval-every``,
``--finetune-eval-every`` and ``--suite-size`` exist for smoke tests of the code; the
benchmark's values are their defaults.
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import os
import platform
import shutil
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from sb3_repmt.harness import panda_tasks


@dataclasses.dataclass(frozen=True)
class Method:
    """One arm of the benchmark."""

    #: ``RepMTSAC``, ``SAC`` or ``TQC``
    algorithm: str
    #: the fine-tuning recipe (``sb3_repmt.recipes``)
    recipe: str
    #: the method whose pretraining this one fine-tunes (itself, or a RepMT-SAC arm's of the
    #: same settings and keys, whose pretrained model it shares)
    pretraining: str
    #: a key of :data:`SETTINGS`
    settings: str = "page"
    #: RepMT-SAC only: phi and mu see the desired goal too (``state_keys=("state", "task")``);
    #: False: only the heads w see it (``GoalConditionedToMultiTask``'s keys)
    phi_sees_goal: bool = False

    @property
    def policy(self) -> str:
        """The SB3 policy name."""
        return "RepMTPolicy" if self.algorithm == "RepMTSAC" else "MultiInputPolicy"


def _repmt_arms(name: str, settings: str, phi_sees_goal: bool) -> dict[str, Method]:
    """A RepMT-SAC pretraining and its two fine-tuning recipes."""
    return {
        name: Method("RepMTSAC", "frozen_awac", name, settings, phi_sees_goal),
        f"{name}_trained": Method("RepMTSAC", "trained_awac", name, settings, phi_sees_goal),
    }


#: The methods (arms), in the order of the report. The first four are the 2026-12-23 benchmark
#: (``docs/results/panda_reach``); the others the factorial of ``docs/results/panda_factorial``.
METHODS: dict[str, Method] = {
    **_repmt_arms("repmt_sac", "page", False),
    "sac": Method("SAC", "trained_sac", "sac"),
    "tqc": Method("TQC", "trained_sac", "tqc"),
    **_repmt_arms("repmt_sac_goal", "page", True),
    **_repmt_arms("repmt_sac_tuned", "tuned", False),
    **_repmt_arms("repmt_sac_goal_tuned", "tuned", True),
    "sac_tuned": Method("SAC", "trained_sac", "sac_tuned", "tuned"),
}
#: The settings every method shares (rl-zoo3's PandaReach TQC settings without HER, but tau and
#: net_arch: see the module's docstring).
SHARED_SETTINGS: dict[str, Any] = {
    "gamma": 0.95,
    "learning_rate": 1e-3,
    "batch_size": 256,
    "tau": 0.05,
    "buffer_size": 1_000_000,
    "learning_starts": 1000,
    "ent_coef": "auto",
    "train_freq": 1,
    "gradient_steps": 1,
}
#: The two sets of settings of the factorial: ``page`` (the 2026-12-23 benchmark's, above) and
#: ``tuned`` (RepMT-SAC's shipped learning rate and tau, found best for it by the equal-budget
#: grid on the quadrotor, ``docs/results/tuning_grid_50k``; the rest as ``page``).
SETTINGS: dict[str, dict[str, Any]] = {
    "page": SHARED_SETTINGS,
    "tuned": {**SHARED_SETTINGS, "learning_rate": 3e-4, "tau": 0.005},
}
NET_ARCH = [256, 256]
FINETUNE_SEED_OFFSET = 2000  # fine-tuning's random generators: 2000 + seed
OOD_ENV_SEED_OFFSET = 1000  # the fine-tuning env: 1000 + seed
#: A pretraining checkpoint every this many steps (resumed after a kill; removed when done).
CHECKPOINT_EVERY = 5_000
#: The baselines of the decision rule (each judged method against each of them present; sac and
#: tqc must be, sac_tuned is where the factorial ran it), and the methods judged by it.
BASELINES = ("sac", "sac_tuned", "tqc")
REQUIRED_BASELINES = ("sac", "tqc")
JUDGED = tuple(name for name, m in METHODS.items() if m.algorithm == "RepMTSAC")
#: The columns of the table: metrics key, title.
COLUMNS = (("source", "Source"), ("ood_before", "OOD before"), ("ood_after", "OOD after"))
RESULT_KEYS = ("method", "seed", "source", "ood_before", "ood_after", "budgets")
PRETRAIN_KEYS = ("method", "seed", "budgets", "source", "ood_before", "curve_pretrain")


@dataclasses.dataclass(frozen=True)
class Budgets:
    """The budgets and evaluation settings of a benchmark folder (a run is only resumed or
    reported with the budgets it was made with)."""

    pretrain_steps: int = 30_000
    finetune_steps: int = 5_000
    learning_starts: int = SHARED_SETTINGS["learning_starts"]
    finetune_learning_starts: int = 1000
    pretrain_eval_every: int = 5_000
    finetune_eval_every: int = 1_000
    suite_size: int = panda_tasks.SUITE_SIZE

    def __post_init__(self) -> None:
        for field in dataclasses.fields(self):
            value = getattr(self, field.name)
            low = 0 if "learning_starts" in field.name else 1
            if isinstance(value, bool) or not isinstance(value, int) or value < low:
                raise ValueError(f"{field.name} must be an integer >= {low}, got {value!r}")
        if self.finetune_learning_starts >= self.finetune_steps:
            raise ValueError(
                f"finetune_learning_starts ({self.finetune_learning_starts}) must be below "
                f"finetune_steps ({self.finetune_steps}): fine-tuning would make no update"
            )


def run_dir(out: str | Path, method: str, seed: int) -> Path:
    """The folder of one run."""
    return Path(out) / "runs" / f"{method}_seed{seed}"


def algorithm_class(method: str) -> Any:
    """The SB3 algorithm class of ``method``."""
    name = METHODS[method].algorithm
    if name == "RepMTSAC":
        from sb3_repmt import RepMTSAC

        return RepMTSAC
    if name == "TQC":
        from sb3_contrib import TQC

        return TQC
    from stable_baselines3 import SAC

    return SAC


def model_settings(method: str, budgets: Budgets, wrapper: Any) -> dict[str, Any]:
    """The constructor arguments of ``method``'s model (but the env and the seed).

    :param wrapper: the ``GoalConditionedToMultiTask`` of the env, whose ``policy_kwargs``
        gives RepMTSAC's keys
    """
    arm = METHODS[method]
    if arm.policy == "RepMTPolicy":
        policy_kwargs = wrapper.policy_kwargs(net_arch=list(NET_ARCH))
        if arm.phi_sees_goal:  # (a key may be both phi's and the heads')
            policy_kwargs["state_keys"] = ("state", "task")
    else:
        policy_kwargs = {"net_arch": list(NET_ARCH)}
    return {
        "policy": arm.policy,
        **SETTINGS[arm.settings],
        "learning_starts": budgets.learning_starts,
        "policy_kwargs": policy_kwargs,
    }


def _vec_env(region: str, seed: int, task: str = "reach") -> Any:
    from stable_baselines3.common.monitor import Monitor
    from stable_baselines3.common.vec_env import DummyVecEnv

    env = DummyVecEnv([lambda: Monitor(panda_tasks.make_env(region, task=task))])
    env.seed(seed)
    return env


def _csv_logger(folder: Path) -> Any:
    from stable_baselines3.common.logger import configure

    return configure(str(folder), ["csv"])


class _Evaluator:
    """Evaluates a model on fixed suites: reach on one env for all of them; push on a fresh env
    for each suite (pybullet's contact solver carries state from one episode into the next, so
    on one env for all, an evaluation would depend on the evaluations before it, and a resumed
    run would not evaluate as the uninterrupted one)."""

    def __init__(self, budgets: Budgets, task: str = "reach"):
        self.task = task
        self.fresh = panda_tasks.get_task(task).object_box is not None
        self.env = None if self.fresh else panda_tasks.make_env("default", task=task)
        size = budgets.suite_size
        regions = ("source", "ood")
        self.suites = {r: panda_tasks.suite_goals(r, size, task) for r in regions}
        self.objects = {r: panda_tasks.suite_objects(r, size, task) for r in regions}

    def __call__(self, model: Any, suite: str) -> dict[str, Any]:
        env = panda_tasks.make_env("default", task=self.task) if self.fresh else self.env
        try:
            return panda_tasks.evaluate_suite(model, env, self.suites[suite], self.objects[suite])
        finally:
            if self.fresh:
                env.close()


def _curve_callback(
    evaluator: _Evaluator,
    suites: Sequence[str],
    every: int,
    total: int | None = None,
    resume: dict[str, Any] | None = None,
) -> Any:
    """A callback that evaluates the model on ``suites`` every ``every`` steps into
    ``callback.curve`` (rows ``{"steps", "wall_s", <suite>: metrics}``).

    SB3 calls a callback in the rollout, before the gradient update of that step, so the row at
    ``steps`` N evaluates the policy before step N's update, and the last row is not the saved
    model (which has that update too); on the push task that one update can change a suite's
    success by up to 20 points.

    One callback serves a stage trained in several ``learn()`` calls (between checkpoints):
    ``total`` is the stage's horizon, given to the model at each call as one call would have
    it; ``resume`` is what its ``state()`` returned at a checkpoint (the rows up to there, and
    the wall time spent), for a stage resumed in another process.
    """
    from stable_baselines3.common.callbacks import BaseCallback

    class Curve(BaseCallback):
        def __init__(self) -> None:
            super().__init__()
            self.curve: list[dict[str, Any]] = [] if resume is None else list(resume["curve"])
            self.start = time.time() - (0.0 if resume is None else resume["wall_s"])

        def _on_training_start(self) -> None:
            if total is not None:
                self.model._total_timesteps = total  # the stage's horizon, not this call's

        def state(self) -> dict[str, Any]:
            """What a checkpoint keeps to resume this callback."""
            return {"curve": list(self.curve), "wall_s": time.time() - self.start}

        def _on_step(self) -> bool:
            if self.num_timesteps % every == 0:
                row: dict[str, Any] = {"steps": self.num_timesteps}
                row["wall_s"] = time.time() - self.start
                for suite in suites:
                    row[suite] = evaluator(self.model, suite)
                self.curve.append(row)
            return True

    return Curve()


def _read_json(path: Path, keys: Sequence[str]) -> dict[str, Any] | None:
    from sb3_repmt.harness.protocol import read_json

    return read_json(path, required=keys)


def _check_budgets(
    record: dict[str, Any], budgets: Budgets, path: Path, task: str = "reach"
) -> None:
    made = record.get("task", "reach")  # (runs from before the push task are reach runs)
    if made != task:
        raise ValueError(
            f"{path} is a run of the {made} task, not {task}: give --task {made} to resume "
            "or report it, or another --out"
        )
    if record["budgets"] != dataclasses.asdict(budgets):
        raise ValueError(
            f"{path} was made with the budgets {record['budgets']}, not today's "
            f"{dataclasses.asdict(budgets)}: give the same budgets to resume, or another --out"
        )


def ensure_pretrained(
    out: str | Path, method: str, seed: int, budgets: Budgets, task: str = "reach"
) -> dict[str, Any]:
    """The pretraining of ``method`` (a key of :data:`METHODS` that pretrains: ``repmt_sac``,
    ``sac`` or ``tqc``) and ``seed``: read from its run folder's ``pretrain.json`` and
    ``pretrained.zip`` when they are there, else done now (under a file lock, so that two
    processes needing one pretraining do it once).

    :return: the ``pretrain.json`` record (curve, source and zero-shot OOD evaluations of the
        saved model, wall times, settings)
    :raises ValueError: when the folder's pretraining was made with other budgets or on
        another task
    """
    import torch as th
    from filelock import FileLock

    from sb3_repmt.harness.protocol import atomic_write, write_json

    folder = run_dir(out, method, seed)
    folder.mkdir(parents=True, exist_ok=True)
    record_file, zip_file = folder / "pretrain.json", folder / "pretrained.zip"
    with FileLock(str(folder / ".pretrain.lock")):
        record = _read_json(record_file, PRETRAIN_KEYS)
        if record is not None and zip_file.is_file():
            _check_budgets(record, budgets, record_file, task)
            return record
        th.set_num_threads(1)
        algo = algorithm_class(method)
        evaluator = _Evaluator(budgets, task)
        start = time.time()
        env = _vec_env("source", seed, task)
        settings = model_settings(method, budgets, env.envs[0].env)  # (inside the Monitor)
        model, resume = _resume_pretraining(folder, method, seed, budgets, settings, task)
        if model is None:
            # (a copy: the models write their resolved keys and options into policy_kwargs)
            model = algo(env=env, seed=seed, device="cpu", **copy.deepcopy(settings))
            model.set_logger(_csv_logger(folder / "log_pretrain"))
        else:
            env.close()
            start = time.time() - resume["curve"]["wall_s"]
        total = budgets.pretrain_steps
        curve = _curve_callback(
            evaluator,
            ("source", "ood"),
            budgets.pretrain_eval_every,
            total,
            None if resume is None else resume["curve"],
        )
        # In steps of CHECKPOINT_EVERY with a checkpoint between: the same updates as one
        # learn(total) call (tested), and a kill loses at most the steps since the last one.
        while model.num_timesteps < total:
            stop = min(total, (model.num_timesteps // CHECKPOINT_EVERY + 1) * CHECKPOINT_EVERY)
            model.learn(
                stop - model.num_timesteps,
                callback=curve,
                reset_num_timesteps=model.num_timesteps == 0,
            )
            if model.num_timesteps < total:
                _save_pretraining_checkpoint(folder, model, curve.state(), budgets, settings, task)
        pretrain_s = time.time() - start
        atomic_write(zip_file, lambda tmp: model.save(tmp, exclude=["replay_buffer"]))
        start = time.time()
        saved = algo.load(zip_file, device="cpu")  # the evaluations are the file's
        record = {
            "method": method,
            "seed": seed,
            "task": task,
            "budgets": dataclasses.asdict(budgets),
            "source": evaluator(saved, "source"),
            "ood_before": evaluator(saved, "ood"),
            "curve_pretrain": curve.curve,
            "wall_s": {"pretrain": pretrain_s, "eval_pretrained": time.time() - start},
            "settings": settings,
        }
        write_json(record_file, record)
        shutil.rmtree(folder / CHECKPOINT_DIR, ignore_errors=True)  # the stage is over
        return record


CHECKPOINT_DIR = "checkpoint"


def _checkpoint_key(budgets: Budgets, settings: dict[str, Any], task: str = "reach") -> str:
    """What a pretraining checkpoint must have been made with to be resumed (as JSON)."""
    import json

    made = {"budgets": dataclasses.asdict(budgets), "settings": settings}
    if task != "reach":  # (the key of a reach checkpoint is the one it had before push)
        made["task"] = task
    return json.dumps(made, default=str)


def _save_pretraining_checkpoint(
    folder: Path,
    model: Any,
    curve_state: dict[str, Any],
    budgets: Budgets,
    settings: Any,
    task: str = "reach",
) -> None:
    from sb3_repmt.harness.checkpoint import save_checkpoint

    extra = {"curve": curve_state, "key": _checkpoint_key(budgets, settings, task)}
    save_checkpoint(model, folder / CHECKPOINT_DIR, extra=extra)


def _resume_pretraining(
    folder: Path,
    method: str,
    seed: int,
    budgets: Budgets,
    settings: dict[str, Any],
    task: str = "reach",
) -> tuple[Any, dict[str, Any] | None]:
    """The model of the run's pretraining checkpoint (on a new env, with its replay buffer,
    episodes in progress and random generators) and the checkpoint's extras, or ``(None, None)``
    when there is none to resume from (a checkpoint of other budgets or settings, or one that
    cannot be read, is set aside with a line saying why)."""
    from sb3_repmt.harness.checkpoint import checkpoint_steps, has_checkpoint, load_checkpoint

    checkpoint = folder / CHECKPOINT_DIR
    if not has_checkpoint(checkpoint):
        return None, None
    steps = checkpoint_steps(checkpoint)
    log = folder / f"log_pretrain_resumed_at_{steps}"
    try:
        model, extra = load_checkpoint(
            algorithm_class(method),
            checkpoint,
            _vec_env("source", seed, task),
            logger=_csv_logger(log),
        )
    except Exception as error:
        print(
            f"{folder}: the pretraining checkpoint is unreadable ({type(error).__name__}: "
            f"{error}); pretraining from the start",
            flush=True,
        )
        return None, None
    if extra.get("key") != _checkpoint_key(budgets, settings, task):
        print(f"{folder}: the checkpoint's settings are not today's; pretraining from the start")
        return None, None
    print(f"{folder}: pretraining resumed at its checkpoint ({steps} steps)", flush=True)
    return model, extra


def run_one(
    out: str, method: str, seed: int, budgets: Budgets, task: str = "reach"
) -> dict[str, Any]:
    """Pretrain (or reuse the pretraining), evaluate, fine-tune and evaluate one method and
    seed of ``task`` (``"reach"`` or ``"push"``); writes and returns ``result.json`` (read back
    when it is there already)."""
    import torch as th

    from sb3_repmt import fine_tune
    from sb3_repmt.harness.protocol import write_json

    th.set_num_threads(1)
    folder = run_dir(out, method, seed)
    result_file = folder / "result.json"
    done = _read_json(result_file, RESULT_KEYS)
    if done is not None:
        _check_budgets(done, budgets, result_file, task)
        return done
    folder.mkdir(parents=True, exist_ok=True)
    pretrain_method = METHODS[method].pretraining
    pretrained = ensure_pretrained(out, pretrain_method, seed, budgets, task)
    algo = algorithm_class(method)
    model = algo.load(run_dir(out, pretrain_method, seed) / "pretrained.zip", device="cpu")
    model.set_random_seed(FINETUNE_SEED_OFFSET + seed)
    model.set_logger(_csv_logger(folder / "log_finetune"))
    evaluator = _Evaluator(budgets, task)
    curve = _curve_callback(evaluator, ("ood",), budgets.finetune_eval_every)
    recipe = METHODS[method].recipe
    start = time.time()
    fine_tune(
        model,
        _vec_env("ood", OOD_ENV_SEED_OFFSET + seed, task),
        budgets.finetune_steps,
        recipe=recipe,
        learning_starts=budgets.finetune_learning_starts,
        callback=curve,
    )
    finetune_s = time.time() - start
    start = time.time()
    after = evaluator(model, "ood")
    result = {
        "method": method,
        "seed": seed,
        "task": task,
        "budgets": dataclasses.asdict(budgets),
        "source": pretrained["source"],
        "ood_before": pretrained["ood_before"],
        "ood_after": after,
        "curve_pretrain": pretrained["curve_pretrain"],
        "curve_finetune": [
            {"steps": 0, "wall_s": 0.0, "ood": pretrained["ood_before"]},
            *curve.curve,
        ],
        "wall_s": {
            **pretrained["wall_s"],
            "finetune": finetune_s,
            "eval_finetuned": time.time() - start,
        },
        "pretrained_by": pretrain_method,
        "settings": {
            **pretrained["settings"],
            "recipe": recipe,
            "finetune_learning_starts": budgets.finetune_learning_starts,
            "n_envs": 1,
            "seeds": {
                "pretrain": seed,
                "finetune": FINETUNE_SEED_OFFSET + seed,
                "finetune_env": OOD_ENV_SEED_OFFSET + seed,
            },
            **_task_settings(task, evaluator),
        },
        "versions": versions(),
    }
    write_json(result_file, result)
    return result


def _task_settings(task: str, evaluator: _Evaluator) -> dict[str, Any]:
    """What a run's settings record of its task: the env, the regions, the suites (and the
    object's box and starts, for a task with an object)."""
    spec = panda_tasks.get_task(task)
    out: dict[str, Any] = {
        "env": spec.env_id,
        "regions": {k: spec.regions[k] for k in ("source", "ood")},
        "suite_seed": panda_tasks.SUITE_SEED,
        "suites": {k: v.tolist() for k, v in evaluator.suites.items()},
    }
    if spec.object_box is not None:
        out["object_box"] = spec.object_box
        out["suite_objects"] = {k: v.tolist() for k, v in evaluator.objects.items()}
    return out


def versions() -> dict[str, str]:
    """The versions of what the runs depend on, and the machine."""
    from importlib.metadata import PackageNotFoundError, version

    from sb3_repmt.harness.report import cpu_model

    out = {"python": sys.version.split()[0]}
    for name in (
        "sb3-repmt",
        "torch",
        "stable-baselines3",
        "sb3-contrib",
        "gymnasium",
        "panda-gym",
        "pybullet",
        "numpy",
    ):
        try:
            out[name] = version(name)
        except PackageNotFoundError:
            out[name] = "not installed"
    out.update(platform=platform.platform(), cpus=str(os.cpu_count()), cpu=cpu_model())
    return out


# --- the report ---------------------------------------------------------------------------


def load_results(out: str | Path) -> list[dict[str, Any]]:
    """Every finished run of ``out/runs``, in the order of :data:`METHODS`, then by seed.

    :raises ValueError: when the folder holds runs of two tasks
    """
    runs = []
    for path in sorted(Path(out, "runs").glob("*/result.json")):
        result = _read_json(path, RESULT_KEYS)
        if result is not None and result["method"] in METHODS:
            runs.append(result)
    tasks = sorted({task_of(r) for r in runs})
    if len(tasks) > 1:
        raise ValueError(f"{out} holds runs of the tasks {tasks}: one task per folder")
    order = list(METHODS)
    return sorted(runs, key=lambda r: (order.index(r["method"]), r["seed"]))


def task_of(record: dict[str, Any]) -> str:
    """The task a run record was made on (``"reach"`` for records from before the push task)."""
    return str(record.get("task", "reach"))


def _title(runs: Sequence[dict[str, Any]]) -> str:
    """The env id of the runs (reach when there are none)."""
    return panda_tasks.get_task(task_of(runs[0]) if runs else "reach").env_id


def _mean_std(values: Sequence[float]) -> dict[str, float]:
    std = float(np.std(values, ddof=1)) if len(values) > 1 else 0.0
    return {"mean": float(np.mean(values)), "std": std}


def summarize(runs: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """Per method and column (``source``, ``ood_before``, ``ood_after``): the number of runs, mean
    and std over seeds of the success rate (%) and mean return, and the IQM over seeds x suite goals
    with its 95% stratified-bootstrap interval (``sb3_repmt.harness.intervals.iqm_interval``) of
    success (%) and return; plus the mean final distance (m)."""
    from sb3_repmt.harness.intervals import iqm_interval

    summary: dict[str, Any] = {}
    for method in METHODS:
        mine = [r for r in runs if r["method"] == method]
        if not mine:
            continue
        columns: dict[str, Any] = {}
        for key, _ in COLUMNS:
            success = np.array([r[key]["goal_success"] for r in mine], dtype=float) * 100
            returns = np.array([r[key]["goal_return"] for r in mine], dtype=float)
            columns[key] = {
                "success": {
                    **_mean_std(success.mean(axis=1).tolist()),
                    **iqm_interval(success),
                },
                "return": {**_mean_std(returns.mean(axis=1).tolist()), **iqm_interval(returns)},
                "final_distance": _mean_std([r[key]["mean_final_distance"] for r in mine]),
            }
        summary[method] = {"runs": len(mine), "seeds": [r["seed"] for r in mine], **columns}
    return summary


def verdict_against(mine: dict[str, Any], other: dict[str, Any]) -> str:
    """``helps``, ``even``, ``hurts`` or ``undecided`` (no interval) for two IQM estimates
    (``iqm``, ``low``, ``high``), by the pre-registered rule."""
    if None in (mine["low"], mine["high"], other["low"], other["high"]):
        return "undecided"
    if mine["low"] <= other["high"] and other["low"] <= mine["high"]:
        return "even"
    return "helps" if mine["iqm"] > other["iqm"] else "hurts"


def decisions(summary: dict[str, Any]) -> dict[str, Any]:
    """The pre-registered decision for each judged method (:data:`JUDGED`) and each of
    ``ood_after`` and ``ood_before``: per baseline present (:data:`BASELINES`; decided only when
    those of :data:`REQUIRED_BASELINES` are) and overall (see the module's docstring)."""
    out: dict[str, Any] = {}
    if not all(b in summary for b in REQUIRED_BASELINES):
        return out
    baselines = [b for b in BASELINES if b in summary]
    for method in JUDGED:
        if method not in summary:
            continue
        for key in ("ood_after", "ood_before"):
            per = {
                b: verdict_against(summary[method][key]["success"], summary[b][key]["success"])
                for b in baselines
            }
            found = set(per.values())
            if "undecided" in found:
                overall = "undecided"
            elif found == {"helps"}:
                overall = "helps"
            elif found == {"hurts"}:
                overall = "hurts"
            elif found >= {"helps", "hurts"}:
                overall = "mixed"
            else:
                overall = "even"
            out.setdefault(method, {})[key] = {"against": per, "overall": overall}
    return out


def is_factorial(summary: dict[str, Any], runs: Sequence[dict[str, Any]] = ()) -> bool:
    """Whether a folder holds arms of the factorial (``docs/results/panda_factorial``, on the
    reach task), whose rule adds seeds where an arm is close to the best baseline
    (:func:`extensions`) and compares the keys (:func:`keys_verdicts`); the 2026-12-23
    benchmark's four methods alone, and the push task (``docs/results/panda_push``: no
    extension seeds), have no such rule."""
    reach = all(task_of(r) == "reach" for r in runs)
    return reach and any(method in summary for method in list(METHODS)[4:])


def best_baseline(summary: dict[str, Any]) -> str | None:
    """The baseline present with the highest OOD-after success IQM, ties broken by the zero-shot
    IQM (then by the order of :data:`BASELINES`); None when none ran."""
    present = [b for b in BASELINES if b in summary]
    if not present:
        return None
    return max(
        present,
        key=lambda b: (
            summary[b]["ood_after"]["success"]["iqm"],
            summary[b]["ood_before"]["success"]["iqm"],
            -BASELINES.index(b),
        ),
    )


def extensions(summary: dict[str, Any]) -> dict[str, str]:
    """The judged methods whose OOD-after interval overlaps the best baseline's (verdict
    ``even`` against it) and that have run 5 seeds or fewer: method -> the best baseline. By the
    pre-registered rule each of them, and that baseline, gets 5 more seeds (5-9)."""
    best = best_baseline(summary)
    out: dict[str, str] = {}
    if best is None:
        return out
    for method in JUDGED:
        if method not in summary or summary[method]["runs"] > 5:
            continue
        mine = summary[method]["ood_after"]["success"]
        if verdict_against(mine, summary[best]["ood_after"]["success"]) == "even":
            out[method] = best
    return out


#: The factorial's rule 3: goal-aware phi against goal-blind phi, at each of the two settings
#: (goal-aware arm, goal-blind arm); decided on the shipped recipe (``frozen_awac``) after
#: fine-tuning, the ``trained_awac`` pairs and the zero-shot numbers reported beside.
KEY_PAIRS: dict[str, tuple[str, str]] = {
    "page": ("repmt_sac_goal", "repmt_sac"),
    "tuned": ("repmt_sac_goal_tuned", "repmt_sac_tuned"),
}


def keys_verdicts(summary: dict[str, Any]) -> dict[str, Any]:
    """The factorial's rule 3 (``docs/results/panda_factorial``): per setting and recipe, the
    verdict of goal-aware phi against goal-blind phi (:func:`verdict_against`) on OOD success
    after fine-tuning and zero-shot; ``goal_aware_helps`` is True when, at both settings, the
    goal-aware arm with the shipped recipe helps after fine-tuning (what the wrapper's default
    keys follow), None while an arm of it has not run.

    :return: ``{"pairs": {setting: {recipe: {"arms": [goal, blind], "ood_after": verdict,
        "ood_before": verdict}}}, "goal_aware_helps": bool | None}``
    """
    pairs: dict[str, Any] = {}
    for setting, (goal, blind) in KEY_PAIRS.items():
        for recipe, suffix in (("frozen_awac", ""), ("trained_awac", "_trained")):
            arms = [goal + suffix, blind + suffix]
            if not all(a in summary for a in arms):
                continue
            pairs.setdefault(setting, {})[recipe] = {
                "arms": arms,
                **{
                    key: verdict_against(
                        summary[arms[0]][key]["success"], summary[arms[1]][key]["success"]
                    )
                    for key in ("ood_after", "ood_before")
                },
            }
    decided = [pairs.get(setting, {}).get("frozen_awac") for setting in KEY_PAIRS]
    helps = None
    if all(d is not None and d["ood_after"] != "undecided" for d in decided):
        helps = all(d["ood_after"] == "helps" for d in decided)
    return {"pairs": pairs, "goal_aware_helps": helps}


OVERALL_ORDER = ("helps", "mixed", "even", "hurts")


def ranked_arms(summary: dict[str, Any], decided: dict[str, Any]) -> list[str]:
    """The RepMT-SAC arms, best first, by the ranking the push task's page registered
    (``docs/results/panda_push``): the overall verdict after fine-tuning (helps, mixed, even,
    hurts), then the overall zero-shot verdict in the same order, then the OOD success IQM after
    fine-tuning, then the zero-shot IQM (higher first), then the order of :data:`METHODS`.
    Arms without a decided verdict are left out."""
    order = list(METHODS)

    def rank(method: str) -> tuple[Any, ...]:
        verdicts = decided[method]
        return (
            OVERALL_ORDER.index(verdicts["ood_after"]["overall"]),
            OVERALL_ORDER.index(verdicts["ood_before"]["overall"]),
            -summary[method]["ood_after"]["success"]["iqm"],
            -summary[method]["ood_before"]["success"]["iqm"],
            order.index(method),
        )

    judged = [
        m
        for m in decided
        if all(decided[m][k]["overall"] in OVERALL_ORDER for k in ("ood_after", "ood_before"))
    ]
    return sorted(judged, key=rank)


def _factorial_lines(summary: dict[str, Any], decided: dict[str, Any]) -> list[str]:
    """The factorial's rules 3 and the ranking, for ``table.md``."""
    keys = keys_verdicts(summary)
    lines = ["", "## Goal-aware against goal-blind phi (the factorial's rule 3)", ""]
    for setting, by_recipe in keys["pairs"].items():
        for recipe, d in by_recipe.items():
            lines.append(
                f"- {setting} settings, {recipe}: {d['arms'][0]} against {d['arms'][1]}: "
                f"**{d['ood_after']}** after fine-tuning, {d['ood_before']} zero-shot"
                + ("" if recipe == "frozen_awac" else " (reported, not decided on)")
            )
    helps = keys["goal_aware_helps"]
    lines += [
        "",
        "Goal-aware phi helps at both settings (shipped recipe, after fine-tuning): "
        + {True: "**yes**", False: "**no**", None: "not decided yet"}[helps],
        "",
        "RepMT-SAC arms ranked by the push task's registered order: "
        + (", ".join(ranked_arms(summary, decided)) or "-"),
    ]
    return lines


def table_text(summary: dict[str, Any], decided: dict[str, Any], runs: Sequence[Any]) -> str:
    """``table.md``: success and return per method and column, the decisions, wall times."""
    from sb3_repmt.harness.intervals import format_interval

    titles = [t for _, t in COLUMNS]
    lines = [
        f"# {_title(runs)}: transfer to new goal regions",
        "",
        "Success (%) over the fixed suites: mean ± std over seeds, and IQM over seeds x goals "
        "[95% stratified-bootstrap interval].",
        "",
        "| Method | runs | "
        + " | ".join(f"{t} mean ± std | {t} IQM [95% CI]" for t in titles)
        + " |",
        "|" + "---|" * (2 + 2 * len(COLUMNS)),
    ]
    for method, s in summary.items():
        cells = [method, str(s["runs"])]
        for key, _ in COLUMNS:
            e = s[key]["success"]
            cells += [f"{e['mean']:.1f} ± {e['std']:.1f}", format_interval(e)]
        lines.append("| " + " | ".join(cells) + " |")
    lines += [
        "",
        "Return per episode (minus the summed distance, m) and final distance (m): mean ± std "
        "over seeds, and IQM of the return over seeds x goals.",
        "",
        "| Method | "
        + " | ".join(f"{t} return | {t} return IQM | {t} distance" for t in titles)
        + " |",
        "|" + "---|" * (1 + 3 * len(COLUMNS)),
    ]
    for method, s in summary.items():
        cells = [method]
        for key, _ in COLUMNS:
            r, d = s[key]["return"], s[key]["final_distance"]
            cells += [
                f"{r['mean']:.2f} ± {r['std']:.2f}",
                format_interval(r, 2),
                f"{d['mean']:.3f} ± {d['std']:.3f}",
            ]
        lines.append("| " + " | ".join(cells) + " |")
    lines += ["", "## Decision (pre-registered rule, OOD success IQM against SAC and TQC)", ""]
    if not decided:
        lines.append("Not decided: it needs repmt_sac (or repmt_sac_trained), sac and tqc runs.")
    factorial = bool(decided) and is_factorial(summary, runs)
    extend = extensions(summary) if factorial else {}
    if extend:
        lines += ["", "Overlapping the best baseline after fine-tuning (5 more seeds by the rule):"]
        lines += [f"- {method} with {best}" for method, best in extend.items()]
    for method, by_key in decided.items():
        for key, title in (("ood_after", "after fine-tuning"), ("ood_before", "zero-shot")):
            d = by_key[key]
            against = ", ".join(f"{v} against {b}" for b, v in d["against"].items())
            lines.append(f"- {method}, OOD {title}: **{d['overall']}** ({against})")
    if factorial:
        lines += _factorial_lines(summary, decided)
    lines += ["", "## Wall time per run (median over seeds, s)", ""]
    lines += ["| Method | pretraining | fine-tuning |", "|---|---|---|"]
    for method in summary:
        mine = [r for r in runs if r["method"] == method]
        pre = float(np.median([r["wall_s"]["pretrain"] for r in mine]))
        ft = float(np.median([r["wall_s"]["finetune"] for r in mine]))
        shared = METHODS[method].pretraining
        whose = "" if shared == method else f" ({shared}'s)"
        lines.append(f"| {method} | {pre:.0f}{whose} | {ft:.0f} |")
    return "\n".join(lines) + "\n"


def _curve_points(rows: Sequence[dict[str, Any]], suite: str, key: str) -> tuple[Any, Any]:
    steps = [row["steps"] for row in rows]
    values = [row[suite][key] for row in rows]
    return steps, values


def plot_curves(runs: Sequence[dict[str, Any]], path: Path) -> None:
    """``curves.png``: source success during pretraining and OOD success during fine-tuning
    (top), the same for the return (bottom); mean over seeds, the band min to max."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 2, figsize=(13.5, 7), sharex="col")
    panels = (
        ("curve_pretrain", "source", "pretraining steps (source region)"),
        ("curve_finetune", "ood", "fine-tuning steps (OOD region)"),
    )
    for column, (curve_key, suite, xlabel) in enumerate(panels):
        for row, (metric, ylabel, scale) in enumerate(
            (("success_rate", "success (%)", 100.0), ("mean_return", "return", 1.0))
        ):
            ax = axes[row, column]
            for index, method in enumerate(METHODS):
                curves = [r[curve_key] for r in runs if r["method"] == method and r[curve_key]]
                shared = METHODS[method].pretraining != method
                if shared and curve_key == "curve_pretrain":
                    continue  # another method's pretraining, drawn once
                lengths = {len(c) for c in curves}
                if not curves or len(lengths) != 1:
                    continue
                steps = _curve_points(curves[0], suite, metric)[0]
                values = scale * np.array([_curve_points(c, suite, metric)[1] for c in curves])
                # One colour per method in every panel (20 of them: more than the methods), the
                # baselines dashed.
                color = plt.get_cmap("tab20")(index % 20)
                style = "-" if METHODS[method].algorithm == "RepMTSAC" else "--"
                ax.plot(steps, values.mean(axis=0), style, marker="o", color=color, label=method)
                low, high = values.min(axis=0), values.max(axis=0)
                ax.fill_between(steps, low, high, color=color, alpha=0.15)
            ax.set_ylabel(f"{'OOD' if suite == 'ood' else 'source'} {ylabel}")
            ax.grid(alpha=0.3)
            if row == 1:
                ax.set_xlabel(xlabel)
    handles, labels = axes[0, 1].get_legend_handles_labels()  # (it has every method)
    fig.legend(handles, labels, loc="center right")
    fig.suptitle(f"{_title(runs)}: mean over seeds, band min to max")
    fig.tight_layout(rect=(0, 0, 0.8, 1))  # the legend's column on the right
    fig.savefig(path, dpi=100)
    plt.close(fig)


def write_report(out: str | Path) -> dict[str, Any]:
    """Rebuild ``results.json``, ``table.md`` and ``curves.png`` of ``out`` from its run folders.

    :return: what ``results.json`` holds (``summary``, ``decisions``, ``runs``)
    """
    from sb3_repmt.harness.protocol import atomic_write, write_json

    out = Path(out)
    runs = load_results(out)
    summary = summarize(runs)
    decided = decisions(summary)
    results = {"summary": summary, "decisions": decided, "runs": runs}
    if decided and is_factorial(summary, runs):
        if extensions(summary):
            results["extensions"] = extensions(summary)
        results["keys"] = keys_verdicts(summary)
        results["ranking"] = ranked_arms(summary, decided)
    write_json(out / "results.json", results)
    text = table_text(summary, decided, runs)
    atomic_write(out / "table.md", lambda tmp: tmp.write_text(text))
    if runs:
        atomic_write(out / "curves.png", lambda tmp: plot_curves(runs, tmp))
    return results


# --- the command line ---------------------------------------------------------------------


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    """The options of ``benchmarks/panda_transfer.py`` (the defaults: the pre-registered
    budgets)."""
    defaults = Budgets()
    parser = argparse.ArgumentParser(
        description="panda-gym transfer benchmark (see the module's docstring)"
    )
    parser.add_argument("--out", required=True, help="the benchmark folder")
    parser.add_argument(
        "--task",
        choices=list(panda_tasks.TASKS),
        default="reach",
        help="PandaReachDense-v3 (reach, the default) or PandaPushDense-v3 (push)",
    )
    parser.add_argument("--methods", nargs="+", choices=list(METHODS), default=list(METHODS))
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2, 3, 4])
    parser.add_argument("--pretrain-steps", type=int, default=defaults.pretrain_steps)
    parser.add_argument("--finetune-steps", type=int, default=defaults.finetune_steps)
    parser.add_argument("--workers", type=int, default=1, help="processes side by side")
    parser.add_argument("--report-only", action="store_true", help="only rebuild the report")
    smoke = parser.add_argument_group("for smoke tests only (the benchmark uses the defaults)")
    smoke.add_argument("--learning-starts", type=int, default=defaults.learning_starts)
    smoke.add_argument(
        "--finetune-learning-starts", type=int, default=defaults.finetune_learning_starts
    )
    smoke.add_argument("--pretrain-eval-every", type=int, default=defaults.pretrain_eval_every)
    smoke.add_argument("--finetune-eval-every", type=int, default=defaults.finetune_eval_every)
    smoke.add_argument("--suite-size", type=int, default=defaults.suite_size)
    args = parser.parse_args(argv)
    if args.workers < 1:
        parser.error(f"--workers must be at least 1, got {args.workers}")
    args.seeds = list(dict.fromkeys(args.seeds))
    if args.report_only:  # the run folders hold their budgets
        args.budgets = None
        return args
    try:
        args.budgets = Budgets(
            pretrain_steps=args.pretrain_steps,
            finetune_steps=args.finetune_steps,
            learning_starts=args.learning_starts,
            finetune_learning_starts=args.finetune_learning_starts,
            pretrain_eval_every=args.pretrain_eval_every,
            finetune_eval_every=args.finetune_eval_every,
            suite_size=args.suite_size,
        )
    except ValueError as error:
        parser.error(str(error))
    return args


def todo_runs(
    out: str | Path,
    methods: Sequence[str],
    seeds: Sequence[int],
    budgets: Budgets,
    task: str = "reach",
) -> list[tuple[str, int]]:
    """The (method, seed) without a ``result.json``, the methods that reuse another's
    pretraining last (their pretraining is then most likely done when a worker takes them).

    :raises ValueError: when a finished run or a pretraining of the folder has other budgets
        or another task
    """
    todo = []
    for method in methods:
        for seed in seeds:
            for path, keys in (
                (run_dir(out, method, seed) / "result.json", RESULT_KEYS),
                (run_dir(out, METHODS[method].pretraining, seed) / "pretrain.json", PRETRAIN_KEYS),
            ):
                record = _read_json(path, keys)
                if record is not None:
                    _check_budgets(record, budgets, path, task)
            if _read_json(run_dir(out, method, seed) / "result.json", RESULT_KEYS) is None:
                todo.append((method, seed))
    return sorted(todo, key=lambda run: METHODS[run[0]].pretraining != run[0])


def run_all(
    out: str,
    todo: Sequence[tuple[str, int]],
    budgets: Budgets,
    workers: int,
    task: str = "reach",
) -> None:
    """Run every (method, seed) of ``todo`` in at most ``workers`` spawned processes at a time,
    one per run (``workers.run_jobs``: a worker killed by a signal fails its run alone); a
    failed run is reported and the others go on.

    :raises SystemExit: 128 + the signal number on SIGTERM / SIGINT (finished runs kept), 1 when
        a run failed
    """
    from sb3_repmt.harness.workers import (
        Job,
        ProtocolInterrupted,
        run_jobs,
        signals_raise_interrupt,
    )

    if not todo:
        return
    jobs = [
        Job((m, s), run_one, (out, m, s, budgets, task), f"panda {m} seed {s}", run_dir(out, m, s))
        for m, s in todo
    ]
    failed = []

    def on_end(job: Job, outcome: str, r: Any) -> None:
        if outcome != "done":  # one failed run must not lose the others
            failed.append(job.key)
            print(f"FAILED {job.key[0]} seed {job.key[1]}: {r}", flush=True)
            return
        print(
            f"done {r['method']} seed {r['seed']}: source success "
            f"{r['source']['success_rate']:.0%}, OOD before "
            f"{r['ood_before']['success_rate']:.0%}, after "
            f"{r['ood_after']['success_rate']:.0%} "
            f"(pretraining {r['wall_s']['pretrain']:.0f} s, fine-tuning "
            f"{r['wall_s']['finetune']:.0f} s)",
            flush=True,
        )

    try:
        with signals_raise_interrupt():
            run_jobs(jobs, workers, on_end)
    except ProtocolInterrupted as interrupt:
        print(f"interrupted by {interrupt}: rerun the same command to resume", file=sys.stderr)
        raise SystemExit(128 + interrupt.signal_number) from None
    if failed:
        write_report(out)
        raise SystemExit(f"{len(failed)} run(s) failed: {failed}; rerun to retry them")


def main(argv: Sequence[str] | None = None) -> None:
    """The command line (see the module's docstring)."""
    args = parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    if not args.report_only:
        try:
            todo = todo_runs(out, args.methods, args.seeds, args.budgets, args.task)
        except ValueError as error:
            raise SystemExit(f"panda_transfer.py: error: {error}") from None
        done = len(args.methods) * len(args.seeds) - len(todo)
        print(f"{done} run(s) done, {len(todo)} to run with {args.workers} worker(s)", flush=True)
        run_all(str(out), todo, args.budgets, args.workers, args.task)
    try:
        write_report(out)
    except ValueError as error:
        raise SystemExit(f"panda_transfer.py: error: {error}") from None
    print((out / "table.md").read_text(), flush=True)


if __name__ == "__main__":
    main()
