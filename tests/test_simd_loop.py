"""The loop's layouts against each other, bit for bit: one plant per group (lanes = 1), groups of 8
(f64) or 16 (f32) plants across vector lanes, and CUDA's component-major layout run on this arch.

Every layout does the same operations in the same order per plant (fast_math off; Taichi's vector
operations are elementwise), so every array a run returns must be equal, NaNs included: final
states, logs, fields, divergence flags and times; for every kernel mode (swept, periodic, read,
perturbed, absent).
"""

import numpy as np
import pytest
from conftest import ARCH

import tisim
from tisim.core.backend import runtime
from tisim.loop import group
from tisim.loop.closed_loop import ClosedLoop, Perturbation
from tisim.loop.plants import plant_class
from tisim.loop.scenario import resolve
from tisim.loop.simulate import build_loop, l2_norm
from tisim.testing import reference


def _assert_same(a, b, what=""):
    for name in ("final_u", "final_lambda_hat", "scalars", "u", "lambda_hat", "diverged", "diverged_time",
                 "kernel_failed"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=f"{what} {name}")


def _loop(nx, batch, scheme, quadrature, *, dt=1e-4, **options):
    lam = tisim.families.chebyshev(nx, np.linspace(8.5, 9.5, batch))
    u0 = 20.0 * np.sin(np.linspace(0, 1, nx) * 2.0) + 5.0
    return ClosedLoop(tisim.Grid(nx, dt=dt), lam, lambda_hat0=25.0, u0=u0, gain=50.0, scheme=scheme,
                      quadrature=quadrature, log_every=25, **options)


@pytest.mark.parametrize(("scheme", "quadrature"), [("seed", "seed"), ("second_order", "trapezoid"),
                                                    ("seed", "trapezoid"), ("second_order", "seed")])
@pytest.mark.parametrize("nx", [3, 4, 5, 8, 9, 17, 22, 23])
def test_groups_of_eight_equal_one_plant_per_group_bitwise(nx, scheme, quadrature):
    """Every N mod 2 (the row slots) and mod 8; 11 plants: a full group of 8 and a padded one."""
    loop = _loop(nx, 11, scheme, quadrature, field_plants=5)
    _assert_same(loop.run(150, chunk_steps=70, lanes=1), loop.run(150, chunk_steps=70))


@pytest.mark.parametrize("precision", ["f64", "f32"])
def test_both_precisions_and_partial_groups(reinit, precision):
    """f64 groups of 8 and f32 groups of 16 (on the CPU), batches that fill none, one or several groups."""
    reinit(arch=ARCH, precision=precision)
    for batch in (1, 3, 16, 19, 40):
        loop = _loop(23, batch, "second_order", "trapezoid", lambda_bar=30.0, field_plants=min(batch, 7))
        single = loop.run(120, chunk_steps=50, lanes=1)
        grouped = loop.run(120, chunk_steps=50)
        assert grouped.final_u.dtype == np.dtype(precision.replace("f", "float"))
        _assert_same(single, grouped)


def _sources(nx, batch):
    """A loop per kernel mode: (name, options)."""
    x = np.linspace(0, 1, nx)
    phi = np.repeat(np.tril(np.outer(x, np.cos(0.5 * np.pi * x)))[None], batch, axis=0)
    relative = np.arange(batch) % 2 == 0
    return [("swept", {}), ("periodic", {"update_every": 3}), ("frozen", {"source": "frozen"}),
            ("exact", {"source": "exact"}), ("open", {"source": "open"}),
            ("neural", {"source": "neural", "kernel_function": tisim.solve_kernel, "update_every": 4}),
            ("perturbed", {"perturbation": Perturbation(eps=np.linspace(-0.2, 0.3, batch), relative=relative,
                                                        fields=phi)})]


@pytest.mark.parametrize("layout", ["lanes1", "gpu"])
def test_every_kernel_mode_gives_the_same_bits_in_every_layout(layout):
    """Each kernel mode in groups of 8, one plant per group, and CUDA's layout (component-major field,
    one plant per thread) run on this arch: the same kernels through the other index and level order."""
    options = {"lanes": 1} if layout == "lanes1" else {"layout": "gpu"}
    for name, source in _sources(23, 10):
        loop = _loop(23, 10, "seed", "trapezoid", field_plants=3, **source)
        _assert_same(loop.run(90, chunk_steps=40), loop.run(90, chunk_steps=40, **options), name)


