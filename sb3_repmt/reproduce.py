"""The paper's evaluation protocol (Table 1, learning curves, OOD adaptation), resumable.

For each method and seed: pretrain on the source task set, evaluate on the fixed source,
in-distribution and OOD suites ("OOD before"), fine-tune on the OOD task set (representation
frozen for RepMT-SAC and CTRL-SAC, everything trained for SAC), evaluate on the OOD suite
("OOD after"). Every run writes its models, curves and metrics into its own folder as it goes;
a run whose ``metrics.json`` exists is skipped on the next call, and a run whose pretrained
model exists restarts at fine-tuning, so an interrupted protocol loses at most the stages in
flight.

    sb3-repmt reproduce --out results --seeds 3 --pretrain-steps 150000 --finetune-steps 15000
"""

from __future__ import annotations

import csv
import json
import os
import platform
import sys
import time
from collections.abc import Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from dataclasses import asdict, dataclass, field
from multiprocessing import get_context
from pathlib import Path
from typing import Any

import numpy as np

METHODS = ("repmt_sac", "ctrl_sac", "sac")
METHOD_LABELS = {"repmt_sac": "RepMT-SAC", "ctrl_sac": "CTRL-SAC", "sac": "SAC"}
ENV_ID = "MultiTaskQuad-v0"


@dataclass
class ProtocolConfig:
    """Budgets and scope of a protocol run (defaults: the paper's budget).

    :param out: results folder.
    :param methods: algorithms, a subset of ``METHODS``.
    :param seeds: number of seeds (0..seeds-1).
    :param pretrain_steps: pretraining env steps on the source set (paper: 250,000).
    :param finetune_steps: fine-tuning env steps on the OOD set (paper: 10% of pretraining).
    :param eval_every: env steps between two source-suite evaluations while pretraining.
    :param finetune_eval_every: env steps between two OOD-suite evaluations while fine-tuning.
    :param episodes_per_task: episodes per suite task in the final evaluations.
    :param pretrain_learning_starts: warm-up steps of pretraining (None: the shipped yaml's).
    :param finetune_learning_starts: warm-up steps of fine-tuning (None: the shipped yaml's).
    :param workers: parallel worker processes (one torch thread each).
    :param conf_dir: a folder of rl-zoo yaml files (``<method>.yml``, ``<method>_finetune.yml``)
        that replace the shipped ones; None uses the shipped hyperparameters.
    :param finetune_critic_warmup: first fine-tuning updates that train only the critic
        (``critic_warmup_updates`` of :func:`sb3_repmt.common.finetune.fine_tune`).
    """

    out: str
    methods: list[str] = field(default_factory=lambda: list(METHODS))
    seeds: int = 5
    pretrain_steps: int = 250_000
    finetune_steps: int = 25_000
    eval_every: int = 10_000
    finetune_eval_every: int = 2_500
    episodes_per_task: int = 2
    pretrain_learning_starts: int | None = None
    finetune_learning_starts: int | None = None
    workers: int = 2
    conf_dir: str | None = None
    finetune_critic_warmup: int = 0

    @classmethod
    def smoke(cls, out: str, **overrides: Any) -> ProtocolConfig:
        """A budget that finishes in a couple of minutes (what the tests run)."""
        settings: dict[str, Any] = dict(
            seeds=1,
            pretrain_steps=800,
            finetune_steps=400,
            eval_every=400,
            finetune_eval_every=200,
            episodes_per_task=1,
            pretrain_learning_starts=200,
            finetune_learning_starts=100,
        )
        settings.update(overrides)
        return cls(out=out, **settings)

    def validate(self) -> None:
        """Raise ``ValueError`` for a budget or method that cannot run."""
        unknown = sorted(set(self.methods) - set(METHODS))
        if unknown or not self.methods:
            raise ValueError(f"unknown method(s) {unknown}; accepted: {list(METHODS)}")
        if self.conf_dir is not None and not Path(self.conf_dir).is_dir():
            raise ValueError(f"conf_dir {self.conf_dir!r} is not a folder")
        for name in ("seeds", "pretrain_steps", "finetune_steps", "eval_every", "workers"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be at least 1, got {getattr(self, name)}")
        if self.finetune_critic_warmup < 0:
            raise ValueError(
                f"finetune_critic_warmup must be at least 0, got {self.finetune_critic_warmup}"
            )


def run_dir(config: ProtocolConfig, method: str, seed: int) -> Path:
    """The folder of one run."""
    return Path(config.out) / "runs" / f"{method}_seed{seed}"


def _write_json(path: Path, data: Any) -> None:
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(data, indent=2))
    os.replace(tmp, path)  # atomic: a crash never leaves half a file


