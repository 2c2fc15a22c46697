"""The ``bifrost`` command: run profiles under supervisord and talk to the status service.

bifrost up PROFILE             start a profile (supervisord, a log per service); --dry-run
                               lists what it would start and checks its devices
bifrost down                   stop it
bifrost status                 table from the REST status endpoint
bifrost logs SERVICE           a service's log
bifrost record start|stop      recording episodes (through the status service)
bifrost estop / rearm          latch / clear the robot bridge's e-stop over the bus
bifrost replay FILE ...        replay an mcap recording onto the bus
bifrost export ...             mcap recordings → the policy's training store
bifrost render                 rewrite deploy/supervisor/*.conf from the profile table
"""

from __future__ import annotations

import dataclasses
import http.client
import importlib.util
import json
import os
import socket
import subprocess
import sys
import threading
import time
import urllib.error
import urllib.parse
import urllib.request
from collections.abc import Callable
from pathlib import Path
from typing import Literal

import tyro

from bifrost_cli.profiles import PROFILES, PROGRAMS, SECURE_SETTINGS, render_supervisor
from bifrost_cli.supervisor import (
    RunDir,
    SupervisorError,
    repo_root,
)
from bifrost_cli.supervisor import (
    down as sup_down,
)
from bifrost_cli.supervisor import (
    dry_run as sup_dry_run,
)
from bifrost_cli.supervisor import (
    up as sup_up,
)
from common.bus import BusConfig, ErrorCounter, Publisher, Subscriber, open_session
from common.errors import BifrostError
from common.messages import Heartbeat, SafetyCommand, now_ns
from common.realtime import Ticker
from common.recording import STOP_TIMEOUT_S
from common.topics import HEARTBEAT, SAFETY

__all__ = ["main"]

Positional = tyro.conf.Positional
ProfileName = Literal["sim", "sim-deploy", "collect", "robot", "gpu"]


class _UnixConnection(http.client.HTTPConnection):
    def __init__(self, path: str, timeout: float):
        super().__init__("localhost", timeout=timeout)
        self._path = path

    def connect(self) -> None:
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        self.sock.settimeout(self.timeout)
        self.sock.connect(self._path)


def _http(
    method: str, url: str, token: str | None = None, timeout_s: float = 10.0
) -> tuple[int, dict]:
    """JSON over HTTP from ``url`` (``http://host:port/path``, ``unix:///sock`` + ``/path``)."""
    headers = {"Authorization": f"Bearer {token}"} if token else {}
    if url.startswith("unix://"):
        sock_path, _, rest = url[len("unix://") :].partition(".sock")
        conn = _UnixConnection(sock_path + ".sock", timeout_s)
        try:
            conn.request(method, rest or "/", headers=headers)
            resp = conn.getresponse()
            raw = resp.read()
            try:
                return resp.status, json.loads(raw)
            except ValueError:
                return resp.status, {"detail": raw.decode(errors="replace")}
        finally:
            conn.close()
    req = urllib.request.Request(url, method=method, headers=headers)
    try:
        with urllib.request.urlopen(req, timeout=timeout_s) as resp:
            return resp.status, json.loads(resp.read())
    except urllib.error.HTTPError as err:
        try:
            return err.code, json.loads(err.read())
        except ValueError:
            return err.code, {"detail": str(err)}


def fetch_json(url: str, path: str = "/status", timeout_s: float = 5.0) -> dict:
    """``GET <url><path>`` of the status service; raises BifrostError naming the URL when nothing
    answers."""
    try:
        code, body = _http("GET", f"{url}{path}", timeout_s=timeout_s)
    except OSError as err:
        raise BifrostError(
            f"no status service at {url} ({err}); is a profile up (`bifrost up`)?"
        ) from None
    if code != 200:
        raise BifrostError(f"{url}{path} answered {code}: {body}")
    return body


def fetch_status(url: str, timeout_s: float = 5.0) -> dict:
    """``GET <url>/status`` (``url``: http://host:port or unix:///path/status.sock)."""
    return fetch_json(url, "/status", timeout_s)


