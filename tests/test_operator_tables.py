"""The operator-table script (docs/results/operators.md) runs and writes what it says: an example that is a test."""

import os
import subprocess
import sys

import numpy as np

from conftest import ROOT, subprocess_env
from sphpoisson import operators


def test_operator_tables_regenerate(tmp_path):
    proc = subprocess.run([sys.executable, os.path.join(ROOT, "scripts", "operator_tables.py"), "--n", "10",
                           "--out", str(tmp_path)], capture_output=True, text=True, timeout=300,
                          env=subprocess_env())
    assert proc.returncode == 0, proc.stderr
    text = (tmp_path / "operators.md").read_text()
    for name in operators.names():
        assert text.count(f"| {name} |") == 16        # 4 fields x 4 particle sets
    # G- is exact on the constant field on every set and every h/dx: a row of exact zeros.
    const = text.split("## field")[1]
    rows = [ln for ln in const.splitlines() if ln.startswith("| gminus |")]
    assert rows and all(set(c.strip() for c in r.split("|")[2:-1]) == {"0.00e+00*"} for r in rows)
    import matplotlib.image as mpimg
    img = mpimg.imread(tmp_path / "operators.png")
    assert img.shape[0] > 300 and img.shape[1] > 800
    assert np.std(img[..., :3]) > 0.05       # curves drawn, not a blank canvas
