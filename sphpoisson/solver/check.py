"""Validation of the PETSc options before any work: a 1x1 probe solve configured like the real one."""

import contextlib
import os
import sys

from petsc4py import PETSc

from .ksp import _configured_ksp
from .library import _libpetsc
from .options import _clear_ours


def _used(lib, name):
    """PETSc's own record (``PetscOptionsUsed``) of whether option ``name`` was ever read."""
    import ctypes
    flag = ctypes.c_int(0)
    if lib.PetscOptionsUsed(None, name.encode(), ctypes.byref(flag)) != 0:
        return True                     # cannot tell: never refuse on a failed query
    return bool(flag.value)


@contextlib.contextmanager
def _quiet():
    """Send what PETSc prints (monitors, viewers of the probe solve) to /dev/null."""
    import ctypes
    libc = ctypes.CDLL(None)
    sys.stdout.flush()
    sys.stderr.flush()
    saved = [os.dup(1), os.dup(2)]
    null = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(null, 1)
        os.dup2(null, 2)
        yield
    finally:
        libc.fflush(None)
        os.dup2(saved[0], 1)
        os.dup2(saved[1], 2)
        for fd in saved + [null]:
            os.close(fd)


def _probe(solver_case, symmetric, prefix, names=()):
    """Configure, set up and run a 1x1 solve with the options of a real one.

    Returns the options among ``names`` (database keys) that PETSc read; raises ``PETSc.Error``
    if it rejects one.  The case's options leave the database afterwards.
    """
    lib = _libpetsc()
    A = PETSc.Mat().createAIJ((1, 1), nnz=1, comm=PETSc.COMM_SELF)
    A.setValue(0, 0, 1.0)
    A.assemble()
    b = A.createVecLeft()
    b.set(1.0)
    x = b.duplicate()
    ksp = None
    try:
        ksp = _configured_ksp(PETSc.COMM_SELF, A, solver_case, symmetric, prefix)
        ksp.setUp()
        ksp.solve(b, x)
        return {n for n in names if lib is None or _used(lib, n)}
    finally:
        for obj in (ksp, x, b, A):
            if obj is not None:
                obj.destroy()
        _clear_ours(prefix)


def _petsc_message(exc):
    """The last line of a PETSc error: what is wrong (the others are the call stack)."""
    lines = [ln.split("] ", 1)[-1].strip() for ln in str(exc).splitlines() if ln.strip()]
    return lines[-1] if lines else str(exc)


def check_options(case, command_line=()):
    """Refuse (``CaseError``, exit 2) PETSc options that the case's solve would reject or never read.

    Not collective: every rank probes alone (``PETSC_COMM_SELF``) and finds the same.  The probe
    is a 1x1 solve configured exactly like the real one (:func:`_configured_ksp`), with CG and
    with GMRES when ``solver.ksp_type = "auto"`` (the matrix decides later), its output sent to
    /dev/null.  A rejected value is traced to its ``[solver.petsc]`` key by adding the keys one
    at a time.  An option of the solve's prefix (``sph_``, ``fd_``) in the case, or among
    ``command_line`` (the options given on the command line or in ``PETSC_OPTIONS``, written
    ``-name``), that no probe read is unknown: PETSc's own record of used options
    (``PetscOptionsUsed``) decides.  Options of other prefixes and global ones (``-log_view``)
    are left to PETSc.
    """
    from ..errors import CaseError
    if case["task"] != "solve":
        return
    prefix = "fd_" if case["method"] == "fd" else "sph_"
    solver_case = case["solver"]
    table = solver_case.get("petsc", {})
    command_line = [k[1:] for k in command_line if k.startswith("-" + prefix)]
    names = set(command_line) | {prefix + k for k in table}
    variants = (True, False) if solver_case.get("ksp_type", "auto") == "auto" else (True,)
    used, failure = set(), None
    with _quiet():
        for symmetric in variants:
            try:
                used |= _probe(solver_case, symmetric, prefix, names)
                continue
            except PETSc.Error as exc:
                failure = ("-" + " -".join(command_line) if command_line else "solver", exc)
            for k in range(len(table) + 1):
                keys = list(table)[:k]
                try:
                    _probe({**solver_case, "petsc": {kk: table[kk] for kk in keys}}, symmetric, prefix)
                except PETSc.Error as exc:
                    failure = (f"solver.petsc.{keys[-1]}" if keys else failure[0], exc)
                    break
            break
    if failure:
        raise CaseError(f"{failure[0]}: PETSc rejects the options: {_petsc_message(failure[1])}")
    for key in table:
        if prefix + key not in used:
            raise CaseError(f"solver.petsc.{key}: unknown PETSc option (the solver never reads -{prefix}{key})")
    for key in command_line:
        if key not in used:
            raise CaseError(f"-{key}: unknown PETSc option (the solver never reads it)")
