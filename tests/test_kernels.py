"""Kernel API and the properties theory requires (normalisation, derivatives, shape).

Reference values are those of docs/guide/theory.md: §2.1 (f and sigma_d), §2.2 (f', f''),
§2.3 (second moments); exact second moments were re-derived by computer algebra.
"""

import dataclasses
import math

import numpy as np
import pytest
from scipy import integrate
from scipy.special import erf

from sphpoisson import kernels
from sphpoisson.errors import CaseError
from sphpoisson.kernels import _bspline

PI = math.pi
E9 = math.exp(-9.0)
ERF3 = float(erf(3.0))

# Interior points where some derivative of f jumps (besides q = 0 and the support): the quadrature
# is split and the finite differences stay away there.
KINKS = {
    "gaussian": (), "cubic_spline": (1.0,), "quartic_spline": (0.5, 1.5),
    "quintic_spline": (1.0, 2.0), "lucy_quartic": (), "new_quartic": (), "double_cosine": (),
    "wendland_c2": (), "wendland_c4": (), "wendland_c6": (), "dome": (), "modified_dome": (),
}

# §2.1 transcribed independently of the implementation (Wendland: 1D forms in 1D).
_t = lambda q: 1.0 - 0.5 * q  # noqa: E731
REFERENCE_F = {
    "gaussian": lambda q, d: np.exp(-q**2),
    "cubic_spline": lambda q, d: np.where(q < 1, 2 / 3 - q**2 + 0.5 * q**3, (2 - q) ** 3 / 6),
    "quartic_spline": lambda q, d: np.select(
        [q < 0.5, q < 1.5],
        [(2.5 - q) ** 4 - 5 * (1.5 - q) ** 4 + 10 * (0.5 - q) ** 4,
         (2.5 - q) ** 4 - 5 * (1.5 - q) ** 4],
        (2.5 - q) ** 4),
    "quintic_spline": lambda q, d: np.select(
        [q < 1, q < 2],
        [(3 - q) ** 5 - 6 * (2 - q) ** 5 + 15 * (1 - q) ** 5, (3 - q) ** 5 - 6 * (2 - q) ** 5],
        (3 - q) ** 5),
    "lucy_quartic": lambda q, d: (1 + 3 * q) * (1 - q) ** 3,
    "new_quartic": lambda q, d: 2 / 3 - 9 / 8 * q**2 + 19 / 24 * q**3 - 5 / 32 * q**4,
    "double_cosine": lambda q, d: 4 * np.cos(PI * q / 2) + np.cos(PI * q) + 3,
    "wendland_c2": lambda q, d: (_t(q) ** 3 * (1 + 1.5 * q) if d == 1
                                 else _t(q) ** 4 * (1 + 2 * q)),
    "wendland_c4": lambda q, d: (_t(q) ** 5 * (1 + 2.5 * q + 2 * q**2) if d == 1
                                 else _t(q) ** 6 * (1 + 3 * q + 35 / 12 * q**2)),
    "wendland_c6": lambda q, d: (_t(q) ** 7 * (1 + 3.5 * q + 4.75 * q**2 + 2.625 * q**3) if d == 1
                                 else _t(q) ** 8 * (1 + 4 * q + 6.25 * q**2 + 4 * q**3)),
    "dome": lambda q, d: 1 - q**2,
    "modified_dome": lambda q, d: ((d + 2) / (d + 6) - q**2) * (1 - q**2),
}

SUPPORT = {"gaussian": 3.0, "cubic_spline": 2.0, "quartic_spline": 2.5, "quintic_spline": 3.0,
           "lucy_quartic": 1.0, "new_quartic": 2.0, "double_cosine": 2.0, "wendland_c2": 2.0,
           "wendland_c4": 2.0, "wendland_c6": 2.0, "dome": 1.0, "modified_dome": 1.0}

