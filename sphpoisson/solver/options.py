"""The solver policy of a solve and the PETSc options database it runs with.

The policy is written here and only here: which preconditioner type a solve ends up with
(:func:`effective_pc_type`) and KSP type (:func:`ksp_type`), which matrix type it is built on
(:func:`hypre_matrix_wanted`), whether its preconditioner is built from a filtered copy (:func:`pc_drop`) or from the MCG
companion (:func:`pc_from_companion`), and which BoomerAMG table it gets (:func:`amg_table`,
one of the ``BOOMERAMG_*`` tables).  docs/dev/performance.md says why each choice is made; the
timings that decided them are in this file's commit history.

The precedence of the options is in :mod:`sphpoisson.solver`'s docstring; the case's
``solver.*`` keys are set on the KSP itself (:func:`sphpoisson.solver.ksp._configured_ksp`).
What a case or a table put into the database is taken out again before the next solve of the
same prefix, so that it never leaks into the next solve of a study.
"""

import contextlib

from petsc4py import PETSc

# Every table: a group of options is left out as a whole when any of its options is given.

# SPD solves, SPH and FD alike: one hybrid Gauss-Seidel sweep per smoothing step, the V-cycle kept
# symmetric for CG, and a cheaper coarsening setup (docs/dev/performance.md).
BOOMERAMG_DEFAULTS = (
    {"pc_hypre_boomeramg_relax_type_down": "SOR/Jacobi",
     "pc_hypre_boomeramg_relax_type_up": "backward-SOR/Jacobi",
     "pc_hypre_boomeramg_relax_type_all": None},            # given: the user's choice stands
    {"pc_hypre_boomeramg_no_CF": "1"},
    {"pc_hypre_boomeramg_coarsen_type": "modifiedRuge-Stueben"},
    {"pc_hypre_boomeramg_interp_type": "direct"},
)
# GMRES on the corrected forms and CG on disordered 2D sets: sparse PMIS coarse grids and one
# level of aggressive coarsening for rows of ~21 entries (docs/dev/performance.md).
BOOMERAMG_PMIS_DEFAULTS = (
    BOOMERAMG_DEFAULTS[0],
    BOOMERAMG_DEFAULTS[1],
    {"pc_hypre_boomeramg_coarsen_type": "PMIS"},
    {"pc_hypre_boomeramg_interp_type": "ext+i", "pc_hypre_boomeramg_P_max": "4"},
    {"pc_hypre_boomeramg_agg_nl": "1", "pc_hypre_boomeramg_agg_num_paths": "2"},
)
# CG in 3D (70-odd entries per row): classical coarsening's setup would dominate the solve, so
# HMIS with aggressive coarsening (docs/dev/performance.md).
BOOMERAMG_3D_DEFAULTS = (
    BOOMERAMG_DEFAULTS[0],
    BOOMERAMG_DEFAULTS[1],
    {"pc_hypre_boomeramg_coarsen_type": "HMIS"},
    {"pc_hypre_boomeramg_interp_type": "ext+i", "pc_hypre_boomeramg_P_max": "4"},
    {"pc_hypre_boomeramg_agg_nl": "1", "pc_hypre_boomeramg_agg_num_paths": "2"},
)
# GMRES on the GMLS form (42 entries per row, half the off-diagonal ones positive): the PMIS
# table without aggressive coarsening halves the iterations (docs/dev/performance.md).
BOOMERAMG_GMLS_DEFAULTS = (
    BOOMERAMG_DEFAULTS[0],
    BOOMERAMG_DEFAULTS[1],
    {"pc_hypre_boomeramg_coarsen_type": "PMIS"},
    {"pc_hypre_boomeramg_interp_type": "ext+i", "pc_hypre_boomeramg_P_max": "4"},
)

#: ``solver.pc_drop = "auto"`` where a filtered copy pays: GMRES on the corrected forms and CG in
#: 3D with BoomerAMG; in 2D SPD solves the gain is within the noise (docs/dev/performance.md).
AUTO_PC_DROP = 0.02


def ksp_type(solver_case, symmetric):
    """The KSP type of a solve: ``solver.ksp_type``, where ``"auto"`` is CG for a symmetric
    matrix and GMRES otherwise."""
    given = solver_case.get("ksp_type", "auto")
    return ("cg" if symmetric else "gmres") if given == "auto" else given


def default_amg(symmetric, table=None):
    """The BoomerAMG defaults pushed for a solve: ``table`` (:func:`amg_table`), or where it is
    None :data:`BOOMERAMG_DEFAULTS` for a symmetric matrix and hypre's own otherwise."""
    return (BOOMERAMG_DEFAULTS if symmetric else ()) if table is None else table


def pc_type(solver_case):
    """``solver.pc_type``, where ``"auto"`` not yet resolved by :func:`choose_pc` is BoomerAMG."""
    given = solver_case.get("pc_type", "auto")
    return "hypre" if given == "auto" else given


