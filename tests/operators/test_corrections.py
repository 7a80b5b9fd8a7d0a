"""Consistency-restoring approximations (sphpoisson/operators/corrections.py) against theory.

Particle sets are built here with numpy: a uniform lattice of cell centres, the perturbed
lattice ``x + eta dx U(-1, 1)`` per axis (eta = 0.4999) and i.i.d. chaotic points, in 1D, 2D and
3D, in the unit box with no boundary particles: the supports of the rows near the walls are
truncated and those rows are always evaluated and asserted on.  Exactness is asserted where
theory guarantees it (FPM on linear fields, the inverse kernel on span{1, x, |x|^2}, CSPM on
constants and on lattice interiors), the failures theory predicts are measured against their
closed forms (CSPM's neglected off-diagonal moments, the Shepard shift at walls, the inverse
kernel's Laplacian on anisotropic quadratics), and the convergence orders for sin(6x) at fixed
h/dx are asserted as measured (ranges around the values printed in the test docstrings).
"""

import numpy as np
import pytest

from sphpoisson import kernels
from sphpoisson.operators import corrections
from sphpoisson.neighbours import pair_chunks

SETS = [("uniform", 0.0, 1.3), ("perturbed", 0.4999, 1.3), ("chaotic", 0.0, 2.0)]
SET_IDS = ["uniform", "eta0.4999", "chaotic"]
N_SIDE = {1: 64, 2: 24, 3: 10}
GRAD = np.array([2.0, -1.0, 0.5])


def particle_set(kind, d, n, eta=0.0, seed=1):
    """Positions, volumes and spacing of ``n**d`` particles in the unit box."""
    rng = np.random.default_rng(seed)
    dx = 1.0 / n
    if kind == "chaotic":
        x = rng.random((n**d, d))
    else:
        axis = (np.arange(n) + 0.5) * dx
        x = np.stack(np.meshgrid(*[axis] * d, indexing="ij"), axis=-1).reshape(-1, d)
        if kind == "perturbed":
            x = x + eta * dx * rng.uniform(-1.0, 1.0, x.shape)
    return x, np.full(len(x), dx**d), dx


def truncated_axes(x, radius):
    """Per row: how many axes have a wall inside the support (0 = interior row)."""
    return np.sum((x < radius) | (x > 1.0 - radius), axis=1)


def pair_sums(x, vol, kernel, h, f):
    """Plain SPH and the raw moments, summed here independently of the module under test.

    ``interp = sum V f W``, ``g0 = sum V f grad_i W``, ``gminus = sum V (f_j - f_i) grad_i W``,
    ``mcg = sum 2 V (f_j - f_i) F``, ``s0 = sum V W``, ``m1 = sum V W (x_j - x_i)``,
    ``M = sum V grad_i W (x) (x_j - x_i)``.
    """
    m, d = x.shape
    out = {"interp": np.zeros(m), "s0": np.zeros(m), "mcg": np.zeros(m), "g0": np.zeros((m, d)),
           "gminus": np.zeros((m, d)), "m1": np.zeros((m, d)), "M": np.zeros((m, d, d))}
    for _, i, j, r in pair_chunks(x, x, kernel.support * h, chunk=len(x)):   # one chunk: i is the row
        xji = x[j] - x[i]
        w = vol[j] * kernel.W(r, h)
        pos = r > 0
        grad = (np.where(pos, kernel.dW(r, h) / np.where(pos, r, 1.0), 0.0) * vol[j])[:, None] * (-xji)
        df = f[j] - f[i]
        out["interp"] += np.bincount(i, w * f[j], minlength=m)
        out["s0"] += np.bincount(i, w, minlength=m)
        out["mcg"] += np.bincount(i, 2.0 * np.einsum("na,na->n", grad, -xji) / np.where(pos, r * r, 1.0) * -df,
                                  minlength=m)
        for a in range(d):
            out["g0"][:, a] += np.bincount(i, grad[:, a] * f[j], minlength=m)
            out["gminus"][:, a] += np.bincount(i, grad[:, a] * df, minlength=m)
            out["m1"][:, a] += np.bincount(i, w * xji[:, a], minlength=m)
            for b in range(d):
                out["M"][:, a, b] += np.bincount(i, grad[:, a] * xji[:, b], minlength=m)
    return out


def run(x, vol, kernel, h, f, names=corrections.NAMES, detailed=False):
    fn = corrections.evaluate_detailed if detailed else corrections.evaluate
    return fn(x, vol, np.arange(len(x)), kernel, h, f, names)


