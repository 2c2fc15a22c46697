"""The real G1 over DDS: ``rt/lowstate`` in, ``rt/lowcmd`` out (CycloneDDS, ``unitree_hg`` types).

What ``connect()`` does, in the order unitree_sdk2_python's ``g1_low_level_example.py``
does it:

1. Joins DDS domain ``domain_id`` (on ``network_interface`` if given, else as
   ``CYCLONEDDS_URI`` or CycloneDDS's defaults say).
2. Releases the built-in motion service through the MotionSwitcher RPC
   (``rt/api/motion_switcher/request`` / ``.../response``, ``unitree_api`` Request_/Response_):
   CheckMode (api 1001) until it reports no active mode, ReleaseMode (api 1003) in
   between. Low-level commands while the built-in controller runs would fight it.
3. Subscribes to LowState and waits for the first sample; only then opens the LowCmd
   writer.

Every command copies ``mode_machine`` from the newest LowState, sets ``mode_pr`` (PR: serial
pitch/roll control of ankles and waist), enables the 29 motors (``mode = 1``; the 6 unused
slots stay 0), puts q, kp, kd per motor in SDK order with dq = 0 and tau = 0, and ends with
the CRC32 of ``unitree_idl.lowcmd_crc``. A LowState older than ``max_state_age_s`` makes
both ``read_state`` and ``send_command`` raise :class:`~common.errors.StaleError`; no
command is ever built from stale data.

QoS are CycloneDDS's defaults, as the SDK's (it passes ``qos=None`` everywhere), except
that the LowState reader keeps only the newest sample (history is not part of matching).

Tested against a second DDS participant on loopback that plays the robot
(``tests/test_unitree_bridge.py``). The types, the CRC and the RPC follow the
unitree_sdk2_python sources; none of it has met a real G1 yet. Untested without a robot:
matching against the robot's own (C++) readers and writers, the robot accepting our CRC,
the MotionSwitcher's real answers (mode names, codes, how long a release takes), and what
the G1 does when commands stop (this bridge only stops sending).

Grippers: the G1 has none of its own; the rig's grippers are servos on a serial bus
(:mod:`common.gripper_driver`), named by ``left_gripper`` / ``right_gripper`` (calibration
files, or ``sim``). ``connect`` opens them, ``command_grippers`` hands the goal widths to
their poller thread, and ``read_state`` reports the measured widths in
``RobotState.gripper_width_m`` while both are valid (None otherwise: a missing port, a silent
servo or a reading outside the calibrated stroke never becomes a width).

Base pose: the G1 reports none, so ``read_state`` fills ``RobotState.base_*`` with the
leg-odometry estimate of :mod:`common.base_estimator` (joints and the IMU quaternion,
timed by the LowState's arrival), its origin where the robot stood at ``connect``.
"""

from __future__ import annotations

import json
import threading
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from common.base_estimator import BaseEstimator
from common.bounds import NonNegative, Positive, check_bounds
from common.errors import (
    BifrostError,
    ConfigError,
    NonFiniteError,
    QuaternionError,
    ShapeError,
    StaleError,
)
from common.g1 import NUM_JOINTS
from common.gripper_driver import GripperPoller, make_grippers
from common.messages import JointCommand, RobotState, now_ns
from services.robot.base import Robot, register_robot

__all__ = [
    "DDSUnavailableError",
    "GripperDriverError",
    "MOTION_SWITCHER_API",
    "MotionServiceError",
    "UnitreeConfig",
    "UnitreeLinkError",
    "UnitreeRobot",
    "motion_switcher_topics",
]

INSTALL_HINT = (
    "run deploy/install_cyclonedds.sh [VENV] (CycloneDDS 0.10.2: Debian's cyclonedds-dev + the"
    " Python binding)"
)

#: MotionSwitcher RPC (unitree_sdk2py/comm/motion_switcher/motion_switcher_api.py).
MOTION_SWITCHER_SERVICE = "motion_switcher"
MOTION_SWITCHER_API = {"check_mode": 1001, "select_mode": 1002, "release_mode": 1003}
MODE_PR = 0  # series control of the pitch/roll joints (ankles, waist); AB = 1 is parallel
MOTOR_ENABLE = 1


