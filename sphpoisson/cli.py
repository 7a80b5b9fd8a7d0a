"""Command line: ``sphpoisson run | check | info | study | render | compare``.

``mpirun -n N sphpoisson run CASE.toml [--out DIR] [--set KEY=VALUE ...] [PETSc options]``
``mpirun -n N sphpoisson study STUDY.toml [--out DIR]`` (a sweep: :mod:`sphpoisson.studies.study`)
``sphpoisson render OUTDIR [--field error] [--png PATH]`` (a PNG of a field: :mod:`sphpoisson.render`)
``sphpoisson compare RUN_A RUN_B [...] [--field u] [--vtu PATH]`` (runs side by side: :mod:`sphpoisson.compare`)

PETSc options (single dash, e.g. ``-sph_ksp_monitor``, ``-log_view``, ``-sph_pc_type gamg``) are
split off before argparse sees the line: a single-dash token starts a PETSc option and the next
token is its value unless it starts with ``-`` or ends in ``.toml``.  Unknown ``--`` options are
our own misspelt options and are an error (exit 2).  The SPH solve uses the options prefix
``sph_``, the finite-difference reference ``fd_``.

Exit statuses: 0 success, 2 bad case/arguments, 3 solver did not converge, 1 anything else;
130 and 143 after SIGINT and SIGTERM (:mod:`sphpoisson.signals`).
Errors that every rank sees (validation, divergence) end every rank with the same message
printed once by rank 0; an unexpected error on one rank prints its message and aborts the MPI
job, so no rank is left waiting in a collective.
"""

import argparse
import contextlib
import os
import sys
import time

from . import signals
from .errors import CaseError, SolverDiverged, SphPoissonError, agree, agreed
from .outdir import OutputLock, check_out_dir

OUR_OPTIONS = {"--out", "--set", "--help", "-h", "--quiet", "--field", "--png", "--version", "--progress",
               "--no-progress", "--vtu"}


def split_petsc_args(argv):
    """Split ``argv`` into (our arguments, PETSc options)."""
    ours, petsc = [], []
    k = 0
    while k < len(argv):
        tok = argv[k]
        if tok.startswith("-") and not tok.startswith("--") and tok not in OUR_OPTIONS and len(tok) > 1:
            petsc.append(tok)
            nxt = argv[k + 1] if k + 1 < len(argv) else None
            if nxt is not None and not nxt.startswith("-") and not nxt.endswith(".toml"):
                petsc.append(nxt)
                k += 1
        else:
            ours.append(tok)
        k += 1
    return ours, petsc


class _Parser(argparse.ArgumentParser):
    def error(self, message):
        raise CaseError(message)


class _Version(argparse.Action):
    """``--version``: print the version (launcher rank 0 only) and exit 0."""

    def __init__(self, option_strings, dest, **kwargs):
        super().__init__(option_strings, dest, nargs=0, default=argparse.SUPPRESS, **kwargs)

    def __call__(self, parser, namespace, values, option_string=None):
        from . import __version__
        if signals.launcher_rank() == 0:
            print(f"sphpoisson {__version__}", flush=True)
        parser.exit(0)


def build_parser():
    p = _Parser(prog="sphpoisson", allow_abbrev=False,
                description="MPI-parallel SPH Poisson solver (PETSc + hypre).")
    p.add_argument("--version", action=_Version, help="print the version and exit")
    sub = p.add_subparsers(dest="command", required=True, parser_class=_Parser)
    for name, text in (("run", "solve a case and write its output directory"),
                       ("check", "validate a case file and print the resolved case")):
        s = sub.add_parser(name, help=text, allow_abbrev=False)
        s.add_argument("case", help="case file (TOML)")
        s.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                       help="override a case key with a TOML value, e.g. --set particles.n=[128,128]")
        if name == "run":
            s.add_argument("--out", metavar="DIR", help="output directory (default: output.dir)")
            s.add_argument("--quiet", action="store_true", help="print nothing on success")
            s.add_argument("--progress", action=argparse.BooleanOptionalAction, default=None,
                           help="show each stage, the fraction done and the time left on stderr "
                                "(default: on when the console is a terminal)")
    sub.add_parser("info", help="versions, PETSc configuration, kernels and operators")
    s = sub.add_parser("study", help="run a sweep of a base case (resumable); write the table, report and plots",
                       allow_abbrev=False)
    s.add_argument("study", help="study file (TOML)")
    s.add_argument("--out", metavar="DIR", help="study directory (default: output.dir of the study)")
    s = sub.add_parser("render", help="a PNG of a field of a run's solution.pvtu (off screen, VTK)", allow_abbrev=False)
    s.add_argument("run_dir", metavar="OUTDIR", help="a run's output directory (holding solution.pvtu)")
    s.add_argument("--field", help="point array to colour by (default: error, or u for a run without problem.exact)")
    s.add_argument("--png", metavar="PATH", help="image to write, or a directory for <field>.png (default: OUTDIR/<field>.png)")
    s = sub.add_parser("compare", help="runs side by side: case differences, errors, iterations, times, "
                       "memory, ratios to the first; --field: the difference of two solutions", allow_abbrev=False)
    s.add_argument("runs", nargs="+", metavar="RUN", help="run output directories (holding summary.json)")
    s.add_argument("--field", help="point array to difference between two runs on the same particles (e.g. u)")
    s.add_argument("--vtu", metavar="PATH", help="VTU file of the difference (default: <field>_difference.vtu)")
    return p


