"""Reading a scene file: every format gives each rank rows ``[start, start + n)`` of the file.

Formats (by the file's suffix), and how a file is shared among the ranks:

* ``.npz`` (``numpy.savez``): positions in ``points`` (n, dim) or (n, 3), arrays by name,
  vectors (n, k).  Of members stored uncompressed (``numpy.savez``) each rank reads only its
  slice of rows.  Compressed members (``numpy.savez_compressed``) cannot be
  sliced: every rank decompresses the whole member and keeps its slice.
* ``.pvtu`` (a run's output): the pieces are shared among the ranks, each rank reads whole
  pieces (VTK's reader), so a run's output is read back in parallel by as many ranks as it has
  pieces.
* ``.vtu``: VTK's reader (it decodes every compressor VTK writes, LZ4 included); rank 0 reads it
  and sends each rank its slice.
* ``.csv``: UTF-8 (a byte order mark is dropped), a header row naming the columns (quoted or
  not, each once), positions ``x``, ``y`` (and ``z``), vector arrays as ``<name>_x``,
  ``<name>_y`` (, ``<name>_z``); lines starting with ``#`` are comments, before the header and
  among the rows.  Rank 0 reads it and sends each rank its slice.
* every other suffix: meshio's readers (``.vtk``, ``.xdmf``, ...), points and point data.  meshio reads a file whole, so rank 0 reads it and sends each rank its slice:
  only rank 0 needs the memory of the whole file.

Every rank reads the same bytes: :func:`read_rows` stamps the file (and a ``.pvtu``'s pieces)
before and after reading (device, inode, size, ``mtime_ns``), rank 0 hashes it (BLAKE2b) between
the two, and a file whose stamps differ between the ranks or across the read is refused
(:class:`~sphpoisson.errors.CaseError`, "the file changed while it was read").  The stamp and the
hash are the scene's ``identity`` (``summary["scene"]``).  A file rewritten in place within the
file system's timestamp resolution with the same size is not seen by the stamps.

The particle ids are the rows of the file (pieces of a ``.pvtu`` in order), so the particle set
and the result do not depend on the number of ranks; the particles are then partitioned like any
other (:mod:`sphpoisson.partition`).
"""

import csv
import hashlib
import os
import struct
import xml.etree.ElementTree as ET
import zipfile
from dataclasses import dataclass, field

import numpy as np
from mpi4py import MPI

from ..errors import CaseError, guarded
from ..particles import id_slice
from ..registry import Registry

#: The axis names, in the order of the coordinates (``.csv`` columns, vector components).
AXES = "xyz"


@dataclass
class Rows:
    """Rows ``[start, start + len(x))`` of a scene's points and arrays, held by one rank.

    ``arrays`` are the point arrays asked for that the file has, shape (n,) or (n, k); ``x``
    has as many columns as the file's points.  ``label`` names the data in messages.
    ``identity``: the file's ``{"file", "size", "mtime_ns", "blake2b"}`` (None for arrays given
    in memory); ``sources``: the other files read (a ``.pvtu``'s pieces), stamped as the file is.
    """

    label: str
    start: int
    n_total: int
    x: np.ndarray
    arrays: dict = field(default_factory=dict)
    identity: dict = None
    sources: tuple = ()

    def __len__(self):
        return len(self.x)


def _scatter(comm, path, read):
    """Rank 0 runs ``read() -> (points, arrays)``; every rank gets its slice as :class:`Rows`.

    Collective.  An error in ``read`` stops every rank with one message.
    """
    size = comm.Get_size()
    whole = guarded(comm, lambda: _reading(path, read) if comm.Get_rank() == 0 else None)
    pieces = None
    if comm.Get_rank() == 0:
        x, arrays = whole
        n = len(x)
        pieces = []
        for r in range(size):
            a, b = id_slice(n, r, size)
            pieces.append((a, n, x[a:b], {k: v[a:b] for k, v in arrays.items()}))
    start, n, x, arrays = comm.scatter(pieces, root=0)
    return Rows(path, start, n, x, arrays)


def _file_error(path, exc):
    why = f"{type(exc).__name__}: {exc}" if str(exc) else type(exc).__name__
    return CaseError(f"particles.file {path}: cannot be read: {why}")


