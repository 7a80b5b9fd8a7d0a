"""The PETSc DMDA that distributes the finite-difference reference's box of cells."""

import numpy as np
from petsc4py import PETSc


def _process_grid_exists(size, n):
    """Whether ``size`` ranks factor into a process grid of at most ``n[a]`` ranks on axis ``a``
    (the DMDA aborts the job otherwise)."""
    if len(n) == 1:
        return size <= n[0]
    return any(size % p == 0 and _process_grid_exists(size // p, n[1:]) for p in range(1, min(size, n[0]) + 1))


class BoxGrid:
    """A box of ``n`` cells per axis distributed by a PETSc DMDA (PETSc picks the process grid).

    Collective to create and to :meth:`destroy`.  ``ranges`` are this rank's owned cells per
    axis, ``(start, stop)`` pairs; the rank's block of PETSc's global numbering holds them in
    local lexicographic order (x fastest).

    Parameters
    ----------
    comm : mpi4py communicator
    n : sequence of int
        Cells per axis (1 to 3 axes).
    """

    def __init__(self, comm, n):
        if not _process_grid_exists(comm.Get_size(), n):
            from ..errors import CaseError
            raise CaseError(f"particles.n: {list(n)} cells cannot be split over {comm.Get_size()} ranks (the "
                            f"finite-difference grid needs at least one cell per rank on every axis of a "
                            f"process grid): use more cells or fewer ranks")
        self._da = PETSc.DMDA().create(dim=len(n), sizes=tuple(n), dof=1, stencil_width=1,
                                       stencil_type=PETSc.DMDA.StencilType.STAR,
                                       comm=comm)
        self.ranges = self._da.getRanges()
        self._ao = None

    def to_petsc(self, natural):
        """PETSc's global numbers of cells given by natural number (lexicographic, x fastest).

        Collective on the first call, which builds the application ordering.  Returns an array
        of PETSc's integer type.
        """
        if self._ao is None:
            self._ao = self._da.getAO()
        return self._ao.app2petsc(np.asarray(natural).astype(PETSc.IntType))

    def destroy(self):
        """Destroy the DMDA (and with it its ordering).  Collective."""
        self._da.destroy()
        self._ao = None
