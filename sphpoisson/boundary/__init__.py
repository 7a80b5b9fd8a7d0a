"""Boundary treatments and conditions (the package; the treatments are still in links.py)."""

from .conditions import Conditions
from .images import build_images, gather_layer, wall_geometry
from .links import (COMPACT6_SITES, MLS_RADIUS, REGISTRY, Links, boundary_links, compact6_links, is_symmetric, layers,
                    mirrors, mls_coefficients, names, on_wall, pin, static_count, static_particles)