EXACT_SIGMA = {
    # the Gaussian is renormalised for its truncation at q = 3 (see the kernel's doc)
    "gaussian": {1: 1 / (math.sqrt(PI) * ERF3), 2: 1 / (PI * (1 - E9)),
                 3: 1 / (PI**1.5 * ERF3 - 6 * PI * E9)},
    "cubic_spline": {1: 1.0, 2: 15 / (7 * PI), 3: 3 / (2 * PI)},
    "quartic_spline": {1: 1 / 24, 2: 96 / (1199 * PI), 3: 1 / (20 * PI)},
    "quintic_spline": {1: 1 / 120, 2: 7 / (478 * PI), 3: 1 / (120 * PI)},
    "lucy_quartic": {1: 5 / 4, 2: 5 / PI, 3: 105 / (16 * PI)},
    "new_quartic": {1: 1.0, 2: 15 / (7 * PI), 3: 315 / (208 * PI)},
    "double_cosine": {1: 1 / 12, 2: PI / (4 * (3 * PI**2 - 16)), 3: PI / (16 * (2 * PI**2 - 15))},
    "wendland_c2": {1: 5 / 8, 2: 7 / (4 * PI), 3: 21 / (16 * PI)},
    "wendland_c4": {1: 3 / 4, 2: 9 / (4 * PI), 3: 495 / (256 * PI)},
    "wendland_c6": {1: 55 / 64, 2: 39 / (14 * PI), 3: 1365 / (512 * PI)},
    "dome": {1: 3 / 4, 2: 2 / PI, 3: 15 / (8 * PI)},
    "modified_dome": {1: 105 / 32, 2: 12 / PI, 3: 945 / (64 * PI)},
}

# m2 = int |q|^2 sigma f(q) d^d q, exact (computer algebra).
M2_EXACT = {
    "gaussian": {1: 0.5 - 3 * E9 / (math.sqrt(PI) * ERF3), 2: (1 - 10 * E9) / (1 - E9),
                 3: (1.5 * PI**1.5 * ERF3 - 63 * PI * E9) / (PI**1.5 * ERF3 - 6 * PI * E9)},
    "cubic_spline": {1: 1 / 3, 2: 31 / 49, 3: 9 / 10},
    "quartic_spline": {1: 5 / 12, 2: 9759 / 12208, 3: 23 / 20},
    "quintic_spline": {1: 1 / 2, 2: 2771 / 2868, 3: 7 / 5},
    "lucy_quartic": {1: 2 / 21, 2: 5 / 28, 3: 1 / 4},
    "new_quartic": {1: 104 / 315, 2: 30 / 49, 3: 11 / 13},
    "double_cosine": {1: 4 / 3 - 10 / PI**2,
                      2: 6 * (15 * PI**2 - PI**4 - 64) / (PI**2 * (16 - 3 * PI**2)),
                      3: (24 * PI**4 - 600 * PI**2 + 3780) / (10 * PI**4 - 75 * PI**2)},
    "wendland_c2": {1: 8 / 21, 2: 5 / 9, 3: 4 / 5},
    "wendland_c4": {1: 4 / 15, 2: 14 / 33, 3: 8 / 13},
    "wendland_c6": {1: 8 / 39, 2: 12 / 35, 3: 1 / 2},
    "dome": {1: 1 / 5, 2: 1 / 3, 3: 3 / 7},
    "modified_dome": {1: 0.0, 2: 0.0, 3: 0.0},      # the inverse filter's defining property
}

# docs/guide/theory.md §2.3 as printed (4 decimals; no 1D Wendland values; the Gaussian row is the
# untruncated d/2).
M2_TABLE = {
    "gaussian": {1: 0.5, 2: 1.0, 3: 1.5},
    "cubic_spline": {1: 0.3333, 2: 0.6327, 3: 0.9000},
    "quartic_spline": {1: 0.4167, 2: 0.7994, 3: 1.1500},
    "quintic_spline": {1: 0.5000, 2: 0.9662, 3: 1.4000},
    "lucy_quartic": {1: 0.0952, 2: 0.1786, 3: 0.2500},
    "new_quartic": {1: 0.3302, 2: 0.6122, 3: 0.8462},
    "double_cosine": {1: 0.3201, 2: 0.5970, 3: 0.8383},
    "wendland_c2": {2: 0.5556, 3: 0.8000},
    "wendland_c4": {2: 0.4242, 3: 0.6154},
    "wendland_c6": {2: 0.3429, 3: 0.5000},
    "dome": {1: 0.2000, 2: 0.3333, 3: 0.4286},
    "modified_dome": {},
}

