"""Backstepping transform and adjoint integral: exact integrals, orders, numpy, inverse kernel."""

import numpy as np
import pytest
from conftest import observed_orders

import tisim
from tisim.testing import reference
from tisim.testing.validation import constant_inverse_kernel, constant_kernel


def _product_kernel(x):
    return np.tril(np.outer(x, x))  # k(x, y) = x y


def _errors(quadrature, which):
    errors = []
    for nx in (21, 41, 81, 161):
        x = np.linspace(0, 1, nx)
        k, u = _product_kernel(x), np.sin(np.pi * x)
        if which == "forward":
            exact = u - x * (np.sin(np.pi * x) / np.pi**2 - x * np.cos(np.pi * x) / np.pi)
            got = tisim.backstepping_transform(k, u, quadrature)
        else:
            exact = x * (1 / np.pi - (np.sin(np.pi * x) / np.pi**2 - x * np.cos(np.pi * x) / np.pi))
            got = tisim.adjoint_integral(k, u, quadrature)
        errors.append(np.abs(got - exact).max())
    return errors


@pytest.mark.parametrize("which", ["forward", "adjoint"])
def test_quadrature_orders_against_exact_integrals(which):
    trapezoid = observed_orders(_errors("trapezoid", which))
    seed = observed_orders(_errors("seed", which))
    assert trapezoid.min() > 1.9, trapezoid
    assert np.all((seed > 0.8) & (seed < 1.2)), seed


@pytest.mark.parametrize("quadrature", ["seed", "trapezoid"])
def test_matches_numpy(quadrature):
    rng = np.random.default_rng(3)
    k = tisim.solve_kernel(tisim.families.chebyshev(31, np.array([8.5, 9.5])))
    u = rng.normal(size=(2, 31))
    np.testing.assert_allclose(tisim.backstepping_transform(k, u, quadrature), reference.transform_numpy(k, u, quadrature), atol=1e-12)
    np.testing.assert_allclose(tisim.adjoint_integral(k, u, quadrature), reference.adjoint_numpy(k, u, quadrature), atol=1e-12)


def test_inverse_kernel_undoes_the_transform():
    """u -> w with k, w -> u with the closed-form inverse kernel l (docs/math.md, section 2): O(dx^2)."""
    c, errors, scale = 20.0, [], 0.0
    for nx in (26, 51, 101):
        x = np.linspace(0, 1, nx)
        u = np.sin(2 * x) * x
        k = tisim.solve_kernel(np.full(nx, c))
        w = tisim.backstepping_transform(k, u)
        back = tisim.backstepping_transform(-constant_inverse_kernel(c, x), w)
        errors.append(np.abs(back - u).max())
        scale = np.abs(w).max()  # w reaches about 8.7 here: the kernels are large
    assert observed_orders(errors).min() > 1.9, errors
    assert errors[-1] < 2e-3 * scale


def test_inverse_kernel_closed_form_solves_its_integral_equation():
    """l(x,y) = k(x,y) + int_y^x k(x,s) l(s,y) ds for the closed forms, to quadrature accuracy."""
    c, nx = 15.0, 201
    x = np.linspace(0, 1, nx)
    k, inv = constant_kernel(c, x), constant_inverse_kernel(c, x)
    i = nx - 1
    dx = x[1]
    residual = []
    for j in range(0, nx, 20):
        f = k[i, j:] * inv[j:, j]
        integral = dx * (f.sum() - 0.5 * (f[0] + f[-1])) if len(f) > 1 else 0.0
        residual.append(inv[i, j] - k[i, j] - integral)
    assert np.abs(residual).max() < 1e-3


def test_shapes_and_refusals():
    k = np.zeros((11, 11))
    assert tisim.backstepping_transform(k, np.ones(11)).shape == (11,)
    with pytest.raises(ValueError, match="expected N = 11"):
        tisim.backstepping_transform(k, np.ones(12))
    with pytest.raises(ValueError, match="batch"):
        tisim.adjoint_integral(np.zeros((2, 11, 11)), np.ones((3, 11)))
    with pytest.raises(ValueError, match="quadrature"):
        tisim.adjoint_integral(k, np.ones(11), "simpson")
    with pytest.raises(ValueError, match="square"):
        tisim.backstepping_transform(np.zeros((11, 10)), np.ones(11))
