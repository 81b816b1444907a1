"""Lazy package exports: a stage package names what it offers without importing it.

``from slscan.registration import icp`` imports ``registration/icp.py`` (and what it needs)
on first use, not every module of the stage; so ``slscan --help`` and the commands that need
one stage start without loading SciPy's optimisers, Numba or Mitsuba (PEP 562).
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from typing import Any


def lazy_exports(
    package: str, namespace: dict[str, Any], exports: dict[str, str]
) -> tuple[Callable[[str], Any], Callable[[], list[str]]]:
    """Module ``__getattr__`` and ``__dir__`` for ``package``: ``exports`` maps each public
    name to the submodule (relative, without the dot) that defines it; a name is imported
    when first asked for and then kept in the package's ``namespace``."""

    def __getattr__(name: str) -> Any:
        module = exports.get(name)
        if module is None:
            raise AttributeError(f"module {package!r} has no attribute {name!r}")
        value = getattr(importlib.import_module(f".{module}", package), name)
        namespace[name] = value
        return value

    def __dir__() -> list[str]:
        return sorted({*namespace, *exports})

    return __getattr__, __dir__
