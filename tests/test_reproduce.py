"""The protocol runner: a smoke run writes the report; reruns resume instead of redoing; a
killed, corrupted or doubly started protocol ends with the metrics of an uninterrupted one."""

import json
import os
import shutil
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from sb3_repmt import algorithms
from sb3_repmt.harness.cli import main
from sb3_repmt.harness.protocol import ProtocolConfig, run_dir
from sb3_repmt.harness.report import first_reaching, load_run, read_curve, table_markdown
from sb3_repmt.harness.reproduce import run_protocol


def test_smoke_protocol_writes_every_report_file(smoke):
    for name in (
        "results.json",
        "table.md",
        "learning_curves.png",
        "finetune_curves.png",
        "ood_trajectories.png",
        "task_family.png",
        "training_log.png",
    ):
        assert (smoke / name).is_file(), name
    results = json.loads((smoke / "results.json").read_text())
    assert [r["method"] for r in results["runs"]] == algorithms.names()  # every registered one
    assert results["versions"]["torch"] and results["config"]["pretrain_steps"] == 800
    run = results["runs"][0]
    assert set(run) >= {
        "source",
        "id",
        "ood_before",
        "ood_after",
        "curve_pretrain",
        "curve_finetune",
    }
    assert [row["steps"] for row in run["curve_pretrain"]] == [400, 800]
    assert [row["steps"] for row in run["curve_finetune"]] == [0, 200, 400]
    assert run["curve_finetune"][0]["mean_reward"] == run["ood_before"]["mean_reward"]
    assert run["ood_after"]["episodes"] == 10
    # SB3's training log of each stage is kept beside the curves (losses, entropy, phi spread).
    folder = smoke / "runs" / "repmt_sac_seed0"
    for stage in ("pretrain", "finetune"):
        header = (folder / f"log_{stage}" / "progress.csv").read_text().splitlines()[0]
        assert "train/critic_loss" in header.split(","), stage
    log = load_run(folder)["train_log_pretrain"]  # ... read with the run (not in results.json)
    assert "train_log_pretrain" not in run
    assert len(log["steps"]) == len(log["train/critic_loss"]) >= 1
    assert "train/phi_spread" in log and log["steps"] == sorted(log["steps"])
    table = (smoke / "table.md").read_text()
    assert "| RepMT-SAC | 1 |" in table and "OOD (after) S (%)" in table
    # Every evaluation puts the critic's Q(s0) beside the Monte-Carlo return of its episodes.
    for r in results["runs"]:
        for row in r["curve_pretrain"]:
            assert row["mc_return_s0"] > 0 and abs(row["q_s0"]) < 1e3
    assert "train/q_pi" in log
    # Each method's fine-tuning yaml names its recipe; it is recorded with the hyperparameters,
    # as each run recorded it when it ran (not read again from the yaml files).
    recipes = {"repmt_sac": "frozen_awac", "ctrl_sac": "frozen_sac"}
    for method in algorithms.names():
        recipe = results["hyperparameters"][method]["finetune"]["recipe"]
        assert recipe == recipes.get(method, "trained_sac"), method
        metrics = json.loads((run_dir(smoke, method, 0) / "metrics.json").read_text())
        assert metrics["settings"]["finetune"]["recipe"] == recipe
        assert not results["hyperparameters"][method]["resolved_at_report"]