def _launcher_size():
    for var in ("OMPI_COMM_WORLD_SIZE", "PMI_SIZE", "MV2_COMM_WORLD_SIZE"):
        if os.environ.get(var, "").isdigit():
            return int(os.environ[var])
    return 1


def _settle(comm, seconds=10.0):
    """Let rank 0's message out before any rank exits with an error status.

    mpirun kills the whole job as soon as one rank exits non-zero, so a rank that is faster than
    rank 0 could otherwise cut its message off (an error found before MPI starts is found by
    every rank at once).  A non-blocking barrier with a deadline: it never hangs, even if some
    rank took another path.
    """
    if comm is None:
        if _launcher_size() <= 1:
            return
        from mpi4py import MPI
        comm = MPI.COMM_WORLD
    if comm.Get_size() <= 1:
        return
    req = comm.Ibarrier()
    deadline = time.perf_counter() + seconds
    while not req.Test() and time.perf_counter() < deadline:
        time.sleep(0.005)


def _say(comm, *lines, stream=None):
    rank = comm.Get_rank() if comm is not None else signals.launcher_rank()
    if rank == 0:
        print(*lines, sep="\n", file=stream or sys.stdout, flush=True)


def _info():
    from . import boundary, kernels, laplacians, operators
    from . import solver
    from .pipeline import versions
    lines = ["sphpoisson " + " ".join(f"{k}={v}" for k, v in versions().items())]
    lines.append(solver.petsc_configuration())
    lines.append("kernels (name, support radius, dimensions: description; \"Known defects\" says what is wrong with a kernel as published):")
    for n in kernels.names():
        spec = kernels.REGISTRY[n]
        lines.append(f"  {n:15s} {spec.support:g}h  {sorted(spec.sigma)}: {spec.doc}")
    lines.append("operators (task = \"operators\", operators.apply):")
    lines.extend(f"  {n:28s} -> {op.exact}: {op.doc}" for n, op in operators.REGISTRY.items())
    lines.append("laplacians: " + "; ".join(f"{n}: {laplacians.get(n).doc}" for n in laplacians.names()))
    lines.append("boundary methods: " + "; ".join(f"{n}: {boundary.get(n).doc}" for n in boundary.names()))
    lines.append("methods: sph (default), fd (finite-difference reference on a PETSc DMDA)")
    del solver
    return lines


def _study(comm, args, argv):
    """``sphpoisson study``: validate on every rank (one message on failure), then sweep."""
    from .studies.study import Study, run_study
    with agreed(comm, catch=CaseError):
        study = Study(args.study, out_dir=args.out)
        study.out_dir = check_out_dir(study.out_dir, "study", "--out" if args.out else "output.dir")
    with _locked(comm, study.out_dir, "--out" if args.out else "output.dir"):
        run_study(comm, study, say=lambda line: _say(comm, line), argv=["sphpoisson"] + argv)
    return 0


@contextlib.contextmanager
def _locked(comm, final, key):
    """Hold the output lock of ``final`` on rank 0 for the ``with`` body.  Collective on entry.

    A directory in use exits 2 on every rank.  The lock is released on every exit path this
    process survives, an interrupt included (see :func:`main`).
    """
    lock, err = None, None
    if comm.Get_rank() == 0:
        try:
            lock = OutputLock(final, key).acquire()
        except CaseError as exc:
            err = exc
        except OSError as exc:
            err = CaseError(f"{key}: cannot lock {final!r}: {exc.strerror}")
    agree(comm, err)
    try:
        with signals.on_interrupt(lock.release if lock is not None else lambda: None):
            yield
    finally:
        if lock is not None:
            lock.release()


def _on_rank_0(comm, work):
    """Run ``work()`` (a serial command returning the lines to print) on rank 0; an error there
    is reported once by every rank.  Collective."""
    lines = []
    with agreed(comm, catch=CaseError):
        if comm.Get_rank() == 0:
            lines = work()
    _say(comm, *lines)
    return 0


def _render(args):
    from .render import command_lines
    return command_lines(args.run_dir, field=args.field, png=args.png)


def _compare(args):
    from .compare import compare
    return compare(args.runs, field=args.field, vtu=args.vtu)


def _no_huge_page_advice():
    """Stop numpy from asking the kernel for transparent huge pages (``madvise``).

    With Debian's default ``defrag = madvise`` a fault in such an array may wait for the kernel
    to compact memory into a 2 MB page, which made whole runs slower and their timings erratic
    (docs/dev/performance.md).  Private numpy API: skipped where absent.
    """
    try:
        import numpy as np
        np.core.multiarray._set_madvise_hugepage(False)
    except (AttributeError, ImportError):
        pass


