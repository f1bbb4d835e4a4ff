"""Model directories of every operator kind: :func:`save_operator`, :func:`load_operator`, and the
loop's plug-in (:class:`NeuralKernels`).

A model directory holds ``model.safetensors`` (the weights and normalisation buffers, float32)
and ``model.json`` (format ``tisim-operator/3``: the ``kind``, the plant class ``pde`` (a
directory without it is a reaction-diffusion model), the grid ``nx``, the ``architecture``, the parameter count, the sha256 of the weights file, the training metadata,
and ``json_sha256``, the sha256 of everything else in model.json, so a changed field reads as
damaged), both replaced atomically.  Loading dispatches on ``kind`` through
:mod:`tisim.neural.registry` and checks, before it reads the weights: model.json is a regular
file of sane size, the format, the json digest, every architecture field of that kind, the
grid, the memory the model would take, and that the weights file is a regular file of the size
the architecture implies (a symlink to /dev/zero is refused at once); then the weights' digest,
that every number is finite, and that the weights fit the architecture.  Every refusal is one
line naming the file.  Directories an older tisim wrote (``tisim-deeponet/2``) are refused
with the command that converts them (:mod:`tisim.neural.convert`).
"""

from __future__ import annotations

import hashlib
import json
import math
import stat
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch

from ..core import backend
from ..core.files import atomic_write_bytes, atomic_write_json
from ..core.paths import Kind, classify, require
from ..core.resources import available_memory_bytes, format_bytes
from ..errors import environment_fault
from .base import OperatorError, TriangleModel, pinned_threads
from .deeponet import Architecture, DeepONet, parameter_count
from .registry import ARCHITECTURES, kind_of

__all__ = ["ARCHITECTURES", "Architecture", "DeepONet", "save_operator", "load_operator", "model_digest", "OperatorError",
           "LoadedOperator", "NeuralKernels", "default_device", "FORMAT", "parameter_count", "json_digest",
           "read_info", "check_info",
           "regular_file_size", "read_bounded"]

FORMAT = "tisim-operator/3"
CONVERT = "python -m tisim.neural.convert {directory}"
#: a model may take at most this share of the memory available now
_MEMORY_SHARE = 0.5
_MAX_JSON_BYTES = 64 * 2**20
_MAX_HEADER_BYTES = 2**20  # safetensors' JSON header (a hundred bytes a tensor), after its 8-byte length
#: The loop's plug-in evaluates whole blocks of this many rows (the last one padded).  A CPU matrix
#: product takes another code path for row counts that are not a multiple of the SIMD width (on an
#: AVX2 machine f64 rows 1-3, 5, 7, 9, ... give other bits than the same rows inside a batch of
#: 1024), so without the padding a plant's kernel would depend on how many plants share its batch
#: (a Ray shard of 2 against a local batch of 4).  Cost: B = 1 evaluates 8 rows (about 2.2x the
#: forward pass of one row for `accurate`, N = 101).
ROW_BLOCK = 8
#: How far beyond its training range, in the model's input std at a sensor, an estimate may go
#: before the loop flags the plant (:meth:`LoadedOperator.flagged_range`).
RANGE_TOLERANCE = 0.05


def default_device() -> torch.device:
    """The torch device (the one place it is chosen): the CPU when Taichi was started on the CPU
    (``tisim.init(arch="cpu")``, ``--arch cpu``), else CUDA where present."""
    runtime = backend.runtime()
    if runtime is not None and runtime.arch == "cpu":
        return torch.device("cpu")
    return torch.device("cuda" if torch.cuda.is_available() else "cpu")


def _json_safe(value):
    """Metadata as JSON: a non-finite float (an empty test split's mean) becomes null."""
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: _json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_json_safe(v) for v in value]
    return value


def json_digest(info: dict) -> str:
    """The sha256 of every field of a model.json but ``json_sha256`` itself (canonical JSON)."""
    rest = {k: v for k, v in info.items() if k != "json_sha256"}
    return hashlib.sha256(json.dumps(rest, sort_keys=True, separators=(",", ":")).encode()).hexdigest()