def test_groups_match_the_independent_numpy_loop():
    nx, steps, dt = 21, 300, 1e-4
    loop = _loop(nx, 3, "seed", "seed")
    logs = loop.run(steps, chunk_steps=70)
    for b in range(3):
        u_ref, a_ref = reference.closed_loop_numpy(loop.lam[b], np.full(nx, 25.0), loop.u0[b], gain=50.0, dt=dt,
                                                   steps=steps, scheme="seed", quadrature="seed")
        np.testing.assert_allclose(logs.final_u[b], u_ref, rtol=1e-9, atol=1e-11)
        np.testing.assert_allclose(logs.final_lambda_hat[b], a_ref, rtol=1e-9, atol=1e-9)


def test_seed_figures_in_a_group_of_eight():
    """The seed plant as lane 0 of a group of 8 (the CPU's batch layout): the README's digits."""
    config = resolve("seed")
    loop, lam, _ = build_loop(config)
    logs = loop.run(50000, lanes=8)
    assert l2_norm(logs.final_u)[0] == pytest.approx(7.763e-4, abs=5e-8)
    assert l2_norm(lam - logs.final_lambda_hat)[0] == pytest.approx(28.13, abs=5e-3)


def test_a_plant_in_a_group_is_the_plant_alone():
    """Group-mates and padding do not touch a plant: each of 9 plants alone (a group with 7 empty lanes)."""
    loop = _loop(31, 9, "seed", "seed", dt=5e-5)
    together = loop.run(200)
    for b in (0, 5, 8):
        alone = ClosedLoop(loop.grid, loop.lam[b], lambda_hat0=25.0, u0=loop.u0[b], gain=50.0, scheme="seed",
                           quadrature="seed", log_every=25)
        single = alone.run(200, lanes=8)
        np.testing.assert_array_equal(together.final_u[b], single.final_u[0])
        np.testing.assert_array_equal(together.scalars[:, b], single.scalars[:, 0])


def test_a_diverging_plant_stops_alone_in_its_group():
    """A plant that blows up mid-chunk is stopped with the state and time it has alone; its group-mates
    (and the next chunk, where it comes back as a zero lane) run on unchanged."""
    nx = 21
    good = tisim.families.chebyshev(nx, np.linspace(8.6, 9.4, 10))
    lam = good.copy()
    lam[3] = 3000.0
    loop = ClosedLoop(tisim.Grid(nx, dt=1e-4), lam, divergence_bound=1e6, log_every=20)
    plant = loop.run(400, chunk_steps=150, lanes=1)
    lanes = loop.run(400, chunk_steps=150)
    assert lanes.diverged.tolist() == [b == 3 for b in range(10)]
    assert 0 < lanes.diverged_time[3] < 0.015
    _assert_same(plant, lanes)
    healthy = ClosedLoop(tisim.Grid(nx, dt=1e-4), good, divergence_bound=1e6, log_every=20).run(400, chunk_steps=150)
    others = [b for b in range(10) if b != 3]
    np.testing.assert_array_equal(lanes.final_u[others], healthy.final_u[others])
    assert np.isnan(lanes.series("u_l2")[-1, 3]) and np.isfinite(lanes.series("u_l2")[-1, others]).all()


