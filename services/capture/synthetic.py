"""Synthetic whole-body references for evaluation: stand, walk, turn, crouch, reach.

Joint-space trajectories written directly (no human keypoints, no SKR), on the 50 Hz
grid, with the reference root moving in the world as a human pelvis would. They exist
to exercise the controller in isolation; the acceptance runs use SKR output of scripted
human keypoints (``services.capture.human_motions``).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from common.g1 import DEFAULT_JOINT_POS
from common.messages import Reference

__all__ = ["MOTIONS", "Segment", "motion", "tour"]

STAND_HEIGHT_M = 0.783  # pelvis height of the G1 standing in TWIST2's default pose (measured)
_L_HIP, _L_KNEE, _L_ANK, _R_HIP, _R_KNEE, _R_ANK = 0, 3, 4, 6, 9, 10
_L_SH_PITCH, _L_SH_ROLL, _L_ELBOW, _R_SH_PITCH, _R_SH_ROLL, _R_ELBOW = 15, 16, 18, 22, 23, 25


def _smooth(x: float) -> float:
    """0 → 1 smoothstep on [0, 1]."""
    x = min(max(x, 0.0), 1.0)
    return x * x * (3 - 2 * x)


@dataclass(frozen=True)
class Segment:
    """A piece of motion: joint pose and root motion as functions of local time.

    ``fn(t, start) -> (joints, x, y, yaw, z)``; ``start`` is the root pose at the start.
    """

    name: str
    duration_s: float
    fn: Callable[[float, _Pose], tuple[np.ndarray, float, float, float, float]]


class _Pose(NamedTuple):
    """Where a segment starts: the root's position x, y [m] and heading yaw [rad], standing
    (pelvis at :data:`STAND_HEIGHT_M`)."""

    x: float = 0.0
    y: float = 0.0
    yaw: float = 0.0


def _stand(duration_s: float) -> Segment:
    return Segment(
        "stand",
        duration_s,
        lambda t, s: (np.array(DEFAULT_JOINT_POS), s.x, s.y, s.yaw, STAND_HEIGHT_M),
    )


def _gait(q: np.ndarray, phase: float, amp: float) -> np.ndarray:
    """Alternating leg swing: the swing leg flexes hip and knee, the stance leg extends."""
    sl, sr = max(0.0, np.sin(phase)), max(0.0, -np.sin(phase))
    q = q.copy()
    q[_L_HIP] += -amp * sl + 0.5 * amp * sr
    q[_L_KNEE] += 2 * amp * sl
    q[_L_ANK] += -amp * sl - 0.5 * amp * sr
    q[_R_HIP] += -amp * sr + 0.5 * amp * sl
    q[_R_KNEE] += 2 * amp * sr
    q[_R_ANK] += -amp * sr - 0.5 * amp * sl
    # arms swing opposite to the legs
    q[_L_SH_PITCH] += 0.3 * amp * np.sin(phase)
    q[_R_SH_PITCH] -= 0.3 * amp * np.sin(phase)
    return q


def _walk(distance_m: float, speed_m_s: float = 0.4, step_hz: float = 1.6) -> Segment:
    ramp = 1.0
    cruise = max(0.0, distance_m / speed_m_s - ramp)  # two half-ramps cover one ramp's distance
    duration = cruise + 2 * ramp

    def fn(t: float, s: _Pose):
        if t < ramp:
            d = speed_m_s * (t - ramp / np.pi * np.sin(np.pi * t / ramp)) / 2
        elif t < ramp + cruise:
            d = speed_m_s * (ramp / 2 + (t - ramp))
        else:
            u = t - ramp - cruise
            d = speed_m_s * (ramp / 2 + cruise + (u + ramp / np.pi * np.sin(np.pi * u / ramp)) / 2)
        env = _smooth(t / 0.5) * _smooth((duration - t) / 0.5)
        q = _gait(np.array(DEFAULT_JOINT_POS), 2 * np.pi * step_hz * t, 0.25 * env)
        return q, s.x + d * np.cos(s.yaw), s.y + d * np.sin(s.yaw), s.yaw, STAND_HEIGHT_M

    return Segment("walk", duration, fn)


def _turn(angle_rad: float, rate_rad_s: float = 0.5, step_hz: float = 1.6) -> Segment:
    duration = abs(angle_rad) / rate_rad_s + 1.0

    def fn(t: float, s: _Pose):
        a = angle_rad * _smooth(t / duration)
        env = _smooth(t / 0.5) * _smooth((duration - t) / 0.5)
        q = _gait(np.array(DEFAULT_JOINT_POS), 2 * np.pi * step_hz * t, 0.15 * env)
        return q, s.x, s.y, s.yaw + a, STAND_HEIGHT_M

    return Segment("turn", duration, fn)


def _crouch(
    depth_theta: float = 0.86, height_m: float = 0.53, down_s: float = 2.0, hold_s: float = 2.0
) -> Segment:
    """Hips, knees and ankles fold (θ, 2θ, θ) with the feet flat: pelvis to ``height_m``."""
    duration = 2 * down_s + hold_s

    def fn(t: float, s: _Pose):
        a = _smooth(t / down_s) if t < down_s + hold_s else _smooth((duration - t) / down_s)
        q = np.array(DEFAULT_JOINT_POS)
        th = 0.2 + a * (depth_theta - 0.2)
        for hip, knee, ank in ((_L_HIP, _L_KNEE, _L_ANK), (_R_HIP, _R_KNEE, _R_ANK)):
            q[hip], q[knee], q[ank] = -th, 2 * th, -th
        return q, s.x, s.y, s.yaw, STAND_HEIGHT_M + a * (height_m - STAND_HEIGHT_M)

    return Segment("crouch", duration, fn)


def _reach(side: str, duration_s: float = 3.0) -> Segment:
    """One arm reaches forward and up (shoulder pitch −1.3 rad, elbow nearly straight), and back."""
    sp, roll, el = (
        (_L_SH_PITCH, _L_SH_ROLL, _L_ELBOW)
        if side == "left"
        else (_R_SH_PITCH, _R_SH_ROLL, _R_ELBOW)
    )

    def fn(t: float, s: _Pose):
        a = _smooth(t / (duration_s / 3)) * _smooth((duration_s - t) / (duration_s / 3))
        q = np.array(DEFAULT_JOINT_POS)
        q[sp] += a * -1.3
        q[roll] += a * (-0.3 if side == "left" else 0.3)
        q[el] += a * (0.3 - q[el])
        return q, s.x, s.y, s.yaw, STAND_HEIGHT_M

    return Segment(f"reach_{side}", duration_s, fn)


MOTIONS: dict[str, Callable[[], list[Segment]]] = {
    "stand": lambda: [_stand(60.0)],
    "walk": lambda: [_stand(1.0), _walk(2.0), _stand(2.0)],
    "turn": lambda: [_stand(1.0), _turn(np.pi / 2), _stand(2.0)],
    "crouch": lambda: [_stand(1.0), _crouch(), _stand(2.0)],
    "reach": lambda: [_stand(1.0), _reach("left"), _reach("right"), _stand(1.0)],
    "tour": lambda: [
        _stand(2.0),
        _walk(2.0),
        _stand(1.0),
        _turn(np.pi / 2),
        _stand(1.0),
        _crouch(),
        _stand(1.0),
        _reach("left"),
        _reach("right"),
        _stand(2.0),
    ],
}


class motion:  # noqa: N801 - reads as a function: motion("walk")(t)
    """A named motion as a function of time: ``motion("walk").at(t)`` → Reference.

    Args:
        name: One of :data:`MOTIONS`.
        start_xy_yaw: Root pose at t = 0.
        loop: Repeat after the end (else the last pose holds).
    """

    def __init__(
        self,
        name: str,
        start_xy_yaw: tuple[float, float, float] = (0.0, 0.0, 0.0),
        loop: bool = False,
    ):
        from common.errors import ConfigError

        if name not in MOTIONS:
            raise ConfigError(
                f"motion {name!r} does not exist; available motions: {', '.join(MOTIONS)}"
            )
        self.name = name
        self.segments = MOTIONS[name]()
        self.loop = loop
        self.duration_s = sum(s.duration_s for s in self.segments)
        starts = []
        pose = _Pose(*start_xy_yaw)
        for seg in self.segments:
            starts.append(pose)
            _, x, y, yaw, z = seg.fn(seg.duration_s, pose)
            pose = _Pose(x, y, yaw)
        self._starts = starts

    def sample(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, str]:
        """(root_pos 3, root_quat wxyz 4, joints 29, segment name) at time t [s]."""
        if self.loop and self.duration_s > 0:
            t = t % self.duration_s
        t = min(max(t, 0.0), self.duration_s)
        for seg, start in zip(self.segments, self._starts, strict=True):  # noqa: B007 - used below
            if t <= seg.duration_s:
                break
            t -= seg.duration_s
        q, x, y, yaw, z = seg.fn(t, start)
        quat = np.array([np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)])
        return np.array([x, y, z]), quat, q, seg.name

    def at(self, t: float, stamp_ns: int, seq: int = 0, source: str = "synthetic") -> Reference:
        pos, quat, q, _ = self.sample(t)
        return Reference(
            stamp_ns=stamp_ns, seq=seq, source=source, root_pos_m=pos, root_quat=quat, joint_pos=q
        )


def tour() -> motion:
    return motion("tour")


def publish(
    name: str,
    bus_cfg,
    rate_hz: float = 50.0,
    duration_s: float | None = None,
    stop_after_s: float | None = None,
    loop: bool = False,
    stop=None,
) -> int:
    """Publish motion ``name`` as References at ``rate_hz`` with absolute deadlines.

    Args:
        stop_after_s: Go silent after this long (the process stays alive): fault tests.
    Returns:
        The number of references published.
    """
    from common.messages import now_ns
    from common.topics import REFERENCE
    from services.capture.playback import play

    mo = motion(name, loop=loop)

    def reference(t: float) -> Reference | None:
        return mo.at(t, stamp_ns=now_ns()) if stop_after_s is None or t < stop_after_s else None

    duration = mo.duration_s if duration_s is None else duration_s
    return play(bus_cfg, "retarget", REFERENCE, reference, duration, rate_hz, name, stop)


def main() -> None:
    import argparse

    from common.bus import BusConfig
    from common.lifecycle import stop_on_signals

    p = argparse.ArgumentParser(
        description="Publish a synthetic whole-body reference on the bus (50 Hz)."
    )
    p.add_argument("--motion", default="stand", choices=sorted(MOTIONS))
    p.add_argument("--connect", default="tcp/127.0.0.1:7447")
    p.add_argument("--robot-id", default="g1")
    p.add_argument("--rate-hz", type=float, default=50.0)
    p.add_argument("--duration-s", type=float, default=None, help="default: the motion's length")
    p.add_argument("--stop-after-s", type=float, default=None, help="go silent after this long")
    p.add_argument("--loop", action="store_true")
    a = p.parse_args()
    stop = stop_on_signals()
    n = publish(
        a.motion,
        BusConfig(robot_id=a.robot_id, connect=(a.connect,)),
        a.rate_hz,
        a.duration_s,
        a.stop_after_s,
        a.loop,
        stop,
    )
    print(f'{{"published": {n}}}', flush=True)


if __name__ == "__main__":
    main()
