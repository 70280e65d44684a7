"""Progress bars: on by default when stdout and stderr are a terminal, off in logs and CI (not a
terminal), and --progress / --no-progress say so explicitly; for train (rl-zoo3's), finetune and
reproduce (one bar over the runs' env steps)."""

from __future__ import annotations

import io
import json
import sys

import pytest

from sb3_repmt import cli
from sb3_repmt.harness.cli import main
from sb3_repmt.harness.protocol import METRICS_KEYS, ProtocolConfig, run_dir, write_json
from sb3_repmt.harness.reproduce import RunsProgress, run_steps


class Terminal(io.StringIO):
    """A stream that says it is a terminal."""

    def isatty(self) -> bool:
        super().isatty()  # ValueError once closed, as a real terminal stream
        return True


def streams(monkeypatch, terminal: bool) -> None:
    """stdout and stderr are a (fake) terminal, or files (a log, a CI job). Called in the test
    itself: pytest puts its own capture back between a fixture and the test."""
    kind = Terminal if terminal else io.StringIO
    monkeypatch.setattr(sys, "stdout", kind())
    monkeypatch.setattr(sys, "stderr", kind())


def test_the_default_is_on_only_when_both_streams_are_a_terminal(monkeypatch):
    assert cli.progress_default([Terminal(), Terminal()])
    assert not cli.progress_default([Terminal(), io.StringIO()])  # stderr to a file
    assert not cli.progress_default([io.StringIO(), io.StringIO()])
    assert not cli.progress_default([object()])  # no isatty at all
    closed = Terminal()
    closed.close()
    assert not cli.progress_default([closed])
    monkeypatch.setattr(cli, "_bars_installed", lambda: False)
    assert not cli.progress_default([Terminal(), Terminal()])  # no tqdm or rich: no bars


def test_an_explicit_choice_wins_and_progress_without_the_bars_is_one_line(monkeypatch):
    monkeypatch.setattr(cli, "progress_default", lambda: True)
    assert cli.show_progress(None) and cli.show_progress(True) and not cli.show_progress(False)
    monkeypatch.setattr(cli, "_bars_installed", lambda: False)
    with pytest.raises(cli.CLIError, match="--progress needs tqdm and rich"):
        cli.show_progress(True)
    assert not cli.show_progress(False)


def test_train_gets_rl_zoos_progress_flag_in_a_terminal(monkeypatch):
    streams(monkeypatch, True)
    base = ["--algo", "sac", "--env", "Pendulum-v1"]
    assert cli.train_progress_argv(base) == [*base, "--progress"]
    assert cli.train_progress_argv([*base, "--no-progress"]) == base  # rl-zoo3 has no such flag
    assert cli.train_progress_argv([*base, "-P"]) == [*base, "-P"]


def test_train_stays_quiet_when_not_a_terminal(monkeypatch):
    streams(monkeypatch, False)
    base = ["--algo", "sac", "--env", "Pendulum-v1"]
    assert cli.train_progress_argv(base) == base
    assert cli.train_progress_argv([*base, "--progress"]) == [*base, "--progress"]


def test_the_train_command_passes_the_progress_default_to_rl_zoo(monkeypatch):
    streams(monkeypatch, True)
    from sb3_repmt import zoo

    seen = []
    monkeypatch.setattr(zoo, "train", seen.append)
    assert main(["train", "--algo", "sac"]) == 0
    assert main(["train", "--algo", "sac", "--no-progress"]) == 0
    assert seen == [["--algo", "sac", "--progress"], ["--algo", "sac"]]


def _reproduce_progress(tmp_path, monkeypatch, *argv):
    """What ``sb3-repmt reproduce --smoke ARGV`` gives the runner as ``progress``."""
    from sb3_repmt.harness import reproduce

    seen = []
    monkeypatch.setattr(reproduce, "run_protocol", lambda config, **kw: seen.append(kw["progress"]))
    assert main(["reproduce", "--out", str(tmp_path), "--smoke", *argv]) == 0
    return seen[0]


def test_reproduce_shows_progress_in_a_terminal(tmp_path, monkeypatch):
    streams(monkeypatch, True)
    assert _reproduce_progress(tmp_path, monkeypatch) is True
    assert _reproduce_progress(tmp_path, monkeypatch, "--no-progress") is False


