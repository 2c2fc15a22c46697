"""Clean shutdown: quiesced callbacks, signals, a bounded exit, every service.

The exit-time budget (2 s) is checked by ``benchmarks/shutdown_stress.py``; here every
service is started twice with its inputs flowing (once SIGSTOPped and SIGCONTed just
before the SIGTERM) and must exit by itself with status 0, the recorder with its file
finalized.
"""

from __future__ import annotations

import contextlib
import signal
import subprocess
import sys
import textwrap
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import IO

import pytest

from benchmarks.shutdown_stress import SERVICES, stress
from common.bus import Bus
from common.lifecycle import EXIT_DEADLINE_CODE
from common.messages import KeypointFrame, now_ns
from common.topics import KEYPOINTS
from tests.samples import keypoints

ROOT = Path(__file__).resolve().parents[1]


def test_close_drops_the_queued_samples_and_ends_the_callback_thread(bus_config):
    """A slow callback with a full Zenoh channel: nothing is handed to it after close."""
    calls, threads, started = [], [], threading.Event()

    def slow(msg: KeypointFrame) -> None:
        threads.append(threading.current_thread())
        started.set()
        calls.append(msg.seq)
        time.sleep(0.05)

    rx, tx = Bus(bus_config, "rx"), Bus(bus_config, "tx")
    try:
        rx.subscriber(KEYPOINTS, callback=slow)
        pub = tx.publisher(KEYPOINTS)
        time.sleep(0.5)
        for _ in range(300):  # more than Zenoh's 256-sample callback channel holds
            pub.put(keypoints(now_ns()))
        assert started.wait(10)
    finally:
        rx.close()
        n_at_close = len(calls)
        time.sleep(0.5)
        tx.close()
    assert len(calls) == n_at_close < 300
    assert not threads[0].is_alive(), "Zenoh's callback thread outlived Bus.close"


@contextlib.contextmanager
def run_script(
    body: str, ready: bool = True
) -> Iterator[tuple[subprocess.Popen, IO[str], IO[str]]]:
    """``body`` run by ``python -c`` (with the lifecycle helpers imported); yields the process
    and its stdout and stderr, pipes read as text. Killed on leaving the block if it still runs.

    Args:
        ready: Yield once the script printed its first line, ``ready``.
    """
    script = (
        "import sys, threading, time\nfrom common.lifecycle import bounded_exit, stop_on_signals\n"
        + textwrap.dedent(body)
    )
    proc = subprocess.Popen(
        [sys.executable, "-c", script],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        assert proc.stdout is not None and proc.stderr is not None
        if ready:
            assert proc.stdout.readline() == "ready\n"
        yield proc, proc.stdout, proc.stderr
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


@pytest.mark.parametrize("second_signal", [True, False])
def test_first_signal_sets_stop_the_second_kills_and_the_deadline_ends_it(second_signal):
    """A service stuck on its way out dies at the second signal, or at its exit deadline."""
    with run_script("""
        stop = stop_on_signals()
        print("ready", flush=True)
        stop.wait()
        print("stop", flush=True)
        while True:  # a service stuck on its way out
            time.sleep(0.1)
    """) as (proc, stdout, stderr):
        proc.send_signal(signal.SIGTERM)
        assert stdout.readline() == "stop\n"
        if second_signal:
            proc.send_signal(signal.SIGTERM)
        rc = proc.wait(30)
        err = stderr.read()
    if second_signal:
        assert rc == -signal.SIGTERM, err
    else:
        assert rc == EXIT_DEADLINE_CODE, err
        assert "after SIGTERM; where each thread is" in err and 'File "<string>"' in err, (
            err
        )  # the stuck main thread


def test_a_c_call_holding_the_gil_past_the_deadline_still_ends_the_process():
    """No Python thread can run while ``sum`` loops in C: faulthandler's watchdog ends it."""
    with run_script("""
        stop = stop_on_signals()
        print("ready", flush=True)
        stop.wait()
        sum(range(10**12))  # holds the GIL for minutes, no bytecode boundary
    """) as (proc, stdout, stderr):
        proc.send_signal(signal.SIGTERM)
        rc = proc.wait(30)
        err = stderr.read()
    assert rc == 1 and "Timeout" in err and 'File "<string>"' in err, (rc, err)


def test_a_signal_delivered_to_another_thread_still_sets_stop():
    """The main thread cannot take SIGTERM (the kernel picked a Zenoh thread): stop is set."""
    with run_script("""
        import signal
        stop = stop_on_signals()
        signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGTERM})
        print("ready", flush=True)
        stop.wait()  # unbounded: Python's handler can never run in this thread
        print("stop", flush=True)
    """) as (proc, stdout, stderr):
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(30) == 0, stderr.read()
        assert stdout.read() == "stop\n"


@pytest.mark.parametrize(
    ("raise_", "code"), [("", 0), ("raise SystemExit(3)", 3), ("raise ValueError('x')", 1)]
)
def test_bounded_exit_ends_the_process_despite_a_stuck_thread(raise_, code):
    body = f"""
        with bounded_exit(join_timeout_s=0.2):
            # never ends, not a daemon
            threading.Thread(target=threading.Event().wait, name="stuck").start()
            print("body ran", flush=True)
            {raise_}
    """
    with run_script(body, ready=False) as (proc, _, _):
        out, err = proc.communicate(timeout=60)
    assert proc.returncode == code, err
    assert out == "body ran\n" and "stuck" in err
    if code == 1:
        assert "ValueError: x" in err


@pytest.mark.parametrize("service", SERVICES)
def test_service_exits_cleanly_on_sigterm_with_inputs_flowing(service, tmp_path):
    """Two cycles: SIGSTOP/SIGCONT then SIGTERM, and SIGTERM alone; exit 0 within 10 s by itself."""
    results = stress([service], cycles=2, workdir=tmp_path, log=lambda _: None)
    summary = results[service].summary(budget_s=float("inf"))
    logs = "\n".join(
        f"--- {p.name}\n{p.read_text(errors='replace')[-1500:]}"
        for p in (tmp_path / service).glob("*.log")
    )
    assert summary["cycles"] == 2 and not summary["problems"], f"{summary}\n{logs}"
