"""What a run shows a person: progress while it runs, the summary lines at the end, ``run.log``.

Rank 0 alone writes to the console.  :class:`Progress` prints each stage as it starts and ends,
with the elapsed time, and inside the long stages (the pair passes of the assembly and of the
diagnostics, the Krylov solve) the fraction done and an estimate of the time left: on a terminal
one live line redrawn in place (at most every 0.2 s), otherwise plain lines (at most one every
2 s per stage), so that a log file or a batch system's output stays readable.  Every line it
prints, and the summary lines, are also kept for ``run.log``, which is written whether or not
the console shows them (``--quiet``).

The stages report through module functions (:func:`started`, :func:`done`, :func:`advance`)
that do nothing unless a :class:`Progress` is active in this process, so library code calls them
unconditionally and pays one ``None`` test when nobody is watching.
"""

import math
import os
import sys
import time

_active = None      # the Progress of the run in progress in this process, if any


def started(stage):
    """A stage begins.  Not collective."""
    if _active is not None:
        _active.stage_started(stage)


def done(stage, seconds):
    """A stage ended after ``seconds``.  Not collective."""
    if _active is not None:
        _active.stage_done(stage, seconds)


def advance(fraction, detail=""):
    """The current stage is ``fraction`` (0..1) done, on this rank.  Not collective."""
    if _active is not None:
        _active.update(fraction, detail)


def ksp_monitor(rtol):
    """A KSP monitor reporting the solve's progress towards ``rtol``, or None when nobody watches."""
    return _active.monitor(rtol) if _active is not None and _active.show else None


def console_is_terminal():
    """Whether the person's console is a terminal.  Not collective.

    Under an MPI launcher a rank's stderr is a pipe to the launcher; then the launcher's own
    stderr (the parent process's, on Linux) tells whether a person is watching.  Without one the
    parent is the shell, whose terminal says nothing of a redirected stderr.
    """
    if sys.stderr.isatty():
        return True
    if not any(v in os.environ for v in ("OMPI_COMM_WORLD_SIZE", "PMI_SIZE", "PMIX_RANK", "MV2_COMM_WORLD_SIZE")):
        return False
    try:
        target = os.path.realpath(f"/proc/{os.getppid()}/fd/2")
    except OSError:
        return False
    return target.startswith(("/dev/pts/", "/dev/tty"))


def _seconds(t):
    if t < 60:
        return f"{t:.1f} s"
    m, s = divmod(int(round(t)), 60)
    return f"{m} min {s:02d} s" if m < 60 else f"{m // 60} h {m % 60:02d} min"


class Progress:
    """Progress of one run on rank 0's console and in its log.  Use as a context manager.

    Parameters
    ----------
    comm : mpi4py.MPI.Comm
        Only its rank 0 prints.
    show : bool
        Print to ``stream``; ``False`` keeps the lines for ``run.log`` only.
    stream : file, default ``sys.stderr``
    live : bool, optional
        One line redrawn in place; default: whether ``stream`` is a terminal.
    t0 : float, optional
        ``time.perf_counter()`` at the start of the command (the origin of the printed times).
    """

    LIVE_INTERVAL = 0.2
    PLAIN_INTERVAL = 2.0

    def __init__(self, comm, show=True, stream=None, live=None, t0=None):
        self.rank = comm.Get_rank()
        self.stream = stream or sys.stderr
        self.show = show and self.rank == 0
        self.live = self.show and (self.stream.isatty() if live is None else live)
        self.lines = []
        self.t0 = time.perf_counter() if t0 is None else t0
        self._stage, self._stage_t0, self._last, self._drawn = None, 0.0, 0.0, False
        self._previous = None

    def __enter__(self):
        global _active
        self._previous, _active = _active, self
        return self

    def __exit__(self, *exc):
        global _active
        self._clear_live()
        _active = self._previous
        return False

    # -- output ------------------------------------------------------------------------------
    def _clear_live(self):
        if self._drawn:
            self.stream.write("\r\x1b[K")
            self.stream.flush()
            self._drawn = False

    def line(self, text, keep=True):
        """Print ``text`` (rank 0) and keep it for ``run.log``."""
        if keep and self.rank == 0:
            self.lines.append(text)
        if self.show:
            self._clear_live()
            print(text, file=self.stream, flush=True)

    def _stamp(self):
        return f"[{time.perf_counter() - self.t0:7.1f} s]"

    # -- stages ------------------------------------------------------------------------------
    def stage_started(self, stage):
        self._stage = stage
        self._stage_t0 = self._last = time.perf_counter()   # the first update after an interval
        self.line(f"{self._stamp()} {stage} ...")

    def stage_done(self, stage, seconds):
        self.line(f"{self._stamp()} {stage} done in {_seconds(seconds)}")
        self._stage = None

    def update(self, fraction, detail=""):
        """The current stage is ``fraction`` done: a live line, or a plain line now and then."""
        if not self.show or self._stage is None:
            return
        now = time.perf_counter()
        if now - self._last < (self.LIVE_INTERVAL if self.live else self.PLAIN_INTERVAL):
            return
        self._last = now
        fraction = min(max(float(fraction), 0.0), 1.0)
        elapsed = now - self._stage_t0
        eta = elapsed * (1.0 - fraction) / fraction if fraction > 0 else math.inf
        left = f", about {_seconds(eta)} left" if math.isfinite(eta) else ""
        text = f"{self._stage} {100 * fraction:3.0f}%{' ' + detail if detail else ''} ({_seconds(elapsed)}{left})"
        if self.live:
            bar = "#" * int(round(20 * fraction))
            self.stream.write(f"\r\x1b[K{self._stamp()} [{bar:20s}] {text}")
            self.stream.flush()
            self._drawn = True
        else:
            self.line(f"{self._stamp()} {text}")

    def monitor(self, rtol):
        """A ``KSP.setMonitor`` callback: the iteration, the relative residual and, from the
        convergence rate so far, an estimate of the iterations and time left to ``rtol``."""
        state = {}

        def monitor(ksp, its, rnorm):
            if its == 0 or "r0" not in state:
                state["r0"], state["t0"] = max(rnorm, 1e-300), time.perf_counter()
                return
            rel = rnorm / state["r0"]
            fraction = 0.0
            if 0 < rel < 1 and rtol < 1:
                # Residuals fall geometrically: the share of log(rtol) covered so far.
                fraction = math.log(rel) / math.log(rtol)
            self.update(fraction, f"iteration {its}, residual {rel:.1e}")
        return monitor


