"""Running statistics in fixed memory, for the processes that run for hours.

A process in lockstep at ``--speed-factor max`` answers ~1,000 steps a second: 3.6 M an hour.
Keeping every sample (as the companion once did, up to 200,000 per list) grows the heap and
makes each percentile slower; a window of the latest samples holds what a latency report needs
(its tail now, not since the start) in memory fixed at construction.
"""

from __future__ import annotations

import numpy as np

WINDOW_SAMPLES = 4096
"""Latest samples kept per statistic: 200 s of steps at 20 Hz, ~4 s at lockstep's full speed."""


class Window:
    """The latest ``capacity`` samples of one quantity in a preallocated ring, and how many came."""

    __slots__ = ("_ring", "_next", "count")

    def __init__(self, capacity: int = WINDOW_SAMPLES):
        if capacity < 1:
            raise ValueError(f"capacity must be >= 1, got {capacity}")
        self._ring = np.empty(capacity, dtype=np.float64)
        self._next = 0
        self.count = 0
        """Samples added since start (also those the window has forgotten)."""

    def add(self, value: float) -> None:
        self._ring[self._next] = value
        self._next = (self._next + 1) % len(self._ring)
        self.count += 1

    def __len__(self) -> int:
        return min(self.count, len(self._ring))

    def percentile(self, q: float) -> float | None:
        """The ``q``-th percentile of the samples held (None: none yet)."""
        n = len(self)
        return float(np.percentile(self._ring[:n], q)) if n else None
