"""The published schemas: JSON Schemas of the case file and of ``summary.json``, and the case-key
reference, all generated from the code (``scripts/schemas`` writes them to ``docs/schema/`` and
``docs/guide/case-keys.md``).

The case file's schema comes from :data:`sphpoisson.case.SCHEMA`: each key's checker carries the
JSON Schema of the values it accepts, its default is the schema's ``default``, and its meaning is
:data:`KEY_DOCS` below.  The validation that matters stays :func:`sphpoisson.case.resolve` (it
also checks what a JSON Schema cannot say, such as ``domain.box`` having ``domain.dim`` pairs);
the schema is for editors, other tools and the reference.  The summary's schema is declared in
:func:`summary_schema`; every summary the test suite writes is validated against it.
"""

import json
import os

from .writers import WRITERS

DRAFT = "https://json-schema.org/draft/2020-12/schema"

# What each case key means (the case-key reference and the schema's descriptions).
KEY_DOCS = {
    "name": "name of the case (default: the case file's stem); names the default output directory",
    "method": '"sph" solves the SPH system; "fd" the finite-difference reference of the same size on a box',
    "task": '"solve" the Poisson problem, or "operators": evaluate SPH operators on operators.field',
    "domain.dim": "space dimension: 1, 2 or 3",
    "domain.box": "[lo, hi] per axis (default: the unit box; for a mesh, its bounding box)",
    "domain.shape": '"box", "lshape" (2D), "disk" (2D) or "ball" (3D), inscribed in domain.box; or "mesh" (2D, 3D): '
                    "the region the closed surface or polyline of domain.file encloses",
    "domain.file": 'the surface mesh of domain.shape = "mesh": a closed triangle/quad surface (3D) or closed line '
                   "polyline in z = 0 (2D) in any format meshio reads (STL, OBJ, PLY, VTK, Gmsh, ...), relative to the "
                   "case file; boundary parts from its cell array gmsh:physical or part, else one part wall "
                   "(docs/guide/mesh-geometry.md)",
    "particles.n": "lattice cells per axis (one integer: the same on every axis; default 64); dx = side / n",
    "particles.distribution": '"uniform" lattice, "perturbed" (each particle moved by up to eta*dx per axis) '
                              'or "chaotic" (uniformly random)',
    "particles.eta": "largest displacement of a perturbed set, as a fraction of dx (0 <= eta < 0.5)",
    "particles.seed": "random seed; a particle's position depends only on (seed, its id), on any rank count",
    "particles.file": "a scene file of particles (relative to the case file): .vtu, .vtk, .xdmf and every point "
                      "set meshio reads, .pvtu (a run's output), .csv (header row), .npz; needs boundary.method "
                      '= "given" (docs/guide/scenes.md)',
    "particles.volume": "name of the scene file's array of particle volumes (missing: the Shepard estimate 1/sum W)",
    "particles.kind": "name of the scene file's array of kinds: 0 unknown, 1 Dirichlet, 2 Neumann (missing: all 0)",
    "particles.value": "name of the scene file's array of Dirichlet values of kind 1 particles (missing: "
                       "problem.exact)",
    "particles.flux": "name of the scene file's array of outward normal derivatives at kind 2 particles (missing: "
                      "from problem.exact)",
    "particles.normal": "name of the scene file's array of outward normals at kind 2 particles",
    "sph.kernel": "smoothing kernel (sphpoisson info lists them with their support)",
    "sph.h_over_dx": "smoothing length h in units of dx (a scene file: dx = mean of volume^(1/dim)); default 1.3, "
                     "for gmls the h whose support (the search radius) is 2^(1/dim) times the radius of a ball of "
                     "twice the monomials of sph.order (2D, cubic spline: 1.79, 2.59, 3.39 for orders 2, 4, 6; 3D: "
                     "1.34, 1.89, 2.43)",
    "sph.order": "order of the gmls Laplacian: exact for the Laplacian of every polynomial of degree order + 1 "
                 "(only with sph.laplacian = \"gmls\")",
    "sph.h": "absolute smoothing length, instead of sph.h_over_dx (scene files only)",
    "sph.laplacian": "Laplacian form: mcg (Brookshaw), mea (Morris), second_derivative, or a corrected "
                     "form (renormalized, fatehi_manzari, fpm, cspm, inverse_kernel, gmls)",
    "sph.regularization": "MEA's regularisation: r^2 + regularization * h^2 in the denominator",
    "sph.neighbour_search": 'how neighbour pairs are found: "kdtree" (scipy cKDTree), "cells" (a cell list as '
                            'SPH codes use) or "brute" (all pairs, small sets); the pairs are identical',
    "sph.engine": 'who runs the assembly\'s pair loops: "compiled" (C: its own cell-list search, the '
                  'scatter into the rows and the consistency moments) or "numpy" (the reference, searching with '
                  'sph.neighbour_search); kernels and forms are the same numpy functions in both',
    "fd.order": 'order of the finite-difference reference (method = "fd"): 2 (5/7-point), 4 (compact '
                "Mehrstellen), 6 (compact sixth order with its right-hand-side correction)",
    "boundary.neumann": 'closure of Neumann walls: "mls" (quadratic moving least squares links), "compact6" '
                        "(the reference study's sixth-order compact closure, lattice-aligned box walls) or "
                        '"gmls" (a fit of degree sph.order + 1 that honours the flux); default "gmls" with '
                        'sph.laplacian = "gmls", "mls" otherwise',
    "boundary.method": 'boundary particles: "none", "ghost1" (a wall layer), "ghost2" (mirror images), "ghost12" '
                       '(both, as the reference study), "dummy" (layers of fixed particles outside the walls) '
                       'or "given" (those of the scene file, particles.file)',
    "boundary.layers": "layers of boundary particles (0: as many as the kernel support needs)",
    "boundary.periodic": 'periodic axes, e.g. ["x"]: no walls there, shifted images cross the faces',
    "boundary.conditions": 'per boundary part (xmin, xmax, ..., or wall): {type = "dirichlet" | "neumann", '
                           "value = expression}; a value left out comes from problem.exact",
    "problem.exact": "exact solution (Dirichlet data and the error norms; without it no error norms, and every "
                     "boundary part needs a value); an expression, or {field = \"name\"} of a scene file",
    "problem.source": "right-hand side f of lap(u) = f; required by task = \"solve\"; an expression, or "
                      "{field = \"name\"}: a point array of the scene file",
    "solver.rtol": "relative tolerance of the Krylov solve",
    "solver.atol": "absolute tolerance of the Krylov solve (0: none)",
    "solver.max_it": "most Krylov iterations",
    "solver.ksp_type": 'Krylov method; "auto": CG for a symmetric matrix, GMRES otherwise',
    "solver.pc_type": ('preconditioner; "hypre" is BoomerAMG; "auto": BoomerAMG, or for an SPH matrix with rows '
                       'of weak or non-positive diagonal a sparse direct solve (docs/guide/robustness.md)'),
    "solver.pc_drop": ('build the preconditioner from a copy of the matrix without the off-diagonal entries '
                       'smaller than this fraction of their row\'s diagonal (for a symmetric matrix, of the square '
                       'root of the product of the two diagonals, so that the copy stays symmetric for CG; each '
                       'row\'s dropped entries added to its diagonal, so row sums stay); a symmetric matrix is then '
                       'kept as its upper triangle; 0: from the matrix itself; "auto": 0.02 with BoomerAMG for the '
                       'GMRES solves of the corrected Laplacians and for CG in 3D, 0 otherwise; larger values weaken '
                       'the preconditioner (0.05: 35 GMRES iterations instead of 24 at 1024^2; 0.3 did not converge '
                       'on a 20^2 perturbed set)'),
    "solver.pc_matrix": ('the matrix the preconditioner is built from: "matrix" the solve\'s own (or its copy of '
                         'solver.pc_drop), "mcg" the MCG Laplacian of the same particles, neighbours and boundary '
                         'links (a low-order companion of a corrected or gmls matrix, solver.pc_drop then 0); '
                         '"auto": "matrix" (the companion took more iterations wherever it was measured, '
                         'docs/guide/gmls.md)'),
    "solver.petsc": "any PETSc option without its leading '-', under the prefix sph_ (fd_ for method = \"fd\")",
    "operators.field": 'the field the operators are applied to (task = "operators")',
    "operators.apply": "the operators to evaluate (default: all; sphpoisson info lists them)",
    "diagnostics.consistency": "consistency residuals C_i^j and disorder measures of the particle set: true, "
                               "false, or a list of the residuals to report",
    "output.dir": "output directory (default: out/<name>; --out overrides it)",
    **{f"output.{name}": writer.doc for name, writer in WRITERS.items()},
    "output.compression": "compression of the VTU pieces' binary arrays, by VTK's compressors (ParaView reads "
                          "all four; docs/guide/output.md): lz4 (as fast to write as none here, 2.7x smaller), none, "
                          "zlib (4x slower than lz4, 1.6x smaller), lzma (smallest, 12x slower than zlib)",
}


