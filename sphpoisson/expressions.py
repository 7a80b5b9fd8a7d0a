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
MAX_DEPTH = 100     # nesting of the expression tree (keeps validation and evaluation off the recursion limit);
                    # a chain of binary operators (a + b - c * d ..., left-nested by the parser) is one
                    # level: it is walked in a loop, so sums of any length within MAX_LENGTH are fine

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

    def derivatives(self, points):
        """Value, gradient ``(n, d)`` and Laplacian ``(n,)`` at an ``(n, d)`` array of points.

        Exact to round-off: the expression tree is evaluated once per axis on second-order
        Taylor jets (forward-mode automatic differentiation), not by finite differences.  Where
        a function is not differentiable (``abs`` at 0, ``floor``, ``sign``, ``min``/``max`` at
        a tie) the one-sided derivative numpy's branch picks is returned.
        """
        value, grad, second = self._jets(points)
        return value, grad, second.sum(axis=1)

    def second_derivatives(self, points):
        """The pure second derivatives ``d^2 f / dx_a^2``, ``(n, d)``, exact like :meth:`derivatives`."""
        return self._jets(points)[2]

    def _jets(self, points):
        """Value ``(n,)``, gradient ``(n, d)`` and pure second derivatives ``(n, d)``."""
        points = np.asarray(points, dtype=float)
        n, d = points.shape
        cols = [points[:, a] for a in range(d)] + [np.zeros(n)] * (3 - d)
        grad = np.zeros((n, d))
        second = np.zeros((n, d))
        value = None
        with np.errstate(all="ignore"):
            for a in range(d):
                env = {v: _Jet(c, 1.0 if k == a else 0.0, 0.0) for k, (v, c) in enumerate(zip(VARIABLES, cols))}
                out = _jet(_eval(self._tree, env, jets=True))
                value = np.broadcast_to(out.v, (n,)).astype(float)
                grad[:, a] = np.broadcast_to(out.d, (n,))
                second[:, a] = np.broadcast_to(out.dd, (n,))
        if value is None:
            value = self.at(points)
        return value, grad, second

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
        first, chain = _chain_of(node)
        bad = next((f"operator {op.__name__} is not allowed" for op, _ in chain if op not in _BINOPS), None)
        if bad is None:
            for operand in [first] + [right for _, right in chain]:
                _check(operand, key, text, depth + 1)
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


def _chain_of(node):
    """A left-nested chain of binary operators ``((a op1 b) op2 c) ...`` as ``(a, [(op1, b), (op2, c), ...])``."""
    chain = []
    while isinstance(node, ast.BinOp):
        chain.append((type(node.op), node.right))
        node = node.left
    return node, chain[::-1]


def _eval(node, env, jets=False):
    if isinstance(node, ast.Constant):
        return float(node.value)
    if isinstance(node, ast.Name):
        return env[node.id] if node.id in env else CONSTANTS[node.id]
    if isinstance(node, ast.BinOp):
        ops = _JET_BINOPS if jets else _BINOPS
        first, chain = _chain_of(node)
        value = _eval(first, env, jets)
        for op, right in chain:
            value = ops[op](value, _eval(right, env, jets))
        return value
    if isinstance(node, ast.UnaryOp):
        ops = _JET_UNARY if jets else _UNARY
        return ops[type(node.op)](_eval(node.operand, env, jets))
    if isinstance(node, ast.Call):
        funcs = _JET_FUNCTIONS if jets else FUNCTIONS
        return funcs[node.func.id](*[_eval(a, env, jets) for a in node.args])
    raise AssertionError(node)   # _check rejected everything else


# --------------------------------------------------------------------------------------------
# Second-order Taylor jets along one axis: (value, d/dx_a, d2/dx_a^2).  Summing d2 over the
# axes gives the Laplacian, the d's the gradient.
# --------------------------------------------------------------------------------------------


class _Jet:
    __slots__ = ("v", "d", "dd")

    def __init__(self, v, d, dd):
        self.v, self.d, self.dd = v, d, dd


def _jet(u):
    return u if isinstance(u, _Jet) else _Jet(u, 0.0, 0.0)


def _chain(u, f, f1, f2):
    """f(u) given f, f' and f'' evaluated at u.v."""
    u = _jet(u)
    return _Jet(f, f1 * u.d, f2 * u.d * u.d + f1 * u.dd)


def _add(u, w):
    u, w = _jet(u), _jet(w)
    return _Jet(u.v + w.v, u.d + w.d, u.dd + w.dd)


def _sub(u, w):
    u, w = _jet(u), _jet(w)
    return _Jet(u.v - w.v, u.d - w.d, u.dd - w.dd)


