"""Benchmark: SPH Poisson solves against the finite-difference solve of the same size, same run.

The default mode solves 1024^2 (``--n``) on 2 ranks as a user runs it (the defaults: consistency
diagnostics and VTU output on) and bare (both off), SPH and FD alike, and prints the time per
stage, the SPH/FD ratios, the share of the diagnostics, the output time, the cost per pair of the
search and the assembly, peak memory per unknown, the wall time of the 14,400-particle default
case, the Fatehi-Manzari Laplacian at eta = 0.4999 (``--corrected``) and a 3D cube (``--three-d``)
as run beside FD.  Each figure is printed with its target and whether it is met: SPH/FD <= 2.0 as
run and <= 1.6 bare, diagnostics <= 10 % of the SPH total, VTU output of 1M particles <= 0.5 s,
bare peak memory <= 1 KB per unknown, default case < 1.5 s, Fatehi-Manzari <= 2.5x FD, 3D 100^3
SPH/FD <= 2.5 and <= 1.5 KB per unknown.

``--trade`` instead measures the trade of the GMLS Laplacian: error against the total time as
a user runs it, for gmls order 4 against FD order 2 and order 6 against FD order 4 on the unit
square (eta = 0.3), and gmls order 4 against Fatehi-Manzari on the disk, every run at rtol
1e-12, each size the best of ``--trade-repeat``; each series is interpolated (log-log) to target
errors and the times compared there, with memory per unknown (after one uncounted run that
warms the machine's caches).

``--scale`` instead measures growth (1M -> 4M -> 16M unknowns in 2D, 1M -> 4M in 3D by default):
for each size the SPH solve as run, the same bare, and the FD solve of the same size with and
without its VTU output, each the best of ``--scale-repeat`` runs back to back (default 3, every
size alike), printing time per stage, microseconds and peak bytes per unknown, the CPU
microseconds per unknown (user and system, all processes of the run), SPH/FD and the total of
the first of the runs; then the time per unknown of the largest 2D size against the smallest
(target <= 1.3x), the same for the CPU times and for the first runs, and its memory per unknown
(target <= 1 KB).  It first prints what this machine charges for the first touch of fresh memory
against a refill: on a VM that hands freed memory back to its host, the first run of a size pays
for every page it touches, the runs after it (memory freed seconds before) mostly do not, at any
size, so the growth compares the best with the best, and the first runs are printed beside it.

``--startup`` instead times the default case (``cases/poisson2d.toml``, 14,400 particles, as a
user runs it: diagnostics and VTU output on) end to end under ``mpirun`` against the bare stack's
start-up (``mpirun`` of a Python that imports numpy, scipy.sparse, mpi4py and petsc4py and
initialises PETSc), the two alternated ``--startup-repeat`` times, and prints the medians, their
ratio (target <= 1.3) and the CPU seconds of each.

``--vtu-stage`` instead times the VTU stage of a ``--n``^2 run on ``--ranks`` ranks (the summary's
``timings.output``, diagnostics on so all arrays are written) against the same ranks writing the
same number of points times the run's arrays (float64) raw with numpy and fsync, alternated
``--repeat`` times, and prints the medians and their ratio (target <= 1.5).

``--repeated`` instead times repeated solves (``sphpoisson.Solver``) on ``--ranks`` ranks for each
``--repeated-n`` (default 512 and 1024): a box scene of arrays (the lattice, three Dirichlet
layers) solved fresh by ``sphpoisson.solve`` against a Solver's construction and first solve,
then its second solve of a new source (target <= 0.35x the first); ``--repeated-steps`` (20)
updates with the particles moved 0.02 dx by a divergence-free field, each solved, against fresh
solves of the same moved sets (target <= 0.6x, and each step's L2 error the fresh one's to
1e-8); and 5 sources on one set as the study runs them (one Solver) against 5 runs (target <=
0.5x; the default case's lattice, ``cases/poisson2d.toml``, at each size, the modes
``sin(k pi x) sin(pi y)``, k = 1..5).  Everything as a user runs it (consistency diagnostics on,
nothing written).

Figures are measured here, in this run; nothing is compared with stored numbers.
"""

import argparse
import json
import os
import resource
import shutil
import statistics
import subprocess
import sys
import tempfile
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
CASE = os.path.join(ROOT, "cases", "poisson2d.toml")


