"""Real human walks through the whole stack: keypoints → SKR → TWIST2 → simulated G1.

The five recorded walks of ``common.walks`` (a person's motion capture retargeted to the
G1, up to 6 m with turns, starting at arbitrary headings) become human keypoint streams:
forward kinematics of each recorded configuration gives the K7 robot keypoints, the leg
keypoints' pelvis-relative height is divided by λ_leg (``human_from_robot_poses``), and
this process publishes them at 90 Hz on ``capture/keypoints``. Router, simulated G1
(realtime, no table), controller (TWIST2) and retarget (SKR K7) run as separate
processes on loopback (``controller_tracking.Stack``). The first frame is held for
``--lead-s`` (the controller ramps in), then the walk plays, then its last frame is held
for ``--tail-s``.

Per walk, from the robot states (200 Hz, resampled at 50 Hz) against the recording at the
lag that minimises the median TCP error (searched in 0-0.6 s):
- ``fell``: the controller reported a fall;
- ``joint_err_rad``: mean over time of the mean |q − q_ref| over the 29 joints, q_ref the
  reference the controller received (SKR's, same lag); against the recording's joints as
  ``joint_err_vs_recording_rad`` (SKR meets the keypoints, not the recording's joints);
- ``tcp_err_mm``, ``foot_err_mm``: median over time of the hands' and feet's position
  error in the pelvis frame, robot forward kinematics against the recording's;
- ``end_err_m``: horizontal distance between the robot's pelvis and the reference root
  (the last reference SKR published, in the world) at the end of the tail;
- ``yaw_err_deg``: |heading of the robot − heading of that reference| at the end;
- ``foot_slide_mm``: median over stance phases (a foot's sole within ``STANCE_Z_M`` of
  its lowest (5th percentile) height for at least ``MIN_STANCE_S``) of the foot's
  horizontal path length; the recording's own figure (its feet slide too) as
  ``ref_foot_slide_mm``;
- ``path_ratio``, ``turn_ratio``: the robot's horizontal path length and total |Δheading|
  (both smoothed over 0.5 s) over the recording's: how much of the commanded motion
  TWIST2 produces.

Beside each walk's figures, unless ``--no-oracle``, TWIST2 fed the recording directly, as its
own motion server does (``oracle_walk``, no keypoints, no SKR, no correction): its
``oracle_tcp_err_mm``, ``oracle_foot_err_mm`` and ``oracle_joint_err_rad`` (against the
recording) are what the tracker reaches at best on that walk, and its ``oracle_end_err_m``
how far TWIST2's velocity interface alone, fed the true smoothed root velocity and yaw
rate, ends from the recording's end (open loop). With ``--peers``, the same
pipeline without the bus (SKR, controller core and sim in lockstep) runs first as the
lockstep peer. Then the synthetic acceptance motions (``--synthetic``, default walk, turn,
crouch, reach, tour; scripted human → SKR K5 → TWIST2 over the bus,
``controller_tracking.tracking_run``) in the same run, under the same controller
arguments.

    .venv/bin/python -m benchmarks.real_walks [--walks 0807_yanjie_walk_001 ...]
        [--drift on|off] [--no-align] [--controller-args="..."] [--no-oracle] [--peers]
        [--synthetic [MOTION ...]] [--repeats N] [--baseline-args="--drift.kp-pos 1 ..."]

Last line: one JSON object: ``falls`` (count), ``joint_err_rad`` and ``tcp_err_mm`` (worst
walk), ``end_err_m_median``, ``end_err_m_max``, ``yaw_err_deg_max``, ``foot_slide_mm``
(median over walks), ``oracle_joint_err_rad`` and ``oracle_tcp_err_mm`` (worst walk),
``oracle_end_err_m_median``,
``walks`` (per-walk figures), ``synthetic`` (per motion: fell, mean joint error, final root
drift and yaw error; with ``--repeats`` N > 1, whether any run fell, the medians over the N
runs and each run's final drift as ``final_root_drift_runs_m``), with ``--baseline-args``
``synthetic_baseline`` (the same motions under those controller flags, e.g. an earlier
default; each setting's runs of a motion alternate with the other's), and the load
averages.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import shlex
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import tyro

from benchmarks.controller_tracking import PRIO, Stack, _figures, _load, tracking_run
from common.bus import Bus, BusConfig
from common.g1 import K7, Keypoint
from common.kinematics import G1Kinematics
from common.messages import Reference, now_ns
from common.realtime import Ticker, set_rt_priority
from common.topics import KEYPOINTS, REFERENCE, ROBOT_STATE
from common.walks import WALK_NAMES, load_walk
from services.controller.config import ControllerConfig
from services.retarget import SkrConfig, human_from_robot_poses
from services.retarget.resample import interpolate_references

RATE_HZ = 90.0
GRID_S = 0.02
LEG_SCALE = 0.75  # SKR's default λ_leg
STANCE_Z_M = 0.01
MIN_STANCE_S = 0.2
SYNTHETIC_MOTIONS = ("walk", "turn", "crouch", "reach", "tour")
SYNTHETIC_KEYS = (
    "motion",
    "fell",
    "mean_joint_error_rad",
    "final_root_drift_m",
    "final_yaw_error_rad",
    "load_avg_after",
)
_TCP, _FEET = (
    [K7.index(Keypoint.LEFT_TCP), K7.index(Keypoint.RIGHT_TCP)],
    [
        K7.index(Keypoint.LEFT_FOOT),
        K7.index(Keypoint.RIGHT_FOOT),
    ],
)


def _heading(rot: np.ndarray) -> np.ndarray:
    return np.arctan2(rot[..., 1, 0], rot[..., 0, 0])


def _wrap(a: np.ndarray | float) -> np.ndarray:
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


def _keypoints(kin: G1Kinematics, qs: np.ndarray) -> np.ndarray:
    """World poses (N, 7, 4, 4) of the K7 keypoints of configurations (N, 36)."""
    return np.stack([kin.keypoint_poses(q, K7) for q in qs])


def _in_pelvis(poses: np.ndarray) -> np.ndarray:
    """Keypoint positions (N, 7, 3) in the pelvis frame of each sample."""
    pel = poses[:, 0]
    rel = poses[:, :, :3, 3] - pel[:, None, :3, 3]
    return np.einsum("nji,nkj->nki", pel[:, :3, :3], rel)


def _stance_slides_mm(feet_xyz: np.ndarray, dt_s: float) -> list[float]:
    """Horizontal path length [mm] of each foot over each stance phase; feet_xyz (N, 2, 3)."""
    out = []
    for f in range(feet_xyz.shape[1]):
        z = feet_xyz[:, f, 2]
        down = z < np.percentile(z, 5) + STANCE_Z_M
        edges = np.flatnonzero(np.diff(np.r_[0, down.astype(int), 0]))
        for a, b in zip(edges[::2], edges[1::2], strict=True):
            if (b - a) * dt_s >= MIN_STANCE_S:
                steps = np.diff(feet_xyz[a:b, f, :2], axis=0)
                out.append(1e3 * float(np.linalg.norm(steps, axis=1).sum()))
    return out


def _box(x: np.ndarray, n: int) -> np.ndarray:
    """Centred moving average over ``n`` samples, edges held (TWIST2's motion-lib smoothing)."""
    pad = np.concatenate([np.repeat(x[:1], n // 2, 0), x, np.repeat(x[-1:], n - 1 - n // 2, 0)])
    c = np.cumsum(np.concatenate([np.zeros_like(x[:1]), pad]), axis=0)
    return (c[n:] - c[:-n]) / n


def _smooth(x: np.ndarray, window_s: float = 0.5) -> np.ndarray:
    """Centred moving average over ``window_s`` on the grid (the foot-to-foot sway out)."""
    return _box(x, max(1, int(round(window_s / GRID_S))))


def _path_m(xy: np.ndarray) -> float:
    """Horizontal path length [m] of the smoothed trajectory."""
    return float(np.linalg.norm(np.diff(_smooth(xy), axis=0), axis=1).sum())


class Recorder:
    """Robot states and references from the bus, kept in arrival order."""

    def __init__(self, bus: Bus):
        self.lock = threading.Lock()
        self.states: list[tuple[int, np.ndarray]] = []
        self.refs: list[tuple[int, np.ndarray]] = []
        bus.subscriber(ROBOT_STATE, callback=self._on_state)
        bus.subscriber(REFERENCE, callback=self._on_ref)

    def _on_state(self, s) -> None:
        if s.base_pos_m is not None and s.base_quat is not None:
            q = np.concatenate([s.base_pos_m, s.base_quat, s.q])
            with self.lock:
                self.states.append((s.stamp_ns, q))

    def _on_ref(self, r) -> None:
        q = np.concatenate([r.root_pos_m, r.root_quat, r.joint_pos])
        with self.lock:
            self.refs.append((r.stamp_ns, q))

    def arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        with self.lock:
            s, r = list(self.states), list(self.refs)
        return (
            np.array([t for t, _ in s], np.int64),
            np.array([q for _, q in s]),
            np.array([t for t, _ in r], np.int64),
            np.array([q for _, q in r]),
        )


def _dedupe(stamps: np.ndarray, qs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    order = np.argsort(stamps, kind="stable")
    stamps, qs = stamps[order], qs[order]
    keep = np.r_[True, np.diff(stamps) > 0]
    return stamps[keep], qs[keep]


def evaluate(
    kin: G1Kinematics,
    walk,
    t0_ns: int,
    lead_s: float,
    tail_s: float,
    states: tuple[np.ndarray, np.ndarray],
    refs: tuple[np.ndarray, np.ndarray],
) -> dict:
    """Figures of one run; ``t0_ns`` is the stamp of the first published frame."""
    s_ns, s_q = _dedupe(*states)
    r_ns, r_q = _dedupe(*refs)
    walk_ns = (walk.t_s * 1e9).astype(np.int64)
    grid = np.arange(0.0, walk.duration_s + tail_s, GRID_S)  # motion time τ [s]
    t_start = t0_ns + int(lead_s * 1e9)
    ref_q = interpolate_references(walk_ns, walk.q, (grid * 1e9).astype(np.int64))
    ref_kp = _keypoints(kin, ref_q)
    ref_pel = _in_pelvis(ref_kp)
    best = None
    for lag_s in np.arange(0.0, 0.62, 0.04):
        q = interpolate_references(s_ns, s_q, t_start + ((grid + lag_s) * 1e9).astype(np.int64))
        kp = _keypoints(kin, q)
        pel = _in_pelvis(kp)
        tcp = np.linalg.norm(pel[:, _TCP] - ref_pel[:, _TCP], axis=2)
        if best is None or np.median(tcp) < best[0]:
            best = (float(np.median(tcp)), lag_s, q, kp, pel)
    assert best is not None
    tcp_med, lag_s, q, kp, pel = best
    foot = np.linalg.norm(pel[:, _FEET] - ref_pel[:, _FEET], axis=2)
    end_robot = s_q[-1]
    end_ref = r_q[-1]
    rob_rot = kp[:, 0, :3, :3]
    start_ref = interpolate_references(r_ns, r_q, np.array([t_start]))[0]
    start_rob = interpolate_references(s_ns, s_q, np.array([t_start]))[0]

    def rot_of(qq: np.ndarray) -> np.ndarray:
        return kin.keypoint_poses(qq, (Keypoint.PELVIS,))[0][:3, :3]

    ref_path, rob_path = (_path_m(x[:, :2]) for x in (ref_q, q))
    ref_turn, rob_turn = (
        np.abs(np.diff(_smooth(np.unwrap(_heading(r))))).sum()
        for r in (ref_kp[:, 0, :3, :3], rob_rot)
    )
    # Joint tracking against the references the controller received (SKR's), same lag.
    q_cmd = interpolate_references(r_ns, r_q, t_start + (grid * 1e9).astype(np.int64))
    joint_err = float(np.mean(np.abs(q[:, 7:] - q_cmd[:, 7:])))
    slides = _stance_slides_mm(kp[:, _FEET][:, :, :3, 3], GRID_S)
    ref_slides = _stance_slides_mm(ref_kp[:, _FEET][:, :, :3, 3], GRID_S)
    return {
        "lag_s": round(float(lag_s), 3),
        "joint_err_rad": joint_err,
        "joint_err_vs_recording_rad": float(np.mean(np.abs(q[:, 7:] - ref_q[:, 7:]))),
        "tcp_err_mm": 1e3 * tcp_med,
        "foot_err_mm": 1e3 * float(np.median(foot)),
        "end_err_m": float(np.linalg.norm(end_robot[:2] - end_ref[:2])),
        "yaw_err_deg": float(
            np.degrees(abs(_wrap(_heading(rot_of(end_robot)) - _heading(rot_of(end_ref)))))
        ),
        "start_offset_m": float(np.linalg.norm(start_ref[:2] - start_rob[:2])),
        "start_yaw_offset_deg": float(
            np.degrees(abs(_wrap(_heading(rot_of(start_ref)) - _heading(rot_of(start_rob)))))
        ),
        "ref_path_m": float(ref_path),
        "path_ratio": float(rob_path / ref_path),
        "ref_turn_deg": float(np.degrees(ref_turn)),
        "turn_ratio": float(rob_turn / ref_turn),
        "foot_slide_mm": float(np.median(slides)) if slides else None,
        "stance_phases": len(slides),
        "ref_foot_slide_mm": float(np.median(ref_slides)) if ref_slides else None,
    }


def _configuration(state) -> np.ndarray:
    """The 36-D configuration of a simulated robot state (the sim reports its base pose)."""
    assert state.base_pos_m is not None and state.base_quat is not None
    return np.concatenate([state.base_pos_m, state.base_quat, state.q])


def _human_frames(kin: G1Kinematics, walk) -> list:
    """The walk as K7 human keypoint frames at ``RATE_HZ``."""
    t = np.arange(0.0, walk.duration_s, 1.0 / RATE_HZ)
    qs = interpolate_references(
        (walk.t_s * 1e9).astype(np.int64), walk.q, (t * 1e9).astype(np.int64)
    )
    return [human_from_robot_poses(kin.keypoint_poses(q, K7), LEG_SCALE) for q in qs]


def _drive(robot, core, dt_s: float, n: int, feed) -> tuple[np.ndarray, np.ndarray, bool]:
    """Tick ``core`` on ``robot`` in lockstep for ``n`` control steps of ``dt_s`` [s].

    ``feed(k, t_ns)`` hands the core its references for tick ``k`` (stamped ``t_ns``) before
    the tick. Returns the state stamps [ns], the robot's configurations (n, 36) and whether
    the controller reported a fall.
    """
    from services.controller.loop import LOCKSTEP_T0_NS
    from services.controller.safety import Fault

    s_ns, s_q, fell = [], [], False
    for k in range(n):
        t_ns = LOCKSTEP_T0_NS + int(k * dt_s * 1e9)
        feed(k, t_ns)
        state = robot.read_state()
        s_ns.append(t_ns)
        s_q.append(_configuration(state))
        cmd, info = core.tick(state, stamp_ns=t_ns)
        fell = fell or Fault.FALL in info.faults
        if cmd is not None:
            robot.send_command(cmd)
        robot.advance(dt_s)
    return np.array(s_ns, np.int64), np.array(s_q), fell


def _reference(stamp_ns: int, seq: int, q: np.ndarray) -> Reference:
    return Reference(
        stamp_ns=stamp_ns, seq=seq, root_pos_m=q[:3], root_quat=q[3:7], joint_pos=q[7:]
    )


def lockstep_walk(name: str, kin: G1Kinematics, cfg, lead_s: float, tail_s: float, skr_cfg) -> dict:
    """The same walk without the bus: SKR, controller core and sim in lockstep (the peer figure).

    SKR is reset at the sim's initial pose, as the retarget service resets at the robot's
    measured pose, and every 90 Hz reference stamped up to a tick is handed to the core.
    """
    from services.controller.loop import LOCKSTEP_T0_NS, ControllerCore
    from services.retarget import SkrRetargeter
    from services.robot.mujoco_sim import MujocoSimRobot

    walk = load_walk(name)
    frames = _human_frames(kin, walk)
    schedule = [frames[0]] * int(lead_s * RATE_HZ) + frames + [frames[-1]] * int(tail_s * RATE_HZ)
    stamps = LOCKSTEP_T0_NS + (np.arange(len(schedule)) / RATE_HZ * 1e9).astype(np.int64)
    core = ControllerCore(cfg)
    skr = SkrRetargeter(skr_cfg, kin)
    with MujocoSimRobot(table=False) as robot:
        skr.reset(_configuration(robot.read_state()))
        r_q = [skr.retarget(f).q for f in schedule]
        sent = [0]

        def feed(k: int, t_ns: int) -> None:
            while sent[0] < len(schedule) and stamps[sent[0]] <= t_ns:
                core.push_reference(_reference(int(stamps[sent[0]]), sent[0], r_q[sent[0]]))
                sent[0] += 1

        n = int((len(schedule) / RATE_HZ + 0.3) / cfg.dt_s)
        s_ns, s_q, fell = _drive(robot, core, cfg.dt_s, n, feed)
    fig = evaluate(kin, walk, LOCKSTEP_T0_NS, lead_s, tail_s, (s_ns, s_q), (stamps, np.array(r_q)))
    return {"walk": name, "lockstep": True, "fell": fell, **_rounded(fig)}


def oracle_walk(name: str, kin: G1Kinematics, cfg, lead_s: float, tail_s: float) -> dict:
    """TWIST2 fed the recording itself, as TWIST2's motion server feeds it: the tracker's floor.

    No keypoints, no SKR, no drift correction: at every tick the tracker gets the recording
    one control step ahead, with the root velocity and angular velocity of TWIST2's motion
    library (forward differences at the recording's rate, then a centred 19-frame box
    filter: zero lag, no foot-to-foot sway). The sim starts at the recording's first pose.
    """
    from common.geometry import quat_conj, quat_mul
    from services.controller.loop import LOCKSTEP_T0_NS, ControllerCore
    from services.robot.mujoco_sim import MujocoSimRobot
    from tracking.reference import ReferenceTarget

    cfg = dataclasses.replace(cfg, drift=dataclasses.replace(cfg.drift, enabled=False))
    walk = load_walk(name)
    fps = 1.0 / float(np.mean(np.diff(walk.t_s)))
    q = walk.q
    vel = np.zeros((len(q), 3))
    vel[:-1] = np.diff(q[:, :3], axis=0) * fps
    dq = quat_mul(q[1:, 3:7], quat_conj(q[:-1, 3:7]))
    dq *= np.where(dq[:, :1] < 0, -1.0, 1.0)
    s = np.linalg.norm(dq[:, 1:], axis=1, keepdims=True)
    ang = np.zeros((len(q), 3))
    ang[:-1] = dq[:, 1:] / np.maximum(s, 1e-12) * 2 * np.arctan2(s, dq[:, :1]) * fps
    vel[-1], ang[-1] = vel[-2], ang[-2]
    vel, ang = _box(vel, 19), _box(ang, 19)
    walk_ns = (walk.t_s * 1e9).astype(np.int64)
    yaw0 = float(_heading(kin.keypoint_poses(q[0], (Keypoint.PELVIS,))[0][:3, :3]))
    n = int((lead_s + walk.duration_s + tail_s) / cfg.dt_s)
    core = ControllerCore(cfg)
    r_q = []

    def feed(k: int, t_ns: int) -> None:
        tau = k * cfg.dt_s - lead_s + cfg.dt_s  # one control step ahead
        moving = 0.0 <= tau <= walk.duration_s
        tau = min(max(tau, 0.0), walk.duration_s)
        qr = interpolate_references(walk_ns, q, np.array([int(tau * 1e9)]))[0]
        i = min(int(tau * fps), len(q) - 1)
        target = ReferenceTarget(
            qr[:3],
            qr[3:7],
            qr[7:],
            np.zeros(29),
            vel[i] if moving else np.zeros(3),
            ang[i] if moving else np.zeros(3),
            t_ns,
            k,
        )
        core.window.target = lambda: target  # the oracle replaces the window
        core.push_reference(_reference(t_ns, k, qr))
        r_q.append(qr)

    with MujocoSimRobot(table=False, init_base_xy_yaw=(q[0, 0], q[0, 1], yaw0)) as robot:
        s_ns, s_q, fell = _drive(robot, core, cfg.dt_s, n, feed)
    fig = evaluate(kin, walk, LOCKSTEP_T0_NS, lead_s, tail_s, (s_ns, s_q), (s_ns, np.array(r_q)))
    return {"walk": name, "oracle": True, "fell": fell, **_rounded(fig)}


def _synthetic_entry(runs: list[dict]) -> dict:
    """One motion's figures over its runs: the run's own with one run; otherwise whether any
    fell, the medians of the numeric figures and each run's final drift."""
    if len(runs) == 1:
        return {k: runs[0][k] for k in SYNTHETIC_KEYS}
    entry = {k: runs[-1][k] for k in SYNTHETIC_KEYS}
    entry["fell"] = any(r["fell"] for r in runs)
    for k in ("mean_joint_error_rad", "final_root_drift_m", "final_yaw_error_rad"):
        entry[k] = float(np.median([r[k] for r in runs]))
    entry["final_root_drift_runs_m"] = [r["final_root_drift_m"] for r in runs]
    return entry


def _rounded(fig: dict) -> dict:
    return {k: round(v, 4) if isinstance(v, float) else v for k, v in fig.items()}


def run_walk(
    name: str,
    workdir: Path,
    kin: G1Kinematics,
    controller_args: list[str],
    retarget_args: list[str],
    lead_s: float,
    tail_s: float,
    rt: bool,
) -> dict:
    walk = load_walk(name)
    frames = _human_frames(kin, walk)
    load0 = _load()
    stack = Stack(
        workdir,
        controller_args,
        robot_args=["robot:mujoco", "--robot.no-table"],
        retarget_args=["retargeter:skr", "--retargeter.num-keypoints", "7", *retarget_args],
        rt=rt,
    )
    try:
        with Bus(BusConfig(robot_id=stack.robot_id, connect=(stack.endpoint,)), "capture") as bus:
            rec = Recorder(bus)
            pub = bus.publisher(KEYPOINTS)
            time.sleep(0.5)
            n_lead, n_tail = int(lead_s * RATE_HZ), int(tail_s * RATE_HZ)
            schedule = [frames[0]] * n_lead + frames + [frames[-1]] * n_tail
            ticker = Ticker(1.0 / RATE_HZ)
            t0_ns = None
            for f in schedule:
                stamp = now_ns()
                t0_ns = t0_ns or stamp
                pub.put(dataclasses.replace(f, stamp_ns=stamp))
                ticker.wait()
            time.sleep(0.3)
            s_ns, s_q, r_ns, r_q = rec.arrays()
        ticks = stack.ticks()
    finally:
        result = stack.close()
    # The walk starts after the lead: motion time τ = stamp − t0 − lead_s.
    assert t0_ns is not None  # the schedule is never empty
    fig = evaluate(kin, walk, t0_ns, lead_s, tail_s, (s_ns, s_q), (r_ns, r_q))
    tick_fig = _figures(ticks)
    return {
        "walk": name,
        "fell": tick_fig["fell"],
        "holds": tick_fig["holds"],
        "duration_s": round(walk.duration_s, 2),
        **_rounded(fig),
        "controller_joint_err_rad": tick_fig["mean_joint_error_rad"],
        "jitter_p99_ms": result["controller"].get("jitter_p99_ms"),
        "sim_rtf": result["robot"].get("sim_rtf"),
        "load_avg_before": load0,
        "load_avg_after": _load(),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    ap.add_argument("--walks", nargs="*", default=list(WALK_NAMES))
    ap.add_argument("--drift", choices=["on", "off", "default"], default="default")
    ap.add_argument("--no-align", action="store_true", help="SKR keeps the operator's heading")
    ap.add_argument(
        "--controller-args",
        default="",
        help='extra controller flags, one string: --controller-args="--drift.kp-pos 2"',
    )
    ap.add_argument("--lead-s", type=float, default=4.0)
    ap.add_argument("--tail-s", type=float, default=2.0)
    ap.add_argument(
        "--baseline-args",
        default=None,
        help="also run the synthetic motions under these controller flags (one string), "
        "as the baseline of the same run",
    )
    ap.add_argument("--no-rt", action="store_true", help="every process at normal priority")
    ap.add_argument("--peers", action="store_true", help="also run the lockstep peers first")
    ap.add_argument("--no-oracle", action="store_true", help="no oracle figures beside ours")
    ap.add_argument(
        "--synthetic",
        nargs="*",
        default=list(SYNTHETIC_MOTIONS),
        help="synthetic motions run after the walks (none: --synthetic alone)",
    )
    ap.add_argument(
        "--repeats",
        type=int,
        default=1,
        help="runs of each synthetic motion per setting (their end drift varies run to run)",
    )
    a = ap.parse_args()
    rt = not a.no_rt
    if rt:  # the keypoint publisher is the capture side of the pipeline
        set_rt_priority(PRIO["pipeline"], "real_walks")
    controller_args = {
        "on": ["--drift.enabled"],
        "off": ["--drift.no-enabled"],
        "default": [],
    }[a.drift] + shlex.split(a.controller_args)
    retarget_args = ["--retargeter.no-align-yaw"] if a.no_align else []
    kin = G1Kinematics()
    out: dict = {"load_avg_start": _load(), "drift": a.drift, "align_yaw": not a.no_align}
    ccfg = tyro.cli(ControllerConfig, args=controller_args)
    if a.peers:  # the same walks without the bus
        skr = SkrConfig(num_keypoints=7, align_yaw=not a.no_align)
        out["lockstep"] = [lockstep_walk(n, kin, ccfg, a.lead_s, a.tail_s, skr) for n in a.walks]
        for r in out["lockstep"]:
            print(json.dumps(r), flush=True)
    runs = []
    with tempfile.TemporaryDirectory() as tmp:
        for name in a.walks:
            d = Path(tmp) / name
            d.mkdir()
            r = run_walk(name, d, kin, controller_args, retarget_args, a.lead_s, a.tail_s, rt)
            if not a.no_oracle:  # the tracker's floor on this walk, beside ours
                o = oracle_walk(name, kin, ccfg, a.lead_s, a.tail_s)
                r.update(
                    oracle_fell=o["fell"],
                    oracle_tcp_err_mm=o["tcp_err_mm"],
                    oracle_foot_err_mm=o["foot_err_mm"],
                    oracle_joint_err_rad=o["joint_err_rad"],
                    oracle_end_err_m=o["end_err_m"],
                )
            print(json.dumps(r), flush=True)
            runs.append(r)
        settings = {"synthetic": controller_args}
        if a.baseline_args is not None:
            settings["synthetic_baseline"] = shlex.split(a.baseline_args)
        runs_of: dict[tuple[str, str], list[dict]] = {}
        for motion in a.synthetic:
            for i in range(a.repeats):
                for key, args in settings.items():
                    d = Path(tmp) / f"{key}_{motion}_{i}"
                    d.mkdir()
                    t = tracking_run(motion, ccfg.drift.enabled, d, rt=rt, controller_args=args)
                    runs_of.setdefault((key, motion), []).append(t)
                    print(json.dumps({"settings": key, "repeat": i, **t}), flush=True)
        for key in settings:
            out[key] = [_synthetic_entry(runs_of[key, motion]) for motion in a.synthetic]
    end = [r["end_err_m"] for r in runs]
    slides = [r["foot_slide_mm"] for r in runs if r["foot_slide_mm"] is not None]
    oracle = [r for r in runs if "oracle_tcp_err_mm" in r]
    out.update(
        falls=sum(r["fell"] for r in runs),
        joint_err_rad=max(r["joint_err_rad"] for r in runs),
        tcp_err_mm=max(r["tcp_err_mm"] for r in runs),
        foot_err_mm=max(r["foot_err_mm"] for r in runs),
        end_err_m_median=float(np.median(end)),
        end_err_m_max=max(end),
        yaw_err_deg_max=max(r["yaw_err_deg"] for r in runs),
        foot_slide_mm=float(np.median(slides)) if slides else None,
        oracle_joint_err_rad=max((r["oracle_joint_err_rad"] for r in oracle), default=None),
        oracle_tcp_err_mm=max((r["oracle_tcp_err_mm"] for r in oracle), default=None),
        oracle_end_err_m_median=float(np.median([r["oracle_end_err_m"] for r in oracle]))
        if oracle
        else None,
        walks=runs,
        load_avg_end=_load(),
        cpus=os.cpu_count(),
    )
    print(json.dumps(out), flush=True)


if __name__ == "__main__":
    main()
