"""Rules of the test suite itself, read from the test files' syntax trees.

* An ``mpi`` test asserts collectively: no ``assert``, ``np.testing.assert_*``, ``pytest.raises``
  or call of a helper of the file that asserts, under a rank-dependent ``if`` (one testing
  ``comm.rank``, ``Get_rank()``, a name assigned from them, or the result of a rooted ``gather`` /
  ``reduce``) or after a rank-dependent ``return``.  Such an assert fails on one rank while the
  others wait at their next collective: the run hangs instead of failing.  The verdict is computed
  where the data is and handed to ``collective_assert``, or the checks on rank 0's data run in
  ``collective_check`` (tests/sph_helpers.py).  The helpers of sph_helpers.py, which mpi tests
  of every file call, are held to the same rule.
* A test marked ``parallel`` or ``mpi_only`` (skipped on one rank) is also marked ``mpi``, or no
  pass would run it.

``python tests/test_suite_rules.py`` prints every violation.
"""

import ast
import pathlib

import pytest

TESTS = pathlib.Path(__file__).resolve().parent

#: Rooted collectives: their result is None on every rank but the root.
ROOTED = {"gather", "gather_by_id", "reduce", "Gather", "Gatherv", "Reduce"}
#: Collectives that hand every rank the same result.
UNIFORM = {"bcast", "Bcast", "allgather", "Allgather", "allreduce", "Allreduce", "collective_assert"}


def _is_mark(node, name):
    """Whether the expression ``node`` contains ``mark.<name>`` (``pytest.mark.mpi`` ...)."""
    return any(isinstance(n, ast.Attribute) and n.attr == name and isinstance(n.value, ast.Attribute)
               and n.value.attr == "mark" for n in ast.walk(node))


def _module_marked(tree, name):
    return any(isinstance(s, ast.Assign) and any(isinstance(t, ast.Name) and t.id == "pytestmark" for t in s.targets)
               and _is_mark(s.value, name) for s in tree.body)


def _call_name(call):
    f = call.func
    return f.id if isinstance(f, ast.Name) else f.attr if isinstance(f, ast.Attribute) else None


def _is_assertion(node, asserting):
    """Whether the statement or expression ``node`` itself asserts (an assert fails where it runs)."""
    if isinstance(node, ast.Assert):
        return True
    if isinstance(node, ast.withitem):
        node = node.context_expr
    if isinstance(node, ast.Call):
        name = _call_name(node)
        return name is not None and name != "collective_assert" and (
            name.startswith("assert_") or name in asserting or name == "raises")
    return False


def _functions(tree):
    """Every function defined in the module (at any depth), by name."""
    return {n.name: n for n in ast.walk(tree) if isinstance(n, (ast.FunctionDef, ast.AsyncFunctionDef))}


def _asserting_functions(functions):
    """Names of the module's functions that assert, directly or through another of them."""
    asserting = set()
    while True:
        more = {name for name, f in functions.items() if name not in asserting
                and any(_is_assertion(n, asserting) for n in ast.walk(f))}
        if not more:
            return asserting
        asserting |= more