def _reading(path, read):
    """``read()``, any error but a :class:`CaseError` reported as a file that cannot be read.

    Not collective.  A truncated or corrupt file fails deep inside a parser (zip, struct, zlib,
    XML, VTK, meshio) with any exception type, even ``SystemExit``.
    """
    try:
        return read()
    except CaseError:
        raise
    except (Exception, SystemExit) as exc:
        raise _file_error(path, exc) from None


def _read_meshio(comm, path, wanted):
    import meshio

    def read():
        mesh = meshio.read(path)
        return np.asarray(mesh.points, dtype=np.float64), {k: np.asarray(v) for k, v in mesh.point_data.items()
                                                           if k in wanted}
    return _scatter(comm, path, read)


def _read_vtu(comm, path, wanted):
    """A ``.vtu`` file through VTK's reader (every compressor VTK writes, LZ4 included), read by
    rank 0 and shared out as meshio's formats are."""
    from ..output import read_piece

    def read():
        x, data = read_piece(path)
        return x, {k: v for k, v in data.items() if k in wanted}
    return _scatter(comm, path, read)


def _csv_header(path, lines):
    """``(column names, index of the first data line)``: the first line that is not a ``#``
    comment or blank names the columns (names may be quoted)."""
    for k, line in enumerate(lines):
        if line.strip() and not line.lstrip().startswith("#"):
            names = [c.strip() for c in next(csv.reader([line], skipinitialspace=True))]
            break
    else:
        raise CaseError(f"particles.file {path}: no header row (the column names x, y[, z], ...)")
    seen = set()
    for name in names:
        if not name:
            raise CaseError(f"particles.file {path}: the header has a column without a name")
        if name in seen:
            raise CaseError(f"particles.file {path}: the header names the column {name!r} twice")
        seen.add(name)
    return names, k + 1


def _read_csv(comm, path, wanted):
    def read():
        with open(path, encoding="utf-8-sig") as fh:       # -sig: a byte order mark is dropped
            lines = fh.read().splitlines()
        names, first = _csv_header(path, lines)
        data = np.loadtxt(lines[first:], delimiter=",", ndmin=2, comments="#")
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


def _npz_header(zf, info):
    """``(shape, fortran order, dtype, header length)`` of one ``.npy`` member."""
    with zf.open(info) as f:
        version = np.lib.format.read_magic(f)
        read_header = np.lib.format.read_array_header_1_0 if version == (1, 0) else \
            np.lib.format.read_array_header_2_0
        shape, fortran, dtype = read_header(f)
        return shape, fortran, dtype, f.tell()


def _npz_member(fh, zf, info, header, start, stop):
    """Rows ``[start, stop)`` of one ``.npy`` member of an ``.npz`` open as ``fh``; of a member
    stored uncompressed only those rows are read."""
    shape, fortran, dtype, length = header
    if info.compress_type != zipfile.ZIP_STORED or dtype.hasobject or not shape[0]:
        with zf.open(info) as f:          # a compressed member cannot be sliced: read it whole
            return np.lib.format.read_array(f)[start:stop].copy()
    fh.seek(info.header_offset)            # the local file header: 30 bytes, the name, the extra field
    name_len, extra_len = struct.unpack("<HH", fh.read(30)[26:30])
    offset = info.header_offset + 30 + name_len + extra_len + length
    stop = min(stop, shape[0])             # a short member: the rows it has (refused later, by length)
    start = min(start, stop)
    m, size = stop - start, dtype.itemsize
    if len(shape) == 1 or not fortran:     # the rows are one contiguous block
        width = int(np.prod(shape[1:], dtype=np.int64))
        return _read_at(fh, offset + start * width * size, m * width, dtype).reshape((m,) + tuple(shape[1:]))
    out = np.empty((m, shape[1]), dtype)   # Fortran order: each column is a block
    for j in range(shape[1]):
        out[:, j] = _read_at(fh, offset + (j * shape[0] + start) * size, m, dtype)
    return out


def _read_at(fh, offset, count, dtype):
    """``count`` items of ``dtype`` at byte ``offset`` of ``fh``.

    Read, not memory-mapped: a mapped file cut short by a writer ends the process with SIGBUS,
    a short read is an error that names the file.
    """
    out = np.empty(count, dtype)
    fh.seek(offset)
    if fh.readinto(out.view(np.uint8)) != out.nbytes:
        raise ValueError("the file ends inside an array")
    return out