def _fragment(check):
    fragment = getattr(check, "json", None)
    if fragment is None:
        raise ValueError(f"the checker {check!r} carries no JSON Schema (its 'json' attribute)")
    return dict(fragment() if callable(fragment) else fragment)


def case_key_schemas():
    """``{dotted key: JSON Schema of its value}`` with description and default.  Not collective."""
    from .case import SCHEMA
    out = {}
    for key, (default, check) in SCHEMA.items():
        if key not in KEY_DOCS:
            raise ValueError(f"{key}: no description in sphpoisson.schema.KEY_DOCS")
        schema = _fragment(check)
        schema["description"] = KEY_DOCS[key] + (f" ({schema['description']})" if "description" in schema else "")
        if default is not None:
            schema["default"] = default
        out[key] = schema
    return out


def case_schema():
    """The JSON Schema of a case file (TOML read as JSON-like tables).  Not collective."""
    from .case import REQUIRED
    top, tables = {}, {}
    for key, schema in case_key_schemas().items():
        table, _, leaf = key.rpartition(".")
        (tables.setdefault(table, {}) if table else top)[leaf] = schema
    props = dict(top)
    for table, leaves in tables.items():
        props[table] = {"type": "object", "additionalProperties": False, "properties": leaves}
    conditions = []
    for task, keys in sorted(REQUIRED.items()):
        need = {}
        for key in keys:
            table, _, leaf = key.rpartition(".")
            need.setdefault(table, []).append(leaf)
        condition = {"properties": {"task": {"const": task}}}
        if task != "solve":          # the default task
            condition["required"] = ["task"]
        conditions.append({"if": condition, "then": {
            "required": sorted(need), "properties": {t: {"required": sorted(v)} for t, v in need.items()}}})
    return {
        "$schema": DRAFT, "$id": "https://sphpoisson.invalid/schema/case.schema.json",
        "title": "sphpoisson case file", "type": "object", "additionalProperties": False,
        "properties": props,
        "allOf": conditions,      # the keys each task requires
    }


