"""Every registered output format (:mod:`sphpoisson.writers`) round-trips a run's fields.

On any number of ranks: a run writes each format into its output directory and names its files
in the summary; the format's reader gives back exactly the particles and arrays the run holds,
every rank's, and a format switched off writes nothing.
"""

import json
import os

import numpy as np
import pytest

from conftest import ROOT
from sph_helpers import collective_check
from sphpoisson import writers

POISSON = os.path.join(ROOT, "cases", "poisson2d.toml")


def _gathered(comm, result):
    """Every rank's points and arrays of a :class:`sphpoisson.Result`, by global id."""
    parts = comm.allgather((result.points, result.arrays))
    points = np.concatenate([p for p, _ in parts])
    arrays = {name: np.concatenate([a[name] for _, a in parts]) for name in parts[0][1]}
    order = np.argsort(arrays["global_id"], kind="stable")
    return points[order], {name: a[order] for name, a in arrays.items()}


@pytest.mark.mpi
@pytest.mark.parametrize("name", list(writers.WRITERS))
def test_a_format_gives_back_the_fields_of_the_run(comm, mpi_tmp_path, name):
    from sphpoisson.api import run
    out = mpi_tmp_path / name
    sets = [f"output.{other}={'true' if other == name else 'false'}" for other in writers.WRITERS]
    result = run(POISSON, comm=comm, out_dir=str(out), overrides=["particles.n=[20,16]", *sets])
    points, arrays = _gathered(comm, result)

    def check():
        with open(out / "summary.json") as f:
            summary = json.load(f)
        read_points, read_arrays = writers.WRITERS[name].read(out)
        order = np.argsort(read_arrays["global_id"], kind="stable")
        n, d = points.shape
        assert np.array_equal(read_points[order][:, :d], points)
        assert not np.any(read_points[:, d:])             # padded to 3 components with zeros
        assert set(read_arrays) == set(arrays)
        for key, value in arrays.items():
            got = read_arrays[key][order]
            assert got.dtype == value.dtype and np.array_equal(got.reshape(value.shape), value), key
        # Every file and folder of the run is named in the summary (the marker file aside).
        named = {f.rstrip("/") for f in summary["files"]}
        assert {p for p in os.listdir(out) if not p.startswith(".")} == named
    collective_check(comm, check)


@pytest.mark.mpi
def test_formats_switched_off_write_no_fields(comm, mpi_tmp_path):
    from sphpoisson.api import run
    out = mpi_tmp_path / "none"
    run(POISSON, comm=comm, out_dir=str(out),
        overrides=["particles.n=[12,12]", *[f"output.{name}=false" for name in writers.WRITERS]])

    def check():
        assert sorted(p for p in os.listdir(out) if not p.startswith(".")) == ["run.log", "summary.json"]
    collective_check(comm, check)


def test_a_format_is_registered_once_and_has_its_case_key():
    from sphpoisson.case import SCHEMA
    from sphpoisson.schema import KEY_DOCS
    with pytest.raises(ValueError, match="output format 'vtu' is registered twice"):
        writers.register_writer("vtu", None, None, "")
    for name, writer in writers.WRITERS.items():
        assert SCHEMA[f"output.{name}"][0] is writer.default
        assert KEY_DOCS[f"output.{name}"] == writer.doc
