"""Studies: sweeps of a base case over lists of values, resumable, with a table of results.

``mpirun -n N sphpoisson study STUDY.toml [--out DIR]``.  A study file::

    name = "h_over_dx"                 # optional (default: the file's stem)
    description = "..."                # optional, printed at the top of the report
    metric = "operators.gminus"        # optional: the error the report uses (default "error", the
                                       # solve's); "operators.<name>" for task = "operators" cases
    [base]
    case = "../poisson2d.toml"         # relative to the study file
    set = { "particles.n" = [16, 16], "solver.rtol" = 1e-10 }   # optional overrides
    [sweep]
    mode = "product"                   # or "zip" (lists of equal length, taken together)
    values = { "sph.h_over_dx" = [1.2, 1.5, 2.0], "particles.n" = [[16, 16], [32, 32]] }
    seeds = [1, 2, 3]                  # optional: particles.seed, repeated for random sets only
    reference = true                   # optional: one method = "fd" solve per distinct particles.n
                                       # (true: the base case's fd.order; [2, 4, 6]: one per order)
    [output]
    dir = "out/studies/h_over_dx"      # --out DIR overrides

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

import copy
import csv
import hashlib
import itertools
import json
import math
import os
import time

from ..errors import CaseError, SphPoissonError

TOP_KEYS = {"name", "description", "metric", "base", "sweep", "output", "report"}
BASE_KEYS = {"case", "set"}
SWEEP_KEYS = {"mode", "values", "seeds", "reference"}
OUTPUT_KEYS = {"dir", "plots", "report"}
#: Stages of the SPH and FD pipelines, in the order of the CSV columns.
STAGE_COLUMNS = ("grid", "particles", "partition", "halo", "boundary", "neighbours", "assembly", "ksp_setup",
                 "ksp_solve", "errors", "consistency", "output", "total")
#: Resolved case keys recorded with every run (the report groups by them even when not varied).
CASE_COLUMNS = ("method", "domain.dim", "particles.n", "particles.distribution", "particles.eta", "particles.seed",
                "sph.kernel", "sph.h_over_dx", "sph.laplacian", "sph.neighbour_search", "boundary.method", "fd.order")


def canonical(obj):
    """Canonical JSON text of ``obj`` (sorted keys, no spaces): the key of a run."""
    return json.dumps(obj, sort_keys=True, separators=(",", ":"))


def _flatten_keys(table, where, schema):
    """Dotted keys of a (possibly nested) TOML table; a nested table stops at a case key."""
    flat = {}
    for k, v in table.items():
        key = f"{where}{k}" if where else k
        if isinstance(v, dict) and key not in schema:
            flat.update(_flatten_keys(v, key + ".", schema))
        else:
            flat[key] = v
    return flat


def _check_case_key(where, key, schema):
    if key not in schema:
        import difflib
        hint = difflib.get_close_matches(key, list(schema), n=1, cutoff=0.6)
        raise CaseError(f"{where}.{key}: unknown case key" + (f" (did you mean {hint[0]!r}?)" if hint else ""))


def _require_table(key, v):
    if not isinstance(v, dict):
        raise CaseError(f"{key}: expected a table, got {type(v).__name__} {v!r}")


def _unknown_keys(where, table, allowed):
    for k in table:
        if k not in allowed:
            raise CaseError(f"{where + '.' if where else ''}{k}: unknown study key "
                            f"(expected one of {', '.join(sorted(allowed))})")


class Study:
    """A validated study: its base case, the planned runs and where results go.

    Parameters
    ----------
    path : str
        The study file (TOML).
    out_dir : str, optional
        Overrides ``output.dir`` (default ``out/studies/<name>``).

    Raises
    ------
    CaseError
        Naming the study key at fault; also when the base case itself is invalid.
    """

    def __init__(self, path, out_dir=None):
        from ..case import SCHEMA, anchor_paths, apply_overrides, read_toml, resolve
        raw = read_toml(path)
        self.path = path
        _unknown_keys("", raw, TOP_KEYS)
        stem = os.path.splitext(os.path.basename(path))[0]
        self.name = raw.get("name", stem)
        if not isinstance(self.name, str) or not self.name.strip():
            raise CaseError(f"name: expected a non-empty string, got {self.name!r}")
        self.description = raw.get("description", "")
        if not isinstance(self.description, str):
            raise CaseError("description: expected a string")
        self.metric = raw.get("metric", "error")
        from .. import operators as _operators
        allowed = ["error"] + [f"operators.{n}" for n in _operators.names()]
        if self.metric not in allowed:
            import difflib
            hint = difflib.get_close_matches(str(self.metric), allowed, n=1)
            raise CaseError(f"metric: unknown {self.metric!r}" + (f" (did you mean {hint[0]!r}?)" if hint else "")
                            + "; use \"error\" (a solve) or \"operators.<name>\" (task = \"operators\")")
        base = raw.get("base")
        if base is None:
            raise CaseError("base: is required (a table with base.case = \"path/to/case.toml\")")
        _require_table("base", base)
        _unknown_keys("base", base, BASE_KEYS)
        if not isinstance(base.get("case"), str) or not base["case"].strip():
            raise CaseError("base.case: is required: the path of the base case file, relative to the study file")
        self.case_path = os.path.normpath(os.path.join(os.path.dirname(os.path.abspath(path)), base["case"]))
        if not os.path.isfile(self.case_path):
            raise CaseError(f"base.case: no such case file {self.case_path!r}")
        sets = base.get("set", {})
        _require_table("base.set", sets)
        self.base_set = _flatten_keys(sets, "", SCHEMA)
        for k in self.base_set:
            _check_case_key("base.set", k, SCHEMA)

        sweep = raw.get("sweep")
        if sweep is None:
            raise CaseError("sweep: is required (a table with sweep.values)")
        _require_table("sweep", sweep)
        _unknown_keys("sweep", sweep, SWEEP_KEYS)
        self.mode = sweep.get("mode", "product")
        if self.mode not in ("product", "zip"):
            raise CaseError(f"sweep.mode: expected \"product\" or \"zip\", got {self.mode!r}")
        values = sweep.get("values")
        if values is None:
            raise CaseError("sweep.values: is required (a table of case key -> list of values)")
        _require_table("sweep.values", values)
        self.values = _flatten_keys(values, "", SCHEMA)
        if not self.values:
            raise CaseError("sweep.values: needs at least one key")
        for k, v in self.values.items():
            _check_case_key("sweep.values", k, SCHEMA)
            if not isinstance(v, list) or not v:
                raise CaseError(f"sweep.values.{k}: expected a non-empty list of values, got {v!r}")
            if k in ("name", "output.dir"):
                raise CaseError(f"sweep.values.{k}: is set by the study (each run writes DIR/runs/<index>)")
        if self.mode == "zip":
            lengths = {k: len(v) for k, v in self.values.items()}
            if len(set(lengths.values())) > 1:
                raise CaseError("sweep.values: mode = \"zip\" needs lists of equal length, got "
                                + ", ".join(f"{k}: {n}" for k, n in lengths.items()))
        self.seeds = sweep.get("seeds")
        if self.seeds is not None:
            if (not isinstance(self.seeds, list) or not self.seeds
                    or not all(isinstance(s, int) and not isinstance(s, bool) and s >= 0 for s in self.seeds)):
                raise CaseError(f"sweep.seeds: expected a non-empty list of integers >= 0, got {self.seeds!r}")
            if len(set(self.seeds)) != len(self.seeds):
                raise CaseError(f"sweep.seeds: repeated seed in {self.seeds!r}")
            if "particles.seed" in self.values:
                raise CaseError("sweep.seeds: particles.seed is also in sweep.values; give one of them")
        self.reference = sweep.get("reference", False)
        if isinstance(self.reference, list):
            from ..fd import ORDERS
            if not self.reference or any(isinstance(o, bool) or o not in ORDERS for o in self.reference) \
                    or len(set(self.reference)) != len(self.reference):
                raise CaseError(f"sweep.reference: expected true, false or a list of distinct FD orders "
                                f"({', '.join(map(str, ORDERS))}), got {self.reference!r}")
        elif not isinstance(self.reference, bool):
            raise CaseError(f"sweep.reference: expected true, false or a list of FD orders such as [2, 4, 6], "
                            f"got {self.reference!r}")

        out = raw.get("output", {})
        _require_table("output", out)
        _unknown_keys("output", out, OUTPUT_KEYS)
        self.out_dir = out_dir or out.get("dir") or os.path.join("out", "studies", self.name)
        if not isinstance(self.out_dir, str) or not self.out_dir.strip():
            raise CaseError("output.dir: expected a non-empty string")
        self.plots = out.get("plots", True)
        self.report = out.get("report", True)
        for k in ("plots", "report"):
            if not isinstance(getattr(self, k), bool):
                raise CaseError(f"output.{k}: expected true or false")

        # The base case must be valid by itself: otherwise every run would fail the same way.
        self.base_raw = anchor_paths(apply_overrides(read_toml(self.case_path), [("output.vtu", False)]
                                                     + list(self.base_set.items())),
                                     os.path.dirname(os.path.abspath(self.case_path)))
        try:
            base_case = resolve(self.base_raw, name=self.name)
        except CaseError as exc:
            raise CaseError(f"base: the base case {base['case']!r} with base.set is invalid: {exc}") from None
        if (base_case["task"] == "operators") != (self.metric != "error"):
            raise CaseError("metric: a study of task = \"operators\" cases needs metric = \"operators.<name>\", "
                            "and metric = \"operators.<name>\" needs them (base case task is "
                            f"{base_case['task']!r}, metric {self.metric!r})")
        if base_case["task"] == "solve" and not base_case["problem"]["exact"]:
            raise CaseError("base: a study measures errors: the base case needs problem.exact")
        base_case.pop("output")
        base_case.pop("name")
        # Results are reused only for the same base case (a changed study file never mixes them).
        self.fingerprint = hashlib.sha256(canonical(base_case).encode()).hexdigest()[:16]
        self.runs = self._plan()

    # ----------------------------------------------------------------------------------------
    def _combinations(self):
        keys = list(self.values)
        lists = [self.values[k] for k in keys]
        combos = itertools.product(*lists) if self.mode == "product" else zip(*lists)
        return [dict(zip(keys, c)) for c in combos]

    def _resolved(self, overrides):
        """The resolved case of a run, or ``(None, message)`` when it is invalid."""
        from ..case import anchor_paths, apply_overrides, resolve
        try:
            # A swept domain.file is relative to the base case file, as one in the base case is.
            raw = anchor_paths(apply_overrides(self.base_raw, list(overrides.items())),
                               os.path.dirname(os.path.abspath(self.case_path)))
            return resolve(raw, name=self.name), None
        except CaseError as exc:
            return None, str(exc)

    def _plan(self):
        """The runs in sweep order: dicts with ``index``, ``key``, ``values``, ``seed``, ``overrides``."""
        runs, seen = [], set()
        ns = []

        def add(values, seed, overrides):
            key = canonical({"values": values, "seed": seed})
            if key in seen:
                raise CaseError(f"sweep.values: the run {canonical(values)} (seed {seed}) appears twice")
            seen.add(key)
            runs.append({"index": len(runs), "key": key, "values": values, "seed": seed, "overrides": overrides})

        for values in self._combinations():
            case, _ = self._resolved(values)
            random = case is not None and case["particles"]["distribution"] != "uniform"
            seeds = self.seeds if (self.seeds and random) else [None]
            for seed in seeds:
                over = dict(values) if seed is None else {**values, "particles.seed": seed}
                add(values, seed, over)
            if case is not None and case["particles"]["n"] not in ns:
                ns.append(case["particles"]["n"])
        if self.reference:
            if not ns:
                raise CaseError("sweep.reference: no valid run to take particles.n from")
            fd = {"method": "fd", "particles.distribution": "uniform", "particles.eta": 0.0}
            for n in ns:
                if self.reference is True:
                    add({"method": "fd", "particles.n": n}, None, {**fd, "particles.n": n})
                    continue
                for order in self.reference:
                    values = {"method": "fd", "fd.order": order, "particles.n": n}
                    add(values, None, {**fd, **values})
        return runs

    @property
    def varied(self):
        """The varied keys, in the order of the study file (``method`` last, when FD runs exist)."""
        return list(self.values) + (["method"] if self.reference and "method" not in self.values else [])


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
           "seed": run["seed"], "status": status, "message": message}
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
    return " ".join(parts)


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
    for run in todo:
        t0 = time.perf_counter()
        case, message = study._resolved(run["overrides"])
        if case is None:
            rec = _record(study, run, "invalid", message=message)
        else:
            try:
                check_options(case)
                check_memory(case, memory, comm.Get_size())
                summary = pipeline.run(comm, case, out_dir=os.path.join(out, "runs", str(run["index"])),
                                       argv=argv, t_start=t0)
            except CaseError as exc:          # raised on every rank alike (pipeline._guard)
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
    """Column names of ``results.csv``: varied keys, status, errors, iterations, nnz, timings, memory."""
    return (["index"] + study.varied + ["seed", "status", "message", "n_particles", "dx", "error.l2", "error.linf",
                                        "ksp.iterations", "nnz"]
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


def load_records(study):
    """The records of a finished study directory, in sweep order (missing runs left out)."""
    got = {r["key"]: r for r in read_results(os.path.join(study.out_dir, "results.jsonl"))
           if r.get("study") == study.fingerprint}
    return [got[r["key"]] for r in study.runs if r["key"] in got]


def copy_base(study):
    """The base raw case (a deep copy), for tools that want to rebuild a run's case."""
    return copy.deepcopy(study.base_raw)
