"""What a run shows a person: ``--version``, progress on stderr, ``--quiet``, ``run.log``."""

import io
import json
import os
import re
import shutil
import subprocess
import sys

import pytest

from conftest import ROOT, subprocess_env

MPIRUN = shutil.which("mpirun") or "mpirun"
SPH = os.path.join(os.path.dirname(sys.executable), "sphpoisson")
POISSON = os.path.join(ROOT, "cases", "poisson2d.toml")
SMALL = ["--set", "particles.n=[64,64]", "--set", "particles.distribution=perturbed", "--set", "particles.eta=0.3"]


def _sph(*args, ranks=1, timeout=120):
    cmd = ([MPIRUN, "-n", str(ranks)] if ranks > 1 else []) + [SPH, *args]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, env=subprocess_env())


def test_version_exits_0_with_the_version():
    from sphpoisson import __version__
    for ranks in (1, 2):
        proc = _sph("--version", ranks=ranks)
        assert proc.returncode == 0, proc.stderr
        assert proc.stdout == f"sphpoisson {__version__}\n"          # once, by rank 0
        assert proc.stderr == ""


def _stage_lines(text):
    return re.findall(r"^\[\s*([0-9.]+) s\] (\w+) (\.\.\.|done in .*)$", text, flags=re.M)


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """The runs of SMALL on 2 ranks that several tests read: {name: (process, output directory)}
    for a plain run, one with ``--progress`` and one with ``--quiet --progress``."""
    tmp = tmp_path_factory.mktemp("runs")
    flags = {"plain": [], "progress": ["--progress"], "quiet": ["--quiet", "--progress"]}
    return {name: (_sph("run", POISSON, "--out", str(tmp / name), *f, *SMALL, ranks=2), tmp / name)
            for name, f in flags.items()}


def test_progress_shows_every_stage_and_leaves_the_summary_unchanged(runs):
    (plain, _), (shown, out) = runs["plain"], runs["progress"]
    assert plain.returncode == 0 and shown.returncode == 0, shown.stderr
    assert plain.stderr == ""                  # not a terminal: no progress unless asked
    lines = shown.stderr.splitlines()
    assert lines[0].startswith("sphpoisson ") and "'poisson2d' on 2 rank(s)" in lines[0]
    stages = _stage_lines(shown.stderr)
    with open(out / "summary.json") as f:
        summary = json.load(f)
    # Each timed stage is announced when it starts and when it ends, in order, with rising times
    # (the neighbour search runs inside the assembly's pair passes).
    for stage in summary["timings"]:
        if stage not in ("total", "neighbours"):
            assert (stage, "...") in [(s, w) for _, s, w in stages], stage
            assert any(s == stage and w.startswith("done in") for _, s, w in stages), stage
    started = [s for _, s, w in stages if w == "..."]
    ended = [s for _, s, w in stages if w != "..."]
    assert started == ended
    times = [float(t) for t, _, _ in stages]
    assert times == sorted(times)
    # The summary lines are the same lines with or without progress (only timings and memory vary).
    strip = re.compile(r"(time \[s\]:|memory:|output:).*")
    assert [strip.sub(r"\1", x) for x in plain.stdout.splitlines()] == \
        [strip.sub(r"\1", x) for x in shown.stdout.splitlines()]


def test_quiet_prints_nothing_and_run_log_keeps_what_the_console_would_show(runs):
    proc, out = runs["quiet"]
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout == "" and proc.stderr == ""
    with open(out / "summary.json") as f:
        summary = json.load(f)
    assert summary["log"] == "run.log" and "run.log" in summary["files"]
    log = (out / "run.log").read_text()
    assert log.splitlines()[0].startswith("sphpoisson ")
    assert ("ksp_solve", "...") in [(s, w) for _, s, w in _stage_lines(log)]
    # The summary lines as a non-quiet run prints them.
    loud, _ = runs["plain"]
    first = loud.stdout.splitlines()[:3]          # unknowns and nnz, the solve, the errors
    assert first and all(line in log.splitlines() for line in first)


def test_run_log_holds_the_warnings_the_console_shows(tmp_path):
    proc = _sph("run", POISSON, "--out", str(tmp_path / "w"), "--set", "particles.n=[2,2]", ranks=2)
    assert proc.returncode == 0, proc.stderr
    shown = [line for line in proc.stderr.splitlines() if line.startswith("sphpoisson: warning:")]
    assert len(shown) == 2 and "too small" in shown[0] and "relative L2 error" in shown[1]
    logged = (tmp_path / "w" / "run.log").read_text().splitlines()
    assert all(line in logged for line in shown)


def test_run_log_holds_petscs_log_view_when_asked(tmp_path):
    proc = _sph("run", POISSON, "--out", str(tmp_path / "v"), "--quiet", "-log_view", *SMALL)
    assert proc.returncode == 0, proc.stderr
    log = (tmp_path / "v" / "run.log").read_text()
    assert "PETSc -log_view:" in log
    after = log.split("PETSc -log_view:", 1)[1]
    assert "Event" in after and "KSPSolve" in after and "MatMult" in after
    assert not (tmp_path / "v" / ".log_view.txt").exists()


def test_summary_names_the_versions_and_ranks(runs):
    proc, out = runs["quiet"]
    assert proc.returncode == 0, proc.stderr
    with open(out / "summary.json") as f:
        s = json.load(f)
    from sphpoisson import __version__
    assert s["ranks"] == 2 and s["versions"]["sphpoisson"] == __version__
    assert re.fullmatch(r"\d+\.\d+\.\d+", s["versions"]["petsc"])
    assert re.fullmatch(r"\d+\.\d+\.\d+", s["versions"]["hypre"])
    assert "Open MPI" in s["versions"]["mpi"] or "MPICH" in s["versions"]["mpi"]


