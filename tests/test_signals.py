"""SIGINT, SIGTERM and SIGKILL to rank 0, rank 1 and mpirun at random moments of a run: a small
sample of ``scripts/fault_trials`` (which runs 20 trials of each at 512^2).

Every trial must end within the deadline, leave the previous complete output or a new complete
one, leave no staging directory or lock file (SIGKILL aside: the next run removes them), print
one line and exit 128 + signal.  Not marked ``mpi``: it starts its own mpirun.
"""

import json
import os
import shutil
import subprocess
import sys

import pytest

from conftest import ROOT, subprocess_env


@pytest.mark.skipif(shutil.which("mpirun") is None, reason="mpirun not found")
def test_signals_at_random_moments(tmp_path):
    report = tmp_path / "trials.json"
    proc = subprocess.run([sys.executable, os.path.join(ROOT, "scripts", "fault_trials.py"), "--trials", "1",
                           "--n", "128", "--seed", "5", "--json", str(report)],
                          env=subprocess_env(abort_grace=True), capture_output=True, text=True, timeout=600)
    assert report.exists(), proc.stdout + proc.stderr
    result = json.loads(report.read_text())
    records = result["records"]
    assert len(records) == 9
    for r in records:
        assert not r["hung"] and not r["stranded"], r
        assert r["state"] in ("previous", "new"), r
        assert r["outside_unchanged"], r
        if r["signal"] != "KILL" and not r["finished_first"]:
            assert not r["left"], r
            assert len(r["messages"]) <= 1, r
    assert result["final_run_clean"], proc.stdout
    assert proc.returncode == 0, proc.stdout + proc.stderr


def test_ctrl_c_without_mpirun(tmp_path):
    """A serial run (no launcher) interrupted like Ctrl-C: exit 130, one line, no output, no leftovers."""
    import signal
    import time
    exe = os.path.join(os.path.dirname(sys.executable), "sphpoisson")
    proc = subprocess.Popen([exe, "run", os.path.join(ROOT, "cases", "poisson2d.toml"), "--out", "out",
                             "--set", "particles.n=[256,256]", "--set", 'sph.laplacian="fatehi_manzari"'],
                            cwd=tmp_path, env=subprocess_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    while not (tmp_path / ".out.lock").exists() and proc.poll() is None:      # it is at work
        time.sleep(0.01)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err
    assert err.decode().count("sphpoisson:") == 1 and "interrupted by SIGINT" in err.decode(), err
    assert sorted(os.listdir(tmp_path)) == [], os.listdir(tmp_path)


def test_a_rank_whose_staging_directory_vanished_knows_it(tmp_path):
    """Rank 0, interrupted, removes the staging directory while another rank still writes a piece:
    that rank's file error is the interrupt's, not an internal error of its own."""
    from sphpoisson.cli import _staging_removed
    staging = tmp_path / "out.partial-abc123"
    piece = str(staging / "solution" / ".piece_0001.vtu.tmp")
    gone = FileNotFoundError(2, "No such file or directory", piece)
    assert _staging_removed(gone)
    (staging / "solution").mkdir(parents=True)
    assert not _staging_removed(gone)
    assert not _staging_removed(FileNotFoundError(2, "No such file", str(tmp_path / "elsewhere" / "x")))
    assert not _staging_removed(ValueError("not a file error"))
