"""Recorder under load: maximum sustained lossless rate, CPU at nominal load, SIGKILL
loss window and replay timing error.

The recorder runs as its own process (``python -m services.recorder``) behind a Zenoh
router on loopback; this process publishes synthetic streams through the real topic
table: two 224×224 JPEG wrist cameras, keypoints, grippers, references and q_low.
Nominal load is the paper's collection rig: cameras 30 Hz each, the rest 90 Hz. The
ramp multiplies every rate until the recorder loses a message or this publisher cannot
keep the rate; a step counts as lossless when every published message is in the file.

Prints one line per measurement, the last line JSON.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from common.bus import Bus, BusConfig, open_session  # noqa: E402
from common.messages import (  # noqa: E402
    CameraFrame,
    GripperState,
    KeypointFrame,
    LowerBody,
    Reference,
    now_ns,
)
from common.topics import GRIPPER, KEYPOINTS, LOWER_BODY, REFERENCE, WRIST_CAMERA  # noqa: E402
from services.recorder.control import recorder_command  # noqa: E402
from services.recorder.reader import read_recording  # noqa: E402
from services.recorder.replay import ReplayConfig, replay  # noqa: E402

ROBOT = "bench"
IDENT5 = np.tile([1.0, 0.0, 0.0, 0.0], (5, 1))


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def jpegs(n: int = 8) -> list[bytes]:
    rng = np.random.default_rng(0)
    out = []
    for i in range(n):
        img = cv2.GaussianBlur(rng.integers(0, 255, (224, 224, 3), dtype=np.uint8), (7, 7), 0)
        cv2.putText(img, str(i), (60, 140), cv2.FONT_HERSHEY_SIMPLEX, 3, (255, 255, 255), 5)
        out.append(cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 90])[1].tobytes())
    return out


class Streams:
    """Synthetic capture + retarget streams through the topic table."""

    def __init__(self, bus: Bus):
        self.images = jpegs()
        self.pubs = {
            "cam_left": (bus.publisher(WRIST_CAMERA, side="left"), 30.0),
            "cam_right": (bus.publisher(WRIST_CAMERA, side="right"), 30.0),
            "keypoints": (bus.publisher(KEYPOINTS), 90.0),
            "gripper": (bus.publisher(GRIPPER), 90.0),
            "reference": (bus.publisher(REFERENCE), 90.0),
            "q_low": (bus.publisher(LOWER_BODY), 90.0),
        }
        self.i = 0

    def message(self, name: str):
        self.i += 1
        t = now_ns()
        if name.startswith("cam"):
            side = name.split("_")[1]
            return CameraFrame(stamp_ns=t, side=side, data=self.images[self.i % len(self.images)])
        if name == "keypoints":
            return KeypointFrame(
                stamp_ns=t, pos_m=np.full((5, 3), 0.5), quat=IDENT5, valid=np.ones(5, bool)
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
        """Publish every stream at ``scale`` × nominal for ``duration_s``; returns counts per key."""
        sent = {p.key: 0 for p, _ in self.pubs.values()}
        start = time.monotonic()
        due = {name: start for name in self.pubs}
        period = {name: 1.0 / (hz * scale) for name, (_, hz) in self.pubs.items()}
        while True:
            name = min(due, key=due.get)
            t = due[name]
            if t - start >= duration_s:
                break
            delay = t - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            pub = self.pubs[name][0]
            pub.put(self.message(name))
            sent[pub.key] += 1
            due[name] = t + period[name]
        self.achieved_s = time.monotonic() - start
        return sent


def cpu_seconds(pid: int) -> float:
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def count_recorded(path: str, keys) -> dict[str, int]:
    rec = read_recording(path)
    return {k: len(rec.by_topic(k)) for k in keys}


def start_recorder(endpoint: str, out_dir: str, *extra: str) -> subprocess.Popen:
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "services.recorder",
            "--bus.robot-id",
            ROBOT,
            "--bus.connect",
            endpoint,
            "--out-dir",
            out_dir,
            *extra,
        ],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    while True:
        line = proc.stdout.readline()
        if not line:
            raise RuntimeError("recorder exited at start-up")
        if "listening" in line:
            return proc


def episode(bus: Bus, streams: Streams, duration_s: float, scale: float, pid: int) -> dict:
    reply = recorder_command(bus.session, ROBOT, "start", task=f"load x{scale:g}")
    time.sleep(0.2)
    c0, t0 = cpu_seconds(pid), time.monotonic()
    sent = streams.run(duration_s, scale)
    cpu = (cpu_seconds(pid) - c0) / (time.monotonic() - t0) * 100
    time.sleep(0.5)
    deadline = time.monotonic() + 30
    last = -1
    while time.monotonic() < deadline:  # wait until the recorder drained its queue
        st = recorder_command(bus.session, ROBOT, "status")
        if st["received"] == last:
            break
        last = st["received"]
        time.sleep(0.5)
    stop = recorder_command(bus.session, ROBOT, "stop", timeout_s=30)
    got = {k: 0 for k in sent}
    for f in stop["files"]:
        for k, n in count_recorded(f, sent).items():
            got[k] += n
    total = sum(sent.values())
    return {
        "scale": scale,
        "target_msgs_per_s": round(sum(hz for _, hz in streams.pubs.values()) * scale, 1),
        "achieved_msgs_per_s": round(total / streams.achieved_s, 1),
        "sent": total,
        "lost": total - sum(got.values()),
        "lost_by_key": {k.rsplit("/", 2)[-1]: sent[k] - got[k] for k in sent if sent[k] != got[k]},
        "recorder_cpu_percent": round(cpu, 1),
        "file": reply["file"],
        "files": stop["files"],
    }


def replay_timing(bus_cfg: BusConfig, bus: Bus, path: str) -> dict:
    """Replay the nominal file into a new episode and compare (see benchmarks/record_replay.py)."""
    from benchmarks.record_replay import compare, data_messages, wait_drained

    recorder_command(bus.session, ROBOT, "start", task="replayed")
    time.sleep(0.3)
    rep = replay(
        ReplayConfig(file=path, bus=bus_cfg, progress=False, control=True, force=True)
    )  # references too
    wait_drained(bus)
    stop = recorder_command(bus.session, ROBOT, "stop", timeout_s=30)
    result = compare(data_messages(path), data_messages(stop["files"][0]))
    result.pop("per_key")
    return {
        **result,
        "identical_per_key": result["payloads_equal"] and result["missing"] == 0,
        "interval_err_ms_p99": result["timing_err_ms_p99"],
        "interval_err_ms_max": result["timing_err_ms_max"],
        "replay_late_ms_p99": round(rep.late_ms_p99, 3),
    }


def sigkill_window(endpoint: str, bus: Bus, out_dir: str) -> dict:
    proc = start_recorder(endpoint, out_dir, "--autostart", "--task", "kill")
    pub = bus.publisher(KEYPOINTS)
    sent = []
    for i in range(300):
        sent.append(
            (
                time.monotonic(),
                pub.put(
                    KeypointFrame(
                        stamp_ns=now_ns(),
                        pos_m=np.full((5, 3), i * 1e-3),
                        quat=IDENT5,
                        valid=np.ones(5, bool),
                    )
                ),
            )
        )
        time.sleep(1 / 90)
    t_kill = time.monotonic()
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    part = next(Path(out_dir).glob("*.mcap.part"))
    got = [m.data for m in read_recording(part).by_topic(KEYPOINTS.key(ROBOT))]
    prefix_ok = got == [p for _, p in sent[: len(got)]]
    lost = len(sent) - len(got)
    window = t_kill - sent[len(got)][0] if lost else 0.0
    js = subprocess.run(
        ["node", str(ROOT / "tests/js/read_mcap.cjs"), str(part)], capture_output=True, text=True
    )
    js_count = (
        sum(1 for m in json.loads(js.stdout)["messages"] if m["topic"] == KEYPOINTS.key(ROBOT))
        if js.returncode == 0
        else None
    )
    restart = start_recorder(endpoint, out_dir, "--duration-s", "0.2")
    restart.wait(timeout=60)
    recovered = read_recording(part.with_name(part.name.removesuffix(".part")))
    return {
        "sent": len(sent),
        "in_file": len(got),
        "prefix_identical": prefix_ok,
        "lost_window_s": round(window, 3),
        "independent_reader_count": js_count,
        "recovered_finalized": recovered.finalized,
        "recovered_count": len(recovered.by_topic(KEYPOINTS.key(ROBOT))),
    }


def main() -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = open_session(BusConfig(mode="router", listen=(endpoint,), connect=()))
    bus_cfg = BusConfig(robot_id=ROBOT, connect=(endpoint,))
    out = tempfile.mkdtemp(prefix="bifrost_recorder_load_")
    rec = start_recorder(endpoint, out)
    result: dict = {}
    try:
        with Bus(bus_cfg, "bench") as bus:
            streams = Streams(bus)
            nominal = episode(bus, streams, 10.0, 1.0, rec.pid)
            print(
                "nominal",
                json.dumps({k: v for k, v in nominal.items() if k != "files"}),
                flush=True,
            )
            best = nominal["achieved_msgs_per_s"] if nominal["lost"] == 0 else 0.0
            scale = 2.0
            while scale <= 64:
                step = episode(bus, streams, 4.0, scale, rec.pid)
                print(
                    "ramp",
                    json.dumps({k: v for k, v in step.items() if k not in ("files", "file")}),
                    flush=True,
                )
                publisher_limited = step["achieved_msgs_per_s"] < 0.9 * step["target_msgs_per_s"]
                if step["lost"] == 0:
                    best = max(best, step["achieved_msgs_per_s"])
                if step["lost"] or publisher_limited:
                    result["ramp_stopped_by"] = (
                        "loss" if step["lost"] else "publisher (this process) at its limit"
                    )
                    break
                scale *= 2
            timing = replay_timing(bus_cfg, bus, nominal["files"][0])
            print("replay", json.dumps(timing), flush=True)
        rec.send_signal(signal.SIGTERM)
        rec.wait(timeout=30)
        with Bus(bus_cfg, "bench-kill") as bus:
            kill = sigkill_window(endpoint, bus, tempfile.mkdtemp(prefix="bifrost_kill_"))
        print("sigkill", json.dumps(kill), flush=True)
    finally:
        if rec.poll() is None:
            rec.kill()
        router.close()
    result.update(
        {
            "max_lossless_msgs_per_s": best,
            "nominal_msgs_per_s": nominal["achieved_msgs_per_s"],
            "nominal_lost": nominal["lost"],
            "nominal_cpu_percent": nominal["recorder_cpu_percent"],
            "replay_interval_err_ms_p99": timing["interval_err_ms_p99"],
            "replay_interval_err_ms_max": timing["interval_err_ms_max"],
            "replay_identical_per_key": timing["identical_per_key"],
            "sigkill_lost_window_s": kill["lost_window_s"],
            "sigkill_recovered": kill["recovered_finalized"]
            and kill["recovered_count"] == kill["in_file"],
        }
    )
    print(json.dumps(result), flush=True)


if __name__ == "__main__":
    main()
