"""PETSc object lifetimes: the objects of a block destroyed when it ends, however it ends.

A PETSc object made inside a function is registered with :class:`Owned` as it is made, and
destroyed when the ``with`` block ends, by an exception too: a study that goes on after a failed
run keeps no KSP, matrix or vector of it.  Destroying an object is local to the rank; the
collective cleanup of petsc4py's deferred destructions stays where it is called
(:func:`sphpoisson.solver.ksp.solve`).
"""


class Owned:
    """``with Owned() as own: v = own(PETSc.Vec().createMPI(...))`` -- ``v`` destroyed at the end.

    The objects are destroyed in the order they were registered; :meth:`release` hands one back
    to the caller (it then outlives the block), and None is ignored.
    """

    def __init__(self):
        self._objects = []

    def __call__(self, obj):
        """Register ``obj`` (a PETSc object, or None) and return it."""
        if obj is not None:
            self._objects.append(obj)
        return obj

    def release(self, obj):
        """Take ``obj`` out again: the caller owns it from now on.  Returns it."""
        self._objects = [o for o in self._objects if o is not obj]
        return obj

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        objects, self._objects = self._objects, []
        for obj in objects:
            obj.destroy()
        return False