# How many of (f, f', f'') are continuous at the support edge, i.e. reach 0 there.
EDGE_CONTINUOUS = {"gaussian": 0, "dome": 1, "modified_dome": 1, "new_quartic": 2}

# Theory: positive inside the support and non-increasing (the new quartic is the exception).
NOT_MONOTONE = {"new_quartic", "modified_dome"}

WITH_DEFECTS = {"gaussian", "new_quartic", "dome", "modified_dome"}

CASES = [(n, d) for n in kernels.names() for d in sorted(kernels.REGISTRY[n].sigma)]
SURFACE = {1: 2.0, 2: 2.0 * PI, 3: 4.0 * PI}


def radial_integral(k, h, power):
    """int |x|^power W d^d x, split at the kinks so quad never straddles one."""
    edges = [0.0] + [a * h for a in KINKS[k.name]] + [k.support * h]
    return sum(integrate.quad(lambda r: SURFACE[k.dim] * r ** (k.dim - 1 + power) * k.W(r, h), a, b,
                              epsabs=1e-14, epsrel=1e-13, limit=200)[0]
               for a, b in zip(edges, edges[1:]))


def test_every_kernel_of_the_study_is_registered():
    assert kernels.names() == sorted(SUPPORT)
    for table in (KINKS, REFERENCE_F, EXACT_SIGMA, M2_EXACT, M2_TABLE):
        assert set(table) == set(SUPPORT)
    for name, spec in kernels.REGISTRY.items():
        assert spec.support == SUPPORT[name]
        assert sorted(spec.sigma) == [1, 2, 3]


@pytest.mark.parametrize("name,dim", CASES)
def test_sigma_is_the_exact_constant(name, dim):
    assert kernels.get(name, dim).sigma == pytest.approx(EXACT_SIGMA[name][dim], rel=1e-14)


@pytest.mark.parametrize("name,dim", CASES)
def test_shape_matches_reference_formula(name, dim):
    k = kernels.get(name, dim)
    q = np.linspace(0.0, k.support, 1001)[:-1]
    np.testing.assert_allclose(k.W(q * 0.7, 0.7) / (k.sigma * 0.7**-dim), REFERENCE_F[name](q, dim),
                               rtol=1e-12, atol=1e-13)


@pytest.mark.parametrize("name,dim", CASES)
def test_value_and_derivative_together_are_the_same_numbers(name, dim):
    # W_dW (one pass where the kernel has a joint shape function) serves the assembly's moment
    # sums in place of W and dW: bit for bit the same values, across the branches and past the support.
    k = kernels.get(name, dim)
    r = np.linspace(0.0, 1.2 * k.support * 0.3, 2003)
    w, dw = k.W_dW(r, 0.3)
    np.testing.assert_array_equal(w, k.W(r, 0.3))
    np.testing.assert_array_equal(dw, k.dW(r, 0.3))


@pytest.mark.parametrize("name,dim", CASES)
def test_normalised(name, dim):
    assert abs(radial_integral(kernels.get(name, dim), 0.37, 0) - 1.0) < 1e-10


@pytest.mark.parametrize("name,dim", CASES)
def test_second_moment(name, dim):
    k = kernels.get(name, dim)
    m2 = radial_integral(k, 1.0, 2)
    assert abs(m2 - M2_EXACT[name][dim]) < 1e-10
    if dim in M2_TABLE[name]:
        # the table is the untruncated Gaussian: truncation lowers m2 by up to 3.8e-3 (3D)
        tol = 4e-3 if name == "gaussian" else 5.01e-5
        assert abs(m2 - M2_TABLE[name][dim]) < tol


