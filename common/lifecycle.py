"""Process lifecycle of a service: stop on SIGTERM/SIGINT, and an exit that cannot hang.

A service's ``run(cfg, stop)`` calls :func:`stop_on_signals` first; its ``__main__`` wraps
the call in :func:`bounded_exit`::

    if __name__ == "__main__":
        with bounded_exit():
            run(tyro.cli(MyConfig))

Contract: the first SIGTERM or SIGINT sets ``stop`` (the service leaves its loop and
closes its bus); a second one ends the process at once (the default action), wherever the
main thread is blocked. After ``run`` returns, threads other than daemons get
``join_timeout_s`` to end; a thread that does not (a Zenoh callback thread stuck in a
blocking ``put``, say) would otherwise keep the interpreter from exiting for good, so the
process then flushes its output and leaves with ``os._exit``.
"""

from __future__ import annotations

import contextlib
import logging
import os
import signal
import sys
import threading
import time
import traceback
from collections.abc import Iterator

__all__ = ["bounded_exit", "stop_on_signals"]

_SIGNALS = (signal.SIGTERM, signal.SIGINT)


def stop_on_signals(stop: threading.Event | None = None) -> threading.Event:
    """``stop`` (a new event if None), set by the first SIGTERM/SIGINT; a second one kills.

    Handlers are installed only from the main thread (Python's rule); from another
    thread (a test driving ``run`` with its own ``stop``) this only returns the event.
    """
    stop = stop or threading.Event()
    if threading.current_thread() is not threading.main_thread():
        return stop

    def on_signal(signum: int, _frame) -> None:
        for sig in _SIGNALS:  # the next one takes the default action: the process ends at once
            signal.signal(sig, signal.SIG_DFL)
        stop.set()

    for sig in _SIGNALS:
        signal.signal(sig, on_signal)
    return stop


def _exit_code(exc: BaseException | None) -> int:
    if exc is None:
        return 0
    if isinstance(exc, SystemExit):
        code = exc.code
        return code if isinstance(code, int) else (0 if code is None else 1)
    return 1


@contextlib.contextmanager
def bounded_exit(join_timeout_s: float = 1.0) -> Iterator[None]:
    """Run the body, then make sure the process ends within ``join_timeout_s`` [s].

    Exit code: 0, the code of a ``SystemExit`` raised in the body, or 1 for any other
    exception (whose traceback goes to stderr as usual). If a non-daemon thread is still
    alive at the deadline it is named on stderr and the process ends with ``os._exit``
    (atexit handlers do not run; logging and stdio are flushed first).
    """
    exc: BaseException | None = None
    try:
        yield
    except BaseException as err:  # noqa: BLE001 - re-raised below unless a thread is stuck
        exc = err
    deadline = time.monotonic() + join_timeout_s
    for thread in threading.enumerate():
        if thread is not threading.current_thread() and not thread.daemon:
            thread.join(max(0.0, deadline - time.monotonic()))
    stuck = [t.name for t in threading.enumerate()
             if t is not threading.current_thread() and not t.daemon and t.is_alive()]
    if not stuck:
        if exc is not None:
            raise exc
        return
    code = _exit_code(exc)
    if exc is not None and not isinstance(exc, SystemExit):
        traceback.print_exception(exc)
    print(f"{os.path.basename(sys.argv[0])}: threads {', '.join(stuck)} still running {join_timeout_s:.1f} s "
          f"after the service stopped; exiting with {code}", file=sys.stderr, flush=True)
    logging.shutdown()
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)