def rel_l2(approx, exact, vol):
    """Volume-weighted relative L2 error (vector norms per particle for gradients)."""
    err = approx - exact
    if err.ndim == 2:
        err, exact = np.linalg.norm(err, axis=1), np.linalg.norm(exact, axis=1)
    return float(np.sqrt(np.sum(vol * err**2) / np.sum(vol * exact**2)))


def order(ns, errors):
    """Observed order p in error ~ dx^p (least-squares slope over the refinement)."""
    return float(np.polyfit(np.log(1.0 / np.asarray(ns, float)), np.log(errors), 1)[0])


# --- interface -------------------------------------------------------------------------------

def test_names_exact_and_shapes():
    assert set(corrections.EXACT) == set(corrections.NAMES)
    assert set(corrections.EXACT.values()) <= {"value", "gradient", "laplacian"}
    for d in (1, 2, 3):
        x, vol, dx = particle_set("perturbed", d, {1: 20, 2: 8, 3: 5}[d], 0.3)
        rows = np.arange(0, len(x), 3)
        f = np.cos(x.sum(axis=1))
        res, singular = corrections.evaluate(x, vol, rows, kernels.get("cubic_spline", d), 1.3 * dx, f,
                                             corrections.NAMES)
        assert set(res) == set(corrections.NAMES) and singular.shape == (len(rows),) and singular.dtype == bool
        for name, value in res.items():
            want = (len(rows), d) if corrections.EXACT[name] == "gradient" else (len(rows),)
            assert value.shape == want, name
    with pytest.raises(ValueError, match="unknown"):
        corrections.evaluate(x, vol, rows, kernels.get("cubic_spline", 3), 1.3 * dx, f, ["fpm", "mls"])


def test_results_do_not_depend_on_chunking_or_on_the_names_asked():
    x, vol, dx = particle_set("perturbed", 2, 20, 0.4999)
    k = kernels.get("wendland_c2", 2)
    f = np.sin(3 * x[:, 0]) * np.exp(x[:, 1])
    rows = np.arange(len(x))
    ref, s_ref = corrections.evaluate(x, vol, rows, k, 1.7 * dx, f, corrections.NAMES)
    small, s_small = corrections.evaluate(x, vol, rows, k, 1.7 * dx, f, corrections.NAMES, chunk=37)
    assert np.array_equal(s_ref, s_small)
    for name in corrections.NAMES:
        np.testing.assert_allclose(small[name], ref[name], rtol=1e-12, atol=1e-12)
        alone, _ = corrections.evaluate(x, vol, rows, k, 1.7 * dx, f, [name])
        np.testing.assert_allclose(alone[name], ref[name], rtol=1e-13, atol=1e-13)


# --- exactness -------------------------------------------------------------------------------

@pytest.mark.parametrize("kind,eta,h_over_dx", SETS, ids=SET_IDS)
@pytest.mark.parametrize("d", [1, 2, 3])
def test_fpm_reproduces_linear_fields_everywhere(d, kind, eta, h_over_dx):
    """The FPM system is the first-order Taylor expansion tested with (W, grad W); it is exact
    for linear f, so value and gradient are exact to round-off at every row, the truncated ones
    at the walls included (where sum V W drops to 0.76 in 1D, less at corners)."""
    x, vol, dx = particle_set(kind, d, N_SIDE[d], eta)
    k, h = kernels.get("cubic_spline", d), h_over_dx * dx
    f = 1.5 + x @ GRAD[:d]
    res, singular = run(x, vol, k, h, f, ["fpm", "fpm_gradient"])
    assert not singular.any()
    assert np.abs(res["fpm"] - f).max() < 1e-10
    assert np.abs(res["fpm_gradient"] - GRAD[:d]).max() < 1e-10
    s0 = pair_sums(x, vol, k, h, f)["s0"]
    assert s0.min() < 0.8 and truncated_axes(x, k.support * h).max() == d   # the walls are in


