"""One run end to end: the task's stages, the summary (timings, memory, versions), the output.

:func:`run_case` picks the task (the SPH solve, the operators task, the finite-difference
reference), adds what every summary carries, and writes the output directory: it appears
complete or not at all.
"""

import os
import platform
import resource
import sys
import time

import numpy as np
from mpi4py import MPI

from .. import __version__, solver
from ..timing import StageTimer
from .operators_task import evaluate_operators
from .results import error_keys, particle_arrays
from .solve import solve_sph

SPH_STAGES = ("particles", "partition", "halo", "boundary", "neighbours", "assembly", "ksp_setup", "ksp_solve", "errors",
              "consistency", "output")
OPERATOR_STAGES = ("particles", "partition", "halo", "boundary", "operators", "errors", "consistency", "output")
FD_STAGES = ("grid", "assembly", "ksp_setup", "ksp_solve", "errors", "output")


def solve_fd_case(comm, case, timer):
    """The finite-difference reference solve of the same size.  Collective."""
    from ..fd import solve_fd
    r = solve_fd(comm, case, timer)
    n = len(r["u"])
    fields = {"points": r["points"],
              "arrays": {"u": r["u"], "u_exact": r["u_exact"], "error": r["u"] - r["u_exact"],
                         **particle_arrays(comm, np.zeros(n, dtype=np.int32), r["global_id"], r["volume"])}}
    from .trust import fd_warnings
    out = {"n_particles": r["n_unknowns"], "nnz": r["nnz"], "ksp": r["ksp"], "error": error_keys(r["errors"])}
    out["warnings"] = fd_warnings(case, out)
    return fields, out


def peak_memory(comm, n_unknowns):
    """Peak resident memory per rank and in all (ru_maxrss).  Collective."""
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
    per_rank = comm.allgather(int(rss))
    return {"peak_rss_bytes_per_rank": per_rank, "peak_rss_bytes_total": sum(per_rank),
            "bytes_per_unknown": sum(per_rank) / max(n_unknowns, 1)}


def versions():
    """The versions of sphpoisson, Python, the numerical libraries, MPI, PETSc and hypre.  Not
    collective."""
    import scipy
    v = {"sphpoisson": __version__, "python": platform.python_version(), "numpy": np.__version__,
         "scipy": scipy.__version__, "mpi4py": __import__("mpi4py").__version__,
         "mpi": MPI.Get_library_version().splitlines()[0].strip()}
    v.update(solver.versions())
    return v


def _header(comm, case):
    """The line a run starts with: what is solved, how, on how many ranks."""
    n = case["particles"]["n"]
    what = f"{case['domain']['dim']}D {case['domain']['shape']}, lattice {' x '.join(map(str, n))}"
    if case["particles"]["file"]:
        sph = case["sph"]
        what = f"{case['domain']['dim']}D particles of {case['particles']['file']}"
        how = (f"{sph['kernel']} " + (f"h {sph['h']:g}" if sph["h"] else f"h/dx {sph['h_over_dx']:g}")
               + f", {sph['laplacian']}, given boundary particles")
    elif case["method"] == "fd":
        how = "finite differences"
    else:
        sph, p = case["sph"], case["particles"]
        how = (f"{p['distribution']}{' eta ' + format(p['eta'], 'g') if p['distribution'] == 'perturbed' else ''}, "
               f"{sph['kernel']} h/dx {sph['h_over_dx']:g}, {sph['laplacian']}, {case['boundary']['method']} boundary")
    return f"sphpoisson {__version__} {case['task']} '{case['name']}' on {comm.Get_size()} rank(s): {what}; {how}"


def _finish_summary(comm, case, summary, timer, stages, t_start, argv, files, output_dir):
    """Add the timings (worst over ranks), memory, versions and the case to ``summary``.  Collective."""
    from .. import resources
    local = np.array([timer.seconds.get(k, 0.0) for k in stages])
    worst = np.empty_like(local)
    comm.Allreduce(local, worst, op=MPI.MAX)
    timings = dict(zip(stages, worst.tolist()))
    timings["total"] = comm.allreduce(time.perf_counter() - t_start, op=MPI.MAX)
    memory = peak_memory(comm, summary["n_particles"])
    if not case["particles"]["file"]:        # the estimate counts a lattice; a scene's size is its file's
        memory["estimate_bytes"] = resources.estimate_bytes(case, comm.Get_size())
    summary.update({
        "timings": timings, "memory": memory, "versions": versions(), "petsc_options": solver.options_used(),
        "command": argv if argv is not None else sys.argv,
        "host": platform.node(), "files": files, "log": "run.log" if files else None,
        "output_dir": output_dir, "case": case,
    })


