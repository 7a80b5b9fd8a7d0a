"""Case files: TOML parsing, ``--set`` overrides, defaults and validation.

A case is resolved into a plain nested ``dict`` (JSON-serialisable, written back into
``summary.json``) in which every key of :data:`SCHEMA` is present.  Validation is strict: an
unknown key, a wrong type or an out-of-range value raises :class:`~sphpoisson.errors.CaseError`
whose message starts with the dotted key, so that a user can find the line at once.

Decisions written down here (nobody answers questions mid-issue):

* ``particles.n`` may be one integer (the same count on every axis) or one integer per axis.
* ``particles.eta`` is only meaningful with ``distribution = "perturbed"``; a non-zero value with
  another distribution is an error rather than silently ignored.
* ``--set`` values are TOML values; a bare word such as ``mea`` is accepted as the string
  ``"mea"`` for convenience, anything else that is not valid TOML is an error.
* ``output.dir`` defaults to ``out/<name>`` where ``name`` defaults to the case file's stem.
* ``problem.exact`` is optional: without it there are no error norms, and every boundary part
  of a built-in set needs its own value.  ``problem.source`` and ``problem.exact`` may name a
  point array of a scene file (``{field = "f"}``), and only then.
* ``particles.file`` is relative to the case file (to the working directory for a case given
  as a dict) and stored absolute; it goes with ``boundary.method = "given"``, and the keys of
  built-in sets (:data:`BUILT_IN_ONLY`) are refused beside it unless left at their defaults.
* ``domain.file`` (and any file a case names) is relative to the case file's directory, also when
  given by ``--set``; a case given as a table without a file (:func:`resolve`) takes it relative
  to the working directory.  The resolved case holds the absolute path.
* With ``domain.shape = "mesh"``, ``domain.box`` defaults to the mesh's bounding box (see
  :mod:`sphpoisson.geometry.mesh_shape`); a box given must contain the mesh.
"""

import difflib
import math
import os
import re
import tomllib

from .errors import CaseError

# --------------------------------------------------------------------------------------------
# Schema: dotted key -> (default, checker).  A checker takes (key, value, case) and returns the
# normalised value or raises CaseError.  Defaults that depend on other keys are ``None`` and are
# filled in by ``_derive``.  Each checker carries the JSON Schema of the values it accepts in its
# ``json`` attribute (a dict, or a function returning one where it depends on a registry), from
# which :mod:`sphpoisson.schema` publishes the case file's schema.
# --------------------------------------------------------------------------------------------


def _json(fragment):
    """Attach the JSON Schema ``fragment`` (dict or callable) to a checker."""
    def attach(check):
        check.json = fragment
        return check
    return attach


def _fail(key, msg):
    raise CaseError(f"{key}: {msg}")


def _describe(value):
    kind = {bool: "boolean", int: "integer", float: "number", str: "string",
            list: "array", dict: "table"}.get(type(value), type(value).__name__)
    return f"{kind} {value!r}"


def _number(lo=None, hi=None, lo_open=False, hi_open=False):
    def check(key, v, case):
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            _fail(key, f"expected a number, got {_describe(v)}")
        v = float(v)
        if not math.isfinite(v):
            _fail(key, f"must be finite (got {v})")
        if lo is not None and (v < lo or (lo_open and v == lo)):
            _fail(key, f"must be {'>' if lo_open else '>='} {lo} (got {v:g})")
        if hi is not None and (v > hi or (hi_open and v == hi)):
            _fail(key, f"must be {'<' if hi_open else '<='} {hi} (got {v:g})")
        return v
    check.json = {"type": "number",
                  **({} if lo is None else {"exclusiveMinimum" if lo_open else "minimum": lo}),
                  **({} if hi is None else {"exclusiveMaximum" if hi_open else "maximum": hi})}
    return check


