"""Exit statuses and error messages of the command line.

The contract (docs/guide/robustness.md): exit 0 on success; 2 for a bad case file or bad
arguments, with one clear message naming the key and the problem, on every rank count, with no
traceback and nothing half-written; 3 when the solver did not converge (the summary still says
why); 1 for anything else.

Most commands run in this process (``sph_helpers.cli_in_process``: ``cli._main``, what the
``sphpoisson`` command runs once it has taken the process's signals, with the same arguments, in
the command's directory, its output captured at file descriptors 1 and 2): a bad key costs its
validation, not a Python start-up.  A spec with ``ranks`` runs as ``mpirun -n RANKS sphpoisson
...`` where the point needs processes of its own: one message, from rank 0, on 1, 2 and 3 ranks
(for an error found before MPI starts, in the case, in data that some ranks hold only, in the
memory of the ranks' host, in an output directory of the user's); what the interpreter decodes
from the command line and PETSc reads from it; the runs whose summary and output come from 2
ranks (success, divergence, a wrong solution, warnings).  Both kinds go through the same tests.

These tests start their own ``mpirun`` from the serial pytest run, so they are not marked
``mpi``.  Every mpirun costs about half a second, so a module-scoped fixture runs all of them
at once on a thread pool (the in-process commands meanwhile, one after another) and caches the
results; each test only inspects its own.  Every mpirun has a 60 s timeout, so a hang fails its
test instead of the whole suite.
"""

import concurrent.futures
import json
import math
import os
import shutil
import signal
import subprocess
import sys
import time
import tomllib
from dataclasses import dataclass, field

import numpy as np
import pytest

from conftest import subprocess_env
from sph_helpers import cli_in_process

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
DEFAULT_CASE = os.path.join(ROOT, "cases", "poisson2d.toml")
MPIRUN = shutil.which("mpirun")
TIMEOUT = 60
WORKERS = max(2, min(6, 2 * (os.cpu_count() or 1)))
ERROR_PREFIX = "sphpoisson: error:"

pytestmark = pytest.mark.skipif(MPIRUN is None, reason="mpirun not found")


def _sphpoisson():
    exe = shutil.which("sphpoisson") or os.path.join(os.path.dirname(sys.executable), "sphpoisson")
    return [exe] if os.path.exists(exe) else [sys.executable, "-m", "sphpoisson"]


# --------------------------------------------------------------------------------------------
# Case files: the default case with particles.n = [16, 16], changed by dotted keys
# --------------------------------------------------------------------------------------------

DELETE = object()


def _base_case():
    with open(DEFAULT_CASE, "rb") as fh:
        raw = tomllib.load(fh)
    raw["particles"]["n"] = [16, 16]
    return raw


def _toml_key(k):
    return k if k and all(c.isalnum() or c in "_-" for c in k) and k.isascii() else json.dumps(k)


def _toml_value(v):
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)      # JSON's escapes (\" \\ \n \uXXXX) are TOML basic-string escapes
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{_toml_key(k)} = {_toml_value(x)}" for k, x in v.items()) + "}"
    raise TypeError(type(v))


def dump_toml(raw):
    lines = [f"{_toml_key(k)} = {_toml_value(v)}" for k, v in raw.items() if not isinstance(v, dict)]
    for k, v in raw.items():
        if isinstance(v, dict):
            lines.append(f"\n[{_toml_key(k)}]")
            lines += [f"{_toml_key(kk)} = {_toml_value(vv)}" for kk, vv in v.items()]
    return "\n".join(lines) + "\n"


def make_case(changes):
    raw = _base_case()
    for dotted, value in changes.items():
        *tables, leaf = dotted.split(".")
        node = raw
        for t in tables:
            node = node.setdefault(t, {})
        if value is DELETE:
            node.pop(leaf, None)
        else:
            node[leaf] = value
    return dump_toml(raw)


# --------------------------------------------------------------------------------------------
# The runs
# --------------------------------------------------------------------------------------------


@dataclass
class Spec:
    id: str
    changes: dict = field(default_factory=dict)   # dotted key -> value (DELETE removes it)
    args: list = field(default_factory=list)      # after the case; "{tmp}" is substituted
    expect: list = field(default_factory=list)    # fragments of stderr, each exactly once
    raw: str = None                               # case file text instead of `changes`
    case: str = "{tmp}/case.toml"                 # None: no case argument at all
    out: str = "{tmp}/out"                        # None: no --out
    ranks: int = None                             # None: in this process; N: mpirun -n N
    status: int = 2
    command: str = "run"
    setup: object = None                          # callable(tmp) run before the command
    env: dict = field(default_factory=dict)


def _regular_file(tmp):
    (tmp / "afile").write_text("not a directory\n")


