"""Tests of sphpoisson.case: reading, ``--set`` overrides, defaults and validation.

In-process and serial (no MPI): load_case, parse_override, apply_overrides and resolve are not
collective.  Every invalid input must raise ``CaseError`` whose message starts with the dotted
key (``--set KEY`` for a malformed override, the path for an unreadable file).
"""

import copy
import json
import os
import re

import pytest

from conftest import ROOT
from sphpoisson import case as case_mod
from sphpoisson.case import SCHEMA, apply_overrides, load_case, parse_override, resolve
from sphpoisson.errors import CaseError

DEFAULT_CASE = os.path.join(ROOT, "cases", "poisson2d.toml")

PROBLEM = {"exact": "sin(pi*x)*sin(pi*y)", "source": "-2*pi^2*sin(pi*x)*sin(pi*y)"}


def minimal(**tables):
    raw = {"problem": dict(PROBLEM)}
    for k, v in tables.items():
        if isinstance(v, dict):
            raw.setdefault(k, {}).update(v)
        else:
            raw[k] = v
    return raw


def _get(case, dotted):
    node = case
    for p in dotted.split("."):
        node = node[p]
    return node


def _write(tmp_path, text, name="case.toml"):
    p = tmp_path / name
    p.write_text(text)
    return str(p)


# --------------------------------------------------------------------------------------------
# Defaults
# --------------------------------------------------------------------------------------------


def test_defaults_filled():
    case = resolve(minimal(), name="demo")
    for key, (default, _check) in SCHEMA.items():
        value = _get(case, key)          # every key of the schema is present
        if default is not None and key not in ("name", "boundary.conditions"):
            assert value == default, key
    assert case["name"] == "demo"
    assert case["method"] == "sph"
    assert case["domain"]["dim"] == 2
    assert case["domain"]["box"] == [[0.0, 1.0], [0.0, 1.0]]
    assert case["particles"]["n"] == [64, 64]
    assert case["particles"]["distribution"] == "uniform"
    assert case["particles"]["eta"] == 0.0
    assert case["sph"]["h_over_dx"] == 1.3
    assert case["solver"]["rtol"] == 1e-8
    assert case["output"]["dir"] == os.path.join("out", "demo")
    # Parts not named are Dirichlet with problem.exact, and the resolved case says so.
    assert case["boundary"]["conditions"] == {p: {"type": "dirichlet", "value": None}
                                              for p in ("xmin", "xmax", "ymin", "ymax")}
    assert case["problem"] == PROBLEM
    json.dumps(case)                      # JSON-serialisable (written into summary.json)


@pytest.mark.parametrize("dim", [1, 2, 3])
def test_defaults_follow_dim(dim):
    case = resolve(minimal(domain={"dim": dim}))
    assert case["domain"]["box"] == [[0.0, 1.0]] * dim
    assert case["particles"]["n"] == [64] * dim


def test_numbers_normalised():
    case = resolve(minimal(domain={"box": [[0, 2], [-1, 1]]}, sph={"h_over_dx": 2},
                           solver={"rtol": 1e-6}))
    assert case["domain"]["box"] == [[0.0, 2.0], [-1.0, 1.0]]
    assert all(isinstance(v, float) for pair in case["domain"]["box"] for v in pair)
    assert case["sph"]["h_over_dx"] == 2.0 and isinstance(case["sph"]["h_over_dx"], float)


def test_resolve_does_not_modify_input():
    raw = minimal(particles={"n": 8})
    before = copy.deepcopy(raw)
    resolve(raw)
    assert raw == before


def test_default_case_file():
    case = load_case(DEFAULT_CASE)
    assert case["name"] == "poisson2d"
    assert case["domain"] == {"dim": 2, "box": [[0.0, 1.0], [0.0, 1.0]], "shape": "box", "file": None}
    assert case["particles"]["n"] == [120, 120]
    assert case["sph"]["kernel"] == "cubic_spline"
    assert case["sph"]["laplacian"] == "mcg"
    assert case["boundary"]["method"] == "dummy"
    assert case["output"]["dir"] == "out/poisson2d"
    assert case["problem"] == PROBLEM
    # resolving the resolved case again changes nothing (summary.json's case can be rerun)
    again = resolve(copy.deepcopy(case), name=case["name"])
    assert again == case