@pytest.mark.parametrize("name,dim", CASES)
def test_derivatives_match_finite_differences(name, dim):
    k = kernels.get(name, dim)
    h = 0.8
    r = np.linspace(0.013, k.support * h - 0.013, 401)
    kinks = h * np.array(KINKS[name] + (0.0,))
    r = r[np.min(np.abs(r[:, None] - kinks[None, :]), axis=1) > 1e-3]
    eps = 1e-6
    fd1 = (k.W(r + eps, h) - k.W(r - eps, h)) / (2 * eps)
    fd2 = (k.dW(r + eps, h) - k.dW(r - eps, h)) / (2 * eps)
    scale = k.sigma * h**-dim
    np.testing.assert_allclose(k.dW(r, h), fd1, atol=1e-7 * scale / h)
    np.testing.assert_allclose(k.d2W(r, h), fd2, atol=1e-7 * scale / h**2)


@pytest.mark.parametrize("name,dim", CASES)
def test_smooth_at_origin(name, dim):
    # every kernel of the study has f'(0) = 0: no self force; and f'(q)/q -> f''(0), the limit
    # that the Laplacian needs at r = 0
    k = kernels.get(name, dim)
    h = 0.6
    assert k.dW(0.0, h) == 0.0
    r = 1e-7 * h
    assert k.dW(r, h) / r == pytest.approx(float(k.d2W(0.0, h)), rel=1e-5)


@pytest.mark.parametrize("name,dim", CASES)
def test_exactly_zero_beyond_support(name, dim):
    k = kernels.get(name, dim)
    h = 0.9
    edge = k.support * h
    r = np.concatenate([[edge, np.nextafter(edge, np.inf)], np.linspace(edge, 10 * edge, 997)])
    for fn in (k.W, k.dW, k.d2W):
        out = fn(r, h)
        assert out.shape == r.shape
        assert np.all(out == 0.0)
        assert fn(float(edge), h) == 0.0


@pytest.mark.parametrize("name,dim", CASES)
def test_continuity_at_support_edge(name, dim):
    """f, f', f'' reach 0 at the edge as far as the kernel is smooth there; the next one jumps."""
    k = kernels.get(name, dim)
    q_in = np.nextafter(k.support, 0.0)
    values = [fn(q_in, 1.0) / k.sigma for fn in (k.W, k.dW, k.d2W)]
    n = EDGE_CONTINUOUS.get(name, 3)
    for v in values[:n]:
        assert abs(v) < 1e-9
    if n < 3:
        assert abs(values[n]) > 1e-5
    # the documented jumps
    if name == "gaussian":
        assert values[0] == pytest.approx(E9, rel=1e-9)
        assert values[1] == pytest.approx(-6 * E9, rel=1e-9)
    elif name == "dome":
        assert values[1] == pytest.approx(-2.0, rel=1e-12)
    elif name == "new_quartic":
        assert values[2] == pytest.approx(-0.25, rel=1e-9)


@pytest.mark.parametrize("name,dim", [c for c in CASES if c[0] not in NOT_MONOTONE])
def test_positive_monotone(name, dim):
    k = kernels.get(name, dim)
    h = 1.0
    r = np.linspace(0.0, k.support * h, 2001)[:-1]
    w = k.W(r, h)
    assert np.all(w > 0.0)
    assert np.all(np.diff(w) <= 1e-15)
    assert np.all(k.dW(r, h) <= 0.0)


