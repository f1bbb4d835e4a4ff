"""Gain-kernel solver against closed forms, convergence orders and an independent numpy sweep."""

import numpy as np
import pytest
from conftest import observed_orders

import tisim
from tisim.core.metrics import triangle_rel_l2
from tisim.testing import reference
from tisim.testing.validation import constant_kernel


def _error(c, nx, scheme):
    k = tisim.solve_kernel(np.full(nx, c), scheme=scheme)
    return float(triangle_rel_l2(k, constant_kernel(c, np.linspace(0, 1, nx))))


@pytest.mark.parametrize("c", [5.0, 25.0, 50.0, -20.0])
def test_constant_lambda_matches_closed_form_at_101(c):
    second = _error(c, 101, "second_order")
    seed = _error(c, 101, "seed")
    assert second < 5e-3, f"second_order rel L2 error {second:.2e} at N = 101, c = {c}"
    # first order: the error is about C dx with C between 1 and 4.3 for these c
    assert 0.5 / 100 < seed < 5.0 / 100, f"seed rel L2 error {seed:.2e} is not the first-order size at N = 101"
    assert second < seed / 10


@pytest.mark.parametrize("c", [25.0, -20.0])
def test_convergence_orders(c):
    sizes = [26, 51, 101, 201]  # dx halves each time
    second = [_error(c, n, "second_order") for n in sizes]
    seed = [_error(c, n, "seed") for n in sizes]
    rates_second, rates_seed = observed_orders(second), observed_orders(seed)
    assert rates_second.min() >= 1.9, f"second_order rates {rates_second}, errors {second}"
    assert np.all((rates_seed > 0.8) & (rates_seed < 1.2)), f"seed rates {rates_seed}, errors {seed}"


def test_seed_scheme_equals_python_loop_and_numpy():
    a = tisim.families.chebyshev(101, 9.0)
    k = tisim.solve_kernel(a, scheme="seed")
    scale = np.abs(k).max()
    assert np.abs(k - reference.kernel_python_loop(a)).max() <= 1e-13 * scale
    assert np.abs(k - reference.kernel_numpy(a, "seed")).max() <= 1e-13 * scale


def test_second_order_equals_numpy_and_seed_scales():
    a = tisim.families.chebyshev(101, 9.0)
    k = tisim.solve_kernel(a)
    assert np.abs(k - reference.kernel_numpy(a, "second_order")).max() <= 1e-13 * np.abs(k).max()
    # docs/math.md, section 2: k(1,1) = -1/2 int lambda = -13.75, max |k| about 68.5 near y = 0.265
    assert k[-1, -1] == pytest.approx(-13.75, rel=2e-3)
    row = np.abs(k[-1])
    assert row.max() == pytest.approx(68.5, rel=0.01)
    assert abs(np.argmax(row) / 100 - 0.265) <= 0.02


def test_upper_triangle_is_zero_and_boundary_condition():
    k = tisim.solve_kernel(tisim.families.chebyshev(51, 9.0))
    assert np.all(np.triu(k, 1) == 0)
    assert np.all(k[:, 0] == 0)


def test_batch_equals_each_plant_alone():
    g = np.array([8.5, 9.0, 9.5, 8.7])
    lam = tisim.families.chebyshev(101, g)
    batch = tisim.solve_kernel(lam)
    assert batch.shape == (4, 101, 101)
    for b in range(4):
        np.testing.assert_array_equal(batch[b], tisim.solve_kernel(lam[b]))
    # large batches take the parallel path; it must agree too
    big = np.repeat(lam, 16, axis=0)
    np.testing.assert_array_equal(tisim.solve_kernel(big)[::16], batch)


def test_f32_close_to_f64(reinit):
    lam = tisim.families.chebyshev(101, 9.0)
    k64 = tisim.solve_kernel(lam)
    reinit(arch="cpu", precision="f32")
    k32 = tisim.solve_kernel(lam)
    assert k32.dtype == np.float32
    assert float(triangle_rel_l2(k32.astype(np.float64), k64)) < 1e-5


