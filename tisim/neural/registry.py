"""Model kinds: a checkpoint's ``architecture.kind`` (model.json) -> the model class that rebuilds it.

``build_model(nx, architecture)`` makes a fresh :class:`tisim.neural.operator.DeepONet` or
:class:`tisim.neural.fno.FNO` from an architecture dataclass or its model.json dict (an entry
without ``kind`` is a DeepONet: checkpoints written before FNOs existed).
"""

from __future__ import annotations

from torch import nn

from .fno import FNO, FNOArchitecture
from .operator import Architecture, DeepONet, OperatorError

__all__ = ["MODEL_KINDS", "architecture_from_dict", "build_model"]

#: model kind -> (model class, architecture dataclass)
MODEL_KINDS = {"deeponet": (DeepONet, Architecture), "fno": (FNO, FNOArchitecture)}


def architecture_from_dict(fields: dict):
    """The architecture dataclass of a model.json ``architecture`` entry (lists back to tuples)."""
    kind = fields.get("kind", "deeponet")
    if kind not in MODEL_KINDS:
        raise OperatorError(f"unknown model kind {kind!r}; expected one of {sorted(MODEL_KINDS)}")
    cls = MODEL_KINDS[kind][1]
    unknown = set(fields) - set(cls.__dataclass_fields__)
    if unknown:
        raise OperatorError(f"unknown {kind} architecture fields {sorted(unknown)}")
    return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in fields.items()})


def build_model(nx: int, architecture) -> nn.Module:
    """A fresh model of ``architecture`` (a dataclass or a model.json dict) on the grid of ``nx`` points."""
    if isinstance(architecture, dict):
        architecture = architecture_from_dict(architecture)
    return MODEL_KINDS[architecture.kind][0](nx, architecture)
