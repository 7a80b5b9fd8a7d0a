"""The Markdown report of a study: error tables, convergence orders, error floors, findings.

The analysis functions (:func:`points`, :func:`convergence`, :func:`findings`) are shared with
:mod:`sphpoisson.studies.plots`.  Errors are the relative L2 norms of the runs; runs that differ only in
their seed are one *configuration*: its error is the mean over seeds (the worst for the findings)
and its time the mean total wall time.
"""

import json
import os

import numpy as np

#: Short names of the keys the reference study tabulated against.
LABELS = {"particles.n": "N", "sph.h_over_dx": "h/dx", "particles.eta": "eta", "sph.kernel": "kernel",
          "sph.laplacian": "laplacian", "boundary.method": "boundary", "particles.distribution": "distribution",
          "method": "method", "fd.order": "FD order", "sph.neighbour_search": "search"}
TARGETS = (1e-1, 1e-2, 1e-3, 1e-4, 1e-5)
#: A series whose last observed order is below this has reached its error floor.
FLOOR_ORDER = 0.3


def label(key):
    return LABELS.get(key, key)


def fmt_value(key, v):
    """A value as the tables print it (``particles.n`` as its count per axis, N)."""
    if key == "particles.n":
        n = v if isinstance(v, list) else [v]
        return str(n[0]) if len(set(n)) == 1 else "x".join(map(str, n))
    if isinstance(v, float):
        return f"{v:g}"
    return str(v)


def _sortable(v):
    if isinstance(v, list):
        return (1, tuple(v))
    if isinstance(v, (int, float)) and not isinstance(v, bool):
        return (0, float(v))
    return (2, str(v))


def points(study, records):
    """One point per configuration (seeds merged), in sweep order.

    Returns
    -------
    list of dict
        ``values`` (varied key -> value, ``method`` included), ``method``, ``status``, ``message``,
        ``N`` (particles per side), ``dx``, ``error`` (mean L2 over seeds), ``worst`` (max),
        ``linf``, ``iterations`` (mean), ``time`` (mean total seconds), ``seeds``.
    """
    groups = {}
    for rec in records:
        values = dict(rec["values"])
        values.setdefault("method", rec.get("case", {}).get("method", "sph"))
        key = json.dumps(values, sort_keys=True)
        groups.setdefault(key, (values, []))[1].append(rec)
    out = []
    for values, recs in groups.values():
        ok = [r for r in recs if r["status"] == "ok"]
        bad = [r for r in recs if r["status"] != "ok"]
        n = (recs[0].get("case") or {}).get("particles.n") or values.get("particles.n")
        p = {"values": values, "method": values["method"], "seeds": [r["seed"] for r in recs],
             "status": "ok" if ok and not bad else (bad[0]["status"] if not ok else "partial"),
             "message": bad[0].get("message", "") if bad else "",
             "N": (n[0] if isinstance(n, list) else n)}
        if ok:
            e = np.array([r["error"]["l2"] for r in ok])
            p.update({"dx": ok[0]["dx"], "error": float(e.mean()), "worst": float(e.max()),
                      "linf": float(np.mean([r["error"]["linf"] for r in ok])),
                      "iterations": float(np.mean([r["ksp"].get("iterations") or 0 for r in ok])),
                      "time": float(np.mean([r["timings"]["total"] for r in ok])),
                      "nnz": ok[0].get("nnz"), "n_particles": ok[0].get("n_particles")})
        out.append(p)
    return out


def series_of(pts, keys, along):
    """Group points by the values of ``keys`` other than ``along``; returns {label: [points]}."""
    others = [k for k in keys if k != along]
    groups = {}
    for p in pts:
        if along not in p["values"] and not (along == "particles.n" and p["method"] == "fd"):
            continue
        name = ", ".join(f"{label(k)}={fmt_value(k, p['values'][k])}" for k in others
                         if k in p["values"] and k != "method")
        if p["method"] == "fd":
            name = fd_label(p)
        groups.setdefault(name or "all", []).append(p)
    return groups


def fd_label(p):
    """The series name of an FD reference point: by order when the study sweeps FD orders."""
    order = p["values"].get("fd.order")
    return "FD reference" if order is None else f"FD order {order}"


#: A series whose error climbs above this multiple of the best error it had reached at a
#: coarser N is not monotone (smaller rises are the noise of a series at its floor).
RISE_FACTOR = 1.5


