"""Tolerant reading of teleop MCAP logs, finalized or cut short by a kill.

A finalized file (footer + summary + chunk indexes, written by ``Recorder.close()``)
is read with ``mcap``'s ``SeekingReader`` in log-time order, one chunk decompressed at
a time (memory bounded). A file without summary (SIGKILL, power loss, still being
written) is read linearly with ``NonSeekingReader(f).iter_messages(log_time_order=False)``
in **file order** (per chunk, roughly log-time order) until the torn tail, where
reading stops quietly; the last, incomplete chunk is lost whole. ``Records.status``
tells which case it was (``docs/logs.md``).

"""

from __future__ import annotations

import io
import json
import os
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from typing import IO, Any, NamedTuple

from mcap.reader import NonSeekingReader, SeekingReader

from common.errors import UserError
from common.messages import Message, MessageError, by_schema_name

__all__ = [
    "ReadStatus",
    "Record",
    "Records",
    "channels_of",
    "decode_record",
    "iter_records",
    "read_metadata",
]

_MAGIC = b"\x89MCAP0\r\n"
_FOOTER_OPCODE = 0x02
_FOOTER_RECORD_SIZE = 1 + 8 + 8 + 8 + 4  # opcode, length, summary_start, offset_start, crc


class Record(NamedTuple):
    """One message of a log.

    Attributes:
        topic: Channel topic.
        log_time_ns: MCAP log time [ns].
        publish_time_ns: MCAP publish time [ns].
        data: Payload bytes (CDR for ``teleop_msgs/msg/*``, JSON for ``foxglove.Log``).
        schema_name: Schema name, ``""`` for a schemaless channel.
    """

    topic: str
    log_time_ns: int
    publish_time_ns: int
    data: bytes
    schema_name: str


@dataclass
class ReadStatus:
    """What a read found; complete once iteration has ended.

    Attributes:
        finalized: The file has a footer and a summary (closed properly).
        log_time_ordered: Records came in log-time order (finalized files only).
        complete: Iteration reached the regular end of the data.
        truncated: Reading stopped early at a torn tail or a corrupt record.
        messages: Records yielded.
        error: Why reading stopped early (``None`` if it did not).
    """

    finalized: bool = False
    log_time_ordered: bool = False
    complete: bool = False
    truncated: bool = False
    messages: int = 0
    error: str | None = None


def _open(path: str | os.PathLike[str]) -> IO[bytes]:
    p = os.fspath(path)
    try:
        f = open(p, "rb")  # noqa: SIM115 (closed by the callers)
    except OSError as e:
        raise UserError(f"{p}: cannot open: {e.strerror}") from None
    if f.read(len(_MAGIC)) != _MAGIC:
        f.close()
        raise UserError(f"{p}: not an MCAP file")
    f.seek(0)
    return f


def _seeking_reader(f: IO[bytes]) -> SeekingReader | None:
    """A SeekingReader if the file is finalized with chunk indexes, else ``None``."""
    try:
        f.seek(0, io.SEEK_END)
        size = f.tell()
        if size < 2 * len(_MAGIC) + _FOOTER_RECORD_SIZE:
            return None
        f.seek(size - len(_MAGIC))
        if f.read(len(_MAGIC)) != _MAGIC:
            return None
        f.seek(size - len(_MAGIC) - _FOOTER_RECORD_SIZE)
        if f.read(1) != bytes([_FOOTER_OPCODE]):
            return None
        f.seek(0)
        reader = SeekingReader(f)
        summary = reader.get_summary()
    except Exception:  # any parse failure means "not finalized": read linearly
        return None
    finally:
        f.seek(0)
    if summary is None:
        return None
    if not summary.chunk_indexes and (
        summary.statistics is None or summary.statistics.message_count
    ):
        return None  # unindexed: SeekingReader would sort everything in memory
    return reader