class _RankWalk:
    """Walks one function's statements, recording assertions in rank-dependent control flow."""

    def __init__(self, asserting):
        self.asserting = asserting
        self.tainted = set()
        self.found = []

    def rank_dependent(self, expr):
        """Whether ``expr`` may differ between ranks (a collective that hands every rank the same
        result, ``comm.bcast(x if comm.rank == 0 else None)``, does not)."""
        todo = [expr]
        while todo:
            n = todo.pop()
            if isinstance(n, ast.Call) and _call_name(n) in UNIFORM:
                continue
            if isinstance(n, ast.Attribute) and n.attr == "rank":
                return True
            if isinstance(n, ast.Call) and _call_name(n) == "Get_rank":
                return True
            if isinstance(n, ast.Name) and n.id in self.tainted:
                return True
            todo += list(ast.iter_child_nodes(n))
        return False

    def _rank_valued(self, expr):
        """Whether ``expr`` is the rank or a test of it (``comm.rank == 0``, ``x if root else
        None``, a rooted gather): a value that differs between ranks by construction."""
        if isinstance(expr, ast.Attribute) and expr.attr == "rank":
            return True
        if isinstance(expr, ast.Call):
            return _call_name(expr) == "Get_rank" or _call_name(expr) in ROOTED
        if isinstance(expr, ast.Name):
            return expr.id in self.tainted
        if isinstance(expr, ast.IfExp):
            return self.rank_dependent(expr.test)
        if isinstance(expr, (ast.Compare, ast.BoolOp, ast.UnaryOp)):
            parts = [n for n in ast.iter_child_nodes(expr) if isinstance(n, ast.expr)]
            return any(self._rank_valued(n) for n in parts) and all(
                self._rank_valued(n) or isinstance(n, ast.Constant) for n in parts)
        return False

    def _taint(self, stmt):
        if not isinstance(stmt, (ast.Assign, ast.AnnAssign)) or stmt.value is None:
            return
        targets = stmt.targets if isinstance(stmt, ast.Assign) else [stmt.target]
        names = {n.id for t in targets for n in ast.walk(t) if isinstance(n, ast.Name)}
        if self._rank_valued(stmt.value):
            self.tainted |= names
        else:
            self.tainted -= names

    def _report(self, node, why):
        self.found.append((node.lineno, why))

    @staticmethod
    def _expressions(stmt):
        """The expressions of ``stmt`` itself, not those of the statements nested in it."""
        for value in ast.iter_fields(stmt):
            for v in value[1] if isinstance(value[1], list) else [value[1]]:
                if isinstance(v, ast.expr):
                    yield v
                elif isinstance(v, ast.withitem):
                    yield v.context_expr

    @staticmethod
    def _blocks(stmt):
        """The statement blocks nested in ``stmt`` (bodies, else, finally, handlers)."""
        for field in ("body", "orelse", "finalbody"):
            inner = getattr(stmt, field, None)
            if isinstance(inner, list) and inner and isinstance(inner[0], ast.stmt):
                yield inner
        for handler in getattr(stmt, "handlers", []):
            yield handler.body

    @classmethod
    def _exits(cls, stmts):
        """Whether the block may leave its function or loop early."""
        for stmt in stmts:
            if isinstance(stmt, (ast.Return, ast.Continue, ast.Break, ast.Raise)):
                return True
            if not isinstance(stmt, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)) and \
                    any(cls._exits(b) for b in cls._blocks(stmt)):
                return True
        return False

    def block(self, stmts, ranked):
        """Walk a block that runs on some ranks only if ``ranked``; return whether its end is
        reached on some ranks only."""
        for stmt in stmts:
            self._taint(stmt)
            if isinstance(stmt, ast.Assert):
                if ranked or any(self._rank_valued(n) for n in ast.walk(stmt.test)
                                 if isinstance(n, (ast.Compare, ast.Name))):
                    self._report(stmt, "assert" + ("" if ranked else " of a rank-dependent expression"))
                continue
            if ranked:
                for expr in self._expressions(stmt):
                    for n in ast.walk(expr):
                        if isinstance(n, ast.Call) and _is_assertion(n, self.asserting):
                            self._report(n, f"{_call_name(n)}()")
            if isinstance(stmt, ast.If):
                inner = ranked or self.rank_dependent(stmt.test)
                ends = [self.block(b, inner) for b in (stmt.body, stmt.orelse)]
                if inner and not ranked and (self._exits(stmt.body) or self._exits(stmt.orelse)):
                    ranked = True          # what follows runs on the ranks that did not leave
                elif not inner and any(ends):
                    ranked = True
            else:
                nested = isinstance(stmt, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef))
                for b in self._blocks(stmt):
                    if self.block(b, ranked) and not nested:
                        ranked = True
        return ranked


def violations(source, filename="<test>", helpers=False):
    """``(line, function, what)`` of every assertion an ``mpi`` test of ``source`` makes on some
    ranks only, and of every ``parallel`` or ``mpi_only`` test not marked ``mpi``.  With
    ``helpers``, every function of ``source`` is held to the rule of an ``mpi`` test."""
    tree = ast.parse(source, filename)
    functions = _functions(tree)
    asserting = _asserting_functions(functions)
    module_mpi = helpers or _module_marked(tree, "mpi")
    tests = [f for f in tree.body if isinstance(f, (ast.FunctionDef, ast.AsyncFunctionDef))
             and (helpers or f.name.startswith("test"))]
    tests += [m for c in tree.body if isinstance(c, ast.ClassDef) for m in c.body
              if isinstance(m, ast.FunctionDef) and m.name.startswith("test")]
    found, seen = [], set()
    for test in tests:
        mpi = module_mpi or any(_is_mark(d, "mpi") for d in test.decorator_list)
        for name in ("parallel", "mpi_only"):
            if (_module_marked(tree, name) or any(_is_mark(d, name) for d in test.decorator_list)) and not mpi:
                found.append((test.lineno, test.name, f"marked {name} but not mpi"))
        if not mpi:
            continue
        # the test and every helper of the file it calls, directly or through another helper
        todo, reach = [test], []
        while todo:
            f = todo.pop()
            if f.name in seen and f is not test:
                continue
            seen.add(f.name)
            reach.append(f)
            todo += [functions[_call_name(n)] for n in ast.walk(f) if isinstance(n, ast.Call)
                     and _call_name(n) in functions and _call_name(n) not in seen]
        for f in reach:
            walk = _RankWalk(asserting)
            walk.block(f.body, False)
            found += [(line, f.name, what) for line, what in walk.found]
    return sorted(set(found))


def _test_files():
    return sorted(p for p in TESTS.rglob("*.py") if p.name.startswith("test_") or p.name == "sph_helpers.py")


