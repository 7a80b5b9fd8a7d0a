"""The kernel moments of the rows (the consistency diagnostics), summed over the assembly's own
pairs."""

import time

import numpy as np

from ..consistency import symmetric_components


class RowMoments:
    """The kernel moments of every row, summed over the assembly's own pairs.

    The sums of :func:`sphpoisson.operators.moments` (``m0 = sum V_j W_ij``, ``m1 = sum V_j W_ij
    x_ji``, ``g0 = sum V_j grad_i W_ij``, ``M = sum V_j grad_i W_ij x_ji^T``) from which the
    consistency residuals come, and the distance to the nearest neighbour (``inf`` for a row
    with none in its support), without a second neighbour search: each pair ``a < b`` adds to
    row ``a`` with ``V_b`` and to row ``b`` with ``V_a``.  ``M = -sum V_j (W'/r) x_ji x_ji^T`` is
    symmetric, so only its distinct components are summed, with ``np.add.at`` on row numbers
    converted to ``intp`` once per pair end (numpy >= 1.25: faster than ``bincount``, which
    allocates and fills an output array per component).
    """

    def __init__(self, num, kernel, h):
        m, d = num.g_hi - num.g_lo, num.x.shape[1]
        self.num, self.kernel, self.h, self.d = num, kernel, h, d
        self.pairs = symmetric_components(d)
        # Rows of components: m0, m1 (d), g0 (d), the distinct components of M.
        self.total = np.zeros((1 + 2 * d + len(self.pairs), m))
        self.by_row = None        # the same sums row by row, (m, components), for the compiled loop
        self.nearest = np.full(m, np.inf)          # distance to the nearest neighbour in the support
        # Equal volumes: one number (Numbering.uniform scans every held volume: once, not per chunk).
        self.v0 = float(num.vol[0]) if num.uniform else None
        self.seconds = 0.0
        self.taken = False          # sums() adds the self term in place: once

    def add(self, a, b, r, engine="numpy"):
        """Add the pairs ``(a, b)`` at distances ``r`` (numbered as in :class:`Numbering`) and
        return ``dW/dr`` of the pairs, which the form's weights of the same pairs take rather than
        evaluate the kernel again; ``engine = "compiled"`` sums them in
        :func:`sphpoisson.compiled.add_moments`."""
        t = time.perf_counter()
        num, g_lo, g_hi, d, total = self.num, self.num.g_lo, self.num.g_hi, self.d, self.total
        w, dw = self.kernel.W_dW(r, self.h)
        q = dw / r                                      # W'/r (r > 0: coincident pairs raised)
        if engine == "compiled":
            from ..compiled import add_moments
            if self.by_row is None:
                self.by_row = np.zeros(total.shape[::-1])
            add_moments(a, b, r, w, q, num.x, num.vol, self.v0 if self.v0 is not None else 0.0,
                        g_lo, g_hi, self.by_row, self.nearest)
            self.seconds += time.perf_counter() - t
            return dw
        x = [num.x[b, k] - num.x[a, k] for k in range(d)]            # x_b - x_a
        for end, other, sign in ((a, b, 1.0), (b, a, -1.0)):         # x_ji = sign (x_b - x_a)
            sel = np.flatnonzero((end >= g_lo) & (end < g_hi))
            if len(sel) == 0:
                continue
            full = len(sel) == len(end)
            row = np.subtract(end if full else end[sel], g_lo, dtype=np.intp)
            np.minimum.at(self.nearest, row, r if full else r[sel])
            vol = self.v0 if self.v0 is not None else num.vol[other if full else other[sel]]
            vw = vol * (w if full else w[sel])
            vq = vol * (q if full else q[sel])
            xs = x if full else [c[sel] for c in x]
            np.add.at(total[0], row, vw)
            for k in range(d):
                np.add.at(total[1 + k], row, sign * vw * xs[k])
                np.add.at(total[1 + d + k], row, -sign * vq * xs[k])       # grad_i W = -(W'/r) x_ji
            for c, (k, l) in enumerate(self.pairs):
                np.add.at(total[1 + 2 * d + c], row, -vq * xs[k] * xs[l])
        self.seconds += time.perf_counter() - t
        return dw

    def sums(self):
        """The sums as :func:`sphpoisson.operators.moments` gives them, the self term included,
        but for ``M``: its distinct components ``M_upper`` (rows, ``len(pairs)``, in the order of
        :func:`~sphpoisson.consistency.symmetric_components`), from which :func:`sphpoisson.consistency.residuals` takes ``C_1^1``.

        Call once: the self term is added to the accumulated ``m0`` in place, and ``m1``, ``g0``
        and ``M_upper`` are views of the accumulator, not copies of it (the sums are taken at the
        memory peak of the assembly, and a copy of them was 72 bytes a row more in 2D, 128 in 3D).
        """
        if self.taken:               # pragma: no cover - internal invariant
            raise RuntimeError("RowMoments.sums: the sums were already taken (their m0 holds the self term)")
        self.taken = True
        num, d = self.num, self.d
        # The compiled loop sums into by_row alone (total stays zero, its pages never touched).
        total = self.by_row.T if self.by_row is not None else self.total
        vol = num.vol[num.g_lo:num.g_hi]
        m0 = total[0]
        m0 += vol * float(self.kernel.W(np.zeros(1), self.h)[0])
        return {"m0": m0, "m1": total[1:1 + d].T, "g0": total[1 + d:1 + 2 * d].T,
                "M_upper": total[1 + 2 * d:].T, "nearest": self.nearest}
