"""Moved to :mod:`sb3_repmt.harness.protocol` (the protocol's configuration and folder layout, part
of the experiment harness). This 1.0 path keeps working for the 1.x series: each name comes with a
``DeprecationWarning`` naming its new path."""

from sb3_repmt._moved import moved_module

__getattr__, __dir__ = moved_module(__name__, "sb3_repmt.harness.protocol")
