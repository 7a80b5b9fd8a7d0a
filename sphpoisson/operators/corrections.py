"""Consistency-restoring particle approximations of a scalar field: CSPM, FPM, inverse kernels.

Section numbers (§) refer to docs/guide/theory.md.  Notation of
§1 there: ``x_ij = x_i - x_j``, ``grad_i W_ij = (dW/dr)
x_ij / r``.  Write ``xi = x_j - x_i = x_ji`` and ``F_ij = -(dW/dr)/r >= 0`` (monotone kernels),
so that ``grad_i W_ij = F_ij xi``.  Every method below is, per evaluated particle ``i``, a few
row sums over the pairs ``(i, j)`` (self pair included: it carries ``W(0)``; it adds nothing to
any term with a factor ``xi``) and, for the corrected ones, one small dense solve; the sums are
``np.bincount`` row sums over chunks of :func:`sphpoisson.neighbours.pair_chunks` and the
solves are batched ``np.linalg.solve`` on ``(m, k, k)`` stacks.  Sums use the support radius
``rho = kernel.support * h`` as length scale (``xi/rho`` is at most 1), so the small systems are
dimensionless with O(1) entries and their condition estimate means the same at any ``h``.

=============================  ===================================================================
name                           approximation at particle i (sums over j with volumes ``V_j``)
=============================  ===================================================================
``cspm``                       Shepard / CSPM function, ``sum V f_j W / sum V W`` (§5.2)
``cspm_gradient``              CSPM first derivative (Chen, Beraun & Carney 1999, §5.2):
                               ``g_a = sum V (f_j - f_i) d_a W / M_aa`` (no sum on ``a``) with
                               ``M = sum V grad_i W (x) (x_j - x_i)``
``fpm``, ``fpm_gradient``      FPM (Liu, Xie & Liu 2005; §5.3): ``(f_i, grad f_i)`` from the
                               ``(d+1) x (d+1)`` system of the moments of ``(W, grad W)`` against
                               ``(1, x_j - x_i)``
``inverse_kernel``,            inverse kernel with the modified dome-shaped restoring polynomial
``inverse_kernel_gradient``,   (§5.4, our reconstruction below): value, gradient and Laplacian of
``inverse_kernel_laplacian``   the local fit ``c0 + c1 . xi + c2 |xi|^2`` weighted by ``W``
=============================  ===================================================================

CSPM gradient and the kernel gradient correction (KGC, §3.1)
------------------------------------------------------------
Both start from the first-order Taylor expansion of the difference gradient,
``sum_j V_j (f_j - f_i) d_a W_ij = sum_b M_ab d_b f_i + O(h)``, with the d x d moment matrix
``M_ab = sum_j V_j d_a W_ij (x_j - x_i)_b = sum_j V_j F_ij xi_a xi_b`` (symmetric for a radial
kernel; ``M -> I`` in the continuum).  KGC (``grad_renormalized`` in
:mod:`sphpoisson.operators`) inverts all of ``M``; the CSPM derivative of Chen, Beraun & Carney
keeps only its diagonal, ``g_a = sum_j V (f_j - f_i) d_a W / M_aa``, i.e. it neglects the
off-diagonal moments ``M_ab``, which vanish where the neighbourhood is mirror-symmetric about
particle i along axis a or b (on a lattice: the interior and the flat walls, not the edges and
corners).  So on a linear field ``f = g . x`` CSPM's error is exactly
``err_a = sum_{b != a} M_ab g_b / M_aa``: exact on lattice interiors and flat lattice walls
(and always in 1D, where CSPM is KGC), wrong at lattice edges and corners and everywhere under
disorder (most at truncated walls, where the one-sided support makes ``M`` far from
diagonal).  KGC is exact for linear fields on every set; CSPM is cheaper (no solve) and never
ill-conditioned except for an empty direction.  This is the "original CSPM" of Chen, Beraun & Carney (§5.2); some texts
call the full-matrix version CSPM too, which is KGC.

FPM
---
Multiply the expansion ``f_j = f_i + grad f_i . xi`` by the test functions ``W_ij`` and
``d_a W_ij`` and sum: unknowns ``u = (f_i, rho grad f_i)``,

    ``[ sum V W          sum V W xi^T/rho          ] u = [ sum V f_j W          ]``
    ``[ rho sum V gradW  sum V gradW (x) xi        ]     [ rho sum V f_j gradW  ]``

(not symmetric; the lower-right block is ``M``).  Exact for every linear field on any particle
set with enough neighbours (truncated supports at walls included), to round-off: the expansion
is exact there.  Its error on smooth fields is the quadratic Taylor term: ``O(h^2)`` for the
value, ``O(h)`` for the gradient under disorder or at walls (``O(h^2)`` on lattice interiors,
where odd moments cancel).

Inverse kernels with the modified dome-shaped kernel (§5.4; our reconstruction)
-------------------------------------------------------------------------------
The paper ("A high-order SPH method by introducing inverse kernels", Chinese J. Aeronautics
2017) and Silva & Meneguette's adaptation were not available; only the latter's abstract was
seen: the inverse SPH filter "finds a polynomial that restores higher orders of consistency",
the dome-shaped quadratic ``1 - q^2`` "has a formulation very similar to the inverse filter",
and adapting that quadratic gives "a new consistency-restoring polynomial".  Our reading:

* Continuum.  SPH smoothing is ``<f> = f + (mu_2 h^2 / 2d) lap f + O(h^4)``
  (``mu_k = int q^k w``).  Its inverse filter to that order is a kernel ``P(q) W`` with the
  restoring polynomial ``P(q) = c (a - q^2)`` - the dome shape ``1 - q^2`` with a modified
  constant - fixed by ``int P W = 1`` and ``int q^2 P W = 0``: ``a = mu_4 / mu_2``,
  ``c = mu_2 / (mu_4 - mu_2^2)``.  For the Gaussian this is Monaghan's super-Gaussian
  ``(d/2 + 1 - q^2) e^{-q^2}`` (``a = d/2 + 1``, ``c = 1``); with the dome kernel itself
  (``kernel = "dome"``, support h) it is ``(d+4)(d+6)/8 ((d+2)/(d+6) - q^2)(1 - q^2)``; with a
  flat (top-hat) weight it would be exactly the modified dome kernel ``a' - q^2`` with
  ``a' = (d+2)/(d+4)`` - a weight we do not use, since a top-hat makes the moment sums jump
  whenever a neighbour crosses the rim.  :func:`continuum_inverse_polynomial` gives ``c a`` and
  ``-c`` (in the units of ``beta`` below) for any kernel, by quadrature.
* Particles ("the adaptation").  The continuum constants are not consistent on a discrete or
  truncated neighbourhood, so every particle gets its own polynomial
  ``P_i(xi) = beta_0 + beta_1 . xi/rho + beta_2 |xi|^2/rho^2`` (the modified dome, tilted by
  ``beta_1`` where the support is one-sided: our stand-in for the paper's near-boundary
  treatment, which is unknown) from the discrete moment conditions
  ``sum_j V_j P_i(xi) W_ij p(xi) = e_0`` with ``p = (1, xi/rho, |xi|^2/rho^2)``, i.e.
  ``A_i beta = e_0`` with the symmetric ``(d+2) x (d+2)`` moment matrix
  ``A_i = sum_j V_j W_ij p p^T``.  The inverse-kernel value is ``sum_j V_j f_j P_i W_ij``.  This is
  moving least squares with the reduced quadratic basis ``(1, xi, |xi|^2)``; the same solve
  ``c = A_i^-1 sum_j V_j W_ij p f_j`` gives the whole local fit, and we read the gradient and the
  Laplacian off it (least-squares derivatives; the paper's "combination of LS and MLS" is our
  guess at this): ``f_i = c_0``, ``grad f_i = c_1 / rho``, ``lap f_i = 2 d c_2 / rho^2``.
  :func:`inverse_kernel_polynomial` returns ``beta``.
* What it reproduces: every function in ``span{1, x, |x|^2}`` exactly (value, gradient and
  Laplacian), on any set.  Anisotropic quadratics (``x^2 - y^2``, ``xy``) are orthogonal to the
  basis only on mirror-symmetric neighbourhoods (lattice interiors: there the value is exact for
  every cubic, error ``O(h^4)``, gradient and Laplacian for every quadratic, error ``O(h^2)``);
  under disorder or at a wall they leak
  into ``c_2``, so the Laplacian is exact only for radial quadratics and stalls at an ``O(1)``
  floor at fixed ``h/dx`` (no ``1/h`` growth: linear fields are exact), the gradient is first
  order and the value second order, like FPM.  In 1D the basis holds every quadratic, so there
  the method is second-order consistent (value, gradient, Laplacian errors ``O(h^3, h^2, h)``).

Near-singular systems and fallbacks
-----------------------------------
A row is flagged when its system is singular to working precision (a lone particle, too few or
collinear neighbours, ``h/dx`` too small): for the ``k x k`` systems the condition bound
``||A||_F^k / |det A|`` (``>= cond(A)``) above :data:`SINGULAR_CONDITION`, or anything not finite;
for CSPM's diagonal a ratio ``max M_aa / min M_aa`` above it or a ``M_aa <= 0``.  Flagged rows get
a lower-order approximation, never NaN or Inf:

* ``cspm``: Shepard denominator ``sum V W <= 0`` (not reachable with ``W(0) > 0``) -> plain
  interpolation ``sum V f_j W``;
* ``cspm_gradient`` -> difference gradient G- ``sum V (f_j - f_i) grad_i W``;
* ``fpm`` -> Shepard value; ``fpm_gradient`` -> G-;
* ``inverse_kernel`` / ``_gradient`` -> the FPM result where FPM's system is regular, else
  Shepard / G- (the inverse kernel needs ``d + 2`` well-placed neighbours, FPM ``d + 1``);
* ``inverse_kernel_laplacian`` -> Brookshaw (MCG) ``sum 2 V (f_j - f_i) F_ij``.

:func:`evaluate` returns the union of the flagged rows of the requested operators;
:func:`evaluate_detailed` returns them per operator.
"""

