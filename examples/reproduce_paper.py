"""Rerun the paper's comparison (Table 1, learning curves, OOD adaptation) on this machine.

    python examples/reproduce_paper.py --out results/paper              # the paper's budget
    python examples/reproduce_paper.py --out results/cpu --num-seeds 3 --pretrain-steps 150000
    python examples/reproduce_paper.py --out results/smoke --smoke      # a couple of minutes

All arguments are those of ``sb3-repmt reproduce``; rerun the same command to resume.
"""

import sys

from sb3_repmt.harness.cli import main

if __name__ == "__main__":
    sys.exit(main(["reproduce", *sys.argv[1:]]))
