"""Scenes: particle sets read from files, with their boundary particles and their data as arrays.

A case with ``particles.file`` solves on the points of that file instead of a built-in lattice
(``boundary.method = "given"``).  The file holds points and point arrays; the array names are
case keys (defaults in brackets):

* ``particles.kind`` ["kind"]: 0 an unknown, 1 a Dirichlet boundary particle, 2 a Neumann one.
  No kind array: every particle is an unknown (then there is no Dirichlet particle: an error).
  These are the pipeline's own particle kinds (interior, dummy, wall), so the ``kind`` array of
  a run's output is the kind array of a scene.
* ``particles.volume`` ["volume"]: the particle volumes.  Missing: the Shepard estimate
  ``V_i = 1 / sum_j W(|x_i - x_j|, h0)`` over every particle of the file, with ``h0 = sph.h``, or
  ``h0 = sph.h_over_dx * dx0``, ``dx0 = (bounding-box measure / N)**(1/dim)``.
* ``particles.value`` ["value"]: the Dirichlet value of kind 1 particles (missing: taken from
  ``problem.exact``, an expression or a field).
* ``particles.flux`` ["flux"] and ``particles.normal`` ["normal"] (``dim`` components, any
  length): the outward normal derivative and the outward normal at kind 2 particles (flux
  missing: the exact normal derivative of ``problem.exact``, which must then be an expression).
* ``problem.source = {field = "f"}`` (and ``problem.exact = {field = ...}``): any other array.

Kind 1 particles are known values, as the built-in ``dummy`` particles are: a scene that holds
the dummy set of a built-in case gives the same matrix.  A kind 2 particle is read as a wall
particle (on the wall, as the built-in ``ghost1`` wall layer): its value is the second-order
one-sided rule ``u_b = (4 u(x_b - dx n) - u(x_b - 2 dx n) + 2 dx q) / 3``, the values inside
quadratic moving-least-squares interpolants of the unknowns (:func:`boundary.mls_coefficients`);
``q`` is the normal derivative at the particle's own position, so particles off the wall are
consistent too when ``q`` is given there.  A scene needs at least one unknown and one Dirichlet
particle (pure Neumann scenes, defined up to a constant, are not built yet).

The smoothing length is ``sph.h`` or ``sph.h_over_dx * dx`` with ``dx`` the mean of
``volume**(1/dim)`` over the unknowns (boundary particles may stand for other volumes: a wall
layer's particles for half cells); ``dx`` is also the probe distance of the Neumann rule.

Formats (by the file's suffix), and how a file is shared among the ranks:

* ``.npz`` (``numpy.savez``): positions in ``points`` (n, dim) or (n, 3), arrays by name,
  vectors (n, k).  Members stored uncompressed (``numpy.savez``) are memory-mapped: each rank
  reads only its slice of rows.  Compressed members (``numpy.savez_compressed``) cannot be
  sliced: every rank decompresses the whole member and keeps its slice.
* ``.pvtu`` (a run's output): the pieces are shared among the ranks, each rank reads whole
  pieces (meshio), so a run's output is read back in parallel by as many ranks as it has pieces.
* ``.csv``: a header row naming the columns, positions ``x``, ``y`` (and ``z``), vector arrays
  as ``<name>_x``, ``<name>_y`` (, ``<name>_z``).  Rank 0 reads it and sends each rank its slice.
* every other suffix: meshio's readers (``.vtu``, ``.vtk``, ``.xdmf``, ...), points and
  point data.  meshio reads a file whole, so rank 0 reads it and sends each rank its slice:
  only rank 0 needs the memory of the whole file.

The particle ids are the rows of the file (pieces of a ``.pvtu`` in order), so the particle set
and the result do not depend on the number of ranks; the particles are then partitioned like any
other (:mod:`sphpoisson.partition`).

Bad files stop every rank with one :class:`~sphpoisson.errors.CaseError` naming the file and the
array: a missing array, points of the wrong dimension, positions that are not finite, coincident
particles, kind values outside 0-2, volumes that are not positive, data that are not finite.
"""

