"""Exceptions that map onto the exit statuses of the command line (docs/guide/robustness.md).

``CaseError``       -> exit 2: bad case file, bad ``--set`` value or bad argument.
``SolverDiverged``  -> exit 3: KSP did not converge (the summary is still written).
Anything else       -> exit 1.

An error seen by some ranks is raised on every rank by :func:`agree` / :func:`agreed`, the one
place the ranks agree on an error.
"""

import contextlib


class SphPoissonError(Exception):
    """Base class of the errors the command line reports without a traceback."""

    exit_status = 1


class CaseError(SphPoissonError):
    """A case file, override or argument is invalid; the message names the key and the problem."""

    exit_status = 2


class SolverDiverged(SphPoissonError):
    """The Krylov solver stopped with a negative converged reason."""

    exit_status = 3


def failures(comm, error):
    """``[(rank, type name, message)]`` of the ranks whose ``error`` is not None.  Collective.

    Every rank gets the same list, lowest rank first; an empty list where no rank failed.
    """
    mine = None if error is None else (type(error).__name__, str(error))
    return [(r, *m) for r, m in enumerate(comm.allgather(mine)) if m is not None]


def agree(comm, error, what=None, cls=CaseError):
    """Raise one error on every rank if any rank passes a non-None ``error``.  Collective.

    Parameters
    ----------
    comm : mpi4py communicator
    error : BaseException or None
        This rank's error, None where it succeeded.
    what : str, optional
        Without it the message is the lowest failed rank's own (a message that names a key reads
        the same on any rank count); with it, ``"<what> failed on rank r: Type: message; ..."``
        lists every rank that failed.
    cls : type
        The exception raised (``CaseError`` by default: exit status 2).
    """
    failed = failures(comm, error)
    if not failed:
        return
    if what is None:
        raise cls(failed[0][2]) from error
    raise cls(f"{what} failed on " + "; ".join(f"rank {r}: {t}: {m}" for r, t, m in failed)) from error


def tally(comm, count, example):
    """``(total, first)``: ``count`` summed over the ranks and the ``example`` of the lowest rank
    whose count is not 0 (None where every count is 0).  Collective.

    For the messages "<what> at <total> particle(s), e.g. <first>", whichever ranks hold them.
    """
    counts = comm.allgather((int(count), example if count else None))
    total = sum(c for c, _ in counts)
    return total, next((e for c, e in counts if c), None)


@contextlib.contextmanager
def agreed(comm, catch=(ValueError, CaseError), what=None, cls=CaseError):
    """``with agreed(comm):`` -- an exception of type ``catch`` in the body, on any rank, is
    raised as one error on every rank (:func:`agree`).  Collective on leaving the body.

    Every rank must reach the end of the body or raise ``catch`` in it; any other exception
    leaves this rank alone (the command line ends the job on it).
    """
    error = None
    try:
        yield
    except catch as exc:
        error = exc
    agree(comm, error, what, cls)


def guarded(comm, fn):
    """Run ``fn()``; a ValueError or CaseError on any rank becomes one CaseError on every rank.

    Collective.  The message is that of the lowest rank that failed; ``fn``'s result is returned
    where no rank failed.
    """
    with agreed(comm):
        return fn()
