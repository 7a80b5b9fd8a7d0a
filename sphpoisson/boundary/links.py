"""The links of the boundary particles: how the value of every held particle follows from the unknowns.

Every particle ``j`` a rank holds carries an affine *link* to the unknowns,

    u_j = sum_k scale_jk * u[link_jk] + offset_j     (no link: u_j = offset_j, a known value),

interior particles being ``link = own unknown, scale = 1, offset = 0``.  A treatment
(:mod:`sphpoisson.boundary.treatments`) only decides which boundary particles exist; their links
come from the conditions here, and the assembly substitutes them into the Laplacian rows
(:mod:`sphpoisson.boundary.rows`), so every treatment works with every Laplacian form.

A boundary particle takes the condition of the wall closest to it.  Dirichlet: the value at its
own position (exact data).  Neumann: a quadratic moving-least-squares value at its mirror point
plus ``2 delta q`` beyond the wall, the second-order one-sided rule on it (:func:`_extrapolated`),
or on a lattice the sixth-order closure along the normal (``boundary.neumann = "compact6"``,
:func:`compact6_links`).
"""

import math

import numpy as np

from ..neighbours import concatenated_ranges as _ranges
from ..particles import INTERIOR, WALL


class Links:
    """``u_j = sum_e scale[e] * u[link[e]] + offset_j`` over the terms ``e`` of particle ``j``.

    The terms are stored like CSR rows: those of particle ``j`` are ``ptr[j]:ptr[j + 1]``.
    ``Links(link, scale, offset)`` with 1D arrays builds one term per particle (none where
    ``link < 0``); :meth:`padded` builds them from (n, K) arrays.  Interior particles have one
    term, their own unknown with scale 1.
    """

    def __init__(self, link, scale, offset, ptr=None):
        self.offset = np.asarray(offset, dtype=np.float64)
        link = np.asarray(link, dtype=np.int64)
        scale = np.broadcast_to(np.asarray(scale, dtype=np.float64), link.shape)
        if ptr is None:
            has = link >= 0
            ptr = np.zeros(len(link) + 1, dtype=np.int64)
            np.cumsum(has, out=ptr[1:])
            link, scale = link[has], scale[has]
        self.ptr = np.asarray(ptr, dtype=np.int64)
        self.link = np.ascontiguousarray(link)
        self.scale = np.ascontiguousarray(scale)

    @staticmethod
    def padded(link, scale, offset):
        """Links from (n, K) arrays; slots with ``link < 0`` or ``scale == 0`` are dropped."""
        keep = (link >= 0) & (scale != 0.0)
        ptr = np.zeros(len(link) + 1, dtype=np.int64)
        np.cumsum(keep.sum(axis=1), out=ptr[1:])
        return Links(link[keep], scale[keep], offset, ptr)

    def __len__(self):
        return len(self.offset)

    @property
    def counts(self):
        return np.diff(self.ptr)

    @property
    def own(self):
        """The first term's unknown (an interior particle's own), -1 for a particle without one."""
        first = np.minimum(self.ptr[:-1], max(len(self.link) - 1, 0))
        return np.where(self.counts > 0, self.link[first] if len(self.link) else -1, -1)

    def linked(self):
        """Whether each particle's value depends on some unknown."""
        return self.counts > 0

    def term_particle(self):
        """The particle of every term."""
        return np.repeat(np.arange(len(self), dtype=np.int64), self.counts)

    def terms(self, idx):
        """``(k, e)``: for particles ``idx``, the position ``k`` in ``idx`` and the term ``e`` of
        each of their terms."""
        idx = np.asarray(idx, dtype=np.int64)
        c = self.counts[idx]
        return np.repeat(np.arange(len(idx), dtype=np.int64), c), _ranges(self.ptr[idx], c)

    def take(self, idx):
        idx = np.arange(len(self), dtype=np.int64)[idx]
        k, e = self.terms(idx)
        ptr = np.zeros(len(idx) + 1, dtype=np.int64)
        np.cumsum(self.counts[idx], out=ptr[1:])
        return Links(self.link[e], self.scale[e], self.offset[idx], ptr)

    def replaced(self, rows, other):
        """These links with those of particles ``rows`` replaced by ``other`` (``len(rows)``)."""
        rows = np.asarray(rows, dtype=np.int64)
        keep = np.ones(len(self), dtype=bool)
        keep[rows] = False
        mine = np.flatnonzero(keep)
        k_old, e_old = self.terms(mine)
        k_new, e_new = other.terms(np.arange(len(other)))
        particle = np.concatenate([mine[k_old], rows[k_new]])
        order = np.argsort(particle, kind="stable")
        counts = np.bincount(particle, minlength=len(self))
        ptr = np.zeros(len(self) + 1, dtype=np.int64)
        np.cumsum(counts, out=ptr[1:])
        offset = self.offset.copy()
        offset[rows] = other.offset
        return Links(np.concatenate([self.link[e_old], other.link[e_new]])[order],
                     np.concatenate([self.scale[e_old], other.scale[e_new]])[order], offset, ptr)

    @staticmethod
    def interior(unknown):
        unknown = np.asarray(unknown, dtype=np.int64)
        return Links(unknown.copy(), np.ones(len(unknown)), np.zeros(len(unknown)))

    @staticmethod
    def empty():
        return Links(np.empty(0, np.int64), np.empty(0), np.empty(0))

    @staticmethod
    def concat(parts):
        parts = list(parts) or [Links.empty()]
        ptr = [np.zeros(1, dtype=np.int64)]
        base = 0
        for p in parts:
            ptr.append(p.ptr[1:] + base)
            base += len(p.link)
        return Links(np.concatenate([p.link for p in parts]), np.concatenate([p.scale for p in parts]),
                     np.concatenate([p.offset for p in parts]), np.concatenate(ptr))