def run(ranks, out, *sets, extra=(), vtu=False, case=CASE):
    cmd = [shutil.which("mpirun"), "-n", str(ranks), shutil.which("sphpoisson"), "run", case,
           "--out", out, "--quiet", "--set", f"output.vtu={'true' if vtu else 'false'}",
           *[a for s in sets for a in ("--set", s)], *extra]
    t = time.perf_counter()
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    proc = subprocess.run(cmd, capture_output=True, text=True)
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    wall = time.perf_counter() - t
    if proc.returncode != 0:
        sys.exit(f"bench: {' '.join(cmd)} failed ({proc.returncode}):\n{proc.stderr}")
    with open(os.path.join(out, "summary.json")) as fh:
        summary = json.load(fh)
    # CPU seconds of mpirun and its ranks (reaped by it), user and system: the system share is
    # mostly the kernel's page faults, which is where this VM's first touches of memory show.
    summary["cpu"] = {"user": after.ru_utime - before.ru_utime, "system": after.ru_stime - before.ru_stime}
    return summary, wall


def best_of(k, ranks, out, *sets, vtu=False, case=CASE):
    """The summary of the fastest of ``k`` runs made back to back (by total), with the total of
    the first of them as ``first_total``."""
    runs = [run(ranks, out, *sets, vtu=vtu, case=case)[0] for _ in range(k)]
    return dict(min(runs, key=lambda s: s["timings"]["total"]), first_total=runs[0]["timings"]["total"])


def first_touch_seconds_per_gib(gib=1.0):
    """Seconds per GiB to fill fresh memory, then to fill it again once freed: what the machine
    charges for memory a process touches for the first time (on this project's VM, memory idle
    for a few seconds is handed back to the host and its first touch costs ~20x a refill)."""
    import numpy as np
    n = int(gib * (1 << 30)) // 8
    seconds = []
    for _ in range(2):
        t = time.perf_counter()
        a = np.empty(n)
        a.fill(1.0)
        seconds.append((time.perf_counter() - t) / gib)
        del a
    return seconds


SCALE_STAGES = ("particles", "partition", "neighbours", "assembly", "consistency", "ksp_setup", "ksp_solve",
                "output")


def scale(args, tmp):
    """Time and memory per unknown as the problem grows, SPH and FD side by side."""
    sizes = [(2, n) for n in args.scale_2d] + [(3, n) for n in args.scale_3d]
    print(f"# sphpoisson --scale, {args.ranks} ranks, u = sin(pi x) sin(pi y) [sin(pi z)], cubic spline, "
          f"h/dx 1.3, MCG, dummy walls, rtol 1e-8, best of {args.scale_repeat} runs back to back")
    fresh, reused = first_touch_seconds_per_gib()
    print(f"# first touch of 1 GiB of fresh memory: {fresh:.2f} s/GiB; again at once, freed: {reused:.2f} s/GiB")
    print("| case | unknowns | run | total [s] | us/unknown | user cpu-us/unknown | system cpu-us/unknown | B/unknown | "
          + " | ".join(SCALE_STAGES) + " | iterations | SPH/FD | first run [s] |")
    print("|" + "---|" * (11 + len(SCALE_STAGES)))
    per_unknown = {}
    for dim, n in sizes:
        shape = [f"domain.dim={dim}", f"particles.n={[n] * dim}"]
        if dim == 3:
            shape += ["domain.box=[[0.0,1.0],[0.0,1.0],[0.0,1.0]]", 'problem.exact="sin(pi*x)*sin(pi*y)*sin(pi*z)"',
                      'problem.source="-3*pi^2*sin(pi*x)*sin(pi*y)*sin(pi*z)"']
        out = os.path.join(tmp, f"scale{dim}")

        def best(*sets, vtu=False):
            return best_of(args.scale_repeat, args.ranks, out, *shape, *sets, vtu=vtu)

        runs = {"SPH as run": best(vtu=True), "SPH bare": best("diagnostics.consistency=false"),
                "FD as run": best('method="fd"', vtu=True), "FD bare": best('method="fd"')}
        for label, s in runs.items():
            t, unknowns = s["timings"], s["n_particles"]
            fd = runs["FD as run" if "as run" in label else "FD bare"]["timings"]["total"]
            ratio = f"{t['total'] / fd:.2f}" if label.startswith("SPH") else ""
            cpu = s["cpu"]
            print(f"| {dim}D {n}^{dim} | {unknowns} | {label} | {t['total']:.2f} | {1e6 * t['total'] / unknowns:.2f} | "
                  f"{1e6 * cpu['user'] / unknowns:.2f} | {1e6 * cpu['system'] / unknowns:.2f} | "
                  f"{s['memory']['bytes_per_unknown']:.0f} | "
                  + " | ".join(f"{t[k]:.2f}" if k in t else "-" for k in SCALE_STAGES)
                  + f" | {s['ksp']['iterations']} | {ratio} | {s['first_total']:.2f} |", flush=True)
            per_unknown[(dim, n, label)] = (t["total"] / unknowns, s["memory"]["bytes_per_unknown"],
                                            cpu["user"] / unknowns, cpu["system"] / unknowns,
                                            s["first_total"] / unknowns)
    sizes_2d = sorted(args.scale_2d)
    if len(sizes_2d) > 1:
        small, large = sizes_2d[0], sizes_2d[-1]
        for label in ("SPH as run", "SPH bare"):
            big, base = per_unknown[(2, large, label)], per_unknown[(2, small, label)]
            _check(f"{label}: time per unknown at {large}^2 / at {small}^2", big[0] / base[0], 1.3,
                   f"CPU per unknown: user {big[2] / base[2]:.2f}x, system {big[3] / base[3]:.2f}x; "
                   f"first runs {big[4] / base[4]:.2f}x")
            _check(f"{label}: peak memory per unknown at {large}^2 [B]", big[1], 1024)