@pytest.mark.parametrize("path", _test_files(), ids=lambda p: str(p.relative_to(TESTS)))
def test_mpi_tests_assert_collectively(path):
    bad = violations(path.read_text(), str(path), helpers=path.name == "sph_helpers.py")
    assert not bad, "\n".join(f"{path.relative_to(TESTS)}:{line}: {name}: {what} on some ranks only "
                              "(use collective_assert)" for line, name, what in bad)


# Each pattern the rule catches, as the suite once had it, and its collective form.
CAUGHT = {
    "rank_if": """
@pytest.mark.mpi
def test_x(comm):
    if comm.rank == 0:
        assert read() == 1
""",
    "get_rank_if_numpy": """
@pytest.mark.mpi
def test_x(comm):
    got = gather_by_id(comm, ids, u)
    if comm.Get_rank() == 0:
        np.testing.assert_allclose(got[1], ref)
""",
    "early_return": """
@pytest.mark.mpi
def test_x(comm, mpi_tmp_path):
    out = run(comm)
    if comm.rank != 0:
        return
    assert out.exists()
""",
    "early_return_of_a_condition": """
@pytest.mark.mpi
def test_x(comm, out):
    tool = which("pvpython")
    if tool is None or comm.rank != 0:
        return
    run(tool)
    assert (out / "a.png").exists()
""",
    "rank_if_with": """
@pytest.mark.mpi
def test_x(comm, out):
    if comm.rank == 0:
        with open(out / "summary.json") as f:
            assert json.load(f)["error"] is None
    comm.Barrier()
""",
    "module_mark_and_name": """
pytestmark = pytest.mark.mpi
def test_x(comm):
    rank = comm.Get_rank()
    if rank == 0:
        assert len(files()) == 2
""",
    "helper_under_rank_if": """
def _check(out):
    assert (out / "a").exists()
@pytest.mark.mpi
def test_x(comm, out):
    if comm.rank == 0:
        _check(out)
""",
    "rank_if_in_helper": """
def _check(comm, out):
    if comm.rank == 0:
        assert (out / "a").exists()
@pytest.mark.mpi
def test_x(comm, out):
    _check(comm, out)
""",
    "rooted_gather": """
@pytest.mark.mpi
def test_x(comm):
    world = comm.gather(x, root=0)
    if world is not None:
        assert sum(world) == 3
""",
    "raises_on_root": """
@pytest.mark.mpi
def test_x(comm):
    if comm.rank == 0:
        with pytest.raises(ValueError):
            f()
""",
    "bcast_then_rank_if": """
@pytest.mark.mpi
def test_x(comm):
    path = comm.bcast(make() if comm.rank == 0 else None)
    if comm.rank == 0:
        assert path.exists()
""",
    "assert_of_rank": """
@pytest.mark.mpi
def test_x(comm):
    assert comm.rank != 0 or ok
""",
    "in_a_loop": """
@pytest.mark.mpi
def test_x(comm):
    for name in names:
        if comm.rank == 0:
            assert name in read()
""",
    "parallel_without_mpi": """
@pytest.mark.parallel
def test_x(comm):
    pass
""",
    "mpi_only_without_mpi": """
pytestmark = pytest.mark.mpi_only
def test_x(comm):
    pass
""",
}

ALLOWED = {
    "collective": """
@pytest.mark.mpi
def test_x(comm):
    ok = None
    if comm.rank == 0:
        ok = read() == 1
    collective_assert(comm, ok)
    collective_assert(comm, comm.rank != 0 or ok)
""",
    "every_rank": """
@pytest.mark.mpi
def test_x(comm):
    path = comm.bcast(make() if comm.rank == 0 else None)
    assert path.exists()
    world = comm.allgather(x)
    assert sum(world) == 3
    np.testing.assert_allclose(world, [1, 2])
""",
    "not_mpi": """
def test_x(comm):
    if comm.rank == 0:
        assert read() == 1
""",
    "helper_not_called": """
def _check(comm):
    if comm.rank == 0:
        assert True
@pytest.mark.mpi
@pytest.mark.parallel
def test_x(comm):
    collective_assert(comm, True)
""",
}


def test_the_shared_helpers_are_held_to_the_rule():
    helper = """
def gather_and_check(comm, x):
    world = comm.gather(x, root=0)
    if comm.Get_rank() == 0:
        assert sum(world) > 0
"""
    assert violations(helper, helpers=True) and not violations(helper)


@pytest.mark.parametrize("name", sorted(CAUGHT))
def test_the_rule_catches(name):
    assert violations(CAUGHT[name]), name


@pytest.mark.parametrize("name", sorted(ALLOWED))
def test_the_rule_allows(name):
    assert violations(ALLOWED[name]) == [], name


if __name__ == "__main__":
    for p in _test_files():
        for line, name, what in violations(p.read_text(), str(p), helpers=p.name == "sph_helpers.py"):
            print(f"{p.relative_to(TESTS)}:{line}: {name}: {what}")
