"""Shared fixtures.

Tests marked ``mpi`` run twice in CI: serially (size 1) and under ``mpirun -n 2`` (see
scripts/test).  They must pass at any communicator size and only use collective assertions.
Tests marked ``parallel`` as well mean something on two ranks or more only (they compare a
run on every rank with one on rank 0 alone); tests marked ``mpi_only`` show on one rank nothing
their run on several does not, at a cost the suite pays once (every shipped case and study, the
shipped studies' orders).  Both are skipped on a communicator of size 1.

The tree mirrors the package: tests of ``sphpoisson/<subpackage>/`` live in
``tests/<subpackage>/``, tests of top-level modules, the command line and the scripts in
``tests/``.  There is no ``__init__.py``: pytest's default ("prepend") import mode puts this
folder on ``sys.path`` when it loads this file, so ``conftest`` and ``sph_helpers`` import from
every subfolder, and each test file's basename must be unique in the tree.
"""

import gc
import os
import sys

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

# The environment before MPI starts in this process: once mpi4py initialises (as a singleton),
# Open MPI adds OMPI_*/PMIX_* variables that make an mpirun started from a test fail.
CLEAN_ENV = dict(os.environ)


def subprocess_env(abort_grace=False, **extra):
    """Environment for commands (mpirun ...) that tests start.

    Once a rank exits non-zero, mpirun ends the job and waits ``odls_base_sigkill_timeout``
    (1 s) between SIGTERM and SIGKILL, even when every rank has already left: of a command that
    fails on bad input, that wait is most of the time.  The tests skip it unless they are about
    what ranks do in that grace (``abort_grace=True``: the signal trials); a failing command's
    ranks settle (``cli._settle``) before any of them exits, so nothing else needs it.
    """
    env = dict(CLEAN_ENV)
    env.pop("SPHPOISSON_DEBUG", None)
    if not abort_grace:
        env["OMPI_MCA_odls_base_sigkill_timeout"] = "0"
    env.update(extra)
    return env


def _world():
    from mpi4py import MPI
    return MPI.COMM_WORLD


@pytest.fixture
def comm():
    """The world communicator; PETSc objects are flushed collectively after the test."""
    c = _world()
    yield c
    gc.collect()
    try:
        from petsc4py import PETSc
        PETSc.garbage_cleanup()
    except ImportError:
        pass
    c.Barrier()


@pytest.fixture
def mpi_tmp_path(tmp_path, comm):
    """A temporary directory shared by all ranks (rank 0's ``tmp_path``)."""
    import pathlib
    return pathlib.Path(comm.bcast(str(tmp_path), root=0))


def pytest_configure(config):
    # Only rank 0 reports under mpirun; the others stay quiet but still fail the run on error.
    if os.environ.get("OMPI_COMM_WORLD_RANK", "0") != "0":
        sys.stdout = open(os.devnull, "w")


SKIPPED_ON_ONE_RANK = {"parallel": "parallel: compares several ranks with one; the mpi pass runs it",
                       "mpi_only": "mpi_only: the mpi pass (scripts/test) runs it"}


def pytest_collection_modifyitems(config, items):
    marked = [(item, name) for item in items for name in SKIPPED_ON_ONE_RANK if item.get_closest_marker(name)]
    if marked and _world().Get_size() == 1:
        for item, name in marked:
            item.add_marker(pytest.mark.skip(reason=SKIPPED_ON_ONE_RANK[name]))


def pytest_sessionfinish(session, exitstatus):
    """Validate every ``summary.json`` the session wrote (under pytest's temporary directories)
    against the shipped schema; an invalid one fails the run."""
    import glob
    import json
    try:
        import jsonschema
        base = session.config._tmp_path_factory.getbasetemp()
    except (ImportError, AttributeError, OSError):
        return
    with open(os.path.join(ROOT, "docs", "schema", "summary.schema.json")) as f:
        validator = jsonschema.Draft202012Validator(json.load(f))
    bad, count = [], 0
    for path in glob.glob(os.path.join(str(base), "**", "summary.json"), recursive=True):
        try:
            with open(path) as f:
                summary = json.load(f)
        except (OSError, ValueError):
            continue          # a test that corrupts a summary on purpose
        if not isinstance(summary, dict) or not {"n_particles", "ranks", "timings"} & set(summary):
            continue          # a stand-in file of a test of the output directory, not a run's
        count += 1
        errors = sorted(validator.iter_errors(summary), key=lambda e: list(e.path))
        if errors:
            bad.append(f"{path}: {errors[0].message} at {'/'.join(map(str, errors[0].path))}")
    reporter = session.config.pluginmanager.get_plugin("terminalreporter")
    if reporter is not None and os.environ.get("OMPI_COMM_WORLD_RANK", "0") == "0":
        reporter.write_line(f"summary.json files validated against docs/schema/summary.schema.json: {count}, "
                            f"invalid: {len(bad)}")
    if bad:
        for line in bad[:20]:
            print("invalid summary:", line, file=sys.stderr)
        session.exitstatus = 1
