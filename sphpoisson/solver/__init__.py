"""Every PETSc call of sphpoisson lives in this package: matrices, the KSP solve, the options.

Options precedence (highest first): the command line / ``PETSC_OPTIONS``, then the case's
``[solver.petsc]`` table, then the case's ``solver.*`` keys, then our defaults (CG for symmetric
matrices, GMRES otherwise, hypre BoomerAMG with :data:`BOOMERAMG_DEFAULTS`).  All options use
the prefix ``sph_`` for the SPH solve and ``fd_`` for the finite-difference reference, e.g.
``-sph_ksp_monitor``.

Modules, one concept each:

* :mod:`.matrix`: the matrix and vectors from this rank's CSR rows (AIJ, or streamed into hypre;
  the PETSc-free CSR work is in :mod:`sphpoisson.assembly`);
* :mod:`.options`: the solver policy (KSP, preconditioner, matrix type, BoomerAMG tables, the
  filtered copy) and the options database of a solve;
* :mod:`.ksp`: the configured KSP and :func:`solve`;
* :mod:`.problem`: :class:`LinearProblem`, which owns a system's PETSc objects and destroys them;
* :mod:`.lifetimes`: :class:`Owned`, the PETSc objects of a block destroyed however it ends;
* :mod:`.grid`: the PETSc DMDA of the finite-difference reference's box;
* :mod:`.check`: the validation of the PETSc options before any work;
* :mod:`.library`: versions of PETSc and hypre, what petsc4py does not expose, ``-log_view``.
"""

from .check import check_options
from .grid import BoxGrid
from .ksp import Krylov, reason_name, solve, true_residual_failure
from .library import hypre_version, log_view, petsc_configuration, versions
from .lifetimes import Owned
from .matrix import (column_scales, constant_nullspace, create_hypre_matrix, create_matrix, create_upper_matrix,
                     filtered_from_upper, split_rows, vector)
from .options import (AUTO_PC_DROP, BOOMERAMG_3D_DEFAULTS, BOOMERAMG_DEFAULTS, BOOMERAMG_GMLS_DEFAULTS,
                      BOOMERAMG_PMIS_DEFAULTS, amg_table, choose_pc, effective_pc_type, hypre_matrix_wanted, isolated, ksp_type,
                      options_used, pc_drop, pc_from_companion)
from .problem import LinearProblem
# Internals that the tests of the matrices and of the options database check directly.
from .matrix import _norm_bound  # noqa: F401
from .options import _OURS, _clear_ours, _push_case_options, _push_defaults  # noqa: F401

__all__ = ["AUTO_PC_DROP", "BOOMERAMG_3D_DEFAULTS", "BOOMERAMG_DEFAULTS", "BOOMERAMG_GMLS_DEFAULTS",
           "BOOMERAMG_PMIS_DEFAULTS", "BoxGrid", "Krylov", "LinearProblem", "Owned", "amg_table", "check_options", "choose_pc",
           "column_scales",
           "constant_nullspace", "create_hypre_matrix", "create_matrix", "create_upper_matrix", "effective_pc_type",
           "filtered_from_upper", "hypre_matrix_wanted", "hypre_version", "isolated", "ksp_type", "log_view", "options_used",
           "pc_drop", "pc_from_companion", "petsc_configuration", "reason_name", "solve", "split_rows",
           "true_residual_failure", "vector", "versions"]
