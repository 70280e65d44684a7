"""sb3_repmt.harness.stages at a smoke budget: the per-task fine-tuning (the paper's procedure),
both scorings and a further suite draw in every run's metrics, episode records in the run files,
resume after a kill inside the per-task stages, and the same metrics on Ray."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from multitask_quad.trajectories import evaluation_suite, one_hot
from sb3_repmt.harness.cli import main
from sb3_repmt.harness.protocol import ProtocolConfig, read_json, run_dir
from sb3_repmt.harness.report import expand_records, load_run
from sb3_repmt.harness.reproduce import run_protocol, run_steps

METHOD = "repmt_sac"
P3_P5 = [one_hot(d).tolist() for d in (3, 4, 5)]


def _config(out, **overrides):
    settings = dict(
        methods=[METHOD],
        per_task_finetune=True,
        episodes_per_task=2,
        suite_seed=7,
        extra_suite_seeds=[2024],
        workers=1,
    )
    settings.update(overrides)
    return ProtocolConfig.smoke(str(out), **settings)


def _without_wall_times(value):
    """A run's metrics without what differs between two runs of the same seeds (wall times)."""
    if isinstance(value, dict):
        return {
            k: _without_wall_times(v)
            for k, v in value.items()
            if k not in ("timings", "finetune_s", "wall_s")
        }
    if isinstance(value, list):
        return [_without_wall_times(v) for v in value]
    return value


@pytest.fixture(scope="module")
def per_task(tmp_path_factory):
    """A finished smoke protocol of RepMT-SAC with the per-task fine-tuning, two episodes per
    task, suite seed 7 and the old suites (2024) beside."""
    out = tmp_path_factory.mktemp("per_task")
    run_protocol(_config(out), log=lambda line: None)
    return out


@pytest.mark.slow
def test_every_run_keeps_both_scorings_both_procedures_and_its_episodes(per_task):
    folder = run_dir(per_task, METHOD, 0)
    metrics = json.loads((folder / "metrics.json").read_text())
    # The main scoring on suite seed 7's suites, every episode recorded.
    for key, suite in (("id", "id"), ("ood_before", "ood"), ("ood_after", "ood")):
        records = metrics[key]["records"]
        np.testing.assert_array_equal(records["tasks"], evaluation_suite(suite, 7))
        assert len(records["success"]) == 20 and records["suite"] == suite
    assert set(metrics["evaluations"]) == {"paper", "suite2024"}
    paper = metrics["evaluations"]["paper"]
    assert set(paper) == {"source", "id", "ood_before", "ood_after"}
    assert paper["ood_before"]["records"]["tasks"] == P3_P5
    assert paper["ood_after"]["episodes"] == 6
    old = metrics["evaluations"]["suite2024"]
    assert set(old) == {"id", "ood_before", "ood_after"}  # source: the same tasks
    np.testing.assert_array_equal(old["id"]["records"]["tasks"], evaluation_suite("id"))
    # The per-task procedure: one fine-tuned copy per task of P3-P5, each scored both ways.
    per = metrics["per_task"]
    assert per["tasks"] == P3_P5 and len(per["finetune_s"]) == 3
    for scoring in ("tracking", "paper"):
        after = per[scoring]["ood_after"]
        assert len(after["task_success"]) == 3 and after["records"]["tasks"] == P3_P5
        assert after["records"]["task_index"] == [0, 0, 1, 1, 2, 2]
    assert metrics["timings"]["per_task_finetune_s"] == pytest.approx(sum(per["finetune_s"]))
    for stage in ("finetune_P3", "finetune_P4", "finetune_P5"):
        curve = [
            json.loads(line) for line in (folder / f"curve_{stage}.jsonl").read_text().splitlines()
        ]
        assert [row["steps"] for row in curve] == [200, 400]
        records = [
            json.loads(line)
            for line in (folder / f"records_{stage}.jsonl").read_text().splitlines()
        ]
        assert [r["records"]["tasks"] for r in records] == [[P3_P5[int(stage[-1]) - 3]]] * 2
        assert (folder / f"log_{stage}" / "progress.csv").is_file()
    # Curve evaluations keep their episodes' records beside the curve.
    lines = (folder / "records_pretrain.jsonl").read_text().splitlines()
    assert [json.loads(line)["steps"] for line in lines] == [400, 800]
    config = _config(per_task)
    assert run_steps(config, METHOD, 0) == config.stage_offsets()["total"] == 800 + 4 * 400
    table = (per_task / "table.md").read_text()
    for text in ("View `paper`", "View `suite2024`", "OOD P3-P5 (after, per task)", "per-task"):
        assert text in table, text
    assert table.startswith("# View `tracking`")
    # The tracking view sets the per-task column beside the zero-shot numbers of P3-P5.
    from sb3_repmt.harness.report import view_runs

    (tracked,) = view_runs([metrics], "tracking")
    before = tracked["ood_before_p3_p5"]
    assert before["task_success"] == metrics["ood_before"]["task_success"][:3]
    assert before["records"]["tasks"] == P3_P5 and before["episodes"] == 6
    assert "OOD P3-P5 (before)" in table
    # The report can put the paper's scoring first; the other views stay beside.
    rebuilt = per_task.parent / "rebuilt_paper_first"
    assert main(["report", str(per_task), "--out", str(rebuilt), "--scoring", "paper"]) == 0
    text = (rebuilt / "table.md").read_text()
    assert text.startswith("# View `paper`") and "# View `tracking`" in text
    with pytest.raises(SystemExit) as refused:  # argparse: one line naming the choices
        main(["report", str(per_task), "--scoring", "ours"])
    assert refused.value.code == 2


