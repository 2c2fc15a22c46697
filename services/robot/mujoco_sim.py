"""The simulated G1: mjlab's MJCF with joint armature, a floor and a table, PD at 1 kHz.

The PD law τ = clip(kp (q_des − q) − kd q̇, ±EFFORT_LIMIT) is evaluated by MuJoCo every
physics step: one affine actuator per joint (gain kp, bias −kp q − kd q̇, force range
the effort limit) under the explicit Euler integrator, so it is the same explicit PD as
the real motor drivers, computed in C. Gains change with every command.

Two modes (``SimConfig.mode``):
- ``"lockstep"``: nothing moves until the caller calls :meth:`MujocoSimRobot.advance`;
  for offline evaluation, as fast as the CPU allows.
- ``"realtime"``: a thread steps the physics paced to the wall clock (absolute
  deadlines, ``realtime_factor`` times real time), like a real robot that keeps going.

Before the first command the sim holds its initial pose with ``hold_kp``/``hold_kd``,
standing in for the gantry a real G1 hangs on while its controller starts.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass
from pathlib import Path

import mujoco
import numpy as np

from common.assets import g1_mjcf_path
from common.errors import ConfigError
from common.g1 import ARMATURE, DEFAULT_JOINT_POS, EFFORT_LIMIT, JOINT_NAMES, NUM_JOINTS
from common.messages import JointCommand, RobotState, now_ns
from common.realtime import Ticker
from services.robot.base import Robot, register_robot
from world import Table, add_room, configure_grasping
from world.gripper import STROKE_M, Gripper
from world.mount import SIDES, mount_grippers
from world.tasks import make_task

__all__ = ["MujocoSimRobot", "SimConfig", "build_model"]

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
        hold_kp, hold_kd: Gains holding the initial pose until the first command.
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
            :meth:`MujocoSimRobot.command_grippers`), with the grasping contact settings
            (:func:`world.configure_grasping`). On by default; off gives the mjlab G1
            with its rubber hands and 29 actuators.
        task: Build this task's world (:func:`world.tasks.make_task`: tables, fixtures,
            free objects) instead of the room with ``table``; "" for none.
        task_seed: Seed of the task's instance (object poses).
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


@register_robot("mujoco", SimConfig)
class MujocoSimRobot(Robot):
    """The G1 in MuJoCo behind the :class:`~services.robot.base.Robot` interface.

    Args:
        config: A :class:`SimConfig`; keyword overrides are applied on top of it.
    """

    def __init__(self, config: SimConfig | None = None, **overrides: object):
        cfg = config or SimConfig()
        if overrides:
            cfg = SimConfig(**{**cfg.__dict__, **overrides})  # type: ignore[arg-type]
        self.config = cfg
        self.model: mujoco.MjModel | None = None
        self.data: mujoco.MjData | None = None
        self._lock = threading.Lock()
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._seq = 0
        self._commands = 0
        self._wall_start = 0.0
        self._sim_start = 0.0

    # ---------------------------------------------------------------- lifecycle
    @property
    def is_connected(self) -> bool:
        return self.model is not None

    def connect(self) -> None:
        if self.model is not None:
            return
        m = self.model = build_model(self.config)
        self.data = mujoco.MjData(m)
        self._qadr = np.array([m.jnt_qposadr[m.joint(n).id] for n in JOINT_NAMES])
        self._dadr = np.array([m.jnt_dofadr[m.joint(n).id] for n in JOINT_NAMES])
        self._pelvis = m.body("pelvis").id
        self._imu_site = m.site("imu_in_pelvis").id
        self._gyro_adr = m.sensor_adr[m.sensor("imu_ang_vel").id]
        self._acc_adr = m.sensor_adr[m.sensor("imu_lin_acc").id]
        self.grippers = tuple(Gripper(m, s) for s in SIDES) if self.config.grippers else ()
        self.reset()
        if self.config.mode == "realtime":
            self._stop.clear()
            self._thread = threading.Thread(
                target=self._run_realtime, name="mujoco-sim", daemon=True
            )
            self._thread.start()

    def disconnect(self) -> None:
        if self._thread is not None:
            self._stop.set()
            self._thread.join(timeout=2.0)
            self._thread = None
        self.model = None
        self.data = None

    def reset(self) -> None:
        """Back to the initial pose, feet on the floor, holding it with the hold gains.

        Grippers (if any) start open.
        """
        m, d = self._require()
        with self._lock:
            mujoco.mj_resetData(m, d)
            x, y, yaw = self.config.init_base_xy_yaw
            d.qpos[0:3] = (x, y, 1.0)
            d.qpos[3:7] = (np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2))
            d.qpos[self._qadr] = self.config.init_joint_pos
            for g in self.grippers:  # open
                g.set_width(d, STROKE_M)
            mujoco.mj_kinematics(m, d)
            # Lower the robot until its lowest collision geom touches the floor.
            feet = [g for g in range(m.ngeom) if "_foot" in (m.geom(g).name or "")]
            lowest = min(d.geom_xpos[g][2] - m.geom_size[g][0] for g in feet)
            d.qpos[2] -= lowest
            mujoco.mj_forward(m, d)
            self._set_command(
                np.asarray(self.config.init_joint_pos, float),
                np.asarray(self.config.hold_kp, float),
                np.asarray(self.config.hold_kd, float),
            )
            self._commands = 0

    # ---------------------------------------------------------------- robot interface
    def send_command(self, cmd: JointCommand) -> None:
        self._require()
        with self._lock:
            self._set_command(
                np.asarray(cmd.q_des, float), np.asarray(cmd.kp, float), np.asarray(cmd.kd, float)
            )
            self._commands += 1

    def read_state(self) -> RobotState:
        m, d = self._require()
        with self._lock:
            self._seq += 1
            pelvis_quat = d.xquat[self._pelvis].copy()
            return RobotState(
                stamp_ns=self._stamp_ns(),
                seq=self._seq,
                source="sim",
                q=d.qpos[self._qadr].copy(),
                dq=d.qvel[self._dadr].copy(),
                tau=d.actuator_force[:NUM_JOINTS].copy(),
                imu_quat=pelvis_quat
                / np.linalg.norm(pelvis_quat),  # the IMU site is aligned with the pelvis
                imu_gyro=d.sensordata[self._gyro_adr : self._gyro_adr + 3].copy(),
                imu_acc=d.sensordata[self._acc_adr : self._acc_adr + 3].copy(),
                base_pos_m=d.qpos[0:3].copy(),
                base_quat=d.qpos[3:7] / np.linalg.norm(d.qpos[3:7]),
                base_lin_vel=d.qvel[0:3].copy(),
                gripper_width_m=np.array([g.width_m(d) for g in self.grippers])
                if self.grippers
                else None,
                sim_qpos=d.qpos.copy(),
            )

    def command_grippers(self, width_m: np.ndarray) -> None:
        """Target jaw openings (left, right) [m], clipped to the stroke; needs ``grippers``."""
        self._require()
        if not self.grippers:
            raise ConfigError("this sim has no grippers; build it with SimConfig(grippers=True)")
        with self._lock:
            for g, w in zip(self.grippers, np.asarray(width_m, float), strict=True):
                g.command(self.data, float(w))

    def gripper_widths_m(self) -> np.ndarray:
        """Measured jaw openings (left, right) [m]; empty without grippers."""
        _, d = self._require()
        with self._lock:
            return np.array([g.width_m(d) for g in self.grippers])

    # ---------------------------------------------------------------- simulation
    @property
    def sim_time_s(self) -> float:
        return float(self._require()[1].time)

    @property
    def commands_received(self) -> int:
        return self._commands

    def advance(self, dt_s: float) -> None:
        """Step the physics by ``dt_s`` (rounded to whole physics steps); lockstep mode."""
        if self.config.mode != "lockstep":
            raise ConfigError(
                "advance() is for lockstep mode; in realtime mode the sim thread steps itself"
            )
        self._step(max(1, round(dt_s / self.config.physics_dt_s)))

    def _step(self, n: int) -> None:
        m, d = self._require()
        with self._lock:
            mujoco.mj_step(m, d, nstep=n)

    def _run_realtime(self) -> None:
        cfg = self.config
        n = max(1, round(cfg.realtime_chunk_s / cfg.physics_dt_s))
        # Far behind (the CPU is saturated): skip ahead rather than try to catch up.
        ticker = Ticker(n * cfg.physics_dt_s / cfg.realtime_factor, max_lag_s=0.25, spin_s=0.0)
        self._wall_start, self._sim_start = ticker.next, self.sim_time_s
        while not self._stop.is_set():
            if self._commands or not cfg.freeze_until_command:
                self._step(n)
            else:
                self._sim_start, self._wall_start = self.sim_time_s, time.perf_counter()
            ticker.wait(self._stop)

    def info(self) -> dict[str, float]:
        """``sim_rtf`` (:meth:`real_time_factor`) and ``sim_time_s``."""
        return {"sim_rtf": self.real_time_factor(), "sim_time_s": self.sim_time_s}

    def real_time_factor(self) -> float:
        """Sim seconds per wall second since the realtime thread started."""
        wall = time.perf_counter() - self._wall_start
        return (self.sim_time_s - self._sim_start) / wall if wall > 0 else 0.0

    def _set_command(self, q_des: np.ndarray, kp: np.ndarray, kd: np.ndarray) -> None:
        m, d = self._require()
        m.actuator_gainprm[:NUM_JOINTS, 0] = kp
        m.actuator_biasprm[:NUM_JOINTS, 0] = 0.0
        m.actuator_biasprm[:NUM_JOINTS, 1] = -kp
        m.actuator_biasprm[:NUM_JOINTS, 2] = -kd
        d.ctrl[:NUM_JOINTS] = q_des

    def _stamp_ns(self) -> int:
        # In lockstep the sim clock is the truth; stamps follow sim time from a wall origin
        # so ages computed by readers stay meaningful.
        return now_ns()

    def _require(self) -> tuple[mujoco.MjModel, mujoco.MjData]:
        if self.model is None or self.data is None:
            raise ConfigError(
                "the simulated robot is not connected; call connect() or use it as a context"
                " manager"
            )
        return self.model, self.data
