"""Plant stepper against the exact mode solution (second order in space) and a numpy FTCS."""

import numpy as np
import pytest
from conftest import observed_orders

import tisim
from tisim.testing import reference
from tisim.testing.validation import plant_mode_solution


def test_mode_decay_second_order_in_space():
    c, t_end = 5.0, 0.1
    errors = []
    for nx in (11, 21, 41, 81):
        dx = 1.0 / (nx - 1)
        dt = 0.25 * dx * dx
        steps = round(t_end / dt)
        grid = tisim.Grid(nx, dt=t_end / steps)
        stepper = tisim.PlantStepper(grid, np.full(nx, c))
        u = stepper.initial_state(np.sin(np.pi * grid.x))
        stepper.advance(u, steps)
        exact = plant_mode_solution(c, grid.x, t_end)
        errors.append(np.sqrt(dx * np.sum((u[0] - exact) ** 2)) / np.sqrt(dx * np.sum(exact**2)))
    rates = observed_orders(errors)
    assert errors[-1] < 1e-3, errors
    assert rates.min() >= 1.9, f"rates {rates}, errors {errors}"


def test_growth_rate_of_unstable_mode():
    """lambda = 25 > pi^2: the sin mode grows like exp((25 - pi^2) t)."""
    grid = tisim.Grid(101, dt=1e-5)
    stepper = tisim.PlantStepper(grid, np.full(101, 25.0))
    u = stepper.initial_state(np.sin(np.pi * grid.x))
    stepper.advance(u, 10000)
    ratio = u[0, 50] / 1.0
    assert ratio == pytest.approx(np.exp((25 - np.pi**2) * 0.1), rel=1e-3)


def test_matches_numpy_ftcs_with_varying_lambda_and_boundary():
    grid = tisim.Grid(41, dt=2e-4)
    lam = tisim.families.chebyshev(41, np.array([8.5, 9.0, 9.5]))
    stepper = tisim.PlantStepper(grid, lam)
    u0 = np.random.default_rng(1).normal(size=(3, 41))
    u = stepper.initial_state(u0)
    stepper.advance(u, 200, boundary=np.array([0.0, 1.0, -2.0]))
    expected = np.stack([reference.ftcs_numpy(u0[b], lam[b], 2e-4, 200, boundary=v) for b, v in enumerate([0.0, 1.0, -2.0])])
    np.testing.assert_allclose(u, expected, rtol=1e-12, atol=1e-12)


def test_boundary_schedule_and_batch_consistency():
    grid = tisim.Grid(21, dt=1e-3)
    stepper = tisim.PlantStepper(grid, np.full(21, 3.0))
    schedule = np.linspace(0, 1, 50)[None, :].repeat(2, axis=0)
    u = stepper.initial_state(0.0, batch=2)
    stepper.advance(u, 50, boundary=schedule)
    assert u[0, -1] == 1.0 and u[0, 0] == 0.0
    np.testing.assert_array_equal(u[0], u[1])


def test_unstable_dt_refused_with_the_bound():
    with pytest.raises(ValueError, match=r"largest stable dt is 5e-05"):
        tisim.Grid(101, dt=6e-5)
    grid = tisim.Grid(101, dt=5e-5)  # exactly dx^2/2 is stable for lambda >= 0
    with pytest.raises(ValueError, match="min lambda = -100"):
        tisim.PlantStepper(grid, np.full(101, -100.0))
    assert tisim.max_stable_dt(101, -100.0) < 5e-5


@pytest.mark.parametrize("nx", [2, 0, 2.5, True])
def test_bad_grid_refused(nx):
    with pytest.raises(ValueError, match="nx"):
        tisim.Grid(nx)


