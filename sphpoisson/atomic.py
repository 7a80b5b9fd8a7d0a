"""Atomic file writes: a temp file beside the target, fsynced, renamed over it.

A reader never sees a truncated file.  Every file sphpoisson writes goes through these
(:mod:`sphpoisson.output` re-exports them); :mod:`sphpoisson.outdir` writes its marker with them.
"""

import contextlib
import json
import math
import os
import tempfile
from pathlib import Path

import numpy as np


def atomic_write(path, write):
    """Run ``write(tmp)`` on a temp file beside ``path``, fsync it and rename it over ``path``.

    Not collective.  ``write`` must write the file named ``tmp`` (its name ends in ``.tmp``: pass
    the format explicitly); on any exception the temp file is removed and ``path`` is unchanged.
    """
    path = Path(path)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    os.close(fd)
    try:
        write(tmp)
        fd = os.open(tmp, os.O_RDONLY)
        try:
            os.fsync(fd)  # the data must be on disk before the rename makes it visible
        finally:
            os.close(fd)
        os.chmod(tmp, 0o644)  # mkstemp creates 0600; outputs are meant to be shared
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


def atomic_write_text(path, text):
    """Write ``text`` (UTF-8) to ``path`` atomically: temp file, fsync, ``os.replace``.

    Not collective.
    """
    atomic_write(path, lambda tmp: Path(tmp).write_text(text, encoding="utf-8"))


def _json_default(obj):
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, os.PathLike):
        return os.fspath(obj)
    raise TypeError(f"{type(obj).__name__} is not JSON serialisable")


def _finite_or_null(obj):
    """``obj`` with every NaN and infinity (float or numpy) replaced by None, containers copied.

    ``json.dumps`` writes non-finite floats as the bare words ``NaN`` and ``Infinity``, which
    are not JSON: strict readers (``jq``, JavaScript, ``json.loads`` with ``parse_constant``)
    refuse the whole file.
    """
    if isinstance(obj, dict):
        return {k: _finite_or_null(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_finite_or_null(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _finite_or_null(obj.tolist())
    if isinstance(obj, (float, np.floating)):
        return float(obj) if math.isfinite(obj) else None
    return obj


def atomic_write_json(path, obj):
    """Write ``obj`` as indented JSON to ``path`` atomically; numpy scalars and arrays are allowed.

    Not collective.  Non-finite floats (a NaN residual, an infinite error) are written as
    ``null``, so that the file is strict JSON.  ``obj`` is serialised before any file is
    touched, so a ``TypeError`` leaves an existing ``path`` unchanged.
    """
    text = json.dumps(_finite_or_null(obj), indent=2, default=_json_default, allow_nan=False)
    atomic_write_text(path, text + "\n")
