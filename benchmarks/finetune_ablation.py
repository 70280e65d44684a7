"""Fine-tuning recipes on the pretrained models of a protocol run: which adaptation works?

    python benchmarks/finetune_ablation.py --protocol docs/results/archive/cpu_150k \
        --out docs/results/archive/cpu_150k/finetune_ablation [--methods repmt_sac ctrl_sac] \
        [--variants pretrained shipped trained_awac] [--replicates 0 1 2] [--workers 2]

The code, and what it does in full, is :mod:`sb3_repmt.harness.finetune_ablation`; this script runs
its ``main``.
"""

from sb3_repmt.harness.finetune_ablation import main

if __name__ == "__main__":
    main()
