"""DeepONet gain-kernel operator in torch (Cartesian-product form) and its checkpoints.

    G(lambda_hat)(x_i, y_j) = sum_p branch_p(lambda_hat) trunk_p(x_i, y_j) + bias

Outputs are restricted to the triangle j <= i: the trunk is evaluated at the N (N+1)/2
triangle points only (half the work of the full grid), once, and cached outside training
(:meth:`DeepONet.trunk_basis`); :meth:`DeepONet.forward` scatters the packed output into
kernels (B, N, N), zero above the diagonal.  Inputs and outputs are
normalised with statistics stored in the checkpoint.

A checkpoint is a directory with ``model.safetensors`` (weights) and ``model.json``
(architecture, grid, normalisation, data fingerprint, metrics).  Loading checks the grid.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
from torch import nn

from ..core import backend

__all__ = ["ARCHITECTURES", "Architecture", "DeepONet", "save_operator", "load_operator", "OperatorError",
           "LoadedOperator", "NeuralKernels", "default_device"]

_ACTIVATIONS = {"relu": nn.ReLU, "gelu": nn.GELU, "tanh": nn.Tanh, "silu": nn.SiLU, "sigmoid": nn.Sigmoid}


class OperatorError(ValueError):
    """A checkpoint that cannot be used (wrong grid, damaged, unknown architecture)."""


@dataclass(frozen=True)
class Architecture:
    """Everything needed to rebuild a :class:`DeepONet` (recorded in every checkpoint)."""

    branch: str = "mlp"  # "mlp" or "seed" (the seed's conv branch)
    branch_widths: tuple = (256, 256)
    trunk_widths: tuple = (128, 128)
    basis: int = 128
    activation: str = "gelu"


ARCHITECTURES = {
    # docs/math.md, section 5: conv branch, trunk 2 -> 128 -> 256 -> 256, ReLU, about 18.8M parameters at N = 101
    "seed": Architecture(branch="seed", branch_widths=(1028,), trunk_widths=(128, 256), basis=256, activation="relu"),
    "light": Architecture(branch="mlp", branch_widths=(256, 256), trunk_widths=(128, 128), basis=128,
                          activation="gelu"),
    "tiny": Architecture(branch="mlp", branch_widths=(32,), trunk_widths=(32,), basis=16, activation="tanh"),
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


class DeepONet(nn.Module):
    """lambda_hat (B, N) -> kernel (B, N, N) on the grid x_j = j/(N-1)."""

    def __init__(self, nx: int, architecture: Architecture) -> None:
        super().__init__()
        if architecture.activation not in _ACTIVATIONS:
            raise OperatorError(f"unknown activation {architecture.activation!r}; expected {sorted(_ACTIVATIONS)}")
        self.nx, self.architecture = nx, architecture
        act = _ACTIVATIONS[architecture.activation]
        if architecture.branch == "seed":
            side = ((nx - 5) // 2 + 1 - 5) // 2 + 1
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
        self.register_buffer("input_mean", torch.zeros(()))
        self.register_buffer("input_std", torch.ones(()))
        self.register_buffer("output_mean", torch.zeros(rows.numel()))
        self.register_buffer("output_std", torch.ones(()))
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

    def forward_normalised(self, lambda_hat: torch.Tensor) -> torch.Tensor:
        """The network's own output: the normalised, packed triangle (B, N (N+1)/2).

        The Cartesian-product merge ``sum_p branch_p trunk_p`` is one matrix product.
        """
        coefficients = self.branch((lambda_hat - self.input_mean) / self.input_std)
        return coefficients @ self.trunk_basis() + self.bias

    def forward_packed(self, lambda_hat: torch.Tensor) -> torch.Tensor:
        """Packed triangles (B, N (N+1)/2) in physical units (row by row, as in the dataset store)."""
        return self.forward_normalised(lambda_hat) * self.output_std + self.output_mean

    def forward(self, lambda_hat: torch.Tensor) -> torch.Tensor:
        """Kernels (B, N, N) in physical units, zero above the diagonal."""
        packed = self.forward_packed(lambda_hat)
        out = packed.new_zeros(packed.shape[0], self.nx, self.nx)
        out[:, self.tri_rows, self.tri_cols] = packed
        return out

    def set_normalisation(self, lambda_hat: torch.Tensor, packed_kernels: torch.Tensor) -> None:
        """Input mean/std (scalars), output mean (per triangle point) and std (scalar) from training data."""
        self.input_mean.copy_(lambda_hat.mean())
        self.input_std.copy_(lambda_hat.std().clamp_min(1e-6))
        self.output_mean.copy_(packed_kernels.mean(dim=0))
        self.output_std.copy_((packed_kernels - packed_kernels.mean(dim=0)).std().clamp_min(1e-6))


def save_operator(model: DeepONet, directory: str | Path, *, metadata: dict) -> Path:
    """Write ``model.safetensors`` and ``model.json`` into ``directory``."""
    from safetensors.torch import save_file

    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    state = {k: v.detach().cpu().contiguous() for k, v in model.state_dict().items()}
    save_file(state, str(directory / "model.safetensors"))
    info = {"format": "tisim-deeponet/1", "nx": model.nx, "architecture": asdict(model.architecture),
            "parameters": sum(p.numel() for p in model.parameters()), **metadata}
    (directory / "model.json").write_text(json.dumps(info, indent=2))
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


def load_operator(directory: str | Path, *, nx: int | None = None, device: torch.device | None = None) -> LoadedOperator:
    """Load a checkpoint directory; ``nx`` given and different from the model's grid is refused."""
    from safetensors import SafetensorError
    from safetensors.torch import load_file

    directory = Path(directory)
    try:
        info = json.loads((directory / "model.json").read_text())
        architecture = Architecture(**{k: tuple(v) if isinstance(v, list) else v
                                       for k, v in info["architecture"].items()})
        model_nx = int(info["nx"])
    except FileNotFoundError:
        raise OperatorError(f"{directory}: no model.json; not a tisim model directory") from None
    except (json.JSONDecodeError, KeyError, TypeError) as error:
        raise OperatorError(f"{directory}/model.json is damaged ({type(error).__name__}: {error})") from None
    if nx is not None and nx != model_nx:
        raise OperatorError(f"{directory} is a model for nx = {model_nx}, but the grid has nx = {nx}; "
                            "train one for this grid (tisim train)")
    model = DeepONet(model_nx, architecture)
    try:
        state = load_file(str(directory / "model.safetensors"))
        model.load_state_dict(state)
    except (SafetensorError, FileNotFoundError, RuntimeError, OSError) as error:
        raise OperatorError(f"{directory}/model.safetensors cannot be loaded ({type(error).__name__}: {error})") from None
    device = device or default_device()
    model.to(device).eval()
    return LoadedOperator(model=model, info=info, device=device)
