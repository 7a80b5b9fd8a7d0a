"""Domain geometry (sphpoisson.geometry.domain, shapes): exact distances, closest points, mirror
images, dummy sites and wall points for every shape, checked against brute force and exact
results."""

import itertools
import math

import numpy as np
import pytest
from scipy.spatial import cKDTree

from sphpoisson.geometry.domain import extended_count, layers
from sphpoisson.errors import CaseError
from sphpoisson.geometry.shapes import SHAPES, make_domain
from sphpoisson.particles import unravel

BOXES = {
    "box1": ("box", [[-0.5, 1.5]]),
    "box2": ("box", [[0.0, 1.0], [-1.0, 1.0]]),
    "box3": ("box", [[0.0, 1.0], [0.0, 2.0], [-1.0, 0.5]]),
    "lshape": ("lshape", [[0.0, 2.0], [-1.0, 1.0]]),
    "disk": ("disk", [[0.0, 2.0], [1.0, 2.0]]),
    "ball": ("ball", [[0.0, 1.0], [0.0, 1.0], [0.0, 1.5]]),
}
ALL = sorted(BOXES)


def domain(key):
    return make_domain(*BOXES[key])


def reference_inside(D, x):
    """Inside tests written independently of the module."""
    lo, hi = D.lo, D.hi
    inbox = np.all((x > lo) & (x < hi), axis=1)
    if D.shape == "box":
        return inbox
    if D.shape == "lshape":
        m = 0.5 * (lo + hi)
        return inbox & ~((x[:, 0] >= m[0]) & (x[:, 1] >= m[1]))
    c, R = 0.5 * (lo + hi), 0.5 * np.min(hi - lo)
    return np.linalg.norm(x - c, axis=1) < R


def lshape_vertices(D):
    (lx, ly), (hx, hy) = D.lo, D.hi
    xm, ym = 0.5 * (D.lo + D.hi)
    return np.array([(lx, ly), (hx, ly), (hx, ym), (xm, ym), (xm, hy), (lx, hy)])


def boundary_samples(D, s):
    """Dense points on the boundary and the worst gap g: every boundary point has a sample
    within g (so brute-force distances exceed the exact ones by at most sqrt(D^2 + g^2) - D)."""
    if D.shape == "box":
        pts = []
        for a in range(D.dim):
            for v in (D.lo[a], D.hi[a]):
                axes = [np.linspace(D.lo[b], D.hi[b], int(np.ceil((D.hi[b] - D.lo[b]) / s)) + 1)
                        for b in range(D.dim) if b != a]
                grids = np.meshgrid(*axes, indexing="ij") if axes else []
                p = np.empty((grids[0].size if axes else 1, D.dim))
                for b, g in zip([b for b in range(D.dim) if b != a], grids):
                    p[:, b] = g.ravel()
                p[:, a] = v
                pts.append(p)
        return np.concatenate(pts), s * math.sqrt(max(D.dim - 1, 0)) / 2
    if D.shape == "lshape":
        V = lshape_vertices(D)
        pts = []
        for k in range(6):
            a, b = V[k], V[(k + 1) % 6]
            t = np.linspace(0, 1, int(np.ceil(np.linalg.norm(b - a) / s)) + 1)
            pts.append(a + t[:, None] * (b - a))
        return np.concatenate(pts), s / 2
    c, R = 0.5 * (D.lo + D.hi), 0.5 * np.min(D.hi - D.lo)
    if D.dim == 2:
        N = int(np.ceil(2 * np.pi * R / s))
        t = 2 * np.pi * np.arange(N) / N
        return c + R * np.stack([np.cos(t), np.sin(t)], 1), None
    # latitude-longitude rings: polar spacing s, azimuthal spacing <= s on every ring
    th = np.linspace(0, np.pi, int(np.ceil(np.pi * R / s)) + 1)
    pts = []
    for t in th:
        N = max(1, int(np.ceil(2 * np.pi * R * np.sin(t) / s)))
        p = 2 * np.pi * np.arange(N) / N
        pts.append(np.stack([np.sin(t) * np.cos(p), np.sin(t) * np.sin(p), np.full(N, np.cos(t))], 1))
    return c + R * np.concatenate(pts), None


def probe_points(D, rng, n=1500):
    """Random points in and around the box, plus clusters at every corner (re-entrant too)."""
    lo, hi = D.lo, D.hi
    pad = 0.3 * (hi - lo)
    pts = [rng.uniform(lo - pad, hi + pad, (n, D.dim))]
    corners = np.array(list(itertools.product(*[(lo[a], hi[a]) for a in range(D.dim)])))
    if D.shape == "lshape":
        corners = lshape_vertices(D)
    for c in corners:
        pts.append(c + rng.uniform(-0.1, 0.1, (60, D.dim)))
    return np.concatenate(pts)