def format_status(body: dict) -> str:
    """The status document as a fixed-width table, the robot's safety line and the verdict."""
    rows = [("SERVICE", "UP", "STATE", "HB AGE", "SUPERVISOR", "RATES [Hz]", "ERRORS", "WHY")]
    for name, s in body["services"].items():
        rates = " ".join(f"{k}={v:.0f}" for k, v in list(s["rates_hz"].items())[:3])
        errors = sum(s["errors"].values()) if s["errors"] else 0
        age = "-" if s["heartbeat_age_s"] is None else f"{s['heartbeat_age_s']:.2f}s"
        sup = (s["supervisor"] or {}).get("state", "-")
        rows.append(
            (
                name,
                "up" if s["up"] else "DOWN",
                s["state"] or "-",
                age,
                sup,
                rates or "-",
                str(errors),
                "; ".join(s["why"])[:90] or "ok",
            )
        )
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]) - 1)]
    lines = [
        "  ".join(c.ljust(w) for c, w in zip(r[:-1], widths, strict=True)) + "  " + r[-1]
        for r in rows
    ]
    robot = body.get("robot") or {}
    why = list(robot.get("why", []))
    if robot:
        guard = robot["guard"]
        recent = ", ".join(f"{k}={v}" for k, v in sorted(guard["recent_by_reason"].items()))
        lines.append(
            f"safety: controller {robot['controller_state'] or '-'}, e-stop"
            f" {'LATCHED (' + ', '.join(robot['estop_by']) + ')' if robot['estop'] else 'clear'},"
            f" standby {'DRIVING' if robot['standby'] else 'idle'}, bridge damping"
            f" {'ON' if robot['damping'] else 'off'}, guard rejected {guard['rejected']}"
            f" ({guard['recent_rejected']} in the last {guard['window_s']:g} s"
            + (f": {recent}" if recent else "")
            + f"), clamped {guard['clamped']}"
            + "".join(f"; {note}" for note in robot["notes"])
        )
        for k in robot["control_keys"].values():
            if k["second_publisher"]:
                lines.append(f"  {k['why']}")
    bad = [
        name
        for name, s in body["services"].items()
        if not s["ok"] and (set(s["why"]) - set(why) or not s["why"])
    ]
    if bad:  # services failing for their own reasons, not (only) the robot's
        why.append(f"not ok: {', '.join(bad)}")
    verdict = "all ok" if body["ok"] else f"NOT ok ({'; '.join(why)})" if why else "NOT ok"
    lines.append(f"robot {body['robot_id']}: {verdict}")
    return "\n".join(lines)


def wait_ok(url: str, timeout_s: float) -> dict | None:
    """Poll ``/status`` until every service is ok; returns the last document (None if none
    answered)."""
    deadline = time.monotonic() + timeout_s
    body = None
    while time.monotonic() < deadline:
        try:
            body = fetch_status(url, timeout_s=2.0)
            if body["ok"]:
                return body
        except BifrostError:
            pass
        time.sleep(0.5)
    return body


