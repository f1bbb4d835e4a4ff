"""DeepONet gain-kernel operator in torch (Cartesian-product form) and its checkpoints.

    G(lambda_hat)(x_i, y_j) = sum_p branch_p(lambda_hat) trunk_p(x_i, y_j) + bias

Outputs are restricted to the triangle j <= i: the trunk is evaluated at the N (N+1)/2
triangle points only (half the work of the full grid), once, and cached outside training
(:meth:`DeepONet.trunk_basis`); :meth:`DeepONet.forward` scatters the packed output into
kernels (B, N, N), zero above the diagonal.  Inputs and outputs are
normalised with statistics stored in the checkpoint.

A checkpoint is a directory with ``model.safetensors`` (weights) and ``model.json``
(schema ``format``, architecture, grid, the sha256 of the weights file, data fingerprint,
metrics), both replaced atomically.  Loading checks, before anything is built: the format,
every field of ``model.json`` (types, positive integer widths, known activation, integer
``nx >= 3``), the memory the architecture would take, the weights' digest; then that every
weight is finite, and the grid.
"""

from __future__ import annotations

import hashlib
import json
import math
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
from torch import nn

from ..core import backend
from ..core.files import atomic_write_bytes, atomic_write_json
from ..core.resources import available_memory_bytes, format_bytes
from ..errors import TisimError, environment_fault
from .fno import FNOArchitecture, TriangleModel, set_normalisation

__all__ = ["ARCHITECTURES", "Architecture", "DeepONet", "save_operator", "load_operator", "OperatorError",
           "LoadedOperator", "NeuralKernels", "default_device", "FORMAT", "parameter_count"]

FORMAT = "tisim-deeponet/2"
_OLD_FORMATS = ("tisim-deeponet/1",)
_ACTIVATIONS = {"relu": nn.ReLU, "gelu": nn.GELU, "tanh": nn.Tanh, "silu": nn.SiLU, "sigmoid": nn.Sigmoid}
_BRANCHES = ("mlp", "seed")
#: a model may take at most this share of the memory available now
_MEMORY_SHARE = 0.5


class OperatorError(TisimError):
    """A checkpoint that cannot be used (wrong grid, damaged, unknown architecture)."""


@dataclass(frozen=True)
class Architecture:
    """Everything needed to rebuild a :class:`DeepONet` (recorded in every checkpoint)."""

    branch: str = "mlp"  # "mlp" or "seed" (the seed's conv branch)
    branch_widths: tuple = (256, 256)
    trunk_widths: tuple = (128, 128)
    basis: int = 128
    activation: str = "gelu"
    normalisation: str = "scalar"  # or "pointwise": a mean and std per sensor and per triangle point
    kind: str = "deeponet"


ARCHITECTURES = {
    # docs/math.md, section 5: conv branch, trunk 2 -> 128 -> 256 -> 256, ReLU, about 18.8M parameters at N = 101
    "seed": Architecture(branch="seed", branch_widths=(1028,), trunk_widths=(128, 256), basis=256, activation="relu"),
    "light": Architecture(branch="mlp", branch_widths=(256, 256), trunk_widths=(128, 128), basis=128,
                          activation="gelu"),
    "tiny": Architecture(branch="mlp", branch_widths=(32,), trunk_widths=(32,), basis=16, activation="tanh"),
    # light's size, per-point normalisation, a smooth activation (issue 12: 1% on the seed recipe)
    "accurate": Architecture(branch="mlp", branch_widths=(256, 256), trunk_widths=(128, 128), basis=128,
                             activation="gelu", normalisation="pointwise"),
    "fno": FNOArchitecture(),
    "fno-tiny": FNOArchitecture(width=8, modes=4, layers=1),
}

def default_device() -> torch.device:
    """The torch device (the one place it is chosen): the CPU when Taichi was started on the CPU
    (``tisim.init(arch="cpu")``, ``--arch cpu``), else CUDA where present."""
    runtime = backend.runtime()
    if runtime is not None and runtime.arch == "cpu":
        return torch.device("cpu")
    return torch.device("cuda" if torch.cuda.is_available() else "cpu")