class DDSUnavailableError(BifrostError, ImportError):
    """The CycloneDDS Python binding is not installed (or cannot load libddsc)."""


class UnitreeLinkError(BifrostError):
    """The G1 does not answer over DDS (no LowState, no RPC response)."""


class MotionServiceError(UnitreeLinkError):
    """The built-in motion service could not be released."""


class GripperDriverError(BifrostError):
    """No gripper driver is configured, or a configured gripper is not valid now."""


def motion_switcher_topics() -> tuple[str, str]:
    """(request, response) topic of the MotionSwitcher service, as the SDK names them."""
    base = f"rt/api/{MOTION_SWITCHER_SERVICE}"
    return f"{base}/request", f"{base}/response"


def _dds() -> dict[str, Any]:
    """Import CycloneDDS and the IDL types on first use (the backend is an optional extra)."""
    try:
        from cyclonedds.core import (
            InstanceState,
            Listener,
            ReadCondition,
            SampleState,
            ViewState,
            WaitSet,
        )
        from cyclonedds.domain import Domain, DomainParticipant
        from cyclonedds.pub import DataWriter
        from cyclonedds.qos import Policy, Qos
        from cyclonedds.sub import DataReader
        from cyclonedds.topic import Topic
        from cyclonedds.util import duration

        from services.robot import unitree_idl
    except (ImportError, OSError) as err:  # OSError: the binding is there but libddsc is not
        raise DDSUnavailableError(
            f"the unitree backend needs CycloneDDS ({err}); {INSTALL_HINT}"
        ) from err
    return dict(
        Listener=Listener,
        ReadCondition=ReadCondition,
        SampleState=SampleState,
        ViewState=ViewState,
        InstanceState=InstanceState,
        WaitSet=WaitSet,
        Domain=Domain,
        DomainParticipant=DomainParticipant,
        DataWriter=DataWriter,
        DataReader=DataReader,
        Policy=Policy,
        Qos=Qos,
        Topic=Topic,
        duration=duration,
        idl=unitree_idl,
    )


_INTERFACE_XML = """<?xml version="1.0" encoding="UTF-8" ?>
<CycloneDDS><Domain Id="any"><General><Interfaces>
  <NetworkInterface name="{name}" priority="default" multicast="default"/>
</Interfaces></General></Domain></CycloneDDS>"""


@dataclass(frozen=True)
class UnitreeConfig:
    """The real G1 over DDS.

    Attributes:
        domain_id: DDS domain (the G1 uses 0).
        network_interface: NIC facing the robot (e.g. ``"enp3s0"``, 192.168.123.x); None
            leaves the choice to ``CYCLONEDDS_URI`` / CycloneDDS's defaults.
        lowstate_topic: The SDK's topic of the robot's LowState.
        lowcmd_topic: The SDK's topic of the LowCmd sent to the robot.
        max_state_age_s: A LowState older than this is stale [s] (the G1 sends at 500 Hz).
        connect_timeout_s: How long ``connect`` waits for the first LowState [s].
        release_motion_service: Release the built-in motion service before commanding.
        rpc_timeout_s: Per MotionSwitcher call (the SDK's example uses 5 s) [s].
        release_attempts: ReleaseMode calls before giving up.
        release_wait_s: Pause after each ReleaseMode before checking again [s] (SDK: 1 s).
        mode_pr: LowCmd ``mode_pr`` (0: PR, serial pitch/roll; 1: AB, parallel).
        left_gripper: The left gripper's calibration file (``python -m
            common.gripper_driver calibrate``), or ``sim``; both empty: no grippers.
        right_gripper: The right gripper's, likewise.
        gripper_max_age_s: A gripper width older than this is not reported [s].
    """

    domain_id: int = 0
    network_interface: str | None = None
    lowstate_topic: str = "rt/lowstate"
    lowcmd_topic: str = "rt/lowcmd"
    max_state_age_s: Positive[float] = 0.05
    connect_timeout_s: Positive[float] = 5.0
    release_motion_service: bool = True
    rpc_timeout_s: Positive[float] = 5.0
    release_attempts: int = 10
    release_wait_s: NonNegative[float] = 1.0
    mode_pr: int = MODE_PR
    left_gripper: str = ""
    right_gripper: str = ""
    gripper_max_age_s: float = 0.1

    def __post_init__(self) -> None:
        if not 0 <= self.domain_id <= 232:
            raise ConfigError(f"domain_id must be in [0, 232], got {self.domain_id}")
        check_bounds(self)
        if self.release_attempts < 1:
            raise ConfigError(f"release_attempts must be >= 1, got {self.release_attempts}")
        if self.mode_pr not in (0, 1):
            raise ConfigError(f"mode_pr {self.mode_pr!r} does not exist; valid: 0 (PR), 1 (AB)")


