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
    out = tmp_path_factory.mktemp("demo")
    text = run(
        "finetune_ood.py",
        *("--out", str(out), "--pretrain-steps", "400", "--finetune-steps", "200"),
        cwd=out,
    )
    assert "OOD after fine-tuning" in text
    return out


def test_finetune_ood(demo_dir):
    for name in ("pretrained.zip", "finetuned_ood.zip", "ood_before.png", "ood_after.png"):
        assert (demo_dir / name).is_file(), name


def test_finetune_ood_trainable_phi_layers(demo_dir, tmp_path):
    """The demo's --trainable-phi-layers reaches fine_tune: the output layer of phi moved, the
    rest of phi and mu stayed as pretrained, and the saved model keeps the setting (2,400 steps:
    past the fine-tuning yaml's 2,000 steps of warm-up, so that some updates happen)."""
    import torch as th

    from sb3_repmt import RepMTSAC
    from sb3_repmt.common.representation_sac import phi_output_parameters

    pretrained = demo_dir / "pretrained.zip"
    text = run(
        "finetune_ood.py",
        *("--model", str(pretrained), "--out", str(tmp_path), "--finetune-steps", "2400"),
        *("--trainable-phi-layers", "1"),
        cwd=tmp_path,
    )
    assert "fine-tuning w, phi's last 1 layer(s) and the policy" in text
    before = RepMTSAC.load(pretrained, device="cpu")
    after = RepMTSAC.load(tmp_path / "finetuned_ood.zip", device="cpu")
    assert after._trainable_phi_layers == 1 and after._representation_frozen
    n_out = len(phi_output_parameters(after.critic, 1))
    old = list(before.critic.phi_net.parameters())
    new = list(after.critic.phi_net.parameters())
    assert 0 < n_out < len(new)
    assert all(th.equal(a, b) for a, b in zip(old[:-n_out], new[:-n_out], strict=True))
    assert not all(th.equal(a, b) for a, b in zip(old[-n_out:], new[-n_out:], strict=True))
    mu_old, mu_new = before.policy.mu.parameters(), after.policy.mu.parameters()
    assert all(th.equal(a, b) for a, b in zip(mu_old, mu_new, strict=True))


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