def up(
    profile: Positional[ProfileName] = "sim",
    run_dir: str = "run",
    robot_id: str | None = None,
    connect: str | None = None,
    listen: str | None = None,
    status_port: int | None = None,
    zenoh_client: str | None = None,
    zenoh_router: str | None = None,
    zenoh_controller: str | None = None,
    network_interface: str | None = None,
    policy_checkpoint: str | None = None,
    mode: Literal["collection", "deployment"] | None = None,
    left_gripper: str | None = None,
    right_gripper: str | None = None,
    left_camera: str | None = None,
    right_camera: str | None = None,
    camera_latency_s: float | None = None,
    secure: bool = False,
    record: bool = False,
    wait_s: float = 0.0,
    foreground: bool = False,
    dry_run: bool = False,
) -> None:
    """Start a profile under supervisord (restarts with backoff, a log per service).

    Args:
        profile: sim (all on one host, MuJoCo G1, simulated demonstrator), sim-deploy (the
            policy driving the MuJoCo G1 on one host), collect (a real collection: PICO,
            gripper servos, wrist cameras), robot (next to a real G1), gpu (policy host).
        run_dir: Run directory: supervisord socket, pidfile, logs, control token.
        robot_id: The robot's key prefix (default g1).
        connect: Router endpoint the services connect to (gpu: the robot's router, e.g.
            tcp/10.0.0.2:7447).
        listen: Endpoint the router listens on.
        status_port: HTTP port of the status service.
        zenoh_client: Zenoh JSON5 profile of the services (deploy/zenoh/*.json5).
        zenoh_router: Zenoh JSON5 profile of the router.
        zenoh_controller: Zenoh JSON5 profile of the controller (its own identity when secured).
        secure: Secured bus: TLS, user/password, ACL (secrets from deploy/make_certs.sh).
        network_interface: The NIC facing the G1 (robot profile), e.g. enp3s0.
        policy_checkpoint: The policy's trained checkpoint (gpu, sim-deploy).
        mode: The retarget service's mode: collection (keypoints in) or deployment (the
            policy's chunks in; `up robot --mode deployment` with `up gpu` closes the loop).
        left_gripper: Left gripper servo's calibration file (collect: the handheld gripper;
            robot: the robot's; `python -m common.gripper_driver calibrate`).
        right_gripper: Right gripper servo's calibration file, likewise.
        left_camera: Left wrist camera: device index, video file or URL (collect, robot).
        right_camera: Right wrist camera, likewise.
        camera_latency_s: The wrist cameras' calibrated latency [s].
        record: Let the recorder start an episode at launch.
        wait_s: Wait up to this long for every service to be ok and print the table [s].
        foreground: Keep supervisord in the foreground (Ctrl-C stops everything).
        dry_run: Start nothing: print each program's command line and run the device check
            of those that open devices (collect: the PICO service, each gripper servo, each
            camera); exit 1 if any device is missing.
    """
    given = {
        "ROBOT_ID": robot_id,
        "CONNECT": connect,
        "LISTEN": listen,
        "STATUS_PORT": None if status_port is None else str(status_port),
        "ZENOH_CLIENT": zenoh_client,
        "ZENOH_ROUTER": zenoh_router,
        "ZENOH_CONTROLLER": zenoh_controller,
        "NETWORK_INTERFACE": network_interface,
        "POLICY_CHECKPOINT": policy_checkpoint,
        "RECORDER_AUTOSTART": "--autostart" if record else None,
        "RETARGET_MODE": mode,
        "LEFT_GRIPPER": left_gripper,
        "RIGHT_GRIPPER": right_gripper,
        "LEFT_CAMERA": left_camera,
        "RIGHT_CAMERA": right_camera,
        "CAMERA_LATENCY_S": None if camera_latency_s is None else str(camera_latency_s),
    }
    overrides = {
        **(SECURE_SETTINGS if secure else {}),
        **{k: v for k, v in given.items() if v is not None},
    }
    if dry_run:
        raise SystemExit(0 if sup_dry_run(profile, run_dir, overrides) else 1)
    run = sup_up(profile, run_dir, foreground=foreground, overrides=overrides)
    print(f"bifrost {profile} up: supervisord {run.pid()} in {run.path}; logs in {run.logs}")
    if wait_s > 0 and "status" in PROFILES[profile].programs:
        body = wait_ok(run.status_url(), wait_s)
        if body is not None:
            print(format_status(body))
        if body is None or not body["ok"]:
            raise SystemExit(
                f"not every service was ok within {wait_s} s; `bifrost logs SERVICE` tells why"
            )


def down(run_dir: str = "run") -> None:
    """Stop every service and supervisord.

    Args:
        run_dir: Run directory given to `bifrost up`.
    """
    if sup_down(run_dir):
        print(f"bifrost in {Path(run_dir).resolve()} stopped")
    else:
        print(f"nothing runs in {Path(run_dir).resolve()}")


def status(url: str | None = None, run_dir: str = "run", json_out: bool = False) -> None:
    """Print the status table from the REST status service.

    Args:
        url: Base URL of the status service, http://host:port or unix:///path/status.sock
            (default: the run directory's status socket, else http://127.0.0.1:8080).
        run_dir: Run directory given to `bifrost up`.
        json_out: Print the raw JSON document instead of the table.
    """
    body = fetch_status(url or RunDir.at(run_dir).status_url())
    print(json.dumps(body, indent=1) if json_out else format_status(body))
    if not body["ok"]:
        raise SystemExit(1)


