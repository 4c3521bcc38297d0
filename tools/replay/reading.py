"""Reading the inputs of ``teleop-replay``: the files, their roles, merged records.

Finalized logs whose chunks do not overlap in time are read chunk by chunk
(:func:`fast_records`, about 3x ``mcap``'s own ordering); others through
:func:`plumbing.logread.iter_records`, tolerant of a torn tail.
"""

from __future__ import annotations

import heapq
import json
import os
import struct
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from typing import Any

from common.config import from_dict
from common.errors import UserError
from common.units import NS_PER_S
from plumbing.logread import Record, _open, _seeking_reader, iter_records, read_metadata

__all__ = [
    "NS_PER_S",
    "LogFile",
    "config_of",
    "fast_records",
    "json_field",
    "merged",
    "open_logs",
    "pair_of",
    "profiles_of",
    "summary_of",
    "total_messages",
]


@dataclass
class LogFile:
    """One input file: path, metadata and the role of the process that wrote it."""

    path: str
    metadata: dict[str, dict[str, str]]
    role: str  # sim, master, slave, relay, unknown
    index: int = 0
    status: Any = None


def _role(meta: dict[str, dict[str, str]]) -> str:
    if meta.get("setup", {}).get("source") == "teleop-sim":
        return "sim"
    role = meta.get("station", {}).get("role")
    if role in ("master", "slave"):
        return role
    if "netem" in meta:
        return "relay"
    return "unknown"


def open_logs(paths: Sequence[str]) -> list[LogFile]:
    """Metadata and role of each file (UserError if one is not MCAP)."""
    if not paths:
        raise UserError("no input file")
    out = []
    for i, p in enumerate(paths):
        if not os.path.isfile(p):
            raise UserError(f"{p}: no such file")
        meta = read_metadata(p)
        out.append(LogFile(p, meta, _role(meta), i))
    return out


_CHUNK_HEAD = struct.Struct("<BQQQQI")  # opcode, length, start, end, uncompressed size, crc
_MESSAGE_HEAD = struct.Struct("<BQHIQQ")  # opcode, length, channel, sequence, log, publish


class _FastStatus:
    """``ReadStatus``-like status of :func:`fast_records`."""

    def __init__(self) -> None:
        self.finalized = True
        self.log_time_ordered = True
        self.complete = False
        self.truncated = False
        self.messages = 0
        self.error: str | None = None


def fast_records(
    path: str, topics: Sequence[str] | None = None
) -> tuple[Iterator[Record], Any] | None:  # noqa: E501
    """Log-time-ordered records of a finalized file whose chunks do not overlap in time.

    ``mcap``'s ``SeekingReader`` orders messages through a heap with a Python ``__lt__``
    (about 50k messages/s here); when chunks are disjoint in time (any single-writer
    ``Recorder`` file) the chunk order plus a stable sort inside each chunk is the same
    order (ties in file order, as the heap does) at about 3x the speed. Returns None when
    that does not apply (cut short, unchunked, overlapping chunks): use ``iter_records``.
    """
    import zstandard  # noqa: PLC0415

    f = _open(path)
    try:
        reader = _seeking_reader(f)
        summary = reader.get_summary() if reader is not None else None
    except Exception:
        summary = None
    if summary is None or summary.statistics is None or not summary.chunk_indexes:
        f.close()
        return None
    cis = sorted(summary.chunk_indexes, key=lambda c: (c.message_start_time, c.chunk_start_offset))
    in_chunks = sum(sum(1 for _ in c.message_index_offsets) for c in cis)
    if any(b.message_start_time < a.message_end_time for a, b in zip(cis, cis[1:], strict=False)):
        f.close()
        return None
    if summary.statistics.chunk_count != len(cis) or in_chunks == 0:
        f.close()
        return None
    want = None if topics is None else set(topics)
    chan: dict[int, tuple[str, str]] = {}
    for c in summary.channels.values():
        if want is None or c.topic in want:
            sch = summary.schemas.get(c.schema_id)
            chan[c.id] = (c.topic, sch.name if sch is not None else "")
    status = _FastStatus()
    dctx = zstandard.ZstdDecompressor()

    def gen() -> Iterator[Record]:
        head, mhead = _CHUNK_HEAD, _MESSAGE_HEAD
        try:
            for ci in cis:
                f.seek(ci.chunk_start_offset)
                buf = f.read(ci.chunk_length)
                _, _, _, _, usize, _ = head.unpack_from(buf, 0)
                pos = head.size
                (clen,) = struct.unpack_from("<I", buf, pos)
                comp = buf[pos + 4 : pos + 4 + clen].decode()
                pos += 4 + clen
                (rlen,) = struct.unpack_from("<Q", buf, pos)
                data = buf[pos + 8 : pos + 8 + rlen]
                if comp == "zstd":
                    data = dctx.decompress(data, max_output_size=usize)
                elif comp == "lz4":
                    import lz4.frame  # noqa: PLC0415

                    data = lz4.frame.decompress(data)
                elif comp:
                    raise ValueError(f"unknown compression {comp!r}")
                out = []
                p, end = 0, len(data)
                while p < end:
                    op, length = data[p], int.from_bytes(data[p + 1 : p + 9], "little")
                    if op == 0x05:
                        _, _, cid, _, log_t, pub_t = mhead.unpack_from(data, p)
                        meta = chan.get(cid)
                        if meta is not None:
                            body = data[p + mhead.size : p + 9 + length]
                            out.append(Record(meta[0], log_t, pub_t, body, meta[1]))
                    p += 9 + length
                out.sort(key=lambda r: r.log_time_ns)
                status.messages += len(out)
                yield from out
            status.complete = True
        except Exception as e:  # corrupt chunk: stop as logread does
            status.truncated = True
            status.error = f"{type(e).__name__}: {e}"
        finally:
            f.close()

    return gen(), status


