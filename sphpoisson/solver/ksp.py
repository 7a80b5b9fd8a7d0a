"""The KSP solve: a Krylov method with BoomerAMG, configured from the case and the command line.

:func:`solve` sets up and runs one solve and reports what it did (iterations, the true residual
against the tolerance asked for, the KSP and PC types used); it destroys its KSP, its solution
vector and any hypre copy of the operator before returning, and collects what petsc4py deferred.
"""

import time

import numpy as np
from petsc4py import PETSc

from .. import console
from .lifetimes import Owned
from .matrix import _norm_bound
from .options import _clear_ours, _push_case_options, _push_defaults, default_amg, ksp_type, pc_type


#: Solves again from a result whose true residual missed the tolerance PETSc reported met, by at
#: most a factor of REFINE_WITHIN (drift of a recursive residual, a factorisation's rounding; a
#: result further off is not converged, and is reported so).
MAX_REFINEMENTS = 2
REFINE_WITHIN = 100.0


def reason_name(reason):
    """Name of a KSP converged reason (built at run time: the names changed after 3.18)."""
    names = {v: k for k, v in vars(PETSc.KSP.ConvergedReason).items()
             if isinstance(v, int) and not k.startswith("_")}
    return names.get(int(reason), str(int(reason)))


def true_residual_failure(true_rel, rtol, atol, b_norm, petsc_reason, rounding=0.0):
    """Why a solve PETSc calls converged is not, or None if its true residual meets the tolerance.

    The tolerance is the one the case asked for, ``max(rtol, atol / ||b||)`` relative to
    ``||b||``, plus ``rounding``: the relative accuracy to which ``b - A x`` itself can be
    computed (a tolerance near machine precision is met when the residual is zero to rounding).
    An ``atol`` that accepts the initial guess x = 0 (``atol >= ||b||``) solves nothing, so a true
    relative residual of 1 or more never counts as converged.
    """
    tol = (max(rtol, atol / b_norm) if b_norm > 0 else max(rtol, atol)) + rounding
    if true_rel <= tol and (true_rel < 1.0 or b_norm == 0):
        return None
    asked = (f"rtol {rtol:.0e}" + (f", atol {atol:.1e} (= {atol / b_norm:.1e} relative)" if atol > 1e-40 and b_norm > 0 else "")
             + (f", rounding {rounding:.0e}" if rounding > 1e-3 * rtol else ""))
    if true_rel <= tol:
        return (f"true relative residual {true_rel:.2e}: the tolerance ({asked}) accepts x = 0, nothing was "
                f"solved although PETSc reports {petsc_reason}")
    return (f"true relative residual {true_rel:.2e} > the tolerance asked for ({asked}) although PETSc "
            f"reports {petsc_reason}")


_NORM_NAMES = {int(v): k for k, v in vars(PETSc.KSP.NormType).items() if k.isupper() and isinstance(v, int)}
_SIDE_NAMES = {int(v): k for k, v in vars(PETSc.PC.Side).items() if k.isupper() and isinstance(v, int)}


def spectrum_estimates(ksp):
    """The solve's estimates of the preconditioned operator's spectrum, or None where the Krylov
    method makes none (preonly, Richardson) or took no iteration.  Not collective: every rank
    holds the same small Hessenberg or Lanczos matrix.

    ``singular_min``/``singular_max`` and their ratio ``condition`` (KSPComputeExtremeSingularValues),
    and the extreme real parts of the Ritz values relative to the largest modulus
    (``ritz_real_min``, ``ritz_real_max``; KSPComputeEigenvalues): a Ritz value with a negative
    real part means the preconditioned operator is indefinite, which a consistent discretisation of
    ``-lap`` with a preconditioner built from it is not.
    """
    if ksp.getIterationNumber() < 1:
        return None
    try:
        smax, smin = (float(v) for v in ksp.computeExtremeSingularValues())
        ritz = np.asarray(ksp.computeEigenvalues())
    except PETSc.Error:
        return None
    if not len(ritz) or not np.all(np.isfinite(ritz)) or not (np.isfinite(smax) and np.isfinite(smin)):
        return None
    scale = float(np.max(np.abs(ritz))) or 1.0
    return {"singular_min": smin, "singular_max": smax, "condition": smax / smin if smin > 0 else None,
            "ritz_real_min": float(ritz.real.min()) / scale, "ritz_real_max": float(ritz.real.max()) / scale}


