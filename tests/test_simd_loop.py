"""The SIMD path of the closed loop (plants across vector lanes) against the plant-per-thread path, bit for bit.

Both paths do the same operations in the same order per plant (fast_math off), so every array a
run returns must be equal, NaNs included: final states, logs, fields, divergence flags and times.
"""

import numpy as np
import pytest
from conftest import ARCH

import tisim
from tisim.core.backend import runtime
from tisim.loop import simd
from tisim.loop.closed_loop import ClosedLoop
from tisim.loop.kernels import loop_kernel
from tisim.loop.state import RunState
from tisim.testing import reference


def _run(path, monkeypatch, loop, steps, **options):
    monkeypatch.setenv("TISIM_LOOP", path)
    return loop.run(steps, **options)


def _assert_same(a, b):
    for name in ("final_u", "final_lambda_hat", "scalars", "u", "lambda_hat", "diverged", "diverged_time"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)


def _loop(nx, batch, scheme, quadrature, *, dt=1e-4, **options):
    lam = tisim.families.chebyshev(nx, np.linspace(8.5, 9.5, batch))
    u0 = 20.0 * np.sin(np.linspace(0, 1, nx) * 2.0) + 5.0
    return ClosedLoop(tisim.Grid(nx, dt=dt), lam, lambda_hat0=25.0, u0=u0, gain=50.0, scheme=scheme,
                      quadrature=quadrature, log_every=25, **options)


@pytest.mark.parametrize(("scheme", "quadrature"), [("seed", "seed"), ("second_order", "trapezoid"),
                                                    ("seed", "trapezoid"), ("second_order", "seed")])
@pytest.mark.parametrize("nx", [3, 4, 5, 8, 9, 17, 22, 23])
def test_simd_path_equals_the_plant_path_bitwise(monkeypatch, nx, scheme, quadrature):
    """Every N mod 2 (the row slots), mod 3 and mod 8; 11 plants: a full group of 8 and a padded one."""
    loop = _loop(nx, 11, scheme, quadrature, field_plants=5)
    plant = _run("plant", monkeypatch, loop, 150, chunk_steps=70)
    lanes = _run("simd", monkeypatch, loop, 150, chunk_steps=70)
    _assert_same(plant, lanes)


@pytest.mark.parametrize("precision", ["f64", "f32"])
def test_both_precisions_and_partial_groups(monkeypatch, reinit, precision):
    """f64 groups of 8 and f32 groups of 16 (on the CPU), batches that fill none, one or several groups."""
    reinit(arch=ARCH, precision=precision)
    for batch in (1, 3, 16, 19, 40):
        loop = _loop(23, batch, "second_order", "trapezoid", lambda_bar=30.0, field_plants=min(batch, 7))
        plant = _run("plant", monkeypatch, loop, 120, chunk_steps=50)
        lanes = _run("simd", monkeypatch, loop, 120, chunk_steps=50)
        assert lanes.final_u.dtype == np.dtype(precision.replace("f", "float"))
        _assert_same(plant, lanes)


def test_simd_path_matches_the_independent_numpy_loop(monkeypatch):
    nx, steps, dt = 21, 300, 1e-4
    loop = _loop(nx, 3, "seed", "seed")
    logs = _run("simd", monkeypatch, loop, steps, chunk_steps=70)
    for b in range(3):
        u_ref, a_ref = reference.closed_loop_numpy(loop.lam[b], np.full(nx, 25.0), loop.u0[b], gain=50.0, dt=dt,
                                                   steps=steps, scheme="seed", quadrature="seed")
        np.testing.assert_allclose(logs.final_u[b], u_ref, rtol=1e-9, atol=1e-11)
        np.testing.assert_allclose(logs.final_lambda_hat[b], a_ref, rtol=1e-9, atol=1e-9)


def test_seed_figures_on_the_simd_path(monkeypatch):
    monkeypatch.setenv("TISIM_LOOP", "simd")
    summary = tisim.simulate("seed").summary
    assert summary["final_u_l2"][0] == pytest.approx(7.763e-4, rel=1e-3)
    assert summary["final_lambda_err_l2"][0] == pytest.approx(28.13, rel=1e-3)


def test_a_plant_in_a_group_is_the_plant_alone(monkeypatch):
    """Group-mates and padding do not touch a plant: each of 9 plants alone (a group with 7 empty lanes)."""
    loop = _loop(31, 9, "seed", "seed", dt=5e-5)
    together = _run("simd", monkeypatch, loop, 200)
    for b in (0, 5, 8):
        alone = ClosedLoop(loop.grid, loop.lam[b], lambda_hat0=25.0, u0=loop.u0[b], gain=50.0, scheme="seed",
                           quadrature="seed", log_every=25)
        single = _run("simd", monkeypatch, alone, 200)
        np.testing.assert_array_equal(together.final_u[b], single.final_u[0])
        np.testing.assert_array_equal(together.scalars[:, b], single.scalars[:, 0])


