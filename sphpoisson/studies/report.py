"""The Markdown report of a study: error tables, convergence orders, error floors, the spread over
seeds, the cost of each series at each target error and the findings drawn from it.

The analysis functions (:func:`points`, :func:`convergence`, :func:`cost_at`, :func:`findings`) are
shared with :mod:`sphpoisson.studies.plots`.  Errors are the relative L2 norms of the runs; runs that
differ only in their seed (and repeat) are one *configuration*: its error is the mean over seeds (the
worst for the costs and findings) and its time the mean over seeds of each run's median total wall
time over its repeats.  A *series* is the configurations that differ only in N; its cost at a target
is interpolated between the runs that bracket the target (:func:`cost_at`), never extrapolated.
"""

import json
import os

import numpy as np

#: Short names of the keys the reference study tabulated against.
LABELS = {"particles.n": "N", "sph.h_over_dx": "h/dx", "particles.eta": "eta", "sph.kernel": "kernel",
          "sph.laplacian": "laplacian", "boundary.method": "boundary", "particles.distribution": "distribution",
          "method": "method", "fd.order": "FD order", "sph.neighbour_search": "search", "domain.shape": "domain"}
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


def _median(values):
    return float(np.median(np.asarray(values, dtype=float)))


def points(study, records):
    """One point per configuration (seeds and repeats merged), in sweep order.

    A run repeated (``sweep.repeats``) is the median of its repeats: of its total wall time and of
    its errors (which agree across repeats up to the solver's round-off).  The seeds of a
    configuration are then merged: ``error`` their mean, ``best`` and ``worst`` their extremes,
    ``time`` the mean of their median times.

    Returns
    -------
    list of dict
        ``values`` (varied key -> value, ``method`` included), ``method``, ``status``, ``message``,
        ``N`` (particles per side), ``shape`` (``domain.shape``), ``order`` (the formal order: the
        FD order, ``sph.order`` of a gmls Laplacian, else 2), ``dx``, ``error`` (mean L2 over
        seeds), ``best`` (min), ``worst`` (max), ``linf`` (mean), ``iterations`` (mean),
        ``time`` (mean over seeds of the median total seconds), ``repeats`` (the fewest finished
        repeats of a seed), ``time_spread`` (the largest max/min of one seed's repeated times),
        ``seeds``.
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
        case = next((r["case"] for r in recs if r.get("case")), {})
        n = case.get("particles.n") or values.get("particles.n")
        p = {"values": values, "method": values["method"], "seeds": list(dict.fromkeys(r["seed"] for r in recs)),
             "status": "ok" if ok and not bad else (bad[0]["status"] if not ok else "partial"),
             "message": bad[0].get("message", "") if bad else "",
             "N": (n[0] if isinstance(n, list) else n), "shape": case.get("domain.shape", "box"),
             "order": _formal_order(values, case)}
        if ok:
            by_seed = {}
            for r in ok:
                by_seed.setdefault(r["seed"], []).append(r)
            e = np.array([_median([r["error"]["l2"] for r in rs]) for rs in by_seed.values()])
            times = [[r["timings"]["total"] for r in rs] for rs in by_seed.values()]
            p.update({"dx": ok[0]["dx"], "error": float(e.mean()), "best": float(e.min()), "worst": float(e.max()),
                      "linf": float(np.mean([_median([r["error"]["linf"] for r in rs]) for rs in by_seed.values()])),
                      "iterations": float(np.mean([r["ksp"].get("iterations") or 0 for r in ok])),
                      "time": float(np.mean([_median(t) for t in times])),
                      "repeats": min(len(t) for t in times),
                      "time_spread": max(max(t) / min(t) if min(t) > 0 else 1.0 for t in times),
                      "nnz": ok[0].get("nnz"), "n_particles": ok[0].get("n_particles")})
        out.append(p)
    return out


def _formal_order(values, case):
    """The order a configuration is built to: its FD order, its gmls order, else 2."""
    if values.get("method", case.get("method")) == "fd":
        return values.get("fd.order", case.get("fd.order", 2))
    if values.get("sph.laplacian", case.get("sph.laplacian")) == "gmls":
        return values.get("sph.order", case.get("sph.order", 4))
    return 2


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


def cost_at(errors, times, target, sizes=None):
    """The cost of reaching ``target`` along one series, interpolated log-log between its runs.

    ``errors``, ``times`` (and ``sizes``, N per side) are the series' runs in order of increasing
    resolution.  The target counts as reached where the error is at or below it at that run and
    at every finer one (a series that dips below and rises again has not reached it by
    refining).  The cost is then interpolated between the last run above the target and the
    first run of that tail, linearly in log(time) against log(error): exact for a series whose
    time is a power of its error.  Nothing is extrapolated.

    Returns
    -------
    dict or None
        None where the target is not reached (the finest run is above it, or the series is
        empty).  Otherwise ``time`` and ``N`` (interpolated the same way, None without
        ``sizes``) and ``kind``: ``"interpolated"``, or ``"at_most"`` where the coarsest run
        already reaches the target (``time`` is then that run's, an upper bound; also where the
        run reaching it has a zero error, which no logarithm interpolates).
    """
    e = np.asarray(errors, dtype=float)
    t = np.asarray(times, dtype=float)
    n = None if sizes is None else np.asarray(sizes, dtype=float)
    if not len(e) or not e[-1] <= target:
        return None
    above = np.nonzero(~(e <= target))[0]            # NaN counts as above
    j = int(above[-1]) + 1 if len(above) else 0
    if j == 0 or e[j] <= 0 or t[j - 1] <= 0 or t[j] <= 0:
        return {"time": float(t[j]), "N": None if n is None else float(n[j]), "kind": "at_most"}
    s = (np.log(target) - np.log(e[j - 1])) / (np.log(e[j]) - np.log(e[j - 1]))

    def along(v):
        return float(np.exp(np.log(v[j - 1]) + s * (np.log(v[j]) - np.log(v[j - 1]))))
    return {"time": along(t), "N": None if n is None else along(n), "kind": "interpolated"}


def cost_series(study, pts):
    """The series of a study's finished configurations: ``{label: {"points", "method", "order",
    "shape", "costs"}}``, ``points`` in order of increasing N (each configuration its own
    series when N is not swept) and ``costs`` ``{target: cost_at(...)}`` for every target of
    :data:`TARGETS`, from the worst error over seeds (a target is reached for every seed) and the
    median times."""
    ok = [p for p in pts if p["status"] == "ok"]
    if "particles.n" in study.varied:
        groups = series_of(ok, study.varied, "particles.n")
    else:
        groups = {describe_values(p): [p] for p in ok}
    out = {}
    for name, ps in groups.items():
        ps = sorted(ps, key=lambda p: (p["N"] or 0))
        errors, times, sizes = [p["worst"] for p in ps], [p["time"] for p in ps], [p["N"] or 0 for p in ps]
        out[name] = {"points": ps, "method": ps[0]["method"], "order": ps[0]["order"], "shape": ps[0]["shape"],
                     "costs": {t: cost_at(errors, times, t, sizes) for t in TARGETS}}
    return out


def describe_values(p):
    """A one-line label of a point's varied values (FD points by order)."""
    if p["method"] == "fd":
        return fd_label(p)
    return ", ".join(f"{label(k)}={fmt_value(k, v)}" for k, v in p["values"].items() if k != "method")