def save_operator(model: TriangleModel, directory: str | Path, *, metadata: dict) -> Path:
    """Write ``model.safetensors`` and ``model.json`` into ``directory``, each atomically; a model with a
    non-finite or non-float32 weight is refused (nothing is written)."""
    from safetensors.torch import save

    directory = Path(directory)
    state = {k: v.detach().cpu().contiguous() for k, v in model.state_dict().items()}
    for name, tensor in state.items():
        if tensor.dtype != torch.float32:
            raise OperatorError(f"{directory}: weight {name} is {tensor.dtype}, not float32; the model was not saved")
        if not bool(torch.isfinite(tensor).all()):
            raise OperatorError(f"{directory}: weight {name} is not finite (NaN or inf); the model was not saved")
    weights = save(state)
    directory.mkdir(parents=True, exist_ok=True)
    architecture = asdict(model.architecture)
    info = {"format": FORMAT, "kind": architecture["kind"], "pde": architecture["pde"], "nx": model.nx,
            "architecture": architecture,
            "parameters": sum(p.numel() for p in model.parameters()),
            "weights_sha256": hashlib.sha256(weights).hexdigest(), **_json_safe(metadata)}
    info = json.loads(json.dumps(info))  # what a reader parses (tuples become lists) is what is digested
    info["json_sha256"] = json_digest(info)
    atomic_write_bytes(directory / "model.safetensors", weights)
    atomic_write_json(directory / "model.json", info, indent=2)
    return directory


def regular_file_size(path: Path, what: str) -> int:
    """The size of ``path``, refused unless it is a regular file (after symlinks)."""
    try:
        status = path.stat()
    except FileNotFoundError:
        raise OperatorError(f"{path}: no {what}; the model directory is incomplete (tisim train writes one)") from None
    except OSError as error:
        raise environment_fault(error, path) or OperatorError(f"{path} cannot be read ({error.strerror or error})") from None
    if not stat.S_ISREG(status.st_mode):
        raise OperatorError(f"{path} is not a regular file (a device, folder or pipe); the model is damaged")
    return status.st_size


def read_bounded(path: Path, limit: int, *, whole: bool = True) -> bytes:
    """At most ``limit`` bytes of ``path``; with ``whole``, a file that grew past them is refused."""
    try:
        with path.open("rb") as handle:
            data = handle.read(limit + 1 if whole else limit)
    except OSError as error:
        raise environment_fault(error, path) or OperatorError(f"{path} cannot be read ({error.strerror or error})") from None
    if len(data) > limit:
        raise OperatorError(f"{path} is larger than its size said; the model is damaged")
    return data


def model_digest(directory: str | Path) -> str:
    """What a model directory holds, as one digest: model.json's own (it covers every field, the weights'
    sha256 among them), so a model retrained in place has another digest than the one before."""
    return read_info(Path(directory))["json_sha256"]


def read_info(directory: Path) -> dict:
    """The parsed model.json of ``directory`` (its size checked before it is read)."""
    kind = classify(directory)
    if kind is Kind.MISSING:
        raise OperatorError(f"{directory}: no such model directory")
    if kind not in (Kind.FOLDER, Kind.FILE):  # too long a name, a dangling link, no permission, ...: said by kind
        require(directory, "input folder", "model directory", error=OperatorError)
    if not directory.is_dir():
        raise OperatorError(f"{directory} is a file; a model is a directory with model.json and model.safetensors")
    path = directory / "model.json"
    if not path.exists():
        raise OperatorError(f"{directory}: no model.json; not a tisim model directory (tisim train writes one)")
    size = regular_file_size(path, "model.json")
    if size > _MAX_JSON_BYTES:
        raise OperatorError(f"{path} is {format_bytes(size)}, not a model.json (at most {format_bytes(_MAX_JSON_BYTES)})")
    data = read_bounded(path, size)  # its own errors name the file (a TisimError is a ValueError)
    try:
        info = json.loads(data)
    except (UnicodeDecodeError, ValueError) as error:
        raise OperatorError(f"{path} is damaged ({type(error).__name__}: {error})") from None
    if not isinstance(info, dict):
        raise OperatorError(f"{path} is damaged (not a JSON object)")
    return info


