"""Faults injected into the protocol runner and its runs: a training that diverges (NaN), a
worker killed by SIGKILL (the out-of-memory killer's signal), the whole runner killed by
SIGKILL, a full disk, and many runs on few cores. Each ends with one clear line, keeps what was
finished, and a rerun gives the metrics of an uninterrupted protocol (the ``smoke`` fixture's).
"""

import errno
import json
import os
import pathlib
import signal
import subprocess
import sys
import time

import pytest
import torch as th
from stable_baselines3.common.callbacks import BaseCallback
from test_reproduce import copy_protocol, same_metrics

from sb3_repmt.harness.checkpoint import checkpoint_steps, has_checkpoint
from sb3_repmt.harness.divergence import FiniteCheck, TrainingDiverged, non_finite
from sb3_repmt.harness.protocol import ProtocolConfig, WriteFailed, atomic_write, run_dir
from sb3_repmt.harness.report import load_run
from sb3_repmt.harness.reproduce import run_protocol
from sb3_repmt.harness.stages import run_one
from sb3_repmt.zoo import hyperparams_path


def _pendulum_sac(**kwargs):
    from stable_baselines3 import SAC

    kwargs = {"learning_starts": 50, "policy_kwargs": dict(net_arch=[16]), **kwargs}
    return SAC("MlpPolicy", "Pendulum-v1", seed=0, device="cpu", **kwargs)


class _PoisonAt(BaseCallback):
    """Makes one weight NaN at env step ``step`` (as a diverging gradient step would)."""

    def __init__(self, step):
        super().__init__()
        self.step = step

    def _on_step(self):
        if self.num_timesteps == self.step:
            with th.no_grad():
                next(self.model.critic.parameters())[0, 0] = float("nan")
        return True


@pytest.mark.parametrize("gradient_steps", [1, 3])
def test_finite_check_stops_a_training_within_one_train_call_of_a_nan(gradient_steps):
    model = _pendulum_sac(train_freq=4, gradient_steps=gradient_steps)
    check = FiniteCheck("toy seed 0, pretrain")
    with pytest.raises(TrainingDiverged) as caught, check.guard():
        model.learn(400, callback=[_PoisonAt(150), check])
    message = str(caught.value)
    # The run and the step are named; at most one rollout (train_freq steps) went by.
    assert message.startswith("toy seed 0, pretrain, step ")
    assert 150 <= caught.value.step <= 150 + 4
    assert "\n" not in message
    assert "is NaN or infinite" in message and "the training diverged" in message
    if gradient_steps == 1:  # the check after the train() call saw the NaN it spread
        assert caught.value.__cause__ is None and "training raised" not in message
    else:  # the next gradient step of that call raised first: the guard names it
        assert isinstance(caught.value.__cause__, ValueError)
        assert "(training raised ValueError: Expected parameter" in message


def test_finite_check_reads_the_logged_losses_and_ignores_large_finite_weights():
    model = _pendulum_sac()
    model.learn(60)
    assert non_finite(model) is None
    with th.no_grad():  # so large that a norm of it overflows, yet finite
        next(model.actor.parameters()).fill_(1e30)
    assert non_finite(model) is None
    model.logger.record("train/critic_loss", float("inf"))
    assert non_finite(model) == "the logged train/critic_loss (inf)"
    check = FiniteCheck("toy seed 0, pretrain")
    check.init_callback(model)
    with pytest.raises(TrainingDiverged, match=r"^toy seed 0, pretrain, step 60: the logged"):
        check.check()


def _diverging_conf(tmp_path, method="sac"):
    """A conf_dir whose pretraining learning rate is absurd: the weights are NaN a few gradient
    steps after the warm-up."""
    conf = tmp_path / "conf"
    conf.mkdir()
    text = hyperparams_path(method).read_text()
    lines = [
        "  learning_rate: !!float 1e10" if line.strip().startswith("learning_rate:") else line
        for line in text.splitlines()
    ]
    assert lines != text.splitlines()
    (conf / f"{method}.yml").write_text("\n".join(lines) + "\n")
    return conf


