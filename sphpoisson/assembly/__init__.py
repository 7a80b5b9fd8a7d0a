"""The assembly engine: assembly of this rank's Poisson rows in CSR form, vectorised over neighbour pairs.

Row i (an interior particle) of ``lap(u) = f`` with a pair-weight Laplacian
``L u_i = sum_j w_ij (u_j - u_i)`` is scaled by ``-V_i`` so that the matrix is symmetric positive
definite for MCG/MEA (``V_i w_ij = V_j w_ji``):

    A_ii = V_i sum_j w_ij            (all neighbours, boundary ones included)
    A_ij = -V_i w_ij                 (interior neighbours j)
    b_i  = -V_i f_i + V_i sum_{j boundary} w_ij u_j     (known boundary values to the right)

Columns are global unknown numbers, sorted within each row (the canonical CSR that PETSc and
scipy build themselves).

How (one pass over unordered pairs):

1. The held particles are renumbered: interior ones by global unknown number, then the boundary
   ones.  Rows (the owned interior particles) become the contiguous block ``[g_lo, g_hi)``;
   lower-rank halo copies lie below it, higher-rank ones above, boundary particles last.  In
   this numbering "index ``a < b``" means "unknown ``a`` < unknown ``b``".
2. :func:`~sphpoisson.neighbours.unique_pair_chunks` gives every pair ``a < b`` once, in chunks
   of increasing ``a``.  The pair weight is evaluated once per pair (``s = V_a w_ab``; for a
   form that is not symmetric also ``t = V_b w_ba``) and serves both rows ``a`` and ``b``: half
   the kernel work of a row-by-row assembly.
3. The compiled engine counts each row's partners first, so every row gets its exact slots in
   the final arrays; the chunks are scattered straight into them and each row is sorted once at
   the end.  The numpy engine, the reference, collects every pair's entries as COO triplets and
   lets scipy sum them into sorted CSR.

The modules: :mod:`~sphpoisson.assembly.numbering` (the numbering and the pairs of the rows),
:mod:`~sphpoisson.assembly.csr` (the CSR of the rows), :mod:`~sphpoisson.assembly.moments` (the
moment sums of the consistency diagnostics), :mod:`~sphpoisson.assembly.engine` (the numpy and
compiled engines), :mod:`~sphpoisson.assembly.small_entries` (the preconditioner's filtered copy
of the rows).  The engine knows no Laplacian form: its caller gives one
(:func:`sphpoisson.laplacians.assembly_form`).
"""

from .csr import Rows, rows_are_sorted, upper_triangle
from .engine import DEFAULT_CHUNK, ENGINES, assemble_rows
from .moments import RowMoments
from .numbering import Numbering, Sides, number_held, pair_sides, row_pairs
from .small_entries import drop_small_entries, row_diagonal

__all__ = ["DEFAULT_CHUNK", "ENGINES", "Numbering", "RowMoments", "Rows", "Sides", "assemble_rows",
           "drop_small_entries", "number_held", "pair_sides", "row_diagonal", "row_pairs", "rows_are_sorted",
           "upper_triangle"]