import os
import struct
import xml.etree.ElementTree as ET
import zipfile
from dataclasses import dataclass, field

import numpy as np
from mpi4py import MPI

from .. import kernels
from ..boundary import Links, mls_coefficients
from ..errors import CaseError, guarded
from ..halo import gather_halo
from ..neighbours import pair_chunks
from ..partition import Partition, partition
from ..particle_set import HeldParticles, ParticleSet
from ..particles import DUMMY, INTERIOR, WALL, Particles, id_slice

#: File kind codes, the same numbers as the pipeline's particle kinds.
UNKNOWN, DIRICHLET, NEUMANN = INTERIOR, DUMMY, WALL
AXES = "xyz"


# --------------------------------------------------------------------------------------------
# Reading: every format gives each rank rows [start, start + n) of the file
# --------------------------------------------------------------------------------------------


@dataclass
class Rows:
    """Rows ``[start, start + len(x))`` of a scene's points and arrays, held by one rank.

    ``arrays`` are the point arrays asked for that the file has, shape (n,) or (n, k); ``x``
    has as many columns as the file's points.  ``label`` names the data in messages.
    """

    label: str
    start: int
    n_total: int
    x: np.ndarray
    arrays: dict = field(default_factory=dict)

    def __len__(self):
        return len(self.x)


def _scatter(comm, label, read):
    """Rank 0 runs ``read() -> (points, arrays)``; every rank gets its slice as :class:`Rows`.

    Collective.  An error in ``read`` stops every rank with one message.
    """
    size = comm.Get_size()
    whole = guarded(comm, lambda: read() if comm.Get_rank() == 0 else None)
    pieces = None
    if comm.Get_rank() == 0:
        x, arrays = whole
        n = len(x)
        pieces = []
        for r in range(size):
            a, b = id_slice(n, r, size)
            pieces.append((a, n, x[a:b], {k: v[a:b] for k, v in arrays.items()}))
    start, n, x, arrays = comm.scatter(pieces, root=0)
    return Rows(label, start, n, x, arrays)


def _file_error(path, exc):
    return CaseError(f"particles.file {path}: cannot be read: {exc}")


def _read_meshio(comm, path, wanted):
    import meshio

    def read():
        try:
            mesh = meshio.read(path)
        except (Exception, SystemExit) as exc:      # meshio raises many types, even SystemExit
            raise _file_error(path, exc) from None
        return np.asarray(mesh.points, dtype=np.float64), {k: np.asarray(v) for k, v in mesh.point_data.items()
                                                           if k in wanted}
    return _scatter(comm, path, read)


def _read_csv(comm, path, wanted):
    def read():
        try:
            with open(path, encoding="utf-8") as fh:
                names = [c.strip() for c in fh.readline().strip().split(",")]
                data = np.loadtxt(fh, delimiter=",", ndmin=2)
        except (OSError, ValueError, UnicodeDecodeError) as exc:
            raise _file_error(path, exc) from None
        if data.size and data.shape[1] != len(names):
            raise CaseError(f"particles.file {path}: the header names {len(names)} columns, the rows have "
                            f"{data.shape[1]}")
        data = data.reshape(-1, len(names))
        col = {n: data[:, k] for k, n in enumerate(names)}
        axes = [a for a in AXES if a in col]
        if axes != list(AXES[:len(axes)]) or not axes:
            raise CaseError(f"particles.file {path}: points: the header needs the columns x, y (and z) of "
                            f"the positions, got {', '.join(names)}")
        arrays = {}
        for name in wanted:
            if name in col:
                arrays[name] = col[name]
            elif f"{name}_x" in col:
                arrays[name] = np.stack([col[f"{name}_{a}"] for a in AXES if f"{name}_{a}" in col], axis=1)
        return np.stack([col[a] for a in axes], axis=1), arrays
    return _scatter(comm, path, read)