GMLS_CASE = os.path.join(ROOT, "cases", "gmls.toml")


def _series(args, tmp, label, sizes, *sets, case=CASE):
    """``(n, L2 error, total seconds, bytes per unknown, iterations)`` of each size, as a user runs it
    (diagnostics and VTU on), each the best of ``--trade-repeat`` runs."""
    out = []
    for n in sizes:
        s = best_of(args.trade_repeat, args.ranks, os.path.join(tmp, f"{label}{n}"), f"particles.n=[{n},{n}]",
                    "solver.rtol=1e-12", *sets, vtu=True, case=case)
        out.append((n, s["error"]["l2"], s["timings"]["total"], s["memory"]["bytes_per_unknown"],
                    s["ksp"]["iterations"]))
        print(f"  {label:14s} {n:5d}^2  L2 {out[-1][1]:.3e}  total {out[-1][2]:7.3f} s  "
              f"{out[-1][3]:8.0f} B/unknown  {out[-1][4]:3d} iterations", flush=True)
    return out


def _at_error(series, target):
    """``(n, seconds, bytes per unknown)`` at ``target``, log-log interpolated between the two
    runs whose errors bracket it (errors fall with n); None outside the measured range."""
    import math
    for (n0, e0, t0, m0, _), (n1, e1, t1, m1, _) in zip(series, series[1:]):
        if e1 <= target <= e0 and e0 > e1:
            f = math.log(e0 / target) / math.log(e0 / e1)
            lerp = lambda a, b: math.exp(math.log(a) + f * (math.log(b) - math.log(a)))   # noqa: E731
            return lerp(n0, n1), lerp(t0, t1), lerp(m0, m1)
    return None


def _trade_table(title, fast, slow, names, targets):
    print(f"{title}\n  target   {names[0]}: N, total [s], B/unknown   {names[1]}: N, total [s], B/unknown   "
          f"time {names[1]} / {names[0]}")
    for eps in targets:
        a, b = _at_error(fast, eps), _at_error(slow, eps)
        cells = [f"{x[0]:6.0f}^2 {x[1]:8.3f} {x[2]:9.0f}" if x else f"{'not reached':>26s}" for x in (a, b)]
        ratio = f"{b[1] / a[1]:.2f}x" if a and b else "-"
        print(f"  {eps:.0e}   {cells[0]}      {cells[1]}      {ratio}")


def trade(args, tmp):
    """The speed-accuracy trade of the GMLS Laplacian against FD and Fatehi-Manzari, one sitting."""
    print(f"# sphpoisson --trade, {args.ranks} ranks, as run (diagnostics and VTU on), rtol 1e-12, "
          f"best of {args.trade_repeat}; sizes log-log interpolated to each target error")
    wavy = ('particles.distribution="perturbed"', "particles.eta=0.3")
    # A run to warm the machine's caches (not counted): the first run of a sitting is slower.
    run(args.ranks, os.path.join(tmp, "warm"), "particles.n=[32,32]", *wavy, vtu=True, case=GMLS_CASE)
    g4 = _series(args, tmp, "gmls order 4", args.trade_gmls4, *wavy, "sph.order=4", case=GMLS_CASE)
    fd2 = _series(args, tmp, "FD order 2", args.trade_fd2, 'method="fd"', "fd.order=2",
                  'particles.distribution="uniform"', "particles.eta=0", case=GMLS_CASE)
    _trade_table("unit square, eta = 0.3: gmls order 4 against FD order 2", g4, fd2, ("gmls-4", "FD-2"),
                 (1e-5, 1e-6, 1e-7, 1e-8))
    g6 = _series(args, tmp, "gmls order 6", args.trade_gmls6, *wavy, "sph.order=6", case=GMLS_CASE)
    fd4 = _series(args, tmp, "FD order 4", args.trade_fd4, 'method="fd"', "fd.order=4",
                  'particles.distribution="uniform"', "particles.eta=0", case=GMLS_CASE)
    _trade_table("unit square, eta = 0.3: gmls order 6 against FD order 4 (stretch: within 2x at 1e-8)", g6, fd4,
                 ("gmls-6", "FD-4"), (1e-6, 1e-7, 1e-8, 1e-9))
    disk = ('domain.shape="disk"',) + wavy
    gd = _series(args, tmp, "disk gmls 4", args.trade_gmls4, *disk, case=GMLS_CASE)
    fm = _series(args, tmp, "disk FM", args.trade_fm, *disk, 'sph.laplacian="fatehi_manzari"', "sph.h_over_dx=1.3",
                 case=GMLS_CASE)
    _trade_table("disk (no grid for FD), eta = 0.3: gmls order 4 against Fatehi-Manzari", gd, fm, ("gmls-4", "FM"),
                 (1e-4, 1e-5, 1e-6))


