"""Rates for diagnostics, ROS-free and without torch (sim_bridge uses it too)."""
from __future__ import annotations

import time


class RateMeter:
    """Events per second of a running count, between one ``per_second`` call and the next."""

    def __init__(self, count: int = 0):
        self._mark = (time.monotonic(), count)

    def per_second(self, count: int) -> float:
        """The count's growth per second since the previous call (since construction for the first)."""
        now = time.monotonic()
        last_time, last_count = self._mark
        self._mark = (now, count)
        return (count - last_count) / max(now - last_time, 1e-9)
