import numpy as np
import pytest

import tisim


@pytest.fixture(scope="session", autouse=True)
def _taichi_cpu_f64():
    """Every test runs on the CPU backend in f64 unless it re-inits (and restores) itself."""
    tisim.init(arch="cpu", precision="f64")
    yield


@pytest.fixture
def reinit():
    """Let a test start Taichi with other settings; f64 on the CPU is restored afterwards."""
    yield tisim.init
    tisim.init(arch="cpu", precision="f64")


def observed_orders(errors):
    errors = np.asarray(errors)
    return np.log2(errors[:-1] / errors[1:])
