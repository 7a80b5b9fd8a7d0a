"""Regenerate the reference study's operator tables from the shipped cases.

For the fields of ``cases/operators_{constant,linear,sin6x,quadratic}.toml`` and each particle
set (eta = 0, 0.3215, 0.4999 and chaotic) and h/dx, every operator's relative L2 error
(absolute where the exact result vanishes, marked ``*``) is measured and written as Markdown
to ``docs/results/operators.md``, with a plot of the error against h/dx at eta = 0.4999 in
``docs/results/operators.png``.  Usage (any number of ranks; the figures do not depend on it)::

    scripts/operator_tables [--n 40] [--out docs/results]

Every figure is measured in this run.
"""

import argparse
import os
import sys
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

import petsc4py  # noqa: E402

petsc4py.init([])
from mpi4py import MPI  # noqa: E402

from sphpoisson.case import load_case  # noqa: E402
from sphpoisson.pipeline import evaluate_operators  # noqa: E402
from sphpoisson.timing import StageTimer  # noqa: E402

FIELDS = ["constant", "linear", "quadratic", "sin6x"]
SETS = [("uniform", 0.0, "eta = 0"), ("perturbed", 0.3215, "eta = 0.3215"),
        ("perturbed", 0.4999, "eta = 0.4999"), ("chaotic", 0.0, "chaotic")]
H_OVER_DX = [1.0, 1.3, 1.6, 2.0, 2.5]


def measure(comm, field, distribution, eta, h_over_dx, n, kernel, wall):
    sets = [f"particles.n=[{n},{n}]", f"particles.distribution={distribution}", f"sph.h_over_dx={h_over_dx}",
            f"sph.kernel={kernel}", f"boundary.method={wall}"]
    if distribution == "perturbed":
        sets.append(f"particles.eta={eta}")
    case = load_case(os.path.join(ROOT, "cases", f"operators_{field}.toml"), sets)
    return evaluate_operators(comm, case, StageTimer())[1]


def fmt(e):
    return f"{e['l2']:.2e}" + ("" if e["relative"] else "*")


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=40, help="particles per axis (default 40)")
    ap.add_argument("--kernel", default="cubic_spline")
    ap.add_argument("--boundary", default="dummy", help="boundary.method (dummy or none)")
    ap.add_argument("--out", default=os.path.join(ROOT, "docs", "results"))
    args = ap.parse_args()
    comm = MPI.COMM_WORLD
    t0 = time.perf_counter()
    results = {(f, s[2], hx): measure(comm, f, s[0], s[1], hx, args.n, args.kernel, args.boundary)
               for f in FIELDS for s in SETS for hx in H_OVER_DX}
    if comm.Get_rank() != 0:
        return
    ops = list(next(iter(results.values()))["operators"])
    lines = [f"# SPH operator errors on {args.n}x{args.n} particles in the unit square",
             "",
             f"Kernel `{args.kernel}`, boundary `{args.boundary}`, relative discrete L2 error of each "
             "operator against the exact derivative of the field over the interior particles "
             "(`*`: absolute error, where the exact result is zero everywhere). Regenerate with "
             f"`scripts/operator_tables --n {args.n} --kernel {args.kernel} --boundary {args.boundary}` "
             f"({time.perf_counter() - t0:.0f} s on {comm.Get_size()} rank(s) to make).",
             "", "Consistency residuals (RMS over particles) of each set are in the last rows of each table.", ""]
    for f in FIELDS:
        expr = load_case(os.path.join(ROOT, "cases", f"operators_{f}.toml"))["operators"]["field"]
        lines += [f"## field `{expr}` (cases/operators_{f}.toml)", ""]
        for s in SETS:
            lines += [f"### {s[2]}", "", "| operator | " + " | ".join(f"h/dx = {hx:g}" for hx in H_OVER_DX) + " |",
                      "|---|" + "---:|" * len(H_OVER_DX)]
            for op in ops:
                lines.append(f"| {op} | " + " | ".join(fmt(results[(f, s[2], hx)]["operators"][op])
                                                       for hx in H_OVER_DX) + " |")
            for c in ("C_0^0", "C_0^1", "C_1^1"):
                lines.append(f"| *{c} rms* | " + " | ".join(f"{results[(f, s[2], hx)]['consistency'][c]['rms']:.2e}"
                                                          for hx in H_OVER_DX) + " |")
            lines.append("")
    os.makedirs(args.out, exist_ok=True)
    with open(os.path.join(args.out, "operators.md"), "w") as fh:
        fh.write("\n".join(lines) + "\n")
    plot(results, ops, os.path.join(args.out, "operators.png"))
    print(f"wrote {os.path.join(args.out, 'operators.md')} and operators.png")


def plot(results, ops, path):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2), sharey=True)
    for ax, f in zip(axes, ("linear", "sin6x")):
        for op in ops:
            e = [results[(f, "eta = 0.4999", hx)]["operators"][op]["l2"] for hx in H_OVER_DX]
            if any(v > 0 for v in e):
                ax.semilogy(H_OVER_DX, [max(v, 1e-16) for v in e], "o-", label=op)
        ax.set_title(f"field {f}, eta = 0.4999")
        ax.set_xlabel("h / dx")
        ax.grid(True, which="both", alpha=0.3)
    axes[0].set_ylabel("L2 error (relative; absolute if exact is 0)")
    axes[1].legend(fontsize=7, loc="lower right")
    fig.tight_layout()
    fig.savefig(path, dpi=110)


if __name__ == "__main__":
    main()