def non_monotone(c):
    """Whether a series' error rises, as N grows, above :data:`RISE_FACTOR` times its best so far.

    A falling-then-rising error is not convergence: on the lattice it is typically an error
    cancellation at one resolution (the plain Laplacians' lattice error changes sign with h/dx),
    and a target it "reaches" there is not reached by refining.
    """
    err = c["error"]                                   # in the order of increasing N
    return any(e > RISE_FACTOR * min(err[:k]) for k, e in enumerate(err) if k)


def observed_orders(dx, err):
    """Pairwise and least-squares orders of ``err`` against ``1/dx``, and the floor.

    Returns
    -------
    dict
        ``pairwise`` (list), ``order`` (least-squares slope of log err vs log 1/dx over all points),
        ``order_to_floor`` (the same over the points before the series stalls), ``floor`` (the
        error at the finest resolution when the last pairwise order is below
        :data:`FLOOR_ORDER`, else None).
    """
    dx, err = np.asarray(dx, float), np.asarray(err, float)
    o = np.argsort(-dx)
    dx, err = dx[o], err[o]
    logx, loge = np.log(1.0 / dx), np.log(err)
    pair = list(np.diff(loge) / np.diff(logx) * -1.0)
    order = float(-np.polyfit(logx, loge, 1)[0])
    # Before the floor: drop trailing points reached with an order below the threshold.
    m = len(dx)
    while m > 2 and pair[m - 2] < FLOOR_ORDER:
        m -= 1
    to_floor = float(-np.polyfit(logx[:m], loge[:m], 1)[0])
    floor = float(err[-1]) if pair and pair[-1] < FLOOR_ORDER else None
    return {"dx": dx.tolist(), "error": err.tolist(), "pairwise": [float(v) for v in pair], "order": order,
            "order_to_floor": to_floor, "floor": floor}


def convergence(study, pts):
    """Observed orders per series when the resolution is swept: {series label: observed_orders}."""
    keys = study.varied
    if "particles.n" not in keys:
        return {}
    out = {}
    for name, ps in series_of(pts, keys, "particles.n").items():
        ok = [p for p in ps if p["status"] == "ok" and p["error"] > 0]
        if len({p["dx"] for p in ok}) >= 2:
            out[name] = {**observed_orders([p["dx"] for p in ok], [p["error"] for p in ok]),
                         "N": [p["N"] for p in sorted(ok, key=lambda p: -p["dx"])]}
    return out


def flagged_series(study, pts):
    """Labels of the series whose error is not monotone in N (see :func:`non_monotone`)."""
    return sorted(name for name, c in convergence(study, pts).items() if non_monotone(c))


def findings(pts, skip=()):
    """For each error target, the cheapest configuration (smallest mean wall time) that reaches it.

    A configuration reaches a target when its worst error over seeds is at or below it.  Points
    in ``skip`` (indices into ``pts``: the members of non-monotone series) are left out.
    Returns a list of ``(target, point or None, cheapest FD point or None)``: the point is the
    cheapest SPH configuration when the study has SPH runs (the FD reference is what it is
    compared with, not a candidate), and the FD point the cheapest reference run (any order)
    that reaches the target.
    """
    ok = [p for i, p in enumerate(pts) if p["status"] == "ok" and i not in skip]
    candidates = [p for p in ok if p["method"] != "fd"] or ok
    out = []
    for t in TARGETS:
        hits = [p for p in candidates if p["worst"] <= t]
        fd = [p for p in ok if p["method"] == "fd" and p["worst"] <= t]
        out.append((t, min(hits, key=lambda p: p["time"]) if hits else None,
                    min(fd, key=lambda p: p["time"]) if fd else None))
    return out


def skipped_points(study, pts):
    """Indices of the points in non-monotone series (left out of the findings)."""
    flagged = set(flagged_series(study, pts))
    if not flagged:
        return set()
    series = series_of(pts, study.varied, "particles.n")
    members = {id(p) for name in flagged for p in series.get(name, [])}
    return {i for i, p in enumerate(pts) if id(p) in members}


def describe(p):
    return ", ".join(f"{label(k)} = {fmt_value(k, v)}" for k, v in p["values"].items()) + (
        f" (seeds {', '.join(map(str, p['seeds']))})" if p["seeds"] and p["seeds"][0] is not None else "")


def _cell(p):
    if p is None:
        return "–"
    if p["status"] == "ok":
        return f"{p['error']:.2e}"
    if p["status"] == "partial":
        return f"{p['error']:.2e}*"
    return p["status"]