def curve_callback(
    folder: Path, stage: str, task_set: str, every: int, total: int, episodes_per_task: int
) -> Any:
    """An SB3 callback that evaluates a suite every ``every`` steps into ``curve_<stage>.jsonl``
    and keeps ``progress.json`` up to date."""
    from stable_baselines3.common.callbacks import BaseCallback

    from sb3_repmt.evaluation import evaluate, value_estimates

    class Curve(BaseCallback):
        def _on_training_start(self) -> None:
            self.start = time.time()
            self.next_eval = every
            self.curve = folder / f"curve_{stage}.jsonl"
            self.curve.write_text("")

        def _on_step(self) -> bool:
            steps = self.num_timesteps
            if steps >= self.next_eval or steps >= total:
                self.next_eval += every
                metrics, episodes = evaluate(
                    self.model, task_set, episodes_per_task=episodes_per_task, return_episodes=True
                )
                row = {"steps": steps, "wall_s": time.time() - self.start, **metrics[task_set]}
                if hasattr(self.model, "critic"):
                    values = value_estimates(self.model, episodes[task_set])
                    row.update(values)
                    for key, value in values.items():
                        self.logger.record(f"eval/{key}", value)
                with self.curve.open("a") as f:
                    f.write(json.dumps(row) + "\n")
            if steps % 500 == 0 or steps >= total:
                progress = {"stage": stage, "steps": steps, "total": total}
                _write_json(folder / "progress.json", progress)
            return True

    return Curve()


def fine_tune_stage(
    config: ProtocolConfig, method: str, seed: int, model: Any, folder: Path, **overrides: Any
) -> float:
    """The protocol's fine-tuning of ``model`` on the OOD set; returns its wall time in s.

    Fresh OOD envs (seed ``1000 + seed``), the fine-tuning yaml's envs, warm-up and fine-tuning
    options (``actor_loss``, ``fit_heads``), SB3's CSV
    log in ``folder/log_finetune`` and the OOD curve in ``folder/curve_finetune.jsonl``.
    ``overrides`` replace arguments of :func:`sb3_repmt.common.finetune.fine_tune` (``freeze``,
    ``warmup``, ``critic_warmup_updates``, ...), which is how the fine-tuning ablation varies
    this stage and nothing else.
    """
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.logger import configure

    from sb3_repmt.common.finetune import fine_tune
    from sb3_repmt.zoo import model_settings

    ft = model_settings(method, finetune=True, conf_dir=config.conf_dir)
    learning_starts = config.finetune_learning_starts
    if learning_starts is None:
        learning_starts = int(ft["model_kwargs"].get("learning_starts", 0))
    ood_env = make_vec_env(
        ENV_ID, n_envs=ft["n_envs"], seed=1000 + seed, env_kwargs=ft["env_kwargs"]
    )
    if config.finetune_critic_warmup:  # the command line's, over the yaml's
        overrides = {"critic_warmup_updates": config.finetune_critic_warmup, **overrides}
    model.set_logger(configure(str(folder / "log_finetune"), ["csv"]))
    kwargs: dict[str, Any] = {
        "learning_starts": learning_starts,
        "freeze": method != "sac",
        "critic_warmup_updates": config.finetune_critic_warmup,
        **ft["fine_tune_kwargs"],
        "callback": curve_callback(
            folder, "finetune", "ood", config.finetune_eval_every, config.finetune_steps, 1
        ),
        **overrides,
    }
    start = time.time()
    fine_tune(model, ood_env, total_timesteps=config.finetune_steps, **kwargs)
    return time.time() - start


