"""Theorem 2's constants: k_bar, l_bar, gamma*(eps, lambda_bar) and eps*, computed in logs.

From docs/math.md, Theorem 2 (section 7), and the paper (Bhan, Shi, Krstic 2024), section
"Stability under NO Approximated Gain Kernel":

    k_bar = lambda_bar e^{2 lambda_bar} + eps           (the display before Theorem 2; Lemma eq:gainKernelBnd)
    l_bar = k_bar e^{k_bar}                               (the same display)
    gamma*(eps, lambda_bar) = (1/4 - 3 (1 + l_bar) eps) / ((1 + l_bar)^2 (1 + k_bar)^2)   (eq. main-gammastar)
    eps* solves eps (1 + (eps + lambda_bar e^{2 lambda_bar}) e^{eps + lambda_bar e^{2 lambda_bar}}) = 1/12
                                                          (Theorem 2, the equation for eps*)

The exponents are enormous (lambda_bar = 50 gives k_bar ~ 1.3e45 and l_bar = e^{1.3e45}),
so everything is carried as a natural logarithm and exponentiated at the end: a
:class:`Bound` holds ``log`` (always finite for a positive bound), ``value`` (a float, 0.0
when it underflows) and ``underflow`` (True when the value is below the smallest positive
float64, i.e. when ``value`` reads 0 but the bound is not).  Note eps (1 + l_bar(eps)) = 1/12
at eps*, so gamma*(eps*, lambda_bar) = 0 exactly: gamma* > 0 iff eps < eps*.

Only numpy and the standard library: no Taichi, no torch.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .errors import InputError

__all__ = ["Bound", "k_bar", "l_bar", "gamma_star", "gamma_star_fraction", "eps_star", "kernel_bound", "for_scenario"]

_LOG_TINY = math.log(np.finfo(np.float64).tiny)  # below this exp() leaves the normal floats
_LOG_HUGE = math.log(np.finfo(np.float64).max)


@dataclass(frozen=True)
class Bound:
    """A positive (or, for gamma* past eps*, non-positive) constant, carried as its logarithm.

    ``log`` is ln(value) (``-inf`` when the bound is 0 or negative, see ``sign``); ``value`` is
    exp(log) as a float (0.0 on underflow, inf on overflow); ``sign`` is +1, 0 or -1.
    """

    log: float
    sign: int = 1

    @property
    def value(self) -> float:
        if self.sign == 0:
            return 0.0
        magnitude = math.exp(self.log) if self.log <= _LOG_HUGE else math.inf
        return magnitude if self.sign > 0 else -magnitude

    @property
    def log10(self) -> float:
        return self.log / math.log(10.0)

    @property
    def underflow(self) -> bool:
        """True when the bound is positive but its float64 value reads 0 (or is subnormal)."""
        return self.sign > 0 and self.log < _LOG_TINY

    @property
    def overflow(self) -> bool:
        return self.log > _LOG_HUGE

    def __float__(self) -> float:
        return self.value

    def describe(self) -> str:
        """``1.23e-4``, or ``10^-1.2e+45 (underflows to 0)``, or ``10^5.6e+44 (overflows)``."""
        if self.sign <= 0:
            return f"{self.value:.3g} (not positive: the theorem gives no bound)"
        if self.underflow:
            return f"10^{self.log10:.4g} (underflows to 0 in float64)"
        if self.overflow:
            return f"10^{self.log10:.4g} (overflows float64)"
        return f"{self.value:.4g}"


def _softplus(z: float) -> float:
    """ln(1 + e^z) without overflow."""
    return z + math.log1p(math.exp(-z)) if z > 0 else math.log1p(math.exp(z))


def _log_add(a: float, b: float) -> float:
    """ln(e^a + e^b)."""
    if a == -math.inf:
        return b
    if b == -math.inf:
        return a
    high, low = max(a, b), min(a, b)
    return high + math.log1p(math.exp(low - high))


def _check(lambda_bar, eps=0.0) -> tuple[float, float]:
    """(lambda_bar, ln eps), both checked."""
    for name, value in (("lambda_bar", lambda_bar), ("eps", eps)):
        if isinstance(value, bool) or not isinstance(value, (int, float, np.floating, np.integer)):
            raise InputError(f"{name} must be a number, got {value!r}")
        if not math.isfinite(float(value)) or float(value) < 0:
            raise InputError(f"{name} must be finite and >= 0, got {value!r}")
    if float(lambda_bar) <= 0:
        raise InputError(f"lambda_bar must be > 0 (Theorem 2), got {lambda_bar!r}")
    return float(lambda_bar), math.log(eps) if eps > 0 else -math.inf


def kernel_bound(lambda_bar: float) -> Bound:
    """lambda_bar e^{2 lambda_bar}: the sup-norm bound of the exact kernel (paper, eq. gainKernelBnd at x = 1)."""
    lambda_bar = _check(lambda_bar)[0]
    return Bound(math.log(lambda_bar) + 2.0 * lambda_bar)


def k_bar(eps: float, lambda_bar: float) -> Bound:
    """k_bar = lambda_bar e^{2 lambda_bar} + eps (docs/math.md, Theorem 2; the display before the paper's Theorem 2)."""
    lambda_bar, log_eps = _check(lambda_bar, eps)
    return Bound(_log_add(kernel_bound(lambda_bar).log, log_eps))


def l_bar(eps: float, lambda_bar: float) -> Bound:
    """l_bar = k_bar e^{k_bar} (docs/math.md, Theorem 2): ln l_bar = ln k_bar + k_bar."""
    log_k = k_bar(eps, lambda_bar).log
    k = math.exp(log_k) if log_k <= _LOG_HUGE else math.inf
    return Bound(log_k + k)


def _log1p_bar(bound: Bound) -> float:
    """ln(1 + bound) from the bound's log."""
    return _softplus(bound.log)


def _gamma(lambda_bar: float, log_eps: float, log_a: float) -> Bound:
    """gamma* from ln eps and ln a, a = 12 (1 + l_bar) eps (the numerator is 1/4 (1 - a))."""
    eps = math.exp(log_eps) if log_eps <= _LOG_HUGE else math.inf
    log_1k, log_1l = _log1p_bar(k_bar(eps, lambda_bar)), _log1p_bar(l_bar(eps, lambda_bar))
    log_denominator = 2.0 * log_1l + 2.0 * log_1k
    if log_a == 0.0:
        return Bound(-math.inf, sign=0)
    if log_a > 0.0:  # 1/4 (1 - a) < 0: |numerator| = 1/4 (a - 1)
        return Bound(math.log(0.25) + log_a + math.log1p(-math.exp(-log_a)) - log_denominator, sign=-1)
    return Bound(math.log(0.25) + math.log1p(-math.exp(log_a)) - log_denominator)


def gamma_star(eps: float, lambda_bar: float) -> Bound:
    """gamma*(eps, lambda_bar) = (1/4 - 3 (1 + l_bar) eps) / ((1 + l_bar)^2 (1 + k_bar)^2)
    (docs/math.md, Theorem 2; the paper's eq. main-gammastar).

    Positive for eps < eps*; at or past eps* the numerator is <= 0 and the returned bound has
    ``sign`` 0 or -1 (no admissible adaptation gain).  Where eps* underflows (lambda_bar >~ 3.4)
    every float eps > 0 is past it: use :func:`gamma_star_fraction`.
    """
    lambda_bar, log_eps = _check(lambda_bar, eps)
    log_a = math.log(12.0) + _log1p_bar(l_bar(eps, lambda_bar)) + log_eps
    return _gamma(lambda_bar, log_eps, log_a)


def gamma_star_fraction(fraction: float, lambda_bar: float) -> Bound:
    """gamma*(fraction eps*, lambda_bar), accurate even where eps* itself underflows (lambda_bar = 50).

    a(eps) = 12 (1 + l_bar(eps)) eps is 1 at eps*, so a(f eps*) = f (1 + l_bar(f eps*)) / (1 + l_bar(eps*)),
    whose second factor is computed from ln l_bar(f eps*) - ln l_bar(eps*) = ln((L + f eps*) / (L + eps*))
    + (f - 1) eps* (L = lambda_bar e^{2 lambda_bar}) rather than from two huge logarithms.
    """
    lambda_bar, log_f = _check(lambda_bar, fraction)
    star = eps_star(lambda_bar)
    e, big = star.value, kernel_bound(lambda_bar).value
    z1 = l_bar(e, lambda_bar).log if not star.underflow else l_bar(0.0, lambda_bar).log
    d = (math.log1p((fraction - 1.0) * e / (big + e)) if math.isfinite(big) else 0.0) + (fraction - 1.0) * e
    # ln(1 + e^{z1 + d}) - ln(1 + e^{z1}), without subtracting two huge numbers
    ratio = d + math.log1p(math.exp(-(z1 + d))) - math.log1p(math.exp(-z1)) if z1 > 30 else \
        _softplus(z1 + d) - _softplus(z1)
    return _gamma(lambda_bar, star.log + log_f, log_f + ratio)


def eps_star(lambda_bar: float) -> Bound:
    """eps*: the root of eps (1 + (eps + L) e^{eps + L}) = 1/12, L = lambda_bar e^{2 lambda_bar}
    (docs/math.md, Theorem 2; the paper's Theorem 2).  Solved for ln eps by bisection on
    f(u) = u + ln(1 + l_bar(e^u)) + ln 12, increasing in u; converged to a relative 1e-15 of ln eps*."""
    lambda_bar = _check(lambda_bar)[0]

    def f(u: float) -> float:
        return u + _log1p_bar(l_bar(math.exp(u), lambda_bar)) + math.log(12.0)

    high = -math.log(12.0)  # eps = 1/12: the left side exceeds 1/12 there
    low = high - _log1p_bar(l_bar(1.0 / 12.0, lambda_bar)) - 1.0  # f(low) < 0: l_bar(eps) <= l_bar(1/12)
    for _ in range(400):
        middle = 0.5 * (low + high)
        if middle in (low, high):
            break
        if f(middle) < 0.0:
            low = middle
        else:
            high = middle
        if high - low <= 1e-15 * max(1.0, abs(high)):
            break
    return Bound(0.5 * (low + high))


def _plant_bound(plant: dict) -> float:
    """sup |lambda| over a resolved scenario's plant family (an upper bound where the family has one)."""
    spec = plant["lambda"]
    family = spec["family"]
    if family == "chebyshev":
        return abs(spec.get("amplitude", 25.0)) + abs(spec.get("offset", 25.0))
    if family == "constant":
        c_range = plant.get("c_range")
        return max(abs(v) for v in c_range) if c_range else float(np.max(np.abs(spec["c"])))
    if family == "random_smooth":
        return float(spec.get("bound", 50.0))
    if family == "array":
        return float(np.max(np.abs(np.asarray(spec["values"], dtype=np.float64))))
    raise InputError(f"plant.lambda.family {family!r} has no known bound")


def for_scenario(config: dict, eps: float | None = None) -> dict:
    """Theorem 2's constants for a resolved reaction-diffusion scenario (:func:`tisim.loop.scenario.resolve`'s
    dict; another plant class is refused: the theorem is that plant's).

    lambda_bar is ``adaptation.lambda_bar`` (the projection bound); a scenario without
    projection (the seed) takes max(sup|lambda|, sup|lambda_hat(0)|) and is marked
    ``"projection": False`` (the theorem's hypothesis ||lambda_hat||_inf <= lambda_bar is then
    not enforced by the loop).  ``gamma_star`` is at ``eps`` (default eps* / 2, through
    :func:`gamma_star_fraction`) and is compared with the scenario's adaptation gain (``gain_admissible``).
    Every constant is a :class:`Bound`.
    """
    try:
        adaptation, plant = config["adaptation"], config["plant"]
    except (KeyError, TypeError):
        raise InputError("for_scenario needs a resolved scenario (tisim.loop.scenario.resolve)") from None
    if plant.get("pde", "reaction_diffusion") != "reaction_diffusion":
        raise InputError(f"Theorem 2's constants are the reaction-diffusion plant's; tisim has no a-priori bound for"
                         f" the {plant['pde']} class (plant.pde); use a reaction-diffusion scenario")
    projection = adaptation.get("lambda_bar") is not None
    if projection:
        lambda_bar = float(adaptation["lambda_bar"])
    else:
        lambda_bar = max(_plant_bound(plant), float(np.max(np.abs(adaptation["lambda_hat0"]))))
    star = eps_star(lambda_bar)
    if eps is None:
        eps_log, gamma = star.log - math.log(2.0), gamma_star_fraction(0.5, lambda_bar)
    else:
        eps_log, gamma = _check(lambda_bar, eps)[1], gamma_star(eps, lambda_bar)
    eps_value = math.exp(eps_log)
    result = {"lambda_bar": lambda_bar, "projection": projection,
              "eps": Bound(eps_log, sign=1 if eps_log > -math.inf else 0),
              "k_bar": k_bar(eps_value, lambda_bar), "l_bar": l_bar(eps_value, lambda_bar), "eps_star": star,
              "gamma_star": gamma, "gain": float(adaptation["gain"])}
    result["gain_admissible"] = bool(gamma.sign > 0 and math.log(result["gain"]) < gamma.log)
    return result