def main(argv=None):
    """Entry point; returns the exit status (also used by ``python -m sphpoisson``).

    SIGINT and SIGTERM end the job from a watcher thread (:mod:`sphpoisson.signals`): the
    staging directory and the output lock go, one line is printed and the process leaves with
    status 128 + signal, without finalising MPI or PETSc, which would wait for ranks that never
    come.
    """
    signals.install()
    return _main(argv, time.perf_counter())


def _main(argv, t_start):
    """The commands, once the signals are taken care of; returns the exit status."""
    _no_huge_page_advice()
    argv = list(sys.argv[1:] if argv is None else argv)
    ours, petsc_args = split_petsc_args(argv)
    comm = None
    try:
        try:
            args = build_parser().parse_args(ours)
        except SystemExit as exc:        # --help
            return int(exc.code or 0)
        bad = [t for t in ours if t.startswith("--") and t.split("=")[0] not in OUR_OPTIONS]
        if bad:
            raise CaseError(f"unknown option {bad[0]}")
        if getattr(args, "out", None) is not None and not args.out.strip():
            raise CaseError("--out: empty directory name")
        import petsc4py
        petsc4py.init([sys.argv[0]] + petsc_args)
        from mpi4py import MPI
        comm = MPI.COMM_WORLD
        signals.set_peers(comm)
        if args.command == "info":
            _say(comm, *_info())
            return 0
        if args.command == "study":
            return _study(comm, args, argv)
        if args.command in ("render", "compare"):
            return _on_rank_0(comm, lambda: (_render if args.command == "render" else _compare)(args))
        from .case import load_case
        from .resources import check_memory, host_memory
        from .solver import check_options
        key = "--out" if getattr(args, "out", None) else "output.dir"
        memory = host_memory(comm)
        with agreed(comm, catch=CaseError):
            # Everything that needs no particles, for `check` and `run` alike.
            case = load_case(args.case, args.set)
            final = check_out_dir(getattr(args, "out", None) or case["output"]["dir"], "run", key)
            check_options(case, petsc_args + os.environ.get("PETSC_OPTIONS", "").split())
            check_memory(case, memory, comm.Get_size())
        if args.command == "check":
            import json
            from .pipeline import check_data
            check_data(comm, case)
            _say(comm, json.dumps(case, indent=2))
            return 0
        from .console import Progress, console_is_terminal, divergence, format_summary, warning_lines
        from .pipeline import run
        terminal = console_is_terminal()
        show = not args.quiet and (terminal if args.progress is None else args.progress)
        with _locked(comm, final, key):
            # The live line (fraction done, time left) wherever a person watches, through mpirun
            # too, where rank 0's own stderr is a pipe.
            summary = run(comm, case, out_dir=final, argv=["sphpoisson"] + argv, t_start=t_start,
                          progress=Progress(comm, show=show, live=show and terminal, t0=t_start))
        if not args.quiet:
            _say(comm, *format_summary(summary))
        if summary.get("warnings"):
            _say(comm, *warning_lines(summary), stream=sys.stderr)
        if divergence(summary) is not None:
            raise SolverDiverged(divergence(summary))
        return 0
    except SphPoissonError as exc:
        signals.leave_quietly()
        _say(comm, f"sphpoisson: error: {exc}", stream=sys.stderr)
        _settle(comm)
        return exc.exit_status
    except Exception as exc:  # noqa: BLE001 - last resort: one message, then end every rank
        signals.leave_quietly()
        rank = comm.Get_rank() if comm is not None else 0
        if rank and _staging_removed(exc):
            # Rank 0 was interrupted and removed the staging directory this rank still wrote
            # into: its one line is the job's; wait for mpirun to end this rank with it.
            time.sleep(STAGING_GONE_WAIT)
            os._exit(1)
        if os.environ.get("SPHPOISSON_DEBUG"):
            import traceback
            traceback.print_exc()
        print(f"sphpoisson: internal error on rank {rank}: {type(exc).__name__}: {exc}",
              file=sys.stderr, flush=True)
        if comm is not None and comm.Get_size() > 1:
            comm.Abort(1)
        return 1


#: Seconds a rank whose output vanished under it waits for the job to end (mpirun ends the other
#: ranks once rank 0 exits).
STAGING_GONE_WAIT = 10.0


def _staging_removed(exc):
    """Whether ``exc`` is a file error inside an output's staging directory
    (``<name>.partial-<token>``, :mod:`sphpoisson.outdir`) that no longer exists."""
    name = getattr(exc, "filename", None)
    if not isinstance(exc, OSError) or not isinstance(name, str) or ".partial-" not in name:
        return False
    parts = name.split(os.sep)
    staging = next(i for i, p in enumerate(parts) if ".partial-" in p)
    return not os.path.isdir(os.sep.join(parts[:staging + 1]) or os.sep)


def entry():
    """Console-script entry point."""
    sys.exit(main())
