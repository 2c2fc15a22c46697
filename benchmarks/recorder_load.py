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

import argparse
import json
import os
import signal
import subprocess
import tempfile
import time
from pathlib import Path

import numpy as np

from benchmarks import harness
from common.bus import Bus, BusConfig
from common.messages import KeypointFrame, now_ns
from common.realtime import Ticker
from common.topics import KEYPOINTS
from services.recorder.control import recorder_command
from services.recorder.reader import read_recording
from services.recorder.replay import ReplayConfig, replay

ROBOT = "bench"
IDENT5 = np.tile([1.0, 0.0, 0.0, 0.0], (5, 1))


def cpu_seconds(pid: int) -> float:
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def count_recorded(path: str, keys) -> dict[str, int]:
    rec = read_recording(path)
    return {k: len(rec.by_topic(k)) for k in keys}


def episode(bus: Bus, streams: harness.Streams, duration_s: float, scale: float, pid: int) -> dict:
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
    """Replay the nominal file into a new episode and compare (as record_replay.py does)."""
    recorder_command(bus.session, ROBOT, "start", task="replayed")
    time.sleep(0.3)
    rep = replay(
        ReplayConfig(file=path, bus=bus_cfg, progress=False, control=True, force=True)
    )  # references too
    harness.wait_drained(bus, ROBOT)
    stop = recorder_command(bus.session, ROBOT, "stop", timeout_s=30)
    result = harness.compare(harness.data_messages(path), harness.data_messages(stop["files"][0]))
    result.pop("per_key")
    return {
        **result,
        "identical_per_key": result["payloads_equal"] and result["missing"] == 0,
        "interval_err_ms_p99": result["timing_err_ms_p99"],
        "interval_err_ms_max": result["timing_err_ms_max"],
        "replay_late_ms_p99": round(rep.late_ms_p99, 3),
    }


def sigkill_window(endpoint: str, bus: Bus, out_dir: str) -> dict:
    proc = harness.start_recorder(endpoint, out_dir, ROBOT, "--autostart", "--task", "kill")
    pub = bus.publisher(KEYPOINTS)
    sent = []
    ticker = Ticker(1 / 90, spin_s=0.0)
    for i in range(300):
        ticker.wait()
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
    t_kill = time.monotonic()
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    part = next(Path(out_dir).glob("*.mcap.part"))
    got = [m.data for m in read_recording(part).by_topic(KEYPOINTS.key(ROBOT))]
    prefix_ok = got == [p for _, p in sent[: len(got)]]
    lost = len(sent) - len(got)
    window = t_kill - sent[len(got)][0] if lost else 0.0
    js = subprocess.run(
        ["node", str(harness.ROOT / "tests/js/read_mcap.cjs"), str(part)],
        capture_output=True,
        text=True,
    )
    js_count = (
        sum(1 for m in json.loads(js.stdout)["messages"] if m["topic"] == KEYPOINTS.key(ROBOT))
        if js.returncode == 0
        else None
    )
    restart = harness.start_recorder(endpoint, out_dir, ROBOT, "--duration-s", "0.2")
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
    argparse.ArgumentParser(  # no options: --help prints what it measures
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    ).parse_args()
    with harness.router() as endpoint:
        bus_cfg = BusConfig(robot_id=ROBOT, connect=(endpoint,))
        out = tempfile.mkdtemp(prefix="bifrost_recorder_load_")
        rec = harness.start_recorder(endpoint, out, ROBOT)
        result: dict = {}
        try:
            with Bus(bus_cfg, "bench") as bus:
                streams = harness.Streams(bus)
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
                    publisher_limited = (
                        step["achieved_msgs_per_s"] < 0.9 * step["target_msgs_per_s"]
                    )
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
