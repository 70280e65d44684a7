"""sb3_repmt.harness.report_figures: each figure of the report drawn from results data built by
hand, in the shape the report reads (``load_run``'s run dicts, a run folder's OOD paths file): the
files are written, and the figures hold the right lines, values, labels and panels."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")

import numpy as np
import pytest
from matplotlib.colors import to_rgba
from matplotlib.figure import Figure

from multitask_quad.config import QuadConfig
from sb3_repmt import algorithms
from sb3_repmt.harness import report_figures
from sb3_repmt.harness.protocol import PATHS_FILE, run_dir

PNG = b"\x89PNG\r\n\x1a\n"


@pytest.fixture
def saved(monkeypatch: pytest.MonkeyPatch) -> list[tuple[Figure, Path]]:
    """Every figure saved during the test, with its path (figures stay inspectable after
    ``plt.close``)."""
    figures: list[tuple[Figure, Path]] = []
    original = Figure.savefig

    def savefig(self: Figure, fname: Any, *args: Any, **kwargs: Any) -> None:
        figures.append((self, Path(fname)))
        original(self, fname, *args, **kwargs)

    monkeypatch.setattr(Figure, "savefig", savefig)
    return figures


def curve(steps: list[int], success: list[float], reward: list[float]) -> list[dict[str, Any]]:
    """Curve rows as ``curve_<stage>.jsonl`` holds them."""
    return [
        {"steps": s, "wall_s": 1.0, "success_rate": a, "mean_reward": r}
        for s, a, r in zip(steps, success, reward, strict=True)
    ]


def run(method: str, stage_curve: list[dict[str, Any]], **extra: Any) -> dict[str, Any]:
    """A run dict with one stage's curve (both stages get it)."""
    return {"method": method, "curve_pretrain": stage_curve, "curve_finetune": stage_curve, **extra}


def labelled(ax: Any) -> dict[str, Any]:
    """The axes' lines by legend label."""
    return {
        line.get_label(): line for line in ax.get_lines() if not line.get_label().startswith("_")
    }


def only(saved: list[tuple[Figure, Path]], path: Path) -> Figure:
    """The one figure saved, checked to be a PNG file at ``path``."""
    assert [p for _, p in saved] == [path]
    assert path.read_bytes()[:8] == PNG
    return saved[0][0]


RUNS = [
    run("sac", curve([1000, 2000, 3000], [0.0, 0.5, 1.0], [10.0, 20.0, 30.0])),
    run("sac", curve([1000, 2000], [0.5, 1.0], [30.0, 40.0])),  # shorter: 2 shared steps
    run("tqc", curve([1000, 2000], [0.25, 0.75], [5.0, 6.0])),
    run("sac", []),  # no evaluation yet: not a seed of the figure
    run("crossq", curve([1000], [1.0], [99.0])),  # not among the methods drawn
]


def test_learning_curves_draw_the_mean_and_sample_std_of_each_method(
    tmp_path: Path, saved: list[tuple[Figure, Path]]
) -> None:
    """Per method of ``methods`` with curves: the mean over its seeds on the steps they share,
    a ± sample-std band, its colour and seed count; each reference controller a black line of its
    own style."""
    path = tmp_path / "learning_curves.png"
    reference = {"success_rate": 0.9, "mean_reward": 25.0}
    references = {"controller": reference, "planner": {"success_rate": 1.0, "mean_reward": 30.0}}
    assert (
        report_figures.learning_curves(RUNS, ["sac", "tqc", "ctrl_sac"], path, references) is None
    )
    fig = only(saved, path)
    assert "Pretraining on source tasks" in fig.texts[0].get_text()
    success, reward = fig.axes
    for ax, metric, sac_values in (
        (success, "success_rate", [[0.0, 0.5], [0.5, 1.0]]),
        (reward, "mean_reward", [[10.0, 20.0], [30.0, 40.0]]),
    ):
        lines = labelled(ax)
        assert set(lines) == {"SAC (2 seeds)", "TQC (1 seed)", "controller", "planner"}
        sac = lines["SAC (2 seeds)"]
        np.testing.assert_array_equal(sac.get_xdata(), [1000, 2000])
        np.testing.assert_allclose(sac.get_ydata(), np.mean(sac_values, axis=0))
        assert to_rgba(sac.get_color()) == to_rgba(algorithms.get("sac").color)
        band = ax.collections[0].get_paths()[0].vertices[:, 1]
        std = np.std(sac_values, axis=0, ddof=1)
        mean = np.mean(sac_values, axis=0)
        assert band.min() == pytest.approx((mean - std).min())
        assert band.max() == pytest.approx((mean + std).max())
        tqc_band = ax.collections[1].get_paths()[0].vertices[:, 1]
        assert tqc_band.min() == pytest.approx(min(lines["TQC (1 seed)"].get_ydata()))
        for label, metrics in references.items():
            np.testing.assert_array_equal(lines[label].get_ydata(), [metrics[metric]] * 2)
        assert lines["controller"].get_linestyle() != lines["planner"].get_linestyle()
    assert success.get_ylim() == pytest.approx((-0.05, 1.05))
    assert reward.get_ylim()[0] == 0
    ticks = success.xaxis.get_major_formatter()
    assert [ticks(x, 0) for x in (500, 1500, 50_000, 2_000_000)] == ["500", "1.5k", "50k", "2M"]


