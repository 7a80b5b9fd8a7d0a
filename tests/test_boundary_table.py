"""The boundary-comparison script (docs/results/boundary.md) runs and writes every cell: an example that is a test."""

import os
import subprocess
import sys

from conftest import ROOT, subprocess_env


def test_boundary_table_regenerates(tmp_path):
    proc = subprocess.run([sys.executable, os.path.join(ROOT, "scripts", "boundary_table.py"), "--n", "8", "16",
                           "--out", str(tmp_path)], capture_output=True, text=True, timeout=300, env=subprocess_env())
    assert proc.returncode == 0, proc.stderr
    text = (tmp_path / "boundary.md").read_text()
    for method in ("none", "ghost1", "ghost2", "dummy"):
        rows = [ln for ln in text.splitlines() if ln.startswith(f"| {method} |")]
        assert len(rows) == 8, method                          # one per problem and Laplacian
        assert all(r.count("order") == 3 for r in rows), rows  # one cell per eta, none refused
    assert "gmres" in text and "cg" in text                    # the solver choice is shown
