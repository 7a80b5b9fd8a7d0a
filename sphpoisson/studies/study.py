"""Studies: running the planned runs of a sweep, resumable, with a table of results.

``mpirun -n N sphpoisson study STUDY.toml [--out DIR]``; the study file and its plan are
:mod:`sphpoisson.studies.plan` (:class:`Study`, importable from here too).

Every run is one in-process :func:`sphpoisson.pipeline.run` on all ranks (``output.vtu = false``
unless the study sets it), writing ``DIR/runs/<index>``.  Rank 0 appends each result to
``DIR/results.jsonl`` as soon as it is known (flushed and fsynced), keyed by the canonical JSON of
the run's varied values and seed plus a fingerprint of the base case: a study that was killed
resumes and runs only what is missing, and a changed base case never reuses stale results.  A run
whose case is invalid or whose solver did not converge is recorded (status ``invalid`` /
``diverged``) and the study goes on.  At the end ``DIR/results.csv`` lists every run in the order
of the sweep (not of completion), and the report and plots are written (:mod:`sphpoisson.studies.report`,
:mod:`sphpoisson.studies.plots`).
"""

import csv
import json
import math
import os
import time

from ..errors import CaseError, SphPoissonError
from .plan import Study

__all__ = ["Study", "append_result", "csv_columns", "read_results", "row_of", "run_study",
           "write_csv"]

#: Stages of the SPH and FD pipelines, in the order of the CSV columns.
STAGE_COLUMNS = ("grid", "particles", "partition", "halo", "boundary", "neighbours", "assembly", "ksp_setup",
                 "ksp_solve", "errors", "consistency", "output", "total")
#: Resolved case keys recorded with every run (the report groups by them even when not varied).
CASE_COLUMNS = ("method", "domain.dim", "domain.shape", "particles.n", "particles.distribution", "particles.eta",
                "particles.seed", "sph.kernel", "sph.h_over_dx", "sph.laplacian", "sph.order", "sph.neighbour_search",
                "boundary.method", "fd.order")


# --------------------------------------------------------------------------------------------
# The results file
# --------------------------------------------------------------------------------------------


def read_results(path):
    """The records of ``results.jsonl``; a line cut short by a kill is dropped (and cut off the file).

    Not collective (rank 0).  Returns a list of dicts in file order.
    """
    if not os.path.exists(path):
        return []
    with open(path, "rb") as fh:
        data = fh.read()
    end = data.rfind(b"\n") + 1
    if end < len(data):
        # The run whose line was being written when the study was killed is simply redone.
        with open(path, "r+b") as fh:
            fh.truncate(end)
    records = []
    for line in data[:end].splitlines():
        try:
            records.append(json.loads(line))
        except json.JSONDecodeError:
            continue
    return records


def append_result(path, record):
    """Append one JSON line and make it durable before the next run starts (rank 0)."""
    with open(path, "a", encoding="utf-8") as fh:
        fh.write(json.dumps(record, default=_json_default) + "\n")
        fh.flush()
        os.fsync(fh.fileno())


def _json_default(obj):
    import numpy as np
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    raise TypeError(type(obj).__name__)


def _case_columns(case):
    out = {}
    for key in CASE_COLUMNS:
        node = case
        for p in key.split("."):
            node = node[p]
        out[key] = node
    return out


def _record(study, run, status, case=None, summary=None, message=""):
    rec = {"key": run["key"], "study": study.fingerprint, "index": run["index"], "values": run["values"],
           "seed": run["seed"], "repeat": run["repeat"], "status": status, "message": message}
    if case is not None:
        rec["case"] = _case_columns(case)
    if summary is not None:
        ksp = summary.get("ksp", {})
        rec.update({
            "ranks": summary["ranks"], "n_particles": summary["n_particles"], "dx": summary.get("dx", _fd_dx(case)), "h": summary.get("h"),
            "error": _metric(study, summary),
            "ksp": {k: ksp.get(k) for k in ("iterations", "ksp_type", "pc_type", "reason_name", "converged")},
            "nnz": summary.get("nnz"), "timings": summary["timings"],
            **({"operators": {n: {"l2": e["l2"], "linf": e["linf"]} for n, e in summary["operators"].items()}}
               if "operators" in summary else {}),
            "memory": {"bytes_per_unknown": summary["memory"]["bytes_per_unknown"],
                       "peak_rss_bytes_total": summary["memory"]["peak_rss_bytes_total"]},
        })
    return rec


def _metric(study, summary):
    """The error this study reports: the solve's, or one operator's (``metric``)."""
    if study.metric == "error" or "operators" not in summary:
        e = summary["error"]
    else:
        e = summary["operators"][study.metric.split(".", 1)[1]]
    return {"l2": e["l2"], "linf": e["linf"]}