def effective_pc_type(solver_case, prefix="sph_"):
    """The preconditioner type a solve will use: the command line, then ``[solver.petsc]``,
    then ``solver.pc_type`` (:func:`pc_type`), as :func:`~sphpoisson.solver.ksp.solve` resolves
    it.  Not collective."""
    given = PETSc.Options().getAll()        # not getString: that would mark the option used
    return str(given.get(prefix + "pc_type", solver_case.get("petsc", {}).get("pc_type", pc_type(solver_case))))


#: A row whose diagonal is below this fraction of its off-diagonal magnitude (or not positive)
#: defeats BoomerAMG's smoother.  Measured on 2D sets of the corrected forms (docs/guide/robustness.md,
#: scripts/stability_table.py): GMRES + BoomerAMG converged wherever the worst row kept at least
#: 0.165 and failed (stall or breakdown) on every set whose worst row was below -0.12.
WEAK_DIAGONAL = 0.1
#: The largest system that ``solver.pc_type = "auto"`` solves directly, by dimension.  Measured
#: with MUMPS on 2 ranks of a 2-core VM (FPM, eta = 0.3): 512^2 (262,144 unknowns) factored in
#: 6.7 s at 0.72 GB per rank, 39^3 (59,319) in 27 s at 1.3 GB per rank; 3D fill grows faster.
DIRECT_MAX = {1: 10**6, 2: 400_000, 3: 60_000}


def choose_pc(solver_case, stability, n_global, dim, prefix="sph_"):
    """The solver settings of an SPH solve whose ``solver.pc_type`` is ``"auto"``, chosen from
    its matrix, and why.  Not collective: every rank holds the same reduced ``stability``.

    BoomerAMG where every row keeps a diagonal of at least :data:`WEAK_DIAGONAL` of its
    off-diagonal magnitude (every M-matrix, and the corrected forms on moderate disorder); a
    sparse direct solve (LU, with MUMPS where this PETSc has it: it pivots, PETSc's own LU does
    not) where a row does not and the system has at most :data:`DIRECT_MAX` unknowns; BoomerAMG
    with a 100-vector GMRES restart above that size.

    Parameters
    ----------
    solver_case : dict
        The case's ``solver`` table.
    stability : dict
        The rows' measures (:func:`~sphpoisson.assembly.stability.row_stability`).
    n_global : int
        The unknowns.
    dim : int
        The dimension of the set.

    Returns
    -------
    (dict, str or None)
        The ``solver`` table to solve with (``pc_type`` resolved) and the reason for a choice
        other than BoomerAMG's defaults (None).
    """
    given = PETSc.Options().getAll()
    if solver_case.get("pc_type", "auto") != "auto" or prefix + "pc_type" in given \
            or "pc_type" in solver_case.get("petsc", {}):
        return solver_case, None
    worst = stability["dominance"]["worst"]
    if worst is None or worst >= WEAK_DIAGONAL:
        return {**solver_case, "pc_type": "hypre"}, None
    weak = (f"a row's diagonal is {worst:.2g} of its off-diagonal magnitude (below {WEAK_DIAGONAL:g}; "
            f"{stability['diagonal']['nonpositive']} rows not positive), which BoomerAMG's smoother does not converge on")
    if n_global <= DIRECT_MAX[dim]:
        petsc = dict(solver_case.get("petsc", {}))
        if PETSc.Sys.hasExternalPackage("mumps") and prefix + "pc_factor_mat_solver_type" not in given:
            petsc.setdefault("pc_factor_mat_solver_type", "mumps")
        return ({**solver_case, "pc_type": "lu", "petsc": petsc},
                f"{weak}: a sparse direct solve ({petsc.get('pc_factor_mat_solver_type', 'petsc')} LU)")
    petsc = dict(solver_case.get("petsc", {}))
    if prefix + "ksp_gmres_restart" not in given:
        petsc.setdefault("ksp_gmres_restart", "100")
    return ({**solver_case, "pc_type": "hypre", "petsc": petsc},
            f"{weak}; {n_global} unknowns are more than a direct solve takes in {dim}D ({DIRECT_MAX[dim]}): "
            f"BoomerAMG with GMRES restarted every {petsc.get('ksp_gmres_restart')} iterations")


def hypre_matrix_wanted(comm, solver_case, prefix="sph_"):
    """Whether :func:`~sphpoisson.solver.create_hypre_matrix` should build the matrix of a solve.

    Collective.  True on more than one rank when the solve's preconditioner is hypre
    (:func:`effective_pc_type`) and this PETSc offers ``MatHYPRESetPreallocation``.  On one rank
    PETSc 3.18 gives hypre only row sizes (``HYPRE_IJMatrixSetRowSizes``), so hypre fills an
    auxiliary copy first and streaming would save nothing: the AIJ matrix of
    :func:`~sphpoisson.solver.create_matrix`, which shares our arrays there, is as small.  Every
    rank decides alike (same options, same size).
    """
    from .matrix import _hypre_preallocation
    return (comm.Get_size() > 1 and effective_pc_type(solver_case, prefix) == "hypre"
            and _hypre_preallocation() is not None)


