"""Exceptions that map onto the exit statuses of the command line (docs/guide/robustness.md).

``CaseError``       -> exit 2: bad case file, bad ``--set`` value or bad argument.
``SolverDiverged``  -> exit 3: KSP did not converge (the summary is still written).
Anything else       -> exit 1.
"""


class SphPoissonError(Exception):
    """Base class of the errors the command line reports without a traceback."""

    exit_status = 1


class CaseError(SphPoissonError):
    """A case file, override or argument is invalid; the message names the key and the problem."""

    exit_status = 2


class SolverDiverged(SphPoissonError):
    """The Krylov solver stopped with a negative converged reason."""

    exit_status = 3


def guarded(comm, fn):
    """Run ``fn()``; a ValueError or CaseError on any rank becomes one CaseError on every rank.

    Collective.  The message is that of the lowest rank that failed; ``fn``'s result is returned
    where no rank failed.
    """
    err, out = None, None
    try:
        out = fn()
    except (ValueError, CaseError) as exc:
        err = str(exc)
    errors = [e for e in comm.allgather(err) if e]
    if errors:
        raise CaseError(errors[0])
    return out
