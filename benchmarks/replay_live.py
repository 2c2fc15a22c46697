"""A replay onto a live sim stack never drives the robot.

1. **Record.** The sim stack runs as processes on a private router (robot id ``g1``):
   robot bridge (MuJoCo), controller (TWIST2), retarget (SKR), ``human_motions`` (a
   standing human at 90 Hz) and the recorder; router, bridge, controller and retarget at
   the sim profile's SCHED_FIFO priorities. Once the controller is active, the
   recorder records ``--record-s`` seconds, then stops (its file is finalized).
2. **Default replay.** ``python -m services.recorder.replay FILE`` (default options,
   as an operator would run it) while the stack stays live. A watcher subscribed to
   ``bifrost/g1/**`` classifies every sample as *recorded* (its ``(stamp_ns, seq,
   source)`` is in the file under that key) or live. Pass: no recorded reference, robot
   state or joint command is delivered, the bridge's guard counters do not rise, and the
   controller stays active (fraction of its ticks in ``active``, from its tick log).
   Replayed keypoints are delivered (they are capture streams); whether retarget turns
   them into references is reported (``recorded_keypoints_delivered``, and the
   controller's active fraction shows what they did).
3. **Forced replay.** The same file with ``--control --force`` (every control stream,
   onto the live robot id). Reported: recorded joint commands delivered on the command
   key, and the rise of the bridge's guard counters (``info.guard_rejected``,
   ``errors["guard_<reason>"]``) over the replay. Pass: every delivered recorded command
   is rejected. A bridge without the guard has no ``guard_rejected`` in its heartbeat:
   ``guard_present`` is then False and the forced part can only report what reached it.

In every phase the status service's monitor (in this process) reports the fraction of
its polls that found the robot ok and the reasons it gave.

    python -m benchmarks.replay_live [--record-s 20] [--speed 1] [--skip-forced] [--keep-logs]

``default.pass`` is None when the stack is active less than 80 % of the recording phase
(no replay): on an overloaded host the comparison decides nothing.

Prints one JSON line at the end.
"""

from __future__ import annotations

import argparse
import collections
import json
import re
import shutil
import subprocess
import tempfile
import threading
import time
from pathlib import Path

import msgpack
import numpy as np

from benchmarks.harness import loopback_endpoint, replay_json, spawn, stop_processes
from bifrost_cli.profiles import PROGRAMS
from common.bus import BusConfig, open_session
from common.errors import MessageError
from common.messages import Heartbeat, RobotState, decode
from common.realtime import Ticker
from common.topics import HEARTBEAT, JOINT_COMMAND, KEYPOINTS, REFERENCE, ROBOT_STATE
from services.recorder.reader import read_recording

ROBOT = "g1"
CONTROL = {t.name: t.key(ROBOT) for t in (REFERENCE, ROBOT_STATE, JOINT_COMMAND)}
KEYPOINTS_KEY = KEYPOINTS.key(ROBOT)


class Watcher:
    """Every sample under the robot's prefix: (perf_counter [s], key, stamp_ns, seq, source, extra);
    extra is
    the Heartbeat of a heartbeat, the pelvis height [m] of a robot state, else None."""

    def __init__(self, endpoint: str):
        self.session = open_session(BusConfig(robot_id=ROBOT, connect=(endpoint,)))
        self.samples: list[tuple[float, str, int, int, str, object]] = []
        self.errors = collections.Counter()
        self._lock = threading.Lock()
        self._sub = self.session.declare_subscriber(f"bifrost/{ROBOT}/**", self._on_sample)

    def _on_sample(self, sample) -> None:
        t = time.perf_counter()
        key = str(sample.key_expr)
        if "/alive/" in key:
            return
        payload = sample.payload.to_bytes()
        try:  # the wire header only (msgpack in C): a full decode of ~500 messages/s loads the host
            body = msgpack.unpackb(payload)
            stamp, seq, source = int(body["stamp_ns"]), int(body["seq"]), str(body["source"])
            keep = None  # only what the analysis reads
            if body.get("schema") == Heartbeat.SCHEMA:
                keep = decode(payload, Heartbeat)
            elif body.get("schema") == RobotState.SCHEMA and body.get("base_pos_m"):
                keep = float(np.frombuffer(body["base_pos_m"]["data"], "<f8")[2])
        except (MessageError, ValueError, KeyError, TypeError) as err:
            self.errors[type(err).__name__] += 1
            return
        with self._lock:
            self.samples.append((t, key, stamp, seq, source, keep))

    def window(self, t0: float, t1: float) -> list[tuple]:
        with self._lock:
            return [s for s in self.samples if t0 <= s[0] <= t1]

    def close(self) -> None:
        self._sub.undeclare()
        self.session.close()