def _npz_member(path, zf, info, start, stop):
    """Rows ``[start, stop)`` of one ``.npy`` member of an ``.npz``; memory-mapped if stored."""
    with zf.open(info) as f:
        version = np.lib.format.read_magic(f)
        read_header = np.lib.format.read_array_header_1_0 if version == (1, 0) else \
            np.lib.format.read_array_header_2_0
        shape, fortran, dtype = read_header(f)
        header = f.tell()
        stored = info.compress_type == zipfile.ZIP_STORED and not dtype.hasobject and shape and shape[0] > 0
    if not stored:           # a compressed member cannot be sliced: read it whole, keep the rows
        with zf.open(info) as f:
            return np.lib.format.read_array(f)[start:stop].copy()
    with open(path, "rb") as raw:          # the local file header: 30 bytes, the name, the extra field
        raw.seek(info.header_offset)
        name_len, extra_len = struct.unpack("<HH", raw.read(30)[26:30])
    offset = info.header_offset + 30 + name_len + extra_len + header
    mapped = np.memmap(path, dtype=dtype, mode="r", offset=offset, shape=shape, order="F" if fortran else "C")
    return np.array(mapped[start:stop])


def _read_npz(comm, path, wanted):
    rank, size = comm.Get_rank(), comm.Get_size()

    def read():
        try:
            zf = zipfile.ZipFile(path)
        except (OSError, zipfile.BadZipFile) as exc:
            raise _file_error(path, exc) from None
        with zf:
            members = {os.path.splitext(i.filename)[0]: i for i in zf.infolist() if i.filename.endswith(".npy")}
            if "points" not in members:
                raise CaseError(f"particles.file {path}: no array 'points' (the positions, shape (n, dim))")
            with zf.open(members["points"]) as f:
                version = np.lib.format.read_magic(f)
                shape = (np.lib.format.read_array_header_1_0 if version == (1, 0)
                         else np.lib.format.read_array_header_2_0)(f)[0]
            n = shape[0] if shape else 0
            start, stop = id_slice(n, rank, size)
            try:
                x = np.asarray(_npz_member(path, zf, members["points"], start, stop), dtype=np.float64)
                arrays = {k: _npz_member(path, zf, members[k], start, stop) for k in wanted if k in members}
            except (OSError, ValueError, zipfile.BadZipFile) as exc:
                raise _file_error(path, exc) from None
        return Rows(path, start, n, x.reshape(len(x), -1), arrays)
    return guarded(comm, read)


def _read_pvtu(comm, path, wanted):
    """The pieces of a ``.pvtu`` shared among the ranks in order, each read whole."""
    import meshio
    from ..output import _NUMPY_TYPES, _piece_size
    rank, size = comm.Get_rank(), comm.Get_size()

    def read():
        try:
            grid = ET.parse(path).getroot().find("PUnstructuredGrid")
            if grid is None:
                raise ValueError("not a PUnstructuredGrid file")
            specs = {a.get("Name"): (np.dtype(_NUMPY_TYPES.get(a.get("type"), "float64")),
                                     int(a.get("NumberOfComponents", "1")))
                     for a in grid.iterfind("PPointData/PDataArray")}
            sources = [os.path.join(os.path.dirname(path), p.get("Source")) for p in grid.iterfind("Piece")]
            sizes = [_piece_size(s) for s in sources]
            a, b = id_slice(len(sources), rank, size)
            x, arrays = [np.empty((0, 3))], {k: [] for k in wanted if k in specs}
            for s, m in zip(sources[a:b], sizes[a:b]):
                if m == 0:
                    continue            # meshio cannot read zero-point pieces
                mesh = meshio.read(s, file_format="vtu")
                x.append(mesh.points)
                for k in arrays:
                    arrays[k].append(mesh.point_data[k])
        except CaseError:
            raise
        except (Exception, SystemExit) as exc:      # XML, meshio (even SystemExit) and file errors
            raise _file_error(path, exc) from None
        out = {}
        for k, parts in arrays.items():
            dtype, ncomp = specs[k]
            out[k] = np.concatenate(parts) if parts else np.empty((0,) if ncomp == 1 else (0, ncomp), dtype)
        return Rows(path, int(sum(sizes[:a])), int(sum(sizes)), np.concatenate(x).astype(np.float64), out)
    return guarded(comm, read)


