"""Small helpers shared by the tests that drive the pipeline in-process."""

import petsc4py

petsc4py.init([])

from sphpoisson.case import load_case  # noqa: E402
from sphpoisson.pipeline import discretise_sph, solve_sph  # noqa: E402
from sphpoisson.timing import StageTimer  # noqa: E402

import contextlib  # noqa: E402
import os  # noqa: E402

DEFAULT_CASE = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))),
                            "cases", "poisson2d.toml")


def case_with(*overrides):
    """The default case with ``KEY=VALUE`` overrides."""
    return load_case(DEFAULT_CASE, list(overrides))


def solve(comm, *overrides):
    """Solve the default case with overrides on ``comm``; return (fields, summary part)."""
    return solve_sph(comm, case_with(*overrides), StageTimer())


def discretise(comm, *overrides):
    return discretise_sph(comm, case_with(*overrides), StageTimer())


def gather_by_id(comm, ids, values):
    """On rank 0: values ordered by id (all ranks' entries); None elsewhere.  Collective."""
    import numpy as np
    parts = comm.gather((np.asarray(ids), np.asarray(values)), root=0)
    if comm.Get_rank() != 0:
        return None
    ids = np.concatenate([p[0] for p in parts])
    vals = np.concatenate([p[1] for p in parts])
    order = np.argsort(ids)
    return ids[order], vals[order]


def collective_assert(comm, ok, message=""):
    """Assert on every rank that ``ok`` (evaluated on rank 0) holds.  Collective."""
    ok = comm.bcast(bool(ok) if comm.Get_rank() == 0 else None, root=0)
    assert ok, message


def collective_check(comm, check, *args):
    """Run ``check(*args)``, a function that asserts on what rank 0 holds (files it reads, data
    gathered there), on rank 0; fail on every rank with its traceback if it fails.  Collective.

    An ``assert`` on rank 0 alone would leave the other ranks waiting at their next collective.
    """
    import traceback
    failure = None
    if comm.Get_rank() == 0:
        try:
            check(*args)
        except Exception:          # an AssertionError, or an error reading what is checked
            failure = traceback.format_exc()
    failure = comm.bcast(failure, root=0)
    assert failure is None, f"on rank 0:\n{failure}"


def same_solution_on_any_ranks(comm, *overrides):
    """Solve on ``comm`` and on one rank; assert on every rank that they agree to 1e-8 by id.

    Collective.  Returns the summary of the ``comm`` solve.
    """
    import numpy as np
    from mpi4py import MPI
    fields, summary = solve(comm, *overrides, "solver.rtol=1e-12")
    world = gather_by_id(comm, fields["arrays"]["global_id"], fields["arrays"]["u"])
    ok = True
    if comm.Get_rank() == 0:
        f1, _ = solve(MPI.COMM_SELF, *overrides, "solver.rtol=1e-12")
        serial = gather_by_id(MPI.COMM_SELF, f1["arrays"]["global_id"], f1["arrays"]["u"])
        ok = np.array_equal(world[0], serial[0]) and \
            np.max(np.abs(world[1] - serial[1])) <= 1e-8 * np.max(np.abs(serial[1]))
    collective_assert(comm, ok, f"solution on {comm.Get_size()} ranks differs from 1 rank")
    return summary


def operator_errors(*overrides, case="operators_quadratic.toml"):
    """``summary["operators"]`` of a shipped operators case with overrides, on one rank."""
    from mpi4py import MPI
    from sphpoisson.pipeline import evaluate_operators
    c = load_case(os.path.join(os.path.dirname(DEFAULT_CASE), case), list(overrides))
    return evaluate_operators(MPI.COMM_SELF, c, StageTimer())[1]["operators"]


