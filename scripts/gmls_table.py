"""The convergence table of the GMLS Laplacian (docs/results/gmls.md): relative L2 errors, observed orders
and GMRES iterations of ``sph.laplacian = "gmls"`` on the shapes and walls it is built for.

    python scripts/gmls_table.py [--ranks 2] [--quick]

Every row is a series of ``sphpoisson run`` solves (``cases/gmls.toml`` with the row's keys,
rtol 1e-12, VTU off) on ``--ranks`` ranks; the scene rows solve a scene file written here (a
perturbed disk with one ring of boundary particles on its circle, ``boundary.method =
"given"``); the order is the least-squares slope of log(error)
against log(1/n) over the series, printed with the slope of its last doubling.  Prints a
Markdown table.  ``--quick`` runs the first three sizes of each row only.
"""

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
CASE = os.path.join(ROOT, "cases", "gmls.toml")
MESH = os.path.join(ROOT, "cases", "meshes", "disk.msh")
WAVY = ('problem.exact="sin(2*x+0.5)*cos(1.5*y+0.3)"', 'problem.source="-6.25*sin(2*x+0.5)*cos(1.5*y+0.3)"')
CUBE = ("domain.dim=3", "domain.box=[[0,1],[0,1],[0,1]]", 'problem.exact="sin(pi*x)*sin(pi*y)*sin(pi*z)"',
        'problem.source="-3*pi^2*sin(pi*x)*sin(pi*y)*sin(pi*z)"')
MIXED = ('boundary.conditions.ymin={type="neumann"}', 'boundary.conditions.xmax={type="neumann"}')
PURE = MIXED + ('boundary.conditions.xmin={type="neumann"}', 'boundary.conditions.ymax={type="neumann"}')

# (label, sizes, keys); "scene" / "scene-neumann": the one-ring disk scene of one_ring_scene.
ROWS = [
    ("scene: disk, one ring of Dirichlet particles, eta 0.3", (32, 64, 128), ("scene",)),
    ("scene: the same, lower half of the ring Neumann", (32, 64, 128), ("scene-neumann",)),
    ("box, order 4, eta 0.3", (32, 64, 128, 256), ()),
    ("box, order 4, eta 0.4999", (32, 64, 128, 256), ("particles.eta=0.4999",)),
    ("disk, order 4, eta 0.3", (32, 64, 128, 256), ('domain.shape="disk"',)),
    ("disk, order 4, eta 0.4999", (32, 64, 128, 256), ('domain.shape="disk"', "particles.eta=0.4999")),
    ("L-shape, order 4, eta 0.3", (32, 64, 128, 256), ('domain.shape="lshape"',)),
    ("L-shape, order 4, eta 0.4999", (32, 64, 128, 256), ('domain.shape="lshape"', "particles.eta=0.4999")),
    ("mesh disk (disk.msh), order 4, eta 0.3", (32, 64, 128), ('domain.shape="mesh"', f'domain.file="{MESH}"')),
    ("box, order 6, eta 0.3", (24, 32, 48, 64, 96), ("sph.order=6",)),
    ("disk, order 6, eta 0.3", (24, 32, 48, 64, 96), ("sph.order=6", 'domain.shape="disk"')),
    ("box, order 2, eta 0.3", (32, 64, 128, 256), ("sph.order=2",)),
    ("mixed Dirichlet/Neumann box, order 4, eta 0.3", (32, 64, 128, 256), WAVY + MIXED),
    ("mixed box, ghost1 walls, order 4, eta 0.3", (32, 64, 128, 256), WAVY + MIXED + ('boundary.method="ghost1"',)),
    ("pure-Neumann box, order 4, eta 0.3", (32, 64, 128, 256), WAVY + PURE),
    ("mixed box, order 4, eta 0.4999", (32, 64, 128, 256), WAVY + MIXED + ("particles.eta=0.4999",)),
    ("cube, order 4, eta 0.3", (12, 16, 24, 32), CUBE),
    ("cube, order 4, eta 0.4999", (12, 16, 24, 32), CUBE + ("particles.eta=0.4999",)),
    ("ball, order 4, eta 0.3", (12, 16, 24, 32), CUBE + ('domain.shape="ball"',)),
    ("ball, order 4, eta 0.4999", (12, 16, 24, 32), CUBE + ('domain.shape="ball"', "particles.eta=0.4999")),
    ("cube, order 4, mixed Dirichlet/Neumann, eta 0.3", (12, 16, 24), CUBE + MIXED),
]