def test_debug_mode_bounds_checked(reinit):
    """Taichi's debug mode checks every index: the sweep must stay inside its arrays."""
    lam = tisim.families.chebyshev(11, np.array([8.5, 9.5]))
    plain = {scheme: (tisim.solve_kernel(lam, scheme=scheme), tisim.solve_kernel_boundary(np.repeat(lam, 40, axis=0), scheme))
             for scheme in tisim.SCHEMES}
    reinit(arch="cpu", precision="f64", debug=True)  # an index out of bounds now raises
    for scheme in tisim.SCHEMES:
        np.testing.assert_array_equal(tisim.solve_kernel(lam, scheme=scheme), plain[scheme][0])
        np.testing.assert_array_equal(tisim.solve_kernel_boundary(np.repeat(lam, 40, axis=0), scheme), plain[scheme][1])


@pytest.mark.parametrize(
    ("value", "message"),
    [
        (np.array([1.0, np.nan, 2.0, 3.0]), "finite"),
        (np.array([1.0, np.inf, 2.0, 3.0]), "finite"),
        (np.ones((2, 3, 4)), "shape"),
        (np.ones(2), "N >= 3"),
        (np.ones((0, 5)), "empty"),
        (np.ones(5, dtype=complex), "real"),
        (np.array(["a", "b", "c"]), "real"),
        (np.ones(5, dtype=bool), "real"),
    ],
)
def test_bad_lambda_refused(value, message):
    with pytest.raises(ValueError, match=message):
        tisim.solve_kernel(value)


def test_unknown_scheme_refused():
    with pytest.raises(ValueError, match="second_order"):
        tisim.solve_kernel(np.ones(5), scheme="third_order")


@pytest.mark.parametrize("scheme", ["seed", "second_order"])
def test_boundary_row_equals_last_row_of_full_solve(scheme):
    lam = tisim.families.chebyshev(101, np.linspace(8.5, 9.5, 40))
    np.testing.assert_array_equal(tisim.solve_kernel_boundary(lam, scheme), tisim.solve_kernel(lam, scheme)[:, -1, :])
    np.testing.assert_array_equal(tisim.solve_kernel_boundary(lam[3], scheme), tisim.solve_kernel(lam[3], scheme)[-1])


def test_fast_launcher_gives_taichi_own_results_and_a_fallback_is_reported(monkeypatch):
    """The captured launch fills Taichi's context itself: it must give what Taichi's own call gives,
    and when Taichi's internals are missing the launcher must say so and still be right."""
    from tisim.core import launch
    from tisim.core.kernel import SCHEMES, _solve_kernels

    lam = tisim.families.chebyshev(31, np.linspace(8.5, 9.5, 40))  # parallel variant (B >= 32)
    variants = _solve_kernels(SCHEMES["second_order"], False, np.dtype(np.float64), np.dtype(np.float64), zeros=False)  # solve_kernel's
    fast = tisim.solve_kernel(lam)
    fast_again = tisim.solve_kernel(lam[::-1].copy())
    assert variants.parallel.fast  # the second call went through the captured path
    own = np.zeros(40 * 31 * 31)  # as solve_kernel makes it: zeroed, the kernel writes the triangle
    variants.parallel._kernel(lam, own)  # Taichi's own call of the same kernel
    np.testing.assert_array_equal(own.reshape(40, 31, 31), fast)
    np.testing.assert_array_equal(tisim.solve_kernel(lam[::-1].copy()), fast_again)

    fresh = launch.Launcher(variants.parallel._kernel)
    monkeypatch.setattr(launch, "_impl", None)  # a Taichi without the internals
    out = np.zeros_like(own)
    with pytest.warns(RuntimeWarning, match="fast kernel launcher is off"):
        fresh(lam, out)
    assert not fresh.fast
    out2 = np.zeros_like(own)
    fresh(lam, out2)  # the normal path from now on, still right
    np.testing.assert_array_equal(out2.reshape(40, 31, 31), fast)