BARE_STACK = ("import numpy, scipy.sparse; from mpi4py import MPI; import petsc4py; petsc4py.init(); "
              "from petsc4py import PETSc")


def _timed(cmd):
    """Wall seconds and CPU seconds (user + system of the command and its children) of ``cmd``."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True)
    wall = time.perf_counter() - t
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    if proc.returncode != 0:
        sys.exit(f"bench: {' '.join(cmd)} failed ({proc.returncode}):\n{proc.stderr}")
    return wall, (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)


def startup(args, tmp):
    mpirun = [shutil.which("mpirun"), "-n", str(args.ranks)]
    bare = mpirun + [sys.executable, "-c", BARE_STACK]
    case = mpirun + [shutil.which("sphpoisson"), "run", CASE, "--out", os.path.join(tmp, "default"), "--quiet"]
    _timed(bare), _timed(case)                         # warm the file cache
    times = {"bare": [], "case": []}
    for _ in range(args.startup_repeat):
        for label, cmd in (("bare", bare), ("case", case)):
            times[label].append(_timed(cmd))
    med = {k: (statistics.median(w for w, _ in v), statistics.median(c for _, c in v)) for k, v in times.items()}
    print(f"# sphpoisson --startup, {args.ranks} ranks, median of {args.startup_repeat} alternated runs")
    print(f"bare stack (mpirun + python: {BARE_STACK}): {med['bare'][0]:.3f} s wall, {med['bare'][1]:.3f} s CPU")
    print(f"default case (sphpoisson run cases/poisson2d.toml, as run): {med['case'][0]:.3f} s wall, "
          f"{med['case'][1]:.3f} s CPU")
    _check("default case / bare stack start-up, wall", med["case"][0] / med["bare"][0], 1.3,
           f"CPU {med['case'][1] / med['bare'][1]:.2f}x")


_RAW_WRITER = """
import os, sys, time
import numpy as np
from mpi4py import MPI
comm = MPI.COMM_WORLD
n, arrays, directory = int(sys.argv[1]), int(sys.argv[2]), sys.argv[3]
mine = n // comm.size + (comm.rank < n % comm.size)
data = [np.random.default_rng(comm.rank).random(mine) for _ in range(arrays)]
points = np.random.default_rng(comm.rank).random((mine, 3))
comm.Barrier()
t = time.perf_counter()
with open(os.path.join(directory, f"raw_{comm.rank:04d}.bin"), "wb") as f:
    f.write(points.tobytes())
    for a in data:
        f.write(a.tobytes())
    f.flush()
    os.fsync(f.fileno())
comm.Barrier()
if comm.rank == 0:
    print(time.perf_counter() - t)
"""


def vtu_stage(args, tmp):
    n = args.n
    sets = (f"particles.n=[{n},{n}]",)
    summary, _ = run(args.ranks, os.path.join(tmp, "vtu"), *sets, vtu=True)
    piece = os.path.join(tmp, "vtu", "solution", "piece_0000.vtu")
    from sphpoisson.output import piece_header
    arrays = len(piece_header(piece).findall("UnstructuredGrid/Piece/PointData/DataArray"))
    raw = [shutil.which("mpirun"), "-n", str(args.ranks), sys.executable, "-c", _RAW_WRITER,
           str(summary["n_particles"]), str(arrays), tmp]
    stage, baseline = [], []
    for _ in range(args.repeat):
        s, _ = run(args.ranks, os.path.join(tmp, "vtu"), *sets, vtu=True)
        stage.append(s["timings"]["output"])
        proc = subprocess.run(raw, capture_output=True, text=True, check=True)
        baseline.append(float(proc.stdout.split()[-1]))
    a, b = statistics.median(stage), statistics.median(baseline)
    print(f"# sphpoisson --vtu-stage, {args.ranks} ranks, {n}^2 = {summary['n_particles']} particles, "
          f"{arrays} arrays + points, median of {args.repeat} alternated runs")
    print(f"VTU stage (summary timings.output): {a:.3f} s; raw numpy write + fsync of the same "
          f"points x arrays (float64): {b:.3f} s")
    _check("VTU stage / raw write", a / b, 1.5)


_REPEATED = """
import sys, time
import numpy as np
from mpi4py import MPI
import sphpoisson
from sphpoisson.case import load_case
from sphpoisson import pipeline
from sphpoisson.studies.study import SameSet
comm = MPI.COMM_WORLD
n, steps, case_path = int(sys.argv[1]), int(sys.argv[2]), sys.argv[3]
dx = 1.0 / n
c = (np.arange(-3, n + 3) + 0.5) * dx
x = np.stack(np.meshgrid(c, c, indexing="ij"), axis=-1).reshape(-1, 2)
kind = ((x < 0) | (x > 1)).any(axis=1).astype(np.int8)
lo, hi = len(x) * comm.rank // comm.size, len(x) * (comm.rank + 1) // comm.size
x, kind = x[lo:hi], kind[lo:hi]
volume = np.full(len(x), dx * dx)
inner = (kind == 0)[:, None]