def test_bad_state_refused():
    stepper = tisim.PlantStepper(tisim.Grid(11, dt=1e-3), np.zeros(11))
    with pytest.raises(ValueError, match="C-contiguous"):
        stepper.advance(np.zeros((1, 11), dtype=np.float32), 1)
    with pytest.raises(ValueError, match="shape"):
        stepper.advance(np.zeros((1, 12)), 1)
    with pytest.raises(ValueError, match="boundary"):
        stepper.advance(np.zeros((1, 11)), 3, boundary=np.zeros((1, 4)))
    with pytest.raises(ValueError, match="finite"):
        stepper.advance(np.zeros((1, 11)), 3, boundary=np.nan)
    with pytest.raises(ValueError, match="finite"):
        tisim.PlantStepper(tisim.Grid(11, dt=1e-3), np.full(11, np.nan))


# ---- guards of the low-level API: no silent NaN, no wrapped step counts ---------------------------------

@pytest.mark.parametrize("lam, steps", [(1e4, 10000), (3e4, 5000), (1e5, 2000)])
def test_overflow_raises_instead_of_returning_nan(lam, steps):
    grid = tisim.Grid(101, dt=1e-5)
    stepper = tisim.PlantStepper(grid, np.full(101, lam))
    u = stepper.initial_state(20.0)
    with pytest.raises(tisim.errors.NonFiniteError, match=r"plant\(s\) \[0\] overflowed"):
        stepper.advance(u, steps)


def test_a_finite_state_is_returned_as_before():
    stepper = tisim.PlantStepper(tisim.Grid(101, dt=1e-5), np.full(101, 1e4))
    u = stepper.initial_state(20.0)
    assert np.isfinite(stepper.advance(u, 100)).all()


@pytest.mark.parametrize("steps, message", [(-1, "steps must be >= 0"), (2.5, "steps must be an integer"),
                                            (True, "steps must be an integer"), ("5", "steps must be an integer"),
                                            (None, "steps must be an integer"), (np.inf, "finite integer")])
def test_step_counts_that_are_not_counts_are_refused(steps, message):
    stepper = tisim.PlantStepper(tisim.Grid(11, dt=1e-3), np.zeros(11))
    with pytest.raises(ValueError, match=message):
        stepper.advance(stepper.initial_state(1.0), steps)


def test_a_whole_float_step_count_is_taken_as_the_integer():
    """One integer rule for every count (tisim.core.options.as_integer): 3.0 is 3, as in ClosedLoop.run."""
    stepper = tisim.PlantStepper(tisim.Grid(11, dt=1e-3), np.zeros(11))
    u0 = stepper.initial_state(1.0)
    assert np.array_equal(stepper.advance(u0.copy(), np.float64(3)), stepper.advance(u0.copy(), 3))


@pytest.mark.parametrize("boundary", ["held", "per step"])
def test_counts_beyond_one_launch_are_exact(monkeypatch, boundary):
    """Counts past a launch's 32-bit step counter run in pieces: the same as one launch (here with 7-step launches)."""
    from tisim.core import plant

    nx, steps = 21, 40
    grid = tisim.Grid(nx, dt=2e-4)
    lam = np.linspace(0.0, 20.0, nx)
    rng = np.random.default_rng(3)
    values = rng.normal(size=(2, steps)) if boundary == "per step" else np.array([1.5, -0.5])
    stepper = tisim.PlantStepper(grid, np.stack([lam, lam[::-1]]))
    start = stepper.initial_state(rng.normal(size=nx))
    whole = stepper.advance(start.copy(), steps, boundary=values)
    monkeypatch.setattr(plant, "LAUNCH_STEPS", 7)
    pieced = stepper.advance(start.copy(), steps, boundary=values)
    np.testing.assert_array_equal(pieced, whole)
    assert not np.array_equal(whole, stepper.advance(start.copy(), steps - 7, boundary=values[..., :steps - 7]
                                                     if boundary == "per step" else values))


def test_a_count_past_two_to_the_32_is_not_wrapped(monkeypatch):
    from tisim.core import plant

    launched = []
    monkeypatch.setattr(plant, "_advance", lambda u, lam, boundary, count, ratio, dt: launched.append(count))
    stepper = tisim.PlantStepper(tisim.Grid(11, dt=1e-3), np.zeros(11))
    stepper.advance(stepper.initial_state(0.0), 2**32 + 5)
    assert sum(launched) == 2**32 + 5 and max(launched) <= 2**31 - 1
