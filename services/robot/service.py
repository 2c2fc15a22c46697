"""The robot bridge process: JointCommand in, RobotState out, on the bus.

The simulated G1 runs in realtime mode (its own physics thread paced to the wall clock);
this loop publishes its state at ``state_rate_hz`` with absolute deadlines, applies
every command the moment it arrives (Zenoh callback), and publishes a heartbeat with the
sim's real-time factor and counters. The backend is a subcommand with its own settings:
``robot:mujoco`` (the default) or ``robot:unitree`` (the real G1 over DDS).

Every command passes the :class:`~services.robot.guard.CommandGuard` before the
backend's ``send_command`` (one place, every backend). The bridge also acts on its own:

- **e-stop**: a ``SafetyCommand`` ``estop`` latches at once, in its Zenoh callback: the
  backend gets a damping command (kp = 0, kd = ``guard.damping_kd``, q_des = measured q)
  and every JointCommand is refused (counted ``estop``) until ``rearm``. Nothing of it
  waits for the controller, so it works while the controller is hung.
- **command timeout → standby**: once commands have flowed, no accepted command for
  ``guard.hold_timeout_s`` (or a controller identity contested by a second sender, see
  the guard) hands the robot to the :class:`~services.robot.standby.Standby`
  (the controller's tracker, kept warm in this process, holding a standing reference
  from the current pose) at the tracker's 50 Hz. The bridge damps on its own only when
  the standby cannot hold (disabled, failed, or the robot already falling). The next
  accepted command takes over again, its step from the standby's last q_des limited by
  the guard (a restarted controller also ramps in by itself). Before the first command
  the backend holds its start pose by itself (the sim's hold gains, a real G1's gantry)
  and the bridge leaves it alone.

While the bridge damps (e-stop, or a standby that cannot hold) it re-sends its damping
command every state period with the newest measured q, which is also where the guard
limits the next command's step from.

Gripper commands (``retarget/gripper``) pass the
:class:`~services.robot.gripper_guard.GripperGuard` (refused while the e-stop is latched,
foreign, stale or future; widths clamped to the stroke) and go to the backend's
``command_grippers`` the moment they arrive; a backend without grippers or without a
driver for them raises a typed error, counted as ``gripper_<error class>``. The measured
widths come back in ``RobotState.gripper_width_m``.
"""

from __future__ import annotations

import collections
import threading
import time
from dataclasses import dataclass, field
from typing import Annotated

import numpy as np
import tyro

from common.bus import Bus, BusConfig, RateMeter
from common.errors import BifrostError, ConfigError, StaleError
from common.g1 import NUM_JOINTS
from common.lifecycle import stop_on_signals
from common.messages import GripperCommand, JointCommand, RobotState, SafetyCommand, now_ns
from common.realtime import Ticker, set_rt_priority
from common.topics import GRIPPER_COMMAND, JOINT_COMMAND, ROBOT_STATE, SAFETY
from services.robot.base import Robot, make_robot
from services.robot.gripper_guard import GripperGuard, GripperGuardConfig
from services.robot.guard import CommandGuard, GuardConfig
from services.robot.mujoco_sim import SimConfig
from services.robot.standby import Standby, StandbyConfig
from services.robot.unitree import UnitreeConfig

__all__ = ["RobotBackendConfig", "RobotServiceConfig", "run"]

#: The robot backend: a subcommand per backend (``robot:mujoco``, ``robot:unitree``), each
#: with its own settings.
RobotBackendConfig = (
    Annotated[SimConfig, tyro.conf.subcommand("mujoco")]
    | Annotated[UnitreeConfig, tyro.conf.subcommand("unitree")]
)


@tyro.conf.configure(tyro.conf.CascadeSubcommandArgs)
@dataclass(frozen=True)
class RobotServiceConfig:
    """The robot bridge.

    Attributes:
        robot: The backend and its settings: the simulated G1 (``robot:mujoco``, in
            realtime mode) or the real one over DDS (``robot:unitree``).
        guard: The command guard's limits, the damping command and the command timeout.
        gripper_guard: The gripper guard's sender and stamp limits.
        standby: The standby standing policy that holds the robot when commands stop.
        state_rate_hz: RobotState publish rate [Hz]; also the period the e-stop and the
            command timeout act within.
        bus: How to reach the bus.
        duration_s: Stop after this long [s]; None runs until SIGINT/SIGTERM.
        service: Service name.
        rt_priority: SCHED_FIFO priority of the bridge (1-99; 0 leaves the default
            scheduler), set before the sim's physics thread and the Zenoh threads start so
            that they inherit it. Below the controller's: the sim must keep real time, the
            controller must keep its deadlines. Needs CAP_SYS_NICE/root; without it a
            warning is printed and the bridge runs at normal priority.
    """

    robot: RobotBackendConfig = field(default_factory=lambda: SimConfig(mode="realtime"))
    guard: GuardConfig = field(default_factory=GuardConfig)
    gripper_guard: GripperGuardConfig = field(default_factory=GripperGuardConfig)
    standby: StandbyConfig = field(default_factory=StandbyConfig)
    state_rate_hz: float = 200.0
    bus: BusConfig = field(default_factory=BusConfig)
    duration_s: float | None = None
    service: str = "robot"
    rt_priority: int = 0

    def __post_init__(self) -> None:
        if isinstance(self.robot, SimConfig) and self.robot.mode != "realtime":
            raise ConfigError(
                f"the bridge runs the simulator in realtime mode, got mode {self.robot.mode!r} "
                "(lockstep is for in-process evaluation)"
            )
        if self.state_rate_hz <= 0:
            raise ConfigError(f"state_rate_hz must be > 0, got {self.state_rate_hz}")