def _fd_dx(case):
    box, n = case["domain"]["box"], case["particles"]["n"]
    return min((hi - lo) / k for (lo, hi), k in zip(box, n))


# --------------------------------------------------------------------------------------------
# Running
# --------------------------------------------------------------------------------------------


def _describe(run):
    parts = [f"{k}={json.dumps(v)}" for k, v in run["values"].items()]
    if run["seed"] is not None:
        parts.append(f"seed={run['seed']}")
    if run["repeat"]:
        parts.append(f"repeat={run['repeat']}")
    return " ".join(parts)


def particle_set_key(case):
    """What a run's particle set and matrix are made of: its case without the expressions of
    ``problem`` (and the name).  Runs of equal keys differ only in those; None for a run that is
    not an SPH solve."""
    if case is None or case["method"] != "sph" or case["task"] != "solve":
        return None
    fields = {k: v for k, v in case["problem"].items() if not isinstance(v, str)}
    return json.dumps({**{k: v for k, v in case.items() if k not in ("problem", "name")}, "fields": fields},
                      sort_keys=True, default=str)


class SameSet:
    """The runs of a study, with one :class:`~sphpoisson.pipeline.repeated.RepeatedSolve` kept
    over consecutive runs that differ only in ``problem.*`` (:func:`particle_set_key`): the
    particles, the matrix and the preconditioner are built once for them.  Collective."""

    def __init__(self, comm, argv):
        self.comm, self.argv, self.key, self.repeated = comm, argv, None, None

    def run(self, case, following, out_dir, t_start):
        """Run ``case`` into ``out_dir``; ``following`` (the next run's case, or None) decides
        whether its particle set is kept.  Returns the summary."""
        from .. import pipeline
        from ..pipeline.repeated import RepeatedSolve
        key = particle_set_key(case)
        if self.repeated is not None and key != self.key:
            self.close()
        if self.repeated is None and (key is None or key != particle_set_key(following)):
            return pipeline.run(self.comm, case, out_dir=out_dir, argv=self.argv, t_start=t_start)
        try:
            if self.repeated is None:
                self.repeated, self.key = RepeatedSolve(self.comm, case, argv=self.argv), key
            problem = case["problem"]
            summary, _ = self.repeated.solve(**{role: problem[role] for role in ("source", "exact")
                                                if isinstance(problem[role], str)}, out_dir=out_dir)
        except BaseException:
            self.close()
            raise
        summary["name"] = case["name"]
        return summary

    def close(self):
        """Collective."""
        if self.repeated is not None:
            self.repeated.close()
        self.repeated = self.key = None