def run_one(config: ProtocolConfig, method: str, seed: int) -> dict[str, Any]:
    """Pretrain, evaluate, fine-tune and evaluate one method and seed; resumes a started run."""
    import torch as th
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.logger import configure

    from sb3_repmt.evaluation import algorithm_classes, evaluate
    from sb3_repmt.zoo import model_settings

    th.set_num_threads(1)
    folder = run_dir(config, method, seed)
    folder.mkdir(parents=True, exist_ok=True)
    algo_class = algorithm_classes()[method]
    pre = model_settings(method, conf_dir=config.conf_dir)
    timings: dict[str, float] = {}

    pretrained = folder / "pretrained.zip"
    before_file = folder / "eval_pretrained.json"
    if pretrained.is_file() and before_file.is_file():
        model = algo_class.load(pretrained, device="cpu")
        before = json.loads(before_file.read_text())
        timings = before.pop("_timings", {})
    else:
        kwargs = dict(pre["model_kwargs"])
        if config.pretrain_learning_starts is not None:
            kwargs["learning_starts"] = config.pretrain_learning_starts
        env = make_vec_env(ENV_ID, n_envs=pre["n_envs"], seed=seed, env_kwargs=pre["env_kwargs"])
        model = algo_class(pre["policy"], env, seed=seed, device="cpu", **kwargs)
        model.set_logger(configure(str(folder / "log_pretrain"), ["csv"]))
        start = time.time()
        model.learn(
            config.pretrain_steps,
            callback=curve_callback(
                folder, "pretrain", "source", config.eval_every, config.pretrain_steps, 2
            ),
        )
        timings["pretrain_s"] = time.time() - start
        model.save(pretrained)
        before = evaluate(
            model, ["source", "id", "ood"], episodes_per_task=config.episodes_per_task
        )
        _write_json(before_file, {**before, "_timings": timings})

    timings["finetune_s"] = fine_tune_stage(config, method, seed, model, folder)
    model.save(folder / "finetuned.zip")
    after, episodes = evaluate(
        model, "ood", episodes_per_task=config.episodes_per_task, return_episodes=True
    )
    np.savez_compressed(
        folder / "ood_after_paths.npz",
        **{f"positions_{i}": e.positions for i, e in enumerate(episodes["ood"])},
        **{f"reference_{i}": e.reference for i, e in enumerate(episodes["ood"])},
        tasks=np.stack([e.task for e in episodes["ood"]]),
        success=np.array([e.success for e in episodes["ood"]]),
    )
    metrics = {
        "method": method,
        "seed": seed,
        "source": before["source"],
        "id": before["id"],
        "ood_before": before["ood"],
        "ood_after": after["ood"],
        "timings": timings,
    }
    _write_json(folder / "metrics.json", metrics)
    return metrics


def _progress_line(
    config: ProtocolConfig, running: Sequence[tuple[str, int]], done: int, total: int
) -> str:
    parts = []
    for method, seed in running:
        progress_file = run_dir(config, method, seed) / "progress.json"
        try:
            p = json.loads(progress_file.read_text())
            parts.append(f"{method}/{seed} {p['stage']} {100 * p['steps'] / p['total']:.0f}%")
        except (OSError, ValueError, KeyError):
            parts.append(f"{method}/{seed} starting")
    return f"[{done}/{total} runs done] " + ", ".join(parts)