def check_info(info: dict, where: str, directory: Path):
    """(kind, nx, architecture) of a parsed model.json, every field checked, digest first."""
    found = info.get("format")
    if found == "tisim-deeponet/1":
        raise OperatorError(f"{where}: format 'tisim-deeponet/1' has no weights digest; retrain the model with this "
                            "tisim (tisim train)")
    if found == "tisim-deeponet/2":
        raise OperatorError(f"{where}: format 'tisim-deeponet/2' (an older tisim) has no digest over its architecture;"
                            f" convert it with `{CONVERT.format(directory=directory)}` or retrain it (tisim train)")
    if found != FORMAT:
        raise OperatorError(f"{where}: unknown format {found!r}, expected {FORMAT!r}")
    for key in ("json_sha256", "kind", "nx", "architecture", "parameters", "weights_sha256"):
        if key not in info:
            raise OperatorError(f"{where}: key {key} missing; the file is damaged")
    if info["json_sha256"] != json_digest(info):
        raise OperatorError(f"{where}: its fields do not match its json_sha256 (the file was edited or is damaged); "
                            "restore or retrain the model")
    kind = kind_of(info["kind"], where)
    nx = info["nx"]
    if isinstance(nx, bool) or not isinstance(nx, int) or nx < 3:
        raise OperatorError(f"{where}: nx must be an integer >= 3, got {nx!r}; the file is damaged")
    digest = info["weights_sha256"]
    if not isinstance(digest, str) or len(digest) != 64:
        raise OperatorError(f"{where}: weights_sha256 must be a sha256 hex digest, got {digest!r}")
    fields = info["architecture"]
    if isinstance(fields, dict) and fields.get("kind", info["kind"]) != info["kind"]:
        raise OperatorError(f"{where}: architecture.kind {fields.get('kind')!r} is not the kind {info['kind']!r}")
    architecture = kind.check(fields, nx, where)
    if info.get("pde", architecture.pde) != architecture.pde:
        raise OperatorError(f"{where}: pde {info.get('pde')!r} is not the architecture's {architecture.pde!r}; the file "
                            "is damaged")
    count = kind.parameter_count(nx, architecture)
    need, memory = kind.load_bytes(nx, architecture), available_memory_bytes()
    if need > _MEMORY_SHARE * memory:
        raise OperatorError(f"{where}: the architecture (nx = {nx}, {kind.describe(architecture)}) has {count:,} "
                            f"parameters and needs about {format_bytes(need)} to load, more than half of the "
                            f"{format_bytes(memory)} available; the file is damaged or the model is too large for "
                            "this machine")
    if info["parameters"] != count:
        raise OperatorError(f"{where}: parameters is {info['parameters']!r} but the architecture has {count}; "
                            "the file is damaged")
    return kind, nx, architecture


