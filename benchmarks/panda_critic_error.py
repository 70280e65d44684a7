"""Why a method transfers or not on the panda benchmark: how well each pretrained critic
predicts the return of its own policy on the source goals and on the new (OOD) goals.

    python benchmarks/panda_critic_error.py --runs runs/panda_transfer \
        [--methods repmt_sac sac tqc] [--seeds 0 1 2 3 4] [--out DIR]

The code, and what it does in full, is :mod:`sb3_repmt.harness.panda_critic_error`; this script runs
its ``main``.
"""

from sb3_repmt.harness.panda_critic_error import main

if __name__ == "__main__":
    main()