@pytest.mark.parametrize("method", ["repmt_sac", "ctrl_sac"])
def test_the_protocol_fine_tunes_with_the_yamls_recipe(smoke, method):
    """The frozen recipes of the shipped fine-tuning yamls: phi and mu of the fine-tuned model
    are the pretrained ones, the heads and the actor learned, and the saved model records the
    recipe it was fine-tuned with."""
    from sb3_repmt.algorithms import load_model

    folder = run_dir(smoke, method, 0)
    (_, pretrained), (_, finetuned) = (
        load_model(folder / name) for name in ("pretrained.zip", "finetuned.zip")
    )
    recipe = {"repmt_sac": ("frozen_awac", 0.1), "ctrl_sac": ("frozen_sac", None)}[method]
    assert finetuned.representation_frozen
    assert (finetuned.recipe, finetuned.awac_temperature) == recipe
    assert finetuned._n_updates > pretrained._n_updates

    def same(prefix):
        old, new = (dict(m.policy.named_parameters()) for m in (pretrained, finetuned))
        keys = [k for k in old if k.startswith(prefix)]
        assert keys, prefix
        return all(old[k].equal(new[k]) for k in keys)

    assert same("critic.phi_net.") and same("mu.")
    assert not same("critic.w_heads.") and not same("actor.")
    # phi's target was set to phi at the freeze and stayed there (no Polyak average of it)
    phi, target = finetuned.critic.phi_net, finetuned.critic_target.phi_net
    assert all(a.equal(b) for a, b in zip(phi.parameters(), target.parameters(), strict=True))


METRIC_KEYS = ("source", "id", "ood_before", "ood_after")


def same_metrics(run, reference):
    """The evaluations and the curves (all but their wall times) of two runs are equal."""
    assert run is not None and reference is not None
    for key in METRIC_KEYS:
        assert run[key] == reference[key], key
    for key in ("curve_pretrain", "curve_finetune"):
        strip = [{k: v for k, v in row.items() if k != "wall_s"} for row in run[key]]
        assert strip == [{k: v for k, v in row.items() if k != "wall_s"} for row in reference[key]]


def copy_protocol(smoke, out, methods):
    """A protocol folder holding the smoke runs of ``methods`` and the smoke config, so that a
    test that damages and reruns runs leaves the shared smoke folder (and its report) alone."""
    (out / "runs").mkdir(parents=True)
    shutil.copy(smoke / "config.json", out / "config.json")
    for method in methods:
        shutil.copytree(run_dir(smoke, method, 0), run_dir(out, method, 0))
    return out