def run(comm, case, out_dir=None, argv=None, t_start=None, progress=None):
    """Run one case end to end and write its output directory; return the summary.

    Collective.  The output directory is staged and appears complete or not at all.  A solver
    that did not converge still gets its summary and fields written; the caller maps
    ``summary["ksp"]["converged"] == False`` to exit status 3.  ``progress``
    (:class:`~sphpoisson.console.Progress`) shows the stages as they run; without it they are
    only kept for the run's log, ``run.log``: those lines, the summary lines and, when the PETSc
    option ``-log_view`` is given, PETSc's performance report.
    """
    return run_case(comm, case, out_dir, argv, t_start, progress)[0]


def run_case(comm, case, out_dir=None, argv=None, t_start=None, progress=None, write=True, scene_rows=None):
    """:func:`run`, returning ``(summary, fields)``: the owned particles' points and arrays.

    Collective.  ``write=False`` writes no file (the summary's ``files`` is empty and its
    ``output_dir`` None); ``scene_rows`` are a scene's arrays given by the Python API
    (:mod:`sphpoisson.api`) instead of ``particles.file``.
    """
    from ..console import Progress
    progress = Progress(comm, show=False) if progress is None else progress
    with progress:
        return _run(comm, case, out_dir, argv, t_start, progress, write, scene_rows)


def _run(comm, case, out_dir, argv, t_start, progress, write=True, scene_rows=None):
    timer = StageTimer()
    t_start = time.perf_counter() if t_start is None else t_start
    final_dir = out_dir or case["output"]["dir"]
    progress.line(_header(comm, case))
    if case["method"] == "fd":
        fields, result = solve_fd_case(comm, case, timer)
        stages = FD_STAGES
    elif case["task"] == "operators":
        fields, result = evaluate_operators(comm, case, timer)
        stages = OPERATOR_STAGES
    else:
        fields, result = solve_sph(comm, case, timer, scene_rows=scene_rows)
        stages = SPH_STAGES
    summary = {"name": case["name"], "method": case["method"], "task": case["task"],
               "ranks": comm.Get_size(), **result}
    if not write:
        _finish_summary(comm, case, summary, timer, stages, t_start, argv, [], None)
        return summary, fields
    write_output(comm, case, final_dir, summary, fields, timer, stages, t_start, argv, progress)
    return summary, fields


def write_output(comm, case, final_dir, summary, fields, timer, stages, t_start, argv, progress):
    """Write a run's output directory (the field files, ``run.log``, ``summary.json``), staged:
    it appears complete or not at all; ``summary`` gets its timings, files and the rest
    (:func:`_finish_summary`).  Collective."""
    from .. import output, writers
    from ..console import divergence_lines, format_summary, warning_lines
    with output.staged_output(comm, final_dir) as stage_dir:
        files = []
        t_out = time.perf_counter()
        progress.stage_started("output")
        for writer in writers.enabled(case):
            files += writer.write(comm, stage_dir, final_dir, case, fields["points"], fields["arrays"])
        # "output" in the summary: the field files (the summary itself is written after).
        timer.seconds["output"] = time.perf_counter() - t_out
        progress.stage_done("output", timer.seconds["output"])
        _finish_summary(comm, case, summary, timer, stages, t_start, argv, files + ["run.log", "summary.json"],
                        os.path.abspath(final_dir))
        log_view = solver.log_view(comm, stage_dir)
        if comm.Get_rank() == 0:
            # The lines the console ends with, in its order: the summary, warnings, the error.
            log = progress.lines + format_summary(summary) + warning_lines(summary) + divergence_lines(summary)
            if log_view:
                log += ["", "PETSc -log_view:", log_view.rstrip("\n")]
            output.atomic_write_text(os.path.join(str(stage_dir), "run.log"), "\n".join(log) + "\n")
            output.atomic_write_json(os.path.join(str(stage_dir), "summary.json"), summary)