def test_finetune_curves_draw_the_fine_tuning_curves(
    tmp_path: Path, saved: list[tuple[Figure, Path]]
) -> None:
    """The fine-tuning figure reads ``curve_finetune``; with no reference, no dashed line."""
    runs = [
        {
            "method": "repmt_sac",
            "curve_pretrain": [],
            "curve_finetune": curve([0, 500], [0.1, 0.3], [4.0, 8.0]),
        }
    ]
    path = tmp_path / "finetune_curves.png"
    report_figures.finetune_curves(runs, ["repmt_sac"], path)
    fig = only(saved, path)
    assert "Fine-tuning on OOD tasks" in fig.texts[0].get_text()
    lines = labelled(fig.axes[0])
    assert list(lines) == ["RepMT-SAC (1 seed)"]
    np.testing.assert_allclose(lines["RepMT-SAC (1 seed)"].get_ydata(), [0.1, 0.3])
    np.testing.assert_allclose(labelled(fig.axes[1])["RepMT-SAC (1 seed)"].get_ydata(), [4.0, 8.0])


def write_paths(folder: Path, tasks: np.ndarray, success: list[bool]) -> dict[str, np.ndarray]:
    """An OOD paths file as the runner writes it; episode i flies a line of slope i."""
    folder.mkdir(parents=True)
    x = np.linspace(0.0, 1.0, 5)
    data: dict[str, np.ndarray] = {"tasks": tasks, "success": np.array(success)}
    for i in range(len(tasks)):
        data[f"reference_{i}"] = np.stack([x, np.zeros(5), np.ones(5)], axis=1)
        data[f"positions_{i}"] = np.stack([x, i * x, np.ones(5)], axis=1)
    np.savez_compressed(folder / PATHS_FILE, **data)
    return data


def test_ood_trajectories_draw_one_episode_per_task_and_method(
    tmp_path: Path, saved: list[tuple[Figure, Path]]
) -> None:
    """One panel per method with a paths file: per distinct task its first episode, dashed
    reference and the flown path in the same colour, solid on success, dotted on failure;
    the title counts the successes of all episodes."""
    t0, t1 = np.eye(7)[3], np.eye(7)[4]
    sac = write_paths(
        run_dir(tmp_path, "sac", 3), np.stack([t0, t0, t1, t1]), [True, True, False, True]
    )
    write_paths(run_dir(tmp_path, "tqc", 0), np.stack([t1]), [False])
    folders = {
        "sac": run_dir(tmp_path, "sac", 3),
        "ctrl_sac": run_dir(tmp_path, "ctrl_sac", 0),  # no paths file: no panel
        "tqc": run_dir(tmp_path, "tqc", 0),
    }
    path = tmp_path / "ood.png"
    assert report_figures.ood_trajectories(folders, path) is None
    fig = only(saved, path)
    sac_ax, tqc_ax = fig.axes
    assert sac_ax.get_title() == "SAC seed 3: 3/4 OOD successes"
    assert tqc_ax.get_title() == "TQC seed 0: 0/1 OOD successes"
    lines = sac_ax.get_lines()
    assert [line.get_linestyle() for line in lines] == ["--", "-", "--", ":"]  # episodes 0, 2
    np.testing.assert_array_equal(lines[0].get_xdata(), sac["reference_0"][:, 0])
    np.testing.assert_array_equal(lines[3].get_ydata(), sac["positions_2"][:, 1])
    assert lines[0].get_color() == lines[1].get_color() != lines[2].get_color()
    assert [line.get_linestyle() for line in tqc_ax.get_lines()] == ["--", ":"]
    assert sac_ax.get_xlabel() == "x [m]" and sac_ax.get_ylabel() == "y [m]"


def test_ood_trajectories_without_paths_files_write_nothing(
    tmp_path: Path, saved: list[tuple[Figure, Path]]
) -> None:
    """No run folder with a paths file (or no folder at all): no figure, no file."""
    path = tmp_path / "ood.png"
    report_figures.ood_trajectories({"sac": tmp_path / "runs" / "sac_seed0"}, path)
    report_figures.ood_trajectories({}, path)
    assert saved == [] and not path.exists()


