"""Output directories: the marker, the one-writer lock, stale staging, and the command line on them.

The command-line tests start their own ``mpirun`` (2 ranks) from the serial run, so they are not
marked ``mpi``.
"""

import json
import os
import shutil
import subprocess
import sys

import pytest

from conftest import ROOT, subprocess_env
from sphpoisson.errors import CaseError
from sphpoisson.outdir import MARKER, OutputLock, check_out_dir, marker_kind, remove_stale, write_marker

MPIRUN = shutil.which("mpirun")
CASE = os.path.join(ROOT, "cases", "poisson2d.toml")
SMALL = ["--set", "particles.n=[16,16]", "--quiet"]


def _sphpoisson(tmp, *args, ranks=2):
    exe = os.path.join(os.path.dirname(sys.executable), "sphpoisson")
    cmd = ([MPIRUN, "-n", str(ranks)] if ranks > 1 else []) + [exe, *args]
    return subprocess.run(cmd, cwd=tmp, env=subprocess_env(), stdin=subprocess.DEVNULL, capture_output=True,
                          text=True, timeout=120)


def _tree(top):
    out = {}
    for root, dirs, files in os.walk(top):
        for name in dirs + files:
            path = os.path.join(root, name)
            out[os.path.relpath(path, top)] = open(path, "rb").read() if name in files else None
    return out


# --------------------------------------------------------------------------------------------
# check_out_dir
# --------------------------------------------------------------------------------------------


def test_new_empty_and_own_directories_are_accepted(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert check_out_dir("new/deeper") == str(tmp_path / "new" / "deeper")
    (tmp_path / "empty").mkdir()
    assert check_out_dir("empty/") == str(tmp_path / "empty")
    (tmp_path / "mine").mkdir()
    write_marker(tmp_path / "mine", "run")
    (tmp_path / "mine" / "summary.json").write_text("{}")
    assert check_out_dir("mine") == str(tmp_path / "mine")
    assert check_out_dir("sub/../mine") == str(tmp_path / "mine")


@pytest.mark.parametrize("path, why", [(".", "is the current directory"), ("..", "contains the current directory"),
                                       ("/", "is the root directory"), ("here/..", "is the current directory")])
def test_protected_paths_are_refused(tmp_path, monkeypatch, path, why):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "here").mkdir()
    with pytest.raises(CaseError, match=f"--out: '{path}' {why}"):
        check_out_dir(path, key="--out")


def test_home_is_refused_even_when_marked(tmp_path, monkeypatch):
    monkeypatch.setenv("HOME", str(tmp_path))
    write_marker(tmp_path, "run")
    with pytest.raises(CaseError, match="is the home directory"):
        check_out_dir(str(tmp_path))


def test_a_symlink_to_a_users_directory_is_refused(tmp_path):
    (tmp_path / "data").mkdir()
    (tmp_path / "data" / "f").write_text("x")
    os.symlink(tmp_path / "data", tmp_path / "link")
    with pytest.raises(CaseError, match="did not create"):
        check_out_dir(str(tmp_path / "link"))


def test_kinds_do_not_replace_each_other(tmp_path):
    (tmp_path / "s").mkdir()
    write_marker(tmp_path / "s", "study")
    assert marker_kind(tmp_path / "s") == "study"
    with pytest.raises(CaseError, match="holds a study output, not a run output"):
        check_out_dir(str(tmp_path / "s"), "run")
    assert check_out_dir(str(tmp_path / "s"), "study") == str(tmp_path / "s")


# --------------------------------------------------------------------------------------------
# The lock and stale staging
# --------------------------------------------------------------------------------------------


def test_second_lock_is_refused_naming_the_holder(tmp_path):
    out = str(tmp_path / "out")
    with OutputLock(out) as first:
        assert os.path.exists(first.path) and os.path.dirname(first.path) == str(tmp_path)
        with pytest.raises(CaseError, match=f"in use by PID {os.getpid()} on "):
            OutputLock(out, key="--out").acquire()
    assert not os.path.exists(first.path)           # released: the lock file is gone
    with OutputLock(out):                           # and the directory can be locked again
        pass


