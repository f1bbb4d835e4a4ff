"""The transport plant class on the one loop: against the independent numpy loop, bit for bit across
batches and layouts, every kernel source, f32, the benchmark plants regulated."""

import numpy as np
import pytest
from conftest import ARCH

import tisim
from tisim import ClosedLoop, Grid
from tisim.loop.scenario import ScenarioError, resolve
from tisim.loop.sources import FdSweep, Fixed, Open, Perturbed, Supplied
from tisim.testing import transport_reference as reference

NX = 21


def chebyshev_beta(nx, gamma, amplitude=5.0):
    gamma = np.atleast_1d(np.asarray(gamma, dtype=np.float64))
    return amplitude * np.cos(gamma[:, None] * np.arccos(np.linspace(0.0, 1.0, nx)))


def transport_loop(beta, *, dt=2e-3, rule="trapezoid", **options):
    nx = beta.shape[-1]
    options.setdefault("lambda_hat0", 1.0)
    options.setdefault("u0", 1.0)
    options.setdefault("gain", 1.0)
    return ClosedLoop(Grid(nx, dt=dt, pde="transport"), beta, plant="transport", scheme=rule, quadrature=rule,
                      **options)


@pytest.mark.parametrize("rule", ["first_order", "trapezoid"])
@pytest.mark.parametrize("source", ["open", "exact", "frozen", "fd"])
def test_matches_the_independent_numpy_loop(rule, source):
    """Final state, estimate and the logged ||u|| against tisim.testing.transport_reference (no shared code)."""
    steps, dt = 400, 2e-3
    beta = chebyshev_beta(NX, [2.7, 3.0, 3.2])
    u0 = 1.0 + 0.5 * np.sin(3.0 * np.linspace(0.0, 1.0, NX))
    loop = transport_loop(beta, dt=dt, rule=rule, u0=u0, gain=2.0, lambda_bar=10.0, source=source, log_every=100)
    logs = loop.run(steps, chunk_steps=70)
    ref = reference.transport_loop_numpy(beta, dt, steps, u0=u0, source=source, rule=rule, gain=2.0, beta_hat0=1.0,
                                         beta_bar=10.0, log_every=100)
    np.testing.assert_allclose(logs.final_u, ref["u"], rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(logs.final_lambda_hat, ref["beta_hat"] if source == "fd" else
                               (beta if source == "exact" else np.ones_like(beta)), rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(logs.series("u_l2"), ref["u_norm"], rtol=1e-10)
    if source == "fd":
        np.testing.assert_allclose(logs.series("lyapunov"), ref["lyapunov"], rtol=1e-9)
        np.testing.assert_allclose(logs.series("w_hat_l2"), ref["w_norm"], rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(logs.series("lambda_err_l2"), ref["beta_err"], rtol=1e-9, atol=1e-12)


def test_the_projection_engages_and_releases_at_both_bounds_as_the_reference_does():
    """|beta_hat| <= 1.2 under gain 4: entries reach +1.2 and -1.2 and later move back inside (the
    projection stops only an outward push); the whole path equals the numpy reference's."""
    steps, dt, bar = 1000, 2e-3, 1.2
    beta = chebyshev_beta(NX, [2.7, 3.0, 3.2])
    u0 = 1.0 + 0.5 * np.sin(3.0 * np.linspace(0.0, 1.0, NX))
    logs = transport_loop(beta, dt=dt, u0=u0, gain=4.0, lambda_bar=bar, log_every=5).run(steps)
    ref = reference.transport_loop_numpy(beta, dt, steps, u0=u0, source="fd", rule="trapezoid", gain=4.0,
                                         beta_hat0=1.0, beta_bar=bar, log_every=5)
    np.testing.assert_allclose(logs.final_lambda_hat, ref["beta_hat"], rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(logs.series("lyapunov"), ref["lyapunov"], rtol=1e-9)
    path = logs.lambda_hat  # (log times, plants, N)
    assert np.abs(path).max() <= bar
    for bound in (bar, -bar):
        at = path == bound
        later_inside = np.flip(np.logical_or.accumulate(np.flip(np.abs(path) < bar, 0), 0), 0)
        assert at.sum() > 50 and (at[:-1] & later_inside[1:]).sum() > 50, bound


def test_a_plant_gives_the_same_bits_alone_in_any_batch_and_layout():
    beta = chebyshev_beta(NX, np.linspace(2.7, 3.2, 11))
    together = transport_loop(beta, source="fd", log_every=50).run(300)
    for layout in ({}, {"layout": "gpu"}, {"lanes": 4}):
        alone = transport_loop(beta[5:6], source="fd", log_every=50).run(300, **layout)
        assert np.array_equal(alone.final_u[0], together.final_u[5])
        assert np.array_equal(alone.final_lambda_hat[0], together.final_lambda_hat[5])
        assert np.array_equal(alone.scalars[:, 0], together.scalars[:, 5])


def test_the_loops_kernel_is_the_solvers_bit_for_bit():
    """periodic fd (sweep into the stored kernel, read in between) equals fd every step at update_every = 1,
    and a stored (supplied) kernel equal to the solver's gives the fd loop's bits."""
    beta = chebyshev_beta(NX, [2.8, 3.1])
    swept = transport_loop(beta, source="fd").run(200)
    stored = transport_loop(beta, source=FdSweep(1, store=True)).run(200)
    assert np.array_equal(swept.final_u, stored.final_u)
    solver = lambda beta_hat: tisim.solve_transport_kernel(beta_hat, "trapezoid")  # noqa: E731
    supplied = transport_loop(beta, source=Supplied(solver)).run(200)
    assert np.array_equal(swept.final_u, supplied.final_u)
    assert np.array_equal(swept.final_lambda_hat, supplied.final_lambda_hat)


def test_perturbed_kernel_with_eps_zero_is_the_fd_loop_and_eps_moves_it():
    beta = chebyshev_beta(NX, [2.8, 3.1])
    fd = transport_loop(beta, source="fd").run(200)
    zero = transport_loop(beta, source=Perturbed(FdSweep(), eps=0.0)).run(200)
    assert np.array_equal(fd.final_u, zero.final_u)
    moved = transport_loop(beta, source=Perturbed(FdSweep(), eps=0.05)).run(200)
    assert not np.array_equal(fd.final_u, moved.final_u)
    loop = transport_loop(beta, source=Perturbed(FdSweep(), eps=0.05))
    kernels = loop.source_kernels(np.ones((2, NX)), np.arange(2))
    np.testing.assert_allclose(kernels, 1.05 * tisim.solve_transport_kernel(np.ones((2, NX)), "trapezoid"))


def test_a_perturbed_kernel_is_the_kernel_it_says():
    """k_hat = k_fd + eps ||k_fd||_inf phi (a shape per plant) and (1 + eps) k_fd (relative), against the
    same kernels from a Python callable."""
    beta = chebyshev_beta(NX, [2.8, 3.1])
    phi = np.random.default_rng(3).normal(size=(2, NX))
    eps = np.array([0.05, 0.08])
    for relative in (False, True):
        source = Perturbed(FdSweep(), eps=eps, phi=None if relative else phi, relative=np.full(2, relative))
        logs = transport_loop(beta, source=source).run(300)

        def kernels(beta_hat, relative=relative):
            k = tisim.solve_transport_kernel(beta_hat, "trapezoid")
            if relative:
                return k + eps[:, None] * k
            return k + eps[:, None] * np.abs(k).max(axis=1, keepdims=True) * phi

        ref = transport_loop(beta, source=Supplied(kernels)).run(300)
        np.testing.assert_allclose(logs.final_u, ref.final_u, rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(logs.final_lambda_hat, ref.final_lambda_hat, rtol=1e-10, atol=1e-12)


def test_open_loop_is_pure_transport_when_beta_is_zero():
    """beta = 0, U = 0: u(x, t) = u0(x + t) (zero past the inlet); first-order upwind converges at rate ~1."""
    errors = []
    for nx in (41, 81, 161):
        x = np.linspace(0.0, 1.0, nx)
        u0 = np.exp(-40.0 * (x - 0.6) ** 2)
        dt = 0.5 / (nx - 1)
        steps = round(0.3 / dt)
        logs = ClosedLoop(Grid(nx, dt=dt, pde="transport"), np.zeros(nx), plant="transport", lambda_hat0=0.0, u0=u0,
                          gain=1.0, source=Open(), log_every=steps).run(steps)
        exact = np.exp(-40.0 * (x + 0.3 - 0.6) ** 2) * (x + 0.3 <= 1.0)
        errors.append(np.sqrt(np.mean((logs.final_u[0] - exact) ** 2)))
    rates = np.log2(np.array(errors[:-1]) / np.array(errors[1:]))
    assert np.all((rates > 0.7) & (rates < 1.2)), (errors, rates)


def test_gym_plant_with_the_exact_kernel_is_regulated_while_the_open_loop_grows():
    """PDEControlGym's TransportPDE1D settings (dx = 0.01, dt = 1e-4, beta = 5 cos(7.35 arccos x), u0 = 5)."""
    beta = chebyshev_beta(101, 7.35)
    kwargs = dict(dt=1e-4, rule="first_order", u0=5.0, log_every=10000)
    exact = transport_loop(beta, source="exact", **kwargs).run(50000)
    opened = transport_loop(beta, source="open", **kwargs).run(30000)
    u = exact.series("u_l2")[:, 0]
    assert u[-1] < 0.01 * u[0]
    np.testing.assert_allclose(opened.series("u_l2")[1:, 0], [3.77, 11.82, 30.03], rtol=2e-3)


def test_f32_follows_f64(reinit):
    beta = chebyshev_beta(NX, [2.9])
    f64 = transport_loop(beta, source="fd").run(300)
    reinit(arch=ARCH, precision="f32")
    f32 = transport_loop(beta, source="fd").run(300)
    assert f32.final_u.dtype == np.float32
    np.testing.assert_allclose(f32.final_u, f64.final_u, rtol=2e-4, atol=2e-5)


def test_a_diverging_plant_stops_alone():
    beta = chebyshev_beta(NX, [3.0, 3.0])
    loop = transport_loop(beta, source="fd", gain=1.0, u0=np.stack([np.ones(NX), np.full(NX, 1e7)]),
                          divergence_bound=1e6, log_every=10)
    logs = loop.run(100)
    assert logs.diverged.tolist() == [False, True]
    assert np.isfinite(logs.final_u[0]).all() and logs.diverged_time[1] == pytest.approx(2e-3)


def test_source_arguments_beside_source_are_refused():
    beta = chebyshev_beta(NX, [3.0])
    for extra in ({"update_every": 2}, {"store_kernels": True}, {"kernel_function": np.zeros},
                  {"lambda_hat_range": (np.zeros(NX), np.ones(NX))}):
        with pytest.raises(tisim.errors.InputError, match=f"{next(iter(extra))} has no effect beside source="):
            transport_loop(beta, source=Fixed("exact"), **extra)


def test_scenarios_name_the_class_and_take_its_defaults():


    config = resolve("transport")
    assert config["plant"]["pde"] == "transport" and config["grid"]["dt"] == 5e-4
    assert config["kernel"]["scheme"] == "trapezoid" and config["plant"]["lambda"]["amplitude"] == 5.0
    assert resolve("seed")["plant"]["pde"] == "reaction_diffusion"  # the default class, its own defaults
    assert resolve({"plant": {"pde": "transport"}, "grid": {"dt": 1e-3}})["grid"]["dt"] == 1e-3  # the user's wins
    with pytest.raises(ScenarioError, match="plant.pde must be one of"):
        resolve({"plant": {"pde": "wave"}})
    with pytest.raises(ScenarioError, match="kernel.scheme"):
        resolve({"plant": {"pde": "transport"}, "kernel": {"scheme": "seed"}})  # reaction-diffusion's rule
    with pytest.raises(ScenarioError, match="upwind CFL"):
        resolve({"plant": {"pde": "transport"}, "grid": {"dt": 0.02}})


def test_a_scenario_runs_end_to_end_for_the_transport_class():
    result = tisim.simulate("transport-gym", grid={"nx": 21, "dt": 1e-3, "t_end": 1.0})
    assert result.summary["config"]["plant"]["pde"] == "transport"
    assert result.logs.series("u_l2")[-1, 0] < 0.5 * result.logs.series("u_l2")[0, 0]
    assert result.summary["memory_per_plant_bytes"] < ClosedLoop(
        Grid(21, dt=1e-3), np.zeros(21), source="exact").memory_per_plant_bytes(1000)  # (N,) kernels, not (N, N)


def test_the_grid_bound_is_the_classs():
    Grid(101, dt=0.01, pde="transport")  # dt = dx: CFL 1
    with pytest.raises(ValueError, match="upwind CFL"):
        Grid(101, dt=0.011, pde="transport")
    with pytest.raises(ValueError, match="FTCS"):
        Grid(101, dt=1e-4)
    with pytest.raises(ValueError, match="pde must be one of"):
        Grid(101, pde="wave")


def test_the_adaptive_loop_regulates_the_benchmark_plants_with_a_small_transient():
    """beta = 5 cos(gamma arccos x), gamma in [2.7, 3.2], from beta_hat = 1, u0 = 1 (dx = 0.01, dt = 5e-4),
    the transport scenario's gain 2.5 and projection 2.5: peak below 10 ||u(0)||, ||u(12)|| and ||u(30)||
    below 1% (docs/math.md, section 8.3); the spec's gain 5 with the bound 10 blows up."""
    config = resolve("transport")
    gain, bar = config["adaptation"]["gain"], config["adaptation"]["lambda_bar"]
    beta = chebyshev_beta(101, [2.7, 2.85, 3.0, 3.2])
    logs = transport_loop(beta, dt=5e-4, source="fd", gain=gain, lambda_bar=bar, log_every=200).run(60000)
    u = logs.series("u_l2")
    assert not logs.diverged.any()
    assert (u.max(axis=0) < 10 * u[0]).all(), u.max(axis=0) / u[0]
    assert (u[np.searchsorted(logs.time, 12.0)] < 0.01 * u[0]).all()
    assert (u[-1] < 0.01 * u[0]).all()
    loose = transport_loop(beta, dt=5e-4, source="fd", gain=5.0, lambda_bar=10.0, log_every=200,
                           divergence_bound=1e6).run(20000)
    assert loose.diverged.all()  # the large gain without a tight bound: the instability of section 8.3


@pytest.mark.parametrize("pde", ["transport", "reaction_diffusion"])
@pytest.mark.parametrize("chunk", [1, 7, 400])  # below DIRECT_STEPS_BELOW: plant by plant; above: in the lanes
def test_the_stop_step_is_the_first_step_a_free_run_passes_the_bound(pde, chunk):
    """The divergence threshold itself, not a window: a free run's peak max |u| after each step, and a
    bound between two of them; the stopped run stops exactly at the first step past it."""
    nx, steps = 21, 400
    # constant beta = 3 > 1: an unstable mode e^{2.82 t}; lambda = 40 > pi^2: e^{30 t}
    lam, dt = (np.full(nx, 3.0), 1e-2) if pde == "transport" else (np.full(nx, 40.0), 1e-3)

    def start(bound):
        return ClosedLoop(Grid(nx, dt=dt, pde=pde), lam, plant=pde, source="open", u0=1.0, lambda_hat0=0.0,
                          divergence_bound=bound).start()

    free = start(1e300)
    peaks = []
    for _ in range(steps):
        free.advance(1)
        peaks.append(np.abs(free.u[0]).max())
    peaks = np.array(peaks)
    assert peaks[-1] > 100 * peaks[0]  # the open loop grows
    first = int(np.argmax(peaks > 10.0 * peaks[0]))
    bound = 0.5 * (peaks[first - 1] + peaks[first]) if peaks[first - 1] < peaks[first] else peaks[first] * 0.999
    bound = max(bound, peaks[:first].max() * (1 + 1e-9))
    expected = int(np.argmax(peaks > bound)) + 1  # steps are counted from 1
    stopped, first_seen = start(bound), None
    while stopped.step < steps:
        stopped.advance(min(chunk, steps - stopped.step))
        if stopped.stopped[0] and first_seen is None:
            first_seen = stopped.step
    assert first_seen == -(-expected // chunk) * chunk  # flagged by the chunk holding the expected step
    np.testing.assert_array_equal(np.abs(stopped.u[0]).max(), peaks[expected - 1])  # and stopped at that step
    logs = ClosedLoop(Grid(nx, dt=dt, pde=pde), lam, plant=pde, source="open", u0=1.0, lambda_hat0=0.0,
                      divergence_bound=bound, log_every=chunk).run(steps, chunk_steps=chunk)
    assert logs.diverged[0] and logs.diverged_time[0] == pytest.approx(expected * dt, rel=1e-12)