class _MotionSwitcherClient:
    """The SDK's ``MotionSwitcherClient`` over plain CycloneDDS (``rpc/client_base.py``).

    A request carries identity (id = ``time.monotonic_ns()``, api_id), lease 0 and policy
    (priority 0, noreply False), parameter ``"{}"``; the answer is the Response_ whose
    identity id matches; ``status.code`` 0 is success, ``data`` is a JSON string.
    """

    RESEND_S = 0.5

    def __init__(self, dds: dict[str, Any], participant: Any, timeout_s: float):
        idl = dds["idl"]
        self._idl = idl
        self._timeout_s = timeout_s
        self._cond = threading.Condition()
        self._responses: dict[int, Any] = {}
        self._pending: set[int] = set()
        self._matched = {"writer": 0, "reader": 0}
        req_name, resp_name = motion_switcher_topics()
        listener_w = dds["Listener"](on_publication_matched=self._on_pub_matched)
        listener_r = dds["Listener"](
            on_data_available=self._on_response, on_subscription_matched=self._on_sub_matched
        )
        self._writer = dds["DataWriter"](
            participant, dds["Topic"](participant, req_name, idl.Request_), listener=listener_w
        )
        self._reader = dds["DataReader"](
            participant, dds["Topic"](participant, resp_name, idl.Response_), listener=listener_r
        )

    def _on_pub_matched(self, _writer: Any, status: Any) -> None:
        with self._cond:
            self._matched["writer"] = status.current_count
            self._cond.notify_all()

    def _on_sub_matched(self, _reader: Any, status: Any) -> None:
        with self._cond:
            self._matched["reader"] = status.current_count
            self._cond.notify_all()

    def _on_response(self, reader: Any) -> None:
        for sample in reader.take(16):
            if isinstance(sample, self._idl.Response_):
                with self._cond:
                    if (
                        sample.header.identity.id in self._pending
                    ):  # answers to others' calls are ignored
                        self._responses[sample.header.identity.id] = sample
                        self._cond.notify_all()

    def call(self, api_id: int, parameter: dict | None = None) -> tuple[int, str]:
        """One RPC; returns (status code, data). Raises UnitreeLinkError on timeout."""
        idl = self._idl
        deadline = time.monotonic() + self._timeout_s
        with self._cond:  # like the SDK's Write(timeout): wait until the service is matched
            if not self._cond.wait_for(
                lambda: self._matched["writer"] > 0 and self._matched["reader"] > 0,
                timeout=max(0.0, deadline - time.monotonic()),
            ):
                raise UnitreeLinkError(
                    f"no MotionSwitcher service on {motion_switcher_topics()[0]} within"
                    f" {self._timeout_s:.1f} s; is the G1 on and network_interface the one"
                    " facing it?"
                )
        rid = time.monotonic_ns()
        request = idl.Request_(
            header=idl.RequestHeader_(
                identity=idl.RequestIdentity_(id=rid, api_id=api_id),
                lease=idl.RequestLease_(id=0),
                policy=idl.RequestPolicy_(priority=0, noreply=False),
            ),
            parameter=json.dumps(parameter or {}),
            binary=[],
        )
        # Matching is not symmetric in time: the service's reader may not know our writer
        # yet and drop the first request. Re-send (same id) until answered; CheckMode and
        # ReleaseMode are both idempotent.
        with self._cond:
            self._pending.add(rid)
        try:
            while True:
                self._writer.write(request)
                with self._cond:
                    wait = min(self.RESEND_S, deadline - time.monotonic())
                    if self._cond.wait_for(lambda: rid in self._responses, timeout=max(0.0, wait)):
                        response = self._responses.pop(rid)
                        break
                if time.monotonic() >= deadline:
                    raise UnitreeLinkError(
                        f"MotionSwitcher api {api_id} did not answer within {self._timeout_s:.1f} s"
                    )
        finally:
            with self._cond:
                self._pending.discard(rid)
                self._responses.pop(rid, None)
        if response.header.identity.api_id != api_id:
            raise UnitreeLinkError(
                f"MotionSwitcher answered api {response.header.identity.api_id} to api {api_id}"
            )
        return response.header.status.code, response.data

    def check_mode(self) -> str:
        """Name of the active built-in mode ("" when released)."""
        code, data = self.call(MOTION_SWITCHER_API["check_mode"])
        if code != 0:
            raise MotionServiceError(f"MotionSwitcher CheckMode failed with code {code}")
        try:
            return str(json.loads(data).get("name", ""))
        except (ValueError, AttributeError):
            raise MotionServiceError(
                f"MotionSwitcher CheckMode returned unparseable data {data!r}"
            ) from None

    def release_mode(self) -> int:
        return self.call(MOTION_SWITCHER_API["release_mode"])[0]


