"""Gradient updates per second of RepMTSAC, CTRLSAC, SB3's SAC, TQC and CrossQ, in one run.

    python benchmarks/bench_updates.py                  # default sizes, 1 thread
    python benchmarks/bench_updates.py --net-arch 128 128 --feature-dim 64 --only RepMTSAC CTRLSAC

The code, and what it does in full, is :mod:`sb3_repmt.harness.bench_updates`; this script runs
its ``main``.
"""

from sb3_repmt.harness.bench_updates import main

if __name__ == "__main__":
    main()
