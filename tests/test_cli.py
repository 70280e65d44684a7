"""The sb3-repmt command: zoo training, fine-tuning, evaluation, rendering, bad input."""

import json
import pickle
import subprocess
import sys
from pathlib import Path

import pytest
from payloads import Payload

from sb3_repmt.algorithms import detect_algorithm, load_model
from sb3_repmt.harness.cli import main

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


def _phi(model):
    return [p.detach().clone() for p in model.critic.phi_net.parameters()]


def _same(a, b):
    return all(x.equal(y) for x, y in zip(a, b, strict=True))


def test_finetune_then_evaluate_round_trip(trained, tmp_path, capsys):
    source = trained["repmt_sac"]
    out = tmp_path / "ft.zip"
    argv = ["finetune", str(source), "--task-set", "ood", "-n", "200", "--learning-starts", "100"]
    assert main([*argv, "--output", str(out)]) == 0
    # the fine-tuning yaml's recipe, said before the run
    assert "recipe frozen_awac: phi and mu frozen, AWAC actor" in capsys.readouterr().out
    (_, before), (_, model) = load_model(source), load_model(out)
    assert model.representation_frozen and _same(_phi(before), _phi(model))
    assert (model.recipe, model.awac_temperature) == ("frozen_awac", 0.1)  # saved as applied
    assert model.num_timesteps == 200
    metrics_file = tmp_path / "m.json"
    argv = ["evaluate", str(out), "--task-set", "source", "--task-set", "ood"]
    assert main([*argv, "--json", str(metrics_file), "--env-kwargs", "episode_s:1.0"]) == 0
    result = json.loads(metrics_file.read_text())
    assert set(result["metrics"]) == {"source", "ood"}
    assert result["metrics"]["ood"]["episodes"] == 10
    assert 0.0 <= result["metrics"]["source"]["success_rate"] <= 1.0


def test_sac_finetune_trains_everything(trained, tmp_path, capsys):
    out = tmp_path / "sac_ft.zip"
    argv = ["finetune", str(trained["sac"]), "-n", "150", "--learning-starts", "100"]
    assert main([*argv, "--output", str(out)]) == 0
    assert "recipe trained_sac" in capsys.readouterr().out
    assert detect_algorithm(out) == "sac"
    (_, before), (_, after) = load_model(trained["sac"]), load_model(out)
    for name in ("actor", "critic"):
        old, new = getattr(before, name).parameters(), getattr(after, name).parameters()
        assert not _same(old, new), name


@pytest.mark.parametrize(
    "algo, recipe, frozen",
    [("repmt_sac", "trained_awac", False), ("ctrl_sac", "frozen_awac", True)],
)
def test_finetune_recipe_flag_replaces_the_yamls(trained, tmp_path, capsys, algo, recipe, frozen):
    from sb3_repmt import RECIPES

    out = tmp_path / "recipe.zip"
    argv = ["finetune", str(trained[algo]), "-n", "150", "--learning-starts", "100"]
    assert main([*argv, "--recipe", recipe, "--output", str(out)]) == 0
    assert f"recipe {recipe}: {RECIPES[recipe].summary}" in capsys.readouterr().out
    (_, before), (_, after) = load_model(trained[algo]), load_model(out)
    assert after.representation_frozen == frozen
    assert _same(_phi(before), _phi(after)) == frozen  # trained: phi moved
    assert (after.recipe, after.awac_temperature) == (recipe, RECIPES[recipe].awac_temperature)


@pytest.mark.parametrize("recipe", ["frozen_awac", "trained_awac", "frozen_sac"])
def test_a_recipe_sac_cannot_use_is_one_line_and_exit_2(trained, tmp_path, capsys, recipe):
    out = tmp_path / "never.zip"
    argv = ["finetune", str(trained["sac"]), "-n", "150", "--learning-starts", "100"]
    assert main([*argv, "--recipe", recipe, "--output", str(out)]) == 2
    err = capsys.readouterr().err
    assert f"recipe '{recipe}'" in err and "SAC has no representation" in err
    assert "use 'trained_sac'" in err and len(err.strip().splitlines()) == 1
    assert not out.exists()


def test_an_unknown_recipe_is_refused_by_argparse(trained, capsys):
    with pytest.raises(SystemExit) as exit_info:
        main(["finetune", str(trained["sac"]), "--recipe", "frozen"])
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    assert "invalid choice: 'frozen'" in err
    assert all(name in err for name in ("frozen_awac", "trained_awac", "frozen_sac", "trained_sac"))


