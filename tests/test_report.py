"""The report: rebuilt from run folders, and merged from protocol folders of several machines."""

import json
import shutil

import pytest

from sb3_repmt import algorithms
from sb3_repmt.harness.cli import main
from sb3_repmt.harness.protocol import ProtocolConfig, run_dir
from sb3_repmt.harness.report import (
    PAPER_TABLE1,
    load_runs,
    merge_reports,
    ordering,
    paper_markdown,
    per_task_markdown,
    read_curve,
    speed_markdown,
    stage_updates,
    suite_task_labels,
)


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


@pytest.mark.slow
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


@pytest.mark.slow
def test_a_report_folder_merges_like_the_protocol_folder_it_came_from(smoke, tmp_path):
    # A report committed from another machine keeps only results.json: its runs merge with a
    # protocol folder's as if its run folders were still there.
    folders = split_copy(
        smoke, tmp_path, {"a": ["repmt_sac", "sac"], "b": ["ctrl_sac", "tqc", "crossq"]}
    )
    merge_reports([folders["b"]], folders["b"])  # b's own report, rebuilt in place
    committed = tmp_path / "committed"
    committed.mkdir()
    shutil.copy(folders["b"] / "results.json", committed / "results.json")
    out = tmp_path / "merged"
    merged = merge_reports([folders["a"], committed], out)
    original = json.loads((smoke / "results.json").read_text())
    assert [r["method"] for r in merged["runs"]] == [r["method"] for r in original["runs"]]
    for mine, theirs in zip(merged["runs"], original["runs"], strict=True):
        assert mine["ood_after"] == theirs["ood_after"]
        assert mine["curve_finetune"] == theirs["curve_finetune"]
    assert (out / "table.md").read_text() == (smoke / "table.md").read_text()
    assert (out / "ood_trajectories.png").is_file()  # drawn from a's run folders
    # A report folder repeats nothing twice, and it is refused when it is not a report.
    assert merge_reports([committed, committed], tmp_path / "twice")["runs"] == [
        r for r in merged["runs"] if r["method"] in ("ctrl_sac", "tqc", "crossq")
    ]
    (committed / "results.json").write_text(json.dumps({"config": {}, "runs": [{"seed": 0}]}))
    with pytest.raises(ValueError, match=r"has a run without \['method'"):
        merge_reports([committed], tmp_path / "bad")
    (committed / "results.json").write_text("{}")
    with pytest.raises(ValueError, match=r"no readable config\.json .* or results\.json"):
        merge_reports([committed], tmp_path / "bad")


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


def test_report_has_intervals_and_both_reference_controllers(smoke):
    results = json.loads((smoke / "results.json").read_text())
    controllers = results["controllers"]
    assert list(controllers) == ["cascaded", "planning"]
    assert controllers["cascaded"]["source"]["success_rate"] == 1.0  # the PD controller flies
    # The observation-limited controller misses P5 and P6; the full-knowledge one flies them.
    assert controllers["cascaded"]["ood"]["task_success"][2:4] == [0.0, 0.0]
    assert all(
        controllers["planning"][suite]["success_rate"] == 1.0 for suite in ("source", "id", "ood")
    )
    entry = results["intervals"]["repmt_sac"]["ood_after"]
    assert entry["runs"] == 1 and entry["success"]["low"] is None  # one seed: no interval
    assert len(results["runs"][0]["ood_after"]["task_success"]) == 10  # per suite task
    assert len(controllers["planning"]["ood"]["task_success"]) == 10
    table = (smoke / "table.md").read_text()
    for label in ("cascaded controller (observation-limited)", "planning controller (full"):
        # Each scoring's Table 1, IQM and beside-the-paper tables, and the per-task table.
        assert table.count(f"| *{label}") == 7
    assert "stratified bootstrap" in table
    # one seed per method: no interval, so no lead can be stated (in both scorings)
    for view in ("tracking", "paper"):
        cells = results["views"][view]["verdicts"]["cells"]
        assert {cell["verdict"] for cell in cells.values()} == {"n/a"}
    assert table.count("Leads by interval non-overlap") == 2
    assert "## OOD success per suite task" in table and "| P3 | P4 | P5 | P6 | mix 1 |" in table


