"""Shared fixtures.

Tests marked ``mpi`` run twice in CI: serially (size 1) and under ``mpirun -n 2`` (see
scripts/test).  They must pass at any communicator size and only use collective assertions.
"""

import gc
import os
import sys

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

# The environment before MPI starts in this process: once mpi4py initialises (as a singleton),
# Open MPI adds OMPI_*/PMIX_* variables that make an mpirun started from a test fail.
CLEAN_ENV = dict(os.environ)


def subprocess_env(**extra):
    """Environment for commands (mpirun ...) that tests start."""
    env = dict(CLEAN_ENV)
    env.pop("SPHPOISSON_DEBUG", None)
    env.update(extra)
    return env


def _world():
    from mpi4py import MPI
    return MPI.COMM_WORLD


@pytest.fixture
def comm():
    """The world communicator; PETSc objects are flushed collectively after the test."""
    c = _world()
    yield c
    gc.collect()
    try:
        from petsc4py import PETSc
        PETSc.garbage_cleanup()
    except ImportError:
        pass
    c.Barrier()


@pytest.fixture
def mpi_tmp_path(tmp_path, comm):
    """A temporary directory shared by all ranks (rank 0's ``tmp_path``)."""
    import pathlib
    return pathlib.Path(comm.bcast(str(tmp_path), root=0))


def pytest_configure(config):
    # Only rank 0 reports under mpirun; the others stay quiet but still fail the run on error.
    if os.environ.get("OMPI_COMM_WORLD_RANK", "0") != "0":
        sys.stdout = open(os.devnull, "w")