class _Comm:
    def __init__(self, rank=0):
        self.rank = rank

    def Get_rank(self):
        return self.rank


def test_progress_estimates_the_time_left(monkeypatch):
    from sphpoisson import console
    clock = [100.0]
    monkeypatch.setattr(console.time, "perf_counter", lambda: clock[0])
    out = io.StringIO()
    with console.Progress(_Comm(), stream=out, live=False, t0=100.0) as p:
        console.started("assembly")
        clock[0] = 104.0
        console.advance(0.25, "of the pairs")      # 4 s for a quarter: 12 s left
        clock[0] = 104.5
        console.advance(0.30)                      # within 2 s of the last line: not shown
        clock[0] = 106.0
        console.done("assembly", 6.0)
    assert out.getvalue().splitlines() == [
        "[    0.0 s] assembly ...",
        "[    4.0 s] assembly  25% of the pairs (4.0 s, about 12.0 s left)",
        "[    6.0 s] assembly done in 6.0 s"]
    assert p.lines == out.getvalue().splitlines()
    console.advance(0.5)                           # no run in progress: nothing, no error
    assert console.ksp_monitor(1e-8) is None


def test_live_progress_redraws_one_line_and_other_ranks_stay_silent(monkeypatch):
    from sphpoisson import console
    clock = [0.0]
    monkeypatch.setattr(console.time, "perf_counter", lambda: clock[0])
    out, other = io.StringIO(), io.StringIO()
    with console.Progress(_Comm(), stream=out, live=True, t0=0.0):
        console.started("ksp_solve")
        monitor = console.ksp_monitor(1e-8)
        monitor(None, 0, 1.0)
        clock[0] = 1.0
        monitor(None, 4, 1e-4)                     # half of the way to 1e-8: 1 s left
        console.done("ksp_solve", 2.0)
    text = out.getvalue()
    assert "\r\x1b[K[    1.0 s] [##########          ] ksp_solve  50% iteration 4, residual 1.0e-04 " \
           "(1.0 s, about 1.0 s left)" in text
    assert text.endswith("\r\x1b[K[    1.0 s] ksp_solve done in 2.0 s\n")
    with console.Progress(_Comm(rank=1), stream=other, live=True) as p1:
        console.started("assembly")
        console.advance(0.5)
        console.done("assembly", 1.0)
    assert other.getvalue() == "" and p1.lines == []


def _on_a_terminal(argv, timeout=120):
    """Run ``argv`` with a pseudo-terminal as its stdin, stdout and stderr; return what it printed."""
    import pty
    import select
    import time
    pid, fd = pty.fork()
    if pid == 0:                                   # the child: exec at once, whatever happens
        try:
            os.execvpe(argv[0], argv, subprocess_env())
        finally:
            os._exit(127)
    out, deadline = b"", time.monotonic() + timeout
    try:
        while time.monotonic() < deadline:
            if not select.select([fd], [], [], 1.0)[0]:
                continue
            try:
                data = os.read(fd, 65536)
            except OSError:                        # EIO: the child closed the terminal
                break
            if not data:
                break
            out += data
    finally:
        os.close(fd)
        _, status = os.waitpid(pid, 0)
    return os.waitstatus_to_exitcode(status), out.decode(errors="replace")


_IS_TERMINAL = "from sphpoisson.console import console_is_terminal; print(console_is_terminal())"


def test_a_terminal_is_seen_through_mpirun_and_a_redirected_stderr_is_not_one():
    # Under mpirun rank 0's stderr is a pipe: the launcher's terminal counts.
    status, out = _on_a_terminal([MPIRUN, "-n", "1", sys.executable, "-c", _IS_TERMINAL])
    assert status == 0 and out.split()[-1] == "True", out
    # Without a launcher the parent is the shell: its terminal says nothing of stderr to a file
    # (here the parent is a Python on the terminal that starts one with stderr to /dev/null).
    shell = f"import subprocess, sys; subprocess.run([sys.executable, '-c', {_IS_TERMINAL!r}], stderr=subprocess.DEVNULL)"
    status, out = _on_a_terminal([sys.executable, "-c", shell])
    assert status == 0 and out.split()[-1] == "False", out


def test_progress_on_a_terminal_through_mpirun_shows_the_fraction_and_the_time_left(tmp_path):
    # Thousands of Jacobi-Richardson iterations: a solve of a second or so, time for several
    # live lines (at most one per 0.2 s), each with the fraction of log(rtol) covered.
    status, out = _on_a_terminal([MPIRUN, "-n", "2", SPH, "run", POISSON, "--out", str(tmp_path / "t"), "--progress",
                                  "--set", "particles.n=[40,40]", "--set", "solver.rtol=1e-12",
                                  "-sph_ksp_type", "richardson", "-sph_pc_type", "jacobi", "-sph_ksp_max_it", "100000"])
    assert status == 0, out
    live = re.findall(r"\r\x1b\[K\[\s*[0-9.]+ s\] \[#* *\] ksp_solve +(\d+)% iteration \d+, residual \S+ "
                      r"\([0-9.]+ s, about [0-9.]+ s left\)", out)
    assert live, out
    assert [int(p) for p in live] == sorted(int(p) for p in live)
    assert "ksp_solve done in" in out
