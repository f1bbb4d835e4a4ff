"""Model kinds and named architectures.

A model.json's ``kind`` (``"deeponet"``, ``"fno"``) names a :class:`ModelKind`: the model class,
its architecture dataclass, the check of every architecture field, and the sizes the loader
checks before it reads or builds anything (parameters, numbers in the saved state, memory to
load).  :data:`ARCHITECTURES` names the architectures the training plans use; each kind serves both
plant classes (its ``pde`` field: a triangle, or a kernel of one variable), and the trainer builds
the class of its store (:func:`build_model`).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, replace

from torch import nn

from . import deeponet, fno
from .base import OperatorError

__all__ = ["MODEL_KINDS", "ModelKind", "ARCHITECTURES", "RENAMED", "architecture_from_dict", "build_model",
           "named_architecture", "kind_of"]


@dataclass(frozen=True)
class ModelKind:
    model: type
    architecture: type
    check: Callable  # (fields, nx, where) -> architecture, every field checked
    parameter_count: Callable  # (nx, architecture) -> int
    state_size: Callable  # (nx, architecture) -> numbers in model.safetensors
    load_bytes: Callable  # (nx, architecture) -> bytes to load it
    describe: Callable  # architecture -> a few words for messages


MODEL_KINDS = {
    "deeponet": ModelKind(deeponet.DeepONet, deeponet.Architecture, deeponet.check_architecture,
                          deeponet.parameter_count, deeponet.state_size, deeponet.load_bytes, deeponet.describe),
    "fno": ModelKind(fno.FNO, fno.FNOArchitecture, fno.check_architecture, fno.parameter_count, fno.state_size,
                     fno.load_bytes, fno.describe),
}

Architecture, FNOArchitecture = deeponet.Architecture, fno.FNOArchitecture
ARCHITECTURES = {
    # docs/math.md, section 5: the paper's conv branch, trunk 2 -> 128 -> 256 -> 256, ReLU, about 18.8M
    # parameters at N = 101
    "paper": Architecture(branch="conv", branch_widths=(1028,), trunk_widths=(128, 256), basis=256, activation="relu"),
    "light": Architecture(branch="mlp", branch_widths=(256, 256), trunk_widths=(128, 128), basis=128,
                          activation="gelu"),
    "tiny": Architecture(branch="mlp", branch_widths=(32,), trunk_widths=(32,), basis=16, activation="tanh"),
    # light's size, per-point normalisation, a smooth activation (issue 12: 1% on the seed recipe)
    "accurate": Architecture(branch="mlp", branch_widths=(256, 256), trunk_widths=(128, 128), basis=128,
                             activation="gelu", normalisation="pointwise"),
    "fno": FNOArchitecture(),
    "fno-tiny": FNOArchitecture(width=8, modes=4, layers=1),
    # the transport class (issue 27): kernels of one variable, the trunk at N points, the FNO in 1-D.
    # transport-paper: the adaptive paper's notebook (branch N -> 64 -> 64, trunk 1 -> 64 -> 64, ReLU)
    "transport-paper": Architecture(branch="mlp", branch_widths=(64,), trunk_widths=(64,), basis=64, activation="relu",
                                    pde="transport"),
    "transport": Architecture(branch="mlp", branch_widths=(128, 128), trunk_widths=(64, 64), basis=64,
                              activation="gelu", normalisation="pointwise", pde="transport"),
    "transport-fno": FNOArchitecture(width=24, modes=16, layers=4, pde="transport"),
}
#: names an older tisim used for architectures and training plans, and what they are called now
RENAMED = {"seed": "paper"}


def named_architecture(name: str):
    """The architecture called ``name``; an old name is refused with its new one."""
    if name in RENAMED:
        raise OperatorError(f"architecture {name!r} is now called {RENAMED[name]!r}")
    if name not in ARCHITECTURES:
        raise OperatorError(f"unknown architecture {name!r}; expected one of {sorted(ARCHITECTURES)}")
    return ARCHITECTURES[name]


def kind_of(kind, where: str) -> ModelKind:
    if not isinstance(kind, str) or kind not in MODEL_KINDS:
        raise OperatorError(f"{where}: unknown model kind {kind!r}; expected one of {sorted(MODEL_KINDS)}")
    return MODEL_KINDS[kind]


def architecture_from_dict(fields, nx: int, where: str = "architecture"):
    """The architecture dataclass of a model.json ``architecture`` object, every field checked
    (:class:`OperatorError` naming ``where`` and the key)."""
    kind = fields.get("kind") if isinstance(fields, dict) else None
    return kind_of(kind, where).check(fields, nx, where)


def build_model(nx: int, architecture, pde: str | None = None) -> nn.Module:
    """A fresh model of ``architecture`` (a dataclass) on the grid of ``nx`` points, for the plant class
    ``pde`` where given (the architecture's own otherwise): the same family, its output the class's."""
    if pde is not None:
        architecture = replace(architecture, pde=pde)
    return kind_of(architecture.kind, "architecture").model(nx, architecture)
