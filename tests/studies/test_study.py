"""Studies: resumable sweeps, recorded failures, reports whose orders match the solver
tests, plots read back as images.

The command-line tests start ``mpirun -n 2 sphpoisson study`` themselves, or run the command
line's code in this process (serial pytest only); the in-process tests are marked ``mpi`` and run
on whatever communicator pytest runs on.
"""

import csv
import glob
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from conftest import ROOT, subprocess_env
from sph_helpers import cli_in_process, collective_assert, collective_check

MPIRUN = shutil.which("mpirun") or "mpirun"
SPH = os.path.join(os.path.dirname(sys.executable), "sphpoisson")
POISSON = os.path.join(ROOT, "cases", "poisson2d.toml")
STUDIES = os.path.join(ROOT, "cases", "studies")

# A product of three keys with seeds and FD references, 2 h/dx x 2 N x 2 Laplacians x 2 seeds = 16
# SPH runs, plus 2 FD references: 18 runs, enough to be killed part-way through.
SWEEP = f"""
name = "sweep"
[base]
case = "{POISSON}"
set = {{ "particles.distribution" = "perturbed", "particles.eta" = 0.3 }}
[sweep]
mode = "product"
values = {{ "sph.h_over_dx" = [1.2, 2.0], "particles.n" = [16, 20], "sph.laplacian" = ["mcg", "mea"] }}
seeds = [1, 2]
reference = true
[output]
plots = false          # seconds of matplotlib per pass, and not what this test reads
"""
N_RUNS = 18
TIMING = re.compile(r"^(time\.|memory\.)")


def _study(tmp_path, text, name="study.toml"):
    path = tmp_path / name
    path.write_text(text)
    return str(path)


def _table(path, drop_timings=True):
    with open(path, newline="") as fh:
        rows = list(csv.DictReader(fh))
    return [{k: v for k, v in r.items() if not (drop_timings and TIMING.match(k))} for r in rows]


def _lines(path):
    try:
        with open(path, "rb") as fh:
            return fh.read().count(b"\n")
    except FileNotFoundError:
        return 0


def _ran(stdout):
    m = re.search(r"ran (\d+) run\(s\), skipped (\d+) finished, (\d+) in all", stdout)
    assert m, stdout
    return tuple(map(int, m.groups()))


def test_a_study_completes_and_resumes_after_a_kill(tmp_path):
    study = _study(tmp_path, SWEEP)
    full, killed = tmp_path / "full", tmp_path / "killed"
    proc = subprocess.run([MPIRUN, "-n", "2", SPH, "study", study, "--out", str(full)], capture_output=True,
                          text=True, timeout=120, env=subprocess_env())
    assert proc.returncode == 0, proc.stderr
    assert _ran(proc.stdout) == (N_RUNS, 0, N_RUNS)
    assert proc.stdout.count(f"/{N_RUNS}] ") == N_RUNS              # one progress line per run, rank 0 only
    assert re.search(rf"\[1/{N_RUNS}\] sph\.h_over_dx=1\.2 particles\.n=16 sph\.laplacian=\"mcg\" seed=1 "
                     r"error=\S+ time=\S+s ETA \d+s", proc.stdout)
    reference = _table(full / "results.csv")
    assert len(reference) == N_RUNS and all(r["status"] == "ok" for r in reference)
    assert [r["index"] for r in reference] == [str(i) for i in range(N_RUNS)]
    assert sum(r["method"] == "fd" for r in reference) == 2                # one FD reference per N
    header = list(_table(full / "results.csv", drop_timings=False)[0])
    for col in ("sph.h_over_dx", "particles.n", "sph.laplacian", "seed", "status", "error.l2", "error.linf",
                "ksp.iterations", "nnz", "time.assembly", "time.ksp_solve", "time.total",
                "memory.bytes_per_unknown"):
        assert col in header

    # Killed once a third of the results are on disk, then rerun: only the rest is done.
    p = subprocess.Popen([MPIRUN, "-n", "2", SPH, "study", study, "--out", str(killed)], stdout=subprocess.DEVNULL,
                         stderr=subprocess.DEVNULL, env=subprocess_env(), start_new_session=True)
    jsonl = killed / "results.jsonl"
    deadline = time.time() + 60
    while _lines(jsonl) < N_RUNS // 3 and p.poll() is None and time.time() < deadline:
        time.sleep(0.002)
    os.killpg(p.pid, signal.SIGKILL)
    p.wait(timeout=30)
    # The ranks die with their launcher, a moment after it: wait until the file stops growing.
    finished, since = _lines(jsonl), time.time()
    while time.time() - since < 1.0:
        time.sleep(0.1)
        if _lines(jsonl) != finished:
            finished, since = _lines(jsonl), time.time()
    assert N_RUNS // 3 <= finished < N_RUNS, "the study ended before it could be killed"
    proc = subprocess.run([MPIRUN, "-n", "2", SPH, "study", study, "--out", str(killed)], capture_output=True,
                          text=True, timeout=120, env=subprocess_env())
    assert proc.returncode == 0, proc.stderr
    assert _ran(proc.stdout) == (N_RUNS - finished, finished, N_RUNS)
    assert _lines(jsonl) == N_RUNS                                    # nothing redone, nothing lost
    assert _table(killed / "results.csv") == reference
    assert not glob.glob(str(killed / "runs" / "*.partial-*"))