def _norm_settings(ksp_type, side):
    """``(norm type, PC side)`` under which ``ksp_type`` stops on the true residual, or None.

    Found by setting up a 1x1 probe (PETSc refuses an unsupported pair at setup), so that it
    holds for every Krylov method of this PETSc: CG keeps its side, GMRES goes to right
    preconditioning, preonly has no residual to test (None).  Not collective.
    """
    key = (ksp_type, int(side))
    if key not in _NORM_CACHE:
        _NORM_CACHE[key] = None
        with Owned() as own:
            A = own(PETSc.Mat().createAIJ((1, 1), nnz=1, comm=PETSc.COMM_SELF))
            A.setValue(0, 0, 1.0)
            A.assemble()
            for try_side in dict.fromkeys((int(side), int(PETSc.PC.Side.RIGHT))):
                probe = PETSc.KSP().create(PETSc.COMM_SELF)
                try:
                    probe.setType(ksp_type)
                    probe.getPC().setType("none")
                    probe.setOperators(A)
                    probe.setPCSide(try_side)
                    probe.setNormType(PETSc.KSP.NormType.UNPRECONDITIONED)
                    probe.setUp()
                    _NORM_CACHE[key] = (PETSc.KSP.NormType.UNPRECONDITIONED, try_side)
                    break
                except PETSc.Error:
                    continue
                finally:
                    probe.destroy()
    return _NORM_CACHE[key]


_NORM_CACHE = {}


def _configured_ksp(comm, A, solver_case, symmetric, prefix, amg_defaults=None):
    """A KSP on ``A`` with the options of :func:`solve` (case, command line, defaults) applied.

    Collective on ``comm``.  Unless the options choose the norm or the PC side themselves, the
    Krylov method is made to test the true (unpreconditioned) residual where it can, so that
    ``rtol`` means what the case says: ``||b - A x|| <= rtol ||b||``.
    """
    _clear_ours(prefix)
    _push_case_options(prefix, solver_case)
    _push_defaults(prefix, default_amg(symmetric, amg_defaults))
    ksp = PETSc.KSP().create(comm)
    ksp.setOptionsPrefix(prefix)
    if A is not None:
        ksp.setOperators(A)
    ksp.setType(ksp_type(solver_case, symmetric))
    pc = ksp.getPC()
    pc.setType(pc_type(solver_case))
    if pc.getType() == "hypre":
        pc.setHYPREType("boomeramg")
    atol = solver_case.get("atol", 0.0) or PETSc.DEFAULT
    ksp.setTolerances(rtol=solver_case.get("rtol", 1e-8), atol=atol,
                      max_it=solver_case.get("max_it", 10000))
    ksp.setFromOptions()
    given = PETSc.Options().getAll()
    if prefix + "ksp_norm_type" not in given and prefix + "ksp_pc_side" not in given:
        setting = _norm_settings(ksp.getType(), ksp.getPCSide())
        if setting is not None:
            ksp.setPCSide(setting[1])
            ksp.setNormType(setting[0])
    return ksp


def _hypre_operator(A, pc):
    """Whether the solve should run on a MATHYPRE copy of ``A`` (see :func:`solve`)."""
    return pc.getType() == "hypre" and A.getType() in ("seqaij", "mpiaij")


