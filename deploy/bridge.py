"""The bridge's settings (retargeter, gripper squeeze, controller) by name, as the command-line
arguments of the retarget service and the controller.

One definition serves the demo (:mod:`deploy.demo`), the open-loop replays
(:mod:`benchmarks.task_replay`, lockstep and live) and whoever starts the services by hand:
the lockstep runs parse the same arguments into the configurations they run
(:func:`retarget_config`, :func:`controller_config`). Variants (``VARIANTS``):

- ``skr``: SKR with λ_leg calibrated to the operator
  (:func:`~services.retarget.skr.calibrated_leg_scale` of the first keypoint frame) and
  ``tcp_world_height`` (the TCPs keep the world height the objects are at);
- ``gmr``: the GMR-style baseline (isotropic scaling) with the same calibrated factor;
- ``skr_paper``: SKR as the paper sets it (λ_leg 0.75, the floor shift lowers the TCPs
  with the pelvis);
- ``skr_hold``: ``skr`` with the controller's drift correction turning twice as hard
  (``--drift.kp-yaw 2``);
- ``skr_arm``: ``skr_hold`` with the controller's arm task-space correction on
  (:mod:`tracking.arm_correction`: the arm joints solved on the measured robot so that its
  TCPs meet the reference's in the world), which needs the drift correction on a
  standing reference (the default ``--drift.gate-floor 1``): without it the robot turns
  away under the corrected arms. What the demo runs;
- ``gmr_arm``: ``gmr`` with the controller of ``skr_arm`` (the retargeters compared under
  the controller that reaches).

Every variant commands the grippers ``SQUEEZE_M`` narrower than the recorded width while
the recorded jaw is held ``HELD_MARGIN_M`` or more short of the demonstrator's open width
(:func:`~services.retarget.service.squeezed_widths`), so that the force-limited servo
squeezes what the operator's gripper held.
"""

from __future__ import annotations

from common.messages import KeypointFrame

__all__ = [
    "HELD_MARGIN_M",
    "LEAD_IN_S",
    "SQUEEZE_M",
    "VARIANTS",
    "controller_args",
    "controller_config",
    "grip_args",
    "retarget_args",
    "retarget_config",
]

VARIANTS = ("skr", "gmr", "skr_paper", "skr_hold", "skr_arm", "gmr_arm")
SQUEEZE_M = 0.02  # a jaw held on an object is commanded this much narrower [m]
HELD_MARGIN_M = 0.005  # a jaw this much short of the demonstrator's open width is held [m]
#: The first reference is held this long before a demonstration plays [s]: the controller's
#: 2 s start blend, then 1 s to settle.
LEAD_IN_S = 3.0
_HOLD = ("--drift.kp-yaw", "2")
_ARM = (*_HOLD, "--arm.enabled")
_CONTROLLER_ARGS = {"skr_hold": _HOLD, "skr_arm": _ARM, "gmr_arm": _ARM}


def _check(variant: str) -> None:
    if variant not in VARIANTS:
        raise ValueError(f"unknown variant {variant!r}; variants: {', '.join(VARIANTS)}")


def check_task_and_bridge(task: str, bridge: str) -> None:
    """Raise a :class:`~common.errors.ConfigError` that lists the valid choices when
    ``task`` is no task of the world or ``bridge`` no variant."""
    from common.errors import ConfigError
    from world.tasks import available_tasks

    if task not in available_tasks():
        raise ConfigError(f"unknown task {task!r}; available tasks: {', '.join(available_tasks())}")
    if bridge not in VARIANTS:
        raise ConfigError(f"unknown bridge {bridge!r}; bridges: {', '.join(VARIANTS)}")


def grip_args() -> tuple[str, ...]:
    """The retarget service's gripper-command arguments, every variant's: ``SQUEEZE_M``
    narrower while a jaw is held ``HELD_MARGIN_M`` short of the demonstrator's open width
    or more (:func:`~services.retarget.service.squeezed_widths`)."""
    from services.capture.demonstrator import GRIP_OPEN_M

    return (
        "--grip-squeeze-m",
        repr(SQUEEZE_M),
        "--grip-held-below-m",
        repr(GRIP_OPEN_M - HELD_MARGIN_M),
    )


def retarget_args(variant: str, first: KeypointFrame) -> tuple[str, ...]:
    """The retarget service's arguments of ``variant`` for the operator of the keypoint
    frame ``first`` (the demonstration's first: λ_leg is calibrated on it), with
    :func:`grip_args`."""
    from services.retarget.skr import calibrated_leg_scale

    _check(variant)
    grip = grip_args()
    k = ("--retargeter.num-keypoints", str(len(first.pos_m)))
    leg = ("--retargeter.leg-scale", repr(calibrated_leg_scale(first)))
    if variant in ("gmr", "gmr_arm"):
        return (*grip, "retargeter:gmr", *k, *leg)
    if variant == "skr_paper":  # the paper's λ_leg and floor shift
        return (*grip, "retargeter:skr", *k)
    return (*grip, "retargeter:skr", *k, *leg, "--retargeter.tcp-world-height")


def retarget_config(variant: str, first: KeypointFrame):
    """The RetargetConfig of :func:`retarget_args`."""
    import tyro

    from services.retarget.service import RetargetConfig

    return tyro.cli(RetargetConfig, args=list(retarget_args(variant, first)))


def controller_args(variant: str) -> tuple[str, ...]:
    """The controller's arguments of ``variant`` (the defaults but for ``skr_hold``,
    ``skr_arm`` and ``gmr_arm``)."""
    _check(variant)
    return _CONTROLLER_ARGS.get(variant, ())


def controller_config(variant: str):
    """The ControllerConfig of :func:`controller_args`."""
    import tyro

    from services.controller import ControllerConfig

    return tyro.cli(ControllerConfig, args=list(controller_args(variant)))
