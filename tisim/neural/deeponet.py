"""DeepONet gain-kernel operator in torch (Cartesian-product form).

    G(lambda_hat)(x_i, y_j) = sum_p branch_p(lambda_hat) trunk_p(x_i, y_j) + bias

Outputs are restricted to the triangle j <= i: the trunk is evaluated at the N (N+1)/2
triangle points only (half the work of the full grid), once per grid, and cached outside training
(:meth:`DeepONet.trunk_on`: what does not depend on lambda_hat is not computed per call).  A transport model (``pde = "transport"``) is the same network
for a kernel of one variable, G(beta_hat)(x_i) = sum_p branch_p(beta_hat) trunk_p(x_i) + bias: its
trunk takes one coordinate and is evaluated at the N grid points.  Inputs and outputs are normalised with statistics stored with
the weights.  On another grid (:meth:`DeepONet.normalised_on_grid`) the branch reads
lambda_hat interpolated linearly to the model's own sensors and the trunk is evaluated at the
new grid's triangle points: the same merge, at other points.

Branches: ``"mlp"``, or ``"conv"`` (the paper's: a linear layer to an N x N image and two
stride-2 5x5 convolutions; docs/math.md, section 5).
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
    output_points,
    resample_line,
    set_normalisation,
)

__all__ = ["Architecture", "DeepONet", "parameter_count", "state_size", "check_architecture", "BRANCHES"]

BRANCHES = ("mlp", "conv")
#: names an older tisim wrote, and what they are called now
RENAMED_BRANCHES = {"seed": "conv"}


@dataclass(frozen=True)
class Architecture:
    """Everything needed to rebuild a :class:`DeepONet` (recorded in model.json, ``kind = "deeponet"``)."""

    branch: str = "mlp"  # "mlp" or "conv" (the paper's convolutional branch)
    branch_widths: tuple = (256, 256)
    trunk_widths: tuple = (128, 128)
    basis: int = 128
    activation: str = "gelu"
    normalisation: str = "scalar"  # or "pointwise": a mean and std per sensor and per triangle point
    kind: str = "deeponet"
    pde: str = DEFAULT_PDE  # the plant class: its kernel's layout (a triangle, or a line for "transport")


def _mlp(widths: list[int], activation: str) -> nn.Sequential:
    layers: list[nn.Module] = []
    for i, (a, b) in enumerate(zip(widths[:-1], widths[1:], strict=True)):
        layers.append(nn.Linear(a, b))
        if i < len(widths) - 2:
            layers.append(ACTIVATIONS[activation]())
    return nn.Sequential(*layers)


def _conv_side(nx: int) -> int:
    """The side of the conv branch's feature map after its two stride-2 5x5 convolutions."""
    return ((nx - 5) // 2 + 1 - 5) // 2 + 1


def _coordinates(architecture: Architecture) -> int:
    """The trunk's inputs: (x, y) on the triangle, x on a line."""
    return 2 if KERNEL_LAYOUTS.get(architecture.pde) == "triangle" else 1


class DeepONet(TriangleModel):
    """lambda_hat (B, N) -> kernel (B, N, N) on the grid x_j = j/(N-1) (or (B, N) for a transport model)."""

    def __init__(self, nx: int, architecture: Architecture) -> None:
        super().__init__()
        if architecture.activation not in ACTIVATIONS:
            raise OperatorError(f"unknown activation {architecture.activation!r}; expected {sorted(ACTIVATIONS)}")
        if architecture.normalisation not in NORMALISATIONS:
            raise OperatorError(f"unknown normalisation {architecture.normalisation!r}; expected 'scalar' or 'pointwise'")
        self.architecture = architecture
        size = self._set_layout(nx, architecture.pde)
        act = ACTIVATIONS[architecture.activation]
        if architecture.branch == "conv":
            side = _conv_side(nx)
            if side < 1:  # its two 5x5 stride-2 convolutions leave nothing of a smaller image
                raise OperatorError(f"the conv branch (the paper's architecture) needs nx >= 13 grid points, got nx ="
                                    f" {nx}; use an mlp-branch configuration (tiny, light, accurate) or a finer grid")
            self.branch = nn.Sequential(
                nn.Linear(nx, nx * nx), nn.Unflatten(1, (1, nx, nx)),
                nn.Conv2d(1, 16, 5, stride=2), act(), nn.Conv2d(16, 32, 5, stride=2), act(), nn.Flatten(),
                nn.Linear(32 * side * side, architecture.branch_widths[0]), act(),
                nn.Linear(architecture.branch_widths[0], architecture.basis),
            )
        elif architecture.branch == "mlp":
            self.branch = _mlp([nx, *architecture.branch_widths, architecture.basis], architecture.activation)
        else:
            raise OperatorError(f"unknown branch {architecture.branch!r}; expected one of {list(BRANCHES)}")
        self.trunk = _mlp([_coordinates(architecture), *architecture.trunk_widths, architecture.basis],
                          architecture.activation)
        self.trunk_activation = act()
        self.bias = nn.Parameter(torch.zeros(()))
        # the output's points: the triangle's (x_i, y_j), or x_i on a line
        self.register_buffer("tri_points", output_points(self.layout, nx), persistent=False)
        pointwise = architecture.normalisation == "pointwise"
        self.register_buffer("input_mean", torch.zeros(nx if pointwise else ()))
        self.register_buffer("input_std", torch.ones(nx if pointwise else ()))
        self.register_buffer("output_mean", torch.zeros(size))
        self.register_buffer("output_std", torch.ones(size if pointwise else ()))
        self._trunk_cache: dict = {}  # (n, device, dtype, contiguous) -> (the weights' versions, basis): trunk_on
        self._trunk_parameters = None  # (the trunk, its parameters), whose versions key the cache

    def _trunk_at(self, points: torch.Tensor) -> torch.Tensor:
        """The trunk's basis at ``points`` (P, 2) (or (P, 1) on a line), transposed: (p, P)."""
        return self.trunk_activation(self.trunk(points)).T

    def _merge(self, lambda_hat: torch.Tensor, basis: torch.Tensor, rows: int | None = None) -> torch.Tensor:
        """The Cartesian-product merge ``sum_p branch_p trunk_p + bias``: one matrix product (of the first
        ``rows`` rows only after it, where the others pad a block: :meth:`TriangleModel.forward_packed`)."""
        product = self.branch((lambda_hat - self.input_mean) / self.input_std) @ basis
        return (product if rows is None else product[:rows]) + self.bias

    def trunk_basis(self) -> torch.Tensor:
        """Trunk outputs at the output points, transposed: (p, N (N+1)/2) or (p, N); cached outside training."""
        if self.training:
            return self._trunk_at(self.tri_points)
        return self.trunk_on(self.nx, self.tri_points.device, self.tri_points.dtype, lambda: self.tri_points,
                             contiguous=True)

    def trunk_on(self, n: int, device, dtype, points, *, contiguous: bool = False) -> torch.Tensor:
        """The trunk's basis at the output points of the grid of ``n`` points (``points()`` makes them),
        computed once per grid, device and dtype outside training: it does not depend on lambda_hat.  A
        change of the trunk's weights in place (``load_state_dict``) bumps their versions and makes it again.
        ``contiguous``: stored as a contiguous (p, P) array rather than the transposed view (the model's own
        grid has always been; another grid's merge keeps the view, and with it its bits)."""
        key = (n, device, dtype, contiguous)
        if self._trunk_parameters is None or self._trunk_parameters[0] is not self.trunk:
            self._trunk_parameters = (self.trunk, tuple(self.trunk.parameters()))  # a call costs 3 us, not 20
        versions = tuple(parameter._version for parameter in self._trunk_parameters[1])
        entry = self._trunk_cache.get(key)
        if entry is None or entry[0] != versions:
            with torch.inference_mode(False), torch.no_grad():  # a plain tensor, usable in and out of inference mode
                basis = self._trunk_at(points())
                entry = self._trunk_cache[key] = (versions, basis.contiguous() if contiguous else basis)
        return entry[1]

    def train(self, mode: bool = True):
        self._trunk_cache = {}
        return super().train(mode)

    def forward_normalised(self, lambda_hat: torch.Tensor, points: torch.Tensor | None = None, *,
                           rows: int | None = None) -> torch.Tensor:
        """The network's own output: the normalised, packed triangle (B, N (N+1)/2) (or line (B, N)), or
        its entries ``points`` only (training on random points: the trunk and merge cost that fraction);
        ``rows``: the first rows only (:meth:`TriangleModel.forward_packed`)."""
        basis = self.trunk_basis() if points is None else self._trunk_at(self.tri_points[points])
        return self._merge(lambda_hat, basis, rows)

    def normalised_on_grid(self, lambda_hat: torch.Tensor) -> torch.Tensor:
        """The normalised packed kernel on the grid of lambda_hat's own n points: the branch reads
        lambda_hat interpolated to the model's sensors, the trunk the new grid's output points."""
        n, device, dtype = lambda_hat.shape[-1], lambda_hat.device, lambda_hat.dtype
        basis = self._trunk_at(output_points(self.layout, n, device, dtype)) if self.training else \
            self.trunk_on(n, device, dtype, lambda: output_points(self.layout, n, device, dtype))
        return self._merge(resample_line(lambda_hat, self.nx), basis)

    def set_normalisation(self, lambda_hat: torch.Tensor, packed_kernels: torch.Tensor) -> None:
        """Input mean/std, output mean (per triangle point) and std from training data: scalars, or
        per sensor / per point with ``normalisation = "pointwise"``."""
        pointwise = self.architecture.normalisation == "pointwise"
        set_normalisation(self, lambda_hat, packed_kernels, pointwise_input=pointwise, pointwise_output=pointwise)

    def inference_bytes_per_sample(self, n: int) -> int:
        a = self.architecture
        branch = self.nx * self.nx + 32 * 16 * 16 * _conv_side(self.nx) ** 2 if a.branch == "conv" else 0
        return 4 * (4 * kernel_size(self.layout, n) + 2 * sum(a.branch_widths) + a.basis + branch + 2 * self.nx)


def parameter_count(nx: int, architecture: Architecture) -> int:
    """The number of parameters of ``DeepONet(nx, architecture)``, without building it."""
    def mlp(widths):
        return sum(a * b + b for a, b in zip(widths[:-1], widths[1:], strict=True))

    basis = architecture.basis
    if architecture.branch == "conv":
        width, side = architecture.branch_widths[0], _conv_side(nx)
        branch = (nx * nx * nx + nx * nx + (16 * 25 + 16) + (32 * 16 * 25 + 32)
                  + 32 * side * side * width + width + width * basis + basis)
    else:
        branch = mlp([nx, *architecture.branch_widths, basis])
    return branch + mlp([_coordinates(architecture), *architecture.trunk_widths, basis]) + 1


def state_size(nx: int, architecture: Architecture) -> int:
    """Numbers in the saved state (parameters and normalisation buffers), without building the model."""
    outputs = kernel_size(KERNEL_LAYOUTS[architecture.pde], nx)
    sensors = nx if architecture.normalisation == "pointwise" else 1
    return parameter_count(nx, architecture) + 2 * sensors + outputs + (outputs if sensors > 1 else 1)


def load_bytes(nx: int, architecture: Architecture) -> int:
    """Memory to load the model: the state twice (file and model) and the output points' buffers."""
    return 8 * state_size(nx, architecture) + 48 * kernel_size(KERNEL_LAYOUTS[architecture.pde], nx)


def check_architecture(fields, nx: int, where: str) -> Architecture:
    """The architecture of a model.json ``architecture`` object, every field checked."""
    check = FieldChecker(fields, set(Architecture.__dataclass_fields__), where, "deeponet")
    branch = fields["branch"]
    if branch in RENAMED_BRANCHES:
        raise OperatorError(f"{where}: architecture.branch {branch!r} is now called {RENAMED_BRANCHES[branch]!r}; "
                            "convert the model (python -m tisim.neural.convert DIR)")
    branch = check.choice("branch", BRANCHES)
    widths = {key: check.widths(key) for key in ("branch_widths", "trunk_widths")}
    architecture = Architecture(branch=branch, basis=check.positive_int("basis"),
                                activation=check.choice("activation", ACTIVATIONS),
                                normalisation=check.choice("normalisation", NORMALISATIONS), pde=check.pde(), **widths)
    if branch == "conv" and (not widths["branch_widths"] or _conv_side(nx) < 1):
        raise OperatorError(f"{where}: the conv branch needs one branch width and nx >= 13 "
                            f"(got {list(widths['branch_widths'])}, nx = {nx})")
    return architecture


def describe(architecture: Architecture) -> str:
    return (f"basis {architecture.basis}, branch {list(architecture.branch_widths)}, "
            f"trunk {list(architecture.trunk_widths)}")
