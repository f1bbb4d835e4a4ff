"""The laws the loop implements, each recomputed from what the run logged, so that a wrong law
cannot pass: the Lyapunov functional of every kernel source, from the logged fields."""

import numpy as np
import pytest

import tisim


def _kernel_of(source, run, lambda_hat):
    scheme, config = run.config["kernel"]["scheme"], run.config
    if source == "fd":
        return tisim.solve_kernel(lambda_hat, scheme)
    if source == "exact":
        return tisim.solve_kernel(run.lam, scheme)
    if source == "frozen":
        start = np.broadcast_to(np.asarray(config["adaptation"]["lambda_hat0"], dtype=np.float64), lambda_hat.shape)
        return tisim.solve_kernel(np.ascontiguousarray(start), scheme)
    return None


@pytest.mark.parametrize("source", ["fd", "exact", "frozen", "open"])
def test_the_logged_lyapunov_functional_is_recomputed_from_the_logged_fields(source):
    """V = 1/2 log(1 + ||w_hat||^2) + ||lambda - lambda_hat||^2 / (2 gain), w_hat the transform of the logged u
    by the kernel the source used (u itself without one), the norms dx sum over the nodes."""
    run = tisim.simulate("seed", plants=3, grid={"t_end": 0.02}, kernel={"source": source},
                         output={"log_every": 100, "field_plants": 3})
    logs, config = run.logs, run.config
    gain, quadrature = config["adaptation"]["gain"], config["kernel"]["quadrature"]
    dx = 1.0 / (run.x.size - 1)
    for entry in range(len(logs.time)):
        lambda_hat, u = logs.lambda_hat[entry], logs.u[entry]
        kernel = _kernel_of(source, run, lambda_hat)
        w = u if kernel is None else tisim.backstepping_transform(kernel, u, quadrature)
        w2, e2 = dx * (w**2).sum(axis=-1), dx * ((run.lam - lambda_hat) ** 2).sum(axis=-1)
        np.testing.assert_allclose(logs.series("lyapunov")[entry], 0.5 * np.log1p(w2) + e2 / (2 * gain), rtol=1e-12)
        np.testing.assert_allclose(logs.series("w_hat_l2")[entry], np.sqrt(w2), rtol=1e-12)
        np.testing.assert_allclose(logs.series("lambda_err_l2")[entry], np.sqrt(e2), rtol=1e-12, atol=1e-12)
    assert np.ptp(logs.series("lyapunov")) > 0  # the run moved V


SOURCES = [("fd", 1), ("fd", 10), ("exact", 1), ("frozen", 1), ("neural", 10)]  # neural every 1: fd every 1


@pytest.mark.parametrize("source, every", SOURCES)
@pytest.mark.parametrize("pde", ["reaction_diffusion", "transport"])
def test_a_plant_reset_mid_period_runs_on_its_own_kernel_at_once(source, every, pde):
    """Reset plant 0 to a new plant at step 5 of a period of ``every``: its next steps are those of the new
    plant started alone (the kernel of its own initial estimate, or its own true coefficient), never the
    stale kernel of the plant it replaced; the other plant is untouched."""
    nx = 21
    grid = tisim.Grid(nx, dt=1e-4 if pde == "reaction_diffusion" else 2e-3, pde=pde)
    x = np.linspace(0.0, 1.0, nx)
    old, new = (np.stack([20 + 10 * x, 5 + 0 * x]), 30 * np.cos(3 * x)) if pde == "reaction_diffusion" else \
        (np.stack([3 + 0 * x, -1 + 0 * x]), 5 * np.cos(3 * np.arccos(x)))
    solve = (lambda a: tisim.solve_kernel(a)) if pde == "reaction_diffusion" else \
        (lambda a: tisim.solve_transport_kernel(a))
    options = dict(plant=pde, source=source, update_every=every, lambda_hat0=2.0, u0=1.0, gain=5.0,
                   kernel_function=solve if source == "neural" else None)
    both = tisim.ClosedLoop(grid, old, **options).start()
    both.advance(5)
    untouched = both.u[1].copy()
    both.reset_plants([0], new[None])
    alone = tisim.ClosedLoop(grid, np.stack([new, old[1]]), **options).start()
    steps = min(every, 10) - 5 if every > 1 else 7  # within the period: no refresh falls between them
    for _ in range(steps):
        both.advance(1)
        alone.advance(1)
        np.testing.assert_array_equal(both.u[0], alone.u[0])
        np.testing.assert_array_equal(both.lambda_hat[0], alone.lambda_hat[0])
    reference = tisim.ClosedLoop(grid, old, **options).start()
    reference.advance(5 + steps)
    np.testing.assert_array_equal(both.u[1], reference.u[1])
    assert not np.array_equal(untouched, both.u[1])


@pytest.mark.parametrize("edge", ["low", "high", "both", "neither"])
def test_the_range_flag_is_raised_at_the_first_refresh_past_either_edge(edge):
    """A neural source's training range (low, high): a plant is flagged at the first kernel refresh whose
    estimate is below low or above high anywhere, each edge on its own; the logs (at every refresh) say when."""
    nx, every = 21, 10
    lam = np.stack([np.full(nx, 60.0), np.full(nx, -10.0), np.full(nx, 25.0)])
    low = {"low": 24.0, "both": 24.0}.get(edge, -1e6)
    high = {"high": 26.0, "both": 26.0}.get(edge, 1e6)
    loop = tisim.ClosedLoop(tisim.Grid(nx, dt=1e-4), lam, source="neural", kernel_function=tisim.solve_kernel,
                            update_every=every, log_every=every, lambda_hat_range=(np.full(nx, low), np.full(nx, high)),
                            lambda_hat0=25.0, u0=20.0, gain=50.0)
    logs = loop.run(2000)
    path = logs.lambda_hat  # (log times, plants, N), logged at the refresh steps
    for plant in range(3):
        outside = ((path[:, plant] < low) | (path[:, plant] > high)).any(axis=1)
        assert bool(logs.out_of_range[plant]) == bool(outside.any())
        if outside.any():
            assert logs.out_of_range_time[plant] == pytest.approx(logs.time[np.argmax(outside)], abs=1e-12)
        else:
            assert np.isnan(logs.out_of_range_time[plant])
    if edge != "neither":
        assert logs.out_of_range.any()
    below, above = (path < 24.0).any(axis=(0, 2)), (path > 26.0).any(axis=(0, 2))
    assert below.all() and above.all()  # every plant crosses both edges: each edge is tested on its own