def _marked(path, kind):
    from sphpoisson.outdir import write_marker
    path.mkdir(parents=True)
    write_marker(path, kind)


STUDY = """base.case = "case.toml"
[sweep]
values = { "sph.h_over_dx" = [1.3] }
"""


def _users_directory(name, study=False):
    """A directory of the user's at ``tmp/name``: a subdirectory and a file that must survive."""
    def make(tmp):
        (tmp / name / "keep").mkdir(parents=True)
        (tmp / name / "keep" / "f").write_text("user data\n")
        if study:
            (tmp / "study.toml").write_text(STUDY)
    return make


def _mesh(name):
    """Setup: write a mesh file ``name`` into the run's directory (scripts/make_mesh.py makes it):
    ``circle.vtk`` a closed 64-segment polyline, ``open.vtk`` the same without one segment,
    ``sphere.stl`` a closed sphere, ``open.stl`` without one facet, ``garbage.stl`` not a mesh,
    ``tiny.stl`` a sphere of radius 0.01 at the unit cube's centre, ``overlap.stl`` two
    overlapping spheres in one file."""
    def make(tmp):
        import meshio
        sys.path.insert(0, os.path.join(ROOT, "scripts"))
        import make_mesh
        path = str(tmp / name)
        if name == "overlap.stl":
            m = meshio.read(make_mesh.sphere_surface(path, resolution=12))
            meshio.write(path, meshio.Mesh(np.concatenate([m.points, m.points + [0.4, 0.0, 0.0]]),
                                           [(m.cells[0].type, np.concatenate([m.cells[0].data,
                                                                              m.cells[0].data + len(m.points)]))]))
        elif name == "tiny.stl":
            make_mesh.sphere_surface(path, radius=0.01, resolution=8)
        elif name == "garbage.stl":
            (tmp / name).write_text("solid this is not\n  facet normal nonsense\n")
        elif name.endswith(".vtk"):
            make_mesh.circle_polyline(path, segments=64)
            if name.startswith("open"):
                m = meshio.read(path)
                meshio.write(path, meshio.Mesh(m.points, [("line", m.cells[0].data[1:])]))
        else:
            make_mesh.sphere_surface(path, resolution=12)
            if name.startswith("open"):
                m = meshio.read(path)
                meshio.write(path, meshio.Mesh(m.points, [("triangle", m.cells[0].data[1:])]))
    return make


MESH2 = {"domain.shape": "mesh", "domain.file": "open.vtk"}
MESH3 = {"domain.dim": 3, "domain.shape": "mesh", "domain.box": DELETE, "particles.n": [8, 8, 8]}


PWNED = "__import__('os').system('touch PWNED')"