@pytest.mark.parametrize("kind,eta,h_over_dx", SETS, ids=SET_IDS)
@pytest.mark.parametrize("d", [1, 2, 3])
@pytest.mark.parametrize("kernel,scale", [("cubic_spline", 1.0), ("dome", 2.0)])
def test_inverse_kernel_reproduces_constants_linears_and_the_radial_quadratic(d, kind, eta, h_over_dx, kernel, scale):
    """The restored kernel satisfies the discrete moment conditions of the basis (1, xi, |xi|^2),
    so f = a + g.x + c|x|^2 has exact value, gradient and Laplacian 2dc at every regular row.
    The dome (support h) runs at twice h/dx for about the same neighbours.  A row whose one-sided
    support holds too few distinct radii (measured: one row at a 1D wall) is flagged instead."""
    x, vol, dx = particle_set(kind, d, N_SIDE[d], eta)
    k, h = kernels.get(kernel, d), scale * h_over_dx * dx
    c = 0.7
    f = 1.5 + x @ GRAD[:d] + c * np.einsum("na,na->n", x, x)
    res, flags = run(x, vol, k, h, f, ["inverse_kernel", "inverse_kernel_gradient", "inverse_kernel_laplacian"],
                     detailed=True)
    bad = flags["inverse_kernel"]
    assert bad.sum() <= (1 if d == 1 else 0)
    assert np.all(truncated_axes(x[bad], k.support * h) > 0)
    ok = ~bad
    assert np.abs(res["inverse_kernel"][ok] - f[ok]).max() < 1e-10
    assert np.abs(res["inverse_kernel_gradient"][ok] - (GRAD[:d] + 2 * c * x[ok])).max() < 1e-9
    assert np.abs(res["inverse_kernel_laplacian"][ok] - 2 * d * c).max() < 1e-8


@pytest.mark.parametrize("kind,eta,h_over_dx", SETS, ids=SET_IDS)
@pytest.mark.parametrize("d", [1, 2, 3])
def test_cspm_value_exact_on_constants_and_on_linears_only_in_a_lattice_interior(d, kind, eta, h_over_dx):
    """Shepard is zeroth-order consistent: exact for constants on any set.  On a linear field its
    error is the normalised first moment, ``g . sum V W (x_j - x_i) / sum V W`` (checked per row
    against sums done here): zero where the neighbourhood is symmetric (the interior of a
    lattice), up to about 0.3-0.5 h|g| at truncated walls (measured), and of order 0.1-0.3 h|g|
    in the interior under disorder."""
    x, vol, dx = particle_set(kind, d, N_SIDE[d], eta)
    k, h = kernels.get("cubic_spline", d), h_over_dx * dx
    const, singular = run(x, vol, k, h, np.full(len(x), 2.5), ["cspm"])
    assert not singular.any()
    assert np.abs(const["cspm"] - 2.5).max() < 1e-13
    g = GRAD[:d]
    f = 1.5 + x @ g
    lin, _ = run(x, vol, k, h, f, ["cspm"])
    err = lin["cspm"] - f
    sums = pair_sums(x, vol, k, h, f)
    np.testing.assert_allclose(err, sums["m1"] @ g / sums["s0"], atol=1e-13)
    walls = truncated_axes(x, k.support * h)
    scaled = np.abs(err) / (h * np.linalg.norm(g))
    assert scaled[walls > 0].max() > 0.2
    if kind == "uniform":
        assert scaled[walls == 0].max() < 1e-12
    else:
        assert scaled[walls == 0].max() > 0.05


@pytest.mark.parametrize("kind,eta", [("uniform", 0.0), ("perturbed", 0.4999)])
@pytest.mark.parametrize("d", [1, 2, 3])
def test_cspm_gradient_error_is_its_neglected_off_diagonal_moments(d, kind, eta):
    """CSPM divides by the diagonal of M = sum V grad_i W (x) (x_j - x_i) where KGC inverts M.  On
    a linear field g.x it returns (M g)_a / M_aa, so its error is sum_{b != a} M_ab g_b / M_aa
    (checked per row, M summed here): zero in 1D (CSPM = KGC), zero where M_ab vanishes by
    mirror symmetry (lattice interior and rows with one truncated axis), 0.3-0.5
    |g| at lattice corners and edges, and everywhere under disorder (rms 0.10-0.12 |g| in the
    interior, larger at the truncated rows; measured).  KGC from the same M is exact."""
    x, vol, dx = particle_set(kind, d, N_SIDE[d], eta)
    k, h = kernels.get("cubic_spline", d), 1.3 * dx
    g = GRAD[:d]
    f = 1.5 + x @ g
    res, singular = run(x, vol, k, h, f, ["cspm_gradient"])
    assert not singular.any()
    M = pair_sums(x, vol, k, h, f)["M"]
    diag = np.diagonal(M, axis1=1, axis2=2)
    predicted = np.einsum("mab,b->ma", M - np.einsum("ma,ab->mab", diag, np.eye(d)), g) / diag
    np.testing.assert_allclose(res["cspm_gradient"] - g, predicted, atol=1e-10)
    kgc = np.linalg.solve(M, np.einsum("mab,b->ma", M, g)[:, :, None])[:, :, 0]
    assert np.abs(kgc - g).max() < 1e-10
    err = np.linalg.norm(res["cspm_gradient"] - g, axis=1) / np.linalg.norm(g)
    walls = truncated_axes(x, k.support * h)
    if d == 1:
        assert err.max() < 1e-12
    elif kind == "uniform":
        assert err[walls <= 1].max() < 1e-12
        assert err[walls >= 2].max() > 0.25
    else:
        rms_in, rms_wall = np.sqrt(np.mean(err[walls == 0] ** 2)), np.sqrt(np.mean(err[walls > 0] ** 2))
        assert rms_in > 0.05 and rms_wall > rms_in


