"""RepMT-SAC on MultiTaskQuad-v0 at the shipped settings, a short training, then evaluation.

    python examples/quickstart.py [--steps 8000]

``RepMTSAC.from_hyperparams()`` builds the model of the published results (the shipped yaml,
``sb3_repmt/hyperparams/repmt_sac.yml``: 4 source-task envs, 5,000 warm-up steps); the default
budget only shows the API (a minute or two on 2 CPU cores). For a policy that flies, train for
about 30,000 steps, or see ``examples/finetune_ood.py``.
"""

from __future__ import annotations

import argparse

from sb3_repmt import RepMTSAC
from sb3_repmt.harness.evaluation import evaluate_quad_suites


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--steps", type=int, default=8_000)
    args = parser.parse_args()

    model = RepMTSAC.from_hyperparams(seed=0).learn(args.steps)

    metrics = evaluate_quad_suites(model, ["source", "id"])
    for task_set, m in metrics.items():
        print(
            f"{task_set:<7} reward {m['mean_reward']:7.1f} +- {m['std_reward']:5.1f}  "
            f"success {m['success_rate']:4.0%}  RMS error {m['mean_rms_error']:.3f} m"
        )
    model.save("repmt_sac_quickstart.zip")


if __name__ == "__main__":
    main()