@pytest.mark.slow
def test_a_diverging_run_is_stopped_reported_as_failed_and_keeps_its_last_good_checkpoint(
    tmp_path,
):
    out = tmp_path / "out"
    config = ProtocolConfig.smoke(
        str(out),
        methods=["sac"],
        conf_dir=str(_diverging_conf(tmp_path)),
        checkpoint_every=100,
        workers=1,
    )
    logs = []
    started = time.time()
    with pytest.raises(RuntimeError, match="some runs failed") as caught:
        run_protocol(config, log=logs.append)
    assert time.time() - started < 120  # stopped early, not after the whole budget
    failed = [line for line in logs if line.startswith("FAILED sac seed 0: ")]
    assert len(failed) == 1, logs
    reason = failed[0].removeprefix("FAILED sac seed 0: ")
    assert reason.startswith("TrainingDiverged: sac seed 0, pretrain, step ")
    step = int(reason.split("step ")[1].split(":")[0])
    # the warm-up is 200 steps: the first updates blew it up, and it stopped at once
    assert 200 < step <= 200 + 4 * 4
    assert "is NaN or infinite" in reason and "\n" not in reason
    folder = run_dir(config, "sac", 0)
    checkpoint = folder / "checkpoint"
    assert f"its last good checkpoint (200 steps, finite) is kept in {checkpoint}" in reason
    assert "lower the learning rate (--conf-dir) and rerun" in reason
    assert reason in str(caught.value)
    # The last checkpoint (before any update) is whole and finite; no NaN model was saved.
    assert has_checkpoint(checkpoint) and checkpoint_steps(checkpoint) == 200
    from stable_baselines3 import SAC

    saved = SAC.load(checkpoint / "model.zip", device="cpu")
    assert all(th.isfinite(p).all() for p in saved.policy.parameters())
    for name in ("pretrained.zip", "eval_pretrained.json", "finetuned.zip", "metrics.json"):
        assert not (folder / name).exists(), name
    # The report shows it as failed with its reason, never as numbers.
    results = json.loads((out / "results.json").read_text())
    assert results["runs"] == []
    assert results["unfinished"] == [f"sac seed 0: failed: {reason}"]
    table = (out / "table.md").read_text()
    assert "## Unfinished runs" in table and f"- sac seed 0: failed: {reason}" in table


class _PoisonFineTuning:
    """``fine_tune`` with a callback that makes a weight NaN at fine-tuning step 200."""

    def __init__(self, fine_tune):
        self.fine_tune = fine_tune

    def __call__(self, model, env, steps, callback=None, **kwargs):
        return self.fine_tune(model, env, steps, callback=[*callback, _PoisonAt(200)], **kwargs)


@pytest.mark.slow
def test_a_diverging_fine_tuning_keeps_the_pretrained_model(smoke, tmp_path, monkeypatch):
    import sb3_repmt.common.finetune as finetune

    out = copy_protocol(smoke, tmp_path / "out", ["sac"])
    config = ProtocolConfig.smoke(str(out), methods=["sac"])
    folder = run_dir(config, "sac", 0)
    (folder / "metrics.json").unlink()
    (folder / "finetuned.zip").unlink()
    pretrained = (folder / "pretrained.zip").read_bytes()
    monkeypatch.setattr(finetune, "fine_tune", _PoisonFineTuning(finetune.fine_tune))
    with pytest.raises(TrainingDiverged) as caught:
        run_one(config, "sac", 0)
    message = str(caught.value)
    assert message.startswith("sac seed 0, finetune, step 20")
    assert f"({folder / 'pretrained.zip'} and its evaluation are kept)" in message
    assert (folder / "pretrained.zip").read_bytes() == pretrained
    assert not (folder / "finetuned.zip").exists() and not (folder / "metrics.json").exists()
    monkeypatch.undo()
    run_one(config, "sac", 0)  # the same call without the fault: the uninterrupted metrics
    same_metrics(load_run(folder), load_run(run_dir(smoke, "sac", 0)))


def _start(out, methods, *extra, new_session=False, env=None):
    env = {**os.environ, "OMP_NUM_THREADS": "1", **(env or {})}
    argv = [sys.executable, "-m", "sb3_repmt", "reproduce", "--out", str(out), "--smoke"]
    argv += ["--methods", *methods, *extra]
    pipe = subprocess.PIPE
    return subprocess.Popen(
        argv, stdout=pipe, stderr=pipe, text=True, env=env, start_new_session=new_session
    )


