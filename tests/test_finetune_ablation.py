"""benchmarks/finetune_ablation.py: what each variant changes, and a stopped ablation takes its
worker processes with it."""

from __future__ import annotations

import inspect
import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from sb3_repmt import RepMTSAC
from sb3_repmt.common.finetune import fine_tune

SCRIPT = Path(__file__).resolve().parents[1] / "benchmarks" / "finetune_ablation.py"
sys.path.insert(0, str(SCRIPT.parent))
import finetune_ablation  # noqa: E402


def test_every_variant_passes_only_arguments_of_fine_tune():
    accepted = set(inspect.signature(fine_tune).parameters)
    for variant in finetune_ablation.VARIANTS:
        for method in ("repmt_sac", "ctrl_sac", "sac"):
            overrides = finetune_ablation.variant_overrides(variant, method)
            assert set(overrides) <= accepted, (variant, method, overrides)
    assert finetune_ablation.variant_overrides("shipped", "repmt_sac") == {}
    assert finetune_ablation.variant_overrides("pretrained", "repmt_sac") == {}
    with pytest.raises(ValueError, match="unknown variant 'nope'; accepted"):
        finetune_ablation.variant_overrides("nope", "repmt_sac")


def test_awac_t01_target_is_repmt_sacs_fine_tuning_default_for_any_method():
    # The variant gives CTRL-SAC RepMT-SAC's recipe: it must stay equal to that default.
    for method in ("repmt_sac", "ctrl_sac"):
        overrides = finetune_ablation.variant_overrides("awac_t01_target", method)
        assert overrides == RepMTSAC.fine_tune_defaults
    # Plain SAC has no representation options: nothing of the recipe applies.
    assert finetune_ablation.variant_overrides("awac_t01_target", "sac") == {}
    # Other variants keep their own meaning.
    assert finetune_ablation.variant_overrides("shipped_target_adv", "ctrl_sac") == {
        "awac_advantage": "target"
    }
    assert finetune_ablation.variant_overrides("shipped_q_adv_t003", "repmt_sac") == {
        "awac_advantage": "q",
        "awac_temperature": 0.03,
    }
    assert finetune_ablation.variant_overrides("output_layer_sac_data8x", "repmt_sac") == {
        "actor_loss": "sac",
        "fit_heads": False,
        "trainable_phi_layers": 1,
    }
    assert finetune_ablation.variant_overrides("shipped_noise03", "repmt_sac") == {
        "action_noise": 0.3
    }
    assert finetune_ablation.variant_overrides("shipped_q_adv_noise03", "sac") == {
        "action_noise": 0.3
    }
    assert finetune_ablation.variant_overrides("shipped_q_adv_noise005", "repmt_sac") == {
        "action_noise": 0.05,
        "awac_advantage": "q",
    }
    assert finetune_ablation.variant_overrides("shipped_select4", "repmt_sac") == {
        "selection_episodes": 4
    }
    assert finetune_ablation.variant_overrides("shipped_nstep_select4", "repmt_sac") == {
        "n_steps": 5,
        "awac_advantage": "target",
        "selection_episodes": 4,
    }
    assert finetune_ablation.variant_overrides("shipped_unfrozen_select4", "repmt_sac") == {
        "freeze": False,
        "selection_episodes": 4,
    }
    assert finetune_ablation.variant_overrides("shipped_select4_warm", "repmt_sac") == {
        "selection_episodes": 4,
        "selection_warmup": True,
    }
    for variant in ("shipped_unfrozen_td_only", "shipped_unfrozen_contrastive_only"):
        assert finetune_ablation.variant_overrides(variant, "repmt_sac") == {"freeze": False}
    assert finetune_ablation.variant_overrides("shipped_output_layer", "repmt_sac") == {
        "trainable_phi_layers": 1
    }
    assert finetune_ablation.variant_overrides("zeroed_shipped", "repmt_sac") == {}
    assert finetune_ablation.variant_overrides("low_lr", "repmt_sac", low_lr=3e-5) == {
        "actor_loss": "sac",
        "fit_heads": False,
        "learning_rate": 3e-5,
    }


def test_zeroed_variants_zero_the_task_coefficients_no_source_task_uses():
    """The source tasks P_0..P_2 are one-hot in coefficients 0-2: 3-6 are never seen."""
    model = RepMTSAC("RepMTPolicy", "MultiTaskQuad-v0", learning_starts=10)
    report = finetune_ablation.zero_pretraining_unseen_inputs(model, "repmt_sac", None)
    assert report["unseen"] == {"task": [3, 4, 5, 6]}
    assert report["zeroed"]["actor.latent_pi.0"] == 4
    assert len(report["zeroed"]) == 5  # the actor, two heads, two target heads
    assert model.actor.latent_pi[0].weight[:, -4:].abs().sum() == 0