def solve(comm, A, b, solver_case, symmetric, prefix="sph_", nullspace=None, keep_matrix=False,
          amg_defaults=None, preconditioner=None):
    """Solve ``A x = b`` with KSP; return ``(x_local, info)``.

    Collective.  ``x_local`` is a numpy copy of this rank's entries; ``info`` holds the
    iterations, the converged reason (integer and name), ``converged``, the final residual
    norm, the KSP and PC types actually used and the setup/solve seconds.

    With a hypre preconditioner the matrix is handed to hypre once: ``A`` (AIJ) is converted to
    PETSc's MATHYPRE type, which the Krylov method multiplies with and BoomerAMG builds its
    hierarchy from (PCHYPRE would otherwise keep a private hypre copy next to ``A``: two
    copies of the matrix at the memory peak).  Unless ``keep_matrix`` is true, ``A`` is then
    destroyed, so the caller may only call ``A.destroy()`` (a no-op) after the solve.  The
    conversion is timed as part of the setup, where PCHYPRE does it too.

    ``amg_defaults`` is the table of BoomerAMG defaults (default: :data:`BOOMERAMG_DEFAULTS` for
    a symmetric matrix, none, i.e. hypre's own, otherwise).

    ``preconditioner``, a matrix of ``A``'s layout, is the one the preconditioner is built from
    in place of ``A`` (``KSPSetOperators(A, P)``); it is handed to hypre and destroyed after the
    solve, while ``A`` stays an AIJ matrix that the Krylov method multiplies with (and that the
    caller destroys).
    """
    with Krylov(comm, solver_case, symmetric, prefix, amg_defaults, nullspace) as krylov:
        krylov.set_operator(A, preconditioner, keep_matrix=keep_matrix)
        return krylov.solve(b)