import math

import numpy as np

from ..batched import SINGULAR_CONDITION, singular_rows

from ..neighbours import pair_chunks


NAMES = ("cspm", "cspm_gradient", "fpm", "fpm_gradient", "inverse_kernel",
         "inverse_kernel_gradient", "inverse_kernel_laplacian")

EXACT = {"cspm": "value", "cspm_gradient": "gradient", "fpm": "value", "fpm_gradient": "gradient",
         "inverse_kernel": "value", "inverse_kernel_gradient": "gradient",
         "inverse_kernel_laplacian": "laplacian"}

# Groups of row sums each operator needs (fallbacks included).
_NEEDS = {
    "cspm": {"shepard"},
    "cspm_gradient": {"M", "diff"},
    "fpm": {"shepard", "m1", "fpm", "M", "diff"},
    "inverse_kernel": {"shepard", "m1", "fpm", "M", "diff", "ik"},
    "inverse_kernel_laplacian": {"shepard", "m1", "ik", "mcg"},
}
_NEEDS["fpm_gradient"] = _NEEDS["fpm"]
_NEEDS["inverse_kernel_gradient"] = _NEEDS["inverse_kernel"]


def _sym(d):
    return [(a, b) for a in range(d) for b in range(a, d)]


def _shapes(d):
    """Shape of each accumulated row sum (per row) and the group it belongs to."""
    return {"s0": ((), "shepard"), "sf": ((), "shepard"), "m1": ((d,), "m1"),
            "M": ((d, d), "M"), "n": ((d,), "diff"), "g0": ((d,), "fpm"), "gf": ((d,), "fpm"),
            "w2": ((d, d), "ik"), "w3": ((d,), "ik"), "w4": ((), "ik"), "wf1": ((d,), "ik"),
            "wf2": ((), "ik"), "lap": ((), "mcg")}


