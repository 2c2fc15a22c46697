"""Finalize recordings that a crash left as ``.mcap.part``: rewrite the readable prefix.

Recovery keeps every message of every complete chunk, the channels, schemas and metadata,
adds a ``bifrost.recovered`` metadata record (how many bytes were unreadable and why),
writes a valid file under the final name and removes the ``.part``.
"""

from __future__ import annotations

import os
from pathlib import Path

from services.recorder.mcap_file import PART_SUFFIX, McapFile
from services.recorder.reader import Recording, iter_recording

__all__ = ["find_unfinished", "recover"]


def find_unfinished(directory: str | os.PathLike) -> list[Path]:
    """``.mcap.part`` files under ``directory`` (recursively), oldest first."""
    root = Path(directory)
    if not root.is_dir():
        return []
    return sorted(root.rglob(f"*.mcap{PART_SUFFIX}"), key=lambda p: p.stat().st_mtime)


def recover(part_path: str | os.PathLike) -> Path:
    """Rewrite the readable prefix of a ``.part`` file into ``<name>.mcap``; returns that path.

    A file with nothing readable (not even the magic) is renamed ``.unreadable`` and
    its path returned, so it is neither retried nor lost.
    """
    part_path = Path(part_path)
    if not part_path.name.endswith(PART_SUFFIX):
        raise ValueError(f"{part_path} is not a {PART_SUFFIX} file")
    final = part_path.with_name(part_path.name[: -len(PART_SUFFIX)])
    rec = Recording(path=part_path)
    messages = iter_recording(rec)
    try:
        first = next(messages, None)
    except ValueError:
        dead = part_path.with_name(part_path.name + ".unreadable")
        os.replace(part_path, dead)
        return dead
    tmp = final.with_name(final.name + ".recovering")
    out = McapFile(tmp)  # writes tmp.part, renamed to tmp on close
    count = 0
    for m in [first] if first is not None else []:
        count += _copy(out, rec, m)
    for m in messages:
        count += _copy(out, rec, m)
    for name, data in rec.metadata:
        out.metadata(name, data)
    out.metadata(
        "bifrost.recovered",
        {
            "from": part_path.name,
            "messages": str(count),
            "readable_bytes": str(rec.readable_bytes),
            "lost_bytes": str(rec.size_bytes - rec.readable_bytes),
            "reason": rec.stop_reason or "no footer",
        },
    )
    out.close()
    os.replace(tmp, final)
    part_path.unlink()
    return final


def _copy(out: McapFile, rec: Recording, m) -> int:
    meta = next((dict(ch.metadata) for ch in rec.channels.values() if ch.topic == m.topic), None)
    cid = out.channel(m.topic, m.schema, meta)
    out.write(
        cid,
        m.data,
        log_time_ns=m.log_time_ns,
        publish_time_ns=m.publish_time_ns,
        sequence=m.sequence,
    )
    return 1
