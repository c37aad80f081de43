"""Lazy subpackage surfaces (PEP 562): a curated ``__all__`` whose names load on first use,
so importing a subpackage imports none of its heavy or optional dependencies."""

from __future__ import annotations

import importlib
from collections.abc import Callable, Mapping

__all__ = ["lazy_exports"]


def lazy_exports(package: str, exports: Mapping[str, str]) -> tuple[list[str], Callable, Callable]:
    """``(__all__, __getattr__, __dir__)`` for ``package``, where ``exports`` maps each
    public name to the submodule (relative to ``package``) that defines it."""
    names = sorted(exports)

    def __getattr__(name: str):
        if name not in exports:
            raise AttributeError(f"module {package!r} has no attribute {name!r}")
        return getattr(importlib.import_module(f"{package}.{exports[name]}"), name)

    def __dir__() -> list[str]:
        return names

    return names, __getattr__, __dir__
