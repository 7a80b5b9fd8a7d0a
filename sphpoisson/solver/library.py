"""The PETSc and hypre libraries this process loaded: versions, configuration, ``-log_view``,
and what petsc4py does not expose (through ctypes)."""

import os

from petsc4py import PETSc

from .lifetimes import Owned


def hypre_version():
    """The version of the hypre library PETSc loaded ("2.26.0"), or None if it cannot be told.

    Not collective.  hypre's own ``HYPRE_VersionNumber`` (hypre >= 2.20), asked through ctypes
    of the library this process mapped (petsc4py does not expose it).
    """
    import ctypes
    try:
        with open("/proc/self/maps") as f:
            path = next((line.split()[-1] for line in f if "libHYPRE" in line), None)
        if path is None:
            return None
        lib = ctypes.CDLL(path)
        parts = [ctypes.c_int() for _ in range(3)]
        if lib.HYPRE_VersionNumber(*(ctypes.byref(p) for p in parts), None) != 0:
            return None
        return ".".join(str(p.value) for p in parts)
    except (OSError, AttributeError):
        return None


def versions():
    """PETSc/petsc4py/hypre version strings.  Not collective."""
    import petsc4py
    return {"petsc": ".".join(map(str, PETSc.Sys.getVersion())), "petsc4py": petsc4py.__version__,
            "hypre": hypre_version()}


def petsc_configuration():
    """One line on this PETSc: scalar and integer types, external packages, COO assembly.  Not
    collective."""
    has = getattr(PETSc.Sys, "hasExternalPackage", None)
    pkgs = [p for p in ("hypre", "mumps", "superlu_dist", "ptscotch") if has and has(p)]
    return (f"PETSc: scalar {PETSc.ScalarType.__name__}, PetscInt {PETSc.IntType.__name__}, "
            f"external packages: {', '.join(pkgs) or 'unknown'}, "
            f"COO assembly: {'yes' if hasattr(PETSc.Mat, 'setPreallocationCOO') else 'no (CSR path)'}")


def log_view(comm, directory):
    """PETSc's ``-log_view`` report of the run so far, as text on rank 0 (None elsewhere), when
    the user asked for it.  Collective.

    The report is written through a scratch file ``.log_view.txt`` in ``directory`` (PETSc's
    ASCII viewer writes files, not strings), which is removed again.
    """
    if not PETSc.Options().hasName("log_view"):
        return None
    path = os.path.join(str(directory), ".log_view.txt")
    with Owned() as own:
        PETSc.Log.view(own(PETSc.Viewer().createASCII(path, comm=comm)))
    comm.Barrier()
    text = None
    if comm.Get_rank() == 0:
        with open(path) as f:
            text = f.read()
        os.unlink(path)
    return text


def _libpetsc():
    """The PETSc library this process has loaded (ctypes), or None where it cannot be found."""
    import ctypes
    try:
        with open("/proc/self/maps", encoding="utf-8") as fh:
            paths = {line.split()[-1] for line in fh if "libpetsc" in line and "/" in line}
    except OSError:
        return None
    for path in sorted(paths):
        try:
            lib = ctypes.CDLL(path)
            lib.PetscOptionsUsed.argtypes = [ctypes.c_void_p, ctypes.c_char_p, ctypes.POINTER(ctypes.c_int)]
            return lib
        except (OSError, AttributeError):
            continue
    return None