@pytest.mark.mpi
@pytest.mark.mpi_only
def test_invalid_and_diverged_runs_are_recorded_and_the_study_goes_on(comm, mpi_tmp_path):
    from sphpoisson.studies.study import Study, run_study
    text = f"""
[base]
case = "{POISSON}"
set = {{ "particles.n" = [16, 16], "solver.rtol" = 1e-14 }}
[sweep]
mode = "zip"
values = {{ "sph.h_over_dx" = [1.3, -1.0, 1.3, 1.5], "solver.max_it" = [200, 200, 1, 200] }}
"""
    path = comm.bcast(_study(mpi_tmp_path, text) if comm.rank == 0 else None)
    comm.Barrier()
    study = Study(path, out_dir=str(mpi_tmp_path / "out"))
    res = run_study(comm, study, say=lambda *a: None)
    status = [r["status"] for r in res["records"]]
    assert status == ["ok", "invalid", "diverged", "ok"]
    assert "sph.h_over_dx" in res["records"][1]["message"]
    assert "DIVERGED" in res["records"][2]["message"]

    def check():
        rows = _table(mpi_tmp_path / "out" / "results.csv")
        assert [r["status"] for r in rows] == status
        report = (mpi_tmp_path / "out" / "report.md").read_text()
        assert "## Runs that did not succeed" in report and "diverged" in report
    collective_check(comm, check)


def test_runs_that_differ_only_in_the_problem_solve_on_one_particle_set(comm, mpi_tmp_path):
    """Consecutive runs of one set (problem.* swept) share one Solver: the first builds, the
    others keep its matrix; each run's error is that of a run on its own; a run of another set
    in between builds again."""
    import json
    import sphpoisson
    from sphpoisson.studies.study import Study, run_study
    modes = ['sin(pi*x)*sin(pi*y)', 'sin(2*pi*x)*sin(pi*y)', 'x*y + sin(3*pi*x)*sin(pi*y)', 'sin(pi*x)*sin(pi*y)']
    sources = ['-2*pi^2*sin(pi*x)*sin(pi*y)', '-5*pi^2*sin(2*pi*x)*sin(pi*y)', '-10*pi^2*sin(3*pi*x)*sin(pi*y)',
               '-2*pi^2*sin(pi*x)*sin(pi*y)']
    text = f"""
[base]
case = "{POISSON}"
set = {{ "particles.n" = [20, 20], "particles.distribution" = "perturbed", "particles.eta" = 0.3, "solver.rtol" = 1e-12 }}
[sweep]
mode = "zip"
values = {{ "problem.exact" = {json.dumps(modes)}, "problem.source" = {json.dumps(sources)}, "particles.seed" = [1, 1, 1, 2] }}
"""
    path = comm.bcast(_study(mpi_tmp_path, text) if comm.rank == 0 else None)
    comm.Barrier()
    study = Study(path, out_dir=str(mpi_tmp_path / "out"))
    res = run_study(comm, study, say=lambda *a: None)
    collective_assert(comm, [r["status"] for r in res["records"]] == ["ok"] * 4, res["records"])

    def kept(k):
        with open(mpi_tmp_path / "out" / "runs" / str(k) / "summary.json") as f:
            return json.load(f).get("repeated", {}).get("preconditioner")
    collective_assert(comm, [kept(k) for k in range(4)] == ["built", "kept", "kept", None],
                      [kept(k) for k in range(4)])
    for k, rec in enumerate(res["records"]):
        alone = sphpoisson.run(POISSON, comm=comm, overrides=[
            "particles.n=[20,20]", 'particles.distribution="perturbed"', "particles.eta=0.3", "solver.rtol=1e-12",
            f'problem.exact="{modes[k]}"', f'problem.source="{sources[k]}"', f"particles.seed={[1, 1, 1, 2][k]}"])
        collective_assert(comm, rec["error"]["l2"] == pytest.approx(alone.summary["error"]["l2"], rel=1e-9),
                          (k, rec["error"], alone.summary["error"]))