@pytest.mark.slow
def test_merge_compares_the_settings_each_run_recorded(smoke, tmp_path):
    folders = split_copy(smoke, tmp_path, {"a": ["sac"], "b": ["tqc"], "c": ["sac"]})
    # Another conf_dir is no obstacle when the runs recorded the same settings ...
    config = json.loads((folders["b"] / "config.json").read_text())
    (folders["b"] / "config.json").write_text(json.dumps({**config, "conf_dir": str(tmp_path)}))
    merged = merge_reports([folders["a"], folders["b"]], tmp_path / "ab")
    assert merged["hyperparameters"]["tqc"]["pretrain"]["model_kwargs"]["batch_size"] == 256
    # ... but one method run with two settings cannot share a table.
    metrics = run_dir(folders["c"], "sac", 0) / "metrics.json"
    data = json.loads(metrics.read_text())
    data["settings"]["pretrain"]["model_kwargs"]["batch_size"] = 64
    metrics.write_text(json.dumps(data))
    with pytest.raises(ValueError, match=r"sac ran other settings in .*seed0 than in"):
        merge_reports([folders["a"], folders["c"]], tmp_path / "ac")
    # A run from before settings were recorded gets the yaml's of now, marked as such.
    del data["settings"]
    metrics.write_text(json.dumps(data))
    merged = merge_reports([folders["c"]], tmp_path / "c")
    assert merged["hyperparameters"]["sac"]["resolved_at_report"] is True
    assert merged["hyperparameters"]["sac"]["pretrain"]["model_kwargs"]["batch_size"] == 256


def test_runs_fine_tuned_with_another_recipe_cannot_share_a_table(smoke, tmp_path):
    folders = split_copy(smoke, tmp_path, {"a": ["repmt_sac"], "b": ["repmt_sac"]})
    metrics = run_dir(folders["b"], "repmt_sac", 0) / "metrics.json"
    data = json.loads(metrics.read_text())
    assert data["settings"]["finetune"]["recipe"] == "frozen_awac"  # the shipped yaml's
    data["settings"]["finetune"]["recipe"] = "trained_awac"
    metrics.write_text(json.dumps(data))
    with pytest.raises(ValueError, match=r"repmt_sac ran other settings in .*seed0 than in"):
        merge_reports([folders["a"], folders["b"]], tmp_path / "ab")
    assert not (tmp_path / "ab" / "results.json").exists()


def fake_run(method, seed, success, reward=400.0, pretrain_s=None):
    """A finished run's record with the same success and reward on every suite."""
    suite = {"success_rate": success, "mean_reward": reward}
    run = {
        "method": method,
        "seed": seed,
        "curve_pretrain": [{"steps": 10, "wall_s": 1.0, **suite}],
    }
    run.update({k: dict(suite) for k in ("source", "id", "ood_before", "ood_after")})
    if pretrain_s is not None:
        run["timings"] = {"pretrain_s": pretrain_s, "finetune_s": pretrain_s / 10}
    return run


def test_ordering_names_ties_and_ranks_best_first():
    assert ordering({"sac": 60.0, "repmt_sac": 100.0, "ctrl_sac": 0.0}) == (
        "RepMT-SAC > SAC > CTRL-SAC"
    )
    tie = {"sac": 100.0, "repmt_sac": 100.0}
    assert ordering(tie, {"sac": 1.0, "repmt_sac": 2.0}) == "RepMT-SAC = SAC"
    assert ordering(tie, {"sac": 2.0, "repmt_sac": 1.0}) == "SAC = RepMT-SAC"


def test_paper_table_sits_beside_ours_with_the_ordering_of_both():
    runs = [fake_run("sac", s, 1.0) for s in range(2)] + [
        fake_run("repmt_sac", 0, 0.5),
        fake_run("repmt_sac", 1, 0.7),
        fake_run("tqc", 0, 0.9),
    ]
    text = paper_markdown(runs, ["repmt_sac", "sac", "tqc", "ctrl_sac"])
    rows = {line.split(" | ")[0][2:]: line for line in text.splitlines() if line.startswith("| ")}
    # ours: mean +- sample std over seeds; the paper's success and its std beside it
    assert all(line.count("|") == 11 for line in text.splitlines()[:5])  # 10 columns
    assert "60.0 ± 14.1 | 100.0 ± 0.0" in rows["RepMT-SAC"]
    assert "100.0 ± 0.0 | 60.0 ± 54.8" in rows["SAC"]
    assert "100.0 ± 0.0 | 26.7 ± 27.9" in rows["SAC"]
    assert rows["TQC"].count("| -") == 4  # the paper did not run TQC
    assert "CTRL-SAC" not in rows  # no runs: no row
    # the ordering compares the methods both tables have: SAC first here, RepMT-SAC in the paper
    assert "| Source | SAC > RepMT-SAC | RepMT-SAC > SAC |" in text
    assert PAPER_TABLE1["repmt_sac"]["ood_before"].success_std == 50.6