def test_name_defaults_to_file_stem(tmp_path):
    path = _write(tmp_path, '[problem]\nexact = "x"\nsource = "0"\n', name="my_case.toml")
    case = load_case(path)
    assert case["name"] == "my_case"
    assert case["output"]["dir"] == os.path.join("out", "my_case")
    path = _write(tmp_path, 'name = "other"\n[problem]\nexact = "x"\nsource = "0"\n', name="b.toml")
    case = load_case(path)
    assert case["name"] == "other"
    assert case["output"]["dir"] == os.path.join("out", "other")


# --------------------------------------------------------------------------------------------
# --set overrides
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("item,key,value", [
    ("particles.n=[128,128]", "particles.n", [128, 128]),
    ("particles.n = [8, 4]", "particles.n", [8, 4]),
    ('sph.kernel="quintic_spline"', "sph.kernel", "quintic_spline"),
    ("sph.kernel='cubic_spline'", "sph.kernel", "cubic_spline"),
    ("sph.laplacian=mea", "sph.laplacian", "mea"),                 # bare word
    ("boundary.method=ghost_2", "boundary.method", "ghost_2"),      # bare word with digit
    ("sph.h_over_dx=1.5", "sph.h_over_dx", 1.5),
    ("solver.rtol=1e-10", "solver.rtol", 1e-10),
    ("particles.seed=7", "particles.seed", 7),
    ("particles.eta=-0.1", "particles.eta", -0.1),
    ("output.vtu=false", "output.vtu", False),
    ("domain.box=[[0,1],[0,2.5]]", "domain.box", [[0, 1], [0, 2.5]]),
    ('problem.exact="x^2 + y"', "problem.exact", "x^2 + y"),
    ("solver.petsc={ksp_monitor = true}", "solver.petsc", {"ksp_monitor": True}),
    ("name=demo", "name", "demo"),
    ("a.b.c=1", "a.b.c", 1),
    ("x=inf", "x", float("inf")),
    ('output.dir="some dir/with space"', "output.dir", "some dir/with space"),
    ("output.dir=a=b", "output.dir", None),     # '=' in the value: not a bare word -> error
])
def test_parse_override(item, key, value):
    if value is None:
        with pytest.raises(CaseError) as info:
            parse_override(item)
        assert str(info.value).startswith(f"--set {key}"), str(info.value)
        return
    k, v = parse_override(item)
    assert k == key
    assert v == value and type(v) is type(value)


@pytest.mark.parametrize("item,fragment", [
    ("sph.kernel", "expected KEY=VALUE"),
    ("=3", "expected KEY=VALUE"),
    ("", "expected KEY=VALUE"),
    ("a..b=1", "is not a dotted key"),
    (".a=1", "is not a dotted key"),
    ("a.=1", "is not a dotted key"),
    ("1a=1", "is not a dotted key"),
    ("sph.h-over-dx=1", "is not a dotted key"),
    ("sph.kernel=", "is not a TOML value"),
    ("sph.kernel=foo bar", "is not a TOML value"),
    ("particles.n=[16,", "is not a TOML value"),
    ("sph.kernel=\"unterminated", "is not a TOML value"),
    ("sph.kernel=cubic-spline", "is not a TOML value"),
])
def test_parse_override_errors(item, fragment):
    with pytest.raises(CaseError) as info:
        parse_override(item)
    msg = str(info.value)
    assert msg.startswith("--set "), msg
    assert fragment in msg, msg
    key = item.partition("=")[0].strip()
    if key:
        assert key in msg, msg


