"""Synthetic human keypoint motions for the controller's acceptance runs (via SKR).

The scripted demonstrator of ``services/capture/demonstrator.py`` (keyframed body
states joined by minimum-jerk segments, K5/K7 keypoints) with one script per motion
instead of its single loop: stand, walk forward 2 m, turn 90° on the spot, crouch (robot
pelvis to ~0.55 m), reach forward and up with each hand. They do not loop: after the
last keyframe the pose holds.

Heights: SKR maps a human pelvis at height h to a robot pelvis at about
λ_leg · (h − foot keypoint height) (eq. leg_scaling, floor mode, λ_leg = 0.75). The
demonstrator's 0.95 m pelvis stands the robot at 0.68 m with its knees bent 1.2 rad;
this operator is taller (``STAND_PELVIS_H_M``), so the robot stands near TWIST2's own
default pose (0.75 m), and crouches to ``CROUCH_PELVIS_H_M`` (robot ~0.57 m).

Reach: the hand goes 0.40 m ahead of the chest and 0.25 m below it, not up to the G1's
shoulder height: the G1's arms are shorter than the operator's, and a reach that high
straightens the elbow and makes the G1 step forward while it holds the pose.

``python -m services.capture.human_motions --motion walk`` publishes the keypoints at
90 Hz on ``capture/keypoints`` for ``python -m services.retarget`` to turn into
references.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from common.errors import ConfigError
from common.messages import KeypointFrame
from services.capture.demonstrator import FOOT_HEIGHT_M, BodyState, Demonstrator, Script

__all__ = [
    "CROUCH_PELVIS_H_M",
    "HUMAN_MOTIONS",
    "HumanMotion",
    "STAND_PELVIS_H_M",
    "robot_pelvis_height_m",
]

STAND_PELVIS_H_M = 1.04
CROUCH_PELVIS_H_M = 0.76
LEG_SCALE = 0.75  # SKR's default λ_leg


def robot_pelvis_height_m(human_pelvis_h_m: float, leg_scale: float = LEG_SCALE) -> float:
    """The robot pelvis height SKR gives a human pelvis height (floor mode) [m], approximately."""
    return leg_scale * (human_pelvis_h_m - FOOT_HEIGHT_M)


def _crouch(sc: Script, down_s: float = 2.0, hold_s: float = 2.0) -> None:
    up = sc.state
    sc.go(
        down_s,
        "crouch",
        pelvis_h=CROUCH_PELVIS_H_M,
        bend=0.3,
        lhand=(0.40, 0.18, -0.50),
        rhand=(0.40, -0.18, -0.50),
    )
    sc.hold(hold_s, "crouch")
    sc.go(down_s, "stand_up", pelvis_h=up.pelvis_h, bend=up.bend, lhand=up.lhand, rhand=up.rhand)


def _reach(sc: Script, side: str, move_s: float = 1.5, hold_s: float = 1.0) -> None:
    rest = sc.state
    key = "lhand" if side == "left" else "rhand"
    y = 0.15 if side == "left" else -0.15
    # Only the hand moves (swing=None: both feet stay planted); forward, table height (see
    # module doc).
    sc.go(move_s, f"reach_{side}", swing=None, grip_switch=None, **{key: (0.40, y, -0.25)})
    sc.hold(hold_s, f"reach_{side}")
    sc.go(move_s, f"reach_{side}", swing=None, grip_switch=None, **{key: getattr(rest, key)})


def _script(name: str, stand_h: float) -> Script:
    sc = Script(replace(BodyState(), pelvis_h=stand_h))
    sc.hold(1.5)
    if name == "stand":
        sc.hold(58.5)
    elif name == "walk":
        sc.walk(2.0)
    elif name == "turn":
        sc.turn(np.pi / 2)
    elif name == "crouch":
        _crouch(sc)
    elif name == "reach":
        _reach(sc, "left")
        _reach(sc, "right")
    elif name == "tour":
        sc.walk(2.0)
        sc.hold(1.0)
        sc.turn(np.pi / 2)
        sc.hold(1.0)
        _crouch(sc)
        sc.hold(1.0)
        _reach(sc, "left")
        _reach(sc, "right")
    sc.hold(2.0)
    return sc


HUMAN_MOTIONS = ("stand", "walk", "turn", "crouch", "reach", "tour")


class HumanMotion(Demonstrator):
    """One scripted human motion: ``pose_at(t)`` → K keypoint poses (no loop).

    Args:
        name: One of :data:`HUMAN_MOTIONS`.
        num_keypoints: 5 (K5) or 7 (K7).
        stand_pelvis_h_m: Standing pelvis height of the operator [m].
    """

    def __init__(
        self, name: str, num_keypoints: int = 5, stand_pelvis_h_m: float = STAND_PELVIS_H_M
    ):
        if name not in HUMAN_MOTIONS:
            raise ConfigError(
                f"human motion {name!r} does not exist; available: {', '.join(HUMAN_MOTIONS)}"
            )
        super().__init__(num_keypoints, script=_script(name, stand_pelvis_h_m), loop=False)
        self.name = name

    @property
    def duration_s(self) -> float:
        return self.period_s

    def frames(self, rate_hz: float = 90.0) -> list[KeypointFrame]:
        """The motion sampled at ``rate_hz`` [Hz] from t = 0 to its end, stamped t [ns]."""
        ts = np.arange(int(np.floor(self.duration_s * rate_hz)) + 1) / rate_hz
        poses = [self.pose_at(float(t)) for t in ts]
        return [
            KeypointFrame(
                stamp_ns=int(round(t * 1e9)),
                pos_m=p.pos_m,
                quat=p.quat,
                valid=np.ones(len(p.pos_m), bool),
            )
            for t, p in zip(ts, poses, strict=True)
        ]


def publish(name: str, bus_cfg, rate_hz: float = 90.0, num_keypoints: int = 5, stop=None) -> int:
    """Publish motion ``name`` as KeypointFrames at ``rate_hz`` (absolute deadlines); the count."""
    from common.messages import now_ns
    from common.topics import KEYPOINTS
    from services.capture.playback import play

    mo = HumanMotion(name, num_keypoints)

    def frame(t: float) -> KeypointFrame:
        pose = mo.pose_at(t)
        return KeypointFrame(
            stamp_ns=now_ns(),
            pos_m=pose.pos_m,
            quat=pose.quat,
            valid=np.ones(len(pose.pos_m), bool),
        )

    return play(bus_cfg, "capture", KEYPOINTS, frame, mo.duration_s, rate_hz, name, stop)


def main() -> None:
    import argparse

    from common.bus import BusConfig
    from common.lifecycle import stop_on_signals

    p = argparse.ArgumentParser(
        description="Publish a synthetic human keypoint motion on the bus (90 Hz)."
    )
    p.add_argument("--motion", default="stand", choices=HUMAN_MOTIONS)
    p.add_argument("--connect", default="tcp/127.0.0.1:7447")
    p.add_argument("--robot-id", default="g1")
    p.add_argument("--rate-hz", type=float, default=90.0)
    p.add_argument("--keypoints", type=int, default=5, choices=(5, 7))
    a = p.parse_args()
    stop = stop_on_signals()
    n = publish(
        a.motion, BusConfig(robot_id=a.robot_id, connect=(a.connect,)), a.rate_hz, a.keypoints, stop
    )
    print(f'{{"published": {n}}}', flush=True)


if __name__ == "__main__":
    main()
