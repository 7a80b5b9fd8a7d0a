"""Draw docs/images/poisson2d.png from a run's output: u, and the error on the particles.

Usage: python scripts/figure.py out/poisson2d [docs/images/poisson2d.png]
"""

import os
import sys

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
from sphpoisson.output import read_pvtu  # noqa: E402


def main(out_dir, png):
    pts, a = read_pvtu(os.path.join(out_dir, "solution.pvtu"))
    fig, axes = plt.subplots(1, 3, figsize=(13, 4.2), constrained_layout=True)
    for ax, name, cmap in zip(axes, ("u", "error", "rank"), ("viridis", "RdBu_r", "tab10")):
        vals = a[name]
        kw = {}
        if name == "error":
            m = abs(vals).max()
            kw = {"vmin": -m, "vmax": m}
        sc = ax.scatter(pts[:, 0], pts[:, 1], c=vals, s=2, cmap=cmap, **kw)
        ax.set_aspect("equal")
        ax.set_title({"u": "u (interior and dummy particles)", "error": "u - u_exact",
                      "rank": "owning rank"}[name])
        fig.colorbar(sc, ax=ax, shrink=0.8)
    fig.savefig(png, dpi=90)


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2] if len(sys.argv) > 2 else
         os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "docs", "images", "poisson2d.png"))
