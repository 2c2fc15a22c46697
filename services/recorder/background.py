"""Run a :class:`~services.recorder.service.Recorder` on a thread of the calling process.

For tools and tests that want a recorder next to them without a subprocess::

    with RecorderThread(RecorderConfig(bus=cfg, out_dir=d, autostart=True)) as rec:
        ...  # publish
    rec.files  # the finalized files in out_dir
"""

from __future__ import annotations

import threading
from pathlib import Path

from services.recorder.service import Recorder, RecorderConfig

__all__ = ["RecorderThread"]


class RecorderThread:
    """A recorder whose loop runs on a daemon thread until the context exits."""

    def __init__(self, cfg: RecorderConfig):
        self.cfg = cfg
        self.recorder: Recorder  # made by __enter__
        self.files: list[Path] = []
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._error: BaseException | None = None

    def __enter__(self) -> RecorderThread:
        self.recorder = Recorder(self.cfg)
        self._thread = threading.Thread(target=self._loop, name="recorder", daemon=True)
        self._thread.start()
        return self

    def _loop(self) -> None:
        try:
            while not self._stop.is_set():
                self.recorder.step(0.02)
        except BaseException as err:  # surfaced on exit
            self._error = err

    def __exit__(self, *exc) -> None:
        self._stop.set()
        assert self._thread is not None  # started by __enter__
        self._thread.join(timeout=10)
        self.recorder.close()
        self.files = sorted(self.recorder.out_dir.glob("*.mcap"))
        if self._error is not None:
            raise self._error