def _table(header, rows):
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return lines


def error_tables(study, pts):
    """Markdown tables of error against each varied key (rows: the other keys' combinations).

    Columns are matched by the printed value, so ``particles.n = 16`` and the FD reference's
    resolved ``[16, 16]`` share the column N = 16.
    """
    keys = [k for k in study.varied if k != "method"]
    sph = [p for p in pts if p["method"] != "fd"]
    lines = []
    for along in keys:
        xs = sorted({json.dumps(p["values"][along]) for p in sph}, key=lambda s: _sortable(json.loads(s)))
        cols = list(dict.fromkeys(fmt_value(along, json.loads(x)) for x in xs))
        others = [k for k in keys if k != along]
        rows = {}
        for p in sph:
            name = tuple(fmt_value(k, p["values"][k]) for k in others)
            rows.setdefault(name, {})[fmt_value(along, p["values"][along])] = p
        if along == "particles.n":
            fd = {fmt_value(along, p["values"]["particles.n"]): p for p in pts if p["method"] == "fd"}
            if fd:
                rows[("FD reference",) + ("",) * max(len(others) - 1, 0)] = fd
        lines += ["", f"### Error against {label(along)}", ""]
        header = [label(k) for k in others] or ["series"]
        body = [list(name or ("all",)) + [_cell(cells.get(c)) for c in cols] for name, cells in rows.items()]
        lines += _table(header + [f"{label(along)} = {c}" for c in cols], body)
    return lines


def stability_tables(study, pts):
    """Error and iterations over (eta, h/dx), one pair of tables per combination of the other keys."""
    keys = study.varied
    if not {"particles.eta", "sph.h_over_dx"} <= set(keys):
        return []
    others = [k for k in keys if k not in ("particles.eta", "sph.h_over_dx", "method")]
    sph = [p for p in pts if p["method"] != "fd"]
    etas = sorted({p["values"]["particles.eta"] for p in sph})
    hs = sorted({p["values"]["sph.h_over_dx"] for p in sph})
    groups = {}
    for p in sph:
        groups.setdefault(tuple(fmt_value(k, p["values"][k]) for k in others), {})[
            (p["values"]["particles.eta"], p["values"]["sph.h_over_dx"])] = p
    lines = ["", "## Stability map over (eta, h/dx)", ""]
    for name, cells in groups.items():
        title = ", ".join(f"{label(k)} = {v}" for k, v in zip(others, name))
        for what, fmt in (("error", _cell), ("iterations",
                                             lambda p: "–" if p is None or "iterations" not in p
                                             else f"{p['iterations']:.0f}")):
            lines += [f"{what}{' (' + title + ')' if title else ''}:", ""]
            lines += _table(["eta \\ h/dx"] + [f"{h:g}" for h in hs],
                            [[f"{e:g}"] + [fmt(cells.get((e, h))) for h in hs] for e in etas])
            lines.append("")
    return lines


