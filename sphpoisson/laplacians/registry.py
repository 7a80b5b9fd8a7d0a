"""The registry of Laplacian forms: ``sph.laplacian`` names to their :class:`LaplacianSpec`.

Each form module of :mod:`sphpoisson.laplacians` registers its forms here with :func:`register`
when it is imported; nothing here knows a form.  The pipeline, the operators and the boundary
rows ask the spec (its assembly form, its symmetry, its family), never a form's name.
"""

from dataclasses import dataclass
from typing import Callable, Optional

from ..registry import Registry

#: The families of forms: weights from pair data alone, MCG rescaled per row, per-row tensors.
KINDS = ("pair", "renormalized", "corrected")


@dataclass(frozen=True)
class LaplacianSpec:
    """One Laplacian form.

    Attributes
    ----------
    name : str
        Its ``sph.laplacian`` name.
    weights : callable
        ``weights(kernel, r, h, vol_j, params)``: the pair weights ``w_ij`` (vectorised over
        pairs).  For a row-dependent form (``kind != "pair"``), the MCG weights its singular rows
        fall back to, and those the operators' pair stream uses for it.
    symmetric : bool
        True if ``-V_i L`` is symmetric positive definite (CG applies).
    doc : str
        One line for ``sphpoisson info`` and the docs.
    kind : {"pair", "renormalized", "corrected"}
        ``"corrected"`` forms have per-row tensors: their assembly form has ``coupling_weights``
        (the weights of linked boundary particles) and ``apply`` (the whole-set operator).
    assembler : type, optional
        The assembly form's class, ``assembler(kernel, h, sph)``, with ``symmetric``,
        ``prepare(num, pairs, chunk)`` and ``weights(num, a, b, r, dW=None)``
        (:func:`sphpoisson.assembly.assemble_rows`); None for a pair form, which
        :class:`~sphpoisson.laplacians.pairwise.PairForm` assembles from ``weights``.
    amg : tuple, optional
        The BoomerAMG defaults of the form's solves (a table of :mod:`sphpoisson.solver.options`);
        None: the pipeline's rule by kind, symmetry and set.
    pc_drop : float, optional
        The ``solver.pc_drop`` that ``"auto"`` means for the form; None: the pipeline's rule.
    """

    name: str
    weights: Callable
    symmetric: bool
    doc: str
    kind: str = "pair"
    assembler: Optional[type] = None
    amg: Optional[tuple] = None
    pc_drop: Optional[float] = None

    def __post_init__(self):
        if self.kind not in KINDS:
            raise ValueError(f"Laplacian form {self.name!r}: kind must be one of {', '.join(KINDS)}")
        if self.kind != "pair" and self.assembler is None:
            raise ValueError(f"Laplacian form {self.name!r}: a {self.kind} form needs its assembler")


REGISTRY = Registry("Laplacian form", key="sph.laplacian")


def register(name, weights, symmetric, doc, kind="pair", assembler=None, amg=None, pc_drop=None):
    """Add the form ``name`` and return its :class:`LaplacianSpec` (see there for the fields)."""
    return REGISTRY.register(name, LaplacianSpec(name, weights, symmetric, doc, kind, assembler, amg, pc_drop))


def get(name):
    """The :class:`LaplacianSpec` of ``name``."""
    return REGISTRY.get(name)


def row_form(name):
    """The assembly form class (``prepare``/``weights``, :mod:`sphpoisson.assembly`) of a
    row-dependent Laplacian ``name``."""
    return get(name).assembler


def kind(name):
    """``"pair"`` (weights from pair data alone), ``"renormalized"`` or ``"corrected"``."""
    return get(name).kind


def names():
    """Names of the available Laplacian forms."""
    return sorted(REGISTRY)


def weights(name, kernel, r, h, vol_j, params):
    """Pair weights ``w_ij`` of the Laplacian ``name`` (vectorised over pairs)."""
    return get(name).weights(kernel, r, h, vol_j, params)


def is_symmetric(name):
    """True if ``-V_i L`` is symmetric positive definite for this form (CG applies)."""
    return get(name).symmetric
