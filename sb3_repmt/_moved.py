"""The import paths of 1.0 whose names moved: they keep working for the 1.x series, with a
``DeprecationWarning`` that names the new path.

An old module whose every name moved is a shim of three lines, a docstring, this module's import
and ``__getattr__, __dir__ = moved_module(__name__, NEW, RENAMED)``; a module that keeps its own
names and lost a few gives them a ``__getattr__`` of :func:`moved_names`. Nothing here imports
the new modules before a moved name is asked for, so importing a shim imports nothing more.
"""

from __future__ import annotations

import importlib
import warnings
from collections.abc import Callable, Mapping
from typing import Any

__all__ = ["moved_module", "moved_names", "resolve", "warn_moved"]


def resolve(path: str) -> Any:
    """The object a ``"module:name"`` path names (imports the module)."""
    module, _, name = path.partition(":")
    return getattr(importlib.import_module(module), name)


def warn_moved(old: str, new: str, stacklevel: int = 3) -> None:
    """Warn that ``old`` (a dotted name) moved to ``new`` (``"module:name"``).

    :param stacklevel: as ``warnings.warn``'s; the default points at the code that asked for the
        old name through a module's ``__getattr__``.
    """
    warnings.warn(
        f"{old} moved to {new.replace(':', '.')}; the old path works, with this warning, for the "
        "1.x series",
        DeprecationWarning,
        stacklevel=stacklevel,
    )


def moved_names(old: str, names: Mapping[str, str]) -> Callable[[str], Any]:
    """A module ``__getattr__`` for the module ``old`` that gives each moved name of ``names``
    (old name -> new ``"module:name"``) with a ``DeprecationWarning``; any other name is an
    ``AttributeError``."""
    table = dict(names)

    def __getattr__(name: str) -> Any:
        if name not in table:
            raise AttributeError(f"module {old!r} has no attribute {name!r}")
        value = resolve(table[name])
        warn_moved(f"{old}.{name}", table[name])
        return value

    return __getattr__


def moved_module(
    old: str, new: str, renamed: Mapping[str, str] | None = None
) -> tuple[Callable[[str], Any], Callable[[], list[str]]]:
    """``__getattr__`` and ``__dir__`` for the shim module ``old``, whose names all moved: each
    is the attribute of the same name of the module ``new``, or, for the names in ``renamed``,
    the ``"module:name"`` it names (a name that moved elsewhere, or got a new name). Every one
    comes with a ``DeprecationWarning`` naming its new path."""
    table = dict(renamed or {})

    def __getattr__(name: str) -> Any:
        if name.startswith("__") and name != "__all__":  # the import system's own look-ups
            raise AttributeError(f"module {old!r} has no attribute {name!r}")
        target = table.get(name, f"{new}:{name}")
        try:
            value = resolve(target)
        except AttributeError:
            raise AttributeError(f"module {old!r} has no attribute {name!r}") from None
        warn_moved(f"{old}.{name}", target)
        return value

    def __dir__() -> list[str]:
        return sorted({*dir(importlib.import_module(new)), *table})

    return __getattr__, __dir__
