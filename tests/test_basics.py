"""Backend entry point, grid, lambda families and the closed forms themselves."""

import subprocess
import sys

import numpy as np
import pytest

import tisim
from tisim.testing.validation import bessel_ratio


def test_import_does_not_start_taichi():
    code = "import tisim, taichi.lang.impl as impl; assert impl.get_runtime().prog is None; print('ok')"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert "ok" in out.stdout


def test_auto_arch_runs_without_gpu(reinit):
    runtime = reinit(arch="auto", precision="f64")
    assert runtime.arch in ("cpu", "cuda")
    assert tisim.solve_kernel(np.ones(5)).shape == (5, 5)


def test_init_refuses_unknown_settings():
    with pytest.raises(ValueError, match="arch"):
        tisim.init(arch="tpu")
    with pytest.raises(ValueError, match="precision"):
        tisim.init(precision="f16")


def test_bessel_series_against_scipy():
    special = pytest.importorskip("scipy.special")
    z = np.linspace(1e-3, 20.0, 50)
    np.testing.assert_allclose(bessel_ratio(z**2, 1.0), special.iv(1, z) / z, rtol=1e-12)
    z = z[z <= 10.0]  # the alternating J1 series is used for |c| <= 100
    np.testing.assert_allclose(bessel_ratio(z**2, -1.0), special.jv(1, z) / z, rtol=1e-8, atol=1e-12)


def test_families():
    lam = tisim.families.chebyshev(101, 9.0)
    assert lam.shape == (101,)
    assert lam[-1] == pytest.approx(50.0) and lam[0] == pytest.approx(25 * np.cos(9 * np.pi / 2) + 25)
    assert tisim.families.chebyshev(11, np.array([1.0, 2.0])).shape == (2, 11)
    g1 = tisim.families.uniform(np.random.default_rng(7), 8.5, 9.5, 10)
    g2 = tisim.families.uniform(np.random.default_rng(7), 8.5, 9.5, 10)
    np.testing.assert_array_equal(g1, g2)
    assert np.all((g1 >= 8.5) & (g1 <= 9.5))
    smooth = tisim.families.random_smooth(np.random.default_rng(0), 101, 200, bound=50.0, mean=25.0)
    assert smooth.shape == (200, 101) and np.abs(smooth).max() <= 50.0 + 1e-12
    # smooth: Markov's inequality |p''| <= n^2 (n^2 - 1) / 3 max|p| for degree n = 7 on [-1, 1],
    # times 4 for x in [0, 1]; the deviation from the mean is at most 25 here
    n, dx = 7, 0.01
    assert np.abs(np.diff(smooth, 2, axis=1)).max() <= dx**2 * 4 * n**2 * (n**2 - 1) / 3 * 25.0
    np.testing.assert_array_equal(tisim.families.constant(4, 2.0), [2.0] * 4)
    with pytest.raises(ValueError, match="Generator"):
        tisim.families.uniform(7, 0, 1, 3)


def test_grid_steps():
    grid = tisim.Grid(101, dt=1e-5)
    assert grid.steps_for(0.5) == 50000
    with pytest.raises(ValueError, match="whole number"):
        grid.steps_for(0.5e-5 * 3)


@pytest.mark.parametrize("z2, sign", [(2600.0, 1.0), (101.0, -1.0), (np.nan, 1.0), (-1.0, 1.0), (np.inf, -1.0)])
def test_the_bessel_series_refuses_where_it_is_not_exact(z2, sign):
    with pytest.raises(tisim.errors.InputError, match="bessel_ratio"):
        bessel_ratio(np.array([0.0, z2]), sign)


def test_closed_forms_refuse_instead_of_returning_wrong_or_infinite_values():
    from tisim.testing.validation import constant_kernel, plant_mode_solution

    x = np.linspace(0.0, 1.0, 11)
    assert np.isfinite(constant_kernel(2500.0, x)).all() and np.isfinite(constant_kernel(-100.0, x)).all()
    with pytest.raises(tisim.errors.InputError, match="c in"):
        constant_kernel(1e4, x)  # the series would be 2% off here, silently
    with pytest.raises(tisim.errors.NonFiniteError, match="overflows"):
        plant_mode_solution(1e4, x, 1.0)
