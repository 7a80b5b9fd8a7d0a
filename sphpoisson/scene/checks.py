"""Checking a scene's arrays: one collective check per property, one message naming the file and the array.

:func:`load` reads (or takes) this rank's rows and returns the validated :class:`Scene`.
Bad files stop every rank with one :class:`~sphpoisson.errors.CaseError` naming the file and the
array: a missing array, points of the wrong dimension, positions that are not finite, coincident
particles, kind values outside 0-2, volumes that are not positive, data that are not finite.
"""

import hashlib
from dataclasses import dataclass, field

import numpy as np
from mpi4py import MPI

from ..errors import CaseError, guarded, tally
from ..particles import DUMMY, INTERIOR, WALL, Particles
from .formats import AXES, read_rows

#: File kind codes, the same numbers as the pipeline's particle kinds.
UNKNOWN, DIRICHLET, NEUMANN = INTERIOR, DUMMY, WALL


def _require(comm, rows, what, bad, detail=None):
    """Stop every rank if ``bad`` (a mask over ``rows``) holds anywhere.  Collective.

    The message: ``particles.file <file>: <what> at <count> particle(s), e.g. row <r><detail>``,
    the example being the first bad row of the file.
    """
    bad = np.asarray(bad, dtype=bool)
    k = int(np.argmax(bad)) if bad.any() else -1
    example = (rows.start + k, detail(k) if detail else "") if k >= 0 else None
    total, first = tally(comm, int(bad.sum()), example)
    if total:
        raise CaseError(f"particles.file {rows.label}: {what} at {total} particle(s), e.g. row {first[0]}"
                        f"{first[1]}")


def _fail(rows, what):
    raise CaseError(f"particles.file {rows.label}: {what}")


def _scalar(rows, name):
    a = rows.arrays[name]
    if a.ndim == 2 and a.shape[1] == 1:
        a = a[:, 0]
    if a.ndim != 1:
        _fail(rows, f"array {name!r}: expected one value per particle, got {a.shape[1]} components")
    return np.asarray(a, dtype=np.float64)


def _present(comm, rows, name):
    """Whether the file has array ``name`` (the same answer on every rank).  Collective."""
    return bool(comm.allreduce(name in rows.arrays, op=MPI.LOR))


def _count(comm, mask):
    return int(comm.allreduce(int(np.count_nonzero(mask))))


def _positions(comm, rows, dim):
    x = rows.x
    if x.ndim != 2 or x.shape[1] < dim:
        got = x.shape[1] if x.ndim == 2 else 1
        guarded(comm, lambda: _fail(rows, f"points: {got} coordinate(s) per particle, domain.dim = {dim} needs "
                                          f"{dim}"))
    _require(comm, rows, "points: not a finite position", ~np.all(np.isfinite(x), axis=1))
    if x.shape[1] > dim:
        _require(comm, rows, f"points: wrong dimension: domain.dim = {dim} but coordinate {AXES[dim]} is not 0",
                 np.any(x[:, dim:] != 0.0, axis=1))
    return np.ascontiguousarray(x[:, :dim])


def _lengths(comm, rows):
    """Stop every rank if an array has not one entry per point.  Collective."""
    names = sorted(set().union(*comm.allgather(set(rows.arrays))))
    for name in names:
        a = rows.arrays.get(name)
        short = a is not None and len(a) != len(rows)
        if comm.allreduce(short, op=MPI.LOR):
            total = comm.allreduce(len(a) if a is not None else 0)
            guarded(comm, lambda: _fail(rows, f"array {name!r}: {total} entries for {rows.n_total} points"))


def _kinds(comm, rows, name):
    if not _present(comm, rows, name):
        return np.zeros(len(rows), np.int8)
    k = guarded(comm, lambda: _scalar(rows, name))
    bad = ~np.isin(k, (UNKNOWN, DIRICHLET, NEUMANN))
    _require(comm, rows, f"array {name!r} (particles.kind): a kind outside 0, 1, 2 (0 unknown, 1 Dirichlet, "
             f"2 Neumann)", bad, lambda i: f" (kind {k[i]:g})")
    return k.astype(np.int8)


