"""Every shipped case and study runs, small, through the command line (like scikit-fem's
test_examples): ``sphpoisson run cases/<name>.toml --set particles.n=[...]`` and ``sphpoisson
study`` of each ``cases/studies/*.toml`` cut to a tiny sweep.

The command line's code runs in this process (``cli._main``, the entry point without taking the
process's signals) on every rank, so a case costs its solve, not a Python start-up.  Marked
``mpi_only``: they run in the 2-rank pass of scripts/test, which shows all a serial run would
(cases/scene_disk.py, the script, is run by tests/test_api.py).
"""

import glob
import json
import math
import os
import time

import numpy as np
import pytest

from conftest import ROOT
from sph_helpers import collective_check

CASES = sorted(glob.glob(os.path.join(ROOT, "cases", "*.toml")))
STUDIES = sorted(glob.glob(os.path.join(ROOT, "cases", "studies", "*.toml")))
SMALL = {2: [16, 16], 3: [8, 8, 8]}


def _name(path):
    return os.path.splitext(os.path.basename(path))[0]


def _cli(comm, *argv):
    """Exit status of ``sphpoisson *argv`` on every rank of ``comm`` (COMM_WORLD).  Collective."""
    from sphpoisson import cli
    return comm.allreduce(cli._main(list(argv), time.perf_counter()), op=__import__("mpi4py").MPI.MAX)


def _summary(out):
    import jsonschema
    with open(out / "summary.json") as f:
        summary = json.load(f)
    with open(os.path.join(ROOT, "docs", "schema", "summary.schema.json")) as f:
        jsonschema.validate(summary, json.load(f))
    return summary


def _wavenumber_squared(case):
    """|k|^2 of the exact solution u, an eigenfunction of the Laplacian: -Δu / u where u is not
    small."""
    from sphpoisson.expressions import compile_expression
    points = np.random.default_rng(0).uniform(0.2, 0.8, size=(50, case["domain"]["dim"]))
    u, _, lap = compile_expression(case["problem"]["exact"]).derivatives(points)
    big = np.abs(u) > 0.1
    return float(np.median(-lap[big] / u[big]))


def _case_overrides(path):
    from sphpoisson.case import load_case
    case = load_case(path, [])
    if case["particles"].get("file"):
        return case, []                                   # a scene: its particles are its file
    sets = [f"particles.n={SMALL[case['domain']['dim']]}"]
    return load_case(path, sets), sets


@pytest.mark.mpi
@pytest.mark.mpi_only
@pytest.mark.parametrize("path", CASES, ids=_name)
def test_a_shipped_case_runs_small(comm, mpi_tmp_path, path):
    """Exit 0 and a valid summary.json; a solve converges to a relative L2 error below |k|^2 h^2,
    the size of the second-order truncation term of an exact solution of wavenumber k; an
    operators task meets what theory says of its field (exactness on constants, linears,
    quadratics on the lattice; the truncation bound on sin(6x))."""
    case, sets = _case_overrides(path)
    out = mpi_tmp_path / _name(path)
    status = _cli(comm, "run", path, "--out", str(out), "--quiet", *[a for s in sets for a in ("--set", s)])
    collective_check(comm, lambda: _check_case(out, case, status))


def _check_case(out, case, status):
    assert status == 0, f"exit status {status}"
    s = _summary(out)
    h = s["h"]
    if s["task"] == "operators":
        ops = s["operators"]
        assert all(math.isfinite(e["linf"]) for e in ops.values()), ops
        field = case["operators"]["field"]
        exact = {"2.5": ["gminus", "grad_renormalized"] + [k for k in ops if k.startswith("laplacian_")],
                 "x + y": ["grad_renormalized", "fpm_gradient", "cspm_gradient", "inverse_kernel_gradient",
                           "laplacian_fatehi_manzari"],
                 "x*x + 3*x*y - 2*y*y + x": ["laplacian_fatehi_manzari", "laplacian_fpm", "laplacian_renormalized",
                                            "laplacian_inverse_kernel"]}
        if field in exact:
            assert {k: ops[k]["linf"] for k in exact[field] if ops[k]["linf"] > 1e-10} == {}
        else:
            assert field == "sin(6*x)", field
            bound = (6 * h) ** 2
            assert ops["grad_renormalized"]["l2"] < bound and ops["laplacian_fatehi_manzari"]["l2"] < bound, ops
        return
    assert s["ksp"]["converged"], s["ksp"]
    bound = _wavenumber_squared(case) * h ** 2
    assert math.isfinite(s["error"]["l2"]) and s["error"]["l2"] < bound, (s["error"], bound)