def _row_sums(held_x, held_volume, rows, kernel, h, field, groups, chunk):
    """Accumulate the row sums of ``groups`` over the pairs of ``rows`` (dimensionless units).

    With ``xi = (x_j - x_i)/rho``, ``w = V_j W_ij`` and ``F = V_j F_ij rho^2``:
    ``s0 = sum w``, ``sf = sum w f_j``, ``m1 = sum w xi``, ``M = sum F xi xi^T``,
    ``n = sum F (f_j - f_i) xi``, ``g0 = sum F xi``, ``gf = sum F f_j xi``,
    ``w2 = sum w xi xi^T``, ``w3 = sum w xi |xi|^2``, ``w4 = sum w |xi|^4``, ``wf1 = sum w f_j xi``,
    ``wf2 = sum w f_j |xi|^2``, ``lap = sum F (f_j - f_i)``.
    """
    m, d = len(rows), held_x.shape[1]
    rho = kernel.support * h
    sums = {k: np.zeros((m,) + shape) for k, (shape, g) in _shapes(d).items() if g in groups}
    row_x = held_x[rows]
    f_rows = field[rows]
    for start, i, j, r in pair_chunks(row_x, held_x, rho, chunk):
        mc = min(chunk, m - start)
        blk = slice(start, start + mc)

        def add(key, weights, index=()):
            sums[key][(blk,) + index] += np.bincount(i, weights=weights, minlength=mc)

        xi = (held_x[j] - row_x[start + i]) / rho
        vol = held_volume[j]
        f_j = field[j]
        if groups & {"shepard", "m1", "ik"}:
            w = vol * kernel.W(r, h)
        if groups & {"M", "diff", "fpm", "mcg"}:
            # grad_i W_ij = F_ij (x_j - x_i); the self pair (r = 0) has no gradient.
            pos = r > 0
            F = np.where(pos, -kernel.dW(r, h) / np.where(pos, r, 1.0), 0.0) * (vol * rho * rho)
        if groups & {"diff", "mcg"}:
            df = f_j - f_rows[start + i]
        if "shepard" in groups:
            add("s0", w)
            add("sf", w * f_j)
        if "m1" in groups:
            for a in range(d):
                add("m1", w * xi[:, a], (a,))
        if "M" in groups:
            for a, b in _sym(d):
                add("M", F * xi[:, a] * xi[:, b], (a, b))
        if "diff" in groups:
            for a in range(d):
                add("n", F * df * xi[:, a], (a,))
        if "fpm" in groups:
            for a in range(d):
                add("g0", F * xi[:, a], (a,))
                add("gf", F * f_j * xi[:, a], (a,))
        if "ik" in groups:
            q2 = np.einsum("na,na->n", xi, xi)
            wq2 = w * q2
            for a, b in _sym(d):
                add("w2", w * xi[:, a] * xi[:, b], (a, b))
            for a in range(d):
                add("w3", wq2 * xi[:, a], (a,))
                add("wf1", w * f_j * xi[:, a], (a,))
            add("w4", wq2 * q2)
            add("wf2", wq2 * f_j)
        if "mcg" in groups:
            add("lap", F * df)
    for key in ("M", "w2"):
        if key in sums:
            for a, b in _sym(d):
                sums[key][:, b, a] = sums[key][:, a, b]
    return sums


