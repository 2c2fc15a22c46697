"""The ``bifrost`` operations CLI: profiles under supervisord, status, logs, recording.

Python callers (``deploy/demo.py``) use :func:`up`, :func:`down`, :func:`fetch_status`
and :func:`wait_ok` directly.
"""

from bifrost_cli.cli import (
    fetch_json,
    fetch_status,
    format_status,
    main,
    recording_command,
    wait_ok,
)
from bifrost_cli.profiles import PROFILES, PROGRAMS, Profile, Program, render_supervisor
from bifrost_cli.supervisor import RunDir, SupervisorError, down, up

__all__ = [
    "PROFILES",
    "PROGRAMS",
    "Profile",
    "Program",
    "RunDir",
    "SupervisorError",
    "down",
    "fetch_json",
    "fetch_status",
    "format_status",
    "main",
    "recording_command",
    "render_supervisor",
    "up",
    "wait_ok",
]