def test_data_rich_variant_keeps_the_updates_and_multiplies_the_data(tmp_path):
    from sb3_repmt.reproduce import ProtocolConfig
    from sb3_repmt.zoo import hyperparams_path, model_settings

    config = ProtocolConfig(
        out=str(tmp_path / "p"), finetune_steps=15_000, finetune_eval_every=2_500
    )
    rich = finetune_ablation.data_rich_config(config, "repmt_sac", str(tmp_path / "ab"))
    shipped = model_settings("repmt_sac", finetune=True)
    settings = model_settings("repmt_sac", finetune=True, conf_dir=rich.conf_dir)
    assert shipped["n_envs"] == 4 and settings["n_envs"] == finetune_ablation.DATA_RICH_ENVS
    # everything else of the fine-tuning yaml is the shipped one
    assert {k: v for k, v in settings.items() if k != "n_envs"} == {
        k: v for k, v in shipped.items() if k != "n_envs"
    }
    starts = shipped["model_kwargs"]["learning_starts"]
    # SB3 trains once per vector step: the same number of training calls after the warm-up
    calls = (config.finetune_steps - starts) // shipped["n_envs"]
    assert (rich.finetune_steps - starts) // settings["n_envs"] == calls
    assert rich.finetune_eval_every == config.finetune_eval_every * 8
    assert rich.pretrain_steps == config.pretrain_steps and rich.seeds == config.seeds
    # a fine-tuning env count that does not divide 32 would change the updates: refused
    conf = tmp_path / "conf"
    conf.mkdir()
    shipped_text = hyperparams_path("repmt_sac", True).read_text()
    (conf / "repmt_sac_finetune.yml").write_text(shipped_text.replace("n_envs: 4", "n_envs: 3"))
    odd = ProtocolConfig(out=str(tmp_path / "q"), conf_dir=str(conf))
    with pytest.raises(ValueError, match="n_envs 3, which does not divide 32"):
        finetune_ablation.data_rich_config(odd, "repmt_sac", str(tmp_path / "ab2"))


def _children(pid: int) -> list[int]:
    """Every descendant of ``pid`` (Linux /proc)."""
    found: list[int] = []
    for task in Path(f"/proc/{pid}/task").glob("*"):
        children = (task / "children").read_text().split()
        for child in map(int, children):
            found += [child, *_children(child)]
    return found


def _alive(pid: int) -> bool:
    stat = Path(f"/proc/{pid}/stat")
    try:
        return stat.read_text().split(")")[-1].split()[0] != "Z"
    except OSError:
        return False


@pytest.mark.skipif(not Path("/proc/self/task").is_dir(), reason="needs Linux /proc")
def test_sigterm_stops_the_workers_and_a_rerun_resumes(smoke, tmp_path):
    out = tmp_path / "ablation"
    command = [
        sys.executable,
        str(SCRIPT),
        "--protocol",
        str(smoke),
        "--out",
        str(out),
        "--methods",
        "repmt_sac",
        "--variants",
        "pretrained",
        "shipped",
        "--workers",
        "1",
    ]
    process = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 300
    # The second run (fine-tuning) has started once its folder exists.
    while not (out / "runs" / "repmt_sac_seed0_shipped").is_dir():
        assert process.poll() is None, process.communicate()
        assert time.time() < deadline, "the fine-tuning run did not start"
        time.sleep(0.2)
    workers = _children(process.pid)
    assert workers
    process.send_signal(signal.SIGTERM)
    _, err = process.communicate(timeout=60)
    assert process.returncode == 128 + signal.SIGTERM, err
    assert "interrupted by SIGTERM: 1 of 2 runs finished" in err
    assert "Traceback" not in err
    deadline = time.time() + 20
    while any(map(_alive, workers)) and time.time() < deadline:
        time.sleep(0.2)
    assert not [pid for pid in workers if _alive(pid)], "a worker outlived the ablation"
    # The finished run is kept; the same command runs only the interrupted one.
    rows = [json.loads(line) for line in (out / "results.jsonl").read_text().splitlines()]
    assert [r["variant"] for r in rows] == ["pretrained"]
    finished = subprocess.run(command, capture_output=True, text=True, timeout=600)
    assert finished.returncode == 0, finished.stderr
    assert finished.stdout.startswith("1 done, 1 to run")
    rows = [json.loads(line) for line in (out / "results.jsonl").read_text().splitlines()]
    assert [r["variant"] for r in rows] == ["pretrained", "shipped"]
