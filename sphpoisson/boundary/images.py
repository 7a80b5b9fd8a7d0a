"""The layer near the walls, gathered on every rank, and the image particles built from it.

Type II mirror images of the interior particles across the walls (for a treatment that declares
``mirrors``: ``ghost2``, ``ghost12``) and shifted images across periodic faces (kind ``IMAGE``,
``scale = 1``) are generated on the fly on every rank from the same gathered layer, never
partitioned: the same set whatever the number of ranks.
"""

import numpy as np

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


def gather_layer(comm, part, walls, domain, periodic_axes, width):
    """Owned particles within ``width`` of a wall or a periodic face, from every rank.

    Collective.  Returns a dict of arrays (``x``, ``volume``, ``kind``, ``gid``, ``unknown``) in
    global-id order, identical on every rank: the images and Neumann links built from it are
    therefore the same whatever the number of ranks.
    """
    p = part.particles
    mine = np.flatnonzero(near_layer(p.x, p.kind, walls, domain, periodic_axes, width))
    chunks = comm.allgather((p.x[mine], p.volume[mine], p.kind[mine], p.gid[mine], part.unknown[mine]))
    out = {k: np.concatenate([c[i] for c in chunks]) for i, k in enumerate(("x", "volume", "kind", "gid", "unknown"))}
    order = np.argsort(out["gid"], kind="stable")
    return {k: v[order] for k, v in out.items()}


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