BAD = [
    Spec("unknown-top-level-key", {"colour": "red"}, expect=["colour: unknown key"]),
    Spec("unknown-key-did-you-mean", {"sph.kernal": "cubic_spline"},
         expect=["sph.kernal: unknown key (did you mean 'sph.kernel'?)"]),
    Spec("unknown-table", {"solvr.rtol": 1e-8}, expect=["solvr: unknown key"]),
    Spec("wrong-type-string-for-number", {"sph.h_over_dx": "1.3"},
         expect=["sph.h_over_dx: expected a number, got string '1.3'"]),
    Spec("h_over_dx-too-large", {"sph.h_over_dx": 5.0}, ranks=2, expect=["sph.h_over_dx: must be <= 4"]),
    Spec("h_over_dx-too-small", {"sph.h_over_dx": 0.25}, expect=["sph.h_over_dx: must be >= 0.5"]),
    Spec("eta-0.5", {"particles.distribution": "perturbed", "particles.eta": 0.5},
         expect=["particles.eta: must be < 0.5"]),
    Spec("eta-with-uniform", {"particles.distribution": "uniform", "particles.eta": 0.2},
         expect=['particles.eta: is only used with particles.distribution = "perturbed"']),
    Spec("kernel-unknown", {"sph.kernel": "cubic_splin"},
         expect=["sph.kernel: unknown value 'cubic_splin' (did you mean 'cubic_spline'?)"]),
    Spec("laplacian-unknown", {"sph.laplacian": "brookshaw"},
         expect=["sph.laplacian: unknown value 'brookshaw'"]),
    Spec("boundary-method-unknown", {"boundary.method": "mirror"},
         expect=["boundary.method: unknown value 'mirror'"]),
    Spec("box-wrong-number-of-axes", {"domain.box": [[0.0, 1.0]]},
         expect=["domain.box: expected 2 pairs"]),
    Spec("box-lo-ge-hi", {"domain.box": [[0.0, 1.0], [1.0, 1.0]]},
         expect=["domain.box: axis 1: need lo < hi"]),
    Spec("n-negative", {"particles.n": [16, -4]}, expect=["particles.n: axis 1: must be between 1"]),
    Spec("n-wrong-length", {"particles.n": [16, 16, 16]}, expect=["particles.n: expected 2 integers"]),
    Spec("exact-missing", {"problem.exact": DELETE}, expect=["problem.exact: is required"]),
    Spec("expression-unknown-name", {"problem.exact": "sin(pi*q)*y"},
         expect=["problem.exact: unknown name 'q'"]),
    Spec("malicious-import-system", {"problem.exact": PWNED}, ranks=2,
         expect=["problem.exact: function", "is not allowed"]),
    Spec("malicious-attribute", {"problem.source": "x.__class__"},
         expect=["problem.source: Attribute is not allowed"]),
    Spec("malicious-eval-via-set", args=["--set", f'problem.exact="eval(\\"{PWNED}\\")"'],
         expect=["problem.exact: function 'eval' is not allowed"]),
    Spec("invalid-toml", raw="[domain\ndim = 2\n", expect=["{tmp}/case.toml: invalid TOML"]),
    Spec("missing-case-file", case="{tmp}/missing.toml",
         expect=["{tmp}/missing.toml: no such case file"]),
    Spec("case-is-a-directory", case="{tmp}", expect=["{tmp}: is a directory"]),
    Spec("set-without-equals", args=["--set", "sph.kernel"],
         expect=["--set sph.kernel: expected KEY=VALUE"]),
    Spec("set-unknown-key", args=["--set", "sph.kernal=cubic_spline"],
         expect=["sph.kernal: unknown key (did you mean 'sph.kernel'?)"]),
    Spec("set-not-a-toml-value", args=["--set", "particles.n=[16,"],
         expect=["--set particles.n: '[16,' is not a TOML value"]),
    Spec("set-wrong-type", args=["--set", "solver.rtol=abc"],
         expect=["solver.rtol: expected a number, got string 'abc'"]),
    Spec("unknown-option", ranks=2, args=["--outt", "x"], expect=["--outt"]),
    Spec("missing-case-argument", case=None, expect=["case"]),
    Spec("out-under-regular-file", out="{tmp}/afile/out", setup=_regular_file,
         expect=["--out: cannot create '{tmp}/afile/out'"]),
    Spec("out-is-regular-file", out="{tmp}/afile", setup=_regular_file,
         expect=["--out: '{tmp}/afile' exists and is not a directory"]),
    # output directories that are not sphpoisson's: refused before any work, left as they were
    Spec("out-users-directory", ranks=2, setup=_users_directory("out"),
         expect=["--out: '{tmp}/out' is a directory that sphpoisson did not create"]),
    Spec("output-dir-users-directory", {"output.dir": "results"}, out=None, setup=_users_directory("results"),
         expect=["output.dir: 'results' is a directory that sphpoisson did not create"]),
    Spec("check-output-dir-users-directory", {"output.dir": "results"}, command="check", out=None,
         setup=_users_directory("results"), expect=["output.dir: 'results' is a directory that sphpoisson"]),
    Spec("study-out-users-directory", command="study", case="{tmp}/study.toml",
         setup=_users_directory("out", study=True),
         expect=["--out: '{tmp}/out' is a directory that sphpoisson did not create"]),
    Spec("out-current-directory", out=".", expect=["--out: '.' is the current directory"]),
    Spec("out-parent-directory", out="..", expect=["--out: '..' contains the current directory"]),
    Spec("out-root", out="/", expect=["--out: '/' is the root directory"]),
    Spec("out-home", out="{tmp}/home", setup=_users_directory("home"), env={"HOME": "{tmp}/home"},
         expect=["--out: '{tmp}/home' is the home directory"]),
    Spec("out-study-directory", setup=lambda tmp: _marked(tmp / "out", "study"),
         expect=["--out: '{tmp}/out' holds a study output, not a run output"]),
    # PETSc options: a rejected value or an option the solver never reads, at run and at check
    Spec("petsc-type-unknown", {"solver.petsc": {"ksp_type": "bogus"}},
         expect=["solver.petsc.ksp_type: PETSc rejects the options: Unable to find requested KSP type bogus"]),
    Spec("petsc-value-not-a-number", {"solver.petsc": {"pc_hypre_boomeramg_strong_threshold": "abc"}},
         expect=["solver.petsc.pc_hypre_boomeramg_strong_threshold: PETSc rejects the options"]),
    Spec("petsc-option-unknown", {"solver.petsc": {"bogus_xyz": 1}},
         expect=["solver.petsc.bogus_xyz: unknown PETSc option"]),
    Spec("petsc-command-line-option-unknown", ranks=2, args=["-sph_ksp_monitr"],
         expect=["-sph_ksp_monitr: unknown PETSc option"]),
    Spec("petsc-command-line-type-unknown", ranks=2, args=["-sph_pc_type", "nonsense"],
         expect=["-sph_pc_type: PETSc rejects the options"]),
    Spec("check-petsc-option-unknown", {"solver.petsc": {"bogus_xyz": 1}}, command="check", out=None,
         expect=["solver.petsc.bogus_xyz: unknown PETSc option"]),
    Spec("check-petsc-type-unknown", {"solver.petsc": {"ksp_type": "bogus"}}, command="check", out=None,
         expect=["solver.petsc.ksp_type: PETSc rejects the options"]),
    Spec("rtol-zero", {"solver.rtol": 0.0}, expect=["solver.rtol: must be > 0"]),
    Spec("rtol-zero-via-set", args=["--set", "solver.rtol=0"], expect=["solver.rtol: must be > 0"]),
    Spec("pc-drop-too-large", {"solver.pc_drop": 1.5}, expect=["solver.pc_drop: must be < 1 (got 1.5)"]),
    Spec("pc-drop-word", {"solver.pc_drop": "fast"},
         expect=["solver.pc_drop: expected a number or 'auto', got string 'fast'"]),
    # the same message on other rank counts
    Spec("h_over_dx-too-large-1-rank", {"sph.h_over_dx": 5.0}, ranks=1,
         expect=["sph.h_over_dx: must be <= 4"]),
    Spec("h_over_dx-too-large-3-ranks", {"sph.h_over_dx": 5.0}, ranks=3,
         expect=["sph.h_over_dx: must be <= 4"]),
    Spec("set-without-equals-3-ranks", args=["--set", "sph.kernel"], ranks=3,
         expect=["--set sph.kernel: expected KEY=VALUE"]),
    Spec("unknown-option-3-ranks", args=["--outt", "x"], ranks=3, expect=["--outt"]),
    # inputs that get past validation today and then fail with exit 1 ("internal error")
    Spec("expression-nested-calls", {"problem.exact": "sin(" * 150 + "x" + ")" * 150},
         expect=["problem.exact: expression too deeply nested (more than 100 levels)"]),
    Spec("expression-many-unary-minus", {"problem.exact": "-" * 1500 + "x"}, expect=["problem.exact:"]),
    Spec("expression-huge-integer", {"problem.exact": "1" + "0" * 400}, expect=["problem.exact:"]),
    Spec("expression-nul-byte", {"problem.source": "x\x00"}, expect=["problem.source:"]),
    Spec("set-non-utf8-byte", ranks=2, args=["--set", b'problem.exact="x\xff"'], expect=["problem.exact"]),
    Spec("output-dir-empty", {"output.dir": ""}, out=None, expect=["output.dir:"]),
    Spec("ksp-type-unknown", {"solver.ksp_type": "nonsense"}, expect=["solver.ksp_type:"]),
    Spec("pc-type-unknown", {"solver.pc_type": "nonsense"}, expect=["solver.pc_type:"]),
    # data that are not finite at some particle: found by `check` as by `run`, before any solve
    Spec("exact-not-finite", {"problem.exact": "log(x)"}, ranks=2, expect=["problem.exact: not a finite number at"]),
    Spec("check-exact-not-finite", {"problem.exact": "log(x)"}, command="check", out=None,
         expect=["problem.exact: not a finite number at"]),
    Spec("check-source-not-finite", {"problem.source": "1/(x - 0.53125)"}, ranks=2, command="check", out=None,
         expect=["problem.source: not a finite number at"]),
    # a lattice far beyond the memory of any host: refused before any particle is made
    Spec("n-beyond-memory", {"particles.n": 2097152}, ranks=2,
         expect=["particles.n: [2097152, 2097152] gives", "of memory"]),
    Spec("check-n-beyond-memory", {"particles.n": 2097152}, command="check", out=None,
         expect=["particles.n: [2097152, 2097152] gives"]),
    # the operator-evaluation task
    Spec("operators-field-missing", {"task": "operators"}, expect=["operators.field: is required (task = 'operators')"]),
    Spec("operators-unknown-name", {"task": "operators", "operators.field": "x", "operators.apply": ["g0", "gradient"]},
         expect=["operators.apply: unknown operator 'gradient'"]),
    Spec("operators-field-malicious", {"task": "operators", "operators.field": PWNED},
         expect=["operators.field: function", "is not allowed"]),
    Spec("operators-with-fd", {"task": "operators", "operators.field": "x", "method": "fd"},
         expect=["task: task = \"operators\" evaluates SPH operators; it needs method = \"sph\""]),
    Spec("task-unknown", {"task": "interpolate"}, expect=["task: unknown value 'interpolate'"]),
    # boundary conditions and domains
    Spec("condition-unknown-key", {"boundary.conditions": {"xmin": {"type": "neumann", "flux": "1"}}},
         expect=["boundary.conditions.xmin.flux: unknown key (a condition has type and value)"]),
    Spec("condition-unknown-part", {"boundary.conditions": {"left": {"type": "neumann"}}},
         expect=["boundary.conditions.left: unknown boundary part; the parts of a box in 2D are: xmin, xmax, ymin, ymax"]),
    Spec("condition-unknown-type", {"boundary.conditions": {"xmin": {"type": "robin"}}},
         expect=["boundary.conditions.xmin.type: unknown value 'robin'"]),
    Spec("condition-malicious-value", {"boundary.conditions": {"xmin": {"type": "neumann", "value": PWNED}}},
         expect=["boundary.conditions.xmin.value: function", "is not allowed"]),
    Spec("condition-on-periodic-axis", {"boundary.periodic": ["x"], "boundary.conditions": {"xmin": {"type": "neumann"}}},
         expect=["boundary.conditions.xmin: axis 'x' is periodic"]),
    Spec("periodic-unknown-axis", {"boundary.periodic": ["z"]}, expect=["boundary.periodic: unknown axis 'z'"]),
    Spec("shape-wrong-dimension", {"domain.shape": "ball"}, expect=["domain.shape: 'ball' is a 3D shape (domain.dim = 2)"]),
    Spec("shape-unknown", {"domain.shape": "annulus"}, expect=["domain.shape: unknown value 'annulus'"]),
    Spec("fd-on-a-disk", {"method": "fd", "domain.shape": "disk"},
         expect=["method: the finite-difference reference solves on a box without periodic axes only"]),
    Spec("fd-order-unknown", {"method": "fd", "fd.order": 3}, expect=["fd.order: must be one of 2, 4, 6 (got 3)"]),
    Spec("kernel-unknown-wendland", {"sph.kernel": "wendland_c8"}, expect=["sph.kernel: unknown value 'wendland_c8'"]),
    # `check` is validated the same way
    Spec("check-bad-case", {"sph.h_over_dx": 5.0}, command="check", out=None,
         expect=["sph.h_over_dx: must be <= 4"]),
    # surface meshes (domain.shape = "mesh"): the file and the problem named, before any particle
    Spec("mesh-polyline-not-closed", MESH2, ranks=2, setup=_mesh("open.vtk"),
         expect=["domain.file: {tmp}/open.vtk: is not closed: 2 open end(s) of the polyline"]),
    Spec("mesh-polyline-not-closed-1-rank", MESH2, setup=_mesh("open.vtk"), ranks=1,
         expect=["domain.file: {tmp}/open.vtk: is not closed"]),
    Spec("mesh-polyline-not-closed-3-ranks", MESH2, setup=_mesh("open.vtk"), ranks=3,
         expect=["domain.file: {tmp}/open.vtk: is not closed"]),
    Spec("check-mesh-not-closed", MESH2, setup=_mesh("open.vtk"), command="check", out=None,
         expect=["domain.file: {tmp}/open.vtk: is not closed"]),
    Spec("mesh-surface-not-closed", {**MESH3, "domain.file": "open.stl"}, setup=_mesh("open.stl"),
         expect=["domain.file: {tmp}/open.stl: is not closed: 3 edge(s) belong to one facet only (a hole)"]),
    Spec("mesh-file-missing", {**MESH2, "domain.file": "nowhere.stl"},
         expect=["domain.file: {tmp}/nowhere.stl: no such mesh file"]),
    Spec("mesh-file-unreadable", {**MESH2, "domain.file": "garbage.stl"}, setup=_mesh("garbage.stl"),
         expect=["domain.file: {tmp}/garbage.stl: cannot read it as a mesh"]),
    Spec("mesh-wrong-dimension", {**MESH2, "domain.file": "sphere.stl"}, setup=_mesh("sphere.stl"),
         expect=["domain.file: {tmp}/sphere.stl: has points off the plane z = 0"]),
    Spec("mesh-polyline-in-3d", {**MESH3, "domain.file": "circle.vtk"}, setup=_mesh("circle.vtk"),
         expect=["domain.file: {tmp}/circle.vtk: has no triangles or quads (a closed surface) for domain.dim = 3"]),
    Spec("mesh-without-file", {"domain.shape": "mesh"}, expect=['domain.file: is required with domain.shape = "mesh"']),
    Spec("mesh-file-without-mesh-shape", {"domain.file": "circle.vtk"}, setup=_mesh("circle.vtk"),
         expect=['domain.file: is read only with domain.shape = "mesh"']),
    Spec("mesh-outside-box", {**MESH2, "domain.file": "circle.vtk", "domain.box": [[0.0, 0.5], [0.0, 1.0]]},
         setup=_mesh("circle.vtk"), expect=["domain.box: must contain the mesh {tmp}/circle.vtk"]),
    Spec("mesh-condition-unknown-part", {**MESH2, "domain.file": "circle.vtk",
                                         "boundary.conditions": {"wal": {"type": "neumann"}}},
         setup=_mesh("circle.vtk"),
         expect=["boundary.conditions.wal: unknown boundary part (did you mean 'wall'?); the parts of a mesh in 2D are: wall"]),
]