def _wait_for(condition, process, timeout=300.0):
    start = time.time()
    while not condition():
        assert process.poll() is None, f"the protocol ended first: {process.communicate()}"
        assert time.time() - start < timeout, "the fault's moment was never reached"
        time.sleep(0.05)


def _progress(folder):
    try:
        return json.loads((folder / "progress.json").read_text())
    except (OSError, ValueError):
        return None


def _gone(pid, timeout=10.0):
    """Whether process ``pid`` ended (a zombie that no one reaped yet counts as ended)."""
    start = time.time()
    while time.time() - start < timeout:
        try:
            state = pathlib.Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
        except (OSError, IndexError):
            return True
        if state == "Z":
            return True
        time.sleep(0.1)
    return False


@pytest.mark.slow
def test_a_worker_killed_by_sigkill_fails_its_run_alone_and_a_rerun_resumes_it(smoke, tmp_path):
    out = tmp_path / "out"
    argv = (["sac", "repmt_sac"], "--workers", "2", "--checkpoint-every", "400")
    victim, other = run_dir(out, "repmt_sac", 0), run_dir(out, "sac", 0)
    process = _start(out, *argv)
    # both runs are under way, and the victim's checkpoint at 400 steps is written
    _wait_for(lambda: (victim / "checkpoint" / "meta.json").is_file(), process)
    _wait_for(lambda: _progress(other) is not None, process)
    pid = _progress(victim)["pid"]
    os.kill(pid, signal.SIGKILL)  # what the out-of-memory killer does
    out_text, err = process.communicate(timeout=600)
    assert process.returncode == 1, err
    reason = f"its worker (pid {pid}) was killed by signal 9 (SIGKILL, as the out-of-memory"
    assert f"FAILED repmt_sac seed 0: {reason}" in out_text
    assert f"repmt_sac seed 0: {reason}" in err.strip().splitlines()[-1]  # the last line says so
    assert "Traceback" not in err
    # The other run went on and finished as if nothing had happened.
    same_metrics(load_run(other), load_run(run_dir(smoke, "sac", 0)))
    results = json.loads((out / "results.json").read_text())
    assert [r["method"] for r in results["runs"]] == ["sac"]
    assert len(results["unfinished"]) == 1
    assert results["unfinished"][0].startswith(f"repmt_sac seed 0: failed: {reason}")
    assert "repmt_sac seed 0: failed: its worker" in (out / "table.md").read_text()
    # A rerun resumes the killed run from its checkpoint, to the uninterrupted metrics.
    process = _start(out, *argv)
    out_text, err = process.communicate(timeout=600)
    assert process.returncode == 0, err
    assert "1 of 2 runs already done; running 1" in out_text
    assert "repmt_sac seed 0: pretraining resumed at its checkpoint (400)" in out_text
    same_metrics(load_run(victim), load_run(run_dir(smoke, "repmt_sac", 0)))
    assert json.loads((out / "results.json").read_text())["unfinished"] == []


@pytest.mark.slow
def test_on_ray_a_killed_worker_fails_its_run_alone_and_a_rerun_finishes_it(smoke, tmp_path):
    """The same on the Ray backend: no retry behind the user's back, the reason in one line."""
    pytest.importorskip("ray")
    out, scratch = tmp_path / "out", tmp_path / "tmp"
    scratch.mkdir()  # where the Ray tasks run the runs (their progress.json names the pid)
    env = {"TMPDIR": str(scratch), "RAY_TMPDIR": "/tmp"}  # Ray's sockets need a short path
    argv = (["sac", "repmt_sac"], "--workers", "2", "--backend", "ray")

    def progress(method):
        files = list(scratch.glob(f"sb3-repmt-*/runs/{method}_seed0/progress.json"))
        return _progress(files[0].parent) if files else None

    process = _start(out, *argv, env=env)
    _wait_for(lambda: progress("repmt_sac") is not None and progress("sac") is not None, process)
    os.kill(progress("repmt_sac")["pid"], signal.SIGKILL)
    out_text, err = process.communicate(timeout=600)
    assert process.returncode == 1, err
    # (Ray's raylet may print its own warning on the same line, with no newline before ours.)
    failed = [
        line[line.index("FAILED repmt_sac") :]
        for line in out_text.splitlines()
        if "FAILED repmt_sac" in line
    ]
    assert len(failed) == 1 and failed[0].endswith("(its Ray worker process died)"), out_text
    same_metrics(load_run(run_dir(out, "sac", 0)), load_run(run_dir(smoke, "sac", 0)))
    results = json.loads((out / "results.json").read_text())
    assert [r["method"] for r in results["runs"]] == ["sac"]
    assert results["unfinished"] == [f"repmt_sac seed 0: failed: {failed[0].split(': ', 1)[1]}"]
    process = _start(out, *argv, env=env)
    _, err = process.communicate(timeout=600)
    assert process.returncode == 0, err
    same_metrics(load_run(run_dir(out, "repmt_sac", 0)), load_run(run_dir(smoke, "repmt_sac", 0)))