def recorded_ids(path: str) -> dict[str, set[tuple[int, int, str]]]:
    """Key → the (stamp_ns, seq, source) of every message the file holds on it."""
    out: dict[str, set] = collections.defaultdict(set)
    for m in read_recording(path).messages:
        if m.topic.startswith("_rejected"):
            continue
        try:
            msg = decode(m.data)
        except MessageError:
            continue
        out[m.topic].add((msg.stamp_ns, msg.seq, msg.source))
    return out


def bridge_beats(samples: list[tuple], recorded: dict[str, set]) -> list[Heartbeat]:
    """The live robot bridge's heartbeats (recorded ones, replayed with --control, left out)."""
    key = HEARTBEAT.key(ROBOT, service="robot")
    rec = recorded.get(key, set())
    return [s[5] for s in samples if s[1] == key and (s[2], s[3], s[4]) not in rec]


def guard_counts(beat: Heartbeat | None) -> dict[str, int]:
    if beat is None:
        return {}
    counts = {k: int(v) for k, v in beat.errors.items() if k.startswith("guard_")}
    if "guard_rejected" in beat.info:
        counts["rejected"] = int(beat.info["guard_rejected"])
    counts["commands"] = int(beat.info.get("commands", 0))
    return counts


def rise(before: dict[str, int], after: dict[str, int]) -> dict[str, int]:
    return {k: v - before.get(k, 0) for k, v in after.items() if v - before.get(k, 0)}


def active_fraction(log: Path, t0: float, t1: float) -> tuple[float, dict[str, int]]:
    """Fraction of the controller's ticks in ``active`` within [t0, t1] (perf_counter, same clock),
    and modes."""
    modes: collections.Counter[str] = collections.Counter()
    for line in log.read_text().splitlines():
        try:
            tick = json.loads(line)
        except ValueError:  # the line being written
            continue
        if t0 <= tick["t"] <= t1:
            modes[tick["mode"]] += 1
    n = sum(modes.values())
    return (modes["active"] / n if n else float("nan")), dict(modes)


def phase(
    watcher: Watcher,
    probe: StatusProbe,
    recorded: dict[str, set],
    log: Path,
    t0: float,
    t1: float,
    before: Heartbeat | None,
) -> dict:
    """What reached the live keys in [t0, t1], the bridge's counters over it and the controller's
    modes."""
    samples = watcher.window(t0, t1)
    delivered = collections.Counter()
    for _, key, stamp, seq, source, _ in samples:
        if (stamp, seq, source) in recorded.get(key, ()):
            delivered[key] += 1
    beats = bridge_beats(samples, recorded)
    ctrl_key = HEARTBEAT.key(ROBOT, service="controller")
    ctrl = [
        s[5]
        for s in samples
        if s[1] == ctrl_key and (s[2], s[3], s[4]) not in recorded.get(ctrl_key, ())
    ]
    live = collections.Counter(
        s[1] for s in samples if (s[2], s[3], s[4]) not in recorded.get(s[1], ())
    )
    frac, modes = active_fraction(log, t0, t1)
    live_z = [
        s[5]
        for s in samples
        if s[1] == CONTROL["robot_state"]
        and s[5] is not None
        and (s[2], s[3], s[4]) not in recorded.get(s[1], ())
    ]
    return {
        "recorded_delivered": {name: delivered[key] for name, key in CONTROL.items()},
        "recorded_keypoints_delivered": delivered[KEYPOINTS_KEY],
        "recorded_other_delivered": {
            k.split(f"bifrost/{ROBOT}/", 1)[-1]: n
            for k, n in delivered.items()
            if k not in CONTROL.values() and k != KEYPOINTS_KEY
        },
        "live_hz": {name: round(live[key] / (t1 - t0), 1) for name, key in CONTROL.items()},
        "bridge_counter_rise": rise(
            guard_counts(before), guard_counts(beats[-1] if beats else before)
        ),
        "live_controller_commands": (
            int(ctrl[-1].info.get("commands", 0)) - int(ctrl[0].info.get("commands", 0))
            if len(ctrl) > 1
            else None
        ),
        "guard_present": any("guard_rejected" in b.info for b in beats),
        "controller_active_fraction": round(frac, 4),
        "controller_modes": modes,
        "pelvis_z_min_m": round(min(live_z), 3) if live_z else None,
        "status": probe.window(t0, t1),
    }


