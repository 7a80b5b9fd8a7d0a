"""The rows' stability measures (sphpoisson/assembly/stability.py) on matrices whose measures are
known by construction, whole rows against the upper triangle of the same symmetric matrix."""

import numpy as np
import pytest
import scipy.sparse as sp
from mpi4py import MPI

from sphpoisson.assembly.stability import row_stability
from sph_helpers import collective_assert


def _rows(A, lo, hi):
    """CSR rows ``[lo, hi)`` of the global matrix ``A`` (global columns)."""
    block = sp.csr_matrix(A)[lo:hi]
    block.sort_indices()
    return block.indptr.astype(np.int64), block.indices.astype(np.int32), block.data.copy()


def _my_rows(comm, n):
    lo = n * comm.Get_rank() // comm.Get_size()
    return lo, n * (comm.Get_rank() + 1) // comm.Get_size()


def test_the_dirichlet_laplacian_is_an_m_matrix():
    """tridiag(-1, 2, -1): no wrong sign, every row dominant (interior rows exactly: d/q = 1)."""
    n = 12
    A = sp.diags([-np.ones(n - 1), 2 * np.ones(n), -np.ones(n - 1)], [-1, 0, 1])
    st = row_stability(MPI.COMM_SELF, *_rows(A, 0, n), 0)
    assert st == {"rows": n, "sign_pattern": {"rows": 0, "worst": 0.0}, "dominance": {"rows_lost": 0, "worst": 1.0},
                  "diagonal": {"nonpositive": 0, "tiny": 0}}


def test_broken_rows_are_counted_with_their_worst_ratios():
    A = np.array([[4.0, -1.0, 0.5, 0.0],      # one wrong sign: p/q = 0.5/1.5, dominant (4 > 1.5)
                  [-1.0, 1.0, -1.0, 0.0],     # not dominant: d/q = 0.5
                  [0.0, 2.0, -1.0, -1.0],     # negative diagonal, wrong sign 2 of 3
                  [0.0, 0.0, -1.0, 1e-4]])    # tiny diagonal: 1e-4 of its off-diagonal magnitude
    st = row_stability(MPI.COMM_SELF, *_rows(A, 0, 4), 0)
    assert st["sign_pattern"] == {"rows": 2, "worst": pytest.approx(2 / 3)}
    assert st["dominance"]["rows_lost"] == 3 and st["dominance"]["worst"] == pytest.approx(-1 / 3)
    assert st["diagonal"] == {"nonpositive": 1, "tiny": 1}


def _same(a, b):
    """Equal counts, and worst ratios equal to rounding (sums taken in another order)."""
    def flat(d):
        return [(k, v) for k, v in sorted(d.items())] if not isinstance(d, dict) else \
            [x for k in sorted(d) for x in (flat(d[k]) if isinstance(d[k], dict) else [(k, d[k])])]
    return all(ka == kb and (va == vb if isinstance(va, int) else np.isclose(va, vb, rtol=1e-12))
               for (ka, va), (kb, vb) in zip(flat(a), flat(b)))


@pytest.mark.mpi
def test_an_upper_triangle_measures_as_its_whole_rows(comm):
    """A symmetric matrix with wrong-signed entries spread over the ranks: the upper triangle's
    mirrored entries, sent to the ranks owning their columns, give the whole rows' measures."""
    n = 40
    rng = np.random.default_rng(3)
    M = sp.random(n, n, density=0.2, random_state=rng, data_rvs=lambda k: rng.uniform(-1, 0.3, k))
    S = (M + M.T).tolil()
    S.setdiag(rng.uniform(-0.2, 3.0, n))
    S = sp.csr_matrix(S)
    lo, hi = _my_rows(comm, n)
    whole = row_stability(comm, *_rows(S, lo, hi), lo)
    upper = row_stability(comm, *_rows(sp.triu(S), lo, hi), lo, upper=True)
    serial = row_stability(MPI.COMM_SELF, *_rows(S, 0, n), 0)
    collective_assert(comm, _same(whole, upper) and _same(whole, serial) and whole["sign_pattern"]["rows"] > 0
                      and whole["diagonal"]["nonpositive"] > 0, f"{whole} {upper} {serial}")


@pytest.mark.parametrize("upper", [False, True])
def test_the_compiled_sums_equal_numpys(upper):
    """The C pass (int32 columns) against the numpy reference (int64 columns), an offset block of
    rows of a random symmetric matrix, whole or as its upper triangle."""
    from sphpoisson.assembly.stability import _row_sums
    rng = np.random.default_rng(5)
    M = sp.random(60, 60, density=0.15, random_state=rng, data_rvs=lambda k: rng.uniform(-1, 0.4, k))
    S = sp.csr_matrix(M + M.T + sp.diags(rng.uniform(-0.5, 3, 60)))
    indptr, indices, data = _rows(sp.triu(S) if upper else S, 20, 45)
    compiled = _row_sums(indptr, indices, data, 20, mirror=upper)
    reference = _row_sums(indptr, indices.astype(np.int64), data, 20, mirror=upper)
    assert all(np.allclose(c, r, rtol=1e-14, atol=0) for c, r in zip(compiled, reference))