BAD_STUDIES = {
    "sweep.values.sph.kernal": ('[base]\ncase = "{c}"\n[sweep]\nvalues = {{ "sph.kernal" = ["gaussian"] }}\n',
                                "unknown case key"),
    "sweep.mode": ('[base]\ncase = "{c}"\n[sweep]\nmode = "cartesian"\nvalues = {{ "sph.h_over_dx" = [1.3] }}\n',
                   "product"),
    "sweep.values: mode": ('[base]\ncase = "{c}"\n[sweep]\nmode = "zip"\n'
                           'values = {{ "sph.h_over_dx" = [1.3, 1.5], "particles.n" = [16] }}\n', "equal length"),
    "base.case": ('[base]\ncase = "nowhere.toml"\n[sweep]\nvalues = {{ "sph.h_over_dx" = [1.3] }}\n', "no such"),
    "sweep.seeds": ('[base]\ncase = "{c}"\n[sweep]\nvalues = {{ "sph.h_over_dx" = [1.3] }}\nseeds = ["a"]\n',
                    "integers"),
    "sweep.values.sph.h_over_dx": ('[base]\ncase = "{c}"\n[sweep]\nvalues = {{ "sph.h_over_dx" = 1.3 }}\n',
                                   "list"),
    "base.set.sph.kernal": ('[base]\ncase = "{c}"\nset = {{ "sph.kernal" = "x" }}\n[sweep]\n'
                            'values = {{ "sph.h_over_dx" = [1.3] }}\n', "unknown case key"),
    "sweepp": ('[base]\ncase = "{c}"\n[sweepp]\n', "unknown study key"),
    "sweep:": ('[base]\ncase = "{c}"\n', "required"),
    "metric": ('metric = "operators.gradient"\n[base]\ncase = "{c}"\n[sweep]\nvalues = {{ "sph.h_over_dx" = [1.3] }}\n',
               "unknown"),
    "metric:": ('metric = "operators.gminus"\n[base]\ncase = "{c}"\n[sweep]\nvalues = {{ "sph.h_over_dx" = [1.3] }}\n',
                "needs"),
}


# One bad study file runs on 2 ranks through mpirun (the message printed once, by rank 0); the
# others in this process, through the command line's own code (cli._main).
ON_2_RANKS = "sweep.values.sph.kernal"


@pytest.mark.parametrize("key", sorted(BAD_STUDIES))
def test_bad_study_files_exit_2_with_one_message_naming_the_key(tmp_path, key):
    text, words = BAD_STUDIES[key]
    path = _study(tmp_path, text.format(c=POISSON))
    args = ["study", path, "--out", str(tmp_path / "o")]
    if key == ON_2_RANKS:
        proc = subprocess.run([MPIRUN, "-n", "2", SPH] + args, capture_output=True, text=True, timeout=60,
                              env=subprocess_env())
        status, stderr = proc.returncode, proc.stderr
    else:
        status, _, stderr = cli_in_process(args, tmp_path)
    assert status == 2, stderr
    # mpirun adds its own banner about the non-zero status; ours is one line, from rank 0.
    lines = [ln for ln in stderr.splitlines() if ln.startswith("sphpoisson:")]
    assert len(lines) == 1, stderr
    assert lines[0].startswith(f"sphpoisson: error: {key.rstrip(':')}") and words in lines[0], lines[0]
    assert not (tmp_path / "o").exists()


