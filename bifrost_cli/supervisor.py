"""Start, query and stop a profile's supervisord in a run directory.

The run directory (default ``./run``) holds ``supervisord.conf`` (the profile's
rendering), ``settings.json`` (the values it expands), ``supervisor.sock``,
``supervisord.pid``, ``token`` (the status service's control token, mode 0600) and
``logs/<program>.log``.
"""

from __future__ import annotations

import json
import os
import secrets
import shlex
import signal
import subprocess
import sys
import time
import xmlrpc.client
from dataclasses import dataclass
from pathlib import Path
from typing import cast

from bifrost_cli.profiles import PROGRAMS, Profile, get_profile, program_argv, render_supervisor
from common.errors import BifrostError, ConfigError

__all__ = ["RunDir", "SupervisorError", "down", "dry_run", "repo_root", "resolve", "up"]

TOKEN_ENV = "BIFROST_STATUS_TOKEN"


class SupervisorError(BifrostError):
    """supervisord did not start, answer or stop."""


def repo_root() -> Path:
    """The checkout holding ``deploy/`` (where the services run from)."""
    here = Path(__file__).resolve().parents[1]
    if (here / "deploy").is_dir():
        return here
    cwd = Path.cwd()
    if (cwd / "deploy").is_dir():
        return cwd
    raise ConfigError(
        f"cannot find the bifrost checkout (a directory with deploy/) at {here} or {cwd}; "
        "run bifrost from the repository root"
    )


@dataclass(frozen=True)
class RunDir:
    path: Path

    @classmethod
    def at(cls, path: str | os.PathLike) -> RunDir:
        return cls(Path(path).resolve())

    conf = property(lambda self: self.path / "supervisord.conf")
    sock = property(lambda self: self.path / "supervisor.sock")
    pidfile = property(lambda self: self.path / "supervisord.pid")
    settings_file = property(lambda self: self.path / "settings.json")
    token_file = property(lambda self: self.path / "token")
    logs = property(lambda self: self.path / "logs")

    def log(self, program: str) -> Path:
        return self.logs / f"{program}.log"

    def settings(self) -> dict[str, str]:
        try:
            return json.loads(self.settings_file.read_text())
        except FileNotFoundError:
            return {}

    def status_url(self) -> str:
        """The status service's unix socket (``unix://...``) when it exists, else its TCP URL."""
        if (self.path / "status.sock").exists():
            return f"unix://{self.path / 'status.sock'}"
        s = self.settings()
        host = s.get("STATUS_HOST", "127.0.0.1")
        host = "127.0.0.1" if host in ("0.0.0.0", "") else host
        return f"http://{host}:{s.get('STATUS_PORT', '8080')}"

    def token(self) -> str | None:
        if os.environ.get(TOKEN_ENV):
            return os.environ[TOKEN_ENV]
        try:
            return self.token_file.read_text().strip() or None
        except FileNotFoundError:
            return None

    def pid(self) -> int | None:
        """supervisord's pid if it is running."""
        try:
            pid = int(self.pidfile.read_text().strip())
            os.kill(pid, 0)
            return pid
        except (FileNotFoundError, ValueError, ProcessLookupError):
            return None
        except PermissionError:
            return pid

    def rpc(self, timeout_s: float = 2.0) -> xmlrpc.client.ServerProxy:
        from supervisor.xmlrpc import SupervisorTransport

        transport = SupervisorTransport(None, None, f"unix://{self.sock}")
        # NB: SupervisorTransport never reads a timeout attribute (supervisor 4.3.0).
        transport.timeout = timeout_s  # pyright: ignore[reportAttributeAccessIssue]
        return xmlrpc.client.ServerProxy("http://127.0.0.1", transport=transport)

    def processes(self) -> list[dict]:
        return cast(list[dict], self.rpc().supervisor.getAllProcessInfo())  # XML-RPC: untyped


def resolve(
    profile: Profile, run: RunDir, overrides: dict[str, str] | None = None
) -> dict[str, str]:
    """The profile's settings with ``overrides``, for this checkout and run directory;
    relative paths made absolute.

    Raises:
        ConfigError: a required setting is missing, or a Zenoh profile file does not exist.
    """
    root = repo_root()
    values = profile.resolved(
        {**(overrides or {}), "ROOT": str(root), "PYTHON": sys.executable, "RUN_DIR": str(run.path)}
    )
    zenoh_profiles = [key for key in values if key.startswith("ZENOH_")]
    for key in (*zenoh_profiles, "RECORDINGS", "POLICY_CHECKPOINT"):
        if values[key] and not os.path.isabs(values[key]):
            values[key] = str(root / values[key])
    for key in zenoh_profiles:
        if values[key] and not os.path.isfile(values[key]):
            hint = " (make it with deploy/make_certs.sh)" if "/certs/" in values[key] else ""
            raise ConfigError(f"Zenoh profile {values[key]} ({key}) does not exist{hint}")
    return values