class StatusProbe:
    """The status service's monitor, in this process: its robot verdict every ``period_s`` [s]."""

    def __init__(self, endpoint: str, period_s: float = 0.5):
        from services.status import Monitor, StatusConfig

        self.monitor = Monitor(
            StatusConfig(
                bus=BusConfig(robot_id=ROBOT, connect=(endpoint,)),
                name="probe",
                expected=("robot", "controller", "retarget"),
            )
        )
        self.seen: list[tuple[float, bool, list[str]]] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._poll, args=(period_s,), daemon=True)
        self._thread.start()

    def _poll(self, period_s: float) -> None:
        ticker = Ticker(period_s, spin_s=0.0)
        while ticker.wait(self._stop):
            robot = self.monitor.status()["robot"]
            self.seen.append((time.perf_counter(), robot["ok"], robot["why"]))

    def window(self, t0: float, t1: float) -> dict:
        """Fraction of polls with the robot ok, and each reason given (its text up to ':', numbers
        as N),
        with the number of polls that gave it."""
        polls = [p for p in self.seen if t0 <= p[0] <= t1]
        reasons = collections.Counter(
            re.sub(r"\b\d+\b", "N", w.split(":")[0]) for _, _, why in polls for w in why
        )
        return {
            "robot_ok_fraction": round(sum(ok for _, ok, _ in polls) / len(polls), 3)
            if polls
            else None,
            "why": dict(reasons.most_common()),
        }

    def close(self) -> None:
        self._stop.set()
        self._thread.join(5)
        self.monitor.close()


def rt_priority(program: str) -> list[str]:
    """``--rt-priority N`` as the sim profile runs ``program`` (SCHED_FIFO; needs root, else a
    warning)."""
    args = PROGRAMS[program].args
    i = args.index("--rt-priority")
    return list(args[i : i + 2])


