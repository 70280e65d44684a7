"""sb3_repmt/harness/same_smokes.py: the comparison of two commits' smoke outputs (the runs
themselves are the script's; here, folders written as they write them)."""

import json

import torch

from sb3_repmt.harness import same_smokes


def _write(folder, value, weight):
    run = folder / "panda" / "runs" / "sac_seed0"
    run.mkdir(parents=True)
    result = {"ood_after": {"success_rate": value}, "wall_s": {"pretrain": 3.0 + value}}
    (run / "result.json").write_text(json.dumps(result))
    (folder / "ablation").mkdir()
    line = {"variant": "shipped", "ood": {"mean_reward": value}, "versions": {"cpu": str(value)}}
    (folder / "ablation" / "results.jsonl").write_text(json.dumps(line) + "\n")
    policy = folder / "policy.pth"
    torch.save({"w": torch.tensor([weight])}, policy)
    import zipfile

    with zipfile.ZipFile(folder / "cli_finetuned.zip", "w") as archive:
        archive.write(policy, "policy.pth")
    metrics = {"metrics": {"ood": {"success_rate": value}}, "model": str(folder)}
    (folder / "cli_eval.json").write_text(json.dumps(metrics))


def test_equal_outputs_are_the_same_but_for_wall_times_versions_and_paths(tmp_path):
    _write(tmp_path / "old", 0.5, 1.0)
    _write(tmp_path / "new", 0.5, 1.0)
    (tmp_path / "new" / "panda" / "runs" / "sac_seed0" / "result.json").write_text(
        json.dumps({"ood_after": {"success_rate": 0.5}, "wall_s": {"pretrain": 99.0}})
    )
    assert set(same_smokes.compare(tmp_path / "old", tmp_path / "new").values()) == {True}


def test_each_part_that_differs_is_named(tmp_path):
    _write(tmp_path / "old", 0.5, 1.0)
    _write(tmp_path / "new", 0.6, 1.0 + 1e-7)
    same = same_smokes.compare(tmp_path / "old", tmp_path / "new")
    assert same == {
        "panda_transfer": False,
        "finetune_ablation": False,
        "cli finetune": False,
        "cli evaluate": False,
    }
