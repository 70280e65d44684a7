"""Per-run validation changes of finetune_ablation.py result files, against ``pretrained``.

    python docs/results/selection_150k/gather.py FOLDER_OR_FILE [...]

Each argument is a folder holding ``results.jsonl`` or a ``.jsonl`` file; together they must
hold the ``pretrained`` variant of every seed (the start each change is measured from).
"""

from __future__ import annotations

import json
import statistics
import sys
from pathlib import Path


def main(paths: list[str]) -> None:
    rows = []
    for name in paths:
        path = Path(name) if name.endswith(".jsonl") else Path(name) / "results.jsonl"
        if path.is_file():
            rows += [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
    start = {
        r["seed"]: r["ood_validation_after"]["mean_reward"]
        for r in rows
        if r["variant"] == "pretrained"
    }
    print("pretrained validation reward", {s: round(v, 1) for s, v in sorted(start.items())})
    for variant in sorted({r["variant"] for r in rows} - {"pretrained"}):
        runs = sorted(
            (r for r in rows if r["variant"] == variant), key=lambda r: (r["replicate"], r["seed"])
        )
        changes = []
        for r in runs:
            validation, suite = r["ood_validation_after"], r["ood_after"]
            change = validation["mean_reward"] - start[r["seed"]]
            changes.append(change)
            line = (
                f"  {variant:26s} r{r['replicate']} s{r['seed']} validation "
                f"{validation['mean_reward']:.1f} ({change:+.1f}) "
                f"S {validation['success_rate']:.0%}"
                f" | suite {suite['mean_reward']:.1f} / {suite['success_rate']:.0%}"
            )
            if r.get("selection"):
                s = r["selection"]
                line += (
                    f" | selection {s['before']['mean_return']:.1f} -> "
                    f"{s['after']['mean_return']:.1f}, kept fine-tuned: {s['kept_fine_tuned']}, "
                    f"training steps {s['training_steps']}"
                )
            print(line)
        print(
            f"{variant}: {len(changes)} runs, above {sum(c > 0 for c in changes)}, below "
            f"{sum(c < 0 for c in changes)}, worst {min(changes):+.1f}, "
            f"mean {statistics.fmean(changes):+.2f}"
        )


if __name__ == "__main__":
    main(sys.argv[1:])
