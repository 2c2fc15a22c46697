"""Recorder: bus → mcap episodes, crash recovery, replay, validity reports, Foxglove export.

Heavy modules (Zenoh, mcap) load on first use of the names below, not at import.
"""

from __future__ import annotations

import importlib
from typing import Any

__all__ = [
    "RecordedMessage", "Recorder", "RecorderCommandError", "RecorderConfig", "Recording", "ReplayConfig",
    "read_recording", "recorder_command", "recover", "replay", "run",
]

_WHERE = {
    "RecordedMessage": "reader", "Recording": "reader", "read_recording": "reader",
    "Recorder": "service", "RecorderConfig": "service", "run": "service",
    "RecorderCommandError": "control", "recorder_command": "control",
    "recover": "recovery", "ReplayConfig": "replay", "replay": "replay",
}


def __getattr__(name: str) -> Any:
    if name in _WHERE:
        return getattr(importlib.import_module(f"services.recorder.{_WHERE[name]}"), name)
    raise AttributeError(f"module 'services.recorder' has no attribute {name!r}")
