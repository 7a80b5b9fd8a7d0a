"""Ownership of output directories: which directory sphpoisson may replace, and one writer at a time.

* **Marker.**  Every directory sphpoisson writes (a run's output, its staging directory, a study
  directory) holds a marker file, :data:`MARKER`, naming what it is (``"run"`` or ``"study"``).
  A run replaces an existing output directory only if it is empty or carries the ``run`` marker;
  a study resumes only in an empty directory or one with the ``study`` marker.  Anything else is
  refused before any work (:func:`check_out_dir`), so a user's data are never moved or deleted.
  Outputs written before the marker existed are refused too: remove them or choose a new
  directory.
* **Paths that are never outputs.**  ``/``, the home directory, the current directory and its
  ancestors (``--out .``, ``--out ..``) are refused whatever they hold.
* **One writer.**  :class:`OutputLock` holds an advisory lock (``fcntl.flock``) on
  ``<parent>/.<name>.lock`` beside the output directory for the whole life of a run or study: the
  output directory itself is renamed when a result is published, the lock file stays.  A second
  writer exits at once with "in use by PID ...".  The lock file is removed when its holder ends
  on any path it survives; one left by a killed process is taken over by the next writer (the
  kernel released its lock).
* **Stale staging.**  Staging (``<name>.partial-<token>``) and replaced (``<name>.old-<token>``)
  directories of a killed writer are removed by the next writer of that output, under the lock
  (:func:`remove_stale`); only those that carry the marker.
"""

import contextlib
import fcntl
import glob
import json
import os
import re
import shutil
import threading

from .errors import CaseError

MARKER = ".sphpoisson-output"
_TOKEN = re.compile(r"\.(partial|old)-[0-9a-f]{12}$")


def write_marker(directory, kind):
    """Mark ``directory`` as written by sphpoisson (``kind``: ``"run"`` or ``"study"``).  Not collective."""
    from .atomic import atomic_write_text
    atomic_write_text(os.path.join(directory, MARKER), json.dumps({"kind": kind}) + "\n")


def marker_kind(directory):
    """The kind in ``directory``'s marker, or None if it has none (or an unreadable one)."""
    try:
        with open(os.path.join(directory, MARKER), encoding="utf-8") as fh:
            return json.load(fh).get("kind")
    except (OSError, ValueError, AttributeError):
        return None


def _protected(real):
    """Why the (real) path ``real`` may never be an output directory, or None."""
    cwd = os.path.realpath(os.getcwd())
    home = os.path.realpath(os.path.expanduser("~"))
    if real == os.path.dirname(real):
        return "is the root directory"
    if real == home:
        return "is the home directory"
    if real == cwd:
        return "is the current directory"
    if cwd.startswith(real.rstrip(os.sep) + os.sep):
        return "contains the current directory"
    return None


def check_out_dir(path, kind="run", key="--out/output.dir"):
    """Refuse (``CaseError``, exit 2) an output directory sphpoisson must not write.  Not collective.

    Parameters
    ----------
    path : str
        The output directory as given.
    kind : {"run", "study"}
        What will be written there; an existing directory must be empty or carry this marker.
    key : str
        The option or case key named in the message.

    Returns
    -------
    str
        The real path (use it from here on: ``..``, trailing separators and symbolic links
        resolved, so that a link to an output directory has its target replaced, not the link).
    """
    if not isinstance(path, str) or not path.strip():
        raise CaseError(f"{key}: empty directory name")
    real = os.path.realpath(path)
    why = _protected(real)
    if why:
        raise CaseError(f"{key}: {path!r} {why}; sphpoisson replaces its output directory as a whole, "
                        "give a directory of its own")
    if os.path.lexists(real) and not os.path.isdir(real):
        raise CaseError(f"{key}: {path!r} exists and is not a directory")
    probe = os.path.dirname(real)
    while not os.path.lexists(probe):
        probe = os.path.dirname(probe)
    if not os.path.isdir(probe) or not os.access(probe, os.W_OK | os.X_OK):
        raise CaseError(f"{key}: cannot create {path!r} ({probe!r} is not a writable directory)")
    if os.path.isdir(real):
        found = marker_kind(real)
        if found is None and any(True for _ in os.scandir(real)):
            raise CaseError(f"{key}: {path!r} is a directory that sphpoisson did not create (it is not empty "
                            f"and has no {MARKER} marker); choose a new or empty directory")
        if found is not None and found != kind:
            raise CaseError(f"{key}: {path!r} holds a {found} output, not a {kind} output; "
                            "choose another directory")
    return real


def remove_stale(directory, name=None):
    """Remove the staging and replaced directories that killed writers left in ``directory``.

    Not collective; call it under the :class:`OutputLock` of the output (no other writer of it
    is alive then).  Only directories named ``<name>.partial-<token>`` or ``<name>.old-<token>``
    (any name if ``name`` is None) that carry the marker are removed.  Returns their paths.
    """
    pattern = os.path.join(glob.escape(directory), (glob.escape(name) if name else "*") + ".*-*")
    removed = []
    for path in glob.glob(pattern):
        if _TOKEN.search(path) and os.path.isdir(path) and not os.path.islink(path) and marker_kind(path):
            shutil.rmtree(path, ignore_errors=True)
            removed.append(path)
    return removed


class OutputLock:
    """An exclusive advisory lock on an output directory, held from :meth:`acquire` to :meth:`release`.

    Not collective: one process (rank 0) holds it.  The lock file is ``<parent>/.<name>.lock``;
    it holds the holder's PID and host, for the message a second writer gets.

    Parameters
    ----------
    final : str
        The output directory, as :func:`check_out_dir` returns it.
    key : str
        The option or case key named in the message.
    """

    def __init__(self, final, key="--out/output.dir"):
        self.final = os.path.abspath(final)
        parent, name = os.path.split(self.final)
        self.path = os.path.join(parent, f".{name}.lock")
        self.key = key
        self._fd = None
        self._guard = threading.Lock()   # release() may also come from the signal watcher thread

    def acquire(self):
        """Take the lock or raise ``CaseError`` naming the holder; then remove stale staging.

        Creates the parent directories of the output.  A lock file removed by its previous holder
        between our ``open`` and ``flock`` is detected (its inode is no longer the path's) and
        opened again.
        """
        os.makedirs(os.path.dirname(self.path), exist_ok=True)
        while True:
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o644)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                holder = os.pread(fd, 200, 0).decode(errors="replace").strip() or "unknown"
                os.close(fd)
                raise CaseError(f"{self.key}: {self.final!r} is in use by PID {holder} "
                                "(another run or study writes there)") from None
            with contextlib.suppress(FileNotFoundError):
                if os.fstat(fd).st_ino == os.stat(self.path).st_ino:
                    break
            os.close(fd)
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()} on {os.uname().nodename}\n".encode(), 0)
        self._fd = fd
        remove_stale(*os.path.split(self.final))
        return self

    def release(self):
        """Remove the lock file and release the lock (idempotent, thread-safe)."""
        with self._guard:
            if self._fd is None:
                return
            with contextlib.suppress(FileNotFoundError):
                os.unlink(self.path)         # still locked: nobody can have taken it meanwhile
            os.close(self._fd)
            self._fd = None

    def __enter__(self):
        return self.acquire()

    def __exit__(self, *exc):
        self.release()
