"""The robot bridge's guard against a second command publisher.

Router, simulated G1 bridge (realtime), TWIST2 controller and a synthetic standing
reference (50 Hz) run in this process on loopback. Once the controller is active:

1. a clean phase measures the live controller alone: its largest q_des change between
   consecutive commands (what ``GuardConfig.max_step_rad`` must stay above) and whether
   the guard clamps or rejects any of it;
2. a second publisher sends each kind of bad command at ``--rate-hz`` for ``--phase-s``:
   ``stale`` (1 s and 20 min old), ``future`` (1 h ahead), ``foreign`` (source "replay"),
   ``sequence`` (seq behind the live controller's), and, claiming the controller's
   source with the seq after the live controller's last (the strongest spoofer without
   the secured profile's ACL): ``limit`` (every q_des 1 rad beyond its upper limit),
   ``gains`` (10x kp and kd), ``step`` (1 rad from the live q_des on every joint with
   room). Per kind: sent, rejected by reason, clamped by kind, from the bridge heartbeat.
   ``sequence`` and the spoofs make the guard see two senders on the controller's
   identity: the first spoof may be applied (clamped), then both are refused
   (``contested``) for the guard's ``contest_s`` while the bridge's standby holds the
   robot; ``RECOVER_S`` after each phase the live controller must be applied again;
3. ``--estops`` e-stops, each re-armed 30 ms later: the latency from the SafetyCommand's
   stamp to the bridge's damping command returning from the backend (the bridge's
   ``info.estop_latency_ms``, same host clock).

Printed: the per-kind table, the bridge's applied-command rate, the controller's mode
fractions and the lowest pelvis height per phase, the e-stop latencies, the load. Last
line: one JSON object.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from benchmarks.harness import router
from common.bus import Bus, BusConfig
from common.g1 import POS_LOWER, POS_UPPER
from common.messages import JointCommand, SafetyCommand, encode, now_ns
from common.topics import HEARTBEAT, JOINT_COMMAND, ROBOT_STATE, SAFETY
from services.capture import synthetic
from services.controller import ControllerConfig, SafetyConfig
from services.controller.service import run as run_controller
from services.robot.mujoco_sim import SimConfig
from services.robot.service import RobotServiceConfig
from services.robot.service import run as run_robot

KINDS = ("stale", "future", "foreign", "sequence", "limit", "gains", "step")
# after each phase: the guard's contest_s (1 s) and the 2 s window of the applied-rate meter
RECOVER_S = 3.0


class Rig:
    """Router, bridge, controller, reference and a monitor on one loopback bus.

    Args:
        tmp: Where the controller's tick log goes.
        motion: The synthetic reference (looped).
        endpoint: An existing router; None starts one on a free loopback port.
    """

    def __init__(self, tmp: Path, motion: str = "stand", endpoint: str | None = None):
        self._router = contextlib.ExitStack()
        if endpoint is None:
            endpoint = self._router.enter_context(router())
        self.bus_cfg = BusConfig(robot_id="bench", connect=(endpoint,))
        self.log = tmp / "ticks.jsonl"
        self.stop = threading.Event()
        self.out: dict = {}
        ccfg = ControllerConfig(
            bus=self.bus_cfg, log_path=str(self.log), safety=SafetyConfig(ramp_s=0.5)
        )
        rcfg = RobotServiceConfig(bus=self.bus_cfg, robot=SimConfig(mode="realtime", table=False))
        self.lock = threading.Lock()
        self.beats: dict[str, dict] = {}
        self.live: JointCommand | None = None
        self.live_steps: list[
            tuple[float, float]
        ] = []  # (perf_counter, max |dq_des|) of consecutive live commands
        self.z: list[tuple[float, float]] = []  # (perf_counter, pelvis height)
        self.mon = Bus(self.bus_cfg, "monitor")
        for svc in ("robot", "controller"):
            self.mon.subscriber(HEARTBEAT, callback=self._on_beat, service=svc)
        self.mon.subscriber(ROBOT_STATE, callback=self._on_state)
        self.mon.subscriber(JOINT_COMMAND, callback=self._on_command)
        self.rogue = self.mon.session.declare_publisher(
            self.mon.key(JOINT_COMMAND), **JOINT_COMMAND.qos.publisher_kwargs()
        )
        self.safety = self.mon.publisher(SAFETY)
        self.threads = [
            threading.Thread(
                target=lambda: self.out.setdefault("robot", run_robot(rcfg, self.stop))
            ),
            threading.Thread(
                target=lambda: self.out.setdefault("controller", run_controller(ccfg, self.stop))
            ),
            threading.Thread(
                target=lambda: synthetic.publish(
                    motion, self.bus_cfg, duration_s=3600, loop=True, stop=self.stop
                )
            ),
        ]
        for t in self.threads:
            t.start()

    def _on_beat(self, hb) -> None:
        with self.lock:
            self.beats[hb.service] = {
                "state": hb.state,
                "errors": dict(hb.errors),
                "info": dict(hb.info),
                "rates_hz": dict(hb.rates_hz),
                "t": time.perf_counter(),
            }

    def _on_state(self, s) -> None:
        with self.lock:
            self.z.append((time.perf_counter(), float(s.base_pos_m[2])))

    def _on_command(self, c: JointCommand) -> None:
        if c.mode == "rogue":
            return
        with self.lock:
            if (
                self.live is not None
                and c.seq == self.live.seq + 1
                and c.mode == self.live.mode == "active"
            ):
                self.live_steps.append(
                    (time.perf_counter(), float(np.max(np.abs(c.q_des - self.live.q_des))))
                )
            self.live = c

    def beat(self, service: str, after: float | None = None, timeout_s: float = 3.0) -> dict:
        """The newest heartbeat of ``service``, received after ``after`` (perf_counter) if given."""
        deadline = time.perf_counter() + timeout_s
        while time.perf_counter() < deadline:
            with self.lock:
                b = self.beats.get(service)
            if b is not None and (after is None or b["t"] > after):
                return b
            time.sleep(0.02)
        raise TimeoutError(f"no heartbeat of {service!r} within {timeout_s} s")

    def wait_active(self, timeout_s: float = 60.0) -> None:
        deadline = time.perf_counter() + timeout_s
        while time.perf_counter() < deadline:
            if self.beats.get("controller", {}).get("state") == "active":
                return
            time.sleep(0.1)
        raise TimeoutError("the controller did not become active")

    def newest_live(self) -> JointCommand:
        """The newest live (not rogue) command; RuntimeError before the first."""
        with self.lock:
            live = self.live
        if live is None:
            raise RuntimeError("no live command from the controller yet")
        return live

    def bad_command(self, kind: str) -> JointCommand:
        """One bad command of ``kind``, built from the newest live command."""
        live = self.newest_live()
        t = now_ns()
        seq, src, q, kp, kd = live.seq + 1, "controller", live.q_des, live.kp, live.kd
        if kind == "stale":
            t -= int(1e9) if np.random.rand() < 0.5 else int(20 * 60e9)
        elif kind == "future":
            t += int(3600e9)
        elif kind == "foreign":
            src = "replay"
        elif kind == "sequence":
            seq = live.seq - 10
        elif kind == "limit":
            q = POS_UPPER + 1.0
        elif kind == "gains":
            kp, kd = 10 * live.kp, 10 * live.kd
        elif kind == "step":
            up, down = q + 1.0 < POS_UPPER, q - 1.0 > POS_LOWER
            q = np.where(up, q + 1.0, np.where(down, q - 1.0, q))
        return JointCommand(stamp_ns=t, seq=seq, source=src, mode="rogue", q_des=q, kp=kp, kd=kd)

    def send_bad(self, kind: str, n: int, rate_hz: float) -> None:
        """``n`` bad commands, each 5 ms after a live command (so a spoofed seq is the next one)."""
        for _ in range(n):
            seq0 = self.newest_live().seq
            deadline = time.perf_counter() + 0.2
            while time.perf_counter() < deadline:
                if self.newest_live().seq != seq0:
                    break
                time.sleep(0.001)
            time.sleep(0.005)
            self.rogue.put(encode(self.bad_command(kind)))
            time.sleep(1.0 / rate_hz)

    def estop_pulse(self, hold_s: float = 0.03) -> None:
        self.safety.put(SafetyCommand(stamp_ns=now_ns(), action="estop", reason="benchmark"))
        time.sleep(hold_s)
        self.safety.put(SafetyCommand(stamp_ns=now_ns(), action="rearm", reason="benchmark"))

    def min_z(self, t0: float, t1: float) -> float:
        with self.lock:
            z = [h for t, h in self.z if t0 <= t <= t1]
        return min(z) if z else float("nan")

    def close(self) -> None:
        self.stop.set()
        try:
            self.rogue.undeclare()
            self.mon.close()
        finally:
            for t in self.threads:
                t.join(20)
            self._router.close()

    def ticks(self) -> list[dict]:
        return [json.loads(line) for line in self.log.read_text().splitlines()]


def counters(beat: dict) -> dict:
    info, err = beat["info"], beat["errors"]
    clamps = dict(kv.split("=") for kv in info["guard_clamps"].split(","))
    return {
        **{
            f"rejected_{r}": err.get(f"guard_{r}", 0)
            for r in ("stale", "future", "foreign", "sequence", "contested", "estop")
        },
        **{f"clamp_{k}": int(v) for k, v in clamps.items()},
        "clamped": info["guard_clamped"],
        "applied": info["commands"],
        "standby_takeovers": info["command_timeouts"],
    }


def delta(a: dict, b: dict) -> dict:
    return {k: b[k] - a[k] for k in a if b[k] != a[k]}


def modes(ticks: list[dict], t0: float, t1: float) -> dict:
    m = [x["mode"] for x in ticks if t0 <= x["t"] <= t1]
    return {k: round(m.count(k) / len(m), 3) for k in sorted(set(m))} if m else {}


def main() -> None:
    p = argparse.ArgumentParser(description=(__doc__ or "").partition("\n")[0])
    p.add_argument("--clean-s", type=float, default=5.0)
    p.add_argument("--phase-s", type=float, default=3.0)
    p.add_argument("--rate-hz", type=float, default=10.0)
    p.add_argument("--estops", type=int, default=20)
    p.add_argument(
        "--motion",
        default="stand",
        choices=sorted(synthetic.MOTIONS),
        help="the live reference (synthetic, looped); tour measures the live steps of walking",
    )
    a = p.parse_args()
    load0 = [round(x, 2) for x in os.getloadavg()]
    with tempfile.TemporaryDirectory() as tmp:
        rig = Rig(Path(tmp), a.motion)
        try:
            rig.wait_active()
            t0 = time.perf_counter()
            c0 = counters(rig.beat("robot", after=t0))
            time.sleep(a.clean_s)
            t1 = time.perf_counter()
            b1 = rig.beat("robot", after=t1)
            c1 = counters(b1)
            phases = {
                "clean": {
                    "t": (t0, t1),
                    "guard": delta(c0, c1),
                    "command_hz": b1["rates_hz"]["command"],
                }
            }
            steps = np.array([d for t, d in rig.live_steps if t0 <= t <= t1])
            n = max(1, int(a.phase_s * a.rate_hz))
            for kind in KINDS:
                ta = time.perf_counter()
                ca = counters(rig.beat("robot", after=ta))
                rig.send_bad(kind, n, a.rate_hz)
                tb = time.perf_counter()
                bb = rig.beat("robot", after=tb + 0.05)
                time.sleep(
                    RECOVER_S
                )  # a contested identity is trusted again contest_s after the spoofer's last
                br = rig.beat("robot", after=time.perf_counter())
                phases[kind] = {
                    "t": (ta, tb),
                    "sent": n,
                    "guard": delta(ca, counters(bb)),
                    "command_hz": bb["rates_hz"]["command"],
                    "recovered": br["info"]["command_source"] == "controller"
                    and not br["info"]["standby"]
                    and br["rates_hz"]["command"] > 40,
                    "t_after": (tb, time.perf_counter()),
                }
            t_bad_end = time.perf_counter()
            latencies = []
            for _ in range(a.estops):
                before = rig.beat("robot")["info"].get("estops", 0)
                rig.estop_pulse()
                deadline = time.perf_counter() + 3.0
                while time.perf_counter() < deadline:
                    info = rig.beat("robot")["info"]
                    if info.get("estops", 0) > before:
                        latencies.append(info["estop_latency_ms"])
                        break
                    time.sleep(0.02)
                time.sleep(0.2)
            t_end = time.perf_counter()
            ctrl_state = rig.beat("controller")["state"]
        finally:
            rig.close()
        ticks = rig.ticks()
    robot = rig.out.get("robot", {})
    print(
        f"live controller alone ({a.clean_s:.0f} s, {a.motion}): max |dq_des| between consecutive"
        f" active commands {steps.max():.4f} rad (p99 {np.percentile(steps, 99):.4f},"
        f" n={steps.size}); guard {phases['clean']['guard']}; applied"
        f" {phases['clean']['command_hz']:.1f} Hz; modes {modes(ticks, t0, t1)}; lowest pelvis"
        f" {rig.min_z(t0, t1):.3f} m"
    )
    for kind in KINDS:
        ph = phases[kind]
        print(
            f"{kind:9s} sent {ph['sent']:3d}  guard {ph['guard']}  applied {ph['command_hz']:.1f}"
            f" Hz  modes {modes(ticks, *ph['t'])}  lowest pelvis"
            f" {rig.min_z(ph['t'][0], ph['t_after'][1]):.3f} m  live controller applied again"
            f" {RECOVER_S:.1f} s after: {ph['recovered']}"
        )
    lat = np.array(latencies)
    print(
        f"e-stop publish -> damping applied: n={lat.size}, p50 {np.median(lat):.2f} ms, "
        f"max {lat.max():.2f} ms (state period 5 ms)"
    )
    load1 = [round(x, 2) for x in os.getloadavg()]
    print(f"load average before {load0}, after {load1}")
    summary = {
        "motion": a.motion,
        "live_max_step_rad": float(steps.max()),
        "live_step_p99_rad": float(np.percentile(steps, 99)),
        "clean_guard": phases["clean"]["guard"],
        "kinds": {
            k: {
                "sent": phases[k]["sent"],
                **phases[k]["guard"],
                "command_hz": phases[k]["command_hz"],
                "min_pelvis_m": rig.min_z(phases[k]["t"][0], phases[k]["t_after"][1]),
                "modes": modes(ticks, *phases[k]["t"]),
                "recovered": phases[k]["recovered"],
            }
            for k in KINDS
        },
        "min_pelvis_m_bad_phases": rig.min_z(t0, t_bad_end),
        "min_pelvis_m_estops": rig.min_z(t_bad_end, t_end),
        "modes_bad_phases": modes(ticks, t0, t_bad_end),
        "controller_state_end": ctrl_state,
        "estop_latency_ms": {
            "n": int(lat.size),
            "p50": float(np.median(lat)),
            "max": float(lat.max()),
            "all": [round(x, 3) for x in latencies],
        },
        "bridge": {
            k: robot.get(k)
            for k in (
                "commands",
                "guard_rejected",
                "guard_clamped",
                "guard_clamps",
                "command_timeouts",
                "sim_rtf",
                "command_latency_p99_ms",
            )
        },
        "load_avg_before": load0,
        "load_avg_after": load1,
    }
    print(json.dumps(summary))


if __name__ == "__main__":
    main()
