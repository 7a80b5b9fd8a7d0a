"""Parallel VTK output (one ``.vtu`` piece per rank plus ``.pvtu``/``.pvd`` indices) and
crash-safe output directories.

Every file is written under a temporary name in its final directory, fsynced and renamed into
place, so a reader never sees a truncated file; :func:`staged_output` extends the guarantee to a
whole directory.
"""

import contextlib
import errno
import os
import re
import secrets
import shutil
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np

from . import signals
from .errors import agree
from .atomic import atomic_write, atomic_write_json, atomic_write_text  # noqa: F401 (re-exported)

# numpy dtype name -> VTK XML type name, as VTK's writer spells it in the pieces.
VTK_TYPES = {"float64": "Float64", "float32": "Float32", "int8": "Int8", "uint8": "UInt8",
             "int32": "Int32", "int64": "Int64"}
_NUMPY_TYPES = {v: k for k, v in VTK_TYPES.items()}


def quoteattr(text):
    """``text`` as a quoted XML attribute value, exactly as ``xml.sax.saxutils.quoteattr`` writes
    it (whose module loads urllib, email and ssl on import)."""
    for char, entity in (("&", "&amp;"), (">", "&gt;"), ("<", "&lt;"), ("\n", "&#10;"), ("\r", "&#13;"),
                         ("\t", "&#9;")):
        text = text.replace(char, entity)
    if '"' not in text:
        return f'"{text}"'
    if "'" not in text:
        return f"'{text}'"
    return '"' + text.replace('"', "&quot;") + '"'


def prepare_piece(name, points, point_data):
    """Validate this rank's input; return padded points, arrays and [(name, vtk type, ncomp)]."""
    if not isinstance(name, str) or not name or "/" in name or os.sep in name:
        raise ValueError(f"name must be a non-empty file name, got {name!r}")
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or not 1 <= pts.shape[1] <= 3:
        raise ValueError(f"points must have shape (n, d) with d in 1..3, got {pts.shape}")
    n = len(pts)
    pts = np.pad(pts, ((0, 0), (0, 3 - pts.shape[1])))  # VTK points always have 3 components
    arrays, specs = {}, []
    for key, value in point_data.items():
        a = np.asarray(value)
        if not isinstance(key, str) or a.dtype.name not in VTK_TYPES:
            raise ValueError(f"point_data[{key!r}]: need a str name and one of "
                             f"{sorted(VTK_TYPES)}, got dtype {a.dtype}")
        if a.shape not in ((n,), (n, 3)):
            raise ValueError(f"point_data[{key!r}]: shape {a.shape}, expected ({n},) or ({n}, 3)")
        arrays[key] = np.ascontiguousarray(a, dtype=a.dtype.name)  # native byte order
        specs.append((key, VTK_TYPES[a.dtype.name], 1 if a.ndim == 1 else 3))
    return pts, arrays, specs


def _empty_vtu(specs):
    # A piece of no point is written by hand (meshio 5.3's reader rejects zero-point files, and
    # the scene reader of other tools may use it); empty ascii arrays are valid VTK XML.
    def array(vtk_type, ncomp, name):
        return (f'<DataArray type="{vtk_type}" Name={quoteattr(name)} '
                f'NumberOfComponents="{ncomp}" format="ascii"></DataArray>')
    return "\n".join([
        '<?xml version="1.0"?>',
        '<VTKFile type="UnstructuredGrid" version="0.1" byte_order="LittleEndian">',
        '<UnstructuredGrid>', '<Piece NumberOfPoints="0" NumberOfCells="0">',
        '<Points>', array("Float64", 3, "Points"), '</Points>',
        '<Cells>', array("Int64", 1, "connectivity"), array("Int64", 1, "offsets"),
        array("UInt8", 1, "types"), '</Cells>',
        '<PointData>', *(array(t, c, n) for n, t, c in specs), '</PointData>',
        '</Piece>', '</UnstructuredGrid>', '</VTKFile>', ''])