@pytest.mark.parametrize("dim", [1, 2, 3])
def test_new_quartic_negative_lobe_is_the_documented_defect(dim):
    k = kernels.get("new_quartic", dim)
    h = 1.0
    r = np.linspace(0.0, 2.0, 200001)[:-1]
    w = k.W(r, h) / k.sigma
    root = 1.6957063849441788      # zero of f between 1 and 2 (computer algebra)
    assert np.all(w[r < root - 1e-9] > 0.0)
    assert np.all(w[(r > root + 1e-9)] < 0.0)
    # minimum -19/12000 sigma at q = 9/5, where dW changes sign
    assert w.min() == pytest.approx(-19.0 / 12000.0, rel=1e-8)
    assert r[np.argmin(w)] == pytest.approx(1.8, abs=1e-5)
    assert float(k.W(1.8, h)) == pytest.approx(-19.0 / 12000.0 * k.sigma, rel=1e-13)
    dw = k.dW(r, h)
    assert np.all(dw[r < 1.8 - 1e-9] <= 0.0)
    assert np.all(dw[(r > 1.8 + 1e-9)] > 0.0)
    assert "-19/12000" in k.doc


def test_defects_are_documented():
    for name, spec in kernels.REGISTRY.items():
        assert spec.doc
        assert (kernels.DEFECTS_TAG in spec.doc) == (name in WITH_DEFECTS)
        assert bool(spec.defects) == (name in WITH_DEFECTS)
        if spec.defects:
            assert spec.doc.endswith(spec.defects)
            assert kernels.get(name, 2).defects == spec.defects
    # folding is idempotent
    spec = kernels.REGISTRY["dome"]
    assert dataclasses.replace(spec).doc == spec.doc


def test_wendland_uses_1d_functions_in_1d():
    for name in ("wendland_c2", "wendland_c4", "wendland_c6"):
        spec = kernels.REGISTRY[name]
        assert spec.shape(1) is spec.shapes_by_dim[1]
        assert spec.shape(2) == spec.shape(3) == (spec.f, spec.df, spec.d2f)
        q = np.array([0.5, 1.0])
        assert not np.allclose(spec.shape(1)[0](q), spec.f(q))


def test_shapes_by_dim_needs_a_sigma():
    cubic = kernels.REGISTRY["cubic_spline"]
    with pytest.raises(ValueError, match=r"dimensions \[4\] without a sigma"):
        dataclasses.replace(cubic, shapes_by_dim={4: cubic.shape(1)})


@pytest.mark.parametrize("name", kernels.names())
def test_broadcasting(name):
    k = kernels.get(name, 3)
    r = np.linspace(0.0, k.support * 1.2, 12).reshape(3, 4)
    h = np.array([0.5, 1.0, 1.5, 2.0])
    for fn in (k.W, k.dW, k.d2W):
        out = fn(r, h)
        assert out.shape == (3, 4)
        np.testing.assert_array_equal(out[:, 1], fn(r[:, 1], 1.0))
        assert np.ndim(fn(0.3, 1.0)) == 0


def test_cubic_closed_form_equals_truncated_powers():
    q = np.linspace(0.0, 2.5, 1001)
    f, df, d2f = _bspline([(2.0, 1.0 / 6.0, 3), (1.0, -4.0 / 6.0, 3)])
    spec = kernels.REGISTRY["cubic_spline"]
    np.testing.assert_allclose(spec.f(q), f(q), atol=1e-15)
    np.testing.assert_allclose(spec.df(q), df(q), atol=1e-15)
    np.testing.assert_allclose(spec.d2f(q), d2f(q), atol=1e-15)


def test_unknown_kernel_and_dimension():
    # A case key's value: the registry's CaseError names the key and the choices.
    with pytest.raises(CaseError, match="sph.kernel: unknown kernel 'nope'; choose one of gaussian, cubic_spline, "):
        kernels.get("nope", 2)
    with pytest.raises(ValueError, match="not defined in 4D"):
        kernels.get("cubic_spline", 4)


@pytest.mark.parametrize("name", kernels.names())
@pytest.mark.parametrize("dim", [0, 4])
def test_unsupported_dimension(name, dim):
    with pytest.raises(ValueError, match=f"kernel '{name}' is not defined in {dim}D"):
        kernels.get(name, dim)
