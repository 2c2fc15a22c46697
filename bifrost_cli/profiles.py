"""The one table of deployable programs and the profiles that combine them.

A :class:`Program` is one supervisord program: the module it runs (``python -m``), the
config dataclass its arguments map onto (tests parse every rendered command line with
tyro against that dataclass, so one name means one thing in code and in deploy files),
and its arguments. Arguments may name settings as ``{NAME}``; they render to
supervisord's ``%(ENV_BIFROST_NAME)s`` expansions, and ``bifrost up`` puts the values in
supervisord's environment. A :class:`Profile` picks programs and default settings.

``deploy/supervisor/<profile>.conf`` are renderings of this table (``bifrost render``
rewrites them; a test checks they are current). ``bifrost up`` renders the same text
into the run directory and starts supervisord on it.
"""

from __future__ import annotations

import re
import shlex
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import TypeVar

from common.errors import ConfigError

__all__ = [
    "PROFILES",
    "PROGRAMS",
    "SECURE_SETTINGS",
    "SETTINGS",
    "Profile",
    "Program",
    "get_profile",
    "render_supervisor",
]

_Entry = TypeVar("_Entry", "Program", "Profile")


def _by_name(*entries: _Entry) -> dict[str, _Entry]:
    """``{entry.name: entry}`` for each entry, in order."""
    return {entry.name: entry for entry in entries}


@dataclass(frozen=True)
class Program:
    """One supervised process.

    Attributes:
        name: Program name; for bus services also the liveliness/heartbeat service name.
        module: Run as ``python -m <module>``.
        config: ``module:Class`` of the frozen config dataclass the arguments map onto
            (None for argparse programs such as the router).
        args: Command-line arguments; ``{NAME}`` is a setting.
        bus: Takes the common ``--bus.*`` arguments (client of the profile's router).
        priority: supervisord start order (lower first) and reverse stop order.
        startsecs: Seconds a process must stay up to count as started [s].
        identity: Its identity on a secured bus (``deploy/make_certs.sh``); "" is its name.
        dry_run: Takes ``--dry-run``: lists the devices it would open, opening and releasing
            each, and exits 1 if any is missing (``bifrost up PROFILE --dry-run``).
    """

    name: str
    module: str
    config: str | None
    args: tuple[str, ...] = ()
    bus: bool = True
    priority: int = 100
    startsecs: int = 2
    identity: str = ""
    dry_run: bool = False

    @property
    def zenoh(self) -> str:
        """The setting naming its Zenoh client profile (bus programs): ``ZENOH_<NAME>``."""
        return f"ZENOH_{self.name.upper()}"

    @property
    def secure_identity(self) -> str:
        return self.identity or self.name

    def argv(self) -> tuple[str, ...]:
        common = (
            (
                "--bus.robot-id",
                "{ROBOT_ID}",
                "--bus.connect",
                "{CONNECT}",
                "--bus.config-file",
                "{" + self.zenoh + "}",
            )
            if self.bus
            else ()
        )
        return common + self.args


PROGRAMS: dict[str, Program] = _by_name(
    # SCHED_FIFO priorities of the control path (controller > robot bridge > router > SKR): on a
    # loaded 2-core host the 50 Hz tick misses its 2 ms jitter budget without them
    # (benchmarks/controller_timing.py). Without the privilege a service warns and runs
    # normally.
    Program(
        "router",
        "common.router",
        None,
        ("--listen", "{LISTEN}", "--config", "{ZENOH_ROUTER}", "--rt-priority", "40"),
        bus=False,
        priority=10,
        startsecs=1,
    ),
    Program(
        "robot",
        "services.robot",
        "services.robot.service:RobotServiceConfig",
        ("--rt-priority", "45"),
        priority=20,
    ),
    # The robot's wrist cameras (simulated or real); the robot's identity on a secured bus.
    Program(
        "cameras",
        "services.robot.cameras",
        "services.robot.cameras.service:CamerasConfig",
        priority=25,
        identity="robot",
    ),
    Program(
        "controller",
        "services.controller",
        "services.controller.config:ControllerConfig",
        ("--rt-priority", "50"),
        priority=30,
    ),
    Program(
        "retarget",
        "services.retarget",
        "services.retarget.service:RetargetConfig",
        ("--rt-priority", "30", "--mode", "{RETARGET_MODE}"),
        priority=40,
    ),
    Program(
        "capture",
        "services.capture",
        "services.capture.service:CaptureConfig",
        priority=50,
        dry_run=True,
    ),
    Program(
        "recorder",
        "services.recorder",
        "services.recorder.service:RecorderConfig",
        ("--out-dir", "{RECORDINGS}", "{RECORDER_AUTOSTART}"),
        priority=60,
    ),
    Program(
        "policy",
        "services.policy",
        "services.policy.config:ServiceConfig",
        ("--checkpoint", "{POLICY_CHECKPOINT}"),
        priority=70,
    ),
    Program(
        "viewer",
        "services.capture.viewer",
        "services.capture.viewer:ViewerConfig",
        ("--host", "{VIEWER_HOST}", "--port", "{VIEWER_PORT}"),
        priority=80,
    ),
    Program(
        "status",
        "services.status",
        "services.status.config:StatusConfig",
        (
            "--host",
            "{STATUS_HOST}",
            "--port",
            "{STATUS_PORT}",
            "--uds",
            "{RUN_DIR}/status.sock",
            "--supervisor-url",
            "unix://{RUN_DIR}/supervisor.sock",
        ),
        priority=90,
    ),
)


