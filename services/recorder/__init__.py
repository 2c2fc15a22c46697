"""Recorder: bus → mcap episodes, crash recovery, replay, validity reports, Foxglove export.

Heavy modules (Zenoh, mcap) load on first use of the names below, not at import.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:  # the names type checkers see; at run time __getattr__ loads them
    from services.recorder.control import RecorderCommandError, recorder_command
    from services.recorder.foxglove import ExportResult, FoxgloveConfig
    from services.recorder.foxglove import export as export_foxglove
    from services.recorder.reader import RecordedMessage, Recording, read_recording
    from services.recorder.recovery import recover
    from services.recorder.replay import ReplayConfig, ReplayResult, replay
    from services.recorder.service import Recorder, RecorderConfig, run
    from services.recorder.validity import (
        EpisodeReport,
        ValidityConfig,
        ValidityReport,
        check_episode,
        check_files,
    )

__all__ = [
    "EpisodeReport",
    "ExportResult",
    "FoxgloveConfig",
    "RecordedMessage",
    "Recorder",
    "RecorderCommandError",
    "RecorderConfig",
    "Recording",
    "ReplayConfig",
    "ReplayResult",
    "ValidityConfig",
    "ValidityReport",
    "check_episode",
    "check_files",
    "export_foxglove",
    "read_recording",
    "recorder_command",
    "recover",
    "replay",
    "run",
]

_WHERE = {
    "RecordedMessage": "reader",
    "Recording": "reader",
    "read_recording": "reader",
    "Recorder": "service",
    "RecorderConfig": "service",
    "run": "service",
    "RecorderCommandError": "control",
    "recorder_command": "control",
    "recover": "recovery",
    "ReplayConfig": "replay",
    "ReplayResult": "replay",
    "replay": "replay",
    "EpisodeReport": "validity",
    "ValidityConfig": "validity",
    "ValidityReport": "validity",
    "check_episode": "validity",
    "check_files": "validity",
    "ExportResult": "foxglove",
    "FoxgloveConfig": "foxglove",
    "export_foxglove": "foxglove",
}
_RENAMED = {"export_foxglove": "export"}


def __getattr__(name: str) -> Any:
    if name in _WHERE:
        return getattr(
            importlib.import_module(f"services.recorder.{_WHERE[name]}"), _RENAMED.get(name, name)
        )
    raise AttributeError(f"module 'services.recorder' has no attribute {name!r}")