def _cheapest(series, target):
    """The ``(label, cost)`` of the cheapest series reaching ``target``, or None."""
    reached = [(name, c["costs"][target]) for name, c in series.items() if c["costs"][target] is not None]
    return min(reached, key=lambda nc: nc[1]["time"]) if reached else None


def findings(study, pts):
    """For each domain shape and error target: the cheapest SPH series at the target
    (interpolated, :func:`cost_at`), the FD series of the same formal order and the cheapest FD
    series of any order, on the same shape.

    Returns
    -------
    list of dict
        ``shape``, ``target``, ``sph`` (``(label, cost)`` or None: not reached), ``order`` (the
        formal order the FD column matches: the cheapest series', else the one order all SPH
        series share, else None), ``fd_same`` and ``fd_best`` (``(label, cost)`` or None), and
        ``fd`` (whether the study has FD runs on this shape).  A study of FD runs alone lists
        them as ``sph`` (nothing else to compare).
    """
    series = cost_series(study, pts)
    sph = {k: c for k, c in series.items() if c["method"] != "fd"}
    fd = {k: c for k, c in series.items() if c["method"] == "fd"}
    if not sph:
        sph, fd = fd, {}
    out = []
    for shape in dict.fromkeys(c["shape"] for c in sph.values()):
        mine = {k: c for k, c in sph.items() if c["shape"] == shape}
        here = {k: c for k, c in fd.items() if c["shape"] == shape}
        orders = {c["order"] for c in mine.values()}
        shared = next(iter(orders)) if len(orders) == 1 else None
        for t in TARGETS:
            best = _cheapest(mine, t)
            order = mine[best[0]]["order"] if best else shared
            out.append({"shape": shape, "target": t, "sph": best, "order": order, "fd": bool(here),
                        "fd_same": _cheapest({k: c for k, c in here.items() if c["order"] == order}, t),
                        "fd_best": _cheapest(here, t)})
    return out