def _read_weights(directory: Path, digest: str, numbers: int) -> dict:
    """The state dict of ``model.safetensors`` (``numbers`` float32 values): its size checked before
    it is read, its sha256 against model.json, every value finite."""
    from safetensors import SafetensorError
    from safetensors.torch import load

    path = directory / "model.safetensors"
    size = regular_file_size(path, "model.safetensors")
    header = int.from_bytes(read_bounded(path, 8, whole=False), "little") if size >= 8 else -1
    expected = 8 + header + 4 * numbers
    if not 0 < header <= _MAX_HEADER_BYTES or size != expected:
        raise OperatorError(f"{path} is {size:,} bytes, but model.json's architecture holds {numbers:,} float32 "
                            f"numbers (with its header, {expected:,} bytes); the file is damaged or was replaced")
    data = read_bounded(path, size)
    if hashlib.sha256(data).hexdigest() != digest:
        raise OperatorError(f"{path} cannot be loaded: its sha256 does not match model.json (the file is damaged or "
                            "was replaced); retrain or restore the model")
    try:
        state = load(data)
    except (SafetensorError, ValueError, RuntimeError) as error:
        raise OperatorError(f"{path} cannot be loaded ({type(error).__name__}: {error})") from None
    for name, tensor in state.items():
        if tensor.dtype != torch.float32:
            raise OperatorError(f"{path}: weight {name} is {tensor.dtype}, not float32; the model is damaged")
        if not bool(torch.isfinite(tensor).all()):
            raise OperatorError(f"{path}: weight {name} is not finite (NaN or inf); the model is damaged or "
                                "diverged in training; retrain it")
    for name in ("input_std", "output_std"):
        if name in state and not bool((state[name] > 0).all()):
            raise OperatorError(f"{path}: normalisation {name} must be positive; the model is damaged")
    return state


@dataclass
class LoadedOperator:
    """A loaded model of any kind: ``model`` (a :class:`tisim.neural.base.TriangleModel`), ``info``
    (the parsed model.json) and the device it runs on."""

    model: TriangleModel
    info: dict
    device: torch.device

    @property
    def nx(self) -> int:
        return self.model.nx

    @property
    def kind(self) -> str:
        return self.info["kind"]

    @property
    def pde(self) -> str:
        """The plant class the model was trained for (its kernels' shape: (N, N) or (N,))."""
        return self.model.architecture.pde

    @property
    def lambda_hat_range(self) -> dict | None:
        """``{"min": [...], "max": [...]}`` per grid point: the lambda_hat the model was trained on."""
        return self.info.get("lambda_hat_range")

    def flagged_range(self) -> tuple[np.ndarray, np.ndarray] | None:
        """(low, high), each (N,): outside it the loop flags a plant (``out_of_range``).  The training
        range widened by :data:`RANGE_TOLERANCE` of the model's input std at each sensor: the unseen
        g = 9 plant's estimate rises 2e-4 above the seed-varied data's maximum at x = 0.97 in its first
        steps (the training plants' only fall there), which flagged the main job's own neural loop at
        t = 1e-5 for a change the model's input does not see (1e-5 of its std)."""
        bounds = self.lambda_hat_range
        if not bounds:
            return None
        std = self.model.input_std.detach().to("cpu", torch.float64).numpy()
        margin = RANGE_TOLERANCE * np.broadcast_to(std, (self.nx,))
        return np.asarray(bounds["min"], dtype=np.float64) - margin, np.asarray(bounds["max"], dtype=np.float64) + margin

    def kernel_function(self) -> NeuralKernels:
        """The closed loop's plug-in: numpy lambda_hat (B, N) -> numpy kernels (B, N, N), or (B, N) for a
        transport model, on the model's device."""
        return NeuralKernels(self.model, self.device)


