"""The report: rebuilt from run folders, and merged from protocol folders of several machines."""

import json
import shutil

import pytest

from sb3_repmt.cli import main
from sb3_repmt.protocol import ProtocolConfig, run_dir
from sb3_repmt.report import load_runs, merge_reports, read_curve


def split_copy(smoke, tmp_path, parts):
    """Protocol folders holding some of the smoke runs each: {name: [methods]}."""
    folders = {}
    for name, methods in parts.items():
        folder = tmp_path / name
        (folder / "runs").mkdir(parents=True)
        shutil.copy(smoke / "config.json", folder / "config.json")
        for method in methods:
            shutil.copytree(run_dir(smoke, method, 0), run_dir(folder, method, 0))
        folders[name] = folder
    return folders


def test_merged_folders_give_the_table_of_one_run(smoke, tmp_path, capsys):
    folders = split_copy(
        smoke, tmp_path, {"a": ["repmt_sac", "sac"], "b": ["ctrl_sac", "sac", "tqc", "crossq"]}
    )
    out = tmp_path / "merged"
    argv = ["report", str(folders["a"]), str(folders["b"]), "--out", str(out)]
    assert main(argv) == 0
    assert "5 runs" in capsys.readouterr().out
    merged = json.loads((out / "results.json").read_text())
    original = json.loads((smoke / "results.json").read_text())
    # The same runs (sac, in both folders, counted once) in the registry's order, same metrics.
    assert [r["method"] for r in merged["runs"]] == [r["method"] for r in original["runs"]]
    for mine, theirs in zip(merged["runs"], original["runs"], strict=True):
        assert mine["ood_after"] == theirs["ood_after"] and mine["curve_pretrain"]
    assert merged["merged_from"] == [str(folders["a"]), str(folders["b"])]
    table = (out / "table.md").read_text()
    assert table == (smoke / "table.md").read_text()
    for name in ("learning_curves.png", "ood_trajectories.png", "training_log.png"):
        assert (out / name).is_file()


def test_runs_that_cannot_share_a_table_are_refused(smoke, tmp_path, capsys):
    folders = split_copy(smoke, tmp_path, {"a": ["sac"], "b": ["sac"], "c": ["tqc"]})
    metrics = run_dir(folders["b"], "sac", 0) / "metrics.json"
    data = json.loads(metrics.read_text())
    data["ood_after"]["mean_reward"] += 1.0
    metrics.write_text(json.dumps(data))
    with pytest.raises(ValueError, match=r"sac seed 0 is in .* with different metrics"):
        merge_reports([folders["a"], folders["b"]], tmp_path / "m1")
    config = json.loads((folders["c"] / "config.json").read_text())
    (folders["c"] / "config.json").write_text(json.dumps({**config, "pretrain_steps": 1}))
    assert main(["report", str(folders["a"]), str(folders["c"]), "--out", str(tmp_path)]) == 2
    assert "ran other settings" in capsys.readouterr().err
    assert main(["report", str(folders["a"]), str(folders["c"])]) == 2
    assert "give --out" in capsys.readouterr().err
    assert main(["report", str(tmp_path / "nothing")]) == 2
    assert "not a protocol folder" in capsys.readouterr().err


def test_report_reads_finished_runs_only_and_tolerates_a_torn_curve(smoke, tmp_path):
    folders = split_copy(smoke, tmp_path, {"a": ["sac", "tqc"]})
    (run_dir(folders["a"], "tqc", 0) / "metrics.json").write_text('{"method": ')  # torn
    curve = run_dir(folders["a"], "sac", 0) / "curve_pretrain.jsonl"
    rows = read_curve(curve)
    curve.write_text(curve.read_text() + '{"steps": 12')  # a torn last line
    assert read_curve(curve) == rows
    config = ProtocolConfig.smoke(str(folders["a"]), methods=["sac", "tqc"])
    assert [r["method"] for r in load_runs(config)] == ["sac"]
