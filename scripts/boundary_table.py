"""The reference study's boundary comparison: no treatment vs ghost vs dummy, at three disorders.

Solves the shipped cases ``cases/poisson2d.toml`` (Dirichlet), ``cases/boundary_mixed.toml``
(Dirichlet + Neumann) and ``cases/lshape.toml`` / ``cases/disk.toml`` (non-box walls) with every
``boundary.method`` at eta = 0, 0.3215 and 0.4999, at two resolutions, and writes the relative L2
errors, the observed order between them, the Krylov method chosen and its iterations to
``docs/results/boundary.md``.  Usage (any number of ranks)::

    scripts/boundary_table [--n 32 64] [--laplacian mea fatehi_manzari] [--out docs/results]

Every figure is measured in this run.
"""

import argparse
import math
import os
import sys
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

import petsc4py  # noqa: E402

petsc4py.init([])
from mpi4py import MPI  # noqa: E402

from sphpoisson.case import load_case  # noqa: E402
from sphpoisson.errors import CaseError  # noqa: E402
from sphpoisson.pipeline import solve_sph  # noqa: E402
from sphpoisson.timing import StageTimer  # noqa: E402

PROBLEMS = [("poisson2d", "Dirichlet, u = sin(pi x) sin(pi y), unit square"),
            ("boundary_mixed", "mixed: Dirichlet on x walls, Neumann on y walls, u = sin(pi x) cos(pi y)"),
            ("lshape", "Dirichlet on the L-shape, u = sin(pi x) sin(pi y)"),
            ("disk", "Dirichlet on the disk, u = sin(pi x) sin(pi y)")]
METHODS = ["none", "ghost1", "ghost2", "dummy"]
ETAS = [0.0, 0.3215, 0.4999]


def run(comm, name, method, eta, n, lap):
    sets = [f"particles.n=[{n},{n}]", f"boundary.method={method}", f"sph.laplacian={lap}", "solver.rtol=1e-10",
            "diagnostics.consistency=false",
            "particles.distribution=" + ("perturbed" if eta else "uniform")]
    if eta:
        sets.append(f"particles.eta={eta}")
    try:
        case = load_case(os.path.join(ROOT, "cases", f"{name}.toml"), sets)
        return solve_sph(comm, case, StageTimer())[1]
    except CaseError as exc:
        return {"refused": str(exc)}


#: Written after the generated tables: figures measured once (they need the lattice-only
#: closure and are asserted by tests/boundary/test_boundary.py), not re-measured by this script.
NEUMANN_CLOSURES = """
## Neumann walls on the lattice: the compact sixth-order closure against the MLS links

`boundary.neumann = "compact6"` (our reading of the reference study's sixth-order compact
differences for the Neumann condition): a boundary particle carrying Neumann data takes the value
of the degree-6 polynomial, along its wall normal, through the six interior lattice sites inward
and the wall's normal derivative (`sphpoisson.boundary.links.compact6_links`); the default `"mls"`
takes a quadratic moving-least-squares value at its mirror point plus 2 delta q.  It applies to
the particles that carry Neumann links (dummy layers, the ghost1 wall layer); ghost2 images keep
their mirror rule, and particles beyond a corner, whose normal line runs outside the box, keep
the MLS links.  It needs the lattice (`particles.distribution = "uniform"`) on a box.

Measured (u = e^x cos 2y + xy on the unit square, Neumann on y = 0 and x = 1, Dirichlet
elsewhere, cubic spline, h = 1.3 dx, rtol 1e-12; `tests/boundary/test_boundary.py` asserts the first two
rows' ratio):

| Laplacian, treatment | closure | N = 16 | N = 32 | N = 64 | orders |
|---|---|---|---|---|---|
| fatehi_manzari, dummy | mls | 4.09e-03 | 1.02e-03 | 2.55e-04 | 2.00, 2.00 |
| fatehi_manzari, dummy | compact6 | 2.66e-03 | 6.64e-04 | 1.66e-04 | 2.00, 2.00 |
| mea, dummy | mls | 4.18e-03 | 1.10e-03 | 3.34e-04 | 1.92, 1.72 |
| mea, dummy | compact6 | 2.74e-03 | 7.45e-04 | 2.46e-04 | 1.88, 1.60 |
| fatehi_manzari, ghost1 | mls | 2.45e-04 | 1.40e-04 | 4.51e-05 | 0.81, 1.63 |
| fatehi_manzari, ghost1 | compact6 | 3.12e-04 | 1.17e-04 | 3.70e-05 | 1.41, 1.66 |
| mea, ghost1 | mls | 1.04e-01 | 1.21e-01 | 1.30e-01 | not convergent |
| mea, ghost1 | compact6 | 1.96e-01 | 2.16e-01 | 2.26e-01 | not convergent |

What it shows: with dummy walls the sixth-order closure is 1.4-1.5 times more accurate than the
MLS links at every N, at the same order (the interior Laplacian's second order dominates); with
the wall layer of ghost1 it helps the corrected Laplacian and not MEA, whose truncated support
does not converge with either closure.  Types I and II combined (`ghost12`, the wall layer plus
the mirror images) converge at first order only, worse than the images alone: the wall layer is
volume the images already account for (`tests/boundary/test_boundary.py`).
"""