BAD += [
    # Through `check` (one process): `run` builds the particles through the same code
    # (tests/geometry/test_mesh_shape.py runs it in process).
    Spec("mesh-holds-no-cell-check", {**MESH3, "domain.file": "tiny.stl", "domain.box": [[0.0, 1.0]] * 3},
         command="check", out=None, setup=_mesh("tiny.stl"),
         expect=["particles.n = [8, 8, 8]: no lattice cell centre lies inside the mesh of "]),
    Spec("mesh-overlapping-spheres", {**MESH3, "domain.file": "overlap.stl"}, setup=_mesh("overlap.stl"),
         expect=["overlap.stl: is not a simple closed surface", "facets cross each other"]),
]

GOOD = Spec("good-run", ranks=2, status=0)
CHECK = Spec("check-default", case=DEFAULT_CASE, command="check", out=None, status=0)
CHECK_MPI = Spec("check-default-2-ranks", ranks=2, case=DEFAULT_CASE, command="check", out=None, status=0)
DIVERGED = Spec("diverged", ranks=2, args=["--set", "solver.rtol=1e-12", "-sph_ksp_max_it", "1",
                                  "-sph_ksp_type", "cg", "-sph_pc_type", "none"], status=3)
# PETSc says converged, the solution is wrong: the true residual decides (exit 3, the summary says why)
WRONG_SOLVES = [
    Spec("preonly-amg", args=["--set", 'solver.ksp_type="preonly"'], status=3),
    Spec("atol-accepts-zero", args=["--set", "solver.atol=1e6"], status=3),
    Spec("richardson-3-steps", ranks=2, args=["--set", 'solver.ksp_type="richardson"', "--set", 'solver.pc_type="none"',
                                     "--set", "solver.max_it=3", "-sph_ksp_norm_type", "none"], status=3),
]
# runs that succeed but whose error means little: a warning on stderr (once) and in the summary
WARNED = [
    Spec("warn-tiny-lattice", ranks=2, args=["--set", "particles.n=[2,2]"], status=0,
         expect=["particles.n = [2, 2] is too small for the error to mean much",
                 "(above 0.5): the result does not represent the exact solution"]),
    Spec("warn-fallback-everywhere", ranks=2,
         args=["--set", 'sph.kernel="dome"', "--set", 'sph.laplacian="fatehi_manzari"'],
         status=0, expect=["fell back to MCG on 256 of 256 rows (100 %)",
                           "256 of 256 rows have fewer than 5 neighbours"]),
]
ALL = BAD + WRONG_SOLVES + WARNED + [GOOD, CHECK, CHECK_MPI, DIVERGED]
assert len({s.id for s in ALL}) == len(ALL)