READERS = {".npz": _read_npz, ".csv": _read_csv, ".pvtu": _read_pvtu}


def read_rows(comm, path, wanted):
    """This rank's rows of the scene file ``path`` and the arrays of ``wanted`` it holds.

    Collective.  The format is chosen by the suffix (:data:`READERS`, else meshio).
    """
    def exists():
        if not os.path.isfile(path):
            raise CaseError(f"particles.file {path}: no such file")
    guarded(comm, exists)
    reader = READERS.get(os.path.splitext(path)[1].lower(), _read_meshio)
    return reader(comm, path, set(wanted))


# --------------------------------------------------------------------------------------------
# Validation: one collective check per property, one message naming the file and the array
# --------------------------------------------------------------------------------------------


def _require(comm, rows, what, bad, detail=None):
    """Stop every rank if ``bad`` (a mask over ``rows``) holds anywhere.  Collective.

    The message: ``particles.file <file>: <what> at <count> particle(s), e.g. row <r><detail>``,
    the example being the first bad row of the file.
    """
    bad = np.asarray(bad, dtype=bool)
    k = int(np.argmax(bad)) if bad.any() else -1
    mine = (int(bad.sum()), rows.start + k if k >= 0 else None, detail(k) if k >= 0 and detail else "")
    found = [m for m in comm.allgather(mine) if m[0]]
    if found:
        total = sum(m[0] for m in found)
        raise CaseError(f"particles.file {rows.label}: {what} at {total} particle(s), e.g. row {found[0][1]}"
                        f"{found[0][2]}")


def _fail(rows, what):
    raise CaseError(f"particles.file {rows.label}: {what}")


def _scalar(rows, name):
    a = rows.arrays[name]
    if a.ndim == 2 and a.shape[1] == 1:
        a = a[:, 0]
    if a.ndim != 1:
        _fail(rows, f"array {name!r}: expected one value per particle, got {a.shape[1]} components")
    return np.asarray(a, dtype=np.float64)


def _present(comm, rows, name):
    """Whether the file has array ``name`` (the same answer on every rank).  Collective."""
    return bool(comm.allreduce(name in rows.arrays, op=MPI.LOR))


def _count(comm, mask):
    return int(comm.allreduce(int(np.count_nonzero(mask))))


def _positions(comm, rows, dim):
    x = rows.x
    if x.ndim != 2 or x.shape[1] < dim:
        got = x.shape[1] if x.ndim == 2 else 1
        guarded(comm, lambda: _fail(rows, f"points: {got} coordinate(s) per particle, domain.dim = {dim} needs "
                                          f"{dim}"))
    _require(comm, rows, "points: not a finite position", ~np.all(np.isfinite(x), axis=1))
    if x.shape[1] > dim:
        _require(comm, rows, f"points: wrong dimension: domain.dim = {dim} but coordinate {AXES[dim]} is not 0",
                 np.any(x[:, dim:] != 0.0, axis=1))
    return np.ascontiguousarray(x[:, :dim])


def _lengths(comm, rows):
    """Stop every rank if an array has not one entry per point.  Collective."""
    names = sorted(set().union(*comm.allgather(set(rows.arrays))))
    for name in names:
        a = rows.arrays.get(name)
        short = a is not None and len(a) != len(rows)
        if comm.allreduce(short, op=MPI.LOR):
            total = comm.allreduce(len(a) if a is not None else 0)
            guarded(comm, lambda: _fail(rows, f"array {name!r}: {total} entries for {rows.n_total} points"))


