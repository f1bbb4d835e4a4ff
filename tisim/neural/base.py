"""What every operator kind shares: the error type, the activations, the physical-unit outputs on the
training grid and on any other grid (:class:`TriangleModel`), the normalisation statistics, the
resampling helpers, and the checks of model.json's architecture fields.

A kind (:mod:`tisim.neural.deeponet`, :mod:`tisim.neural.fno`) implements two methods of its
own: ``forward_normalised(lambda_hat)`` (the network's output on its own grid, the packed
normalised kernel) and ``normalised_on_grid(lambda_hat)`` (the same on the grid of
lambda_hat's own n points); everything in physical units is derived here, once.

The output's layout follows the plant class (the architecture's ``pde``, :data:`tisim.data.chunks.KERNEL_LAYOUTS`):
a reaction-diffusion kernel is a triangle, packed row by row (N (N+1) / 2 values); a transport
kernel a function of one variable (N values), its packed and unpacked forms the same.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from contextlib import contextmanager

import torch
from torch import nn

from ..data.chunks import DEFAULT_PDE, KERNEL_LAYOUTS, kernel_size
from ..errors import TisimError

__all__ = ["OperatorError", "ACTIVATIONS", "NORMALISATIONS", "TriangleModel", "resample_line", "resample_square",
           "resample_packed", "resample_output", "output_points", "set_normalisation", "FieldChecker", "pinned_threads",
           "DEFAULT_PDE", "KERNEL_LAYOUTS", "kernel_size"]

ACTIVATIONS = {"relu": nn.ReLU, "gelu": nn.GELU, "tanh": nn.Tanh, "silu": nn.SiLU, "sigmoid": nn.Sigmoid}
NORMALISATIONS = ("scalar", "pointwise")


@contextmanager
def pinned_threads(count: int) -> Iterator[None]:
    """torch's intra-op thread count set to ``count`` inside, restored after: with the count fixed,
    training does the same floating-point operations in the same order whatever the load."""
    before = torch.get_num_threads()
    torch.set_num_threads(count)
    try:
        yield
    finally:
        torch.set_num_threads(before)


class OperatorError(TisimError):
    """A model that cannot be used (wrong grid, damaged, unknown architecture)."""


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


def resample_output(values: torch.Tensor, layout: str, n_from: int, n_to: int) -> torch.Tensor:
    """One output field (P,) of grid n_from -> grid n_to: a packed triangle bilinearly
    (:func:`resample_packed`), a line linearly."""
    if layout == "triangle":
        return resample_packed(values, n_from, n_to)
    return resample_line(values[None], n_to)[0]


def output_points(layout: str, n: int, device=None, dtype=None) -> torch.Tensor:
    """The coordinates of the output on the grid of n points: the triangle's (x_i, y_j), j <= i, row
    by row, (N (N+1) / 2, 2); or x_i, (N, 1)."""
    x = torch.linspace(0.0, 1.0, n, device=device, dtype=dtype)
    if layout == "line":
        return x[:, None]
    rows, cols = torch.tril_indices(n, n, device=device)
    return torch.stack([x[rows], x[cols]], dim=-1)


#: the memory one batched forward pass may hold (the loop's plug-in, the operators table)
INFERENCE_BYTES = 256 * 2**20


class TriangleModel(nn.Module):
    """A model whose own output is the normalised packed kernel (a triangle, or a line for a transport
    model: :attr:`layout`); this base gives every kind the physical-unit outputs from the buffers
    ``output_mean``, ``output_std`` and ``nx``, on its own grid and on any other."""

    nx: int
    layout: str = "triangle"  #: the output's layout, "triangle" or "line" (set from the architecture's pde)

    def _set_layout(self, nx: int, pde: str) -> int:
        """Record the grid and the output layout of the plant class ``pde``; returns the output's size."""
        if pde not in KERNEL_LAYOUTS:
            raise OperatorError(f"unknown plant class (pde) {pde!r}; expected one of {sorted(KERNEL_LAYOUTS)}")
        self.nx, self.pde, self.layout = nx, pde, KERNEL_LAYOUTS[pde]
        if self.layout == "triangle":
            rows, cols = torch.tril_indices(nx, nx)
            self.register_buffer("tri_rows", rows, persistent=False)
            self.register_buffer("tri_cols", cols, persistent=False)
        return kernel_size(self.layout, nx)

    def forward_packed(self, lambda_hat: torch.Tensor, *, rows: int | None = None) -> torch.Tensor:
        """Packed kernels in physical units: triangles (B, N (N+1)/2), row by row as in the dataset store,
        or lines (B, N).  ``rows``: those of the first ``rows`` inputs only, the others padding a block that
        is evaluated whole for its bits (the loop's plug-in, :data:`tisim.neural.operator.ROW_BLOCK`): the
        network runs on every row, the elementwise rest (bias, normalisation) on the kept ones, with the
        same values as the whole output's first rows."""
        return self.forward_normalised(lambda_hat, rows=rows) * self.output_std + self.output_mean

    def _unpack(self, packed: torch.Tensor, n: int) -> torch.Tensor:
        if self.layout == "line":
            return packed
        rows, cols = (self.tri_rows, self.tri_cols) if n == self.nx else torch.tril_indices(n, n, device=packed.device)
        out = packed.new_zeros(packed.shape[0], n, n)
        out[:, rows, cols] = packed
        return out

    def forward(self, lambda_hat: torch.Tensor) -> torch.Tensor:
        """Kernels in physical units: (B, N, N), zero above the diagonal, or (B, N) for a line."""
        return self._unpack(self.forward_packed(lambda_hat), self.nx)

    def packed_on_grid(self, lambda_hat: torch.Tensor) -> torch.Tensor:
        """Packed kernels in physical units on the grid of ``lambda_hat``'s own n points (resolution
        transfer; on the model's grid exactly :meth:`forward_packed`).  The output normalisation, per
        point of the training grid, is resampled to the new points (:func:`resample_output`)."""
        n = lambda_hat.shape[-1]
        if n == self.nx:
            return self.forward_packed(lambda_hat)
        mean, std = self._normalisation_on(n)
        return self.normalised_on_grid(lambda_hat) * std + mean

    def _normalisation_on(self, n: int) -> tuple[torch.Tensor, torch.Tensor]:
        """The output mean and std resampled to the grid of n points, once per grid (and per version of
        the buffers: a new normalisation, in place or not, resamples again)."""
        mean, std = self.output_mean, self.output_std
        key = (n, id(mean), mean._version, id(std), std._version, mean.device, mean.dtype)
        cache = self.__dict__.setdefault("_normalisation_cache", {})
        entry = cache.get(n)
        if entry is None or entry[0] != key:
            with torch.inference_mode(False), torch.no_grad():  # plain tensors, usable in and out of inference mode
                entry = cache[n] = (key, resample_output(mean, self.layout, self.nx, n),
                                    resample_output(std.expand_as(mean), self.layout, self.nx, n))
        return entry[1], entry[2]

    def forward_grid(self, lambda_hat: torch.Tensor) -> torch.Tensor:
        """Kernels on the grid of ``lambda_hat``'s own n points: (B, n, n), zero above the diagonal, or (B, n)."""
        return self._unpack(self.packed_on_grid(lambda_hat), lambda_hat.shape[-1])

    def inference_bytes_per_sample(self, n: int) -> int:
        """About how many bytes one sample's forward pass holds at once on a grid of n points."""
        raise NotImplementedError

    def rows_per_pass(self, n: int, budget_bytes: int = INFERENCE_BYTES) -> int:
        """How many samples one forward pass on a grid of n points may take within ``budget_bytes``
        (an FNO at N = 401 holds about 100 MB a sample: 256 at once would need 25 GB)."""
        return max(1, budget_bytes // self.inference_bytes_per_sample(n))


#: A sensor's input std is at least this fraction of lambda_hat's overall std (issue 19): a mean per
#: sensor and, in effect, one std for all.  Where the estimate barely moves in the training data
#: (x = 0, where u = 0 and the update law is zero; the sensors next to it) its own std is 1e-5 to
#: 1e-1, and dividing by it turned a change of 1e-4 in lambda_hat, such as a loop with another time
#: step gives, into a change of order 10 at the branch's input.  The `accurate` model on seed-early,
#: sup-norm error along the FD path of the seed's loop at dt = 1e-5 / 4e-5: no floor 0.6% / 7.1%;
#: floor 0.1: 0.8% / 1.2%; 0.3: 0.7% / 1.3%; 1.0: 0.6% / 0.9%.
INPUT_STD_FLOOR = 1.0


def set_normalisation(model: nn.Module, lambda_hat: torch.Tensor, packed_kernels: torch.Tensor, *,
                      pointwise_input: bool, pointwise_output: bool) -> None:
    """A model's normalisation buffers from its training pairs: input mean/std per sensor (each std
    at least :data:`INPUT_STD_FLOOR` of the overall one) or scalar, output mean per triangle point,
    output std per point or scalar.  An output point that never varies (k(x, 0) = 0) gets std 1e-6
    of the largest, so its normalised target stays 0."""
    mean = packed_kernels.mean(dim=0)
    if pointwise_input:
        model.input_mean.copy_(lambda_hat.mean(dim=0))
        model.input_std.copy_(lambda_hat.std(dim=0).clamp_min(INPUT_STD_FLOOR * float(lambda_hat.std()) + 1e-12))
    else:
        model.input_mean.copy_(lambda_hat.mean())
        model.input_std.copy_(lambda_hat.std().clamp_min(1e-6))
    if pointwise_output:
        std = packed_kernels.std(dim=0)
        model.output_std.copy_(std.clamp_min(1e-6 * float(std.max()) + 1e-12))
    else:
        model.output_std.copy_((packed_kernels - mean).std().clamp_min(1e-6))
    model.output_mean.copy_(mean)


class FieldChecker:
    """Checks of one model.json ``architecture`` object: every error one line naming the file and the
    key (``architecture.width``) and saying the file is damaged."""

    #: keys a model.json may leave out, and what they mean then (a directory from before the key existed)
    OPTIONAL = {"pde": DEFAULT_PDE}

    def __init__(self, fields, expected: set[str], where: str, kind: str) -> None:
        self.where = where
        if not isinstance(fields, dict):
            raise OperatorError(f"{where}: architecture must be an object with the keys {sorted(expected)}, "
                                f"got {fields!r}")
        missing, unknown = sorted(expected - set(fields) - set(self.OPTIONAL)), sorted(set(fields) - expected)
        if missing:
            raise OperatorError(f"{where}: key architecture.{missing[0]} missing; the file is damaged")
        if unknown:
            raise OperatorError(f"{where}: unknown key architecture.{unknown[0]} for kind {kind!r}; "
                                f"expected {sorted(expected)}")
        self.fields = fields

    def fail(self, key: str, what: str):
        raise OperatorError(f"{self.where}: architecture.{key} must be {what}, got {self.fields[key]!r}; "
                            "the file is damaged")

    def positive_int(self, key: str, value=None) -> int:
        value = self.fields[key] if value is None else value
        if isinstance(value, bool) or not isinstance(value, int) or value < 1:
            raise OperatorError(f"{self.where}: architecture.{key} must be a positive integer, got {value!r}; "
                                "the file is damaged")
        return value

    def widths(self, key: str) -> tuple[int, ...]:
        if not isinstance(self.fields[key], list):
            self.fail(key, "a list of positive integers")
        return tuple(self.positive_int(key, w) for w in self.fields[key])

    def choice(self, key: str, choices) -> str:
        if not isinstance(self.fields[key], str) or self.fields[key] not in choices:
            self.fail(key, f"one of {sorted(choices)}")
        return self.fields[key]

    def pde(self) -> str:
        """The plant class the model is for (``reaction_diffusion`` where the key is absent)."""
        if "pde" not in self.fields:
            return self.OPTIONAL["pde"]
        return self.choice("pde", KERNEL_LAYOUTS)

    def fraction(self, key: str) -> float:
        value = self.fields[key]
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) \
                or not 0 <= value <= 1:
            self.fail(key, "a number in [0, 1]")
        return float(value)