def logs(
    service: Positional[str], run_dir: str = "run", lines: int = 50, follow: bool = False
) -> None:
    """Show a service's log.

    Args:
        service: Program name (router, capture, retarget, robot, controller, recorder, policy,
            status, supervisord).
        run_dir: Run directory given to `bifrost up`.
        lines: Lines from the end to show.
        follow: Keep printing new lines (Ctrl-C stops).
    """
    run = RunDir.at(run_dir)
    path = run.log(service)
    if not path.exists():
        present = sorted(p.stem for p in run.logs.glob("*.log")) if run.logs.is_dir() else []
        raise SystemExit(
            f"no log for {service!r} in {run.logs}; logs there: {', '.join(present) or 'none'} "
            f"(programs: {', '.join(PROGRAMS)})"
        )
    with open(path, "rb") as f:
        tail = f.readlines()[-lines:] if lines > 0 else []
        sys.stdout.write(b"".join(tail).decode(errors="replace"))
        sys.stdout.flush()
        while follow:
            chunk = f.read()
            if chunk:
                sys.stdout.write(chunk.decode(errors="replace"))
                sys.stdout.flush()
            else:
                time.sleep(0.2)


def recording_command(
    action: str, run_dir: str = "run", url: str | None = None, task: str | None = None
) -> dict:
    """Send ``start``/``stop`` to the recorder through the status service; returns its reply.

    Raises:
        BifrostError: no status service answered, or the command was refused.
    """
    run = RunDir.at(run_dir)
    base = url or run.status_url()
    query = f"?task={urllib.parse.quote(task)}" if task else ""
    try:
        code, body = _http(  # longer than the status service waits for the recorder
            "POST",
            f"{base}/recording/{action}{query}",
            token=run.token(),
            timeout_s=STOP_TIMEOUT_S + 10,
        )
    except OSError as err:
        raise BifrostError(f"no status service at {base} ({err}); is a profile up?") from None
    if code != 200:
        raise BifrostError(f"recording {action} failed ({code}): {body.get('detail', body)}")
    return body["reply"]


def record(
    action: Positional[Literal["start", "stop"]],
    url: str | None = None,
    run_dir: str = "run",
    task: str | None = None,
) -> None:
    """Start or stop a recording episode through the status service (needs its control token).

    The token comes from $BIFROST_STATUS_TOKEN, else the run directory's ``token`` file
    that `bifrost up` wrote.

    Args:
        action: start or stop.
        url: Base URL of the status service (default: from the run directory).
        run_dir: Run directory given to `bifrost up`.
        task: Task name of the episode (start).
    """
    try:
        reply = recording_command(action, run_dir, url, task)
    except BifrostError as err:
        raise SystemExit(str(err)) from None
    print(json.dumps(reply))


def bus_from_run_dir(bus: BusConfig, run_dir: str) -> BusConfig:
    """``bus`` where given; the fields left at their defaults come from the run directory's
    settings (``ROBOT_ID``, ``CONNECT``, ``ZENOH_CLIENT`` of `bifrost up`), when it has them."""
    settings = RunDir.at(run_dir).settings()
    if not settings:
        return bus
    profile = settings.get("ZENOH_CLIENT") or None
    if profile and not Path(profile).is_absolute():
        profile = str(repo_root() / profile)
    base = BusConfig(
        robot_id=settings.get("ROBOT_ID") or BusConfig.robot_id,
        connect=(settings["CONNECT"],) if settings.get("CONNECT") else BusConfig.connect,
        config_file=profile if profile and Path(profile).is_file() else None,
    )
    default = BusConfig()
    given = {
        f.name: getattr(bus, f.name)
        for f in dataclasses.fields(bus)
        if getattr(bus, f.name) != getattr(default, f.name)
    }
    return dataclasses.replace(base, **given)


