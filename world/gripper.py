"""The UMI-style parallel-jaw gripper with its wrist camera, as one MjSpec asset.

One asset, used twice: mounted on each G1 wrist (robot) and free-floating, welded to a
mocap target (the demonstrator's handheld gripper), so both worlds see through the same
camera on the same fingers (UMI's principle).

Gripper frame (the TCP frame): origin at the midpoint between the two fingertip sites,
x forward (the approach direction, along the fingers), y the jaw axis (finger ``a`` on
+y, ``b`` on -y), z towards the camera (the back of the hand). This is the orientation of
the G1's TCP keypoint (its wrist yaw link's axes) and of the demonstrator's TCP keypoint.

Mechanism (UMI's rack and pinion, in MuJoCo terms): finger ``a`` slides along +y on the
actuated joint ``{side}_finger_a``, finger ``b`` along -y on ``{side}_finger_b``, coupled
by a joint equality ``q_b = q_a``. Each joint's position is the inner pad face's distance
from the TCP plane, so the jaw opening is

    width = q_a + q_b,   0 ≤ width ≤ STROKE_M (0.09 m),

and the fingertip sites sit at (0, ±width/2, 0). The actuator ``{side}_gripper`` is a
position servo on that width (``ctrl`` = commanded width [m], gear 2 on ``q_a``), force
limited to ``GRIP_FORCE_N``: commanding a width below an object's squeezes it with at
most that force per finger.

Geometry [m]: pads 0.06 long (x from -0.04 to +0.02), 0.024 high, 0.008 thick; a palm
block behind them (x from -0.09 to -0.04, 0.13 wide, 0.04 high); the camera housing on
top of the palm. Mass 0.20 kg: palm 0.16 kg (servo, rack and pinion, a board camera),
fingers 0.02 kg each; a compact robot-side build (the handheld UMI device, with its GoPro
and handle, weighs 0.5-0.8 kg). On the G1 it replaces the 0.15 kg rubber hand
(:mod:`world.mount`) that TWIST2 was trained with: TWIST2 is sensitive to mass added at the
hands (it steps forward in reaches it stands through with the rubber hands).

Camera ``{side}_wrist``: at (-0.06, 0, 0.045), looking along +x pitched 20° down, so the
fingertips sit in the lower part of the view, as the GoPro over a UMI gripper. Its lens
model is :class:`world.fisheye.FisheyeLens` (a wide pinhole render remapped to an
equidistant fisheye).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import mujoco
import numpy as np

from common.errors import ConfigError
from world.fixtures import GRIPPER_GROUP

__all__ = [
    "CAMERA_PITCH_DEG",
    "CAMERA_POS_M",
    "GRIP_FORCE_N",
    "STROKE_M",
    "Gripper",
    "add_gripper",
]

STROKE_M = 0.09  #: largest jaw opening [m]
GRIP_FORCE_N = 30.0  #: actuator force limit per finger [N]
GRIP_KP_N_PER_M = 2000.0  #: servo stiffness on the width error [N/m]
FINGER_DAMPING_NS_PER_M = 20.0  #: joint damping of each finger [N s/m]
CAMERA_POS_M = (-0.06, 0.0, 0.045)  #: wrist camera in the gripper frame [m]
CAMERA_PITCH_DEG = 20.0  #: downward tilt of the camera from the gripper's +x [deg]
CAMERA_FOVY_DEG = 140.0  #: the wide pinhole render the fisheye is remapped from [deg]

_PAD_HALF_M = (0.03, 0.004, 0.012)
_PAD_X_M = -0.01  # pad centre along x: pads span x in [-0.04, 0.02]
_PALM_HALF_M = (0.025, 0.065, 0.02)
_PALM_X_M = -0.065
_HOUSING_HALF_M = (0.03, 0.025, 0.02)
_PALM_MASS_KG, _FINGER_MASS_KG = 0.16, 0.02
_HIDDEN = 4  # a site group the renderer does not draw by default (it draws 0-2)
_DARK, _PAD = (0.15, 0.15, 0.15, 1.0), (0.9, 0.8, 0.1, 1.0)


def _camera_quat(pitch_deg: float) -> list[float]:
    """Orientation (w, x, y, z) of a camera looking along +x, tilted down (towards -z).

    A MuJoCo camera looks along its own -z with +y up in the image: the rotation's
    columns are the camera's x (image right), y (image up) and z axes in the gripper frame.
    """
    from common.geometry import quat_from_mat

    p = np.radians(pitch_deg)
    forward = np.array([np.cos(p), 0.0, -np.sin(p)])
    up = np.array([np.sin(p), 0.0, np.cos(p)])
    right = np.cross(forward, up)
    return [float(v) for v in quat_from_mat(np.column_stack([right, up, -forward]))]


def add_gripper(
    parent: mujoco.MjsBody,
    spec: mujoco.MjSpec,
    side: str,
    pos_m: tuple[float, float, float] = (0.0, 0.0, 0.0),
    quat: tuple[float, float, float, float] = (1.0, 0.0, 0.0, 0.0),
    free: bool = False,
) -> mujoco.MjsBody:
    """Add the gripper ``{side}_gripper`` to ``parent`` with its TCP at ``pos_m``.

    Args:
        parent: Body to mount on (a G1 wrist yaw link), or the world body with ``mocap``.
        spec: The spec ``parent`` belongs to (for the equality and the actuator).
        side: Name prefix, ``left`` or ``right``.
        pos_m: TCP position in the parent frame [m].
        quat: Gripper orientation in the parent frame (w, x, y, z).
        free: Make the gripper free-floating (``parent`` must then be the world body): a
            free joint and a stiff weld to the mocap body ``{side}_gripper_target``,
            posed by ``data.mocap_pos`` / ``data.mocap_quat``. The weld (not a mocap
            gripper) gives the fingers real velocities, so friction carries what they hold.
            Gravity is compensated, as the hand holding the gripper does.

    Returns:
        The gripper body (its frame is the TCP frame of the module docstring).
    """
    if side not in ("left", "right"):
        raise ConfigError(f"gripper side {side!r} does not exist; valid sides: left, right")
    col = {"contype": GRIPPER_GROUP, "conaffinity": GRIPPER_GROUP}
    body = parent.add_body(
        name=f"{side}_gripper", pos=list(pos_m), quat=list(quat), gravcomp=1.0 if free else 0.0
    )
    if free:
        parent.add_body(name=f"{side}_gripper_target", pos=list(pos_m), quat=list(quat), mocap=True)
        body.add_freejoint(name=f"{side}_gripper_free")
        spec.add_equality(
            type=mujoco.mjtEq.mjEQ_WELD,
            name=f"{side}_gripper_hold",
            name1=f"{side}_gripper",
            name2=f"{side}_gripper_target",
            objtype=mujoco.mjtObj.mjOBJ_BODY,
            # anchor 0, relative pose from the reference configuration (zero quaternion),
            # torque scale 1
            data=[0.0] * 10 + [1.0, 0.0],
            solref=[0.01, 1.0],
        )
    body.add_geom(
        name=f"{side}_palm",
        type=mujoco.mjtGeom.mjGEOM_BOX,
        size=list(_PALM_HALF_M),
        pos=[_PALM_X_M, 0.0, 0.0],
        rgba=list(_DARK),
        mass=_PALM_MASS_KG,
        **col,
    )
    hx, _, hz = _HOUSING_HALF_M
    body.add_geom(
        name=f"{side}_camera_housing",
        type=mujoco.mjtGeom.mjGEOM_BOX,
        size=list(_HOUSING_HALF_M),
        pos=[CAMERA_POS_M[0] + hx * 0.5, 0.0, CAMERA_POS_M[2] - hz * 0.5],
        rgba=list(_DARK),
        contype=0,
        conaffinity=0,
        mass=0.0,
        density=0.0,
    )
    body.add_camera(
        name=f"{side}_wrist",
        pos=list(CAMERA_POS_M),
        quat=_camera_quat(CAMERA_PITCH_DEG),
        fovy=CAMERA_FOVY_DEG,
    )
    body.add_site(name=f"{side}_tcp", pos=[0.0, 0.0, 0.0], size=[0.005] * 3, group=_HIDDEN)
    for finger, sign in (("a", 1.0), ("b", -1.0)):
        f = body.add_body(name=f"{side}_finger_{finger}", gravcomp=1.0 if free else 0.0)
        f.add_joint(
            name=f"{side}_finger_{finger}",
            type=mujoco.mjtJoint.mjJNT_SLIDE,
            axis=[0.0, sign, 0.0],
            range=[0.0, STROKE_M / 2],
            damping=FINGER_DAMPING_NS_PER_M,
            armature=0.01,
        )
        f.add_geom(
            name=f"{side}_pad_{finger}",
            type=mujoco.mjtGeom.mjGEOM_BOX,
            size=list(_PAD_HALF_M),
            pos=[_PAD_X_M, sign * _PAD_HALF_M[1], 0.0],
            rgba=list(_PAD),
            mass=_FINGER_MASS_KG,
            condim=4,
            friction=[1.2, 0.02, 0.0001],
            solref=[0.005, 1.0],  # stiffer than MuJoCo's default 0.02: less creep in a hold
            solimp=[0.95, 0.99, 0.001, 0.5, 2.0],
            **col,
        )
        f.add_site(
            name=f"{side}_fingertip_{finger}", pos=[0.0, 0.0, 0.0], size=[0.003] * 3, group=_HIDDEN
        )
    spec.add_equality(
        type=mujoco.mjtEq.mjEQ_JOINT,
        name=f"{side}_finger_coupling",
        name1=f"{side}_finger_b",
        name2=f"{side}_finger_a",
        data=[0.0, 1.0, 0.0, 0.0, 0.0] + [0.0] * 7,  # q_b = 0 + 1 q_a
        solref=[0.005, 1.0],
    )
    act = spec.add_actuator()
    act.name = f"{side}_gripper"
    act.target = f"{side}_finger_a"
    act.trntype = mujoco.mjtTrn.mjTRN_JOINT
    act.gear = [2.0, 0, 0, 0, 0, 0]
    act.set_to_position(kp=GRIP_KP_N_PER_M)
    act.ctrllimited = 1
    act.ctrlrange = [0.0, STROKE_M]
    act.forcelimited = 1
    act.forcerange = [-GRIP_FORCE_N / 2, GRIP_FORCE_N / 2]  # gear 2: ±GRIP_FORCE_N at the joint
    return body


@dataclass(frozen=True)
class Gripper:
    """Run-time handle on one compiled gripper: read its width, command it, pose it.

    Args:
        model: A compiled model holding ``{side}_gripper`` (from :func:`add_gripper`).
        side: ``left`` or ``right``.
    """

    model: mujoco.MjModel
    side: str
    _ids: dict[str, int] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        m, s = self.model, self.side
        try:
            ids = {
                "qa": m.jnt_qposadr[m.joint(f"{s}_finger_a").id],
                "qb": m.jnt_qposadr[m.joint(f"{s}_finger_b").id],
                "act": m.actuator(f"{s}_gripper").id,
                "body": m.body(f"{s}_gripper").id,
                "tip_a": m.site(f"{s}_fingertip_a").id,
                "tip_b": m.site(f"{s}_fingertip_b").id,
            }
            free = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, f"{s}_gripper_free")
            ids["free"] = int(m.jnt_qposadr[free]) if free >= 0 else -1
        except KeyError:
            raise ConfigError(
                f"the model has no {s} gripper; build it with world.gripper.add_gripper"
            ) from None
        object.__setattr__(self, "_ids", ids)

    def width_m(self, data: mujoco.MjData) -> float:
        """Jaw opening [m]: ``q_a + q_b``."""
        i = self._ids
        return float(data.qpos[i["qa"]] + data.qpos[i["qb"]])

    def command(self, data: mujoco.MjData, width_m: float) -> None:
        """Set the servo's target width [m], clipped to [0, STROKE_M]."""
        data.ctrl[self._ids["act"]] = float(np.clip(width_m, 0.0, STROKE_M))

    def set_width(self, data: mujoco.MjData, width_m: float) -> None:
        """Place both fingers at ``width_m`` [m] (clipped) and command it; no physics step."""
        q = float(np.clip(width_m, 0.0, STROKE_M)) / 2
        data.qpos[self._ids["qa"]] = q
        data.qpos[self._ids["qb"]] = q
        self.command(data, 2 * q)

    def place(self, data: mujoco.MjData, pos_m: np.ndarray, quat_wxyz: np.ndarray) -> None:
        """Put a free gripper and its target at a TCP pose in the world (no physics step)."""
        i = self._ids
        if i["free"] < 0:
            raise ConfigError(f"the {self.side} gripper is mounted, not free-floating")
        data.qpos[i["free"] : i["free"] + 3] = pos_m
        data.qpos[i["free"] + 3 : i["free"] + 7] = quat_wxyz
        data.mocap_pos[self.mocap_id] = pos_m
        data.mocap_quat[self.mocap_id] = quat_wxyz

    def fingertip_midpoint_m(self, data: mujoco.MjData) -> np.ndarray:
        """World position of the point between the fingertip sites [m] (after kinematics)."""
        i = self._ids
        return 0.5 * (data.site_xpos[i["tip_a"]] + data.site_xpos[i["tip_b"]])

    @property
    def mocap_id(self) -> int:
        """Index into ``data.mocap_pos`` of a free gripper's target (-1 when mounted)."""
        m = self.model
        target = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, f"{self.side}_gripper_target")
        return int(m.body_mocapid[target]) if target >= 0 else -1