def _mul(u, w):
    u, w = _jet(u), _jet(w)
    return _Jet(u.v * w.v, u.d * w.v + u.v * w.d, u.dd * w.v + 2.0 * u.d * w.d + u.v * w.dd)


def _div(u, w):
    u, w = _jet(u), _jet(w)
    q = u.v / w.v
    qd = (u.d - q * w.d) / w.v
    return _Jet(q, qd, (u.dd - 2.0 * qd * w.d - q * w.dd) / w.v)


def _pow(u, w):
    u, w = _jet(u), _jet(w)
    if np.all(np.asarray(w.d) == 0) and np.all(np.asarray(w.dd) == 0):
        p = w.v        # constant exponent: valid for negative bases too
        return _chain(u, np.power(u.v, p), p * np.power(u.v, p - 1.0),
                      p * (p - 1.0) * np.power(u.v, p - 2.0))
    return _exp(_mul(w, _log(u)))


def _mod(u, w):
    u, w = _jet(u), _jet(w)
    k = np.floor(u.v / w.v)
    return _Jet(np.mod(u.v, w.v), u.d - k * w.d, u.dd - k * w.dd)


def _exp(u):
    e = np.exp(_jet(u).v)
    return _chain(u, e, e, e)


def _log(u):
    v = _jet(u).v
    return _chain(u, np.log(v), 1.0 / v, -1.0 / (v * v))


def _sqrt(u):
    s = np.sqrt(_jet(u).v)
    return _chain(u, s, 0.5 / s, -0.25 / (s * s * s))


def _unary(f, f1, f2):
    """A jet function from f and its two derivatives as functions of the argument value."""
    return lambda u: _chain(u, f(_jet(u).v), f1(_jet(u).v), f2(_jet(u).v))


def _atan2(a, b):
    a, b = _jet(a), _jet(b)
    den = a.v * a.v + b.v * b.v
    num = b.v * a.d - a.v * b.d
    d = num / den
    num_d = b.v * a.dd - a.v * b.dd
    return _Jet(np.arctan2(a.v, b.v), d, (num_d - d * 2.0 * (a.v * a.d + b.v * b.d)) / den)


def _select(pick_first):
    def f(a, b):
        a, b = _jet(a), _jet(b)
        c = pick_first(a.v, b.v)
        return _Jet(*(np.where(c, p, q) for p, q in ((a.v, b.v), (a.d, b.d), (a.dd, b.dd))))
    return f


def _const(f):
    return lambda u: _Jet(f(_jet(u).v), 0.0, 0.0)


_JET_FUNCTIONS = {
    "sin": _unary(np.sin, np.cos, lambda v: -np.sin(v)),
    "cos": _unary(np.cos, lambda v: -np.sin(v), lambda v: -np.cos(v)),
    "tan": _unary(np.tan, lambda v: 1.0 + np.tan(v) ** 2,
                  lambda v: 2.0 * np.tan(v) * (1.0 + np.tan(v) ** 2)),
    "asin": _unary(np.arcsin, lambda v: 1.0 / np.sqrt(1.0 - v * v), lambda v: v / (1.0 - v * v) ** 1.5),
    "acos": _unary(np.arccos, lambda v: -1.0 / np.sqrt(1.0 - v * v), lambda v: -v / (1.0 - v * v) ** 1.5),
    "atan": _unary(np.arctan, lambda v: 1.0 / (1.0 + v * v), lambda v: -2.0 * v / (1.0 + v * v) ** 2),
    "atan2": _atan2,
    "sinh": _unary(np.sinh, np.cosh, np.sinh),
    "cosh": _unary(np.cosh, np.sinh, np.cosh),
    "tanh": _unary(np.tanh, lambda v: 1.0 - np.tanh(v) ** 2,
                   lambda v: -2.0 * np.tanh(v) * (1.0 - np.tanh(v) ** 2)),
    "exp": _exp, "log": _log, "sqrt": _sqrt,
    "log10": _unary(np.log10, lambda v: 1.0 / (v * np.log(10.0)), lambda v: -1.0 / (v * v * np.log(10.0))),
    "abs": _unary(np.abs, np.sign, lambda v: np.zeros_like(v)),
    "sign": _const(np.sign), "floor": _const(np.floor), "ceil": _const(np.ceil),
    "min": _select(np.less_equal), "max": _select(np.greater_equal),
}
_JET_BINOPS = {ast.Add: _add, ast.Sub: _sub, ast.Mult: _mul, ast.Div: _div, ast.Pow: _pow, ast.Mod: _mod}
_JET_UNARY = {ast.USub: lambda u: _Jet(-_jet(u).v, -_jet(u).d, -_jet(u).dd), ast.UAdd: _jet}