# Quadratic moving least squares for the Neumann links: the interior layer particles within
# MLS_RADIUS spacings of the target, so that even a target next to the wall sees three distinct
# offsets along every axis (0, 1 and 2 spacings) and the quadratic fit is determined.
MLS_RADIUS = 2.6


def mls_coefficients(xs, targets, dx):
    """``u(target) ~ sum_k c_k u(xs[idx_k])``, exact for quadratics.  Not collective.

    Weighted least squares over the points within ``R = MLS_RADIUS * dx``, weight
    ``(1 - (r / R)^2)^3``, monomials in ``(x - target) / dx``.  A target whose quadratic system
    is singular (too few or badly placed points) falls back to the linear fit, then to the
    nearest point.  Returns ``(idx, c)``, (n_targets, K) arrays (unused slots: ``c = 0``).
    """
    from scipy.spatial import cKDTree
    d = xs.shape[1]
    # Enough slots for the points of a ball of radius R at the mean density, with room to spare.
    ball = math.pi ** (d / 2) / math.gamma(d / 2 + 1) * MLS_RADIUS ** d
    k = int(min(len(xs), math.ceil(2.0 * ball) + 8))
    tree = cKDTree(xs)
    # Blocks of targets bound the (targets, k, monomials) arrays (3D: ~12 KB per target).
    block = 4096
    parts = [_mls_block(tree, xs, targets[s:s + block], dx, k) for s in range(0, len(targets), block)]
    if not parts:
        return np.zeros((0, k), dtype=np.int64), np.zeros((0, k))
    return np.concatenate([p[0] for p in parts]), np.concatenate([p[1] for p in parts])


def _mls_block(tree, xs, targets, dx, k):
    from ..batched import SINGULAR_CONDITION
    d = xs.shape[1]
    R = MLS_RADIUS * dx
    dist, idx = tree.query(targets, k=k, distance_upper_bound=R)
    dist, idx = dist.reshape(len(targets), k), idx.reshape(len(targets), k)
    inside = idx < len(xs)
    idx = np.where(inside, idx, 0)
    w = np.where(inside, (1.0 - (np.minimum(dist, R) / R) ** 2) ** 3, 0.0)
    y = (xs[idx] - targets[:, None, :]) / dx                          # (n, k, d)
    quadratic = [np.ones_like(w)] + [y[:, :, a] for a in range(d)] + \
        [y[:, :, a] * y[:, :, b] for a in range(d) for b in range(a, d)]
    coef = np.zeros_like(w)
    nearest = tree.query(targets)[1]
    todo = np.ones(len(targets), dtype=bool)
    for basis in (quadratic, quadratic[:1 + d]):
        P = np.stack(basis, axis=2)                                  # (n, k, p)
        G = np.einsum("nk,nkp,nkq->npq", w, P, P)
        # G is symmetric positive semi-definite: its eigenvalues give the condition number
        # (the determinant proxy of batched.singular_rows is far too pessimistic at 10 x 10).
        lam = np.linalg.eigvalsh(G)
        with np.errstate(all="ignore"):
            ok = todo & (lam[:, 0] > lam[:, -1] / SINGULAR_CONDITION)
        if ok.any():
            # c_k = w_k P_k . G^-1 e_0: the fit's value at the target (its constant term).
            e0 = np.zeros((int(ok.sum()), P.shape[2], 1))
            e0[:, 0] = 1.0
            g = np.linalg.solve(G[ok], e0)[:, :, 0]
            coef[ok] = w[ok] * np.einsum("nkp,np->nk", P[ok], g)
            todo &= ~ok
    if todo.any():                                                    # the nearest point
        idx[todo] = 0
        idx[todo, 0] = nearest[todo]
        coef[todo, 0] = 1.0
    return idx, coef