def _object(required=(), **props):
    return {"type": "object", "required": list(required), "properties": props}


_NUMBER = {"type": "number"}
_INT = {"type": "integer"}
_STR = {"type": "string"}
# A measured number: summary.json writes NaN and infinity as null (strict JSON has neither).
_MEASURED = {"type": ["number", "null"], "description": "null when not finite (NaN or infinite)"}
_NORMS = _object(("l2", "linf", "relative"), l2=_MEASURED, linf=_MEASURED, relative={"type": "boolean"})


def summary_schema():
    """The JSON Schema of ``summary.json``.  Not collective.

    Every run has the keys of the interface contract (``n_particles``, ``ranks``, ``timings``
    with ``total``, ``memory``, ``versions``, the resolved ``case`` ...); a solve adds ``ksp`` and
    ``error``, an operator evaluation ``operators``.  Objects may carry more keys than listed.
    """
    ksp = _object(("iterations", "reason", "reason_name", "converged", "ksp_type", "pc_type"),
                  iterations=_INT, reason=_INT, reason_name=_STR, converged={"type": "boolean"},
                  ksp_type=_STR, pc_type=_STR, true_residual_relative=_MEASURED,
                  true_residual_rounding=_MEASURED, residual_norm=_MEASURED,
                  rtol=_NUMBER, petsc_reason_name=_STR, failure={"type": ["string", "null"]},
                  pc_drop={"type": "number", "minimum": 0, "exclusiveMaximum": 1}, pc_nnz=_INT,
                  choice={"type": ["string", "null"],
                          "description": "why solver.pc_type = \"auto\" chose other than BoomerAMG's defaults"},
                  refinements={"type": "integer", "minimum": 0,
                               "description": "solves restarted from their result because its true residual "
                                              "missed the tolerance PETSc reported met"},
                  spectrum={"oneOf": [{"type": "null"}, _object(
                      ("singular_min", "singular_max", "condition", "ritz_real_min", "ritz_real_max"),
                      singular_min=_MEASURED, singular_max=_MEASURED, condition=_MEASURED,
                      ritz_real_min=_MEASURED, ritz_real_max=_MEASURED)],
                      "description": "the Krylov method's estimates of the preconditioned operator's spectrum "
                                     "(null for a method that makes none)"})
    worst = {"type": ["number", "null"], "description": "null where no row has an off-diagonal entry"}
    stability = _object(
        ("rows", "sign_pattern", "dominance", "diagonal"), rows=_INT,
        sign_pattern=_object(("rows", "worst"), rows=_INT, worst=worst),
        dominance=_object(("rows_lost", "worst"), rows_lost=_INT, worst=worst),
        diagonal=_object(("nonpositive", "tiny"), nonpositive=_INT, tiny=_INT))
    stability["description"] = ("the matrix's distance from an M-matrix: rows with positive off-diagonal entries, "
                                "rows not diagonally dominant, non-positive and tiny diagonals "
                                "(sphpoisson/assembly/stability.py)")
    versions = _object(("sphpoisson", "python", "numpy", "scipy", "petsc", "petsc4py", "hypre", "mpi4py", "mpi"),
                       **{k: _STR for k in ("sphpoisson", "python", "numpy", "scipy", "petsc", "petsc4py",
                                            "mpi4py", "mpi")}, hypre={"type": ["string", "null"]})
    timings = {"type": "object", "required": ["total"], "additionalProperties": {"type": "number", "minimum": 0}}
    memory = _object(("peak_rss_bytes_per_rank", "peak_rss_bytes_total", "bytes_per_unknown"),
                     peak_rss_bytes_per_rank={"type": "array", "items": _INT}, peak_rss_bytes_total=_INT,
                     bytes_per_unknown=_NUMBER)
    rms_max = {"type": "object", "additionalProperties": _object(("rms", "max"), rms=_MEASURED, max=_MEASURED)}
    repeated = _object(("solve", "update", "preconditioner", "why", "partition"),
                       solve={"type": "integer", "minimum": 1}, update={"type": "integer", "minimum": 0},
                       preconditioner={"enum": ["built", "kept", "reused", "rebuilt"]}, why=_STR,
                       partition={"enum": ["new", "kept"]})
    repeated["description"] = ("a solve of sphpoisson.Solver: its count, the updates before it, and whether the "
                               "preconditioner and the partition were built for it or kept from earlier")
    per_rank = {"type": "array", "items": {"type": "integer", "minimum": 0}}
    partition = _object(("unknowns_per_rank", "imbalance", "halo_copies", "owned_per_rank", "halo_per_rank",
                         "layer_per_rank"),
                        unknowns_per_rank=per_rank, imbalance={"type": "number", "minimum": 1},
                        halo_copies={"type": "integer", "minimum": 0}, owned_per_rank=per_rank,
                        halo_per_rank=per_rank, layer_per_rank=per_rank)
    partition["description"] = ("what each rank owns and holds for others (an SPH solve): its unknowns (rows) "
                                 "and owned particles, the halo copies it received, the wall-layer and image "
                                 "particles it holds (docs/scaling.md), and the rows' imbalance (max over mean)")
    scene = _object(("file", "size", "mtime_ns", "blake2b"), file=_STR, size=_INT, mtime_ns=_INT,
                    blake2b={"type": "string", "pattern": "^[0-9a-f]{64}$"})
    scene["description"] = ("the scene file read (particles.file): its size and modification time, and the "
                            "BLAKE2b-256 digest of its bytes (a .pvtu: of the digests of the file and its pieces)")
    common = ("name", "method", "task", "ranks", "n_particles", "timings", "memory", "versions", "petsc_options",
              "command", "host", "files", "log", "output_dir", "case")
    schema = _object(
        common,
        name=_STR, method={"enum": ["sph", "fd"]}, task={"enum": ["solve", "operators"]},
        ranks={"type": "integer", "minimum": 1}, n_particles={"type": "integer", "minimum": 0},
        n_boundary_particles={"type": "integer", "minimum": 0}, h=_NUMBER, dx=_NUMBER, nnz=_INT,
        ksp=ksp, error={"oneOf": [_NORMS, {"type": "null"}],
                        "description": "null when the case has no problem.exact (exact_solution false)"},
        exact_solution={"type": "boolean", "description": "whether problem.exact was given (error norms)"},
        operators={"type": "object", "additionalProperties": _NORMS},
        consistency=rms_max, timings=timings, memory=memory, versions=versions,
        petsc_options={"type": "object", "additionalProperties": _STR},
        command={"type": "array", "items": _STR}, host=_STR, files={"type": "array", "items": _STR},
        log=_STR, output_dir=_STR, warnings={"type": "array", "items": _STR}, repeated=repeated,
        stability=stability, scene=scene, partition=partition,
        case={"type": "object", "required": ["name", "method", "task", "domain", "particles", "output"]})
    schema.update({
        "$schema": DRAFT, "$id": "https://sphpoisson.invalid/schema/summary.schema.json",
        "title": "sphpoisson summary.json",
        "allOf": [{"if": {"properties": {"task": {"const": "solve"}}}, "then": {"required": ["ksp", "error"]}},
                  {"if": {"properties": {"task": {"const": "operators"}}}, "then": {"required": ["operators"]}}],
    })
    return schema


