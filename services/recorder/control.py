"""Episode control of the recorder: the protocol and its client live in
:mod:`common.recording` (services other than the recorder command it too)."""

from common.recording import COMMANDS, RecorderCommandError, recorder_command

__all__ = ["COMMANDS", "RecorderCommandError", "recorder_command"]