def _pvtu_xml(name, specs, size):
    scalars = next((n for n, _, c in specs if c == 1), None)
    return "\n".join([
        '<?xml version="1.0"?>',
        '<VTKFile type="PUnstructuredGrid" version="0.1" byte_order="LittleEndian">',
        '  <PUnstructuredGrid GhostLevel="0">',
        "    <PPointData" + (f" Scalars={quoteattr(scalars)}" if scalars else "") + ">",
        *(f'      <PDataArray type="{t}" Name={quoteattr(n)} NumberOfComponents="{c}"/>'
          for n, t, c in specs),
        '    </PPointData>',
        '    <PPoints>', '      <PDataArray type="Float64" NumberOfComponents="3"/>',
        '    </PPoints>',
        *(f"    <Piece Source={quoteattr(f'{name}/piece_{r:04d}.vtu')}/>" for r in range(size)),
        '  </PUnstructuredGrid>', '</VTKFile>', ''])


def _pvd_xml(file):
    return pvd_xml([(0, file)])


def _shortest(t):
    """``t`` as the shortest text that reads back as it (``0``, ``0.1``, ``1e-05``)."""
    text = repr(float(t))
    return text[:-2] if text.endswith(".0") else text


def pvd_xml(entries):
    """A ``.pvd`` collection of ``(timestep, file)`` entries (files relative to the ``.pvd``):
    ParaView opens it as one time series."""
    return "\n".join([
        '<?xml version="1.0"?>',
        '<VTKFile type="Collection" version="0.1" byte_order="LittleEndian">', '  <Collection>',
        *(f'    <DataSet timestep={quoteattr(_shortest(t))} group="" part="0" file={quoteattr(str(f))}/>'
          for t, f in entries),
        '  </Collection>', '</VTKFile>', ''])


# output.compression -> (the compressor's name in the file, its function in VTK's bundled library)
COMPRESSION = {"none": None, "lz4": ("vtkLZ4DataCompressor", "lz4"), "zlib": ("vtkZLibDataCompressor", "zlib"),
               "lzma": ("vtkLZMADataCompressor", "lzma")}
# VTK's XML writer: compressed arrays in blocks of 32 KiB, its default compression level 5.
BLOCK_BYTES = 1 << 15
LEVEL = 5
LZMA_CHECK = 1                               # LZMA_CHECK_CRC32, as VTK's LZMA compressor


def write_piece(path, pts, arrays, compression):
    """Write one non-empty piece as VTK's XML writer does, byte for byte: one vertex cell per
    point, every array raw (not base64) in the file's appended section, in 32 KiB blocks through
    the compressor of VTK's own bundled library if asked, 64-bit block headers.

    Not collective.  The file is what ``vtkXMLUnstructuredGridWriter`` writes for the same grid
    (tests/test_output_bytes.py compares the two): ParaView, VTK and meshio read it.  Only the
    compressor's small library is loaded (ctypes), not VTK's modules, whose loading cost more
    than the write (docs/dev/performance.md).
    """
    n = len(pts)
    blocks = list(arrays.items())
    blocks += [("Points", pts), ("connectivity", np.arange(n, dtype=np.int64)),
               ("offsets", np.arange(1, n + 1, dtype=np.int64)), ("types", np.ones(n, dtype=np.uint8))]
    compressor = _compressor(compression)
    # Point arrays and points carry their ranges; the cells' arrays have none.
    ranges = [_range(a) if k <= len(arrays) else ("", "") for k, (_, a) in enumerate(blocks)]
    try:
        with open(path, "wb") as f:
            # The header's offset fields have a fixed width: written first with zeros, then again
            # once the arrays (streamed one at a time, as VTK does) have told their offsets.
            f.write(_piece_header(blocks, len(arrays), compression, ranges, [0] * len(blocks)))
            offsets, start = [], f.tell()
            for _, a in blocks:
                offsets.append(f.tell() - start)
                f.writelines(_encode(np.ascontiguousarray(a).reshape(-1).view(np.uint8), compressor))
            f.write(b"\n  </AppendedData>\n</VTKFile>\n")
            header = _piece_header(blocks, len(arrays), compression, ranges, offsets)
            if len(header) != start:                   # an offset wider than its reserved field
                raise OSError(f"{path}: an array offset does not fit the header's 20 characters")
            f.seek(0)
            f.write(header)
    except OSError as exc:
        raise OSError(f"could not write {path}: {exc.strerror or exc}") from exc