def test_a_diverging_plant_stops_alone_in_its_group(monkeypatch):
    """A plant that blows up mid-chunk is stopped with the other path's state and time; its group-mates
    (and the next chunk, where it comes back as a zero lane) run on unchanged."""
    nx = 21
    good = tisim.families.chebyshev(nx, np.linspace(8.6, 9.4, 10))
    lam = good.copy()
    lam[3] = 3000.0
    loop = ClosedLoop(tisim.Grid(nx, dt=1e-4), lam, divergence_bound=1e6, log_every=20)
    plant = _run("plant", monkeypatch, loop, 400, chunk_steps=150)
    lanes = _run("simd", monkeypatch, loop, 400, chunk_steps=150)
    assert lanes.diverged.tolist() == [b == 3 for b in range(10)]
    assert 0 < lanes.diverged_time[3] < 0.015
    _assert_same(plant, lanes)
    healthy = _run("simd", monkeypatch, ClosedLoop(tisim.Grid(nx, dt=1e-4), good, divergence_bound=1e6,
                                                   log_every=20), 400, chunk_steps=150)
    others = [b for b in range(10) if b != 3]
    np.testing.assert_array_equal(lanes.final_u[others], healthy.final_u[others])
    assert np.isnan(lanes.series("u_l2")[-1, 3]) and np.isfinite(lanes.series("u_l2")[-1, others]).all()


def test_the_lane_field_grows_and_old_loops_still_run(monkeypatch):
    small = _loop(9, 5, "seed", "seed")
    before = _run("simd", monkeypatch, small, 50)
    nodes = simd.lane_field(runtime().precision, simd.group_lanes("f64", runtime().arch), 1)[1]
    big = _loop(9, 8 * (nodes // 9) + 8, "seed", "seed")  # one group more than the field holds
    grown = _run("simd", monkeypatch, big, 20)
    assert simd.lane_field(runtime().precision, simd.group_lanes("f64", runtime().arch), 1)[1] > nodes
    np.testing.assert_array_equal(grown.final_u[:5], _run("plant", monkeypatch, big, 20).final_u[:5])
    _assert_same(before, _run("simd", monkeypatch, small, 50))


def test_debug_mode_bounds_checks_pass_and_change_nothing(monkeypatch, reinit):
    loop_args = (10, 11, "second_order", "trapezoid")
    plain = _run("simd", monkeypatch, _loop(*loop_args), 40)
    reinit(arch=ARCH, precision="f64", debug=True)  # Taichi checks every field and ndarray index
    _assert_same(plain, _run("simd", monkeypatch, _loop(*loop_args), 40))


def test_which_path_a_loop_takes(monkeypatch):
    monkeypatch.delenv("TISIM_LOOP", raising=False)
    assert simd.use_simd(False, 1000)
    assert not simd.use_simd(True, 1000)  # a stored kernel (update_every > 1, other backends, perturbed)
    assert simd.use_simd(False, 1) == (runtime().arch == "cuda")  # one plant: the scalar path on the CPU
    monkeypatch.setenv("TISIM_LOOP", "plant")
    assert not simd.use_simd(False, 1000)
    monkeypatch.setenv("TISIM_LOOP", "vector")
    with pytest.raises(ValueError, match="TISIM_LOOP"):
        simd.use_simd(False, 1000)


@pytest.mark.parametrize(("scheme", "quadrature"), [("seed", "seed"), ("second_order", "trapezoid")])
def test_the_cuda_layout_gives_the_same_bits(scheme, quadrature):
    """CUDA's layout (one plant per thread, component-major field) run on this arch: the same kernels
    through the other node index and level order must give the plant path's bits."""
    loop = _loop(23, 5, scheme, quadrature, field_plants=3)
    results = []
    for kernel in (loop_kernel(loop._scheme_id, loop._quadrature_id, False, runtime().precision),
                   simd.SimdLoopKernel(loop._scheme_id, loop._quadrature_id, layout="gpu")):
        state = RunState(loop, 150)
        state.set_chunk(0, 150, final=True)
        kernel(loop.batch, state.u, loop.lam, state.lambda_hat, state.work, state.lanes, state.fparams,
               state.iparams, state.status, state.log_scalars, state.log_u, state.log_lambda_hat, state.inputs)
        results.append(state)
    for name in ("u", "lambda_hat", "log_scalars", "log_u", "log_lambda_hat", "status"):
        np.testing.assert_array_equal(getattr(results[0], name), getattr(results[1], name), err_msg=name)


def test_persistent_stepping_with_boundary_inputs_is_the_same_on_both_paths(monkeypatch):
    """LoopState (the RL environment's stepping: no logs, a residual added to each plant's U, resets)
    on the SIMD path gives the plant path's bits, a diverging plant and a reset included."""
    nx = 21
    lam = tisim.families.chebyshev(nx, np.linspace(8.6, 9.4, 11))
    lam[4] = 3000.0
    states = {}
    for path in ("plant", "simd"):
        monkeypatch.setenv("TISIM_LOOP", path)
        state = ClosedLoop(tisim.Grid(nx, dt=1e-4), lam, divergence_bound=1e6).start()
        history = []
        for call in range(6):
            state.inputs[:] = np.sin(np.arange(11) + call)  # a new residual per call, in place
            state.advance(37)
            if call == 3:
                state.reset_plants([1, 4], lam=tisim.families.chebyshev(nx, np.array([9.0, 9.1])))
            history.append((state.u.copy(), state.lambda_hat.copy(), state.stopped.copy()))
        states[path] = history
    assert states["simd"][2][2][4] and not states["simd"][2][2][3]  # plant 4 stopped before its reset
    for (u_a, lh_a, s_a), (u_b, lh_b, s_b) in zip(states["plant"], states["simd"], strict=True):
        np.testing.assert_array_equal(u_a, u_b)
        np.testing.assert_array_equal(lh_a, lh_b)
        np.testing.assert_array_equal(s_a, s_b)