def _extrapolated(cond, domain, x, part, kind, layer_x, layer_unknown, dx):
    """Neumann links of boundary particles at ``x``, from quadratic MLS of the interior layer.

    A particle outside the wall at depth ``delta`` (foot ``w``, normal ``n``) takes the value at
    its mirror point ``m = x - 2 delta n`` plus ``2 delta q(w)``: ``u(w + delta n) - u(w - delta n)
    = 2 delta u_n(w) + O(delta^3)`` along the normal, curved walls included.  A particle on the
    wall takes the second-order one-sided rule ``u(w) = (4 u(w - s n) - u(w - 2 s n) + 2 s q) / 3``
    with ``s = dx``.  The values at ``m``, ``w - s n``, ``w - 2 s n`` are MLS interpolants,
    exact for quadratics on any particle set.
    """
    foot, normal, _ = domain.closest(x)
    q = cond.flux(part, foot, normal)
    inner = layer_unknown >= 0
    if not inner.any():
        raise ValueError("no interior particle near a Neumann wall")
    xs, us = layer_x[inner], layer_unknown[inner]
    n = len(x)
    on_wall = kind == WALL
    delta = np.where(on_wall, 0.0, np.maximum(domain.sdf(x), 0.0))
    mirror_idx, mirror_c = mls_coefficients(xs, x - 2.0 * delta[:, None] * normal, dx)
    link, scale = us[mirror_idx], mirror_c
    offset = 2.0 * delta * q
    if on_wall.any():
        w = np.flatnonzero(on_wall)
        i1, c1 = mls_coefficients(xs, foot[w] - dx * normal[w], dx)
        i2, c2 = mls_coefficients(xs, foot[w] - 2.0 * dx * normal[w], dx)
        link = np.hstack([link, np.full((n, i1.shape[1] + i2.shape[1]), -1, np.int64)])
        scale = np.hstack([scale, np.zeros((n, c1.shape[1] + c2.shape[1]))])
        link[w] = np.hstack([us[i1], us[i2], np.full((len(w), mirror_idx.shape[1]), -1, np.int64)])
        scale[w] = np.hstack([4.0 / 3.0 * c1, -1.0 / 3.0 * c2, np.zeros((len(w), mirror_c.shape[1]))])
        offset[w] = 2.0 * dx * q[w] / 3.0
    return Links.padded(link, scale, offset)


def _frame(normal):
    """Orthonormal frames (n, d, d) whose first column is ``normal``: the Householder reflection
    that maps the first axis onto it."""
    n, d = normal.shape
    v = normal.copy()
    v[:, 0] -= 1.0
    vv = np.einsum("na,na->n", v, v)
    frame = np.broadcast_to(np.eye(d), (n, d, d)).copy()
    far = vv > 1e-24                                  # the normal is not the first axis itself
    frame[far] -= 2.0 * v[far, :, None] * v[far, None, :] / vv[far, None, None]
    return frame


#: Points beyond the k nearest that a ``gmls`` Neumann fit considers for ties at the k-th distance.
TIE_CANDIDATES = 32