# ---- sdf, inside, measure -----------------------------------------------------------------

@pytest.mark.parametrize("key", ALL)
def test_sdf_is_exact_against_brute_force(key):
    D = domain(key)
    rng = np.random.default_rng(1)
    x = probe_points(D, rng)
    s = 2e-3
    samples, gap = boundary_samples(D, s)
    brute, _ = cKDTree(samples).query(x)
    d = D.sdf(x)
    # Samples lie on the boundary: the exact distance never exceeds the brute-force one ...
    assert np.all(np.abs(d) <= brute + 1e-12)
    # ... and exceeds it by at most the sampling gap.
    if gap is not None:
        bound = np.sqrt(d ** 2 + gap ** 2) - np.abs(d)
    else:
        r = np.linalg.norm(x - 0.5 * (D.lo + D.hi), axis=1)
        bound = np.sqrt(d ** 2 + r * 0.5 * np.min(D.hi - D.lo) * (1.5 * s) ** 2) - np.abs(d)
    assert np.all(brute - np.abs(d) <= bound + 1e-12)
    # sign: an independent inside test (points off the boundary)
    off = brute > 1e-9
    assert np.array_equal((d < 0)[off], reference_inside(D, x)[off])
    assert np.array_equal(D.inside(x), d < 0)
    assert np.array_equal(D.lattice_mask(x), d < 0)


def test_sdf_exact_values_at_corners():
    box = make_domain("box", [[0, 1], [0, 1]])
    # outside a corner: the Euclidean distance to the corner (max of planes would give 0.4)
    assert box.sdf(np.array([[-0.3, -0.4]]))[0] == pytest.approx(0.5, abs=1e-15)
    assert box.sdf(np.array([[0.5, 0.5]]))[0] == pytest.approx(-0.5, abs=1e-15)
    b3 = make_domain("box", [[0, 1]] * 3)
    assert b3.sdf(np.array([[1.1, 1.2, 1.2]]))[0] == pytest.approx(0.3, abs=1e-15)
    L = make_domain("lshape", [[0, 1], [0, 1]])
    # inside near the re-entrant corner: distance to the corner point
    assert L.sdf(np.array([[0.47, 0.46]]))[0] == pytest.approx(-0.05, abs=1e-15)
    # in the removed quarter: distance to the nearer internal wall
    assert L.sdf(np.array([[0.6, 0.55]]))[0] == pytest.approx(0.05, abs=1e-15)
    # beyond the convex corner (1, 0.5)
    assert L.sdf(np.array([[1.3, 0.9]]))[0] == pytest.approx(0.5, abs=1e-15)
    # on the boundary: exactly zero and not inside
    on = np.array([[0.5, 0.75], [0.75, 0.5], [0.0, 0.3], [0.5, 0.5]])
    assert np.all(L.sdf(on) == 0) and not L.inside(on).any()


@pytest.mark.parametrize("key", ALL)
def test_measure(key):
    D = domain(key)
    side = D.hi - D.lo
    R = 0.5 * np.min(side)
    exact = {"box": np.prod(side), "lshape": 0.75 * np.prod(side), "disk": np.pi * R ** 2,
             "ball": 4 / 3 * np.pi * R ** 3}[D.shape]
    assert D.measure == pytest.approx(exact, rel=1e-14)
    rng = np.random.default_rng(2)
    n = 400_000
    frac = D.inside(rng.uniform(D.lo, D.hi, (n, D.dim))).mean()
    sigma = math.sqrt(frac * (1 - frac) / n) * np.prod(side)
    assert abs(frac * np.prod(side) - D.measure) <= 5 * sigma + 1e-12


def test_make_domain_rejects_bad_input():
    with pytest.raises(CaseError, match="domain.shape: unknown shape 'torus'; choose one of box, lshape, "):
        make_domain("torus", [[0, 1], [0, 1]])
    with pytest.raises(ValueError, match="dim"):
        make_domain("lshape", [[0, 1]] * 3)
    with pytest.raises(ValueError, match="dim"):
        make_domain("ball", [[0, 1]] * 2)
    with pytest.raises(ValueError, match="dim"):
        make_domain("disk", [[0, 1]])
    with pytest.raises(ValueError, match="lo < hi"):
        make_domain("box", [[1, 0], [0, 1]])
    with pytest.raises(ValueError):
        make_domain("box", [[0, 1, 2]])
    assert set(SHAPES) == {"box", "lshape", "disk", "ball", "mesh"}
    assert make_domain("box", [[0, 1], [0, 2]]).parts == ("xmin", "xmax", "ymin", "ymax")
    assert make_domain("lshape", [[0, 1], [0, 2]]).parts == ("wall",)