def pc_from_companion(case):
    """Whether the preconditioner is built from the MCG companion (``solver.pc_matrix``)."""
    return case["method"] == "sph" and case["solver"]["pc_matrix"] == "mcg"


def pc_drop(case, form, symmetric, dim):
    """The ``solver.pc_drop`` of an SPH solve.

    The case's number, or for ``"auto"`` the form's own where its spec gives one (``gmls``: 0),
    else :data:`AUTO_PC_DROP` where the preconditioner is BoomerAMG and either the matrix is not
    symmetric and its Laplacian a corrected one, or the matrix is symmetric and the set 3D; 0
    otherwise.  Every rank decides alike.  A symmetric matrix is filtered with a symmetric test
    (see :func:`~sphpoisson.assembly.small_entries.drop_small_entries`), so that CG's
    preconditioner stays symmetric.

    Parameters
    ----------
    case : dict
        The resolved case.
    form : LaplacianSpec
        The spec of ``sph.laplacian`` (:func:`sphpoisson.laplacians.get`): its ``pc_drop`` and
        ``kind``.
    symmetric : bool
        Whether the matrix is symmetric.
    dim : int
        The dimension of the set.
    """
    given = case["solver"]["pc_drop"]
    if given == "auto":
        if effective_pc_type(case["solver"]) != "hypre":
            return 0.0
        if form.pc_drop is not None:
            return form.pc_drop
        corrected = form.kind == "corrected"
        return AUTO_PC_DROP if (corrected and not symmetric) or (symmetric and dim == 3) else 0.0
    return float(given)


def amg_table(case, form, symmetric, dim):
    """The BoomerAMG defaults of an SPH solve (one of the ``BOOMERAMG_*`` tables, or None).

    The form's own table where its spec names one (``gmls``), the PMIS table for the other
    corrected forms and for CG on a 2D disordered set, the 3D table for CG in 3D, the lattice
    table for CG on a 2D lattice (None: the default of a symmetric matrix), hypre's own for the
    other GMRES solves (None).  ``form``: the spec of ``sph.laplacian`` (its ``amg`` and
    ``kind``).
    """
    p = case["particles"]
    disordered = (bool(p["file"]) or p["distribution"] == "chaotic"
                  or (p["distribution"] == "perturbed" and p["eta"] > 0))
    if form.amg is not None:
        return form.amg
    if form.kind == "corrected":
        return BOOMERAMG_PMIS_DEFAULTS
    if symmetric and dim == 3:
        return BOOMERAMG_3D_DEFAULTS
    if symmetric and disordered:
        return BOOMERAMG_PMIS_DEFAULTS
    return None


_OURS = set()      # options database keys set by a case or by our defaults (not the command line)


def _clear_ours(prefix):
    """Take the previous solve's case options and defaults under ``prefix`` out of the database,
    so that they never leak into the next solve of the same process (a study)."""
    opts = PETSc.Options()
    for key in [k for k in _OURS if k.startswith(prefix)]:
        opts.delValue(key)
        _OURS.discard(key)


def _push_defaults(prefix, groups):
    """Put BoomerAMG defaults (a table such as :data:`BOOMERAMG_DEFAULTS`) into the options
    database where nothing else is given: a group of options is left out as a whole when the
    command line or the case gave any of its keys.
    """
    opts = PETSc.Options()
    given = opts.getAll()          # not hasName: that would mark the options used (check_options)
    for group in groups:
        if any(prefix + k in given for k in group):
            continue                 # the user set this group: their choice stands
        for key, value in group.items():
            if value is not None:
                opts[prefix + key] = value
                _OURS.add(prefix + key)


def _push_case_options(prefix, solver_case):
    """Put the case's ``[solver.petsc]`` keys into the options database unless the command line
    gave them."""
    opts = PETSc.Options()
    given = opts.getAll()
    for key, value in solver_case.get("petsc", {}).items():
        if prefix + key not in given:
            opts[prefix + key] = value
            _OURS.add(prefix + key)


def options_used():
    """All options in the PETSc database (recorded in the summary).  Not collective."""
    return {k: str(v) for k, v in PETSc.Options().getAll().items()}


@contextlib.contextmanager
def isolated(prefixes=("sph_", "fd_")):
    """The options database without the entries of ``prefixes`` that sphpoisson did not set, for
    the block (a Python API solve: options a script set for its own PETSc work, or a command
    line's, never reach it); they are put back after.  Not collective."""
    opts = PETSc.Options()
    saved = {k: v for k, v in opts.getAll().items() if k.startswith(tuple(prefixes)) and k not in _OURS}
    for key in saved:
        opts.delValue(key)
    try:
        yield
    finally:
        for key, value in saved.items():
            opts.setValue(key, value)
