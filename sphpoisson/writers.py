"""The output formats of a run: one :class:`Writer` per format, each switched on by its own case
key ``output.<name>`` (a boolean).

A writer puts the run's particle fields into the run's staging directory (the pipeline renames
it into place once every file is complete, :func:`sphpoisson.output.staged_output`) and names the
files it wrote for the summary; its reader gives the fields back, which is the round trip
``tests/test_writers.py`` runs for every registered format.  A new format is one write function,
one read function and one :func:`register_writer` line here: the case key, its default and its
description in the schema (docs/guide/case-keys.md, ``bash scripts/schemas``) come from the entry.

This module imports no writer's library: the functions import theirs when they run, so that
validating a case stays light.
"""

import os
from dataclasses import dataclass
from typing import Callable

from .registry import Registry


@dataclass(frozen=True)
class Writer:
    """One output format.

    Attributes
    ----------
    name : str
        Its case key is ``output.<name>``.
    write : callable
        ``write(comm, directory, final_dir, case, points, arrays) -> list of str``: write this
        rank's particles (``points`` (n, dim), ``arrays`` name -> (n,) or (n, 3) array) into
        ``directory``; return the names of the files and folders written, relative to it.
        Collective; ``final_dir`` is where ``directory`` ends up.
    read : callable
        ``read(directory) -> (points, arrays)``: every rank's particles as written, in rank
        order (points padded to 3 components).  Not collective.
    default : bool
        Whether a case writes it unless told otherwise.
    doc : str
        The description of ``output.<name>``.
    """

    name: str
    write: Callable
    read: Callable
    default: bool
    doc: str


WRITERS = Registry("output format")


def register_writer(name, write, read, doc, default=True):
    """Add the output format ``name`` (see :class:`Writer`) and return its entry."""
    return WRITERS.register(name, Writer(name, write, read, default, doc))


def enabled(case):
    """The writers a case switches on, in registry order."""
    return [w for name, w in WRITERS.items() if case["output"][name]]


# --- VTU: one piece per rank, the .pvtu/.pvd indices, the ParaView state ------------------------

def _write_vtu(comm, directory, final_dir, case, points, arrays):
    from . import output
    output.write_pvtu(comm, str(directory), "solution", points, arrays, compression=case["output"]["compression"])
    files = ["solution.pvtu", "solution.pvd", "solution/"]
    if "u" in arrays:      # every solve; the error panel only where there is an error array
        if comm.Get_rank() == 0:
            output.write_paraview_state(os.path.join(str(directory), "view.py"), final_dir, case["domain"]["dim"],
                                        [a for a in ("u", "error") if a in arrays])
        files.append("view.py")
    return files


def _read_vtu(directory):
    from .output import read_pvtu
    return read_pvtu(os.path.join(str(directory), "solution.pvtu"))


register_writer("vtu", _write_vtu, _read_vtu,
                "write the particle fields (solution.pvd/.pvtu/pieces); false writes summary.json and run.log only")