class Krylov:
    """A KSP kept over several solves: configured once, its operator replaced, its preconditioner
    rebuilt or reused (:meth:`set_operator`), any number of right-hand sides (:meth:`solve`).

    Collective: every method is called on every rank of ``comm`` at the same point.  A context
    manager; :meth:`destroy` frees the KSP, the operator and the preconditioner's matrix, and
    collects petsc4py's deferred destructions (the AMG hierarchy goes with them).  :func:`solve`
    is its one-shot use.
    """

    def __init__(self, comm, solver_case, symmetric, prefix="sph_", amg_defaults=None, nullspace=None):
        self.comm, self.solver_case, self.symmetric, self.nullspace = comm, solver_case, bool(symmetric), nullspace
        self._own = Owned()
        self.ksp = self._own(_configured_ksp(comm, None, solver_case, symmetric, prefix, amg_defaults))
        # The Krylov method's own estimates of the preconditioned operator's spectrum, from the
        # Hessenberg (GMRES) or Lanczos (CG) matrix it builds anyway: a few dense small solves.
        self.ksp.setComputeSingularValues(True)
        self.ksp.setComputeEigenvalues(True)
        self.op = self.pmat = None           # what the Krylov method multiplies, what the PC was built from
        self.fresh = None                    # what a preconditioner built now would be built from
        self._made = []                      # the matrices this object destroys
        self.a_norm = None
        self.setup_seconds = 0.0             # of the last set_operator, reported by the next solve

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.destroy()
        return False

    def set_operator(self, A, preconditioner=None, keep_matrix=False, reuse=False, own_matrix=False):
        """Make ``A`` the operator (``preconditioner``: the matrix the preconditioner is built
        from instead, consumed).  ``reuse``: keep the preconditioner built from an earlier
        operator (PETSc's reuse-preconditioner flag): no setup; the Krylov method multiplies the
        new ``A``, so the solution is that of ``A`` to the tolerance, only the iterations change.
        ``A`` is converted and destroyed as :func:`solve` says; otherwise the caller destroys it,
        unless ``own_matrix`` hands it to this object.  Returns the setup's seconds.  Collective."""
        pc = self.ksp.getPC()
        self.a_norm = _norm_bound(A)
        t0 = time.perf_counter()
        console.started("ksp_setup")
        op, pmat, made = A, None, [A] if own_matrix else []
        if self.nullspace is not None:
            A.setNullSpace(self.nullspace)
        if preconditioner is not None:
            pmat = preconditioner
            if _hypre_operator(preconditioner, pc):
                pmat = preconditioner.convert("hypre", PETSc.Mat())
                preconditioner.destroy()
            made.append(pmat)
        elif _hypre_operator(A, pc):
            op = A.convert("hypre", PETSc.Mat())
            made.append(op)
            if self.symmetric:
                op.setOption(PETSc.Mat.Option.SYMMETRIC, True)
            if self.nullspace is not None:
                op.setNullSpace(self.nullspace)
            if not keep_matrix:
                A.destroy()
        fresh = op if pmat is None else pmat        # what a preconditioner built now is built from
        if reuse and self.pmat is not None:
            pmat = self.pmat
        else:
            pmat = fresh
        pc.setReusePreconditioner(bool(reuse))      # KSP's own setter is not in petsc4py 3.18
        self.ksp.setOperators(op, pmat)
        self.ksp.setUp()
        self._keep(made, op, pmat, fresh)
        self.op, self.pmat, self.fresh = op, pmat, fresh
        self.setup_seconds = time.perf_counter() - t0
        console.done("ksp_setup", self.setup_seconds)
        return self.setup_seconds

    def rebuild(self):
        """Build the preconditioner again, from the latest operator (or the matrix given for it).
        Returns the setup's seconds.  Collective."""
        t0 = time.perf_counter()
        self.ksp.getPC().setReusePreconditioner(False)
        self.ksp.setOperators(self.op, self.fresh)
        self.ksp.setUp()
        self.pmat = self.fresh
        self._keep([], self.op, self.pmat, self.fresh)
        self.setup_seconds = time.perf_counter() - t0
        return self.setup_seconds

    def _keep(self, made, *used):
        """Destroy what this object made and no longer uses (the KSP holds references of its own)."""
        keep = []
        for m in self._made + made:
            if any(m is u for u in used):
                if not any(m is k for k in keep):
                    keep.append(m)
            else:
                m.destroy()
        self._made = keep

    def solve(self, b, guess=None, tighten=1.0):
        """Solve ``op x = b``; return ``(x_local, info)`` (see :func:`solve`).  ``guess``: this
        rank's entries of the initial guess (default zero); ``tighten``: this solve's ``rtol``
        is the case's times this factor.  Collective."""
        ksp = self.ksp
        rtol = ksp.getTolerances()[0]
        ksp.setTolerances(rtol=rtol * tighten)
        try:
            return self._solve(b, guess)
        finally:
            ksp.setTolerances(rtol=rtol)

    def _solve(self, b, guess):
        ksp, solver_case = self.ksp, self.solver_case
        with Owned() as own:
            b_norm = b.norm()          # of the data as given (the projection below may remove most of it)
            if self.nullspace is not None:
                # Singular system: project the right-hand side on the range (the least-squares solution
                # for incompatible data; the caller reports the compatibility it measured).
                self.nullspace.remove(b)
            x = own(b.duplicate())
            if guess is not None:
                x.getArray()[:] = guess
            ksp.setInitialGuessNonzero(guess is not None)
            monitor = console.ksp_monitor(solver_case.get("rtol", 1e-8))
            ksp.cancelMonitor()
            if monitor is not None:
                ksp.setMonitor(monitor)
            t1 = time.perf_counter()
            console.started("ksp_solve")
            ksp.solve(b, x)
            info = self._info(own, b, x, b_norm)
            iterations, refinements = info["iterations"], 0
            # A residual the method updates by recursion (GMRES's), or a factorisation's rounding,
            # can end "converged" just short of the tolerance: iterative refinement, x += A^-1 (b - A x)
            # by the same solve (any KSP type: preonly takes no initial guess), judged again.
            while "failure" in info and info["reason"] > 0 and refinements < MAX_REFINEMENTS and \
                    info["true_residual_relative"] <= REFINE_WITHIN * (info["rtol"] + info["true_residual_rounding"]):
                refinements += 1
                r, d = own(b.duplicate()), own(b.duplicate())
                self.op.mult(x, r)
                r.aypx(-1.0, b)
                if self.nullspace is not None:
                    self.nullspace.remove(r)
                d.set(0.0)
                ksp.setInitialGuessNonzero(False)
                ksp.solve(r, d)
                x.axpy(1.0, d)
                info = self._info(own, b, x, b_norm)
                iterations += info["iterations"]
            info["iterations"], info["refinements"] = iterations, refinements
            t2 = time.perf_counter()
            console.done("ksp_solve", t2 - t1)
            info["setup_seconds"], self.setup_seconds = self.setup_seconds, 0.0
            info["solve_seconds"] = t2 - t1
            out = x.getArray().copy()
        return out, info

    def _info(self, own, b, x, b_norm):
        ksp = self.ksp
        reason = int(ksp.getConvergedReason())
        # The true residual, measured whatever the Krylov method tested: a preconditioned residual
        # (left-preconditioned GMRES with a broken BoomerAMG), no residual at all (preonly, a fixed
        # number of Richardson steps) or a loose atol can all end "converged" with a wrong solution.
        res = own(b.duplicate())
        self.op.mult(x, res)
        res.aypx(-1.0, b)                        # b - A x
        true_rel = res.norm() / b_norm if b_norm > 0 else res.norm()
        rtol_used, atol_used = (float(t) for t in ksp.getTolerances()[:2])
        # What b - A x can be computed to in floating point (componentwise gamma (|b| + |A||x|)): a
        # true residual below it cannot be told from zero.
        a_norm = self.a_norm
        rounding = (np.finfo(float).eps * (a_norm[1] + 2) * (b_norm + a_norm[0] * x.norm()) / b_norm
                    if b_norm > 0 else 0.0)
        converged, failure = reason > 0, None
        if converged:
            failure = true_residual_failure(true_rel, rtol_used, atol_used, b_norm, reason_name(reason), rounding)
            converged = failure is None
        info = {
            "iterations": int(ksp.getIterationNumber()),
            "reason": reason,
            "reason_name": reason_name(reason) if failure is None else "DIVERGED_TRUE_RESIDUAL",
            "petsc_reason_name": reason_name(reason),
            "converged": converged,
            "true_residual_relative": float(true_rel),
            "true_residual_rounding": float(rounding),
            "residual_norm": float(ksp.getResidualNorm()),
            "ksp_type": ksp.getType(),
            "pc_type": ksp.getPC().getType(),
            "rtol": rtol_used,
            "norm_type": _NORM_NAMES.get(int(ksp.getNormType()), str(int(ksp.getNormType()))),
            "pc_side": _SIDE_NAMES.get(int(ksp.getPCSide()), str(int(ksp.getPCSide()))),
        }
        if failure is not None:
            info["failure"] = failure
        if info["pc_type"] == "hypre":
            info["hypre_type"] = ksp.getPC().getHYPREType()
        info["spectrum"] = spectrum_estimates(ksp)
        return info

    def destroy(self):
        """Destroy the KSP and the matrices it holds; collect the deferred destructions.  Collective."""
        own, self._own = self._own, Owned()
        with own:
            for m in self._made:
                own(m)
            self._made, self.op, self.pmat, self.fresh = [], None, None, None
        _collect_garbage(self.comm)


def _collect_garbage(comm):
    """Destroy the parallel PETSc objects whose Python wrappers were dropped.  Collective.

    petsc4py (3.18 on) defers the destruction of a parallel object until a collective cleanup:
    the PC wrapper of :func:`solve` outlives ``ksp.destroy()``, so without this the PC, and
    with it the operator and the whole AMG hierarchy, stayed alive until the process ended
    (measured: the memory of the solve never came back for the output stage, nor between the
    solves of a study).  Older petsc4py destroys at once and has no cleanup to call.
    """
    cleanup = getattr(PETSc, "garbage_cleanup", None)
    if cleanup is not None:
        cleanup(comm)
