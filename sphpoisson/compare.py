"""``sphpoisson compare RUN_A RUN_B [...] [--field u] [--vtu PATH]``: runs side by side.

From each run's ``summary.json``: the case keys whose values differ, then the figures of the
speed-accuracy trade (unknowns, errors, iterations, time per stage, memory) with each run's
ratio to the first.  With ``--field`` and two runs on the same particles (same global ids and
positions, e.g. two Laplacians of one set), the difference ``B - A`` of that point array: its
relative L2 (volume-weighted over the unknowns, relative to A, as ``error.l2``) and Linf norms,
and a VTU file with both fields and the difference for ParaView.
"""

import json
import math
import os

import numpy as np

from .errors import CaseError


def load_summary(run_dir):
    """The ``summary.json`` of a run directory.  Not collective."""
    path = os.path.join(run_dir, "summary.json")
    try:
        with open(path) as f:
            return json.load(f)
    except FileNotFoundError:
        raise CaseError(f"RUN: {run_dir!r} holds no summary.json (not a sphpoisson run directory)") from None
    except (OSError, ValueError) as exc:
        raise CaseError(f"RUN: cannot read {path}: {exc}") from None


def _flatten(tree, prefix=""):
    out = {}
    for key, value in tree.items():
        name = f"{prefix}{key}"
        if isinstance(value, dict) and value:
            out.update(_flatten(value, name + "."))
        else:
            out[name] = value
    return out


def case_differences(summaries):
    """``{dotted key: [value per run]}`` for the case keys that are not the same in every run."""
    flat = [_flatten(s.get("case", {})) for s in summaries]
    keys = sorted(set().union(*flat))
    missing = object()
    rows = {}
    for key in keys:
        values = [f.get(key, missing) for f in flat]
        if any(v != values[0] for v in values[1:]):
            rows[key] = [None if v is missing else v for v in values]
    rows.pop("output.dir", None)        # always different, and the column headers say it
    return rows


def _get(summary, dotted):
    value = summary
    for part in dotted.split("."):
        if not isinstance(value, dict) or part not in value:
            return None
        value = value[part]
    return value


def metrics(summaries):
    """``[(label, [value per run], ratio?)]``: the figures compared, in table order."""
    stages = []
    for s in summaries:
        stages += [k for k in s.get("timings", {}) if k not in stages and k != "total"]
    rows = [("unknowns", "n_particles", False), ("ranks", "ranks", False),
            ("error L2", "error.l2", True), ("error Linf", "error.linf", True),
            ("iterations", "ksp.iterations", True), ("ksp reason", "ksp.reason_name", False),
            ("true residual", "ksp.true_residual_relative", True),
            *[(f"time {k} [s]", f"timings.{k}", True) for k in stages],
            ("time total [s]", "timings.total", True),
            ("memory [B/unknown]", "memory.bytes_per_unknown", True)]
    return [(label, [_get(s, key) for s in summaries], ratio) for label, key, ratio in rows
            if any(_get(s, key) is not None for s in summaries)]


def _cell(value):
    if value is None:
        return "-"
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return str(value)
    if isinstance(value, int):
        return str(value)
    return f"{value:.4g}" if math.isfinite(value) else str(value)


def _ratio(value, first):
    if not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in (value, first)):
        return "-"
    if first == 0:
        return "-" if value else "1"
    return f"{value / first:.4g}"


def table(run_dirs, summaries):
    """The comparison as Markdown-style table lines."""
    names = [os.path.basename(os.path.normpath(d)) or d for d in run_dirs]
    head = ["", *names, *[f"{n} / {names[0]}" for n in names[1:]]]
    lines = []

    def emit(rows):
        widths = [max(len(str(r[c])) for r in rows) for c in range(len(rows[0]))]
        for k, row in enumerate(rows):
            lines.append("| " + " | ".join(str(x).ljust(w) for x, w in zip(row, widths)) + " |")
            if k == 0:
                lines.append("|" + "|".join("-" * (w + 2) for w in widths) + "|")

    diff = case_differences(summaries)
    lines.append("case keys that differ:" if diff else "case keys that differ: none")
    if diff:
        emit([["key", *names]] + [[k, *(json.dumps(v) for v in vals)] for k, vals in diff.items()])
    lines.append("")
    rows = [head]
    for label, values, ratio in metrics(summaries):
        ratios = [_ratio(v, values[0]) if ratio else "" for v in values[1:]]
        rows.append([label, *(_cell(v) for v in values), *ratios])
    emit(rows)
    return lines


