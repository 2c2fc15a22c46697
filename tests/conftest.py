"""Shared fixtures: a real Zenoh router on a free loopback port, multicast scouting off
(from :mod:`benchmarks.harness`, with the rest of what tests and benchmarks share).

Teardown safety net: child processes a test body started and left running after its teardown are
killed and the test errors; at the end of the session, threads that did not stop are named and the
run exits anyway instead of hanging in the interpreter's thread join.
"""

from __future__ import annotations

import os
import signal
import sys
import time
from pathlib import Path

# MuJoCo picks its OpenGL backend when it is first imported; headless rendering needs EGL.
os.environ.setdefault("MUJOCO_GL", "egl")

import pytest

from benchmarks.harness import router
from common.bus import BusConfig
from common.lifecycle import join_threads

_STARTED = pytest.StashKey[set]()


def _children() -> set[int]:
    """Pids of this process's live children (from /proc)."""
    pids: set[int] = set()
    for task in Path("/proc/self/task").iterdir():
        try:
            pids.update(int(p) for p in (task / "children").read_text().split())
        except OSError:
            continue
    return pids


def _is_zombie(pid: int) -> bool:
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] == "Z"
    except (OSError, IndexError):
        return True


@pytest.hookimpl(wrapper=True)
def pytest_runtest_call(item):
    """Note the child processes the test body starts (fixtures may keep theirs longer)."""
    before = _children()
    try:
        return (yield)
    finally:
        item.stash[_STARTED] = _children() - before


@pytest.hookimpl(wrapper=True)
def pytest_runtest_teardown(item):
    """A test must stop its children: any still running after teardown is killed and reported."""
    result = yield
    left = {
        pid for pid in item.stash.get(_STARTED, set()) if pid in _children() and not _is_zombie(pid)
    }
    deadline = time.monotonic() + 2.0
    while left and time.monotonic() < deadline:
        time.sleep(0.05)
        left = {pid for pid in left if pid in _children() and not _is_zombie(pid)}
    for pid in left:
        os.kill(pid, signal.SIGKILL)
    if left:
        raise RuntimeError(
            f"{item.nodeid} left child processes running: pids {sorted(left)} (killed)"
        )
    return result


_exit_status = 0


def pytest_sessionfinish(session, exitstatus):
    global _exit_status
    _exit_status = int(exitstatus)


def pytest_unconfigure(config):
    """Never hang in the interpreter's join of threads a test left running: exit after 10 s."""
    stuck = join_threads(10.0)
    if stuck:
        print(
            f"\nconftest: threads still running at the end of the session: {', '.join(stuck)};"
            " exiting",
            file=sys.stderr,
            flush=True,
        )
        sys.stdout.flush()
        os._exit(_exit_status or 1)


@pytest.fixture
def router_endpoint():
    """Endpoint of a router session living for one test."""
    with router() as endpoint:
        yield endpoint


@pytest.fixture
def bus_config(router_endpoint) -> BusConfig:
    return BusConfig(robot_id="test", connect=(router_endpoint,))