def test_results_do_not_depend_on_chunking():
    # Every rank computing a point gets the same bits, whatever else it computes with it.
    D = domain("lshape")
    x = probe_points(D, np.random.default_rng(3), n=300_000)
    s, (f, n, p) = D.sdf(x), D.closest(x)
    a, b = 1234, 201_000
    assert np.array_equal(D.sdf(x[a:b]), s[a:b])
    f2, n2, p2 = D.closest(x[a:b])
    assert np.array_equal(f2, f[a:b]) and np.array_equal(n2, n[a:b]) and np.array_equal(p2, p[a:b])


# ---- closest ------------------------------------------------------------------------------

def facets_through(D, foot):
    """(normal, plane point, part, facet order) of every flat facet containing ``foot``."""
    out = []
    if D.shape == "box":
        for a in range(D.dim):
            for s, v in ((0, D.lo[a]), (1, D.hi[a])):
                if foot[a] == v:
                    n = np.zeros(D.dim)
                    n[a] = 2 * s - 1
                    out.append((n, v, a, 2 * a + s))
        return out
    (lx, ly), (hx, hy) = D.lo, D.hi
    xm, ym = 0.5 * (D.lo + D.hi)
    segs = [(0, xm, +1, (ym, hy)), (1, ym, +1, (xm, hx)), (1, ly, -1, (lx, hx)),
            (0, hx, +1, (ly, ym)), (1, hy, +1, (lx, xm)), (0, lx, -1, (ly, hy))]
    for k, (a, v, s, (t0, t1)) in enumerate(segs):
        if foot[a] == v and t0 <= foot[1 - a] <= t1:
            n = np.zeros(2)
            n[a] = s
            out.append((n, v, a, k))
    return out


@pytest.mark.parametrize("key", ALL)
def test_closest_foot_normal_part(key):
    D = domain(key)
    x = probe_points(D, np.random.default_rng(4))
    foot, normal, part = D.closest(x)
    d = D.sdf(x)
    assert np.all(np.abs(D.sdf(foot)) <= 1e-12)
    assert np.allclose(np.linalg.norm(x - foot, axis=1), np.abs(d), rtol=0, atol=1e-12)
    assert np.allclose(np.linalg.norm(normal, axis=1), 1.0, rtol=0, atol=1e-14)
    assert part.dtype == np.int64 and np.all((part >= 0) & (part < len(D.parts)))
    if D.shape in ("disk", "ball"):
        assert np.allclose(x, foot + d[:, None] * normal, atol=1e-12)
        return
    for i in range(len(x)):
        fac = facets_through(D, foot[i])
        assert fac, "foot on no facet"
        if len(fac) == 1:
            # a smooth foot: x = foot + sdf * n with the facet's outward normal
            n, v, a, idx = fac[0]
            assert np.array_equal(normal[i], n)
            assert np.allclose(x[i], foot[i] + d[i] * n, atol=1e-12)
        else:
            # corner foot: farthest plane, ties to the lowest facet index
            plane = [n @ x[i] - n[a] * v for n, v, a, _ in fac]
            best = max(range(len(fac)), key=lambda k: (plane[k], -fac[k][3]))
            assert np.array_equal(normal[i], fac[best][0])
        if D.shape == "box":
            assert part[i] == [f[3] for f in fac if np.array_equal(f[0], normal[i])][0]