#: Settings every profile provides (name → default). ``ROOT``, ``PYTHON`` and ``RUN_DIR``
#: are filled by ``bifrost up``; profiles override the others; the command line wins.
#: Each bus program reads its Zenoh client profile from its own ``ZENOH_<NAME>`` setting
#: (:attr:`Program.zenoh`); empty, it is ``ZENOH_CLIENT`` (one file for every service).
SETTINGS: dict[str, str] = {
    "ROOT": "",
    "PYTHON": "",
    "RUN_DIR": "",
    "ROBOT_ID": "g1",
    "LISTEN": "tcp/127.0.0.1:7447",
    "CONNECT": "tcp/127.0.0.1:7447",
    "ZENOH_ROUTER": "deploy/zenoh/single_host_router.json5",
    "ZENOH_CLIENT": "deploy/zenoh/single_host_client.json5",
    **{p.zenoh: "" for p in PROGRAMS.values() if p.bus},
    "STATUS_HOST": "127.0.0.1",
    "STATUS_PORT": "8080",
    # The operator view (services.capture.viewer) in a browser.
    "VIEWER_HOST": "127.0.0.1",
    "VIEWER_PORT": "8090",
    "RECORDINGS": "recordings",
    "RECORDER_AUTOSTART": "--no-autostart",
    # The NIC facing the G1 (robot profile, ``--robot.network-interface``); None leaves the
    # choice to CYCLONEDDS_URI / CycloneDDS's defaults.
    "NETWORK_INTERFACE": "None",
    "POLICY_CHECKPOINT": "runs/policy/last.pt",
    # The retarget service's mode: collection (human keypoints in) or deployment (the
    # policy's chunks in).
    "RETARGET_MODE": "collection",
    # The gripper servos' calibration files (``python -m common.gripper_driver calibrate``):
    # the handheld grippers' in ``collect``, the robot's in ``robot`` ("": none there).
    "LEFT_GRIPPER": "",
    "RIGHT_GRIPPER": "",
    # The wrist cameras (device index, file or URL) and their calibrated latency [s]: the
    # handheld ones in ``collect``, the robot's in ``robot``.
    "LEFT_CAMERA": "0",
    "RIGHT_CAMERA": "1",
    "CAMERA_LATENCY_S": "0.0",
}

#: Settings of ``bifrost up --secure``: TLS + user/password + ACL with the secrets of
#: ``deploy/make_certs.sh`` (the router's certificate must name the CONNECT host). Every bus
#: program connects as its own identity (``deploy/certs/client_<name>.json5``), which the
#: router's ACL lets publish only its own keys; ``ZENOH_CLIENT`` is the operator's.
SECURE_SETTINGS: dict[str, str] = {
    "LISTEN": "tls/127.0.0.1:7447",
    "CONNECT": "tls/localhost:7447",
    "ZENOH_ROUTER": "deploy/zenoh/secure_router.json5",
    "ZENOH_CLIENT": "deploy/certs/client_operator.json5",
    **{
        p.zenoh: f"deploy/certs/client_{p.secure_identity}.json5"
        for p in PROGRAMS.values()
        if p.bus
    },
}


