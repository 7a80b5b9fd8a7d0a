"""Checkers of the keys that choose the method: ``[sph]`` names, ``[problem]`` expressions,
``[solver]`` PETSc options and types, ``[operators]`` and ``[diagnostics]``.

The lists of names come from the registries (kernels, Laplacian forms, neighbour searches,
operators, consistency residuals) when a case is checked, so a new registry entry is a valid
value at once.
"""

import difflib
import re

from .values import _describe, _fail, _json, _string


@_json(lambda: {"oneOf": [{"type": "boolean"}, {"type": "array", "minItems": 1, "uniqueItems": True,
                                                "items": {"type": "string", "enum": list(_consistency_names())}}]})
def _consistency(key, v, case):
    """true / false, or a non-empty list of the residuals C_i^j to report."""
    from ..consistency import NAMES, RENAMED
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
    from ..consistency import NAMES
    return NAMES


@_json({"type": "string", "description": "a math expression in x, y, z"})
def _expression(key, v, case):
    from ..expressions import compile_expression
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
        return found | {"auto"}
    return names


def _petsc_type(kind):
    """Checker of a KSP or PC type name; its JSON Schema names no list (it is PETSc's)."""
    check = _string(_petsc_types(kind))
    check.json = {"type": "string", "description": f"a {kind.upper()} type of this PETSc"
                  + ", or \"auto\""}
    return check


def _kernel_names():
    from .. import kernels
    return kernels.names()


def _laplacian_names():
    from .. import laplacians
    return laplacians.names()


def _search_names():
    from .. import neighbours
    return neighbours.names()


def _operator_names():
    from .. import operators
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
