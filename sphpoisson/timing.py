"""Wall-clock timing of pipeline stages."""

import time
from contextlib import contextmanager


class StageTimer:
    """Accumulate wall-clock seconds per named stage, in the order stages first ran.

    Not collective: each rank times its own work; callers reduce (max over ranks) if needed.
    """

    def __init__(self):
        self.seconds = {}
        self._t0 = time.perf_counter()

    @contextmanager
    def stage(self, name):
        t = time.perf_counter()
        try:
            yield
        finally:
            self.seconds[name] = self.seconds.get(name, 0.0) + time.perf_counter() - t

    def total(self):
        """Seconds since the timer was created."""
        return time.perf_counter() - self._t0
