"""``python -m sb3_repmt ...`` is the ``sb3-repmt`` command."""

import sys

from sb3_repmt.cli import main

sys.exit(main())