def wait_active(log: Path, timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if log.exists() and '"mode": "active"' in log.read_text()[-4000:]:
            return True
        time.sleep(0.5)
    return False


def main() -> None:
    ap = argparse.ArgumentParser(description=(__doc__ or "").split("\n\n")[0])
    ap.add_argument("--record-s", type=float, default=20.0, help="length of the live recording [s]")
    ap.add_argument("--speed", type=float, default=1.0, help="replay speed")
    ap.add_argument("--skip-forced", action="store_true", help="only the default replay")
    ap.add_argument("--startup-timeout-s", type=float, default=120.0)
    ap.add_argument(
        "--keep-logs", action="store_true", help="keep the services' logs, tick log and recording"
    )
    args = ap.parse_args()

    tmp = Path(tempfile.mkdtemp(prefix="bifrost_replay_live_"))
    endpoint = loopback_endpoint()
    log = tmp / "ticks.jsonl"
    bus = ["--bus.connect", endpoint, "--bus.robot-id", ROBOT]
    procs: dict[str, subprocess.Popen] = {}

    def start(name: str, module: str, *argv: str) -> None:
        procs[name] = spawn(module, *argv, log=tmp / f"{name}.log", start_new_session=True)

    def stop(name: str) -> None:
        stop_processes([procs.pop(name)])

    result: dict = {"load_before": open("/proc/loadavg").read().split()[:3]}
    watcher = probe = None
    try:
        start("router", "common.router", "--listen", endpoint, *rt_priority("router"))
        time.sleep(1.0)
        start("robot", "services.robot", *bus, *rt_priority("robot"))
        start(
            "controller",
            "services.controller",
            *bus,
            "--log-path",
            str(log),
            *rt_priority("controller"),
        )
        start("retarget", "services.retarget", *bus, *rt_priority("retarget"))
        start(
            "human",
            "services.capture.human_motions",
            "--motion",
            "stand",
            "--connect",
            endpoint,
            "--robot-id",
            ROBOT,
        )
        watcher = Watcher(endpoint)
        probe = StatusProbe(endpoint)
        t_up = time.perf_counter()
        if not wait_active(log, args.startup_timeout_s):
            raise RuntimeError(
                f"the controller was not active within {args.startup_timeout_s} s; logs in {tmp}"
            )
        result["startup_s"] = round(time.perf_counter() - t_up, 1)

        # 1. Record the live stack.
        start(
            "recorder",
            "services.recorder",
            *bus,
            "--out-dir",
            str(tmp / "rec"),
            "--autostart",
            "--task",
            "live",
        )
        time.sleep(2.0)  # the recorder's start-up
        t_rec = time.perf_counter()
        time.sleep(args.record_s)
        frac, modes = active_fraction(log, t_rec, time.perf_counter())
        result["baseline"] = {
            "controller_active_fraction": round(frac, 4),
            "controller_modes": modes,
            "status": probe.window(t_rec, time.perf_counter()),
        }
        stop("recorder")
        (path,) = sorted((tmp / "rec").glob("*.mcap"))
        recorded = recorded_ids(str(path))
        result["recording"] = {
            "file": str(path),
            "messages": sum(len(v) for v in recorded.values()),
            "by_topic": {
                k.split(f"bifrost/{ROBOT}/", 1)[-1]: len(v) for k, v in sorted(recorded.items())
            },
        }
        time.sleep(1.0)

        # 2. Default replay onto the live stack.
        before = (bridge_beats(watcher.window(0, time.perf_counter()), recorded) or [None])[-1]
        t0 = time.perf_counter()
        rep, _ = replay_json(path, endpoint, ROBOT, "--speed", str(args.speed))
        time.sleep(1.0)
        t1 = time.perf_counter()
        oldest_s = (time.time_ns() - min(s for s, _, _ in recorded[KEYPOINTS_KEY])) * 1e-9
        result["default"] = {
            "published": rep["published"],
            "skipped_by_topic": rep["skipped_by_topic"],
            "keypoint_age_at_end_s": round(oldest_s, 1),
            **phase(watcher, probe, recorded, log, t0, t1, before),
        }
        d = result["default"]
        # "Stays active": no worse than the same stack without a replay (the recording phase), on
        # this machine; a stack that is not active most of the time without a replay decides nothing
        # (None).
        base_frac = result["baseline"]["controller_active_fraction"]
        d["pass"] = (
            (
                not any(d["recorded_delivered"].values())
                and not d["bridge_counter_rise"].get("rejected", 0)
                and d["controller_active_fraction"] >= base_frac - 0.05
            )
            if base_frac >= 0.8
            else None
        )

        # 3. Control streams forced onto the live robot id.
        if not args.skip_forced:
            before = (bridge_beats(watcher.window(0, time.perf_counter()), recorded) or [None])[-1]
            t0 = time.perf_counter()
            rep, _ = replay_json(
                path, endpoint, ROBOT, "--speed", str(args.speed), "--control", "--force"
            )
            time.sleep(1.5)  # two bridge heartbeats after the last replayed command
            t1 = time.perf_counter()
            f = {
                "published": rep["published"],
                "commands_in_file": len(recorded[CONTROL["joint_command"]]),
                **phase(watcher, probe, recorded, log, t0, t1, before),
            }
            sent = f["recorded_delivered"]["joint_command"]
            rejected = f["bridge_counter_rise"].get("rejected", 0)
            f["commands_delivered_vs_rejected"] = (
                f"{sent} delivered, {rejected} rejected by the guard"
            )
            f["pass"] = f["guard_present"] and sent > 0 and rejected >= sent
            result["forced"] = f
    finally:
        if probe is not None:
            probe.close()
        if watcher is not None:
            watcher.close()
        for name in reversed(list(procs)):
            stop(name)
    result["load_after"] = open("/proc/loadavg").read().split()[:3]
    if args.keep_logs:
        result["logs"] = str(tmp)
    else:
        shutil.rmtree(tmp, ignore_errors=True)
    d = result["default"]
    print(
        "baseline (recording, no replay): controller active"
        f" {result['baseline']['controller_active_fraction']:.1%}"
        f" {result['baseline']['controller_modes']}; status {result['baseline']['status']}"
    )
    print(
        f"default replay: {d['published']} published, skipped {d['skipped_by_topic']}; recorded"
        f" control samples delivered {d['recorded_delivered']}; recorded keypoints delivered"
        f" {d['recorded_keypoints_delivered']} (up to {d['keypoint_age_at_end_s']} s old); bridge"
        f" counters {d['bridge_counter_rise']}; controller active"
        f" {d['controller_active_fraction']:.1%} {d['controller_modes']}; live rates {d['live_hz']}"
        f" Hz; pelvis min {d['pelvis_z_min_m']} m; status {d['status']}"
    )
    if "forced" in result:
        f = result["forced"]
        print(
            f"forced replay: {f['commands_delivered_vs_rejected']} (guard present:"
            f" {f['guard_present']}); bridge counters {f['bridge_counter_rise']}; controller active"
            f" {f['controller_active_fraction']:.1%} {f['controller_modes']}; pelvis min"
            f" {f['pelvis_z_min_m']} m; status {f['status']}"
        )
    print(json.dumps(result), flush=True)


if __name__ == "__main__":
    main()