def test_load_case_with_overrides(tmp_path):
    case = load_case(DEFAULT_CASE, ["particles.n=[16,8]", "sph.laplacian=mea", "solver.rtol=1e-6",
                                    "output.vtu=false", 'problem.exact="x*y"',
                                    "particles.distribution=perturbed", "particles.eta=0.25",
                                    "solver.petsc.ksp_monitor=true", "solver.petsc.pc_hypre_type=boomeramg"])
    assert case["particles"]["n"] == [16, 8]
    assert case["sph"]["laplacian"] == "mea"
    assert case["solver"]["rtol"] == 1e-6
    assert case["output"]["vtu"] is False
    assert case["problem"]["exact"] == "x*y"
    assert case["particles"]["distribution"] == "perturbed" and case["particles"]["eta"] == 0.25
    assert case["solver"]["petsc"] == {"ksp_monitor": "true", "pc_hypre_type": "boomeramg"}
    # other keys keep the file's values
    assert case["particles"]["seed"] == 1 and case["sph"]["kernel"] == "cubic_spline"


def test_later_override_wins_and_creates_tables(tmp_path):
    path = _write(tmp_path, '[problem]\nexact = "x"\nsource = "0"\n')
    case = load_case(path, ["sph.h_over_dx=2", "sph.h_over_dx=1.5", "solver.max_it=5"])
    assert case["sph"]["h_over_dx"] == 1.5
    assert case["solver"]["max_it"] == 5


def test_overrides_as_pairs_and_no_mutation():
    raw = minimal()
    before = copy.deepcopy(raw)
    out = apply_overrides(raw, [("sph.kernel", "cubic_spline"), ("particles.n", 8)])
    assert raw == before
    assert out["sph"]["kernel"] == "cubic_spline" and out["particles"]["n"] == 8


def test_override_through_a_value_is_an_error():
    with pytest.raises(CaseError) as info:
        apply_overrides(minimal(sph={"kernel": "cubic_spline"}), [("sph.kernel.x", 1)])
    assert str(info.value).startswith("--set sph.kernel.x: ")


def test_override_with_string_for_number_is_an_error():
    with pytest.raises(CaseError) as info:
        load_case(DEFAULT_CASE, ["solver.rtol=abc"])
    assert str(info.value).startswith("solver.rtol: expected a number, got string 'abc'")


def test_override_unknown_key_is_an_error():
    with pytest.raises(CaseError) as info:
        load_case(DEFAULT_CASE, ["sph.kernal=cubic_spline"])
    assert str(info.value) == "sph.kernal: unknown key (did you mean 'sph.kernel'?)"


# --------------------------------------------------------------------------------------------
# particles.n
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("dim", [1, 2, 3])
def test_particles_n_single_int_broadcast(dim):
    case = resolve(minimal(domain={"dim": dim}, particles={"n": 12}))
    assert case["particles"]["n"] == [12] * dim


def test_particles_n_single_int_from_set():
    case = load_case(DEFAULT_CASE, ["particles.n=32"])
    assert case["particles"]["n"] == [32, 32]


def test_particles_n_per_axis():
    assert resolve(minimal(particles={"n": [3, 5]}))["particles"]["n"] == [3, 5]
    assert resolve(minimal(domain={"dim": 3}, particles={"n": [2, 3, 4]}))["particles"]["n"] == [2, 3, 4]


# --------------------------------------------------------------------------------------------
# Hints
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("raw,message", [
    (minimal(sph={"kernal": "cubic_spline"}), "sph.kernal: unknown key (did you mean 'sph.kernel'?)"),
    (minimal(boundary={"methd": "dummy"}), "boundary.methd: unknown key (did you mean 'boundary.method'?)"),
    (minimal(particles={"distrib": "uniform"}), "particles.distrib: unknown key (did you mean 'particles.distribution'?)"),
    (minimal(solver={"rtl": 1e-8}), "solver.rtl: unknown key (did you mean 'solver.rtol'?)"),
    (minimal(sph={"h_over_d": 1.3}), "sph.h_over_d: unknown key (did you mean 'sph.h_over_dx'?)"),
    (minimal(problem={"exat": "x"}), "problem.exat: unknown key (did you mean 'problem.exact'?)"),
])
def test_unknown_key_hint(raw, message):
    with pytest.raises(CaseError) as info:
        resolve(raw)
    assert str(info.value) == message


