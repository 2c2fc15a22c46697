"""The scripted human's demonstration of each task, written from the task instance.

One :class:`~services.capture.demonstrator.Script` per task (``SCRIPTS``): the hand (TCP)
trajectories come from the instance's object and target poses (its seed), the body
motion (bends, steps, turns, a crouch) from the demonstrator's keyframes. Every grasp is
top-down: the gripper points straight down (its x along the world's -z) with its jaws
across the object's narrow horizontal axis (a box's or a capsule's body y; any axis for
round objects), the TCP at the object's centre height but at most ``_GRASP_BELOW_TOP_M``
below its top (the palm stays clear). Hands are placed in world coordinates through
:func:`~services.capture.demonstrator.chest_m`: a hand keyframe's offset is computed in
the body state of that same keyframe, so while the body stands still the hand moves on a
straight line in the world.

The demonstrator starts standing at the world origin facing +x (the robot's start pose).

Recovery (``recovery_m`` > 0, DART-style data for a policy that must find its way back to
an object from where its own errors put the hand): every reach of :meth:`_Writer.pick`
first ends above a point offset horizontally from the pre-grasp point, by a magnitude
uniform in [recovery_m / 2, recovery_m] in a uniform direction (drawn from the instance's
seed), and the hand then corrects to the pre-grasp point in ``_CORRECT_S`` before it
descends: the demonstrations then show, from off-path hands, the way back to the object.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import replace

import numpy as np

from common.errors import ConfigError
from services.capture.demonstrator import (
    GRIP_CLOSED_M,
    GRIP_OPEN_M,
    TCP_PITCH_PER_BEND,
    TCP_PITCH_RAD,
    BodyState,
    Script,
    chest_m,
)
from world.objects import ObjectSpec
from world.tasks import Task, TaskInstance

__all__ = ["SCRIPTS", "script_for"]

_GRASP_BELOW_TOP_M = 0.035  # the palm's underside is 0.04 m above the TCP
_ABOVE_M = 0.12  # pre-grasp and retreat height above the grasp or place point [m]
_CARRY_Z_M = 0.92  # TCP height while carrying over a table [m]
# Where the hands rest, from the chest (heading frame) [m], the grippers pointing down: low
# beside the hips (a standing TCP 0.85 m high), inside the G1's workspace, as a demonstrator
# told to stay within the robot's reach holds them (UMI's practice); the robot's arms then
# rest in front of it, and reaching for a top-down grasp only translates the gripper.
_REST_HAND_M = {"left": (0.25, 0.28, -0.55), "right": (0.25, -0.28, -0.55)}
_REST_WRIST = (float(np.pi / 2 - TCP_PITCH_RAD), 0.0)  # pitch, yaw [rad]: straight down
_DROP_M = 0.012  # an object is let go this far above where it rests [m]
_BEND = 0.2  # torso bend while working at a table [rad]
_SETTLE_S = 1.5  # the final hold: the released object comes to rest [s]
_G = 9.81
# The ball leaves the opening jaws at this fraction of the hand's planned peak speed (the
# gripper lags its mocap target through the weld); the thrower aims for it.
_RELEASE_SPEED_RATIO = 0.94
_CORRECT_S = 0.6  # the recovery's correction from the offset point to the pre-grasp [s]


def _rz(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


class _Writer:
    """Appends hand moves given in world coordinates to a script; ``recovery_m`` and
    ``rng`` draw each reach's offset (module docstring; 0: none)."""

    def __init__(self, sc: Script, recovery_m: float, rng: np.random.Generator) -> None:
        self.sc = sc
        self.recovery_m = recovery_m
        self.rng = rng

    def hand(
        self,
        side: str,
        duration_s: float,
        phase: str,
        tcp_m: np.ndarray | Sequence[float] | None = None,
        jaw_yaw: float | None = None,
        width_m: float | None = None,
        grip_switch: float | None = None,
        **body,
    ) -> None:
        """Move the ``side`` TCP to ``tcp_m`` (world) [m] pointing down with its jaws along
        world yaw ``jaw_yaw`` [rad], its gripper to ``width_m`` [m], while the body changes
        by ``body`` (BodyState fields); None keeps the current value."""
        new = replace(self.sc.state, **body)
        changes = dict(body)
        if tcp_m is not None:
            off = _rz(new.yaw).T @ (np.asarray(tcp_m, float) - chest_m(new))
            changes["lhand" if side == "left" else "rhand"] = tuple(float(v) for v in off)
        key = "lwrist" if side == "left" else "rwrist"
        if jaw_yaw is not None or "bend" in body:
            old_yaw = getattr(self.sc.state, key)[1]
            yaw = old_yaw if jaw_yaw is None else _wrap_half_turn(jaw_yaw - new.yaw)
            pitch = np.pi / 2 - TCP_PITCH_RAD - TCP_PITCH_PER_BEND * new.bend  # straight down
            changes[key] = (float(pitch), float(yaw))
        if width_m is not None:
            g = list(self.sc.state.grip)
            g[0 if side == "left" else 1] = width_m
            changes["grip"] = (g[0], g[1])
        self.sc.go(duration_s, phase, grip_switch=grip_switch, **changes)

    def pick(
        self, side: str, obj: ObjectSpec, pos_m: tuple, yaw_rad: float, jaw: float | None = None
    ) -> float:
        """Reach above the object, descend, close, lift to the carry height; the jaws along
        world yaw ``jaw`` [rad] (default: across the object's narrow axis, or the heading's
        y for round objects). Returns the TCP's height above the object's centre [m]."""
        if jaw is None:
            jaw = yaw_rad if obj.shape in ("box", "capsule") else self.sc.state.yaw
        z = _grasp_z(obj, pos_m[2])
        above = np.array([pos_m[0], pos_m[1], z + _ABOVE_M])
        off = np.zeros(3)
        if self.recovery_m > 0:
            r = self.recovery_m * self.rng.uniform(0.5, 1.0)
            a = self.rng.uniform(-np.pi, np.pi)
            off[:2] = r * np.cos(a), r * np.sin(a)
        self.hand(side, 1.4, f"reach_{side}", above + off, jaw, GRIP_OPEN_M, bend=_BEND)
        if self.recovery_m > 0:
            self.hand(side, _CORRECT_S, f"correct_{side}", above)
        self.hand(side, 0.8, f"descend_{side}", above - [0, 0, _ABOVE_M])
        self.hand(side, 0.5, f"grasp_{side}", width_m=GRIP_CLOSED_M)
        self.hand(side, 1.0, f"lift_{side}", [pos_m[0], pos_m[1], _CARRY_Z_M])
        return z - pos_m[2]

    def place(
        self, side: str, rest_m: np.ndarray, held_m: float, jaw_yaw: float | None = None
    ) -> None:
        """Carry over ``rest_m`` (where the held object's centre will rest) [m], lower it to
        just above, open, retreat upwards; ``held_m``: the TCP's height above the held
        object's centre (:meth:`pick`) [m]."""
        z = float(rest_m[2]) + _DROP_M + held_m
        over = np.array([rest_m[0], rest_m[1], max(_CARRY_Z_M, z + _ABOVE_M)])
        self.hand(side, 1.5, f"carry_{side}", over, jaw_yaw)
        self.hand(side, 0.9, f"lower_{side}", [rest_m[0], rest_m[1], z])
        self.hand(side, 0.4, f"release_{side}", width_m=GRIP_OPEN_M)
        self.hand(side, 0.8, f"retreat_{side}", [rest_m[0], rest_m[1], z + _ABOVE_M])

    def rest(self, side: str, duration_s: float = 1.2, **body) -> None:
        """Bring the hand back to its rest pose beside the body (heading frame)."""
        key = "lhand" if side == "left" else "rhand"
        self.sc.go(
            duration_s,
            f"rest_{side}",
            **{key: _REST_HAND_M[side], f"{key[0]}wrist": _REST_WRIST},
            **body,
        )