def _cost_text(cost, n=True):
    if cost is None:
        return "not reached"
    size = "" if not n or cost["N"] is None else (
        f" (N ≈ {cost['N']:.0f})" if cost["kind"] == "interpolated" else f" (N = {cost['N']:.0f})")
    return ("≤ " if cost["kind"] == "at_most" else "") + f"{cost['time']:.3g} s{size}"


def _ratio_text(a, b):
    """``a``'s time over ``b``'s, with the direction a bound gives it ("–" where both are bounds)."""
    if a is None or b is None or b["time"] <= 0:
        return ""
    bounds = (a["kind"] == "at_most", b["kind"] == "at_most")
    if all(bounds):
        return "–"
    return {(False, False): "", (True, False): "≤ ", (False, True): "≥ "}[bounds] + f"{a['time'] / b['time']:.3g}"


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


def _linf_cell(p):
    return _cell(p) if p is None or "linf" not in p else f"{p['linf']:.2e}" + ("*" if p["status"] == "partial" else "")


def error_tables(study, pts):
    """Markdown tables of error against each varied key (rows: the other keys' combinations), and
    of the max error against N beside the L2 one.

    Columns are matched by the printed value, so ``particles.n = 16`` and the FD reference's
    resolved ``[16, 16]`` share the column N = 16; the FD reference has a row per order.
    """
    keys = [k for k in study.varied if k != "method"]
    sph = [p for p in pts if p["method"] != "fd"]
    lines = []
    for along, norm, cell in [(k, "Error", _cell) for k in keys] + (
            [("particles.n", "Max (L∞) error", _linf_cell)] if "particles.n" in keys else []):
        xs = sorted({json.dumps(p["values"][along]) for p in sph}, key=lambda s: _sortable(json.loads(s)))
        cols = list(dict.fromkeys(fmt_value(along, json.loads(x)) for x in xs))
        others = [k for k in keys if k != along]
        rows = {}
        for p in sph:
            name = tuple(fmt_value(k, p["values"][k]) for k in others)
            rows.setdefault(name, {})[fmt_value(along, p["values"][along])] = p
        if along == "particles.n":
            for p in pts:
                if p["method"] == "fd":
                    rows.setdefault((fd_label(p),) + ("",) * max(len(others) - 1, 0), {})[
                        fmt_value(along, p["values"]["particles.n"])] = p
        lines += ["", f"### {norm} against {label(along)}", ""]
        header = [label(k) for k in others] or ["series"]
        body = [list(name or ("all",)) + [cell(cells.get(c)) for c in cols] for name, cells in rows.items()]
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
    lines += timing_note(study, pts)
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
    lines += seed_spread(pts)
    lines += cost_tables(study, pts, records)
    if bad:
        lines += ["", "## Runs that did not succeed", ""]
        lines += _table(["index", "values", "status", "message"],
                        [[str(r["index"]), json.dumps(r["values"]) + ("" if r["seed"] is None else f" seed {r['seed']}"),
                          r["status"], r.get("message", "").replace("|", "\\|")] for r in bad])
    plots = [f for f in sorted(os.listdir(study.out_dir)) if f.endswith(".png")] if os.path.isdir(study.out_dir) else []
    if plots:
        lines += ["", "## Plots", ""] + [f"![{f}]({f})" for f in plots]
    return "\n".join(lines) + "\n"


def timing_note(study, pts):
    """The sentence saying what a time is: one run's, or the median of its repeats and their spread."""
    spread = [p["time_spread"] for p in pts if p["status"] == "ok" and p.get("repeats", 1) > 1]
    if study.repeats == 1 or not spread:
        return ["Times are the total wall time of one run (mean over seeds).", ""]
    return [f"Times are the median total wall time of each run's {study.repeats} repeats (the whole sweep run "
            f"{study.repeats} times over, one repeat after the other), then the mean over seeds.  The repeats of "
            f"a run differ by a factor (max/min) of {np.median(spread):.2f} in the median over configurations, "
            f"{max(spread):.2f} at most: the noise the medians are there for.", ""]


def seed_spread(pts):
    """The table of the configurations run with several seeds: the spread of their errors."""
    many = [p for p in pts if p["status"] == "ok" and len(p["seeds"]) > 1]
    if not many:
        return []
    lines = ["", "## Spread over seeds", "",
             "Configurations run on several random sets: the relative L2 error of each seed (median of its "
             "repeats), its mean, min and max over the seeds, and max/min:", ""]
    rows = [[describe_values(p), ", ".join(map(str, p["seeds"])), f"{p['error']:.2e}", f"{p['best']:.2e}",
             f"{p['worst']:.2e}", f"{p['worst'] / p['best']:.2f}" if p["best"] > 0 else "–"] for p in many]
    return lines + _table(["configuration", "seeds", "mean", "min", "max", "max/min"], rows)


