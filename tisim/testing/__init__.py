"""Independent references for the tests: numpy implementations of the schemes and closed forms.

``tisim.testing.reference`` (numpy and pure-Python schemes) and ``tisim.testing.validation``
(closed forms, also ``tisim.validation``) are the two modules.
"""

__all__ = ["reference", "validation"]

import importlib as _importlib


def __getattr__(name: str):
    """``tisim.testing.reference`` and ``tisim.testing.validation`` after a bare ``import tisim.testing``
    (the references import nothing of tisim's, so this package does not use :mod:`tisim.core.lazy`)."""
    if name not in __all__:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    return _importlib.import_module(f"{__name__}.{name}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