def _grasp_z(obj: ObjectSpec, centre_z_m: float) -> float:
    return max(centre_z_m, centre_z_m + obj.half_height_m - _GRASP_BELOW_TOP_M)


def _wrap_half_turn(a: float) -> float:
    """``a`` modulo π into [-π/2, π/2) (a parallel jaw is symmetric under a half turn)."""
    return float((a + np.pi / 2) % np.pi - np.pi / 2)


def _begin(inst: TaskInstance, recovery_m: float) -> tuple[Script, _Writer]:
    rest = BodyState(
        lhand=_REST_HAND_M["left"],
        rhand=_REST_HAND_M["right"],
        lwrist=_REST_WRIST,
        rwrist=_REST_WRIST,
    )
    sc = Script(rest)
    sc.hold(1.0)
    return sc, _Writer(sc, recovery_m, np.random.default_rng([inst.seed, 1]))


def _end(sc: Script) -> Script:
    sc.hold(_SETTLE_S, "settle")
    return sc


def _pick_place(inst: TaskInstance, recovery_m: float) -> Script:
    from world.tasks.pick_place import BREAD, PLATE

    sc, w = _begin(inst, recovery_m)
    bread, plate = inst.placement("bread"), inst.placement("plate")
    held = w.pick("right", BREAD, bread.pos_m, bread.yaw_rad)
    top = plate.pos_m[2] + PLATE.half_height_m + BREAD.half_height_m
    w.place("right", np.array([plate.pos_m[0], plate.pos_m[1], top]), held)
    w.rest("right", bend=0.0)
    return _end(sc)


