"""The ``task = "operators"`` run: SPH operators applied to a field, and their errors."""

import numpy as np

from ..diagnostics import relative_errors
from ..expressions import compile_expression
from .diagnose import consistency_diagnostics
from .discretise import finite_field
from .particles import build_particles, searching
from .results import error_keys, on_rows, particle_arrays, particle_set_summary


@searching
def evaluate_operators(comm, case, timer):
    """Apply SPH operators to a field and measure their errors.  Returns (fields, summary-part).

    Collective.  The field ``operators.field`` is evaluated at every held particle (boundary
    particles included, so they act as dummy particles carrying the field); its exact gradient
    and Laplacian come from automatic differentiation of the expression.  Each operator's error
    is relative to its exact result (absolute where that vanishes everywhere, e.g. the gradient
    of a constant), over the owned interior particles.
    """
    from .. import operators
    field = compile_expression(case["operators"]["field"], "operators.field")
    # Boundary particles carry the field itself (it plays the role of the exact solution).
    particles = build_particles(comm, case, timer, exact=field)
    part, held = particles.part, particles.held.particles
    owned = part.particles
    rows = np.flatnonzero(part.unknown >= 0)
    names = case["operators"]["apply"]
    with timer.stage("operators"):
        value, gradient, lap = finite_field(comm, field, held)
        results, sums, singular = operators.evaluate(held, rows, particles.kernel, particles.h, case["sph"], names,
                                                     value, gradient)
    with timer.stage("errors"):
        exact = {"value": value[rows], "gradient": gradient[rows], "laplacian": lap[rows]}
        vol = owned.volume[rows]
        report, arrays = {}, {}
        for name in names:
            target = exact[operators.REGISTRY[name].exact]
            report[name] = error_keys(relative_errors(comm, results[name], target, vol))
            arrays[name] = results[name]
            arrays[f"{name}_error"] = results[name] - target
        n_singular = comm.allreduce(int(singular.sum()))
        if "grad_renormalized" in report:
            report["grad_renormalized"]["singular_fallback"] = n_singular
    per, diag = consistency_diagnostics(comm, case, particles, timer, sums=sums)
    arrays.update(per)
    arrays["singular_moments"] = singular.astype(np.int8)
    fields = {"points": owned.x,
              "arrays": {**on_rows(arrays, rows, len(owned)),
                         "field": value[:len(owned)],
                         **particle_arrays(comm, owned.kind.astype(np.int32), owned.gid, owned.volume)}}
    out = {**particle_set_summary(comm, particles), "operators": report, **diag}
    return fields, out