@pytest.mark.parametrize("d", [2, 3])
def test_inverse_kernel_laplacian_is_exact_for_anisotropic_quadratics_only_on_symmetric_supports(d):
    """x^2 - y^2 (harmonic) is W-orthogonal to (1, xi, |xi|^2) only on mirror-symmetric
    neighbourhoods: the Laplacian is exact there (lattice interior) and off by O(|H|) at
    truncated rows and under disorder (measured rms 0.2-0.3 |H| in a perturbed interior, about 1
    at the walls) - the inverse kernel restores radial, not full, second-order consistency."""
    for kind, eta in [("uniform", 0.0), ("perturbed", 0.4999)]:
        x, vol, dx = particle_set(kind, d, N_SIDE[d], eta)
        k, h = kernels.get("cubic_spline", d), 1.3 * dx
        f = x[:, 0] ** 2 - x[:, 1] ** 2
        res, singular = run(x, vol, k, h, f, ["inverse_kernel_laplacian"])
        assert not singular.any()
        err = np.abs(res["inverse_kernel_laplacian"]) / 2.0      # |H| = 2, exact Laplacian 0
        walls = truncated_axes(x, k.support * h)
        assert np.sqrt(np.mean(err[walls > 0] ** 2)) > 0.5
        if kind == "uniform":
            assert err[walls == 0].max() < 1e-10
        else:
            assert np.sqrt(np.mean(err[walls == 0] ** 2)) > 0.1


# --- convergence at fixed h/dx ----------------------------------------------------------------

# (d, set, eta, n list, order ranges per operator: all rows, truncated walls included).
CONVERGENCE = {
    "2d-perturbed": (2, "perturbed", 0.4999, [16, 32, 64, 128], {
        "fpm": (1.8, 2.2), "fpm_gradient": (1.1, 1.6), "cspm": (1.0, 1.45), "cspm_gradient": (-0.2, 0.35),
        "inverse_kernel": (1.8, 2.3), "inverse_kernel_gradient": (1.15, 1.65),
        "inverse_kernel_laplacian": (0.1, 0.5),
        "interp": (-0.2, 0.25), "gminus": (0.0, 0.45), "g0": (-1.1, -0.75), "mcg": (-1.05, -0.65)}),
    "3d-perturbed": (3, "perturbed", 0.4999, [8, 16, 32], {
        "fpm": (1.7, 2.1), "fpm_gradient": (1.5, 2.0), "cspm": (1.15, 1.6), "cspm_gradient": (0.4, 0.9),
        "inverse_kernel": (2.0, 2.45), "inverse_kernel_gradient": (1.45, 1.9),
        "inverse_kernel_laplacian": (0.25, 0.6),
        "interp": (0.25, 0.6), "gminus": (0.3, 0.7), "g0": (-0.85, -0.4), "mcg": (-0.85, -0.4)}),
    "1d-perturbed": (1, "perturbed", 0.4999, [64, 128, 256, 512, 1024], {
        "fpm": (1.9, 2.1), "fpm_gradient": (0.9, 1.15), "cspm": (0.95, 1.2), "cspm_gradient": (0.9, 1.15),
        "inverse_kernel": (2.85, 3.15), "inverse_kernel_gradient": (1.9, 2.3),
        "interp": (-0.2, 0.2), "gminus": (-0.05, 0.25), "g0": (-1.15, -0.85), "mcg": (-1.1, -0.8)}),
    "2d-uniform": (2, "uniform", 0.0, [16, 32, 64, 128], {
        "fpm": (1.9, 2.1), "fpm_gradient": (1.7, 2.0), "cspm": (1.4, 1.65), "cspm_gradient": (1.05, 1.4),
        "inverse_kernel": (2.4, 2.7), "inverse_kernel_gradient": (1.45, 1.7),
        "inverse_kernel_laplacian": (0.4, 0.6),
        "interp": (0.4, 0.65), "gminus": (0.4, 0.65), "g0": (-0.6, -0.4), "mcg": (-0.6, -0.4)}),
}
# Interior rows only (supports inside the box): the orders without the wall layer.
CONVERGENCE_INTERIOR = {
    "2d-perturbed": {"fpm": (1.85, 2.1), "fpm_gradient": (1.0, 1.35), "inverse_kernel_gradient": (1.0, 1.4),
                     "inverse_kernel_laplacian": (-0.15, 0.15), "cspm_gradient": (-0.15, 0.25)},
    "3d-perturbed": {"inverse_kernel_laplacian": (-0.1, 0.35), "cspm_gradient": (0.0, 0.5)},
    "1d-perturbed": {"inverse_kernel_laplacian": (0.9, 1.2)},
    "2d-uniform": {"fpm": (1.9, 2.1), "fpm_gradient": (1.9, 2.1), "cspm": (1.9, 2.1), "cspm_gradient": (1.9, 2.1),
                   "inverse_kernel": (3.8, 4.2), "inverse_kernel_gradient": (1.9, 2.1),
                   "inverse_kernel_laplacian": (1.9, 2.1)},
}