def _kinds(comm, rows, name):
    if not _present(comm, rows, name):
        return np.zeros(len(rows), np.int8)
    k = guarded(comm, lambda: _scalar(rows, name))
    bad = ~np.isin(k, (UNKNOWN, DIRICHLET, NEUMANN))
    _require(comm, rows, f"array {name!r} (particles.kind): a kind outside 0, 1, 2 (0 unknown, 1 Dirichlet, "
             f"2 Neumann)", bad, lambda i: f" (kind {k[i]:g})")
    return k.astype(np.int8)


def _fields(case):
    """``{"source" | "exact": array name}`` of the problem's entries given as fields."""
    return {k: v["field"] for k, v in case["problem"].items() if isinstance(v, dict)}


@dataclass
class Scene:
    """This rank's rows of a validated scene: particles (file ids) and the data arrays.

    ``data`` maps the roles ``value``, ``flux``, ``normal``, ``source``, ``exact`` to this rank's
    rows of their arrays (only the roles the file provides); ``starts`` the first row of every
    rank, for :meth:`fetch`.
    """

    path: str
    particles: Particles
    data: dict
    starts: np.ndarray
    has_volume: bool
    n_unknowns: int
    n_dirichlet: int
    n_neumann: int

    def fetch(self, comm, gid, role):
        """The ``role`` data of the particles with file ids ``gid`` (any rank's).  Collective."""
        gid = np.asarray(gid, dtype=np.int64)
        size = comm.Get_size()
        owner = np.searchsorted(self.starts, gid, side="right") - 1
        order = np.argsort(owner, kind="stable")
        asked = comm.alltoall(np.split(gid[order], np.cumsum(np.bincount(owner, minlength=size))[:-1]))
        start = self.starts[comm.Get_rank()]
        replies = comm.alltoall([self.data[role][np.asarray(a, dtype=np.int64) - start] for a in asked])
        tail = self.data[role].shape[1:]
        out = np.empty((len(gid),) + tail)
        out[order] = np.concatenate(replies) if replies else np.empty((0,) + tail)
        return out


