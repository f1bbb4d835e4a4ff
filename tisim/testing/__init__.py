"""Independent references for the tests: numpy implementations of the schemes and closed forms.

``tisim.testing.reference`` (numpy and pure-Python schemes) and ``tisim.testing.validation``
(closed forms, also ``tisim.validation``) are the two modules.
"""

__all__ = ["reference", "validation"]
