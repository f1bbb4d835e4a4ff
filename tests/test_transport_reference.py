"""The plain-numpy transport reference (tisim.testing.transport_reference) against closed forms,
the exact shift, SPEC-transport's measured figures and docs/transport-adaptive.md's findings."""

from __future__ import annotations

import numpy as np
import pytest

from tisim.testing.transport_reference import (
    closed_form_kernel,
    transport_kernel_numpy,
    transport_loop_numpy,
    transport_transform_numpy,
)


def _orders(errors):
    errors = np.asarray(errors)
    return np.log2(errors[:-1] / errors[1:])


def _relative_rms(k, exact):
    return np.sqrt(np.mean((k - exact) ** 2) / np.mean(exact**2))


FAMILIES = {"constant": (3.0, 0.0, lambda x, b, c: b + 0 * x),
            "linear": (4.0, 0.0, lambda x, b, c: b * x),
            "exponential": (2.0, 1.0, lambda x, b, c: b * np.exp(c * x))}


@pytest.mark.parametrize("family", sorted(FAMILIES))
def test_kernel_rules_converge_to_the_closed_forms_at_their_orders(family):
    b, c, beta_of = FAMILIES[family]
    errors = {"first_order": [], "trapezoid": []}
    for n in (51, 101, 201, 401):
        x = np.linspace(0, 1, n)
        for rule, errs in errors.items():
            errs.append(_relative_rms(transport_kernel_numpy(beta_of(x, b, c), rule), closed_form_kernel(x, family, b, c)))
    assert np.all(np.abs(_orders(errors["trapezoid"]) - 2) < 0.05), errors
    first = _orders(errors["first_order"])
    if family == "linear":  # beta(0) = k(0) = 0: both left-out end terms vanish and the rule is the trapezoid
        assert np.allclose(errors["first_order"], errors["trapezoid"], rtol=1e-9)
    else:
        assert np.all((first > 0.9) & (first < 1.05)), errors
    if family == "constant":  # SPEC-transport's figures
        assert errors["first_order"][0] == pytest.approx(0.124, abs=5e-4)
        assert errors["trapezoid"][0] == pytest.approx(7.8e-4, abs=1e-5)


def test_kernel_batches_and_solves_its_own_recursion():
    rng = np.random.default_rng(0)
    beta = 5 * rng.standard_normal((3, 41))
    dx = 1 / 40
    for rule in ("first_order", "trapezoid"):
        k = transport_kernel_numpy(beta, rule)
        assert np.allclose(transport_kernel_numpy(beta[1], rule), k[1], rtol=0, atol=1e-12)
        for b in range(3):  # the recursion of the module docstring, node by node
            ref = [-beta[b, 0]]
            for i in range(1, 41):
                inner = sum(beta[b, j] * ref[i - j] for j in range(1, i))
                if rule == "first_order":
                    ref.append(-beta[b, i] + dx * inner)
                else:
                    ref.append((-beta[b, i] + dx * (0.5 * beta[b, i] * ref[0] + inner)) / (1 - 0.5 * dx * beta[b, 0]))
            assert np.allclose(k[b], ref, rtol=1e-12, atol=1e-10)


def test_open_loop_without_recirculation_is_a_shift_to_the_left_first_order():
    """beta = 0, U = 0: u(x, t) = u0(x + t) (0 beyond x = 1); upwind converges at first order."""
    errors = []
    for n in (51, 101, 201):
        x = np.linspace(0, 1, n)
        profile = lambda s: np.where(s < 1, np.sin(np.pi * np.clip(s, 0, 1)) ** 4, 0.0)  # noqa: E731
        dt = 0.5 / (n - 1)
        steps = round(0.3 / dt)
        out = transport_loop_numpy(np.zeros(n), dt, steps, u0=profile(x), source="open", log_every=steps)
        errors.append(np.sqrt(np.sum((out["u"] - profile(x + steps * dt)) ** 2) / (n - 1)))
    assert np.all(np.abs(_orders(errors) - 1) < 0.15), errors
    assert errors[-1] < 0.02