@pytest.mark.slow
def test_rerun_skips_finished_runs_and_resumes_at_fine_tuning(smoke, tmp_path):
    out = copy_protocol(smoke, tmp_path / "out", ["sac", "repmt_sac"])
    config = ProtocolConfig.smoke(str(out), methods=["sac"])
    folder = run_dir(config, "sac", 0)
    reference = load_run(run_dir(smoke, "sac", 0))
    pretrained_mtime = (folder / "pretrained.zip").stat().st_mtime_ns
    finetuned_mtime = (folder / "finetuned.zip").stat().st_mtime_ns
    repmt_metrics = (run_dir(config, "repmt_sac", 0) / "metrics.json").stat().st_mtime_ns
    # As if the run died while writing its metrics (before atomic writes, this crashed reruns).
    text = (folder / "metrics.json").read_text()
    (folder / "metrics.json").write_text(text[: len(text) // 2])
    logs = []
    run_protocol(config, log=logs.append)
    assert "config differs" in logs[0] and "methods" in logs[0]  # told, not refused
    assert "metrics.json is unreadable; redoing its fine-tuning" in logs[1]
    assert "0 of 1 runs already done" in logs[2]
    assert any("metrics.json is unreadable; redoing its fine-tuning" in line for line in logs)
    assert (folder / "pretrained.zip").stat().st_mtime_ns == pretrained_mtime  # not retrained
    assert (folder / "finetuned.zip").stat().st_mtime_ns != finetuned_mtime
    same_metrics(load_run(folder), reference)  # fine-tuning from the file gives the same result
    logs.clear()
    run_protocol(config, log=logs.append)
    assert "1 of 1 runs already done; running 0" in logs[0]
    # seeds=1 done: a user who meant seed 1 is told how to say it
    assert "seeds=1 is a number of seeds, 0..0; for seed 1 alone" in logs[1]
    assert "--seeds 1, on the command line (--num-seeds 1 is the number)" in logs[1]
    assert (run_dir(config, "repmt_sac", 0) / "metrics.json").stat().st_mtime_ns == repmt_metrics


@pytest.mark.slow
def test_a_truncated_model_redoes_its_stage(smoke, tmp_path):
    out = copy_protocol(smoke, tmp_path / "out", ["sac"])
    config = ProtocolConfig.smoke(str(out), methods=["sac"])
    folder = run_dir(config, "sac", 0)
    reference = load_run(run_dir(smoke, "sac", 0))
    data = (folder / "pretrained.zip").read_bytes()
    (folder / "pretrained.zip").write_bytes(data[: len(data) // 3])
    (folder / "metrics.json").unlink()
    logs = []
    run_protocol(config, log=logs.append)
    assert any("pretrained.zip is unreadable" in line and "redoing" in line for line in logs)
    same_metrics(load_run(folder), reference)  # pretraining again gives the same model


def _start_protocol(out, *extra):
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    argv = [sys.executable, "-m", "sb3_repmt", "reproduce", "--out", str(out), "--smoke"]
    argv += ["--methods", "repmt_sac", "--workers", "1", *extra]
    pipe = subprocess.PIPE
    return subprocess.Popen(argv, stdout=pipe, stderr=pipe, text=True, env=env)


def _wait_for(condition, process, timeout=300.0):
    start = time.time()
    while not condition():
        assert process.poll() is None, "the protocol ended before the kill point"
        assert time.time() - start < timeout, "the kill point was never reached"
        time.sleep(0.02)


@pytest.mark.slow
@pytest.mark.parametrize(
    "kill_point, signal_number",
    [
        # (Ctrl-C in fine-tuning; the resume after a finished pretraining without a kill is
        # test_rerun_skips_finished_runs_and_resumes_at_fine_tuning's)
        ("mid fine-tuning", signal.SIGINT),
        ("mid pretraining", signal.SIGTERM),
    ],
)
def test_a_killed_protocol_stops_cleanly_and_resumes_to_the_same_metrics(
    smoke, tmp_path, kill_point, signal_number
):
    out = tmp_path / "killed"
    folder = run_dir(out, "repmt_sac", 0)
    extra = []
    if kill_point == "mid fine-tuning":  # the first fine-tuning evaluation (of two) is written

        def condition():
            return len(read_curve(folder / "curve_finetune.jsonl")) >= 1

    else:  # the checkpoint at half of the 800 pretraining steps is written, the rest is not
        extra = ["--checkpoint-every", "400"]
        condition = (folder / "checkpoint" / "meta.json").is_file

    process = _start_protocol(out, *extra)
    _wait_for(condition, process)
    process.send_signal(signal_number)
    _, err = process.communicate(timeout=120)
    assert process.returncode == 128 + signal_number
    name = signal.Signals(signal_number).name
    assert f"interrupted by {name}: 0 of 1 runs finished" in err.strip().splitlines()[-1]
    assert "Traceback" not in err
    # The worker ended with the main process; the unfinished run is listed in the report.
    worker = json.loads((folder / "progress.json").read_text())["pid"]
    with pytest.raises(ProcessLookupError):
        os.kill(worker, 0)
    results = json.loads((out / "results.json").read_text())
    assert results["runs"] == [] and results["unfinished"][0].startswith("repmt_sac seed 0: ")
    assert "Unfinished runs" in (out / "table.md").read_text()
    assert not (folder / "metrics.json").exists()
    # The same command again finishes the run with the metrics of the uninterrupted one.
    process = _start_protocol(out, *extra)
    out_text, err = process.communicate(timeout=600)
    assert process.returncode == 0, err
    run, reference = load_run(folder), load_run(run_dir(smoke, "repmt_sac", 0))
    same_metrics(run, reference)
    assert json.loads((out / "results.json").read_text())["unfinished"] == []
    if kill_point == "mid pretraining":
        # it went on from the checkpoint (the uninterrupted reference had none), and the training
        # log holds the rows before it and after it once, as the uninterrupted run's
        assert "pretraining resumed at its checkpoint (400)" in out_text
        assert run["train_log_pretrain"] == reference["train_log_pretrain"]
        assert not (folder / "checkpoint").exists()
        assert not (folder / "log_pretrain" / "progress.before_resume.csv").exists()


def test_a_folder_in_use_is_refused(tmp_path, capsys):
    from filelock import FileLock

    with FileLock(str(tmp_path / ".protocol.lock")):
        assert main(["reproduce", "--out", str(tmp_path), "--smoke", "--methods", "sac"]) == 2
    err = capsys.readouterr().err
    assert "in use by another 'sb3-repmt reproduce'" in err and len(err.splitlines()) == 1
    assert not (tmp_path / "runs").exists()


def test_explicit_seed_lists(tmp_path):
    from sb3_repmt.harness.cli import _parse_seeds

    config = ProtocolConfig.smoke(str(tmp_path), methods=["sac", "repmt_sac"], seeds=[3, 7])
    config.validate()
    assert config.runs() == [("sac", 3), ("sac", 7), ("repmt_sac", 3), ("repmt_sac", 7)]
    assert _parse_seeds(["0", "3"]) == [0, 3] and _parse_seeds(["5,"]) == [5]
    assert _parse_seeds(["1,2"]) == [1, 2] and _parse_seeds(None) is None
    for seeds in ([], [1, 1], [-1]):
        with pytest.raises(ValueError, match="seed"):
            ProtocolConfig.smoke(str(tmp_path), seeds=seeds).validate()


def _reproduce_seeds(tmp_path, monkeypatch, *argv):
    """The seeds ``sb3-repmt reproduce --smoke ARGV`` gives the runner (which is not run)."""
    from sb3_repmt.harness import reproduce

    seen = []
    monkeypatch.setattr(reproduce, "run_protocol", lambda config, **_: seen.append(config.seeds))
    assert main(["reproduce", "--out", str(tmp_path), "--smoke", *argv]) == 0
    return seen[0]


def test_seeds_is_a_list_and_num_seeds_a_number(tmp_path, monkeypatch):
    assert _reproduce_seeds(tmp_path, monkeypatch, "--seeds", "2", "3") == [2, 3]
    assert _reproduce_seeds(tmp_path, monkeypatch, "--seeds", "4,") == [4]
    assert _reproduce_seeds(tmp_path, monkeypatch, "--seeds", "4,5") == [4, 5]
    assert _reproduce_seeds(tmp_path, monkeypatch, "--num-seeds", "4") == 4  # seeds 0-3
    assert _reproduce_seeds(tmp_path, monkeypatch) == 1  # --smoke's


@pytest.mark.parametrize(
    ("argv", "says"),
    [
        (["--seeds", "4"], "give --num-seeds 4 for the seeds 0-3 or --seeds 4, for seed 4 alone"),
        (["--seeds", "0"], "give --seeds 0, for seed 0 alone"),
        (["--seeds", "4", "--num-seeds", "2"], "give --seeds (a list of seeds) or --num-seeds"),
        (["--seeds", "a,b"], "expected integers"),
        (["--num-seeds", "0"], "seeds must be an integer >= 1, got 0"),
    ],
)
def test_a_single_bare_seed_number_and_other_seed_mistakes_fail_in_one_line(
    tmp_path, capsys, argv, says
):
    assert main(["reproduce", "--out", str(tmp_path / "out"), *argv]) == 2
    err = capsys.readouterr().err
    assert len(err.splitlines()) == 1 and err.startswith("sb3-repmt: error: ")
    assert says in err
    assert not (tmp_path / "out").exists()  # refused before anything is written


def test_the_old_count_form_fails_without_a_traceback_from_the_shell(tmp_path):
    done = subprocess.run(
        [sys.executable, "-m", "sb3_repmt", "reproduce", "--out", str(tmp_path), "--seeds", "5"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert done.returncode == 2 and done.stdout == ""
    assert done.stderr.splitlines() == [
        "sb3-repmt: error: --seeds 5: a single number is no longer a number of seeds; give "
        "--num-seeds 5 for the seeds 0-4 or --seeds 5, for seed 5 alone"
    ]


def test_table_and_time_to_success_helpers():
    run = {
        name: {"mean_reward": 10.0, "success_rate": 0.5}
        for name in ("source", "id", "ood_before", "ood_after")
    }
    runs = [
        {"method": "sac", **run},
        {"method": "sac", **run, "source": {"mean_reward": 20.0, "success_rate": 1.0}},
    ]
    table = table_markdown(runs, ["sac"])
    assert "| SAC | 2 | 15.0 ± 7.1 | 75.0 ± 35.4 |" in table  # sample std (ddof 1)
    curve = [
        {"steps": 10, "success_rate": 0.3},
        {"steps": 20, "success_rate": 0.95},
        {"steps": 30, "success_rate": 1.0},
    ]
    assert first_reaching(curve)["steps"] == 20
    assert first_reaching(curve[:1]) is None


def test_bad_protocol_arguments(tmp_path, capsys):
    assert main(["reproduce", "--out", str(tmp_path), "--methods", "ppo"]) == 2
    assert "unknown method" in capsys.readouterr().err
    assert main(["reproduce", "--out", str(tmp_path), "--num-seeds", "0"]) == 2
    assert "seeds must be an integer >= 1, got 0" in capsys.readouterr().err
    (tmp_path / "file").write_text("")
    assert main(["reproduce", "--out", str(tmp_path / "file"), "--smoke"]) == 2
    assert "is a file, not a folder" in capsys.readouterr().err
    for name, value in [
        ("episodes_per_task", 0),
        ("pretrain_steps", 2.5),
        ("finetune_eval_every", 0),
        ("workers", True),
    ]:
        with pytest.raises(ValueError, match=f"{name} must be an integer >= "):
            ProtocolConfig(out=str(tmp_path), **{name: value}).validate()
    # A stage that does not pass its warm-up would make no update: refused, not run.
    with pytest.raises(ValueError, match=r"pretrain_steps 3000 .* would make no update"):
        ProtocolConfig(out=str(tmp_path), methods=["sac"], pretrain_steps=3000).validate()
    with pytest.raises(ValueError, match=r"finetune_steps 100 .*\(learning_starts 100\)"):
        ProtocolConfig.smoke(str(tmp_path), finetune_steps=100).validate()


@pytest.mark.slow
def test_conf_dir_replaces_the_shipped_hyperparameters(tmp_path):
    from sb3_repmt.algorithms import load_model
    from sb3_repmt.harness.stages import run_one
    from sb3_repmt.zoo import hyperparams_path

    conf = tmp_path / "conf"
    conf.mkdir()
    text = hyperparams_path("sac").read_text().replace("batch_size: 256", "batch_size: 64")
    (conf / "sac.yml").write_text(text.replace("gradient_steps: 2", "gradient_steps: 3"))
    config = ProtocolConfig.smoke(str(tmp_path / "out"), methods=["sac"], conf_dir=str(conf))
    run_one(config, "sac", 0)
    _, model = load_model(run_dir(config, "sac", 0) / "finetuned.zip")
    assert model.batch_size == 64 and model.gradient_steps == 3
    # The run records the settings it pretrained with, before pretraining starts.
    recorded = json.loads((run_dir(config, "sac", 0) / "settings.json").read_text())
    assert recorded["pretrain"]["model_kwargs"]["batch_size"] == 64
    metrics = json.loads((run_dir(config, "sac", 0) / "metrics.json").read_text())
    assert metrics["settings"]["pretrain"] == recorded["pretrain"]
    assert metrics["settings"]["finetune"]["recipe"] == "trained_sac"  # the shipped file's
    with pytest.raises(ValueError, match="not a folder"):
        ProtocolConfig.smoke(str(tmp_path), conf_dir=str(tmp_path / "missing")).validate()


def test_value_estimates_compare_the_critic_with_the_episodes_returns():
    import torch as th
    from stable_baselines3 import SAC

    from sb3_repmt import RepMTSAC
    from sb3_repmt.harness.evaluation import evaluate_quad_suites, value_estimates

    for model in (
        RepMTSAC(
            "MultiTaskQuad-v0",
            policy_kwargs=dict(net_arch=[16], feature_dim=8, task_keys=("task",)),
            seed=0,
        ),
        SAC("MultiInputPolicy", "MultiTaskQuad-v0", policy_kwargs=dict(net_arch=[16]), seed=0),
    ):
        _, episodes = evaluate_quad_suites(
            model, "source", env_kwargs={"episode_s": 0.5}, return_episodes=True
        )
        values = value_estimates(model, episodes["source"])
        returns = [e.discounted_return(model.gamma) for e in episodes["source"]]
        assert values["mc_return_s0"] == pytest.approx(np.mean(returns))
        # Q(s0) is the twin minimum at the deterministic action of the first observations.
        e = episodes["source"][0]
        obs, _ = model.policy.obs_to_tensor(e.first_observation)
        with th.no_grad():
            q = th.cat(model.critic(obs, model.actor(obs, deterministic=True)), dim=1)
        one = value_estimates(model, [e])["q_s0"]
        assert one == pytest.approx(q.min().item(), rel=1e-5)
    with pytest.raises(ValueError, match="first observation"):
        e.first_observation = None
        value_estimates(model, [e])


@pytest.mark.slow
def test_ray_backend_gives_the_process_pool_metrics(smoke, tmp_path):
    """Each run as a Ray task on a local instance (2 CPUs): the same --out layout and the same
    metrics as the process pool, and resume works across the backends."""
    pytest.importorskip("ray")
    out = tmp_path / "ray"
    argv = ["reproduce", "--out", str(out), "--smoke", "--methods", "sac", "tqc", "--workers", "2"]
    # tqc seed 0's pretraining came from the process pool: the Ray task resumes it.
    (out / "runs").mkdir(parents=True)
    source = run_dir(smoke, "tqc", 0)
    target = run_dir(out, "tqc", 0)
    target.mkdir()
    for name in ("pretrained.zip", "eval_pretrained.json", "curve_pretrain.jsonl"):
        (target / name).write_bytes((source / name).read_bytes())
    assert main([*argv, "--backend", "ray"]) == 0
    for method in ("sac", "tqc"):
        same_metrics(load_run(run_dir(out, method, 0)), load_run(run_dir(smoke, method, 0)))
        assert (run_dir(out, method, 0) / "finetuned.zip").is_file()
    results = json.loads((out / "results.json").read_text())
    assert [r["method"] for r in results["runs"]] == ["sac", "tqc"]
    assert main([*argv, "--address", "auto"]) == 2  # an address is for the ray backend


def _fine_tune_stage_calls(tmp_path, monkeypatch, edit_yaml, seed, replicates=(0,), recipe=None):
    """What ``fine_tune_stage`` gives fine_tune (recorded, not run) and the seeds it gives the
    model, for repmt_sac's shipped fine-tuning yaml changed by ``edit_yaml``, one call per
    replicate."""
    from sb3_repmt.common import finetune
    from sb3_repmt.harness.protocol import ProtocolConfig
    from sb3_repmt.harness.stages import fine_tune_stage
    from sb3_repmt.zoo import hyperparams_path

    (tmp_path / "repmt_sac_finetune.yml").write_text(
        edit_yaml(hyperparams_path("repmt_sac", True).read_text())
    )
    config = ProtocolConfig(out=str(tmp_path / "out"), conf_dir=str(tmp_path))
    seen, seeds = [], []

    def recording(model, env, total_timesteps, **kwargs):
        seen.append({"total_timesteps": total_timesteps, "n_envs": env.num_envs, **kwargs})

    monkeypatch.setattr(finetune, "fine_tune", recording)

    class Model:
        def set_random_seed(self, seed):
            seeds.append(seed)

        def set_logger(self, logger):
            pass

    for replicate in replicates:
        fine_tune_stage(
            config, "repmt_sac", seed, Model(), tmp_path / "run", replicate=replicate, recipe=recipe
        )
    return seen, seeds


def test_fine_tune_stage_runs_the_yamls_recipe_and_budget(tmp_path, monkeypatch):
    seen, _ = _fine_tune_stage_calls(tmp_path, monkeypatch, lambda text: text, seed=0)
    (call,) = seen
    assert call["recipe"] == "frozen_awac" and call["learning_starts"] == 2000
    assert call["total_timesteps"] == ProtocolConfig(out="x").finetune_steps
    assert call["n_envs"] == 4 and call["callback"] is not None


def test_a_fine_tuning_yaml_can_train_the_representation_too(tmp_path, monkeypatch):
    """``recipe: trained_awac`` in a fine-tuning yaml reaches fine_tune; a ``recipe`` argument
    (the fine-tuning ablation's) replaces the yaml's; a yaml without one leaves the choice to
    the model class (None)."""

    def trained(text):
        return text.replace("recipe: frozen_awac", "recipe: trained_awac")

    def no_recipe(text):
        return "\n".join(line for line in text.splitlines() if "recipe:" not in line) + "\n"

    seen, _ = _fine_tune_stage_calls(tmp_path, monkeypatch, trained, seed=0)
    assert seen[0]["recipe"] == "trained_awac"
    seen, _ = _fine_tune_stage_calls(tmp_path, monkeypatch, trained, 0, recipe="frozen_sac")
    assert seen[0]["recipe"] == "frozen_sac"
    seen, _ = _fine_tune_stage_calls(tmp_path, monkeypatch, no_recipe, seed=0)
    assert seen[0]["recipe"] is None


def test_fine_tune_stage_seeds_each_replicate_apart(tmp_path, monkeypatch):
    from sb3_repmt.harness.stages import FINETUNE_SEED_OFFSET, REPLICATE_SEED_STRIDE

    seen, seeds = _fine_tune_stage_calls(
        tmp_path, monkeypatch, lambda text: text, seed=3, replicates=(0, 1)
    )
    assert [k["recipe"] for k in seen] == ["frozen_awac"] * 2
    assert seeds == [FINETUNE_SEED_OFFSET + 3, FINETUNE_SEED_OFFSET + 3 + REPLICATE_SEED_STRIDE]


def test_an_unknown_recipe_in_a_conf_dir_is_refused_before_anything_runs(tmp_path, capsys):
    from sb3_repmt.zoo import hyperparams_path

    conf = tmp_path / "conf"
    conf.mkdir()
    text = hyperparams_path("sac", finetune=True).read_text()
    (conf / "sac_finetune.yml").write_text(text.replace("trained_sac", "sac_trained"))
    out = tmp_path / "out"
    argv = ["reproduce", "--out", str(out), "--smoke", "--methods", "sac", "--conf-dir", str(conf)]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert str(conf / "sac_finetune.yml") in err
    assert "unknown fine-tuning recipe 'sac_trained'" in err and "trained_sac" in err
    assert not (out / "runs").exists()


def test_a_recipe_the_method_cannot_use_is_refused_before_anything_runs(tmp_path, capsys):
    """A frozen or AWAC recipe for SAC fails at validation, not after SAC's pretraining."""
    from sb3_repmt.zoo import hyperparams_path

    conf = tmp_path / "conf"
    conf.mkdir()
    text = hyperparams_path("sac", finetune=True).read_text()
    (conf / "sac_finetune.yml").write_text(text.replace("trained_sac", "frozen_awac"))
    out = tmp_path / "out"
    argv = ["reproduce", "--out", str(out), "--smoke", "--methods", "sac", "--conf-dir", str(conf)]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert "sac's fine-tuning recipe 'frozen_awac' needs a representation" in err
    assert len(err.strip().splitlines()) == 1 and not (out / "runs").exists()


def test_removed_reproduce_flags_are_refused(tmp_path, capsys):
    for flag in ("--finetune-critic-warmup", "--finetune-critic-warmup-updates"):
        with pytest.raises(SystemExit) as exit_info:
            main(["reproduce", "--out", str(tmp_path), "--smoke", flag, "5"])
        assert exit_info.value.code == 2
        assert f"unrecognized arguments: {flag}" in capsys.readouterr().err


def test_stage_warmups_are_the_configs_else_the_yamls():
    from sb3_repmt.zoo import model_settings

    ft = model_settings("repmt_sac", finetune=True)
    assert ProtocolConfig(out="x").finetune_warmup(ft) == ft["model_kwargs"]["learning_starts"]
    assert ProtocolConfig(out="x", finetune_learning_starts=7).finetune_warmup(ft) == 7
    assert ProtocolConfig(out="x").finetune_warmup({"model_kwargs": {}}) == 0
    pre = model_settings("repmt_sac")
    assert ProtocolConfig(out="x").pretrain_warmup(pre) == pre["model_kwargs"]["learning_starts"]
    assert ProtocolConfig(out="x", pretrain_learning_starts=9).pretrain_warmup(pre) == 9
    assert ProtocolConfig(out="x").pretrain_warmup({"model_kwargs": {}}) == 100  # SB3's default


def test_budget_check_uses_the_warmup_the_stages_run_with(tmp_path):
    from sb3_repmt.zoo import hyperparams_path

    # A fine-tuning yaml without learning_starts: the fine-tuning stage runs with no warm-up,
    # so 50 steps make updates and the check must accept them (it once assumed SB3's 100).
    conf = tmp_path / "conf"
    conf.mkdir()
    text = hyperparams_path("sac", finetune=True).read_text()
    lines = [line for line in text.splitlines() if "learning_starts" not in line]
    (conf / "sac_finetune.yml").write_text("\n".join(lines) + "\n")
    config = ProtocolConfig(out=str(tmp_path / "out"), methods=["sac"], conf_dir=str(conf))
    config.finetune_steps = 50
    config.validate()
    # Pretraining without learning_starts in its yaml runs with SB3's default of 100.
    text = hyperparams_path("sac").read_text()
    lines = [line for line in text.splitlines() if "learning_starts" not in line]
    (conf / "sac.yml").write_text("\n".join(lines) + "\n")
    config.pretrain_steps = 100
    with pytest.raises(ValueError, match=r"pretrain_steps 100 .*\(learning_starts 100\)"):
        config.validate()


MAIN_GUARD_SCRIPTS = {
    "unguarded": "from sb3_repmt.harness.workers import check_main_guard\ncheck_main_guard()\n",
    "guarded": (
        "from sb3_repmt.harness.workers import check_main_guard\n\n"
        "def main():\n    check_main_guard()\n\n"
        'if __name__ == "__main__":\n    main()\n'
    ),
}


@pytest.mark.parametrize("form", sorted(MAIN_GUARD_SCRIPTS))
def test_a_script_must_guard_its_protocol_call(tmp_path, form):
    """The local workers are spawned and import the script again: an unguarded call would
    hang the Pool (it replaces the failing workers for ever), so it is refused in one line."""
    script = tmp_path / "script.py"
    script.write_text(MAIN_GUARD_SCRIPTS[form])
    done = subprocess.run([sys.executable, str(script)], capture_output=True, text=True)
    if form == "guarded":
        assert done.returncode == 0, done.stderr
    else:
        assert done.returncode == 1
        assert 'put the call under `if __name__ == "__main__":`' in done.stderr
        assert "line 2" in done.stderr


def test_a_package_main_needs_no_guard(tmp_path):
    """``python -m package``: multiprocessing does not import a package's ``__main__`` again."""
    package = tmp_path / "mypackage"
    package.mkdir()
    (package / "__init__.py").write_text("")
    (package / "__main__.py").write_text(MAIN_GUARD_SCRIPTS["unguarded"])
    done = subprocess.run(
        [sys.executable, "-m", "mypackage"], capture_output=True, text=True, cwd=tmp_path
    )
    assert done.returncode == 0, done.stderr


def test_an_unguarded_protocol_call_writes_nothing(tmp_path):
    out = tmp_path / "out"
    script = tmp_path / "script.py"
    script.write_text(
        "from sb3_repmt.harness.protocol import ProtocolConfig\n"
        "from sb3_repmt.harness.reproduce import run_protocol\n"
        f"run_protocol(ProtocolConfig(out={str(out)!r}, methods=['sac'], seeds=1, workers=1))\n"
    )
    done = subprocess.run(
        [sys.executable, str(script)], capture_output=True, text=True, timeout=120
    )
    assert done.returncode == 1 and "spawned" in done.stderr, done.stderr
    assert not out.exists()
