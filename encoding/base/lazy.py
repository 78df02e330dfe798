"""A package's public names imported on first use (PEP 562), so that importing the package costs nothing:
``p2v --help`` must not load torch because ``features`` was imported."""
from __future__ import annotations

import importlib
from typing import Callable, Mapping


def lazy_exports(package: str, where: Mapping[str, str]) -> tuple[Callable[[str], object], Callable[[], list[str]]]:
    """``__getattr__`` and ``__dir__`` for ``package``, whose public name ``n`` lives in its module ``where[n]``.

    Use as ``__getattr__, __dir__ = lazy_exports(__name__, _LAZY)`` in the package's ``__init__``;
    tests/test_layers.py reads ``_LAZY`` as the package's imports.
    """

    def __getattr__(name: str):
        if name in where:
            return getattr(importlib.import_module(f".{where[name]}", package), name)
        raise AttributeError(f"module {package!r} has no attribute {name!r}")

    def __dir__() -> list[str]:
        return sorted(set(where) | set(vars(importlib.import_module(package))))

    return __getattr__, __dir__
