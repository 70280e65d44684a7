"""The sb3-repmt command: zoo training, fine-tuning, evaluation, rendering, bad input."""

import json
import subprocess
import sys

import pytest

from sb3_repmt.cli import main
from sb3_repmt.evaluation import detect_algorithm, load_model

TINY = ["-params", "learning_starts:50", "buffer_size:2000", "batch_size:32", "n_envs:1"]


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """One tiny zoo run per algorithm: {algo: path of the final model}."""
    root = tmp_path_factory.mktemp("zoo")
    models = {}
    for algo in ("repmt_sac", "ctrl_sac", "sac"):
        folder = root / algo
        argv = ["train", "--algo", algo, "--env", "MultiTaskQuad-v0", "-n", "300", "-f"]
        argv += [str(folder), "--seed", "1", "--eval-freq", "-1", *TINY]
        assert main(argv) == 0
        (model,) = folder.glob(f"{algo}/MultiTaskQuad-v0_1/MultiTaskQuad-v0.zip")
        models[algo] = model
    return models


def test_zoo_trains_each_algorithm_from_the_shipped_yaml(trained):
    for algo, path in trained.items():
        assert detect_algorithm(path) == algo
        config = path.parent / "MultiTaskQuad-v0" / "config.yml"
        text = config.read_text()
        assert "task_set" in text  # the shipped yaml's env_kwargs reached the run


def test_params_overrides_reach_the_model(trained):
    _, model = load_model(trained["repmt_sac"])
    assert model.batch_size == 32 and model.learning_starts == 50
    assert model.num_timesteps == 300


def test_finetune_then_evaluate_round_trip(trained, tmp_path):
    source = trained["repmt_sac"]
    out = tmp_path / "ft.zip"
    argv = ["finetune", str(source), "--task-set", "ood", "-n", "200", "--learning-starts", "100"]
    assert main([*argv, "--output", str(out)]) == 0
    _, model = load_model(out)
    assert model.representation_frozen
    metrics_file = tmp_path / "m.json"
    argv = ["evaluate", str(out), "--task-set", "source", "--task-set", "ood"]
    assert main([*argv, "--json", str(metrics_file), "--env-kwargs", "episode_s:1.0"]) == 0
    result = json.loads(metrics_file.read_text())
    assert set(result["metrics"]) == {"source", "ood"}
    assert result["metrics"]["ood"]["episodes"] == 10
    assert 0.0 <= result["metrics"]["source"]["success_rate"] <= 1.0


def test_sac_finetune_trains_everything(trained, tmp_path):
    out = tmp_path / "sac_ft.zip"
    argv = ["finetune", str(trained["sac"]), "-n", "150", "--learning-starts", "100"]
    assert main([*argv, "--output", str(out)]) == 0
    assert detect_algorithm(out) == "sac"


def test_finetune_critic_warmup_keeps_the_actor(trained, tmp_path):
    out = tmp_path / "warm.zip"
    argv = ["finetune", str(trained["ctrl_sac"]), "-n", "150", "--learning-starts", "100"]
    assert main([*argv, "--critic-warmup", "1000", "--output", str(out)]) == 0
    (_, before), (_, after) = load_model(trained["ctrl_sac"]), load_model(out)
    actor = zip(before.actor.parameters(), after.actor.parameters(), strict=True)
    assert all(a.equal(b) for a, b in actor)
    critic = zip(before.critic.parameters(), after.critic.parameters(), strict=True)
    assert not all(a.equal(b) for a, b in critic)


def test_finetune_adaptation_options(trained, tmp_path, capsys):
    # The shipped yaml's options for repmt_sac (head fit, AWAC) and the flags that override them.
    out = tmp_path / "awac.zip"
    argv = ["finetune", str(trained["ctrl_sac"]), "-n", "150", "--learning-starts", "100"]
    assert main([*argv, "--actor-loss", "awac", "--fit-heads", "--output", str(out)]) == 0
    _, model = load_model(out)
    assert model.actor_loss == "sac"  # the model's own setting is restored after fine-tuning
    assert model.head_fit_report["n_transitions"] >= 100  # fitted on the warm-up transitions
    assert main(["finetune", str(trained["sac"]), "--fit-heads", "-n", "10"]) == 2
    assert "apply to repmt_sac and ctrl_sac" in capsys.readouterr().err


def test_negative_critic_warmup_is_refused(trained, capsys):
    with pytest.raises(SystemExit) as exit_info:
        main(["finetune", str(trained["sac"]), "--critic-warmup", "-1"])
    assert exit_info.value.code == 2
    assert "expected a non-negative integer" in capsys.readouterr().err


def test_user_tasks_finetune(trained, tmp_path):
    out = tmp_path / "user.zip"
    tasks = "0,0.5,0.5,0,0,0,0;0,0,0,0.3,0,0,0"
    argv = ["finetune", str(trained["ctrl_sac"]), "--tasks", tasks, "-n", "120"]
    assert main([*argv, "--learning-starts", "100", "--output", str(out)]) == 0


def test_render_writes_gif_and_plot(trained, tmp_path):
    argv = ["render", str(trained["sac"]), "--out", str(tmp_path), "--max-tasks", "1"]
    assert main([*argv, "--frame-skip", "10", "--env-kwargs", "episode_s:1.0"]) == 0
    assert list(tmp_path.glob("*.gif")) and list(tmp_path.glob("*_paths.png"))


@pytest.mark.parametrize(
    "argv, message",
    [
        (["evaluate", "missing.zip"], "does not exist"),
        (["evaluate", "{sac}", "--task-set", "hard"], "unknown task_set"),
        (["finetune", "{sac}", "--tasks", "1,2"], "7 comma-separated"),
        (["train", "--algo", "sac", "--env", "MultiTaskQuad-v0", "-i", "{repmt_sac}"], "not sac"),
    ],
)
def test_bad_input_gives_one_line_and_exit_2(trained, argv, message, capsys):
    argv = [a.format(**{k: str(v) for k, v in trained.items()}) for a in argv]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err


def test_not_a_model_file(tmp_path, capsys):
    bad = tmp_path / "bad.zip"
    bad.write_text("hello")
    assert main(["evaluate", str(bad)]) == 2
    assert "not a Stable-Baselines3 model" in capsys.readouterr().err


def test_unknown_algorithm_and_module_entry_point():
    out = subprocess.run(
        [sys.executable, "-m", "sb3_repmt", "train", "--algo", "nope", "--env", "MultiTaskQuad-v0"],
        capture_output=True,
        text=True,
    )
    assert out.returncode != 0
    assert "invalid choice" in out.stderr and "repmt_sac" in out.stderr
    assert "Traceback" not in out.stderr