def report_text(study, records, command=None):
    """The report as Markdown text."""
    pts = points(study, records)
    conv = convergence(study, pts)
    n_ok = sum(r["status"] == "ok" for r in records)
    bad = [r for r in records if r["status"] != "ok"]
    cmd = command or f"mpirun -n 2 sphpoisson study {study.path} --out {study.out_dir}"
    lines = [f"# Study: {study.name}", "", f"Regenerate: `{cmd}`", "",
             "(finished runs in the directory's results.jsonl are reused: delete it to measure again)", ""]
    if study.description:
        lines += [study.description.strip(), ""]
    base = ", ".join(f"{k} = {json.dumps(v)}" for k, v in study.base_set.items())
    lines += [f"Base case `{os.path.relpath(study.case_path)}`" + (f" with {base}" if base else "") + "; "
              f"sweep ({study.mode}) over " + ", ".join(f"{label(k)} ({len(v)})" for k, v in study.values.items())
              + (f", seeds {study.seeds}" if study.seeds else "")
              + (", with the finite-difference reference" if study.reference else "") + ".",
              "", f"{len(records)} runs: {n_ok} ok"
              + "".join(f", {sum(r['status'] == s for r in bad)} {s}" for s in sorted({r['status'] for r in bad}))
              + ".",
              "", "Errors are relative L2 norms against the exact solution (mean over seeds).  "
              "Peak memory is the process high-water mark, so within one study it only grows.", ""]
    lines += ["## Errors"] + error_tables(study, pts)
    if conv:
        lines += ["", "## Observed convergence orders", "",
                  "Order: least-squares slope of log(error) against log(1/dx); 'to floor': the same over "
                  f"the points before the series stalls; floor: the error reached when the last order is "
                  f"below {FLOOR_ORDER}.", ""]
        rows = []
        for name, c in conv.items():
            rows.append([name, " → ".join(str(n) for n in c["N"]), " → ".join(f"{e:.2e}" for e in c["error"]),
                         ", ".join(f"{o:.2f}" for o in c["pairwise"]), f"{c['order']:.2f}",
                         f"{c['order_to_floor']:.2f}", "–" if c["floor"] is None else f"{c['floor']:.2e}"])
        lines += _table(["series", "N", "error", "pairwise orders", "order", "order to floor", "floor"], rows)
        rising = [name for name, c in conv.items() if non_monotone(c)]
        if rising:
            lines += ["", "Not monotone in N (the error climbs above "
                      f"{RISE_FACTOR:g} times the best it had reached at a coarser N, so its orders are "
                      "not convergence): " + "; ".join(f"**{name}**" for name in rising) + "."]
    lines += stability_tables(study, pts)
    flagged = flagged_series(study, pts) if conv else []
    skip = skipped_points(study, pts) if conv else set()
    lines += ["", "## Findings", "",
              "The cheapest measured configuration (smallest mean total wall time on "
              f"{_ranks(records)} rank(s)) whose error is at or below each target for every seed, and the "
              "cheapest finite-difference reference run (any order) that reaches it on the same ranks; "
              "the last column is how many times longer the configuration takes than that FD solve:", ""]
    rows = []
    for t, p, fd in findings(pts, skip):
        ratio = "" if p is None or fd is None or fd["time"] <= 0 else f"{p['time'] / fd['time']:.2f}"
        rows.append([f"{t:.0e}", "not reached" if p is None else describe(p),
                     "" if p is None else f"{p['worst']:.2e}", "" if p is None else f"{p['time']:.3f}",
                     "not reached" if fd is None else f"{fd_label(fd)}, N = {fd['N']} ({fd['time']:.3f} s)",
                     ratio])
    lines += _table(["target", "configuration", "error", "time [s]", "cheapest FD", "time / FD time"], rows)
    if flagged:
        lines += ["", "Left out of the findings: series whose error is not monotone in N (it rises above "
                  f"{RISE_FACTOR:g} times the best error it had reached at a coarser N; on the lattice typically "
                  "an error cancellation at one resolution, not convergence): "
                  + "; ".join(f"**{name}**" for name in flagged) + "."]
    if bad:
        lines += ["", "## Runs that did not succeed", ""]
        lines += _table(["index", "values", "status", "message"],
                        [[str(r["index"]), json.dumps(r["values"]) + ("" if r["seed"] is None else f" seed {r['seed']}"),
                          r["status"], r.get("message", "").replace("|", "\\|")] for r in bad])
    plots = [f for f in sorted(os.listdir(study.out_dir)) if f.endswith(".png")] if os.path.isdir(study.out_dir) else []
    if plots:
        lines += ["", "## Plots", ""] + [f"![{f}]({f})" for f in plots]
    return "\n".join(lines) + "\n"


def _ranks(records):
    ranks = {r["ranks"] for r in records if "ranks" in r}
    return "/".join(map(str, sorted(ranks))) or "?"


def write_report(study, records, argv=None, command=None):
    """Write ``report.md`` and ``analysis.json`` (the orders and findings) in the study directory."""
    from ..output import atomic_write_json, atomic_write_text
    if command is None and argv:
        command = " ".join(argv)
    atomic_write_text(os.path.join(study.out_dir, "report.md"), report_text(study, records, command))
    pts = points(study, records)
    atomic_write_json(os.path.join(study.out_dir, "analysis.json"),
                      {"convergence": convergence(study, pts),
                       "non_monotone": flagged_series(study, pts),
                      "findings": [{"target": t, "values": None if p is None else p["values"],
                                    "error": None if p is None else p["worst"],
                                    "time": None if p is None else p["time"],
                                    "fd": None if fd is None else {"values": fd["values"], "time": fd["time"],
                                                                   "error": fd["worst"]}}
                                   for t, p, fd in findings(pts, skipped_points(study, pts))]})
