"""The PETSc DMDA that distributes the finite-difference reference's box of cells."""

import numpy as np
from petsc4py import PETSc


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