def field_names(case):
    """``{"source" | "exact": array name}`` of the problem's entries given as fields."""
    return {k: v["field"] for k, v in case["problem"].items() if isinstance(v, dict)}


@dataclass
class Scene:
    """This rank's rows of a validated scene: particles (file ids) and the data arrays.

    ``data`` maps the roles ``value``, ``flux``, ``normal``, ``source``, ``exact`` to this rank's
    rows of their arrays (only the roles the file provides); ``starts`` the first row of every
    rank, for :meth:`fetch`; ``identity`` the version of the file read (:class:`.formats.Rows`;
    None for arrays given in memory).
    """

    path: str
    particles: Particles
    data: dict
    starts: np.ndarray
    has_volume: bool
    n_unknowns: int
    n_dirichlet: int
    n_neumann: int
    identity: dict = None
    plans: dict = field(default_factory=dict, repr=False)

    def fetch(self, comm, gid, role):
        """The ``role`` data of the particles with file ids ``gid`` (any rank's).  Collective.

        The exchange for a set of ids is planned once and kept (a few sets: the repeated solves
        of :mod:`sphpoisson.pipeline.repeated` fetch new data for the same particles each time).
        """
        gid = np.asarray(gid, dtype=np.int64)
        plan = self._plan(comm, gid)
        local = np.asarray(self.data[role])
        tail = local.shape[1:]
        width = int(np.prod(tail, dtype=np.int64))
        send = np.ascontiguousarray(local[plan.asked].reshape(len(plan.asked), width), dtype=np.float64)
        recv = np.empty((len(gid), width))
        comm.Alltoallv([send, plan.reply_counts * width, plan.reply_offsets * width, MPI.DOUBLE],
                       [recv, plan.counts * width, plan.offsets * width, MPI.DOUBLE])
        out = np.empty((len(gid), width))
        out[plan.order] = recv
        return out.reshape((len(gid),) + tail)

    def _plan(self, comm, gid):
        """The exchange that brings the data of ``gid`` here (:class:`_FetchPlan`), made once
        per set of ids.  Collective."""
        key = (len(gid), hashlib.blake2b(gid.tobytes(), digest_size=16).digest())
        known = comm.allreduce(key in self.plans, op=MPI.LAND)
        if known:
            return self.plans[key]
        size = comm.Get_size()
        owner = np.searchsorted(self.starts, gid, side="right") - 1
        order = np.argsort(owner, kind="stable")
        counts = np.bincount(owner, minlength=size).astype(np.int64)
        reply_counts = np.empty(size, dtype=np.int64)
        comm.Alltoall(counts, reply_counts)
        asked = np.empty(int(reply_counts.sum()), dtype=np.int64)
        offsets = np.concatenate([[0], np.cumsum(counts)[:-1]]).astype(np.int64)
        reply_offsets = np.concatenate([[0], np.cumsum(reply_counts)[:-1]]).astype(np.int64)
        comm.Alltoallv([np.ascontiguousarray(gid[order]), counts, offsets, MPI.INT64_T],
                       [asked, reply_counts, reply_offsets, MPI.INT64_T])
        plan = _FetchPlan(order, counts, offsets, asked - self.starts[comm.Get_rank()], reply_counts, reply_offsets)
        if len(self.plans) >= 8:
            self.plans.pop(next(iter(self.plans)))
        self.plans[key] = plan
        return plan


@dataclass
class _FetchPlan:
    """An exchange of :meth:`Scene.fetch`: ``order`` sorts the ids by owner, ``counts`` /
    ``offsets`` the ids asked of each rank, ``asked`` this rank's rows the others asked for and
    ``reply_counts`` / ``reply_offsets`` their blocks."""

    order: np.ndarray
    counts: np.ndarray
    offsets: np.ndarray
    asked: np.ndarray
    reply_counts: np.ndarray
    reply_offsets: np.ndarray