def paraview_batch(env):
    """``(command, environment, None)`` that runs a ParaView Python script off screen, or
    ``(None, None, why not)``.

    Debian's ParaView renders through X only (it aborts with "bad X server connection" without
    a display), so without ``DISPLAY`` its ``pvbatch`` runs under ``xvfb-run -a``.  ``pvbatch``
    initialises MPI: the environment is ``env`` without the variables of an enclosing MPI job,
    which would make it try to join the test's.
    """
    import shutil
    pvbatch = shutil.which("pvbatch")
    if pvbatch is None:
        return None, None, "ParaView not installed (no pvbatch)"
    env = {k: v for k, v in env.items()
           if not k.startswith(("OMPI_", "PMIX_", "PRTE_", "ORTE_")) or k.startswith("OMPI_ALLOW_RUN_AS_ROOT")}
    if os.environ.get("DISPLAY"):
        return [pvbatch], env, None
    xvfb = shutil.which("xvfb-run")
    if xvfb is None:
        return None, None, "no DISPLAY and no xvfb-run (Debian package xvfb) to give ParaView an X server"
    return [xvfb, "-a", pvbatch], env, None


def cli_in_process(args, cwd, env=None):
    """``(exit status, stdout, stderr)`` of ``sphpoisson *args`` run in this process, in ``cwd``
    with ``env`` added to the environment.  Not collective: on this process's communicator
    alone; not thread-safe (the working directory, the environment and file descriptors 1 and 2
    are the process's).

    ``cli._main`` is what the ``sphpoisson`` command runs once it has taken the process's signals;
    what it writes is captured at file descriptors 1 and 2, Python's and the C libraries' alike.
    A PETSc option on the command line enters PETSc's options database when PETSc starts, once a
    process, so such a command cannot run here (``ValueError``): start it with mpirun.
    """
    import gc
    import sys
    import time
    import traceback
    from petsc4py import PETSc
    from sphpoisson import cli
    if cli.split_petsc_args(args)[1]:
        raise ValueError(f"PETSc options on the command line need a process of their own: {args}")
    args = [os.fsdecode(a) for a in args]           # bytes as the interpreter decodes sys.argv
    env = dict(env or {})
    saved_env = {k: os.environ.get(k) for k in [*env, "SPHPOISSON_DEBUG"]}
    os.environ.pop("SPHPOISSON_DEBUG", None)
    os.environ.update(env)
    saved_cwd = os.getcwd()
    os.chdir(cwd)
    try:
        with _output() as output:
            try:
                status = cli._main(args, time.perf_counter())
            except SystemExit as exc:
                status = 0 if exc.code is None else exc.code if isinstance(exc.code, int) else 1
            except Exception:           # as the interpreter would end: a traceback and exit 1
                traceback.print_exc(file=sys.stderr)
                status = 1
    finally:
        os.chdir(saved_cwd)
        for k, v in saved_env.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
        gc.collect()
        PETSc.garbage_cleanup()
    return status, output["stdout"], output["stderr"]


@contextlib.contextmanager
def _output():
    """What this process writes to stdout and stderr in the block, by Python and by the C
    libraries alike, in the order written (file descriptors 1 and 2 point to files meanwhile):
    ``{"stdout": ..., "stderr": ...}`` once the block ends."""
    import ctypes
    import sys
    import tempfile
    got = {}
    sys.stdout.flush()
    sys.stderr.flush()
    files = [tempfile.TemporaryFile(), tempfile.TemporaryFile()]
    saved_fds = [os.dup(1), os.dup(2)]
    saved_streams = sys.stdout, sys.stderr
    # the encodings and error handlers of a process's own streams
    streams = [open(1, "w", encoding="utf-8", closefd=False, buffering=1),
               open(2, "w", encoding="utf-8", errors="backslashreplace", closefd=False, buffering=1)]
    os.dup2(files[0].fileno(), 1)
    os.dup2(files[1].fileno(), 2)
    sys.stdout, sys.stderr = streams
    try:
        yield got
    finally:
        sys.stdout, sys.stderr = saved_streams
        for stream in streams:
            stream.close()
        ctypes.CDLL(None).fflush(None)
        for fd, saved in zip((1, 2), saved_fds):
            os.dup2(saved, fd)
            os.close(saved)
        for name, f in zip(("stdout", "stderr"), files):
            f.seek(0)
            got[name] = f.read().decode(errors="replace")
            f.close()
