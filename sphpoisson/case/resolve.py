"""Resolving a case: defaults, validation of every key and of the keys together.

:func:`resolve` turns a raw case table into the resolved case (every key of
:data:`~sphpoisson.case.keys.SCHEMA` present); :func:`load_case` reads, overrides and resolves a
case file.
"""

import difflib
import math
import os

from ..errors import CaseError
from .domain_keys import _dim, _surface
from .keys import REQUIRED, SCHEMA, TABLES
from .method_keys import _operator_names
from .reading import anchor_paths, apply_overrides, parse_override, read_toml
from .values import _describe, _fail


def _flatten(raw):
    flat = {}
    for k, v in raw.items():
        if k in TABLES:
            if not isinstance(v, dict):
                _fail(k, f"expected a table [{k}], got {_describe(v)}")
            for kk, vv in v.items():
                flat[f"{k}.{kk}"] = vv
        else:
            flat[k] = v
    return flat


def _unknown(key):
    known = list(SCHEMA) if "." in key else [k for k in SCHEMA if "." not in k] + TABLES
    hint = difflib.get_close_matches(key, known, n=1, cutoff=0.6)
    extra = f" (did you mean {hint[0]!r}?)" if hint else ""
    raise CaseError(f"{key}: unknown key{extra}")


def resolve(raw, name="case", base=None):
    """Validate a raw case table and return the resolved case with every key present.

    Not collective.  Raises :class:`CaseError` naming the first offending key.  A relative
    ``particles.file`` is taken relative to ``base`` (the case file's directory; default the
    working directory) and stored absolute, so the resolved case names the same file anywhere.
    """
    flat = _flatten(raw)
    for key in flat:
        if key not in SCHEMA:
            _unknown(key)
    task = flat.get("task", "solve")
    for key in REQUIRED.get(task, ()):
        if key not in flat:
            _fail(key, f"is required (task = {task!r})")
    case = {t: {} for t in TABLES}
    case["name"] = name
    # Order matters: domain.dim before the keys whose shape depends on it.
    for key, (default, check) in SCHEMA.items():
        value = flat.get(key, default)
        table, _, leaf = key.rpartition(".")
        if value is None:
            value = _derived_default(key, case)
        else:
            value = check(key, value, case)
        (case[table] if table else case)[leaf] = value
    _cross_checks(case, flat)
    if case["particles"]["file"]:
        case["particles"]["file"] = os.path.abspath(os.path.join(base or os.getcwd(), case["particles"]["file"]))
    return case


def _derived_default(key, case):
    if key == "name":
        return case["name"]
    dim = case["domain"]["dim"]
    if key == "domain.file":
        if case["domain"]["shape"] == "mesh":
            _fail(key, "is required with domain.shape = \"mesh\" (the surface mesh to solve in)")
        return None
    if key == "domain.box":
        if case["domain"]["shape"] == "mesh":
            return _surface("domain.file", case["domain"]["file"], dim).bounds.tolist()
        return [[0.0, 1.0] for _ in range(dim)]
    if key == "particles.n":
        return [64] * dim
    if key == "sph.h_over_dx":
        return default_h_over_dx(case)
    if key == "boundary.neumann":
        return "gmls" if case["sph"]["laplacian"] == "gmls" else "mls"
    if key == "output.dir":
        return os.path.join("out", case["name"])
    if key == "operators.apply":
        return _operator_names()
    if key in ("problem.exact", "problem.source", "operators.field", "particles.file", "sph.h"):
        return None          # required by the other task only (checked in resolve)
    raise AssertionError(key)


#: Keys that describe a built-in particle set or its walls: a scene file (particles.file) brings
#: its own particles and boundary particles, so setting one of them beside it is an error.
BUILT_IN_ONLY = ("domain.box", "domain.shape", "particles.n", "particles.distribution", "particles.eta",
                 "particles.seed", "boundary.layers", "boundary.periodic", "boundary.conditions",
                 "boundary.neumann")


def _default_value(key, case):
    """What ``key`` resolves to when the case file leaves it out."""
    default, check = SCHEMA[key]
    return _derived_default(key, case) if default is None else check(key, default, case)


def _scene_checks(case, flat):
    """A scene file and ``boundary.method = "given"`` go together; built-in keys stay out.

    A built-in key is refused beside a scene file only where it differs from its default, so
    that a resolved case (summary.json's, which holds every key) resolves again.
    """
    given = case["boundary"]["method"] == "given"
    if not case["particles"]["file"]:
        if given:
            _fail("boundary.method", "\"given\" takes the boundary particles from a scene file: it needs "
                  "particles.file")
        if flat.get("sph.h") is not None:
            _fail("sph.h", "an absolute smoothing length is for scene files (particles.file); built-in sets "
                  "use sph.h_over_dx")
        return
    if not given:
        _fail("boundary.method", f"particles.file brings its own boundary particles (kind 1 and 2): use "
              f"boundary.method = \"given\" (got {case['boundary']['method']!r})")
    for key in BUILT_IN_ONLY:
        table, _, leaf = key.rpartition(".")
        if key in flat and case[table][leaf] != _default_value(key, case):
            _fail(key, "describes a built-in particle set; the particles come from particles.file")
    if flat.get("sph.h") is not None and case["sph"]["h_over_dx"] != default_h_over_dx(case):
        _fail("sph.h", "give sph.h (absolute) or sph.h_over_dx, not both")
    if case["method"] != "sph" or case["task"] != "solve":
        _fail("particles.file", "scene files are solved by method = \"sph\", task = \"solve\"")