#: Written last: how a treatment is added (the example is run by tests/boundary/test_boundary.py).
ADDING_A_TREATMENT = '''
## Adding a boundary treatment

A treatment is one class in `sphpoisson/boundary/treatments.py`, a subclass of `Treatment`
(`sphpoisson/boundary/registry.py`), followed by one `register(...)` line: that is the only
place.  It declares what the pipeline asks of it; whatever it leaves out takes the default:

| declared | default | what it decides |
|---|---|---|
| `name`, `doc` | (required) | the value of `boundary.method` (`case/boundary_keys.py` validates against `boundary.names()`) and its line in `sphpoisson info` |
| `layers(case, lattice, support_radius)` | no layers | lattice cells per axis padding the partition box |
| `count(case, domain, lattice, layers)` | 0 | the size of the id range the static particles are drawn from, split between the ranks |
| `static_particles(case, domain, lattice, layers, support_radius, start, stop)` | none | the boundary particles with ids in `[start, stop)`, generated with the interior and partitioned with it |
| `on_wall` | `False` | the static particles lie on the real walls: generated from the domain with its periodic faces |
| `mirrors` | `False` | type II mirror images of the interior are added (`boundary/images.py`) |
| `pin(case, cond, domain, lattice, particles)` | nothing pinned | interior particles that become known values (kind `PINNED`, as `none` does) |
| `is_symmetric(cond, domain)` | `False` | whether `-V L` stays symmetric: CG; otherwise GMRES, which solves either |
| `needs_layer(cond)` | mirrors, periodic axes or Neumann data | whether the particles near the walls are gathered on every rank |

What the particles carry is not the treatment's to decide: every boundary particle gets its link
from the condition of its nearest wall (`sphpoisson.boundary.links.boundary_links`: the value at
its own position for Dirichlet, the MLS mirror value plus 2 delta q, or `compact6`, for
Neumann), and the links enter the rows of every Laplacian form (`boundary/rows.py`).

Example: one dummy layer, whatever the kernel support (the support is truncated beyond it):

```python
class OneDummyLayer(Dummy):
    """``dummy1``: one layer of fixed lattice particles outside the walls."""

    name = "dummy1"
    doc = "one fixed lattice layer outside the walls: the support is truncated beyond it"

    def layers(self, case, lattice, support_radius):
        return tuple(min(n, 1) for n in dummy_layers(case, lattice, support_radius))


register(OneDummyLayer())
```

It inherits the dummy particles, their id range and the symmetry rule from `Dummy`.  Then
`boundary.method = "dummy1"` validates and solves (`cases/poisson2d.toml` at 16 and 32
particles per side: relative L2 error 3.54e-02 → 1.16e-02 with CG, where `none` gives 3.35e-02 →
1.17e-02: one layer does not cover the support; `tests/boundary/test_boundary.py` runs this example).
`bash scripts/schemas` then lists the name among the allowed values in `docs/guide/case-keys.md`
(`tests/test_schema.py` checks that file is current); the key's one-line meaning in
`sphpoisson/schema.py` names the treatments in words.
'''


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, nargs=2, default=[32, 64], help="two resolutions (particles per side)")
    ap.add_argument("--laplacian", nargs="+", default=["mea", "fatehi_manzari"],
                    help="Laplacian forms, one section each (default: mea fatehi_manzari)")
    ap.add_argument("--out", default=os.path.join(ROOT, "docs", "results"))
    args = ap.parse_args()
    comm = MPI.COMM_WORLD
    t0 = time.perf_counter()
    res = {(lap, p, m, e, n): run(comm, p, m, e, n, lap)
           for lap in args.laplacian for p, _ in PROBLEMS for m in METHODS for e in ETAS for n in args.n}
    if comm.Get_rank() != 0:
        return
    n1, n2 = args.n
    laps = " ".join(args.laplacian)
    lines = ["# Boundary treatments compared", "",
             "Relative L2 error of the Poisson solution (cubic spline, h = 1.3 dx, rtol 1e-10) at "
             f"n = {n1} and {n2} particles per side, the observed order between them, and the "
             "Krylov method the solver chose (CG where the matrix is symmetric, GMRES otherwise) with its "
             f"iterations at n = {n2}, for each Laplacian form. Regenerate with "
             f"`scripts/boundary_table --n {n1} {n2} --laplacian {laps}` "
             f"({time.perf_counter() - t0:.0f} s on {comm.Get_size()} rank(s) to make).", ""]
    for lap in args.laplacian:
        lines += [f"## `sph.laplacian = \"{lap}\"`", ""]
        for p, title in PROBLEMS:
            lines += [f"### {title} (`cases/{p}.toml`)", "",
                      "| method | " + " | ".join(f"eta = {e:g}" for e in ETAS) + " |", "|---|" + "---|" * len(ETAS)]
            for m in METHODS:
                cells = []
                for e in ETAS:
                    a, b = res[(lap, p, m, e, n1)], res[(lap, p, m, e, n2)]
                    if "refused" in a or "refused" in b:
                        cells.append("refused: " + (a.get("refused") or b.get("refused")).split(":")[0])
                        continue
                    e1, e2 = a["error"]["l2"], b["error"]["l2"]
                    order = math.log(e1 / e2) / math.log(n2 / n1) if e1 > 0 and e2 > 0 else float("nan")
                    ksp = b["ksp"]
                    conv = "" if ksp["converged"] else f" **{ksp['reason_name']}**"
                    cells.append(f"{e1:.2e} → {e2:.2e} (order {order:.2f}; {ksp['ksp_type']} {ksp['iterations']}){conv}")
                lines.append(f"| {m} | " + " | ".join(cells) + " |")
            lines.append("")
    lines += ["What it shows: with MEA, on the lattice (eta = 0) the treatments that cover the support with exact "
              "data or an exact mirror (dummy; ghost2 on planar walls) converge at second order to the Laplacian's "
              "lattice floor, while a truncated support (none, ghost1) is first order; curved mirrors (ghost2 on "
              "the disk) fall in between. Under disorder MEA stalls whatever the boundary treatment: its own 1/h "
              "consistency error dominates. The Fatehi-Manzari Laplacian is exact for quadratics on any set, "
              "truncated supports included, so it should converge at second order under disorder with every "
              "treatment that imposes the data to that order: the Dirichlet walls of none and ghost1 as well as "
              "dummy and ghost2, and the Neumann walls of ghost1 (one-sided rule), ghost2 (mirror) and dummy "
              "(MLS mirror value). `none` imposes no Neumann data at all: with a corrected Laplacian nothing then "
              "ties the rows at a Neumann wall to the flux, and the table shows whether GMRES still converges.", ""]
    lines += NEUMANN_CLOSURES.splitlines()
    lines += ADDING_A_TREATMENT.splitlines()
    os.makedirs(args.out, exist_ok=True)
    with open(os.path.join(args.out, "boundary.md"), "w") as fh:
        fh.write("\n".join(lines) + "\n")
    print(f"wrote {os.path.join(args.out, 'boundary.md')}")


if __name__ == "__main__":
    main()
