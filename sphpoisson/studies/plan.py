"""Studies: the plan of a sweep, validated before any run.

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
                                       # (chaotic, or perturbed with eta > 0: eta = 0 is the lattice)
    repeats = 3                        # optional (default 1): every run this many times, the whole
                                       # sweep once per repeat; the report takes each run's median time
    reference = true                   # optional: one method = "fd" solve per distinct particles.n
                                       # (true: the base case's fd.order; [2, 4, 6]: one per order)
    [output]
    dir = "out/studies/h_over_dx"      # --out DIR overrides

:class:`Study` reads and checks such a file (every key, and the base case by itself) and lists
the runs in sweep order (:attr:`Study.runs`); running them is :func:`sphpoisson.studies.study.run_study`.
With ``repeats = R`` the runs are the sweep R times over, one repeat after the other (so that a
busy spell of a shared machine slows one repeat of many runs, not every repeat of one run); each
run records its ``repeat`` (0 to R - 1).
"""

import hashlib
import itertools
import json
import os

from ..errors import CaseError

TOP_KEYS = {"name", "description", "metric", "base", "sweep", "output", "report"}
BASE_KEYS = {"case", "set"}
SWEEP_KEYS = {"mode", "values", "seeds", "reference", "repeats"}
#: The most repeats a sweep takes (a bound against a mistyped count, each repeat being the whole sweep).
MAX_REPEATS = 20
OUTPUT_KEYS = {"dir", "plots", "report"}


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


def is_random(particles):
    """Whether a resolved ``particles`` table's set depends on its seed: a chaotic set, or a
    perturbed one of positive amplitude (``eta = 0`` moves no particle off the lattice)."""
    return particles["distribution"] == "chaotic" or (particles["distribution"] == "perturbed"
                                                      and particles["eta"] > 0)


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
        self.repeats = sweep.get("repeats", 1)
        if isinstance(self.repeats, bool) or not isinstance(self.repeats, int) or not 1 <= self.repeats <= MAX_REPEATS:
            raise CaseError(f"sweep.repeats: expected an integer from 1 to {MAX_REPEATS}, got {self.repeats!r}")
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
        """The runs in sweep order: dicts with ``index``, ``key``, ``values``, ``seed``, ``repeat``,
        ``overrides``; the sweep once per repeat."""
        runs, seen = [], set()
        ns = []

        def add(values, seed, overrides):
            key = canonical({"values": values, "seed": seed})
            if key in seen:
                raise CaseError(f"sweep.values: the run {canonical(values)} (seed {seed}) appears twice")
            seen.add(key)
            runs.append({"index": len(runs), "key": key, "values": values, "seed": seed, "repeat": 0,
                         "overrides": overrides})

        for values in self._combinations():
            case, _ = self._resolved(values)
            random = case is not None and is_random(case["particles"])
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
        first = list(runs)
        for repeat in range(1, self.repeats):
            # Repeat 0 keeps the key of a study without repeats: its results stay reusable.
            runs += [{**run, "index": len(first) * repeat + run["index"], "repeat": repeat,
                      "key": canonical({"values": run["values"], "seed": run["seed"], "repeat": repeat})}
                     for run in first]
        return runs

    @property
    def varied(self):
        """The varied keys, in the order of the study file (``method`` last, when FD runs exist)."""
        return list(self.values) + (["method"] if self.reference and "method" not in self.values else [])