def test_closest_corner_rule_examples():
    box = make_domain("box", [[0, 1], [0, 1]])
    foot, n, p = box.closest(np.array([[-0.1, -0.3], [-0.3, -0.3], [0.5, 0.5], [0.9, 0.5]]))
    assert np.array_equal(foot[0], [0, 0]) and np.array_equal(n[0], [0, -1]) and p[0] == 2
    assert np.array_equal(n[1], [-1, 0]) and p[1] == 0              # tie: lowest part index
    assert np.array_equal(foot[2], [0, 0.5]) and p[2] == 0          # inside tie: xmin
    assert np.array_equal(n[3], [1, 0]) and p[3] == 1
    L = make_domain("lshape", [[0, 1], [0, 1]])
    foot, n, _ = L.closest(np.array([[0.45, 0.48], [0.6, 0.55], [1.2, 0.55], [1.125, 0.625]]))
    # inside, lower-left of the re-entrant corner: foot = corner, normal of the nearer plane y = ym
    assert np.array_equal(foot[0], [0.5, 0.5]) and np.array_equal(n[0], [0, 1])
    assert np.allclose(foot[1], [0.6, 0.5]) and np.array_equal(n[1], [0, 1])
    # outside beyond the convex corner (1, 0.5): dominant violated plane x = 1 ...
    assert np.array_equal(foot[2], [1, 0.5]) and np.array_equal(n[2], [1, 0])
    # ... and an exact tie (both planes 1/8 away) goes to the lower facet, y = ym
    assert np.array_equal(n[3], [0, 1])
    ball = make_domain("ball", [[0, 2]] * 3)
    foot, n, _ = ball.closest(np.array([[1.0, 1.0, 1.0]]))
    assert np.array_equal(n[0], [1, 0, 0]) and np.array_equal(foot[0], [2, 1, 1])


# ---- mirror images ------------------------------------------------------------------------

def lattice(lo, hi, n):
    n = np.asarray(n)
    dx = (np.asarray(hi, float) - lo) / n
    idx = unravel(np.arange(np.prod(n)), tuple(n))
    return np.asarray(lo, float) + (idx + 0.5) * dx, dx


def check_image_structure(D, x, im, radius):
    m = len(im["src"])
    d = D.dim
    assert im["pos"].shape == (m, d) and im["steps_part"].shape == (m, d)
    assert im["steps_foot"].shape == (m, d, d) and im["steps_normal"].shape == (m, d, d)
    assert im["steps_dist"].shape == (m, d)
    s = D.sdf(im["pos"])
    assert np.all(s > 0) and np.all(s <= radius * (1 + 1e-12))
    # the chain reproduces the image: p_{k+1} = p_k + 2 dist_k n_k, foot_k = p_k + dist_k n_k
    p = x[im["src"]].copy()
    used = im["steps_part"] >= 0
    for k in range(d):
        assert np.allclose(im["steps_foot"][:, k], p + im["steps_dist"][:, k, None] * im["steps_normal"][:, k],
                           atol=1e-12)
        p = p + 2 * im["steps_dist"][:, k, None] * im["steps_normal"][:, k]
        if k:
            assert np.all(used[:, k - 1] | ~used[:, k])      # used steps come first
    assert np.allclose(p, im["pos"], atol=1e-12)
    assert np.all(used[:, 0])
    assert np.all(im["steps_dist"][~used] == 0) and np.all(im["steps_normal"][~used] == 0)
    assert np.all((im["steps_dist"][used] >= 0) & (im["steps_dist"][used] <= radius * (1 + 1e-12)))
    # the first reflection's foot is on the wall itself
    assert np.all(np.abs(D.sdf(im["steps_foot"][:, 0])) <= 1e-12)
    # ordered by source, then by subset
    assert np.all(np.diff(im["src"]) >= 0)


@pytest.mark.parametrize("key", ALL)
def test_mirror_images_outside_within_radius(key):
    D = domain(key)
    rng = np.random.default_rng(5)
    x = rng.uniform(D.lo, D.hi, (6000, D.dim))
    radius = 0.15 * np.min(D.hi - D.lo)
    im = D.mirror_images(x, radius)
    assert len(im["src"]) > 50
    assert np.all(D.inside(x[im["src"]]))
    check_image_structure(D, x, im, radius)
    if D.shape in ("disk", "ball"):
        # one image, across the closest wall point
        assert len(np.unique(im["src"])) == len(im["src"])
        s = D.sdf(x[im["src"]])
        assert np.allclose(D.sdf(im["pos"]), -s, atol=1e-12)
        assert np.allclose(D.closest(im["pos"])[0], D.closest(x[im["src"]])[0], atol=1e-12)
        near = np.flatnonzero((D.sdf(x) < 0) & (D.sdf(x) >= -radius))
        assert np.array_equal(np.unique(im["src"]), near)


