"""Deployment across two hosts: figures of the closed loop and of a cut.

The layout of ``tests/test_multihost_deploy.py`` (:func:`~tests.test_multihost_deploy.deployment`):
two network namespaces joined by a veth pair; the robot host runs ``bifrost up robot`` in
deployment mode with the MuJoCo G1 and its simulated wrist cameras as the robot, the GPU
host ``bifrost up gpu`` (the policy, a gentle random checkpoint, one CPU thread). Once the
loop is closed (the test's ``flowing``), this script re-runs itself in the robot host's
namespace as an observer on the robot's router for ``--duration-s`` after its first chunk,
then cuts the link (``ip link set down`` on the GPU host's end, as the test does).

Every time is a wall-clock time [ns]; the namespaces share one kernel, hence one clock, so
the GPU host's stamps and the observer's receive times compare directly. For each chunk c
received in the window:

- ``t_obs(c)`` = ``c.stamp_ns``, the observation time (the left wrist image's stamp, which
  is the stamp of the RobotState the sim cameras rendered);
- ``t_chunk(c)``: when the observer received c;
- ``t_ref(c)``: when it received the first Reference whose stamp is one of
  ``c.step_stamps_ns`` (the retarget service publishes a step's Reference, stamped with the
  step's stamp, once the step falls due);
- ``t_cmd(c)``: when it received the first JointCommand at or after ``t_ref(c)`` (the
  controller's next 50 Hz tick, which tracks the newest reference it has).

observation → command latency [ms] = ``t_cmd(c) − t_obs(c)``, reported as p50/p99/max, with
its parts ``t_chunk − t_obs`` (observation → chunk: rendering, transport, inference),
``t_ref − t_chunk`` (chunk → its first reference: waiting for the first kept step to fall
due, then the IK) and ``t_cmd − t_ref`` (reference → command: up to one 20 ms tick). A
chunk none of whose steps became a Reference (superseded first) has no latency; it is
counted. The controller's heartbeat reports no such latency (only its tick compute and
jitter), so every figure here is bus timing at the observer.

Also printed: chunk, reference and joint-command rates [Hz] over the window; the longest
gap between references [ms] (``stale_reference_ticks`` ticks without a new one, by default
3 = 60 ms, make the controller hold), the gaps over 40 ms (2 ticks; a step is 33 ms) and
how many of those end in a chunk's first reference (a chunk switch); the share of the
window's references on chunk step stamps; gripper commands the sim applied in the window
(the robot heartbeat's ``info.gripper_commands``); the controller's active share
(JointCommands whose ``mode`` is ``active``), its mode changes [s into the window] and the
growth of its fault counters in the window (``FAULTS``, its heartbeat's); whether the
robot stayed up (every chunk's query-time pelvis above 0.5 m, no fall fault). After the
cut: the mode of the last JointCommand before it, when the last reference arrived and
when the first JointCommand in ``hold`` did [s after ``ip link set down`` returned] (the
retarget service plays out the chunk it has before references stop; a controller not
``active`` at the cut makes this no figure of the cut), and whether ``/status`` then names
the reference stale (the test's ``held``).

Needs root (network namespaces). Run: ``python -m benchmarks.multihost_deploy
[--duration-s 30]``; the last line is one JSON object.
"""

from __future__ import annotations

import argparse
import bisect
import json
import os
import tempfile
import time
from pathlib import Path

import numpy as np

from benchmarks.harness import run_module
from benchmarks.policy_e2e import pct
from bifrost_cli.cli import fetch_status, format_status
from common.bus import BusConfig
from common.messages import JointCommand, now_ns
from common.topics import JOINT_COMMAND
from tests.test_multihost import CLIENT_CONFIG, _netns_reason, poll, sh, two_hosts
from tests.test_multihost_deploy import ENDPOINT, deployment, flowing, held
from tests.test_policy_e2e import Observer, step_stamp_match

#: The controller's fault counters (its heartbeat's ``errors``) whose growth the window reports.
FAULTS = ("fall", "reference_stale", "state_stale")


class DeployObserver(Observer):
    """:class:`~tests.test_policy_e2e.Observer` plus the controller's joint commands."""

    def __init__(self, bus_config: BusConfig):
        super().__init__(bus_config)
        self.commands: list[tuple[int, str]] = []  # (receive ns, mode)
        self.bus.subscriber(JOINT_COMMAND, callback=self._on_command)

    def _on_command(self, cmd: JointCommand) -> None:
        self._add(self.commands, (now_ns(), cmd.mode))


