"""Pretraining stability of one method in several protocol folders, seed by seed.

    python benchmarks/compare_pretraining.py docs/results/archive/cpu_150k \
        docs/results/indep_phi_150k --method repmt_sac

For each folder (its ``results.json``) and seed: the source success at the last evaluation, the
lowest source success over the last three evaluations, how many evaluations reached 90%, the first
step at 90%, whether the run "holds" (>= 90% at each of its last three evaluations), and, where
the curves have them, the mean and largest gap between the critic's Q(s0) and the Monte-Carlo
return of the same episodes. Prints a markdown table.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any


def rows_for(folder: Path, method: str) -> list[dict[str, Any]]:
    """One summary per run of ``method`` in the protocol folder."""
    results = json.loads((folder / "results.json").read_text())
    summaries = []
    for run in results["runs"]:
        if run["method"] != method:
            continue
        curve = run["curve_pretrain"]
        success = [row["success_rate"] for row in curve]
        last3 = success[-3:]
        gaps = [row["q_s0"] - row["mc_return_s0"] for row in curve if "q_s0" in row]
        first = next((row["steps"] for row in curve if row["success_rate"] >= 0.9), None)
        summaries.append(
            {
                "folder": folder.name,
                "seed": run["seed"],
                "final": success[-1],
                "min_last3": min(last3),
                "holds": all(s >= 0.9 for s in last3),
                "evals_90": sum(s >= 0.9 for s in success),
                "evals": len(success),
                "first_90": first,
                "gap_mean": sum(gaps) / len(gaps) if gaps else None,
                "gap_max": max(gaps, key=abs) if gaps else None,
            }
        )
    return summaries


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("folders", nargs="+", help="protocol folders (with results.json)")
    parser.add_argument("--method", default="repmt_sac")
    args = parser.parse_args()
    print(
        "| folder | seed | final source S | min S, last 3 evals | holds | evals >= 90% "
        "| first 90% (steps) | mean Q(s0) - MC | largest |Q(s0) - MC| |"
    )
    print("|---|---|---|---|---|---|---|---|---|")
    for folder in args.folders:
        for r in rows_for(Path(folder), args.method):

            def gap(value: float | None) -> str:
                return "-" if value is None else f"{value:+.1f}"

            print(
                f"| {r['folder']} | {r['seed']} | {r['final']:.0%} | {r['min_last3']:.0%} "
                f"| {'yes' if r['holds'] else 'no'} | {r['evals_90']}/{r['evals']} "
                f"| {r['first_90'] or '-'} | {gap(r['gap_mean'])} | {gap(r['gap_max'])} |"
            )


if __name__ == "__main__":
    main()
