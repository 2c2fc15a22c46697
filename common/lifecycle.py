"""Process lifecycle of a service: stop on SIGTERM/SIGINT, and an exit that cannot hang.

A service's ``run(cfg, stop)`` calls :func:`stop_on_signals` first; its ``__main__`` wraps
the call in :func:`bounded_exit`::

    if __name__ == "__main__":
        with bounded_exit():
            run(tyro.cli(MyConfig))

Contract: the first SIGTERM or SIGINT sets ``stop`` (the service leaves its loop and
closes its bus); a second one ends the process at once, wherever the main thread is
blocked (or, if that thread is stuck in a C call and never runs the handler, at the
deadline below). After ``run`` returns the process ends within a bounded time (see
:func:`bounded_exit`), even with a Zenoh callback thread stuck in a blocking ``put``.
Whatever happens in between, the process ends at most :data:`EXIT_DEADLINE_S` after the
first signal: if it is still running then, every thread's stack goes to stderr and it
exits with :data:`EXIT_DEADLINE_CODE`; if a C call holds the GIL so that no Python thread
can act, faulthandler's own watchdog thread does the same at :data:`BACKSTOP_S`, status 1.

Python runs a signal handler only in the main thread and only between bytecodes, so a
main thread blocked in a C call (a Zenoh ``put`` waiting on a congested link, a GL call)
would postpone it indefinitely. The C-level handler does write the signal number to
``signal.set_wakeup_fd`` at once, whatever the main thread does; a watcher thread reading
that socket sets ``stop`` and enforces the deadline.
"""

from __future__ import annotations

import atexit
import contextlib
import faulthandler
import os
import signal
import socket
import sys
import threading
import time
import traceback
from collections.abc import Iterator

__all__ = [
    "EXIT_DEADLINE_CODE",
    "EXIT_DEADLINE_S",
    "bounded_exit",
    "join_threads",
    "stop_on_signals",
]

_SIGNALS = (signal.SIGTERM, signal.SIGINT)
EXIT_DEADLINE_S = 1.9
"""The longest a service may take from its first SIGTERM/SIGINT to its exit [s]."""
EXIT_DEADLINE_CODE = 70
"""Exit status of a process that was still running at its exit deadline (EX_SOFTWARE)."""
BACKSTOP_S = EXIT_DEADLINE_S + 0.05
"""When faulthandler ends a process whose GIL a C call held past the deadline [s] (status 1)."""
_stops: list[threading.Event] = []  # set by the signal watcher; one watcher a process
_backstop_armed = False


def stop_on_signals(stop: threading.Event | None = None) -> threading.Event:
    """``stop`` (a new event if None), set by the first SIGTERM/SIGINT; a second one kills.

    The watcher thread sets ``stop`` (see the module docstring), never the handler.

    Handlers are installed only from the main thread (Python's rule); from another
    thread (a test driving ``run`` with its own ``stop``) this only returns the event.
    """
    stop = stop or threading.Event()
    if threading.current_thread() is not threading.main_thread():
        return stop

    def on_signal(signum: int, _frame) -> None:
        # Not stop.set() here: this runs in the main thread between two bytecodes, possibly
        # inside that thread's own stop.wait() holding the event's lock, and Event.set takes
        # that same lock (a deadlock seen under shutdown_stress). The watcher thread sets it.
        for sig in _SIGNALS:  # the next one takes the default action: the process ends at once
            signal.signal(sig, signal.SIG_DFL)
        _arm_backstop()

    for sig in _SIGNALS:
        signal.signal(sig, on_signal)
    if not _stops:
        reader, writer = socket.socketpair()
        writer.setblocking(False)
        signal.set_wakeup_fd(writer.fileno(), warn_on_full_buffer=False)
        threading.Thread(
            target=_watch_signals, args=(reader, writer), name="signal-watch", daemon=True
        ).start()
    _stops.append(stop)
    return stop


def _watch_signals(reader: socket.socket, _writer: socket.socket) -> None:
    """Wait for the first SIGTERM/SIGINT, set every stop, then hold the exit deadline."""
    first = _next_signal(reader)
    _arm_backstop()
    for stop in _stops:
        stop.set()
    time.sleep(EXIT_DEADLINE_S)
    print(
        f"{os.path.basename(sys.argv[0])}: still running {EXIT_DEADLINE_S:.1f} s after "
        f"{signal.Signals(first).name}; where each thread is:",
        file=sys.stderr,
        flush=True,
    )
    faulthandler.dump_traceback(file=sys.stderr, all_threads=True)
    os._exit(EXIT_DEADLINE_CODE)


def _arm_backstop() -> None:
    """Once: faulthandler's watchdog (a C thread, it needs no GIL) dumps every stack and
    exits with status 1 at ``BACKSTOP_S``, should a C call hold the GIL past the deadline."""
    global _backstop_armed
    if not _backstop_armed:
        _backstop_armed = True
        faulthandler.dump_traceback_later(BACKSTOP_S, exit=True, file=sys.stderr)


def _next_signal(reader: socket.socket) -> int:
    """The number of the next SIGTERM/SIGINT that the wakeup fd reports."""
    while True:
        for signum in reader.recv(64):
            if signum in _SIGNALS:
                return signum


def join_threads(timeout_s: float) -> list[str]:
    """Join every other non-daemon thread within ``timeout_s`` [s] in all; the names of those still
    alive."""
    deadline = time.monotonic() + timeout_s
    for thread in threading.enumerate():
        if thread is not threading.current_thread() and not thread.daemon:
            thread.join(max(0.0, deadline - time.monotonic()))
    return [
        t.name
        for t in threading.enumerate()
        if t is not threading.current_thread() and not t.daemon and t.is_alive()
    ]


@contextlib.contextmanager
def bounded_exit(join_timeout_s: float = 1.0) -> Iterator[None]:
    """Run the body (the service's ``run``), then end the process within ``join_timeout_s`` [s].

    Once ``run`` has returned, the service has closed its bus and its files; what is left
    of an ordinary interpreter exit is a join of the remaining non-daemon threads, which
    never returns if one of them is stuck, and the teardown of every module with a full
    collection of the heap, which takes seconds on a loaded host. So the remaining
    threads get ``join_timeout_s`` (a stuck one is named on stderr), the atexit handlers
    run (logging is flushed), stdio is flushed, and the process ends with ``os._exit``.

    Exit code: 0; the code of a ``SystemExit`` raised in the body (its message, if any, on
    stderr); 1 for any other exception, whose traceback goes to stderr.
    """
    code = 0
    try:
        yield
    except SystemExit as err:
        if isinstance(err.code, int) or err.code is None:
            code = err.code or 0
        else:
            print(err.code, file=sys.stderr)
            code = 1
    except BaseException as err:  # noqa: BLE001 - reported as the interpreter would
        traceback.print_exception(err)
        code = 1
    stuck = join_threads(join_timeout_s)
    if stuck:
        print(
            f"{os.path.basename(sys.argv[0])}: threads {', '.join(stuck)} still running"
            f" {join_timeout_s:.1f} s after the service stopped; exiting with {code}",
            file=sys.stderr,
            flush=True,
        )
    atexit._run_exitfuncs()
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError):
            pass
    os._exit(code)
