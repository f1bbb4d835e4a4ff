"""The transport plant's gain kernel: closed forms, convergence orders, an independent numpy solve,
batches, vector lanes, float32, out= / dtype= and the refusals (tisim.core.transport)."""

import numpy as np
import pytest
import taichi as ti
from conftest import ARCH, observed_orders

import tisim
from tisim.core import resources
from tisim.core.transport import RULES, solve_transport_kernel, transport_start, transport_value
from tisim.errors import InputError, NonFiniteError, SizeError

SIZES = (51, 101, 201, 401)  # dx halves each time

#: kind -> (beta(x), the exact k(x)) (SPEC-transport, closed forms by Laplace transform: K = -B / (1 - B))
CLOSED_FORMS = {
    "constant": (lambda x: np.full_like(x, 3.0), lambda x: -3.0 * np.exp(3.0 * x)),  # b = 3
    "linear": (lambda x: 4.0 * x, lambda x: -2.0 * np.sinh(2.0 * x)),  # b = 4: -sqrt(b) sinh(sqrt(b) x)
    "exponential": (lambda x: 2.0 * np.exp(x), lambda x: -2.0 * np.exp(3.0 * x)),  # b = 2, c = 1: -b e^{(b+c) x}
}


def reference_numpy(beta: np.ndarray, rule: str) -> np.ndarray:
    """Both rules as the lower-triangular linear systems they are, ``(I - dx W) k = -beta``, solved by
    LAPACK for every plant at once (no recurrence, no shared code with the Taichi solver).

    Row 0: ``k_0 = -beta_0``.  Row i >= 1: ``W[i, m] = beta_{i-m}`` for 1 <= m <= i-1, and for the
    trapezoid rule also the ends ``W[i, 0] = beta_i / 2`` and ``W[i, i] = beta_0 / 2``."""
    beta = np.atleast_2d(np.asarray(beta, dtype=np.float64))
    batch, n = beta.shape
    dx = 1.0 / (n - 1)
    i, m = np.meshgrid(np.arange(n), np.arange(n), indexing="ij")
    inside = (m >= 1) & (m <= i - 1)
    weights = np.where(inside[None], np.take_along_axis(beta, np.clip(i - m, 0, n - 1).reshape(1, -1).repeat(batch, 0),
                                                        axis=1).reshape(batch, n, n), 0.0)
    if rule == "trapezoid":
        rows = np.arange(1, n)
        weights[:, rows, 0] += 0.5 * beta[:, 1:]
        weights[:, rows, rows] += 0.5 * beta[:, :1]
    system = np.eye(n)[None] - dx * weights
    return np.linalg.solve(system, -beta[..., None])[..., 0]


def recurrence_numpy(beta: np.ndarray, rule: str) -> np.ndarray:
    """The recurrence in its stated arithmetic order, vectorised over the plants: acc from its start,
    ``acc += beta_j * k_{i-j}`` for ascending j, then ``-beta_i + dx * acc``, then the division."""
    beta = np.atleast_2d(np.asarray(beta, dtype=np.float64))
    n = beta.shape[1]
    dx = 1.0 / (n - 1)
    k = np.empty_like(beta)
    k[:, 0] = -beta[:, 0]
    for i in range(1, n):
        acc = 0.5 * beta[:, i] * k[:, 0] if rule == "trapezoid" else np.zeros(len(beta))
        for j in range(1, i):
            acc = acc + beta[:, j] * k[:, i - j]
        k[:, i] = -beta[:, i] + dx * acc
        if rule == "trapezoid":
            k[:, i] = k[:, i] / (1.0 - 0.5 * dx * beta[:, 0])
    return k


def relative_rms(k, exact):
    return float(np.sqrt(np.mean((k - exact) ** 2) / np.mean(exact**2)))