def key_reference():
    """The case-key reference as Markdown lines.  Not collective."""
    lines = ["# Case keys", "",
             "Generated from the code by `bash scripts/schemas` (`sphpoisson/schema.py`); the JSON Schema of",
             "a case file is [`schema/case.schema.json`](../schema/case.schema.json), that of `summary.json`",
             "[`schema/summary.schema.json`](../schema/summary.schema.json).", "",
             "| key | values | default | meaning |", "|---|---|---|---|"]
    for key, s in case_key_schemas().items():
        lines.append(f"| `{key}` | {_values(s)} | {_default(s)} | {s['description'].replace('|', '/')} |")
    return lines


def _values(s):
    if "enum" in s:
        return ", ".join(f'"{v}"' for v in s["enum"])
    if "oneOf" in s:
        return " or ".join(_values(x) for x in s["oneOf"])
    kind = s.get("type", "any")
    if kind == "array" and "items" in s:
        return f"array of {_values(s['items'])}"
    bounds = [f"{op} {s[k]}" for k, op in (("minimum", ">="), ("exclusiveMinimum", ">"), ("maximum", "<="),
                                              ("exclusiveMaximum", "<")) if k in s]
    return kind + (f" ({', '.join(bounds)})" if bounds else "")


def _default(s):
    return f"`{json.dumps(s['default'])}`" if "default" in s else "(see meaning)"


def write(directory):
    """Write ``schema/case.schema.json``, ``schema/summary.schema.json`` and
    ``guide/case-keys.md`` under ``directory`` (``docs/``); return the paths.  Not collective."""
    from .output import atomic_write_text
    for folder in ("schema", "guide"):
        os.makedirs(os.path.join(directory, folder), exist_ok=True)
    files = {os.path.join(directory, "schema", "case.schema.json"): json.dumps(case_schema(), indent=2) + "\n",
             os.path.join(directory, "schema", "summary.schema.json"): json.dumps(summary_schema(), indent=2) + "\n",
             os.path.join(directory, "guide", "case-keys.md"): "\n".join(key_reference()) + "\n"}
    for path, text in files.items():
        atomic_write_text(path, text)
    return list(files)