def _numeric(dtype):
    """Whether an array of ``dtype`` holds real numbers (not records, strings, objects, complex)."""
    return dtype.names is None and dtype.kind in "biuf"


def _check_member(path, name, shape, dtype):
    """Refuse an ``.npz`` member that cannot be a point array, from its header."""
    what = "points" if name == "points" else f"array {name!r}"
    if not _numeric(dtype):
        raise CaseError(f"particles.file {path}: {what}: not an array of numbers (dtype {dtype})")
    if len(shape) not in (1, 2):
        expected = "(n, dim)" if name == "points" else "(n,) or (n, k)"
        raise CaseError(f"particles.file {path}: {what}: an array of shape {tuple(shape)}, expected {expected}")


def _read_npz(comm, path, wanted):
    rank, size = comm.Get_rank(), comm.Get_size()

    def read():
        with open(path, "rb") as fh, zipfile.ZipFile(fh) as zf:        # one open file for every member
            members = {os.path.splitext(i.filename)[0]: i for i in zf.infolist() if i.filename.endswith(".npy")}
            if "points" not in members:
                raise CaseError(f"particles.file {path}: no array 'points' (the positions, shape (n, dim))")
            names = ["points"] + sorted(k for k in wanted if k in members and k != "points")
            headers = {k: _npz_header(zf, members[k]) for k in names}
            for k in names:
                _check_member(path, k, headers[k][0], headers[k][2])
            n = headers["points"][0][0]
            start, stop = id_slice(n, rank, size)
            x = np.asarray(_npz_member(fh, zf, members["points"], headers["points"], start, stop), dtype=np.float64)
            arrays = {k: _npz_member(fh, zf, members[k], headers[k], start, stop) for k in names[1:]}
        return Rows(path, start, n, x[:, None] if x.ndim == 1 else x, arrays)
    return guarded(comm, lambda: _reading(path, read))


def _read_pvtu(comm, path, wanted):
    """The pieces of a ``.pvtu`` shared among the ranks in order, each read whole."""
    from ..output import _NUMPY_TYPES, _piece_size, read_piece
    rank, size = comm.Get_rank(), comm.Get_size()

    def read():
        grid = ET.parse(path).getroot().find("PUnstructuredGrid")
        if grid is None:
            raise ValueError("not a PUnstructuredGrid file")
        specs = {a.get("Name"): (np.dtype(_NUMPY_TYPES.get(a.get("type"), "float64")),
                                 int(a.get("NumberOfComponents", "1")))
                 for a in grid.iterfind("PPointData/PDataArray")}
        sources = [os.path.join(os.path.dirname(path), p.get("Source")) for p in grid.iterfind("Piece")]
        stamps = tuple((s, _stamp(s)) for s in sources)      # before any piece is read
        sizes = [_piece_size(s) for s in sources]
        a, b = id_slice(len(sources), rank, size)
        x, arrays = [np.empty((0, 3))], {k: [] for k in wanted if k in specs}
        for s, m in zip(sources[a:b], sizes[a:b]):
            if m == 0:
                continue            # zero-point pieces contribute nothing
            piece_points, piece_data = read_piece(s)
            x.append(piece_points)
            for k in arrays:
                arrays[k].append(piece_data[k])
        out = {}
        for k, parts in arrays.items():
            dtype, ncomp = specs[k]
            out[k] = np.concatenate(parts) if parts else np.empty((0,) if ncomp == 1 else (0, ncomp), dtype)
        return Rows(path, int(sum(sizes[:a])), int(sum(sizes)), np.concatenate(x).astype(np.float64), out,
                    sources=stamps)
    return guarded(comm, lambda: _reading(path, read))


def _stamp_of(st):
    return st.st_dev, st.st_ino, st.st_size, st.st_mtime_ns


def _stamp(path):
    """``(device, inode, size, mtime_ns)`` of ``path``; None where it cannot be stat'ed."""
    try:
        return _stamp_of(os.stat(path))
    except OSError:
        return None


def _digest(path, stamp):
    """The BLAKE2b digest of the file ``path`` if it is the file ``stamp`` describes from the
    first byte read to the last, else None.  Not collective."""
    h = hashlib.blake2b(digest_size=32)
    try:
        with open(path, "rb") as fh:
            if _stamp_of(os.fstat(fh.fileno())) != stamp:
                return None
            for chunk in iter(lambda: fh.read(1 << 22), b""):
                h.update(chunk)
            return h.digest() if _stamp_of(os.fstat(fh.fileno())) == stamp else None
    except OSError:
        return None


