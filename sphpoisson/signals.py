"""SIGINT and SIGTERM: end the whole job within seconds, cleanly, whatever the ranks are doing.

An interrupt must never wait for the other ranks: a rank that stops while the others sit in a
collective, or that joins one on its way out (``MPI_Finalize``, PETSc's finalisation), waits for
ever.  And a rank inside a long PETSc or hypre call cannot run Python code until the call
returns, which it does only if every rank keeps taking part.  So:

* :func:`install` blocks both signals in every thread and takes them in a watcher thread
  (``sigwaitinfo``), which learns who sent them.
* Rank 0 acts on a signal: it runs the registered cleanups (:func:`on_interrupt`: the staging
  directory, the output lock), prints one line and leaves with ``os._exit(128 + signal)``,
  finalising neither MPI nor PETSc.  The launcher (``mpirun``) then ends the other ranks.
* Another rank that is signalled directly (``kill -INT <pid>``) passes the signal on to rank 0
  (when rank 0 runs on the same host) and keeps computing, so that rank 0 gets out of any
  collective it is in and ends the job as above; if rank 0 has not done so within
  :data:`GRACE` seconds, or runs on another host, the rank ends itself the same way.  A signal
  that comes before the ranks know each other's process ids (:func:`set_peers`) is passed on
  as soon as they do.
* A signal from the launcher (``mpirun`` forwards SIGINT/SIGTERM as SIGTERM to every rank, and
  sends SIGTERM when another rank has exited) is acted on by rank 0 alone; the others wait to be
  ended, so that the job prints one message.
* Publication of an output directory (:func:`critical`) and the cleanups exclude each other:
  either the new result is published in full or nothing is.

Where rank 0 is inside a PETSc call that outlasts the launcher's SIGTERM-to-SIGKILL delay (about
a second for Open MPI) when ``mpirun`` itself is signalled, it is killed before its cleanups run:
the next writer of the output removes what was left (:func:`sphpoisson.outdir.remove_stale`).
"""

import contextlib
import os
import signal
import sys
import threading
import time

HANDLED = (signal.SIGINT, signal.SIGTERM)
#: Seconds a rank waits after its line, for the launcher to forward it, before it ends.
LINE_DRAIN = 0.2
GRACE = 8.0            # seconds a rank waits for rank 0 to end the job after passing a signal on

_cleanups = []
_critical = threading.RLock()
_peers = {}            # pid -> rank of the ranks on this host; set by set_peers
_rank0_pid = [None]
_received = []         # the signals this process got
_pending = []          # a signal a rank other than 0 got before set_peers, to pass on to rank 0
_peers_known = threading.Lock()     # set_peers against the watcher thread


_RANK_VARIABLES = ("OMPI_COMM_WORLD_RANK", "PMI_RANK", "PMIX_RANK", "MV2_COMM_WORLD_RANK")   # launchers' own


def launcher_rank():
    """This process's rank as the MPI launcher tells it, before MPI is initialised."""
    for var in _RANK_VARIABLES:
        if os.environ.get(var, "").isdigit():
            return int(os.environ[var])
    return 0


def _launched():
    """Whether an MPI launcher started this process (its rank variables are set)."""
    return any(os.environ.get(var, "").isdigit() for var in _RANK_VARIABLES)


def install():
    """Take SIGINT and SIGTERM in a watcher thread for the rest of the process.  Not collective.

    Call it before MPI starts threads of its own, so that they block the signals too.  Child
    processes would inherit the blocked signals; sphpoisson starts none.
    """
    if any(t.name == "sphpoisson-signals" for t in threading.enumerate()):
        return
    signal.pthread_sigmask(signal.SIG_BLOCK, HANDLED)
    threading.Thread(target=_watch, name="sphpoisson-signals", daemon=True).start()


def set_peers(comm):
    """Learn the process ids of the ranks on this host (rank 0's above all).  Collective.

    A signal this rank got before (not rank 0) is passed on to rank 0 now."""
    import socket
    here = socket.gethostname()
    everyone = comm.allgather((here, os.getpid()))
    with _peers_known:
        _rank0_pid[0] = everyone[0][1] if everyone[0][0] == here else None
        _peers.clear()
        _peers.update({pid: r for r, (host, pid) in enumerate(everyone) if host == here})
        if _pending and launcher_rank() != 0:
            _pass_on(_pending[0])


def _pass_on(signum):
    """Send ``signum`` on to rank 0 if it runs on this host; whether it was sent."""
    if _rank0_pid[0] is None or _rank0_pid[0] == os.getpid():
        return False
    try:
        os.kill(_rank0_pid[0], signum)
    except OSError:
        return False
    return True


@contextlib.contextmanager
def on_interrupt(cleanup):
    """Run ``cleanup()`` if this process is ended by a signal inside the ``with`` body."""
    _cleanups.append(cleanup)
    try:
        yield
    finally:
        _cleanups.remove(cleanup)


@contextlib.contextmanager
def critical():
    """A section that an interrupt does not cut: the process ends before or after it."""
    with _critical:
        yield


def _watch():
    while True:
        info = signal.sigwaitinfo(set(HANDLED))
        _on_signal(info.si_signo, info.si_pid)


def received():
    """The first signal this process got (the job is ending), or None."""
    return _received[0] if _received else None


def leave_quietly():
    """End a rank whose job a signal is ending, without a word, if that is so.  Not collective.

    For the error paths of the command line: once the job is being ended, another rank's exit
    makes MPI calls fail here, and that failure is not news.
    """
    if _received:
        os._exit(128 + _received[0])


def _on_signal(signum, sender):
    _received.append(signum)
    rank = launcher_rank()
    if rank != 0:
        if sender == os.getppid():
            return                 # the launcher is ending the job: rank 0 got the signal too
        with _peers_known:
            if not _peers:
                # Before the ranks know each other: set_peers passes the signal on to rank 0
                # as soon as it can (ending here would make two lines: this rank's, then rank
                # 0's when the launcher ends it).
                _pending.append(signum)
                threading.Timer(GRACE, _terminate, (signum, f"sent to rank {rank}")).start()
                return
        if _pass_on(signum):
            threading.Timer(GRACE, _terminate, (signum, f"sent to rank {rank}")).start()
            return
    if sender == os.getppid() and (_peers or _launched()):
        where = "sent by the launcher"
    else:
        where = f"sent to rank {_peers.get(sender, rank) if sender != os.getpid() else rank}"
    _terminate(signum, where)


def _terminate(signum, where):
    # The line goes first: a launcher that is itself ending may stop forwarding output soon.
    name = signal.Signals(signum).name
    print(f"sphpoisson: interrupted by {name} ({where}); nothing more is written", file=sys.stderr, flush=True)
    if _launched():
        # Open MPI's launcher reads a rank's stderr on its own time and tears the job down as
        # soon as a rank exits: a line written just before os._exit was lost once under load.
        time.sleep(LINE_DRAIN)
    with _critical:                # a publication under way finishes first
        for cleanup in reversed(_cleanups):
            try:
                cleanup()
            except Exception:      # noqa: BLE001 - the others still run; the process ends anyway
                pass
        with contextlib.suppress(Exception):
            sys.stdout.flush()
        os._exit(128 + signum)