def default_h_over_dx(case):
    """``sph.h_over_dx`` where the case leaves it out: 1.3, and for ``gmls`` the value of
    :func:`sphpoisson.laplacians.gmls.default_h_over_dx` (its neighbour count rule)."""
    sph = case["sph"]
    if sph["laplacian"] != "gmls":
        return 1.3
    from .. import kernels
    from ..laplacians import gmls
    dim = case["domain"]["dim"]
    return gmls.default_h_over_dx(dim, sph["order"], kernels.get(sph["kernel"], dim).support)


def _cross_checks(case, flat):
    p = case["particles"]
    if "sph.order" in flat and case["sph"]["laplacian"] != "gmls" and case["sph"]["order"] != SCHEMA["sph.order"][0]:
        _fail("sph.order", f"is the order of sph.laplacian = \"gmls\" (the laplacian is {case['sph']['laplacian']!r})")
    _scene_checks(case, flat)
    if (case["task"] == "solve" and case["method"] == "sph" and not p["file"] and not case["problem"]["exact"]
            and any(c["value"] is None for c in case["boundary"]["conditions"].values())):
        missing = next(part for part, c in case["boundary"]["conditions"].items() if c["value"] is None)
        _fail("problem.exact", f"is required: boundary part {missing!r} takes its data from it (or give "
              f"boundary.conditions.{missing}.value)")
    if case["domain"]["shape"] == "mesh" and "domain.box" in flat:
        bounds = _surface("domain.file", case["domain"]["file"], _dim(case)).bounds
        box = case["domain"]["box"]
        slack = 1e-12 * max(abs(v) for pair in box for v in pair)
        if any(lo < b[0] - slack or hi > b[1] + slack for (lo, hi), b in zip(bounds.tolist(), box)):
            _fail("domain.box", f"must contain the mesh {case['domain']['file']} (its bounds are "
                  f"{[[round(v, 12) for v in pair] for pair in bounds.tolist()]}); leave it out to use them")
    if p["distribution"] != "perturbed" and p["eta"] != 0.0:
        _fail("particles.eta", f"is only used with particles.distribution = \"perturbed\" "
              f"(distribution is {p['distribution']!r})")
    if case["task"] == "operators" and case["method"] != "sph":
        _fail("task", "task = \"operators\" evaluates SPH operators; it needs method = \"sph\"")
    _companion_checks(case)
    conds = case["boundary"]["conditions"]
    neumann = [p for p, c in conds.items() if c["type"] == "neumann"]
    if case["method"] == "fd":
        _fd_checks(case, neumann)
    if case["boundary"]["neumann"] == "compact6" and case["method"] == "sph":
        if case["domain"]["shape"] != "box" or p["distribution"] != "uniform":
            _fail("boundary.neumann", "\"compact6\" closes lattice-aligned walls: it needs domain.shape = "
                  "\"box\" and particles.distribution = \"uniform\"")
        n_min = 2 * 7
        if min(p["n"]) < n_min:
            _fail("boundary.neumann", f"\"compact6\" uses 6 lattice sites inward from each wall: it needs "
                  f"particles.n >= {n_min} per axis (got {p['n']})")
        dx = [(b[1] - b[0]) / m for b, m in zip(case["domain"]["box"], p["n"])]
        if max(dx) - min(dx) > 1e-12 * max(dx):
            _fail("boundary.neumann", "\"compact6\" needs the same lattice spacing on every axis")
    n_total = math.prod(p["n"])
    if n_total < 2:
        _fail("particles.n", f"needs at least 2 particles in all (got {p['n']})")


def _companion_checks(case):
    solver = case["solver"]
    if solver["pc_matrix"] != "mcg":
        return
    if case["method"] != "sph" or case["task"] != "solve":
        _fail("solver.pc_matrix", "\"mcg\" is a companion SPH matrix: it needs method = \"sph\", task = \"solve\"")
    if solver["pc_drop"] != "auto" and solver["pc_drop"] > 0:
        _fail("solver.pc_drop", "filters the solve's own matrix for the preconditioner; with solver.pc_matrix = "
              "\"mcg\" the preconditioner is built from the companion: leave one of them out")


def _fd_checks(case, neumann):
    from ..fd import min_cells
    p = case["particles"]
    if case["domain"]["shape"] != "box" or case["boundary"]["periodic"]:
        _fail("method", "the finite-difference reference solves on a box without periodic axes only")
    if neumann and len(neumann) == len(case["boundary"]["conditions"]):
        _fail("boundary.conditions", "method = \"fd\" needs at least one Dirichlet part "
              "(every part is Neumann: the solution is not unique)")
    if p["distribution"] != "uniform":
        _fail("particles.distribution", "method = \"fd\" solves on a uniform grid; "
              "use distribution = \"uniform\"")
    order = case["fd"]["order"]
    fewest = min_cells(order)
    if min(p["n"]) < fewest:
        _fail("particles.n", f"fd.order = {order} needs at least {fewest} cells per axis (got {p['n']})")
    if order == 6:
        dx = [(b[1] - b[0]) / m for b, m in zip(case["domain"]["box"], p["n"])]
        if max(dx) - min(dx) > 1e-12 * max(dx):
            _fail("fd.order", "6 needs the same spacing on every axis (a compact stencil is sixth "
                  f"order only then); the box and particles.n give {', '.join(f'{d:g}' for d in dx)}")


def load_case(path, overrides=()):
    """Read, override and validate a case file; return the resolved case dict.

    Not collective (every rank may call it; the result is the same everywhere).
    """
    raw = read_toml(path)
    raw = apply_overrides(raw, [parse_override(o) if isinstance(o, str) else o for o in overrides])
    raw = anchor_paths(raw, os.path.dirname(os.path.abspath(path)))
    stem = os.path.splitext(os.path.basename(path))[0]
    name = raw.get("name", stem) if isinstance(raw.get("name", stem), str) else stem
    return resolve(raw, name=name, base=os.path.dirname(os.path.abspath(path)))
