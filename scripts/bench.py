"""Benchmark: SPH Poisson solve against the finite-difference solve of the same size, same run.

Prints the time per stage of both, the ratio of totals, whether neighbour search + assembly take
no longer than KSP setup + solve, peak memory per unknown, and the wall time of the 14,400-particle
default case end to end under mpirun.  Targets (issue 2): SPH/FD total <= 2.0; search + assembly
<= KSP setup + solve; peak memory <= 1 KB per unknown; 14,400-particle case < 1.5 s wall.
Issue 5: the Fatehi-Manzari Laplacian at eta = 0.4999, same size: <= 20 iterations, total <= 4x FD.
Figures are measured here, in this run; nothing is compared with stored numbers.

``--scale`` instead measures growth (1M -> 4M -> 16M unknowns in 2D, 1M -> 4M in 3D by default):
for each size the SPH solve as a user runs it (defaults: consistency diagnostics and VTU output
on), the same with both off, and the FD solve of the same size with and without its VTU output,
printing time per stage, microseconds and peak bytes per unknown, and SPH/FD.
"""

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
CASE = os.path.join(ROOT, "cases", "poisson2d.toml")


def run(ranks, out, *sets, extra=(), vtu=False):
    cmd = [shutil.which("mpirun"), "-n", str(ranks), shutil.which("sphpoisson"), "run", CASE,
           "--out", out, "--quiet", "--set", f"output.vtu={'true' if vtu else 'false'}",
           *[a for s in sets for a in ("--set", s)], *extra]
    t = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True)
    wall = time.perf_counter() - t
    if proc.returncode != 0:
        sys.exit(f"bench: {' '.join(cmd)} failed ({proc.returncode}):\n{proc.stderr}")
    with open(os.path.join(out, "summary.json")) as fh:
        return json.load(fh), wall


SCALE_STAGES = ("particles", "partition", "neighbours", "assembly", "consistency", "ksp_setup", "ksp_solve",
                "output")


