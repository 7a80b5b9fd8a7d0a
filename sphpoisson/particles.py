"""Particle sets: the interior (unknown) particles, generated from their global id.

Every particle's position is a pure function of ``(case, global id)``: the lattice cell comes
from the id, and random displacements come from a counter-based hash of ``(seed, id, axis)``
(SplitMix64), so any rank can generate any slice and the set is the same for every rank count.

Distributions (``particles.distribution``):

* ``uniform``   - cell centres of the ``particles.n`` lattice, ``x = lo + (i + 1/2) dx``;
* ``perturbed`` - each lattice particle moved by ``eta * dx_a * xi_a`` with ``xi_a`` uniform in
  [-1, 1) per axis (the "canonical" perturbation; a particle never leaves its cell for eta < 0.5);
* ``chaotic``   - i.i.d. uniform positions in the box (the lattice only fixes N = prod(n)).

Volumes are ``prod(dx_a)`` (= |Omega| / N for every distribution).  The smoothing length is
``h = h_over_dx * dx`` with ``dx = prod(dx_a)**(1/d)``.
"""

from dataclasses import dataclass

import numpy as np

INTERIOR, DUMMY, WALL, PINNED, IMAGE = 0, 1, 2, 3, 4
KIND_NAMES = {INTERIOR: "interior", DUMMY: "dummy", WALL: "wall (type I)", PINNED: "pinned (known value)",
              IMAGE: "image (mirror or periodic)"}


def bounding_box(x):
    """``(lo, hi)``: the smallest and the largest coordinate of the points ``x`` (n, d), axis by
    axis (``n > 0``).

    One column at a time: numpy's ``x.min(axis=0)`` walks an (n, 2) or (n, 3) array with a
    stride, several times slower.
    """
    x = np.asarray(x)
    columns = [x[:, k] for k in range(x.shape[1])]
    return np.array([c.min() for c in columns]), np.array([c.max() for c in columns])


@dataclass
class Particles:
    """Particles held by one rank.  All arrays have one entry per particle."""

    x: np.ndarray        # (n, d) float64 positions
    volume: np.ndarray   # (n,) float64
    kind: np.ndarray     # (n,) int8: INTERIOR or DUMMY
    gid: np.ndarray      # (n,) int64 particle id, independent of the rank count

    def __len__(self):
        return len(self.gid)

    def take(self, index):
        return Particles(self.x[index], self.volume[index], self.kind[index], self.gid[index])

    @staticmethod
    def concat(parts, dim):
        if not parts:
            return Particles(np.empty((0, dim)), np.empty(0), np.empty(0, np.int8), np.empty(0, np.int64))
        return Particles(np.concatenate([p.x for p in parts]), np.concatenate([p.volume for p in parts]),
                         np.concatenate([p.kind for p in parts]), np.concatenate([p.gid for p in parts]))


@dataclass(frozen=True)
class Lattice:
    """The lattice a case defines: cells per axis, spacing per axis, box."""

    n: tuple
    lo: np.ndarray
    hi: np.ndarray

    @property
    def dim(self):
        return len(self.n)

    @property
    def dx(self):
        return (self.hi - self.lo) / np.asarray(self.n, dtype=float)

    @property
    def count(self):
        return int(np.prod(self.n, dtype=np.int64))

    @property
    def volume(self):
        return float(np.prod(self.dx))

    @property
    def spacing(self):
        """The scalar Delta x = V**(1/d) that h is measured against."""
        return self.volume ** (1.0 / self.dim)

    @staticmethod
    def from_case(case):
        box = np.asarray(case["domain"]["box"], dtype=float)
        return Lattice(tuple(case["particles"]["n"]), box[:, 0], box[:, 1])


def unravel(index, shape):
    """Lexicographic multi-index with the first axis fastest; returns (len(index), d) int64."""
    index = np.asarray(index, dtype=np.int64)
    out = np.empty((len(index), len(shape)), dtype=np.int64)
    for a, n in enumerate(shape):
        out[:, a] = index % n
        index = index // n
    return out


_GOLDEN = np.uint64(0x9E3779B97F4A7C15)


def splitmix64(z):
    """The SplitMix64 finaliser on a uint64 array (wrapping arithmetic)."""
    z = np.asarray(z, dtype=np.uint64)
    with np.errstate(over="ignore"):
        z = z + _GOLDEN
        z = (z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
        z = (z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
        return z ^ (z >> np.uint64(31))


def uniform01(seed, gid, dim):
    """Uniform [0, 1) numbers, one per (particle id, axis), reproducible from (seed, id)."""
    base = splitmix64(np.uint64(seed) ^ np.uint64(0x5DEECE66D))
    with np.errstate(over="ignore"):
        counter = (np.asarray(gid, dtype=np.uint64)[:, None] * np.uint64(dim)
                   + np.arange(dim, dtype=np.uint64)[None, :]) ^ base
    bits = splitmix64(counter) >> np.uint64(11)            # 53 random bits
    return bits.astype(np.float64) * (1.0 / 9007199254740992.0)


def id_slice(count, rank, size):
    """The contiguous block [start, stop) of ``count`` ids that ``rank`` generates."""
    start = count * rank // size
    return start, count * (rank + 1) // size


def lattice_sites(lattice, gid):
    """Cell centres ``lo + (i + 1/2) dx`` of the interior lattice for ids ``gid``."""
    return lattice.lo + (unravel(gid, lattice.n) + 0.5) * lattice.dx


def generate_interior(case, lattice, start, stop, domain=None):
    """Interior particles with global ids ``start <= id < stop`` inside ``domain``.  Not collective.

    Uniform and perturbed sets keep the lattice cells whose centre is inside the domain; a
    perturbed particle whose displaced position would leave the domain stays at its cell
    centre.  Chaotic sets keep the random positions inside the domain (so their count is only
    known globally: the caller sets volumes to ``|Omega| / N``).
    """
    p = case["particles"]
    gid = np.arange(start, stop, dtype=np.int64)
    d = lattice.dim
    if p["distribution"] == "chaotic":
        x = lattice.lo + (lattice.hi - lattice.lo) * uniform01(p["seed"], gid, d)
        if domain is not None and domain.shape != "box":
            keep = domain.inside(x)
            gid, x = gid[keep], x[keep]
    else:
        x = lattice_sites(lattice, gid)
        if domain is not None and domain.shape != "box":
            keep = domain.inside(x)
            gid, x = gid[keep], x[keep]
        if p["distribution"] == "perturbed" and p["eta"] > 0:
            xi = 2.0 * uniform01(p["seed"], gid, d) - 1.0
            moved = x + p["eta"] * lattice.dx * xi
            if domain is not None and domain.shape != "box":
                moved = np.where(domain.inside(moved)[:, None], moved, x)
            x = moved
    n = len(gid)
    return Particles(x, np.full(n, lattice.volume), np.full(n, INTERIOR, np.int8), gid)