def data(p, k):
    u = np.sin(k * np.pi * p[:, 0]) * np.sin(np.pi * p[:, 1]) + p[:, 0] * p[:, 1]
    return -(k * k + 1) * np.pi ** 2 * (u - p[:, 0] * p[:, 1]), u

def moved(p):
    v = np.stack([np.sin(np.pi * p[:, 0]) ** 2 * np.sin(2 * np.pi * p[:, 1]),
                  -np.sin(2 * np.pi * p[:, 0]) * np.sin(np.pi * p[:, 1]) ** 2], axis=1)
    return p + 0.02 * dx * v * inner

def timed(fn):
    comm.Barrier()
    t = time.perf_counter()
    out = fn()
    return out, comm.allreduce(time.perf_counter() - t, op=MPI.MAX)

out = {}
f1, u1 = data(x, 1)
f2, u2 = data(x, 2)
fresh = [timed(lambda: sphpoisson.solve(x, volume, f1, kind=kind, value=u1, exact=u1))[1] for _ in range(2)]
s, t_build = timed(lambda: sphpoisson.Solver(x, volume, kind=kind))
r1, t_first = timed(lambda: s.solve(f1, value=u1, exact=u1))
r2, t_second = timed(lambda: s.solve(f2, value=u2, exact=u2))
r2f = sphpoisson.solve(x, volume, f2, kind=kind, value=u2, exact=u2)
out.update(fresh=min(fresh), build=t_build, first=t_first, second=t_second,
           second_timings=r2.summary["timings"], second_l2_gap=abs(r2.summary["error"]["l2"] - r2f.summary["error"]["l2"]))
rep = new = 0.0
gaps, kept, iters = [], [], []
p = x
for step in range(steps):
    p = moved(p)
    f, u = data(p, 1)
    def step_solve():
        s.update(p)
        return s.solve(f, value=u, exact=u)
    r, t = timed(step_solve)
    rf, tf = timed(lambda: sphpoisson.solve(p, volume, f, kind=kind, value=u, exact=u))
    rep, new = rep + t, new + tf
    gaps.append(abs(r.summary["error"]["l2"] - rf.summary["error"]["l2"]))
    kept.append(r.summary["repeated"]["preconditioner"])
    iters.append((r.summary["ksp"]["iterations"], rf.summary["ksp"]["iterations"]))
step_timings = r.summary["timings"]
s.close()
tight = sphpoisson.solve(p, volume, f, kind=kind, value=u, exact=u, options={"solver.rtol": 1e-12})
out.update(last_to_tight=abs(r.summary["error"]["l2"] - tight.summary["error"]["l2"]),
           fresh_to_tight=abs(rf.summary["error"]["l2"] - tight.summary["error"]["l2"]))
out.update(steps=steps, repeated=rep, fresh_steps=new, l2_gap_max=max(gaps), preconditioner=kept, iterations=iters,
           step_timings=step_timings)
modes = [(k, f"sin({k}*pi*x)*sin(pi*y)", f"-{k * k + 1}*pi^2*sin({k}*pi*x)*sin(pi*y)") for k in range(1, 6)]
cases = [load_case(case_path, [f"particles.n=[{n},{n}]", f'problem.exact="{e}"', f'problem.source="{src}"'])
         for _, e, src in modes]
def separate():
    return [pipeline.run_case(comm, c, write=False)[0]["error"]["l2"] for c in cases]
def one_set():
    same = SameSet(comm, None)
    try:
        return [same.run(c, cases[i + 1] if i + 1 < len(cases) else None, None, time.perf_counter())["error"]["l2"]
                for i, c in enumerate(cases)]
    finally:
        same.close()
(e_sep, t_sep), (e_one, t_one) = timed(separate), timed(one_set)
out.update(study_runs=t_sep, study_one_set=t_one, study_l2_gap=max(abs(a - b) for a, b in zip(e_sep, e_one)))
if comm.rank == 0:
    import json
    print(json.dumps(out))
