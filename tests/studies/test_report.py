"""The report's analysis on records built by hand: the cost of a series interpolated at a target,
the median of repeated runs, the spread over seeds and the findings' FD columns.  Serial and
cheap: no solve runs here (tests/studies/test_study.py runs studies)."""

import json
from types import SimpleNamespace

import numpy as np
import pytest

from sphpoisson.studies.report import TARGETS, cost_at, cost_series, findings, points, report_text


def test_cost_is_exact_on_a_power_law():
    # time = c * error^-p and N = (a / error)^(1/2): linear in log-log, so the interpolation
    # between any two bracketing runs is the law itself.
    n = np.array([16.0, 32.0, 64.0, 128.0, 256.0])
    error = 3.0 / n ** 2
    time = 2e-3 * n ** 2.3
    for target in (1e-2, 3.3e-3, 1e-3, 2e-4, 6e-5):
        cost = cost_at(error, time, target, n)
        n_at = np.sqrt(3.0 / target)
        assert cost["kind"] == "interpolated"
        assert cost["N"] == pytest.approx(n_at, rel=1e-12)
        assert cost["time"] == pytest.approx(2e-3 * n_at ** 2.3, rel=1e-12)
    # On a run itself the cost is that run's.
    assert cost_at(error, time, error[2], n)["time"] == pytest.approx(time[2], rel=1e-12)


def test_a_target_beyond_the_data_is_not_reached_and_one_before_it_is_an_upper_bound():
    n = np.array([16.0, 32.0, 64.0])
    error, time = 1.0 / n ** 2, n ** 2 * 1e-4
    assert cost_at(error, time, 0.5 * error[-1], n) is None          # finer than the finest run: no extrapolation
    coarse = cost_at(error, time, 2.0 * error[0], n)
    assert coarse == {"time": time[0], "N": 16.0, "kind": "at_most"}
    assert cost_at([], [], 1e-3) is None
    assert cost_at([np.nan, 1e-4], [1.0, 2.0], 1e-3)["kind"] == "interpolated"   # a NaN error is not below


def test_a_target_passed_only_on_the_way_down_is_not_reached():
    # A lattice cancellation: 5e-4 at N = 32, then 4e-3 at 64 and 1e-3 at 128.
    error, time, n = [2e-2, 5e-4, 4e-3, 6e-4], [0.1, 0.2, 0.8, 3.2], [16, 32, 64, 128]
    assert cost_at(error[:3], time[:3], 1e-3, n[:3]) is None
    # Once the error stays below, the cost is interpolated across the last rise (64 -> 128),
    # not taken at the dip.
    cost = cost_at(error, time, 1e-3, n)
    s = np.log(1e-3 / 4e-3) / np.log(6e-4 / 4e-3)
    assert cost["kind"] == "interpolated" and 0 < s < 1
    assert cost["time"] == pytest.approx(0.8 * 4.0 ** s, rel=1e-12)
    assert 64 < cost["N"] < 128


def _record(values, seed, repeat, l2, total, method="sph", shape="box"):
    case = {"method": method, "particles.n": [values["particles.n"]] * 2, "domain.shape": shape,
            "sph.laplacian": values.get("sph.laplacian", "mcg"), "sph.order": 4,
            "fd.order": values.get("fd.order", 2)}
    return {"key": json.dumps([values, seed, repeat]), "index": 0, "values": values, "seed": seed,
            "repeat": repeat, "status": "ok", "message": "", "case": case, "ranks": 2,
            "n_particles": values["particles.n"] ** 2, "dx": 1.0 / values["particles.n"],
            "error": {"l2": l2, "linf": 2 * l2}, "ksp": {"iterations": 10}, "timings": {"total": total}}


def _study(**kw):
    base = {"varied": ["sph.laplacian", "particles.n", "method"], "repeats": 3, "name": "hand", "path": "hand.toml",
            "out_dir": "/nonexistent", "description": "", "base_set": {}, "case_path": "hand.toml",
            "mode": "product", "values": {"sph.laplacian": ["a"], "particles.n": [16]}, "seeds": [1, 2, 3],
            "reference": [2, 4]}
    return SimpleNamespace(**{**base, **kw})