@pytest.mark.parametrize("case", list(CONVERGENCE))
def test_convergence_orders_for_sin6x_at_fixed_h_over_dx(case):
    """Observed orders of the relative L2 error for f = sin(6x), cubic spline, h = 1.3 dx, all
    rows (truncated supports at the walls), against plain SPH.  Measured (seed 1; interior rows
    in brackets where they differ):

    ============================  ===========  ===========  ============  ===========
    operator                      2D eta 0.5   3D eta 0.5   1D eta 0.5    2D lattice
    ============================  ===========  ===========  ============  ===========
    fpm                           1.98         1.88         1.99          1.98
    fpm_gradient                  1.34 (1.18)  1.78         1.04          1.89 (1.99)
    cspm (Shepard)                1.23         1.36         1.07          1.52 (1.99)
    cspm_gradient                 0.16 (0.09)  0.69 (0.29)  1.03          1.23 (1.99)
    inverse_kernel                2.06         2.21         3.01          2.57 (3.99)
    inverse_kernel_gradient       1.40 (1.19)  1.66         2.13          1.57 (1.99)
    inverse_kernel_laplacian      0.31 (0.00)  0.43 (0.12)  - (1.03)      0.49 (1.99)
    interpolation (plain)         0.08         0.43         -0.04         0.57
    G- (plain)                    0.26         0.51         0.09          0.54
    G0 (plain)                    -0.91        -0.63        -0.99         -0.51
    MCG (plain)                   -0.83        -0.62        -0.94         -0.51
    ============================  ===========  ===========  ============  ===========

    Theory.  A method exact for polynomials of degree p has a local error of the size of the
    first missing Taylor term: the value O(h^(p+1)), the gradient O(h^p), the Laplacian
    O(h^(p-1)), with one order more wherever mirror symmetry cancels the odd moments (lattice
    interiors).  FPM is first-order consistent: value 2, gradient 1 under disorder (2 on a
    lattice interior) - "order 1 to 2" overall, since at these resolutions the interior and the
    boundary layer mix.  Shepard (CSPM value) is zeroth-order consistent: order 1.  The CSPM
    gradient drops M's off-diagonal moments, which are O(1) random under disorder: it stalls
    like G-; on a lattice only the corner rows (area O(h^2), O(1) error) are wrong, giving L2
    order 1.  The inverse kernel is exact on span{1, x, |x|^2}: in 1D that is every quadratic
    (orders 3, 2, 1: second-order consistent); in 2D/3D anisotropic quadratics are exact only on
    symmetric supports, so under disorder it is first-order consistent with a better constant
    (value 2, gradient 1) and its Laplacian stalls at an O(1) floor in the interior (no 1/h
    growth: linears are exact); on a lattice interior it reaches 4, 2, 2.  Rows with a truncated
    support form a layer of measure O(h); an O(h^q) error confined to it adds O(h^(q+1/2)) to the
    L2 norm, which is why whole-box orders sit half an order above the wall rows' own: e.g. the
    inverse-kernel Laplacian (O(1) at walls) shows 0.5 on a lattice, the lattice FPM gradient
    tends to 1.5.  Plain SPH is not consistent under disorder at fixed h/dx: interpolation and
    G- stall at O(1) floors, G0 and MCG grow like 1/h (order -1); on a lattice only the wall
    layer spoils them (0.5, and -0.5 for the 1/h ones).  3D runs at coarse n are pre-asymptotic
    (orders between the interior and the wall values), hence wider ranges there.
    """
    d, kind, eta, ns, expected = CONVERGENCE[case]
    k = kernels.get("cubic_spline", d)
    errors, interior_errors = {}, {}
    for n in ns:
        x, vol, dx = particle_set(kind, d, n, eta)
        h = 1.3 * dx
        f = np.sin(6.0 * x[:, 0])
        grad = np.zeros_like(x)
        grad[:, 0] = 6.0 * np.cos(6.0 * x[:, 0])
        exact = {"value": f, "gradient": grad, "laplacian": -36.0 * f}
        res, singular = run(x, vol, k, h, f)
        # One 1D wall row at n = 64 has too few distinct radii for the inverse kernel (flagged).
        assert singular.sum() <= (1 if d == 1 else 0) and all(np.all(np.isfinite(v)) for v in res.values())
        plain = pair_sums(x, vol, k, h, f)
        res.update(interp=plain["interp"], gminus=plain["gminus"], g0=plain["g0"], mcg=plain["mcg"])
        kinds = dict(corrections.EXACT, interp="value", gminus="gradient", g0="gradient", mcg="laplacian")
        inner = truncated_axes(x, k.support * h) == 0
        for name in expected.keys() | CONVERGENCE_INTERIOR[case].keys():
            errors.setdefault(name, []).append(rel_l2(res[name], exact[kinds[name]], vol))
            interior_errors.setdefault(name, []).append(
                rel_l2(res[name][inner], exact[kinds[name]][inner], vol[inner]))
    for label, table, errs in [("all rows", expected, errors), ("interior", CONVERGENCE_INTERIOR[case], interior_errors)]:
        for name, (lo, hi) in table.items():
            p = order(ns, errs[name])
            assert lo < p < hi, f"{case} {label} {name}: order {p:.2f} not in ({lo}, {hi}); errors {errs[name]}"
    # The stalls are floors, not slow convergence: the plain errors stay O(0.1) under disorder.
    if kind == "perturbed":
        assert min(errors["interp"]) > 0.1 and min(errors["gminus"]) > 0.15
        assert errors["fpm"][-1] < 0.1 * errors["interp"][-1]