"""


def repeated_solves(args, tmp):
    import json
    for n in args.repeated_n:
        cmd = [shutil.which("mpirun"), "-n", str(args.ranks), sys.executable, "-c", _REPEATED, str(n),
               str(args.repeated_steps), CASE]
        proc = subprocess.run(cmd, capture_output=True, text=True)
        if proc.returncode != 0:
            sys.exit(f"bench: the repeated-solve worker failed ({proc.returncode}):\n{proc.stderr}")
        r = json.loads(proc.stdout.strip().splitlines()[-1])
        print(f"# sphpoisson --repeated, {args.ranks} ranks, box scene {n}^2 + 3 Dirichlet layers, MCG, as run "
              f"(diagnostics on)")
        print(f"fresh sphpoisson.solve {r['fresh']:.3f} s (best of 2); Solver: construction {r['build']:.3f} s + "
              f"first solve {r['first']:.3f} s, second solve (new source) {r['second']:.3f} s; its stages: " +
              " ".join(f"{k} {v:.3f}" for k, v in r["second_timings"].items() if v >= 0.0005))
        _check("second solve / (construction + first solve)", r["second"] / (r["build"] + r["first"]), 0.35,
               f"/ fresh solve {r['second'] / r['fresh']:.2f}x; its L2 error - the fresh one's {r['second_l2_gap']:.1e}")
        reused = sum(k == "reused" for k in r["preconditioner"])
        print(f"{r['steps']} update + solve steps (particles moved 0.02 dx each): {r['repeated']:.3f} s against "
              f"{r['fresh_steps']:.3f} s fresh; preconditioner reused on {reused} of {r['steps']}; iterations "
              f"(step, fresh) {r['iterations'][:3]} ...; last step's stages: " +
              " ".join(f"{k} {v:.3f}" for k, v in r["step_timings"].items() if v >= 0.0005))
        _check(f"{r['steps']} update + solve / {r['steps']} fresh solves", r["repeated"] / r["fresh_steps"], 0.6)
        _check("max over steps |L2 error - the fresh solve's|", r["l2_gap_max"], 1e-8,
               f"last step against a solve at rtol 1e-12: this {r['last_to_tight']:.1e}, the fresh solve "
               f"{r['fresh_to_tight']:.1e}")
        _check("5 sources on one set (the study's Solver) / 5 runs", r["study_one_set"] / r["study_runs"], 0.5,
               f"{r['study_one_set']:.3f} s vs {r['study_runs']:.3f} s; L2 gap {r['study_l2_gap']:.1e}")


def _check(what, value, limit, extra=""):
    """One line: a measured figure, its target and whether it is met."""
    print(f"{what}: {value:.3g} (target <= {limit:g}: {'yes' if value <= limit else 'no'})"
          + (f"; {extra}" if extra else ""))


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=1024, help="cells per axis of the large case (default 1024)")
    ap.add_argument("--ranks", type=int, default=2)
    ap.add_argument("--repeat", type=int, default=3, help="repetitions of each timing (best is kept)")
    ap.add_argument("--small-n", type=int, default=120, help="cells per axis of the end-to-end case")
    ap.add_argument("--corrected", action=argparse.BooleanOptionalAction, default=True,
                    help="also the corrected Laplacian at eta = 0.4999 (default on)")
    ap.add_argument("--three-d", type=int, default=100, metavar="N",
                    help="cells per axis of the 3D cube solved as run beside FD, best of 2 (0: skip; default 100)")
    ap.add_argument("--scale", action="store_true", help="time and memory per unknown as N grows (see above)")
    ap.add_argument("--scale-2d", type=int, nargs="*", default=[1024, 2048, 4096], metavar="N",
                    help="cells per axis of the 2D sizes of --scale")
    ap.add_argument("--scale-3d", type=int, nargs="*", default=[100, 160], metavar="N",
                    help="cells per axis of the 3D sizes of --scale")
    ap.add_argument("--scale-repeat", type=int, default=3, metavar="K",
                    help="runs of each size and form in --scale, back to back; the fastest is kept (default 3)")
    ap.add_argument("--trade", action="store_true",
                    help="the GMLS trade: error against time for gmls orders 4 and 6, FD orders 2 and 4, and "
                         "Fatehi-Manzari on the disk, interpolated to target errors")
    ap.add_argument("--trade-repeat", type=int, default=3, metavar="K", help="runs of each --trade size (best kept)")
    ap.add_argument("--trade-gmls4", type=int, nargs="*", default=[32, 48, 64, 96, 128, 192, 256], metavar="N")
    ap.add_argument("--trade-gmls6", type=int, nargs="*", default=[24, 32, 48, 64, 96, 128], metavar="N")
    ap.add_argument("--trade-fd2", type=int, nargs="*", default=[128, 256, 512, 1024, 2048, 4096], metavar="N")
    ap.add_argument("--trade-fd4", type=int, nargs="*", default=[64, 128, 256, 512, 1024], metavar="N")
    ap.add_argument("--trade-fm", type=int, nargs="*", default=[64, 128, 256, 512, 1024], metavar="N")
    ap.add_argument("--startup", action="store_true",
                    help="the default case end to end against the bare stack's start-up (see above)")
    ap.add_argument("--startup-repeat", type=int, default=15, metavar="K",
                    help="alternated runs of each in --startup (median kept; default 15)")
    ap.add_argument("--vtu-stage", action="store_true",
                    help="the VTU stage of a --n^2 run against a raw numpy write of the same data (see above)")
    ap.add_argument("--repeated", action="store_true", help="repeated solves with sphpoisson.Solver (see above)")
    ap.add_argument("--repeated-n", type=int, nargs="*", default=[512, 1024], metavar="N")
    ap.add_argument("--repeated-steps", type=int, default=20, metavar="K")
    args = ap.parse_args()
    for name in ("repeat", "scale_repeat", "trade_repeat", "startup_repeat"):
        if getattr(args, name) < 1:
            ap.error(f"--{name.replace('_', '-')}: at least 1 run")
    tmp = tempfile.mkdtemp(prefix="sphpoisson-bench-")
    for flag, mode in (("startup", startup), ("vtu_stage", vtu_stage), ("repeated", repeated_solves)):
        if getattr(args, flag):
            try:
                return mode(args, tmp)
            finally:
                shutil.rmtree(tmp, ignore_errors=True)
    if args.trade:
        try:
            return trade(args, tmp)
        finally:
            shutil.rmtree(tmp, ignore_errors=True)
    if args.scale:
        try:
            return scale(args, tmp)
        finally:
            shutil.rmtree(tmp, ignore_errors=True)
    try:
        size = f"particles.n=[{args.n},{args.n}]"
        common = (size, "solver.rtol=1e-8", 'sph.kernel="cubic_spline"', "sph.h_over_dx=1.3",
                  'sph.laplacian="mcg"', 'boundary.method="dummy"')
        bare = ("diagnostics.consistency=false",)      # "bare": diagnostics and VTU off

        def best(label, *sets, vtu=False):
            return best_of(args.repeat, args.ranks, os.path.join(tmp, label), *common, *sets, vtu=vtu)

        # As a user runs it (the defaults: consistency diagnostics and VTU output on), then bare.
        sph_run, fd_run = best("sph_run", vtu=True), best("fd_run", 'method="fd"', vtu=True)
        sph, fd = best("sph", *bare), best("fd", *bare, 'method="fd"')
        print(f"# sphpoisson benchmark, {args.ranks} ranks, {args.n}x{args.n} = {sph['n_particles']} unknowns, "
              f"cubic spline h/dx=1.3, MCG, dummy boundaries, rtol 1e-8 (best of {args.repeat})")
        for label, s in (("SPH as run", sph_run), ("FD as run", fd_run), ("SPH bare", sph), ("FD bare", fd)):
            t = s["timings"]
            print(f"{label:10s} " + "  ".join(f"{k} {v:.3f}" for k, v in t.items()) +
                  f"   | iterations {s['ksp']['iterations']}, nnz {s['nnz']}, L2 error {s['error']['l2']:.3e}, "
                  f"{s['memory']['bytes_per_unknown']:.0f} B/unknown")
        # The solver options each run used (defaults included): both get the same BoomerAMG setup.
        for label, s, prefix in (("SPH", sph, "sph_"), ("FD", fd, "fd_")):
            used = {k[len(prefix):]: v for k, v in sorted(s.get("petsc_options", {}).items())
                    if k.startswith(prefix)}
            print(f"{label:4s} {s['ksp']['ksp_type']} + {s['ksp']['pc_type']}: " +
                  (" ".join(f"-{k} {v}" for k, v in used.items()) or "(PETSc/hypre defaults)"))
        _check("SPH / FD total as run", sph_run["timings"]["total"] / fd_run["timings"]["total"], 2.0)
        _check("SPH / FD total bare", sph["timings"]["total"] / fd["timings"]["total"], 1.6)
        t = sph_run["timings"]
        _check("consistency diagnostics / SPH total as run", t["consistency"] / t["total"], 0.10)
        _check(f"VTU output of {sph_run['n_particles'] + sph_run['n_boundary_particles']} particles [s]",
               t["output"], 0.5)
        # A pair costs: stage seconds times ranks (each rank works on its share) per pair a < b.
        pairs = sph["n_particles"] * sph["neighbours"]["mean"] / 2
        for stage in ("neighbours", "assembly"):
            print(f"{stage}: {1e9 * sph['timings'][stage] * args.ranks / pairs:.0f} ns per pair and core "
                  f"({pairs:.3g} pairs)")
        build = sph["timings"]["neighbours"] + sph["timings"]["assembly"]
        solve = sph["timings"]["ksp_setup"] + sph["timings"]["ksp_solve"]
        print(f"neighbour search + assembly {build:.3f} s vs KSP setup + solve {solve:.3f} s "
              f"(target: no longer: {'yes' if build <= solve else 'no'})")
        _check("peak memory per unknown, bare [B] (sum of peak RSS over ranks / unknowns)",
               sph["memory"]["bytes_per_unknown"], 1024, f"FD {fd['memory']['bytes_per_unknown']:.0f} B")
        walls = [run(args.ranks, os.path.join(tmp, "small"), f"particles.n=[{args.small_n},{args.small_n}]")[1]
                 for _ in range(max(args.repeat, 3))]
        print(f"end to end, {args.small_n}x{args.small_n} = {args.small_n**2} particles, mpirun -n {args.ranks}: "
              f"best {min(walls):.3f} s, median {statistics.median(walls):.3f} s wall "
              f"(target < 1.5 s: {'yes' if min(walls) < 1.5 else 'no'})")
        if args.three_d:
            n3 = args.three_d
            cube = (f"domain.dim=3", f"particles.n={[n3] * 3}", "domain.box=[[0.0,1.0],[0.0,1.0],[0.0,1.0]]",
                    'problem.exact="sin(pi*x)*sin(pi*y)*sin(pi*z)"',
                    'problem.source="-3*pi^2*sin(pi*x)*sin(pi*y)*sin(pi*z)"')
            # Best of two (the 2D cases take the best of --repeat): a single 3D run pays whatever
            # first touches of memory the VM charges in that minute.
            s3, f3 = (best_of(2, args.ranks, os.path.join(tmp, name), *cube, *extra, vtu=True)
                      for name, extra in (("sph3", ()), ("fd3", ('method="fd"',))))
            for label, s in ((f"SPH 3D", s3), ("FD 3D", f3)):
                print(f"{label:10s} " + "  ".join(f"{k} {v:.3f}" for k, v in s["timings"].items()) +
                      f"   | iterations {s['ksp']['iterations']}, {s['memory']['bytes_per_unknown']:.0f} B/unknown")
            _check(f"3D {n3}^3 SPH / FD total as run", s3["timings"]["total"] / f3["timings"]["total"], 2.5)
            _check(f"3D {n3}^3 SPH peak memory per unknown as run [B]", s3["memory"]["bytes_per_unknown"], 1536)
        if args.corrected:
            # The Fatehi-Manzari Laplacian on the most disordered perturbed set, same size,
            # and every other solvable form on the same set for comparison (one run each).
            disorder = ('particles.distribution="perturbed"', "particles.eta=0.4999")
            fm = best_of(max(1, min(args.repeat, 2)), args.ranks, os.path.join(tmp, "fm"), *common, *bare,
                         'sph.laplacian="fatehi_manzari"', *disorder)
            t = fm["timings"]
            its = fm["ksp"]["iterations"]
            r = t["total"] / fd["timings"]["total"]
            print("FM   " + "  ".join(f"{k} {v:.3f}" for k, v in t.items()) +
                  f"   | {fm['ksp']['ksp_type']} iterations {its}, nnz {fm['nnz']}, L2 error {fm['error']['l2']:.3e}")
            print(f"corrected Laplacian (fatehi_manzari, eta = 0.4999, bare): {its} iterations, "
                  f"{fm['memory']['bytes_per_unknown']:.0f} B/unknown")
            _check("fatehi_manzari eta = 0.4999 total / FD total, bare", r, 2.5)
            print("every form at eta = 0.4999, same size (one run each; the indefinite second_derivative form "
                  "is left out: thousands of iterations):")
            print("  form                        ksp    iterations  KSP setup+solve [s]  total [s]  total/FD  L2 error")
            # The last row: BoomerAMG built from the matrix itself (solver.pc_drop = 0), not from
            # its copy without the small entries (the default of the corrected forms).
            for label, form, extra in (("mcg", "mcg", ()), ("mea", "mea", ()), ("renormalized", "renormalized", ()),
                                       ("fatehi_manzari", "fatehi_manzari", ()),
                                       ("fatehi_manzari pc_drop=0", "fatehi_manzari", ("solver.pc_drop=0",))):
                s = fm if label == "fatehi_manzari" else \
                    run(args.ranks, os.path.join(tmp, form), *common, *bare, f'sph.laplacian="{form}"', *disorder,
                        *extra)[0]
                t = s["timings"]
                print(f"  {label:27s} {s['ksp']['ksp_type']:6s} {s['ksp']['iterations']:10d}  "
                      f"{t['ksp_setup'] + t['ksp_solve']:19.3f}  {t['total']:9.3f}  "
                      f"{t['total'] / fd['timings']['total']:8.2f}  {s['error']['l2']:.3e}")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
