"""The one-liner: RepMT-SAC on MultiTaskQuad-v0 with default settings, then evaluation.

    python examples/quickstart.py [--steps 5000]

The default budget only shows the API (a few minutes on 2 CPU cores); for a policy that flies,
train with the shipped hyperparameters (``sb3-repmt train --algo repmt_sac --env
MultiTaskQuad-v0``) or see ``examples/finetune_ood.py``.
"""

from __future__ import annotations

import argparse

from sb3_repmt import RepMTSAC, evaluate


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--steps", type=int, default=5_000)
    args = parser.parse_args()

    model = RepMTSAC("MultiTaskQuad-v0", seed=0).learn(args.steps)

    metrics = evaluate(model, ["source", "id"])
    for task_set, m in metrics.items():
        print(
            f"{task_set:<7} reward {m['mean_reward']:7.1f} +- {m['std_reward']:5.1f}  "
            f"success {m['success_rate']:4.0%}  RMS error {m['mean_rms_error']:.3f} m"
        )
    model.save("repmt_sac_quickstart.zip")


if __name__ == "__main__":
    main()