def _integer(lo=None, hi=None):
    def check(key, v, case):
        if isinstance(v, bool) or not isinstance(v, int):
            _fail(key, f"expected an integer, got {_describe(v)}")
        if lo is not None and v < lo:
            _fail(key, f"must be >= {lo} (got {v})")
        if hi is not None and v > hi:
            _fail(key, f"must be <= {hi} (got {v})")
        return v
    check.json = {"type": "integer", **({} if lo is None else {"minimum": lo}),
                  **({} if hi is None else {"maximum": hi})}
    return check


def _string(choices=None, nonempty=False):
    def check(key, v, case):
        if not isinstance(v, str):
            _fail(key, f"expected a string, got {_describe(v)}")
        if nonempty and not v.strip():
            _fail(key, "must not be empty")
        opts = choices() if callable(choices) else choices
        if opts is not None and v not in opts:
            hint = difflib.get_close_matches(v, list(opts), n=1)
            extra = f" (did you mean {hint[0]!r}?)" if hint else ""
            _fail(key, f"unknown value {v!r}{extra}; choose one of: {', '.join(sorted(opts))}")
        return v
    if choices is None:
        check.json = {"type": "string", **({"minLength": 1} if nonempty else {})}
    elif callable(choices):
        check.json = lambda: {"type": "string", "enum": sorted(choices())}
    else:
        check.json = {"type": "string", "enum": sorted(choices)}
    return check


def _choice_of_integers(choices):
    def check(key, v, case):
        if isinstance(v, bool) or not isinstance(v, int):
            _fail(key, f"expected an integer, got {_describe(v)}")
        if v not in choices:
            _fail(key, f"must be one of {', '.join(map(str, choices))} (got {v})")
        return v
    check.json = {"type": "integer", "enum": list(choices)}
    return check


@_json(lambda: {"oneOf": [{"type": "boolean"}, {"type": "array", "minItems": 1, "uniqueItems": True,
                                                "items": {"type": "string", "enum": list(_consistency_names())}}]})
def _consistency(key, v, case):
    """true / false, or a non-empty list of the residuals C_i^j to report."""
    from .consistency import NAMES, RENAMED
    if isinstance(v, bool):
        return v
    if not isinstance(v, list) or not v:
        _fail(key, f"expected true, false or a non-empty array of {', '.join(NAMES)}, got {_describe(v)}")
    for name in v:
        if name in RENAMED:
            _fail(key, f"{name!r} is the old name of {RENAMED[name]!r} (the reference study's C_i^j: "
                  f"i the degree of the field, j the derivative; the names are now {', '.join(NAMES)})")
        if name not in NAMES:
            _fail(key, f"unknown residual {name!r}; choose from {', '.join(NAMES)}")
    if len(set(v)) != len(v):
        _fail(key, "lists a residual twice")
    return list(v)


def _consistency_names():
    from .consistency import NAMES
    return NAMES


@_json({"type": "boolean"})
def _boolean(key, v, case):
    if not isinstance(v, bool):
        _fail(key, f"expected true or false, got {_describe(v)}")
    return v


def _dim(case):
    return case["domain"]["dim"]


@_json({"type": "array", "items": {"type": "array", "items": {"type": "number"}, "minItems": 2, "maxItems": 2},
        "minItems": 1, "maxItems": 3})
def _box(key, v, case):
    dim = _dim(case)
    if not isinstance(v, list) or len(v) != dim:
        _fail(key, f"expected {dim} pairs [lo, hi] (one per axis, domain.dim = {dim}), got {v!r}")
    out = []
    for a, pair in enumerate(v):
        if (not isinstance(pair, list) or len(pair) != 2
                or any(isinstance(x, bool) or not isinstance(x, (int, float)) for x in pair)):
            _fail(key, f"axis {a}: expected a pair of numbers [lo, hi], got {pair!r}")
        lo, hi = float(pair[0]), float(pair[1])
        if not (math.isfinite(lo) and math.isfinite(hi)) or not lo < hi:
            _fail(key, f"axis {a}: need lo < hi, both finite (got [{lo:g}, {hi:g}])")
        out.append([lo, hi])
    return out


MAX_CELLS_PER_AXIS = 1 << 21   # Morton keys use 21 bits per axis in 3D