def safety_command(
    action: Literal["estop", "rearm"],
    bus: BusConfig,
    reason: str = "operator",
    timeout_s: float = 3.0,
    repeats: int = 3,
    repeat_period_s: float = 0.025,
    robot_service: str = "robot",
) -> dict:
    """Publish a :class:`~common.messages.SafetyCommand` and wait for the robot bridge to confirm
    it.

    The same command (one ``stamp_ns``) goes out ``repeats`` times, ``repeat_period_s`` [s]
    apart, on :data:`~common.topics.SAFETY` (reliable, real-time priority). Confirmation is
    a heartbeat of ``robot_service`` received after the first send whose ``info.estop`` is
    True (estop) or False (rearm). The session holds no liveliness token: a CLI is not a
    service of the stack.

    Returns:
        ``confirmed``, ``confirm_ms`` (first send → confirming heartbeat), ``sent``, ``heartbeats``
        (seen after the first send), ``estop`` and ``damping`` (the last one's flags),
        ``controller_state`` (last seen, None if no controller heartbeat came), ``key``.

    Raises:
        ConfigError: the bus cannot be reached.
    """
    want = action == "estop"
    session = open_session(bus)
    seen = {"n": 0, "estop": None, "damping": None, "controller": None}
    done = threading.Event()
    t_first = [float("inf")]
    confirm_ms: list[float | None] = [None]

    def on_beat(beat: Heartbeat) -> None:
        if time.monotonic() < t_first[0]:
            return
        if beat.service == "controller":
            seen["controller"] = beat.state
        if beat.service != robot_service:
            return
        seen["n"] += 1
        seen["estop"], seen["damping"] = beat.info.get("estop"), beat.info.get("damping")
        if seen["estop"] is want and not done.is_set():
            confirm_ms[0] = (time.monotonic() - t_first[0]) * 1e3
            done.set()

    try:
        beats = Subscriber(
            session,
            HEARTBEAT,
            HEARTBEAT.key(bus.robot_id, service="*"),
            ErrorCounter(),
            callback=on_beat,
            newest_only=True,
        )
        pub = Publisher(session, SAFETY, SAFETY.key(bus.robot_id), "bifrost-cli")
        msg = SafetyCommand(stamp_ns=now_ns(), action=action, reason=reason)
        t_first[0] = time.monotonic()
        ticker = Ticker(repeat_period_s, spin_s=0.0)
        for i in range(repeats):
            pub.put(msg)
            if i + 1 < repeats:
                ticker.wait()
        done.wait(timeout_s)
        beats.close()
        pub.close()
    finally:
        session.close()
    return {
        "confirmed": done.is_set(),
        "confirm_ms": confirm_ms[0],
        "sent": repeats,
        "heartbeats": seen["n"],
        "estop": seen["estop"],
        "damping": seen["damping"],
        "controller_state": seen["controller"],
        "key": SAFETY.key(bus.robot_id),
    }


def _safety(
    action: Literal["estop", "rearm"], bus: BusConfig, run_dir: str, reason: str, timeout_s: float
) -> None:
    cfg = bus_from_run_dir(bus, run_dir)
    out = safety_command(action, cfg, reason, timeout_s)
    what = "e-stop latched" if action == "estop" else "e-stop cleared"
    hb_key = HEARTBEAT.key(cfg.robot_id, service="robot")
    if not out["confirmed"]:
        if out["heartbeats"]:
            raise SystemExit(
                f"bifrost {action}: sent {out['sent']}x on {out['key']}, but the robot bridge did"
                f" not confirm within {timeout_s:g} s: its {out['heartbeats']} heartbeat(s) on"
                f" {hb_key} still say estop={out['estop']} (does this bridge handle safety"
                " commands?)"
            )
        raise SystemExit(
            f"bifrost {action}: sent {out['sent']}x on {out['key']}, but no robot bridge confirmed "
            f"within {timeout_s:g} s: no heartbeat on {hb_key} (is the stack up and reachable at "
            f"{', '.join(cfg.connect) or cfg.config_file}?)"
        )
    ctrl = f"; controller {out['controller_state']}" if out["controller_state"] else ""
    damping = {True: "; bridge damping", False: "; bridge not damping"}.get(out["damping"], "")
    print(
        f"robot {cfg.robot_id}: {what} (robot bridge confirmed after {out['confirm_ms']:.0f}"
        f" ms){damping}{ctrl}"
    )


