"""Record → replay → record again: are the messages, payloads and timing the same?

Three processes on loopback behind a Zenoh router (in this process): the recorder
(``python -m services.recorder``), this publisher of synthetic nominal streams through
the real topic table (two 224×224 JPEG wrist cameras at 30 Hz, keypoints, grippers,
references and q_low at 90 Hz), and the replayer
(``python -m services.recorder.replay``), run as its own process like an operator would.

1. record ``--duration-s`` of the synthetic streams (the original);
2. replay the original into a second episode of the same recorder (the copy);
3. compare per key: messages missing or extra, payloads equal (byte for byte, in
   order), and the inter-message timing error |Δt_copy − Δt_orig| of consecutive
   messages on each key, from the recorder's receive times (``log_time``).

The recorder stamps ``log_time`` with the router's arrival time of each sample, so the
timing error is exactly the change, from one message to the next, of its delay
(router arrival − due time). The replayer logs each send (``--send-log``), which splits
that delay into the replayer's wake-up lateness, its ``put`` and the transit to the
router. A stall probe (``benchmarks/stall_probe.py``: one SCHED_FIFO 99 thread per CPU
waking every millisecond) runs during the replay; each interval error over 5 ms is
counted as "in a stall" when the probe saw a CPU not run during either message's flight
(on a virtual machine such stalls come whatever runs on it). Machine load
(``os.getloadavg``) is printed before and after, and so are other users' SCHED_FIFO/RR
processes (a real-time rig of someone else's preempts this one whatever the load average
says): on a shared 2-core box the figures are the box's as much as the code's.

Prints one line per measurement; the last line is JSON.
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time

import numpy as np

from benchmarks.harness import (
    Streams,
    compare,
    data_messages,
    replay_json,
    router,
    start_recorder,
    stop_processes,
    wait_drained,
)
from benchmarks.stall_probe import StallProbe
from common.bus import Bus, BusConfig
from services.recorder.control import recorder_command

ROBOT = "bench"


def foreign_rt_processes() -> list[str]:
    """User processes under SCHED_FIFO/RR that are not ours: they preempt a normal-priority rig."""
    mine = {os.getpid()}
    out = []
    for pid in filter(str.isdigit, os.listdir("/proc")):
        try:
            if int(pid) in mine or os.sched_getscheduler(int(pid)) not in (
                os.SCHED_FIFO,
                os.SCHED_RR,
            ):
                continue
            with open(f"/proc/{pid}/cmdline", "rb") as f:
                cmd = f.read().replace(b"\0", b" ").decode(errors="replace").strip()
            if cmd:  # kernel threads have no command line
                out.append(f"{pid} prio {os.sched_getparam(int(pid)).sched_priority}: {cmd[:100]}")
        except (OSError, ValueError):
            continue
    return out


def send_order(messages: dict[str, list]) -> list:
    """The replayer's send order: receive time, file order among equals."""
    flat = [m for v in messages.values() for m in v]
    flat.sort(
        key=lambda m: m.log_time_ns
    )  # stable: groups are in file order, sort keeps it per key
    return flat


