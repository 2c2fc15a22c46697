"""Real-time helpers of the loops: SCHED_FIFO priority and absolute deadlines.

Control loops keep absolute deadlines (``next += dt; sleep_until(next)``), as
unitree_rl_lab's C++ FSM does, never ``sleep(dt)`` after the work.
"""

from __future__ import annotations

import os
import sys
import time
from collections import deque

import numpy as np

__all__ = ["Ticker", "set_rt_priority", "sleep_until"]


def set_rt_priority(priority: int, who: str) -> bool:
    """SCHED_FIFO ``priority`` (1-99) for this process; 0 leaves the default scheduling.

    Call it before starting threads: they inherit it. Without the privilege (root or
    CAP_SYS_NICE) it says so on stderr and the process runs at normal priority.
    Returns whether the priority was set.
    """
    if priority <= 0:
        return False
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except (OSError, AttributeError) as err:
        print(
            f"{who}: could not set SCHED_FIFO {priority} ({err}); running at normal priority",
            file=sys.stderr,
            flush=True,
        )
        return False
    return True


def sleep_until(deadline: float, spin_s: float = 0.0005) -> None:
    """Sleep until ``deadline`` on ``time.perf_counter()``; spins only the last ``spin_s``."""
    while True:
        remaining = deadline - time.perf_counter()
        if remaining <= 0:
            return
        if remaining > spin_s:
            time.sleep(remaining - spin_s)


class Ticker:
    """Absolute deadlines: ``next += dt; sleep_until(next)`` (never ``sleep(dt)`` after the work).

    If the loop falls more than ``max_lag_ticks`` behind it skips ahead instead of
    bursting to catch up, and counts the overrun.
    """

    def __init__(self, dt_s: float, max_lag_ticks: int = 5):
        self.dt_s = dt_s
        self.max_lag = max_lag_ticks * dt_s
        self.next = time.perf_counter()
        self.overruns = 0
        self.periods: deque[float] = deque(maxlen=3000)
        self._last: float | None = None

    def wait(self) -> float:
        """Block until the next deadline; returns the wake-up time."""
        self.next += self.dt_s
        now = time.perf_counter()
        if now - self.next > self.max_lag:
            self.overruns += 1
            self.next = now
        sleep_until(self.next)
        woke = time.perf_counter()
        if self._last is not None:
            self.periods.append(woke - self._last)
        self._last = woke
        return woke

    def jitter_ms(self, q: float = 99.0) -> float:
        """Percentile ``q`` of |period − dt| [ms] over the recent ticks."""
        if not self.periods:
            return 0.0
        return float(np.percentile(np.abs(np.asarray(self.periods) - self.dt_s), q) * 1e3)
