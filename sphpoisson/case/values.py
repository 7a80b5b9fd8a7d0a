"""Checkers of a case key's value: numbers, integers, strings, choices, booleans.

A checker takes ``(key, value, case)`` and returns the normalised value or raises
:class:`~sphpoisson.errors.CaseError` whose message starts with the dotted key.  Each checker
carries the JSON Schema of the values it accepts in its ``json`` attribute (a dict, or a function
returning one where it depends on a registry), from which :mod:`sphpoisson.schema` publishes the
case file's schema.  The checkers of particular tables (:mod:`.domain_keys`,
:mod:`.boundary_keys`, :mod:`.method_keys`) are built from these.
"""

import difflib
import math

from ..errors import CaseError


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


def _number_or(word, lo=None, hi=None, lo_open=False, hi_open=False):
    """A number in a range (:func:`_number`), or the string ``word`` (such as ``"auto"``)."""
    number = _number(lo, hi, lo_open, hi_open)

    def check(key, v, case):
        if v == word:
            return v
        if isinstance(v, str):
            _fail(key, f"expected a number or {word!r}, got {_describe(v)}")
        return number(key, v, case)
    check.json = {"oneOf": [number.json, {"const": word}]}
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


@_json({"type": "boolean"})
def _boolean(key, v, case):
    if not isinstance(v, bool):
        _fail(key, f"expected true or false, got {_describe(v)}")
    return v