@pytest.mark.parametrize("raw,key,value,hint", [
    (minimal(sph={"kernel": "cubic_splin"}), "sph.kernel", "cubic_splin", "cubic_spline"),
    (minimal(sph={"kernel": "cubic-spline"}), "sph.kernel", "cubic-spline", "cubic_spline"),
    (minimal(sph={"laplacian": "mca"}), "sph.laplacian", "mca", None),
    (minimal(boundary={"method": "dumy"}), "boundary.method", "dumy", "dummy"),
    (minimal(particles={"distribution": "perturbd"}), "particles.distribution", "perturbd", "perturbed"),
    (minimal(method="spf"), "method", "spf", "sph"),
])
def test_unknown_value_hint(raw, key, value, hint):
    with pytest.raises(CaseError) as info:
        resolve(raw)
    msg = str(info.value)
    assert msg.startswith(f"{key}: unknown value {value!r}"), msg
    if hint is not None:
        assert f"(did you mean {hint!r}?)" in msg, msg
    else:
        assert "did you mean" in msg, msg
    assert "choose one of: " in msg


def test_no_hint_when_nothing_is_close():
    with pytest.raises(CaseError) as info:
        resolve(minimal(sph={"zzzzzzzz": 1}))
    assert str(info.value) == "sph.zzzzzzzz: unknown key"
    with pytest.raises(CaseError) as info:
        resolve(minimal(sph={"kernel": "qqqqqqqqqqqqqq"}))
    assert "did you mean" not in str(info.value)


# --------------------------------------------------------------------------------------------
# Every error is a CaseError whose message starts with the dotted key
# --------------------------------------------------------------------------------------------

_D = object()   # delete marker