def test_speed_table_gives_the_median_wall_time_of_each_stage():
    runs = [fake_run("sac", s, 1.0, pretrain_s=t) for s, t in enumerate((100.0, 300.0, 200.0))]
    runs.append(fake_run("tqc", 0, 0.5))  # never reached 90%, no timings recorded
    lines = speed_markdown(runs, ["sac", "tqc"]).splitlines()
    assert lines[2] == "| SAC | 3/3 | 10 | 1 | 200 | 20 | - |"
    assert lines[3] == "| TQC | 0/1 | - | - | - | - | - |"


def test_per_task_table_shows_which_ood_tasks_fine_tuning_adds():
    assert suite_task_labels("ood") == ["P3", "P4", "P5", "P6", *(f"mix {k}" for k in range(1, 7))]
    assert suite_task_labels("source") == ["P0", "P1", "P2"]
    runs = []
    for seed, after_p4 in enumerate((1.0, 0.0)):
        run = fake_run("sac", seed, 0.5)
        run["ood_before"]["task_success"] = [1.0, 0.0, *[0.5] * 8]
        run["ood_after"]["task_success"] = [1.0, after_p4, *[0.5] * 8]
        runs.append(run)
    runs.append(fake_run("tqc", 0, 0.5))  # no per-task scores recorded: no row
    controllers = {
        "a": {"label": "controller a", "ood": {"task_success": [1.0] * 9 + [0.0]}},
        "b": {"label": "controller b", "ood": {"task_success": [1.0] * 10}},
    }
    lines = per_task_markdown(runs, ["sac", "tqc"], controllers).splitlines()
    assert lines[0].startswith("| Method | seeds | P3 | P4 |")
    assert lines[2].startswith("| SAC | 2 | 100 → 100 | 0 → 50 | 50 → 50 |")
    assert lines[3].startswith("| *controller a* | - | 100 |")
    assert lines[3].endswith("| 100 | 0 |") and lines[4].endswith("| 100 | 100 |")
    assert len(lines) == 5


def test_budget_table_counts_the_updates_the_runs_made(smoke):
    from sb3_repmt.algorithms import load_model

    table = (smoke / "table.md").read_text()
    assert "## Budget of each stage" in table
    rows = {line.split(" | ")[0].strip("| "): line for line in table.splitlines()}
    config = ProtocolConfig(**json.loads((smoke / "config.json").read_text()))
    for method in config.methods:
        _, pretrained = load_model(run_dir(smoke, method, 0) / "pretrained.zip")
        _, finetuned = load_model(run_dir(smoke, method, 0) / "finetuned.zip")
        cells = rows[algorithms.label(method)].strip("| ").split(" | ")
        # The table's update counts are SB3's own for both stages of every method's run.
        assert cells[3] == f"{pretrained._n_updates:,}" and pretrained._n_updates > 0
        assert cells[6] == f"{finetuned._n_updates - pretrained._n_updates:,}"
        assert cells[1] == f"{config.pretrain_steps:,} ({pretrained.n_envs})"


def test_stage_updates_follow_sb3s_schedule():
    assert stage_updates(15_000, 2_000, 4, 1, 2) == 6_500
    assert stage_updates(1_000, 0, 4, [2, "step"], -1) == 1_000  # one update per env step
    assert stage_updates(100, 200, 4, 1, 1) == 0  # never past the warm-up
    assert stage_updates(1_000, 0, 4, [1, "episode"], 1) is None  # depends on episode lengths
    # SB3 trains after a rollout that ends past learning_starts and stops at the first rollout
    # that reaches the budget: a warm-up or budget that is not a multiple of the envs
    assert stage_updates(15_000, 2_001, 4, 1, 2) == 6_500  # 2,004 > 2,001: trains
    assert stage_updates(15_002, 2_000, 4, 1, 1) == 3_251  # the 3,751st vector step


def test_the_report_records_the_cpu_model(monkeypatch):
    """Runs repeat bit for bit on one CPU type only, so the report says which one made them."""
    from sb3_repmt.harness import report

    assert report._versions()["cpu"] == report.cpu_model() != ""
    missing = report.Path("/nonexistent/cpuinfo")
    monkeypatch.setattr(report, "Path", lambda _: missing)
    monkeypatch.setattr(report.platform, "processor", lambda: "")
    assert report.cpu_model() == "unknown"


FAKE_CONTROLLERS = {
    key: {
        "label": f"{key} controller",
        **{
            suite: {"success_rate": 1.0, "mean_reward": 490.0, "task_success": [1.0] * size}
            for suite, size in (("source", 3), ("id", 10), ("ood", 10))
        },
    }
    for key in ("cascaded", "planning")
}