def cost_tables(study, pts, records):
    """The cost of every series at each target (interpolated) and the findings drawn from it."""
    series = cost_series(study, pts)
    if not series:
        return []
    swept = "particles.n" in study.varied
    lines = ["", "## Cost at each target", "",
             ("The wall time a series takes to reach each target error, interpolated linearly in log(time) "
              "against log(error) between the two runs that bracket it (N likewise); a target counts as "
              "reached where the error stays at or below it for every finer N, for every seed (the worst "
              "seed's error).  ≤: reached already at the coarsest N, whose time is an upper bound; "
              "not reached: above the target at the finest N (nothing is extrapolated)."
              if swept else
              "The wall time of each configuration that reaches a target (for every seed): N is not swept, "
              "so no cost is interpolated and each is an upper bound (≤)."), ""]
    lines += _table(["series"] + [f"{t:.0e}" for t in TARGETS],
                    [[name] + [_cost_text(c["costs"][t]) for t in TARGETS] for name, c in series.items()])
    found = findings(study, pts)
    rows, shapes, with_fd = [], {f["shape"] for f in found}, any(f["fd"] for f in found)
    for f in found:
        sph, same, best = f["sph"], f["fd_same"], f["fd_best"]

        def fd_text(c):
            if not f["fd"]:
                return "no FD run on this shape"
            return "not reached" if c is None else f"{c[0]}: {_cost_text(c[1])}"
        fd_cells = [fd_text(same) if f["order"] is not None or not f["fd"] else "–",
                    "" if sph is None or same is None else _ratio_text(sph[1], same[1]),
                    fd_text(best), "" if sph is None or best is None else _ratio_text(sph[1], best[1])]
        rows.append(([f["shape"]] if len(shapes) > 1 else []) + [
            f"{f['target']:.0e}", "not reached" if sph is None else sph[0],
            "" if sph is None else _cost_text(sph[1])] + (fd_cells if with_fd else []))
    lines += ["", "## Findings", ""]
    lines += ([f"For each target, the cheapest SPH series at the target (interpolated, as above; on "
               f"{_ranks(records)} rank(s)), the finite-difference reference of the same formal order (that "
               "series' order: 2 for the SPH forms, sph.order for gmls) and the cheapest FD of any order, at the "
               "target on the same ranks, and how many times longer the SPH solve takes than each "
               "(≤ / ≥: one of the two times is an upper bound; –: both are).  The FD reference solves "
               "boxes only.", ""] if with_fd else
              [f"For each target, the cheapest series at the target (interpolated, as above; on {_ranks(records)} "
               "rank(s)); the study has no finite-difference reference to compare with.", ""])
    lines += _table((["domain"] if len(shapes) > 1 else []) + (
        ["target", "cheapest SPH", "SPH time"] if with_fd else ["target", "cheapest", "time"]) + (
        ["FD of the same order", "SPH / same-order FD", "best FD", "SPH / best FD"] if with_fd else []), rows)
    flagged = flagged_series(study, pts) if swept else []
    if flagged:
        lines += ["", "Not monotone in N (the error rises above "
                  f"{RISE_FACTOR:g} times the best it had reached at a coarser N; on the lattice typically an "
                  "error cancellation at one resolution): " + "; ".join(f"**{name}**" for name in flagged)
                  + ".  A target such a series passes only on its way down is not reached."]
    return lines


def _ranks(records):
    ranks = {r["ranks"] for r in records if "ranks" in r}
    return "/".join(map(str, sorted(ranks))) or "?"


def write_report(study, records, argv=None, command=None):
    """Write ``report.md`` and ``analysis.json`` (the orders, the costs at the targets and the
    findings) in the study directory."""
    from ..output import atomic_write_json, atomic_write_text
    if command is None and argv:
        command = " ".join(argv)
    atomic_write_text(os.path.join(study.out_dir, "report.md"), report_text(study, records, command))
    pts = points(study, records)

    def named(nc):
        return None if nc is None else {"series": nc[0], **nc[1]}
    atomic_write_json(os.path.join(study.out_dir, "analysis.json"), {
        "convergence": convergence(study, pts),
        "non_monotone": flagged_series(study, pts),
        "costs": {name: {f"{t:.0e}": c["costs"][t] for t in TARGETS} for name, c in cost_series(study, pts).items()},
        "findings": [{"shape": f["shape"], "target": f["target"], "order": f["order"], "sph": named(f["sph"]),
                      "fd_same_order": named(f["fd_same"]), "fd_best": named(f["fd_best"])}
                     for f in findings(study, pts)]})
