"""The layer near the walls a rank's particles reach, and the image particles built from it.

Type II mirror images of the interior particles across the walls (for a treatment that declares
``mirrors``: ``ghost2``, ``ghost12``) and shifted images across periodic faces (kind ``IMAGE``,
``scale = 1``) are generated on the fly from the layer, never partitioned.  A rank holds the
layer particles within a reach of its own particles, periodic copies included
(:func:`gather_layer`): every image it keeps and every link it builds reads only particles of
that part, each with its owner's data, so they are the same whatever the number of ranks.
"""

import numpy as np

from ..halo import gather_near, row_boxes
from ..particles import IMAGE, INTERIOR, Particles
from .links import Links, boundary_links
from .registry import treatment


def near_layer(x, kind, walls, domain, periodic_axes, width):
    """Which of the particles at ``x`` belong to the layer: within ``width`` of a wall or a
    periodic face, and no image.  Not collective."""
    near = walls.sdf(x) > -width
    for a in periodic_axes:
        near |= (x[:, a] - domain.lo[a] < width) | (domain.hi[a] - x[:, a] < width)
    return near & (kind != IMAGE)




def periodic_shifts(domain, axes):
    """The shifts of the periodic copies: every combination of ``-L``, 0 and ``+L`` along the
    periodic ``axes`` (``L`` the box's side), the zero shift first, as ``(3^k, dim)``."""
    shifts = np.zeros((1, domain.dim))
    length = domain.hi - domain.lo
    for a in axes:
        moved = [shifts.copy() for _ in range(3)]
        moved[1][:, a] -= length[a]
        moved[2][:, a] += length[a]
        shifts = np.concatenate(moved)
    return shifts


def layer_boxes(x, key):
    """The boxes the layer of a rank is taken around: those of the curve blocks of its owned
    particles at ``x`` (keys ``key``; :func:`sphpoisson.halo.row_boxes`), which hold its rows
    and every particle it builds links for.  Not collective."""
    return row_boxes(x, key)


def gather_layer(comm, part, walls, domain, periodic_axes, width, reach):
    """The particles within ``width`` of a wall or a periodic face (:func:`near_layer`) that lie
    within ``reach`` of this rank's owned particles (:func:`layer_boxes`, with their periodic
    copies), from every rank, through the halo's point-to-point exchange.

    Collective.  Returns a dict of arrays (``x``, ``volume``, ``kind``, ``gid``, ``unknown``) in
    global-id order.  ``reach`` covers everything the rank builds from the layer: the links of
    the particles it holds (the MLS and ``compact6`` probes, the ``gmls`` fits) and the sources
    of the images it keeps (:func:`sphpoisson.pipeline.particles.layer_reach`).  The ``gmls``
    Neumann fits take the nearest layer points of a wall point, ties (a lattice's shells) by global
    id (:func:`~sphpoisson.boundary.links.gmls_neumann_links`), so a part of the layer gives the fit
    of the whole.
    """
    p = part.particles
    near = near_layer(p.x, p.kind, walls, domain, periodic_axes, width)
    return gather_near(comm, part, near, layer_boxes(p.x, part.key), reach, periodic_shifts(domain, periodic_axes))


def mirror_images(cond, domain, layer, radius):
    """Type II images of the interior layer particles with their composed links.  Not collective."""
    inner = np.flatnonzero(layer["kind"] == INTERIOR)
    im = domain.mirror_images(layer["x"][inner], radius)
    src = inner[im["src"]]
    m = len(src)
    scale, offset = np.ones(m), np.zeros(m)
    for t in range(im["steps_part"].shape[1]):
        p = im["steps_part"][:, t]
        active = p >= 0
        if not active.any():
            continue
        foot, normal, dist = im["steps_foot"][:, t], im["steps_normal"][:, t], im["steps_dist"][:, t]
        neu = np.zeros(m, dtype=bool)
        neu[active] = cond.neumann[p[active]]
        dir_ = active & ~neu
        if dir_.any():       # u' = 2 g - u
            g = cond.dirichlet(p[dir_], foot[dir_])
            scale[dir_] = -scale[dir_]
            offset[dir_] = 2.0 * g - offset[dir_]
        if neu.any():        # u' = u + 2 d q
            offset[neu] += 2.0 * dist[neu] * cond.flux(p[neu], foot[neu], normal[neu])
    particles = Particles(im["pos"], layer["volume"][src], np.full(m, IMAGE, np.int8), np.full(m, -1, np.int64))
    return particles, Links(layer["unknown"][src].copy(), scale, offset)


def periodic_images(domain, axes, particles, links, radius):
    """Shifted copies across the periodic faces (corners: every combination of axes)."""
    if not axes:
        return Particles.concat([], domain.dim), Links.empty()
    length = domain.hi - domain.lo
    out_p, out_l = [], []
    x = particles.x
    for mask in range(1, 1 << len(axes)):
        chosen = [a for k, a in enumerate(axes) if mask >> k & 1]
        shift = np.zeros_like(x)
        keep = np.ones(len(x), dtype=bool)
        for a in chosen:
            lo_side = x[:, a] - domain.lo[a] < radius
            hi_side = domain.hi[a] - x[:, a] < radius
            keep &= lo_side | hi_side
            shift[:, a] = np.where(lo_side, length[a], -length[a])
        idx = np.flatnonzero(keep)
        out_p.append(Particles(x[idx] + shift[idx], particles.volume[idx], np.full(len(idx), IMAGE, np.int8),
                               np.full(len(idx), -1, np.int64)))
        out_l.append(links.take(idx))
    return Particles.concat(out_p, domain.dim), Links.concat(out_l)


def build_images(case, cond, walls, domain, layer, radius, dx):
    """Every image particle of the case (mirror and periodic), with links.  Not collective.

    ``walls`` is the geometry without periodic faces, ``domain`` the real box (periodic shifts).
    """
    parts, links = [], []
    if treatment(case).mirrors and cond.present.any():
        p, l = mirror_images(cond, walls, layer, radius)
        parts.append(p)
        links.append(l)
    if cond.periodic:
        axes = [("x", "y", "z").index(a) for a in cond.periodic]
        lp = Particles(layer["x"], layer["volume"], layer["kind"], layer["gid"])
        ll = _layer_links(case, cond, walls, layer, dx)
        base_p = Particles.concat([lp] + parts, domain.dim)
        base_l = Links.concat([ll] + links)
        p, l = periodic_images(domain, axes, base_p, base_l, radius)
        parts.append(p)
        links.append(l)
    if not parts:
        return Particles.concat([], domain.dim), Links.empty()
    return Particles.concat(parts, domain.dim), Links.concat(links)


def _layer_links(case, cond, domain, layer, dx):
    held = Particles(layer["x"], layer["volume"], layer["kind"], layer["gid"])
    return boundary_links(case, cond, domain, held, layer["unknown"], layer, dx)


def wall_geometry(domain, periodic):
    """The domain whose walls are the non-periodic ones: a box widened along periodic axes.

    Distances, closest points, mirrors and dummy sites then never see a periodic face; the real
    box still defines the periodic shifts.
    """
    axes = [("x", "y", "z").index(a) for a in periodic]
    if not axes:
        return domain
    from ..geometry.shapes import make_domain
    box = np.array(domain.box, dtype=float)
    for a in axes:
        side = box[a, 1] - box[a, 0]
        box[a] = [box[a, 0] - 1e3 * side, box[a, 1] + 1e3 * side]
    return make_domain("box", box.tolist())