# --- near-singular systems --------------------------------------------------------------------

@pytest.mark.parametrize("d", [1, 2, 3])
def test_near_singular_rows_are_flagged_fall_back_and_stay_finite(d):
    """A chaotic set at h/dx = 1.0 with a lone particle (nothing in its support), plus, in 2D and
    3D, an isolated nearly collinear triple (offset 1e-12 dx: FPM's 3x3 system in 2D is singular
    to working precision though not exactly): every result is finite, the flagged rows are
    counted, and they hold exactly the documented fallbacks (FPM -> Shepard value and G-
    gradient; inverse kernel -> FPM where FPM is regular, else the same; its Laplacian -> MCG;
    CSPM gradient -> G-).  The lone particle keeps its own value, zero gradient and Laplacian."""
    rng = np.random.default_rng(7)
    n = {1: 200, 2: 900, 3: 4000}[d]
    dx = n ** (-1.0 / d)
    k = kernels.get("cubic_spline", d)
    h = 1.0 * dx
    radius = k.support * h
    x = rng.random((n, d))
    lone = np.full(d, 0.5)
    triple = np.full(d, 0.2)
    x = x[(np.linalg.norm(x - lone, axis=1) > 2 * radius) & (np.linalg.norm(x - triple, axis=1) > 3 * radius)]
    extra = [lone]
    if d > 1:
        step = np.zeros(d)
        step[0] = 0.5 * h
        bend = np.zeros(d)
        bend[1] = 1e-12 * dx
        extra += [triple, triple + step, triple + 2 * step + bend]
    x = np.vstack([x, *extra])
    vol = np.full(len(x), dx**d)
    f = np.sin(6.0 * x[:, 0]) + x.sum(axis=1)
    res, flags = run(x, vol, k, h, f, detailed=True)
    _, singular = run(x, vol, k, h, f)
    for name, value in res.items():
        assert np.all(np.isfinite(value)), name
    counts = {name: int(mask.sum()) for name, mask in flags.items()}
    lone_row = len(x) - len(extra)
    for name in ("cspm_gradient", "fpm", "inverse_kernel", "inverse_kernel_laplacian"):
        assert flags[name][lone_row], name
    assert not flags["cspm"].any()
    assert counts["fpm"] >= (1 if d == 1 else 4)
    if d > 1:
        assert flags["fpm"][-3:].all() and flags["inverse_kernel"][-3:].all()
    assert np.array_equal(singular, np.any(np.stack(list(flags.values())), axis=0))
    plain = pair_sums(x, vol, k, h, f)
    fb = flags["fpm"]
    np.testing.assert_allclose(res["fpm"][fb], plain["interp"][fb] / plain["s0"][fb], rtol=1e-13)
    np.testing.assert_allclose(res["fpm_gradient"][fb], plain["gminus"][fb], rtol=1e-12, atol=1e-12)
    ib = flags["inverse_kernel"]
    np.testing.assert_allclose(res["inverse_kernel"][ib], res["fpm"][ib], rtol=1e-14)
    np.testing.assert_allclose(res["inverse_kernel_gradient"][ib], res["fpm_gradient"][ib], rtol=1e-14)
    np.testing.assert_allclose(res["inverse_kernel_laplacian"][ib], plain["mcg"][ib], rtol=1e-10, atol=1e-8)
    cb = flags["cspm_gradient"]
    np.testing.assert_allclose(res["cspm_gradient"][cb], plain["gminus"][cb], rtol=1e-12, atol=1e-12)
    assert res["fpm"][lone_row] == pytest.approx(f[lone_row], rel=1e-14)
    assert not np.any(res["inverse_kernel_gradient"][lone_row]) and res["inverse_kernel_laplacian"][lone_row] == 0.0


