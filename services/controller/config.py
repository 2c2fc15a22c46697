"""Frozen configuration of the controller service (parsed by tyro in ``__main__``)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Annotated

import tyro

from common.bus import BusConfig
from common.errors import ConfigError
from services.controller.safety import SafetyConfig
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
    """Closed-loop correction of the commanded root velocity from root position/yaw error.

    TWIST2's command carries root velocities only, so the robot drifts from where the
    reference walks. With ``enabled``: v_cmd = v_ref + g · clip(kp_pos (p_ref − p)) in the
    plane, yaw rate ω_cmd = ω_ref + g · clip(kp_yaw wrap(ψ_ref − ψ)), and the velocity is
    expressed in the robot's own heading. p and ψ come from the true base pose (sim) or
    a state estimate (the ``base_*`` fields of RobotState).

    The gate g ∈ [0, 1] is how much the reference itself moves its root, from its
    velocity and yaw rate low-passed with ``gate_decay_s`` (so the foot-to-foot sway of
    the pelvis does not count): for the position |v̄_ref,xy| ramped from 0 at
    ``gate_speed_min_m_s`` to 1 at ``gate_speed_m_s``, for the yaw the larger of that
    and |ω̄_ref,z| ramped from ``gate_yaw_rate_min_rad_s`` to ``gate_yaw_rate_rad_s``. TWIST2 is a motion tracker, not a
    velocity-command walker: a root velocity that the reference's legs do not step for
    is an inconsistent command. Measured (lockstep, SKR references): an ungated
    correction at standstill made the G1 walk *away* from the target (reach: final
    drift 1.03 → 1.73 m; crouch 0.29 → 0.53 m). Gated, a standing, crouching or reaching
    reference gets no correction (the drift is then the tracker's own), a walk gets it
    while the legs step and for about ``gate_decay_s`` after, a turn on the spot gets the
    yaw correction only (measured on the bus: the position correction during a turn on
    the spot added drift, 0.25 → 0.32 m and 0.27 → 0.35 m, although it helped in lockstep).

    Attributes:
        enabled: Apply the correction (needs ``base_pos_m``/``base_quat`` in the state).
        kp_pos: Position gain [1/s].
        kp_yaw: Yaw gain [1/s].
        max_correction_m_s: Largest velocity correction [m/s].
        max_yaw_correction_rad_s: Largest yaw-rate correction [rad/s].
        gate_speed_min_m_s: Sustained reference root speed below which the correction is off
            [m/s] (a turn on the spot sways the pelvis at ≤ 0.05 m/s, low-passed).
        gate_speed_m_s: Reference root speed at which the correction is fully on [m/s].
        gate_yaw_rate_min_rad_s: Sustained reference yaw rate below which the yaw
            correction is off (unless the reference walks) [rad/s].
        gate_yaw_rate_rad_s: Reference yaw rate at which the correction is fully on [rad/s].
        gate_decay_s: Time constant of the low-pass on the reference's velocity and yaw
            rate that the gates read [s].
        deadband_m: Position errors below this are not corrected [m].
        deadband_rad: Yaw errors below this are not corrected [rad].
    """

    enabled: bool = False
    kp_pos: float = 1.0
    kp_yaw: float = 1.0
    max_correction_m_s: float = 0.3
    max_yaw_correction_rad_s: float = 0.4
    gate_speed_min_m_s: float = 0.08
    gate_speed_m_s: float = 0.2
    gate_yaw_rate_min_rad_s: float = 0.1
    gate_yaw_rate_rad_s: float = 0.3
    gate_decay_s: float = 1.0
    deadband_m: float = 0.02
    deadband_rad: float = 0.02

    def __post_init__(self) -> None:
        if min(self.gate_speed_m_s, self.gate_yaw_rate_rad_s) <= 0 or self.gate_decay_s < 0:
            raise ConfigError(
                "gate_speed_m_s and gate_yaw_rate_rad_s must be > 0, gate_decay_s >= 0"
            )
        if (
            min(
                self.max_correction_m_s,
                self.max_yaw_correction_rad_s,
                self.deadband_m,
                self.deadband_rad,
            )
            < 0
        ):
            raise ConfigError("correction limits and deadbands must be >= 0")


@tyro.conf.configure(tyro.conf.CascadeSubcommandArgs)
@dataclass(frozen=True)
class ControllerConfig:
    """The 50 Hz whole-body controller.

    Attributes:
        rate_hz: Control rate [Hz] (TWIST2 was trained at 50 Hz; 100 Hz makes it fall).
        tracker: Which tracker runs, with its settings.
        safety: The safety state machine's limits and timings.
        drift: Root-drift correction.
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
