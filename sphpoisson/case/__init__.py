"""Case files: TOML parsing, ``--set`` overrides, defaults and validation.

A case is resolved into a plain nested ``dict`` (JSON-serialisable, written back into
``summary.json``) in which every key of :data:`SCHEMA` is present.  Validation is strict: an
unknown key, a wrong type or an out-of-range value raises :class:`~sphpoisson.errors.CaseError`
whose message starts with the dotted key, so that a user can find the line at once.

Decisions:

* ``particles.n`` may be one integer (the same count on every axis) or one integer per axis.
* ``particles.eta`` is only meaningful with ``distribution = "perturbed"``; a non-zero value with
  another distribution is an error rather than silently ignored.
* ``--set`` values are TOML values; a bare word such as ``mea`` is accepted as the string
  ``"mea"`` for convenience, anything else that is not valid TOML is an error.
* ``output.dir`` defaults to ``out/<name>`` where ``name`` defaults to the case file's stem.
* ``problem.exact`` is optional: without it there are no error norms, and every boundary part
  of a built-in set needs its own value.  ``problem.source`` and ``problem.exact`` may name a
  point array of a scene file (``{field = "f"}``), and only then.
* ``particles.file`` is relative to the case file (to the working directory for a case given
  as a dict) and stored absolute; it goes with ``boundary.method = "given"``, and the keys of
  built-in sets (:data:`BUILT_IN_ONLY`) are refused beside it unless left at their defaults.
* ``domain.file`` (and any file a case names) is relative to the case file's directory, also when
  given by ``--set``; a case given as a table without a file (:func:`resolve`) takes it relative
  to the working directory.  The resolved case holds the absolute path.
* With ``domain.shape = "mesh"``, ``domain.box`` defaults to the mesh's bounding box (see
  :mod:`sphpoisson.geometry.mesh_shape`); a box given must contain the mesh.

The package, one concept per module:

* :mod:`.reading`: TOML parsing, ``--set`` overrides, file paths anchored at the case file;
* :mod:`.values`: the generic checkers of a value (numbers, integers, strings, choices, booleans),
  each carrying the JSON Schema of what it accepts;
* :mod:`.domain_keys`, :mod:`.boundary_keys`, :mod:`.method_keys`: the checkers of the
  ``[domain]`` and ``particles.n`` keys, of ``[boundary]``, and of ``[sph]``, ``[problem]``,
  ``[solver]``, ``[operators]`` and ``[diagnostics]``;
* :mod:`.keys`: :data:`SCHEMA`, every dotted key with its default and checker;
* :mod:`.resolve`: defaults, the checks across keys, :func:`resolve` and :func:`load_case`.

The names other modules use are importable from ``sphpoisson.case`` itself.
"""

from ..errors import CaseError
from .domain_keys import AXES, MAX_CELLS_PER_AXIS, boundary_parts
from .keys import REQUIRED, SCHEMA, TABLES
from .reading import anchor_paths, apply_overrides, parse_override, read_toml
from .resolve import BUILT_IN_ONLY, load_case, resolve

__all__ = ["AXES", "BUILT_IN_ONLY", "CaseError", "MAX_CELLS_PER_AXIS", "REQUIRED", "SCHEMA", "TABLES",
           "anchor_paths", "apply_overrides", "boundary_parts", "load_case", "parse_override", "read_toml",
           "resolve"]