def latencies(chunks, refs, cmd_ns) -> tuple[dict[str, list[float]], int, set[int]]:
    """Per chunk, the observation → command latency and its parts [ms] (module docstring).

    Args:
        chunks: (receive ns, ActionChunk) of the window.
        refs: (receive ns, stamp ns) of every reference received, in receive order.
        cmd_ns: Receive times of every joint command [ns], ascending.

    Returns:
        The lists ``obs_to_cmd``, ``obs_to_chunk``, ``chunk_to_ref``, ``ref_to_cmd`` (one
        entry per chunk that had a reference and a command after it), the number of chunks
        without, and the receive times [ns] of each chunk's first reference.
    """
    first_ref: dict[int, int] = {}
    for r, s in refs:
        first_ref.setdefault(s, r)
    out: dict[str, list[float]] = {
        k: [] for k in ("obs_to_cmd", "obs_to_chunk", "chunk_to_ref", "ref_to_cmd")
    }
    missing, firsts = 0, set()
    for t_chunk, c in chunks:
        t_refs = [first_ref[s] for s in map(int, c.step_stamps_ns) if s in first_ref]
        i = bisect.bisect_left(cmd_ns, min(t_refs)) if t_refs else len(cmd_ns)
        if i == len(cmd_ns):
            missing += 1
            continue
        t_ref, t_cmd = min(t_refs), cmd_ns[i]
        firsts.add(t_ref)
        for key, dt in (
            ("obs_to_cmd", t_cmd - c.stamp_ns),
            ("obs_to_chunk", t_chunk - c.stamp_ns),
            ("chunk_to_ref", t_ref - t_chunk),
            ("ref_to_cmd", t_cmd - t_ref),
        ):
            out[key].append(dt * 1e-6)
    return out, missing, firsts


def observe(endpoint: str, duration_s: float, gpu_ns: str, gpu_dev: str) -> dict:
    """The observer on the robot host: the window's figures, then the cut's."""
    obs = DeployObserver(BusConfig(connect=(endpoint,), config_file=CLIENT_CONFIG))
    try:
        if not obs.wait(lambda: bool(obs.chunks), 60):
            raise SystemExit("the observer received no chunk within 60 s")
        t0_ns = obs.chunks[0][0]
        with obs.lock:  # the window's references: none of a chunk the observer missed
            obs.references[:] = [x for x in obs.references if x[0] >= t0_ns]
        time.sleep(duration_s)
        t1_ns = now_ns()
        with obs.lock:
            chunks = [(r, c) for r, c in obs.chunks if t0_ns <= r <= t1_ns]
            refs = sorted(obs.references)
            cmds = sorted(obs.commands)
            matched, total = step_stamp_match(obs)
            robot = [b for b in obs.beats["robot"] if t0_ns <= b.stamp_ns <= t1_ns]
            ctl = [b for b in obs.beats["controller"] if t0_ns <= b.stamp_ns <= t1_ns]
            policy = list(obs.beats["policy"])
        sh("ip", "-n", gpu_ns, "link", "set", gpu_dev, "down")
        t_cut_ns = now_ns()
        with obs.lock:
            at_cut = obs.commands[-1][1] if obs.commands else None
        obs.wait(lambda: any(r > t_cut_ns and m == "hold" for r, m in obs.commands[-50:]), 15)
        with obs.lock:
            last_ref = max((r for r, _ in obs.references if r > t_cut_ns), default=None)
            hold = next((r for r, m in obs.commands if r > t_cut_ns and m == "hold"), None)
    finally:
        obs.close()
    span_s = (t1_ns - t0_ns) * 1e-9
    window = [(r, m) for r, m in cmds if t0_ns <= r <= t1_ns]
    ref_ns = [r for r, _ in refs if t0_ns <= r <= t1_ns]
    in_window = [m for _, m in window]
    changes = [  # (s into the window, mode) of the first command and of every mode change
        (round((r - t0_ns) * 1e-9, 2), m)
        for i, (r, m) in enumerate(window)
        if i == 0 or m != window[i - 1][1]
    ]
    lat, missing, firsts = latencies(chunks, refs, [r for r, _ in cmds])
    long_gaps = [b for a, b in zip(ref_ns, ref_ns[1:], strict=False) if b - a > 40e6]
    grips = [b.info.get("gripper_commands", 0) for b in robot]
    pelvis_z = [float(c.pelvis_pos_m[2]) for _, c in chunks]
    faults = {k: ctl[-1].errors.get(k, 0) - ctl[0].errors.get(k, 0) for k in FAULTS} if ctl else {}
    row = {
        "duration_s": round(span_s, 1),
        "chunks": len(chunks),
        "chunk_rate_hz": round(len(chunks) / span_s, 2),
        "reference_rate_hz": round(len(ref_ns) / span_s, 1),
        "reference_gap_ms_max": round(max(np.diff(ref_ns)) * 1e-6, 1) if len(ref_ns) > 1 else None,
        "reference_gaps_over_40ms": len(long_gaps),
        "reference_gaps_over_40ms_at_chunk_switch": sum(r in firsts for r in long_gaps),
        "references_on_step_stamps": round(matched / total, 3) if total else 0.0,
        "command_rate_hz": round(len(in_window) / span_s, 1),
        "controller_active_share": round(in_window.count("active") / len(in_window), 3)
        if in_window
        else 0.0,
        "controller_modes": changes,
        "controller_faults": faults,
        "pelvis_z_min_m": round(min(pelvis_z), 3) if pelvis_z else None,
        "robot_stayed_up": bool(pelvis_z) and min(pelvis_z) > 0.5 and not faults.get("fall"),
        "obs_to_cmd_ms_p50": pct(lat["obs_to_cmd"], 50),
        "obs_to_cmd_ms_p99": pct(lat["obs_to_cmd"], 99),
        "obs_to_cmd_ms_max": round(max(lat["obs_to_cmd"]), 2) if lat["obs_to_cmd"] else None,
        **{
            f"{part}_ms_p{q}": pct(lat[part], q)
            for part in ("obs_to_chunk", "chunk_to_ref", "ref_to_cmd")
            for q in (50, 99)
        },
        "chunks_without_command": missing,
        "policy_inference_ms": round(policy[-1].latencies_ms.get("inference", float("nan")), 1)
        if policy
        else None,
        "gripper_commands_applied": grips[-1] - grips[0] if grips else 0,
        "gripper_rate_hz": round((grips[-1] - grips[0]) / span_s, 1) if grips else 0.0,
        "mode_at_cut": at_cut,
        "cut_last_reference_s": None
        if last_ref is None
        else round((last_ref - t_cut_ns) * 1e-9, 3),
        "cut_to_hold_s": None if hold is None else round((hold - t_cut_ns) * 1e-9, 3),
    }
    return row


