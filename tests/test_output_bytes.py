"""sphpoisson.output writes a piece byte for byte as VTK's own XML writer does, for every
compression, dtype and range VTK formats specially (NaN, infinities, values beyond 1e299,
vectors), at sizes below, at and above one 32 KiB block.  Serial: no rank is involved."""

import numpy as np
import pytest

from sphpoisson import output


def _vtk_writes_piece(path, pts, arrays, compression):
    """The reference: the same grid through VTK's own XML writer (vertex cells, appended raw)."""
    from vtkmodules.util.numpy_support import numpy_to_vtk
    from vtkmodules.vtkCommonCore import vtkPoints
    from vtkmodules.vtkCommonDataModel import VTK_VERTEX, vtkCellArray, vtkUnstructuredGrid
    from vtkmodules.vtkIOXML import vtkXMLUnstructuredGridWriter
    n, kept = len(pts), []

    def wrap(a, name=None):
        kept.append(a)
        out = numpy_to_vtk(a, deep=False)
        if name is not None:
            out.SetName(name)
        return out

    grid, points, cells = vtkUnstructuredGrid(), vtkPoints(), vtkCellArray()
    points.SetData(wrap(pts))
    grid.SetPoints(points)
    cells.SetData(wrap(np.arange(n + 1, dtype=np.int64)), wrap(np.arange(n, dtype=np.int64)))
    grid.SetCells(VTK_VERTEX, cells)
    for key, a in arrays.items():
        grid.GetPointData().AddArray(wrap(a, key))
    writer = vtkXMLUnstructuredGridWriter()
    writer.SetFileName(str(path))
    writer.SetInputData(grid)
    writer.SetDataModeToAppended()
    writer.EncodeAppendedDataOff()
    writer.SetHeaderTypeToUInt64()
    getattr(writer, {"none": "SetCompressorTypeToNone", "lz4": "SetCompressorTypeToLZ4",
                     "zlib": "SetCompressorTypeToZLib", "lzma": "SetCompressorTypeToLZMA"}[compression])()
    assert writer.Write() == 1


@pytest.mark.parametrize("compression", sorted(output.COMPRESSION))
@pytest.mark.parametrize("n", [1, 900, 4096, 12345])      # 4096 float64: exactly one 32 KiB block
def test_pieces_are_byte_identical_to_vtks_writer(tmp_path, compression, n):
    rng = np.random.default_rng(n)
    pts = np.pad(rng.random((n, 2)), ((0, 0), (0, 1)))
    arrays = {"u": rng.standard_normal(n), "kind": rng.integers(0, 3, n).astype(np.int32),
              "id": np.arange(n, dtype=np.int64), "f32": rng.random(n).astype(np.float32),
              "flag": (rng.random(n) > .5).astype(np.int8), "byte": rng.integers(0, 255, n).astype(np.uint8),
              "vector": rng.standard_normal((n, 3)), "zero": -np.zeros(n),
              "holes": np.where(rng.random(n) > .5, np.nan, 1.0), "nan": np.full(n, np.nan),
              "inf": np.where(rng.random(n) > .9, np.inf, -2.5), "huge": rng.standard_normal(n) * 1e300,
              "huge_vector": rng.standard_normal((n, 3)) * 1e200, "nan_vector": np.full((n, 3), np.nan),
              "int_vector": rng.integers(-5, 5, (n, 3)).astype(np.int32)}
    output.write_piece(tmp_path / "ours.vtu", pts, arrays, compression)
    _vtk_writes_piece(tmp_path / "vtk.vtu", pts, arrays, compression)
    assert (tmp_path / "ours.vtu").read_bytes() == (tmp_path / "vtk.vtu").read_bytes()