def run_study(comm, study, say=print, argv=None):
    """Run the planned runs not yet in ``results.jsonl``; write the CSV, report and plots.

    Collective: every rank takes part in every run; rank 0 alone reads and writes the results
    and prints (``say`` is called on rank 0 only).  The caller has checked the study directory
    (:func:`sphpoisson.outdir.check_out_dir`, kind ``"study"``) and holds its lock
    (:class:`sphpoisson.outdir.OutputLock`); the directory gets the study marker.

    Returns
    -------
    dict
        ``total``, ``done`` (run now), ``skipped`` (found finished), ``records`` (sweep order),
        ``out_dir``.
    """
    from .. import pipeline
    from ..outdir import marker_kind, remove_stale, write_marker
    from ..resources import check_memory, host_memory
    from ..solver import check_options
    rank = comm.Get_rank()
    memory = host_memory(comm)
    out = study.out_dir
    results_path = os.path.join(out, "results.jsonl")
    if rank == 0:
        os.makedirs(os.path.join(out, "runs"), exist_ok=True)
        if marker_kind(out) != "study":
            write_marker(out, "study")
        # Staging directories of a run that was killed mid-way: that run is redone from scratch.
        remove_stale(os.path.join(out, "runs"))
        previous = {r["key"]: r for r in read_results(results_path) if r.get("study") == study.fingerprint}
    else:
        previous = None
    previous = comm.bcast(previous, root=0)
    todo = [r for r in study.runs if r["key"] not in previous]
    total = len(study.runs)
    if rank == 0:
        say(f"study '{study.name}': {total} run(s), {total - len(todo)} already finished, {len(todo)} to run "
            f"on {comm.Get_size()} rank(s); results in {results_path}")
    records = dict(previous)
    spent, done = 0.0, 0
    cases = [study._resolved(run["overrides"]) for run in todo]
    same_set = SameSet(comm, argv)
    for k, run in enumerate(todo):
        if k and run["repeat"] != todo[k - 1]["repeat"]:
            same_set.close()                  # a repeat builds its particle sets again: it is timed whole
        t0 = time.perf_counter()
        case, message = cases[k]
        if case is None:
            rec = _record(study, run, "invalid", message=message)
        else:
            following = cases[k + 1][0] if k + 1 < len(todo) and todo[k + 1]["repeat"] == run["repeat"] else None
            try:
                check_options(case)
                check_memory(case, memory, comm.Get_size())
                summary = same_set.run(case, following, os.path.join(out, "runs", str(run["index"])), t0)
            except CaseError as exc:          # raised on every rank alike (errors.agreed)
                rec = _record(study, run, "invalid", case=case, message=str(exc))
            except SphPoissonError as exc:
                rec = _record(study, run, "failed", case=case, message=str(exc))
            else:
                ksp = summary.get("ksp", {})
                ok = ksp.get("converged", True)
                reason = "" if ok else (f"{ksp.get('reason_name')} (reason {ksp.get('reason')}) after "
                                        f"{ksp.get('iterations')} iterations")
                rec = _record(study, run, "ok" if ok else "diverged", case=case, summary=summary, message=reason)
        elapsed = time.perf_counter() - t0
        spent += elapsed
        done += 1
        records[run["key"]] = rec
        if rank == 0:
            append_result(results_path, rec)
            k = total - len(todo) + done
            eta = spent / done * (len(todo) - done)
            err = f"error={rec['error']['l2']:.3e}" if "error" in rec else f"{rec['status'].upper()}: {rec['message']}"
            say(f"[{k}/{total}] {_describe(run)} {err} time={elapsed:.2f}s ETA {eta:.0f}s")
    same_set.close()
    ordered = [records[r["key"]] for r in study.runs]
    if rank == 0:
        write_csv(os.path.join(out, "results.csv"), study, ordered)
        # Plots first: the report links the images it finds.
        if study.plots:
            from .plots import write_plots
            write_plots(study, ordered)
        if study.report:
            from .report import write_report
            launch = f"mpirun -n {comm.Get_size()} " if comm.Get_size() > 1 else ""
            write_report(study, ordered, command=launch + " ".join(argv) if argv else None)
        say(f"study '{study.name}': ran {done} run(s), skipped {total - len(todo)} finished, {total} in all; "
            f"{sum(r['status'] == 'ok' for r in ordered)} ok, {sum(r['status'] == 'invalid' for r in ordered)} "
            f"invalid, {sum(r['status'] == 'diverged' for r in ordered)} diverged; table {out}/results.csv")
    comm.Barrier()
    return {"total": total, "done": done, "skipped": total - len(todo), "records": ordered, "out_dir": out}


# --------------------------------------------------------------------------------------------
# The table
# --------------------------------------------------------------------------------------------


def csv_columns(study):
    """Column names of ``results.csv``: varied keys, seed (and repeat, with repeats), status, errors,
    iterations, nnz, timings, memory."""
    return (["index"] + study.varied + ["seed"] + (["repeat"] if study.repeats > 1 else [])
            + ["status", "message", "n_particles", "dx", "error.l2", "error.linf", "ksp.iterations", "nnz"]
            + [f"time.{s}" for s in STAGE_COLUMNS] + ["memory.bytes_per_unknown"])


def _cell(v):
    if v is None:
        return ""
    if isinstance(v, float):
        return repr(v) if math.isfinite(v) else str(v)
    if isinstance(v, (list, dict, bool)):
        return json.dumps(v)
    return str(v)


def row_of(study, rec):
    """The CSV row (a dict of column -> text) of one record."""
    values = rec["values"]
    case = rec.get("case", {})
    row = {"index": rec["index"]}
    for k in study.varied:
        row[k] = values.get(k, case.get(k, "sph" if k == "method" else None))
    timings = rec.get("timings", {})
    if study.repeats > 1:
        row["repeat"] = rec.get("repeat", 0)
    row.update({"seed": rec["seed"], "status": rec["status"], "message": rec.get("message", ""),
                "n_particles": rec.get("n_particles"), "dx": rec.get("dx"),
                "error.l2": rec.get("error", {}).get("l2"), "error.linf": rec.get("error", {}).get("linf"),
                "ksp.iterations": rec.get("ksp", {}).get("iterations"), "nnz": rec.get("nnz"),
                **{f"time.{s}": timings.get(s) for s in STAGE_COLUMNS},
                "memory.bytes_per_unknown": rec.get("memory", {}).get("bytes_per_unknown")})
    return {k: _cell(v) for k, v in row.items()}


def write_csv(path, study, records):
    """Write ``results.csv`` in sweep order (rank 0)."""
    from ..output import atomic_write_text
    import io
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=csv_columns(study), lineterminator="\n")
    w.writeheader()
    for rec in records:
        w.writerow(row_of(study, rec))
    atomic_write_text(path, buf.getvalue())