def markdown_tables(text):
    """The tables of a Markdown text: lists of rows, each row its cells."""
    tables, current = [], []
    for line in [*text.splitlines(), ""]:
        if line.startswith("|"):
            current.append([cell.strip() for cell in line.strip().strip("|").split("|")])
        elif current:
            tables.append(current)
            current = []
    return tables


def test_the_controllers_rows_sit_only_in_tables_whose_columns_they_fill(tmp_path):
    from sb3_repmt.harness.report import _table_text

    runs = [fake_run(m, s, 0.5 + 0.1 * s) for m in ("repmt_sac", "sac") for s in range(2)]
    config = ProtocolConfig.smoke(str(tmp_path), methods=["repmt_sac", "sac"], seeds=[0, 1])
    text = _table_text(runs, config, {"tracking": FAKE_CONTROLLERS}, [])
    tables = markdown_tables(text)
    for table in tables:
        assert all(len(row) == len(table[0]) for row in table), table[0]
    placed = [t[0][0] for t in tables if any(row[0] == "*planning controller*" for row in t)]
    # Table 1, the IQM table, beside the paper's, per OOD task: not the ordering table
    assert placed == ["Method"] * 4
    ordering_table = next(t for t in tables if t[0] == ["Column", "ours", "paper"])
    assert [row[0] for row in ordering_table[2:]] == ["Source", "ID", "OOD (before)", "OOD (after)"]
    paper = next(t for t in tables if "Source S paper" in t[0])
    assert paper[-1] == ["*planning controller*", "-", *["100.0", "-"] * 4]


@pytest.fixture
def report_folder(tmp_path, monkeypatch):
    """A report folder (results.json only) as another host committed it; the reference
    controllers and figures are stubbed (this host's are not what is tested)."""
    from sb3_repmt.harness import report, report_figures

    monkeypatch.setattr(report, "controller_reference", lambda **kwargs: FAKE_CONTROLLERS)
    for figure in ("learning_curves", "finetune_curves", "ood_trajectories", "task_family"):
        monkeypatch.setattr(report_figures, figure, lambda *args, **kwargs: None)
    monkeypatch.setattr(report_figures, "training_diagnostics", lambda *args: None)
    config = ProtocolConfig.smoke("/elsewhere/merged", methods=["sac"], seeds=[0, 1])
    folder = tmp_path / "committed"
    folder.mkdir()
    results = {
        "config": config.__dict__,
        "versions": {"sb3_repmt": "0.9.0", "cpu": "the other host's CPU"},
        "merged_from": ["/elsewhere/a", "/elsewhere/b"],
        "unfinished": ["sac seed 2: pretrain 40%"],
        "runs": [fake_run("sac", s, 0.5) for s in range(2)],
    }
    (folder / "results.json").write_text(json.dumps(results))
    return folder, results


def test_rebuilding_a_report_folder_keeps_its_versions_and_says_it_was_rebuilt(
    report_folder, tmp_path
):
    import sb3_repmt

    folder, source = report_folder
    out = tmp_path / "rebuilt"
    assert main(["report", str(folder), "--out", str(out)]) == 0
    rebuilt = json.loads((out / "results.json").read_text())
    assert rebuilt["versions"] == source["versions"]  # the host that ran the runs
    assert rebuilt["merged_from"] == source["merged_from"]
    assert rebuilt["unfinished"] == source["unfinished"]
    assert "sac seed 2: pretrain 40%" in (out / "table.md").read_text()
    (record,) = rebuilt["rebuilt"]
    assert record["sb3_repmt"] == sb3_repmt.__version__ == record["versions"]["sb3_repmt"]
    assert record["from"] == [str(folder)] and record["at"].endswith("+00:00")
    assert [r["ood_after"] for r in rebuilt["runs"]] == [r["ood_after"] for r in source["runs"]]
    # rebuilt again, in place: the versions stay, the records add up
    again = merge_reports([out], out)
    assert again["versions"] == source["versions"] and len(again["rebuilt"]) == 2


def test_merging_report_folders_keeps_where_each_came_from(report_folder, tmp_path):
    folder, source = report_folder
    other = tmp_path / "other"
    other.mkdir()
    runs = [fake_run("sac", 5, 0.5)]
    (other / "results.json").write_text(
        json.dumps({**source, "versions": {"cpu": "a third CPU"}, "runs": runs, "merged_from": []})
    )
    merged = merge_reports([folder, other], tmp_path / "merged")
    assert merged["merged_from"] == ["/elsewhere/a", "/elsewhere/b", str(other)]
    assert merged["source_versions"] == {
        str(folder): source["versions"],
        str(other): {"cpu": "a third CPU"},
    }
    assert merged["versions"]["cpu"] != "a third CPU"  # this host's, which merged them
    assert [r["seed"] for r in merged["runs"]] == [0, 1, 5]
