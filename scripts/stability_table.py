"""The measurements behind the stability warnings and the automatic solver choice
(docs/guide/robustness.md, "Results that cannot be trusted").

    python scripts/stability_table.py [--seeds 4] [--sizes 16 32] [--solver-size 64]

1. Every Laplacian form on 2D unit-square sets (perturbed lattices eta = 0.1, 0.3, 0.4999 and
   chaotic sets, ``--seeds`` seeds each, ``--sizes`` particles per side), solved directly
   (``solver.pc_type = "lu"``) so that the error is the discretisation's: the largest share of
   rows with a non-positive or tiny diagonal (``stability.diagonal``), the range of the relative
   L2 error, and how many solves warn.
2. The corrected forms on the sets where BoomerAMG has trouble, at ``--solver-size``: how many
   solves converge with ``solver.pc_type = "hypre"`` (GMRES(30) + BoomerAMG, the former default)
   and with ``"auto"`` (the choice by the matrix), and the worst row's diagonal ratio
   (``stability.dominance.worst``) of those that converge and those that do not with BoomerAMG.

Runs in one process through the Python API; prints Markdown.
"""

import argparse
import itertools
import time

import sphpoisson

SIN = "sin(pi*x)*sin(pi*y)"
SETS = [("perturbed", 0.1), ("perturbed", 0.3), ("perturbed", 0.4999), ("chaotic", 0.0)]
FORMS = ["mcg", "mea", "renormalized", "second_derivative", "fatehi_manzari", "gmls", "inverse_kernel", "fpm",
         "cspm"]
SOLVER_FORMS = ["fatehi_manzari", "gmls", "inverse_kernel", "fpm", "cspm"]


def _summary(form, n, dist, eta, seed, solver):
    case = {"domain": {"dim": 2, "box": [[0, 1], [0, 1]]},
            "particles": {"n": [n, n], "distribution": dist, "eta": eta, "seed": seed},
            "sph": {"laplacian": form}, "solver": {"max_it": 2000, **solver},
            "diagnostics": {"consistency": False}, "problem": {"exact": SIN, "source": f"-2*pi^2*{SIN}"}}
    return sphpoisson.run(case).summary


def _sets(args):
    return [(d, e, s) for (d, e), s in itertools.product(SETS, range(1, args.seeds + 1))]


def form_table(args):
    print("| form | solves | largest share of rows with a diagonal <= 0 or tiny | relative L2 error | warned |")
    print("|---|---|---|---|---|")
    for form in FORMS:
        shares, errors, warned = [], [], 0
        for n, (dist, eta, seed) in itertools.product(args.sizes, _sets(args)):
            s = _summary(form, n, dist, eta, seed, {"pc_type": "lu"})
            st = s["stability"]
            shares.append((st["diagonal"]["nonpositive"] + st["diagonal"]["tiny"]) / st["rows"])
            errors.append(s["error"]["l2"])
            warned += any("non-positive or tiny diagonal" in w for w in s["warnings"])
        print(f"| {form} | {len(errors)} | {100 * max(shares):.1f} % | {min(errors):.2g} - {max(errors):.2g} | "
              f"{warned} |")


def solver_table(args):
    print("| form | sets | converged, GMRES(30) + BoomerAMG | converged, auto | worst d/q where BoomerAMG converged "
          "| where it did not |")
    print("|---|---|---|---|---|---|")
    for form in SOLVER_FORMS:
        amg_ok, auto_ok, good, bad = 0, 0, [], []
        sets = [(d, e, s) for d, e, s in _sets(args) if e >= 0.3 or d == "chaotic"]
        for dist, eta, seed in sets:
            s = _summary(form, args.solver_size, dist, eta, seed, {"pc_type": "hypre"})
            worst = s["stability"]["dominance"]["worst"]
            (good if s["ksp"]["converged"] else bad).append(worst)
            amg_ok += s["ksp"]["converged"]
            auto_ok += _summary(form, args.solver_size, dist, eta, seed, {})["ksp"]["converged"]
        print(f"| {form} | {len(sets)} | {amg_ok} | {auto_ok} | {min(good):.3g} |" if good else
              f"| {form} | {len(sets)} | {amg_ok} | {auto_ok} | - |", end="")
        print(f" {max(bad):.3g} |" if bad else " - |")


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", type=int, default=4)
    ap.add_argument("--sizes", type=int, nargs="+", default=[16, 32])
    ap.add_argument("--solver-size", type=int, default=64)
    args = ap.parse_args()
    t0 = time.perf_counter()
    form_table(args)
    print()
    solver_table(args)
    print(f"\n({time.perf_counter() - t0:.0f} s on 1 rank to make)")


if __name__ == "__main__":
    main()
