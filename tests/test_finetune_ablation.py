"""sb3_repmt.harness.finetune_ablation (benchmarks/finetune_ablation.py): its variant table, the
data-rich config, old protocol configs, the results table, and a stopped ablation takes its worker
processes with it."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from sb3_repmt.common.recipes import RECIPES
from sb3_repmt.harness import finetune_ablation
from sb3_repmt.harness.finetune_ablation import DATA_SCALE, SHIPPED, VARIANTS, Variant
from sb3_repmt.harness.protocol import ProtocolConfig, run_dir


def test_the_variants_are_no_fine_tuning_the_shipped_recipe_and_every_recipe_with_8x_data():
    assert VARIANTS["pretrained"] == Variant(None)
    assert VARIANTS["shipped"] == Variant(SHIPPED)
    assert VARIANTS["shipped_data8x"] == Variant(SHIPPED, 8)
    for name in RECIPES:
        assert VARIANTS[name] == Variant(name)
        assert VARIANTS[f"{name}_data8x"] == Variant(name, 8)
    # 0.1's names of trained_sac
    assert VARIANTS["no_freeze"] == VARIANTS["trained_sac"]
    assert VARIANTS["no_freeze_data8x"] == VARIANTS["trained_sac_data8x"]
    assert len(VARIANTS) == 2 + 1 + 2 * len(RECIPES) + 2
    for variant in VARIANTS.values():
        assert variant.recipe in (None, SHIPPED, *RECIPES)
        assert variant.data_scale in (1, DATA_SCALE)
    assert DATA_SCALE * 4 == finetune_ablation.DATA_RICH_ENVS


def test_unknown_variant_names_are_refused_with_the_accepted_ones(tmp_path):
    for old in ("critic_warmup", "shipped_select4", "sac", "zeroed"):
        with pytest.raises(ValueError, match=rf"unknown variant '{old}'; accepted: .*'shipped'"):
            finetune_ablation.get_variant(old)
        with pytest.raises(ValueError, match=f"unknown variant '{old}'"):
            finetune_ablation.applies_to(old, "repmt_sac")
    with pytest.raises(SystemExit):
        finetune_ablation.parse_args(
            ["--protocol", str(tmp_path), "--out", str(tmp_path / "o"), "--variants", "low_lr"]
        )


def test_frozen_and_awac_recipes_apply_only_to_methods_with_a_representation():
    for method in ("repmt_sac", "ctrl_sac"):
        assert all(finetune_ablation.applies_to(v, method) for v in VARIANTS)
    for method in ("sac", "tqc", "crossq"):
        usable = {v for v in VARIANTS if finetune_ablation.applies_to(v, method)}
        assert usable == {
            "pretrained",
            "shipped",
            "shipped_data8x",
            "trained_sac",
            "trained_sac_data8x",
            "no_freeze",
            "no_freeze_data8x",
        }


def test_data_rich_config_keeps_the_updates_and_multiplies_the_data(tmp_path):
    from sb3_repmt.zoo import hyperparams_path, model_settings

    config = ProtocolConfig(
        out=str(tmp_path / "p"), finetune_steps=15_000, finetune_eval_every=2_500
    )
    rich = finetune_ablation.data_rich_config(config, "repmt_sac", str(tmp_path / "ab"))
    shipped = model_settings("repmt_sac", finetune=True)
    settings = model_settings("repmt_sac", finetune=True, conf_dir=rich.conf_dir)
    assert shipped["n_envs"] == 4 and settings["n_envs"] == finetune_ablation.DATA_RICH_ENVS
    # everything else of the fine-tuning yaml (the recipe too) is the shipped one
    assert {k: v for k, v in settings.items() if k != "n_envs"} == {
        k: v for k, v in shipped.items() if k != "n_envs"
    }
    starts = shipped["model_kwargs"]["learning_starts"]
    # SB3 trains once per vector step: the same number of training calls after the warm-up
    calls = (config.finetune_steps - starts) // shipped["n_envs"]
    assert (rich.finetune_steps - starts) // settings["n_envs"] == calls
    assert rich.finetune_eval_every == config.finetune_eval_every * 8
    assert rich.pretrain_steps == config.pretrain_steps and rich.seeds == config.seeds
    # a fine-tuning env count that 8x would not bring to 32 would change the updates: refused
    conf = tmp_path / "conf"
    conf.mkdir()
    shipped_text = hyperparams_path("repmt_sac", True).read_text()
    (conf / "repmt_sac_finetune.yml").write_text(shipped_text.replace("n_envs: 4", "n_envs: 3"))
    odd = ProtocolConfig(out=str(tmp_path / "q"), conf_dir=str(conf))
    with pytest.raises(ValueError, match="n_envs 3: 8x its data would not be the 32 envs"):
        finetune_ablation.data_rich_config(odd, "repmt_sac", str(tmp_path / "ab2"))


def _write_config(folder: Path, **extra: object) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    saved = {"out": "elsewhere", "seeds": [0, 1], "finetune_steps": 1000, **extra}
    (folder / "config.json").write_text(json.dumps(saved))
    return folder


def test_load_config_reads_a_moved_folder_and_drops_a_zero_critic_warmup_of_01(tmp_path):
    folder = _write_config(tmp_path / "p")
    config = finetune_ablation.load_config(str(folder))
    assert config.out == str(folder) and config.seed_list() == [0, 1]
    old = _write_config(tmp_path / "old", finetune_critic_warmup=0)
    assert finetune_ablation.load_config(str(old)) == ProtocolConfig(
        out=str(old), seeds=[0, 1], finetune_steps=1000
    )
    warm = _write_config(tmp_path / "warm", finetune_critic_warmup=2500)
    with pytest.raises(ValueError, match=r"finetune_critic_warmup 2500.*a271630"):
        finetune_ablation.load_config(str(warm))
    with pytest.raises(SystemExit):
        finetune_ablation.parse_args(["--protocol", str(warm), "--out", str(tmp_path / "o")])


def _result(reward: float, success: float, rms: float = 0.5) -> dict[str, float]:
    return {"mean_reward": reward, "success_rate": success, "mean_rms_error": rms}


def _row(seed: int, variant: str, suite: float, validation: float, replicate: int = 0) -> dict:
    return {
        "method": "repmt_sac",
        "seed": seed,
        "variant": variant,
        "replicate": replicate,
        "ood_after": _result(suite, suite / 100),
        "ood_validation_after": _result(validation, validation / 100),
    }


def test_table_compares_each_variant_with_the_pretrained_policy_and_the_protocol(tmp_path):
    protocol = _write_config(tmp_path / "p")
    for seed, (before, after) in enumerate([(10.0, 20.0), (30.0, 25.0)]):
        folder = run_dir(str(protocol), "repmt_sac", seed)
        folder.mkdir(parents=True)
        metrics = {"ood_before": _result(before, 0.1), "ood_after": _result(after, 0.2)}
        (folder / "metrics.json").write_text(json.dumps(metrics))
    rows = [
        _row(0, "pretrained", 10.0, 40.0),
        _row(1, "pretrained", 30.0, 50.0),
        _row(0, "trained_awac", 20.0, 45.0),
        _row(0, "trained_awac", 5.0, 35.0, replicate=1),
        _row(1, "trained_awac", 40.0, 60.0),
    ]
    lines = finetune_ablation.table(rows, str(protocol)).splitlines()
    assert lines[0].startswith("| method | fine-tuning | runs | validation R |")
    body = {line.split(" | ")[1]: line for line in lines[2:]}
    assert list(body) == ["(protocol) after", "(protocol) before", "pretrained", "trained_awac"]
    assert body["(protocol) before"] == (
        "| repmt_sac | (protocol) before | 2 | - | - | - | 20.0 ± 14.1 | 10.0 ± 0.0 | - "
        "| 0.500 ± 0.000 | - |"
    )
    # validation: 2 of 3 runs beat the pretrained policy of their seed (reward and success);
    # the suite: 2 of 3 beat the protocol's "OOD before" of their seed (20 > 10, 40 > 30; in
    # success 0.2 and 0.4 against 0.1)
    assert body["trained_awac"] == (
        "| repmt_sac | trained_awac | 3 | 46.7 ± 12.6 | 46.7 ± 12.6 | 2/3 / 2/3 | 21.7 ± 17.6 "
        "| 21.7 ± 17.6 | - | 0.500 ± 0.000 | 2/3 / 2/3 |"
    )
    assert body["pretrained"].endswith("| - |")


def test_table_gives_the_iqm_of_per_task_success_with_its_interval(tmp_path):
    protocol = _write_config(tmp_path / "p")
    rows = [_row(seed, "trained_awac", 50.0, 50.0) for seed in range(4)]
    # 4 runs x 4 tasks: task 0 always solved, task 3 never, tasks 1-2 by half the runs
    for row, middle in zip(rows, [1.0, 1.0, 0.0, 0.0], strict=True):
        row["ood_after"]["task_success"] = [1.0, middle, 1.0 - middle, 0.0]
    lines = finetune_ablation.table(rows, str(protocol)).splitlines()
    assert "| OOD suite S IQM [95% CI] |" in lines[0]
    cell = lines[2].split(" | ")[8]
    iqm, interval = cell.split(" ", 1)
    # the middle 8 of the 16 scores are four 0s and four 100s
    assert float(iqm) == 50.0
    low, high = (float(x) for x in interval.strip("[]").split(", "))
    assert 0.0 <= low < 50.0 < high <= 100.0


def test_todo_runs_skips_what_is_done_and_what_a_method_cannot_use(capsys):
    args = finetune_ablation.argparse.Namespace(
        methods=["repmt_sac", "sac"],
        seeds=[0],
        variants=["pretrained", "frozen_awac"],
        replicates=[1, 0, 1],
    )
    todo = finetune_ablation.todo_runs(args, {("repmt_sac", 0, "frozen_awac", 0)})
    assert todo == [
        ("repmt_sac", 0, "pretrained", 0),
        ("sac", 0, "pretrained", 0),
        ("repmt_sac", 0, "frozen_awac", 1),
    ]
    assert "sac has no representation: frozen_awac skipped" in capsys.readouterr().out


@pytest.mark.slow
def test_a_tiny_ablation_fine_tunes_evaluates_and_a_rerun_skips_what_is_done(
    smoke, tmp_path, capsys
):
    import torch as th

    # a tiny protocol folder: the smoke run's pretrained RepMT-SAC, a 160-step fine-tuning
    protocol = tmp_path / "protocol"
    run = run_dir(str(protocol), "repmt_sac", 0)
    run.mkdir(parents=True)
    for name in ("pretrained.zip", "metrics.json"):
        shutil.copy(run_dir(str(smoke), "repmt_sac", 0) / name, run)
    saved = json.loads((smoke / "config.json").read_text())
    saved.update(methods=["repmt_sac"], seeds=1, finetune_steps=160, finetune_eval_every=80)
    (protocol / "config.json").write_text(json.dumps(saved))
    out = tmp_path / "ablation"
    threads = th.get_num_threads()
    try:  # in this process: spawning workers would take longer than the runs
        rows = [
            finetune_ablation.run_variant(str(protocol), str(out), "repmt_sac", 0, variant)
            for variant in ("pretrained", "shipped")
        ]
    finally:
        th.set_num_threads(threads)
    pretrained, shipped = rows
    assert pretrained["recipe"] is None and pretrained["curve"] == []
    # no fine-tuning: the protocol's "OOD before" of the same model, on the same suite
    metrics = json.loads((run / "metrics.json").read_text())
    assert pretrained["ood_after"]["mean_reward"] == pytest.approx(
        metrics["ood_before"]["mean_reward"]
    )
    assert (shipped["recipe"], shipped["finetune_steps"]) == ("frozen_awac", 160)
    assert [point["steps"] for point in shipped["curve"]] == [80, 160]
    assert shipped["train_log"] and shipped["wall_s"] > 0
    assert set(shipped["ood_validation_after"]) >= {"mean_reward", "success_rate"}
    # the rows are kept: the same command runs nothing and writes the table
    (out / "results.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    finetune_ablation.main(
        ["--protocol", str(protocol), "--out", str(out), "--methods", "repmt_sac"]
    )
    assert capsys.readouterr().out.startswith("2 done, 0 to run")
    table = (out / "table.md").read_text()
    assert "| repmt_sac | shipped | 1 |" in table and "| repmt_sac | pretrained | 1 |" in table