def _run_shipped(comm, tmp, name, plots=True):
    """Run the shipped study ``name`` on ``comm`` into ``tmp/name`` (without its plots, which
    cost seconds, unless ``plots``); return that directory."""
    from sphpoisson.studies.study import Study, run_study
    out = tmp / name
    study = Study(os.path.join(STUDIES, f"{name}.toml"), out_dir=str(out))
    study.plots = plots
    run_study(comm, study, say=lambda *a: None)
    return out


def _orders(report):
    """{series: (order, order to floor, floor)} from the orders table of a report."""
    out = {}
    section = report.split("## Observed convergence orders")[1].split("\n## ")[0]
    for line in section.splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) == 7 and cells[0] not in ("series", "---"):
            out[cells[0]] = (float(cells[4]), float(cells[5]), None if cells[6] == "–" else float(cells[6]))
    return out


def _ink(png, background=1.0):
    """Fraction of pixels that are not the white background."""
    img = __import__("matplotlib.image", fromlist=["imread"]).imread(png)
    assert img.ndim == 3 and img.shape[0] > 100 and img.shape[1] > 100
    return float(np.mean(np.any(np.abs(img[..., :3] - background) > 0.05, axis=-1))), img


def _has_colour(img, rgb, tol=0.12):
    return int(np.sum(np.all(np.abs(img[..., :3] - np.asarray(rgb)) < tol, axis=-1)))


@pytest.mark.mpi
@pytest.mark.mpi_only
def test_report_orders_agree_with_the_solver_tests_and_plots_are_drawn(comm, mpi_tmp_path):
    # The shipped corrected-Laplacian study: the orders tests/laplacians/test_corrected.py and
    # tests/boundary/test_boundary.py assert (FM >= 1.8 on eta = 0.4999, MCG stalls there, MEA
    # about 2 on the lattice, FD 2).
    out = _run_shipped(comm, mpi_tmp_path, "corrected")

    def check():
        orders = _orders((out / "report.md").read_text())
        assert orders["eta=0.4999, laplacian=fatehi_manzari"][0] >= 1.8
        assert orders["eta=0.4999, laplacian=mcg"][0] < 1 and orders["eta=0.4999, laplacian=mcg"][2] is not None
        assert orders["eta=0.4999, laplacian=mea"][0] < 1
        assert 1.6 <= orders["eta=0, laplacian=mea"][1] <= 2.4
        assert 1.8 <= orders["eta=0, laplacian=renormalized"][0] <= 2.3
        assert abs(orders["FD reference"][0] - 2.0) < 0.1
        analysis = json.loads((out / "analysis.json").read_text())
        fm = analysis["convergence"]["eta=0.4999, laplacian=fatehi_manzari"]
        assert abs(fm["order"] - orders["eta=0.4999, laplacian=fatehi_manzari"][0]) < 0.006
        report = (out / "report.md").read_text()
        assert "## Findings" in report and "| 1e-02 |" in report
        assert "Regenerate: `" in report

        ink, img = _ink(out / "error_vs_N.png")
        assert ink > 0.03                                  # axes, nine curves, legend
        ink, img = _ink(out / "pareto.png")
        assert ink > 0.02
        assert _has_colour(img, (0.839, 0.153, 0.157)) > 50      # FD reference, tab:red
        assert _has_colour(img, (0.122, 0.467, 0.706)) > 50      # SPH runs, tab:blue
    collective_check(comm, check)


