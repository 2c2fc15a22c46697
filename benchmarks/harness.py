"""What the benchmarks and the tests share: loopback ports, routers, service processes,
the recorder and its synthetic load, and the comparison of two recordings.

Every process it starts runs from the repository root as ``python -m <module>``; the
caller stops what it started (:func:`stop_processes`), so that no process outlives it.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path
from typing import Any

import numpy as np

from common.bus import Bus, BusConfig, open_session
from common.messages import (
    CameraFrame,
    GripperState,
    KeypointFrame,
    LowerBody,
    Reference,
    now_ns,
)
from common.realtime import Ticker, sleep_until
from common.topics import GRIPPER, KEYPOINTS, LOWER_BODY, REFERENCE, WRIST_CAMERA, alive_key
from services.recorder.control import recorder_command
from services.recorder.reader import read_recording

__all__ = [
    "PY",
    "ROOT",
    "Streams",
    "compare",
    "data_messages",
    "free_port",
    "listening",
    "loopback_endpoint",
    "replay_cli",
    "replay_json",
    "router",
    "run_module",
    "running",
    "spawn",
    "start_recorder",
    "start_router",
    "stop_processes",
    "wait_drained",
    "wait_until",
]

ROOT = Path(__file__).resolve().parents[1]
PY = sys.executable


# ---------------------------------------------------------------------- ports and routers
def free_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def loopback_endpoint() -> str:
    """A Zenoh endpoint ``tcp/127.0.0.1:<free port>``."""
    return f"tcp/127.0.0.1:{free_port()}"


def listening(endpoint: str) -> bool:
    """Whether a ``tcp/host:port`` endpoint accepts connections."""
    host, port = endpoint.removeprefix("tcp/").rsplit(":", 1)
    try:
        socket.create_connection((host, int(port)), timeout=0.2).close()
        return True
    except OSError:
        return False


def wait_until(pred: Callable[[], object], timeout_s: float, period_s: float = 0.05) -> bool:
    """Poll ``pred`` every ``period_s`` [s] for up to ``timeout_s`` [s]; whether it came true."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(period_s)
    return bool(pred())


@contextlib.contextmanager
def router(endpoint: str | None = None) -> Iterator[str]:
    """A Zenoh router session in this process, multicast scouting off; yields its endpoint.

    Args:
        endpoint: Where it listens; default a free loopback port.
    """
    endpoint = endpoint or loopback_endpoint()
    session = open_session(BusConfig(mode="router", listen=(endpoint,), connect=()))
    try:
        yield endpoint
    finally:
        session.close()


# ---------------------------------------------------------------------- processes
def _env(env: dict[str, str] | None) -> dict[str, str]:
    """This process's environment for a child run from the repository root (see :func:`spawn`)."""
    full = {"MUJOCO_GL": "egl", **os.environ, "PYTHONPATH": str(ROOT), "PYTHONUNBUFFERED": "1"}
    full.update(env or {})
    return full


def _command(module: str, args: Iterable[str], rt_priority: int = 0, netns: str = "") -> list[str]:
    """``[ip netns exec NS] [chrt -f P] python -m module *args``."""
    prefix = ["ip", "netns", "exec", netns] if netns else []
    if rt_priority > 0:
        prefix += ["chrt", "-f", str(rt_priority)]
    return [*prefix, PY, "-m", module, *args]


def spawn(
    module: str,
    *args: str,
    log: Path | None = None,
    append: bool = False,
    rt_priority: int = 0,
    netns: str = "",
    env: dict[str, str] | None = None,
    **popen,
) -> subprocess.Popen:
    """``python -m module *args`` from the repository root, its output to ``log``.

    Args:
        module: The module to run (``services.controller``, ``common.router``, ...).
        log: File that gets the process's stdout and stderr (None: discarded, unless
            ``popen`` says otherwise).
        append: Append to ``log`` instead of truncating it (a service restarted).
        rt_priority: > 0 starts it under ``chrt -f`` (SCHED_FIFO; all its threads).
        netns: A network namespace to run it in (``ip netns exec``; needs root), "" for this one.
        env: Variables added to this process's environment (``PYTHONPATH`` is the
            repository root, output is unbuffered and MuJoCo renders with EGL unless
            set).
        popen: Further ``subprocess.Popen`` arguments.
    """
    cmd = _command(module, args, rt_priority, netns)
    if log is None:
        popen.setdefault("stdout", subprocess.DEVNULL)
        popen.setdefault("stderr", subprocess.DEVNULL)
        return subprocess.Popen(cmd, cwd=ROOT, env=_env(env), **popen)
    with open(log, "ab" if append else "wb") as out:  # the child keeps its own descriptor
        return subprocess.Popen(
            cmd, cwd=ROOT, env=_env(env), stdout=out, stderr=subprocess.STDOUT, **popen
        )


