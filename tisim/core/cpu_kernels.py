"""torch's CPU kernels pinned to AVX2: one instruction set's arithmetic on every x86-64 CPU.

torch chooses its CPU kernels by the processor's instruction set, once per process, at its first
operation: oneDNN's matrix products (the DeepONet's linear layers), MKL's BLAS and ATen's vectorised
elementwise kernels (GELU, exp) each have an AVX2 and an AVX-512 variant, and their roundings differ.
A fixed number of epochs on one pinned thread (:func:`tisim.neural.base.pinned_threads`) then gives the
same weights on every run of one machine, but other weights on a machine with another instruction set,
and the main job's safety factor, whose minimum moves by 10x with the weights' rounding trajectory,
with them. Measured with 40 epochs of ``accurate`` on the seed-varied store: weights f500db8b... on an
AVX-512 AMD EPYC and 04f9260e... on an AVX2 one; pinned, 04f9260e... on both (oneDNN's cap alone made
the difference there; the other two pins cover the products and elementwise kernels it does not do).
The instruction set is one cause of such differences, not the only one: the main job's 400 epochs still
end with other weights on the two machines (92631f80... and b8b0d9ff...; docs/operators.md).

:func:`pin` sets the three libraries' own variables, where the user has not set them, before torch's
first operation; ``import tisim.neural`` calls it. A user who wants the AVX-512 kernels sets the
variables themselves (``ONEDNN_MAX_CPU_ISA=ALL MKL_CBWR=AUTO ATEN_CPU_CAPABILITY=avx512``). On a CPU
without AVX2 (or not x86-64) the libraries use what the CPU has. CUDA is unaffected.
"""

from __future__ import annotations

import os
import warnings

__all__ = ["PINS", "pin", "capability", "check_pinned"]

#: Each library's variable and the AVX2 value tisim sets (the values are each library's own spelling).
PINS = {"ONEDNN_MAX_CPU_ISA": "AVX2", "MKL_CBWR": "AVX2", "ATEN_CPU_CAPABILITY": "avx2"}

_warned = False


def pin() -> None:
    """Set :data:`PINS` in the environment where unset (children, Ray's workers included, inherit them)."""
    for name, value in PINS.items():
        os.environ.setdefault(name, value)


def capability() -> str:
    """The CPU kernels torch chose in this process (``"AVX2"``, ``"AVX512"``, ``"DEFAULT"``, ...)."""
    import torch

    return torch.backends.cpu.get_cpu_capability()


def check_pinned() -> str:
    """torch's CPU capability; a warning, once per process, where tisim's AVX2 pin came too late (torch
    had run an operation before ``import tisim.neural``), so weights and outputs will differ from another
    machine's."""
    global _warned
    chosen = capability()
    pinned = os.environ.get("ATEN_CPU_CAPABILITY") == PINS["ATEN_CPU_CAPABILITY"]
    if pinned and chosen.upper().startswith("AVX512") and not _warned:
        _warned = True
        warnings.warn(f"torch chose its {chosen} CPU kernels before tisim pinned them to AVX2 (an operation ran "
                      "before `import tisim.neural`): this run's weights and outputs will differ from other "
                      "machines'; import tisim.neural first, or set ATEN_CPU_CAPABILITY=avx2 "
                      "ONEDNN_MAX_CPU_ISA=AVX2 MKL_CBWR=AVX2 before starting Python", RuntimeWarning, stacklevel=2)
    return chosen
