"""The boundary conditions of a case (``boundary.conditions.<part>``), compiled per part.

A part carries a Dirichlet value ``g`` (default ``problem.exact``) or a Neumann value ``q``, the
outward normal derivative (default: that of ``problem.exact``, by automatic differentiation).
A particle outside a box corner takes the condition of the wall it is farthest beyond.
Periodic axes (``boundary.periodic``) have no walls.
"""

import numpy as np


class Conditions:
    """The boundary condition of every part, compiled.  Evaluation is vectorised per part."""

    def __init__(self, case, domain, exact):
        from ..expressions import compile_expression
        table = case["boundary"]["conditions"]
        self.parts = domain.parts
        self.periodic = tuple(case["boundary"]["periodic"])
        self.neumann = np.array([table.get(p, {"type": "dirichlet"})["type"] == "neumann" for p in self.parts])
        self.present = np.array([p in table for p in self.parts])
        self.values = [compile_expression(table[p]["value"], f"boundary.conditions.{p}.value")
                       if p in table and table[p]["value"] else None for p in self.parts]
        self.exact = exact

    @property
    def pure_neumann(self):
        """No Dirichlet part anywhere: the solution is defined up to a constant."""
        return not np.any(self.present & ~self.neumann)

    def _expr(self, p):
        e = self.values[p] or self.exact
        if e is None:
            raise ValueError(f"boundary.conditions.{self.parts[p]}: needs a value (no problem.exact)")
        return e

    def dirichlet(self, part, x):
        """``g`` at points ``x`` on (or extended beyond) the walls ``part``."""
        out = np.zeros(len(x))
        for p in np.unique(part):
            m = part == p
            out[m] = self._expr(p).at(x[m])
        return out

    def flux(self, part, foot, normal):
        """``q = du/dn`` at wall points ``foot`` with outward ``normal``."""
        out = np.zeros(len(foot))
        for p in np.unique(part):
            m = part == p
            if self.values[p] is not None:
                out[m] = self.values[p].at(foot[m])
            else:
                _, grad, _ = self._expr(p).derivatives(foot[m])
                out[m] = np.einsum("na,na->n", grad, normal[m])
        return out