@pytest.mark.parametrize("key", ["box2", "box3", "lshape"])
def test_reflection_is_an_isometry(key):
    D = domain(key)
    rng = np.random.default_rng(6)
    x = rng.uniform(D.lo, D.hi, (4000, D.dim))
    radius = 0.15 * np.min(D.hi - D.lo)
    im = D.mirror_images(x, radius)
    # group images by their chain of planes (normals and plane offsets of every step)
    nsteps = (im["steps_part"] >= 0).sum(1)
    key_rows = np.concatenate([im["steps_normal"].reshape(len(nsteps), -1),
                               np.einsum("mkd,mkd->mk", im["steps_normal"], im["steps_foot"])], axis=1)
    key_rows = np.where(np.abs(key_rows) < 1e-300, 0.0, key_rows)
    groups = {}
    for i, row in enumerate(np.round(key_rows, 12)):
        groups.setdefault(row.tobytes(), []).append(i)
    checked = 0
    for members in groups.values():
        if len(members) < 2:
            continue
        members = np.asarray(members)[:200]
        a, b = x[im["src"][members]], im["pos"][members]
        da = np.linalg.norm(a[:, None] - a[None], axis=-1)
        db = np.linalg.norm(b[:, None] - b[None], axis=-1)
        assert np.allclose(da, db, atol=1e-12)
        checked += 1
    assert checked >= (3 if D.dim == 2 else 6)


@pytest.mark.parametrize("n", [(20, 10), (8, 6, 10)])
def test_box_lattice_images_land_on_dummy_sites(n):
    box = [[0.0, 1.0], [-1.0, 1.0], [0.0, 2.0]][:len(n)]
    D = make_domain("box", box)
    x, dx = lattice(D.lo, D.hi, n)
    # below half the thinnest side: each axis has one wall within reach (the box rule)
    radius = 2.6 * np.min(dx)
    assert radius < 0.5 * np.min(D.hi - D.lo)
    im = D.mirror_images(x, radius)
    check_image_structure(D, x, im, radius)
    _, sites = D.dummy_sites(D.lo, dx, n, radius)
    dist, j = cKDTree(sites).query(im["pos"])
    assert np.all(dist <= 1e-12)
    assert len(np.unique(j)) == len(j)          # no two images on one site
    # ... and they are exactly the dummy sites within the radius (corner images included)
    within = D.sdf(sites) <= radius
    assert np.array_equal(np.sort(j), np.flatnonzero(within))


def test_box_corner_image_counts():
    D = make_domain("box", [[0, 1], [0, 1]])
    r = 0.1
    x = np.array([[0.03, 0.04],      # within r of both walls and of the corner: 3
                  [0.08, 0.09],      # within r of both walls, 0.12 from the corner: 2
                  [0.05, 0.5],       # one wall: 1
                  [0.5, 0.5],        # none
                  [0.96, 0.97]])     # the opposite corner: 3
    im = D.mirror_images(x, r)
    assert np.bincount(im["src"], minlength=5).tolist() == [3, 2, 1, 0, 3]
    got = im["pos"][im["src"] == 0]
    assert np.allclose(got, [[-0.03, 0.04], [0.03, -0.04], [-0.03, -0.04]], atol=1e-15)
    assert im["steps_part"][im["src"] == 0].tolist() == [[0, -1], [2, -1], [0, 2]]
    assert np.allclose(im["pos"][im["src"] == 4], [[1.04, 0.97], [0.96, 1.03], [1.04, 1.03]])
    # a 2D lattice: 3 images for every source within r of a corner, 1 per wall otherwise
    pts, dx = lattice(D.lo, D.hi, (25, 25))
    r = 2.6 * dx[0]
    im = D.mirror_images(pts, r)
    dd = np.minimum(pts - D.lo, D.hi - pts)
    walls = (dd <= r).sum(1)
    expected = walls + ((walls == 2) & (np.linalg.norm(dd, axis=1) <= r))
    assert np.array_equal(np.bincount(im["src"], minlength=len(pts)), expected)
    # 3D: 7 images for a source near a corner
    D3 = make_domain("box", [[0, 1]] * 3)
    im = D3.mirror_images(np.array([[0.02, 0.03, 0.01]]), 0.1)
    assert len(im["src"]) == 7
    assert im["steps_part"].tolist() == [[0, -1, -1], [2, -1, -1], [0, 2, -1], [4, -1, -1],
                                         [0, 4, -1], [2, 4, -1], [0, 2, 4]]