def run_protocol(config: ProtocolConfig, log: Any = print) -> dict[str, Any]:
    """Run every missing run in parallel workers, then write the report files.

    :return: the results (also written to ``<out>/results.json``).
    """
    config.validate()
    out = Path(config.out)
    out.mkdir(parents=True, exist_ok=True)
    config_file = out / "config.json"
    if config_file.is_file():
        previous = json.loads(config_file.read_text())
        if previous != asdict(config):
            current = asdict(config)
            changed = sorted(k for k in {*previous, *current} if previous.get(k) != current.get(k))
            log(
                f"note: config differs from the earlier call in {out} ({changed}); finished "
                "runs are kept as they are"
            )
    _write_json(config_file, asdict(config))

    runs = [(m, s) for m in config.methods for s in range(config.seeds)]
    todo = [r for r in runs if not (run_dir(config, *r) / "metrics.json").is_file()]
    log(
        f"{len(runs) - len(todo)} of {len(runs)} runs already done; running {len(todo)} "
        f"with {config.workers} worker(s)"
    )
    started = time.time()
    failures: list[str] = []
    if todo:
        context = get_context("spawn")  # clean torch state in every worker
        with ProcessPoolExecutor(max_workers=config.workers, mp_context=context) as pool:
            futures: dict[Future[dict[str, Any]], tuple[str, int]] = {
                pool.submit(run_one, config, m, s): (m, s) for m, s in todo
            }
            pending = set(futures)
            done_count = len(runs) - len(todo)
            while pending:
                finished, pending = wait(pending, timeout=30, return_when=FIRST_COMPLETED)
                for future in finished:
                    method, seed = futures[future]
                    done_count += 1
                    try:
                        m = future.result()
                        log(
                            f"done {method} seed {seed}: source success "
                            f"{m['source']['success_rate']:.0%}, OOD after "
                            f"{m['ood_after']['success_rate']:.0%}"
                        )
                    except Exception as error:  # one failed run must not lose the others
                        failures.append(f"{method} seed {seed}: {error!r}")
                        log(f"FAILED {method} seed {seed}: {error!r}")
                # Runs in flight: the pending ones (in submission order) that have started.
                in_flight = {futures[f] for f in pending}
                running = [
                    run
                    for run in todo
                    if run in in_flight and (run_dir(config, *run) / "progress.json").is_file()
                ][: config.workers]
                if pending:
                    log(_progress_line(config, running, done_count, len(runs)))
    results = write_report(config, wall_s=time.time() - started)
    if failures:
        raise RuntimeError("some runs failed (rerun to retry them): " + "; ".join(failures))
    return results


# ----------------------------------------------------------------------------------- report
def _load_runs(config: ProtocolConfig) -> list[dict[str, Any]]:
    runs = []
    for method in config.methods:
        for seed in range(config.seeds):
            folder = run_dir(config, method, seed)
            if not (folder / "metrics.json").is_file():
                continue
            run = json.loads((folder / "metrics.json").read_text())
            for stage in ("pretrain", "finetune"):
                curve = folder / f"curve_{stage}.jsonl"
                lines = curve.read_text().splitlines() if curve.is_file() else []
                run[f"curve_{stage}"] = [json.loads(line) for line in lines if line]
                run[f"train_log_{stage}"] = read_train_log(folder / f"log_{stage}" / "progress.csv")
            # The fine-tuning curve starts where pretraining left the OOD suite.
            run["curve_finetune"].insert(0, {"steps": 0, "wall_s": 0.0, **run["ood_before"]})
            runs.append(run)
    return runs


TRAIN_LOG_KEYS = (
    "train/critic_loss",
    "train/q_pi",
    "train/q_target_max",
    "train/awac_weight",
    "eval/q_s0",
    "eval/mc_return_s0",
    "train/actor_loss",
    "train/ent_coef",
    "train/feature_loss",
    "train/feature_accuracy",
    "train/phi_spread",
    "rollout/ep_rew_mean",
)


def read_train_log(path: Path) -> dict[str, list[float | None]]:
    """The columns of SB3's ``progress.csv`` that explain training, keyed by name.

    ``steps`` holds ``time/total_timesteps``; a missing value (e.g. the feature loss of SAC, or
    the losses before the first update) is None. A missing file gives an empty dict.
    """
    if not path.is_file():
        return {}
    with path.open(newline="") as f:
        rows = list(csv.DictReader(f))

    def number(text: str | None) -> float | None:
        return float(text) if text not in (None, "") else None

    log: dict[str, list[float | None]] = {
        "steps": [number(row.get("time/total_timesteps")) for row in rows]
    }
    for key in TRAIN_LOG_KEYS:
        if any(row.get(key) for row in rows):
            log[key] = [number(row.get(key)) for row in rows]
    return log


def _mean_std(values: Sequence[float]) -> tuple[float, float]:
    return float(np.mean(values)), float(np.std(values))


