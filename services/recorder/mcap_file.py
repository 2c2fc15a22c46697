"""One mcap file being written: channels per key, schemas per message type, timed flushes.

Crash safety comes from two habits: the file is written as ``<name>.mcap.part`` and only
renamed to ``<name>.mcap`` once its summary and footer are on disk, and every
``flush_period_s`` the open chunk is closed and handed to the OS (``Writer.flush``), so a
SIGKILL of the recorder loses at most one flush period plus what sat in its queue. A
``.part`` file found at start-up is rewritten into a valid file by
:func:`services.recorder.recovery.recover`.
"""

from __future__ import annotations

import os
import time
from collections.abc import Mapping
from pathlib import Path

from mcap.writer import CompressionType, Writer

from common.errors import ConfigError
from services.recorder.schema import MESSAGE_ENCODING, SCHEMA_ENCODING, schema_data

__all__ = ["COMPRESSIONS", "McapFile", "PART_SUFFIX"]

PART_SUFFIX = ".part"
COMPRESSIONS = {
    "none": CompressionType.NONE,
    "zstd": CompressionType.ZSTD,
    "lz4": CompressionType.LZ4,
}


class McapFile:
    """Writer of one recording file.

    Args:
        path: Final path (``.mcap``); data goes to ``path + ".part"`` until :meth:`close`.
        chunk_size: Chunk size bound [bytes]; chunks also close at every flush.
        compression: ``none`` (default: JPEG does not compress and the independent reader
            needs no codec), ``zstd`` or ``lz4``.
        fsync: Also ``fsync`` at each flush (survives power loss, costs disk latency).
    """

    def __init__(
        self,
        path: str | os.PathLike,
        *,
        chunk_size: int = 256 * 1024,
        compression: str = "none",
        fsync: bool = False,
        profile: str = "bifrost",
        library: str = "bifrost-recorder",
    ):
        if compression not in COMPRESSIONS:
            raise ConfigError(
                f"compression {compression!r} is not valid; valid: {', '.join(COMPRESSIONS)}"
            )
        self.path = Path(path)
        self.part_path = self.path.with_name(self.path.name + PART_SUFFIX)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._fh = open(self.part_path, "wb", buffering=1024 * 1024)
        self._writer = Writer(
            self._fh, chunk_size=chunk_size, compression=COMPRESSIONS[compression]
        )
        self._writer.start(profile=profile, library=library)
        self._fsync = fsync
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self.messages = 0
        self.data_bytes = 0  # message bytes so far, written or in the open chunk
        self.first_log_ns: int | None = None
        self.opened = time.monotonic()
        self.closed = False

    # ------------------------------------------------------------------ channels
    def _schema_id(self, name: str) -> int:
        sid = self._schemas.get(name)
        if sid is None:
            if name:
                sid = self._writer.register_schema(
                    name=name, encoding=SCHEMA_ENCODING, data=schema_data(name)
                )
            else:
                sid = 0  # rejected payloads: no schema
            self._schemas[name] = sid
        return sid

    def channel(self, topic: str, schema: str, metadata: dict[str, str] | None = None) -> int:
        """Channel id of ``topic`` (registered on first use with ``schema``)."""
        cid = self._channels.get(topic)
        if cid is None:
            encoding = MESSAGE_ENCODING if schema else "application/octet-stream"
            cid = self._writer.register_channel(
                topic=topic,
                message_encoding=encoding,
                schema_id=self._schema_id(schema),
                metadata=metadata or {},
            )
            self._channels[topic] = cid
        return cid

    # ------------------------------------------------------------------ data
    def write(
        self, channel_id: int, data: bytes, *, log_time_ns: int, publish_time_ns: int, sequence: int
    ) -> None:
        self._writer.add_message(
            channel_id=channel_id,
            log_time=log_time_ns,
            data=data,
            publish_time=publish_time_ns,
            sequence=sequence & 0xFFFFFFFF,
        )
        self.messages += 1
        self.data_bytes += len(data) + 31  # message record overhead
        if self.first_log_ns is None:
            self.first_log_ns = log_time_ns

    def metadata(self, name: str, data: Mapping[str, object]) -> None:
        self._writer.add_metadata(name, {k: str(v) for k, v in data.items()})

    def flush(self) -> None:
        """Close the open chunk and hand everything to the OS (a SIGKILL keeps it)."""
        self._writer.flush()
        if self._fsync:
            os.fsync(self._fh.fileno())

    @property
    def size_bytes(self) -> int:
        return self._fh.tell()

    def age_s(self) -> float:
        return time.monotonic() - self.opened

    def close(self) -> Path:
        """Write summary and footer, then rename ``.part`` to the final name."""
        if self.closed:
            return self.path
        self._writer.finish()
        self._fh.flush()
        os.fsync(self._fh.fileno())
        self._fh.close()
        os.replace(self.part_path, self.path)
        self.closed = True
        return self.path
