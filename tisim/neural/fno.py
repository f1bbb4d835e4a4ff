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

A transport model (``pde = "transport"``, a kernel of one variable) is the same network one
dimension down: input (B, 3, N) (beta_hat(x_i), int_0^{x_i} beta_hat, x_i; the integral is the
first non-local term of k = -beta + int_0^x beta(x - y) k(y) dy), 1-D spectral layers keeping
``modes`` coefficients, padding at x = 1, and the N outputs themselves.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from .base import (
    ACTIVATIONS,
    DEFAULT_PDE,
    KERNEL_LAYOUTS,
    NORMALISATIONS,
    FieldChecker,
    OperatorError,
    TriangleModel,
    kernel_size,
    set_normalisation,
)

__all__ = ["FNOArchitecture", "FNO", "SpectralConv", "SpectralConv2d", "parameter_count", "state_size",
           "check_architecture"]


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
    pde: str = DEFAULT_PDE  # the plant class: a 2-D network on the triangle, or 1-D for "transport"


def _dims(architecture: FNOArchitecture) -> int:
    """The network's spatial dimensions: 2 on the (x, y) grid, 1 for a kernel of one variable."""
    return 2 if KERNEL_LAYOUTS.get(architecture.pde) == "triangle" else 1


#: input channels by dimension: (lambda_hat(x), lambda_hat(y), k(x, x), x, y), or (beta_hat, its integral, x)
_CHANNELS = {2: 5, 1: 3}


def _dft(n: int, frequencies: torch.Tensor, device) -> torch.Tensor:
    """(n, K) complex: exp(-2 pi i j k / n) / sqrt(n) for the frequencies k."""
    j = torch.arange(n, device=device, dtype=torch.float64)[:, None]
    return (torch.exp(-2j * torch.pi * j * frequencies.to(device, torch.float64)[None, :] / n) / n**0.5).to(torch.complex64)


class SpectralConv(nn.Module):
    """Fourier layer: the lowest ``modes`` x ``modes`` Fourier coefficients (both signs along the
    first axis, the non-negative ones along the second, as in an rfft2) multiplied by learned complex
    matrices, then back to the grid; with ``dims = 1``, the lowest ``modes`` coefficients of an rfft
    of the one axis (the second axis's transform alone).

    The truncated transforms are matrix products with the few Fourier modes kept (a truncated DFT,
    the same numbers as rfft2 / irfft2 restricted to those modes): on a CPU, for 12 modes of a
    111 x 111 grid, several times cheaper than the full FFTs.
    """

    def __init__(self, width: int, modes: int, dims: int = 2) -> None:
        super().__init__()
        self.modes, self.dims = modes, dims
        scale = 1.0 / (width * width)
        frequencies = (2 * modes, modes) if dims == 2 else (modes,)
        self.weight = nn.Parameter(scale * torch.rand(width, width, *frequencies, 2))  # (in, out, [kx,] ky, re/im)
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

    def _forward_1d(self, v: torch.Tensor) -> torch.Tensor:
        _, ey_re, ey_im, inverse_re, inverse_im = self._basis(1, v.shape[-1], v.device)
        m = ey_re.shape[1]
        coefficients = torch.complex(v @ ey_re, v @ ey_im)  # (b, in, m)
        weight = torch.view_as_complex(self.weight)[:, :, :m]
        mixed = torch.einsum("bik,iok->bok", coefficients, weight)
        return mixed.real @ inverse_re - mixed.imag @ inverse_im

    def forward(self, v: torch.Tensor) -> torch.Tensor:
        if self.dims == 1:
            return self._forward_1d(v)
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


#: the name of the 2-D layer before the 1-D one existed
SpectralConv2d = SpectralConv


class Pointwise(nn.Module):
    """A 1x1 convolution as one batched matrix product (on a CPU several times faster than
    Conv2d's mkldnn path for these channel counts), on a grid of any dimension."""

    def __init__(self, channels_in: int, channels_out: int) -> None:
        super().__init__()
        bound = 1.0 / channels_in**0.5
        self.weight = nn.Parameter(torch.empty(channels_in, channels_out).uniform_(-bound, bound))
        self.bias = nn.Parameter(torch.empty(channels_out).uniform_(-bound, bound))

    def forward(self, v: torch.Tensor) -> torch.Tensor:
        return torch.addmm(self.bias, v.movedim(1, -1).reshape(-1, v.shape[1]), self.weight).reshape(
            v.shape[0], *v.shape[2:], -1).movedim(-1, 1)


