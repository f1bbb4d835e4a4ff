"""Tests that kill survivors of `make mutate` (bench/mutation/REPORT.md) in the closed loop's step.

Each checks an invariant (what a mode must not touch, an independent numpy loop), never a value
copied from the code."""

import numpy as np
from conftest import ARCH

import tisim
from tisim.loop.closed_loop import ClosedLoop


def test_stepping_without_logs_writes_no_log_entry_in_debug_mode(reinit):
    """LoopState (the environment's stepping) has no log arrays: a step that wrote a log entry would
    index past them, which Taichi's debug mode (bounds checks on every ndarray) refuses.  log_every = 1:
    every step would be a log step."""
    nx = 11
    lam = tisim.families.chebyshev(nx, np.array([8.6, 9.4]))
    plain = ClosedLoop(tisim.Grid(nx, dt=1e-4), lam, log_every=1).start(lanes=1)
    plain.advance(6)
    reinit(arch=ARCH, precision="f64", debug=True)
    state = ClosedLoop(tisim.Grid(nx, dt=1e-4), lam, log_every=1).start(lanes=1)
    state.advance(6)
    np.testing.assert_array_equal(state.u, plain.u)
    np.testing.assert_array_equal(state.lambda_hat, plain.lambda_hat)


def test_the_transport_scenario_logs_at_the_benchmarks_checkpoints():
    """The benchmark is judged on ||u(12)|| and ||u(30)|| (docs/math.md, section 8.3): both times are
    log times of the transport scenario (whole numbers of log intervals from t = 0)."""
    from tisim.loop.scenario import resolve

    config = resolve("transport")
    interval = config["grid"]["dt"] * config["output"]["log_every"]
    for t in (12.0, config["grid"]["t_end"]):
        assert abs(t / interval - round(t / interval)) < 1e-9, (t, interval)


def test_the_transport_open_loop_on_its_own_state_reads_only_its_own_row(reinit):
    """Without a kernel, a few steps run plant by plant on the state itself: the upwind step
    u_j += dt/dx (u_{j+1} - u_j) + dt beta_j u_0 for j < N - 1, u_{N-1} = U, reading no node past the
    row (Taichi's debug mode checks every index) and giving the numpy formula's values."""
    from tisim.core.grid import Grid
    from tisim.loop.sources import Open

    nx, dt, steps = 11, 0.05, 3
    x = np.linspace(0.0, 1.0, nx)
    beta = np.stack([0.5 * np.cos(x), -0.8 + x])
    u0 = 1.0 + x * (1.0 - x)

    def stepped():
        state = ClosedLoop(Grid(nx, dt=dt, pde="transport"), beta, plant="transport", lambda_hat0=0.0, u0=u0,
                           gain=1.0, source=Open()).start(lanes=1)
        state.advance(steps)
        return state.u.copy()

    plain = stepped()
    u, ratio = np.tile(u0, (2, 1)), dt / (x[1] - x[0])
    for _ in range(steps):
        u[:, :-1] = u[:, :-1] + ratio * (u[:, 1:] - u[:, :-1]) + dt * beta[:, :-1] * u[:, :1]
        u[:, -1] = 0.0
    np.testing.assert_allclose(plain, u, rtol=1e-12, atol=1e-12)
    reinit(arch=ARCH, precision="f64", debug=True)
    np.testing.assert_array_equal(stepped(), plain)
