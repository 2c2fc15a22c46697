"""Read bifrost mcap recordings, complete or cut short by a crash.

The reader frames records itself (opcode, length) and stops at the first record that
does not fit in the file, so a recording whose writer was SIGKILLed reads back up to its
last complete chunk; :class:`Recording` says whether the file was finalized (footer
present) or truncated, and at which byte offset the readable prefix ends.
"""

from __future__ import annotations

import io
import json
import mmap
import os
import struct
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

from mcap.data_stream import ReadDataStream
from mcap.opcode import Opcode
from mcap.records import Channel, Chunk, DataEnd, Footer, Header, Message, Metadata, Schema
from mcap.stream_reader import breakup_chunk

__all__ = ["RecordedMessage", "Recording", "iter_recording", "read_recording"]

MAGIC = b"\x89MCAP0\r\n"
_PARSERS: dict[int, type[Header | Schema | Channel | Chunk | Metadata | DataEnd | Footer]] = {
    Opcode.HEADER: Header,
    Opcode.SCHEMA: Schema,
    Opcode.CHANNEL: Channel,
    Opcode.CHUNK: Chunk,
    Opcode.METADATA: Metadata,
    Opcode.DATA_END: DataEnd,
    Opcode.FOOTER: Footer,
}


@dataclass(frozen=True)
class RecordedMessage:
    """One message of a recording.

    Attributes:
        topic: The Zenoh key it arrived on (``_rejected/<key>`` for undecodable payloads).
        schema: Schema name (``bifrost.KeypointFrame``; ``""`` for rejected payloads).
        log_time_ns: When the recorder received it (wall clock) [ns].
        publish_time_ns: The message's own ``stamp_ns`` [ns].
        sequence: The publisher's ``seq`` (mod 2**32).
        data: The payload bytes exactly as they travelled on the bus.
    """

    topic: str
    schema: str
    log_time_ns: int
    publish_time_ns: int
    sequence: int
    data: bytes


@dataclass
class Recording:
    """Everything readable from one mcap file.

    Attributes:
        finalized: The file ends with a footer (closed cleanly or recovered).
        readable_bytes: Length of the readable prefix [bytes].
        size_bytes: File size [bytes].
        stop_reason: Why reading stopped early ("" when finalized).
    """

    path: Path
    messages: list[RecordedMessage] = field(default_factory=list)
    metadata: list[tuple[str, dict[str, str]]] = field(default_factory=list)
    channels: dict[int, Channel] = field(default_factory=dict)
    schemas: dict[int, Schema] = field(default_factory=dict)
    header: Header | None = None
    finalized: bool = False
    readable_bytes: int = 0
    size_bytes: int = 0
    stop_reason: str = ""

    def metadata_named(self, name: str) -> list[dict[str, str]]:
        return [data for n, data in self.metadata if n == name]

    def episode(self) -> dict:
        """The episode metadata record, with ``calibration`` parsed from JSON."""
        found = self.metadata_named("bifrost.episode")
        if not found:
            return {}
        meta = dict(found[0])
        if "calibration" in meta:
            try:
                meta["calibration"] = json.loads(meta["calibration"])
            except ValueError:
                pass
        return meta

    def topics(self) -> list[str]:
        return sorted({m.topic for m in self.messages})

    def by_topic(self, topic: str) -> list[RecordedMessage]:
        return [m for m in self.messages if m.topic == topic]


