"""``python -m sb3_repmt ...`` is the ``sb3-repmt`` command: the program's entry point.

The program is :mod:`sb3_repmt.harness.cli` (the plugin's commands and the experiment
harness's), so this module, the program and no library module, is the one module outside
:mod:`sb3_repmt.harness` that imports the harness (``tests/test_package.py`` exempts it by name).
"""

import sys

from sb3_repmt.harness.cli import main

sys.exit(main())
