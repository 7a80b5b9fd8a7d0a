"""Tests of sphpoisson.expressions: the safe evaluator of ``problem.exact`` / ``problem.source``.

A case file must never be able to run code: besides checking that the allowed expressions give
numpy's values, these tests check that everything else is rejected with a ``CaseError`` naming
the key, and (with an audit hook) that neither compiling nor evaluating ever executes,
imports, opens or spawns anything.
"""

import os
import sys

import numpy as np
import pytest

from sphpoisson.errors import CaseError
from sphpoisson.expressions import MAX_LENGTH, Expression, compile_expression

KEY = "problem.exact"

# --------------------------------------------------------------------------------------------
# An audit hook that records what the interpreter does while ``_Audit`` is active.  Audit hooks
# cannot be removed, so the hook is installed once and only records while a recorder is set.
# --------------------------------------------------------------------------------------------

_RECORDER = []          # a stack; the hook appends events to the top list when not empty


def _hook(event, args):
    if _RECORDER:
        _RECORDER[-1].append(event)


sys.addaudithook(_hook)

# Events that mean "code was run, a module loaded, a file opened or a process started".
_FORBIDDEN_PREFIXES = ("exec", "import", "open", "os.system", "os.exec", "os.spawn",
                       "os.posix_spawn", "os.fork", "os.remove", "os.rename", "os.mkdir",
                       "subprocess.", "ctypes.", "socket.", "shutil.", "builtins.input",
                       "code.", "pty.", "os.kill", "sys._getframe", "object.__getattr__",
                       "object.__setattr__", "object.__delattr__")


class _Audit:
    def __init__(self, allow_compile):
        self.allow_compile = allow_compile
        self.events = []

    def __enter__(self):
        _RECORDER.append(self.events)
        return self

    def __exit__(self, *exc):
        _RECORDER.pop()
        return False

    def forbidden(self):
        bad = [e for e in self.events if e.startswith(_FORBIDDEN_PREFIXES)]
        if not self.allow_compile:
            bad += [e for e in self.events if e == "compile"]
        return bad


def _grid(n=7, dim=3, seed=0):
    rng = np.random.default_rng(seed)
    return rng.uniform(0.05, 0.95, size=(n, dim))


# --------------------------------------------------------------------------------------------
# Values
# --------------------------------------------------------------------------------------------

VALUES = [
    ("sin(pi*x)*sin(pi*y)", lambda x, y, z: np.sin(np.pi * x) * np.sin(np.pi * y)),
    ("-2*pi^2*sin(pi*x)*sin(pi*y)", lambda x, y, z: -2 * np.pi**2 * np.sin(np.pi * x) * np.sin(np.pi * y)),
    ("cos(x) + exp(-y)", lambda x, y, z: np.cos(x) + np.exp(-y)),
    ("sqrt(x^2 + y^2 + z^2)", lambda x, y, z: np.sqrt(x**2 + y**2 + z**2)),
    ("x^2", lambda x, y, z: x**2),
    ("x**3 - y", lambda x, y, z: x**3 - y),
    ("-x^2", lambda x, y, z: -(x**2)),                  # unary minus binds looser than power
    ("-x", lambda x, y, z: -x),
    ("+x - -y", lambda x, y, z: x + y),
    ("2^3^2 + 0*x", lambda x, y, z: np.full_like(x, 512.0)),   # power is right-associative
    ("x^-1", lambda x, y, z: 1 / x),
    ("pi*x + e*y", lambda x, y, z: np.pi * x + np.e * y),
    ("exp(1) - e + x", lambda x, y, z: x + 0.0),
    ("(x + y) * (y - z) / (1 + z)", lambda x, y, z: (x + y) * (y - z) / (1 + z)),
    ("x % 0.3", lambda x, y, z: np.mod(x, 0.3)),
    ("tan(x) + asin(y) + acos(z) + atan(x)",
     lambda x, y, z: np.tan(x) + np.arcsin(y) + np.arccos(z) + np.arctan(x)),
    ("atan2(y, x)", lambda x, y, z: np.arctan2(y, x)),
    ("sinh(x) + cosh(y) + tanh(z)", lambda x, y, z: np.sinh(x) + np.cosh(y) + np.tanh(z)),
    ("log(x) + log10(y)", lambda x, y, z: np.log(x) + np.log10(y)),
    ("abs(x - 0.5) + sign(y - 0.5)", lambda x, y, z: np.abs(x - 0.5) + np.sign(y - 0.5)),
    ("floor(10*x) + ceil(10*y)", lambda x, y, z: np.floor(10 * x) + np.ceil(10 * y)),
    ("min(x, y) + max(y, z)", lambda x, y, z: np.minimum(x, y) + np.maximum(y, z)),
    ("exp(-((x-0.5)^2 + (y-0.5)^2 + (z-0.5)^2)/0.01)",
     lambda x, y, z: np.exp(-((x - 0.5)**2 + (y - 0.5)**2 + (z - 0.5)**2) / 0.01)),
    ("1e-3*x + 2.5E2*y + 7", lambda x, y, z: 1e-3 * x + 2.5e2 * y + 7),
]