@_json({"oneOf": [{"type": "integer", "minimum": 1, "maximum": MAX_CELLS_PER_AXIS},
                  {"type": "array", "items": {"type": "integer", "minimum": 1, "maximum": MAX_CELLS_PER_AXIS},
                   "minItems": 1, "maxItems": 3}]})
def _counts(key, v, case):
    dim = _dim(case)
    if isinstance(v, int) and not isinstance(v, bool):
        v = [v] * dim
    if not isinstance(v, list) or len(v) != dim:
        _fail(key, f"expected {dim} integers (one per axis, domain.dim = {dim}) or one integer, got {v!r}")
    for a, n in enumerate(v):
        if isinstance(n, bool) or not isinstance(n, int):
            _fail(key, f"axis {a}: expected an integer, got {_describe(n)}")
        if n < 1 or n > MAX_CELLS_PER_AXIS:
            _fail(key, f"axis {a}: must be between 1 and {MAX_CELLS_PER_AXIS} (got {n})")
    return list(v)


@_json({"type": "string", "description": "a math expression in x, y, z"})
def _expression(key, v, case):
    from .expressions import compile_expression
    if not isinstance(v, str):
        _fail(key, f"expected a math expression in x, y, z as a string, got {_describe(v)}")
    compile_expression(v, key)      # raises CaseError naming the key
    return v


@_json({"oneOf": [{"type": "string", "description": "a math expression in x, y, z"},
                  {"type": "object", "required": ["field"], "additionalProperties": False,
                   "properties": {"field": {"type": "string", "minLength": 1}},
                   "description": "a point array of particles.file"}]})
def _expression_or_field(key, v, case):
    """A math expression, or ``{field = "name"}``: a point array of the scene file (particles.file)."""
    if not isinstance(v, dict):
        return _expression(key, v, case)
    if set(v) != {"field"} or not isinstance(v["field"], str) or not v["field"].strip():
        _fail(key, f"expected an expression or a table {{field = \"<array name>\"}}, got {_describe(v)}")
    if not case["particles"]["file"]:
        _fail(key, f"{{field = {v['field']!r}}} names an array of a scene file: it needs particles.file")
    return {"field": v["field"]}


_PETSC_KEY = re.compile(r"^[A-Za-z][A-Za-z0-9_]*$")


@_json({"type": "object", "propertyNames": {"pattern": _PETSC_KEY.pattern},
        "additionalProperties": {"type": ["string", "number", "boolean"]}})
def _petsc_table(key, v, case):
    if not isinstance(v, dict):
        _fail(key, f"expected a table of PETSc options, got {_describe(v)}")
    out = {}
    for k, val in v.items():
        if not _PETSC_KEY.match(k):
            _fail(f"{key}.{k}", "PETSc option names are written without the leading '-', "
                  "letters, digits and '_' only")
        if isinstance(val, bool):
            val = "true" if val else "false"
        elif isinstance(val, (int, float, str)):
            val = str(val)
        else:
            _fail(f"{key}.{k}", f"expected a string, number or boolean, got {_describe(val)}")
        out[k] = val
    return out


def _petsc_types(kind):
    """Solver/preconditioner type names this PETSc knows (plus our "auto")."""
    def names():
        from petsc4py import PETSc
        cls = PETSc.KSP.Type if kind == "ksp" else PETSc.PC.Type
        found = {v for k, v in vars(cls).items() if not k.startswith("_") and isinstance(v, str)}
        return found | ({"auto"} if kind == "ksp" else set())
    return names


def _petsc_type(kind):
    """Checker of a KSP or PC type name; its JSON Schema names no list (it is PETSc's)."""
    check = _string(_petsc_types(kind))
    check.json = {"type": "string", "description": f"a {kind.upper()} type of this PETSc"
                  + (", or \"auto\"" if kind == "ksp" else "")}
    return check


def _kernel_names():
    from . import kernels
    return kernels.names()


def _laplacian_names():
    from . import laplacians
    return laplacians.names()


