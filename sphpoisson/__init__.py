"""sphpoisson: the SPH Poisson equation on particles, MPI-parallel (PETSc + hypre).

The command line is ``sphpoisson run CASE.toml``; the same solves are a Python API
(:mod:`sphpoisson.api`, docs/scenes.md): :func:`run` (a case file or dict) and :func:`solve`
(particles held in arrays), both returning a :class:`Result`.  The kernels are
:mod:`sphpoisson.kernels`.
"""

__version__ = "0.1.0"
__all__ = ["Result", "run", "solve", "__version__"]


def __getattr__(name):
    # Imported on first use: `import sphpoisson` (and the command line's start-up) must not start
    # MPI or PETSc before the command line has split off the PETSc options.
    if name in ("Result", "run", "solve"):
        from . import api
        return getattr(api, name)
    raise AttributeError(f"module 'sphpoisson' has no attribute {name!r}")