@pytest.mark.mpi
@pytest.mark.mpi_only
def test_stability_map_and_error_against_eta_and_h(comm, mpi_tmp_path):
    from sphpoisson.studies.study import Study, run_study
    text = f"""
[base]
case = "{POISSON}"
set = {{ "particles.distribution" = "perturbed", "particles.n" = [16, 16], "diagnostics.consistency" = false }}
[sweep]
values = {{ "particles.eta" = [0.0, 0.25, 0.4999], "sph.h_over_dx" = [1.2, 1.5, 2.0] }}
seeds = [1, 2]
"""
    path = comm.bcast(_study(mpi_tmp_path, text) if comm.rank == 0 else None)
    comm.Barrier()
    study = Study(path, out_dir=str(mpi_tmp_path / "map"))
    # eta = 0 is the lattice whatever the seed: it runs once, the other combinations take both seeds.
    assert len(study.runs) == 3 + 6 * 2
    run_study(comm, study, say=lambda *a: None)

    def check():
        d = mpi_tmp_path / "map"
        for name in ("stability_map.png", "error_vs_eta.png", "error_vs_h.png", "pareto.png"):
            ink, _ = _ink(d / name)
            assert ink > 0.02, name
        assert not (d / "error_vs_N.png").exists()          # N not swept: no convergence plot
        _, img = _ink(d / "stability_map.png")
        # viridis fills both maps: many distinct colours, not a blank or uniform image.
        assert len(np.unique((img[..., :3] * 255).astype(int).reshape(-1, 3), axis=0)) > 50
        report = (d / "report.md").read_text()
        assert "## Stability map over (eta, h/dx)" in report and "iterations" in report
    collective_check(comm, check)


@pytest.mark.parametrize("path", sorted(glob.glob(os.path.join(STUDIES, "*.toml"))))
def test_shipped_studies_are_valid(path):
    from sphpoisson.studies.study import Study
    study = Study(path)
    # The bound is on one pass of the sweep; its repeats run it again on purpose.
    assert len(study.runs) % study.repeats == 0 and 10 <= len(study.runs) // study.repeats <= 120
    assert study.out_dir.startswith("out/studies/")


@pytest.mark.mpi
@pytest.mark.mpi_only
def test_operator_study_reports_the_chosen_operator(comm, mpi_tmp_path):
    # The shipped gradients study (task = "operators", metric = the G- error): G- stalls at a floor
    # under disorder (tests/operators/test_operators.py asserts |order| < 0.2 there), and every operator's
    # error is kept in the records.
    out = _run_shipped(comm, mpi_tmp_path, "gradients", plots=False)

    def check():
        orders = _orders((out / "report.md").read_text())
        assert abs(orders["eta=0.3215, h/dx=1.3"][0]) < 0.2 and abs(orders["eta=0.4999, h/dx=1.3"][0]) < 0.2
        records = [json.loads(line) for line in (out / "results.jsonl").read_text().splitlines()]
        assert all(r["error"] == r["operators"]["gminus"] for r in records)
        disordered = [r for r in records if r["values"]["particles.eta"] > 0 and r["values"]["sph.h_over_dx"] == 1.3]
        assert len(disordered) == 6
        assert all(r["operators"]["fpm_gradient"]["l2"] < 0.5 * r["operators"]["gminus"]["l2"] for r in disordered)
    collective_check(comm, check)


@pytest.mark.mpi
@pytest.mark.mpi_only
def test_moment_system_study_shows_consistency_is_not_stability(comm, mpi_tmp_path):
    """The shipped study of the moment-system Laplacians (direct LU): FPM and the inverse kernel
    converge on the lattice, CSPM does not; under disorder FPM's errors jump about (its matrix is
    unstable although exact for quadratics) while Fatehi-Manzari keeps second order."""
    out = _run_shipped(comm, mpi_tmp_path, "moment_systems", plots=False)

    def check():
        orders = _orders((out / "report.md").read_text())
        assert orders["eta=0, laplacian=fpm"][0] >= 1.8
        assert orders["eta=0, laplacian=inverse_kernel"][0] >= 1.8
        assert orders["eta=0, laplacian=cspm"][0] < 0.5 and orders["eta=0, laplacian=cspm"][2] is not None
        assert orders["eta=0.4999, laplacian=fatehi_manzari"][0] >= 1.8
        assert orders["eta=0.4999, laplacian=fpm"][2] is not None          # not converging: a floor is reported
    collective_check(comm, check)