@pytest.mark.parametrize("n", [(20, 20), (24, 16), (30, 12)])
def test_lshape_images_cover_once(n):
    D = make_domain("lshape", [[0.0, 2.0], [-1.0, 1.0]])
    x, dx = lattice(D.lo, D.hi, n)
    x = x[D.lattice_mask(x)]
    radius = 2.6 * np.max(dx)
    im = D.mirror_images(x, radius)
    check_image_structure(D, x, im, radius)
    pos = im["pos"]
    # no duplicates: distinct images at least half a cell apart (on the lattice: a cell)
    nn, _ = cKDTree(pos).query(pos, k=2)
    assert np.all(nn[:, 1] >= 0.5 * np.min(dx))
    # images land on lattice sites, and are exactly the extended-lattice sites within radius
    _, sites = D.dummy_sites(D.lo, dx, n, radius)
    dist, j = cKDTree(sites).query(pos)
    assert np.all(dist <= 1e-12)
    assert np.array_equal(np.sort(j), np.arange(len(sites)))
    # images in the removed quarter come only from the two arms (none from the lower-left quadrant)
    m = 0.5 * (D.lo + D.hi)
    inq = np.all(pos > m, axis=1) & np.all(pos < D.hi, axis=1)
    assert inq.sum() > 0
    src = x[im["src"][inq]]
    assert not np.any(np.all(src < m, axis=1))
    # and each such image is closest to the foot of its reflection
    foot, _, _ = D.closest(pos[inq])
    assert np.allclose(foot, im["steps_foot"][inq, 0], atol=1e-12)
    # density: images + interior around test points near the walls and corners count like a
    # full lattice
    allp = cKDTree(np.concatenate([x, pos]))
    full, _ = lattice(D.lo - 1, D.hi + 1, (np.asarray(n) * 2))
    full = cKDTree(full[np.all(np.isfinite(full), axis=1)])
    probes = np.concatenate([lshape_vertices(D), m + np.array([[-0.05, -0.03], [0.0, 0.2], [0.2, 0.0],
                                                               [-0.1, 0.1], [0.1, -0.1]])])
    rho = 2.5 * np.max(dx)
    for p in probes:
        if D.sdf(p[None])[0] > 0:
            continue
        assert len(allp.query_ball_point(p, rho)) == len(full.query_ball_point(p, rho))


def test_lshape_diagonal_tie_goes_to_the_vertical_wall():
    D = make_domain("lshape", [[0, 1], [0, 1]])
    # the two sources whose images are the same point of the diagonal of Q
    x = np.array([[0.45, 0.55], [0.55, 0.45]])
    im = D.mirror_images(x, 0.1)
    q = np.all(im["pos"] > 0.5, axis=1)
    assert q.sum() == 1 and im["src"][q][0] == 0
    assert np.allclose(im["pos"][q][0], [0.55, 0.55])
    assert np.array_equal(im["steps_normal"][q][0, 0], [1, 0])
    # perturbed lattice: still no image in Q from two sources at the same point
    rng = np.random.default_rng(7)
    pts, dx = lattice(D.lo, D.hi, (40, 40))
    pts = pts + 0.3 * dx * rng.uniform(-1, 1, pts.shape)
    pts = pts[D.inside(pts)]
    im = D.mirror_images(pts, 2.6 * dx[0])
    check_image_structure(D, pts, im, 2.6 * dx[0])
    inq = np.all(im["pos"] > 0.5, axis=1) & np.all(im["pos"] < 1, axis=1)
    foot, _, _ = D.closest(im["pos"][inq])
    assert np.allclose(foot, im["steps_foot"][inq, 0], atol=1e-12)


def test_lshape_convex_corners_get_corner_images():
    D = make_domain("lshape", [[0, 1], [0, 1]])
    x = np.array([[0.97, 0.48], [0.48, 0.96]])     # near (1, 0.5) and near (0.5, 1)
    im = D.mirror_images(x, 0.1)
    assert np.bincount(im["src"]).tolist() == [3, 3]
    assert np.allclose(im["pos"][im["src"] == 0], [[1.03, 0.48], [0.97, 0.52], [1.03, 0.52]])
    assert np.allclose(im["pos"][im["src"] == 1], [[0.52, 0.96], [0.48, 1.04], [0.52, 1.04]])


# ---- dummy sites --------------------------------------------------------------------------

def test_layers_and_count():
    assert layers((0.1, 0.2), 2 * 1.5 * 0.1) == (3, 2)
    assert layers((0.1,), 0.31) == (4,)
    assert extended_count((10, 20), (3, 2)) == 16 * 24
    # explicit layers (boundary.layers, periodic axes) define the index space instead
    D = make_domain("box", [[0, 1], [0, 2]])
    index, x = D.dummy_sites(D.lo, (0.1, 0.2), (10, 10), 0.2, nlayers=(3, 0))
    assert len(index) == extended_count((10, 10), (3, 0)) - 100
    assert np.all(np.abs(x[:, 1] - 1) < 1) and x[:, 0].min() == pytest.approx(-0.25)
    with pytest.raises(ValueError):
        D.dummy_sites(D.lo, 0.1, (10,), 0.2)


