"""Making Taichi's CPU backend use every core for a small outer loop.

Measured with Taichi 1.7.4 on the 2-core machines: a top-level ``for b in
range(B)`` runs on one thread unless it has about 1024 iterations or more,
whatever the work per iteration (8 plants x 5 ms each took as long as on one
thread).  Looping over ``B * spread`` iterations and working on every
``spread``-th one gives the pool enough items to split, and the 2x comes back
(measured: 2 to 256 plants of 5 ms each ran 1.5-2.0x faster than on one thread).

CPU only: on CUDA every iteration is a GPU thread and the extra ones would only idle, so
:func:`spread_factor` is 1 there (decided when the kernel compiles) and the loop is the plain,
portable one.

Pattern inside a kernel::

    spread = spread_factor(batch)
    for task in range(batch * spread):   # parallel
        if task % spread == 0:
            work(task // spread)
"""

import taichi as ti

#: Outer-loop iterations below which Taichi's CPU pool stays on one thread.
MIN_PARALLEL_ITEMS = 1024


def on_cpu() -> bool:
    """Whether the kernels being compiled run on Taichi's CPU backend (read at compile time)."""
    return ti.lang.impl.current_cfg().arch in (ti.x64, ti.arm64)


@ti.func
def spread_factor(batch):
    """How many loop iterations to spend on each of ``batch`` work items (1 off the CPU)."""
    spread = 1
    if ti.static(on_cpu()):
        spread = (MIN_PARALLEL_ITEMS + batch - 1) // batch
    return spread
