"""Checkers of the ``[boundary]`` keys: the treatment's name, periodic axes, conditions per part."""

import difflib

from .domain_keys import AXES, _dim, boundary_parts
from .values import _describe, _fail, _json, _string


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
    from ..expressions import compile_expression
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
    from .. import boundary
    return boundary.names()
