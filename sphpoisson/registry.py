"""The one registry class: the named extensions of one kind (kernels, forms, treatments, ...).

Every extension point of the package is a :class:`Registry`: a kernel, a Laplacian form, an
operator, a boundary treatment, a shape, an output writer, a neighbour search or a scene file
format is added by one ``register`` line next to its code, and looked up by name with one
message for a name that is not there.
"""

import contextlib

from .errors import CaseError


class Registry:
    """Named entries of one kind, in registration order.

    Parameters
    ----------
    what : str
        What an entry is, for messages ("kernel", "boundary treatment").
    key : str, optional
        The case key whose values are the names (``"sph.kernel"``); an unknown name then raises
        a :class:`~sphpoisson.errors.CaseError` that names it.

    Examples
    --------
    >>> shapes = Registry("shape", key="domain.shape")
    >>> shapes.register("box", object) is object
    True
    >>> shapes.names()
    ['box']
    """

    def __init__(self, what, key=None):
        self.what = what
        self.key = key
        self._entries = {}

    def register(self, name, entry):
        """Add ``entry`` as ``name`` and return it; a name registered twice is a ValueError."""
        if name in self._entries:
            raise ValueError(f"{self.what} {name!r} is registered twice")
        self._entries[name] = entry
        return entry

    def remove(self, name):
        """Take ``name`` out again (a test's temporary entry)."""
        del self._entries[name]

    @contextlib.contextmanager
    def temporary(self, name, entry):
        """``with registry.temporary(name, entry):`` -- ``entry`` registered for the block only."""
        self.register(name, entry)
        try:
            yield entry
        finally:
            self.remove(name)

    def get(self, name, key=None):
        """The entry ``name``.

        Raises
        ------
        CaseError
            ``"<key>: unknown <what> '<name>'; choose one of <names>"`` where ``name`` is not
            registered; ``key`` (default: the registry's own) names the case key, if any.
        """
        try:
            return self._entries[name]
        except (KeyError, TypeError):
            raise self.unknown(name, key) from None

    def unknown(self, name, key=None):
        """The error for a name that is not registered (see :meth:`get`)."""
        key = key or self.key
        message = f"unknown {self.what} {name!r}; choose one of {', '.join(self.names())}"
        return CaseError(f"{key}: {message}" if key else message)

    def names(self):
        """The names, in registration order."""
        return list(self._entries)

    def items(self):
        """``(name, entry)`` pairs, in registration order."""
        return list(self._entries.items())

    def values(self):
        """The entries, in registration order."""
        return list(self._entries.values())

    __getitem__ = get

    def __contains__(self, name):
        return name in self._entries

    def __iter__(self):
        return iter(list(self._entries))

    def __len__(self):
        return len(self._entries)

    def __repr__(self):
        return f"Registry({self.what!r}: {', '.join(self._entries)})"
