"""The package's import graph: no cycle, and no module importing from a higher layer.

The layer order is written once, in the docstring of ``sphpoisson/__init__.py``; this test reads
it there.  The graph is measured from the source (``ast``), top-level and function-local imports
alike: a function-local import is still a dependency, only a later one.

``python tests/test_layers.py`` prints the graph, its cycles and the layer violations.
"""

import ast
import pathlib

import pytest

from sphpoisson.docgen import declared_layers

ROOT = pathlib.Path(__file__).resolve().parent.parent / "sphpoisson"
PACKAGE = "sphpoisson"

# Known cycles and violations still to remove, as
# (importer, imported) edges without the "sphpoisson." prefix.  The tests fail on any cycle or
# violation not listed here, and on an entry that no longer occurs.  Both are empty now: the three
# cycles measured before the moves are gone.
ALLOWED_CYCLE_EDGES = set()
ALLOWED_VIOLATIONS = set()


def modules():
    """``{dotted name without the package prefix: path}`` of every module of the package; the
    root ``__init__`` is left out (it imports nothing when imported: its ``api`` import is lazy,
    and ``__version__`` is a constant the others may read)."""
    out = {}
    for path in sorted(ROOT.rglob("*.py")):
        parts = path.relative_to(ROOT).with_suffix("").parts
        if parts[-1] == "__init__":
            parts = parts[:-1]
        if parts:
            out[".".join(parts)] = path
    return out


def _targets(node, here, is_package, known):
    """The package modules an import statement in module ``here`` refers to."""
    if isinstance(node, ast.Import):
        names = [a.name for a in node.names if a.name.split(".")[0] == PACKAGE]
        candidates = [n.split(".", 1)[1] if "." in n else "" for n in names]
    else:
        if node.level:
            base = here.split(".") if here else []
            if not is_package:
                base = base[:-1]
            base = base[:len(base) - (node.level - 1)]
            module = ".".join(base + ([node.module] if node.module else []))
        elif node.module and node.module.split(".")[0] == PACKAGE:
            module = node.module.split(".", 1)[1] if "." in node.module else ""
        else:
            return set()
        candidates = [f"{module}.{a.name}".lstrip(".") for a in node.names] + [module]
    out = set()
    for name in candidates:
        while name and name not in known:
            name = name.rpartition(".")[0]
        # A module's own enclosing packages are not dependencies of it (Python initialises them
        # first whatever it imports).
        if name and name != here and not here.startswith(name + "."):
            out.add(name)
    return out


def import_graph():
    """``{module: set of modules it imports}`` inside the package."""
    known = modules()
    graph = {}
    for name, path in known.items():
        edges = set()
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, (ast.Import, ast.ImportFrom)):
                edges |= _targets(node, name, path.name == "__init__.py", known)
        graph[name] = edges
    return graph


def cycles(graph):
    """The strongly connected components of more than one module (Tarjan), sorted."""
    index, low, stack, on, out = {}, {}, [], set(), []

    def visit(v):
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in sorted(graph[v]):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return sorted(out)


def layer_of(name, layers):
    """Index of the layer that lists ``name`` or the package holding it (longest match)."""
    best, found = -1, None
    for i, (_, members) in enumerate(layers):
        for m in members:
            if (name == m or name.startswith(m + ".")) and len(m) > best:
                best, found = len(m), i
    return found


def violations(graph, layers):
    """Edges from a module to a module of a higher layer."""
    return sorted((a, b) for a, targets in graph.items() for b in targets
                  if layer_of(b, layers) > layer_of(a, layers))


def cycle_edges(graph):
    """The edges that lie inside a cycle."""
    out = set()
    for comp in cycles(graph):
        members = set(comp)
        out |= {(a, b) for a in comp for b in graph[a] if b in members}
    return out


def test_every_module_has_a_layer():
    layers = declared_layers()
    assert len(layers) >= 5
    missing = sorted(n for n in import_graph() if layer_of(n, layers) is None)
    assert not missing, f"modules in no layer of sphpoisson/__init__.py's docstring: {missing}"


def test_no_new_import_cycle():
    edges = cycle_edges(import_graph())
    new = sorted(edges - ALLOWED_CYCLE_EDGES)
    assert not new, f"import cycle(s) through {new}; cycles: {cycles(import_graph())}"
    gone = sorted(ALLOWED_CYCLE_EDGES - edges)
    assert not gone, f"no longer in a cycle, remove from ALLOWED_CYCLE_EDGES: {gone}"


def test_no_lower_layer_imports_a_higher_one():
    found = set(violations(import_graph(), declared_layers()))
    new = sorted(found - ALLOWED_VIOLATIONS)
    assert not new, f"a lower layer imports a higher one: {new}"
    gone = sorted(ALLOWED_VIOLATIONS - found)
    assert not gone, f"no longer a violation, remove from ALLOWED_VIOLATIONS: {gone}"


@pytest.mark.parametrize("here, source, expected", [
    ("x", "from . import a", {"a"}), ("x", "from .a import f", {"a"}),
    ("x", "import sphpoisson.a", {"a"}), ("x", "from sphpoisson.p.c import g", {"p.c"}),
    ("x", "from . import __version__", set()), ("x", "import numpy", set()),
    ("p.x", "from .. import b", {"b"}), ("p.x", "from .c import g", {"p.c"}),
    ("p.x", "from . import c", {"p.c"}), ("p.x", "from . import f", set()),
])
def test_import_resolution(here, source, expected):
    known = {"a": None, "b": None, "p": None, "p.c": None, "p.x": None, "x": None}
    assert _targets(ast.parse(source).body[0], here, False, known) == expected


if __name__ == "__main__":
    graph = import_graph()
    layers = declared_layers()
    for name in sorted(graph):
        print(f"{name} -> {' '.join(sorted(graph[name]))}")
    print("cycles:", cycles(graph))
    print("violations:", violations(graph, layers))
