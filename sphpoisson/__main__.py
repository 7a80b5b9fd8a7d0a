"""``python -m sphpoisson``: the command line of :mod:`sphpoisson.cli`."""

from .cli import entry

entry()
