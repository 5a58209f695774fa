"""Lazy package exports: ``import textmesh4d.X`` stays cheap; sub-modules load on first use."""

from __future__ import annotations

import importlib
from collections.abc import Callable
from typing import Any


def lazy_exports(package: str, exports: dict[str, str]) -> tuple[Callable[[str], Any], list[str]]:
    """A module ``__getattr__`` resolving ``exports`` (name → sub-module) and its ``__all__``.

    Usage in a package's ``__init__``::

        __getattr__, __all__ = lazy_exports(__name__, {"PoissonSolver": "poisson"})
    """

    def __getattr__(name: str) -> Any:
        if name in exports:
            return getattr(importlib.import_module(f"{package}.{exports[name]}"), name)
        raise AttributeError(f"module {package!r} has no attribute {name!r}")

    return __getattr__, sorted(exports)