def _errors(kind, rule):
    beta, exact = CLOSED_FORMS[kind]
    errors = []
    for n in SIZES:
        x = np.linspace(0.0, 1.0, n)
        errors.append(relative_rms(solve_transport_kernel(beta(x), rule), exact(x)))
    return errors


def _chebyshev(n, gammas):
    x = np.linspace(0.0, 1.0, n)
    return 5.0 * np.cos(np.asarray(gammas, dtype=float)[:, None] * np.arccos(x)[None])


@pytest.mark.parametrize("kind", sorted(CLOSED_FORMS))
@pytest.mark.parametrize("rule", sorted(RULES))
def test_closed_forms_and_convergence_orders(kind, rule):
    errors = _errors(kind, rule)
    rates = observed_orders(errors)
    if rule == "trapezoid" or kind == "linear":  # the first-order rule's left-out term is beta(0) k_i: 0 for beta = 4x
        assert rates.min() >= 1.9, f"{rule} on {kind} beta: rates {rates}, errors {errors}"
    else:
        assert np.all((rates > 0.8) & (rates < 1.2)), f"{rule} on {kind} beta: rates {rates}, errors {errors}"
    assert max(errors) < (0.13 if rule == "first_order" else 1e-3), errors


def test_the_specs_error_table_for_constant_beta():
    """SPEC-transport's measured relative RMS errors for beta = 3, N = 51 / 101 / 201 / 401."""
    first = _errors("constant", "first_order")
    assert [round(100 * e, 1) for e in first] == [12.4, 6.5, 3.3, 1.7], first
    trapezoid = _errors("constant", "trapezoid")
    np.testing.assert_allclose(trapezoid, [7.8e-4, 1.9e-4, 4.8e-5, 1.2e-5], rtol=0.03)


@pytest.mark.parametrize("rule", sorted(RULES))
def test_equals_the_numpy_linear_solve_and_the_stated_recurrence(rule):
    beta = _chebyshev(101, [2.7, 3.0, 3.2, 7.35])
    k = solve_transport_kernel(beta, rule)
    expected = reference_numpy(beta, rule)
    assert np.abs(k - expected).max() <= 1e-13 * np.abs(expected).max()
    np.testing.assert_array_equal(k, recurrence_numpy(beta, rule))  # the stated arithmetic order, to the bit
    one = solve_transport_kernel(beta[3], rule)
    assert one.shape == (101,)
    assert np.abs(one - expected[3]).max() <= 1e-13 * np.abs(expected[3]).max()
    for kind, (profile, _exact) in CLOSED_FORMS.items():
        x = np.linspace(0.0, 1.0, 51)
        expected = reference_numpy(profile(x), rule)[0]
        assert np.abs(solve_transport_kernel(profile(x), rule) - expected).max() <= 1e-13 * np.abs(expected).max(), kind


@pytest.mark.parametrize("rule", sorted(RULES))
def test_batch_equals_each_plant_alone(rule):
    for gammas in (np.linspace(2.7, 3.2, 7), np.linspace(2.0, 8.0, 64)):  # the serial and the parallel kernels
        beta = _chebyshev(101, gammas)
        batch = solve_transport_kernel(beta, rule)
        assert batch.shape == beta.shape and batch.dtype == np.float64
        for b in range(len(gammas)):
            np.testing.assert_array_equal(batch[b], solve_transport_kernel(beta[b], rule))


def _lanes_kernel(rule_code: int, lanes: int):
    """The recurrence written with the building blocks on ti.Vector lanes, one plant a lane."""

    @ti.kernel
    def run(beta: ti.types.ndarray(ndim=2), out: ti.types.ndarray(ndim=2)):
        n = beta.shape[1]
        dx = 1.0 / (n - 1)
        ti.loop_config(serialize=True)
        for _ in range(1):
            beta_0 = ti.Vector([beta[p, 0] for p in ti.static(range(lanes))])
            k_0 = -beta_0
            for p in ti.static(range(lanes)):
                out[p, 0] = k_0[p]
            for i in range(1, n):
                beta_i = ti.Vector([beta[p, i] for p in ti.static(range(lanes))])
                acc = transport_start(beta_i, k_0, rule_code)
                for j in range(1, i):
                    acc += ti.Vector([beta[p, j] for p in ti.static(range(lanes))]) * ti.Vector(
                        [out[p, i - j] for p in ti.static(range(lanes))])
                k_i = transport_value(beta_i, acc, dx, beta_0, rule_code)
                for p in ti.static(range(lanes)):
                    out[p, i] = k_i[p]

    return run