def _solve(A, b):
    """Batched ``A^-1 b`` on the regular rows; returns ``(x, singular)`` (singular rows: 0)."""
    bad = singular_rows(A) | ~np.all(np.isfinite(b), axis=1)
    x = np.zeros_like(b)
    ok = ~bad
    if ok.any():
        x[ok] = np.linalg.solve(A[ok], b[ok][:, :, None])[:, :, 0]
    bad |= ~np.all(np.isfinite(x), axis=1)
    x[bad] = 0.0
    return x, bad


def _fpm_system(s, d):
    A = np.empty((len(s["s0"]), d + 1, d + 1))
    A[:, 0, 0] = s["s0"]
    A[:, 0, 1:] = s["m1"]
    A[:, 1:, 0] = s["g0"]
    A[:, 1:, 1:] = s["M"]
    return A, np.concatenate([s["sf"][:, None], s["gf"]], axis=1)


def _ik_matrix(s, d):
    A = np.empty((len(s["s0"]), d + 2, d + 2))
    A[:, 0, 0] = s["s0"]
    A[:, 0, 1:d + 1] = A[:, 1:d + 1, 0] = s["m1"]
    A[:, 0, d + 1] = A[:, d + 1, 0] = np.trace(s["w2"], axis1=1, axis2=2)
    A[:, 1:d + 1, 1:d + 1] = s["w2"]
    A[:, 1:d + 1, d + 1] = A[:, d + 1, 1:d + 1] = s["w3"]
    A[:, d + 1, d + 1] = s["w4"]
    return A