@register_robot("unitree", UnitreeConfig)
class UnitreeRobot(Robot):
    """The real G1 behind the :class:`~services.robot.base.Robot` interface.

    Args:
        config: A :class:`UnitreeConfig`; keyword overrides are applied on top of it.

    Raises:
        DDSUnavailableError: CycloneDDS is not installed (the message says how to install it).
    """

    def __init__(self, config: UnitreeConfig | None = None, **overrides: Any):
        cfg = config or UnitreeConfig()
        if overrides:
            cfg = UnitreeConfig(**{**cfg.__dict__, **overrides})
        self.config = cfg
        self._dds = _dds()
        self._idl = self._dds["idl"]
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._participant: Any = None
        self._domain: Any = None
        self._writer: Any = None
        self._latest: Any = None  # newest LowState_
        self._latest_mono = 0.0  # time.monotonic() when it arrived
        self._latest_wall_ns = 0
        self._states_received = 0
        self._commands_sent = 0
        self._seq = 0
        self._released_mode = ""
        self._estimator = BaseEstimator()
        self._cmd = self._idl.default_lowcmd()
        self._grippers: GripperPoller | None = None

    # ---------------------------------------------------------------- lifecycle
    @property
    def is_connected(self) -> bool:
        return self._writer is not None

    def connect(self) -> None:
        if self._writer is not None:
            return
        self._estimator.reset()
        dds, cfg = self._dds, self.config
        try:
            # Grippers first: a missing one fails connect before the motion service is released.
            if cfg.left_gripper or cfg.right_gripper:
                poller = GripperPoller(
                    make_grippers([cfg.left_gripper, cfg.right_gripper]),
                    max_age_s=cfg.gripper_max_age_s,
                )
                poller.start()
                self._grippers = poller
            if cfg.network_interface:
                self._domain = dds["Domain"](
                    cfg.domain_id, _INTERFACE_XML.format(name=cfg.network_interface)
                )
            self._participant = dds["DomainParticipant"](cfg.domain_id)
            if cfg.release_motion_service:
                self._release_motion_service()
            self._start_state_reader()
            self._wait_first_state()
            self._open_command_writer()
        except BaseException:
            self.disconnect()
            raise

    def disconnect(self) -> None:
        if self._grippers is not None:
            self._grippers.stop()
            self._grippers = None
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None
        with self._lock:
            self._writer = None
        if self._participant is not None:
            # dds_delete of the participant deletes its readers, writers and topics too.
            self._participant.__del__()
            self._participant = None
        self._domain = None
        with self._lock:
            self._latest = None

    def _open_command_writer(self) -> None:
        """The LowCmd writer, once the robot's reader has matched it (else the first commands
        vanish)."""
        dds, cfg = self._dds, self.config
        matched = threading.Event()

        def on_matched(_writer: Any, status: Any) -> None:
            if status.current_count > 0:
                matched.set()

        topic = dds["Topic"](self._participant, cfg.lowcmd_topic, self._idl.LowCmd_)
        writer = dds["DataWriter"](
            self._participant, topic, listener=dds["Listener"](on_publication_matched=on_matched)
        )
        if not matched.wait(cfg.connect_timeout_s):
            raise UnitreeLinkError(
                f"nothing subscribes to {cfg.lowcmd_topic!r} (domain {cfg.domain_id}) within "
                f"{cfg.connect_timeout_s:.1f} s although LowState arrives"
            )
        with self._lock:
            self._writer = writer

    def _release_motion_service(self) -> None:
        cfg = self.config
        client = _MotionSwitcherClient(self._dds, self._participant, cfg.rpc_timeout_s)
        name = client.check_mode()
        self._released_mode = name
        attempts = 0
        while name:
            if attempts >= cfg.release_attempts:
                raise MotionServiceError(
                    f"built-in motion service still in mode {name!r} after {attempts} ReleaseMode"
                    " calls; put the G1 in damping mode with the remote and retry"
                )
            client.release_mode()
            attempts += 1
            time.sleep(cfg.release_wait_s)
            name = client.check_mode()

    def _start_state_reader(self) -> None:
        dds, cfg = self._dds, self.config
        Policy = dds["Policy"]
        topic = dds["Topic"](self._participant, cfg.lowstate_topic, self._idl.LowState_)
        reader = dds["DataReader"](
            self._participant, topic, qos=dds["Qos"](Policy.History.KeepLast(1))
        )
        self._stop.clear()
        self._thread = threading.Thread(
            target=self._read_states, args=(reader,), name="unitree-lowstate", daemon=True
        )
        self._thread.start()

    def _read_states(self, reader: Any) -> None:
        """Take LowStates as they arrive; under load, newer samples overwrite older ones."""
        dds = self._dds
        cond = dds["ReadCondition"](
            reader, dds["SampleState"].Any | dds["ViewState"].Any | dds["InstanceState"].Alive
        )
        waitset = dds["WaitSet"](self._participant)
        waitset.attach(cond)
        LowState_ = self._idl.LowState_
        while not self._stop.is_set():
            waitset.wait(dds["duration"](milliseconds=100))
            samples = reader.take(N=4)
            valid = [s for s in samples if isinstance(s, LowState_)]
            if valid:
                with self._lock:
                    self._latest = valid[-1]
                    self._latest_mono = time.monotonic()
                    self._latest_wall_ns = now_ns()
                    self._states_received += len(valid)
        waitset.detach(cond)

    def _wait_first_state(self) -> None:
        deadline = time.monotonic() + self.config.connect_timeout_s
        while time.monotonic() < deadline:
            with self._lock:
                if self._latest is not None:
                    return
            time.sleep(0.005)
        raise UnitreeLinkError(
            f"no LowState on {self.config.lowstate_topic!r} (domain {self.config.domain_id}) within"
            f" {self.config.connect_timeout_s:.1f} s; is the G1 on and network_interface the one"
            " facing it?"
        )

    def _fresh_state(self) -> tuple[Any, int]:
        """The newest LowState and its arrival wall time, or StaleError."""
        if self._participant is None:
            raise ConfigError("the unitree robot is not connected; call connect() first")
        with self._lock:
            latest, mono, wall = self._latest, self._latest_mono, self._latest_wall_ns
        age = time.monotonic() - mono if latest is not None else float("inf")
        if age > self.config.max_state_age_s:
            raise StaleError("unitree LowState", age, self.config.max_state_age_s)
        return latest, wall

    # ---------------------------------------------------------------- robot interface
    def read_state(self) -> RobotState:
        """The newest LowState as a RobotState. Raises StaleError when it is too old."""
        low, wall_ns = self._fresh_state()
        motors = low.motor_state[:NUM_JOINTS]
        imu = low.imu_state
        quat = np.asarray(imu.quaternion, dtype=float)  # (w, x, y, z), as our interfaces
        norm = float(np.linalg.norm(quat))
        if not 0.5 < norm < 1.5:
            raise QuaternionError(
                f"unitree LowState IMU quaternion {quat.tolist()} is not a rotation"
            )
        self._seq += 1
        grip = None
        if self._grippers is not None:
            reading = self._grippers.latest(now_ns())
            grip = reading.width_m if reading.valid.all() else None
        state = RobotState(
            stamp_ns=wall_ns,
            seq=self._seq,
            source="unitree",
            q=np.array([m.q for m in motors], dtype=float),
            dq=np.array([m.dq for m in motors], dtype=float),
            tau=np.array([m.tau_est for m in motors], dtype=float),
            imu_quat=quat / norm,
            imu_gyro=np.asarray(imu.gyroscope, dtype=float),
            imu_acc=np.asarray(imu.accelerometer, dtype=float),
            gripper_width_m=grip,
        )
        return self._estimator.fill(state, wall_ns * 1e-9)

    def send_command(self, cmd: JointCommand) -> None:
        """Write one LowCmd with the PD targets of ``cmd``.

        Raises:
            StaleError: the newest LowState is too old; nothing is sent.
            ShapeError, NonFiniteError: bad command; nothing is sent.
        """
        q = np.asarray(cmd.q_des, dtype=float)
        kp = np.asarray(cmd.kp, dtype=float)
        kd = np.asarray(cmd.kd, dtype=float)
        for name, arr in (("q_des", q), ("kp", kp), ("kd", kd)):
            if arr.shape != (NUM_JOINTS,):
                raise ShapeError(
                    f"JointCommand.{name} has shape {arr.shape}, expected ({NUM_JOINTS},)"
                )
            if not np.all(np.isfinite(arr)):
                raise NonFiniteError(f"JointCommand.{name} holds NaN or inf; not sent to the G1")
        if np.any(kp < 0) or np.any(kd < 0):
            raise ShapeError("JointCommand gains must be non-negative; not sent to the G1")
        low, _ = self._fresh_state()
        with self._lock:
            if self._writer is None:
                raise ConfigError("the unitree robot is not connected; call connect() first")
            msg = self._cmd
            msg.mode_pr = self.config.mode_pr
            msg.mode_machine = int(low.mode_machine)
            for i, m in enumerate(msg.motor_cmd):
                if i < NUM_JOINTS:
                    m.mode, m.q, m.dq, m.tau, m.kp, m.kd = (
                        MOTOR_ENABLE,
                        float(q[i]),
                        0.0,
                        0.0,
                        float(kp[i]),
                        float(kd[i]),
                    )
                else:
                    m.mode, m.q, m.dq, m.tau, m.kp, m.kd = 0, 0.0, 0.0, 0.0, 0.0, 0.0
                m.reserve = 0
            msg.reserve = [0, 0, 0, 0]
            msg.crc = self._idl.lowcmd_crc(msg)
            self._writer.write(msg)
            self._commands_sent += 1

    def command_grippers(self, width_m: np.ndarray) -> None:
        """Goal openings (left, right) [m], clipped to each calibrated stroke, applied by the
        gripper thread on its next cycle.

        Raises:
            GripperDriverError: no grippers are configured, or one is not valid now (its
                last read failed: the message says why); nothing is moved.
            ShapeError, NonFiniteError: not two finite widths; nothing is moved.
        """
        poller = self._grippers
        if poller is None:
            raise GripperDriverError(
                "the unitree backend has no grippers: set left_gripper and right_gripper to "
                "calibration files (python -m common.gripper_driver calibrate)"
            )
        reading = poller.latest(now_ns())
        if not reading.valid.all():
            bad = [s for s, v in zip(("left", "right"), reading.valid, strict=True) if not v]
            raise GripperDriverError(
                f"gripper(s) {bad} not valid ({poller.last_error or 'no reading yet'}); "
                "goal not applied"
            )
        poller.set_goals(width_m)

    # ---------------------------------------------------------------- introspection
    @property
    def released_mode(self) -> str:
        """The built-in mode found active at connect ("" if none was)."""
        return self._released_mode

    def stats(self) -> dict[str, Any]:
        """Counters for the bridge's heartbeat."""
        with self._lock:
            age = time.monotonic() - self._latest_mono if self._latest is not None else None
            return {
                "lowstates": self._states_received,
                "lowcmds": self._commands_sent,
                "lowstate_age_ms": None if age is None else round(age * 1e3, 2),
                "mode_machine": None if self._latest is None else int(self._latest.mode_machine),
                **(
                    {}
                    if self._grippers is None
                    else {"gripper_errors": dict(self._grippers.errors)}
                ),
            }
