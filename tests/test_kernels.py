"""Kernel API and the properties theory requires (normalisation, derivatives, shape)."""

import numpy as np
import pytest
from scipy import integrate

from sphpoisson import kernels
from sphpoisson.kernels import _bspline


@pytest.mark.parametrize("name", kernels.names())
@pytest.mark.parametrize("dim", [1, 2, 3])
def test_normalised(name, dim):
    k = kernels.get(name, dim)
    h = 0.37
    surface = {1: 2.0, 2: 2.0 * np.pi, 3: 4.0 * np.pi}[dim]
    # integrate piecewise so the quadrature never straddles a kink of the spline
    edges = [0.0, h, 2.0 * h, k.support * h]
    mass = sum(integrate.quad(lambda r: surface * r ** (dim - 1) * k.W(r, h), a, b,
                              epsabs=1e-14, epsrel=1e-13)[0] for a, b in zip(edges, edges[1:]) if b > a)
    assert abs(mass - 1.0) < 1e-10


@pytest.mark.parametrize("name", kernels.names())
@pytest.mark.parametrize("dim", [1, 2, 3])
def test_derivatives_match_finite_differences(name, dim):
    k = kernels.get(name, dim)
    h = 0.8
    r = np.linspace(0.013, k.support * h - 0.013, 401) * 1.0
    r = r[np.min(np.abs(r[:, None] - h * np.array([1.0, 2.0])[None, :]), axis=1) > 1e-3]
    eps = 1e-6
    fd1 = (k.W(r + eps, h) - k.W(r - eps, h)) / (2 * eps)
    fd2 = (k.dW(r + eps, h) - k.dW(r - eps, h)) / (2 * eps)
    scale = k.sigma * h ** -dim
    np.testing.assert_allclose(k.dW(r, h), fd1, atol=1e-7 * scale / h)
    np.testing.assert_allclose(k.d2W(r, h), fd2, atol=1e-7 * scale / h**2)


@pytest.mark.parametrize("name", kernels.names())
def test_compact_positive_monotone(name):
    k = kernels.get(name, 2)
    h = 1.0
    r = np.linspace(0.0, k.support * h * 1.5, 2001)
    w = k.W(r, h)
    inside = r < k.support * h
    assert np.all(w[~inside] == 0.0)
    assert np.all(k.dW(r[~inside], h) == 0.0)
    assert np.all(w[inside] > 0.0)
    assert np.all(np.diff(w) <= 1e-15)
    assert np.all(k.dW(r, h) <= 0.0)
    assert k.dW(0.0, h) == 0.0          # smooth at the origin: no self force


def test_cubic_closed_form_equals_truncated_powers():
    q = np.linspace(0.0, 2.5, 1001)
    f, df, d2f = _bspline([(2.0, 1.0 / 6.0, 3), (1.0, -4.0 / 6.0, 3)])
    spec = kernels.REGISTRY["cubic_spline"]
    np.testing.assert_allclose(spec.f(q), f(q), atol=1e-15)
    np.testing.assert_allclose(spec.df(q), df(q), atol=1e-15)
    np.testing.assert_allclose(spec.d2f(q), d2f(q), atol=1e-15)


def test_unknown_kernel_and_dimension():
    with pytest.raises(ValueError, match="unknown kernel 'nope'"):
        kernels.get("nope", 2)
    with pytest.raises(ValueError, match="not defined in 4D"):
        kernels.get("cubic_spline", 4)