def merged(
    logs: Sequence[LogFile], topics: Sequence[str] | None = None
) -> Iterator[tuple[LogFile, Record]]:  # noqa: E501
    """Records of all files merged by log time (each file tolerant of a torn tail)."""

    def one(lf: LogFile) -> Iterator[tuple[int, int, LogFile, Record]]:
        fast = fast_records(lf.path, topics)
        if fast is not None:
            recs, lf.status = fast
        else:
            recs = iter_records(lf.path, topics)
            lf.status = recs.status
        for r in recs:
            yield r.log_time_ns, lf.index, lf, r

    if len(logs) == 1:
        for _, _, lf, r in one(logs[0]):
            yield lf, r
        return
    for _, _, lf, r in heapq.merge(*(one(lf) for lf in logs), key=lambda e: (e[0], e[1])):
        yield lf, r


def summary_of(path: str) -> Any:
    """``mcap`` summary of a finalized file, else None."""
    with open(path, "rb") as f:
        reader = _seeking_reader(f)
        return reader.get_summary() if reader is not None else None


def total_messages(logs: Sequence[LogFile]) -> int | None:
    """Messages in all the files by their summaries; None if one has no summary."""
    total = 0
    for lf in logs:
        try:
            s = summary_of(lf.path)
        except Exception:
            s = None
        if s is None or s.statistics is None:
            return None
        total += s.statistics.message_count
    return total


def pair_of(logs: Sequence[LogFile]) -> str | None:
    """The station pair the logs' metadata names (first found), or None."""
    for lf in logs:
        pair = lf.metadata.get("station", {}).get("pair")
        if pair:
            return pair
    return None


def config_of(logs: Sequence[LogFile]) -> Any:
    """The run's configuration from the logs' metadata (first readable), or None."""
    for lf in logs:
        cfg = json_field(lf.metadata, "config", "json")
        if isinstance(cfg, dict):
            try:
                return from_dict(cfg)
            except Exception:
                continue
    return None


def profiles_of(logs: Sequence[LogFile]) -> dict[str, Any]:
    """The configured delay profiles (``describe`` dicts by direction) in the metadata."""
    for lf in logs:
        meta = lf.metadata
        if "profiles" in meta:
            return {d: json.loads(v) for d, v in meta["profiles"].items()}
        if "netem" in meta:
            return {d: json.loads(meta["netem"][d]) for d in ("m2s", "s2m") if d in meta["netem"]}
    return {}


def json_field(meta: dict[str, dict[str, str]], name: str, key: str) -> Any:
    """A JSON value of a metadata record, or None if missing or malformed."""
    try:
        return json.loads(meta[name][key])
    except (KeyError, ValueError, TypeError):
        return None