def main() -> None:
    p = argparse.ArgumentParser(description=(__doc__ or "").partition("\n")[0])
    p.add_argument("--duration-s", type=float, default=30.0, help="observed window [s]")
    p.add_argument("--observe", default="", help=argparse.SUPPRESS)  # endpoint: the observer
    p.add_argument("--gpu-link", default="", help=argparse.SUPPRESS)  # NS:DEV, cut at the end
    a = p.parse_args()
    if a.observe:
        ns, dev = a.gpu_link.split(":")
        print(json.dumps(observe(a.observe, a.duration_s, ns, dev)))
        return
    reason = _netns_reason()
    if reason:
        raise SystemExit(f"multihost_deploy: {reason}")
    os.environ["OMP_NUM_THREADS"] = "1"
    os.environ.setdefault("MUJOCO_GL", "egl")
    workdir = Path(tempfile.mkdtemp(prefix="multihost_deploy_"))
    with two_hosts() as hosts, deployment(hosts, workdir) as url:
        t_up = time.monotonic()
        body, t_closed = poll(url, lambda b: flowing(url, b), 150, period_s=0.5)
        if body is None:
            raise SystemExit(f"the loop did not close:\n{format_status(fetch_status(url))}")
        res = run_module(
            "benchmarks.multihost_deploy",
            "--observe",
            ENDPOINT,
            "--duration-s",
            str(a.duration_s),
            "--gpu-link",
            f"{hosts['gpu']}:{hosts['gpu_dev']}",
            netns=hosts["robot"],
            timeout_s=a.duration_s + 120,
        )
        if res.returncode != 0:
            raise SystemExit(f"the observer failed:\n{res.stderr[-3000:]}\nlogs: {workdir}")
        row = json.loads(res.stdout.strip().splitlines()[-1])
        status, _ = poll(url, held, 10)
    row = {
        "loop_closed_after_s": round(t_closed - t_up, 1),
        **row,
        "status_names_reference_stale": status is not None,
        "load_avg_1min": round(os.getloadavg()[0], 2),
    }
    for key, value in row.items():
        print(f"{key:30s} {value}")
    print(json.dumps(row))


if __name__ == "__main__":
    main()