def test_reproduce_is_quiet_when_not_a_terminal(tmp_path, monkeypatch):
    streams(monkeypatch, False)
    assert _reproduce_progress(tmp_path, monkeypatch) is False
    assert _reproduce_progress(tmp_path, monkeypatch, "--progress") is True


@pytest.fixture(scope="module")
def tiny_model(tmp_path_factory):
    """An untrained SAC of MultiTaskQuad-v0 saved as a zip (no training: finetune's call of
    fine_tune is recorded, not run)."""
    from stable_baselines3 import SAC

    path = tmp_path_factory.mktemp("model") / "sac.zip"
    SAC("MultiInputPolicy", "MultiTaskQuad-v0", policy_kwargs=dict(net_arch=[8]), seed=0).save(path)
    return path


def _finetune_progress(model, tmp_path, monkeypatch, *argv):
    from sb3_repmt.common import finetune

    seen = []
    monkeypatch.setattr(finetune, "fine_tune", lambda *a, **kw: seen.append(kw["progress_bar"]))
    out = str(tmp_path / "ft.zip")
    status = main(["finetune", str(model), "-n", "20", "--learning-starts", "10", "--output", out])
    assert status == 0 and len(seen) == 1
    if argv:  # the same with the explicit flag
        command = ["finetune", str(model), "-n", "20", "--learning-starts", "10", *argv]
        assert main([*command, "--output", out]) == 0
    return seen


def test_finetune_shows_progress_in_a_terminal_unless_told_not_to(
    tiny_model, tmp_path, monkeypatch
):
    streams(monkeypatch, True)
    assert _finetune_progress(tiny_model, tmp_path, monkeypatch, "--no-progress") == [True, False]


def test_finetune_is_quiet_when_not_a_terminal_unless_told_to(tiny_model, tmp_path, monkeypatch):
    streams(monkeypatch, False)
    assert _finetune_progress(tiny_model, tmp_path, monkeypatch, "--progress") == [False, True]


def _config(tmp_path) -> ProtocolConfig:
    return ProtocolConfig.smoke(str(tmp_path), methods=["sac"], seeds=[0, 1, 2])


def test_run_steps_reads_each_runs_stage(tmp_path):
    config = _config(tmp_path)  # 800 pretraining and 400 fine-tuning steps per run
    for seed, progress in ((0, {"stage": "pretrain", "steps": 500}), (1, None), (2, None)):
        run_dir(config, "sac", seed).mkdir(parents=True)
        if progress:
            write_json(run_dir(config, "sac", seed) / "progress.json", progress)
    metrics = {key: {} for key in METRICS_KEYS}
    (run_dir(config, "sac", 2) / "metrics.json").write_text(json.dumps(metrics))
    assert [run_steps(config, "sac", s) for s in (0, 1, 2)] == [500, 0, 1200]
    write_json(run_dir(config, "sac", 1) / "progress.json", {"stage": "finetune", "steps": 100})
    assert run_steps(config, "sac", 1) == 900


def test_the_runs_bar_counts_steps_and_done_runs_and_prints_lines_above_it(tmp_path, capsys):
    config = _config(tmp_path)
    todo = config.runs()
    run_dir(config, "sac", 0).mkdir(parents=True)
    write_json(run_dir(config, "sac", 0) / "progress.json", {"stage": "finetune", "steps": 400})
    (run_dir(config, "sac", 0) / "metrics.json").write_text(
        json.dumps({key: {} for key in METRICS_KEYS})
    )
    screen = io.StringIO()
    bar = RunsProgress(config, todo, enabled=True, file=screen)
    assert bar.bar.total == 3 * 1200 and bar.bar.n == 1200
    assert "1/3 runs done" in screen.getvalue()
    log = bar.wrap(print)
    assert log is not print
    log("done sac seed 0")
    bar.close()
    assert "done sac seed 0" in screen.getvalue() + capsys.readouterr().out
    lines = []
    assert bar.wrap(lines.append) == lines.append  # a caller's own log is left alone


def test_a_disabled_bar_does_nothing(tmp_path):
    config = _config(tmp_path)
    screen = io.StringIO()
    bar = RunsProgress(config, config.runs(), enabled=False, file=screen)
    assert bar.bar is None and bar.wrap(print) is print
    bar.update(force=True)
    bar.close()
    assert screen.getvalue() == ""
    assert RunsProgress(config, [], enabled=True, file=screen).bar is None  # nothing to run
