"""Why a solve that converged may still not be trusted: the warnings every solve's summary carries
beside its own (:func:`~sphpoisson.pipeline.solve.sph_warnings`), for SPH and FD runs alike.
Not collective: they read the summary's measures, which are reduced already."""

import numpy as np

#: Fraction of rows with a non-positive or tiny diagonal above which a solve is not trusted.
#: Measured over 288 direct solves (docs/guide/robustness.md): Fatehi-Manzari and gmls stayed
#: at or below 2.7 % on every set, where the forms that lose the operator's sign reached 5.5 % and
#: more, their error then spanning orders of magnitude from seed to seed.
UNSTABLE_ROWS_WARN = 0.05
#: A relative error above this, against the exact solution, is always reported.
ERROR_WARN = 0.5


def fd_warnings(case, result):
    """The warnings of a finite-difference solve: a grid too small for any cell's stencil to lie
    inside the box, and those of :func:`stability_warnings`."""
    from ..fd import stencil
    order, n = int(case["fd"]["order"]), case["particles"]["n"]
    reach = int(np.abs(stencil(order, np.ones(len(n)))[0]).max())       # cells each way
    out = []
    if min(n) < 2 * reach + 1:
        out.append(f"particles.n = {n} is too small for the error to mean much: every cell's fd.order = {order} "
                   f"stencil ({reach} cell each way) reaches a wall")
    return out + stability_warnings(case, result)


def stability_warnings(case, result):
    """Why a converged solve's result cannot be trusted, from the summary part ``result`` of a
    solve (its ``stability`` for SPH, ``ksp`` and ``error``), with or without an exact solution.
    Not collective (the measures are reduced already).

    * more than :data:`UNSTABLE_ROWS_WARN` of the rows with a non-positive or tiny diagonal: the
      matrix has lost the sign of the operator there;
    * Ritz values of negative real part in the Krylov solve: the preconditioned operator is
      indefinite;
    * a relative error above :data:`ERROR_WARN`.
    """
    out = []
    remedy = ('sph.laplacian = "fatehi_manzari" or "gmls", a larger sph.h_over_dx or a less disordered set'
              if case["method"] == "sph" else "another fd.order")
    st = result.get("stability")
    if st and st["rows"]:
        bad = st["diagonal"]["nonpositive"] + st["diagonal"]["tiny"]
        if bad > UNSTABLE_ROWS_WARN * st["rows"]:
            out.append(f"{bad} of {st['rows']} rows ({100 * bad / st['rows']:.0f} %) of the "
                       f"sph.laplacian = {case['sph']['laplacian']!r} matrix have a non-positive or tiny diagonal "
                       f"(stability.diagonal): the matrix has lost the sign of the Laplacian there and its solution "
                       f"can be dominated by spurious modes, whatever the solver; use {remedy}")
    spectrum = (result.get("ksp") or {}).get("spectrum")
    if spectrum and spectrum["ritz_real_min"] is not None and spectrum["ritz_real_min"] < 0:
        out.append(f"the {result['ksp']['ksp_type']} solve found eigenvalues of negative real part "
                   f"(ksp.spectrum.ritz_real_min = {spectrum['ritz_real_min']:.2g}): the preconditioned matrix is "
                   f"indefinite, so {result['ksp']['pc_type']} does not fit it; use solver.pc_type = \"lu\" "
                   f"(a direct solve) or {remedy}")
    error = result.get("error")
    if error and error.get("relative") and error["l2"] is not None and error["l2"] > ERROR_WARN:
        out.append(f"the relative L2 error is {error['l2']:.3g} (above {ERROR_WARN:g}): the result does not "
                   f"represent the exact solution")
    return out
