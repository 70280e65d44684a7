"""The second benchmark: transfer to new goals of a robot arm (panda-gym ``PandaReachDense-v3``).

    python benchmarks/panda_transfer.py --out DIR [--methods repmt_sac sac] [--seeds 0 1 2 3 4] \
        [--pretrain-steps 30000] [--finetune-steps 5000] [--workers 2]
    python benchmarks/panda_transfer.py --out DIR --report-only

The code, and what it does in full, is :mod:`sb3_repmt.harness.panda_transfer`; this script runs
its ``main``.
"""

from sb3_repmt.harness.panda_transfer import main

if __name__ == "__main__":
    main()