GYM_BETA = lambda x: 5 * np.cos(7.35 * np.arccos(x))  # noqa: E731


def test_exact_kernel_loop_reproduces_pdecontrolgym_settings():
    """dx = 0.01, dt = 1e-4, u0 = 5, first_order: the spec's 1.42 / 0.45 / 0.14 / 0.041 / 0.012 with
    PDEControlGym's control step (variant "gym"); the brief's step order regulates a little faster."""
    x = np.linspace(0, 1, 101)
    gym = transport_loop_numpy(GYM_BETA(x), 1e-4, 50000, u0=5.0, source="exact", log_every=10000, variant="gym")
    assert np.allclose(gym["u_norm"][1:], [1.42, 0.45, 0.14, 0.041, 0.012], rtol=0.04)
    ours = transport_loop_numpy(GYM_BETA(x), 1e-4, 20000, u0=5.0, source="exact", log_every=10000)
    assert np.allclose(ours["u_norm"][1:], [1.364, 0.389], rtol=2e-3)
    opened = transport_loop_numpy(GYM_BETA(x), 1e-4, 30000, u0=5.0, source="open", log_every=10000)
    assert np.allclose(opened["u_norm"][1:], [3.8, 11.8, 30.0], rtol=0.01)


def _chebyshev(n, gammas):
    x = np.linspace(0, 1, n)
    return 5 * np.cos(np.asarray(gammas)[:, None] * np.arccos(x))


def test_consistent_control_makes_the_boundary_transform_vanish():
    """With U^{n+1} from the kernel of beta_hat^{n+1} and the transform's own weights, w_hat_{N-1} = 0
    to round-off; the standard order leaves O(dt k_hat_t) there."""
    beta = _chebyshev(51, [3.0])
    for rule in ("first_order", "trapezoid"):
        ends = {}
        for variant in ("consistent", "standard"):
            out = transport_loop_numpy(beta, 5e-4, 200, gain=2.0, beta_hat0=1.0, rule=rule, variant=variant, log_every=200)
            w = transport_transform_numpy(transport_kernel_numpy(out["beta_hat"], rule), out["u"], rule)
            ends[variant] = abs(w[0, -1]) / np.abs(w).max()
        assert ends["consistent"] < 1e-13 and ends["standard"] > 1e-5, ends


def test_standard_loop_at_gain_5_blows_up_within_half_a_time_unit():
    """docs/transport-adaptive.md, section 4: the Lyapunov term of k_hat_t (0.54 x gain at t = 0 against
    a dissipation of 0.5) drives beta_hat up and the kernel with it; no projection, any rule."""
    beta = _chebyshev(51, [3.0, 3.0])
    out = transport_loop_numpy(beta, 5e-4, 1000, gain=5.0, beta_hat0=1.0, log_every=100)
    assert np.all((out["blown_at"] > 0.3) & (out["blown_at"] < 0.5)), out["blown_at"]
    assert np.all(np.diff(out["lyapunov"][:4, 0]) > 0)  # V grows from the first step


def test_recommended_variant_regulates_with_a_small_transient():
    """The recommended discretisation (trapezoid, consistent control, beta_bar = 2.5, gain 2.5) at the
    measured dt / dx = 0.05 on a coarse grid (dx = 0.04): ||u(30)|| < 1%, peak < 10 x, ||u(12)|| < 1%
    for gamma = 2.7 and 3.2 (dx = 0.01: docs/transport-adaptive.md, section 5)."""
    out = transport_loop_numpy(_chebyshev(26, [2.7, 3.2]), 2e-3, 15000, beta_hat0=1.0, variant="recommended",
                               log_every=500)
    ratio = out["u_norm"] / out["u_norm"][0]
    assert np.all(np.isfinite(ratio))
    assert np.all(ratio.max(axis=0) < 10), ratio.max(axis=0)
    assert np.all(ratio[12] < 0.01) and np.all(ratio[30] < 0.01), (ratio[12], ratio[30])
    assert np.all(np.abs(out["beta_hat"]) <= 2.5)