def test_a_lock_file_left_by_a_killed_writer_is_taken_over(tmp_path):
    out = tmp_path / "out"
    (tmp_path / ".out.lock").write_text("12345 on elsewhere\n")    # its holder is gone: no flock
    with OutputLock(str(out)) as lock:
        assert open(lock.path).read().startswith(f"{os.getpid()} on ")
    assert not (tmp_path / ".out.lock").exists()


def test_stale_staging_is_removed_only_when_marked(tmp_path):
    stale = [tmp_path / "out.partial-0123456789ab", tmp_path / "out.old-ba9876543210"]
    for d in stale:
        d.mkdir()
        write_marker(d, "run")
        (d / "piece.vtu").write_text("half")
    kept = [tmp_path / "out.partial-users-own", tmp_path / "out.partial-aaaaaaaaaaaa", tmp_path / "other.partial-0123456789ab"]
    for d in kept:
        d.mkdir()
    write_marker(kept[2], "run")
    with OutputLock(str(tmp_path / "out")):
        pass
    assert not any(d.exists() for d in stale)
    assert all(d.exists() for d in kept)            # not marked, or another output's
    assert remove_stale(str(tmp_path)) == [str(kept[2])]


# --------------------------------------------------------------------------------------------
# The command line
# --------------------------------------------------------------------------------------------

pytestmark_cli = pytest.mark.skipif(MPIRUN is None, reason="mpirun not found")


@pytestmark_cli
def test_run_replaces_its_own_output_and_cleans_up(tmp_path):
    out = tmp_path / "out"
    stale = tmp_path / "out.partial-0123456789ab"       # a killed run's staging directory
    stale.mkdir()
    write_marker(stale, "run")
    users = tmp_path / "out.partial-mine"               # the user's: kept
    users.mkdir()
    for n in (16, 20):
        r = _sphpoisson(tmp_path, "run", CASE, "--out", "out", "--set", f"particles.n=[{n},{n}]", "--quiet")
        assert r.returncode == 0, r.stderr
        assert json.loads((out / "summary.json").read_text())["n_particles"] == n * n
        assert marker_kind(out) == "run"
    assert sorted(os.listdir(tmp_path)) == ["out", "out.partial-mine"]     # no lock file, no staging


@pytestmark_cli
@pytest.mark.parametrize("command", ["run", "study"])
def test_a_second_writer_exits_2_and_changes_nothing(tmp_path, command):
    out = tmp_path / "out"
    if command == "study":
        (tmp_path / "case.toml").write_text(open(CASE).read())
        (tmp_path / "study.toml").write_text('base.case = "case.toml"\nbase.set = { "particles.n" = [16, 16] }\n'
                                             '[sweep]\nvalues = { "sph.h_over_dx" = [1.3] }\n')
        args = ["study", "study.toml", "--out", "out"]
    else:
        args = ["run", CASE, "--out", "out", *SMALL]
    first = _sphpoisson(tmp_path, *args)
    assert first.returncode == 0, first.stderr
    before = _tree(tmp_path)
    with OutputLock(str(out)):                      # a writer that is still running
        before[".out.lock"] = open(tmp_path / ".out.lock", "rb").read()
        r = _sphpoisson(tmp_path, *args)
        assert r.returncode == 2, r.stderr
        assert r.stderr.count("sphpoisson: error:") == 1, r.stderr
        assert f"--out: {str(out)!r} is in use by PID {os.getpid()}" in r.stderr, r.stderr
        assert _tree(tmp_path) == before


def test_a_link_to_an_own_output_has_its_target_replaced(tmp_path):
    (tmp_path / "scratch").mkdir()
    write_marker(tmp_path / "scratch", "run")
    os.symlink(tmp_path / "scratch", tmp_path / "link")
    assert check_out_dir(str(tmp_path / "link")) == str(tmp_path / "scratch")