@dataclass
class Result:
    spec: Spec
    tmp: object
    cmd: list
    returncode: int
    stdout: str
    stderr: str
    seconds: float
    before: set
    after: set
    timed_out: bool
    tree_before: dict = None
    tree_after: dict = None

    def sub(self, text):
        return _sub(text, self.tmp)

    def describe(self):
        return (f"command: {self.cmd}\nexit status: {self.returncode}"
                f"{' (timed out)' if self.timed_out else ''}\n--- stdout\n{self.stdout[-3000:]}"
                f"\n--- stderr\n{self.stderr[-3000:]}")


def _tree(top):
    """Every directory and file under ``top``: {relative path: None (directory) or the content}."""
    tree = {}
    for root, dirs, files in os.walk(top):
        for d in dirs:
            tree[os.path.relpath(os.path.join(root, d), top)] = None
        for f in files:
            path = os.path.join(root, f)
            with open(path, "rb") as fh:
                tree[os.path.relpath(path, top)] = fh.read()
    return tree


def _sub(text, tmp):
    if isinstance(text, bytes):
        return text.replace(b"{tmp}", os.fsencode(str(tmp)))
    return text.replace("{tmp}", str(tmp))


def _arguments(spec, tmp):
    """Write the spec's files into ``tmp``; return the command line after ``sphpoisson``."""
    if spec.setup is not None:
        spec.setup(tmp)
    if spec.raw is not None:
        (tmp / "case.toml").write_text(spec.raw)
    elif spec.case in (Spec.case, "{tmp}/study.toml"):
        (tmp / "case.toml").write_text(make_case(spec.changes))
    args = [spec.command]
    if spec.case is not None:
        args.append(_sub(spec.case, tmp))
    args += [_sub(a, tmp) for a in spec.args]
    if spec.out is not None:
        args += ["--out", _sub(spec.out, tmp)]
    return args


