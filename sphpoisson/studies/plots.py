"""PNG plots of a study (matplotlib, Agg backend: no display needed).

Written when the study sweeps the key each needs: ``error_vs_N.png`` (log-log, one line per
series, the least-squares order in the legend and the last pairwise slope at the end of each
line, the FD reference in black), ``error_vs_h.png``, ``error_vs_eta.png``,
``stability_map.png`` (error and iterations over (eta, h/dx), when both are swept) and
``pareto.png`` (error against wall time, every series in its own colour and legend entry, the
SPH Pareto front, the FD reference of each order on the same axes).
"""

import os

import numpy as np

from .report import convergence, describe_values, fmt_value, label, points, series_of

#: Colours of the SPH series (tab10 without its red, kept for FD; then tab20's lighter shades).
SERIES_COLOURS = ("tab:blue", "tab:orange", "tab:green", "tab:purple", "tab:brown", "tab:pink", "tab:gray",
                  "tab:olive", "tab:cyan", "#aec7e8", "#ffbb78", "#98df8a", "#c5b0d5", "#c49c94", "#f7b6d2",
                  "#c7c7c7", "#dbdb8d", "#9edae5")
#: FD reference lines by order: the red family, one marker each.
FD_STYLE = {2: ("tab:red", "s"), 4: ("#8b0000", "D"), 6: ("#ff7f7f", "^")}


def _pyplot():
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


def _save(fig, path):
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    _pyplot().close(fig)
    return path


