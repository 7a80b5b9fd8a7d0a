"""Reading a scene file: every format gives each rank rows ``[start, start + n)`` of the file.

Formats (by the file's suffix), and how a file is shared among the ranks:

* ``.npz`` (``numpy.savez``): positions in ``points`` (n, dim) or (n, 3), arrays by name,
  vectors (n, k).  Members stored uncompressed (``numpy.savez``) are memory-mapped: each rank
  reads only its slice of rows.  Compressed members (``numpy.savez_compressed``) cannot be
  sliced: every rank decompresses the whole member and keeps its slice.
* ``.pvtu`` (a run's output): the pieces are shared among the ranks, each rank reads whole
  pieces (VTK's reader), so a run's output is read back in parallel by as many ranks as it has
  pieces.
* ``.vtu``: VTK's reader (it decodes every compressor VTK writes, LZ4 included); rank 0 reads it
  and sends each rank its slice.
* ``.csv``: a header row naming the columns, positions ``x``, ``y`` (and ``z``), vector arrays
  as ``<name>_x``, ``<name>_y`` (, ``<name>_z``).  Rank 0 reads it and sends each rank its slice.
* every other suffix: meshio's readers (``.vtk``, ``.xdmf``, ...), points and point data.  meshio reads a file whole, so rank 0 reads it and sends each rank its slice:
  only rank 0 needs the memory of the whole file.

The particle ids are the rows of the file (pieces of a ``.pvtu`` in order), so the particle set
and the result do not depend on the number of ranks; the particles are then partitioned like any
other (:mod:`sphpoisson.partition`).
"""

import os
import struct
import xml.etree.ElementTree as ET
import zipfile
from dataclasses import dataclass, field

import numpy as np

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


def _read_vtu(comm, path, wanted):
    """A ``.vtu`` file through VTK's reader (every compressor VTK writes, LZ4 included), read by
    rank 0 and shared out as meshio's formats are."""
    from ..output import read_piece

    def read():
        try:
            x, data = read_piece(path)
        except (OSError, ValueError) as exc:
            raise _file_error(path, exc) from None
        return x, {k: v for k, v in data.items() if k in wanted}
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
    from ..output import _NUMPY_TYPES, _piece_size, read_piece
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
                    continue            # zero-point pieces contribute nothing
                piece_points, piece_data = read_piece(s)
                x.append(piece_points)
                for k in arrays:
                    arrays[k].append(piece_data[k])
        except CaseError:
            raise
        except (Exception, SystemExit) as exc:      # XML, VTK and file errors
            raise _file_error(path, exc) from None
        out = {}
        for k, parts in arrays.items():
            dtype, ncomp = specs[k]
            out[k] = np.concatenate(parts) if parts else np.empty((0,) if ncomp == 1 else (0, ncomp), dtype)
        return Rows(path, int(sum(sizes[:a])), int(sum(sizes)), np.concatenate(x).astype(np.float64), out)
    return guarded(comm, read)


#: File suffix -> reader of a scene file (``particles.file``); any other suffix goes to meshio.
READERS = Registry("scene file format", key="particles.file")
READERS.register(".npz", _read_npz)
READERS.register(".csv", _read_csv)
READERS.register(".pvtu", _read_pvtu)
READERS.register(".vtu", _read_vtu)


def read_rows(comm, path, wanted):
    """This rank's rows of the scene file ``path`` and the arrays of ``wanted`` it holds.

    Collective.  The format is chosen by the suffix (:data:`READERS`, else meshio).
    """
    def exists():
        if not os.path.isfile(path):
            raise CaseError(f"particles.file {path}: no such file")
    guarded(comm, exists)
    suffix = os.path.splitext(path)[1].lower()
    reader = READERS.get(suffix) if suffix in READERS else _read_meshio
    return reader(comm, path, set(wanted))
