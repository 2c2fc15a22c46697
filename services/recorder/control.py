"""Episode control of the recorder: the protocol and its client live in
:mod:`common.recording` (services other than the recorder command it too)."""

from common.recording import COMMANDS, STOP_WAIT_S, RecorderCommandError, recorder_command

__all__ = ["COMMANDS", "STOP_WAIT_S", "RecorderCommandError", "recorder_command"]