def dry_run(
    profile_name: str | Profile,
    run_dir: str | os.PathLike = "run",
    overrides: dict[str, str] | None = None,
    timeout_s: float = 120.0,
) -> bool:
    """Print the command line of each program of a profile, and run the device check of each
    that opens devices (``--dry-run``, :attr:`~bifrost_cli.profiles.Program.dry_run`: every
    device listed ok or MISSING with its typed error); starts nothing else.

    Returns:
        True when every device check passed (or there was none).
    """
    profile = profile_name if isinstance(profile_name, Profile) else get_profile(profile_name)
    values = resolve(profile, RunDir.at(run_dir), overrides)
    ok = True
    print(f"bifrost up {profile.name} --dry-run: the programs it would start", flush=True)
    for name in sorted(profile.programs, key=lambda n: PROGRAMS[n].priority):
        argv = [sys.executable, "-m", PROGRAMS[name].module, *program_argv(profile, name, values)]
        print(f"[{name}] python {shlex.join(argv[1:])}", flush=True)
    for name in profile.programs:
        program = PROGRAMS[name]
        if not program.dry_run:
            continue
        argv = [sys.executable, "-m", program.module, *program_argv(profile, name, values)]
        print(f"[{name}] devices:", flush=True)
        out = subprocess.run([*argv, "--dry-run"], cwd=values["ROOT"], timeout=timeout_s)
        if out.returncode != 0:
            print(f"[{name}] devices MISSING (exit {out.returncode})", flush=True)
            ok = False
    return ok


def up(
    profile_name: str | Profile = "sim",
    run_dir: str | os.PathLike = "run",
    *,
    foreground: bool = False,
    overrides: dict[str, str] | None = None,
    timeout_s: float = 20.0,
    launcher: tuple[str, ...] = (),
) -> RunDir:
    """Start supervisord with a profile; returns once it answers on its socket.

    Args:
        profile_name: A profile of :data:`~bifrost_cli.profiles.PROFILES` (or a Profile).
        run_dir: Run directory (socket, pidfile, logs, token).
        foreground: Run supervisord in this process's foreground until it exits.
        overrides: Setting values (``ROBOT_ID``, ``CONNECT``, ...) over the profile's.
        timeout_s: How long to wait for supervisord to answer [s].
        launcher: Command prefix for supervisord (e.g. ``("ip", "netns", "exec", "robot")``
            to run the whole profile inside a network namespace).

    Raises:
        SupervisorError: already running in this run dir, or did not come up.
    """
    profile = profile_name if isinstance(profile_name, Profile) else get_profile(profile_name)
    run = RunDir.at(run_dir)
    if (pid := run.pid()) is not None:
        raise SupervisorError(
            f"bifrost already runs in {run.path} (supervisord pid {pid}); "
            f"`bifrost down --run-dir {run_dir}` first"
        )
    root = repo_root()
    values = resolve(profile, run, overrides)
    run.logs.mkdir(parents=True, exist_ok=True)
    run.conf.write_text(render_supervisor(profile))
    run.settings_file.write_text(json.dumps({"profile": profile.name, **values}, indent=1))
    env = {**os.environ, **{f"BIFROST_{k}": v for k, v in values.items()}}
    if not env.get(TOKEN_ENV):
        if not run.token_file.exists():
            run.token_file.touch(mode=0o600)
            run.token_file.write_text(secrets.token_urlsafe(24))
        env[TOKEN_ENV] = run.token_file.read_text().strip()
    cmd = [*launcher, sys.executable, "-m", "supervisor.supervisord", "-c", str(run.conf)]
    if foreground:
        os.execvpe(cmd[0], cmd + ["-n"], env)
    out = subprocess.run(cmd, env=env, cwd=root, capture_output=True, text=True, timeout=timeout_s)
    if out.returncode != 0:
        raise SupervisorError(
            f"supervisord did not start (exit {out.returncode}):"
            f" {out.stderr.strip() or out.stdout.strip()}; see {run.logs / 'supervisord.log'}"
        )
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            state = cast(dict, run.rpc().supervisor.getState())  # XML-RPC: untyped
            if state["statename"] == "RUNNING":
                return run
        except (OSError, xmlrpc.client.Error):
            pass
        if time.monotonic() > deadline:
            raise SupervisorError(
                f"supervisord did not answer on {run.sock} within {timeout_s} s; "
                f"see {run.logs / 'supervisord.log'}"
            )
        time.sleep(0.1)


def down(run_dir: str | os.PathLike = "run", timeout_s: float = 30.0) -> bool:
    """Stop every program and supervisord; returns False when nothing ran there."""
    run = RunDir.at(run_dir)
    pid = run.pid()
    if pid is None:
        return False
    try:
        run.rpc().supervisor.shutdown()
    except (OSError, xmlrpc.client.Error):
        os.kill(pid, signal.SIGTERM)
    deadline = time.monotonic() + timeout_s
    while run.pid() is not None:
        if time.monotonic() > deadline:
            os.kill(pid, signal.SIGKILL)
            raise SupervisorError(
                f"supervisord (pid {pid}) did not stop within {timeout_s} s; killed it"
            )
        time.sleep(0.1)
    return True


def known_programs() -> tuple[str, ...]:
    return tuple(PROGRAMS)
