"""``make demo``: the whole stack in simulation, recorded, then summarised.

Starts the ``sim`` profile under supervisord (router, simulated demonstrator, SKR, MuJoCo
G1, TWIST2 controller, recorder, REST status), records one episode for ``--duration-s``
(or until Ctrl-C with ``--forever``), stops everything and prints the status table, the
recording's path and a summary: messages and rates per topic, the controller's tracking
error and whether the robot stayed up.

    python -m deploy.demo [--duration-s 60] [--forever] [--run-dir run/demo]
"""

from __future__ import annotations

import collections
import signal
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import tyro

from bifrost_cli import (
    down,
    fetch_json,
    fetch_status,
    format_status,
    recording_command,
    up,
    wait_ok,
)
from bifrost_cli.supervisor import RunDir
from common.errors import BifrostError, MessageError
from common.messages import Heartbeat, RobotState, decode
from common.topics import HEARTBEAT, topic_for_key

__all__ = ["DemoConfig", "main", "summarize"]

FALLEN_BELOW_M = (
    0.30  # a pelvis lower than this means the G1 is on the floor (the crouch goes to ~0.5 m) [m]
)


@dataclass(frozen=True)
class DemoConfig:
    """Settings of the demo.

    Attributes:
        duration_s: How long to record [s].
        forever: Record until Ctrl-C instead.
        run_dir: supervisord's run directory (sockets, logs, token).
        up_timeout_s: How long the services may take to report ok [s].
        task: Task name written into the episode's metadata.
    """

    duration_s: float = 60.0
    forever: bool = False
    run_dir: str = "run/demo"
    up_timeout_s: float = 120.0
    task: str = "demo"


def summarize(paths: list[Path], robot_id: str) -> dict:
    """Messages and rates per topic, tracking error and whether the robot stayed up, over an
    episode's files."""
    from services.recorder import read_recording

    recs = [read_recording(p) for p in paths]
    counts: collections.Counter[str] = collections.Counter()
    first: dict[str, int] = {}
    last: dict[str, int] = {}
    base_z: list[float] = []
    joint_err: list[float] = []
    for m in (m for rec in recs for m in rec.messages):
        topic = topic_for_key(robot_id, m.topic)
        name = m.topic.split(f"bifrost/{robot_id}/", 1)[-1] if topic else m.topic
        counts[name] += 1
        first.setdefault(name, m.log_time_ns)
        last[name] = m.log_time_ns
        try:
            if topic is not None and topic.msg_type is RobotState:
                state = decode(m.data, RobotState)
                if state.base_pos_m is not None:
                    base_z.append(float(state.base_pos_m[2]))
            elif topic is HEARTBEAT and m.topic.endswith("/controller"):
                beat = decode(m.data, Heartbeat)
                if beat.state == "active" and "joint_error_rad" in beat.info:
                    joint_err.append(float(beat.info["joint_error_rad"]))
        except MessageError:
            counts["undecodable"] += 1
    rates = {
        k: (counts[k] - 1) / ((last[k] - first[k]) * 1e-9)
        for k in counts
        if k in first and last[k] > first[k]
    }
    return {
        "paths": [str(p) for p in paths],
        "finalized": all(r.finalized for r in recs),
        "messages": sum(counts.values()),
        "per_topic": dict(sorted(counts.items())),
        "rates_hz": {k: round(v, 1) for k, v in sorted(rates.items())},
        "mean_joint_error_rad": float(np.mean(joint_err)) if joint_err else None,
        "min_pelvis_height_m": min(base_z) if base_z else None,
        "stayed_up": bool(base_z) and min(base_z) > FALLEN_BELOW_M,
    }


def _print_summary(s: dict) -> None:
    state = "finalized" if s["finalized"] else "NOT finalized"
    print(f"\nrecording: {', '.join(s['paths'])}  ({state}, {s['messages']} messages)")
    width = max(len(k) for k in s["per_topic"])
    for topic, n in s["per_topic"].items():
        rate = s["rates_hz"].get(topic)
        print(f"  {topic.ljust(width)}  {n:7d}  {'' if rate is None else f'{rate:6.1f} Hz'}")
    err = s["mean_joint_error_rad"]
    print(
        "controller mean joint tracking error (active):"
        f" {'n/a' if err is None else f'{err:.3f} rad'}"
    )
    z = s["min_pelvis_height_m"]
    print(
        f"robot stayed up: {'yes' if s['stayed_up'] else 'NO'} (lowest pelvis"
        f" {'n/a' if z is None else f'{z:.2f} m'})"
    )
    for path in s["paths"]:
        print(f"\nreplay it onto the bus with:  .venv/bin/bifrost replay {path}")


def main(cfg: DemoConfig) -> int:
    stop = threading.Event()
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    print(f"starting the sim profile (run dir {cfg.run_dir}) ...", flush=True)
    run = up("sim", cfg.run_dir)
    robot_id = run.settings()["ROBOT_ID"]
    url = run.status_url()
    paths: list[Path] = []
    try:
        body = wait_ok(url, cfg.up_timeout_s)
        if body is None or not body["ok"]:
            print(
                format_status(body) if body else "the status service never answered",
                file=sys.stderr,
            )
            print(
                f"services did not all come up within {cfg.up_timeout_s:.0f} s; logs:"
                f" {RunDir.at(cfg.run_dir).logs}",
                file=sys.stderr,
            )
            return 1
        print(format_status(body), flush=True)
        started = recording_command("start", cfg.run_dir, task=cfg.task)[0]
        print(
            f"\nrecording episode {started.get('episode', '')} -> {started.get('file', '')}",
            flush=True,
        )
        t0 = time.monotonic()
        while not stop.is_set() and (cfg.forever or time.monotonic() - t0 < cfg.duration_s):
            stop.wait(
                min(10.0, max(0.1, cfg.duration_s - (time.monotonic() - t0)))
                if not cfg.forever
                else 10.0
            )
            ctl = fetch_json(url, "/services/controller")
            err = ctl.get("info", {}).get("joint_error_rad")
            print(
                f"  {time.monotonic() - t0:5.0f} s  controller {ctl.get('state') or '-':8s} "
                f"joint error {'n/a' if err is None else f'{err:.3f} rad'}",
                flush=True,
            )
        stopped = recording_command("stop", cfg.run_dir)[0]
        paths = [Path(p) for p in stopped["files"]]
        print()
        print(format_status(fetch_status(url)), flush=True)
    except BifrostError as err:
        print(f"demo failed: {err}", file=sys.stderr)
        return 1
    finally:
        print("\nstopping the stack ...", flush=True)
        down(cfg.run_dir)
    summary = summarize(paths, robot_id)
    _print_summary(summary)
    return 0 if summary["finalized"] and summary["messages"] else 1


if __name__ == "__main__":
    sys.exit(main(tyro.cli(DemoConfig, description=__doc__)))
