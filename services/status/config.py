"""Configuration of the REST status service."""

from __future__ import annotations

from dataclasses import dataclass, field

from common.bus import BusConfig

__all__ = ["COLLECTION_INPUTS", "StatusConfig"]

#: ``service:topic`` pairs of the collection pipeline (what each service consumes).
COLLECTION_INPUTS: tuple[str, ...] = (
    "retarget:keypoints",
    "controller:reference",
    "controller:robot_state",
    "robot:joint_command",
)


@dataclass(frozen=True)
class StatusConfig:
    """The REST status service.

    Attributes:
        bus: How to reach the bus.
        name: Service name (liveliness token, heartbeat key).
        host: HTTP bind address.
        port: HTTP port.
        uds: Also serve on this unix socket (reachable from any network namespace on
            the host, and by file permission only; ``bifrost`` uses it when present).
        expected: Services the deployment runs; one never seen on the bus shows as down.
        inputs: ``service:topic`` pairs; a listed input whose newest sample is older than
            ``topic_stale_after_s`` is named in that service's ``stale_inputs``.
        stale_after_s: A heartbeat older than this makes its service stale [s].
        topic_stale_after_s: A key with no sample for this long is stale [s].
        supervisor_url: supervisord's XML-RPC server (``unix:///path/supervisor.sock``);
            when set, its process states join the status.
        token: Bearer token for the control endpoints; falls back to the environment
            variable named by ``token_env``. Without a token control is disabled
            (the service is read-only).
        token_env: Environment variable holding the token.
        heartbeat_period_s: Period of the service's own heartbeat [s].
        recorder_timeout_s: How long a recorder command waits for the reply [s]; None:
            :func:`common.recording.recorder_command`'s own (5 s, ``stop`` 30 s: the
            recorder answers it after writing what it had queued, seconds on a loaded host).
        robot_service: Name of the robot bridge's service (its heartbeat carries the
            guard counters and the e-stop, standby and damping flags).
        controller_service: Name of the controller's service (its heartbeat state is its
            safety mode).
        publisher_window_s: Window over which the senders of the control and keypoint keys are
            compared: more than one ``source``, or one source whose ``seq`` drops back twice, within
            it is a second publisher [s].
        guard_window_s: Guard rejections of the robot bridge within this window make the
            robot not ok [s].
    """

    bus: BusConfig = field(default_factory=BusConfig)
    name: str = "status"
    host: str = "127.0.0.1"
    port: int = 8080
    uds: str | None = None
    expected: tuple[str, ...] = ()
    inputs: tuple[str, ...] = COLLECTION_INPUTS
    stale_after_s: float = 1.5
    topic_stale_after_s: float = 1.0
    supervisor_url: str | None = None
    token: str | None = None
    token_env: str = "BIFROST_STATUS_TOKEN"
    heartbeat_period_s: float = 0.5
    recorder_timeout_s: float | None = None
    robot_service: str = "robot"
    controller_service: str = "controller"
    publisher_window_s: float = 2.0
    guard_window_s: float = 5.0
