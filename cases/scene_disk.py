"""Write the scene file of cases/scene_disk.toml: a perturbed particle set in a disk with three
rings of Dirichlet boundary particles carrying the exact solution, and the source as an array.

    python cases/scene_disk.py [--n 40] [--eta 0.3] [--out cases/scene_disk.vtu]

The set is the one the built-in case (domain.shape = "disk", particles.distribution =
"perturbed", boundary.method = "dummy") generates, built from the same library functions: the
lattice cells of the unit square whose centre lies in the inscribed disk, each moved by up to
eta * dx per axis (sphpoisson.particles.generate_interior), and the dummy sites of the extended
lattice outside the disk within the kernel support, kappa h = 2 * 1.5 dx = 3 dx: three rings
(Disk.dummy_sites).  Every particle has the lattice cell's volume dx^2, so the scene's dx (the
mean of volume^(1/2)) is the lattice's, and h_over_dx = 1.5 gives the built-in h.

The suffix of --out picks the format: .vtu (meshio), .npz, .csv.
"""

import argparse

import numpy as np

EXACT = "sin(pi*x)*sin(pi*y)"
SOURCE = "-2*pi^2*sin(pi*x)*sin(pi*y)"
BOX = [[0.0, 1.0], [0.0, 1.0]]


def builtin_case(n, eta=0.3, seed=1, h_over_dx=1.5, kernel="cubic_spline"):
    """The built-in case whose particles :func:`disk_scene` writes to a file (a raw case table)."""
    return {"domain": {"dim": 2, "box": BOX, "shape": "disk"},
            "particles": {"n": [n, n], "distribution": "perturbed", "eta": eta, "seed": seed},
            "sph": {"kernel": kernel, "h_over_dx": h_over_dx}, "boundary": {"method": "dummy"},
            "problem": {"exact": EXACT, "source": SOURCE}}


def disk_scene(n, eta=0.3, seed=1, h_over_dx=1.5, kernel="cubic_spline"):
    """Points and arrays of the scene: ``(points (N, 2), {"volume", "kind", "value", "f"})``."""
    from sphpoisson import kernels
    from sphpoisson.case import resolve
    from sphpoisson.geometry import make_domain
    from sphpoisson.expressions import compile_expression
    from sphpoisson.particles import Lattice, generate_interior

    case = resolve(builtin_case(n, eta, seed, h_over_dx, kernel))
    lattice = Lattice.from_case(case)
    disk = make_domain("disk", BOX)
    interior = generate_interior(case, lattice, 0, lattice.count, domain=disk)
    radius = kernels.get(kernel, 2).support * h_over_dx * lattice.spacing
    _, rings = disk.dummy_sites(lattice.lo, lattice.dx, lattice.n, radius)
    points = np.concatenate([interior.x, rings])
    kind = np.concatenate([np.zeros(len(interior), np.int32), np.ones(len(rings), np.int32)])
    exact = compile_expression(EXACT).at(points)
    arrays = {"volume": np.full(len(points), lattice.volume), "kind": kind,
              "value": np.where(kind == 1, exact, 0.0),
              "f": compile_expression(SOURCE).at(points)}
    return points, arrays


def write(path, points, arrays):
    """Write a scene file; the suffix of ``path`` picks the format (.vtu and meshio's, .npz, .csv)."""
    if path.endswith(".npz"):
        np.savez(path, points=points, **arrays)
    elif path.endswith(".csv"):
        # one column per scalar, vectors as name_x, name_y (, name_z): the reader's convention
        cols = {a: points[:, k] for k, a in enumerate("xyz"[:points.shape[1]])}
        for name, a in arrays.items():
            a = np.asarray(a)
            cols.update({name: a} if a.ndim == 1 else
                        {f"{name}_{c}": a[:, k] for k, c in enumerate("xyz"[:a.shape[1]])})
        np.savetxt(path, np.stack(list(cols.values()), axis=1), delimiter=",", header=",".join(cols), comments="",
                   fmt="%.17g")
    else:
        import meshio
        pts = np.pad(points, ((0, 0), (0, 3 - points.shape[1])))
        # a copy: meshio's VTK writer pads 2-component vectors in the dict it is given
        meshio.write(path, meshio.Mesh(pts, [("vertex", np.arange(len(pts)).reshape(-1, 1))],
                                       point_data=dict(arrays)))


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=40, help="lattice cells per axis of the unit square")
    ap.add_argument("--eta", type=float, default=0.3, help="perturbation, fraction of dx")
    ap.add_argument("--out", default="cases/scene_disk.vtu")
    args = ap.parse_args()
    points, arrays = disk_scene(args.n, args.eta)
    write(args.out, points, arrays)
    print(f"wrote {args.out}: {int(np.sum(arrays['kind'] == 0))} unknowns, "
          f"{int(np.sum(arrays['kind'] == 1))} Dirichlet particles")


if __name__ == "__main__":
    main()