# --- the inverse kernel's restoring polynomial -------------------------------------------------

@pytest.mark.parametrize("d", [1, 2, 3])
def test_restoring_polynomial_is_the_modified_dome(d):
    """Continuum: P = c (a - q^2) with a = mu4/mu2, c = mu2/(mu4 - mu2^2).  For the dome kernel
    (support h) that is a = (d+2)/(d+6), c = (d+4)(d+6)/8; for the Gaussian it is the
    super-Gaussian (a = d/2 + 1, c = 1), up to the truncation at 3h (0.1-2 %).  Discrete: in a
    lattice interior (dome, h = 8 dx; 5 dx in 3D) the per-particle polynomial has no linear tilt
    and is within 5 % of the continuum (measured 0.5-4 %: the dome is only C0, so its lattice
    moments converge slowly in h/dx); at the walls the tilt beta_1 is large
    (the one-sided correction)."""
    dome = kernels.get("dome", d)
    b0, b2 = corrections.continuum_inverse_polynomial(dome)
    assert b0 == pytest.approx((d + 4) * (d + 2) / 8, rel=1e-8)
    assert b2 == pytest.approx(-(d + 4) * (d + 6) / 8, rel=1e-8)
    g0, g2 = corrections.continuum_inverse_polynomial(kernels.get("gaussian", d))
    assert g0 == pytest.approx(d / 2 + 1, rel=0.03) and g2 == pytest.approx(-9.0, rel=0.03)
    n, h_over_dx = {1: (200, 8.0), 2: (60, 8.0), 3: (24, 5.0)}[d]
    x, vol, dx = particle_set("uniform", d, n)
    h = h_over_dx * dx
    beta, singular = corrections.inverse_kernel_polynomial(x, vol, np.arange(len(x)), dome, h)
    assert not singular.any()
    walls = truncated_axes(x, dome.support * h)
    inner = walls == 0
    assert np.abs(beta[inner, 1:d + 1]).max() < 1e-12
    assert np.abs(beta[inner, 0] / b0 - 1).max() < 0.05 and np.abs(beta[inner, -1] / b2 - 1).max() < 0.05
    assert np.abs(beta[walls > 0, 1:d + 1]).max() > 10.0
