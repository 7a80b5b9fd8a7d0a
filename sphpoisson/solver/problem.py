"""A linear system's PETSc objects, owned together and destroyed in one place."""

from .ksp import solve


class LinearProblem:
    """The matrix, right-hand side, null space and preconditioner matrix of one solve.

    Collective: every method is called on every rank of ``comm`` at the same point.  The KSP and
    the solution vector live inside :meth:`solve` and are destroyed before it returns, with
    petsc4py's deferred destruction collected (so the AMG hierarchy never outlives the solve);
    :meth:`destroy` frees the rest.  Used as a context manager (``with LinearProblem(...) as
    problem:``) it is destroyed when the block ends, by an error too.

    Parameters
    ----------
    comm : mpi4py communicator
    A : PETSc.Mat
        The operator (AIJ, or MATHYPRE from :func:`~sphpoisson.solver.create_hypre_matrix`).
    b : PETSc.Vec
        The right-hand side, in ``A``'s row layout.
    symmetric : bool
        CG and the symmetric BoomerAMG defaults where the case leaves the choice to us.
    nullspace : PETSc.NullSpace, optional
        The null space of a singular ``A`` (the right-hand side is projected on the range).
    preconditioner : PETSc.Mat, optional
        The matrix the preconditioner is built from in place of ``A``; :meth:`solve` hands it to
        the KSP, which consumes it.
    """

    def __init__(self, comm, A, b, symmetric, nullspace=None, preconditioner=None):
        self.comm = comm
        self.A = A
        self.b = b
        self.symmetric = bool(symmetric)
        self.nullspace = nullspace
        self.preconditioner = preconditioner

    def solve(self, solver_case, prefix, amg_defaults=None):
        """Solve ``A x = b``; return ``(x_local, info)`` as :func:`sphpoisson.solver.solve` does.

        Collective.  ``solver_case`` is the case's ``[solver]`` table, ``prefix`` the options
        prefix (``sph_``, ``fd_``), ``amg_defaults`` a BoomerAMG table of
        :mod:`sphpoisson.solver.options` (None: the default for the matrix).  With hypre, ``A`` is
        converted to MATHYPRE and the AIJ copy destroyed during the solve (one copy of the matrix
        at the memory peak).
        """
        preconditioner, self.preconditioner = self.preconditioner, None      # the solve consumes it
        return solve(self.comm, self.A, self.b, solver_case, symmetric=self.symmetric, prefix=prefix,
                     nullspace=self.nullspace, amg_defaults=amg_defaults, preconditioner=preconditioner)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.destroy()
        return False

    def destroy(self):
        """Destroy the matrix, the right-hand side, the null space and an unused preconditioner
        matrix.  Collective.  Destroying what a solve already destroyed is a no-op."""
        for name in ("A", "b", "nullspace", "preconditioner"):
            obj = getattr(self, name)
            if obj is not None:
                obj.destroy()
                setattr(self, name, None)