def load(comm, case, rows=None):
    """Read (or take ``rows``, the API's arrays) and validate a scene.  Collective.

    Raises :class:`CaseError` on every rank, naming the file and the array, for a bad file.
    """
    p, dim = case["particles"], case["domain"]["dim"]
    names = {"volume": p["volume"], "kind": p["kind"], "value": p["value"], "flux": p["flux"],
             "normal": p["normal"]}
    fields = field_names(case)
    if rows is None:
        rows = read_rows(comm, p["file"], set(names.values()) | set(fields.values()))
    _lengths(comm, rows)
    x = _positions(comm, rows, dim)
    kind = _kinds(comm, rows, names["kind"])
    n_kind = [_count(comm, kind == k) for k in (UNKNOWN, DIRICHLET, NEUMANN)]
    if not n_kind[0]:
        guarded(comm, lambda: _fail(rows, f"no unknowns: no particle of kind 0 (array {names['kind']!r})"))
    if not n_kind[1]:
        # A built-in ghost1 run writes every wall particle as kind 2 (a wall), Dirichlet walls too.
        walls = (f"; its {n_kind[2]} kind 2 particles are Neumann walls, and a run's output marks every "
                 "ghost1 wall particle kind 2, Dirichlet walls too: give the Dirichlet wall particles kind 1 "
                 "(an array of your own, particles.kind) and their values (particles.value, e.g. the run's "
                 "'u')") if n_kind[2] else ""
        guarded(comm, lambda: _fail(rows, f"no Dirichlet particle (kind 1, array {names['kind']!r}): the "
                                          "solution would be defined up to a constant only (pure Neumann "
                                          f"scenes are not supported){walls}"))
    has_volume = _present(comm, rows, names["volume"])
    volume = np.full(len(rows), np.nan)
    if has_volume:
        volume = guarded(comm, lambda: _scalar(rows, names["volume"]))
        _require(comm, rows, f"array {names['volume']!r} (particles.volume): not a positive finite volume",
                 ~(np.isfinite(volume) & (volume > 0)))
    data = {}
    needs = {"value": (DIRICHLET, "the Dirichlet value of kind 1 particles", "problem.exact"),
             "flux": (NEUMANN, "the normal derivative at kind 2 particles", "problem.exact (an expression)"),
             "normal": (NEUMANN, "the outward normal at kind 2 particles", None)}
    for role, (k, what, fallback) in needs.items():
        name = names[role]
        if not n_kind[k]:
            continue
        if not _present(comm, rows, name):
            exact = case["problem"]["exact"]
            if fallback and (isinstance(exact, str) or (role == "value" and exact)):
                continue                          # taken from problem.exact
            guarded(comm, lambda: _fail(rows, f"no array {name!r} (particles.{role}: {what})"
                                              + (f" and no {fallback} to take it from" if fallback else "")))
        if role == "normal":
            a = rows.arrays[name]
            if a.ndim != 2 or a.shape[1] < dim:
                guarded(comm, lambda: _fail(rows, f"array {name!r} (particles.normal): wrong dimension: needs "
                                                  f"{dim} components per particle, got "
                                                  f"{a.shape[1] if a.ndim == 2 else 1}"))
            a = np.asarray(a[:, :dim], dtype=np.float64)
            length = np.linalg.norm(a, axis=1)
            _require(comm, rows, f"array {name!r} (particles.normal): not a finite non-zero normal",
                     (kind == k) & ~(np.isfinite(length) & (length > 0)))
            data[role] = np.where((kind == k)[:, None], a / np.where(length > 0, length, 1.0)[:, None], 0.0)
        else:
            a = guarded(comm, lambda: _scalar(rows, name))
            _require(comm, rows, f"array {name!r} (particles.{role}): not a finite number",
                     (kind == k) & ~np.isfinite(a))
            data[role] = a
    for role, name in fields.items():
        if not _present(comm, rows, name):
            guarded(comm, lambda: _fail(rows, f"no array {name!r} (problem.{role} = {{field = {name!r}}})"))
        a = guarded(comm, lambda: _scalar(rows, name))
        where = kind == UNKNOWN if role == "source" else np.ones(len(a), bool)
        _require(comm, rows, f"array {name!r} (problem.{role}): not a finite number", where & ~np.isfinite(a))
        data[role] = a
    gid = rows.start + np.arange(len(rows), dtype=np.int64)
    starts = np.array(comm.allgather(rows.start), dtype=np.int64)
    return Scene(rows.label, Particles(x, volume, kind, gid), data, starts, has_volume, *n_kind,
                 identity=rows.identity)