def _p99(values) -> float:
    v = list(values)  # a copy: the command callback appends from Zenoh's thread
    return float(np.percentile(v, 99)) if v else 0.0


class _Bridge:
    """Guard, e-stop latch and command timeout around one backend; called from Zenoh's
    threads (commands, safety) and the state loop, serialised by one lock so that no
    command passes the guard before a latch and reaches the backend after it."""

    def __init__(
        self,
        robot: Robot,
        cfg: GuardConfig,
        standby: Standby,
        ticks_per_step: int,
        gripper_cfg: GripperGuardConfig | None = None,
    ):
        self.robot = robot
        self.cfg = cfg
        self.guard = CommandGuard(cfg)
        self.gripper_guard = GripperGuard(gripper_cfg)
        self.gripper_applied = 0
        self.gripper_errors: collections.Counter[str] = collections.Counter()  # by backend error
        self.standby = standby
        self.ticks_per_step = ticks_per_step  # state periods per standby (tracker) tick
        self._k = 0  # state periods seen
        self._last_cmd: JointCommand | None = None  # the last accepted command
        self.lock = threading.Lock()
        self.applied = 0
        self.rate = RateMeter()
        self.source = ""
        self.mode = "none"
        self.damping = False  # the bridge's own damping command is what the backend applies
        self.timeouts = 0
        self.estops = 0
        self.takeover_ms: float | None = (
            None  # last accepted command → standby engaged, last timeout
        )
        self.latency_ms: collections.deque[float] = collections.deque(
            maxlen=3000
        )  # stamp → applied
        self.estop_latency_ms: float | None = (
            None  # SafetyCommand stamp → damping applied, last latch (not repeats)
        )
        self._last_accept_mono: float | None = None  # None: no command accepted yet
        self._q_meas = np.asarray(robot.read_state().q, float)
        self.guard.set_reference(self._q_meas)

    # ------------------------------------------------------------ Zenoh callbacks
    def on_command(self, cmd: JointCommand) -> None:
        with self.lock:
            out = self.guard.check(cmd, now_ns())
            if out is None:
                return
            self.robot.send_command(out)
            self.damping = False
            if self.standby.engaged:
                self.standby.disengage()
            self._last_cmd = out
            self._last_accept_mono = time.monotonic()
            self.applied += 1
            self.source, self.mode = out.source, out.mode
        self.rate.tick()
        self.latency_ms.append((now_ns() - cmd.stamp_ns) * 1e-6)

    def on_gripper(self, cmd: GripperCommand) -> None:
        with self.lock:
            width = self.gripper_guard.check(cmd, now_ns(), self.guard.estop)
            if width is None:
                return
            try:
                self.robot.command_grippers(width)
            except BifrostError as err:  # no grippers, or no driver for them: nothing moved
                self.gripper_errors[type(err).__name__] += 1
                return
            self.gripper_applied += 1

    def on_safety(self, msg: SafetyCommand) -> None:
        with self.lock:
            if msg.action == "estop":
                first = not self.guard.estop  # a repeat of a latched e-stop changes nothing
                self.guard.estop = True
                self.standby.disengage()
                self._damp()
                if first:
                    self.estop_latency_ms = (now_ns() - msg.stamp_ns) * 1e-6
                    self.estops += 1
            else:  # rearm: the bridge damps on until the controller's next accepted command
                self.guard.estop = False

    # ------------------------------------------------------------ state loop
    def on_state(self, state: RobotState) -> None:
        """Once per state period, with the newest measured state."""
        with self.lock:
            self._q_meas = np.asarray(state.q, float)
            tracker_tick = self._k % self.ticks_per_step == 0
            self._k += 1
            if self.damping:
                self._damp()
            elif self._last_accept_mono is None:  # the backend holds its start pose by itself
                self.guard.set_reference(self._q_meas)
            elif time.monotonic() - self._last_accept_mono > self.cfg.hold_timeout_s:
                self.on_command_timeout(state, tracker_tick)
            elif self.guard.contested(now_ns()):  # two senders claim the controller: trust neither
                self.on_command_timeout(state, tracker_tick, from_measured=True)
            elif tracker_tick:
                self.standby.observe(state, self._last_cmd)

    def on_command_timeout(
        self, state: RobotState, tracker_tick: bool, from_measured: bool = False
    ) -> None:
        """No accepted command for ``hold_timeout_s`` (after commands had flowed), or the
        controller's identity is contested.

        The standby takes over at once, blending from the last applied q_des (or, when
        contested, from the measured pose: the last applied command may be the
        spoofer's), and then steps at the tracker's rate; when it cannot hold, the bridge
        damps. Called under :attr:`lock`.
        """
        if not self.standby.engaged:
            self.timeouts += 1
            # on_state calls this only once a command has been accepted
            assert self._last_accept_mono is not None
            self.takeover_ms = (time.monotonic() - self._last_accept_mono) * 1e3
            q_from = state.q if from_measured or self._last_cmd is None else self._last_cmd.q_des
            self.standby.engage(state, np.asarray(q_from, float))
        elif not tracker_tick:
            return
        cmd = self.standby.step(state)
        if cmd is None:
            self._damp()
            return
        self.robot.send_command(cmd)
        self.guard.set_reference(np.asarray(cmd.q_des, float))

    def _damp(self) -> None:
        """Send the bridge's damping command: kp = 0, kd = ``damping_kd``, q_des = measured q.

        ``damping`` is set first: if the backend refuses (a stale Unitree LowState), the
        state loop sends it again next period.
        """
        self.damping = True
        q = self._q_meas
        self.guard.set_reference(q)
        self.robot.send_command(
            JointCommand(
                stamp_ns=now_ns(),
                source="robot",
                mode="damping",
                q_des=q,
                kp=np.zeros(NUM_JOINTS),
                kd=np.full(NUM_JOINTS, self.cfg.damping_kd),
            )
        )

    def heartbeat_fields(self) -> dict:
        """``errors`` and ``info`` of the bridge heartbeat (the status service reads them)."""
        g = self.guard
        with self.lock:
            errors = {f"guard_{r}": n for r, n in g.rejected.items() if n}
            gg = self.gripper_guard
            errors |= {f"gripper_{r}": n for r, n in gg.rejected.items() if n}
            errors |= {f"gripper_{e}": n for e, n in self.gripper_errors.items()}
            info = {
                "commands": self.applied,
                "command_mode": self.mode,
                "command_source": self.source,
                "guard_rejected": sum(g.rejected.values()),
                "guard_clamped": g.clamped,
                "guard_clamps": g.clamps_text(),
                "estop": g.estop,
                "standby": self.standby.engaged and self.standby.fault is None,
                "standby_fault": self.standby.fault or "",
                "damping": self.damping,
                "command_timeouts": self.timeouts,
                "estops": self.estops,
                "gripper_commands": self.gripper_applied,
                "gripper_clamped": gg.clamped,
            }
            if self.takeover_ms is not None:
                info["takeover_ms"] = self.takeover_ms
            if self.estop_latency_ms is not None:
                info["estop_latency_ms"] = self.estop_latency_ms
        return {"errors": errors, "info": info}


