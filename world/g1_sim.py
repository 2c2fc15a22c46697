"""The simulated G1 in its world: the scene every MuJoCo user of the robot builds.

:class:`SimConfig` says which G1 and which world (room and table, or a task instance,
grippers, gantry) and how the robot's simulator steps it; :func:`build_model` compiles
it: mjlab's MJCF with joint armature, one affine PD actuator per joint (gain kp, bias
−kp q − kd q̇, force range the effort limit), then the gripper servos. The robot's
simulator (``services.robot.mujoco_sim``), its wrist cameras and the operator view build
the same model from the same config; :class:`SimScene` is that model posed from a
simulator's state (``RobotState.sim_qpos``), with no physics.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import mujoco

from common.assets import g1_mjcf_path
from common.errors import ConfigError
from common.g1 import ARMATURE, DEFAULT_JOINT_POS, EFFORT_LIMIT, JOINT_NAMES, NUM_JOINTS
from common.messages import RobotState
from world import Table, add_room, configure_grasping, configure_rendering
from world.mount import mount_grippers
from world.tasks import make_task

__all__ = ["SimConfig", "SimScene", "build_model"]

_HOLD_KP = (100, 100, 100, 150, 40, 40) * 2 + (150,) * 3 + (40, 40, 40, 40, 4, 4, 4) * 2
_HOLD_KD = (2, 2, 2, 4, 2, 2) * 2 + (4,) * 3 + (5, 5, 5, 5, 0.2, 0.2, 0.2) * 2
_MODES = ("lockstep", "realtime")


@dataclass(frozen=True)
class SimConfig:
    """Configuration of the simulated G1.

    Attributes:
        mjcf_path: Robot MJCF; None means the cached mjlab G1 (``common.assets``).
        mode: ``"lockstep"`` or ``"realtime"`` (see the module docstring).
        physics_dt_s: Physics time step [s] (1 kHz, the PD rate of the G1's drivers).
        armature: Add mjlab's reflected rotor inertias as joint armature. Without them
            the 1 kHz explicit PD chatters (kept switchable to show exactly that).
        table: Put a static table with its props in the scene (:func:`world.add_room`).
        table_pos_m: Centre of the table top in the world (x, y, z of the top surface) [m].
        table_size_m: Full extent of the table top (x, y) [m].
        foot_friction: Sliding friction of the foot capsules (mjlab's 0.6).
        realtime_factor: In realtime mode, sim seconds per wall second.
        realtime_chunk_s: In realtime mode, physics time stepped between wall-clock
            deadlines [s]; also how often a new command can take effect.
        init_joint_pos: Initial joint angles, SDK order [rad].
        init_base_xy_yaw: Initial base position x, y [m] and yaw [rad]; the height is
            chosen so the feet touch the floor.
        hold_kp: Stiffness holding the initial pose until the first command, SDK order
            [N m/rad].
        hold_kd: Damping of that hold, SDK order [N m s/rad].
        freeze_until_command: In realtime mode, keep the physics still until the first
            command arrives (the gantry a real G1 hangs on while the stack starts).
        gantry: Hang the pelvis on a rope from a point 1 m above its standing height, as a
            real G1 hangs on a gantry for e-stop and bring-up tests: a spatial tendon with
            an upper length limit, slack while the robot stands (``gantry_slack_m``), taut
            once the pelvis sags that far below its initial height. Off by default.
        gantry_slack_m: How far the pelvis may drop below its initial height before the
            rope holds it [m].
        grippers: Replace the rubber hands by the UMI grippers of :mod:`world`
            (:func:`world.mount.mount_grippers`: TCP keypoint at the fingertip midpoint,
            actuators ``left_gripper``/``right_gripper`` after the 29 PD actuators, see
            ``MujocoSimRobot.command_grippers``), with the grasping contact settings
            (:func:`world.configure_grasping`). On by default; off gives the mjlab G1
            with its rubber hands and 29 actuators.
        task: Build this task's world (:func:`world.tasks.make_task`: tables, fixtures,
            free objects) instead of the room with ``table``; "" for none.
        task_seed: Seed of the task's instance (object poses).
        base_truth: Report the true base pose and velocity in ``RobotState.base_*``. False
            hides them, as on the real G1: ``read_state`` reports the leg-odometry estimate
            (:class:`common.base_estimator.BaseEstimator`) instead.
    """

    mjcf_path: str | None = None
    mode: str = "lockstep"
    physics_dt_s: float = 0.001
    armature: bool = True
    table: bool = True
    table_pos_m: tuple[float, float, float] = (3.0, 0.0, 0.75)
    table_size_m: tuple[float, float] = (0.6, 1.0)
    foot_friction: float = 0.6
    realtime_factor: float = 1.0
    realtime_chunk_s: float = 0.002
    init_joint_pos: tuple[float, ...] = tuple(DEFAULT_JOINT_POS.tolist())
    init_base_xy_yaw: tuple[float, float, float] = (0.0, 0.0, 0.0)
    hold_kp: tuple[float, ...] = _HOLD_KP
    hold_kd: tuple[float, ...] = _HOLD_KD
    freeze_until_command: bool = True
    gantry: bool = False
    gantry_slack_m: float = 0.1
    grippers: bool = True
    task: str = ""
    task_seed: int = 0
    base_truth: bool = True

    def __post_init__(self) -> None:
        if self.mode not in _MODES:
            raise ConfigError(
                f"sim mode {self.mode!r} does not exist; valid modes: {', '.join(_MODES)}"
            )
        if not 0 < self.physics_dt_s <= 0.01:
            raise ConfigError(f"physics_dt_s must be in (0, 0.01] s, got {self.physics_dt_s}")
        if len(self.init_joint_pos) != NUM_JOINTS:
            raise ConfigError(
                f"init_joint_pos needs {NUM_JOINTS} angles, got {len(self.init_joint_pos)}"
            )
        if self.realtime_factor <= 0 or self.realtime_chunk_s < self.physics_dt_s:
            raise ConfigError("realtime_factor must be > 0 and realtime_chunk_s >= physics_dt_s")
        if self.gantry_slack_m <= 0:
            raise ConfigError(f"gantry_slack_m must be > 0, got {self.gantry_slack_m}")


def build_model(cfg: SimConfig) -> mujoco.MjModel:
    """Compile the scene: robot (with armature), the shared room, one PD actuator per joint."""
    path = Path(cfg.mjcf_path) if cfg.mjcf_path else g1_mjcf_path()
    spec = mujoco.MjSpec.from_file(str(path))
    spec.option.timestep = cfg.physics_dt_s
    spec.option.integrator = mujoco.mjtIntegrator.mjINT_EULER
    joints = {j.name: j for j in spec.joints}
    missing = [n for n in JOINT_NAMES if n not in joints]
    if missing:
        raise ConfigError(f"MJCF {path} lacks joints {missing}; it must be a 29-DoF G1")
    for i, name in enumerate(JOINT_NAMES):
        joints[name].armature = float(ARMATURE[i]) if cfg.armature else 0.0
    for g in spec.geoms:  # mjlab's contact set-up: feet condim 3, the rest condim 1
        if g.name.endswith("_collision"):
            foot = "_foot" in g.name
            g.condim = 3 if foot else 1
            if foot:
                g.friction = [cfg.foot_friction, 0.005, 0.0001]
    if cfg.task:
        task = make_task(cfg.task)
        task.build(spec, task.sample(cfg.task_seed))
    else:
        add_room(spec, Table(pos_m=cfg.table_pos_m, size_m=cfg.table_size_m) if cfg.table else None)
    if cfg.gantry:
        _add_gantry(spec, cfg)
    for i, name in enumerate(JOINT_NAMES):
        act = spec.add_actuator()
        act.name = name.removesuffix("_joint") + "_pd"
        act.target = name
        act.trntype = mujoco.mjtTrn.mjTRN_JOINT
        act.gaintype = mujoco.mjtGain.mjGAIN_FIXED
        act.biastype = mujoco.mjtBias.mjBIAS_AFFINE
        act.ctrllimited = 0
        act.forcelimited = 1
        act.forcerange = [-float(EFFORT_LIMIT[i]), float(EFFORT_LIMIT[i])]
    if cfg.grippers:  # after the PD actuators: those keep indices 0..28
        mount_grippers(spec)
        configure_grasping(spec)
    # Lit as the demonstrator's world is (world.scene.demo_scene), so that the wrist cameras
    # see in both what the policy learned from: the room's lights and headlight only, not
    # the mjlab G1's own light above its pelvis.
    for light in [x for x in spec.lights if x.parent.name != spec.worldbody.name]:
        spec.delete(light)
    configure_rendering(spec, 640)
    return spec.compile()


_GANTRY_DROP_M = 1.0  # rope anchor above the pelvis's initial height [m]
_PELVIS_STAND_Z_M = 0.793  # the pelvis height of DEFAULT_JOINT_POS with the feet on the floor [m]
_HARNESS_M = 0.5  # the rope holds the pelvis frame this far above its origin: it hangs upright [m]


def _add_gantry(spec: mujoco.MjSpec, cfg: SimConfig) -> None:
    """A rope (spatial tendon with an upper length limit) from a fixed anchor to the pelvis."""
    x, y, _ = cfg.init_base_xy_yaw
    anchor = spec.worldbody.add_site(
        name="gantry_anchor", pos=[x, y, _PELVIS_STAND_Z_M + _HARNESS_M + _GANTRY_DROP_M]
    )
    pelvis = spec.body("pelvis").add_site(name="gantry_attach", pos=[0, 0, _HARNESS_M])
    rope = spec.add_tendon()
    rope.name = "gantry_rope"
    rope.limited = 1
    rope.range = [0.0, _GANTRY_DROP_M + cfg.gantry_slack_m]
    rope.wrap_site(anchor.name)
    rope.wrap_site(pelvis.name)


class SimScene:
    """The simulator's model and data, posed by :meth:`set_state`; no physics runs.

    Args:
        sim: The robot bridge's simulator settings (task, seed and grippers included): the
            model is :func:`build_model` of them.
    """

    def __init__(self, sim: SimConfig):
        self._mj = mujoco
        self.model = build_model(sim)
        self.data = mujoco.MjData(self.model)

    def set_state(self, state: RobotState) -> None:
        """Pose the whole scene from a simulator's state (``state.sim_qpos``; forward kinematics).

        Raises:
            ConfigError: the state carries no ``sim_qpos`` (not a simulator's), or one of
                another model (the bridge's simulator settings differ from this scene's).
        """
        qpos = state.sim_qpos
        if qpos is None:
            raise ConfigError(
                f"robot state from {state.source!r} has no sim_qpos; the simulated scene "
                "is posed only from a simulator's state"
            )
        if len(qpos) != self.model.nq:
            raise ConfigError(
                f"robot state sim_qpos has {len(qpos)} values, this scene's model {self.model.nq}: "
                "give the scene the robot bridge's simulator settings"
            )
        self.data.qpos[:] = qpos
        self._mj.mj_kinematics(self.model, self.data)