@pytest.mark.parametrize("n", [(13,), (10, 7), (5, 6, 4)])
def test_box_dummy_sites_are_the_full_extended_layers(n):
    D = make_domain("box", [[0.0, 1.0], [-1.0, 1.0], [0.0, 2.0]][:len(n)])
    dx = (D.hi - D.lo) / np.asarray(n)
    radius = 2.6 * np.max(dx)
    L = layers(dx, radius)
    ext = tuple(a + 2 * b for a, b in zip(n, L))
    e = np.arange(extended_count(n, L), dtype=np.int64)
    idx = unravel(e, ext) - np.asarray(L)
    outside = np.any((idx < 0) | (idx >= np.asarray(n)), axis=1)
    index, x = D.dummy_sites(D.lo, dx, n, radius)
    assert index.dtype == np.int64
    assert np.array_equal(index, e[outside])
    # bit for bit what boundary.generate_boundary computes
    assert np.array_equal(x, D.lo + (idx[outside] + 0.5) * dx)


@pytest.mark.parametrize("key,n", [("lshape", (24, 16)), ("disk", (40, 20)), ("ball", (12, 12, 18)),
                                   ("box2", (10, 20))])
def test_dummy_sites_shape_and_slices(key, n):
    D = domain(key)
    dx = (D.hi - D.lo) / np.asarray(n)
    radius = 2.3 * np.max(dx)
    index, x = D.dummy_sites(D.lo, dx, n, radius)
    L = layers(dx, radius)
    ext = tuple(a + 2 * b for a, b in zip(n, L))
    assert np.array_equal(x, D.lo + (unravel(index, ext) - np.asarray(L) + 0.5) * dx)
    s = D.sdf(x)
    assert np.all(s > 0)
    if D.shape != "box":
        assert np.all(s <= radius * (1 + 1e-9))
        # complete: every extended cell outside within the radius is there
        allx = D.lo + (unravel(np.arange(extended_count(n, L)), ext) - np.asarray(L) + 0.5) * dx
        sa = D.sdf(allx)
        assert np.array_equal(index, np.flatnonzero((sa > 0) & (sa <= radius * (1 + 1e-9))))
        # with the interior sites they cover the band: any point outside within radius (less
        # a cell diagonal) lies in a cell holding an interior or a dummy particle
        interior = allx[D.lattice_mask(allx)]
        rng = np.random.default_rng(8)
        probe = rng.uniform(D.lo - radius, D.hi + radius, (20000, D.dim))
        ps = D.sdf(probe)
        probe = probe[(ps > 0) & (ps <= radius - np.linalg.norm(dx))]
        dist, _ = cKDTree(np.concatenate([x, interior])).query(probe)
        assert np.all(dist <= 0.5 * np.linalg.norm(dx) + 1e-12)
    # slices of a partition give the same set, bit for bit
    total = extended_count(n, L)
    cuts = [0, 1, total // 3, total // 3 + 7, total - 1, total]
    parts = [D.dummy_sites(D.lo, dx, n, radius, a, b) for a, b in zip(cuts[:-1], cuts[1:])]
    assert np.array_equal(np.concatenate([p[0] for p in parts]), index)
    assert np.array_equal(np.concatenate([p[1] for p in parts]), x)


def test_dummy_sites_scale_to_a_million():
    D = make_domain("ball", [[0, 1]] * 3)
    n = (96, 96, 96)
    dx = np.full(3, 1 / 96)
    radius = 2.6 / 96
    total = extended_count(n, layers(dx, radius))
    assert total > 10 ** 6
    index, x = D.dummy_sites(D.lo, dx, n, radius)
    # the shell volume over the cell volume, to a few per cent
    R = 0.5
    shell = 4 / 3 * np.pi * ((R + radius) ** 3 - R ** 3) / np.prod(dx)
    assert len(index) == pytest.approx(shell, rel=0.05)


# ---- wall points --------------------------------------------------------------------------

@pytest.mark.parametrize("key", ALL)
def test_wall_points(key):
    """Weights partition the boundary exactly (face cells, segment intervals, equal shares of a
    circle/sphere), so their sum is the boundary measure to round-off; discretisation shows
    only in integrals of non-constant functions, tested below with their error bounds."""
    D = domain(key)
    h = 0.05
    x, normal, part, w = D.wall_points(h)
    k = len(x)
    assert normal.shape == (k, D.dim) and part.shape == (k,) and w.shape == (k,)
    assert np.all(np.abs(D.sdf(x)) <= 1e-12)
    assert np.sum(w) == pytest.approx(D.boundary_measure, rel=1e-12)
    exact_measure = {"box1": 2.0, "box2": 6.0, "box3": 2 * (2 + 1.5 + 3), "lshape": 8.0,
                     "disk": np.pi, "ball": 4 * np.pi * 0.25}[key]
    assert D.boundary_measure == pytest.approx(exact_measure, rel=1e-14)
    assert np.allclose(np.linalg.norm(normal, axis=1), 1.0, atol=1e-14)
    # outward: a step along the normal does not enter the domain
    assert np.all(D.sdf(x + 1e-6 * normal) >= -1e-15)
    # deterministic
    again = D.wall_points(h)
    assert all(np.array_equal(a, b) for a, b in zip(again, (x, normal, part, w)))
    if D.shape in ("box", "lshape"):
        # the normals and parts closest() gives there (corners included)
        _, n2, p2 = D.closest(x)
        assert np.array_equal(normal, n2) and np.array_equal(part, p2)
        # midpoint / trapezoid rules integrate linear functions exactly
        if D.shape == "box" and D.dim > 1:
            # faces normal to x sit at lo_x and hi_x, the others average (lo_x + hi_x) / 2
            exact = (D.lo[0] + D.hi[0]) * sum(np.prod(np.delete(D.hi - D.lo, a)) for a in range(D.dim))
            assert np.sum(w * x[:, 0]) == pytest.approx(exact, rel=1e-12)
    if D.dim >= 2:
        nn, _ = cKDTree(x).query(x, k=2)
        assert np.all(nn[:, 1] >= 0.5 * h * (1 - 1e-9)) and np.all(nn[:, 1] <= 1.5 * h)
    c, R = 0.5 * (D.lo + D.hi), 0.5 * np.min(D.hi - D.lo)
    if D.shape == "disk":
        assert k == round(2 * np.pi * R / h)
        # periodic trapezoid rule: exact for (x - c)^2 once N > 2
        assert np.sum(w * (x[:, 0] - c[0]) ** 2) == pytest.approx(np.pi * R ** 3, rel=1e-12)
    if D.shape == "ball":
        assert k == round(4 * np.pi * R ** 2 / h ** 2)
        # Fibonacci z are the midpoints of N equal-area zones: the midpoint rule of z^2 on
        # [-1, 1] has relative error 1/N^2; x^2 is exact on average only to O(1/N)
        zz = np.sum(w * (x[:, 2] - c[2]) ** 2)
        assert zz == pytest.approx(4 / 3 * np.pi * R ** 4, rel=1.5 / k ** 2)
        xx = np.sum(w * (x[:, 0] - c[0]) ** 2)
        assert xx == pytest.approx(4 / 3 * np.pi * R ** 4, rel=10 / k)
    if D.shape == "box" and D.dim == 2:
        m = np.rint((D.hi - D.lo) / h).astype(int)
        assert k == 2 * m.sum() + 4 and np.count_nonzero(w == 0) == 4
    if D.shape == "box" and D.dim == 3:
        m = np.rint((D.hi - D.lo) / h).astype(int)
        faces = 2 * (m[0] * m[1] + m[1] * m[2] + m[0] * m[2])
        assert k == faces + 4 * m.sum() + 8 and np.count_nonzero(w == 0) == 4 * m.sum() + 8
    if D.shape == "lshape":
        V = lshape_vertices(D)
        assert all(np.sum(np.all(x == v, axis=1)) == 1 for v in V)
        assert np.sum(w * x[:, 0]) == pytest.approx(lshape_linear_integral(D), rel=1e-12)


def lshape_linear_integral(D):
    """Exact boundary integral of x over the L-shape's six segments."""
    V = lshape_vertices(D)
    total = 0.0
    for k in range(6):
        a, b = V[k], V[(k + 1) % 6]
        total += np.linalg.norm(b - a) * 0.5 * (a[0] + b[0])
    return total


def test_box_wall_points_layout():
    D = make_domain("box", [[0, 1], [0, 1]])
    x, n, p, w = D.wall_points(0.25)
    assert np.allclose(x[:4], [[0, 0.125], [0, 0.375], [0, 0.625], [0, 0.875]])
    assert np.all(p[:4] == 0) and np.allclose(w[:16], 0.25)
    assert np.array_equal(x[16:], [[0, 0], [1, 0], [0, 1], [1, 1]])
    assert p[16:].tolist() == [0, 1, 0, 1]             # corners: the lowest-index face
    x1, n1, p1, w1 = make_domain("box", [[0, 2]]).wall_points(0.1)
    assert x1.ravel().tolist() == [0, 2] and n1.ravel().tolist() == [-1, 1] and w1.tolist() == [1, 1]