def scale(args, tmp):
    """Time and memory per unknown as the problem grows, SPH and FD side by side."""
    sizes = [(2, n) for n in args.scale_2d] + [(3, n) for n in args.scale_3d]
    print(f"# sphpoisson --scale, {args.ranks} ranks, u = sin(pi x) sin(pi y) [sin(pi z)], cubic spline, "
          "h/dx 1.3, MCG, dummy walls, rtol 1e-8, one run each")
    print("| case | unknowns | run | total [s] | us/unknown | B/unknown | "
          + " | ".join(SCALE_STAGES) + " | iterations | SPH/FD |")
    print("|" + "---|" * (8 + len(SCALE_STAGES)))
    for dim, n in sizes:
        shape = [f"domain.dim={dim}", f"particles.n={[n] * dim}"]
        if dim == 3:
            shape += ["domain.box=[[0.0,1.0],[0.0,1.0],[0.0,1.0]]", 'problem.exact="sin(pi*x)*sin(pi*y)*sin(pi*z)"',
                      'problem.source="-3*pi^2*sin(pi*x)*sin(pi*y)*sin(pi*z)"']
        out = os.path.join(tmp, f"scale{dim}")
        runs = {"SPH as run": run(args.ranks, out, *shape, vtu=True)[0],
                "SPH bare": run(args.ranks, out, *shape, "diagnostics.consistency=false")[0],
                "FD as run": run(args.ranks, out, *shape, 'method="fd"', vtu=True)[0],
                "FD bare": run(args.ranks, out, *shape, 'method="fd"')[0]}
        for label, s in runs.items():
            t, unknowns = s["timings"], s["n_particles"]
            fd = runs["FD as run" if "as run" in label else "FD bare"]["timings"]["total"]
            ratio = f"{t['total'] / fd:.2f}" if label.startswith("SPH") else ""
            print(f"| {dim}D {n}^{dim} | {unknowns} | {label} | {t['total']:.2f} | {1e6 * t['total'] / unknowns:.2f} | "
                  f"{s['memory']['bytes_per_unknown']:.0f} | "
                  + " | ".join(f"{t[k]:.2f}" if k in t else "-" for k in SCALE_STAGES)
                  + f" | {s['ksp']['iterations']} | {ratio} |", flush=True)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=1024, help="cells per axis of the large case (default 1024)")
    ap.add_argument("--ranks", type=int, default=2)
    ap.add_argument("--repeat", type=int, default=3, help="repetitions of each timing (best is kept)")
    ap.add_argument("--small-n", type=int, default=120, help="cells per axis of the end-to-end case")
    ap.add_argument("--corrected", action=argparse.BooleanOptionalAction, default=True,
                    help="also the corrected Laplacian at eta = 0.4999 (issue 5; default on)")
    ap.add_argument("--scale", action="store_true", help="time and memory per unknown as N grows (see above)")
    ap.add_argument("--scale-2d", type=int, nargs="*", default=[1024, 2048, 4096], metavar="N",
                    help="cells per axis of the 2D sizes of --scale")
    ap.add_argument("--scale-3d", type=int, nargs="*", default=[100, 160], metavar="N",
                    help="cells per axis of the 3D sizes of --scale")
    args = ap.parse_args()
    tmp = tempfile.mkdtemp(prefix="sphpoisson-bench-")
    if args.scale:
        try:
            return scale(args, tmp)
        finally:
            shutil.rmtree(tmp, ignore_errors=True)
    try:
        size = f"particles.n=[{args.n},{args.n}]"
        # The consistency diagnostics are an optional extra pass (not part of the solve): off here.
        common = (size, "solver.rtol=1e-8", 'sph.kernel="cubic_spline"', "sph.h_over_dx=1.3",
                  'sph.laplacian="mcg"', 'boundary.method="dummy"', "diagnostics.consistency=false")
        sph = min((run(args.ranks, os.path.join(tmp, "sph"), *common)[0] for _ in range(args.repeat)),
                  key=lambda s: s["timings"]["total"])
        fd = min((run(args.ranks, os.path.join(tmp, "fd"), *common, 'method="fd"')[0]
                  for _ in range(args.repeat)), key=lambda s: s["timings"]["total"])
        print(f"# sphpoisson benchmark, {args.ranks} ranks, {args.n}x{args.n} = {sph['n_particles']} unknowns, "
              f"cubic spline h/dx=1.3, MCG, dummy boundaries, rtol 1e-8 (best of {args.repeat})")
        for label, s in (("SPH", sph), ("FD", fd)):
            t = s["timings"]
            print(f"{label:4s} " + "  ".join(f"{k} {v:.3f}" for k, v in t.items()) +
                  f"   | iterations {s['ksp']['iterations']}, nnz {s['nnz']}, L2 error {s['error']['l2']:.3e}")
        # The solver options each run used (defaults included): both get the same BoomerAMG setup.
        for label, s, prefix in (("SPH", sph, "sph_"), ("FD", fd, "fd_")):
            used = {k[len(prefix):]: v for k, v in sorted(s.get("petsc_options", {}).items())
                    if k.startswith(prefix)}
            print(f"{label:4s} {s['ksp']['ksp_type']} + {s['ksp']['pc_type']}: " +
                  (" ".join(f"-{k} {v}" for k, v in used.items()) or "(PETSc/hypre defaults)"))
        ratio = sph["timings"]["total"] / fd["timings"]["total"]
        build = sph["timings"]["neighbours"] + sph["timings"]["assembly"]
        solve = sph["timings"]["ksp_setup"] + sph["timings"]["ksp_solve"]
        mem = sph["memory"]["bytes_per_unknown"]
        print(f"ratio SPH total / FD total: {ratio:.2f} (target <= 2.0: {'yes' if ratio <= 2.0 else 'no'})")
        print(f"neighbour search + assembly {build:.3f} s vs KSP setup + solve {solve:.3f} s "
              f"(target: no longer: {'yes' if build <= solve else 'no'})")
        print(f"peak memory per unknown: {mem:.0f} B (sum of peak RSS over ranks / unknowns; "
              f"target <= 1024: {'yes' if mem <= 1024 else 'no'}); FD: {fd['memory']['bytes_per_unknown']:.0f} B")
        walls = [run(args.ranks, os.path.join(tmp, "small"), f"particles.n=[{args.small_n},{args.small_n}]")[1]
                 for _ in range(max(args.repeat, 3))]
        print(f"end to end, {args.small_n}x{args.small_n} = {args.small_n**2} particles, mpirun -n {args.ranks}: "
              f"best {min(walls):.3f} s, median {statistics.median(walls):.3f} s wall "
              f"(target < 1.5 s: {'yes' if min(walls) < 1.5 else 'no'})")
        if args.corrected:
            # Issue 5: the Fatehi-Manzari Laplacian on the most disordered perturbed set, same size,
            # and every other solvable form on the same set for comparison (one run each).
            disorder = ('particles.distribution="perturbed"', "particles.eta=0.4999")
            fm = min((run(args.ranks, os.path.join(tmp, "fm"), *common, 'sph.laplacian="fatehi_manzari"', *disorder)[0]
                      for _ in range(max(1, min(args.repeat, 2)))), key=lambda s: s["timings"]["total"])
            t = fm["timings"]
            its = fm["ksp"]["iterations"]
            r = t["total"] / fd["timings"]["total"]
            print("FM   " + "  ".join(f"{k} {v:.3f}" for k, v in t.items()) +
                  f"   | {fm['ksp']['ksp_type']} iterations {its}, nnz {fm['nnz']}, L2 error {fm['error']['l2']:.3e}")
            print(f"corrected Laplacian (fatehi_manzari, eta = 0.4999): {its} iterations "
                  f"(target <= 20: {'yes' if its <= 20 else 'no'}), total / FD total {r:.2f} "
                  f"(target <= 4: {'yes' if r <= 4 else 'no'}), {fm['memory']['bytes_per_unknown']:.0f} B/unknown")
            print("every form at eta = 0.4999, same size (one run each; the indefinite second_derivative form "
                  "is left out: thousands of iterations):")
            print("  form             ksp    iterations  KSP setup+solve [s]  total [s]  total/FD  L2 error")
            for form in ("mcg", "mea", "renormalized", "fatehi_manzari"):
                s = fm if form == "fatehi_manzari" else \
                    run(args.ranks, os.path.join(tmp, form), *common, f'sph.laplacian="{form}"', *disorder)[0]
                t = s["timings"]
                print(f"  {form:16s} {s['ksp']['ksp_type']:6s} {s['ksp']['iterations']:10d}  "
                      f"{t['ksp_setup'] + t['ksp_solve']:19.3f}  {t['total']:9.3f}  "
                      f"{t['total'] / fd['timings']['total']:8.2f}  {s['error']['l2']:.3e}")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
