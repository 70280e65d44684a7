"""A crafted pickle for the tests that check a file is loaded without running code from it."""

import os
from pathlib import Path


class Payload:
    """Unpickled, runs a shell command that creates ``marker`` (what a hostile file would hold):
    a test asserts the marker is absent after loading."""

    def __init__(self, marker: Path | str):
        self.marker = str(marker)

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))