def test_the_lane_field_grows_and_old_loops_still_run():
    small = _loop(9, 5, "seed", "seed")
    before = small.run(50)
    width = group.group_lanes(runtime().precision, runtime().arch, 5)
    components = plant_class("reaction_diffusion").components
    nodes = group.lane_field("nodes", runtime().precision, width, 1, components)[1]
    big = _loop(9, width * (nodes // 9) + width, "seed", "seed")  # one group more than the field holds
    grown = big.run(20)
    assert group.lane_field("nodes", runtime().precision, width, 1, components)[1] > nodes
    first = ClosedLoop(big.grid, big.lam[:5], lambda_hat0=25.0, u0=big.u0[:5], gain=50.0, scheme="seed",
                       quadrature="seed", log_every=25).run(20)  # its first plants, alone in the old field
    np.testing.assert_array_equal(grown.final_u[:5], first.final_u)
    _assert_same(before, small.run(50))


def test_debug_mode_bounds_checks_pass_and_change_nothing(reinit):
    loop_args = (10, 11, "second_order", "trapezoid")
    plain = [_loop(*loop_args, **source).run(40) for _, source in _sources(10, 11)]
    reinit(arch=ARCH, precision="f64", debug=True)  # Taichi checks every field and ndarray index
    for (name, source), before in zip(_sources(10, 11), plain, strict=True):
        _assert_same(before, _loop(*loop_args, **source).run(40), name)


def test_plants_per_group():
    assert group.group_lanes("f64", "cpu", 1000) == 8 and group.group_lanes("f32", "cpu", 1000) == 16
    assert group.group_lanes("f64", "cpu", 1) == 1  # a plant alone: no idle lanes
    assert group.group_lanes("f64", "cuda", 1000) == 1  # one plant per thread
    with pytest.raises(ValueError, match="layout"):
        group.ChunkKernel(None, 8, "swept", layout="vector")
    with pytest.raises(ValueError, match="mode"):
        group.ChunkKernel(None, 8, "sideways")


def test_persistent_stepping_with_boundary_inputs_is_the_same_in_every_layout():
    """LoopState (the RL environment's stepping: no logs, a residual added to each plant's U, resets)
    gives the same bits in groups of 8, one plant per group and CUDA's layout, a diverging plant and
    a reset included."""
    nx = 21
    lam = tisim.families.chebyshev(nx, np.linspace(8.6, 9.4, 11))
    lam[4] = 3000.0
    states = {}
    for name, layout in (("lanes8", {}), ("lanes1", {"lanes": 1}), ("gpu", {"layout": "gpu"})):
        state = ClosedLoop(tisim.Grid(nx, dt=1e-4), lam, divergence_bound=1e6).start(**layout)
        history = []
        for call in range(6):
            state.inputs[:] = np.sin(np.arange(11) + call)  # a new residual per call, in place
            state.advance(37)
            if call == 3:
                state.reset_plants([1, 4], lam=tisim.families.chebyshev(nx, np.array([9.0, 9.1])))
            history.append((state.u.copy(), state.lambda_hat.copy(), state.stopped.copy()))
        states[name] = history
    assert states["lanes8"][2][2][4] and not states["lanes8"][2][2][3]  # plant 4 stopped before its reset
    for other in ("lanes1", "gpu"):
        for (u_a, lh_a, s_a), (u_b, lh_b, s_b) in zip(states["lanes8"], states[other], strict=True):
            np.testing.assert_array_equal(u_a, u_b)
            np.testing.assert_array_equal(lh_a, lh_b)
            np.testing.assert_array_equal(s_a, s_b)


def test_an_open_loop_in_short_chunks_is_the_same_on_its_own_state():
    """Without a kernel, chunks of fewer than DIRECT_STEPS_BELOW steps run plant by plant on the state
    itself (not in the lanes): one step at a time gives the bits of the whole run in one launch, a
    boundary input, a diverging plant and a NaN input (found by the sum |u|, not the max) included."""
    from tisim.loop.step import DIRECT_STEPS_BELOW

    nx = 21
    lam = tisim.families.chebyshev(nx, np.linspace(8.6, 9.4, 11))
    lam[4] = 3000.0
    states = []
    for chunk in (1, 3 * DIRECT_STEPS_BELOW):
        state = ClosedLoop(tisim.Grid(nx, dt=1e-4), lam, source="open", divergence_bound=1e6).start()
        state.inputs[:] = np.linspace(-2.0, 2.0, 11)
        state.inputs[6] = np.nan  # stopped at its first step, its interior still finite
        for _ in range(72 // chunk):
            state.advance(chunk)
        states.append((state.u.copy(), state.stopped.copy()))
    assert states[0][1][4] and states[0][1][6] and not states[0][1][3]
    assert np.isfinite(states[0][0][6, :-1]).all() and np.isnan(states[0][0][6, -1])
    for a, b in zip(*states, strict=True):
        np.testing.assert_array_equal(a, b)