def run(cfg: RobotServiceConfig, stop: threading.Event | None = None) -> dict:
    """Run the bridge until ``stop`` is set, ``duration_s`` passes or a signal arrives."""
    stop = stop_on_signals(stop)
    set_rt_priority(cfg.rt_priority, "robot")  # before any thread starts: they inherit it
    robot = make_robot(cfg.robot)
    standby = Standby(cfg.standby)  # before the robot connects: a missing checkpoint fails here
    states = 0

    with robot, Bus(cfg.bus, cfg.service) as bus:
        bridge = _Bridge(
            robot,
            cfg.guard,
            standby,
            max(1, round(cfg.state_rate_hz * standby.dt_s)),
            cfg.gripper_guard,
        )
        bus.subscriber(SAFETY, callback=bridge.on_safety)
        bus.subscriber(JOINT_COMMAND, callback=bridge.on_command)
        bus.subscriber(GRIPPER_COMMAND, callback=bridge.on_gripper)
        pub = bus.publisher(ROBOT_STATE)
        t_end = None if cfg.duration_s is None else time.perf_counter() + cfg.duration_s
        ticker = Ticker(1.0 / cfg.state_rate_hz, max_lag_s=0.5, spin_s=0.0)
        while not stop.is_set() and (t_end is None or time.perf_counter() < t_end):
            try:
                state = robot.read_state()
                pub.put(state)
                bridge.on_state(state)
                states += 1
            except StaleError as err:  # a Unitree LowState gap: nothing to publish, nothing sent
                bus.errors.add(err, "robot state")
            if bus.heartbeat_due():  # the fields take the bridge's lock: not at every state
                fields = bridge.heartbeat_fields()
                fields["info"].update(robot.info())
                bus.heartbeat(
                    "running",
                    rates_hz={"state": pub.rate.rate_hz(), "command": bridge.rate.rate_hz()},
                    latencies_ms={"command_p99": _p99(bridge.latency_ms)},
                    **fields,
                )
            ticker.wait(stop)
        fields = bridge.heartbeat_fields()
        result = {"states": states, **fields["info"], **fields["errors"]}
        if bridge.latency_ms:
            result["command_latency_p50_ms"] = float(np.percentile(list(bridge.latency_ms), 50))
            result["command_latency_p99_ms"] = _p99(bridge.latency_ms)
        result.update(robot.info())
        bus.heartbeat("stopped", force=True, errors=fields["errors"], info=result)
    return result