@pytest.mark.slow
@pytest.mark.parametrize("target", ["process group", "runner alone"])
def test_a_runner_killed_by_sigkill_resumes_to_the_same_metrics(smoke, tmp_path, target):
    """SIGKILL cannot be caught: nothing is written at the kill. Killed with its process group
    (a terminal closed, a job scheduler), the workers die with it; killed alone, each worker
    sees its parent gone and ends itself, so no orphan writes on beside the rerun."""
    out = tmp_path / "out"
    argv = (["repmt_sac"], "--workers", "1", "--checkpoint-every", "400")
    folder = run_dir(out, "repmt_sac", 0)
    process = _start(out, *argv, new_session=True)
    _wait_for(lambda: (folder / "checkpoint" / "meta.json").is_file(), process)
    worker = _progress(folder)["pid"]
    if target == "process group":
        os.killpg(process.pid, signal.SIGKILL)
    else:
        process.kill()
    process.communicate(timeout=60)
    assert process.returncode == -signal.SIGKILL
    assert _gone(worker, timeout=10.0), "the worker outlived its runner"
    assert not (folder / "metrics.json").exists()
    process = _start(out, *argv)  # the lock died with the runner: no "in use"
    out_text, err = process.communicate(timeout=600)
    assert process.returncode == 0, err
    assert "pretraining resumed at its checkpoint (400)" in out_text
    run, reference = load_run(folder), load_run(run_dir(smoke, "repmt_sac", 0))
    same_metrics(run, reference)
    assert run["train_log_pretrain"] == reference["train_log_pretrain"]
    assert not list(folder.glob(".*partial*")), "a partial file of the kill was left"


def _full_disk_on(monkeypatch, name, nth=1):
    """``Path.write_text`` writes half of the ``nth`` file called ``name``, then raises
    ENOSPC, as a full disk does; other writes go through."""
    real = pathlib.Path.write_text
    calls = []

    def write_text(self, data, *args, **kwargs):
        if self.name == name:
            calls.append(self)
            if len(calls) == nth:
                real(self, data[: len(data) // 2], *args, **kwargs)
                raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        return real(self, data, *args, **kwargs)

    monkeypatch.setattr(pathlib.Path, "write_text", write_text)
    return calls


def test_a_failed_atomic_write_names_the_path_and_keeps_the_old_file(tmp_path, monkeypatch):
    path = tmp_path / "metrics.json"
    path.write_text('{"old": 1}')
    _full_disk_on(monkeypatch, ".metrics.partial.json")
    with pytest.raises(WriteFailed) as caught:
        atomic_write(path, lambda tmp: tmp.write_text('{"new": 2}'))
    assert caught.value.errno == errno.ENOSPC and isinstance(caught.value, OSError)
    assert str(caught.value).startswith(f"could not write {path} (No space left on device)")
    assert "rerun the same command to resume" in str(caught.value)
    assert path.read_text() == '{"old": 1}'
    assert [p.name for p in tmp_path.iterdir()] == ["metrics.json"]


def test_a_run_that_failed_on_a_full_disk_names_its_folder(tmp_path):
    from sb3_repmt.harness.reproduce import failure_reason

    folder = tmp_path / "runs" / "sac_seed0"
    unnamed = OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))  # an append to a curve, a log
    assert failure_reason(unnamed, folder) == (
        f"OSError: [Errno 28] No space left on device (writing in {folder}): free some space "
        "and rerun the same command to resume"
    )
    named = WriteFailed(errno.ENOSPC, f"could not write {folder / 'metrics.json'} (...)")
    assert failure_reason(named, folder) == f"WriteFailed: {named}"  # says it already
    torch_like = ValueError("Expected parameter loc\ntensor([[nan]])")
    assert failure_reason(torch_like, folder) == "ValueError: Expected parameter loc"


