"""SIGINT and SIGTERM: end this rank at once, cleanly, whatever the other ranks are doing.

An interrupt must never wait for the other ranks: a rank that is signalled while the others sit
in a collective, or that joins one after the signal (``MPI_Finalize``, ``PETSc`` finalisation),
would wait for ever.  So :func:`install` makes either signal raise :class:`Interrupted` (a
``BaseException``, like ``KeyboardInterrupt``, so that no ``except Exception`` on the way turns
it into an error report, which would be collective); the unwinding removes the staging directory
(:func:`sphpoisson.output.staged_output`) and the command line releases the output lock, prints
one line on rank 0 and leaves with ``os._exit(128 + signal)`` without finalising MPI or PETSc.
The launcher (``mpirun``) then ends the other ranks, which get SIGTERM and do the same.

Signals arrive in Python between bytecodes, so a rank inside a long PETSc or hypre call acts when
the call returns.  A second signal while the first is handled is ignored.
"""

import signal

HANDLED = (signal.SIGINT, signal.SIGTERM)


class Interrupted(BaseException):
    """This process received SIGINT or SIGTERM; ``exit_status`` is ``128 + signum``."""

    def __init__(self, signum):
        super().__init__(signum)
        self.signum = signum
        self.name = signal.Signals(signum).name
        self.exit_status = 128 + signum

    def __str__(self):
        return f"interrupted by {self.name}"


def _raise(signum, frame):
    for s in HANDLED:
        signal.signal(s, signal.SIG_IGN)      # the first signal wins; cleanup is not interrupted
    raise Interrupted(signum)


def install():
    """Make SIGINT and SIGTERM raise :class:`Interrupted` in the main thread.  Not collective."""
    for s in HANDLED:
        signal.signal(s, _raise)
