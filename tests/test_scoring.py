"""sb3_repmt.harness.scoring: the two scorings (their suites, env and success rule), the episode
records any scoring is recomputed from, and bad names."""

from __future__ import annotations

import numpy as np
import pytest

from multitask_quad.env import MultiTaskQuadEnv
from multitask_quad.rollout import run_episode
from multitask_quad.trajectories import SUITE_SEED, evaluation_suite, one_hot
from sb3_repmt.harness.scoring import (
    PAPER_ALTITUDE_BAND_M,
    SCORINGS,
    get_scoring,
    record_rows,
    records_table,
)


class Hover:
    """Hover thrust, level: the vehicle stays where it started while the reference moves on."""

    def predict(self, observation, deterministic=True):
        return np.zeros(4, np.float32), None


class Climb:
    """Full thrust, level: the vehicle climbs out of the paper's altitude band."""

    def predict(self, observation, deterministic=True):
        return np.array([1.0, 0.0, 0.0, 0.0], np.float32), None


def test_the_paper_scoring_flies_p3_to_p5_without_the_position_error_termination():
    paper, tracking = SCORINGS["paper"], SCORINGS["tracking"]
    np.testing.assert_array_equal(
        paper.suite("ood", SUITE_SEED), np.stack([one_hot(d) for d in (3, 4, 5)])
    )
    for task_set in ("source", "id"):  # the other suites are the benchmark's
        np.testing.assert_array_equal(paper.suite(task_set, 7), evaluation_suite(task_set, 7))
    np.testing.assert_array_equal(tracking.suite("ood", 7), evaluation_suite("ood", 7))
    assert paper.env_kwargs == {"crash_distance_m": None} and tracking.env_kwargs == {}
    assert "RMS" in tracking.requires and "survival" in paper.requires


def test_records_keep_what_each_scoring_needs_and_come_back_as_rows():
    env = MultiTaskQuadEnv(episode_s=4.0)
    try:
        episodes = [run_episode(env, Hover(), task=one_hot(d), seed=0) for d in (1, 1, 3, 3)]
    finally:
        env.close()
    table = records_table(episodes, 2, "ood")
    assert table["suite"] == "ood" and table["task_index"] == [0, 0, 1, 1]
    assert table["tasks"] == [one_hot(1).tolist(), one_hot(3).tolist()]
    # Hovering, the moving reference gets 1 m away: a position-error crash, sooner on P3.
    assert table["crashed"] == [True] * 4
    assert table["crash_reason"] == ["position error"] * 4
    assert table["crash_time_s"] == pytest.approx([0.02 * n for n in table["length"]])
    assert table["crash_time_s"][0] == table["crash_time_s"][1] > table["crash_time_s"][2] > 0
    assert all(
        abs(lo) < 0.1 and abs(hi) < 0.1
        for lo, hi in zip(table["altitude_low_m"], table["altitude_high_m"], strict=True)
    )
    rows = record_rows(table)
    assert len(rows) == 4 and rows[2]["coefficients"] == one_hot(3).tolist()
    assert rows[0]["suite"] == "ood" and rows[0]["reward"] == table["reward"][0]
    assert not any(SCORINGS["tracking"].successes(table))


def test_survival_is_the_altitude_band_without_a_crash():
    low, high = PAPER_ALTITUDE_BAND_M
    table = {
        "success": [False, False, False, False, True],
        "crashed": [False, True, False, False, False],
        "altitude_low_m": [low, 0.0, low - 1e-3, 0.0, 0.0],
        "altitude_high_m": [high, 0.0, 0.0, high + 1e-3, 0.0],
    }
    assert SCORINGS["paper"].successes(table) == [True, False, False, False, True]
    assert SCORINGS["tracking"].successes(table) == [False, False, False, False, True]


def test_rollouts_without_the_termination_score_survival():
    """The same hover policy: a crash by the benchmark's env (1 m behind), a survival in the
    paper's (it stays level and in the band all episode); full thrust leaves the band."""
    kwargs = {"episode_s": 4.0, **SCORINGS["paper"].env_kwargs}
    env = MultiTaskQuadEnv(**kwargs)
    try:
        hover = run_episode(env, Hover(), task=one_hot(3), seed=0)
        climb = run_episode(env, Climb(), task=one_hot(3), seed=0)
    finally:
        env.close()
    table = records_table([hover, climb], 1, "ood")
    assert table["length"][0] == 200 and not table["crashed"][0]
    assert table["max_error_m"][0] > 1.0  # far behind the reference, and still flying
    assert table["altitude_high_m"][1] > PAPER_ALTITUDE_BAND_M[1]
    assert SCORINGS["paper"].successes(table) == [True, False]
    assert SCORINGS["tracking"].successes(table) == [False, False]


@pytest.mark.parametrize("name", ["Paper", "", None, "survival"])
def test_unknown_scorings_are_refused_naming_the_accepted_ones(name):
    with pytest.raises(ValueError, match=r"unknown scoring .*accepted: \['tracking', 'paper'\]"):
        get_scoring(name)
