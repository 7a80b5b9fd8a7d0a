"""The SPH Laplacians: ``L u_i = sum_j w_ij (u_j - u_i)``, one form per ``sph.laplacian`` name.

* :mod:`~sphpoisson.laplacians.registry`: the names and their :class:`LaplacianSpec` (weights,
  symmetry, kind, assembler); every form module registers its forms there when imported;
* :mod:`~sphpoisson.laplacians.pairwise`: the weights from pair data alone (``mcg``, ``mea``,
  ``second_derivative``) and :class:`PairForm`, their assembly form;
* :mod:`~sphpoisson.laplacians.renormalized`: ``renormalized`` (MCG rescaled per row);
* :mod:`~sphpoisson.laplacians.fatehi_manzari`: ``fatehi_manzari`` (exact for quadratics);
* :mod:`~sphpoisson.laplacians.moment_systems`: ``fpm``, ``cspm``, ``inverse_kernel`` (a small
  moment system per row);
* :mod:`~sphpoisson.laplacians.gmls`: ``gmls`` (exact for the Laplacian of every polynomial of
  degree ``sph.order + 1``: order 2, 4 or 6 on any particle set);
* :mod:`~sphpoisson.laplacians.rows`: what the row-dependent forms share (their MCG fallback).

The forms stand on the assembly engine (:mod:`sphpoisson.assembly`: pairs, rows, chunks), which
knows none of them.  A new form is one module here that ends in :func:`register` calls, and one
name in the import line below.
"""

from . import pairwise, renormalized, fatehi_manzari, moment_systems, gmls  # noqa: F401 (they register)
from .pairwise import PairForm
from .registry import REGISTRY, LaplacianSpec, get, is_symmetric, kind, names, register, row_form, weights

__all__ = ["REGISTRY", "LaplacianSpec", "PairForm", "assembly_form", "get", "is_symmetric", "kind", "names",
           "register", "row_form", "weights"]


def assembly_form(name, kernel, h, sph):
    """The form :func:`sphpoisson.assembly.assemble_rows` assembles ``name`` with: the spec's
    assembler, or :class:`PairForm` for a pair form (see :class:`PairForm` for the protocol)."""
    return (get(name).assembler or PairForm)(kernel, h, sph)
