"""PETSc object lifetimes (sphpoisson/solver/lifetimes.py): what a block makes is destroyed
however the block ends, so a study that goes on after a failed run keeps none of its objects."""

import numpy as np
import pytest
from mpi4py import MPI

import sph_helpers  # noqa: F401  (initialises petsc4py)
from petsc4py import PETSc
from sph_helpers import collective_assert
from sphpoisson import solver
from sphpoisson.solver import ksp as ksp_module


class _Failure(Exception):
    pass


def test_owned_objects_are_destroyed_on_an_error_and_a_released_one_is_kept():
    with pytest.raises(_Failure):
        with solver.Owned() as own:
            v = own(PETSc.Vec().createSeq(4, comm=PETSc.COMM_SELF))
            kept = own.release(own(PETSc.Vec().createSeq(2, comm=PETSc.COMM_SELF)))
            assert own(None) is None
            raise _Failure
    assert v.handle == 0 and kept.handle != 0
    kept.destroy()


@pytest.mark.mpi
def test_a_solve_that_fails_after_its_setup_destroys_its_ksp_vectors_and_matrices(comm, monkeypatch):
    """The KSP, the solution and residual vectors and the hypre copy of the matrix of a solve
    that raises after its setup are destroyed, and so are the system's own matrix and vectors
    when the :class:`~sphpoisson.solver.LinearProblem` is used as a context manager."""
    made = []

    class Recording(solver.Owned):
        def __call__(self, obj):
            made.append(obj)
            return super().__call__(obj)

    def fail(rtol):
        raise _Failure

    monkeypatch.setattr(ksp_module, "Owned", Recording)
    monkeypatch.setattr(ksp_module.console, "ksp_monitor", fail)      # called after the setup
    n_local = 5
    n = comm.allreduce(n_local)
    row0 = comm.exscan(n_local) or 0
    indptr = np.arange(n_local + 1, dtype=np.int64)
    indices = np.arange(row0, row0 + n_local, dtype=np.int32)
    A = solver.create_matrix(comm, n_local, n, indptr, indices, np.full(n_local, 2.0))
    b = solver.vector(comm, np.ones(n_local), n)
    with pytest.raises(_Failure):
        with solver.LinearProblem(comm, A, b, symmetric=True) as problem:
            problem.solve({"pc_type": "hypre", "rtol": 1e-8}, prefix="lifetimes_")
    ok = len(made) >= 2 and all(obj.handle == 0 for obj in made) and A.handle == 0 and b.handle == 0
    collective_assert(comm, comm.allreduce(ok, op=MPI.LAND),
                      f"objects left alive: {[type(o).__name__ for o in made if o.handle]}")
