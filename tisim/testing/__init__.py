"""Independent references for the tests: numpy implementations of the schemes and closed forms.

``tisim.testing.reference`` (numpy and pure-Python schemes) and ``tisim.testing.validation``
(closed forms, also ``tisim.validation``) are the two modules.
"""

__all__ = ["reference", "validation"]

import importlib  # noqa: E402


def __getattr__(name: str):
    """The two modules, imported on first use (``tisim.testing.validation`` after a bare ``import tisim.testing``)."""
    if name in __all__:
        return importlib.import_module(f"{__name__}.{name}")
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