def _toml(value):
    if isinstance(value, dict):
        return "{ " + ", ".join(f"{json.dumps(k)} = {_toml(v)}" for k, v in value.items()) + " }"
    return json.dumps(value)             # strings, numbers, booleans and their lists are TOML too


def _tiny(path, tmp):
    """The study at ``path`` cut to a tiny sweep, written into ``tmp``; its path.  The first value
    of each swept key (the first two pairs of a zip), N = 12 and 16 where N is swept, 16 where the
    base case sets it, the first seed and reference order, at most two repeats; no plots."""
    import tomllib
    with open(path, "rb") as f:
        study = tomllib.load(f)
    base, sweep = study["base"], study["sweep"]
    base["case"] = os.path.normpath(os.path.join(os.path.dirname(path), base["case"]))
    if "particles.n" in base.get("set", {}):
        base["set"]["particles.n"] = [16, 16]
    keep = 2 if sweep.get("mode") == "zip" else 1
    sweep["values"] = {k: v[:keep] for k, v in sweep["values"].items()}
    if "particles.n" in sweep["values"]:
        sweep["values"]["particles.n"] = [12, 16]
    for key in ("seeds", "reference"):
        if isinstance(sweep.get(key), list):
            sweep[key] = sweep[key][:1]
    if "repeats" in sweep:
        sweep["repeats"] = min(sweep["repeats"], 2)     # the repeats still pass, twice over
    study["output"] = {"plots": False}                # the plots cost seconds; tests/studies/ reads them
    lines = [f"{k} = {_toml(v)}" for k, v in study.items() if not isinstance(v, dict)]
    for table in ("base", "sweep", "output"):
        lines += [f"[{table}]"] + [f"{k} = {_toml(v)}" for k, v in study[table].items()]
    target = tmp / os.path.basename(path)
    target.write_text("\n".join(lines) + "\n")
    return str(target)


@pytest.mark.mpi
@pytest.mark.mpi_only
@pytest.mark.parametrize("path", STUDIES, ids=_name)
def test_a_shipped_study_runs_as_a_tiny_sweep(comm, mpi_tmp_path, path):
    """Exit 0, every run of the tiny sweep ok, the table and the report written."""
    tiny = comm.bcast(_tiny(path, mpi_tmp_path) if comm.Get_rank() == 0 else None)
    out = mpi_tmp_path / "out"
    status = _cli(comm, "study", tiny, "--out", str(out))

    def check():
        import csv
        assert status == 0, f"exit status {status}"
        with open(out / "results.csv") as f:
            rows = list(csv.DictReader(f))
        assert rows and [r["status"] for r in rows] == ["ok"] * len(rows), rows
        assert (out / "report.md").read_text().startswith("#")
    collective_check(comm, check)


def test_every_run_of_every_shipped_study_is_a_valid_case():
    """The whole sweep of each shipped study resolves (a misspelt value in any run fails here,
    not hours into the study)."""
    from sphpoisson.studies.study import Study
    for path in STUDIES:
        study = Study(path)
        # A repeat runs the overrides of its first pass: that pass is the whole sweep.
        bad = {str(r["values"]): m for r in study.runs if r["repeat"] == 0
               for m in [study._resolved(r["overrides"])[1]] if m}
        assert bad == {}, f"{_name(path)}: {bad}"