def _mlp(widths: list[int], activation: str) -> nn.Sequential:
    layers: list[nn.Module] = []
    for i, (a, b) in enumerate(zip(widths[:-1], widths[1:], strict=True)):
        layers.append(nn.Linear(a, b))
        if i < len(widths) - 2:
            layers.append(_ACTIVATIONS[activation]())
    return nn.Sequential(*layers)


class DeepONet(TriangleModel):
    """lambda_hat (B, N) -> kernel (B, N, N) on the grid x_j = j/(N-1)."""

    def __init__(self, nx: int, architecture: Architecture) -> None:
        super().__init__()
        if architecture.activation not in _ACTIVATIONS:
            raise OperatorError(f"unknown activation {architecture.activation!r}; expected {sorted(_ACTIVATIONS)}")
        if architecture.normalisation not in ("scalar", "pointwise"):
            raise OperatorError(f"unknown normalisation {architecture.normalisation!r}; expected 'scalar' or 'pointwise'")
        self.nx, self.architecture = nx, architecture
        act = _ACTIVATIONS[architecture.activation]
        if architecture.branch == "seed":
            side = _seed_side(nx)
            self.branch = nn.Sequential(
                nn.Linear(nx, nx * nx), nn.Unflatten(1, (1, nx, nx)),
                nn.Conv2d(1, 16, 5, stride=2), act(), nn.Conv2d(16, 32, 5, stride=2), act(), nn.Flatten(),
                nn.Linear(32 * side * side, architecture.branch_widths[0]), act(),
                nn.Linear(architecture.branch_widths[0], architecture.basis),
            )
        elif architecture.branch == "mlp":
            self.branch = _mlp([nx, *architecture.branch_widths, architecture.basis], architecture.activation)
        else:
            raise OperatorError(f"unknown branch {architecture.branch!r}")
        self.trunk = _mlp([2, *architecture.trunk_widths, architecture.basis], architecture.activation)
        self.trunk_activation = act()
        self.bias = nn.Parameter(torch.zeros(()))
        rows, cols = torch.tril_indices(nx, nx)
        x = torch.linspace(0.0, 1.0, nx)
        self.register_buffer("tri_rows", rows, persistent=False)
        self.register_buffer("tri_cols", cols, persistent=False)
        self.register_buffer("tri_points", torch.stack([x[rows], x[cols]], dim=-1), persistent=False)
        pointwise = architecture.normalisation == "pointwise"
        self.register_buffer("input_mean", torch.zeros(nx if pointwise else ()))
        self.register_buffer("input_std", torch.ones(nx if pointwise else ()))
        self.register_buffer("output_mean", torch.zeros(rows.numel()))
        self.register_buffer("output_std", torch.ones(rows.numel() if pointwise else ()))
        self._cached_trunk = None

    def trunk_basis(self) -> torch.Tensor:
        """Trunk outputs at the triangle points, transposed: (p, N (N+1)/2); cached outside training."""
        if self.training or self._cached_trunk is None or self._cached_trunk.device != self.tri_points.device:
            basis = self.trunk_activation(self.trunk(self.tri_points)).T
            if self.training:
                return basis
            self._cached_trunk = basis.detach().contiguous()
        return self._cached_trunk

    def train(self, mode: bool = True):
        self._cached_trunk = None
        return super().train(mode)

    def _load_from_state_dict(self, state_dict, prefix, *args, **kwargs):
        """Scalar or per-point normalisation buffers, as the checkpoint has them (data, not architecture)."""
        for name in ("input_mean", "input_std", "output_std"):
            incoming = state_dict.get(prefix + name)
            if incoming is not None and incoming.shape != getattr(self, name).shape:
                setattr(self, name, torch.empty_like(incoming, device=getattr(self, name).device))
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)

    def forward_normalised(self, lambda_hat: torch.Tensor, points: torch.Tensor | None = None) -> torch.Tensor:
        """The network's own output: the normalised, packed triangle (B, N (N+1)/2), or its entries
        ``points`` only (training on random points: the trunk and merge cost that fraction).

        The Cartesian-product merge ``sum_p branch_p trunk_p`` is one matrix product.
        """
        coefficients = self.branch((lambda_hat - self.input_mean) / self.input_std)
        if points is not None:
            return coefficients @ self.trunk_activation(self.trunk(self.tri_points[points])).T + self.bias
        return coefficients @ self.trunk_basis() + self.bias

    def set_normalisation(self, lambda_hat: torch.Tensor, packed_kernels: torch.Tensor) -> None:
        """Input mean/std, output mean (per triangle point) and std from training data: scalars, or
        per sensor / per point with ``normalisation = "pointwise"`` (:func:`tisim.neural.fno.set_normalisation`)."""
        pointwise = self.architecture.normalisation == "pointwise"
        set_normalisation(self, lambda_hat, packed_kernels, pointwise_input=pointwise, pointwise_output=pointwise)


