"""Wall-clock timing of pipeline stages."""

import time
from contextlib import contextmanager

from . import console


class StageTimer:
    """Accumulate wall-clock seconds per named stage, in the order stages first ran.

    Not collective: each rank times its own work; callers reduce (max over ranks) if needed.
    Each stage is announced to the active :class:`~sphpoisson.console.Progress`, if any.
    """

    def __init__(self):
        self.seconds = {}
        self._t0 = time.perf_counter()

    @contextmanager
    def stage(self, name):
        t = time.perf_counter()
        console.started(name)
        try:
            yield
        finally:
            seconds = time.perf_counter() - t
            self.seconds[name] = self.seconds.get(name, 0.0) + seconds
            console.done(name, seconds)

    def total(self):
        """Seconds since the timer was created."""
        return time.perf_counter() - self._t0
