"""Leads by interval non-overlap, on success matrices whose intervals the report computes."""

import numpy as np
import pytest

from sb3_repmt.harness.report import intervals
from sb3_repmt.harness.verdicts import (
    above,
    cell_verdict,
    fine_tuning_adds,
    lead_origin,
    verdicts_markdown,
    view_verdicts,
)

METHODS = ["repmt_sac", "ctrl_sac", "sac"]


def rows(method, columns, seeds=5):
    """View rows of ``method``: per column, a (seeds, tasks) success matrix given as a function
    of the seed."""
    out = []
    for seed in range(seeds):
        row = {"method": method, "seed": seed}
        for column, success in columns.items():
            values = np.asarray(success(seed), dtype=float)
            row[column] = {"task_success": values.tolist(), "task_reward": values.tolist()}
        out.append(row)
    return out


def estimates_of(per_method):
    runs = [r for method, columns in per_method.items() for r in rows(method, columns)]
    columns = sorted({c for columns in per_method.values() for c in columns})
    return intervals(runs, list(per_method), [(c, c) for c in columns])


def constant(value, tasks=10):
    return lambda seed: [value] * tasks


def mostly(value, tasks=10):
    """``value`` on every task but one (seed-dependent) where it fails: a spread interval."""
    return lambda seed: [0.0 if k == seed else value for k in range(tasks)]


def test_above_is_strict_so_touching_intervals_overlap():
    assert above({"low": 0.6, "high": 1.0}, {"low": 0.0, "high": 0.5})
    assert not above({"low": 0.5, "high": 1.0}, {"low": 0.0, "high": 0.5})


def test_a_cell_led_over_every_other_method_leads():
    estimates = estimates_of(
        {
            "repmt_sac": {"ood": constant(1.0)},
            "ctrl_sac": {"ood": constant(0.0)},
            "sac": {"ood": lambda seed: [0.0] * 9 + [float(seed % 2)]},
        }
    )
    cell = cell_verdict(estimates, "ood", METHODS)
    assert cell["verdict"] == "leads" and cell["over"] == ["ctrl_sac", "sac"]
    assert cell["focus"]["iqm"] == 100.0


def test_one_overlapping_method_is_no_lead_and_one_ahead_is_behind():
    overlap = estimates_of(
        {
            "repmt_sac": {"ood": mostly(1.0)},
            "ctrl_sac": {"ood": constant(0.0)},
            "sac": {"ood": constant(1.0)},
        }
    )
    cell = cell_verdict(overlap, "ood", METHODS)
    assert (cell["verdict"], cell["over"], cell["overlaps"]) == ("no lead", ["ctrl_sac"], ["sac"])
    # equal degenerate intervals touch: no lead either way
    equal = estimates_of({m: {"ood": constant(1.0)} for m in METHODS})
    assert cell_verdict(equal, "ood", METHODS)["verdict"] == "no lead"
    ahead = estimates_of(
        {
            "repmt_sac": {"ood": constant(0.0)},
            "ctrl_sac": {"ood": constant(0.0)},
            "sac": {"ood": constant(1.0)},
        }
    )
    cell = cell_verdict(ahead, "ood", METHODS)
    assert cell["verdict"] == "behind" and cell["behind"] == ["sac"]


def test_a_missing_interval_states_nothing():
    runs = rows("repmt_sac", {"ood": constant(1.0)}) + rows("sac", {"ood": constant(0.0)}, seeds=1)
    estimates = intervals(runs, ["repmt_sac", "sac"], [("ood", "ood")])
    assert cell_verdict(estimates, "ood", ["repmt_sac", "sac"])["verdict"] == "n/a"  # one run
    assert cell_verdict(estimates, "id", ["repmt_sac", "sac"])["verdict"] == "n/a"  # no column
    assert fine_tuning_adds(estimates, "repmt_sac", "ood_after", "ood") is None


@pytest.mark.parametrize(
    ("zero_shot", "after", "adds", "origin"),
    [
        ("leads", "leads", False, "zero-shot transfer"),
        ("leads", "leads", True, "both"),
        ("no lead", "leads", True, "fine-tuning"),
        ("behind", "leads", True, "fine-tuning"),
        ("leads", "no lead", False, "no lead after fine-tuning"),
        ("n/a", "leads", True, "n/a"),
        ("leads", "n/a", None, "n/a"),
    ],
)
def test_where_a_lead_comes_from(zero_shot, after, adds, origin):
    assert lead_origin(zero_shot, after, adds) == origin


def test_a_view_judges_each_procedure_on_the_zero_shot_numbers_of_its_own_tasks():
    # tracking: the mixed fine-tuning against the whole OOD suite's zero-shot numbers, the
    # per-task one against P3-P5's. RepMT-SAC leads P3-P5 zero-shot and after the per-task
    # fine-tuning, which adds nothing for it: a zero-shot lead there. On the ten tasks it leads
    # only after the mixed fine-tuning, which adds: a lead from fine-tuning.
    estimates = estimates_of(
        {
            "repmt_sac": {
                "ood_before": mostly(0.5),
                "ood_before_p3_p5": constant(1.0, 3),
                "ood_after": constant(1.0),
                "ood_after_per_task": constant(1.0, 3),
            },
            "ctrl_sac": {
                "ood_before": constant(0.5),
                "ood_before_p3_p5": constant(0.0, 3),
                "ood_after": constant(0.0),
                "ood_after_per_task": constant(0.0, 3),
            },
            "sac": {
                "ood_before": constant(0.5),
                "ood_before_p3_p5": constant(0.0, 3),
                "ood_after": mostly(0.5),
                "ood_after_per_task": constant(1.0 / 3, 3),
            },
        }
    )
    verdicts = view_verdicts(estimates, "tracking", METHODS)
    assert verdicts["cells"]["ood_before"]["verdict"] == "no lead"
    assert verdicts["cells"]["ood_after"]["verdict"] == "leads"
    assert "ood_before_p3_p5" not in verdicts["cells"]  # not a cell of its own
    assert verdicts["adds"]["mixed"] == {"repmt_sac": True, "ctrl_sac": False, "sac": False}
    assert verdicts["adds"]["per-task"]["repmt_sac"] is False  # 100% before and after
    assert verdicts["adds"]["per-task"]["sac"] is True
    assert verdicts["origin"] == {"mixed": "fine-tuning", "per-task": "zero-shot transfer"}
    text = verdicts_markdown(verdicts, METHODS)
    assert (
        "| OOD after the mixed fine-tuning | 100.0 [100.0, 100.0] | leads | CTRL-SAC, SAC |" in text
    )
    assert "| SAC | no | yes |" in text
    assert "- RepMT-SAC's lead after the per-task fine-tuning: zero-shot transfer" in text


def test_the_paper_scoring_compares_per_task_with_its_own_ood_suite():
    estimates = estimates_of(
        {
            "repmt_sac": {"ood_before": constant(0.0, 3), "ood_after_per_task": constant(1.0, 3)},
            "sac": {"ood_before": constant(0.0, 3), "ood_after_per_task": constant(0.0, 3)},
        }
    )
    verdicts = view_verdicts(estimates, "paper", ["repmt_sac", "sac"])
    assert verdicts["adds"]["per-task"] == {"repmt_sac": True, "sac": False}
    assert verdicts["origin"] == {"per-task": "fine-tuning"}
    assert "mixed" not in verdicts["adds"]  # no run has that column