@pytest.mark.slow
def test_results_json_keeps_the_final_records_and_stays_small(per_task):
    """The final suites' records are in results.json (tasks once, referenced), training logs
    and curve lists are not; 25 such runs with full-length curves stay under 1 MB."""
    from sb3_repmt.harness.report import write_report

    results = json.loads((per_task / "results.json").read_text())
    run = results["runs"][0]
    assert "train_log_pretrain" not in run and "task_reward" not in run["curve_pretrain"][0]
    assert "tasks" not in run["id"]["records"] and "tasks_ref" in run["id"]["records"]
    expanded = expand_records(results)["runs"][0]
    on_disk = json.loads((run_dir(per_task, METHOD, 0) / "metrics.json").read_text())
    assert expanded["id"]["records"] == on_disk["id"]["records"]
    assert expanded["per_task"] == on_disk["per_task"]
    # The paper's budget: 25 pretraining and 11 fine-tuning curve rows, 5 methods x 5 seeds.
    loaded = load_run(run_dir(per_task, METHOD, 0))
    loaded["curve_pretrain"] = loaded["curve_pretrain"] * 13
    loaded["curve_finetune"] = loaded["curve_finetune"] * 4
    methods = ["repmt_sac", "sac", "ctrl_sac", "tqc", "crossq"]
    runs = [{**loaded, "method": m, "seed": s} for m in methods for s in range(5)]
    out = per_task / "projected"
    out.mkdir()
    config = _config(out, methods=methods, seeds=5)
    write_report(config, runs=runs, folders={})
    size = (out / "results.json").stat().st_size
    assert size < 1_000_000, size


@pytest.mark.slow
def test_a_kill_inside_the_per_task_stages_resumes_to_the_same_metrics(per_task, tmp_path):
    """Killed while fine-tuning P4 (P3 done): the rerun keeps P3's result, redoes the rest and
    ends with the metrics of the uninterrupted run, bit for bit."""
    out = tmp_path / "killed"
    shutil.copytree(per_task, out)
    folder = run_dir(out, METHOD, 0)
    p3_before = (folder / "finetune_P3.json").read_text()
    for name in ("metrics.json", "finetune_P4.json", "finetune_P5.json"):
        (folder / name).unlink()
    (folder / "progress.json").write_text('{"stage":"finetune_P4","steps":200,"total":400}')
    config = _config(out)
    assert run_steps(config, METHOD, 0) == 800 + 2 * 400 + 200
    lines = []
    run_protocol(config, log=lines.append)
    assert (folder / "finetune_P3.json").read_text() == p3_before  # not redone
    resumed = json.loads((folder / "metrics.json").read_text())
    reference = json.loads((run_dir(per_task, METHOD, 0) / "metrics.json").read_text())
    assert _without_wall_times(resumed) == _without_wall_times(reference)


@pytest.mark.slow
def test_the_per_task_stages_on_ray_give_the_pools_metrics(per_task, tmp_path):
    """From the same pretrained model, Ray tasks fine-tune and score as the process pool."""
    pytest.importorskip("ray")
    out = tmp_path / "ray"
    source, target = run_dir(per_task, METHOD, 0), run_dir(out, METHOD, 0)
    target.mkdir(parents=True)
    for name in ("pretrained.zip", "settings.json", "curve_pretrain.jsonl"):
        shutil.copy(source / name, target / name)
    run_protocol(_config(out, workers=2), log=lambda line: None, backend="ray")
    on_ray = read_json(target / "metrics.json")
    reference = read_json(source / "metrics.json")
    assert _without_wall_times(on_ray) == _without_wall_times(reference)


def test_per_task_and_suite_options_are_checked(tmp_path):
    config = _config(tmp_path)
    assert config.evaluations() == {"paper": ("paper", 7), "suite2024": ("tracking", 2024)}
    assert config.per_task_stages() == ["finetune_P3", "finetune_P4", "finetune_P5"]
    assert _config(tmp_path, per_task_finetune=False).stage_offsets() == {
        "pretrain": 0,
        "finetune": 800,
        "total": 1200,
    }
    assert ProtocolConfig(out=str(tmp_path)).per_task_finetune  # the paper's procedure is on
    for bad, match in (
        ({"suite_seed": -1}, "suite_seed must be"),
        ({"extra_suite_seeds": [7]}, "must be distinct and differ from suite_seed 7"),
        ({"extra_suite_seeds": 3}, "extra_suite_seeds must be a list"),
        ({"per_task_finetune": "yes"}, "per_task_finetune must be True or False"),
    ):
        with pytest.raises(ValueError, match=match):
            _config(tmp_path, **bad).validate()
