"""sphpoisson: the SPH Poisson equation on particles, MPI-parallel (PETSc + hypre).

The command line is ``sphpoisson run CASE.toml``; the same solves are a Python API
(:mod:`sphpoisson.api`, docs/guide/api.md): :func:`run` (a case file or dict) and :func:`solve`
(particles held in arrays), both returning a :class:`Result`.  The kernels are
:mod:`sphpoisson.kernels`.

Layers, lowest first: a module imports only from its own layer or a lower one, and no import
cycle (``tests/test_layers.py`` checks both; docs/dev/layout.md lists the modules):

1. base: errors registry console signals timing kernels particles consistency diagnostics expressions
      batched resources compiled atomic wall_extrapolation particle_set
2. geometry: geometry
3. parallel: partition halo neighbours
4. engine: assembly solver
5. forms: laplacians operators
6. boundary: boundary fd
7. case: case schema output writers outdir render compare scene
8. pipeline: pipeline
9. drivers: api studies
10. cli: cli __main__ docgen
"""

__version__ = "0.1.0"
__all__ = ["Result", "Solver", "run", "solve", "__version__"]


def __getattr__(name):
    # Imported on first use: `import sphpoisson` (and the command line's start-up) must not start
    # MPI or PETSc before the command line has split off the PETSc options.
    if name in ("Result", "Solver", "run", "solve"):
        from . import api
        return getattr(api, name)
    raise AttributeError(f"module 'sphpoisson' has no attribute {name!r}")