def load(comm, case, rows=None):
    """Read (or take ``rows``, the API's arrays) and validate a scene.  Collective.

    Raises :class:`CaseError` on every rank, naming the file and the array, for a bad file.
    """
    p, dim = case["particles"], case["domain"]["dim"]
    names = {"volume": p["volume"], "kind": p["kind"], "value": p["value"], "flux": p["flux"],
             "normal": p["normal"]}
    fields = _fields(case)
    if rows is None:
        rows = read_rows(comm, p["file"], set(names.values()) | set(fields.values()))
    _lengths(comm, rows)
    x = _positions(comm, rows, dim)
    kind = _kinds(comm, rows, names["kind"])
    n_kind = [_count(comm, kind == k) for k in (UNKNOWN, DIRICHLET, NEUMANN)]
    if not n_kind[0]:
        guarded(comm, lambda: _fail(rows, f"no unknowns: no particle of kind 0 (array {names['kind']!r})"))
    if not n_kind[1]:
        guarded(comm, lambda: _fail(rows, f"no Dirichlet particle (kind 1, array {names['kind']!r}): the "
                                          "solution would be defined up to a constant only (pure Neumann "
                                          "scenes are not supported)"))
    has_volume = _present(comm, rows, names["volume"])
    volume = np.full(len(rows), np.nan)
    if has_volume:
        volume = guarded(comm, lambda: _scalar(rows, names["volume"]))
        _require(comm, rows, f"array {names['volume']!r} (particles.volume): not a positive finite volume",
                 ~(np.isfinite(volume) & (volume > 0)))
    data = {}
    needs = {"value": (DIRICHLET, "the Dirichlet value of kind 1 particles", "problem.exact"),
             "flux": (NEUMANN, "the normal derivative at kind 2 particles", "problem.exact (an expression)"),
             "normal": (NEUMANN, "the outward normal at kind 2 particles", None)}
    for role, (k, what, fallback) in needs.items():
        name = names[role]
        if not n_kind[k]:
            continue
        if not _present(comm, rows, name):
            exact = case["problem"]["exact"]
            if fallback and (isinstance(exact, str) or (role == "value" and exact)):
                continue                          # taken from problem.exact
            guarded(comm, lambda: _fail(rows, f"no array {name!r} (particles.{role}: {what})"
                                              + (f" and no {fallback} to take it from" if fallback else "")))
        if role == "normal":
            a = rows.arrays[name]
            if a.ndim != 2 or a.shape[1] < dim:
                guarded(comm, lambda: _fail(rows, f"array {name!r} (particles.normal): wrong dimension: needs "
                                                  f"{dim} components per particle, got "
                                                  f"{a.shape[1] if a.ndim == 2 else 1}"))
            a = np.asarray(a[:, :dim], dtype=np.float64)
            length = np.linalg.norm(a, axis=1)
            _require(comm, rows, f"array {name!r} (particles.normal): not a finite non-zero normal",
                     (kind == k) & ~(np.isfinite(length) & (length > 0)))
            data[role] = np.where((kind == k)[:, None], a / np.where(length > 0, length, 1.0)[:, None], 0.0)
        else:
            a = guarded(comm, lambda: _scalar(rows, name))
            _require(comm, rows, f"array {name!r} (particles.{role}): not a finite number",
                     (kind == k) & ~np.isfinite(a))
            data[role] = a
    for role, name in fields.items():
        if not _present(comm, rows, name):
            guarded(comm, lambda: _fail(rows, f"no array {name!r} (problem.{role} = {{field = {name!r}}})"))
        a = guarded(comm, lambda: _scalar(rows, name))
        where = kind == UNKNOWN if role == "source" else np.ones(len(a), bool)
        _require(comm, rows, f"array {name!r} (problem.{role}): not a finite number", where & ~np.isfinite(a))
        data[role] = a
    gid = rows.start + np.arange(len(rows), dtype=np.int64)
    starts = np.array(comm.allgather(rows.start), dtype=np.int64)
    return Scene(rows.label, Particles(x, volume, kind, gid), data, starts, has_volume, *n_kind)


# --------------------------------------------------------------------------------------------
# Building: the particle set of pipeline.build_particles, for a scene
# --------------------------------------------------------------------------------------------


class PointField:
    """A point array known at given positions (the owned particles), looked up by position.

    Stands where an expression stands (``at(points)``): the pipeline evaluates the source and
    the exact solution at owned particles only, whose positions are unique (coincident
    particles are refused).
    """

    def __init__(self, x, values, key):
        from scipy.spatial import cKDTree
        self.tree, self.values, self.key = cKDTree(x), np.asarray(values, dtype=np.float64), key

    def at(self, points):
        dist, idx = self.tree.query(np.asarray(points, dtype=np.float64))
        if len(idx) and np.max(dist) > 0:
            raise ValueError(f"{self.key}: a field of the scene is only known at its own particles")
        return self.values[idx]


@dataclass(frozen=True)
class Spacing:
    """What the pipeline reads of a lattice, for a scene: its dimension and ``dx``."""

    dim: int
    spacing: float

    @property
    def dx(self):
        return np.full(self.dim, self.spacing)


class GivenConditions:
    """The boundary conditions of a scene, as the pipeline asks them of :class:`boundary.Conditions`."""

    def __init__(self, scene):
        self.parts = ("dirichlet", "neumann")
        self.neumann = np.array([False, True])
        self.present = np.array([scene.n_dirichlet > 0, scene.n_neumann > 0])
        self.periodic = ()

    @property
    def pure_neumann(self):
        return not self.present[0]


def _bounds(comm, x, dim):
    lo = np.full(dim, np.inf) if not len(x) else x.min(axis=0)
    hi = np.full(dim, -np.inf) if not len(x) else x.max(axis=0)
    comm.Allreduce(MPI.IN_PLACE, lo, op=MPI.MIN)
    comm.Allreduce(MPI.IN_PLACE, hi, op=MPI.MAX)
    pad = 1e-9 * max(float(np.max(hi - lo)), 1e-300)
    return lo - pad, hi + pad