def _safety_subcommand(
    action: Literal["estop", "rearm"], summary: str, verb: str
) -> Callable[..., None]:
    """The ``bifrost <action>`` subcommand (:func:`safety_command` from the command line):
    ``summary`` heads its help; it exits non-zero unless the robot bridge confirms ``verb``."""

    def command(
        bus: BusConfig = BusConfig(),
        run_dir: str = "run",
        reason: str = "operator",
        timeout_s: float = 3.0,
    ) -> None:
        _safety(action, bus, run_dir, reason, timeout_s)

    command.__name__ = command.__qualname__ = action
    command.__doc__ = f"""{summary}

    Exits non-zero unless the robot bridge's heartbeat confirms the {verb} within ``timeout_s``.

    Args:
        bus: How to reach the bus (fields left at their defaults come from the run directory's
            settings).
        run_dir: Run directory given to `bifrost up` (its bus settings are the defaults here).
        reason: Text for the logs and the status.
        timeout_s: How long to wait for the robot bridge's confirmation [s].
    """
    return command


estop = _safety_subcommand(
    "estop",
    "Latch the e-stop: the robot bridge damps, whatever the controller does; from any host on"
    " the bus.",
    "latch",
)
rearm = _safety_subcommand(
    "rearm", "Clear the e-stop; the controller ramps back in from the robot's pose.", "clear"
)


def render(out_dir: str | None = None, check: bool = False) -> None:
    """Rewrite deploy/supervisor/<profile>.conf from the profile table.

    Args:
        out_dir: Where to write (default deploy/supervisor in the checkout).
        check: Only check the files are current; exit 1 if not.
    """
    out = Path(out_dir) if out_dir else repo_root() / "deploy" / "supervisor"
    stale = []
    for name, profile in PROFILES.items():
        path, text = out / f"{name}.conf", render_supervisor(profile)
        if path.exists() and path.read_text() == text:
            continue
        stale.append(str(path))
        if not check:
            out.mkdir(parents=True, exist_ok=True)
            path.write_text(text)
    if check and stale:
        raise SystemExit(f"out of date (run `bifrost render`): {', '.join(stale)}")
    print("\n".join(f"wrote {p}" for p in stale) if stale and not check else f"{out}: up to date")


#: Subcommands that hand their arguments to a service's own tool (its --help is the tool's).
FORWARD = {
    "replay": (
        "services.recorder.replay",
        "Replay an mcap recording onto the bus (services.recorder.replay).",
    ),
    "export": (
        "services.policy.dataset",
        "Export mcap recordings to the policy's training store (services.policy.dataset).",
    ),
}


def _forward(name: str, argv: list[str]) -> int:
    module, _ = FORWARD[name]
    if importlib.util.find_spec(module) is None:
        print(
            f"`bifrost {name}` runs `python -m {module}`, which is not installed in this checkout",
            file=sys.stderr,
        )
        return 2
    return subprocess.call([sys.executable, "-m", module, *argv], cwd=os.getcwd())


def main(argv: list[str] | None = None) -> None:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] in FORWARD:
        raise SystemExit(_forward(argv[0], argv[1:]))
    commands = {
        "up": up,
        "down": down,
        "status": status,
        "logs": logs,
        "record": record,
        "estop": estop,
        "rearm": rearm,
        "render": render,
    }
    # Forwarded commands appear in --help as stubs; their own --help is the tool's.
    for name, (_module, doc) in FORWARD.items():

        def stub(args: Positional[tuple[str, ...]] = (), _name=name) -> None:
            raise SystemExit(_forward(_name, list(args)))

        stub.__doc__ = f"{doc} Arguments are passed through; `bifrost {name} --help` shows them."
        commands[name] = stub
    try:
        tyro.extras.subcommand_cli_from_dict(
            commands, prog="bifrost", args=argv, description=(__doc__ or "").split("\n\n")[0]
        )
    except (BifrostError, SupervisorError) as err:
        raise SystemExit(f"bifrost: {err}") from None


if __name__ == "__main__":
    main()