@pytest.mark.slow
def test_a_full_disk_at_a_checkpoint_keeps_the_previous_one_and_a_rerun_resumes(
    smoke, tmp_path, monkeypatch
):
    config = ProtocolConfig.smoke(str(tmp_path / "out"), methods=["sac"], checkpoint_every=200)
    folder = run_dir(config, "sac", 0)
    checkpoint = folder / "checkpoint"
    _full_disk_on(monkeypatch, "state.json", nth=3)  # the checkpoints at 200, 400: the 600th
    with pytest.raises(OSError) as caught:
        run_one(config, "sac", 0)
    assert caught.value.errno == errno.ENOSPC
    message = str(caught.value)
    assert message.startswith(f"could not write {checkpoint} (No space left on device)")
    assert "the previous checkpoint (if any) is kept" in message and "\n" not in message
    assert checkpoint_steps(checkpoint) == 400 and has_checkpoint(checkpoint)
    assert not (folder / ".checkpoint.partial").exists()
    assert not (folder / "pretrained.zip").exists()
    monkeypatch.undo()  # space is freed
    metrics = run_one(config, "sac", 0)
    assert "pretraining resumed at its checkpoint (400)" in metrics["notes"]
    same_metrics(load_run(folder), load_run(run_dir(smoke, "sac", 0)))


@pytest.mark.slow
def test_a_full_disk_at_the_metrics_write_keeps_the_old_metrics(smoke, tmp_path, monkeypatch):
    out = copy_protocol(smoke, tmp_path / "out", ["sac"])
    config = ProtocolConfig.smoke(str(out), methods=["sac"])
    folder = run_dir(config, "sac", 0)
    old = (folder / "metrics.json").read_bytes()
    (folder / "metrics.json").write_bytes(old[: len(old) // 2])  # as a rerun finds it: unreadable
    torn = (folder / "metrics.json").read_bytes()
    _full_disk_on(monkeypatch, ".metrics.partial.json")
    with pytest.raises(OSError, match=f"could not write {folder / 'metrics.json'} \\(No space"):
        run_one(config, "sac", 0)
    assert (folder / "metrics.json").read_bytes() == torn  # the old file, not half a new one
    assert not (folder / ".metrics.partial.json").exists()
    monkeypatch.undo()
    logs = []
    run_protocol(config, log=logs.append)
    assert any("metrics.json is unreadable; redoing its fine-tuning" in line for line in logs)
    same_metrics(load_run(folder), load_run(run_dir(smoke, "sac", 0)))


@pytest.mark.slow
@pytest.mark.load
def test_more_workers_than_cores_and_runs_give_the_same_metrics_once_each(smoke, tmp_path):
    """The reduced load check (benchmarks/fault_load.py runs 20 runs): three runs with eight
    workers on the CI's cores give the smoke fixture's metrics, each run done once."""
    from sb3_repmt.harness.load_check import compare_runs, run_reproduce

    methods = ["sac", "repmt_sac", "tqc"]
    out = tmp_path / "loaded"
    _, stdout, memory = run_reproduce(out, methods, 1, 8)
    runs = [(method, 0) for method in methods]
    assert compare_runs(out, smoke, runs, stdout) == []
    assert memory.peak_processes >= 1 + len(methods)  # the runner and every run's worker
    assert memory.peak_total > memory.peak_process > 0
    # The check itself sees a run done twice, a missing one and a changed evaluation.
    assert compare_runs(out, smoke, runs, stdout + stdout.split("\n", 1)[1]) != []
    folder = run_dir(out, "tqc", 0)
    metrics = json.loads((folder / "metrics.json").read_text())
    metrics["ood_after"]["success_rate"] = 1.5
    (folder / "metrics.json").write_text(json.dumps(metrics))
    assert compare_runs(out, smoke, runs, stdout) == ["tqc seed 0: ood_after differs"]
    (folder / "metrics.json").unlink()
    assert compare_runs(out, smoke, runs, stdout) == [
        f"tqc seed 0: metrics.json missing in {folder}"
    ]