def _coincident(comm, scene, owned):
    """Stop every rank if two particles share a position.  Collective."""
    from scipy.spatial import cKDTree
    pairs = cKDTree(owned.x).query_pairs(0.0, output_type="ndarray") if len(owned) > 1 else np.zeros((0, 2), int)
    ids = owned.gid[pairs]
    first = tuple(int(v) for v in ids[np.argmin(ids.min(axis=1))]) if len(ids) else None
    mine = (len(np.unique(ids)), first)
    found = [m for m in comm.allgather(mine) if m[0]]
    if found:
        a, b = sorted(found[0][1])
        raise CaseError(f"particles.file {scene.path}: points: coincident particles (the same position) at "
                        f"{sum(m[0] for m in found)} particle(s), e.g. rows {a} and {b}")


def _as_rows_partition(part):
    """``part`` with every owned particle as a row, so that the halo covers every one's support."""
    p = part.particles
    everyone = Particles(p.x, p.volume, np.full(len(p), INTERIOR, np.int8), p.gid)
    return Partition(everyone, part.unknown, part.n_local, part.n_global, part.row0)


def _shepard_volumes(comm, part, kernel, h):
    """``V_i = 1 / sum_j W(r_ij, h)`` of every owned particle, over every particle.  Collective."""
    ghosts, _ = gather_halo(comm, _as_rows_partition(part), kernel.support * h * (1 + 1e-9))
    own = part.particles.x
    all_x = np.concatenate([own, ghosts.x])
    total = np.zeros(len(own))
    chunk = 1 << 15
    for start, i, j, r in pair_chunks(own, all_x, kernel.support * h, chunk=chunk):
        m = min(chunk, len(own) - start)
        total[start:start + m] += np.bincount(i, weights=kernel.W(r, h), minlength=m)
    return 1.0 / total


def _mean_spacing(comm, volume, dim):
    s = comm.allreduce(np.array([np.sum(volume ** (1.0 / dim)), len(volume)], dtype=np.float64))
    return float(s[0] / s[1])


def given_links(comm, scene, part, held, unknown, dx, exact):
    """Links of every held particle of a scene (its boundary particles' data).  Collective.

    Kind 1: the known value (array, else ``problem.exact``); kind 2: the one-sided Neumann rule
    of the module notes, with the unknowns near every kind 2 particle gathered on every rank
    in file-id order, so that the links are the same on every rank count.
    """
    links = Links.interior(unknown)
    dirichlet = np.flatnonzero(held.kind == DIRICHLET)
    if "value" in scene.data:
        g = scene.fetch(comm, held.gid[dirichlet], "value")
    else:
        g = exact.at(held.x[dirichlet]) if not isinstance(exact, PointField) else \
            scene.fetch(comm, held.gid[dirichlet], "exact")
    links = links.replaced(dirichlet, Links(np.full(len(dirichlet), -1), np.zeros(len(dirichlet)), g))
    if not scene.n_neumann:
        return links
    neu = np.flatnonzero(held.kind == NEUMANN)
    normal = scene.fetch(comm, held.gid[neu], "normal")
    if "flux" in scene.data:
        q = scene.fetch(comm, held.gid[neu], "flux")
    else:
        q = np.einsum("na,na->n", exact.derivatives(held.x[neu])[1], normal)
    xs, us = _neumann_layer(comm, part, dx)
    if not len(xs):
        raise CaseError(f"particles.file {scene.path}: no unknown near the Neumann (kind 2) particles")
    x = held.x[neu]
    i1, c1 = mls_coefficients(xs, x - dx * normal, dx)
    i2, c2 = mls_coefficients(xs, x - 2.0 * dx * normal, dx)
    ext = Links.padded(np.hstack([us[i1], us[i2]]), np.hstack([4.0 / 3.0 * c1, -1.0 / 3.0 * c2]),
                       2.0 * dx * q / 3.0)
    return links.replaced(neu, ext)