@pytest.mark.parametrize("text,ref", VALUES, ids=[v[0] for v in VALUES])
def test_values_match_numpy(text, ref):
    p = _grid()
    x, y, z = p[:, 0], p[:, 1], p[:, 2]
    f = compile_expression(text, KEY)
    assert isinstance(f, Expression)
    got = f(x, y, z)
    assert got.dtype == np.float64 and got.shape == x.shape
    np.testing.assert_allclose(got, ref(x, y, z), rtol=1e-14, atol=1e-14)
    np.testing.assert_allclose(f.at(p), got, rtol=0, atol=0)


@pytest.mark.parametrize("text,value", [("pi", np.pi), ("e", np.e), ("3", 3.0), ("-2.5", -2.5),
                                        ("2*pi*e", 2 * np.pi * np.e), ("sqrt(2)", np.sqrt(2)),
                                        ("2^10", 1024.0)])
@pytest.mark.parametrize("shape", [(5,), (3, 4), (0,)])
def test_constant_expression_broadcasts(text, value, shape):
    x = np.zeros(shape)
    out = compile_expression(text, KEY)(x)
    assert out.shape == shape and out.dtype == np.float64
    np.testing.assert_allclose(out, np.full(shape, value), rtol=1e-15)
    out[...] = 0.0          # a real, writable array (not a read-only broadcast view)


@pytest.mark.parametrize("dim", [1, 2, 3])
def test_points_in_1d_2d_3d(dim):
    p = _grid(11, dim, seed=dim)
    f = compile_expression("1 + x + 10*y + 100*z", KEY)
    ref = 1 + p[:, 0] + (10 * p[:, 1] if dim > 1 else 0) + (100 * p[:, 2] if dim > 2 else 0)
    np.testing.assert_allclose(f.at(p), ref, rtol=1e-15)
    # missing coordinates are zero when called directly
    cols = [p[:, a] for a in range(dim)]
    np.testing.assert_allclose(f(*cols), ref, rtol=1e-15)


def test_integer_and_list_inputs_are_converted():
    f = compile_expression("x/2 + y", KEY)
    out = f([1, 2, 3], np.array([1, 1, 1]))
    assert out.dtype == np.float64
    np.testing.assert_allclose(out, [1.5, 2.0, 2.5])


def test_text_key_and_uses():
    f = compile_expression("sin(pi*x)*y", "problem.source")
    assert f.text == "sin(pi*x)*y" and f.key == "problem.source"
    assert f.uses("x") and f.uses("y") and not f.uses("z")
    assert "sin(pi*x)*y" in repr(f)


def test_domain_errors_give_nan_or_inf_not_exceptions():
    f = compile_expression("log(x) + 1/y + sqrt(z)", KEY)
    out = f(np.array([0.0, 1.0]), np.array([1.0, 0.0]), np.array([-1.0, 1.0]))
    assert out.shape == (2,)
    assert not np.isfinite(out).any()


# --------------------------------------------------------------------------------------------
# Rejections
# --------------------------------------------------------------------------------------------