def _records(buf: memoryview, start: int, rec: Recording) -> Iterator[tuple[int, object]]:
    """(opcode, parsed record) of each complete top-level record; stops at truncation."""
    off = start
    size = len(buf)
    while True:
        if off + 9 > size:
            rec.stop_reason = "" if off == size else f"partial record header at byte {off}"
            if off == size and not rec.finalized:
                rec.stop_reason = f"no footer (file ends at byte {off} without a summary)"
            return
        opcode = buf[off]
        (length,) = struct.unpack_from("<Q", buf, off + 1)
        end = off + 9 + length
        if end > size:
            rec.stop_reason = (
                f"record (opcode {opcode:#x}, {length} bytes) at byte {off} is cut off"
            )
            return
        parser = _PARSERS.get(opcode)
        if parser is not None or opcode == Opcode.MESSAGE:
            stream = ReadDataStream(io.BytesIO(bytes(buf[off + 9 : end])))
            try:
                record = Message.read(stream, length) if parser is None else parser.read(stream)
            except Exception as err:  # a torn record body: stop here, keep the prefix
                rec.stop_reason = (
                    f"record at byte {off} does not parse: {type(err).__name__}: {err}"
                )
                return
            yield opcode, record
        rec.readable_bytes = end
        off = end
        if opcode in (Opcode.DATA_END, Opcode.FOOTER):
            if opcode == Opcode.FOOTER:
                rec.finalized = True
                rec.stop_reason = ""
                return


def read_recording(path: str | os.PathLike, *, with_messages: bool = True) -> Recording:
    """Read a recording (finalized or truncated) into memory.

    Raises:
        ValueError: the file is not an mcap file (bad magic).
    """
    rec = Recording(path=Path(path))
    for msg in iter_recording(rec, with_messages=with_messages):
        rec.messages.append(msg)
    return rec


def iter_recording(
    rec: Recording | str | os.PathLike, *, with_messages: bool = True
) -> Iterator[RecordedMessage]:
    """Messages of a recording in file order, one at a time (memory stays flat).

    ``rec`` may be a path or a :class:`Recording` whose channels, metadata and flags are
    filled in as the file is read (messages are yielded, not stored).

    Raises:
        ValueError: the file is not an mcap file (bad magic).
    """
    if not isinstance(rec, Recording):
        rec = Recording(path=Path(rec))
    path = rec.path
    with open(path, "rb") as fh:
        size = os.fstat(fh.fileno()).st_size
        rec.size_bytes = size
        if size < len(MAGIC):
            raise ValueError(f"{path} holds {size} bytes, too short to be an mcap file")
        with mmap.mmap(fh.fileno(), 0, access=mmap.ACCESS_READ) as mm:
            buf = memoryview(mm)
            try:
                if bytes(buf[:8]) != MAGIC:
                    raise ValueError(f"{path} is not an mcap file (magic {bytes(buf[:8])!r})")
                rec.readable_bytes = 8
                for opcode, record in _records(buf, 8, rec):
                    if opcode == Opcode.DATA_END:
                        # The summary section repeats schemas and channels; nothing new there.
                        rec.finalized = _has_footer(buf)
                        break
                    yield from _take(rec, record, with_messages)
            finally:
                buf.release()


def _has_footer(buf: memoryview) -> bool:
    return len(buf) >= 8 + 29 and bytes(buf[-8:]) == MAGIC and buf[-8 - 29] == Opcode.FOOTER


def _take(rec: Recording, record: object, with_messages: bool) -> Iterator[RecordedMessage]:
    if isinstance(record, Chunk):
        if with_messages:
            for inner in breakup_chunk(record):
                yield from _take(rec, inner, with_messages)
    elif isinstance(record, Message):
        if with_messages:
            ch = rec.channels.get(record.channel_id)
            schema = rec.schemas.get(ch.schema_id) if ch is not None else None
            yield RecordedMessage(
                topic=ch.topic if ch else f"?channel {record.channel_id}",
                schema=schema.name if schema else "",
                log_time_ns=record.log_time,
                publish_time_ns=record.publish_time,
                sequence=record.sequence,
                data=bytes(record.data),
            )
    elif isinstance(record, Channel):
        rec.channels[record.id] = record
    elif isinstance(record, Schema):
        rec.schemas[record.id] = record
    elif isinstance(record, Metadata):
        rec.metadata.append((record.name, dict(record.metadata)))
    elif isinstance(record, Header):
        rec.header = record