@pytest.mark.mpi
@pytest.mark.mpi_only
def test_fd_orders_as_references_and_the_labelled_pareto_plot(comm, mpi_tmp_path):
    from sphpoisson.studies.study import Study, run_study
    text = f"""
[base]
case = "{POISSON}"
set = {{ "diagnostics.consistency" = false }}
[sweep]
values = {{ "sph.laplacian" = ["mcg", "mea"], "particles.n" = [14, 28] }}
reference = [2, 4, 6]
"""
    path = comm.bcast(_study(mpi_tmp_path, text) if comm.rank == 0 else None)
    comm.Barrier()
    study = Study(path, out_dir=str(mpi_tmp_path / "orders"))
    assert len(study.runs) == 4 + 2 * 3
    run_study(comm, study, say=lambda *a: None)

    def check():
        out = mpi_tmp_path / "orders"
        report = (out / "report.md").read_text()
        orders = _orders(report)
        assert abs(orders["FD order 2"][0] - 2.0) < 0.15
        assert orders["FD order 4"][0] > 3.8 and orders["FD order 6"][0] > 5.5, orders
        findings = report.split("## Findings")[1]
        assert "best FD" in findings and "FD of the same order" in findings and "FD order" in findings
        ink, img = _ink(out / "pareto.png")
        assert _has_colour(img, (0.545, 0.0, 0.0), tol=0.06) > 30         # FD order 4, dark red
        assert _has_colour(img, (1.0, 0.498, 0.498), tol=0.06) > 30        # FD order 6, light red
        assert _has_colour(img, (1.0, 0.498, 0.055), tol=0.06) > 30        # the second SPH series, tab:orange
    collective_check(comm, check)


def test_a_non_monotone_series_is_flagged_and_reaches_no_target_it_passes_on_the_way_down():
    from types import SimpleNamespace
    from sphpoisson.studies.report import findings, flagged_series

    def point(lap, n, err, t, method="sph"):
        values = {"sph.laplacian": lap, "particles.n": n, "method": method}
        return {"values": values, "method": method, "status": "ok", "N": n, "dx": 1.0 / n, "error": err,
                "worst": err, "time": t, "seeds": [None], "shape": "box", "order": 2}
    # "dip": a lattice cancellation at N = 32 (error falls, then rises again); "steady" converges.
    pts = [point("dip", 16, 2e-2, 0.1), point("dip", 32, 5e-4, 0.2), point("dip", 64, 4e-3, 0.8),
           point("steady", 16, 3e-2, 0.1), point("steady", 32, 8e-3, 0.3), point("steady", 64, 2e-3, 1.0)]
    study = SimpleNamespace(varied=["sph.laplacian", "particles.n"])
    assert flagged_series(study, pts) == ["laplacian=dip"]
    by_target = {f["target"]: f["sph"] for f in findings(study, pts)}
    assert by_target[1e-2][0] == "laplacian=dip"          # below 1e-2 from N = 32 on: cheaper there
    assert by_target[1e-3] is None                        # only the cancellation passed it


def test_repeats_run_the_whole_sweep_again_and_keep_the_keys_of_a_single_pass(tmp_path):
    from sphpoisson.errors import CaseError
    from sphpoisson.studies.study import Study
    text = f"""
[base]
case = "{POISSON}"
set = {{ "particles.distribution" = "perturbed" }}
[sweep]
values = {{ "particles.eta" = [0.0, 0.3], "particles.n" = [16, 20] }}
seeds = [1, 2]
reference = true
"""
    once = Study(_study(tmp_path, text, "once.toml"))
    thrice = Study(_study(tmp_path, text + "repeats = 3\n", "thrice.toml"))
    assert len(once.runs) == 2 + 2 * 2 + 2                  # eta = 0 once, eta = 0.3 per seed, FD per N
    assert len(thrice.runs) == 3 * len(once.runs)
    assert [r["index"] for r in thrice.runs] == list(range(len(thrice.runs)))
    assert [r["repeat"] for r in thrice.runs] == [k // len(once.runs) for k in range(len(thrice.runs))]
    first = thrice.runs[:len(once.runs)]
    assert [r["key"] for r in first] == [r["key"] for r in once.runs]
    assert len({r["key"] for r in thrice.runs}) == len(thrice.runs)
    for bad in ("0", "2.5", "true", "100"):
        with pytest.raises(CaseError, match="sweep.repeats: expected an integer from 1 to"):
            Study(_study(tmp_path, text + f"repeats = {bad}\n", "bad.toml"))