ERRORS = [
    # (id, changes to the minimal case, key, fragment)
    ("unknown-top-level", {"colour": 1}, "colour", "unknown key"),
    ("unknown-table", {"solvr": {"rtol": 1e-8}}, "solvr", "unknown key"),
    ("unknown-nested-table", {"sph": {"extra": {"a": 1}}}, "sph.extra", "unknown key"),
    ("table-not-table", {"sph": 3}, "sph", "expected a table"),
    ("name-not-string", {"name": 5}, "name", "expected a string"),
    ("method-unknown", {"method": "fem"}, "method", "unknown value 'fem'"),
    ("dim-string", {"domain": {"dim": "2"}}, "domain.dim", "expected an integer"),
    ("dim-float", {"domain": {"dim": 2.0}}, "domain.dim", "expected an integer"),
    ("dim-bool", {"domain": {"dim": True}}, "domain.dim", "expected an integer"),
    ("dim-0", {"domain": {"dim": 0}}, "domain.dim", "must be >= 1"),
    ("dim-4", {"domain": {"dim": 4}}, "domain.dim", "must be <= 3"),
    ("box-axes", {"domain": {"box": [[0.0, 1.0]]}}, "domain.box", "expected 2 pairs"),
    ("box-axes-3", {"domain": {"box": [[0, 1]] * 3}}, "domain.box", "expected 2 pairs"),
    ("box-not-list", {"domain": {"box": "unit"}}, "domain.box", "expected 2 pairs"),
    ("box-pair-3", {"domain": {"box": [[0, 1], [0, 1, 2]]}}, "domain.box", "axis 1"),
    ("box-pair-string", {"domain": {"box": [[0, 1], [0, "1"]]}}, "domain.box", "axis 1"),
    ("box-lo-eq-hi", {"domain": {"box": [[0, 1], [1, 1]]}}, "domain.box", "need lo < hi"),
    ("box-lo-gt-hi", {"domain": {"box": [[2, 1], [0, 1]]}}, "domain.box", "axis 0: need lo < hi"),
    ("box-inf", {"domain": {"box": [[0, 1], [0, float("inf")]]}}, "domain.box", "finite"),
    ("box-nan", {"domain": {"box": [[float("nan"), 1], [0, 1]]}}, "domain.box", "axis 0"),
    ("n-negative", {"particles": {"n": [16, -4]}}, "particles.n", "axis 1: must be between 1"),
    ("n-zero", {"particles": {"n": 0}}, "particles.n", "must be between 1"),
    ("n-length", {"particles": {"n": [16, 16, 16]}}, "particles.n", "expected 2 integers"),
    ("n-empty", {"particles": {"n": []}}, "particles.n", "expected 2 integers"),
    ("n-float", {"particles": {"n": [16, 16.0]}}, "particles.n", "axis 1: expected an integer"),
    ("n-string", {"particles": {"n": "16"}}, "particles.n", "expected 2 integers"),
    ("n-huge", {"particles": {"n": [2**22, 2]}}, "particles.n", "axis 0: must be between 1"),
    ("n-one-particle", {"particles": {"n": [1, 1]}}, "particles.n", "at least 2 particles"),
    ("distribution", {"particles": {"distribution": "random"}}, "particles.distribution", "unknown value"),
    ("eta-0.5", {"particles": {"distribution": "perturbed", "eta": 0.5}}, "particles.eta", "must be < 0.5"),
    ("eta-0.7", {"particles": {"distribution": "perturbed", "eta": 0.7}}, "particles.eta", "must be < 0.5"),
    ("eta-negative", {"particles": {"distribution": "perturbed", "eta": -0.1}}, "particles.eta", "must be >= 0"),
    ("eta-uniform", {"particles": {"eta": 0.2}}, "particles.eta", "only used with particles.distribution"),
    ("eta-chaotic", {"particles": {"distribution": "chaotic", "eta": 0.2}}, "particles.eta", "only used"),
    ("seed-negative", {"particles": {"seed": -1}}, "particles.seed", "must be >= 0"),
    ("seed-float", {"particles": {"seed": 1.5}}, "particles.seed", "expected an integer"),
    ("kernel-unknown", {"sph": {"kernel": "cubic_splin"}}, "sph.kernel", "unknown value"),
    ("kernel-number", {"sph": {"kernel": 3}}, "sph.kernel", "expected a string"),
    ("h-string", {"sph": {"h_over_dx": "1.3"}}, "sph.h_over_dx", "expected a number, got string '1.3'"),
    ("h-bool", {"sph": {"h_over_dx": True}}, "sph.h_over_dx", "expected a number"),
    ("h-high", {"sph": {"h_over_dx": 5.0}}, "sph.h_over_dx", "must be <= 4"),
    ("h-low", {"sph": {"h_over_dx": 0.1}}, "sph.h_over_dx", "must be >= 0.5"),
    ("h-nan", {"sph": {"h_over_dx": float("nan")}}, "sph.h_over_dx", "must be finite"),
    ("laplacian-unknown", {"sph": {"laplacian": "brookshaw"}}, "sph.laplacian", "unknown value"),
    ("regularization-0", {"sph": {"regularization": 0.0}}, "sph.regularization", "must be > 0"),
    ("boundary-unknown", {"boundary": {"method": "mirror"}}, "boundary.method", "unknown value"),
    ("layers-negative", {"boundary": {"layers": -1}}, "boundary.layers", "must be >= 0"),
    ("exact-missing", {"problem": {"exact": _D}}, "problem.exact", "is required"),
    ("source-missing", {"problem": {"source": _D}}, "problem.source", "is required"),
    ("problem-missing", {"problem": _D}, "problem.", "is required"),
    ("exact-number", {"problem": {"exact": 1}}, "problem.exact", "expected a math expression"),
    ("exact-unknown-name", {"problem": {"exact": "sin(pi*q)"}}, "problem.exact", "unknown name 'q'"),
    ("exact-import", {"problem": {"exact": "__import__('os').system('touch PWNED')"}},
     "problem.exact", "is not allowed"),
    ("source-attribute", {"problem": {"source": "x.__class__"}}, "problem.source", "Attribute"),
    ("source-syntax", {"problem": {"source": "sin(x"}}, "problem.source", "invalid expression"),
    ("source-empty", {"problem": {"source": ""}}, "problem.source", "empty expression"),
    ("rtol-0", {"solver": {"rtol": 0}}, "solver.rtol", "must be > 0"),
    ("rtol-1", {"solver": {"rtol": 1.0}}, "solver.rtol", "must be < 1"),
    ("rtol-negative", {"solver": {"rtol": -1e-8}}, "solver.rtol", "must be > 0"),
    ("rtol-string", {"solver": {"rtol": "1e-8"}}, "solver.rtol", "expected a number"),
    ("atol-negative", {"solver": {"atol": -1.0}}, "solver.atol", "must be >= 0"),
    ("max_it-0", {"solver": {"max_it": 0}}, "solver.max_it", "must be >= 1"),
    ("petsc-not-table", {"solver": {"petsc": "ksp_monitor"}}, "solver.petsc", "expected a table"),
    ("petsc-dash", {"solver": {"petsc": {"-ksp_monitor": True}}}, "solver.petsc.-ksp_monitor", "without the leading '-'"),
    ("petsc-value", {"solver": {"petsc": {"ksp_type": [1]}}}, "solver.petsc.ksp_type", "expected a string, number or boolean"),
    ("output-dir-number", {"output": {"dir": 1}}, "output.dir", "expected a string"),
    ("output-vtu-int", {"output": {"vtu": 1}}, "output.vtu", "expected true or false"),
    ("fd-perturbed", {"method": "fd", "particles": {"distribution": "perturbed", "eta": 0.1}},
     "particles.distribution", "uniform"),
    ("consistency-old-name", {"diagnostics": {"consistency": ["C_0^0", "c10"]}}, "diagnostics.consistency",
     "'c10' is the old name of 'C_0^1'"),
    ("consistency-unknown", {"diagnostics": {"consistency": ["C_2^0"]}}, "diagnostics.consistency",
     "unknown residual 'C_2^0'; choose from C_0^0, C_1^0, C_0^1, C_1^1"),
    ("consistency-empty", {"diagnostics": {"consistency": []}}, "diagnostics.consistency", "non-empty array"),
    ("fd-order-string", {"method": "fd", "fd": {"order": "6"}}, "fd.order", "expected an integer"),
    ("fd-order-8", {"method": "fd", "fd": {"order": 8}}, "fd.order", "must be one of 2, 4, 6"),
    ("fd-order-6-anisotropic", {"method": "fd", "fd": {"order": 6}, "particles": {"n": [32, 16]}},
     "fd.order", "the same spacing on every axis"),
    ("fd-order-6-few-cells", {"method": "fd", "fd": {"order": 6}, "particles": {"n": 12}},
     "particles.n", "fd.order = 6 needs at least 14 cells per axis"),
    ("fd-pure-neumann", {"method": "fd", "boundary": {"conditions": {
        p: {"type": "neumann"} for p in ("xmin", "xmax", "ymin", "ymax")}}},
     "boundary.conditions", "at least one Dirichlet part"),
]


