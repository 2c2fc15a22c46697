"""Frozen configuration of the controller service (parsed by tyro in ``__main__``)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Annotated

import tyro

from common.bounds import NonNegative, Positive, check_bounds
from common.bus import BusConfig
from common.errors import ConfigError
from services.controller.safety import SafetyConfig
from tracking.arm_correction import ArmCorrectionConfig
from tracking.mjlab_onnx import MjlabConfig
from tracking.pd import PassThroughConfig
from tracking.reference import ReferenceLimits
from tracking.twist2 import Twist2Config

__all__ = ["ControllerConfig", "DriftConfig", "TrackerConfig"]


#: Which tracker runs: a subcommand per tracker (``tracker:twist2``, ``tracker:mjlab``,
#: ``tracker:pd``), each with its own settings.
TrackerConfig = (
    Annotated[Twist2Config, tyro.conf.subcommand("twist2")]
    | Annotated[MjlabConfig, tyro.conf.subcommand("mjlab")]
    | Annotated[PassThroughConfig, tyro.conf.subcommand("pd")]
)


@dataclass(frozen=True)
class DriftConfig:
    """Closed-loop correction of the commanded root velocity from the root position/yaw error.

    TWIST2's command carries root velocities, not positions, so open-loop tracking drifts
    in the plane. With ``enabled``, every tick (p, ψ: the robot's base position and
    heading from the state's ``base_pos_m``/``base_quat``; nothing is corrected without):

        e = shrink(p_ref,xy − p_xy, deadband_m)          (by its norm, world frame)
        v_cmd = v_ref + g · clip(kp_pos · e, ±max_correction_m_s)           (per axis)
        ω_cmd = ω_ref + g_ψ · clip(kp_yaw · shrink(wrap(ψ_ref − ψ), deadband_rad),
                                   ±max_yaw_correction_rad_s)   (about the ref. root's z)

    and the tracker is handed v' = Rz(ψ_ref − ψ) v_cmd, so that it reads v_cmd in the
    robot's own heading. The gates g, g_ψ ∈ [0, 1] follow the reference's sustained motion,
    v̄ and ω̄ (its horizontal velocity and yaw rate low-passed with time constant
    ``gate_decay_s``): g = ramp(|v̄|, gate_speed_min_m_s, gate_speed_m_s) and
    g_ψ = max(g, ramp(|ω̄|, gate_yaw_rate_min_rad_s, gate_yaw_rate_rad_s)), with
    ramp(x, a, b) = clip((x − a) / (b − a), 0, 1), each raised to at least ``gate_floor``.
    With the default floor 1 the correction acts at every tick, the slow phases of a walk
    included (its start and stop, turns on the spot) that the motion gates alone leave
    uncorrected. TWIST2 steps for a root velocity only while its reference's legs step,
    so on a standing reference the correction moves the robot within its stance and
    never a step away. Floor 0 corrects only while the reference moves.

    Attributes:
        enabled: Apply the correction.
        kp_pos: Position gain [1/s].
        kp_yaw: Yaw gain [1/s].
        max_correction_m_s: Largest velocity correction per horizontal axis [m/s].
        max_yaw_correction_rad_s: Largest yaw-rate correction [rad/s].
        gate_speed_min_m_s: |v̄| at and below which g = 0 [m/s].
        gate_speed_m_s: |v̄| at and above which g = 1 [m/s].
        gate_yaw_rate_min_rad_s: |ω̄| at and below which the turn gate is 0 [rad/s].
        gate_yaw_rate_rad_s: |ω̄| at and above which the turn gate is 1 [rad/s].
        gate_decay_s: Time constant of the low-pass giving v̄ and ω̄ [s] (0: none).
        deadband_m: Position errors up to this norm are not corrected [m].
        deadband_rad: Yaw errors up to this are not corrected [rad].
        gate_floor: Least value of both gates (1: position and heading are corrected on
            a standing reference too, which the arm correction's world-anchored hands
            need: without, the robot turns away under them; 0: only while the
            reference moves).
    """

    enabled: bool = True
    kp_pos: float = 2.0
    kp_yaw: float = 1.0
    max_correction_m_s: NonNegative[float] = 0.6
    max_yaw_correction_rad_s: NonNegative[float] = 0.4
    gate_speed_min_m_s: float = 0.08
    gate_speed_m_s: Positive[float] = 0.2
    gate_yaw_rate_min_rad_s: float = 0.1
    gate_yaw_rate_rad_s: Positive[float] = 0.3
    gate_decay_s: NonNegative[float] = 1.0
    deadband_m: NonNegative[float] = 0.02
    deadband_rad: NonNegative[float] = 0.02
    gate_floor: float = 1.0

    def __post_init__(self) -> None:
        if not 0.0 <= self.gate_floor <= 1.0:
            raise ConfigError(f"gate_floor must be in [0, 1], got {self.gate_floor}")
        check_bounds(self)


@tyro.conf.configure(tyro.conf.CascadeSubcommandArgs)
@dataclass(frozen=True)
class ControllerConfig:
    """The 50 Hz whole-body controller.

    Attributes:
        rate_hz: Control rate [Hz] (TWIST2 was trained at 50 Hz; 100 Hz makes it fall).
        tracker: Which tracker runs, with its settings.
        safety: The safety state machine's limits and timings.
        drift: Root-drift correction.
        arm: Arm task-space correction (off by default): the arm joints are solved so that
            the robot's TCPs meet the reference's in the world.
        bus: How to reach the bus.
        reference_window: References kept for finite differences.
        reference_span: Samples the backward differences span.
        reference_limits: Bounds of the reference velocities the tracker receives, and of
            reference and robot-state stamps against the controller's clock.
        robot_source: The robot bridge's ``source`` (its service name); robot states from
            any other sender are rejected.
        start_blend_s: On the ramp out of damping, the reference the tracker sees starts at
            the robot's measured joints and pelvis height and blends into the real
            reference over this long [s], so the tracker balances through the transition
            instead of being handed a distant pose at once (the safety ramp still blends
            its output).
        duration_s: Stop after this long [s]; None runs until SIGINT/SIGTERM.
        heartbeat_period_s: Heartbeat period [s].
        service: Service name (liveliness token, heartbeat key).
        log_path: Write one JSON line per tick here (mode, faults, errors, timing).
        rt_priority: SCHED_FIFO priority of the loop process (1-99; 0 leaves the default
            scheduler). Needs CAP_SYS_NICE/root; without it a warning is logged and the
            loop runs at normal priority.
    """

    rate_hz: float = 50.0
    tracker: TrackerConfig = field(default_factory=Twist2Config)
    safety: SafetyConfig = field(default_factory=SafetyConfig)
    drift: DriftConfig = field(default_factory=DriftConfig)
    arm: ArmCorrectionConfig = field(default_factory=ArmCorrectionConfig)
    bus: BusConfig = field(default_factory=BusConfig)
    reference_window: int = 8
    reference_span: int = 2
    reference_limits: ReferenceLimits = field(default_factory=ReferenceLimits)
    robot_source: str = "robot"
    start_blend_s: float = 2.0
    duration_s: float | None = None
    heartbeat_period_s: float = 0.5
    service: str = "controller"
    log_path: str | None = None
    rt_priority: int = 0

    def __post_init__(self) -> None:
        if not 1 <= self.rate_hz <= 1000:
            raise ConfigError(f"rate_hz must be in [1, 1000] Hz, got {self.rate_hz}")

    @property
    def dt_s(self) -> float:
        return 1.0 / self.rate_hz
