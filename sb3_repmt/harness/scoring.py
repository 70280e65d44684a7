"""The scorings of the quadrotor benchmark: which suites are flown, in which env, and what counts
as a success; and the episode records any scoring is computed from.

- ``tracking`` (the benchmark's own): every suite of
  :func:`multitask_quad.trajectories.evaluation_suite` (the OOD suite: P3-P6 and six random
  degree-6 mixes), the env's defaults (a position error over 1 m ends the episode as a crash),
  success = no crash *and* an RMS position error under 0.15 m over the whole episode.
- ``paper`` (the paper authors' scoring, as their public code scores Table 1): the OOD suite is
  P3, P4, P5 only; the episodes are flown without the position-error termination
  (``crash_distance_m=None``); success = survival: no crash and the altitude within 0.4 m below
  to 1.5 m above the start altitude all episode long (their band: 0.1-2.0 m around a 0.5 m
  start). An upside-down vehicle or a body rate over 28 rad/s still ends an episode here as a
  crash (an earlier version of their code ended on attitude and body rate too); there is no RMS
  threshold.

A scoring's success is computed from the episodes' records (:func:`records_table`), which the
protocol keeps, so a rollout can be scored again without the model.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

__all__ = [
    "PAPER_ALTITUDE_BAND_M",
    "SCORINGS",
    "Scoring",
    "get_scoring",
    "record_rows",
    "records_table",
]

#: The paper's survival band: altitude relative to the start altitude, in m (low, high).
PAPER_ALTITUDE_BAND_M = (-0.4, 1.5)


@dataclass(frozen=True)
class Scoring:
    """A way to score the suites.

    :param name: the name users select it by.
    :param requires: what a success requires, in words (shown beside every table).
    :param env_kwargs: the env settings of its rollouts, over the env's defaults.
    :param ood_degrees: the OOD suite as one-hot Legendre degrees; None: the full OOD suite.
    :param altitude_band_m: success is survival in this altitude band around the start (low,
        high, in m) without a crash; None: the env's own success (``is_success``).
    """

    name: str
    requires: str
    env_kwargs: Mapping[str, Any] = field(default_factory=dict)
    ood_degrees: tuple[int, ...] | None = None
    altitude_band_m: tuple[float, float] | None = None

    def suite(self, task_set: str, suite_seed: int) -> np.ndarray:
        """The tasks this scoring flies for ``task_set``, shape (n_tasks, 7)."""
        from multitask_quad.trajectories import evaluation_suite, one_hot

        if task_set == "ood" and self.ood_degrees is not None:
            return np.stack([one_hot(d) for d in self.ood_degrees])
        return evaluation_suite(task_set, suite_seed)

    def successes(self, records: Mapping[str, Sequence[Any]]) -> list[bool]:
        """Per episode of a :func:`records_table`, whether it is a success by this scoring."""
        if self.altitude_band_m is None:
            return [bool(s) for s in records["success"]]
        low, high = self.altitude_band_m
        return [
            not crashed and lo >= low and hi <= high
            for crashed, lo, hi in zip(
                records["crashed"],
                records["altitude_low_m"],
                records["altitude_high_m"],
                strict=True,
            )
        ]


SCORINGS: dict[str, Scoring] = {
    "tracking": Scoring(
        "tracking",
        "no crash (1 m position-error termination on) and RMS position error < 0.15 m",
    ),
    "paper": Scoring(
        "paper",
        "survival: no crash and the altitude within -0.4 / +1.5 m of the start, "
        "position-error termination off; OOD suite P3-P5",
        env_kwargs={"crash_distance_m": None},
        ood_degrees=(3, 4, 5),
        altitude_band_m=PAPER_ALTITUDE_BAND_M,
    ),
}


def get_scoring(name: str) -> Scoring:
    """The scoring named ``name``, or ``ValueError`` naming the accepted ones."""
    try:
        return SCORINGS[name]
    except (KeyError, TypeError):
        raise ValueError(f"unknown scoring {name!r}; accepted: {list(SCORINGS)}") from None


#: Significant digits the records keep of their measured numbers (errors, reward, altitudes,
#: crash time): enough for any threshold, half the size of full precision.
RECORD_DIGITS = 6


def _rounded(value: Any) -> Any:
    if isinstance(value, float):
        return float(f"{value:.{RECORD_DIGITS}g}")
    return value


def records_table(episodes: Sequence[Any], episodes_per_task: int, suite: str) -> dict[str, Any]:
    """The records of a suite's episodes (:meth:`multitask_quad.rollout.Episode.record`), in a
    compact, JSON-ready column layout: ``suite`` (its name), ``tasks`` (the coefficients of
    each suite task, in the suite's order), and one list per field with an entry per episode:
    ``task_index`` (its task in ``tasks``; the episodes come task by task) and the record's
    fields but ``coefficients``, measured numbers to :data:`RECORD_DIGITS` significant digits.
    """
    rows = [e.record() for e in episodes]
    fields = [k for k in (rows[0] if rows else {}) if k != "coefficients"]
    return {
        "suite": suite,
        "tasks": [row["coefficients"] for row in rows[::episodes_per_task]],
        "task_index": [i // episodes_per_task for i in range(len(rows))],
        **{key: [_rounded(row[key]) for row in rows] for key in fields},
    }


def record_rows(table: Mapping[str, Any]) -> list[dict[str, Any]]:
    """A :func:`records_table` back as one dict per episode (``coefficients`` included)."""
    columns = {k: v for k, v in table.items() if isinstance(v, list) and k != "tasks"}
    rows = []
    for i, task in enumerate(table["task_index"]):
        row = {k: v[i] for k, v in columns.items()}
        rows.append({**row, "suite": table["suite"], "coefficients": table["tasks"][task]})
    return rows