def run_module(
    module: str,
    *args: str,
    timeout_s: float = 600.0,
    netns: str = "",
    env: dict[str, str] | None = None,
) -> subprocess.CompletedProcess[str]:
    """``python -m module *args`` from the repository root, to its end; stdout and stderr as text.

    Args:
        timeout_s: How long it may run [s] (``subprocess.TimeoutExpired`` past it).
        netns, env: As :func:`spawn`'s.
    """
    return subprocess.run(
        _command(module, args, netns=netns),
        cwd=ROOT,
        env=_env(env),
        capture_output=True,
        text=True,
        timeout=timeout_s,
    )


def stop_processes(procs: Iterable[subprocess.Popen | None], timeout_s: float = 10.0) -> list[str]:
    """SIGCONT and SIGTERM each live process, wait up to ``timeout_s`` [s], SIGKILL the rest.

    Returns the command lines of those that had to be killed (a test asserts it is empty).
    """
    live = [p for p in procs if p is not None]
    for p in live:
        if p.poll() is None:
            p.send_signal(signal.SIGCONT)
            p.terminate()
    deadline = time.monotonic() + timeout_s
    killed = []
    for p in live:
        try:
            p.wait(max(0.0, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            args = p.args if isinstance(p.args, list | tuple) else [p.args]
            killed.append(" ".join(map(str, args)))
            p.kill()
            p.wait()
    return killed


@contextlib.contextmanager
def service_on_bus(
    bus: Bus, module: str, *args: str, timeout_s: float = 60.0
) -> Iterator[subprocess.Popen]:
    """``python -m module`` on ``bus``'s robot id and endpoint, for the block, once its
    liveliness token (``alive_key``) is on the bus; stopped on leaving (see
    :func:`stop_processes`).

    Raises:
        RuntimeError: It exited at start-up (its stderr in the message), was not on the
            bus within ``timeout_s`` [s], or had to be killed on the way out.
    """
    cfg = bus.cfg
    name = module.rsplit(".", 1)[-1]
    proc = spawn(
        module,
        "--bus.robot-id",
        cfg.robot_id,
        "--bus.connect",
        *cfg.connect,
        *args,
        stderr=subprocess.PIPE,
        text=True,
    )

    def alive() -> bool:
        if proc.poll() is not None:
            raise RuntimeError(f"{module} exited at start-up: {proc.stderr and proc.stderr.read()}")
        replies = bus.session.liveliness().get(alive_key(cfg.robot_id, "*"), timeout=1.0)
        return any(str(r.ok.key_expr).endswith("/" + name) for r in replies if r.ok)

    try:
        if not wait_until(alive, timeout_s, period_s=0.2):
            raise RuntimeError(f"{module} was not on the bus within {timeout_s} s")
        yield proc
    finally:
        killed = stop_processes([proc], timeout_s=20)
    if killed:
        raise RuntimeError(f"killed on the way out: {killed}")


@contextlib.contextmanager
def running(
    join_timeout_s: float = 20.0, **runs: tuple[Callable[[Any, threading.Event], object], object]
) -> Iterator[dict[str, Any]]:
    """Services in threads of this process while the block runs: each ``name=(run, cfg)``.

    Every ``run(cfg, stop)`` starts in a thread of its own (in the order given) before the
    block; on leaving it, ``stop`` is set and each thread joined (up to ``join_timeout_s``
    [s] each).

    Yields:
        The dict that gets each run's return value under its name when it returns.
    """
    stop = threading.Event()
    out: dict[str, Any] = {}

    def target(name: str, run: Callable[[Any, threading.Event], object], cfg: object) -> None:
        out[name] = run(cfg, stop)

    threads = [
        threading.Thread(target=target, args=(name, run, cfg), name=name)
        for name, (run, cfg) in runs.items()
    ]
    for th in threads:
        th.start()
    try:
        yield out
    finally:
        stop.set()
        for th in threads:
            th.join(join_timeout_s)


def start_router(
    endpoint: str, log: Path | None = None, rt_priority: int = 0, timeout_s: float = 30.0
) -> subprocess.Popen:
    """``python -m common.router`` listening on ``endpoint``, once it accepts connections.

    Raises:
        RuntimeError: It exited or did not listen within ``timeout_s`` [s] (it is stopped).
    """
    proc = spawn("common.router", "--listen", endpoint, log=log, rt_priority=rt_priority)
    if not wait_until(lambda: proc.poll() is not None or listening(endpoint), timeout_s) or (
        proc.poll() is not None
    ):
        stop_processes([proc])
        raise RuntimeError(f"the router on {endpoint} did not start (log: {log})")
    return proc


# ---------------------------------------------------------------------- the recorder
def start_recorder(endpoint: str, out_dir: str, robot_id: str, *extra: str) -> subprocess.Popen:
    """``python -m services.recorder`` on ``endpoint``, once it says it is listening.

    Its stdout is a pipe this function reads up to that line.

    Raises:
        RuntimeError: It exited before listening.
    """
    proc = spawn(
        "services.recorder",
        "--bus.robot-id",
        robot_id,
        "--bus.connect",
        endpoint,
        "--out-dir",
        out_dir,
        *extra,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    assert proc.stdout is not None
    while True:
        line = proc.stdout.readline()
        if not line:
            proc.wait()
            raise RuntimeError("recorder exited at start-up")
        if "listening" in line:
            return proc


def wait_drained(bus: Bus, robot_id: str, quiet_s: float = 0.6, timeout_s: float = 60.0) -> None:
    """Until the recorder receives no more than heartbeats (at most 10 messages per ``quiet_s``)."""
    deadline = time.monotonic() + timeout_s
    last = -1
    while time.monotonic() < deadline:
        st = recorder_command(bus.session, robot_id, "status", timeout_s=30)
        if last >= 0 and st["received"] - last <= 10:
            return
        last = st["received"]
        time.sleep(quiet_s)


_IDENT5 = np.tile([1.0, 0.0, 0.0, 0.0], (5, 1))


def _jpegs(n: int = 8) -> list[bytes]:
    import cv2

    rng = np.random.default_rng(0)
    out = []
    for i in range(n):
        img = cv2.GaussianBlur(rng.integers(0, 255, (224, 224, 3), dtype=np.uint8), (7, 7), 0)
        cv2.putText(img, str(i), (60, 140), cv2.FONT_HERSHEY_SIMPLEX, 3, (255, 255, 255), 5)
        out.append(cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 90])[1].tobytes())
    return out


class Streams:
    """The collection rig's streams, synthetic, through the topic table.

    Nominal rates: two 224×224 JPEG wrist cameras at 30 Hz each; keypoints, grippers,
    references and q_low at 90 Hz.
    """

    def __init__(self, bus: Bus):
        self.images = _jpegs()
        self.pubs = {
            "cam_left": (bus.publisher(WRIST_CAMERA, side="left"), 30.0),
            "cam_right": (bus.publisher(WRIST_CAMERA, side="right"), 30.0),
            "keypoints": (bus.publisher(KEYPOINTS), 90.0),
            "gripper": (bus.publisher(GRIPPER), 90.0),
            "reference": (bus.publisher(REFERENCE), 90.0),
            "q_low": (bus.publisher(LOWER_BODY), 90.0),
        }
        self.i = 0
        self.achieved_s = 0.0

    def message(self, name: str):
        self.i += 1
        t = now_ns()
        if name.startswith("cam"):
            side = name.split("_")[1]
            return CameraFrame(stamp_ns=t, side=side, data=self.images[self.i % len(self.images)])
        if name == "keypoints":
            return KeypointFrame(
                stamp_ns=t, pos_m=np.full((5, 3), 0.5), quat=_IDENT5, valid=np.ones(5, bool)
            )
        if name == "gripper":
            return GripperState(
                stamp_ns=t, width_m=np.array([0.03, 0.05]), valid=np.array([True, True])
            )
        if name == "reference":
            return Reference(
                stamp_ns=t,
                root_pos_m=np.array([0, 0, 0.79]),
                root_quat=np.array([1, 0, 0, 0]),
                joint_pos=np.zeros(29),
            )
        return LowerBody(stamp_ns=t, joint_pos=np.zeros(15))

    def run(self, duration_s: float, scale: float) -> dict[str, int]:
        """Publish every stream at ``scale`` × nominal for ``duration_s`` [s]; counts per key.

        Each stream keeps its own absolute deadlines (a :class:`~common.realtime.Ticker`
        that never skips ahead: a late stream catches up); the earliest due is sent next.
        ``achieved_s`` is the wall time taken.
        """
        sent = {p.key: 0 for p, _ in self.pubs.values()}
        start = time.perf_counter()
        tickers = {
            name: Ticker(1.0 / (hz * scale), max_lag_s=math.inf, spin_s=0.0)
            for name, (_, hz) in self.pubs.items()
        }
        while True:
            name = min(tickers, key=lambda n: tickers[n].next)
            if tickers[name].next - start >= duration_s:
                break
            sleep_until(tickers[name].next, spin_s=0.0)
            pub = self.pubs[name][0]
            pub.put(self.message(name))
            sent[pub.key] += 1
            tickers[name].advance()
        self.achieved_s = time.perf_counter() - start
        return sent


def replay_cli(
    path: str | Path, endpoint: str, robot_id: str, *args: str, timeout_s: float = 600.0
) -> subprocess.CompletedProcess[str]:
    """``python -m services.recorder.replay path *args`` on the bus at ``endpoint``, to its end."""
    return run_module(
        "services.recorder.replay",
        str(path),
        "--bus.robot-id",
        robot_id,
        "--bus.connect",
        endpoint,
        *args,
        timeout_s=timeout_s,
    )


def replay_json(path: str | Path, endpoint: str, robot_id: str, *args: str) -> tuple[dict, str]:
    """:func:`replay_cli` with ``--no-progress --json``: its summary (the last line) and stderr.

    Raises:
        RuntimeError: The replay failed (the end of its stderr).
    """
    out = replay_cli(path, endpoint, robot_id, "--no-progress", "--json", *args)
    if out.returncode != 0:
        raise RuntimeError(f"replay failed: {out.stderr[-2000:]}")
    return json.loads(out.stdout.strip().splitlines()[-1]), out.stderr


# ---------------------------------------------------------------------- recordings
def data_messages(path: str) -> dict[str, list]:
    """A recording's messages per key, without heartbeats and rejected samples."""
    out: dict[str, list] = {}
    for m in read_recording(path).messages:
        if "/heartbeat/" in m.topic or m.topic.startswith("_rejected/"):
            continue
        out.setdefault(m.topic, []).append(m)
    return out


def compare(orig: dict[str, list], copy: dict[str, list]) -> dict:
    """Per-key comparison of two recordings of the same streams (:func:`data_messages`).

    A message is missing when its payload (which carries its ``seq``) is in ``orig`` and
    not in ``copy``, extra the other way round. Where a key's payloads are equal, the
    timing error of message i is |Δt_copy,i − Δt_orig,i| [ms], Δt being the difference of
    consecutive receive times (``log_time``).
    """
    per_key, errs = {}, []
    missing = extra = 0
    equal = True
    for key in sorted(set(orig) | set(copy)):
        a, b = orig.get(key, []), copy.get(key, [])
        da, db = [m.data for m in a], [m.data for m in b]
        same = da == db
        equal &= same
        sb = set(db)
        miss = [i for i, d in enumerate(da) if d not in sb]
        sa = set(da)
        ext = sum(1 for d in db if d not in sa)
        missing += len(miss)
        extra += ext
        stats = {
            "orig": len(a),
            "copy": len(b),
            "missing": len(miss),
            "extra": ext,
            "payloads_equal": same,
        }
        if miss:  # where in the stream, as a fraction of its length
            stats["missing_at"] = [round(i / max(1, len(a) - 1), 3) for i in miss[:8]]
        if same and len(a) > 1:
            ta = np.array([m.log_time_ns for m in a], dtype=np.int64)
            tb = np.array([m.log_time_ns for m in b], dtype=np.int64)
            e = np.abs(np.diff(tb) - np.diff(ta)) * 1e-6
            errs.append(e)
            stats.update(
                interval_err_ms_p99=round(float(np.percentile(e, 99)), 3),
                interval_err_ms_max=round(float(e.max()), 3),
            )
        name = key.rsplit("/", 2)[-1] if "camera" not in key else "camera/" + key.rsplit("/", 1)[-1]
        per_key[name] = stats
    err = np.concatenate(errs) if errs else np.zeros(1)
    return {
        "messages": sum(len(v) for v in orig.values()),
        "replayed": sum(len(v) for v in copy.values()),
        "missing": missing,
        "extra": extra,
        "payloads_equal": equal,
        "timing_err_ms_p50": round(float(np.percentile(err, 50)), 3),
        "timing_err_ms_p99": round(float(np.percentile(err, 99)), 3),
        "timing_err_ms_max": round(float(err.max()), 3),
        "within_5ms_fraction": round(float(np.mean(err <= 5.0)), 5),
        "per_key": per_key,
    }