def _json_safe(value):
    """Metadata as JSON: a non-finite float (an empty test split's mean) becomes null."""
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: _json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_json_safe(v) for v in value]
    return value


def save_operator(model: DeepONet, directory: str | Path, *, metadata: dict) -> Path:
    """Write ``model.safetensors`` and ``model.json`` (with the weights' sha256) into ``directory``, each
    atomically; a model with a non-finite weight is refused (nothing is written)."""
    from safetensors.torch import save

    directory = Path(directory)
    state = {k: v.detach().cpu().contiguous() for k, v in model.state_dict().items()}
    for name, tensor in state.items():
        if tensor.is_floating_point() and not bool(torch.isfinite(tensor).all()):
            raise OperatorError(f"{directory}: weight {name} is not finite (NaN or inf); the model was not saved")
    weights = save(state)
    directory.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(directory / "model.safetensors", weights)
    info = {"format": FORMAT, "nx": model.nx, "architecture": asdict(model.architecture),
            "parameters": sum(p.numel() for p in model.parameters()),
            "weights_sha256": hashlib.sha256(weights).hexdigest(), **_json_safe(metadata)}
    atomic_write_json(directory / "model.json", info, indent=2)
    return directory


@dataclass
class LoadedOperator:
    model: DeepONet
    info: dict
    device: torch.device

    def kernel_function(self) -> NeuralKernels:
        """The closed loop's plug-in: numpy lambda_hat (B, N) -> numpy kernels (B, N, N), on the model's device."""
        return NeuralKernels(self.model, self.device)


class NeuralKernels:
    """``lambda_hat (B, N) -> kernels (B, N, N)`` (float64 numpy, zero above the diagonal) through a model.

    :meth:`into` writes the triangle into a caller's array instead (the closed loop's own
    kernel buffer): no (B, N, N) temporaries, which at B = 500 cost 3x the forward pass.
    """

    def __init__(self, model: DeepONet, device: torch.device) -> None:
        self.model, self.device = model, device
        self.dtype = next(model.parameters()).dtype
        n = model.nx
        self._flat_index = (model.tri_rows * n + model.tri_cols).cpu()  # row-major positions of the triangle

    def __call__(self, lambda_hat: np.ndarray) -> np.ndarray:
        lambda_hat = np.asarray(lambda_hat)
        out = np.zeros((lambda_hat.shape[0], self.model.nx, self.model.nx))
        return self.into(lambda_hat, out)

    def into(self, lambda_hat: np.ndarray, out: np.ndarray) -> np.ndarray:
        """Write the kernels of ``lambda_hat`` (B, N) on and below the diagonal of ``out``
        ((B, N, N), float64 or float32, C-contiguous, writable); entries above the diagonal are
        left as they are."""
        n = self.model.nx
        if (out.dtype not in (np.float64, np.float32) or not out.flags.c_contiguous or not out.flags.writeable
                or out.shape != (len(lambda_hat), n, n)):
            raise ValueError(f"out must be a writable C-contiguous float64/float32 array of shape "
                             f"({len(lambda_hat)}, {n}, {n}), got {out.dtype} {out.shape}")
        target = torch.from_numpy(out).view(len(lambda_hat), n * n)  # shares out's memory
        with torch.inference_mode():
            batch = torch.as_tensor(np.asarray(lambda_hat), dtype=self.dtype, device=self.device)
            packed = self.model.forward_packed(batch).to(target.dtype).cpu()
            target.index_copy_(1, self._flat_index, packed)
        return out