def _search_names():
    from . import neighbours
    return neighbours.names()


def _operator_names():
    from . import operators
    return operators.names()


@_json(lambda: {"oneOf": [{"type": "string", "enum": _operator_names()},
                          {"type": "array", "items": {"type": "string", "enum": _operator_names()}, "minItems": 1,
                           "uniqueItems": True}]})
def _operator_list(key, v, case):
    known = _operator_names()
    if isinstance(v, str):
        v = [v]
    if not isinstance(v, list) or not v:
        _fail(key, f"expected a non-empty array of operator names, got {_describe(v)}")
    for item in v:
        if not isinstance(item, str) or item not in known:
            hint = difflib.get_close_matches(str(item), known, n=1, cutoff=0.6)
            _fail(key, f"unknown operator {item!r}" + (f" (did you mean {hint[0]!r}?)" if hint else "")
                  + f"; available: {', '.join(known)}")
    if len(set(v)) != len(v):
        _fail(key, "lists an operator twice")
    return list(v)


AXES = ("x", "y", "z")


def _shape_dims():
    """``domain.shape`` name -> the dimensions it exists in, as the shapes declare them."""
    from .geometry import shapes
    return {name: shapes.dims(name) for name in shapes.names()}


@_json(lambda: {"type": "string", "enum": sorted(_shape_dims())})
def _shape(key, v, case):
    shape_dims = _shape_dims()
    v = _string(set(shape_dims))(key, v, case)
    if _dim(case) not in shape_dims[v]:
        _fail(key, f"{v!r} is a {' or '.join(f'{d}D' for d in shape_dims[v])} shape (domain.dim = {_dim(case)})")
    return v


def boundary_parts(shape, dim, file=None):
    """Names of the boundary parts a condition can be given for (a mesh's: its tags, ``file``)."""
    if shape == "mesh":
        return _surface("domain.file", file, dim).parts
    if shape != "box":
        return ("wall",)
    from .geometry.shapes import box_parts
    return box_parts(dim)


def _surface(key, path, dim):
    """The checked surface mesh of ``domain.file`` (read once per file and modification)."""
    from .geometry.mesh_file import read_surface
    try:
        return read_surface(path, dim)
    except ValueError as exc:
        _fail(key, str(exc))


@_json({"type": "string", "minLength": 1, "description": "a path, relative to the case file"})
def _mesh_file(key, v, case):
    """A closed surface (3D) or polyline (2D) that meshio reads; checked here, so that ``check``
    and every rank see a bad file before any particle is made."""
    if not isinstance(v, str) or not v.strip():
        _fail(key, f"expected the path of a mesh file, got {_describe(v)}")
    if case["domain"]["shape"] != "mesh":
        _fail(key, f"is read only with domain.shape = \"mesh\" (shape is {case['domain']['shape']!r})")
    path = os.path.abspath(v)
    _surface(key, path, _dim(case))
    return path


def anchor_paths(raw, directory):
    """A copy of the raw case table with its relative file paths made relative to ``directory``
    (the case file's).  Not collective."""
    import copy
    raw = copy.deepcopy(raw)
    for table in ("domain", "particles"):          # domain.file (a mesh), particles.file (a scene)
        t = raw.get(table)
        if isinstance(t, dict) and isinstance(t.get("file"), str) and t["file"].strip():
            t["file"] = os.path.join(directory, os.path.expanduser(t["file"]))
    return raw


@_json({"type": "array", "items": {"type": "string", "enum": list(AXES)}, "uniqueItems": True})
def _periodic(key, v, case):
    if not isinstance(v, list) or any(not isinstance(a, str) for a in v):
        _fail(key, f"expected an array of axis names such as [\"x\"], got {_describe(v)}")
    axes = AXES[:_dim(case)]
    for a in v:
        if a not in axes:
            _fail(key, f"unknown axis {a!r}; choose from {', '.join(axes)}")
    if len(set(v)) != len(v):
        _fail(key, "lists an axis twice")
    if v and case["domain"]["shape"] != "box":
        _fail(key, f"periodic axes need domain.shape = \"box\" (shape is {case['domain']['shape']!r})")
    return sorted(v, key=axes.index)