def _boundary_lines(s):
    c = s.get("boundary", {}).get("compatibility")
    if not c:
        return []
    verdict = "compatible" if c["compatible"] else "INCOMPATIBLE: the solution is the least-squares one"
    return [f"  pure Neumann: int f = {c['source_integral']:.4e}, flux = {c['boundary_flux']:.4e}, "
            f"mismatch {c['mismatch_relative']:.2e} of int|f| + int|q| ({verdict})"]


def divergence(s):
    """Why the solve of a run's summary did not converge (the message of exit status 3), or None."""
    ksp = s.get("ksp")
    if ksp is None or ksp["converged"]:
        return None
    why = f" ({ksp['failure']})" if ksp.get("failure") else ""
    return (f"solver did not converge: {ksp['reason_name']} (reason {ksp['reason']}) after "
            f"{ksp['iterations']} iterations{why}; summary written to {s['output_dir']}")


def divergence_lines(s):
    """The error line the console shows (on stderr) for a solve that did not converge, if any."""
    why = divergence(s)
    return [] if why is None else [f"sphpoisson: error: {why}"]


def warning_lines(s):
    """The warnings of a run's summary, as the console shows them (on stderr)."""
    return [f"sphpoisson: warning: {w}" for w in s.get("warnings", [])]


def format_summary(s):
    """The lines a run prints when it ends, from its summary."""
    t = s["timings"]
    order = [k for k in t if k != "total"]
    times = "  time [s]: " + "  ".join(f"{k} {t[k]:.3f}" for k in order) + f"  total {t['total']:.3f}"
    if s.get("task") == "operators":
        width = max(len(n) for n in s["operators"])
        return ([f"sphpoisson operators '{s['name']}' on {s['ranks']} rank(s): {s['n_particles']} particles, "
                 f"field {s['case']['operators']['field']}",
                 f"  {'operator':{width}s}  {'L2 error':>10s}  {'Linf error':>10s}"]
                + [f"  {n:{width}s}  {e['l2']:10.3e}  {e['linf']:10.3e}" + ("" if e["relative"] else "  (absolute)")
                   for n, e in s["operators"].items()]
                + ["  consistency (rms): " + "  ".join(f"{k} {v['rms']:.3e}" for k, v in s["consistency"].items()),
                   times, f"  output: {s['output_dir']}"])
    lines = [f"sphpoisson {s['method']} '{s['name']}' on {s['ranks']} rank(s): "
             f"{s['n_particles']} unknowns, nnz {s['nnz']}",
             f"  ksp {s['ksp']['ksp_type']}+{s['ksp']['pc_type']}: {s['ksp']['iterations']} iterations, "
             f"{s['ksp']['reason_name']} ({s['ksp']['reason']}), true relative residual "
             f"{s['ksp'].get('true_residual_relative', float('nan')):.1e}",
             (f"  error: L2 {s['error']['l2']:.3e}  Linf {s['error']['linf']:.3e}"
              + ("" if s["error"]["relative"] else " (absolute: exact solution is zero)")) if s["error"] else
             "  error: none measured (no problem.exact: the residual above is the measure of the solve)",
             times,
             *_boundary_lines(s),
             f"  memory: {s['memory']['bytes_per_unknown']:.0f} B/unknown (peak RSS over ranks)",
             f"  output: {s['output_dir']}"]
    return lines
