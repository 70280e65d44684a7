"""Many runs on few cores: ``--workers 8`` gives the metrics of ``--workers 1``, with no run
lost or run twice, and the peak memory it takes.

    python benchmarks/fault_load.py --out runs/fault_load [--num-seeds 4] [--workers 8]

The code, and what it does in full, is :mod:`sb3_repmt.harness.load_check`; this script runs
its ``main``.
"""

import sys

from sb3_repmt.harness.load_check import main

if __name__ == "__main__":
    sys.exit(main())
