"""Leads by interval non-overlap: which method leads which column of the report, and whether
fine-tuning adds to a method's zero-shot success.

The rule (the one the pre-registered fresh-seeds headline states for every README cell):

- In a cell (a scoring and a column), method A **leads** method B when the 95%
  stratified-bootstrap interval of A's success IQM over runs x suite tasks lies entirely above
  B's: A's low end above B's high end (touching intervals overlap). The intervals are the
  report's (:func:`sb3_repmt.harness.report.intervals`).
- The focus method (RepMT-SAC) **leads** a cell only if it leads every other method there; the
  cell is **behind** when some method leads it, and **no lead** otherwise (some interval
  overlaps its own).
- Fine-tuning **adds** for a method when its interval after fine-tuning lies entirely above its
  own zero-shot interval on the same tasks (the mixed fine-tuning: the OOD suite; the per-task
  fine-tuning: P3-P5).
- A lead after fine-tuning **comes from** zero-shot transfer when the focus method also leads
  zero-shot on the same tasks and fine-tuning adds nothing for it, from fine-tuning when it does
  not lead zero-shot, and from both when it leads zero-shot and fine-tuning adds.

A cell whose intervals are missing (a method with one run, or without that column) is ``n/a``.
Means and standard deviations never enter a verdict.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

from sb3_repmt import algorithms
from sb3_repmt.harness.intervals import format_interval

#: The method whose leads the verdicts state.
FOCUS = "repmt_sac"
#: The cells of each scoring, as (column key of the report's views, title).
CELLS: dict[str, tuple[tuple[str, str], ...]] = {
    "tracking": (
        ("source", "Source"),
        ("id", "ID"),
        ("ood_before", "OOD zero-shot"),
        ("ood_after", "OOD after the mixed fine-tuning"),
        ("ood_after_per_task", "OOD P3-P5 after the per-task fine-tuning"),
    ),
    "paper": (
        ("source", "Source"),
        ("id", "ID"),
        ("ood_before", "OOD P3-P5 zero-shot"),
        ("ood_after", "OOD P3-P5 after the mixed fine-tuning"),
        ("ood_after_per_task", "OOD P3-P5 after the per-task fine-tuning"),
    ),
}
#: Per scoring and fine-tuning procedure: (the column after fine-tuning, the zero-shot column of
#: the same tasks). The ``tracking`` scoring's OOD suite has ten tasks, its P3-P5 zero-shot
#: numbers are their own column; the ``paper`` scoring's OOD suite is P3-P5.
PROCEDURES: dict[str, dict[str, tuple[str, str]]] = {
    "tracking": {
        "mixed": ("ood_after", "ood_before"),
        "per-task": ("ood_after_per_task", "ood_before_p3_p5"),
    },
    "paper": {
        "mixed": ("ood_after", "ood_before"),
        "per-task": ("ood_after_per_task", "ood_before"),
    },
}


def _success(estimates: Mapping[str, Any], method: str, column: str) -> dict[str, Any] | None:
    """A method's success interval in a column, or None where it has none (no such column,
    or a single run)."""
    cell = estimates.get(method, {}).get(column)
    if cell is None or cell["success"]["low"] is None:
        return None
    return cell["success"]


def above(a: Mapping[str, Any], b: Mapping[str, Any]) -> bool:
    """Whether interval ``a`` lies entirely above interval ``b`` (``a``'s low end above ``b``'s
    high end; touching intervals overlap)."""
    return a["low"] > b["high"]


def cell_verdict(
    estimates: Mapping[str, Any], column: str, methods: Sequence[str], focus: str = FOCUS
) -> dict[str, Any]:
    """The verdict of one cell for ``focus`` against every other method of ``methods``.

    :param estimates: per method and column, the report's intervals (:func:`report.intervals`).
    :return: ``verdict`` (``"leads"``, ``"no lead"``, ``"behind"`` or ``"n/a"``), ``over`` (the
        methods it leads), ``overlaps`` (those whose interval overlaps its own) and ``behind``
        (those that lead it), and ``focus`` (its interval, None when n/a).
    """
    others = [m for m in methods if m != focus and m in estimates]
    mine = _success(estimates, focus, column)
    theirs = {m: _success(estimates, m, column) for m in others}
    out: dict[str, Any] = {"column": column, "focus": mine}
    out.update(over=[], overlaps=[], behind=[])
    if mine is None or not others or any(v is None for v in theirs.values()):
        return {**out, "verdict": "n/a"}
    for method, interval in theirs.items():
        key = "over" if above(mine, interval) else "behind" if above(interval, mine) else "overlaps"
        out[key].append(method)
    verdict = "behind" if out["behind"] else "leads" if not out["overlaps"] else "no lead"
    return {**out, "verdict": verdict}


def fine_tuning_adds(
    estimates: Mapping[str, Any], method: str, after: str, before: str
) -> bool | None:
    """Whether ``method``'s interval in column ``after`` lies entirely above its own interval in
    ``before`` (the zero-shot numbers of the same tasks); None where either is missing."""
    a, b = _success(estimates, method, after), _success(estimates, method, before)
    if a is None or b is None:
        return None
    return above(a, b)


def lead_origin(zero_shot: str, after: str, adds: bool | None) -> str:
    """Where a lead after fine-tuning comes from, from the verdicts of the zero-shot and the
    after cell (:func:`cell_verdict`) and whether fine-tuning adds for the focus method:
    ``"zero-shot transfer"``, ``"fine-tuning"``, ``"both"``, ``"no lead after fine-tuning"``
    or ``"n/a"``."""
    if after == "n/a":
        return "n/a"
    if after != "leads":
        return "no lead after fine-tuning"
    if zero_shot == "n/a":
        return "n/a"
    if zero_shot != "leads":
        return "fine-tuning"
    if adds is None:
        return "n/a"
    return "both" if adds else "zero-shot transfer"


def view_verdicts(
    estimates: Mapping[str, Any], scoring: str, methods: Sequence[str], focus: str = FOCUS
) -> dict[str, Any]:
    """Every verdict of one scoring's view: ``cells`` (per column of :data:`CELLS`, the ones
    some method has), ``adds`` (per procedure of :data:`PROCEDURES`, per method) and
    ``origin`` (per procedure, where the focus method's lead after fine-tuning comes from)."""
    present = {column for mine in estimates.values() for column in mine}
    cells = {
        column: cell_verdict(estimates, column, methods, focus)
        for column, _ in CELLS[scoring]
        if column in present
    }
    adds: dict[str, dict[str, bool | None]] = {}
    origin: dict[str, str] = {}
    for procedure, (after, before) in PROCEDURES[scoring].items():
        if after not in present:
            continue
        adds[procedure] = {
            m: fine_tuning_adds(estimates, m, after, before) for m in methods if m in estimates
        }
        zero_shot = cell_verdict(estimates, before, methods, focus)["verdict"]
        after_verdict = cells[after]["verdict"]
        origin[procedure] = lead_origin(zero_shot, after_verdict, adds[procedure].get(focus))
    return {"scoring": scoring, "focus": focus, "cells": cells, "adds": adds, "origin": origin}


def _labels(methods: Sequence[str]) -> str:
    return ", ".join(algorithms.label(m) for m in methods) or "-"


def verdicts_markdown(verdicts: Mapping[str, Any], methods: Sequence[str]) -> str:
    """One scoring's verdicts (:func:`view_verdicts`) as markdown: the cells' table, whether
    fine-tuning adds per method and procedure, and where the lead comes from."""
    focus = verdicts["focus"]
    label = algorithms.label(focus)
    titles = dict(CELLS[verdicts["scoring"]])
    lines = [
        f"| Cell | {label} success IQM [95% CI] | verdict | leads | overlaps | ahead of it |",
        "|---|---|---|---|---|---|",
    ]
    for column, cell in verdicts["cells"].items():
        interval = format_interval(cell["focus"]) if cell["focus"] else "-"
        lines.append(
            f"| {titles[column]} | {interval} | {cell['verdict']} | "
            f"{_labels(cell['over'])} | {_labels(cell['overlaps'])} | {_labels(cell['behind'])} |"
        )
    if verdicts["adds"]:
        procedures = list(verdicts["adds"])
        lines += [
            "",
            "Fine-tuning adds (interval after entirely above the method's own zero-shot "
            "interval on the same tasks):",
            "",
            "| Method | " + " | ".join(procedures) + " |",
            "|---|" + "---|" * len(procedures),
        ]
        shown = {None: "n/a", True: "yes", False: "no"}
        for method in methods:
            if any(method in verdicts["adds"][p] for p in procedures):
                cells = [shown[verdicts["adds"][p].get(method)] for p in procedures]
                lines.append(f"| {algorithms.label(method)} | " + " | ".join(cells) + " |")
        lines += [""] + [
            f"- {label}'s lead after the {procedure} fine-tuning: {origin}"
            for procedure, origin in verdicts["origin"].items()
        ]
    return "\n".join(lines) + "\n"
