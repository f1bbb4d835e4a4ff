"""Lazy re-exports for the subpackages' ``__init__`` (PEP 562).

``from tisim.data import KernelStore`` works, and ``import tisim.data`` still loads nothing heavy:
each name is imported from its module the first time it is used (torch, rerun or zarr only then).
"""

from __future__ import annotations

import importlib
import sys

__all__ = ["lazy_exports", "submodule"]


def submodule(package: str, name: str):
    """``package.name`` imported, as an attribute lookup would find it had it been imported already
    (``tisim.core.backend`` after a bare ``import tisim``); AttributeError where there is no such module."""
    if name.startswith("__"):
        raise AttributeError(f"module {package!r} has no attribute {name!r}")
    try:
        return importlib.import_module(f"{package}.{name}")
    except ModuleNotFoundError as error:
        if error.name != f"{package}.{name}":
            raise  # the module exists and one of its own imports is missing
        raise AttributeError(f"module {package!r} has no attribute {name!r}") from None


def lazy_exports(package: str, exports: dict[str, str]):
    """``__getattr__`` and ``__dir__`` for ``package``: ``exports`` maps a public name to its submodule.

    The first use of a name imports ``package.submodule`` and keeps the object in the package, so a
    name is looked up once; a name not in ``exports`` raises AttributeError as usual.
    """

    def __getattr__(name: str):
        module = exports.get(name)
        if module is None:
            return submodule(package, name)
        value = getattr(importlib.import_module(f"{package}.{module}"), name)
        setattr(sys.modules[package], name, value)
        return value

    def __dir__() -> list[str]:
        return sorted(set(vars(sys.modules[package])) | set(exports))

    return __getattr__, __dir__