def _results(sums, names, d, rho):
    """Operators and their flagged rows from the row sums."""
    s = sums
    out, flags = {}, {}
    # Lower-order pieces, always finite.
    if "s0" in s:
        ok = np.isfinite(s["s0"]) & (s["s0"] > 0)
        shepard = np.where(ok, s["sf"] / np.where(ok, s["s0"], 1.0), s["sf"])
        flags["cspm"] = ~ok
        out["cspm"] = shepard
    if "n" in s:
        gminus = s["n"] / rho                       # sum V (f_j - f_i) grad_i W
        diag = np.diagonal(s["M"], axis1=1, axis2=2)
        with np.errstate(all="ignore"):
            bad = (~np.all(np.isfinite(diag), axis=1) | ~np.all(diag > 0, axis=1)
                   | (diag.max(axis=1) > SINGULAR_CONDITION * diag.min(axis=1)))
        out["cspm_gradient"] = np.where(bad[:, None], gminus, gminus / np.where(diag > 0, diag, 1.0))
        flags["cspm_gradient"] = bad
    if "g0" in s:
        u, bad = _solve(*_fpm_system(s, d))
        out["fpm"] = np.where(bad, shepard, u[:, 0])
        out["fpm_gradient"] = np.where(bad[:, None], gminus, u[:, 1:] / rho)
        flags["fpm"] = flags["fpm_gradient"] = bad
    if "w4" in s:
        b = np.concatenate([s["sf"][:, None], s["wf1"], s["wf2"][:, None]], axis=1)
        c, bad = _solve(_ik_matrix(s, d), b)
        flags["inverse_kernel"] = flags["inverse_kernel_gradient"] = flags["inverse_kernel_laplacian"] = bad
        if "fpm" in out:
            out["inverse_kernel"] = np.where(bad, out["fpm"], c[:, 0])
            out["inverse_kernel_gradient"] = np.where(bad[:, None], out["fpm_gradient"], c[:, 1:d + 1] / rho)
        if "lap" in s:
            mcg = 2.0 * s["lap"] / rho**2           # Brookshaw: sum 2 V (f_j - f_i) F_ij
            out["inverse_kernel_laplacian"] = np.where(bad, mcg, 2.0 * d * c[:, d + 1] / rho**2)
    return {n: out[n] for n in names}, {n: flags[n] for n in names}


def _prepare(held_x, held_volume, rows, field):
    held_x = np.asarray(held_x, dtype=float)
    if held_x.ndim == 1:
        held_x = held_x[:, None]
    held_volume = np.asarray(held_volume, dtype=float)
    field = np.asarray(field, dtype=float)
    rows = np.asarray(rows, dtype=np.intp)
    if held_volume.shape != (len(held_x),) or field.shape != (len(held_x),):
        raise ValueError("held_volume and field need one value per held particle")
    return held_x, held_volume, rows, field