def gmls_neumann_links(xs, us, targets, foot, normal, q, order, known=None):
    """Neumann links at ``order``: ``u(target)`` from a polynomial fit that honours the flux.

    Around each wall point ``foot`` (outward ``normal``, flux ``q = du/dn``) the polynomial ``p``
    of degree ``order + 1`` in ``eta = F^T (x - foot) / rho`` (``F`` a frame whose first axis is
    the normal) whose linear coefficient along the normal is fixed by the flux, ``rho q``, and
    whose other coefficients fit the data nearest the foot by weighted least squares: the
    unknowns ``us`` at the points ``xs`` and the known values ``known = (x, value)`` (Dirichlet
    particles near a corner), twice as many points as free coefficients, ``rho`` the distance of
    the last, weights :func:`sphpoisson.laplacians.gmls.omega` (an SVD, no normal equations).
    Nearest points rather than a fixed radius: next to a corner a fixed ball holds a quarter of
    its points and the fit would extrapolate far.  The link is ``p(target)``: affine in the
    unknowns, the known values and ``q``, exact for every polynomial of that degree, so the
    boundary particles carry values of the interior rows' order.  Targets whose fit is
    rank-deficient return False in ``found`` and keep their other links.  Not collective.

    Returns ``(found, links)`` for the targets found.
    """
    from scipy.spatial import cKDTree
    from ..laplacians import gmls
    n, d = targets.shape
    expo = gmls.exponents(d, gmls.degree(order))
    along = int(np.flatnonzero((expo[:, 0] == 1) & (expo.sum(axis=1) == 1))[0])   # eta_0: fixed by q
    free = np.delete(np.arange(len(expo)), along)
    kx, kv = known if known is not None else (np.zeros((0, d)), np.zeros(0))
    px = np.concatenate([xs, kx])
    # Data k: an unknown (link us[k]) or a known value (link -1, value kv).
    plink = np.concatenate([np.asarray(us, dtype=np.int64), np.full(len(kx), -1, np.int64)])
    pval = np.concatenate([np.zeros(len(xs)), kv])
    k = int(min(len(px), 2 * len(free)))
    frames = _frame(normal)
    found = np.zeros(n, dtype=bool)
    link = np.full((n, k), -1, dtype=np.int64)
    scale = np.zeros((n, k))
    offset = np.zeros(n)
    if k < len(free):
        return found, Links.padded(link[:0], scale[:0], offset[:0])
    tree = cKDTree(px)
    # Candidates beyond the k nearest, so that points as far as the k-th (a lattice's shells) are
    # taken by their order in px (global-id order, known values last), not by the tree's: the
    # same fit from any superset of the points, whichever part of the layer a rank holds.
    k_query = int(min(len(px), k + TIE_CANDIDATES))
    block = max(1, (1 << 22) // max(k_query * len(expo), 1))       # bounds the (block, k, monomials) arrays
    for s in range(0, n, block):
        t = slice(s, s + block)
        dist, idx = tree.query(foot[t], k=k_query)
        dist, idx = dist.reshape(-1, k_query), idx.reshape(-1, k_query)
        first = np.lexsort((idx, dist), axis=-1)[:, :k]
        dist, idx = np.take_along_axis(dist, first, axis=1), np.take_along_axis(idx, first, axis=1)
        rho = dist[:, -1] * (1.0 + 1e-9)
        sw = np.sqrt(gmls.omega(dist / rho[:, None]))
        eta = np.einsum("nka,nab->nkb", px[idx] - foot[t, None, :], frames[t]) / rho[:, None, None]
        P = gmls.monomial_values(eta.reshape(-1, d), expo).reshape(len(idx), k, len(expo))
        at = gmls.monomial_values(np.einsum("na,nab->nb", targets[t] - foot[t], frames[t]) / rho[:, None], expo)
        A = P[:, :, free] * sw[:, :, None]
        u, sv, vt = np.linalg.svd(A, full_matrices=False)
        with np.errstate(divide="ignore", invalid="ignore"):
            ok = sv[:, -1] > sv[:, 0] / gmls.CONDITION_LIMIT
            # c_j = sqrt(omega_j) (U S^-1 V^T b)_j, b the free monomials at the target.
            y = np.einsum("nmf,nf->nm", vt, at[:, free]) / sv
        c = sw * np.einsum("nkm,nm->nk", u, np.where(ok[:, None], y, 0.0))
        rows = np.arange(s, min(s + block, n))[ok]
        found[rows] = True
        link[rows] = plink[idx[ok]]
        scale[rows] = np.where(plink[idx[ok]] >= 0, c[ok], 0.0)
        # p(target) = rho q eta_0(target) + b . a, with a fitted to (data - rho q eta_0).
        rq = rho[ok] * q[t][ok]
        offset[rows] = rq * (at[ok, along] - np.einsum("nk,nk->n", c[ok], P[ok, :, along])) + \
            np.einsum("nk,nk->n", c[ok], pval[idx[ok]])
    return found, Links.padded(link[found], scale[found], offset[found])


def boundary_links(case, cond, domain, held, unknown, layer, dx):
    """Links of every held particle.  Not collective (deterministic from the gathered layer)."""
    links = Links.interior(unknown)
    b = np.flatnonzero(held.kind != INTERIOR)
    if not len(b):
        return links
    x = held.x[b]
    foot, normal, part = domain.closest(x)
    neumann = cond.neumann[part]
    # Dirichlet: the condition's value at the particle's own position (exact data).
    d = ~neumann
    nd = int(np.count_nonzero(d))
    links = links.replaced(b[d], Links(np.full(nd, -1), np.zeros(nd), cond.dirichlet(part[d], x[d])))
    if neumann.any():
        n_idx = b[neumann]
        xn = x[neumann]
        ext = _extrapolated(cond, domain, xn, part[neumann], held.kind[n_idx], layer["x"], layer["unknown"], dx)
        links = links.replaced(n_idx, ext)
        if case["boundary"].get("neumann") == "compact6":
            found, c6 = compact6_links(cond, domain, xn, part[neumann], layer["x"], layer["unknown"], dx)
            links = links.replaced(n_idx[found], c6)
        elif case["boundary"].get("neumann") == "gmls":
            foot, normal, _ = domain.closest(xn)
            inner = layer["unknown"] >= 0
            # The layer's Dirichlet particles are data of known value (a corner's fit needs them).
            outer = np.flatnonzero(~inner & (layer["kind"] != INTERIOR))
            _, _, outer_part = domain.closest(layer["x"][outer])
            dirichlet = ~cond.neumann[outer_part]
            outer, outer_part = outer[dirichlet], outer_part[dirichlet]
            known = (layer["x"][outer], cond.dirichlet(outer_part, layer["x"][outer]))
            found, fit = gmls_neumann_links(layer["x"][inner], layer["unknown"][inner], xn, foot, normal,
                                            cond.flux(part[neumann], foot, normal), case["sph"]["order"], known)
            links = links.replaced(n_idx[found], fit)
    return links


#: Lattice sites inward from the wall in the ``compact6`` closure (degree 6 with the flux).
COMPACT6_SITES = 6


def compact6_links(cond, domain, x, part, layer_x, layer_unknown, dx):
    """Neumann links of boundary particles on a lattice: the sixth-order one-sided closure.

    Along the wall normal through a boundary particle at depth ``delta`` beyond the wall (0 for a
    particle on it), the polynomial of degree 6 through the interior lattice values at depths
    ``-(m + 1/2) dx`` (m = 0..5) and the wall's normal derivative ``q`` gives its value (the
    polynomial of :func:`sphpoisson.wall_extrapolation.extrapolation_weights`, evaluated at the
    particle).  Our reading of the study's compact sixth-order Neumann closure: sixth order along
    each lattice line, with the flux as the closure datum.  Particles whose normal line does not run
    through interior lattice sites (beyond a corner) keep the MLS links.  Not collective.

    Returns ``(found, links)``: the mask of the particles closed this way and their links.
    """
    from scipy.spatial import cKDTree
    from ..wall_extrapolation import extrapolation_weights
    foot, normal, _ = domain.closest(x)
    q = cond.flux(part, foot, normal)
    inner = layer_unknown >= 0
    xs, us = layer_x[inner], layer_unknown[inner]
    depth = np.maximum(domain.sdf(x), 0.0) / dx                       # cells beyond the wall
    m = np.arange(COMPACT6_SITES) + 0.5
    sites = foot[:, None, :] - (m[None, :, None] * dx) * normal[:, None, :]        # (n, 6, d)
    dist, idx = cKDTree(xs).query(sites.reshape(-1, x.shape[1]), distance_upper_bound=1e-6 * dx)
    idx = idx.reshape(len(x), COMPACT6_SITES)
    found = np.all(np.isfinite(dist.reshape(len(x), COMPACT6_SITES)), axis=1)
    scale = np.zeros((len(x), COMPACT6_SITES))
    offset = np.zeros(len(x))
    # One polynomial per distinct depth (a lattice has a handful: the dummy layers, the wall).
    for s in np.unique(np.round(depth[found], 9)):
        rows = found & (np.abs(depth - s) < 1e-9)
        cells, wall = extrapolation_weights(COMPACT6_SITES, "neumann", at=-s)
        scale[rows] = cells
        offset[rows] = wall * (-dx * q[rows])                         # du/ds, s inward in cells
    return found, Links.padded(us[np.where(found[:, None], idx, 0)][found], scale[found], offset[found])
