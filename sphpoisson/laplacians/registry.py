"""The registry of Laplacian forms: ``sph.laplacian`` names to their entries.

Each form module of :mod:`sphpoisson.laplacians` registers its forms here with :func:`register`
when it is imported; nothing here knows a form.  An entry is a dict:

* ``weights(kernel, r, h, vol_j, params)``: the pair weights ``w_ij`` (vectorised over pairs); for
  a row-dependent form, the MCG fallback of its singular rows;
* ``symmetric``: True if ``-V_i L`` is symmetric positive definite (CG applies);
* ``kind``: ``"pair"`` (weights from pair data alone), ``"renormalized"`` or ``"corrected"``;
* ``form``: for a corrected form, its assembly class (``prepare``/``weights``/``coupling_weights``);
* ``doc``: one line for ``sphpoisson list`` and the docs.
"""

REGISTRY = {}


def register(name, weights, symmetric, doc, kind="pair", form=None):
    """Add the form ``name`` (see the module docstring for the fields)."""
    if name in REGISTRY:
        raise ValueError(f"Laplacian form {name!r} is registered twice")
    entry = {"weights": weights, "symmetric": symmetric, "doc": doc}
    if kind != "pair":
        entry["kind"] = kind
    if form is not None:
        entry["form"] = form
    REGISTRY[name] = entry


def row_form(name):
    """The assembly form (``prepare``/``weights``, :mod:`sphpoisson.assembly`) of a corrected
    Laplacian ``name``."""
    return REGISTRY[name]["form"]


def kind(name):
    """``"pair"`` (weights from pair data alone), ``"renormalized"`` or ``"corrected"``."""
    return REGISTRY[name].get("kind", "pair")


def names():
    """Names of the available Laplacian forms."""
    return sorted(REGISTRY)


def weights(name, kernel, r, h, vol_j, params):
    """Pair weights ``w_ij`` of the Laplacian ``name`` (vectorised over pairs)."""
    return REGISTRY[name]["weights"](kernel, r, h, vol_j, params)


def is_symmetric(name):
    """True if ``-V_i L`` is symmetric positive definite for this form (CG applies)."""
    return REGISTRY[name]["symmetric"]