@dataclass(frozen=True)
class Profile:
    """A deployment: which programs run on this host, and setting defaults.

    Attributes:
        name: Profile name (``bifrost up <name>``).
        description: One line for ``--help`` and the config header.
        programs: Program names from :data:`PROGRAMS`.
        settings: Overrides of :data:`SETTINGS`.
        required: Settings the user must give (no sensible default).
        args: Extra arguments per program in this profile (program name → args), on top
            of the program's own; they map onto the same config dataclass.
    """

    name: str
    description: str
    programs: tuple[str, ...]
    settings: dict[str, str] = field(default_factory=dict)
    required: tuple[str, ...] = ()
    args: dict[str, tuple[str, ...]] = field(default_factory=dict)

    def bus_services(self) -> tuple[str, ...]:
        """Programs that hold a liveliness token (what the status service expects)."""
        return tuple(p for p in self.programs if PROGRAMS[p].bus and p != "status")

    def resolved(self, overrides: Mapping[str, str | None] | None = None) -> dict[str, str]:
        values = {
            **SETTINGS,
            **self.settings,
            **{k: v for k, v in (overrides or {}).items() if v is not None},
        }
        for program in PROGRAMS.values():
            if program.bus and not values[program.zenoh]:
                values[program.zenoh] = values["ZENOH_CLIENT"]
        missing = [k for k in self.required if not values.get(k)]
        if missing:
            raise ConfigError(
                f"profile {self.name!r} needs {', '.join(missing)}: "
                + ", ".join(f"--{k.lower().replace('_', '-')}" for k in missing)
            )
        return values


PROFILES: dict[str, Profile] = _by_name(
    Profile(
        "sim",
        "everything on one host with the MuJoCo G1 and the simulated demonstrator",
        (
            "router",
            "capture",
            "retarget",
            "robot",
            "controller",
            "recorder",
            "viewer",
            "status",
        ),
        # λ_leg is the operator's calibration (paper: leg-length difference to the G1): the
        # simulated operator's pelvis stands at 0.95 m, the G1's at ~0.75 m (TWIST2's default).
        args={
            "robot": ("robot:mujoco",),
            "capture": ("source:sim",),
            "retarget": ("retargeter:skr", "--retargeter.leg-scale", "0.82"),
        },
    ),
    Profile(
        "sim-deploy",
        "the policy driving the MuJoCo G1 on one host: sim, its wrist cameras, policy, SKR"
        " in deployment mode, controller",
        ("router", "robot", "cameras", "policy", "retarget", "controller", "status"),
        settings={"RETARGET_MODE": "deployment"},
        args={"robot": ("robot:mujoco",), "cameras": ("camera:sim",)},
    ),
    Profile(
        "collect",
        "a real collection: PICO, gripper servos and wrist cameras, SKR, viewer, recorder",
        ("router", "capture", "retarget", "recorder", "viewer", "status"),
        args={
            "capture": (
                "source:rig",
                "--source.gripper.left",
                "{LEFT_GRIPPER}",
                "--source.gripper.right",
                "{RIGHT_GRIPPER}",
                "--source.camera.left",
                "{LEFT_CAMERA}",
                "--source.camera.right",
                "{RIGHT_CAMERA}",
                "--source.camera.latency-s",
                "{CAMERA_LATENCY_S}",
            ),
        },
    ),
    # ``bifrost up robot --mode deployment`` with ``bifrost up gpu`` on the GPU host closes
    # the loop: cameras → policy → chunks → SKR → controller → robot.
    Profile(
        "robot",
        "router, wrist cameras, SKR (collection or deployment mode), 50 Hz controller,"
        " recorder and status next to a real G1",
        ("router", "retarget", "robot", "cameras", "controller", "recorder", "status"),
        settings={
            "LISTEN": "tcp/0.0.0.0:7447",
            "ZENOH_ROUTER": "deploy/zenoh/multi_host_router.json5",
            "ZENOH_CLIENT": "deploy/zenoh/multi_host_client.json5",
        },
        args={
            "robot": (
                "robot:unitree",
                "--robot.network-interface",
                "{NETWORK_INTERFACE}",
                "--robot.left-gripper",
                "{LEFT_GRIPPER}",
                "--robot.right-gripper",
                "{RIGHT_GRIPPER}",
            ),
            "cameras": (
                "camera:opencv",
                "--camera.left",
                "{LEFT_CAMERA}",
                "--camera.right",
                "{RIGHT_CAMERA}",
                "--camera.latency-s",
                "{CAMERA_LATENCY_S}",
            ),
        },
    ),
    Profile(
        "gpu",
        "the diffusion policy on a GPU host, a client of the robot's router",
        ("policy",),
        settings={"CONNECT": "", "ZENOH_CLIENT": "deploy/zenoh/multi_host_client.json5"},
        required=("CONNECT",),
    ),
)