@_json({"type": "object", "additionalProperties": {"type": "object", "additionalProperties": False,
                                 "properties": {"type": {"type": "string", "enum": ["dirichlet", "neumann"]},
                                                "value": {"type": "string"}}}})
def _conditions(key, v, case):
    """``{part: {type, value}}`` for every part; unnamed parts are Dirichlet with problem.exact.

    A Neumann value is the outward normal derivative; left out, it is derived from
    ``problem.exact`` (its exact normal derivative, by automatic differentiation).
    """
    from .expressions import compile_expression
    if not isinstance(v, dict):
        _fail(key, f"expected a table of boundary parts, got {_describe(v)}")
    parts = boundary_parts(case["domain"]["shape"], _dim(case), case["domain"]["file"])
    periodic = case["boundary"]["periodic"]
    out = {p: {"type": "dirichlet", "value": None} for p in parts if p[0] not in periodic}
    for part, cond in v.items():
        k = f"{key}.{part}"
        if part not in parts:
            hint = difflib.get_close_matches(part, parts, n=1)
            _fail(k, "unknown boundary part" + (f" (did you mean {hint[0]!r}?)" if hint else "")
                  + f"; the parts of a {case['domain']['shape']} in {_dim(case)}D are: {', '.join(parts)}")
        if part not in out:
            _fail(k, f"axis {part[0]!r} is periodic (boundary.periodic): it has no boundary condition")
        if not isinstance(cond, dict):
            _fail(k, f"expected a table {{type = \"dirichlet\" | \"neumann\", value = \"<expression>\"}}, "
                  f"got {_describe(cond)}")
        for kk in cond:
            if kk not in ("type", "value"):
                _fail(f"{k}.{kk}", "unknown key (a condition has type and value)")
        ctype = _string({"dirichlet", "neumann"})(f"{k}.type", cond.get("type", "dirichlet"), case)
        value = cond.get("value")
        if value is not None:
            if not isinstance(value, str):
                _fail(f"{k}.value", f"expected a math expression in x, y, z as a string, got {_describe(value)}")
            compile_expression(value, f"{k}.value")
        out[part] = {"type": ctype, "value": value}
    return out


def _boundary_names():
    from . import boundary
    return boundary.names()


SCHEMA = {
    "name": (None, _string()),
    "method": ("sph", _string({"sph", "fd"})),
    "task": ("solve", _string({"solve", "operators"})),
    "domain.dim": (2, _integer(1, 3)),
    "domain.shape": ("box", _shape),
    "domain.file": (None, _mesh_file),
    "domain.box": (None, _box),
    "particles.n": (None, _counts),
    "particles.distribution": ("uniform", _string({"uniform", "perturbed", "chaotic"})),
    "particles.eta": (0.0, _number(0.0, 0.5, hi_open=True)),
    "particles.seed": (0, _integer(0, 2**63 - 1)),
    "particles.file": (None, _string(nonempty=True)),
    "particles.volume": ("volume", _string(nonempty=True)),
    "particles.kind": ("kind", _string(nonempty=True)),
    "particles.value": ("value", _string(nonempty=True)),
    "particles.flux": ("flux", _string(nonempty=True)),
    "particles.normal": ("normal", _string(nonempty=True)),
    "sph.kernel": ("cubic_spline", _string(_kernel_names)),
    "sph.h_over_dx": (1.3, _number(0.5, 4.0)),
    "sph.h": (None, _number(0.0, lo_open=True)),
    "sph.laplacian": ("mcg", _string(_laplacian_names)),
    "sph.regularization": (0.01, _number(0.0, 1.0, lo_open=True)),
    "sph.neighbour_search": ("kdtree", _string(_search_names)),
    "sph.engine": ("compiled", _string({"compiled", "numpy"})),
    "fd.order": (2, _choice_of_integers((2, 4, 6))),
    "boundary.method": ("dummy", _string(_boundary_names)),
    "boundary.layers": (0, _integer(0, 64)),
    "boundary.periodic": ([], _periodic),
    "boundary.conditions": ({}, _conditions),
    "boundary.neumann": ("mls", _string({"mls", "compact6"})),
    "problem.exact": (None, _expression_or_field),
    "problem.source": (None, _expression_or_field),
    "solver.rtol": (1e-8, _number(0.0, 1.0, lo_open=True, hi_open=True)),
    "solver.atol": (0.0, _number(0.0)),
    "solver.max_it": (10000, _integer(1, 10**7)),
    "solver.ksp_type": ("auto", _petsc_type("ksp")),
    "solver.pc_type": ("hypre", _petsc_type("pc")),
    "solver.petsc": ({}, _petsc_table),
    "operators.field": (None, _expression),
    "operators.apply": (None, _operator_list),
    "diagnostics.consistency": (True, _consistency),
    "output.dir": (None, _string(nonempty=True)),
    "output.vtu": (True, _boolean),
    "output.compression": ("none", _string({"none", "zlib", "lzma"})),
}

