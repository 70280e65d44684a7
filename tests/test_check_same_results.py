"""sb3_repmt.harness.same_results (benchmarks/check_same_results.py): the comparison (not its
git worktrees or subprocesses)."""

import copy

import pytest
import torch


@pytest.fixture(scope="module")
def check():
    from sb3_repmt.harness import same_results

    return same_results


def suite(reward: float) -> dict:
    return {
        "episodes": 2.0,
        "mean_reward": reward,
        "success_rate": 0.5,
        "mean_rms_error": 0.25,
        "task_success": [1.0, 0.0],
    }


def results() -> dict:
    run = {
        "method": "sac",
        "seed": 0,
        "source": suite(10.5),
        "id": suite(9.25),
        "ood_before": suite(7.0),
        "ood_after": suite(8.0),
        "timings": {"pretrain_s": 12.3, "finetune_s": 4.5},
        "curve_pretrain": [{"steps": 400, "wall_s": 1.5, **suite(3.0)}],
        "train_log_pretrain": {"steps": [100.0, 200.0], "train/critic_loss": [None, 0.125]},
    }
    return {
        "config": {"out": "/tmp/a", "seeds": [0], "pretrain_steps": 800},
        "versions": {"platform": "here"},
        "wall_s_last_call": 30.0,
        "unfinished": [],
        "intervals": {"sac": {"source": {"runs": 1, "success": {"iqm": 50.0}}}},
        "runs": [run],
    }


def rows_by_stage(groups, check) -> dict:
    return {(r["method"], r["stage"]): r for r in check.table_rows(groups)}


def test_equal_results_are_same(check):
    groups = check.compare_results(results(), results())
    summary = check.summary(groups)
    assert summary["same"] and summary["differ"] == 0
    # 6 values per suite (a list of 2), the curve's row has steps too (wall_s left out)
    rows = rows_by_stage(groups, check)
    assert rows[("sac", "source")]["compared"] == 6
    assert rows[("sac", "curve_pretrain")]["compared"] == 7
    assert rows[("sac", "train_log_pretrain")]["compared"] == 4
    assert ("sac", "timings") not in rows


def test_one_changed_float_is_different(check):
    new = results()
    new["runs"][0]["ood_after"]["mean_reward"] = 8.0 + 2**-40
    groups = check.compare_results(results(), new)
    summary = check.summary(groups)
    assert not summary["same"] and summary["differ"] == 1
    row = rows_by_stage(groups, check)[("sac", "ood_after")]
    assert row["differ"] == 1 and row["max_abs_diff"] == pytest.approx(2**-40)
    (group,) = summary["groups"]
    assert group["differences"][0]["path"] == "ood_after.mean_reward"


def test_timings_paths_and_versions_are_ignored(check):
    new = copy.deepcopy(results())
    new["runs"][0]["timings"]["pretrain_s"] = 99.0
    new["runs"][0]["curve_pretrain"][0]["wall_s"] = 2.5
    new["wall_s_last_call"] = 31.0
    new["config"]["out"] = "/tmp/b"
    new["versions"]["platform"] = "there"
    assert check.summary(check.compare_results(results(), new))["same"]


def test_missing_value_and_type_change_differ(check):
    new = results()
    del new["runs"][0]["id"]["episodes"]
    new["runs"][0]["source"]["episodes"] = 2  # int, not the float 2.0
    summary = check.summary(check.compare_results(results(), new))
    assert summary["differ"] == 2


def test_what_only_the_new_commit_has_is_added_not_different(check):
    """A new commit may add values (episode records, another evaluation); the old numbers are
    what must stay: they are compared, the added ones counted apart. What the new commit lost
    still differs."""
    new = results()
    new["runs"][0]["ood_after"]["records"] = {"success": [True, False]}
    new["runs"][0]["evaluations"] = {"paper": {"source": suite(1.0)}}
    new["views"] = {"tracking": {"scoring": "tracking"}}
    summary = check.summary(check.compare_results(results(), new))
    assert summary["same"] and summary["differ"] == 0 and summary["added"] == 2 + 6 + 1
    del new["runs"][0]["ood_after"]["mean_reward"]
    assert check.summary(check.compare_results(results(), new))["differ"] == 1


def test_runs_are_read_from_the_run_folders(check, tmp_path):
    """A folder's runs come from its run folders (metrics, whole curves, training logs), not
    from results.json, which keeps less of them."""
    import json

    folder = tmp_path / "protocol"
    run = folder / "runs" / "sac_seed0"
    run.mkdir(parents=True)
    metrics = {
        k: v for k, v in results()["runs"][0].items() if not k.startswith(("curve", "train"))
    }
    (run / "metrics.json").write_text(json.dumps(metrics))
    (run / "curve_pretrain.jsonl").write_text(json.dumps({"steps": 400, **suite(3.0)}) + "\n")
    (folder / "results.json").write_text(json.dumps({**results(), "runs": []}))
    (loaded,) = check.folder_results(folder)["runs"]
    assert loaded["source"] == suite(10.5) and loaded["curve_pretrain"][0]["steps"] == 400


def test_tensors_compared_exactly(check):
    groups = check.Groups()
    group = groups.get_group("sac", 0, "finetuned.zip")
    a = {"policy.pth.w": torch.tensor([1.0, 2.0, float("nan")])}
    check.compare_leaves(group, a, {"policy.pth.w": torch.tensor([1.0, 2.0, float("nan")])})
    assert (group.compared, group.differ) == (3, 0)
    check.compare_leaves(group, a, {"policy.pth.w": torch.tensor([1.0, 2.5, float("nan")])})
    assert (group.compared, group.differ, group.max_abs_diff) == (6, 1, 0.5)


# The lines of `sb3-repmt reproduce --help` that tell the forms apart, as 1.0 and the first
# protocol commits printed them.
HELP_1_0 = "usage: sb3-repmt reproduce [-h] --out OUT [--seeds SEED [SEED ...]]\n"
HELP_COUNT_ONLY = (
    "usage: sb3-repmt reproduce [-h] --out OUT [--seeds SEEDS]\n"
    "  --seeds SEEDS         number of seeds (default 5)\n"
)


def test_each_commit_gets_the_seed_in_the_form_its_reproduce_takes(check, capsys):
    from sb3_repmt.harness.cli import main

    with pytest.raises(SystemExit):
        main(["reproduce", "--help"])
    today = capsys.readouterr().out
    assert "--num-seeds" in today
    assert check.seed_arguments(today, 3) == ["--seeds", "3,"]
    assert check.seed_arguments(HELP_1_0, 3) == ["--seeds", "3,"]
    assert check.seed_arguments(HELP_COUNT_ONLY, 0) == ["--seeds", "1"]  # 0..0
    with pytest.raises(RuntimeError, match="cannot run seed 2 alone"):
        check.seed_arguments(HELP_COUNT_ONLY, 2)
    with pytest.raises(RuntimeError, match="no --seeds option"):
        check.seed_arguments("usage: sb3-repmt reproduce [-h] --out OUT\n", 0)