def _neumann_layer(comm, part, dx):
    """Unknowns within reach of the MLS probes of any kind 2 particle, on every rank, by file id.

    Collective.  The probes lie ``dx`` and ``2 dx`` inside a particle; the MLS fits use points
    within ``MLS_RADIUS * dx`` of them.
    """
    from scipy.spatial import cKDTree
    from ..boundary import MLS_RADIUS
    p = part.particles
    walls = np.concatenate(comm.allgather(p.x[p.kind == NEUMANN]))
    rows = np.flatnonzero(p.kind == INTERIOR)
    near = np.zeros(len(rows), dtype=bool)
    if len(walls) and len(rows):
        dist, _ = cKDTree(walls).query(p.x[rows], distance_upper_bound=(2.0 + MLS_RADIUS) * dx * (1 + 1e-9))
        near = np.isfinite(dist)
    mine = rows[near]
    chunks = comm.allgather((p.x[mine], p.gid[mine], part.unknown[mine]))
    x = np.concatenate([c[0] for c in chunks])
    gid = np.concatenate([c[1] for c in chunks])
    unknown = np.concatenate([c[2] for c in chunks])
    order = np.argsort(gid, kind="stable")
    return x[order], unknown[order]


def build_particles(comm, case, timer, exact=None, rows=None):
    """Read, validate and partition a scene, gather the halo, link the boundary particles.

    Collective.  Returns the :class:`~sphpoisson.particle_set.ParticleSet` of
    :func:`sphpoisson.pipeline.build_particles` (``lattice`` a :class:`Spacing`, ``domain`` and
    ``walls`` None, ``conditions`` a :class:`GivenConditions`) with ``fields``: the problem's
    entries given as fields, as :class:`PointField` objects at the owned particles, and
    ``scene``.  ``rows`` are the API's arrays instead of the file.
    """
    dim = case["domain"]["dim"]
    kernel = kernels.get(case["sph"]["kernel"], dim)
    sph = case["sph"]
    with timer.stage("particles"):
        scene = load(comm, case, rows)
    with timer.stage("partition"):
        lo, hi = _bounds(comm, scene.particles.x, dim)
        part = partition(comm, scene.particles, lo, hi)
        # Before any pair search (which refuses coincident particles).  Particles at one position
        # have one Morton key, hence one owner: the owned particles alone show every such pair.
        _coincident(comm, scene, part.particles)
        if not scene.has_volume:
            n_total = comm.allreduce(len(part.particles))
            dx0 = (float(np.prod(np.maximum(hi - lo, 1e-300))) / max(n_total, 1)) ** (1.0 / dim)
            part.particles.volume[:] = _shepard_volumes(comm, part, kernel, sph["h"] or sph["h_over_dx"] * dx0)
        dx = _mean_spacing(comm, part.particles.volume[part.particles.kind == UNKNOWN], dim)
        h = sph["h"] or sph["h_over_dx"] * dx
    radius = kernel.support * h
    with timer.stage("halo"):
        ghosts, ghost_unknown = gather_halo(comm, part, radius * (1 + 1e-9))
        held = Particles.concat([part.particles, ghosts], dim)
        unknown = np.concatenate([part.unknown, ghost_unknown])
    with timer.stage("boundary"):
        fields = {role: PointField(part.particles.x, scene.fetch(comm, part.particles.gid, role), f"problem.{role}")
                  for role in _fields(case)}
        links = given_links(comm, scene, part, held, unknown, dx, fields.get("exact", exact))
    return ParticleSet(lattice=Spacing(dim, dx), domain=None, walls=None, conditions=GivenConditions(scene),
                       kernel=kernel, h=h, layers=(0,) * dim, part=part, held=HeldParticles(held, unknown, links),
                       n_ghosts=len(ghosts), n_images=0, fields=fields, scene=scene)
