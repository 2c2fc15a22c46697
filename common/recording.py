"""Episode control of the recorder (``python -m services.recorder``): a Zenoh queryable at
``recorder_control_key(robot_id)``, and the client any service or tool commands it with.

Protocol: the query payload is a JSON object ``{"cmd": ..., <fields>}``; the reply is a
JSON object with ``"ok"`` and, on failure, ``"error"``. Commands:

- ``start``: begin an episode. Fields (all optional): ``task``, ``operator``,
  ``layout`` (``"K5"`` or ``"K7"``), ``calibration`` (any JSON object: latencies,
  gripper mount offsets, ...), ``notes``, ``seed`` (the task instance's seed of a
  scripted demonstration). A running episode is stopped first.
  Reply: ``episode`` (id) and ``file`` (path of the first part).
- ``stop``: end the episode. Fields (optional): ``demo_success`` (bool: whether a scripted
  demonstration did its task; recorded in ``bifrost.episode_end``); ``last_seq`` (an object
  ``{key: seq}``: the sender's last published ``seq`` per key; the recorder closes the
  episode once it has received each of them, or after ``STOP_WAIT_S``, so that samples
  still in flight when the stop arrives are not cut off). Reply: ``episode``, ``files``,
  ``messages``.
- ``status``: Reply: ``recording`` (bool), ``episode``, ``file``, ``messages``, ``errors``.
"""

from __future__ import annotations

import json
import time
from typing import Any

import zenoh

from common.errors import BifrostError
from common.topics import recorder_control_key

__all__ = [
    "COMMANDS",
    "STOP_TIMEOUT_S",
    "STOP_WAIT_S",
    "RecorderCommandError",
    "RecorderUnreachableError",
    "recorder_command",
]

COMMANDS = ("start", "stop", "status")
RETRY_S = 0.2
"""How soon a command that got no reply at all is sent again [s]."""
STOP_WAIT_S = 1.0
"""How long a ``stop`` with ``last_seq`` waits for those samples at most [s]."""
STOP_TIMEOUT_S = 30.0
"""How long a ``stop`` waits for its answer by default [s]: the recorder handles commands
in order with the samples queued before them, and a loaded host can be seconds behind."""


class RecorderCommandError(BifrostError):
    """The recorder refused a command, or did not answer."""


class RecorderUnreachableError(RecorderCommandError):
    """No recorder answered a command within its timeout."""


def recorder_command(
    session: zenoh.Session,
    robot_id: str,
    cmd: str,
    *,
    timeout_s: float | None = None,
    **fields: Any,
) -> dict:
    """Send one command to the recorder of ``robot_id`` and return its JSON reply.

    A query that got no reply (no route to the recorder yet: a session that has just
    connected, a recorder still starting; or Zenoh's own timeout error, the recorder busy)
    is sent again every :data:`RETRY_S` until ``timeout_s`` [s] has passed (default
    :data:`STOP_TIMEOUT_S` for ``stop``, which the recorder answers only after it has
    written what it had queued before it, else 5 s). The recorder itself answers only with
    JSON: an error reply is Zenoh's.

    Raises:
        RecorderUnreachableError: no recorder answered within ``timeout_s``.
        RecorderCommandError: unknown command, or the recorder refused it.
    """
    if cmd not in COMMANDS:
        raise RecorderCommandError(
            f"recorder command {cmd!r} does not exist; valid commands: {', '.join(COMMANDS)}"
        )
    if timeout_s is None:
        timeout_s = STOP_TIMEOUT_S if cmd == "stop" else 5.0
    key = recorder_control_key(robot_id)
    payload = json.dumps({"cmd": cmd, **fields})
    deadline = time.monotonic() + timeout_s
    while True:
        remaining_s = max(deadline - time.monotonic(), 0.01)
        for reply in session.get(key, payload=payload, timeout=remaining_s):
            if reply.ok is None:  # Zenoh's timeout: no answer in time
                continue
            answer = json.loads(reply.ok.payload.to_string())
            if not answer.get("ok"):
                raise RecorderCommandError(
                    f"recorder refused {cmd!r}: {answer.get('error', 'no reason given')}"
                )
            return answer
        if time.monotonic() + RETRY_S >= deadline:
            break
        time.sleep(RETRY_S)
    raise RecorderUnreachableError(
        f"no recorder answered at {key} within {timeout_s} s; is `python -m services.recorder` "
        f"running with robot_id={robot_id!r} (and not starved of CPU)?"
    )
