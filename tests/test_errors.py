"""One error across the ranks (sphpoisson/errors.py): agree, agreed, guarded, tally."""

import pytest
from mpi4py import MPI

from sph_helpers import collective_assert
from sphpoisson.errors import CaseError, agree, agreed, guarded, tally


def _every_rank(comm, ok):
    """Whether ``ok`` holds on every rank (the same answer on each)."""
    return comm.allreduce(bool(ok), op=MPI.LAND)


def _raised(fn, exc_type):
    """The message of the ``exc_type`` that ``fn()`` raises, else None."""
    try:
        fn()
    except exc_type as exc:
        return str(exc)
    return None


@pytest.mark.mpi
def test_an_error_on_the_upper_ranks_is_the_lowest_failed_ranks_error_on_every_rank(comm):
    rank, size = comm.Get_rank(), comm.Get_size()
    first_failed = size // 2                 # rank 0 alone fails on one rank; the upper half on more

    def body():
        with agreed(comm):
            if rank >= first_failed:
                raise ValueError(f"bad value on rank {rank}")

    message = _raised(body, CaseError)
    ok = message == f"bad value on rank {first_failed}"
    collective_assert(comm, _every_rank(comm, ok), f"rank {rank} saw {message!r}")


@pytest.mark.mpi
def test_agree_with_what_names_every_failed_rank(comm):
    rank, size = comm.Get_rank(), comm.Get_size()
    error = OSError(f"disk {rank} full") if rank % 2 == size % 2 or size == 1 else None
    message = _raised(lambda: agree(comm, error, "writing the pieces", RuntimeError), RuntimeError)
    failed = [r for r in range(size) if r % 2 == size % 2 or size == 1]
    want = "writing the pieces failed on " + "; ".join(f"rank {r}: OSError: disk {r} full" for r in failed)
    collective_assert(comm, _every_rank(comm, message == want), f"rank {rank} saw {message!r}")


@pytest.mark.mpi
def test_no_rank_failing_raises_nothing_and_returns_each_ranks_value(comm):
    rank = comm.Get_rank()
    got = guarded(comm, lambda: rank * 10)
    agree(comm, None)
    with agreed(comm):
        pass
    collective_assert(comm, _every_rank(comm, got == rank * 10), "guarded lost the body's value")


@pytest.mark.mpi
def test_tally_sums_the_counts_and_takes_the_lowest_counting_ranks_example(comm):
    rank, size = comm.Get_rank(), comm.Get_size()
    counting = rank == size - 1 or rank == size // 2
    total, first = tally(comm, rank + 1 if counting else 0, f"row {rank}" if counting else None)
    ranks = sorted({size - 1, size // 2})
    ok = total == sum(r + 1 for r in ranks) and first == f"row {ranks[0]}"
    collective_assert(comm, _every_rank(comm, ok), f"rank {rank}: tally gave {total}, {first!r}")
    none = tally(comm, 0, "ignored")
    collective_assert(comm, _every_rank(comm, none == (0, None)), f"rank {rank}: empty tally gave {none}")


def test_an_exception_not_caught_is_left_to_its_own_rank():
    """Only ``catch`` is agreed on: anything else propagates on its rank alone (serial: the
    command line ends the job on such an error, :func:`sphpoisson.cli.main`)."""
    with pytest.raises(KeyError):
        with agreed(MPI.COMM_SELF, catch=CaseError):
            raise KeyError("internal")
