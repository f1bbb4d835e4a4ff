"""A compact Fourier neural operator (FNO) for the gain kernel: lambda_hat lifted to the (x, y) grid.

    input  (B, 5, N, N): lambda_hat(x_i), lambda_hat(y_j), -1/2 int_0^{x_i} lambda_hat, x_i, y_j
    lift   1x1 conv 5 -> width
    layers width -> width:  act(SpectralConv2d(v) + Conv1x1(v))  (the last without act)
    project 1x1 convs width -> 2 width -> 1, then the triangle j <= i, packed row by row

The spectral convolution keeps ``modes`` x ``modes`` Fourier coefficients (positive and negative
frequencies along x, positive along y); the grid is zero-padded by ``pad_fraction`` of N on the
far sides (the kernel is not periodic).  Nothing depends on N but the padding, so the same
weights run on any grid (:meth:`FNO.forward_grid`, resolution transfer); the output
normalisation (per point of the training grid with ``normalisation = "pointwise"``) is
resampled bilinearly there.  Complex weights are stored as real (..., 2) tensors, so the
checkpoint stays a plain safetensors file (written by :func:`tisim.neural.operator.save_operator`).

The third channel is the diagonal boundary value k(x, x) = -1/2 int_0^x lambda_hat (trapezoid),
a function of lambda_hat like the other two: it gives the network the one non-local
quantity the kernel's boundary condition asks for.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

__all__ = ["FNOArchitecture", "FNO", "resample_line", "resample_square", "resample_packed", "set_normalisation"]

_ACTIVATIONS = {"relu": nn.ReLU, "gelu": nn.GELU, "tanh": nn.Tanh, "silu": nn.SiLU}


@dataclass(frozen=True)
class FNOArchitecture:
    """Everything needed to rebuild an :class:`FNO` (recorded in model.json, ``kind = "fno"``)."""

    width: int = 12
    modes: int = 10
    layers: int = 3
    activation: str = "gelu"
    pad_fraction: float = 0.1
    normalisation: str = "pointwise"  # of the output; the input is normalised by scalars (grid-free)
    kind: str = "fno"


def resample_line(values: torch.Tensor, n: int) -> torch.Tensor:
    """(B, m) samples on x_j = j/(m-1) -> (B, n) on x_j = j/(n-1), linear interpolation."""
    if values.shape[-1] == n:
        return values
    return nn.functional.interpolate(values[:, None], size=n, mode="linear", align_corners=True)[:, 0]


def resample_square(values: torch.Tensor, n: int) -> torch.Tensor:
    """(B, C, m, m) on the grid x_j = j/(m-1) -> (B, C, n, n), bilinear."""
    if values.shape[-1] == n:
        return values
    return nn.functional.interpolate(values, size=(n, n), mode="bilinear", align_corners=True)


def resample_packed(packed: torch.Tensor, n_from: int, n_to: int) -> torch.Tensor:
    """A packed triangle field (T,) of grid n_from -> the packed triangle of grid n_to, bilinearly
    (the square filled by reflection across the diagonal first, so the diagonal sees no zeros)."""
    if n_from == n_to:
        return packed
    rows, cols = torch.tril_indices(n_from, n_from, device=packed.device)
    square = packed.new_zeros(n_from, n_from)
    square[rows, cols] = packed
    square[cols, rows] = packed
    fine = resample_square(square[None, None], n_to)[0, 0]
    rows, cols = torch.tril_indices(n_to, n_to, device=packed.device)
    return fine[rows, cols]


def _dft(n: int, frequencies: torch.Tensor, device) -> torch.Tensor:
    """(n, K) complex: exp(-2 pi i j k / n) / sqrt(n) for the frequencies k."""
    j = torch.arange(n, device=device, dtype=torch.float64)[:, None]
    return (torch.exp(-2j * torch.pi * j * frequencies.to(device, torch.float64)[None, :] / n) / n**0.5).to(torch.complex64)


class SpectralConv2d(nn.Module):
    """Fourier layer: the lowest ``modes`` x ``modes`` Fourier coefficients (both signs along the
    first axis, the non-negative ones along the second, as in an rfft2) multiplied by learned complex
    matrices, then back to the grid.

    The truncated transforms are matrix products with the few Fourier modes kept (a truncated DFT,
    the same numbers as rfft2 / irfft2 restricted to those modes): on a CPU, for 12 modes of a
    111 x 111 grid, several times cheaper than the full FFTs.
    """

    def __init__(self, width: int, modes: int) -> None:
        super().__init__()
        self.modes = modes
        scale = 1.0 / (width * width)
        self.weight = nn.Parameter(scale * torch.rand(width, width, 2 * modes, modes, 2))  # (in, out, kx, ky, re/im)
        self._bases: dict = {}

    def _basis(self, n1: int, n2: int, device) -> tuple[torch.Tensor, torch.Tensor]:
        key = (n1, n2, str(device))
        if key not in self._bases:
            m1, m2 = min(self.modes, n1 // 2), min(self.modes, (n2 - 1) // 2)
            kx = torch.cat([torch.arange(m1), torch.arange(n1 - m1, n1)])
            ey = _dft(n2, torch.arange(m2), device)
            weights = torch.full((m2,), 2.0)  # the conjugate half of the spectrum ...
            weights[0] = 1.0  # ... which the zero frequency does not have
            inverse = (ey.conj() * weights.to(device)).T
            self._bases[key] = (_dft(n1, kx, device), ey.real.contiguous(), ey.imag.contiguous(),
                                inverse.real.contiguous(), inverse.imag.contiguous())
        return self._bases[key]

    def forward(self, v: torch.Tensor) -> torch.Tensor:
        n1, n2 = v.shape[-2:]
        ex, ey_re, ey_im, inverse_re, inverse_im = self._basis(n1, n2, v.device)
        m1, m2 = ex.shape[1] // 2, ey_re.shape[1]
        # every product multiplies by a fixed matrix on the right (one 2-D matrix product each)
        along_y = torch.complex(v @ ey_re, v @ ey_im)  # (b, in, n1, m2)
        coefficients = (along_y.transpose(-1, -2) @ ex).transpose(-1, -2)  # (b, in, 2 m1, m2)
        weight = torch.view_as_complex(self.weight)
        weight = torch.cat([weight[:, :, :m1, :m2], weight[:, :, self.modes * 2 - m1:, :m2]], dim=2) \
            if m1 < self.modes or m2 < self.modes else weight
        mixed = torch.einsum("bikl,iokl->bokl", coefficients, weight)
        back_x = (mixed.transpose(-1, -2) @ ex.conj().T).transpose(-1, -2)  # (b, out, n1, m2)
        return back_x.real @ inverse_re - back_x.imag @ inverse_im


class Pointwise(nn.Module):
    """A 1x1 convolution as one batched matrix product (on a CPU several times faster than
    Conv2d's mkldnn path for these channel counts)."""

    def __init__(self, channels_in: int, channels_out: int) -> None:
        super().__init__()
        bound = 1.0 / channels_in**0.5
        self.weight = nn.Parameter(torch.empty(channels_in, channels_out).uniform_(-bound, bound))
        self.bias = nn.Parameter(torch.empty(channels_out).uniform_(-bound, bound))

    def forward(self, v: torch.Tensor) -> torch.Tensor:
        return torch.addmm(self.bias, v.movedim(1, -1).reshape(-1, v.shape[1]), self.weight).reshape(
            v.shape[0], v.shape[2], v.shape[3], -1).movedim(-1, 1)


class TriangleModel(nn.Module):
    """A model whose own output is the normalised packed triangle (``forward_normalised``); this base
    gives both kinds (DeepONet, FNO) the physical-unit outputs from the buffers ``output_mean``,
    ``output_std``, ``tri_rows``, ``tri_cols`` and ``nx``."""

    def forward_packed(self, lambda_hat: torch.Tensor) -> torch.Tensor:
        """Packed triangles (B, N (N+1)/2) in physical units (row by row, as in the dataset store)."""
        return self.forward_normalised(lambda_hat) * self.output_std + self.output_mean

    def forward(self, lambda_hat: torch.Tensor) -> torch.Tensor:
        """Kernels (B, N, N) in physical units, zero above the diagonal."""
        packed = self.forward_packed(lambda_hat)
        out = packed.new_zeros(packed.shape[0], self.nx, self.nx)
        out[:, self.tri_rows, self.tri_cols] = packed
        return out


class FNO(TriangleModel):
    """lambda_hat (B, N) -> kernel (B, N, N) on x_j = j/(N-1); the interface of
    :class:`tisim.neural.operator.DeepONet` (forward_normalised / forward_packed / forward,
    set_normalisation, tri_rows / tri_cols, nx, architecture)."""

    def __init__(self, nx: int, architecture: FNOArchitecture) -> None:
        super().__init__()
        if architecture.activation not in _ACTIVATIONS:
            raise ValueError(f"unknown activation {architecture.activation!r}; expected {sorted(_ACTIVATIONS)}")
        if architecture.normalisation not in ("scalar", "pointwise"):
            raise ValueError(f"unknown normalisation {architecture.normalisation!r}")
        if min(architecture.width, architecture.modes, architecture.layers) < 1:
            raise ValueError("width, modes and layers must be >= 1")
        self.nx, self.architecture = nx, architecture
        width = architecture.width
        self.lift = Pointwise(5, width)
        self.spectral = nn.ModuleList(SpectralConv2d(width, architecture.modes) for _ in range(architecture.layers))
        self.pointwise = nn.ModuleList(Pointwise(width, width) for _ in range(architecture.layers))
        self.activation = _ACTIVATIONS[architecture.activation]()
        self.project = nn.Sequential(Pointwise(width, 2 * width), _ACTIVATIONS[architecture.activation](),
                                     Pointwise(2 * width, 1))
        rows, cols = torch.tril_indices(nx, nx)
        self.register_buffer("tri_rows", rows, persistent=False)
        self.register_buffer("tri_cols", cols, persistent=False)
        pointwise = architecture.normalisation == "pointwise"
        self.register_buffer("input_mean", torch.zeros(()))
        self.register_buffer("input_std", torch.ones(()))
        self.register_buffer("output_mean", torch.zeros(rows.numel()))
        self.register_buffer("output_std", torch.ones(rows.numel() if pointwise else ()))

    def _channels(self, lambda_hat: torch.Tensor) -> torch.Tensor:
        b, n = lambda_hat.shape
        a = (lambda_hat - self.input_mean) / self.input_std
        dx = 1.0 / (n - 1)
        integral = torch.cat([a.new_zeros(b, 1), torch.cumsum(0.5 * dx * (lambda_hat[:, 1:] + lambda_hat[:, :-1]), 1)], 1)
        diagonal = -0.5 * integral / self.input_std
        x = torch.linspace(0.0, 1.0, n, device=a.device, dtype=a.dtype)
        return torch.stack([a[:, :, None].expand(b, n, n), a[:, None, :].expand(b, n, n),
                            diagonal[:, :, None].expand(b, n, n), x[None, :, None].expand(b, n, n),
                            x[None, None, :].expand(b, n, n)], dim=1)

    def _square(self, lambda_hat: torch.Tensor) -> torch.Tensor:
        """The network's normalised output on the full (B, n, n) grid of lambda_hat's n points."""
        n = lambda_hat.shape[-1]
        pad = max(1, round(self.architecture.pad_fraction * n))
        v = nn.functional.pad(self.lift(self._channels(lambda_hat)), (0, pad, 0, pad))
        last = len(self.spectral) - 1
        for i, (spectral, pointwise) in enumerate(zip(self.spectral, self.pointwise, strict=True)):
            v = spectral(v) + pointwise(v)
            if i < last:
                v = self.activation(v)
        return self.project(v[..., :n, :n])[:, 0]

    def forward_normalised(self, lambda_hat: torch.Tensor) -> torch.Tensor:
        """Normalised packed triangles (B, N (N+1)/2)."""
        return self._square(lambda_hat)[:, self.tri_rows, self.tri_cols]

    def forward_grid(self, lambda_hat: torch.Tensor) -> torch.Tensor:
        """Kernels (B, n, n) on the grid of ``lambda_hat``'s own n points (any n: resolution transfer)."""
        n = lambda_hat.shape[-1]
        rows, cols = torch.tril_indices(n, n, device=lambda_hat.device)
        mean = resample_packed(self.output_mean, self.nx, n)
        std = resample_packed(self.output_std.expand_as(self.output_mean), self.nx, n)
        packed = self._square(lambda_hat)[:, rows, cols] * std + mean
        out = packed.new_zeros(packed.shape[0], n, n)
        out[:, rows, cols] = packed
        return out

    def set_normalisation(self, lambda_hat: torch.Tensor, packed_kernels: torch.Tensor) -> None:
        """Input mean/std (scalars: the lifted input is grid-free), output mean per point, output std
        per point or scalar."""
        set_normalisation(self, lambda_hat, packed_kernels, pointwise_input=False,
                          pointwise_output=self.architecture.normalisation == "pointwise")


def set_normalisation(model: nn.Module, lambda_hat: torch.Tensor, packed_kernels: torch.Tensor, *,
                      pointwise_input: bool, pointwise_output: bool) -> None:
    """A DeepONet's or FNO's normalisation buffers from its training pairs: input mean/std per sensor
    or scalar, output mean per triangle point, output std per point or scalar.  A point that never
    varies (k(x, 0) = 0) gets std 1e-6 of the largest, so its normalised target stays 0."""
    mean = packed_kernels.mean(dim=0)
    if pointwise_input:
        model.input_mean.copy_(lambda_hat.mean(dim=0))
        model.input_std.copy_(lambda_hat.std(dim=0).clamp_min(1e-6 * float(lambda_hat.std()) + 1e-12))
    else:
        model.input_mean.copy_(lambda_hat.mean())
        model.input_std.copy_(lambda_hat.std().clamp_min(1e-6))
    if pointwise_output:
        std = packed_kernels.std(dim=0)
        model.output_std.copy_(std.clamp_min(1e-6 * float(std.max()) + 1e-12))
    else:
        model.output_std.copy_((packed_kernels - mean).std().clamp_min(1e-6))
    model.output_mean.copy_(mean)
