"""Boundary treatments and conditions (the package; its modules are being split out of links.py)."""

from .links import (COMPACT6_SITES, MLS_RADIUS, REGISTRY, Conditions, Links, boundary_links, build_images,
                    compact6_links, gather_layer, is_symmetric, layers, mirrors, mls_coefficients, names, on_wall,
                    pin, static_count, static_particles, wall_geometry)
