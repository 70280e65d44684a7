"""The pre-registered readings of docs/results/actor_keys_150k (R1, R2, R3), arm against arm.

    python docs/results/actor_keys_150k/gather.py            # this page's four arms
    python docs/results/actor_keys_150k/gather.py "NAME=METHOD:PROTOCOL:ABLATION[,ABLATION]" ...

Reads the protocol folders (``runs/<arm>/runs/<method>_seed<k>/``: the pretraining curve and
``metrics.json``) and the finetune_ablation result files (``results.jsonl``) named in
``ARMS``, relative to the current folder (where ``runs/`` is), and prints per seed: the source
success of the last three pretraining evaluations (R1), the validation OOD reward zero-shot (R2)
and after the shipped fine-tuning (R3), and the protocol's suites for the record.
"""

from __future__ import annotations

import json
import statistics
import sys
from pathlib import Path

SEEDS = (0, 1, 2)
# arm: (method, protocol folder, finetune_ablation folders)
ARMS = {
    "repmt off": ("repmt_sac", "runs/sb_off", ("runs/sel_150k", "runs/sel_150k_r1")),
    "repmt on": ("repmt_sac", "runs/ak_on", ("runs/ak_on_ft", "runs/ak_on_ft_r1")),
    "sac off": ("sac", "runs/sac_150k", ("runs/sac_zero",)),
    "sac on": ("sac", "runs/ak_sac", ("runs/ak_sac_ft",)),
}


def ablation_rows(folders: tuple[str, ...]) -> list[dict]:
    rows = []
    for folder in folders:
        path = Path(folder) / "results.jsonl"
        if path.is_file():
            rows += [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
    return rows


def parse_arm(text: str) -> tuple[str, tuple[str, str, tuple[str, ...]]]:
    """``NAME=METHOD:PROTOCOL:ABLATION[,ABLATION...]`` -> an entry of ``ARMS``."""
    name, _, rest = text.partition("=")
    method, protocol, ablations = rest.split(":")
    return name, (method, protocol, tuple(ablations.split(",")))


def main(arm_args: list[str]) -> None:
    arms = dict(parse_arm(a) for a in arm_args) if arm_args else ARMS
    for arm, (method, protocol, folders) in arms.items():
        if not Path(protocol).is_dir():
            print(f"{arm}: {protocol} missing")
            continue
        rows = ablation_rows(folders)
        print(f"== {arm} ({protocol})")
        zero_shot, finals, changes = [], [], []
        suite_rows: list[dict] = []
        for seed in SEEDS:
            run = Path(protocol) / "runs" / f"{method}_seed{seed}"
            curve_file, metrics_file = run / "curve_pretrain.jsonl", run / "metrics.json"
            if not metrics_file.is_file():
                print(f"  seed {seed}: not finished")
                continue
            curve = [json.loads(line) for line in curve_file.read_text().splitlines()]
            last3 = [c["success_rate"] for c in curve[-3:]]
            metrics = json.loads(metrics_file.read_text())
            suite_rows.append(metrics)
            suites = " ".join(
                f"{k} {metrics[k]['mean_reward']:.1f}/{metrics[k]['success_rate']:.0%}"
                for k in ("source", "id", "ood_before", "ood_after")
            )
            start = [
                r["ood_validation_after"]["mean_reward"]
                for r in rows
                if r["seed"] == seed and r["variant"] == "pretrained"
            ]
            shipped = sorted(
                (r["replicate"], r["ood_validation_after"]["mean_reward"])
                for r in rows
                if r["seed"] == seed and r["variant"] == "shipped"
            )
            line = f"  seed {seed}: last 3 source success {last3} (R1 {min(last3) >= 0.9})"
            if start:
                zero_shot.append(start[0])
                line += f" | validation zero-shot {start[0]:.1f}"
                for replicate, value in shipped:
                    finals.append(value)
                    changes.append(value - start[0])
                    line += f", shipped r{replicate} {value:.1f} ({value - start[0]:+.1f})"
            print(line + f"\n    suites (record only): {suites}")
        if suite_rows:
            means = " | ".join(
                f"{k} {statistics.fmean(m[k]['mean_reward'] for m in suite_rows):.1f} / "
                f"{100 * statistics.fmean(m[k]['success_rate'] for m in suite_rows):.1f}%"
                for k in ("source", "id", "ood_before", "ood_after")
            )
            print(f"  suites, mean over {len(suite_rows)} seeds (record only): {means}")
        if zero_shot:
            print(f"  mean zero-shot validation {statistics.fmean(zero_shot):.1f}")
        if changes:
            print(
                f"  shipped: {len(changes)} runs, above start {sum(c > 0 for c in changes)}, "
                f"mean final {statistics.fmean(finals):.1f}, mean change "
                f"{statistics.fmean(changes):+.2f}"
            )


if __name__ == "__main__":
    main(sys.argv[1:])