def test_task_family_draws_the_three_suites(
    tmp_path: Path, saved: list[tuple[Figure, Path]]
) -> None:
    """Three panels, source (3 references), in-distribution and OOD (10 each), every reference
    from (0, 0) to x = v T."""
    path = tmp_path / "task_family.png"
    report_figures.task_family(path)
    fig = only(saved, path)
    assert [len(ax.get_lines()) for ax in fig.axes] == [3, 10, 10]
    assert [ax.get_title() for ax in fig.axes] == [
        "source: P_0, P_1, P_2",
        "in-distribution suite",
        "out-of-distribution suite",
    ]
    cfg = QuadConfig()
    for ax in fig.axes:
        for line in ax.get_lines():
            x, y = line.get_xdata(), line.get_ydata()
            assert (x[0], y[0]) == pytest.approx((0.0, 0.0), abs=1e-9)
            assert x[-1] == pytest.approx(cfg.speed_m_s * cfg.episode_s)
    # P_0 is a constant: its reference stays on the x axis; P_1, P_2 leave it.
    source = fig.axes[0].get_lines()
    np.testing.assert_allclose(source[0].get_ydata(), 0.0, atol=1e-9)
    assert all(np.ptp(line.get_ydata()) > 0.1 for line in source[1:])


def train_log(steps: list[int], **columns: list[float | None]) -> dict[str, list[Any]]:
    """A ``read_train_log`` dict: ``steps`` and columns keyed ``train/<name>``."""
    return {"steps": steps, **{f"train/{k}": v for k, v in columns.items()}}


def test_training_diagnostics_draw_each_logged_value_per_run(
    tmp_path: Path, saved: list[tuple[Figure, Path]]
) -> None:
    """Four log panels and the Q(s0) - return gap: one line per run with the value, labelled
    once per method; missing values (None) are skipped, zeros drawn on linear panels but not on
    log ones; runs without a column or without Q(s0) rows draw nothing there."""
    steps = [100, 200, 300]
    gap_rows = [
        {"steps": 400, "q_s0": 12.0, "mc_return_s0": 10.0},
        {"steps": 800, "q_s0": 9.0, "mc_return_s0": 11.5},
    ]
    runs = [
        {
            "method": "repmt_sac",
            "curve_pretrain": [{"steps": 0}, *gap_rows],  # a row without q_s0 is left out
            "train_log_pretrain": train_log(
                steps,
                critic_loss=[None, 2.0, 0.0],
                ent_coef=[0.5, 0.2, 0.1],
                feature_accuracy=[0.0, 0.5, 0.9],
                phi_spread=[0.3, 0.0, None],
            ),
        },
        {
            "method": "repmt_sac",
            "curve_pretrain": gap_rows[:1],
            "train_log_pretrain": train_log(steps, critic_loss=[1.0, 1.0, 1.0]),
        },
        {  # SAC logs no representation columns, and evaluated no Q(s0)
            "method": "sac",
            "curve_pretrain": curve([400], [0.0], [1.0]),
            "train_log_pretrain": train_log(
                steps, critic_loss=[3.0, 2.0, 1.0], ent_coef=[1.0, 0.9, 0.8]
            ),
        },
        {"method": "tqc", "curve_pretrain": []},  # no training log at all
    ]
    path = tmp_path / "training_log.png"
    report_figures.training_diagnostics(runs, ["repmt_sac", "sac", "tqc"], path)
    fig = only(saved, path)
    loss, ent, accuracy, spread, gap = fig.axes
    assert [ax.get_yscale() for ax in fig.axes] == ["log", "log", "linear", "linear", "linear"]
    assert [len(ax.get_lines()) for ax in (loss, ent, accuracy, spread)] == [3, 2, 1, 1]
    first = loss.get_lines()[0]
    assert list(first.get_xdata()) == [200] and list(first.get_ydata()) == [2.0]  # no None, no 0
    assert list(accuracy.get_lines()[0].get_ydata()) == [0.0, 0.5, 0.9]  # 0 is drawn
    assert list(spread.get_lines()[0].get_xdata()) == [100, 200]
    assert list(spread.get_lines()[0].get_ydata()) == [0.3, 0.0]  # a collapse to 0 is drawn
    assert [line.get_label() for line in loss.get_lines()][::2] == ["RepMT-SAC", "SAC"]
    assert loss.get_lines()[1].get_label().startswith("_")  # the second seed: no legend entry
    assert to_rgba(loss.get_lines()[2].get_color()) == to_rgba(algorithms.get("sac").color)
    series = [(list(line.get_xdata()), list(line.get_ydata())) for line in gap.get_lines()[:2]]
    assert series == [([400, 800], [2.0, -2.5]), ([400], [2.0])]
    assert gap.get_lines()[0].get_label() == "RepMT-SAC"
    assert len(gap.get_lines()) == 3  # two runs with Q(s0) rows, and the zero line
    assert gap.get_lines()[2].get_ydata() == pytest.approx([0.0, 0.0])
    assert "Q(s0) - Monte-Carlo return" in gap.get_title()