def get_profile(name: str) -> Profile:
    try:
        return PROFILES[name]
    except KeyError:
        raise ConfigError(
            f"profile {name!r} does not exist; profiles: {', '.join(PROFILES)}"
        ) from None


_SETTING = re.compile(r"\{([A-Z_]+)\}")


def expand(text: str, values: dict[str, str] | None = None) -> str:
    """``{NAME}`` → the value (when given) or supervisord's ``%(ENV_BIFROST_NAME)s``."""

    def sub(m: re.Match) -> str:
        name = m.group(1)
        if name not in SETTINGS:
            raise ConfigError(f"setting {name!r} is unknown; settings: {', '.join(SETTINGS)}")
        return values[name] if values is not None else f"%(ENV_BIFROST_{name})s"

    return _SETTING.sub(sub, text)


def program_argv(profile: Profile, name: str, values: dict[str, str] | None = None) -> list[str]:
    """The argv of ``name`` in ``profile`` after ``python -m module`` (settings expanded)."""
    program = PROGRAMS[name]
    argv = [expand(a, values) for a in (*program.argv(), *profile.args.get(name, ()))]
    if name == "status":
        argv += ["--expected", *profile.bus_services()]
    return argv


def render_supervisor(profile: Profile) -> str:
    """supervisord.conf text for a profile; paths and values come from ``BIFROST_*`` env."""
    env = expand
    lines = [
        f"; bifrost profile {profile.name!r}: {profile.description}.",
        "; Generated from bifrost_cli/profiles.py by `bifrost render`; do not edit by hand.",
        "; Start it with `bifrost up " + profile.name + "`, which sets the BIFROST_* environment",
        "; (run dir, python, robot id, endpoints, Zenoh profiles) this file expands.",
        "",
        "[unix_http_server]",
        f"file={env('{RUN_DIR}')}/supervisor.sock",
        "chmod=0700",
        "",
        "[supervisord]",
        f"logfile={env('{RUN_DIR}')}/logs/supervisord.log",
        "logfile_maxbytes=10MB",
        "logfile_backups=3",
        f"pidfile={env('{RUN_DIR}')}/supervisord.pid",
        f"childlogdir={env('{RUN_DIR}')}/logs",
        f"directory={env('{ROOT}')}",
        f"identifier=bifrost-{profile.name}",
        "",
        "[rpcinterface:supervisor]",
        "supervisor.rpcinterface_factory = supervisor.rpcinterface:make_main_rpcinterface",
        "",
        "[supervisorctl]",
        f"serverurl=unix://{env('{RUN_DIR}')}/supervisor.sock",
    ]
    for name in sorted(profile.programs, key=lambda n: PROGRAMS[n].priority):
        program = PROGRAMS[name]
        # Quoted: a setting may be empty ("" grippers) or hold spaces, and stays one argument
        # (supervisord expands %(ENV_...)s, then splits the line with shlex).
        argv = [env("{PYTHON}"), "-m", program.module, *program_argv(profile, name)]
        command = " ".join(shlex.quote(a) for a in argv)
        lines += [
            "",
            f"[program:{name}]",
            f"command={command}",
            f"directory={env('{ROOT}')}",
            f"priority={program.priority}",
            "autostart=true",
            "autorestart=true",
            # supervisord waits 1 s longer before each retry of a failing start: the backoff.
            f"startsecs={program.startsecs}",
            "startretries=8",
            "stopsignal=INT",
            "stopwaitsecs=10",
            "stopasgroup=true",
            "killasgroup=true",
            "redirect_stderr=true",
            f"stdout_logfile={env('{RUN_DIR}')}/logs/{name}.log",
            "stdout_logfile_maxbytes=20MB",
            "stdout_logfile_backups=3",
            'environment=PYTHONUNBUFFERED="1"',
        ]
    return "\n".join(lines) + "\n"