def one_ring_scene(path, n, neumann, eta=0.3, seed=7):
    """Write ``path`` (.npz): the unit square's lattice cells inside the disk of radius
    ``0.5 - dx/2`` (the cell centres more than ``dx/4`` inside it), each moved by up to
    ``eta dx`` per axis, and one ring of boundary particles on the circle at spacing ``dx``
    (kind 1 with the exact value; with ``neumann`` those of the lower half kind 2 with the
    exact flux and the outward normal)."""
    dx = 1.0 / n
    g = (np.arange(n) + 0.5) * dx
    x = np.array(np.meshgrid(g, g, indexing="ij")).reshape(2, -1).T
    x = x + np.random.default_rng(seed).uniform(-eta, eta, x.shape) * dx
    radius = 0.5 - 0.5 * dx
    x = x[np.linalg.norm(x - 0.5, axis=1) < radius - 0.25 * dx]
    m = int(np.ceil(2 * np.pi * radius / dx))
    th = (np.arange(m) + 0.5) * 2 * np.pi / m
    normal = np.column_stack([np.cos(th), np.sin(th)])
    ring = 0.5 + radius * normal
    points = np.vstack([x, ring])
    kind = np.r_[np.zeros(len(x), np.int32), np.ones(m, np.int32)]
    if neumann:
        kind[len(x):][ring[:, 1] < 0.5] = 2
    u = np.sin(2 * points[:, 0] + 0.5) * np.cos(1.5 * points[:, 1] + 0.3)
    grad = np.column_stack([2 * np.cos(2 * points[:, 0] + 0.5) * np.cos(1.5 * points[:, 1] + 0.3),
                            -1.5 * np.sin(2 * points[:, 0] + 0.5) * np.sin(1.5 * points[:, 1] + 0.3)])
    normals = np.vstack([np.zeros_like(x), normal])
    np.savez(path, points=points, kind=kind, volume=np.r_[np.full(len(x), dx * dx), np.full(m, 0.5 * dx * dx)],
             value=np.where(kind == 1, u, 0.0), flux=np.einsum("na,na->n", grad, normals), normal=normals)


def scene_case(path, scene):
    """A case file beside ``scene`` that solves it with gmls."""
    with open(path, "w") as fh:
        fh.write(f'[particles]\nfile = "{scene}"\n[sph]\nlaplacian = "gmls"\n[boundary]\nmethod = "given"\n'
                 f'[problem]\nexact = {WAVY[0].split("=", 1)[1]}\nsource = {WAVY[1].split("=", 1)[1]}\n'
                 '[solver]\nrtol = 1e-12\n')


def solve(ranks, out, n, keys):
    dim = 3 if "domain.dim=3" in keys else 2
    case = CASE
    if keys and keys[0].startswith("scene"):
        inputs = out + "-scene"
        os.makedirs(inputs, exist_ok=True)
        scene = os.path.join(inputs, "scene.npz")
        one_ring_scene(scene, n, keys[0] == "scene-neumann")
        case = os.path.join(inputs, "scene.toml")
        scene_case(case, scene)
        sets = ["output.vtu=false", "diagnostics.consistency=false"]
    else:
        sets = [f"particles.n={[n] * dim}", "output.vtu=false", "diagnostics.consistency=false", *keys]
    cmd = [shutil.which("mpirun"), "-n", str(ranks), shutil.which("sphpoisson"), "run", case, "--out", out, "--quiet",
           *[a for s in sets for a in ("--set", s)]]
    proc = subprocess.run(cmd, capture_output=True, text=True)
    if proc.returncode not in (0, 3):
        sys.exit(f"gmls_table: {' '.join(cmd)} failed ({proc.returncode}):\n{proc.stderr}")
    with open(os.path.join(out, "summary.json")) as fh:
        return json.load(fh)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--ranks", type=int, default=2)
    ap.add_argument("--quick", action="store_true", help="the first three sizes of each row")
    args = ap.parse_args()
    tmp = tempfile.mkdtemp(prefix="sphpoisson-gmls-")
    print(f"| case ({args.ranks} ranks, rtol 1e-12) | n | relative L2 | order (fit; last doubling) | "
          f"GMRES iterations |")
    print("|---|---|---|---|---|")
    try:
        for index, (label, sizes, keys) in enumerate(ROWS):
            sizes = sizes[:3] if args.quick else sizes
            runs = [solve(args.ranks, os.path.join(tmp, f"row{index}-n{n}"), n, keys) for n in sizes]
            errors = np.array([s["error"]["l2"] for s in runs])
            fit = -np.polyfit(np.log(sizes), np.log(errors), 1)[0]
            last = np.log(errors[-2] / errors[-1]) / np.log(sizes[-1] / sizes[-2])
            its = [s["ksp"]["iterations"] if s["ksp"]["converged"] else f"{s['ksp']['iterations']} (not converged)"
                   for s in runs]
            print(f"| {label} | {', '.join(map(str, sizes))} | {', '.join(f'{e:.2e}' for e in errors)} | "
                  f"{fit:.2f}; {last:.2f} | {', '.join(map(str, its))} |", flush=True)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
