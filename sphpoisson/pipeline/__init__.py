"""The run pipeline: case -> particles -> partition -> halo -> rows -> PETSc solve -> errors -> output.

``run(comm, case)`` drives one case (``method = "sph"`` or the finite-difference reference
``method = "fd"``) and returns the summary dict; :mod:`sphpoisson.cli` turns errors into exit
statuses.  Every stage is timed; the summary reports, per stage, the maximum over ranks.

Modules, one stage each:

* :mod:`.particles`: the particle set (:func:`build_particles`);
* :mod:`.discretise`: the problem's data and the rows (:func:`discretise_sph`,
  :class:`Discretisation`), and ``sphpoisson check``'s data checks (:func:`check_data`);
* :mod:`.solve`: the SPH solve (:func:`solve_sph`), with :mod:`.singular` for pure Neumann and
  periodic systems;
* :mod:`.operators_task`: the operators task (:func:`evaluate_operators`);
* :mod:`.diagnose`: the consistency diagnostics of a particle set;
* :mod:`.results`: the output arrays and summary figures the tasks share;
* :mod:`.driver`: one run end to end (:func:`run`, :func:`run_case`), the summary, the output.
"""

from .diagnose import consistency_diagnostics
from .discretise import Discretisation, Problem, check_data, compile_problem, discretise_sph
from .driver import FD_STAGES, OPERATOR_STAGES, SPH_STAGES, peak_memory, run, run_case, solve_fd_case, versions
from .operators_task import evaluate_operators
from .particles import build_particles, smoothing_length
from .solve import FALLBACK_WARN, solve_sph, sph_warnings

__all__ = ["Discretisation", "FALLBACK_WARN", "FD_STAGES", "OPERATOR_STAGES", "Problem", "SPH_STAGES",
           "build_particles", "check_data", "compile_problem", "consistency_diagnostics", "discretise_sph",
           "evaluate_operators", "peak_memory", "run", "run_case", "smoothing_length", "solve_fd_case", "solve_sph",
           "sph_warnings", "versions"]
