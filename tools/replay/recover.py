"""``teleop-replay recover``: rebuild a log cut short by a crash into a fully indexed one."""

from __future__ import annotations

import os
from typing import Any

from common.errors import UserError
from plumbing.logread import _open


def recover(src: str, dst: str) -> dict[str, Any]:
    """Rebuild ``src`` (no footer, torn chunk) into a fully indexed ``dst``.

    Keeps every complete chunk and record, skips a corrupt chunk and goes on, stops at
    the truncation (``docs/logs.md``).
    """
    from mcap.reader import breakup_chunk  # noqa: PLC0415
    from mcap.records import (  # noqa: PLC0415
        Attachment,
        Channel,
        Chunk,
        Header,
        Message,
        Metadata,
        Schema,
    )
    from mcap.stream_reader import StreamReader  # noqa: PLC0415
    from mcap.writer import CompressionType, Writer  # noqa: PLC0415

    if os.path.abspath(src) == os.path.abspath(dst):
        raise UserError("output must differ from the input")
    f = _open(src)
    out_f = open(dst, "wb")  # noqa: SIM115
    writer = Writer(out_f, compression=CompressionType.ZSTD)
    started = False
    schema_map: dict[int, int] = {}
    channel_map: dict[int, int] = {}
    stats = {
        "messages": 0,
        "chunks": 0,
        "corrupt_chunks": 0,
        "metadata": 0,
        "attachments": 0,
        "orphan_messages": 0,
        "stopped": None,
    }
    last_time = None

    def start(profile: str = "", library: str = "teleop-replay recover") -> None:
        nonlocal started
        if not started:
            writer.start(profile=profile, library=library)
            started = True

    def handle(rec: Any) -> None:
        nonlocal last_time
        if isinstance(rec, Header):
            start(rec.profile, rec.library)
        elif isinstance(rec, Schema):
            start()
            if rec.id not in schema_map:
                schema_map[rec.id] = writer.register_schema(rec.name, rec.encoding, rec.data)
        elif isinstance(rec, Channel):
            start()
            if rec.id not in channel_map:
                sid = schema_map.get(rec.schema_id, 0) if rec.schema_id else 0
                channel_map[rec.id] = writer.register_channel(
                    rec.topic, rec.message_encoding, sid, dict(rec.metadata)
                )
        elif isinstance(rec, Message):
            cid = channel_map.get(rec.channel_id)
            if cid is None:
                stats["orphan_messages"] += 1
                return
            writer.add_message(cid, rec.log_time, rec.data, rec.publish_time, rec.sequence)
            stats["messages"] += 1
            last_time = rec.log_time if last_time is None else max(last_time, rec.log_time)
        elif isinstance(rec, Metadata):
            start()
            writer.add_metadata(rec.name, dict(rec.metadata))
            stats["metadata"] += 1
        elif isinstance(rec, Attachment):
            start()
            writer.add_attachment(rec.create_time, rec.log_time, rec.name, rec.media_type, rec.data)
            stats["attachments"] += 1

    good_end = 0
    try:
        try:
            for rec in StreamReader(f, skip_magic=False, emit_chunks=True).records:
                if isinstance(rec, Chunk):
                    try:
                        inner = breakup_chunk(rec, validate_crc=True)
                    except Exception:
                        stats["corrupt_chunks"] += 1
                        continue
                    stats["chunks"] += 1
                    for r in inner:
                        handle(r)
                else:
                    handle(rec)
                good_end = f.tell()
        except Exception as e:  # truncation or corruption: keep what we have
            stats["stopped"] = f"{type(e).__name__}: {e}"
        start()
        writer.finish()
    finally:
        out_f.close()
        f.close()
    size_in = os.path.getsize(src)
    stats["input_bytes"] = size_in
    # Bytes after the last complete record: the torn chunk (its messages are lost whole).
    stats["unreadable_tail_bytes"] = size_in - good_end if stats["stopped"] else 0
    stats["output_bytes"] = os.path.getsize(dst)
    stats["last_log_time_ns"] = last_time
    return stats
