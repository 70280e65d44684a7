"""Show that two commits give bit-identical results in the panda benchmark, the fine-tuning
ablation and the command line's ``finetune`` / ``evaluate``.

    python benchmarks/check_same_smokes.py --old REV [--new HEAD] [--out runs/same_smokes]

The code, and what it does in full, is :mod:`sb3_repmt.harness.same_smokes`; this script runs
its ``main``.
"""

import sys
from pathlib import Path

from sb3_repmt.harness.same_smokes import main

if __name__ == "__main__":
    sys.exit(main(repository=Path(__file__).resolve().parent))
