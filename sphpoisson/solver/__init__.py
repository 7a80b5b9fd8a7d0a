"""Every PETSc call of sphpoisson lives in this package: matrices, the KSP solve, the options.

Options precedence (highest first): the command line / ``PETSC_OPTIONS``, then the case's
``[solver.petsc]`` table, then the case's ``solver.*`` keys, then our defaults (CG for symmetric
matrices, GMRES otherwise, hypre BoomerAMG with :data:`BOOMERAMG_DEFAULTS`).  All options use
the prefix ``sph_`` for the SPH solve and ``fd_`` for the finite-difference reference, e.g.
``-sph_ksp_monitor``.

Modules, one concept each:

* :mod:`.matrix`: the matrix and vectors from this rank's CSR rows (AIJ, or streamed into hypre);
* :mod:`.options`: the BoomerAMG default tables and the options database of a solve;
* :mod:`.ksp`: the configured KSP and :func:`solve`;
* :mod:`.problem`: :class:`LinearProblem`, which owns a system's PETSc objects and destroys them;
* :mod:`.grid`: the PETSc DMDA of the finite-difference reference's box;
* :mod:`.check`: the validation of the PETSc options before any work;
* :mod:`.library`: versions of PETSc and hypre, what petsc4py does not expose, ``-log_view``.
"""

from .check import check_options
from .grid import BoxGrid
from .ksp import reason_name, solve, true_residual_failure
from .library import hypre_version, log_view, petsc_configuration, versions
from .matrix import (column_scales, constant_nullspace, create_hypre_matrix, create_matrix, create_upper_matrix,
                     drop_small_entries, effective_pc_type, filtered_from_upper, hypre_matrix_wanted, row_diagonal,
                     split_rows, upper_triangle, vector)
from .options import (BOOMERAMG_3D_DEFAULTS, BOOMERAMG_DEFAULTS, BOOMERAMG_GMLS_DEFAULTS, BOOMERAMG_PMIS_DEFAULTS,
                      options_used)
from .problem import LinearProblem
# Internals that the tests of the matrices and of the options database check directly.
from .matrix import _norm_bound, _rows_sorted  # noqa: F401
from .options import _OURS, _clear_ours, _push_case_options, _push_defaults  # noqa: F401

__all__ = ["BOOMERAMG_3D_DEFAULTS", "BOOMERAMG_DEFAULTS", "BOOMERAMG_GMLS_DEFAULTS", "BOOMERAMG_PMIS_DEFAULTS", "BoxGrid", "LinearProblem",
           "check_options", "column_scales", "constant_nullspace", "create_hypre_matrix", "create_matrix",
           "create_upper_matrix", "drop_small_entries", "effective_pc_type", "filtered_from_upper",
           "hypre_matrix_wanted",
           "hypre_version", "log_view", "options_used", "petsc_configuration", "reason_name", "row_diagonal",
           "solve", "split_rows", "true_residual_failure", "upper_triangle", "vector", "versions"]