class FNO(TriangleModel):
    """lambda_hat (B, N) -> kernel (B, N, N) on x_j = j/(N-1) (or (B, N), one dimension down, for a
    transport model); the interface of :class:`tisim.neural.deeponet.DeepONet`
    (:class:`tisim.neural.base.TriangleModel`)."""

    def __init__(self, nx: int, architecture: FNOArchitecture) -> None:
        super().__init__()
        if architecture.activation not in ACTIVATIONS:
            raise OperatorError(f"unknown activation {architecture.activation!r}; expected {sorted(ACTIVATIONS)}")
        if architecture.normalisation not in NORMALISATIONS:
            raise OperatorError(f"unknown normalisation {architecture.normalisation!r}")
        if min(architecture.width, architecture.modes, architecture.layers) < 1:
            raise OperatorError("width, modes and layers must be >= 1")
        self.architecture = architecture
        size = self._set_layout(nx, architecture.pde)
        width, self.dims = architecture.width, _dims(architecture)
        self.lift = Pointwise(_CHANNELS[self.dims], width)
        self.spectral = nn.ModuleList(SpectralConv(width, architecture.modes, self.dims)
                                      for _ in range(architecture.layers))
        self.pointwise = nn.ModuleList(Pointwise(width, width) for _ in range(architecture.layers))
        self.activation = ACTIVATIONS[architecture.activation]()
        self.project = nn.Sequential(Pointwise(width, 2 * width), ACTIVATIONS[architecture.activation](),
                                     Pointwise(2 * width, 1))
        pointwise = architecture.normalisation == "pointwise"
        self.register_buffer("input_mean", torch.zeros(()))
        self.register_buffer("input_std", torch.ones(()))
        self.register_buffer("output_mean", torch.zeros(size))
        self.register_buffer("output_std", torch.ones(size if pointwise else ()))

    def _channels(self, lambda_hat: torch.Tensor) -> torch.Tensor:
        b, n = lambda_hat.shape
        a = (lambda_hat - self.input_mean) / self.input_std
        dx = 1.0 / (n - 1)
        integral = torch.cat([a.new_zeros(b, 1), torch.cumsum(0.5 * dx * (lambda_hat[:, 1:] + lambda_hat[:, :-1]), 1)], 1)
        x = torch.linspace(0.0, 1.0, n, device=a.device, dtype=a.dtype)
        if self.dims == 1:
            return torch.stack([a, integral / self.input_std, x[None].expand(b, n)], dim=1)
        diagonal = -0.5 * integral / self.input_std
        return torch.stack([a[:, :, None].expand(b, n, n), a[:, None, :].expand(b, n, n),
                            diagonal[:, :, None].expand(b, n, n), x[None, :, None].expand(b, n, n),
                            x[None, None, :].expand(b, n, n)], dim=1)

    def _square(self, lambda_hat: torch.Tensor) -> torch.Tensor:
        """The network's normalised output on the full (B, n, n) grid of lambda_hat's n points (or
        (B, n) in one dimension)."""
        n = lambda_hat.shape[-1]
        pad = max(1, round(self.architecture.pad_fraction * n))
        v = nn.functional.pad(self.lift(self._channels(lambda_hat)), (0, pad) * self.dims)
        last = len(self.spectral) - 1
        for i, (spectral, pointwise) in enumerate(zip(self.spectral, self.pointwise, strict=True)):
            v = spectral(v) + pointwise(v)
            if i < last:
                v = self.activation(v)
        return self.project(v[..., :n, :n] if self.dims == 2 else v[..., :n])[:, 0]

    def forward_normalised(self, lambda_hat: torch.Tensor, *, rows: int | None = None) -> torch.Tensor:
        """Normalised packed triangles (B, N (N+1)/2), or lines (B, N); ``rows``: of the first rows only
        (:meth:`TriangleModel.forward_packed`)."""
        square = self._square(lambda_hat)
        if rows is not None:
            square = square[:rows]
        if self.dims == 1:
            return square
        return square[:, self.tri_rows, self.tri_cols]

    def normalised_on_grid(self, lambda_hat: torch.Tensor) -> torch.Tensor:
        """Normalised packed kernels on the grid of lambda_hat's own n points (the network is grid-free)."""
        if self.dims == 1:
            return self._square(lambda_hat)
        n = lambda_hat.shape[-1]
        rows, cols = torch.tril_indices(n, n, device=lambda_hat.device)
        return self._square(lambda_hat)[:, rows, cols]

    def set_normalisation(self, lambda_hat: torch.Tensor, packed_kernels: torch.Tensor) -> None:
        """Input mean/std (scalars: the lifted input is grid-free), output mean per point, output std
        per point or scalar."""
        set_normalisation(self, lambda_hat, packed_kernels, pointwise_input=False,
                          pointwise_output=self.architecture.normalisation == "pointwise")

    def inference_bytes_per_sample(self, n: int) -> int:
        side = n + max(1, round(self.architecture.pad_fraction * n))
        return 4 * side**self.dims * (_CHANNELS[self.dims] + 10 * self.architecture.width)


def parameter_count(nx: int, architecture: FNOArchitecture) -> int:
    """The number of parameters of ``FNO(nx, architecture)`` (any nx), without building it."""
    w, m, layers, dims = architecture.width, architecture.modes, architecture.layers, _dims(architecture)
    spectral = w * w * 2 * m * m * 2 if dims == 2 else w * w * m * 2
    return (_CHANNELS[dims] * w + w) + layers * (spectral + w * w + w) + (2 * w * w + 2 * w) + (2 * w + 1)


def state_size(nx: int, architecture: FNOArchitecture) -> int:
    """Numbers in the saved state (parameters and normalisation buffers), without building the model."""
    outputs = kernel_size(KERNEL_LAYOUTS[architecture.pde], nx)
    return parameter_count(nx, architecture) + 2 + outputs + (outputs if architecture.normalisation == "pointwise"
                                                              else 1)


def load_bytes(nx: int, architecture: FNOArchitecture) -> int:
    """Memory to load the model: the state twice (file and model), the triangle indices and one layer's
    Fourier bases."""
    return (8 * state_size(nx, architecture) + 16 * kernel_size(KERNEL_LAYOUTS[architecture.pde], nx)
            + 64 * nx * architecture.modes)


def check_architecture(fields, nx: int, where: str) -> FNOArchitecture:
    """The architecture of a model.json ``architecture`` object (``kind = "fno"``), every field checked."""
    check = FieldChecker(fields, set(FNOArchitecture.__dataclass_fields__), where, "fno")
    return FNOArchitecture(width=check.positive_int("width"), modes=check.positive_int("modes"),
                           layers=check.positive_int("layers"), activation=check.choice("activation", ACTIVATIONS),
                           pad_fraction=check.fraction("pad_fraction"),
                           normalisation=check.choice("normalisation", NORMALISATIONS), pde=check.pde())


def describe(architecture: FNOArchitecture) -> str:
    return f"width {architecture.width}, modes {architecture.modes}, layers {architecture.layers}"
