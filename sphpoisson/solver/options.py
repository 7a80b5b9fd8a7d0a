"""The PETSc options database of a solve: our BoomerAMG default tables and the case's options.

The precedence of the options is in :mod:`sphpoisson.solver`'s docstring; the case's
``solver.*`` keys are set on the KSP itself (:func:`sphpoisson.solver.ksp._configured_ksp`).
What a case or a table put into the database is taken out again before the next solve of the
same prefix, so that it never leaks into the next solve of a study.
"""

from petsc4py import PETSc


# BoomerAMG settings that differ from hypre's defaults, for every symmetric positive definite
# solve, SPH and FD alike (each group is left out as a whole when any of its options is given).
# Measured on the benchmark
# (1024^2, 2 ranks; KSP setup + solve: SPH 1.82 s -> 0.96 s, FD 0.89 s -> 0.73 s, same CG
# iteration counts give or take one) and checked on perturbed/chaotic sets, MEA, h/dx = 2, 3D and
# the GMRES forms:
#  * forward hybrid Gauss-Seidel down and backward up, without C/F ordering: one sweep per
#    smoothing step instead of symmetric-SOR's two, and the V-cycle stays symmetric (CG);
#  * modified Ruge-Stueben coarsening with direct interpolation: a cheaper setup.
BOOMERAMG_DEFAULTS = (
    {"pc_hypre_boomeramg_relax_type_down": "SOR/Jacobi",
     "pc_hypre_boomeramg_relax_type_up": "backward-SOR/Jacobi",
     "pc_hypre_boomeramg_relax_type_all": None},            # given: the user's choice stands
    {"pc_hypre_boomeramg_no_CF": "1"},
    {"pc_hypre_boomeramg_coarsen_type": "modifiedRuge-Stueben"},
    {"pc_hypre_boomeramg_interp_type": "direct"},
)
# For the GMRES solves of the corrected Laplacians (``fatehi_manzari`` and the others; the other
# matrices that are not SPD keep hypre's defaults: the indefinite second-derivative form, for
# one, stops converging in 10,000 iterations with these).  Measured with `scripts/bench`
# (Fatehi-Manzari, eta = 0.4999, 1024^2, 2 ranks; KSP setup + solve, GMRES iterations):
# hypre's defaults 4.84 s (11), HMIS + ext+i (P_max 4) + the hybrid Gauss-Seidel above 2.30 s
# (9), plus one level of aggressive coarsening 1.91 s (16), PMIS with two paths 1.81 s (15):
#  * PMIS coarsening with extended+i interpolation truncated to 4 entries per row: sparse
#    coarse grids for a matrix with ~21 entries per row;
#  * aggressive coarsening on the finest level (two paths): a much cheaper setup, a few more
#    iterations.
# The same table serves the CG solves of disordered particle sets (perturbed with eta > 0,
# chaotic), where it beats the lattice table (MCG, KSP setup + solve, 2 ranks): eta = 0.4999
# 1024^2 2.51 s -> 1.62 s, eta = 0.3215 512^2 0.59 -> 0.47 s, chaotic h = 2 dx 512^2 1.14 ->
# 0.94 s; on the lattice it loses (0.96 s -> 1.45 s), so the lattice keeps BOOMERAMG_DEFAULTS.
# The smoother stays the symmetric forward/backward pair, so the V-cycle suits CG.
# Rechecked on today's Fatehi-Manzari matrix (1024^2, eta = 0.4999, 2 ranks, one quiet sitting;
# KSP setup + solve): this table 0.74 + 2.53 s (21 iterations); without aggressive coarsening
# 1.56 + 1.77 s (12), the same total, and likewise for MCG's CG; HMIS, strong threshold 0.3-0.5,
# truncation 0.3, forward-only or l1 smoothers, V(0,1) cycles and AIR restriction all cost
# more; P_max 3, 6 or 8 took 36-44 iterations.
BOOMERAMG_PMIS_DEFAULTS = (
    BOOMERAMG_DEFAULTS[0],
    BOOMERAMG_DEFAULTS[1],
    {"pc_hypre_boomeramg_coarsen_type": "PMIS"},
    {"pc_hypre_boomeramg_interp_type": "ext+i", "pc_hypre_boomeramg_P_max": "4"},
    {"pc_hypre_boomeramg_agg_nl": "1", "pc_hypre_boomeramg_agg_num_paths": "2"},
)
# For the CG solves of 3D SPH sets (70-odd neighbours per row at h = 1.3 dx): classical coarsening
# of such rows is slow and its coarse grids dense (operator complexity 1.55 at 48^3 with
# BOOMERAMG_DEFAULTS), so the setup dominated the solve (100^3, 2 ranks: setup 7.5 s, solve 3.0 s).
# Measured at 80^3 on 2 ranks, three rounds interleaved (KSP setup + solve, best; CG iterations):
# BOOMERAMG_DEFAULTS 6.75 s (5), the PMIS table 5.92 s (17), HMIS + ext+i (P_max 4) + one level of
# aggressive coarsening 4.63 s (14); then with two paths 3.80 s (12) against 4.63 s in the same
# rounds, a strong threshold of 0.5 5.2 s (12), P_max 3 4.9 s (15).  Operator complexity 1.02.
#  * HMIS coarsening (PMIS seeded by a first independent set: fewer iterations than PMIS here);
#  * extended+i interpolation truncated to 4 entries per row;
#  * aggressive coarsening on the finest level, two paths.
BOOMERAMG_3D_DEFAULTS = (
    BOOMERAMG_DEFAULTS[0],
    BOOMERAMG_DEFAULTS[1],
    {"pc_hypre_boomeramg_coarsen_type": "HMIS"},
    {"pc_hypre_boomeramg_interp_type": "ext+i", "pc_hypre_boomeramg_P_max": "4"},
    {"pc_hypre_boomeramg_agg_nl": "1", "pc_hypre_boomeramg_agg_num_paths": "2"},
)
# For the GMRES solves of the GMLS Laplacian (42 entries per row in 2D at order 4, about half
# of the off-diagonal ones positive): the PMIS table without aggressive coarsening and without
# a filtered copy (solver.pc_drop 0).  Measured at 256^2, 2 ranks, rtol 1e-12 (KSP setup +
# solve, GMRES iterations; eta = 0.3 / 0.4999): the PMIS table with the 0.02 drop 0.23 s (35) /
# 0.32 s (40), this table 0.29 s (16) / 0.35 s (21), hypre's defaults 0.76 s (16) / 0.79 s (21).
# Half the iterations for the same time; the iteration count is what grows with the set.
BOOMERAMG_GMLS_DEFAULTS = (
    BOOMERAMG_DEFAULTS[0],
    BOOMERAMG_DEFAULTS[1],
    {"pc_hypre_boomeramg_coarsen_type": "PMIS"},
    {"pc_hypre_boomeramg_interp_type": "ext+i", "pc_hypre_boomeramg_P_max": "4"},
)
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