def delays(orig: dict[str, list], copy: dict[str, list], sends: dict, probe: StallProbe) -> dict:
    """Where each message's delay (router arrival − due) went, and which big errors met a stall."""
    order = send_order(orig)
    if len(order) != len(sends["due_ns"]):
        return {}  # the replayer sent something else (a filter): no one-to-one split
    arrival = {m.data: m.log_time_ns for v in copy.values() for m in v}
    arr = np.array([arrival.get(m.data, -1) for m in order], dtype=np.int64)
    due, put0, put1 = sends["due_ns"], sends["put_start_ns"], sends["put_end_ns"]
    ok = arr >= 0
    stalled = probe.overlaps(due, np.where(ok, arr, due))
    delay_ms = (arr - due) * 1e-6
    over, in_stall, outside = 0, 0, [0.0]
    topics = np.array([m.topic for m in order])
    for key in set(topics):
        idx = np.where((topics == key) & ok)[0]
        e = np.abs(np.diff(delay_ms[idx]))
        hit = stalled[idx[:-1]] | stalled[idx[1:]]
        over += int((e > 5.0).sum())
        in_stall += int(((e > 5.0) & hit).sum())
        outside.append(float(e[~hit].max()) if (~hit).any() else 0.0)

    def pct(v: np.ndarray) -> tuple[float, float]:
        v = v[ok] * 1e-6
        return round(float(np.percentile(v, 99)), 3), round(float(v.max()), 3)

    (w99, wmax), (p99, pmax), (t99, tmax) = pct(put0 - due), pct(put1 - put0), pct(arr - put1)
    return {
        "replay_wake_ms_p99": w99,
        "replay_wake_ms_max": wmax,
        "replay_put_ms_p99": p99,
        "replay_put_ms_max": pmax,
        "transit_ms_p99": t99,
        "transit_ms_max": tmax,
        "timing_err_over_5ms": over,
        "timing_err_over_5ms_in_stalls": in_stall,
        "timing_err_ms_max_outside_stalls": round(max(outside), 3),
        # The base rate: how many of all messages were in flight during a stall (chance overlap).
        "messages_in_stalls_fraction": round(float(stalled[ok].mean()), 4),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=(__doc__ or "").split("\n\n")[0])
    ap.add_argument(
        "--duration-s", type=float, default=20.0, help="length of the original recording [s]"
    )
    ap.add_argument(
        "--replay-arg", action="append", default=[], help="extra argument for the replayer"
    )
    ap.add_argument(
        "--rt-priority",
        type=int,
        default=0,
        help="SCHED_FIFO priority for the whole rig (router, publisher, recorder and replayer "
        "inherit it); 0: normal scheduling. Needs root/CAP_SYS_NICE. On a small VM this can make "
        "the maximum worse: the kernel then takes the CPUs from real-time tasks for its other work",
    )
    args = ap.parse_args()
    if args.rt_priority:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(args.rt_priority))
        # The replayer above the rest: equal SCHED_FIFO priorities do not preempt each other, and
        # the recorder works in bursts of up to 50 ms.
        args.replay_arg += ["--rt-priority", str(min(99, args.rt_priority + 10))]

    rt_before = foreign_rt_processes()
    load_before = os.getloadavg()
    print(
        f"load average before: {load_before[0]:.2f} {load_before[1]:.2f} {load_before[2]:.2f} "
        f"on {os.cpu_count()} cores",
        flush=True,
    )
    with router() as endpoint:
        bus_cfg = BusConfig(robot_id=ROBOT, connect=(endpoint,))
        out_dir = tempfile.mkdtemp(prefix="bifrost_record_replay_")
        rec = start_recorder(endpoint, out_dir, ROBOT)
        try:
            with Bus(bus_cfg, "bench") as bus:
                streams = Streams(bus)
                recorder_command(bus.session, ROBOT, "start", task="original")
                time.sleep(0.3)
                sent = streams.run(args.duration_s, 1.0)
                wait_drained(bus, ROBOT)
                orig_file = recorder_command(bus.session, ROBOT, "stop", timeout_s=30)["files"][0]
                print(
                    "original",
                    json.dumps(
                        {
                            "file": orig_file,
                            "sent": sum(sent.values()),
                            "achieved_s": round(streams.achieved_s, 2),
                        }
                    ),
                    flush=True,
                )
                recorder_command(bus.session, ROBOT, "start", task="replayed")
                time.sleep(0.3)
                send_log = os.path.join(out_dir, "sends.npz")
                with StallProbe() as probe:
                    rep, _ = replay_json(
                        orig_file,
                        endpoint,
                        ROBOT,
                        "--control",
                        "--force",  # references too
                        *args.replay_arg,
                        "--send-log",
                        send_log,
                    )
                print("replayer", json.dumps(rep), flush=True)
                print("stalls", json.dumps(probe.summary()), flush=True)
                wait_drained(bus, ROBOT)
                copy_file = recorder_command(bus.session, ROBOT, "stop", timeout_s=30)["files"][0]
        finally:
            stop_processes([rec], timeout_s=30)
    orig, copy = data_messages(orig_file), data_messages(copy_file)
    result = compare(orig, copy)
    print("per_key", json.dumps(result.pop("per_key")), flush=True)
    with np.load(send_log) as z:
        split = delays(orig, copy, {k: z[k] for k in z.files}, probe)
    print("delay split", json.dumps(split), flush=True)
    load_after = os.getloadavg()
    rt_after = [p for p in foreign_rt_processes() if p not in rt_before]
    for p in sorted(set(rt_before + rt_after)):
        print(f"foreign real-time process: {p}", flush=True)
    print(
        f"load average after: {load_after[0]:.2f} {load_after[1]:.2f} {load_after[2]:.2f}",
        flush=True,
    )
    print(
        json.dumps(
            {
                "bench": "record_replay",
                "duration_s": args.duration_s,
                "rt_priority": args.rt_priority,
                **result,
                **split,
                **{f"probe_{k}": v for k, v in probe.summary().items()},
                "loadavg_1m_before": round(load_before[0], 2),
                "loadavg_1m_after": round(load_after[0], 2),
                "cores": os.cpu_count(),
                "foreign_rt_processes": len(set(rt_before + rt_after)),
            }
        ),
        flush=True,
    )


if __name__ == "__main__":
    main()