def _run(spec, tmp, args):
    env = {k: _sub(v, tmp) for k, v in spec.env.items()}
    before = set(os.listdir(tmp))
    tree_before = _tree(tmp)
    t0 = time.perf_counter()
    if spec.ranks is None:
        cmd = ["sphpoisson (in this process)"] + args
        returncode, out, err = cli_in_process(args, tmp, env)
        timed_out = False
    else:
        cmd = [MPIRUN, "-n", str(spec.ranks)] + _sphpoisson() + args
        returncode, out, err, timed_out = _mpirun(cmd, tmp, env)
    return Result(spec, tmp, cmd, returncode, out, err, time.perf_counter() - t0, before,
                  set(os.listdir(tmp)), timed_out, tree_before, _tree(tmp))


def _mpirun(cmd, tmp, env):
    proc = subprocess.Popen(cmd, cwd=tmp, env=subprocess_env(**env), stdin=subprocess.DEVNULL,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, start_new_session=True)
    timed_out = False
    try:
        out, err = proc.communicate(timeout=TIMEOUT)
    except subprocess.TimeoutExpired:
        timed_out = True
        try:
            os.killpg(proc.pid, signal.SIGKILL)     # mpirun and its ranks: our own session
        except ProcessLookupError:
            pass
        out, err = proc.communicate()
    return proc.returncode, out.decode(errors="replace"), err.decode(errors="replace"), timed_out


