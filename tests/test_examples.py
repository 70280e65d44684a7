"""Every example runs end to end with a tiny budget, so none of them rots."""

import os
import subprocess
import sys
from pathlib import Path

import pytest

EXAMPLES = Path(__file__).resolve().parent.parent / "examples"


def run(script: str, *args: str, cwd: Path) -> str:
    # One torch thread, as the other tests: with two OpenMP threads per process, an example
    # that runs while anything else uses the other core spends minutes waiting on its threads.
    result = subprocess.run(
        [sys.executable, str(EXAMPLES / script), *args],
        capture_output=True,
        text=True,
        cwd=cwd,
        timeout=300,
        env={**os.environ, "OMP_NUM_THREADS": "1"},
    )
    assert result.returncode == 0, result.stderr[-3000:]
    return result.stdout


@pytest.mark.slow
def test_controller_demo(tmp_path):
    out = run("controller_demo.py", "--out", str(tmp_path), cwd=tmp_path)
    assert "thrust_rates   source       3     100%" in out
    assert (tmp_path / "controller_ood.png").is_file()


def test_quickstart(tmp_path):
    out = run("quickstart.py", "--steps", "300", cwd=tmp_path)
    assert "source" in out and "id" in out
    assert (tmp_path / "repmt_sac_quickstart.zip").is_file()


@pytest.fixture(scope="module")
def demo_dir(tmp_path_factory):
    from sb3_repmt import RECIPES

    out = tmp_path_factory.mktemp("demo")
    text = run(
        "finetune_ood.py",
        *("--out", str(out), "--from-scratch", "--pretrain-steps", "400"),
        *("--finetune-steps", "200"),
        cwd=out,
    )
    assert "OOD after fine-tuning" in text
    # the fine-tuning yaml's recipe by default
    assert f"fine-tuning on OOD tasks for 200 steps ({RECIPES['frozen_awac'].summary})" in text
    return out


@pytest.mark.slow
def test_finetune_ood(demo_dir):
    from sb3_repmt import RepMTSAC

    for name in ("pretrained.zip", "finetuned_ood.zip", "ood_before.png", "ood_after.png"):
        assert (demo_dir / name).is_file(), name
    # pretrained with the shipped settings (RepMTSAC.from_hyperparams): repmt_sac.yml's
    model = RepMTSAC.load(demo_dir / "pretrained.zip", device="cpu")
    assert model.gamma == 0.98 and model.n_envs == 4 and model.policy.net_arch == [128, 128]
    assert model.num_timesteps == 400


@pytest.mark.slow
def test_finetune_ood_recipe(demo_dir, tmp_path):
    """The demo's --recipe reaches fine_tune: with trained_awac, phi and mu move and the saved
    model is not frozen (2,400 steps: past the fine-tuning yaml's 2,000 steps of warm-up, so
    that some updates happen)."""
    import torch as th

    from sb3_repmt import RECIPES, RepMTSAC

    pretrained = demo_dir / "pretrained.zip"
    text = run(
        "finetune_ood.py",
        *("--model", str(pretrained), "--out", str(tmp_path), "--finetune-steps", "2400"),
        *("--recipe", "trained_awac"),
        cwd=tmp_path,
    )
    assert f"({RECIPES['trained_awac'].summary})" in text
    before = RepMTSAC.load(pretrained, device="cpu")
    after = RepMTSAC.load(tmp_path / "finetuned_ood.zip", device="cpu")
    assert not after.representation_frozen and after.awac_temperature == 0.1  # trained_awac
    for name in ("critic", "mu", "actor"):
        old = getattr(before.policy, name).parameters()
        new = getattr(after.policy, name).parameters()
        assert not all(th.equal(a, b) for a, b in zip(old, new, strict=True)), name
    old, new = before.critic.phi_net.parameters(), after.critic.phi_net.parameters()
    assert not all(th.equal(a, b) for a, b in zip(old, new, strict=True))


@pytest.mark.slow
def test_finetune_ood_starts_from_a_committed_model_by_default(tmp_path):
    """Without --from-scratch or --model the demo fine-tunes the committed model of its seed
    (here at a tiny budget, so the results page's numbers are not printed beside), and prints
    no progress bar when its output is not a terminal."""
    text = run("finetune_ood.py", "--seed", "1", "--finetune-steps", "200", cwd=tmp_path)
    committed = "docs/results/phi_trained_250k/runs/repmt_sac_seed1/pretrained.zip"
    assert f"loading {EXAMPLES.parent / committed}" in text
    assert "OOD after fine-tuning" in text and "results page" not in text
    assert "it/s" not in text and "━" not in text  # (tqdm's and rich's bars)
    assert (tmp_path / "demo_output" / "finetuned_ood.zip").is_file()
    assert not (tmp_path / "demo_output" / "pretrained.zip").exists()  # nothing pretrained


def test_finetune_ood_names_the_committed_seeds_for_another(tmp_path):
    result = subprocess.run(
        [sys.executable, str(EXAMPLES / "finetune_ood.py"), "--seed", "7"],
        capture_output=True,
        text=True,
        cwd=tmp_path,
        timeout=120,
    )
    assert result.returncode == 1
    assert "no committed model of seed 7 (seeds 0-4 are committed)" in result.stderr
    assert "Traceback" not in result.stderr


def test_finetune_ood_refuses_an_unknown_recipe(tmp_path):
    result = subprocess.run(
        [sys.executable, str(EXAMPLES / "finetune_ood.py"), "--recipe", "frozen"],
        capture_output=True,
        text=True,
        cwd=tmp_path,
        timeout=120,
    )
    assert result.returncode == 2 and "invalid choice: 'frozen'" in result.stderr
    assert not (tmp_path / "demo_output").exists()  # refused before anything was written


@pytest.mark.slow
def test_custom_trajectory(demo_dir):
    model = demo_dir / "pretrained.zip"
    out = run(
        "custom_trajectory.py",
        "--model",
        str(model),
        "--steps",
        "200",
        "--out",
        str(demo_dir),
        cwd=demo_dir,
    )
    assert "fitted coefficients" in out and "fine-tuned" in out
    assert (demo_dir / "custom_trajectory.png").is_file()


def test_what_the_readme_says_the_demo_prints_is_the_committed_results_of_seeds_0_to_3():
    """The README's ranges for the demo on seeds 0-3 are the ranges (min-max, in %) of the
    committed protocol results the demo repeats (its per-seed numbers were measured equal)."""
    import json
    import re

    root = EXAMPLES.parent
    runs = root / "docs" / "results" / "phi_trained_250k" / "runs"
    metrics = [
        json.loads((runs / f"repmt_sac_seed{k}" / "metrics.json").read_text()) for k in range(4)
    ]

    def span(key: str) -> str:
        values = sorted(round(100 * m[key]["success_rate"]) for m in metrics)
        return f"{values[0]}%" if values[0] == values[-1] else f"{values[0]}-{values[-1]}%"

    text = " ".join((root / "README.md").read_text().split())
    said = re.search(
        r"print source (\S+), in-distribution (\S+), OOD (\S+) zero-shot and (\S+) after", text
    )
    assert said is not None
    assert said.groups() == tuple(span(k) for k in ("source", "id", "ood_before", "ood_after"))