class NeuralKernels:
    """``lambda_hat (B, N) -> kernels (B, N, N)`` (float64 numpy, zero above the diagonal) through a model;
    ``(B, N)`` for a transport model (a kernel of one variable: :attr:`shape`).

    :meth:`into` writes the triangle into a caller's array instead (the closed loop's own
    kernel buffer): no (B, N, N) temporaries, which at B = 500 cost 3x the forward pass.  The
    batch runs in chunks that keep one forward pass under 256 MiB (an FNO's grid-sized channels),
    on one torch thread on the CPU: beside the Taichi loop's threads, two torch threads made the
    g = 9 neural loop 15x slower (3.3 s against 47-58 s for 5000 steps, 2 cores).
    """

    def __init__(self, model: TriangleModel, device: torch.device) -> None:
        self.model, self.device = model, device
        self.dtype = next(model.parameters()).dtype
        n = model.nx
        self.shape = (n, n) if model.layout == "triangle" else (n,)  #: one plant's kernel
        # row-major positions of the triangle (of every point on a line)
        self._flat_index = (model.tri_rows * n + model.tri_cols).cpu() if model.layout == "triangle" else \
            torch.arange(n)
        rows = model.rows_per_pass(n)
        self.chunk = max(ROW_BLOCK, rows - rows % ROW_BLOCK)

    def __call__(self, lambda_hat: np.ndarray) -> np.ndarray:
        lambda_hat = np.asarray(lambda_hat)
        out = np.zeros((lambda_hat.shape[0], *self.shape))
        return self.into(lambda_hat, out)

    def into(self, lambda_hat: np.ndarray, out: np.ndarray) -> np.ndarray:
        """Write the kernels of ``lambda_hat`` (B, N) on and below the diagonal of ``out``
        ((B, N, N), float64 or float32, C-contiguous, writable); entries above the diagonal are
        left as they are.  A transport model writes the whole of ``out`` (B, N)."""
        n, lambda_hat = self.model.nx, np.asarray(lambda_hat)
        if lambda_hat.ndim != 2 or lambda_hat.shape[1] != n:
            raise ValueError(f"lambda_hat must have shape (B, {n}), got {lambda_hat.shape}")
        if (out.dtype not in (np.float64, np.float32) or not out.flags.c_contiguous or not out.flags.writeable
                or out.shape != (len(lambda_hat), *self.shape)):
            raise ValueError(f"out must be a writable C-contiguous float64/float32 array of shape "
                             f"{(len(lambda_hat), *self.shape)}, got {out.dtype} {out.shape}")
        target = torch.from_numpy(out).view(len(lambda_hat), math.prod(self.shape))  # shares out's memory
        with torch.inference_mode(), pinned_threads(1 if self.device.type == "cpu" else torch.get_num_threads()):
            for start in range(0, len(lambda_hat), self.chunk):
                rows = lambda_hat[start:start + self.chunk]
                kept = len(rows)
                short = -kept % ROW_BLOCK  # pad to whole blocks: a plant's kernel is the same in any batch
                if short:
                    rows = np.concatenate([rows, np.repeat(rows[-1:], short, axis=0)])
                batch = torch.as_tensor(rows, dtype=self.dtype, device=self.device)
                packed = self.model.forward_packed(batch, rows=kept if short else None).to(target.dtype).cpu()
                target[start:start + self.chunk].index_copy_(1, self._flat_index, packed)
        return out


def load_operator(directory: str | Path, *, nx: int | None = None, device: torch.device | None = None,
                  pde: str | None = None) -> LoadedOperator:
    """Load a model directory of any kind; ``nx`` given and different from the model's grid is refused,
    and so is ``pde`` given and different from the plant class the model was trained for (model.json's
    ``pde``; a directory without one is a reaction-diffusion model).

    Everything is checked before the model is built (see the module docstring): an
    :class:`OperatorError` names the file and the key.
    """
    directory = Path(directory)
    info = read_info(directory)
    kind, model_nx, architecture = check_info(info, f"{directory / 'model.json'}", directory)
    trained_for = info.get("pde", "reaction_diffusion")
    if pde is not None and pde != trained_for:
        raise OperatorError(f"{directory} is a model of the {trained_for} plant class, but the loop's plant is"
                            f" {pde} (plant.pde); train one for this class (tisim train on a {pde} store)")
    if nx is not None and nx != model_nx:
        raise OperatorError(f"{directory} is a model for nx = {model_nx}, but the grid has nx = {nx}; "
                            "train one for this grid (tisim train)")
    state = _read_weights(directory, info["weights_sha256"], kind.state_size(model_nx, architecture))
    model = kind.model(model_nx, architecture)
    try:
        model.load_state_dict(state)
    except RuntimeError as error:
        first = str(error).strip().splitlines()
        raise OperatorError(f"{directory / 'model.safetensors'} cannot be loaded: its weights do not match "
                            f"model.json's architecture ({' '.join(line.strip() for line in first[:3])})") from None
    device = device or default_device()
    model.to(device).eval()
    return LoadedOperator(model=model, info=info, device=device)

