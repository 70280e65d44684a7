"""Can the suite tasks be flown at all? A lower bound on any controller's RMS tracking error,
per evaluation-suite task, beside the reference controllers' errors.

    python benchmarks/feasibility.py [--task-sets source id ood] [--out FILE.md]

The code, and what it does in full, is :mod:`sb3_repmt.harness.feasibility`; this script runs
its ``main``.
"""

from sb3_repmt.harness.feasibility import main

if __name__ == "__main__":
    main()