def test_the_launchers_data_address_is_numpys_for_every_kind_of_array():
    """data_address (the launcher's 0.35 us read of an array's address) is ``ctypes.data`` for plain,
    offset, read-only, empty and scalar arrays, and a read-only lambda_hat (which the buffer protocol
    refuses to export writable) is solved like a writable one."""
    from tisim.core.launch import data_address

    base = np.arange(24.0).reshape(4, 6)
    frozen = base.copy()
    frozen.flags.writeable = False
    for array in (base, base[1:], base[2], frozen, np.zeros(0), np.zeros(()), np.frombuffer(b"12345678")):
        assert data_address(array) == array.ctypes.data
    lam = tisim.families.chebyshev(31, np.array([9.0, 8.6]))
    readonly = lam.copy()
    readonly.flags.writeable = False
    for _ in range(2):  # the second call takes the captured launch
        np.testing.assert_array_equal(tisim.solve_kernel(readonly), tisim.solve_kernel(lam))
        np.testing.assert_array_equal(tisim.solve_kernel(readonly[1]), tisim.solve_kernel(lam[1]))


def test_a_launcher_keeping_its_arguments_sets_only_the_arrays_that_changed():
    """keep_arguments (the loop's chunk kernel): the same array object again is not set again, and
    still read anew (its values changed in place); another array object, or a new one made after the
    first died (possibly at its address), is set; the results are those of a launcher that sets all."""
    import taichi as ti

    from tisim.core import launch
    from tisim.core.kernel import SCHEMES, _make_solve_kernels

    kernel = _make_solve_kernels(SCHEMES["second_order"], False, ti.f64, direct=True, zeros=True).serial._kernel
    kept, plain = launch.Launcher(kernel, keep_arguments=True), launch.Launcher(kernel)
    lam = tisim.families.chebyshev(31, np.array([9.0, 8.7]))
    out_kept, out_plain = np.zeros(2 * 31 * 31), np.zeros(2 * 31 * 31)
    kept(lam, out_kept)  # compiles (Taichi's own call), captures the context
    kept(lam, out_kept)  # the first fast call: sets both
    sets = []

    class Counting:  # the context, counting the arguments set
        def __init__(self, context):
            self.context = context

        def set_arg_external_array_with_shape(self, *args):
            sets.append(args[0])
            self.context.set_arg_external_array_with_shape(*args)

        def __getattr__(self, name):
            return getattr(self.context, name)

    generation, context, compiled, prog, dims = kept._entry
    kept._entry = (generation, Counting(context), compiled, prog, dims)
    expected = tisim.solve_kernel(lam).reshape(-1)
    np.testing.assert_array_equal(out_kept, expected)
    lam[:] = tisim.families.chebyshev(31, np.array([8.6, 9.4]))  # the same objects, new values
    kept(lam, out_kept)
    assert sets == []
    np.testing.assert_array_equal(out_kept, tisim.solve_kernel(lam).reshape(-1))
    other = lam[::-1].copy()  # another lambda_hat object: set, the output not
    kept(other, out_kept)
    assert sets == [(0,)]
    plain(other, out_plain)
    np.testing.assert_array_equal(out_kept, out_plain)
    del other
    sets.clear()
    again = tisim.families.chebyshev(31, np.array([9.2, 8.9]))  # made after the other died
    kept(again, out_kept)
    assert sets == [(0,)]
    np.testing.assert_array_equal(out_kept, tisim.solve_kernel(again).reshape(-1))
    sets.clear()
    kept(again, np.zeros(2 * 31 * 31))  # another output object: set
    assert sets == [(1,)]
    again.shape = (1, 62)  # the same object, reshaped in place (one plant on 62 points): set
    sets.clear()
    wide = np.zeros(62 * 62)
    kept(again, wide)
    assert sets == [(0,), (1,)]
    np.testing.assert_array_equal(wide, tisim.solve_kernel(again[0]).reshape(-1))
    again.shape = (2, 31)
    plain(again, out_plain)  # a launcher that does not keep them sets every argument every call
    plain._entry = (*plain._entry[:1], Counting(plain._entry[1]), *plain._entry[2:])
    sets.clear()
    plain(again, out_plain)
    assert sets == [(0,), (1,)]


