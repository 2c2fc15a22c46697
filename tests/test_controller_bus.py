"""Controller and simulated robot on a real Zenoh bus (loopback, multicast off).

The references come from the real pipeline: scripted human keypoints (a subprocess) →
``python -m services.retarget`` (SKR, a subprocess), which is SIGSTOPped mid-run;
garbage references (NaN, wrong shape, not msgpack) are injected on the reference key
and must be rejected and counted, never used.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import msgpack
import numpy as np

from benchmarks.harness import stop_processes
from common.bus import Bus
from common.messages import Reference, encode
from common.topics import REFERENCE
from services.controller import ControllerConfig, SafetyConfig
from services.controller.service import run as run_controller
from services.robot.service import RobotServiceConfig
from services.robot.service import run as run_robot
from world.g1_sim import SimConfig

ROOT = Path(__file__).resolve().parents[1]


def _garbage_payloads() -> list[bytes]:
    good = Reference(
        stamp_ns=time.time_ns(),
        root_pos_m=np.array([0, 0, 0.78]),
        root_quat=np.array([1, 0, 0, 0]),
        joint_pos=np.zeros(29),
    )
    body = msgpack.unpackb(encode(good))
    nan = dict(body)
    nan["joint_pos"] = {"dtype": "<f8", "shape": [29], "data": np.full(29, np.nan).tobytes()}
    short = dict(body)
    short["joint_pos"] = {"dtype": "<f8", "shape": [12], "data": np.zeros(12).tobytes()}
    nan_b, short_b = msgpack.packb(nan), msgpack.packb(short)
    assert nan_b is not None and short_b is not None
    return [nan_b, short_b, b"\x00not msgpack"]


def test_bus_in_the_loop_sigstop_and_garbage(bus_config, tmp_path):
    log = tmp_path / "ticks.jsonl"
    stop = threading.Event()
    ccfg = ControllerConfig(
        bus=bus_config, log_path=str(log), safety=SafetyConfig(ramp_s=0.5, hold_timeout_s=0.5)
    )
    rcfg = RobotServiceConfig(bus=bus_config, robot=SimConfig(mode="realtime", table=False))
    out: dict = {}
    threads = [
        threading.Thread(
            target=lambda: out.setdefault("robot", run_robot(rcfg, stop)), daemon=True
        ),
        threading.Thread(
            target=lambda: out.setdefault("controller", run_controller(ccfg, stop)), daemon=True
        ),
    ]
    for t in threads:
        t.start()
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    bus_args = ["--bus.connect", bus_config.connect[0], "--bus.robot-id", bus_config.robot_id]
    retarget = subprocess.Popen(
        [sys.executable, "-m", "services.retarget", *bus_args], cwd=ROOT, env=env
    )
    human = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "services.capture.human_motions",
            "--motion",
            "stand",
            "--connect",
            bus_config.connect[0],
            "--robot-id",
            bus_config.robot_id,
        ],
        cwd=ROOT,
        env=env,
    )
    try:
        deadline = time.time() + 40
        while time.time() < deadline:  # wait until the controller is active
            if log.exists() and '"mode": "active"' in log.read_text():
                break
            time.sleep(0.2)
        with Bus(bus_config, "garbage") as bus:
            raw = bus.session.declare_publisher(bus.key(REFERENCE))
            for payload in _garbage_payloads():
                raw.put(payload)
            time.sleep(1.0)
            raw.undeclare()
        t_stop = time.perf_counter()  # the clock of the tick log's "t"
        retarget.send_signal(signal.SIGSTOP)
        time.sleep(1.5)
    finally:
        try:
            killed = stop_processes((retarget, human), timeout_s=10)
        finally:
            stop.set()
            for t in threads:
                t.join(20)
    assert not killed, f"did not exit within 10 s of SIGTERM: {killed}"
    ticks = [json.loads(line) for line in log.read_text().splitlines()]
    modes = [t["mode"] for t in ticks]
    assert "active" in modes
    summary = out["controller"]
    rejected = summary["rejected_references"]
    assert rejected.get("NonFiniteError") == 1 and rejected.get("ShapeError") == 1
    assert rejected.get("DecodeError") == 1
    # The garbage never reached the tracker: no non-finite fault, no fall, until the retarget
    # stopped. (After its SIGCONT at teardown the retarget may still publish a few references from
    # its backlog before it exits: the last fresh reference that counts is the one before the
    # SIGSTOP, or in flight at it.)
    k_last_ref = max(
        i for i, t in enumerate(ticks) if t["ref_age_ticks"] == 0 and t["t"] < t_stop + 0.2
    )
    bad = [
        (i, t["mode"], t["faults"], t["ref_age_ticks"])
        for i, t in enumerate(ticks[: k_last_ref + 1])
        if {"nonfinite", "fall"} & set(t["faults"])
    ]
    assert not bad, bad[:5]
    assert modes[k_last_ref] in ("active", "ramp")
    k_hold = next(i for i in range(k_last_ref, len(ticks)) if modes[i] == "hold")
    assert k_hold - k_last_ref <= 3
    # The robot state stays fresh, so the tracker balances the G1 on the held reference for
    # the 1.5 s of SIGSTOP (three hold timeouts): no damping.
    assert "damping" not in modes[k_hold:], modes[k_hold:][::10]
    assert sum(m == "hold" for m in modes[k_hold:]) >= 60
    assert out["robot"]["commands"] > 50