@pytest.fixture(scope="module")
def results(tmp_path_factory):
    """Run every command of this module; {id: Result}.  The files are written first; then the
    mpirun commands run at once on a thread pool, the in-process ones meanwhile in this thread,
    one after another (what another thread printed would count as theirs)."""
    dirs = {s.id: tmp_path_factory.mktemp(s.id) for s in ALL}
    args = {s.id: _arguments(s, dirs[s.id]) for s in ALL}
    with concurrent.futures.ThreadPoolExecutor(max_workers=WORKERS) as pool:
        futures = {s.id: pool.submit(_run, s, dirs[s.id], args[s.id]) for s in ALL if s.ranks is not None}
        done = {s.id: _run(s, dirs[s.id], args[s.id]) for s in ALL if s.ranks is None}
        return {**done, **{k: f.result() for k, f in futures.items()}}


# --------------------------------------------------------------------------------------------
# Bad input: exit 2, one message, no traceback, nothing written
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("spec", BAD, ids=[s.id for s in BAD])
def test_bad_input(results, spec):
    r = results[spec.id]
    info = r.describe()
    assert not r.timed_out, "hung\n" + info
    assert r.returncode == 2, info
    both = r.stdout + r.stderr
    assert "Traceback" not in both, info
    assert "internal error" not in both, info
    assert both.count(ERROR_PREFIX) == 1, "the error must be printed once (by rank 0 only)\n" + info
    for fragment in spec.expect:
        fragment = r.sub(fragment)
        assert r.stderr.count(fragment) == 1, f"expected {fragment!r} exactly once on stderr\n" + info
    if spec.out is not None and spec.setup is None:
        assert not os.path.exists(r.sub(spec.out)) or spec.out in (".", "..", "/"), info
    # a directory or file the user had is left exactly as it was
    assert r.tree_after == r.tree_before, info
    # nothing half-written: no output directory, no staging directory, no PWNED, no other file
    assert r.after == r.before, f"files appeared: {sorted(r.after - r.before)}\n" + info
    assert not (r.tmp / "PWNED").exists()
    assert not os.path.exists(os.path.join(ROOT, "PWNED"))


# --------------------------------------------------------------------------------------------
# Success and non-convergence
# --------------------------------------------------------------------------------------------


def _summary(r):
    path = r.tmp / "out" / "summary.json"
    assert path.is_file(), r.describe()
    with open(path) as fh:
        return json.load(fh)


def test_check_default_case(results):
    r = results[CHECK.id]
    assert not r.timed_out and r.returncode == 0, r.describe()
    assert "Traceback" not in r.stderr
    case = json.loads(r.stdout)
    assert case["particles"]["n"] == [120, 120]
    assert case["problem"]["exact"] == "sin(pi*x)*sin(pi*y)"
    assert r.after == r.before          # check writes nothing