def evaluate_detailed(held_x, held_volume, rows, kernel, h, field, names, chunk=1 << 15):
    """As :func:`evaluate`, but the flagged rows per operator: ``(results, {name: (m,) bool})``."""
    names = list(names)
    unknown = [n for n in names if n not in EXACT]
    if unknown:
        raise ValueError(f"unknown correction operator(s) {unknown}; available: {', '.join(NAMES)}")
    held_x, held_volume, rows, field = _prepare(held_x, held_volume, rows, field)
    if not names:
        return {}, {}
    groups = set().union(*(_NEEDS[n] for n in names))
    sums = _row_sums(held_x, held_volume, rows, kernel, h, field, groups, chunk)
    return _results(sums, names, held_x.shape[1], kernel.support * h)


def evaluate(held_x, held_volume, rows, kernel, h, field, names, chunk=1 << 15):
    """Apply the correction operators ``names`` to ``field`` at the particles ``rows``.  Not collective.

    Parameters
    ----------
    held_x : (n, d) array
        Positions of every held particle (the rows and all their neighbours).
    held_volume : (n,) array
        Particle volumes ``V_j``.
    rows : (m,) int array
        Indices into the held arrays of the particles to evaluate at.
    kernel : sphpoisson.kernels.Kernel
        From ``kernels.get(name, dim)``; its support radius is ``kernel.support * h``.
    h : float
        Smoothing length.
    field : (n,) array
        The field at every held particle.
    names : iterable of str
        Operators from :data:`NAMES`.
    chunk : int
        Rows per pair chunk (memory bound; the results do not depend on it beyond round-off).

    Returns
    -------
    results : dict
        ``name -> (m,)`` (values, Laplacians) or ``(m, d)`` (gradients) array; always finite for
        finite input.
    singular : (m,) bool array
        Rows where a requested operator's system was numerically singular and its documented
        lower-order fallback was used.
    """
    results, flags = evaluate_detailed(held_x, held_volume, rows, kernel, h, field, names, chunk)
    singular = np.zeros(len(np.asarray(rows)), dtype=bool)
    for mask in flags.values():
        singular |= mask
    return results, singular


def inverse_kernel_polynomial(held_x, held_volume, rows, kernel, h, chunk=1 << 15):
    """Per-row restoring polynomial of the inverse kernel: ``(beta (m, d+2), singular (m,))``.

    The restored kernel of row ``i`` is ``W_ij (beta_0 + beta_1 . xi + beta_2 |xi|^2)`` with
    ``xi = (x_j - x_i) / (kernel.support * h)``; singular rows get ``beta = 0``.
    """
    held_x, held_volume, rows, field = _prepare(held_x, held_volume, rows, np.zeros(len(held_x)))
    d = held_x.shape[1]
    s = _row_sums(held_x, held_volume, rows, kernel, h, field, {"shepard", "m1", "ik"}, chunk)
    e0 = np.zeros((len(rows), d + 2))
    e0[:, 0] = 1.0
    return _solve(_ik_matrix(s, d), e0)


def continuum_inverse_polynomial(kernel, samples=200001):
    """``(beta_0, beta_2)`` of the continuum restoring polynomial of ``kernel`` (full support).

    ``P(q) W`` with ``P = c (a - q^2)``, ``a = mu_4/mu_2``, ``c = mu_2/(mu_4 - mu_2^2)``,
    ``mu_k = int |q|^k w(q) d^dq`` (radial quadrature), written in the variable of
    :func:`inverse_kernel_polynomial`, ``|xi| = q / support``: ``beta_0 = c a``,
    ``beta_2 = -c support^2``.
    """
    d = kernel.dim
    q = np.linspace(0.0, kernel.support, samples)
    surface = 2.0 * math.pi ** (d / 2) / math.gamma(d / 2)
    w = kernel.W(q, 1.0) * surface * q ** (d - 1)
    trapezoid = getattr(np, "trapezoid", None) or np.trapz     # renamed in numpy 2
    mu = [trapezoid(w * q**k, q) for k in (0, 2, 4)]
    mu2, mu4 = mu[1] / mu[0], mu[2] / mu[0]
    c = mu2 / (mu4 - mu2 * mu2)
    return c * mu4 / mu2 / mu[0], -c * kernel.support**2 / mu[0]
