"""Latency matching (UMI): per-device latencies, time-aligned observations, chunk scheduling.

Conventions: a device latency is how long after a physical event its stamp/effect comes.
*Camera* and *gripper* latency: a sensor's reading of an event at time t arrives
stamped t + latency unless corrected (``stamp - latency`` is the event time). *Robot
action* latency: a command sent at t takes effect at t + latency, so a step due
physically at T is commanded at T - latency. *Policy* latency: observation to chunk
published (measured, for the record).

Scheduling a chunk predicted from an observation at ``t_obs``: step h (h = 0..H-1) is meant
for ``t_obs + (h + 1) * dt``; it is sent for ``t_obs + (h + 1) * dt - robot_action_s``; a
step whose send time is already past when the chunk is ready (plus ``exec_margin_s``) is
dropped, as UMI's ``is_new = action_timestamps > curr_time + action_exec_latency``.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, fields
from pathlib import Path

import numpy as np

from common.errors import ConfigError

__all__ = ["LatencyCalibration", "ScheduledChunk", "history_stamps_ns", "schedule_steps"]


@dataclass(frozen=True)
class LatencyCalibration:
    """Per-device latencies [s] (JSON file; ``python -m services.policy.calibrate`` writes them).

    Attributes:
        camera_s: Wrist camera: photon to frame stamp.
        gripper_s: Gripper width: motion to reading.
        robot_action_s: Command sent to the robot moving (controller, SKR and actuators).
        policy_s: Observation to chunk published (inference), measured.
        gripper_action_s: Gripper command to gripper motion.
    """

    camera_s: float = 0.0
    gripper_s: float = 0.0
    robot_action_s: float = 0.0
    policy_s: float = 0.0
    gripper_action_s: float = 0.0

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            if not isinstance(v, (int, float)) or not np.isfinite(v) or abs(v) > 10.0:
                raise ConfigError(f"latency {f.name} = {v!r} is not a plausible latency in seconds")

    def to_dict(self) -> dict[str, float]:
        return asdict(self)

    @classmethod
    def load(cls, path: str | Path) -> LatencyCalibration:
        path = Path(path)
        if not path.is_file():
            raise ConfigError(
                f"latency calibration {path} does not exist; write one with "
                "`python -m services.policy.calibrate`"
            )
        data = json.loads(path.read_text())
        known = {f.name for f in fields(cls)}
        unknown = set(data) - known - {"notes"}
        if unknown:
            raise ConfigError(
                f"{path}: unknown latencies {sorted(unknown)}; valid: {', '.join(sorted(known))}"
            )
        return cls(**{k: float(v) for k, v in data.items() if k in known})

    def save(self, path: str | Path, notes: str = "") -> Path:
        path = Path(path)
        data: dict[str, float | str] = dict(self.to_dict())
        if notes:
            data["notes"] = notes
        path.write_text(json.dumps(data, indent=1) + "\n")
        return path


def history_stamps_ns(t_obs_ns: int, frames: int, dt_s: float) -> np.ndarray:
    """Stamps of a proprioception history ending at an image stamp, oldest first."""
    return t_obs_ns - (np.arange(frames - 1, -1, -1) * dt_s * 1e9).astype(np.int64)


@dataclass(frozen=True)
class ScheduledChunk:
    """Which steps of a chunk survive and when each is to be sent.

    Attributes:
        keep: Indices into the chunk's H steps (ascending).
        send_ns: Send time of each kept step [ns, wall clock].
        dropped: Steps dropped because their time had passed.
    """

    keep: np.ndarray
    send_ns: np.ndarray
    dropped: int


def schedule_steps(
    t_obs_ns: int,
    horizon: int,
    dt_s: float,
    now_ns: int,
    robot_action_s: float,
    max_steps: int | None = None,
    exec_margin_s: float = 0.0,
) -> ScheduledChunk:
    """Latency-matched schedule of a chunk (see the module docstring).

    Args:
        t_obs_ns: Observation time (the image stamp, latency-corrected) [ns].
        horizon: Steps in the chunk.
        dt_s: Step period [s].
        now_ns: When the chunk is ready [ns].
        robot_action_s: The robot's action latency [s].
        max_steps: Keep at most this many of the surviving steps (executed steps).
        exec_margin_s: Extra time a step needs to reach the robot [s].
    """
    due = t_obs_ns + ((np.arange(horizon) + 1) * dt_s * 1e9).astype(np.int64)
    send = due - int(round(robot_action_s * 1e9))
    alive = np.flatnonzero(send > now_ns + int(exec_margin_s * 1e9))
    dropped = horizon - len(alive)
    if max_steps is not None:
        alive = alive[:max_steps]
    return ScheduledChunk(keep=alive, send_ns=send[alive], dropped=dropped)
