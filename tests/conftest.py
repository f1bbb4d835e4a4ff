import os

import numpy as np
import pytest

import tisim


@pytest.fixture(scope="session", autouse=True)
def _taichi_cpu_f64():
    """Every test runs on TISIM_ARCH (default the CPU) in f64 unless it re-inits (and restores) itself."""
    tisim.init(arch=ARCH, precision="f64")
    yield


@pytest.fixture(scope="session", autouse=True)
def _sb3_logs_in_a_temporary_folder(tmp_path_factory):
    """stable-baselines3 makes a folder /tmp/SB3-<time> on every ``learn()`` unless SB3_LOGDIR says
    where; the suite's go under pytest's own temporary directory instead of piling up in /tmp."""
    os.environ.setdefault("SB3_LOGDIR", str(tmp_path_factory.mktemp("sb3")))
    yield


#: The backend the suite runs on: ``TISIM_ARCH=cuda pytest`` runs it on Taichi's CUDA backend.
ARCH = os.environ.get("TISIM_ARCH", "cpu")


@pytest.fixture(scope="module")
def rerun_strict():
    """Rerun's strict mode for a recording module: a wrong entity or component raises instead of warning."""
    import rerun as rr  # only the recording tests need it

    rr.set_strict_mode(True)
    yield
    rr.set_strict_mode(False)


@pytest.fixture
def reinit():
    """Let a test start Taichi with other settings; f64 on the suite's arch is restored afterwards."""
    yield tisim.init
    tisim.init(arch=ARCH, precision="f64")


def observed_orders(errors):
    errors = np.asarray(errors)
    return np.log2(errors[:-1] / errors[1:])


#: The suite's longest files, longest first: `make test` runs the files on two workers (pytest-xdist,
#: ``--dist loadfile``) in collection order, so the long ones start first and the short ones fill in
#: (longest processing time first) instead of one long file running alone at the end.
LONG_FILES = ("test_simd_loop.py", "test_closed_loop.py", "test_ray.py", "test_device_script.py", "test_recording.py",
              "test_env.py", "test_margin.py", "test_fno_loop.py", "test_transport_env.py", "test_laws.py",
              "test_experiment_transport.py", "test_operator.py", "test_reliability_outputs.py",
              "test_transport_loop.py", "test_generate.py", "test_integrity.py", "test_training_accuracy.py",
              "test_transport_recording.py", "test_transport_operator.py", "test_reliability_faults.py")


def pytest_collection_modifyitems(session, config, items):
    rank = {name: index for index, name in enumerate(LONG_FILES)}
    items.sort(key=lambda item: rank.get(item.path.name, len(LONG_FILES)))  # stable: each file keeps its order