def _numeric(v):
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def error_vs_key(study, pts, key, path):
    """Error against a numeric varied key, one line per combination of the other keys."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(6.4, 4.6))
    drawn = 0
    for name, ps in series_of([p for p in pts if p["method"] != "fd"], study.varied, key).items():
        ok = sorted((p for p in ps if p["status"] == "ok" and p["error"] > 0), key=lambda p: p["values"][key])
        if ok and _numeric(ok[0]["values"][key]):
            ax.semilogy([p["values"][key] for p in ok], [p["error"] for p in ok], "o-", label=name)
            drawn += 1
    if not drawn:
        plt.close(fig)
        return None
    ax.set_xlabel(label(key))
    ax.set_ylabel("relative L2 error")
    ax.grid(True, which="both", alpha=0.3)
    if drawn <= 12:
        ax.legend(fontsize=7)
    ax.set_title(f"{study.name}: error against {label(key)}")
    return _save(fig, path)


def error_vs_n(study, pts, path):
    """Log-log error against N (particles per side) with the observed orders."""
    conv = convergence(study, pts)
    if not conv:
        return None
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(6.4, 4.6))
    for name, c in conv.items():
        fd = name.startswith("FD ")
        line, = ax.loglog(c["N"], c["error"], "s--" if fd else "o-", color="black" if fd else None,
                          label=f"{name}: order {c['order']:.2f}")
        # The slope of the last segment, written at its midpoint.
        if c["pairwise"]:
            xm = np.sqrt(c["N"][-1] * c["N"][-2])
            ym = np.sqrt(c["error"][-1] * c["error"][-2])
            ax.annotate(f"{c['pairwise'][-1]:.2f}", (xm, ym), textcoords="offset points", xytext=(4, 4),
                        fontsize=7, color=line.get_color())
    ax.set_xlabel("N (particles per side)")
    ax.set_ylabel("relative L2 error")
    ax.grid(True, which="both", alpha=0.3)
    if len(conv) <= 12:
        ax.legend(fontsize=7)
    ax.set_title(f"{study.name}: error against N")
    return _save(fig, path)


def stability_map(study, pts, path):
    """Error and iterations over (eta, h/dx); other keys merged by geometric mean of the error."""
    if not {"particles.eta", "sph.h_over_dx"} <= set(study.varied):
        return None
    sph = [p for p in pts if p["method"] != "fd" and p["status"] == "ok"]
    etas = sorted({p["values"]["particles.eta"] for p in sph})
    hs = sorted({p["values"]["sph.h_over_dx"] for p in sph})
    if not etas or not hs:
        return None
    err = np.full((len(etas), len(hs)), np.nan)
    its = np.full_like(err, np.nan)
    for i, e in enumerate(etas):
        for j, h in enumerate(hs):
            cell = [p for p in sph if p["values"]["particles.eta"] == e and p["values"]["sph.h_over_dx"] == h]
            if cell:
                err[i, j] = np.exp(np.mean(np.log([max(p["error"], 1e-300) for p in cell])))
                its[i, j] = np.mean([p["iterations"] for p in cell])
    plt = _pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(10, 4.2))
    for ax, data, title in ((axes[0], np.log10(err), "log10 error"), (axes[1], its, "KSP iterations")):
        im = ax.imshow(data, origin="lower", aspect="auto", cmap="viridis")
        ax.set_xticks(range(len(hs)), [f"{h:g}" for h in hs])
        ax.set_yticks(range(len(etas)), [f"{e:g}" for e in etas])
        ax.set_xlabel("h/dx")
        ax.set_ylabel("eta")
        ax.set_title(title)
        fig.colorbar(im, ax=ax)
        for (i, j), v in np.ndenumerate(data):
            if np.isfinite(v):
                ax.text(j, i, f"{v:.1f}" if title.startswith("log") else f"{v:.0f}", ha="center", va="center",
                        fontsize=7, color="white")
    fig.suptitle(f"{study.name}: stability map")
    return _save(fig, path)


def pareto(study, pts, path):
    """Error against mean wall time: every series its own colour and legend entry, FD of each order.

    A series is one configuration of the varied keys other than N (form, kernel, h/dx, set, ...),
    drawn through its resolutions; the Pareto front (configurations no other SPH run beats in both
    time and error) is the dashed black line; each FD order is a red-family line with its N marked.
    """
    ok = [p for p in pts if p["status"] == "ok" and p["error"] > 0]
    if not ok:
        return None
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(10.0, 5.2))
    sph = [p for p in ok if p["method"] != "fd"]
    fd = [p for p in ok if p["method"] == "fd"]
    by_series = series_of(sph, study.varied, "particles.n") if "particles.n" in study.varied else \
        {describe_values(p): [p] for p in sph}
    for k, (name, ps) in enumerate(by_series.items()):
        ps = sorted(ps, key=lambda p: (p["N"] or 0, p["time"]))        # through the resolutions
        ax.loglog([p["time"] for p in ps], [p["error"] for p in ps], "o-", color=SERIES_COLOURS[k % len(SERIES_COLOURS)],
                  ms=4, lw=1, label=name)
    if sph:
        front, best = [], np.inf
        for p in sorted(sph, key=lambda p: (p["time"], p["error"])):
            if p["error"] < best:
                front.append(p)
                best = p["error"]
        ax.loglog([p["time"] for p in front], [p["error"] for p in front], "--", color="black", lw=1.5,
                  label="SPH Pareto front")
    for name, ps in series_of(fd, ["particles.n", "method"], "particles.n").items():
        ps = sorted(ps, key=lambda p: (p["N"] or 0, p["time"]))
        order = ps[0]["values"].get("fd.order", 2)
        colour, marker = FD_STYLE.get(order, FD_STYLE[2])
        ax.loglog([p["time"] for p in ps], [p["error"] for p in ps], marker + "-", color=colour, ms=7, lw=1.5,
                  label=name)
        for p in ps:
            ax.annotate(f"N={fmt_value('particles.n', p['values']['particles.n'])}", (p["time"], p["error"]),
                        textcoords="offset points", xytext=(4, -10), fontsize=6, color=colour)
    ax.set_xlabel("total wall time [s]")
    ax.set_ylabel("relative L2 error")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=7, loc="center left", bbox_to_anchor=(1.01, 0.5), borderaxespad=0.0)
    ax.set_title(f"{study.name}: error against time")
    return _save(fig, path)


def write_plots(study, records):
    """Write every plot the study's sweep allows; returns the paths written."""
    pts = points(study, records)
    d = study.out_dir
    written = [error_vs_n(study, pts, os.path.join(d, "error_vs_N.png"))]
    for key, name in (("sph.h_over_dx", "error_vs_h.png"), ("particles.eta", "error_vs_eta.png")):
        if key in study.varied:
            written.append(error_vs_key(study, pts, key, os.path.join(d, name)))
    written.append(stability_map(study, pts, os.path.join(d, "stability_map.png")))
    written.append(pareto(study, pts, os.path.join(d, "pareto.png")))
    return [w for w in written if w]