REJECT = [
    # attribute access
    ("attribute", "x.__class__", "Attribute"),
    ("attribute-chain", "x.__class__.__bases__[0].__subclasses__()", "not allowed"),
    ("attribute-call", "sin.__call__(x)", "sin.__call__"),
    ("numpy-attribute", "np.sin(x)", "np.sin"),
    # subscripts, containers
    ("subscript", "x[0]", "Subscript"),
    ("list", "[x, y]", "List"),
    ("tuple", "(x, y)", "Tuple"),
    ("set", "{x}", "Set"),
    ("dict", "{x: y}", "Dict"),
    # lambdas, comprehensions
    ("lambda", "lambda: 1", "Lambda"),
    ("lambda-call", "(lambda: 0)()", "not allowed"),
    ("listcomp", "[t for t in x]", "ListComp"),
    ("genexp", "sum(t for t in x)", "'sum' is not allowed"),
    ("genexp-bare", "(t for t in x)", "GeneratorExp"),
    ("setcomp", "{t for t in x}", "SetComp"),
    ("dictcomp", "{t: 1 for t in x}", "DictComp"),
    # strings and other non-numeric constants
    ("string", "'abc'", "only numbers"),
    ("string-arg", "sin('x')", "only numbers"),
    ("bytes", "b'x'", "only numbers"),
    ("fstring", "f'{x}'", "JoinedStr"),
    ("true", "True", "only numbers"),
    ("none", "None", "only numbers"),
    ("complex", "1j", "only numbers"),
    ("ellipsis", "...", "only numbers"),
    # keyword and starred arguments
    ("keyword", "sin(x=1)", "keyword arguments"),
    ("keyword-2", "atan2(y, x=x)", "keyword arguments"),
    ("starred", "sin(*x)", "not allowed"),
    # calls of non-whitelisted names
    ("eval", "eval('1')", "'eval' is not allowed"),
    ("exec", "exec('x=1')", "'exec' is not allowed"),
    ("open", "open('/etc/passwd')", "'open' is not allowed"),
    ("import", "__import__('os')", "'__import__' is not allowed"),
    ("import-system", "__import__('os').system('touch PWNED')", "is not allowed"),
    ("getattr", "getattr(x, 'real')", "'getattr' is not allowed"),
    ("globals", "globals()", "'globals' is not allowed"),
    ("compile", "compile('1', 'f', 'eval')", "'compile' is not allowed"),
    ("breakpoint", "breakpoint()", "'breakpoint' is not allowed"),
    ("variable-call", "x(1)", "'x' is not allowed"),
    # unknown names
    ("unknown-name", "sin(pi*q)", "unknown name 'q'"),
    ("builtins-name", "__builtins__", "unknown name '__builtins__'"),
    ("function-as-name", "sin", "unknown name 'sin'"),
    ("capital-pi", "PI*x", "unknown name 'PI'"),
    # wrong arity
    ("arity-sin-2", "sin(x, y)", "sin() takes 1 argument"),
    ("arity-sin-0", "sin()", "sin() takes 1 argument"),
    ("arity-atan2-1", "atan2(x)", "atan2() takes 2 arguments"),
    ("arity-min-3", "min(x, y, z)", "min() takes 2 arguments"),
    # operators that are not arithmetic
    ("ifexp", "x if y else z", "IfExp"),
    ("compare", "x < y", "Compare"),
    ("boolop", "x and y", "BoolOp"),
    ("not", "not x", "Not"),
    ("invert", "~x", "Invert"),
    ("floordiv", "x // y", "FloorDiv"),
    ("matmul", "x @ y", "MatMult"),
    ("shift", "x << 1", "LShift"),
    ("bitor", "x | y", "BitOr"),
    ("walrus", "(y := 1)", "NamedExpr"),
    ("await", "await x", "not allowed"),
    # syntax
    ("syntax", "x +", "invalid expression"),
    ("statement", "import os", "invalid expression"),
    ("two-statements", "x; y", "invalid expression"),
    ("unbalanced", "sin(x", "invalid expression"),
    # empty, too long
    ("empty", "", "empty expression"),
    ("blank", "   \t ", "empty expression"),
    ("too-long", "+".join(["x"] * (MAX_LENGTH // 2 + 1)), f"longer than {MAX_LENGTH}"),
    ("too-long-spaces", "x" + " " * MAX_LENGTH, f"longer than {MAX_LENGTH}"),
]


@pytest.mark.parametrize("text,fragment", [r[1:] for r in REJECT], ids=[r[0] for r in REJECT])
def test_rejected(text, fragment, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    with _Audit(allow_compile=True) as audit:
        with pytest.raises(CaseError) as info:
            compile_expression(text, KEY)
    msg = str(info.value)
    assert msg.startswith(f"{KEY}: "), msg
    assert fragment in msg, msg
    assert "Traceback" not in msg
    assert audit.forbidden() == [], audit.events
    assert os.listdir(tmp_path) == []          # no PWNED or any other file


@pytest.mark.parametrize("value", [1, 1.5, None, ["x"], {"x": 1}, b"x"])
def test_non_string_rejected(value):
    with pytest.raises(CaseError) as info:
        compile_expression(value, "problem.source")
    assert str(info.value).startswith("problem.source: ")


def test_key_is_named_in_every_message():
    for key in ("problem.exact", "problem.source", "a.b.c"):
        with pytest.raises(CaseError, match=rf"^{key.replace('.', '[.]')}: "):
            compile_expression("open('f')", key)


def test_default_key():
    with pytest.raises(CaseError, match=r"^expression: "):
        compile_expression("eval('1')")


def test_max_length_is_allowed():
    text = ("x+" * MAX_LENGTH)[:MAX_LENGTH - 1] + "1"
    assert len(text) == MAX_LENGTH
    text = "x" + " " * (MAX_LENGTH - 2) + "1"         # a syntax error, but not "too long"
    with pytest.raises(CaseError) as info:
        compile_expression(text, KEY)
    assert "longer than" not in str(info.value)
    ok = "x" + " " * (MAX_LENGTH - 1)
    assert len(ok) == MAX_LENGTH
    np.testing.assert_allclose(compile_expression(ok, KEY)([0.25]), [0.25])


# --------------------------------------------------------------------------------------------
# Robustness: every string of allowed length either gives a CaseError at compile time or an
# Expression that evaluates to a float array.  Anything else (RecursionError, ValueError,
# OverflowError) escapes the CLI's case validation and ends a run with exit status 1 instead
# of 2 (or, for an evaluation error, only after the particles were built).
# --------------------------------------------------------------------------------------------

ROBUST = [
    ("long-sum", "x" + "+x" * ((MAX_LENGTH - 1) // 2)),            # a 1000-term sum, 1999 chars
    ("long-product", "*".join(["x"] * 900)),
    ("many-unary-minus", "-" * (MAX_LENGTH - 1) + "x"),
    ("deep-power", "x" + "**x" * 600),
    ("deep-parentheses", "(" * 150 + "x" + ")" * 150),
    ("nested-calls", "sin(" * 300 + "x" + ")" * 300),
    ("huge-int-literal", "1" + "0" * 400),
    ("huge-int-times-x", "1" + "0" * 400 + "*x"),
    ("huge-float-literal", "1e400*x"),
    ("nul-byte", "x\x00"),
    ("nul-byte-middle", "x +\x00 1"),
    ("newline", "x\n+1"),
    ("comment", "x # comment"),
    ("hex", "0x10 + x"),
    ("underscore", "1_000*x"),
    ("backslash-continuation", "x + \\\n 1"),
    ("unicode-name", "\u03c0*x"),
    ("nonascii-digits", "\u0661 + x"),
    ("surrogate", "x\ud800"),
]


@pytest.mark.parametrize("text", [r[1] for r in ROBUST], ids=[r[0] for r in ROBUST])
def test_robust_compile_then_evaluate(text):
    x = np.linspace(0.1, 0.9, 5)
    try:
        f = compile_expression(text, KEY)
    except CaseError as exc:
        assert str(exc).startswith(f"{KEY}: ")
        return
    out = f(x, x, x)
    assert out.dtype == np.float64 and out.shape == x.shape


# --------------------------------------------------------------------------------------------
# Nothing is ever executed
# --------------------------------------------------------------------------------------------

MALICIOUS = [
    "__import__('os').system('touch PWNED')",
    "eval(\"__import__('os').system('touch PWNED')\")",
    "exec(\"open('PWNED', 'w').close()\")",
    "open('PWNED', 'w')",
    "x.__class__.__mro__[-1].__subclasses__()",
    "(lambda: __import__('os').system('touch PWNED'))()",
    "[__import__('os').system('touch PWNED') for _ in (1,)]",
    "sin(__import__('os').system('touch PWNED'))",
    "sin(x) + __import__('os').system('touch PWNED')",
    "max(x, __import__('os').system('touch PWNED'))",
    "globals()['__builtins__']['__import__']('os').system('touch PWNED')",
    "sin(x=__import__('os').system('touch PWNED'))",
    "sin(*[__import__('os').system('touch PWNED')])",
]


@pytest.mark.parametrize("text", MALICIOUS)
def test_malicious_never_executes(text, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    calls = []
    monkeypatch.setattr(os, "system", lambda *a, **k: calls.append(a) or 0)
    with _Audit(allow_compile=True) as audit:
        with pytest.raises(CaseError) as info:
            compile_expression(text, KEY)
    assert str(info.value).startswith(f"{KEY}: ")
    assert calls == []
    assert audit.forbidden() == [], audit.events
    assert not (tmp_path / "PWNED").exists()
    assert os.listdir(tmp_path) == []


@pytest.mark.parametrize("text", [v[0] for v in VALUES] + ["pi", "3"])
def test_evaluating_runs_no_code(text, tmp_path, monkeypatch):
    """Compiling only parses (no exec); evaluating neither compiles nor executes anything."""
    monkeypatch.chdir(tmp_path)
    p = _grid()
    with _Audit(allow_compile=True) as audit:
        f = compile_expression(text, KEY)
    assert audit.forbidden() == [], audit.events
    with _Audit(allow_compile=False) as audit:
        f(p[:, 0], p[:, 1], p[:, 2])
        f.at(p)
    assert audit.forbidden() == [], audit.events
    assert os.listdir(tmp_path) == []


def test_audit_hook_sees_execution():
    """The audit check itself works: a real exec and a real open are recorded."""
    with _Audit(allow_compile=False) as audit:
        exec("1")  # noqa: S102 - deliberately, to check the hook
    assert "exec" in audit.forbidden()
    with _Audit(allow_compile=True) as audit:
        with open(os.devnull) as fh:
            fh.read()
    assert "open" in audit.forbidden()


# --------------------------------------------------------------------------------------------
# Exact derivatives (Taylor jets) for the operator task
# --------------------------------------------------------------------------------------------

DERIVATIVE_CASES = [
    # expression, gradient(x, y, z), Laplacian(x, y, z)
    ("2.5", lambda x, y, z: (0 * x, 0 * x, 0 * x), lambda x, y, z: 0 * x),
    ("x + y", lambda x, y, z: (1 + 0 * x, 1 + 0 * x, 0 * x), lambda x, y, z: 0 * x),
    ("x*x + 3*x*y - 2*y^2 + x", lambda x, y, z: (2 * x + 3 * y + 1, 3 * x - 4 * y, 0 * x), lambda x, y, z: -2 + 0 * x),
    ("sin(6*x)", lambda x, y, z: (6 * np.cos(6 * x), 0 * x, 0 * x), lambda x, y, z: -36 * np.sin(6 * x)),
    ("exp(x*y)*cos(z)", lambda x, y, z: (y * np.exp(x * y) * np.cos(z), x * np.exp(x * y) * np.cos(z),
                                         -np.exp(x * y) * np.sin(z)),
     lambda x, y, z: (x * x + y * y - 1) * np.exp(x * y) * np.cos(z)),
    ("sqrt(x*x + y*y + z*z)", lambda x, y, z: tuple(c / np.sqrt(x * x + y * y + z * z) for c in (x, y, z)),
     lambda x, y, z: 2 / np.sqrt(x * x + y * y + z * z)),
    ("log(x) / y", lambda x, y, z: (1 / (x * y), -np.log(x) / y**2, 0 * x),
     lambda x, y, z: -1 / (x * x * y) + 2 * np.log(x) / y**3),
    ("atan2(y, x)", lambda x, y, z: (-y / (x * x + y * y), x / (x * x + y * y), 0 * x), lambda x, y, z: 0 * x),
    ("x^y", lambda x, y, z: (y * x ** (y - 1), np.log(x) * x**y, 0 * x),
     lambda x, y, z: y * (y - 1) * x ** (y - 2) + np.log(x) ** 2 * x**y),
]


@pytest.mark.parametrize("text,grad,lap", DERIVATIVE_CASES, ids=[c[0] for c in DERIVATIVE_CASES])
def test_derivatives_are_exact(text, grad, lap):
    rng = np.random.default_rng(7)
    p = rng.uniform(0.2, 0.9, size=(200, 3))
    v, g, L = compile_expression(text, "operators.field").derivatives(p)
    x, y, z = p.T
    np.testing.assert_allclose(v, compile_expression(text).at(p), rtol=0, atol=0)
    np.testing.assert_allclose(g, np.stack(np.broadcast_arrays(*grad(x, y, z)), axis=1), rtol=1e-13, atol=1e-13)
    np.testing.assert_allclose(L, np.broadcast_to(lap(x, y, z), (200,)), rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("text", ["tan(x)*sinh(y)", "asin(x/2)+acos(y/2)*atan(z)", "tanh(x*y)",
                                  "log10(x)*cosh(z)", "max(x, y)*abs(x - 0.5)", "(x*y + z) % 2", "(x+1)**(y+1)/2^z"])
def test_derivatives_agree_with_finite_differences(text):
    rng = np.random.default_rng(3)
    p = rng.uniform(0.2, 0.9, size=(100, 3))
    e = compile_expression(text)
    _, g, L = e.derivatives(p)
    eps = 1e-4
    g_fd, L_fd = np.zeros_like(g), np.zeros(len(p))
    for a in range(3):
        step = np.zeros(3)
        step[a] = eps
        fp, f0, fm = e.at(p + step), e.at(p), e.at(p - step)
        g_fd[:, a] = (fp - fm) / (2 * eps)
        L_fd += (fp - 2 * f0 + fm) / eps**2
    np.testing.assert_allclose(g, g_fd, rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(L, L_fd, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("dim", [1, 2])
def test_derivatives_in_lower_dimensions(dim):
    p = np.linspace(0.1, 0.9, 20 * dim).reshape(20, dim)
    v, g, L = compile_expression("x*x*y + y + z").derivatives(p)
    assert g.shape == (20, dim)
    if dim == 1:
        np.testing.assert_allclose(g[:, 0], 0.0)       # y = 0 on a 1D set
    else:
        np.testing.assert_allclose(g[:, 0], 2 * p[:, 0] * p[:, 1])
        np.testing.assert_allclose(L, 2 * p[:, 1])


@pytest.mark.parametrize("terms", [101, 400])
def test_long_sums_are_one_level_deep(terms):
    # A sum is a left-nested chain of binary operators: its length is not its depth.
    x = np.linspace(0.1, 0.9, 5)
    f = compile_expression("+".join(["x*x"] * (terms // 2) + ["x"] * (terms - terms // 2)), KEY)
    np.testing.assert_allclose(f(x), (terms // 2) * x * x + (terms - terms // 2) * x, rtol=1e-13)
    value, grad, lap = f.derivatives(np.column_stack([x, x]))
    np.testing.assert_allclose(grad[:, 0], 2 * (terms // 2) * x + (terms - terms // 2), rtol=1e-13)
    np.testing.assert_allclose(lap, 2 * (terms // 2), rtol=1e-13)


def test_a_chain_keeps_the_order_of_its_operators():
    f = compile_expression("x - 1 - 2 * 3 / 4 + 2 ^ 3 ^ 2 - 8 % 3", KEY)
    np.testing.assert_allclose(f(np.array([10.0])), [10 - 1 - 2 * 3 / 4 + 2 ** 3 ** 2 - 8 % 3])