def test_a_point_takes_the_median_of_its_repeats_and_the_mean_over_seeds():
    v = {"sph.laplacian": "fatehi_manzari", "particles.n": 32, "method": "sph"}
    # Seed 1: one slow repeat (a busy machine); seed 2: steady.  Errors agree across repeats.
    recs = [_record(v, 1, r, 1e-3, t) for r, t in enumerate([1.0, 9.0, 1.2])]
    recs += [_record(v, 2, r, 3e-3, t) for r, t in enumerate([2.0, 2.2, 1.8])]
    (p,) = points(_study(), recs)
    assert p["time"] == pytest.approx((1.2 + 2.0) / 2)
    assert p["repeats"] == 3 and p["time_spread"] == pytest.approx(9.0)
    assert p["seeds"] == [1, 2]
    assert (p["error"], p["best"], p["worst"]) == pytest.approx((2e-3, 1e-3, 3e-3))
    assert p["linf"] == pytest.approx(4e-3)


def _trade_records():
    """SPH series "slow" and "fast" (order 2, three seeds) and FD orders 2 and 4, each run
    repeated three times; each series' errors and times are power laws of N."""
    recs = []
    for n in (16, 32, 64, 128):
        for lap, c_err, c_time in (("slow", 4.0, 1e-3), ("fast", 2.0, 1e-3)):
            for seed, f in ((1, 0.8), (2, 1.0), (3, 1.25)):
                v = {"sph.laplacian": lap, "particles.n": n, "method": "sph"}
                recs += [_record(v, seed, r, f * c_err / n ** 2, c_time * n ** 2 * (1 + 0.5 * r)) for r in range(3)]
        for order in (2, 4):
            v = {"method": "fd", "fd.order": order, "particles.n": n}
            recs += [_record(v, None, r, 1.0 / n ** order, 1e-4 * n ** 2 * order) for r in range(3)]
    return recs


def test_findings_compare_the_cheapest_sph_series_with_fd_of_its_order_and_the_best_fd():
    study = _study()
    pts = points(study, _trade_records())
    series = cost_series(study, pts)
    assert set(series) == {"laplacian=slow", "laplacian=fast", "FD order 2", "FD order 4"}
    t = 1e-3
    # "fast", worst seed 1.25 * 2 / N^2 = 1e-3 at N^2 = 2500; its median time 1.5e-3 * N^2.
    fast = series["laplacian=fast"]["costs"][t]
    assert fast["N"] == pytest.approx(50.0) and fast["time"] == pytest.approx(1.5e-3 * 2500)
    by_target = {f["target"]: f for f in findings(study, pts)}
    f = by_target[t]
    assert f["sph"][0] == "laplacian=fast" and f["order"] == 2
    assert f["fd_same"][0] == "FD order 2" and f["fd_same"][1]["time"] == pytest.approx(1e-4 * 1000 * 2)
    assert f["fd_best"][0] == "FD order 4" and f["fd_best"][1]["kind"] == "at_most"
    # Finer than every SPH run: not reached, while FD 4 still reaches it.
    assert by_target[TARGETS[-1]]["sph"] is None and by_target[TARGETS[-1]]["fd_best"] is not None


def test_the_report_shows_the_seed_spread_the_repeats_and_the_fd_columns():
    study = _study()
    text = report_text(study, _trade_records(), command="sphpoisson study hand.toml")
    spread = text.split("## Spread over seeds")[1].split("\n## ")[0]
    row = next(line for line in spread.splitlines() if line.startswith("| laplacian=fast, N=32 |"))
    cells = [c.strip() for c in row.strip("|").split("|")]
    e = 2.0 / 32 ** 2
    assert cells[1] == "1, 2, 3"
    assert [float(c) for c in cells[2:5]] == pytest.approx([e * (0.8 + 1 + 1.25) / 3, 0.8 * e, 1.25 * e], rel=5e-3)
    assert float(cells[5]) == pytest.approx(1.25 / 0.8, rel=5e-3)
    assert "median total wall time of each run's 3 repeats" in text
    head = text.split("## Findings")[1]
    assert "FD of the same order" in head and "best FD" in head
    row = next(line for line in head.splitlines() if line.startswith("| 1e-03 |"))
    assert "laplacian=fast" in row and "FD order 2:" in row and "FD order 4: ≤" in row
    # The ratio to FD of order 2 is of two interpolated times; to FD 4 a lower bound.
    cells = [c.strip() for c in row.strip("|").split("|")]
    assert float(cells[4]) == pytest.approx(1.5e-3 * 2500 / (1e-4 * 1000 * 2), rel=5e-3)
    assert cells[6].startswith("≥ ")
