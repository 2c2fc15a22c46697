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

With ``SimConfig(base_truth=False)`` the state carries no true base pose: the base
fields hold the leg-odometry estimate (:mod:`common.base_estimator`), timed by sim time.
"""

from __future__ import annotations

import threading
import time

import mujoco
import numpy as np

from common.base_estimator import BaseEstimator, EstimatorConfig
from common.errors import ConfigError
from common.g1 import JOINT_NAMES, NUM_JOINTS
from common.messages import JointCommand, RobotState, now_ns
from common.realtime import Ticker
from services.robot.base import Robot, register_robot
from world.g1_sim import SimConfig, build_model
from world.gripper import STROKE_M, Gripper
from world.mount import SIDES

__all__ = ["MujocoSimRobot"]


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
        self._estimator: BaseEstimator | None = None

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
        if not self.config.base_truth:
            xy = tuple(self.config.init_base_xy_yaw[:2])
            self._estimator = BaseEstimator(EstimatorConfig(init_xy_m=xy))  # type: ignore[arg-type]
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
            if self._estimator is not None:
                self._estimator.reset()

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
            t_s = float(d.time)
            state = RobotState(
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
            if self._estimator is None:
                return state
            return self._estimator.fill(state, t_s)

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