def _apply(raw, changes):
    raw = copy.deepcopy(raw)
    for k, v in changes.items():
        if v is _D:
            raw.pop(k, None)
        elif isinstance(v, dict) and isinstance(raw.get(k), dict):
            for kk, vv in v.items():
                if vv is _D:
                    raw[k].pop(kk, None)
                else:
                    raw[k][kk] = vv
        else:
            raw[k] = v
    return raw


@pytest.mark.parametrize("changes,key,fragment", [e[1:] for e in ERRORS], ids=[e[0] for e in ERRORS])
def test_error_names_key(changes, key, fragment):
    with pytest.raises(CaseError) as info:
        resolve(_apply(minimal(), changes))
    msg = str(info.value)
    if key.endswith("."):
        assert msg.startswith(key), msg
    else:
        assert msg.startswith(f"{key}: "), msg
    assert fragment in msg, msg
    assert "\n" not in msg


def test_first_offending_key_is_reported():
    raw = minimal(sph={"h_over_dx": 9.0}, solver={"rtol": 0})
    with pytest.raises(CaseError, match=r"^sph\.h_over_dx: "):
        resolve(raw)


# --------------------------------------------------------------------------------------------
# Files
# --------------------------------------------------------------------------------------------


def test_missing_file(tmp_path):
    path = str(tmp_path / "nope.toml")
    with pytest.raises(CaseError) as info:
        load_case(path)
    assert str(info.value) == f"{path}: no such case file"