def _bimanual(inst: TaskInstance, recovery_m: float) -> Script:
    from world.tasks.bimanual import BASKET, CUCUMBER, EGGPLANT

    sc, w = _begin(inst, recovery_m)
    basket = inst.placement("basket")
    bx = _rz(basket.yaw_rad)[:, 1]  # the basket's y axis; the vegetables lie across it
    if bx[1] > 0:
        bx = -bx  # pointing to the right (world -y): the eggplant's side
    floor = basket.pos_m[2] - BASKET.half_height_m + BASKET.wall_m
    for side, obj, sign in (("right", EGGPLANT, 1.0), ("left", CUCUMBER, -1.0)):
        p = inst.placement(obj.name)
        held = w.pick(side, obj, p.pos_m, p.yaw_rad)
        spot = np.asarray(basket.pos_m) + sign * 0.055 * bx
        spot[2] = floor + obj.size_m[0]
        w.place(side, spot, held, jaw_yaw=float(np.arctan2(-bx[0], bx[1])))
        w.rest(side, bend=0.0 if side == "left" else _BEND)
    return _end(sc)


def _deliver(inst: TaskInstance, recovery_m: float) -> Script:
    from world.tasks.deliver import CUP, TABLE_B

    sc, w = _begin(inst, recovery_m)
    cup = inst.placement("cup")
    held = w.pick("right", CUP, cup.pos_m, cup.yaw_rad)
    # Carried in front of the chest, high enough to clear both tables.
    w.hand("right", 1.2, "carry", [0.3, -0.15, _CARRY_Z_M], bend=0.0)
    sc.turn(np.pi / 2)
    sc.walk(TABLE_B.pos_m[1] - sc.state.pelvis_xy[1])
    sc.turn(-np.pi / 2)
    y = float(np.clip(sc.state.pelvis_xy[1] - 0.1, TABLE_B.pos_m[1] - 0.2, TABLE_B.pos_m[1] + 0.2))
    rest = np.array([TABLE_B.pos_m[0] - 0.05, y, TABLE_B.top_z_m + CUP.half_height_m])
    w.hand("right", 0.8, "reach_b", bend=_BEND)
    w.place("right", rest, held)
    w.rest("right", bend=0.0)
    return _end(sc)


