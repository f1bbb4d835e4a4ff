"""Convert a model directory an older tisim wrote (format ``tisim-deeponet/2``) to ``tisim-operator/3``.

    python -m tisim.neural.convert MODEL_DIR

The weights file is checked against the sha256 the old model.json recorded and left as it is;
model.json is rewritten with the model's ``kind``, the architecture under its current names
(the ``seed`` branch is now ``conv``; the normalisation read from the weights' shapes where the
old file did not record it) and a digest over its fields, then loaded with every check of
:func:`tisim.neural.operator.load_operator` before it replaces the old one (kept as
``model.v2.json``).  Format ``tisim-deeponet/1`` recorded no weights digest and cannot be
converted: retrain it.
"""

from __future__ import annotations

import hashlib
import shutil
import sys
from pathlib import Path

from ..core.files import atomic_write_json
from ..core.resources import available_memory_bytes
from .base import OperatorError
from .deeponet import RENAMED_BRANCHES
from .operator import FORMAT, json_digest, load_operator, read_bounded, read_info, regular_file_size

__all__ = ["convert_model"]


def _normalisation(weights: bytes) -> str:
    from safetensors.torch import load

    state = load(weights)
    return "pointwise" if state["output_std"].ndim else "scalar"


def convert_model(directory: str | Path) -> Path:
    """Rewrite ``directory``'s model.json as ``tisim-operator/3`` (see the module docstring)."""
    directory = Path(directory)
    info = read_info(directory)
    where = directory / "model.json"
    if info.get("format") == FORMAT:
        raise OperatorError(f"{where} is already {FORMAT}; nothing to convert")
    if info.get("format") != "tisim-deeponet/2":
        raise OperatorError(f"{where}: format {info.get('format')!r} cannot be converted (only 'tisim-deeponet/2'); "
                            "retrain the model (tisim train)")
    path = directory / "model.safetensors"
    size = regular_file_size(path, "model.safetensors")
    if size > available_memory_bytes() // 2:
        raise OperatorError(f"{path} is larger than half the memory available; the model is damaged")
    weights = read_bounded(path, size)
    if hashlib.sha256(weights).hexdigest() != info.get("weights_sha256"):
        raise OperatorError(f"{path}: its sha256 does not match model.json; the model is "
                            "damaged and cannot be converted")
    architecture = dict(info.get("architecture") or {})
    kind = architecture.setdefault("kind", "deeponet")
    if kind == "deeponet":
        architecture["branch"] = RENAMED_BRANCHES.get(architecture.get("branch"), architecture.get("branch"))
        architecture.setdefault("normalisation", _normalisation(weights))
    new = {**info, "format": FORMAT, "kind": kind, "architecture": architecture}
    new.pop("json_sha256", None)
    new["json_sha256"] = json_digest(new)
    staging = directory / "model.v3.json"
    atomic_write_json(staging, new, indent=2)
    shutil.copy2(where, directory / "model.v2.json")
    staging.replace(where)
    try:
        load_operator(directory)
    except OperatorError:
        (directory / "model.v2.json").replace(where)  # the old file back: nothing changed
        raise
    return directory


def main(argv: list[str] | None = None) -> int:
    args = sys.argv[1:] if argv is None else argv
    if len(args) != 1:
        print("usage: python -m tisim.neural.convert MODEL_DIR", file=sys.stderr)
        return 2
    try:
        convert_model(args[0])
    except OperatorError as error:
        print(f"Error: {error}", file=sys.stderr)
        return 1
    print(f"{args[0]}: model.json is now {FORMAT} (the old one is model.v2.json)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