def test_directory_is_not_a_case(tmp_path):
    with pytest.raises(CaseError) as info:
        load_case(str(tmp_path))
    assert str(info.value).startswith(f"{tmp_path}: ")


@pytest.mark.parametrize("text", ["[sph\nkernel = 1\n", "a = \n", "a = 1\na = 2\n", 'x = "unterminated\n'])
def test_invalid_toml_names_file(tmp_path, text):
    path = _write(tmp_path, text, name="broken.toml")
    with pytest.raises(CaseError) as info:
        load_case(path)
    msg = str(info.value)
    assert msg.startswith(f"{path}: invalid TOML"), msg


def test_not_utf8(tmp_path):
    p = tmp_path / "latin1.toml"
    p.write_bytes(b'[problem]\nexact = "x\xff"\n')
    with pytest.raises(CaseError) as info:
        load_case(str(p))
    assert str(info.value).startswith(f"{p}: ")


def test_file_errors_before_override_errors(tmp_path):
    path = str(tmp_path / "nope.toml")
    with pytest.raises(CaseError, match=re.escape(path)):
        load_case(path, ["sph.kernal=1"])


@pytest.mark.parametrize("item,start", [
    ("sph.kernel", "--set sph.kernel: expected KEY=VALUE"),
    ("sph.kernal=cubic_spline", "sph.kernal: unknown key (did you mean 'sph.kernel'?)"),
    ("particles.n=[16,-1]", "particles.n: axis 1: must be between 1"),
    ("particles=3", "particles: expected a table"),
    ("sph.kernel.x=1", "--set sph.kernel.x: "),
])
def test_load_case_override_errors(item, start):
    with pytest.raises(CaseError) as info:
        load_case(DEFAULT_CASE, [item])
    assert str(info.value).startswith(start), str(info.value)


def test_case_errors_are_exit_status_2():
    assert CaseError.exit_status == 2
    assert issubclass(case_mod.CaseError, Exception)


def test_the_boundary_parts_a_condition_names_are_the_shapes_own():
    """``boundary.conditions`` accepts the part names a shape class declares (``part_names``),
    and only those: a new shape with two walls needs no line outside its class."""
    from sphpoisson.geometry import shapes

    class TwoWalls(shapes.Disk):
        shape = "two_walls"

        @classmethod
        def part_names(cls, dim):
            return ("inner", "outer")

    with shapes.SHAPES.temporary("two_walls", TwoWalls):
        case = load_case(DEFAULT_CASE, ['domain.shape="two_walls"',
                                        'boundary.conditions={inner={type="neumann"}}'])
        assert case["boundary"]["conditions"]["inner"]["type"] == "neumann"
        assert case["boundary"]["conditions"]["outer"]["type"] == "dirichlet"
        with pytest.raises(CaseError, match=r"boundary\.conditions\.wall: unknown boundary part; the parts of a "
                                            r"two_walls in 2D are: inner, outer"):
            load_case(DEFAULT_CASE, ['domain.shape="two_walls"', 'boundary.conditions={wall={type="neumann"}}'])