class Records:
    """Iterable of :class:`Record` with a :class:`ReadStatus` filled in while iterating.

    Iterate once. ``status.finalized`` is known before the first record; the other
    fields once the loop has ended.
    """

    def __init__(self, path: str | os.PathLike[str], topics: Iterable[str] | None = None):
        """Open ``path`` and decide how to read it.

        Raises:
            UserError: Cannot open, or not an MCAP file.
        """
        self.path = os.fspath(path)
        self._topics = None if topics is None else sorted(set(topics))
        self._file = _open(self.path)
        self._reader = _seeking_reader(self._file)
        self.status = ReadStatus(
            finalized=self._reader is not None, log_time_ordered=self._reader is not None
        )
        self._used = False

    def __iter__(self) -> Iterator[Record]:
        if self._used:
            raise RuntimeError(f"{self.path}: Records can be iterated only once")
        self._used = True
        return self._generate()

    def _generate(self) -> Iterator[Record]:
        status = self.status
        try:
            if self._reader is not None:
                it = self._reader.iter_messages(topics=self._topics, log_time_order=True)
            else:
                it = NonSeekingReader(self._file).iter_messages(
                    topics=self._topics, log_time_order=False
                )
            while True:
                try:
                    schema, channel, msg = next(it)
                except StopIteration:
                    status.complete = True
                    return
                except Exception as e:  # torn tail or corruption: stop quietly
                    status.truncated = True
                    kind = f"{type(e).__module__}.{type(e).__name__}".removeprefix("builtins.")
                    status.error = f"{kind}: {e}"
                    return
                status.messages += 1
                yield Record(
                    channel.topic,
                    msg.log_time,
                    msg.publish_time,
                    msg.data,
                    "" if schema is None else schema.name,
                )
        finally:
            self._file.close()

    def close(self) -> None:
        """Close the file without iterating (iteration closes it by itself)."""
        self._file.close()


def iter_records(path: str | os.PathLike[str], topics: Iterable[str] | None = None) -> Records:
    """Records of a log, tolerant of files cut short.

    Args:
        path: MCAP file.
        topics: Topics to keep; ``None`` keeps all.

    Returns:
        :class:`Records`: iterate for ``(topic, log_time_ns, publish_time_ns, data,
        schema_name)`` tuples; read ``.status`` afterwards.

    Raises:
        UserError: Cannot open, or not an MCAP file.
    """
    return Records(path, topics)


def read_metadata(path: str | os.PathLike[str]) -> dict[str, dict[str, str]]:
    """Metadata records ``name → {key: value}`` (a later record of the same name wins).

    Finalized files use the metadata index; others are scanned up to the torn tail.

    Raises:
        UserError: Cannot open, or not an MCAP file.
    """
    f = _open(path)
    out: dict[str, dict[str, str]] = {}
    try:
        reader = _seeking_reader(f)
        it = (reader if reader is not None else NonSeekingReader(f)).iter_metadata()
        while True:
            try:
                m = next(it)
            except StopIteration:
                break
            except Exception:  # torn tail
                break
            out[m.name] = dict(m.metadata)
    finally:
        f.close()
    return out


def channels_of(path: str | os.PathLike[str]) -> dict[str, tuple[str, str, str, bytes]]:
    """Each topic's ``(message_encoding, schema_name, schema_encoding, schema_data)``.

    From the summary of a finalized file, else from a linear scan (up to a torn tail).
    """
    from mcap.records import Channel, Schema  # noqa: PLC0415
    from mcap.stream_reader import StreamReader  # noqa: PLC0415

    schemas: dict[int, Any] = {}
    channels: list[Any] = []
    with _open(path) as f:
        reader = _seeking_reader(f)
        summary = reader.get_summary() if reader is not None else None
        if summary is not None:
            schemas, channels = dict(summary.schemas), list(summary.channels.values())
        else:
            try:
                for rec in StreamReader(f).records:
                    if isinstance(rec, Schema):
                        schemas[rec.id] = rec
                    elif isinstance(rec, Channel):
                        channels.append(rec)
            except Exception:  # torn tail: what was read so far
                pass
    out = {}
    for ch in channels:
        schema = schemas.get(ch.schema_id)
        if schema is None:
            out[ch.topic] = (ch.message_encoding, "", "", b"")
        else:
            out[ch.topic] = (ch.message_encoding, schema.name, schema.encoding, schema.data)
    return out


def decode_record(topic: str, data: bytes, schema_name: str) -> Message | dict[str, Any]:
    """Decode a payload by its schema name.

    ``teleop_msgs/msg/*`` (CDR) → the ``common.messages`` dataclass; any other schema
    (``foxglove.Log``, ``register_json`` channels) → the JSON object as a dict.

    Args:
        topic: Topic, only for error messages.
        data: Payload.
        schema_name: Schema name of the record's channel.

    Raises:
        MessageError: Bytes not valid for the schema, or neither CDR of a known type
            nor a JSON object.
    """
    message_type = by_schema_name(schema_name)
    if message_type is not None:
        try:
            return message_type.decode(data)
        except MessageError as e:
            raise MessageError(f"{topic}: {e}") from None
    try:
        obj = json.loads(data)
    except (ValueError, TypeError):
        obj = None
    if not isinstance(obj, dict):
        raise MessageError(f"{topic}: unknown schema {schema_name!r} and not a JSON object")
    return obj
