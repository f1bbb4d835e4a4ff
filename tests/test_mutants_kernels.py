"""Tests that kill survivors of `make mutate` (bench/mutation/REPORT.md) in the gain-kernel solvers.

Each checks an invariant of its own (a limit the backend imposes, a closed form), never a value
copied from the code."""

import numpy as np
import pytest

import tisim
from tisim.core import checks
from tisim.core import transport as transport_module
from tisim.errors import SizeError

#: Taichi holds an ndarray's shape in 32-bit signed integers: a flat array of 2**31 entries or more
#: cannot be handed to a kernel launch.
I32_LIMIT = 2**31


class _Reached(Exception):
    """The solve got past its size check to the memory check."""


@pytest.fixture
def no_copy_profiles(monkeypatch):
    """beta as given (a broadcast view: no 16 GB copy) and a memory check that stops the solve."""
    monkeypatch.setattr(checks, "as_profile_batch", lambda value, name, dtype, nx=None: (value, True))

    def stop(*_args, **_kwargs):
        raise _Reached

    monkeypatch.setattr(transport_module, "require_memory", stop)


def test_transport_solve_refuses_exactly_the_launches_beyond_32_bit_indexing(no_copy_profiles):
    n = 1024
    at_limit = np.broadcast_to(np.zeros(1), (I32_LIMIT // n, n))  # 2**31 entries: one too many
    with pytest.raises(SizeError):
        tisim.solve_transport_kernel(at_limit, rule="first_order")
    below = np.broadcast_to(np.zeros(1), (I32_LIMIT // n - 1, n))  # the largest batch that fits on this N
    with pytest.raises(_Reached):
        tisim.solve_transport_kernel(below, rule="first_order")