def _piece_header(blocks, point_arrays, compression, ranges, offsets):
    """The XML of a piece up to its appended data: ``blocks`` the (name, array) of the point data
    (the first ``point_arrays``), the points and the cells' three arrays, with their ``ranges``
    (RangeMin, RangeMax texts) at ``offsets``."""
    n = len(blocks[point_arrays][1])
    lines = ['<VTKFile type="UnstructuredGrid" version="1.0" byte_order="LittleEndian" header_type="UInt64"'
             + (f' compressor="{COMPRESSION[compression][0]}"' if COMPRESSION[compression] else "") + ">",
             "  <UnstructuredGrid>",
             f"    <Piece {_reserved('NumberOfPoints', n)} {_reserved('NumberOfCells', n)}>",
             "      <PointData>"]
    for k, (name, a) in enumerate(blocks):
        if k == point_arrays:
            lines += ["      </PointData>", "      <CellData>", "      </CellData>", "      <Points>"]
        elif k == point_arrays + 1:
            lines += ["      </Points>", "      <Cells>"]
        lo, hi = ranges[k]
        components = f' NumberOfComponents="{a.shape[1]}"' if a.ndim == 2 else ""
        lines.append(f'        <DataArray type="{VTK_TYPES[a.dtype.name]}" Name={quoteattr(name)}{components} '
                     f'format="appended" {_reserved("RangeMin", lo)} {_reserved("RangeMax", hi)} '
                     f'{_reserved("offset", offsets[k])}/>')
    lines += ["      </Cells>", "    </Piece>", "  </UnstructuredGrid>", '  <AppendedData encoding="raw">', "   _"]
    return "\n".join(lines).encode()


def _reserved(name, value):
    # VTK reserves 20 characters for these values (so that it can rewrite them in place).
    return f'{name}="' + f'{value}"'.ljust(21)


def _range(a):
    """RangeMin and RangeMax as VTK writes them: the range of the values (of the vectors' norms for
    3 components: the square root of the squared norms' range), NaN skipped, floats to 11
    significant digits; VTK starts a float range at (1e299, -1e299), which bounds it."""
    if a.ndim == 2:
        a = a.astype(np.float64, copy=False)
    values = np.einsum("ij,ij->i", a, a) if a.ndim == 2 else a
    if values.dtype.kind == "f":
        numbers = values[~np.isnan(values)]
        lo = min(1e299, float(numbers.min())) if len(numbers) else 1e299
        hi = max(-1e299, float(numbers.max())) if len(numbers) else -1e299
        if a.ndim == 2:                                        # C's sqrt(-1e299) prints -nan
            return f"{np.sqrt(lo):.11g}", f"{np.sqrt(hi):.11g}" if hi >= 0 else "-nan"
        return f"{lo:.11g}", f"{hi:.11g}"
    return f"{values.min()}", f"{values.max()}"


def _encode(data, compressor):
    """An array's bytes in the appended section: a UInt64 byte count then the bytes, or, through a
    compressor, the block count, block size, last block's size and each block's compressed size
    (UInt64) then the compressed blocks."""
    if compressor is None:
        return [np.uint64(len(data)).tobytes(), data]
    size = len(data)
    starts = range(0, size, BLOCK_BYTES)
    parts = [compressor(data[i:i + BLOCK_BYTES]) for i in starts]
    header = np.array([len(parts), BLOCK_BYTES, size % BLOCK_BYTES, *map(len, parts)], dtype=np.uint64)
    return [header.tobytes(), *parts]


