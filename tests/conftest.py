import os

import numpy as np
import pytest

import tisim


@pytest.fixture(scope="session", autouse=True)
def _taichi_cpu_f64():
    """Every test runs on TISIM_ARCH (default the CPU) in f64 unless it re-inits (and restores) itself."""
    tisim.init(arch=ARCH, precision="f64")
    yield


#: The backend the suite runs on: ``TISIM_ARCH=cuda pytest`` runs it on Taichi's CUDA backend.
ARCH = os.environ.get("TISIM_ARCH", "cpu")


@pytest.fixture
def reinit():
    """Let a test start Taichi with other settings; f64 on the suite's arch is restored afterwards."""
    yield tisim.init
    tisim.init(arch=ARCH, precision="f64")


def observed_orders(errors):
    errors = np.asarray(errors)
    return np.log2(errors[:-1] / errors[1:])