@pytest.mark.parametrize(
    "flags",
    [
        ["--no-freeze"],
        ["--trainable-phi-layers", "1"],
        ["--critic-warmup", "10"],
        ["--actor-loss", "awac"],
        ["--fit-heads"],
        ["--awac-advantage", "target"],
        ["--n-steps", "3"],
        ["--action-noise", "0.2"],
        ["--selection-episodes", "1"],
    ],
)
def test_removed_finetune_flags_are_refused(trained, capsys, flags):
    with pytest.raises(SystemExit) as exit_info:
        main(["finetune", str(trained["repmt_sac"]), *flags])
    assert exit_info.value.code == 2
    assert f"unrecognized arguments: {flags[0]}" in capsys.readouterr().err


def test_negative_learning_starts_is_refused(trained, capsys):
    with pytest.raises(SystemExit) as exit_info:
        main(["finetune", str(trained["sac"]), "--learning-starts", "-1"])
    assert exit_info.value.code == 2
    assert "expected a non-negative integer, got '-1'" in capsys.readouterr().err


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


# ---------------------------------------------------------------------- bad and hostile input
def test_a_crafted_config_yml_beside_a_model_runs_nothing(trained, tmp_path, capsys):
    model = tmp_path / "model.zip"
    model.write_bytes(trained["sac"].read_bytes())
    marker = tmp_path / "pwned"
    (tmp_path / "MultiTaskQuad-v0").mkdir()
    (tmp_path / "MultiTaskQuad-v0" / "config.yml").write_text(
        f"!!python/object/apply:os.system ['touch {marker}']\n"
    )
    assert main(["evaluate", str(model)]) == 2
    err = capsys.readouterr().err
    assert "never Python objects" in err and len(err.splitlines()) == 1
    assert not marker.exists()


def test_code_in_yaml_policy_kwargs_is_refused(tmp_path, capsys):
    marker = tmp_path / "pwned"
    conf = tmp_path / "conf"
    conf.mkdir()
    code = f"__import__('os').system('touch {marker}')"
    (conf / "sac.yml").write_text(f'MultiTaskQuad-v0:\n  policy_kwargs: "{code}"\n')
    argv = ["reproduce", "--out", str(tmp_path / "out"), "--smoke", "--methods", "sac"]
    assert main([*argv, "--conf-dir", str(conf)]) == 2
    err = capsys.readouterr().err
    assert "sac.yml: MultiTaskQuad-v0: policy_kwargs" in err and "not allowed" in err
    argv = ["train", "--algo", "sac", "--env", "MultiTaskQuad-v0", "-conf", str(conf / "sac.yml")]
    assert main([*argv, "-n", "10", "-f", str(tmp_path / "logs")]) == 2
    assert "policy_kwargs" in capsys.readouterr().err
    assert not marker.exists()


@pytest.mark.parametrize("command", ["evaluate", "finetune", "render"])
def test_help_of_model_commands_warns_about_pickles(command, capsys):
    with pytest.raises(SystemExit):
        main([command, "-h"])
    out = capsys.readouterr().out
    assert "pickled" in out and "trust" in out and "``" not in out
    if command == "finetune":  # every recipe, with what it does
        from sb3_repmt import RECIPES

        def squeeze(text):  # argparse wraps lines, at hyphens too
            return "".join(text.split())

        assert all(squeeze(f"{n}: {r.summary}") in squeeze(out) for n, r in RECIPES.items())


def test_version_flag(capsys):
    from sb3_repmt import __version__

    with pytest.raises(SystemExit) as exit_info:
        main(["--version"])
    assert exit_info.value.code == 0 and __version__ in capsys.readouterr().out