def _seed_side(nx: int) -> int:
    """The side of the seed branch's feature map after its two stride-2 5x5 convolutions."""
    return ((nx - 5) // 2 + 1 - 5) // 2 + 1


def parameter_count(nx: int, architecture: Architecture) -> int:
    """The number of parameters of ``DeepONet(nx, architecture)``, without building it."""
    def mlp(widths):
        return sum(a * b + b for a, b in zip(widths[:-1], widths[1:], strict=True))

    basis = architecture.basis
    if architecture.branch == "seed":
        width, side = architecture.branch_widths[0], _seed_side(nx)
        branch = (nx * nx * nx + nx * nx + (16 * 25 + 16) + (32 * 16 * 25 + 32)
                  + 32 * side * side * width + width + width * basis + basis)
    else:
        branch = mlp([nx, *architecture.branch_widths, basis])
    return branch + mlp([2, *architecture.trunk_widths, basis]) + 1


def _positive_int(value, key: str, where: str) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise OperatorError(f"{where}: {key} must be a positive integer, got {value!r}; the file is damaged")
    return value


def _checked_info(info, where: str) -> tuple[int, Architecture]:
    """nx and the architecture of a parsed model.json, every field checked (OperatorError naming the key)."""
    if not isinstance(info, dict):
        raise OperatorError(f"{where} is damaged (not a JSON object)")
    found = info.get("format")
    if found in _OLD_FORMATS:
        raise OperatorError(f"{where}: format {found!r} has no weights digest; retrain the model with this "
                            "tisim (tisim train)")
    if found != FORMAT:
        raise OperatorError(f"{where}: unknown format {found!r}, expected {FORMAT!r}")
    for key in ("nx", "architecture", "weights_sha256"):
        if key not in info:
            raise OperatorError(f"{where}: key {key} missing; the file is damaged")
    nx = info["nx"]
    if isinstance(nx, bool) or not isinstance(nx, int) or nx < 3:
        raise OperatorError(f"{where}: nx must be an integer >= 3, got {nx!r}; the file is damaged")
    digest = info["weights_sha256"]
    if not isinstance(digest, str) or len(digest) != 64:
        raise OperatorError(f"{where}: weights_sha256 must be a sha256 hex digest, got {digest!r}")
    fields = info["architecture"]
    expected = set(Architecture.__dataclass_fields__)
    if not isinstance(fields, dict):
        raise OperatorError(f"{where}: architecture must be an object with the keys {sorted(expected)}, got {fields!r}")
    missing, unknown = sorted(expected - set(fields)), sorted(set(fields) - expected)
    if missing:
        raise OperatorError(f"{where}: key architecture.{missing[0]} missing; the file is damaged")
    if unknown:
        raise OperatorError(f"{where}: unknown key architecture.{unknown[0]}; expected {sorted(expected)}")
    if fields["branch"] not in _BRANCHES:
        raise OperatorError(f"{where}: architecture.branch must be one of {list(_BRANCHES)}, got {fields['branch']!r}")
    if fields["activation"] not in _ACTIVATIONS:
        raise OperatorError(f"{where}: architecture.activation must be one of {sorted(_ACTIVATIONS)}, "
                            f"got {fields['activation']!r}")
    widths = {}
    for key in ("branch_widths", "trunk_widths"):
        if not isinstance(fields[key], list):
            raise OperatorError(f"{where}: architecture.{key} must be a list of positive integers, got {fields[key]!r}")
        widths[key] = tuple(_positive_int(w, f"architecture.{key}", where) for w in fields[key])
    basis = _positive_int(fields["basis"], "architecture.basis", where)
    if fields["branch"] == "seed" and (not widths["branch_widths"] or _seed_side(nx) < 1):
        raise OperatorError(f"{where}: the seed branch needs one branch width and nx >= 13 "
                            f"(got {list(widths['branch_widths'])}, nx = {nx})")
    architecture = Architecture(branch=fields["branch"], basis=basis, activation=fields["activation"], **widths)
    count = parameter_count(nx, architecture)
    need = 8 * count + 48 * (nx * (nx + 1) // 2)  # the weights twice (file and model) and the triangle buffers
    memory = available_memory_bytes()
    if need > _MEMORY_SHARE * memory:
        raise OperatorError(f"{where}: the architecture (nx = {nx}, basis {basis}, branch {list(widths['branch_widths'])}, "
                            f"trunk {list(widths['trunk_widths'])}) has {count:,} parameters and needs about "
                            f"{format_bytes(need)} to load, more than half of the {format_bytes(memory)} available; "
                            "the file is damaged or the model is too large for this machine")
    if "parameters" in info and info["parameters"] != count:
        raise OperatorError(f"{where}: parameters is {info['parameters']!r} but the architecture has {count}; "
                            "the file is damaged")
    return nx, architecture


def _read_info(directory: Path) -> dict:
    if not directory.exists():
        raise OperatorError(f"{directory}: no such model directory")
    if not directory.is_dir():
        raise OperatorError(f"{directory} is a file; a model is a directory with model.json and model.safetensors")
    path = directory / "model.json"
    if not path.is_file():
        raise OperatorError(f"{directory}: no model.json; not a tisim model directory (tisim train writes one)")
    try:
        return json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, ValueError) as error:
        raise environment_fault(error, path) or OperatorError(
            f"{path} is damaged ({type(error).__name__}: {error})") from None


def _read_weights(directory: Path, digest: str) -> dict:
    """The state dict of ``model.safetensors``, its sha256 checked against model.json and every value finite."""
    from safetensors import SafetensorError
    from safetensors.torch import load

    path = directory / "model.safetensors"
    try:
        size = path.stat().st_size
        if size > _MEMORY_SHARE * available_memory_bytes():
            raise OperatorError(f"{path} is {format_bytes(size)}, more than half of the memory available")
        data = path.read_bytes()
    except OSError as error:
        raise OperatorError(f"{path} cannot be loaded ({type(error).__name__}: {error.strerror or error})") from None
    if hashlib.sha256(data).hexdigest() != digest:
        raise OperatorError(f"{path} cannot be loaded: its sha256 does not match model.json (the file is damaged or "
                            "was replaced); retrain or restore the model")
    try:
        state = load(data)
    except (SafetensorError, ValueError, RuntimeError) as error:
        raise OperatorError(f"{path} cannot be loaded ({type(error).__name__}: {error})") from None
    for name, tensor in state.items():
        if tensor.is_floating_point() and not bool(torch.isfinite(tensor).all()):
            raise OperatorError(f"{path}: weight {name} is not finite (NaN or inf); the model is damaged or "
                                "diverged in training; retrain it")
    for name in ("input_std", "output_std"):
        if name in state and not bool((state[name] > 0).all()):
            raise OperatorError(f"{path}: normalisation {name} must be positive; the model is damaged")
    return state


def load_operator(directory: str | Path, *, nx: int | None = None, device: torch.device | None = None) -> LoadedOperator:
    """Load a checkpoint directory; ``nx`` given and different from the model's grid is refused.

    Everything is checked before the model is built (see the module docstring): an
    :class:`OperatorError` names the file and the key.
    """
    directory = Path(directory)
    info = _read_info(directory)
    model_nx, architecture = _checked_info(info, f"{directory / 'model.json'}")
    if nx is not None and nx != model_nx:
        raise OperatorError(f"{directory} is a model for nx = {model_nx}, but the grid has nx = {nx}; "
                            "train one for this grid (tisim train)")
    state = _read_weights(directory, info["weights_sha256"])
    model = DeepONet(model_nx, architecture)
    try:
        model.load_state_dict(state)
    except RuntimeError as error:
        first = str(error).strip().splitlines()
        raise OperatorError(f"{directory / 'model.safetensors'} cannot be loaded: its weights do not match "
                            f"model.json's architecture ({' '.join(line.strip() for line in first[:3])})") from None
    device = device or default_device()
    model.to(device).eval()
    return LoadedOperator(model=model, info=info, device=device)