@pytest.mark.parametrize("rule", sorted(RULES))
def test_building_blocks_in_vector_lanes_give_the_same_bits(rule):
    beta = _chebyshev(101, [2.7, 3.0, 3.2, 7.35])
    beta[1] = np.where(np.arange(101) % 3 == 0, 0.0, beta[1])  # zeros: the first-order start's sign of zero
    lanes = np.empty_like(beta)
    _lanes_kernel(RULES[rule], 4)(beta, lanes)
    np.testing.assert_array_equal(lanes, solve_transport_kernel(beta, rule))


@pytest.mark.parametrize("rule", sorted(RULES))
def test_float32_close_to_float64(reinit, rule):
    beta = _chebyshev(101, [2.7, 3.2, 7.35])
    k64 = solve_transport_kernel(beta, rule)
    reinit(arch=ARCH, precision="f32")
    k32 = solve_transport_kernel(beta, rule)
    assert k32.dtype == np.float32
    assert np.abs(k32 - k64).max() <= 1e-5 * np.abs(k64).max()
    np.testing.assert_array_equal(solve_transport_kernel(beta[1], rule), k32[1])
    # a float64 output of the float32 recurrence is its values, widened
    np.testing.assert_array_equal(solve_transport_kernel(beta, rule, dtype="float64"), k32.astype(np.float64))


@pytest.mark.parametrize("rule", sorted(RULES))
def test_out_and_dtype(rule):
    """float32 output is the float64 recurrence rounded once; out= is written whole and returned."""
    for batch in (1, 3, 40):  # the serial and the parallel kernels
        beta = _chebyshev(41, np.linspace(2.7, 3.2, batch))
        k = solve_transport_kernel(beta, rule)
        rounded = solve_transport_kernel(beta, rule, dtype="float32")
        assert rounded.dtype == np.float32
        np.testing.assert_array_equal(rounded, k.astype(np.float32))
        for dtype in (np.float32, np.float64):
            out = np.full(k.shape, np.nan, dtype=dtype)
            assert solve_transport_kernel(beta, rule, out=out) is out
            np.testing.assert_array_equal(out, k.astype(dtype))
            out = np.full(k.shape, 3.0, dtype=dtype)
            assert solve_transport_kernel(beta, rule, out=out, dtype=np.dtype(dtype).name) is out
            np.testing.assert_array_equal(out, k.astype(dtype))
    one = _chebyshev(41, [3.0])[0]
    out = np.full(41, 3.0)
    assert solve_transport_kernel(one, rule, out=out) is out
    np.testing.assert_array_equal(out, solve_transport_kernel(one, rule))


def test_bad_out_and_dtype_refused():
    beta = _chebyshev(21, [2.7, 3.0, 3.2])
    with pytest.raises(InputError, match=r"out must be .* shape \(3, 21\), got shape \(21,\)"):
        solve_transport_kernel(beta, out=np.empty(21))
    with pytest.raises(InputError, match=r"out must be .* shape \(21,\), got shape \(1, 21\)"):
        solve_transport_kernel(beta[0], out=np.empty((1, 21)))
    with pytest.raises(InputError, match="C-contiguous"):
        solve_transport_kernel(beta, out=np.empty((3, 42))[:, ::2])
    with pytest.raises(InputError, match="writeable"):
        solve_transport_kernel(beta, out=np.broadcast_to(np.empty(21), (3, 21)))
    with pytest.raises(InputError, match="got list"):
        solve_transport_kernel(beta, out=[0.0] * 21)
    with pytest.raises(InputError, match="out has dtype int64"):
        solve_transport_kernel(beta, out=np.empty((3, 21), dtype=np.int64))
    with pytest.raises(InputError, match="out has dtype float64, expected float32"):
        solve_transport_kernel(beta, out=np.empty((3, 21)), dtype="float32")
    for dtype in ("float16", "bogus", np.int32):
        with pytest.raises(InputError, match="dtype must be one of"):
            solve_transport_kernel(beta, dtype=dtype)


