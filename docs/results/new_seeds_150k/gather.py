"""Per-seed readings of protocol reports: pretraining held, and OOD before -> after fine-tuning.

    python docs/results/new_seeds_150k/gather.py REPORT_FOLDER_OR_RESULTS_JSON [...]

Each argument is a protocol or report folder holding ``results.json`` (or the file itself); a
(method, seed) found twice is read once. Prints, per method, each seed's source success and
the OOD suite's reward and success before and after fine-tuning, then how many seeds ended at
90% source success or more and in how many the OOD reward and success rose, and the means.
"""

from __future__ import annotations

import json
import statistics
import sys
from pathlib import Path


def main(paths: list[str]) -> None:
    runs: dict[tuple[str, int], dict] = {}
    for name in paths:
        path = Path(name) if name.endswith(".json") else Path(name) / "results.json"
        for run in json.loads(path.read_text())["runs"]:
            runs.setdefault((run["method"], run["seed"]), run)
    for method in dict.fromkeys(m for m, _ in runs):
        mine = [runs[k] for k in sorted(runs) if k[0] == method]
        print(method)
        for r in mine:
            before, after = r["ood_before"], r["ood_after"]
            print(
                f"  seed {r['seed']}: source {r['source']['mean_reward']:.1f} / "
                f"{r['source']['success_rate']:.0%}, ID {r['id']['mean_reward']:.1f} / "
                f"{r['id']['success_rate']:.0%}, OOD {before['mean_reward']:.1f} / "
                f"{before['success_rate']:.0%} -> {after['mean_reward']:.1f} / "
                f"{after['success_rate']:.0%}"
            )
        held = sum(r["source"]["success_rate"] >= 0.9 for r in mine)
        reward_up = sum(
            r["ood_after"]["mean_reward"] > r["ood_before"]["mean_reward"] for r in mine
        )
        success_up = sum(
            r["ood_after"]["success_rate"] > r["ood_before"]["success_rate"] for r in mine
        )
        success_down = sum(
            r["ood_after"]["success_rate"] < r["ood_before"]["success_rate"] for r in mine
        )

        def mean(suite: str, key: str, runs: list[dict] = mine) -> float:
            return statistics.fmean(r[suite][key] for r in runs)

        print(
            f"  {len(mine)} seeds: source >= 90% in {held}; OOD reward up in {reward_up}, "
            f"success up in {success_up} (down in {success_down}); means: source "
            f"{mean('source', 'mean_reward'):.1f} / {mean('source', 'success_rate'):.0%}, ID "
            f"{mean('id', 'mean_reward'):.1f} / {mean('id', 'success_rate'):.0%}, OOD before "
            f"{mean('ood_before', 'mean_reward'):.1f} / {mean('ood_before', 'success_rate'):.0%}"
            f", after {mean('ood_after', 'mean_reward'):.1f} / "
            f"{mean('ood_after', 'success_rate'):.0%}"
        )


if __name__ == "__main__":
    main(sys.argv[1:])
