"""tisim.theory against direct float64 evaluation of Theorem 2's formulas (docs/math.md, Theorem 2)."""

from __future__ import annotations

import math

import pytest
from scipy.optimize import brentq

from tisim import theory
from tisim.errors import InputError
from tisim.loop.scenario import resolve

FINITE = [0.05, 0.1, 0.3, 0.5, 1.0, 1.5, 2.0]  # lambda_bar where l_bar = k_bar e^{k_bar} is a finite float


def _direct(eps, lambda_bar):
    k = lambda_bar * math.exp(2 * lambda_bar) + eps
    lb = k * math.exp(k)
    gamma = (0.25 - 3 * (1 + lb) * eps) / ((1 + lb) ** 2 * (1 + k) ** 2)
    return k, lb, gamma


def _direct_eps_star(lambda_bar):
    big = lambda_bar * math.exp(2 * lambda_bar)
    return brentq(lambda e: e * (1 + (e + big) * math.exp(e + big)) - 1 / 12, 0.0, 1 / 12, xtol=1e-300, rtol=1e-15)


@pytest.mark.parametrize("lambda_bar", FINITE)
@pytest.mark.parametrize("fraction", [0.0, 0.3, 0.9])
def test_constants_equal_direct_evaluation(lambda_bar, fraction):
    eps = fraction * _direct_eps_star(lambda_bar)
    k, lb, gamma = _direct(eps, lambda_bar)
    assert theory.k_bar(eps, lambda_bar).value == pytest.approx(k, rel=1e-12)
    assert theory.l_bar(eps, lambda_bar).value == pytest.approx(lb, rel=1e-11)
    assert theory.gamma_star(eps, lambda_bar).value == pytest.approx(gamma, rel=1e-9)
    assert not theory.gamma_star(eps, lambda_bar).underflow


@pytest.mark.parametrize("lambda_bar", FINITE)
def test_eps_star_equals_direct_root_and_zeroes_gamma_star(lambda_bar):
    star = theory.eps_star(lambda_bar)
    assert star.value == pytest.approx(_direct_eps_star(lambda_bar), rel=1e-12)
    big = lambda_bar * math.exp(2 * lambda_bar)
    e = star.value
    assert e * (1 + (e + big) * math.exp(e + big)) == pytest.approx(1 / 12, rel=1e-12)
    # gamma* > 0 exactly below eps*, and not above it
    assert theory.gamma_star(0.999 * e, lambda_bar).sign == 1
    assert theory.gamma_star(1.001 * e, lambda_bar).sign == -1
    assert theory.gamma_star(1.001 * e, lambda_bar).value == pytest.approx(_direct(1.001 * e, lambda_bar)[2], rel=1e-6)


def test_huge_exponents_stay_finite_in_logs_and_say_they_underflow():
    # lambda_bar = 50 (the case): k_bar ~ 50 e^100 ~ 1.3e45, l_bar = e^{1.3e45}
    kb = theory.k_bar(0.0, 50.0)
    assert kb.value == pytest.approx(50 * math.exp(100), rel=1e-12) and not kb.overflow
    lb = theory.l_bar(0.0, 50.0)
    assert lb.overflow and lb.value == math.inf and lb.log == pytest.approx(kb.value, rel=1e-12)
    star = theory.eps_star(50.0)
    assert star.underflow and star.value == 0.0 and math.isfinite(star.log)
    assert star.log == pytest.approx(-math.log(12) - lb.log, rel=1e-12)  # eps* ~ 1 / (12 l_bar)
    gamma = theory.gamma_star(0.0, 50.0)
    assert gamma.underflow and gamma.value == 0.0 and "underflows" in gamma.describe()
    assert gamma.log == pytest.approx(-2 * lb.log, rel=1e-12)
    half = theory.gamma_star_fraction(0.5, 50.0)  # at eps*/2, which no float can hold
    assert half.sign == 1 and half.log == pytest.approx(math.log(0.125) - 2 * lb.log - 2 * math.log1p(kb.value), rel=1e-12)
    assert theory.gamma_star(1e-300, 50.0).sign == -1  # any float eps > 0 is past eps* here


@pytest.mark.parametrize("lambda_bar", [2.5, 5.0, 50.0])
@pytest.mark.parametrize("fraction", [0.0, 0.5, 0.99])
def test_logs_agree_with_arbitrary_precision_where_floats_overflow(lambda_bar, fraction):
    mpmath = pytest.importorskip("mpmath")
    mpmath.mp.dps = 80
    big = mpmath.mpf(lambda_bar) * mpmath.exp(2 * mpmath.mpf(lambda_bar))
    star = mpmath.findroot(lambda u: u + mpmath.log(1 + (mpmath.exp(u) + big) * mpmath.exp(mpmath.exp(u) + big))
                           + mpmath.log(12), theory.eps_star(lambda_bar).log)
    assert theory.eps_star(lambda_bar).log == pytest.approx(float(star), rel=1e-13)
    eps = fraction * mpmath.exp(star)
    k = big + eps
    lb = k * mpmath.exp(k)
    gamma = (mpmath.mpf(1) / 4 - 3 * (1 + lb) * eps) / ((1 + lb) ** 2 * (1 + k) ** 2)
    ours = theory.gamma_star_fraction(fraction, lambda_bar)
    assert ours.sign == 1 and ours.log == pytest.approx(float(mpmath.log(gamma)), rel=1e-13)
    assert theory.l_bar(float(eps), lambda_bar).log == pytest.approx(float(mpmath.log(lb)), rel=1e-13)


@pytest.mark.parametrize("lambda_bar", FINITE)
def test_fraction_form_equals_direct(lambda_bar):
    eps = 0.5 * _direct_eps_star(lambda_bar)
    assert theory.gamma_star_fraction(0.5, lambda_bar).value == pytest.approx(_direct(eps, lambda_bar)[2], rel=1e-9)


def test_for_scenario_and_bad_input():
    seed = theory.for_scenario(resolve("seed"))
    assert seed["lambda_bar"] == 50.0 and seed["projection"] is False
    assert seed["eps_star"].underflow and seed["gain_admissible"] is False
    projected = theory.for_scenario(resolve("seed", overrides={"adaptation": {"lambda_bar": 0.5, "gain": 1e-9}}))
    assert projected["projection"] and projected["lambda_bar"] == 0.5
    assert projected["gamma_star"].value == pytest.approx(_direct(projected["eps"].value, 0.5)[2], rel=1e-9)
    assert projected["gain_admissible"]
    for bad in (-1.0, 0.0, math.nan, math.inf, "50", True):
        with pytest.raises(InputError, match="lambda_bar"):
            theory.eps_star(bad)
    with pytest.raises(InputError, match="eps"):
        theory.gamma_star(-1e-3, 1.0)


def test_theorem_2_is_refused_for_another_plant_class():
    with pytest.raises(InputError, match="no a-priori bound for the transport class"):
        theory.for_scenario(resolve("transport"))