def _one_line(excinfo):
    text = str(excinfo.value)
    assert "\n" not in text, text
    return text


@pytest.mark.parametrize(
    ("value", "message"),
    [
        (np.array([1.0, np.nan, 2.0, 3.0]), "beta_hat must be finite"),
        (np.array([1.0, np.inf, 2.0, 3.0]), "beta_hat must be finite"),
        (np.ones((2, 3, 4)), "beta_hat must have shape"),
        (np.ones(2), "beta_hat needs N >= 3"),
        (np.ones((0, 5)), "empty"),
        (np.ones(5, dtype=complex), "real"),
    ],
)
def test_bad_beta_refused(value, message):
    for rule in RULES:
        with pytest.raises(InputError, match=message) as excinfo:
            solve_transport_kernel(value, rule)
        _one_line(excinfo)


def test_unknown_rule_refused():
    with pytest.raises(InputError, match=r"unknown transport kernel rule 'second_order'; expected one of "
                                         r"\['first_order', 'trapezoid'\]") as excinfo:
        solve_transport_kernel(np.ones(5), rule="second_order")
    _one_line(excinfo)


def test_trapezoid_denominator_refused():
    """1 - dx beta(0) / 2 <= 0 is refused (zero exactly at beta(0) = 8 on N = 5); just below passes,
    and the first-order rule has no denominator."""
    beta = np.full((2, 5), 1.0)
    beta[1, 0] = 8.0
    with pytest.raises(InputError, match=r"beta_hat\(0\) = 8 of plant 1 .* \(N >= 6\) or rule='first_order'") as excinfo:
        solve_transport_kernel(beta)
    _one_line(excinfo)
    with pytest.raises(InputError, match="plant 0"):
        solve_transport_kernel(np.full(5, 9.0))
    assert np.isfinite(solve_transport_kernel(np.full(5, 7.99))).all()
    assert np.isfinite(solve_transport_kernel(np.full(6, 9.0))).all()
    assert np.isfinite(solve_transport_kernel(beta, "first_order")).all()


def test_overflow_refused():
    beta = np.full((2, 101), 1.0)
    beta[1] = 1e6  # (1 + dx beta)^100 = 1e400
    with pytest.raises(NonFiniteError, match="plant 1") as excinfo:
        solve_transport_kernel(beta, "first_order")
    _one_line(excinfo)
    big = np.full(101, 100.0)  # k(1) = -100 e^100: finite in float64, not in float32
    assert np.isfinite(solve_transport_kernel(big)).all()
    with pytest.raises(NonFiniteError, match="plant 0"):
        solve_transport_kernel(big, dtype="float32")


def test_size_refused_before_allocating(monkeypatch):
    calls = []
    monkeypatch.setattr(resources, "available_memory_bytes", lambda: calls.append(1) or 2**20)
    solve_transport_kernel(np.ones((4, 101)))  # small: not even checked
    assert calls == []
    with pytest.raises(SizeError, match="solving 8000 transport kernel"):
        solve_transport_kernel(np.ones((8000, 601)))
    assert calls == [1]


def test_public_building_blocks_are_exported():
    from tisim.core import transport

    for name in ("transport_start", "transport_value", "transport_sweep", "solve_transport_kernel", "RULES"):
        assert name in transport.__all__
    assert tisim.core.transport is transport
