"""A scripted human demonstrator: plausible K5/K7 keypoint trajectories and gripper widths.

The script is a loop of keyframed body states (pelvis position, heading, height, torso
bend, both feet, both hands relative to the chest, both gripper widths) joined by
minimum-jerk segments: stand, reach with the right hand and grasp, reach with the left
hand and grasp, four steps forward, a 90° turn on the spot in three steps, a crouch with
both hands low, a forward bend, the turn back and four steps back to the start. It ends
where it starts, so it loops without a jump.

Sizes are an adult's: pelvis 0.95 m high when standing, 0.62 m in the crouch, feet on
the floor (foot keypoint ``FOOT_HEIGHT_M`` above it) except during a swing (≤ 0.10 m),
thigh and shank 0.45 m each (knees of K7 from two-link leg geometry).

TCP orientation: R = R_z(yaw) · R_z(wrist yaw) · R_y(0.25 + 0.6 · bend + wrist pitch), the
gripper's approach axis (x) pitched down from the heading; a wrist pitch making the total
π/2 points the gripper straight down (a top-down grasp), the wrist yaw then turns its jaws.
World frame: z up, x forward at the start, origin on the floor under the start pelvis.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Literal

import numpy as np

from common.errors import ConfigError
from common.g1 import Keypoint, layout
from common.geometry import quat_from_mat
from common.messages import GripperState, KeypointFrame
from common.topics import GRIPPER, KEYPOINTS
from services.capture.source import Emission

__all__ = [
    "FOOT_HEIGHT_M",
    "GRIP_CLOSED_M",
    "GRIP_OPEN_M",
    "BodyState",
    "Demonstrator",
    "Pose",
    "Script",
    "chest_m",
    "pose_emissions",
    "tcp_rotation",
]

FOOT_HEIGHT_M = 0.04  # foot keypoint above the floor in stance [m]
STEP_LIFT_M = 0.10  # swing foot apex [m]
THIGH_M = SHANK_M = 0.45
HIP_HALF_WIDTH_M = 0.09
HIP_DROP_M = 0.08
TORSO_M = 0.45  # pelvis to shoulder centre [m]
GRIP_OPEN_M, GRIP_CLOSED_M = 0.08, 0.015
TCP_PITCH_RAD = 0.25  # TCP pitch below the heading, standing upright [rad]
TCP_PITCH_PER_BEND = 0.6  # TCP pitch added per radian of torso bend


@dataclass(frozen=True)
class BodyState:
    """A keyframe of the demonstrator (world frame, heading-relative hand offsets)."""

    pelvis_xy: tuple[float, float] = (0.0, 0.0)
    yaw: float = 0.0  # heading [rad]
    pelvis_h: float = 0.95  # pelvis height [m]
    bend: float = 0.0  # torso pitch forward [rad]
    lfoot: tuple[float, float, float] = (0.0, 0.11, 0.0)  # x, y, yaw
    rfoot: tuple[float, float, float] = (0.0, -0.11, 0.0)
    lhand: tuple[float, float, float] = (0.30, 0.20, -0.35)  # from the chest, heading frame [m]
    rhand: tuple[float, float, float] = (0.30, -0.20, -0.35)
    grip: tuple[float, float] = (GRIP_OPEN_M, GRIP_OPEN_M)
    lwrist: tuple[float, float] = (0.0, 0.0)  # TCP pitch, yaw added to the default [rad]
    rwrist: tuple[float, float] = (0.0, 0.0)

    def vector(self) -> np.ndarray:
        return np.array(
            [
                *self.pelvis_xy,
                self.yaw,
                self.pelvis_h,
                self.bend,
                *self.lfoot,
                *self.rfoot,
                *self.lhand,
                *self.rhand,
                *self.grip,
                *self.lwrist,
                *self.rwrist,
            ]
        )

    @classmethod
    def from_vector(cls, v: np.ndarray) -> BodyState:
        """The state whose :meth:`vector` is ``v``."""
        f = [float(x) for x in v]
        return cls(
            (f[0], f[1]), f[2], f[3], f[4], (f[5], f[6], f[7]), (f[8], f[9], f[10]),
            (f[11], f[12], f[13]), (f[14], f[15], f[16]), (f[17], f[18]), (f[19], f[20]),
            (f[21], f[22]),
        )  # fmt: skip


def chest_m(s: BodyState) -> np.ndarray:
    """Shoulder centre of ``s`` relative to the demonstrator's origin [m]: the hands' frame
    origin (hand offsets are in the heading frame from here)."""
    pelvis = np.array([s.pelvis_xy[0], s.pelvis_xy[1], s.pelvis_h])
    return pelvis + _rz(s.yaw) @ _ry(s.bend) @ np.array([0.0, 0.0, TORSO_M])


def tcp_rotation(s: BodyState, side: str) -> np.ndarray:
    """World rotation of the ``side`` TCP in state ``s`` (module docstring)."""
    pitch, yaw = s.lwrist if side == "left" else s.rwrist
    return _rz(s.yaw + yaw) @ _ry(TCP_PITCH_RAD + TCP_PITCH_PER_BEND * s.bend + pitch)


@dataclass(frozen=True)
class Pose:
    """One frame: K keypoint positions [m] and (w, x, y, z) quaternions, gripper widths [m]."""

    pos_m: np.ndarray
    quat: np.ndarray
    grip_m: np.ndarray
    phase: str

    def keypoint_frame(self, stamp_ns: int) -> KeypointFrame:
        """The pose as a keypoint frame stamped ``stamp_ns`` [ns], every keypoint valid."""
        valid = np.ones(len(self.pos_m), dtype=bool)
        return KeypointFrame(stamp_ns=stamp_ns, pos_m=self.pos_m, quat=self.quat, valid=valid)


def pose_emissions(pose: Pose, stamp_ns: int, width_m: np.ndarray) -> list[Emission]:
    """What a scripted capture source emits for one pose: its keypoint frame and the gripper
    widths ``width_m`` (left, right) [m], both stamped ``stamp_ns`` [ns]."""
    return [
        Emission(KEYPOINTS, pose.keypoint_frame(stamp_ns)),
        Emission(GRIPPER, GripperState(stamp_ns=stamp_ns, width_m=width_m, valid=np.ones(2, bool))),
    ]


def _rz(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _ry(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


_GRIP = slice(17, 19)  # the gripper widths in BodyState.vector()


def _min_jerk(s: float) -> float:
    return s * s * s * (10.0 - 15.0 * s + 6.0 * s * s)


class Script:
    """A demonstration being written: keyframed body states joined by minimum-jerk segments.

    Each call appends one segment from the current state to a new one; ``state`` is where
    the script stands after its last segment.

    Args:
        start: The body state the script starts from (default: standing at the origin).
    """

    def __init__(self, start: BodyState | None = None) -> None:
        self.state = start or BodyState()
        self.segments: list[_Segment] = []

    def go(
        self,
        duration_s: float,
        phase: str,
        swing: str | None = None,
        grip_switch: float | None = None,
        **changes,
    ) -> None:
        """Move to the current state with ``changes`` (BodyState fields) over ``duration_s`` [s].

        Args:
            duration_s: Segment duration [s].
            phase: Name of the segment.
            swing: The foot that lifts on the way ("left", "right").
            grip_switch: The gripper widths jump to their new values at this fraction of the
                segment (a throw's release) instead of following the minimum-jerk blend.
            **changes: BodyState fields of the segment's end.
        """
        new = replace(self.state, **changes)
        self.segments.append(
            _Segment(duration_s, self.state.vector(), new.vector(), swing, phase, grip_switch)
        )
        self.state = new

    def hold(self, duration_s: float, phase: str = "stand") -> None:
        """Keep the current state for ``duration_s`` [s]."""
        self.go(duration_s, phase)

    def step(
        self,
        foot: Literal["left", "right"],
        forward_m: float,
        *,
        left_m: float = 0.0,
        turn_rad: float = 0.0,
        duration_s: float = 0.7,
        phase: str = "step",
    ) -> None:
        """One step of ``foot``: it lands ``forward_m`` ahead of and ``left_m`` beside its
        place next to the stance foot, in the heading turned by ``turn_rad`` [m, rad]; the
        pelvis moves to between the feet."""
        s = self.state
        yaw = s.yaw + turn_rad
        heading = _rz(yaw)
        side = 0.11 if foot == "left" else -0.11
        other = s.rfoot if foot == "left" else s.lfoot
        # The new foot lands beside/ahead of the stance foot, in the new heading.
        base = np.array([other[0], other[1], 0.0]) + heading @ np.array(
            [forward_m, side * 2 + left_m, 0.0]
        )
        target = (float(base[0]), float(base[1]), yaw)
        mid = (np.array(target[:2]) + np.array(other[:2])) / 2
        key = "lfoot" if foot == "left" else "rfoot"
        self.go(
            duration_s,
            phase,
            swing=foot,
            **{key: target, "pelvis_xy": (float(mid[0]), float(mid[1])), "yaw": yaw},
        )

    def walk(self, distance_m: float, step_m: float = 0.25, step_s: float = 0.65) -> None:
        """Walk ``distance_m`` [m] straight ahead in steps of at most ``step_m``, left foot
        first, ending with the feet together."""
        n = max(1, int(round(distance_m / step_m)))
        for i in range(n):
            self.step("left" if i % 2 == 0 else "right", distance_m / n, duration_s=step_s,
                      phase="walk")  # fmt: skip
        self.step("left" if n % 2 == 0 else "right", 0.0, duration_s=step_s, phase="walk")

    def turn(self, angle_rad: float, steps: int = 3, step_s: float = 0.7) -> None:
        """Turn on the spot by ``angle_rad`` [rad] (positive: left) in ``steps`` steps, the
        foot on the turn's side first, ending with the feet together."""
        first = "left" if angle_rad > 0 else "right"
        other = "right" if first == "left" else "left"
        for i in range(steps):
            self.step(first if i % 2 == 0 else other, 0.0, turn_rad=angle_rad / steps,
                      duration_s=step_s, phase="turn")  # fmt: skip
        self.step(other if steps % 2 == 1 else first, 0.0, duration_s=step_s, phase="turn")


@dataclass(frozen=True)
class _Segment:
    duration_s: float
    start: np.ndarray  # BodyState vectors
    end: np.ndarray
    swing: str | None
    phase: str
    grip_switch: float | None


def _build_script() -> Script:
    sc = Script()
    rest_l, rest_r = sc.state.lhand, sc.state.rhand
    sc.hold(1.5)
    # Right hand: reach to the table, grasp, lift, put down, release, back.
    sc.go(1.5, "reach_right", rhand=(0.50, -0.15, -0.55), bend=0.15)
    sc.go(0.6, "grasp_right", grip=(GRIP_OPEN_M, GRIP_CLOSED_M))
    sc.go(1.0, "lift_right", rhand=(0.45, -0.05, -0.35))
    sc.go(1.0, "place_right", rhand=(0.50, 0.05, -0.55))
    sc.go(0.6, "release_right", grip=(GRIP_OPEN_M, GRIP_OPEN_M))
    sc.go(1.2, "retract_right", rhand=rest_r, bend=0.0)
    # Left hand, mirrored.
    sc.go(1.5, "reach_left", lhand=(0.50, 0.15, -0.55), bend=0.15)
    sc.go(0.6, "grasp_left", grip=(GRIP_CLOSED_M, GRIP_OPEN_M))
    sc.go(1.0, "lift_left", lhand=(0.45, 0.05, -0.30))
    sc.go(0.6, "release_left", grip=(GRIP_OPEN_M, GRIP_OPEN_M))
    sc.go(1.2, "retract_left", lhand=rest_l, bend=0.0)
    # Walk backwards two steps pairs, turn left 90° in three steps, crouch, bend, undo.
    for foot in ("left", "right", "left", "right"):
        sc.step(foot, -0.125 if foot == "left" else 0.0, phase="step_back")
    for foot in ("left", "right", "left"):
        sc.step(foot, 0.0, turn_rad=np.pi / 6, phase="turn_left")
    sc.step("right", 0.0, phase="turn_left")
    sc.go(
        1.5,
        "crouch",
        pelvis_h=0.62,
        bend=0.35,
        lhand=(0.40, 0.18, -0.55),
        rhand=(0.40, -0.18, -0.55),
    )
    sc.go(0.6, "crouch_grasp", grip=(GRIP_CLOSED_M, GRIP_CLOSED_M))
    sc.go(1.5, "stand_up", pelvis_h=0.95, bend=0.0, lhand=rest_l, rhand=rest_r)
    sc.go(
        1.5, "bend", bend=0.75, lhand=(0.35, 0.18, -0.45), rhand=(0.35, -0.18, -0.45), pelvis_h=0.90
    )
    sc.go(0.6, "bend_release", grip=(GRIP_OPEN_M, GRIP_OPEN_M))
    sc.go(1.5, "unbend", bend=0.0, lhand=rest_l, rhand=rest_r, pelvis_h=0.95)
    for foot in ("right", "left", "right"):
        sc.step(foot, 0.0, turn_rad=-np.pi / 6, phase="turn_right")
    sc.step("left", 0.0, phase="turn_right")
    for foot in ("left", "right", "left", "right"):
        sc.step(foot, 0.125 if foot == "left" else 0.0, phase="step_forward")
    sc.hold(1.0)
    # Close the loop exactly (numerical drift of the step geometry).
    sc.go(
        0.5, "stand", **{k: getattr(BodyState(), k) for k in ("pelvis_xy", "yaw", "lfoot", "rfoot")}
    )
    return sc


class Demonstrator:
    """Keypoint poses and gripper widths of the scripted demonstrator at any time.

    Args:
        num_keypoints: 5 (K5) or 7 (K7, knees added).
        origin_xy: Where the demonstrator's start pelvis stands on the floor [m].
        script: What it does (default: the capture loop of the module doc).
        loop: Repeat the script; otherwise its last state holds after ``period_s``.
    """

    def __init__(
        self,
        num_keypoints: int = 5,
        origin_xy: tuple[float, float] = (0.0, 0.0),
        script: Script | None = None,
        loop: bool = True,
    ):
        self.layout = layout(num_keypoints)
        self.origin = np.array([origin_xy[0], origin_xy[1], 0.0])
        self.loop = loop
        self._segments = (script or _build_script()).segments
        self._starts = np.cumsum([0.0] + [s.duration_s for s in self._segments])
        self.period_s = float(self._starts[-1])

    def state_at(self, t_s: float) -> tuple[np.ndarray, str | None, float, str]:
        """(BodyState vector, swinging foot, segment progress in [0, 1], phase) at ``t_s`` [s]."""
        t = t_s % self.period_s if self.loop else min(max(t_s, 0.0), self.period_s * (1 - 1e-9))
        i = int(np.searchsorted(self._starts, t, side="right") - 1)
        i = min(i, len(self._segments) - 1)
        seg = self._segments[i]
        a, b = seg.start, seg.end
        s = (t - self._starts[i]) / seg.duration_s
        v = a + (b - a) * _min_jerk(s)
        if seg.grip_switch is not None:
            v[_GRIP] = b[_GRIP] if s >= seg.grip_switch else a[_GRIP]
        return v, seg.swing, s, seg.phase

    def phase_span_s(self, phase: str) -> tuple[float, float]:
        """Start and end [s] of the first segment named ``phase``."""
        for i, seg in enumerate(self._segments):
            if seg.phase == phase:
                return float(self._starts[i]), float(self._starts[i + 1])
        raise ConfigError(
            f"the script has no phase {phase!r}; phases: "
            f"{', '.join(dict.fromkeys(s.phase for s in self._segments))}"
        )

    def tcp_at(self, t_s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The TCPs only (what drives the grippers), cheaper than :meth:`pose_at`: positions
        (2, 3) [m], quaternions (2, 4) (w, x, y, z), widths (2,) [m], left then right."""
        st = BodyState.from_vector(self.state_at(t_s)[0])
        chest = self.origin + chest_m(st)
        heading = _rz(st.yaw)
        pos = np.array([chest + heading @ np.array(st.lhand), chest + heading @ np.array(st.rhand)])
        quat = quat_from_mat(np.array([tcp_rotation(st, "left"), tcp_rotation(st, "right")]))
        return pos, quat, np.asarray(st.grip, dtype=float)

    def pose_at(self, t_s: float) -> Pose:
        v, swing, s, phase = self.state_at(t_s)
        st = BodyState.from_vector(v)
        heading = _rz(st.yaw)
        pelvis = self.origin + np.array([*st.pelvis_xy, st.pelvis_h])
        chest = self.origin + chest_m(st)
        lift = STEP_LIFT_M * np.sin(np.pi * s)
        feet = {}
        for name, f in (("left", st.lfoot), ("right", st.rfoot)):
            z = FOOT_HEIGHT_M + (lift if swing == name else 0.0)
            feet[name] = (self.origin + np.array([f[0], f[1], z]), _rz(f[2]))
        frames = {
            Keypoint.PELVIS: (pelvis, heading @ _ry(0.5 * st.bend)),
            Keypoint.LEFT_FOOT: feet["left"],
            Keypoint.RIGHT_FOOT: feet["right"],
            Keypoint.LEFT_TCP: (chest + heading @ np.array(st.lhand), tcp_rotation(st, "left")),
            Keypoint.RIGHT_TCP: (chest + heading @ np.array(st.rhand), tcp_rotation(st, "right")),
        }
        for side, sign in (("left", 1.0), ("right", -1.0)):
            hip = pelvis + heading @ np.array([0.0, sign * HIP_HALF_WIDTH_M, -HIP_DROP_M])
            frames[Keypoint.LEFT_KNEE if side == "left" else Keypoint.RIGHT_KNEE] = (
                _knee(hip, feet[side][0], heading[:, 0]),
                heading,
            )
        pos = np.array([frames[k][0] for k in self.layout])
        quat = quat_from_mat(np.array([frames[k][1] for k in self.layout]))
        return Pose(pos_m=pos, quat=quat, grip_m=np.asarray(st.grip, dtype=float), phase=phase)


def _knee(hip: np.ndarray, foot: np.ndarray, forward: np.ndarray) -> np.ndarray:
    """Knee of a two-link leg from hip to foot, bending forward."""
    d = foot - hip
    dist = float(np.linalg.norm(d))
    axis = d / dist
    half = min(dist / 2, THIGH_M * 0.999)
    out = forward - axis * float(forward @ axis)
    out /= np.linalg.norm(out)
    return hip + axis * half + out * np.sqrt(THIGH_M**2 - half**2)