def test_check_default_case_on_2_ranks_prints_once(results):
    r = results[CHECK_MPI.id]
    assert not r.timed_out and r.returncode == 0, r.describe()
    assert json.loads(r.stdout) == json.loads(results[CHECK.id].stdout), r.describe()


def test_good_run(results):
    r = results[GOOD.id]
    assert not r.timed_out and r.returncode == 0, r.describe()
    assert "Traceback" not in r.stdout + r.stderr
    assert ERROR_PREFIX not in r.stdout + r.stderr
    s = _summary(r)
    for key in ("n_particles", "ranks", "error", "ksp", "timings", "case"):
        assert key in s, key
    assert s["ranks"] == 2
    assert s["n_particles"] == 16 * 16
    assert s["ksp"]["converged"] is True
    assert isinstance(s["ksp"]["iterations"], int) and s["ksp"]["iterations"] >= 1
    assert isinstance(s["ksp"]["reason"], int) and s["ksp"]["reason"] > 0
    for key in ("l2", "linf"):
        assert math.isfinite(s["error"][key]) and 0 <= s["error"][key] < 0.05, s["error"]
    assert s["timings"]["total"] > 0
    assert s["case"]["particles"]["n"] == [16, 16]
    assert s["case"]["domain"]["dim"] == 2
    assert (r.tmp / "out" / "solution.pvtu").is_file()
    assert (r.tmp / "out" / "solution.pvd").is_file()
    # only the case file and the published output directory: no staging leftovers
    assert r.after - r.before == {"out"}, sorted(r.after)


def test_not_converged_exits_3(results):
    r = results[DIVERGED.id]
    assert not r.timed_out, r.describe()
    assert r.returncode == 3, r.describe()
    assert "Traceback" not in r.stdout + r.stderr
    assert (r.stdout + r.stderr).count(ERROR_PREFIX) == 1, r.describe()
    s = _summary(r)
    assert s["ksp"]["converged"] is False
    assert s["ksp"]["reason"] < 0
    name = s["ksp"]["reason_name"]
    assert name in ("DIVERGED_ITS", "DIVERGED_MAX_IT"), name
    assert r.stderr.count(name) == 1, r.describe()
    assert "did not converge" in r.stderr
    assert s["ksp"]["iterations"] <= 1
    assert s["case"]["solver"]["rtol"] == 1e-12
    assert r.after - r.before == {"out"}, sorted(r.after)
    # run.log ends with the lines the console ended with: the summary, any warnings, the error.
    log = (r.tmp / "out" / "run.log").read_text().splitlines()
    shown = r.stdout.splitlines() + [line for line in r.stderr.splitlines() if line.startswith("sphpoisson: ")]
    assert log[-len(shown):] == shown, (log, shown)



@pytest.mark.parametrize("spec", WRONG_SOLVES, ids=[s.id for s in WRONG_SOLVES])
def test_wrong_solution_is_not_converged(results, spec):
    r = results[spec.id]
    assert not r.timed_out and r.returncode == 3, r.describe()
    assert (r.stdout + r.stderr).count(ERROR_PREFIX) == 1, r.describe()
    s = _summary(r)
    ksp = s["ksp"]
    assert ksp["converged"] is False
    assert not ksp["reason_name"].startswith("CONVERGED"), ksp
    assert ksp["true_residual_relative"] > ksp["rtol"], ksp
    assert r.stderr.count("DIVERGED_TRUE_RESIDUAL") == 1, r.describe()
    assert s["error"]["l2"] > 1e-2, s["error"]            # the solution is indeed wrong


def test_good_run_meets_the_tolerance_on_the_true_residual(results):
    ksp = _summary(results[GOOD.id])["ksp"]
    assert ksp["converged"] and ksp["true_residual_relative"] <= ksp["rtol"], ksp


@pytest.mark.parametrize("spec", WARNED, ids=[s.id for s in WARNED])
def test_meaningless_error_is_warned_about(results, spec):
    r = results[spec.id]
    assert not r.timed_out and r.returncode == 0, r.describe()
    warnings = _summary(r)["warnings"]
    assert len(warnings) == len(spec.expect), warnings
    for fragment in spec.expect:
        assert r.stderr.count(fragment) == 1, r.describe()
        assert sum(fragment in w for w in warnings) == 1, warnings
    assert r.stderr.count("sphpoisson: warning:") == len(spec.expect), r.describe()


def test_good_run_has_no_warning(results):
    r = results[GOOD.id]
    assert _summary(r)["warnings"] == [] and "warning" not in r.stderr, r.describe()
