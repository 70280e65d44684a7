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

        reward, success = (
            [r["ood_after"][key] - r["ood_before"][key] for r in mine]
            for key in ("mean_reward", "success_rate")
        )
        means = ", ".join(
            f"{suite} {statistics.fmean(r[suite]['mean_reward'] for r in mine):.1f} / "
            f"{statistics.fmean(r[suite]['success_rate'] for r in mine):.0%}"
            for suite in ("source", "id", "ood_before", "ood_after")
        )
        print(
            f"  {len(mine)} seeds: source >= 90% in {held}; OOD reward up in "
            f"{sum(c > 0 for c in reward)}, success up in "
            f"{sum(c > 0 for c in success)} (down in "
            f"{sum(c < 0 for c in success)}); means: {means}"
        )


if __name__ == "__main__":
    main(sys.argv[1:])