REQUIRED = {"solve": ("problem.source",), "operators": ("operators.field",)}
TABLES = sorted({k.rsplit(".", 1)[0] for k in SCHEMA if "." in k})


# --------------------------------------------------------------------------------------------
# Reading and overriding
# --------------------------------------------------------------------------------------------


def read_toml(path):
    """Parse a case file; raise CaseError for a missing file or a TOML syntax error."""
    try:
        with open(path, "rb") as fh:
            return tomllib.load(fh)
    except FileNotFoundError:
        raise CaseError(f"{path}: no such case file") from None
    except IsADirectoryError:
        raise CaseError(f"{path}: is a directory, not a case file") from None
    except tomllib.TOMLDecodeError as exc:
        raise CaseError(f"{path}: invalid TOML: {exc}") from None
    except UnicodeDecodeError:
        raise CaseError(f"{path}: not a UTF-8 text file") from None


_BARE_WORD = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")


def parse_override(item):
    """Split ``KEY=VALUE`` (VALUE in TOML syntax) into ``(dotted_key, value)``."""
    key, sep, text = item.partition("=")
    key = key.strip()
    if not sep or not key:
        raise CaseError(f"--set {item}: expected KEY=VALUE, e.g. --set sph.h_over_dx=1.5")
    if not re.match(r"^[A-Za-z_][A-Za-z0-9_]*(\.[A-Za-z_][A-Za-z0-9_]*)*$", key):
        raise CaseError(f"--set {item}: {key!r} is not a dotted key such as sph.kernel")
    text = text.strip()
    try:
        value = tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        if _BARE_WORD.match(text):
            value = text
        else:
            raise CaseError(f"--set {key}: {text!r} is not a TOML value "
                            f"(strings need quotes: --set {key}='\"{text}\"')") from None
    return key, value


def apply_overrides(raw, overrides):
    """Return a copy of the raw case table with the dotted ``(key, value)`` overrides applied."""
    import copy
    raw = copy.deepcopy(raw)
    for key, value in overrides:
        node = raw
        parts = key.split(".")
        for p in parts[:-1]:
            nxt = node.setdefault(p, {})
            if not isinstance(nxt, dict):
                raise CaseError(f"--set {key}: {p!r} is a value, not a table")
            node = nxt
        node[parts[-1]] = value
    return raw


# --------------------------------------------------------------------------------------------
# Validation
# --------------------------------------------------------------------------------------------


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
    if flat.get("sph.h") is not None and case["sph"]["h_over_dx"] != SCHEMA["sph.h_over_dx"][0]:
        _fail("sph.h", "give sph.h (absolute) or sph.h_over_dx, not both")
    if case["method"] != "sph" or case["task"] != "solve":
        _fail("particles.file", "scene files are solved by method = \"sph\", task = \"solve\"")


def _cross_checks(case, flat):
    p = case["particles"]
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


def _fd_checks(case, neumann):
    from .fd import min_cells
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
