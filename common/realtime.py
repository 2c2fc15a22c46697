"""Real-time helpers of the loops: SCHED_FIFO priority and absolute deadlines.

Every periodic loop keeps absolute deadlines with a :class:`Ticker`
(``next += dt; sleep_until(next)``), as unitree_rl_lab's C++ FSM does, never
``sleep(dt)`` after the work; its wait ends early when the loop's stop event is set::

    ticker = Ticker(1.0 / rate_hz)
    while ticker.wait(stop):
        work()
"""

from __future__ import annotations

import os
import sys
import threading
import time
from collections import deque

import numpy as np

__all__ = ["SLICE_S", "Ticker", "set_rt_priority", "sleep_until"]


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


SLICE_S = 0.2
"""The longest single sleep of :func:`sleep_until` [s].

A signal sent to the process may be delivered to any of its threads (Zenoh's among them);
Python runs its handler on the main thread only when that thread next runs bytecode, so
a main thread in one long sleep would not run the handler until the sleep ends.
(:func:`common.lifecycle.stop_on_signals` also sets its stop event from a watcher thread.)
"""


def sleep_until(
    deadline: float, stop: threading.Event | None = None, spin_s: float = 0.0005
) -> bool:
    """Sleep until ``deadline`` on ``time.perf_counter()`` [s], or until ``stop`` is set.

    Sleeps in slices of at most :data:`SLICE_S` and spins only the last ``spin_s`` [s]
    (0: no spinning, the wake-up is as late as the OS makes it).

    Returns:
        True at the deadline; False, as soon as it sees it, when ``stop`` is set.
    """
    while True:
        if stop is not None and stop.is_set():
            return False
        remaining = deadline - time.perf_counter()
        if remaining <= 0:
            return True
        if remaining > spin_s:
            nap = min(remaining - spin_s, SLICE_S)
            if stop is None:
                time.sleep(nap)
            elif stop.wait(nap):
                return False


class Ticker:
    """Absolute deadlines t_k = t_0 + k·dt_s: ``next += dt; sleep_until(next)``.

    Never ``sleep(dt)`` after the work, so the work's duration does not add to the period.
    A loop that falls more than ``max_lag_s`` behind its deadline skips ahead (the
    deadline becomes now) instead of bursting to catch up, and counts an overrun.

    Args:
        dt_s: Period [s].
        max_lag_s: How far behind the deadline a tick may start before the ticker skips
            ahead [s]; default five periods; 0 skips ahead at every late tick.
        spin_s: The last part of each wait that is spun instead of slept [s] (see
            :func:`sleep_until`).

    Attributes:
        next: The current deadline (``time.perf_counter()`` [s]).
        woke: When the last :meth:`wait` returned at its deadline [s].
        late: Ticks whose deadline had passed before the wait began (the work overran).
        overruns: Times the ticker skipped ahead.
    """

    def __init__(self, dt_s: float, max_lag_s: float | None = None, spin_s: float = 0.0005):
        self.dt_s = dt_s
        self.max_lag_s = 5 * dt_s if max_lag_s is None else max_lag_s
        self.spin_s = spin_s
        self.next = self.woke = time.perf_counter()
        self.late = 0
        self.overruns = 0
        self.periods: deque[float] = deque(maxlen=3000)
        self._last: float | None = None

    def advance(self) -> float:
        """Move to the next deadline (skipping ahead if far behind); the time left until it [s].

        For a loop that sleeps by other means (``await asyncio.sleep(ticker.advance())``).
        """
        self.next += self.dt_s
        now = time.perf_counter()
        if now > self.next:
            self.late += 1
            if now - self.next > self.max_lag_s:
                self.overruns += 1
                self.next = now
        return max(0.0, self.next - now)

    def wait(self, stop: threading.Event | None = None) -> bool:
        """Block until the next deadline; False (without waiting further) once ``stop`` is set."""
        self.advance()
        if not sleep_until(self.next, stop, self.spin_s):
            return False
        self.woke = time.perf_counter()
        if self._last is not None:
            self.periods.append(self.woke - self._last)
        self._last = self.woke
        return True

    def jitter_ms(self, q: float = 99.0) -> float:
        """Percentile ``q`` of |period − dt| [ms] over the recent ticks."""
        if not self.periods:
            return 0.0
        return float(np.percentile(np.abs(np.asarray(self.periods) - self.dt_s), q) * 1e3)
