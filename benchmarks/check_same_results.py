"""Show that two commits give bit-identical protocol results at the shipped defaults.

    python benchmarks/check_same_results.py --old REV [--new HEAD] [--out runs/same_results]
        [--seed 0] [--workers 2]

The code, and what it does in full, is :mod:`sb3_repmt.harness.same_results`; this script runs
its ``main``.
"""

import sys
from pathlib import Path

from sb3_repmt.harness.same_results import main

if __name__ == "__main__":
    sys.exit(main(repository=Path(__file__).resolve().parent))