def _throw(inst: TaskInstance, recovery_m: float) -> Script:
    from world.tasks.throw import BALL, TARGET

    sc, w = _begin(inst, recovery_m)
    ball, target = inst.placement("ball"), inst.placement("target")
    # Ballistic aim: release at p0 with speed v at elevation α so that the ball's centre
    # passes the target's centre at aim height: v² = g D² / (2 cos²α (z0 + D tanα − z_aim)).
    alpha = np.radians(45.0)
    p0 = np.array([0.25, ball.pos_m[1], 1.25])
    aim = np.array([target.pos_m[0], target.pos_m[1], target.pos_m[2] - TARGET.half_height_m])
    aim[2] += BALL.size_m[0] + 0.08
    d_xy = aim[:2] - p0[:2]
    dist = float(np.linalg.norm(d_xy))
    h = d_xy / dist
    v = np.sqrt(_G * dist**2 / (2 * np.cos(alpha) ** 2 * (p0[2] + dist * np.tan(alpha) - aim[2])))
    u = np.array([h[0] * np.cos(alpha), h[1] * np.cos(alpha), np.sin(alpha)])
    # Jaws across the throw: opening them does not push the ball sideways.
    w.pick("right", BALL, ball.pos_m, ball.yaw_rad, jaw=float(np.arctan2(h[1], h[0])))
    # The release is the middle of a minimum-jerk swing from A to B, where the hand is
    # fastest (1.875 · |B − A| / T) and does not accelerate.
    half_m = 0.3
    swing_s = 1.875 * 2 * half_m * _RELEASE_SPEED_RATIO / v
    w.hand("right", 1.2, "wind_up", p0 - half_m * u, bend=0.0)
    w.hand("right", swing_s, "throw", p0 + half_m * u, width_m=GRIP_OPEN_M, grip_switch=0.5)
    sc.hold(0.5, "follow_through")
    w.rest("right")
    sc.hold(1.5, "flight")
    return _end(sc)


def _under_table(inst: TaskInstance, recovery_m: float) -> Script:
    from world.tasks.under_table import PAPER

    sc, w = _begin(inst, recovery_m)
    ball, bin_ = inst.placement("paper_ball"), inst.placement("bin")
    # The left hand held at the side, low and back, clear of the table in the crouch.
    sc.go(0.8, "left_aside", lhand=(0.0, 0.28, -0.45))
    w.pick("right", PAPER, ball.pos_m, ball.yaw_rad)
    w.hand("right", 1.0, "lift_clear", [0.18, ball.pos_m[1], _CARRY_Z_M], bend=0.0)
    for foot in ("right", "left"):
        sc.step(foot, -0.12 if foot == "right" else 0.0, phase="step_back")
    # Crouch with the ball held low in front of the table, then reach under it.
    low = np.array([0.15, bin_.pos_m[1], 0.42])
    w.hand("right", 1.6, "crouch", low, pelvis_h=0.62, bend=0.45)
    over_bin = np.array([bin_.pos_m[0], bin_.pos_m[1], 0.42])
    w.hand("right", 1.2, "under_table", over_bin)
    w.hand("right", 0.4, "drop", width_m=GRIP_OPEN_M)
    w.hand("right", 1.0, "withdraw", low)
    w.hand("right", 1.6, "stand_up", [0.1, -0.25, 0.95], pelvis_h=0.95, bend=0.0)
    return _end(sc)


#: Task name → the script of its demonstration from an instance and ``recovery_m``.
SCRIPTS: dict[str, Callable[[TaskInstance, float], Script]] = {
    "pick_place": _pick_place,
    "bimanual": _bimanual,
    "deliver": _deliver,
    "throw": _throw,
    "under_table": _under_table,
}


def script_for(task: Task, instance: TaskInstance, recovery_m: float = 0.0) -> Script:
    """The scripted demonstration of ``instance`` (a sample of ``task``), with each reach's
    recovery offset of up to ``recovery_m`` [m] (module docstring; 0: none).

    Raises:
        ConfigError: ``recovery_m`` negative.
    """
    if recovery_m < 0:
        raise ConfigError(f"recovery_m must be non-negative, got {recovery_m}")
    return SCRIPTS[task.name](instance, recovery_m)
