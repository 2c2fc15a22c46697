"""common/realtime.py: the Ticker's deadlines, its skip-ahead, and its stop-aware wait."""

from __future__ import annotations

import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import pytest

from common.realtime import Ticker, sleep_until

ROOT = Path(__file__).resolve().parents[1]


def test_deadlines_are_absolute_whatever_the_work_takes():
    ticker = Ticker(0.01, max_lag_s=60.0)  # no skip-ahead, however loaded the machine
    t0 = ticker.next
    for _ in range(5):
        assert ticker.wait()
        time.sleep(0.004)  # the work
    assert ticker.next == pytest.approx(t0 + 5 * 0.01, abs=1e-9)  # k·dt, not wake-up + dt
    assert ticker.woke >= ticker.next
    assert len(ticker.periods) == 4


def test_a_tick_far_behind_skips_ahead_and_counts_one_overrun():
    ticker = Ticker(1.0)  # may lag five periods
    ticker.next = time.perf_counter() - 2.0  # the next deadline is one period behind: late
    ticker.advance()
    assert (ticker.late, ticker.overruns) == (1, 0)
    ticker.next = time.perf_counter() - 100.0  # far behind: skip ahead, no burst of ticks
    assert ticker.advance() == 0.0
    assert (ticker.late, ticker.overruns) == (2, 1)
    assert ticker.next > time.perf_counter() - 1.0


def test_zero_lag_re_anchors_at_every_late_tick():
    ticker = Ticker(1.0, max_lag_s=0.0)
    ticker.next = time.perf_counter() - 0.5
    assert ticker.advance() > 0.0  # the next deadline is still ahead
    assert (ticker.late, ticker.overruns) == (0, 0)
    ticker.next = time.perf_counter() - 1.5
    ticker.advance()
    assert (ticker.late, ticker.overruns) == (1, 1)


def test_wait_returns_false_once_stop_is_set():
    stop = threading.Event()
    ticker = Ticker(3600.0)
    result: list[bool] = []
    waiter = threading.Thread(target=lambda: result.append(ticker.wait(stop)))
    waiter.start()
    stop.set()
    waiter.join(10)
    assert not waiter.is_alive() and result == [False]
    assert not sleep_until(time.perf_counter() + 3600.0, stop)  # already set: at once


def test_a_signal_handled_on_the_main_thread_ends_its_wait():
    """SIGTERM delivered to another thread: the handler runs once the main thread wakes."""
    script = textwrap.dedent(
        """
        import signal, threading
        from common.realtime import Ticker

        stop = threading.Event()
        signal.signal(signal.SIGTERM, lambda *_: stop.set())
        def kill_via_me():
            signal.pthread_kill(threading.get_ident(), signal.SIGTERM)
        threading.Timer(0.5, kill_via_me).start()
        print("stopped" if not Ticker(3600.0).wait(stop) else "ticked", flush=True)
        """
    )
    proc = subprocess.run(
        [sys.executable, "-c", script], cwd=ROOT, capture_output=True, text=True, timeout=5
    )
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == "stopped"