_COMPRESSORS = {}


def _compressor(compression):
    """A function compressing a uint8 array's bytes as VTK's compressor ``compression`` does
    (ctypes into the library VTK's wheel bundles), or None for "none"."""
    if COMPRESSION[compression] is None:
        return None
    if compression not in _COMPRESSORS:
        _COMPRESSORS[compression] = _load_compressor(COMPRESSION[compression][1])
    return _COMPRESSORS[compression]


def _load_compressor(kind):
    import ctypes
    import importlib.util
    # vtkmodules' directory without running its __init__ (which loads VTK's core).
    folder = importlib.util.find_spec("vtkmodules").submodule_search_locations[0]
    lib = ctypes.CDLL(os.path.join(folder, f"libvtk{kind}.so"))
    size_t, ptr = ctypes.c_size_t, ctypes.c_void_p
    if kind == "lz4":
        bound, fn = lib.vtklz4_LZ4_compressBound, lib.vtklz4_LZ4_compress_fast
        bound.restype, bound.argtypes = ctypes.c_int, [ctypes.c_int]
        fn.restype, fn.argtypes = ctypes.c_int, [ptr, ptr, ctypes.c_int, ctypes.c_int, ctypes.c_int]

        def compress(data):
            out = np.empty(bound(len(data)), np.uint8)
            used = fn(data.ctypes.data, out.ctypes.data, len(data), len(out), LEVEL)
            if used <= 0:
                raise OSError("LZ4 could not compress an array")
            return out[:used]
    elif kind == "zlib":
        bound, fn = lib.vtkzlib_compressBound, lib.vtkzlib_compress2
        bound.restype, bound.argtypes = ctypes.c_ulong, [ctypes.c_ulong]
        fn.restype, fn.argtypes = ctypes.c_int, [ptr, ctypes.POINTER(ctypes.c_ulong), ptr, ctypes.c_ulong, ctypes.c_int]

        def compress(data):
            used = ctypes.c_ulong(bound(len(data)))
            out = np.empty(used.value, np.uint8)
            if fn(out.ctypes.data, ctypes.byref(used), data.ctypes.data, len(data), LEVEL) != 0:
                raise OSError("zlib could not compress an array")
            return out[:used.value]
    else:
        fn = lib.vtklzma_lzma_easy_buffer_encode
        fn.restype = ctypes.c_int
        fn.argtypes = [ctypes.c_uint32, ctypes.c_int, ptr, ptr, size_t, ptr, ctypes.POINTER(size_t), size_t]

        def compress(data):
            out = np.empty(len(data) + len(data) // 2 + 1024, np.uint8)
            used = size_t(0)
            if fn(LEVEL, LZMA_CHECK, None, data.ctypes.data, len(data), out.ctypes.data, ctypes.byref(used),
                  len(out)) != 0:
                raise OSError("LZMA could not compress an array")
            return out[:used.value]
    return compress


@contextlib.contextmanager
def _vtk_quiet():
    """VTK's error and warning messages of the block collected (yielded: a list with the text,
    empty if none) instead of printed on stderr, so that the caller raises them as one error:
    VTK's output window is swapped for a string one, and its logger's stderr sink turned off,
    for the time of the block."""
    from vtkmodules.vtkCommonCore import vtkLogger, vtkOutputWindow, vtkStringOutputWindow
    cutoff = vtkLogger.GetCurrentVerbosityCutoff()
    vtkLogger.SetStderrVerbosity(vtkLogger.VERBOSITY_OFF)
    previous = vtkOutputWindow.GetInstance()
    previous.Register(None)                  # kept alive while it is not the instance
    window = vtkStringOutputWindow()
    vtkOutputWindow.SetInstance(window)
    errors = []
    try:
        yield errors
    finally:
        vtkOutputWindow.SetInstance(previous)
        previous.UnRegister(None)
        vtkLogger.SetStderrVerbosity(vtkLogger.ConvertToVerbosity(cutoff))
        # "ERROR: In vtkXMLWriter.cxx, line 632 vtkXMLUnstructuredGridWriter (0x...): text": the texts
        text = " ".join(window.GetOutput().split())
        found = re.findall(r"(?:ERROR|Warning): In \S+, line \d+ \S+ \(0x[0-9a-f]+\): (.*?)(?= ERROR: | Warning: |$)", text)
        # the pipeline's own "Algorithm ... returned failure for request: <its state>" adds nothing
        errors.extend([m.strip() for m in found if "returned failure for request" not in m]
                      or ([text] if text else []))


def write_pvtu(comm, directory, name, points, point_data, compression="lz4"):
    """Write this rank's particles as one piece of a parallel VTK unstructured grid.

    Collective.  Rank ``r`` writes ``<directory>/<name>/piece_<r:04d>.vtu`` (one vertex cell
    per point); rank 0 then writes ``<directory>/<name>.pvtu`` listing the pieces in rank order
    and ``<directory>/<name>.pvd`` referencing it.  Every file is written atomically.

    Parameters
    ----------
    comm : mpi4py.MPI.Comm
    directory : str or path-like
        Existing or new output directory, the same on every rank.
    name : str
        Base name of the data set, the same on every rank.
    points : (n, d) array_like
        This rank's coordinates, ``d`` in 1..3 (padded to 3 with zeros); ``n`` may be 0.
    point_data : dict of str -> ndarray
        Arrays of shape ``(n,)`` or ``(n, 3)`` and dtype float64, float32, int8, uint8, int32
        or int64.  Every rank must pass the same names, dtypes and component counts.
    compression : {"none", "lz4", "zlib", "lzma"}
        Compression of the pieces' binary arrays (none, or VTK's LZ4, zlib or LZMA compressor).

    Returns
    -------
    pathlib.Path
        The ``.pvtu`` path, on every rank.

    Raises
    ------
    ValueError
        On every rank, before anything is written, if any rank's input is invalid or the ranks
        disagree on the arrays.
    RuntimeError
        On every rank if writing failed on any rank.
    """
    directory = Path(directory)
    specs, error = None, None
    try:
        pts, arrays, specs = prepare_piece(name, points, point_data)
    except ValueError as exc:
        error = exc
    agree(comm, error, "write_pvtu input validation", ValueError)
    all_specs = comm.allgather(sorted(specs))  # order-insensitive: pieces are matched by name
    if any(s != all_specs[0] for s in all_specs):
        raise ValueError("ranks disagree on point_data (name, type, components): "
                         + "; ".join(f"rank {r}: {s}" for r, s in enumerate(all_specs)))

    piece, error = directory / name / f"piece_{comm.rank:04d}.vtu", None
    try:
        piece.parent.mkdir(parents=True, exist_ok=True)
        if len(pts):
            atomic_write(piece, lambda tmp: write_piece(tmp, pts, arrays, compression))
        else:
            atomic_write_text(piece, _empty_vtu(specs))
    except Exception as exc:  # reported collectively so the other ranks do not hang
        error = exc
    # The allgather is also the barrier: every piece exists before the index names it.
    agree(comm, error, f"writing the pieces of {name!r}", RuntimeError)

    pvtu, error = directory / f"{name}.pvtu", None
    if comm.rank == 0:
        try:
            atomic_write_text(pvtu, _pvtu_xml(name, specs, comm.size))
            atomic_write_text(directory / f"{name}.pvd", _pvd_xml(pvtu.name))
        except Exception as exc:
            error = exc
    agree(comm, error, f"writing {pvtu}", RuntimeError)
    return pvtu


def piece_header(path, limit=1 << 20):
    """The XML header of a ``.vtu`` piece as an element tree, without its data.

    Not collective.  VTK's raw appended section (``<AppendedData encoding="raw">``) is binary, so
    the file as a whole is not well-formed XML: only what precedes that section is parsed, and the
    file's root element closed.  A file without one is parsed whole.
    """
    with open(path, "rb") as f:
        head = f.read(limit)
        cut = head.find(b"<AppendedData")
        if cut < 0:
            return ET.parse(path).getroot()
    return ET.fromstring(head[:cut] + b"</VTKFile>")


def _piece_size(path):
    piece = piece_header(path).find(".//Piece")
    if piece is None:
        raise ValueError(f"{path}: no <Piece> element")
    return int(piece.get("NumberOfPoints"))


def read_piece(path):
    """Read one ``.vtu`` piece with VTK's XML reader: ``(points (n, 3) float64, {name: array})``.

    Not collective.  The arrays keep the piece's types (``vtk_to_numpy``), copied out of VTK's
    memory.  A file VTK cannot read raises ValueError with VTK's message (VTK's own printing is
    kept off).  meshio reads these files too, but VTK reads the raw appended arrays
    :func:`write_pvtu` writes many times faster (docs/dev/performance.md).
    """
    from vtkmodules.util.numpy_support import vtk_to_numpy
    from vtkmodules.vtkIOXML import vtkXMLUnstructuredGridReader
    reader = vtkXMLUnstructuredGridReader()
    reader.SetFileName(os.fspath(path))
    with _vtk_quiet() as errors:
        reader.Update()
    grid = reader.GetOutput()
    if errors or reader.GetErrorCode() or grid is None or grid.GetPoints() is None:
        raise ValueError(f"{path}: VTK cannot read it as an unstructured grid"
                         + (f" ({'; '.join(errors)})" if errors else ""))
    points = np.array(vtk_to_numpy(grid.GetPoints().GetData()), dtype=np.float64)
    pd = grid.GetPointData()
    data = {pd.GetArrayName(k): np.array(vtk_to_numpy(pd.GetArray(k))) for k in range(pd.GetNumberOfArrays())}
    return points, data


def read_pvtu(path):
    """Read a ``.pvtu`` written by :func:`write_pvtu`, concatenating the pieces in order.

    Not collective (a serial reader for tests and tools).

    Returns
    -------
    points : (N, 3) float64 ndarray
    point_data : dict of str -> ndarray
        Shape ``(N,)`` or ``(N, ncomp)``, dtype as declared in the ``.pvtu``.
    """
    path = Path(path)
    root = ET.parse(path).getroot()
    grid = root.find("PUnstructuredGrid")
    if root.get("type") != "PUnstructuredGrid" or grid is None:
        raise ValueError(f"{path}: not a PUnstructuredGrid file")
    specs = [(a.get("Name"), np.dtype(_NUMPY_TYPES[a.get("type")]),
              int(a.get("NumberOfComponents", "1")))
             for a in grid.iterfind("PPointData/PDataArray")]
    points, chunks = [], {n: [] for n, _, _ in specs}
    for piece in grid.iterfind("Piece"):
        source = path.parent / piece.get("Source")
        if _piece_size(source) == 0:
            continue  # zero-point pieces contribute nothing
        piece_points, piece_data = read_piece(source)
        points.append(piece_points)
        for n in chunks:
            chunks[n].append(piece_data[n])

    def cat(parts, dtype, tail):
        if not parts:
            return np.empty((0, *tail), dtype)
        return np.concatenate(parts).astype(dtype, copy=False)

    data = {n: cat(chunks[n], dt, () if c == 1 else (c,)) for n, dt, c in specs}
    return cat(points, np.float64, (3,)), data


def read_pvd(path):
    """Return the ``(timestep, file)`` entries of a ``.pvd`` collection, in file order.

    Not collective.
    """
    root = ET.parse(path).getroot()
    return [(float(d.get("timestep", "0")), d.get("file"))
            for d in root.iterfind("Collection/DataSet")]


PARAVIEW_STATE = '''"""ParaView view of this run: {what}.

Open it with ``paraview --script=view.py``, or render it without a display with
``pvbatch view.py --save`` (or ``pvpython``; writes {pngs} next to this file).  A ParaView
built for X alone (Debian's) needs an X server for that: ``xvfb-run -a pvbatch view.py --save``.
Written by sphpoisson; the run's directory is found from this file, or from the path it was
written to.
"""
import os
import sys

from paraview.simple import (AssignViewToLayout, ColorBy, CreateLayout, CreateView, GetColorTransferFunction,
                             PVDReader, Render, ResetCamera, SaveScreenshot, SetActiveView, Show)

WRITTEN_TO = {directory!r}
here = os.path.dirname(os.path.abspath(__file__)) if "__file__" in globals() else WRITTEN_TO
if not os.path.exists(os.path.join(here, "solution.pvd")):
    here = WRITTEN_TO
if "--save" in sys.argv and not os.environ.get("DISPLAY"):
    # ParaView aborts in C, past any Python handler, when its build needs X and finds none.
    print("view.py: no DISPLAY; if ParaView aborts with 'bad X server connection', "
          "run xvfb-run -a pvbatch view.py --save", file=sys.stderr, flush=True)
reader = PVDReader(registrationName="solution", FileName=os.path.join(here, "solution.pvd"))
layout = CreateLayout("sphpoisson")
views = {{}}
for array in {arrays}:
    view = CreateView("RenderView")
    AssignViewToLayout(view=view, layout=layout)
    SetActiveView(view)
    shown = Show(reader, view)
    shown.SetRepresentationType("Points")
    shown.PointSize = 3.0
    ColorBy(shown, ("POINTS", array))
    shown.RescaleTransferFunctionToDataRange(True, False)
    shown.SetScalarBarVisibility(view, True)
    GetColorTransferFunction(array).ApplyPreset("Cool to Warm" if array == "error" else "Viridis (matplotlib)", True)
    view.InteractionMode = "{mode}"
    ResetCamera(view)
    Render(view)
    views[array] = view
if "--save" in sys.argv:
    for array, view in views.items():
        SaveScreenshot(os.path.join(here, f"view_{{array}}.png"), view, ImageResolution=[800, 700])
'''


def write_paraview_state(path, final_dir, dim, arrays=("u", "error")):
    """Write ``view.py``, the ParaView Python state of a run (see :data:`PARAVIEW_STATE`).

    Not collective (rank 0 writes it).  ``final_dir`` is where the run's directory ends up (the
    script looks there when it cannot locate itself); 1D and 2D runs open in the 2D interaction
    mode.  ``arrays``: the point arrays to show, one view each (``("u",)`` for a run without an
    exact solution, which has no ``error`` array).
    """
    arrays = tuple(arrays)
    what = "colour by " + " and by ".join(arrays) + (", side by side" if len(arrays) > 1 else "")
    if "error" not in arrays:
        what += " (no error panel: the run has no exact solution, problem.exact)"
    text = PARAVIEW_STATE.format(directory=os.path.abspath(final_dir), mode="2D" if dim < 3 else "3D", what=what,
                                 pngs=" and ".join(f"view_{a}.png" for a in arrays),
                                 arrays=repr(arrays).replace("'", '"'))
    atomic_write_text(path, text)


def _exchange(a, b):
    """Swap the directories ``a`` and ``b`` in one step (Linux ``renameat2(RENAME_EXCHANGE)``).

    Returns False where the system or file system cannot (then nothing happened).
    """
    import ctypes
    try:
        renameat2 = ctypes.CDLL(None, use_errno=True).renameat2
    except (OSError, AttributeError):
        return False
    at_fdcwd, rename_exchange = -100, 2
    if renameat2(at_fdcwd, os.fsencode(a), at_fdcwd, os.fsencode(b), rename_exchange) == 0:
        return True
    err = ctypes.get_errno()
    if err in (errno.EINVAL, errno.ENOSYS, errno.ENOTSUP):
        return False
    raise OSError(err, os.strerror(err), str(a))


def _publish(staging, final, old):
    """Put ``staging`` in place of ``final``; the previous ``final`` (if any) ends up at ``old``.

    Where the exchange is atomic no reader, and no kill at any moment, sees ``final`` missing;
    elsewhere two renames are made.  An interrupt waits until the names are consistent.
    """
    from .outdir import marker_kind
    with signals.critical():
        if not final.exists():
            os.rename(staging, final)
        elif marker_kind(final) is None and any(True for _ in os.scandir(final)):
            # Made by someone else since the run was checked: never replace it.
            raise OSError(errno.EEXIST, "a directory sphpoisson did not create is in the way", str(final))
        elif _exchange(staging, final):
            os.rename(staging, old)             # staging now holds the previous result
        else:
            os.rename(final, old)
            try:
                os.rename(staging, final)
            except OSError:
                os.rename(old, final)           # put the previous complete result back
                raise


def _remove_tree(path, seconds=2.0, pause=0.005):
    """Remove ``path`` even while other ranks still write into it.

    A signal ends the job from rank 0 while the other ranks go on until the launcher stops them:
    a piece they create after ``rmtree`` listed the directory makes its final ``rmdir`` fail,
    and the staging directory would stay.  Once the directory is gone nothing recreates it (its
    writers only open files inside it, a few each), so it is tried again until it is gone, for
    at most ``seconds``.
    """
    import time
    deadline = time.monotonic() + seconds
    while True:
        shutil.rmtree(path, ignore_errors=True)
        if not os.path.lexists(path) or time.monotonic() > deadline:
            return
        time.sleep(pause)


@contextlib.contextmanager
def staged_output(comm, final_dir, kind="run"):
    """Build an output directory under a temporary name and publish it only on success.

    Collective on entry and on normal exit.  Yields (on every rank) a fresh staging directory
    ``<final_dir>.partial-<token>`` that holds only the ownership marker
    (:data:`sphpoisson.outdir.MARKER`, of ``kind``).  On normal exit rank 0 puts the staging
    directory in place of ``final_dir`` (an atomic exchange where the file system allows it) and
    removes the previous result, so readers see either the previous complete result or the new
    one.  On an exception no collective call is made (other ranks may never get here): rank 0
    removes the staging directory and the exception propagates; so it does when a signal ends
    the process (:mod:`sphpoisson.signals`).

    The caller has checked that ``final_dir`` may be replaced (:func:`sphpoisson.outdir.check_out_dir`)
    and holds its :class:`sphpoisson.outdir.OutputLock` (or, for the runs of a study, the study's).

    Parameters
    ----------
    comm : mpi4py.MPI.Comm
    final_dir : str or path-like
        The same path on every rank; parent directories are created.
    kind : str
        The marker's kind (``"run"``).

    Yields
    ------
    pathlib.Path
        The staging directory.
    """
    from .outdir import write_marker
    final = Path(os.path.abspath(final_dir))
    token = comm.bcast(secrets.token_hex(6) if comm.rank == 0 else None, root=0)
    staging = final.with_name(f"{final.name}.partial-{token}")
    error = None
    if comm.rank == 0:
        try:
            staging.mkdir(parents=True)
            write_marker(staging, kind)
        except OSError as exc:
            error = exc
    agree(comm, error, f"creating {staging}", RuntimeError)
    old = final.with_name(f"{final.name}.old-{token}")

    def remove():
        if comm.rank == 0:
            _remove_tree(staging)
            _remove_tree(old)

    with signals.on_interrupt(remove):
        try:
            yield staging
        except BaseException:
            remove()
            raise
        comm.Barrier()  # every rank has finished writing into the staging directory
        error = None
        if comm.rank == 0:
            try:
                _publish(staging, final, old)
                shutil.rmtree(old, ignore_errors=True)
            except OSError as exc:
                error = exc
                remove()
    agree(comm, error, f"publishing {final}", RuntimeError)
