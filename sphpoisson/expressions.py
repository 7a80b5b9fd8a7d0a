"""Safe math expressions in x, y, z (``problem.exact``, ``problem.source``, ...).

A case file must never be able to run code.  Expressions are parsed with :mod:`ast` and checked
against a whitelist before being evaluated with numpy: only numbers, the names ``x``, ``y``,
``z``, the constants ``pi`` and ``e``, arithmetic operators (``+ - * / **``, and ``^`` as a
synonym of ``**``) and calls of the functions in :data:`FUNCTIONS` are allowed.  Attribute
access, subscripts, keyword arguments, lambdas, comprehensions, strings and every other name
are rejected with a :class:`~sphpoisson.errors.CaseError` naming the key.
"""

import ast

import numpy as np

from .errors import CaseError

FUNCTIONS = {
    "sin": np.sin, "cos": np.cos, "tan": np.tan,
    "asin": np.arcsin, "acos": np.arccos, "atan": np.arctan, "atan2": np.arctan2,
    "sinh": np.sinh, "cosh": np.cosh, "tanh": np.tanh,
    "exp": np.exp, "log": np.log, "log10": np.log10, "sqrt": np.sqrt,
    "abs": np.abs, "sign": np.sign, "floor": np.floor, "ceil": np.ceil,
    "min": np.minimum, "max": np.maximum,
}
CONSTANTS = {"pi": np.pi, "e": np.e}
VARIABLES = ("x", "y", "z")
MAX_LENGTH = 2000
MAX_DEPTH = 100     # nesting of the expression tree (keeps validation and evaluation off the recursion limit)

_BINOPS = {ast.Add: np.add, ast.Sub: np.subtract, ast.Mult: np.multiply,
           ast.Div: np.divide, ast.Pow: np.power, ast.Mod: np.mod}
_UNARY = {ast.USub: np.negative, ast.UAdd: np.positive}


class Expression:
    """A validated expression; call it with coordinate arrays ``f(x, y, z)``.

    The result is a float64 array broadcast to the shape of ``x`` (a constant expression gives a
    filled array, so callers never special-case scalars).
    """

    def __init__(self, text, tree, key):
        self.text = text
        self.key = key
        self._tree = tree

    def __call__(self, x, y=None, z=None):
        x = np.asarray(x, dtype=float)
        env = {"x": x,
               "y": np.zeros_like(x) if y is None else np.asarray(y, dtype=float),
               "z": np.zeros_like(x) if z is None else np.asarray(z, dtype=float)}
        with np.errstate(all="ignore"):
            out = _eval(self._tree, env)
        return np.broadcast_to(np.asarray(out, dtype=float), x.shape).copy()

    def at(self, points):
        """Evaluate at an (n, d) array of points (d = 1, 2 or 3)."""
        points = np.asarray(points, dtype=float)
        cols = [points[:, a] for a in range(points.shape[1])]
        return self(*cols)

    def uses(self, name):
        """True if the variable ``name`` appears in the expression."""
        return any(isinstance(n, ast.Name) and n.id == name for n in ast.walk(self._tree))

    def __repr__(self):
        return f"Expression({self.text!r})"


def compile_expression(text, key="expression"):
    """Parse and validate ``text``; return an :class:`Expression`.

    Not collective.  Raises :class:`CaseError` with a message that starts with ``key``.
    """
    if not isinstance(text, str):
        raise CaseError(f"{key}: expected a math expression as a string, got {text!r}")
    if len(text) > MAX_LENGTH:
        raise CaseError(f"{key}: expression longer than {MAX_LENGTH} characters")
    if not text.strip():
        raise CaseError(f"{key}: empty expression")
    if "\x00" in text:
        raise CaseError(f"{key}: the expression contains a NUL character")
    try:
        text.encode("utf-8")
        tree = ast.parse(text.replace("^", "**"), mode="eval").body
    except SyntaxError as exc:
        raise CaseError(f"{key}: invalid expression {text!r}: {exc.msg}") from None
    except UnicodeError:
        raise CaseError(f"{key}: the expression is not valid UTF-8 text") from None
    except (RecursionError, MemoryError, ValueError):
        raise CaseError(f"{key}: expression too deeply nested (more than {MAX_DEPTH} levels)") from None
    _check(tree, key, text)
    return Expression(text, tree, key)


def _check(node, key, text, depth=0):
    bad = None
    if depth > MAX_DEPTH:
        raise CaseError(f"{key}: expression too deeply nested (more than {MAX_DEPTH} levels) in {text[:60]!r}...")
    if isinstance(node, ast.Constant):
        if isinstance(node.value, bool) or not isinstance(node.value, (int, float)):
            bad = f"only numbers are allowed as constants, not {node.value!r}"
        else:
            try:
                finite = np.isfinite(float(node.value))
            except OverflowError:
                finite = False
            if not finite:
                bad = "number too large for a float"
    elif isinstance(node, ast.Name):
        if node.id not in VARIABLES and node.id not in CONSTANTS:
            allowed = ", ".join(VARIABLES + tuple(CONSTANTS))
            bad = f"unknown name {node.id!r} (allowed: {allowed} and functions {', '.join(FUNCTIONS)})"
    elif isinstance(node, ast.BinOp):
        if type(node.op) not in _BINOPS:
            bad = f"operator {type(node.op).__name__} is not allowed"
        else:
            _check(node.left, key, text, depth + 1)
            _check(node.right, key, text, depth + 1)
    elif isinstance(node, ast.UnaryOp):
        if type(node.op) not in _UNARY:
            bad = f"operator {type(node.op).__name__} is not allowed"
        else:
            _check(node.operand, key, text, depth + 1)
    elif isinstance(node, ast.Call):
        if not isinstance(node.func, ast.Name) or node.func.id not in FUNCTIONS:
            what = node.func.id if isinstance(node.func, ast.Name) else ast.unparse(node.func)
            bad = f"function {what!r} is not allowed (allowed: {', '.join(FUNCTIONS)})"
        elif node.keywords:
            bad = "keyword arguments are not allowed"
        else:
            nargs = 2 if node.func.id in ("atan2", "min", "max") else 1
            if len(node.args) != nargs:
                bad = f"{node.func.id}() takes {nargs} argument{'s' if nargs > 1 else ''}"
            for a in node.args:
                _check(a, key, text, depth + 1)
    else:
        bad = f"{type(node).__name__} is not allowed in a math expression"
    if bad:
        raise CaseError(f"{key}: {bad} in {text!r}")


def _eval(node, env):
    if isinstance(node, ast.Constant):
        return float(node.value)
    if isinstance(node, ast.Name):
        return env[node.id] if node.id in env else CONSTANTS[node.id]
    if isinstance(node, ast.BinOp):
        return _BINOPS[type(node.op)](_eval(node.left, env), _eval(node.right, env))
    if isinstance(node, ast.UnaryOp):
        return _UNARY[type(node.op)](_eval(node.operand, env))
    if isinstance(node, ast.Call):
        return FUNCTIONS[node.func.id](*[_eval(a, env) for a in node.args])
    raise AssertionError(node)   # _check rejected everything else
