"""Boundary treatments and conditions: which boundary particles a case builds and what they carry.

One module per concept:

* :mod:`.registry` - the :class:`Treatment` protocol, its ``REGISTRY`` and the case-level
  questions the pipeline asks of a case's treatment (``layers``, ``static_particles``, ...).
* :mod:`.treatments` - the treatments of ``boundary.method`` (``none``, ``ghost1``, ``ghost2``,
  ``ghost12``, ``dummy``, ``given``), each a class followed by its ``register(...)`` line.
* :mod:`.conditions` - :class:`Conditions`, the compiled ``boundary.conditions.<part>``.
* :mod:`.links` - :class:`Links` (every held particle's value as an affine function of the
  unknowns), the Dirichlet and Neumann links (quadratic MLS, the ``compact6`` closure).
* :mod:`.images` - the layer near the walls a rank's particles reach, the type II mirror images
  and the periodic images built from it, and the walls without the periodic faces.
* :mod:`.rows` - the substitution of the links into the assembled rows.

The names callers use are re-exported here: ``from sphpoisson import boundary`` then
``boundary.Conditions``, ``boundary.names()``, ...
"""

from .conditions import Conditions
from .images import build_images, gather_layer, near_layer, wall_geometry
from .links import (COMPACT6_SITES, MLS_RADIUS, Links, boundary_links, compact6_links, gmls_neumann_links,
                    mls_coefficients)
from .registry import (REGISTRY, Treatment, get, has_neumann, is_symmetric, layers, names, pin, register, static_count,
                       static_particles, treatment)
from . import treatments  # noqa: F401  (registers the treatments)

__all__ = ["COMPACT6_SITES", "MLS_RADIUS", "REGISTRY", "Conditions", "Links", "Treatment", "boundary_links",
           "build_images", "compact6_links", "gather_layer", "get", "near_layer", "has_neumann", "is_symmetric", "layers",
           "gmls_neumann_links", "mls_coefficients", "names", "pin", "register", "static_count", "static_particles", "treatment",
           "wall_geometry"]