def _identity(comm, path, files):
    """``{"file", "size", "mtime_ns", "blake2b"}`` of the file read (``files``: ``[(path,
    stamp before reading)]``, the file first, every rank's list), or None where it changed:
    its stamps differ between the ranks or from those after the read, or the bytes hashed are
    not those stamped.  Collective; the files are hashed by the ranks in turn.
    """
    unchanged = all(_stamp(p) == s and s is not None for p, s in files)
    as_rank0 = comm.bcast(files) == files       # on every rank: a collective is never skipped
    same = comm.allreduce(unchanged and as_rank0, op=MPI.LAND)
    if not same:
        return None
    rank, size = comm.Get_rank(), comm.Get_size()
    mine = {k: _digest(p, s) for k, (p, s) in enumerate(files) if k % size == rank}
    digests = {}
    for part in comm.allgather(mine):
        digests.update(part)
    if any(d is None for d in digests.values()):
        return None
    whole = hashlib.blake2b(digest_size=32)
    for k in range(len(files)):           # a .pvtu: the file and its pieces, in order
        whole.update(digests[k])
    digest = digests[0] if len(files) == 1 else whole.digest()
    return {"file": path, "size": files[0][1][2], "mtime_ns": files[0][1][3], "blake2b": digest.hex()}


def _well_formed(rows):
    """Refuse points and arrays that cannot be a scene's, whatever the format.  Not collective.

    The messages do not depend on the rank: they name shapes by their columns, not their rows.
    """
    x = rows.x
    if x.ndim != 2 or not 1 <= x.shape[1] <= 3:
        got = f"{x.shape[1]} coordinates per particle" if x.ndim == 2 else f"an array of {x.ndim} dimensions"
        raise CaseError(f"particles.file {rows.label}: points: {got}, expected (n, dim) with 1, 2 or 3 "
                        "coordinates per particle")
    if not rows.n_total:
        raise CaseError(f"particles.file {rows.label}: points: no particles (the file has 0 points)")
    for name, a in sorted(rows.arrays.items()):
        if not _numeric(a.dtype):
            raise CaseError(f"particles.file {rows.label}: array {name!r}: not an array of numbers (dtype {a.dtype})")
        if a.ndim not in (1, 2):
            raise CaseError(f"particles.file {rows.label}: array {name!r}: an array of {a.ndim} dimensions, expected "
                            "one value or one vector per point")


#: File suffix -> reader of a scene file (``particles.file``); any other suffix goes to meshio.
READERS = Registry("scene file format", key="particles.file")
READERS.register(".npz", _read_npz)
READERS.register(".csv", _read_csv)
READERS.register(".pvtu", _read_pvtu)
READERS.register(".vtu", _read_vtu)


def read_rows(comm, path, wanted):
    """This rank's rows of the scene file ``path`` and the arrays of ``wanted`` it holds.

    Collective.  The format is chosen by the suffix (:data:`READERS`, else meshio).  The rows'
    ``identity`` says which version of the file was read; a file that changed while it was read
    (its stamps differ between the ranks or across the read) is refused on every rank.
    """
    def exists():
        if os.path.isdir(path):
            raise CaseError(f"particles.file {path}: is a directory, not a file")
        if not os.path.isfile(path):
            raise CaseError(f"particles.file {path}: no such file")
    guarded(comm, exists)
    before = _stamp(path)
    suffix = os.path.splitext(path)[1].lower()
    reader = READERS.get(suffix) if suffix in READERS else _read_meshio
    rows, error = None, None
    try:
        rows = reader(comm, path, set(wanted))
    except CaseError as exc:          # raised on every rank alike (the readers agree on errors)
        error = exc
    identity = _identity(comm, path, [(path, before)] + list(rows.sources if rows is not None else ()))
    if identity is None:              # a reading error too may come of a file being written
        raise CaseError(f"particles.file {path}: the file changed while it was read (its size, time or inode "
                        "differs between the ranks or across the read): run again once it is no longer "
                        "written to (write a new version elsewhere and rename it into place)") from error
    if error is not None:
        raise error
    rows.identity = identity
    guarded(comm, lambda: _well_formed(rows))
    return rows