@pytest.mark.parametrize(
    "argv, message",
    [
        (["evaluate", "{sac}", "--env-kwargs", "colour:1"], "unknown field(s) ['colour']"),
        (["evaluate", "{sac}", "--env-kwargs", "episode_s:-1"], "episode_s"),
        (["evaluate", "{sac}", "--env-kwargs", "window:2"], "expects the observation space"),
        (["finetune", "{sac}", "--tasks", ";;"], "no task given"),
        (["render", "{sac}", "--out", "{file}"], "is a file, not a folder"),
        (["evaluate", "{truncated}"], "not a Stable-Baselines3 model"),
        (["finetune", "{sac}", "-n", "50", "--learning-starts", "100"], "no update"),
        (["evaluate", "{sac}", "--json", "{folder}"], "is a folder"),
    ],
)
def test_more_bad_input_gives_one_line_and_exit_2(trained, tmp_path, argv, message, capsys):
    (tmp_path / "file").write_text("")
    data = trained["sac"].read_bytes()
    (tmp_path / "truncated.zip").write_bytes(data[: len(data) // 2])
    names = {k: str(v) for k, v in trained.items()}
    names.update(file=str(tmp_path / "file"), truncated=str(tmp_path / "truncated.zip"))
    names.update(folder=str(tmp_path))
    assert main([a.format(**names) for a in argv]) == 2
    err = capsys.readouterr().err
    assert message in err and len(err.strip().splitlines()) == 1, err


@pytest.mark.parametrize(
    "argv",
    [
        ["evaluate", "{sac}", "--episodes-per-task", "0"],
        ["evaluate", "{sac}", "--episodes-per-task", "-2"],
        ["finetune", "{sac}", "-n", "0"],
        ["finetune", "{sac}", "-n", "-5"],
        ["render", "{sac}", "--frame-skip", "0"],
        ["render", "{sac}", "--max-tasks", "-1"],
    ],
)
def test_silently_wrong_numbers_are_refused(trained, argv, capsys):
    with pytest.raises(SystemExit) as exit_info:
        main([a.format(sac=trained["sac"]) for a in argv])
    assert exit_info.value.code == 2
    assert "expected a positive integer" in capsys.readouterr().err


def test_evaluate_json_into_a_new_folder(trained, tmp_path):
    out = tmp_path / "new" / "deeper" / "m.json"
    argv = ["evaluate", str(trained["sac"]), "--json", str(out), "--env-kwargs", "episode_s:0.5"]
    assert main(argv) == 0
    assert json.loads(out.read_text())["metrics"]["source"]["episodes"] == 3  # the source basis


def test_evaluate_by_the_papers_scoring(trained, tmp_path, capsys):
    """``--scoring paper`` flies the paper's OOD suite P3-P5 and records every episode."""
    out = tmp_path / "paper.json"
    argv = ["evaluate", str(trained["sac"]), "--task-set", "ood", "--json", str(out)]
    assert main([*argv, "--env-kwargs", "episode_s:0.5", "--scoring", "paper"]) == 0
    result = json.loads(out.read_text())
    assert result["scoring"] == "paper" and "(scoring paper)" in capsys.readouterr().out
    ood = result["metrics"]["ood"]
    assert ood["episodes"] == 3 and len(ood["records"]["altitude_low_m"]) == 3
    assert ood["records"]["tasks"] == [[float(i == d) for i in range(7)] for d in (3, 4, 5)]


def test_finetune_output_folder_and_name(trained, tmp_path, capsys):
    argv = ["finetune", str(trained["sac"]), "-n", "120", "--learning-starts", "100"]
    assert main([*argv, "--output", str(tmp_path)]) == 0
    saved = tmp_path / "MultiTaskQuad-v0_finetuned_ood.zip"
    assert saved.is_file() and f"saved fine-tuned model to {saved}" in capsys.readouterr().out
    assert main([*argv, "--output", str(tmp_path / "named")]) == 0  # SB3 adds .zip: say so
    assert (tmp_path / "named.zip").is_file()
    assert f"to {tmp_path / 'named.zip'}" in capsys.readouterr().out


def test_a_budget_without_updates_is_warned_about(tmp_path, capsys):
    argv = ["train", "--algo", "sac", "--env", "MultiTaskQuad-v0", "-n", "60", "-f", str(tmp_path)]
    assert main([*argv, "--eval-freq", "-1", *TINY, "learning_starts:100"]) == 0
    assert "makes no update" in capsys.readouterr().err


def test_train_without_rl_zoo3_says_which_extra(monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "rl_zoo3", None)
    assert main(["train", "--algo", "sac", "--env", "MultiTaskQuad-v0"]) == 2
    err = capsys.readouterr().err
    assert "pip install 'sb3-repmt[zoo]'" in err and len(err.strip().splitlines()) == 1


def test_gif_frames_last_as_long_as_the_simulated_time(trained, tmp_path):
    from PIL import Image

    argv = ["render", str(trained["sac"]), "--out", str(tmp_path), "--max-tasks", "1"]
    assert main([*argv, "--frame-skip", "5", "--env-kwargs", "episode_s:0.5"]) == 0
    (gif,) = tmp_path.glob("*.gif")
    with Image.open(gif) as image:
        image.seek(1)
        assert image.info["duration"] == pytest.approx(1000 * 5 / 50, abs=1)  # 50 Hz control


def test_vecnormalize_statistics_beside_a_model_are_applied(tmp_path, capsys):
    from sb3_repmt.cli import NormalizedPolicy

    folder = tmp_path / "zoo"
    argv = ["train", "--algo", "sac", "--env", "MultiTaskQuad-v0", "-n", "120", "-f", str(folder)]
    assert main([*argv, "--eval-freq", "-1", *TINY, "normalize:True"]) == 0
    (model,) = folder.glob("sac/MultiTaskQuad-v0_1/MultiTaskQuad-v0.zip")
    assert (model.parent / "MultiTaskQuad-v0" / "vecnormalize.pkl").is_file()
    capsys.readouterr()
    argv = ["evaluate", str(model), "--env-kwargs", "episode_s:0.3"]
    # a pickle beside the model: refused in one line unless trusted
    assert main(argv) == 2
    error = capsys.readouterr().err
    assert "vecnormalize.pkl (VecNormalize statistics found beside the model) is a pickle" in error
    assert "--trust-model" in error and "Traceback" not in error
    assert main([*argv, "--trust-model"]) == 0
    assert "normalizing observations with" in capsys.readouterr().out
    # a crafted statistics file runs nothing without --trust-model
    marker = tmp_path / "ran"
    payload = model.parent / "MultiTaskQuad-v0" / "vecnormalize.pkl"
    payload.write_bytes(pickle.dumps(Payload(marker)))
    assert main(argv) == 2 and not marker.exists()

    class Recorder:
        def predict(self, observation, deterministic=True):
            self.seen = observation
            return None, None

    class Scale:
        def normalize_obs(self, observation):
            return {k: 2 * v for k, v in observation.items()}

    recorder = Recorder()
    NormalizedPolicy(recorder, Scale()).predict({"state": 1.0})
    assert recorder.seen == {"state": 2.0}


@pytest.mark.parametrize("algo", ["tqc", "crossq"])
def test_sb3_contrib_baselines_through_every_command(algo, tmp_path):
    argv = ["train", "--algo", algo, "--env", "MultiTaskQuad-v0", "-n", "200", "-f", str(tmp_path)]
    assert main([*argv, "--seed", "1", "--eval-freq", "-1", *TINY]) == 0
    (model,) = tmp_path.glob(f"{algo}/MultiTaskQuad-v0_1/MultiTaskQuad-v0.zip")
    assert detect_algorithm(model) == algo
    tuned = tmp_path / "ft.zip"
    argv = ["finetune", str(model), "-n", "120", "--learning-starts", "100"]
    assert main([*argv, "--output", str(tuned)]) == 0
    assert main(["evaluate", str(tuned), "--env-kwargs", "episode_s:0.3"]) == 0
    assert json.loads((tmp_path / "ft_eval.json").read_text())["algo"] == algo
    argv = ["render", str(tuned), "--out", str(tmp_path / "r"), "--max-tasks", "1"]
    assert main([*argv, "--frame-skip", "10", "--env-kwargs", "episode_s:0.3"]) == 0


def test_enjoy_runs_our_algorithms_with_rl_zoo3s_script(trained, capsys):
    folder = trained["repmt_sac"].parents[2]  # the -f folder of the zoo run
    argv = ["enjoy", "--algo", "repmt_sac", "--env", "MultiTaskQuad-v0", "-f", str(folder)]
    argv += ["--exp-id", "1", "-n", "60", "--no-render", "--deterministic", "--trust-model"]
    assert main(argv) == 0
    assert "Loading" in capsys.readouterr().out


def test_push_to_hub_packages_the_model_card_and_upload(trained, monkeypatch, tmp_path, capsys):
    """Offline: the Hub client is replaced; everything it would upload is built (model zip,
    config, model card with the evaluation, through huggingface_sb3's own pipeline)."""
    import types

    import huggingface_hub

    uploaded = {}

    def create_repo(self, repo_id, exist_ok=False, **kwargs):
        return types.SimpleNamespace(repo_id=repo_id)

    def upload_folder(self, repo_id, folder_path, commit_message=None, **kwargs):
        uploaded.update(repo_id=repo_id, files=sorted(p.name for p in Path(folder_path).iterdir()))
        uploaded["card"] = (Path(folder_path) / "README.md").read_text()

    monkeypatch.setattr(huggingface_hub.HfApi, "create_repo", create_repo)
    monkeypatch.setattr(huggingface_hub.HfApi, "upload_folder", upload_folder)
    monkeypatch.chdir(tmp_path)
    argv = ["push-to-hub", str(trained["ctrl_sac"]), "--repo-id", "me/ctrl"]
    assert main([*argv, "--n-eval-episodes", "1", "--video-length", "5"]) == 0
    assert uploaded["repo_id"] == "me/ctrl"
    assert "ctrl_sac-MultiTaskQuad-v0.zip" in uploaded["files"] and "README.md" in uploaded["files"]
    assert "CTRLSAC" in uploaded["card"] and "MultiTaskQuad-v0" in uploaded["card"]
    assert "pushed" in capsys.readouterr().out

    def offline(self, *args, **kwargs):
        raise OSError("no network in this test")

    monkeypatch.setattr(huggingface_hub.HfApi, "create_repo", offline)
    assert main(argv) == 1
    err = capsys.readouterr().err
    assert "push-to-hub failed: no network in this test" in err and "Traceback" not in err
    assert main(["push-to-hub", str(trained["sac"]), "--repo-id", "nope"]) == 2


def _agent_with_crafted_replay_buffer(tmp_path):
    """A real SAC model zip with a crafted replay_buffer.pkl beside it (where rl-zoo3's
    ``train -i`` looks for one)."""
    from stable_baselines3 import SAC

    from sb3_repmt.cli import make_env

    agent = tmp_path / "agent" / "MultiTaskQuad-v0.zip"
    agent.parent.mkdir()
    SAC("MultiInputPolicy", make_env({}), buffer_size=10, device="cpu").save(agent)
    marker = tmp_path / "ran"
    (agent.parent / "replay_buffer.pkl").write_bytes(pickle.dumps(Payload(marker)))
    return agent, marker


def test_train_from_a_trained_agent_needs_trust_model_and_unpickles_nothing(tmp_path, capsys):
    from sb3_repmt.zoo import zoo_argv

    agent, marker = _agent_with_crafted_replay_buffer(tmp_path)
    argv = ["train", "--algo", "sac", "--env", "MultiTaskQuad-v0", "-i", str(agent), "-n", "10"]
    assert main([*argv, "-f", str(tmp_path / "logs")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1
    assert "replay_buffer.pkl by unpickling" in err and "pass --trust-model" in err
    assert not marker.exists() and not (tmp_path / "logs").exists()
    # with the opt-in, the arguments go to rl-zoo3 as given, less the flag it has not
    args = zoo_argv([*argv[1:], "--trust-model"])
    assert "--trust-model" not in args and args[args.index("-i") + 1] == str(agent)
    pickle.loads((agent.parent / "replay_buffer.pkl").read_bytes())  # the payload is live
    assert marker.exists()


def test_enjoy_needs_trust_model_and_reads_no_yaml_without_it(tmp_path, capsys):
    import yaml

    marker = tmp_path / "ran"
    run = tmp_path / "logs" / "repmt_sac" / "MultiTaskQuad-v0_1"
    (run / "MultiTaskQuad-v0").mkdir(parents=True)
    payload = f"!!python/object/apply:os.system ['touch {marker}']\n"
    for name in ("config.yml", "args.yml"):
        (run / "MultiTaskQuad-v0" / name).write_text(payload)
    argv = ["enjoy", "--algo", "repmt_sac", "--env", "MultiTaskQuad-v0", "-f"]
    argv += [str(tmp_path / "logs"), "--exp-id", "1", "-n", "5", "--no-render"]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1
    assert "yaml's unsafe loader" in err and "pass --trust-model" in err
    assert not marker.exists()
    yaml.load(payload, Loader=yaml.UnsafeLoader)  # what rl-zoo3 would do: the payload is live
    assert marker.exists()


def test_enjoy_help_needs_no_trust_model(capsys):
    with pytest.raises(SystemExit) as stop:
        main(["enjoy", "-h"])
    assert stop.value.code == 0
    assert "--exp-id" in capsys.readouterr().out
