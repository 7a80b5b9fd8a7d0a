"""The key table of a case file: every dotted key with its default and checker.

``SCHEMA`` maps a dotted key to ``(default, checker)``; a default that depends on other keys is
``None`` and is filled in by :func:`~sphpoisson.case.resolve.resolve`.  The order matters:
``domain.dim`` comes before the keys whose shape depends on it.
"""

from .boundary_keys import _boundary_names, _conditions, _periodic
from .domain_keys import _box, _counts, _mesh_file, _shape
from .method_keys import (_consistency, _expression, _expression_or_field, _kernel_names, _laplacian_names,
                          _operator_list, _petsc_table, _petsc_type, _search_names)
from .values import _boolean, _choice_of_integers, _integer, _number, _number_or, _string
from ..output import COMPRESSION
from ..writers import WRITERS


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
    "sph.laplacian": ("mcg", _string(_laplacian_names)),
    "sph.order": (4, _choice_of_integers((2, 4, 6))),
    "sph.h_over_dx": (None, _number(0.5, 4.0)),
    "sph.h": (None, _number(0.0, lo_open=True)),
    "sph.regularization": (0.01, _number(0.0, 1.0, lo_open=True)),
    "sph.neighbour_search": ("kdtree", _string(_search_names)),
    "sph.engine": ("compiled", _string({"compiled", "numpy"})),
    "fd.order": (2, _choice_of_integers((2, 4, 6))),
    "boundary.method": ("dummy", _string(_boundary_names)),
    "boundary.layers": (0, _integer(0, 64)),
    "boundary.periodic": ([], _periodic),
    "boundary.conditions": ({}, _conditions),
    "boundary.neumann": (None, _string({"mls", "compact6", "gmls"})),
    "problem.exact": (None, _expression_or_field),
    "problem.source": (None, _expression_or_field),
    "solver.rtol": (1e-8, _number(0.0, 1.0, lo_open=True, hi_open=True)),
    "solver.atol": (0.0, _number(0.0)),
    "solver.max_it": (10000, _integer(1, 10**7)),
    "solver.ksp_type": ("auto", _petsc_type("ksp")),
    "solver.pc_type": ("auto", _petsc_type("pc")),
    "solver.pc_drop": ("auto", _number_or("auto", 0, 1, hi_open=True)),
    "solver.pc_matrix": ("auto", _string({"auto", "matrix", "mcg"})),
    "solver.petsc": ({}, _petsc_table),
    "operators.field": (None, _expression),
    "operators.apply": (None, _operator_list),
    "diagnostics.consistency": (True, _consistency),
    "output.dir": (None, _string(nonempty=True)),
    **{f"output.{name}": (writer.default, _boolean) for name, writer in WRITERS.items()},   # sphpoisson.writers
    "output.compression": ("lz4", _string(set(COMPRESSION))),
}

REQUIRED = {"solve": ("problem.source",), "operators": ("operators.field",)}
TABLES = sorted({k.rsplit(".", 1)[0] for k in SCHEMA if "." in k})