def first_reaching(curve: Sequence[dict[str, Any]], success: float = 0.9) -> dict[str, Any] | None:
    """The first evaluation of a learning curve at or above ``success``, or None."""
    for row in curve:
        if row["success_rate"] >= success:
            return row
    return None


def table_markdown(runs: Sequence[dict[str, Any]], methods: Sequence[str]) -> str:
    """Table 1's layout: mean +- std over seeds of reward R and success S (%)."""
    columns = [
        ("source", "Source"),
        ("id", "ID"),
        ("ood_before", "OOD (before)"),
        ("ood_after", "OOD (after)"),
    ]
    header = "| Method | seeds | " + " | ".join(f"{t} R | {t} S (%)" for _, t in columns) + " |"
    lines = [header, "|" + "---|" * (2 + 2 * len(columns))]
    for method in methods:
        mine = [r for r in runs if r["method"] == method]
        if not mine:
            continue
        cells = [METHOD_LABELS[method], str(len(mine))]
        for key, _ in columns:
            r_mean, r_std = _mean_std([r[key]["mean_reward"] for r in mine])
            s_mean, s_std = _mean_std([100 * r[key]["success_rate"] for r in mine])
            cells += [f"{r_mean:.1f} ± {r_std:.1f}", f"{s_mean:.1f} ± {s_std:.1f}"]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def speed_markdown(runs: Sequence[dict[str, Any]], methods: Sequence[str]) -> str:
    """Env steps and wall time to first reach 90% source success, per method (median)."""
    lines = [
        "| Method | runs reaching 90% | median env steps | median wall time (s) |",
        "|---|---|---|---|",
    ]
    for method in methods:
        mine = [r for r in runs if r["method"] == method]
        if not mine:
            continue
        hits = [h for h in (first_reaching(r["curve_pretrain"]) for r in mine) if h]
        steps = f"{np.median([h['steps'] for h in hits]):.0f}" if hits else "-"
        wall = f"{np.median([h['wall_s'] for h in hits]):.0f}" if hits else "-"
        lines.append(f"| {METHOD_LABELS[method]} | {len(hits)}/{len(mine)} | {steps} | {wall} |")
    return "\n".join(lines) + "\n"


def _versions() -> dict[str, str]:
    import gymnasium
    import pybullet  # noqa: F401
    import stable_baselines3
    import torch

    from sb3_repmt import __version__

    return {
        "sb3_repmt": __version__,
        "python": sys.version.split()[0],
        "torch": torch.__version__,
        "stable_baselines3": stable_baselines3.__version__,
        "gymnasium": gymnasium.__version__,
        "numpy": np.__version__,
        "platform": platform.platform(),
        "cpus": str(os.cpu_count()),
    }


def write_report(config: ProtocolConfig, wall_s: float | None = None) -> dict[str, Any]:
    """Write ``results.json``, ``table.md`` and the figures from the finished runs."""
    from sb3_repmt.zoo import model_settings

    out = Path(config.out)
    runs = _load_runs(config)
    results = {
        "config": asdict(config),
        "hyperparameters": {
            m: {
                "pretrain": model_settings(m, conf_dir=config.conf_dir),
                "finetune": model_settings(m, finetune=True, conf_dir=config.conf_dir),
            }
            for m in config.methods
        },
        "versions": _versions(),
        "wall_s_last_call": wall_s,
        "runs": runs,
    }
    _write_json(out / "results.json", results)
    table = table_markdown(runs, config.methods)
    speed = speed_markdown(runs, config.methods)
    (out / "table.md").write_text(
        "## Table 1 layout (mean ± std over seeds; R = episode reward, S = success %)\n\n"
        + table
        + "\n## Time to 90% success on the source suite (pretraining curves)\n\n"
        + speed
    )
    from sb3_repmt import report_figures

    if runs:
        report_figures.learning_curves(runs, config.methods, out / "learning_curves.png")
        report_figures.finetune_curves(runs, config.methods, out / "finetune_curves.png")
        report_figures.ood_trajectories(config, out / "ood_trajectories.png")
        report_figures.training_diagnostics(runs, config.methods, out / "training_log.png")
    report_figures.task_family(out / "task_family.png")
    return results