@pytest.mark.parametrize("scheme", ["seed", "second_order"])
def test_packed_float32_and_out_buffer_are_the_same_sweep(scheme):
    """triangle=True is the full solve's lower triangle row by row (the store's layout), float32 is its
    rounding, and out= is written whole (a reused buffer full of other values) and returned."""
    from tisim.data.store import pack_triangle

    for batch in (1, 3, 40):  # the serial and the parallel kernels
        lam = tisim.families.chebyshev(41, np.linspace(8.5, 9.5, batch))
        full = reference.kernel_numpy(lam, scheme)
        k = tisim.solve_kernel(lam, scheme)
        assert np.abs(k - full).max() <= 1e-13 * np.abs(full).max()
        packed = tisim.solve_kernel(lam, scheme, triangle=True)
        assert packed.shape == (batch, 41 * 42 // 2)
        np.testing.assert_array_equal(packed, pack_triangle(k))
        np.testing.assert_array_equal(tisim.solve_kernel(lam, scheme, triangle=True, dtype="float32"),
                                      pack_triangle(k).astype(np.float32))
        for triangle, shape in ((False, k.shape), (True, packed.shape)):
            out = np.full(shape, np.nan, dtype=np.float32)
            assert tisim.solve_kernel(lam, scheme, triangle=triangle, out=out) is out
            np.testing.assert_array_equal(out, (packed if triangle else k).astype(np.float32))
    one = tisim.families.chebyshev(41, 9.0)
    out = np.full((41, 41), 3.0)
    tisim.solve_kernel(one, scheme, out=out)
    np.testing.assert_array_equal(out, tisim.solve_kernel(one, scheme))  # zeros above the diagonal written


def test_bad_out_and_dtype_refused():
    lam = tisim.families.chebyshev(21, np.linspace(8.5, 9.5, 3))
    with pytest.raises(ValueError, match=r"out must be .* shape \(3, 231\) \(the packed triangle\), got shape \(3, 21, 21\)"):
        tisim.solve_kernel(lam, triangle=True, out=np.empty((3, 21, 21)))
    with pytest.raises(ValueError, match="C-contiguous"):
        tisim.solve_kernel(lam, out=np.empty((3, 21, 42))[:, :, ::2])
    with pytest.raises(ValueError, match="out has dtype int64"):
        tisim.solve_kernel(lam, out=np.empty((3, 21, 21), dtype=np.int64))
    with pytest.raises(ValueError, match="out has dtype float64, expected float32"):
        tisim.solve_kernel(lam, out=np.empty((3, 21, 21)), dtype="float32")
    for dtype in ("float16", "bogus", np.int32):
        with pytest.raises(ValueError, match="dtype must be one of"):
            tisim.solve_kernel(lam, dtype=dtype)


def test_float32_output_that_overflows_is_refused():
    """A kernel finite in float64 but beyond float32's range is refused, not returned as inf."""
    lam = np.full(101, 1.5e4)  # max |k| about 1e50: finite in float64
    assert np.isfinite(tisim.solve_kernel(lam)).all()
    with pytest.raises(tisim.errors.NonFiniteError, match="plant 0"):
        tisim.solve_kernel(lam, dtype="float32", triangle=True)


def test_small_memory_checks_read_nothing(monkeypatch):
    """A solve too small to matter does not read the available memory (it cost more than the solve);
    a large one still does."""
    from tisim.core import resources

    calls = []
    monkeypatch.setattr(resources, "available_memory_bytes", lambda: calls.append(1) or 2**40)
    tisim.solve_kernel(tisim.families.chebyshev(101, 9.0))
    assert calls == []
    resources.require_memory(resources.UNCHECKED_BELOW_BYTES, "a large solve", "solve fewer")
    assert calls == [1]