def _read_points(run_dir, field):
    from .output import read_pvtu
    path = os.path.join(run_dir, "solution.pvtu")
    if not os.path.isfile(path):
        raise CaseError(f"--field: {run_dir!r} holds no solution.pvtu (was it run with output.vtu = false?)")
    points, data = read_pvtu(path)
    if field not in data:
        raise CaseError(f"--field: no point array {field!r} in {path} (arrays: {', '.join(sorted(data))})")
    for need in ("global_id", "kind"):
        if need not in data:
            raise CaseError(f"--field: {path} has no {need!r} array to match the particles by")
    order = np.lexsort((data["global_id"], data["kind"]))
    return points[order], {k: v[order] for k, v in data.items()}


def field_difference(run_a, run_b, field):
    """The difference ``B - A`` of a point array of two runs on the same particles.

    Not collective.  Returns ``(points, arrays, norms)``; ``norms`` holds ``l2`` (relative,
    volume-weighted over the unknowns, as the runs' ``error.l2``), ``linf`` (max |B - A| / max
    |A| over the unknowns) and the largest distance between matched particles.

    Raises
    ------
    CaseError
        The runs are not on the same particles, or a file or the field is missing.
    """
    xa, a = _read_points(run_a, field)
    xb, b = _read_points(run_b, field)
    same = (len(xa) == len(xb) and np.array_equal(a["global_id"], b["global_id"])
            and np.array_equal(a["kind"], b["kind"]))
    scale = float(np.ptp(xa, axis=0).max()) if len(xa) else 1.0
    gap = float(np.abs(xa - xb).max()) if same and len(xa) else math.inf
    if not same or gap > 1e-9 * max(scale, 1e-300):
        raise CaseError(f"--field: {run_a!r} and {run_b!r} are not on the same particles "
                        f"({len(xa)} and {len(xb)} points; compare needs the same set: same particles.* "
                        "and boundary keys)")
    fa, fb = np.asarray(a[field], dtype=float), np.asarray(b[field], dtype=float)
    diff = fb - fa
    unknown = a["kind"] == 0
    vol = a["volume"][unknown] if "volume" in a else np.ones(int(unknown.sum()))
    d2, a2 = diff[unknown] ** 2, fa[unknown] ** 2
    if d2.ndim == 2:
        d2, a2 = d2.sum(axis=1), a2.sum(axis=1)
    denominator = float(np.sum(vol * a2))
    norms = {"l2": float(np.sqrt(np.sum(vol * d2) / denominator)) if denominator > 0 else float(np.sqrt(np.sum(vol * d2))),
             "linf": float(np.sqrt(d2.max(initial=0.0)) / max(np.sqrt(a2.max(initial=0.0)), 1e-300)),
             "relative": denominator > 0, "max_position_gap": gap}
    arrays = {f"{field}_a": fa, f"{field}_b": fb, f"{field}_difference": diff,
              "kind": a["kind"].astype(np.int32), "global_id": a["global_id"].astype(np.int64)}
    return xa, arrays, norms


def write_vtu(path, points, arrays):
    """One VTU file of the matched particles (vertex cells, VTK's writer as for a run's pieces,
    zlib-compressed), written atomically.  Not collective."""
    from .output import atomic_write, prepare_piece, write_piece
    directory = os.path.dirname(os.path.abspath(path))
    if not os.path.isdir(directory):
        raise CaseError(f"--vtu: the directory {directory!r} does not exist")
    points, arrays, _ = prepare_piece(os.path.basename(path), points, arrays)
    atomic_write(path, lambda tmp: write_piece(tmp, points, arrays, "zlib"))
    return path


def compare(run_dirs, field=None, vtu=None):
    """The lines ``sphpoisson compare`` prints (and the VTU it writes with ``field``).

    Not collective (rank 0 compares).
    """
    if len(run_dirs) < 2:
        raise CaseError("RUN: compare needs at least two run directories")
    summaries = [load_summary(d) for d in run_dirs]
    lines = table(run_dirs, summaries)
    if field is not None:
        if len(run_dirs) != 2:
            raise CaseError("--field: compares the fields of exactly two runs")
        points, arrays, norms = field_difference(run_dirs[0], run_dirs[1], field)
        path = vtu or f"{field}_difference.vtu"
        write_vtu(path, points, arrays)
        kind = "relative" if norms["relative"] else "absolute"
        lines += ["", f"{field}: B - A over {int(np.sum(arrays['kind'] == 0))} unknowns ({kind}): "
                  f"L2 {norms['l2']:.3e}  Linf {norms['linf']:.3e}", f"wrote {path}"]
    return lines
