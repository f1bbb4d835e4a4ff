"""torch's CPU kernels pinned to AVX2 (tisim.core.cpu_kernels): one instruction set's arithmetic on every x86-64 CPU.

Each case runs in a fresh Python process, since torch chooses its kernels once, at its first operation.
On an AVX-512 machine these tests show that the pin takes effect (without it torch picks AVX512); on an
AVX2 machine torch picks AVX2 either way, and the tests that need the difference are skipped.
"""

import os
import subprocess
import sys

import pytest

from tisim.core import cpu_kernels

UNPINNED = {name: value for name, value in os.environ.items() if name not in cpu_kernels.PINS}


def _python(code: str, env=None) -> subprocess.CompletedProcess:
    done = subprocess.run([sys.executable, "-W", "always", "-c", code], capture_output=True, text=True,
                          env=UNPINNED if env is None else env, timeout=120, check=False)
    assert done.returncode == 0, done.stderr
    return done


def _native() -> str:
    return _python("import torch; print(torch.backends.cpu.get_cpu_capability())").stdout.strip()


def test_import_tisim_neural_pins_torch_to_avx2_before_its_first_operation():
    code = ("import torch, os; import tisim.neural; from tisim.core import cpu_kernels; "
            "torch.ones(3).exp(); print(cpu_kernels.check_pinned()); "
            "print(*(os.environ[k] for k in cpu_kernels.PINS))")
    done = _python(code)
    chosen, values = done.stdout.splitlines()
    assert values.split() == list(cpu_kernels.PINS.values())
    native = _native()
    if native.upper().startswith("AVX512"):
        assert chosen == "AVX2", f"the pin did not take: torch chose {chosen}"
    else:
        assert chosen == native  # a CPU with AVX2 at most: what it has
    assert "RuntimeWarning" not in done.stderr


def test_a_users_own_setting_is_kept():
    env = {**UNPINNED, "ATEN_CPU_CAPABILITY": "default", "ONEDNN_MAX_CPU_ISA": "ALL"}
    done = _python("import os, torch; import tisim.neural; torch.ones(2).exp(); "
                   "from tisim.core import cpu_kernels; print(cpu_kernels.check_pinned()); "
                   "print(os.environ['ATEN_CPU_CAPABILITY'], os.environ['ONEDNN_MAX_CPU_ISA'], os.environ['MKL_CBWR'])",
                   env)
    chosen, values = done.stdout.splitlines()
    assert chosen == "DEFAULT" and values.split() == ["default", "ALL", "AVX2"]
    assert "RuntimeWarning" not in done.stderr  # the user chose: nothing to warn about


def test_a_pin_that_came_too_late_is_said_once():
    if not _native().upper().startswith("AVX512"):
        pytest.skip("this CPU has no AVX-512: torch's choice is AVX2 with or without the pin")
    done = _python("import torch, warnings; torch.ones(3).exp(); import tisim.neural; "
                   "from tisim.core import cpu_kernels; print(cpu_kernels.check_pinned()); cpu_kernels.check_pinned()")
    assert done.stdout.strip().startswith("AVX512")
    assert done.stderr.count("RuntimeWarning") == 1 and "import tisim.neural first" in done.stderr
