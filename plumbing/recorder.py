"""MCAP recorder shared by the simulator's command, the stations and the relay.

It opens and writes a file and reads the monotonic clock for its flush timer
(:class:`ThreadedRecorder`); the functional core never imports it.

File layout (``mcap.writer.Writer``; see ``docs/logs.md``): zstd chunks of
``chunk_size`` bytes (1 MiB), metadata records right after the header, all schemas and
channels registered at start-up, summary and indexes written by :meth:`Recorder.close`.
A killed process leaves a file without summary that ``plumbing.logread`` reads up to the
last :meth:`~Recorder.flush`. mcap 1.6.0 does not write an empty chunk, so schemas and
channels registered at start-up reach the disk together with the first flushed
messages; that is enough because no message can be read without them anyway.

Times are integer nanoseconds in whatever time base the caller uses consistently for
``log_time_ns`` (stations use their monotonic clock, the simulator its simulated time).
Payloads of typed channels are the CDR bytes of ``common.messages`` (wire format = log
format); ``/log`` carries ``foxglove.Log`` JSON events that Foxglove's Log panel shows.
"""

from __future__ import annotations

import collections
import contextlib
import json
import operator
import os
import threading
import time
from collections.abc import Mapping
from dataclasses import dataclass
from types import TracebackType
from typing import IO, Any

from mcap.well_known import MessageEncoding, SchemaEncoding
from mcap.writer import CompressionType, Writer

from common.errors import UserError
from common.messages import MESSAGE_ENCODING, SCHEMA_ENCODING, Message, keys, spec_of, topics

__all__ = [
    "LOG_LEVELS",
    "LOG_SCHEMA",
    "LOG_TOPIC",
    "PHASE_SCHEMA",
    "Recorder",
    "RecorderError",
    "RecorderStats",
    "SimSink",
    "ThreadedRecorder",
    "phase_topic",
]

#: Topic of the event channel.
LOG_TOPIC = "/log"
#: ``foxglove.Log`` levels by name (foxglove-sdk ``schemas/jsonschema/Log.json``).
LOG_LEVELS: Mapping[str, int] = {
    "unknown": 0,
    "debug": 1,
    "info": 2,
    "warning": 3,
    "error": 4,
    "fatal": 5,
}
#: JSON schema of ``foxglove.Log``; Foxglove matches the Log panel by this exact name.
LOG_SCHEMA: Mapping[str, Any] = {
    "title": "foxglove.Log",
    "description": "A log message",
    "type": "object",
    "properties": {
        "timestamp": {
            "type": "object",
            "title": "time",
            "properties": {
                "sec": {"type": "integer", "minimum": 0},
                "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999},
            },
            "description": "Timestamp of log message",
        },
        "level": {
            "title": "foxglove.LogLevel",
            "description": "Log level",
            "oneOf": [{"title": k.upper(), "const": v} for k, v in LOG_LEVELS.items()],
        },
        "message": {"type": "string", "description": "Log message"},
        "name": {"type": "string", "description": "Process or node name"},
        "file": {"type": "string", "description": "Filename"},
        "line": {"type": "integer", "minimum": 0, "description": "Line number in the file"},
    },
}

#: JSON schema of the relay's scenario phase records (``teleop/P/relay/phase``): one per
#: phase a direction enters, at the arrival time of the phase's first message.
PHASE_SCHEMA: Mapping[str, Any] = {
    "title": "teleop.ScenarioPhase",
    "type": "object",
    "properties": {
        "direction": {"type": "string", "enum": ["m2s", "s2m"]},
        "phase": {"type": "integer", "minimum": 0, "description": "index, from 0"},
        "phases": {"type": "integer", "minimum": 1, "description": "phases in the scenario"},
        "at_s": {"type": "number", "description": "phase start on the scenario clock [s]"},
        "t_s": {"type": "number", "description": "this message on the scenario clock [s]"},
        "spec": {"type": "string", "description": "the phase's profile"},
    },
}


def phase_topic(pair: str) -> str:
    """Topic of the relay's scenario phase records of station pair ``pair``."""
    return f"teleop/{pair}/relay/phase"


_U64_END = 1 << 64
_LIBRARY = "teleop common.recorder"


class RecorderError(RuntimeError):
    """Recording failed (disk full, closed recorder, background writer died)."""


@dataclass(frozen=True)
class RecorderStats:
    """Counters of one recorder.

    Attributes:
        messages_written: Messages handed to the MCAP writer.
        messages_dropped: Messages not recorded (queue limit or failed writer).
        queue_high_water: Largest backlog seen by the writer thread [messages].
        flushes: Calls of ``Writer.flush()``.
        error: First background error, ``None`` if none.
    """

    messages_written: int
    messages_dropped: int
    queue_high_water: int
    flushes: int
    error: str | None


def _log_json(log_time_ns: int, level: str, name: str, message: str) -> bytes:
    try:
        level_no = LOG_LEVELS[level.lower()]
    except (KeyError, AttributeError):
        raise ValueError(
            f"log level must be one of {', '.join(LOG_LEVELS)}, got {level!r}"
        ) from None
    sec, nsec = divmod(log_time_ns, 1_000_000_000)
    event = {
        "timestamp": {"sec": sec, "nsec": nsec},
        "level": level_no,
        "message": str(message),
        "name": str(name),
        "file": "",
        "line": 0,
    }
    return json.dumps(event, ensure_ascii=False).encode()


def _check_metadata(name: str, data: Mapping[str, str]) -> dict[str, str]:
    if not isinstance(name, str):
        raise TypeError(f"metadata name must be a string, got {type(name).__name__}")
    if not isinstance(data, Mapping) or not all(
        isinstance(k, str) and isinstance(v, str) for k, v in data.items()
    ):
        raise TypeError(f"metadata {name!r} must map strings to strings")
    return dict(data)


class _ClosedOnExit:
    """``with recorder: ...`` closes it."""

    def close(self) -> None:  # pragma: no cover - every recorder defines it
        raise NotImplementedError

    def __enter__(self) -> Any:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()


class Recorder(_ClosedOnExit):
    """Synchronous, thread-safe MCAP recorder (one lock around the writer).

    Use it where a write may take a few µs and, every ``chunk_size`` bytes, a chunk
    compression (≈ 1-5 ms): the simulator, offline tools. Real-time loops use
    :class:`ThreadedRecorder`.

    Example::

        with Recorder("run.mcap", metadata={"config": {"toml": text}}) as rec:
            ch = rec.register("teleop/lab1/m2s/sent", Command)
            rec.flush()
            rec.write(ch, t_ns, cmd.encode())
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        *,
        metadata: Mapping[str, Mapping[str, str]] | None = None,
        chunk_size: int = 1024 * 1024,
    ) -> None:
        """Create the file and write the header, the metadata and the ``/log`` channel.

        Args:
            path: File to create (overwritten if it exists).
            metadata: Metadata records ``name → {key: value}``, e.g. ``{"config":
                {"toml": resolved_config_text}}``.
            chunk_size: Uncompressed chunk size [bytes] before a chunk is written.

        Raises:
            UserError: The file cannot be created.
            TypeError: Metadata is not ``str → {str: str}``.
        """
        if chunk_size <= 0:
            raise ValueError(f"chunk_size must be positive, got {chunk_size}")
        checked = [_check_metadata(n, d) for n, d in (metadata or {}).items()]
        self.path = os.fspath(path)
        self._lock = threading.Lock()
        self._closed = False
        self._channel_ids: set[int] = set()
        self._schema_ids: dict[tuple[str, str, bytes], int] = {}
        self._written = 0
        self._flushes = 0
        try:
            self._file: IO[bytes] = open(self.path, "wb")  # noqa: SIM115 (closed in close())
        except OSError as e:
            raise UserError(f"{self.path}: cannot create log: {e.strerror}") from None
        try:
            self._writer = Writer(
                self._file, chunk_size=chunk_size, compression=CompressionType.ZSTD
            )
            self._writer.start(profile="", library=_LIBRARY)
            for name, data in zip((metadata or {}).keys(), checked, strict=True):
                self._writer.add_metadata(name, data)
            self._log_channel = self._register(
                LOG_TOPIC,
                "foxglove.Log",
                SchemaEncoding.JSONSchema,
                json.dumps(LOG_SCHEMA).encode(),
                MessageEncoding.JSON,
            )
        except BaseException:
            self._file.close()
            raise

    # -- registration ---------------------------------------------------------------

    def _register(
        self, topic: str, schema_name: str, schema_encoding: str, schema: bytes, encoding: str
    ) -> int:
        if not isinstance(topic, str) or not topic:
            raise ValueError(f"topic must be a non-empty string, got {topic!r}")
        with self._lock:
            self._check_open()
            key = (schema_name, schema_encoding, schema)
            schema_id = self._schema_ids.get(key)
            if schema_id is None:
                schema_id = self._writer.register_schema(schema_name, schema_encoding, schema)
                self._schema_ids[key] = schema_id
            channel_id = self._writer.register_channel(topic, encoding, schema_id)
            self._channel_ids.add(channel_id)
            return channel_id

    def register(self, topic: str, message_type: type[Message]) -> int:
        """Register a CDR channel for a ``common.messages`` type.

        Register every channel at start-up, then call :meth:`flush`. Registering later
        is valid MCAP too (the records go into the open chunk).

        Args:
            topic: Topic (key expression), e.g. ``teleop/lab1/m2s/sent``.
            message_type: A class from ``common.messages.MESSAGE_TYPES``.

        Returns:
            Channel id for :meth:`write`.
        """
        spec = spec_of(message_type)
        return self._register(
            topic, spec.schema_name, SCHEMA_ENCODING, spec.schema_data, MESSAGE_ENCODING
        )

    def register_json(self, topic: str, schema_name: str, json_schema: Mapping[str, Any]) -> int:
        """Register a JSON channel described by a JSON schema (``jsonschema``).

        Args:
            topic: Topic, e.g. ``/events``.
            schema_name: Schema name, e.g. ``teleop.Event``.
            json_schema: JSON Schema with ``"type": "object"``.

        Returns:
            Channel id for :meth:`write` (payload: UTF-8 JSON object).
        """
        schema = json.dumps(json_schema, sort_keys=True).encode()
        return self._register(
            topic, schema_name, SchemaEncoding.JSONSchema, schema, MessageEncoding.JSON
        )

    # -- writing --------------------------------------------------------------------

    def _check_open(self) -> None:
        if self._closed:
            raise RecorderError(f"{self.path}: recorder is closed")

    def _check_message(
        self, channel_id: int, log_time_ns: int, data: Any, publish_time_ns: int | None
    ) -> tuple[int, int, bytes, int]:
        """Validate in the caller so a bad argument can never corrupt a chunk."""
        if channel_id not in self._channel_ids:
            raise ValueError(f"unknown channel id {channel_id!r}; register() first")
        log_time_ns = operator.index(log_time_ns)
        publish_time_ns = (
            log_time_ns if publish_time_ns is None else operator.index(publish_time_ns)
        )
        if not (0 <= log_time_ns < _U64_END and 0 <= publish_time_ns < _U64_END):
            raise ValueError(
                f"times must be in [0, 2**64) ns, got {log_time_ns}, {publish_time_ns}"
            )
        if type(data) is not bytes:
            if not isinstance(data, bytearray | memoryview):
                raise TypeError(f"data must be bytes, got {type(data).__name__}")
            data = bytes(data)
        return channel_id, log_time_ns, data, publish_time_ns

    def write(
        self,
        channel_id: int,
        log_time_ns: int,
        data: bytes,
        publish_time_ns: int | None = None,
    ) -> None:
        """Append one message.

        Args:
            channel_id: Id from :meth:`register` or :meth:`register_json`.
            log_time_ns: Time the message was logged (received) [ns].
            data: Encoded payload (copied if not ``bytes``).
            publish_time_ns: Time it was published [ns]; defaults to ``log_time_ns``.
        """
        item = self._check_message(channel_id, log_time_ns, data, publish_time_ns)
        with self._lock:
            self._check_open()
            self._add(item)

    def _add(self, item: tuple[int, int, bytes, int]) -> None:
        """Write one checked message; caller holds the lock."""
        self._writer.add_message(item[0], item[1], item[2], item[3])
        self._written += 1

    def log_event(self, log_time_ns: int, level: str, name: str, message: str) -> None:
        """Write a ``foxglove.Log`` event on ``/log``.

        Args:
            log_time_ns: Event time [ns] (also the ``timestamp`` as ``{sec, nsec}``).
            level: ``debug``, ``info``, ``warning``, ``error``, ``fatal`` or ``unknown``.
            name: Emitting node, e.g. ``master``.
            message: Human-readable text.
        """
        data = _log_json(operator.index(log_time_ns), level, name, message)
        self.write(self._log_channel, log_time_ns, data)

    def add_metadata(self, name: str, data: Mapping[str, str]) -> None:
        """Write a metadata record (e.g. a timing summary at the end of a run).

        Args:
            name: Record name, e.g. ``"summary"``.
            data: String keys and string values.
        """
        checked = _check_metadata(name, data)
        with self._lock:
            self._check_open()
            self._writer.add_metadata(name, checked)

    def flush(self) -> None:
        """Write the open chunk and flush the file (no fsync): a kill loses nothing older."""
        with self._lock:
            self._check_open()
            self._writer.flush()
            self._flushes += 1

    def close(self) -> None:
        """Finish the file (summary, indexes, footer) and close it.

        Idempotent; after an earlier failure it still closes the file, and raises the
        finishing error only once.
        """
        with self._lock:
            if self._closed:
                return
            self._closed = True
            try:
                self._writer.finish()
            finally:
                self._file.close()

    @property
    def closed(self) -> bool:
        """Whether :meth:`close` was called."""
        return self._closed

    def stats(self) -> RecorderStats:
        """Counters so far (no queue: ``queue_high_water`` is 0)."""
        return RecorderStats(self._written, 0, 0, self._flushes, None)


class ThreadedRecorder(_ClosedOnExit):
    """Recorder whose :meth:`write` only enqueues; a background thread writes and flushes.

    For 1 kHz loops: :meth:`write` validates its arguments and appends (≈ 0.3 µs in all) to an
    unbounded ``collections.deque`` (never blocks, never loses a message unless
    ``max_queue`` is set); :meth:`stats` reports the backlog high-water mark. The
    thread drains the queue every ``poll_s``, in batches of ``batch`` messages with a
    GIL release between batches so a control loop waiting for the GIL waits at most
    one batch (≈ 0.2 ms), and calls ``Writer.flush()`` every ``flush_period_s``, which
    bounds what a SIGKILL loses. :meth:`close` drains everything and finishes the file.

    If the background writer fails (disk full), later messages are counted as dropped,
    :meth:`stats` shows the error and :meth:`close` raises :class:`RecorderError`.
    Registration and metadata go straight to the file under the writer lock: do them
    at start-up or end, not inside the loop.
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        *,
        metadata: Mapping[str, Mapping[str, str]] | None = None,
        chunk_size: int = 1024 * 1024,
        flush_period_s: float = 0.25,
        poll_s: float = 0.01,
        batch: int = 64,
        max_queue: int | None = None,
    ) -> None:
        """Create the file and start the writer thread.

        Args:
            path: File to create (overwritten if it exists).
            metadata: Metadata records, as for :class:`Recorder`.
            chunk_size: Uncompressed chunk size [bytes].
            flush_period_s: Period of ``Writer.flush()`` [s] (loss window on SIGKILL).
            poll_s: Queue polling period of the writer thread [s].
            batch: Messages written between two GIL releases.
            max_queue: Backlog above which messages are dropped and counted;
                ``None`` = unbounded.

        Raises:
            UserError: The file cannot be created.
        """
        if not (flush_period_s > 0 and poll_s > 0 and batch > 0):
            raise ValueError("flush_period_s, poll_s and batch must be positive")
        self._rec = Recorder(path, metadata=metadata, chunk_size=chunk_size)
        self.path = self._rec.path
        self._queue: collections.deque[tuple[int, int, bytes, int]] = collections.deque()
        self._max_queue = max_queue
        self._flush_period_s = flush_period_s
        self._poll_s = poll_s
        self._batch = batch
        self._drain_lock = threading.Lock()
        self._count_lock = threading.Lock()
        self._stop = threading.Event()
        self._error: BaseException | None = None
        self._dropped = 0
        self._high_water = 0
        self._closed = False
        self._thread = threading.Thread(
            target=self._run, name=f"recorder:{os.path.basename(self.path)}", daemon=True
        )
        self._thread.start()

    # -- same API as Recorder -------------------------------------------------------

    def register(self, topic: str, message_type: type[Message]) -> int:
        """See :meth:`Recorder.register`."""
        return self._rec.register(topic, message_type)

    def register_json(self, topic: str, schema_name: str, json_schema: Mapping[str, Any]) -> int:
        """See :meth:`Recorder.register_json`."""
        return self._rec.register_json(topic, schema_name, json_schema)

    def write(
        self,
        channel_id: int,
        log_time_ns: int,
        data: bytes,
        publish_time_ns: int | None = None,
    ) -> None:
        """Enqueue one message (arguments as :meth:`Recorder.write`); never blocks.

        Raises:
            ValueError: Unknown channel or time out of range (checked here, not later).
            TypeError: ``data`` is not bytes-like.
            RecorderError: The recorder is closed.
        """
        item = self._rec._check_message(channel_id, log_time_ns, data, publish_time_ns)
        if self._closed:
            raise RecorderError(f"{self.path}: recorder is closed")
        if self._error is not None or (
            self._max_queue is not None and len(self._queue) >= self._max_queue
        ):
            with self._count_lock:
                self._dropped += 1
            return
        self._queue.append(item)

    def log_event(self, log_time_ns: int, level: str, name: str, message: str) -> None:
        """Enqueue a ``foxglove.Log`` event (see :meth:`Recorder.log_event`)."""
        data = _log_json(operator.index(log_time_ns), level, name, message)
        self.write(self._rec._log_channel, log_time_ns, data)

    def add_metadata(self, name: str, data: Mapping[str, str]) -> None:
        """Write a metadata record now (see :meth:`Recorder.add_metadata`)."""
        self._rec.add_metadata(name, data)

    def flush(self) -> None:
        """Write everything enqueued so far and flush the file (blocks; not for loops)."""
        self._drain()
        self._flush_file()
        self._raise_if_failed()

    def close(self) -> None:
        """Stop the thread, write the backlog, finish and close the file.

        Idempotent. Raises :class:`RecorderError` (once) if messages were lost to a
        background failure.
        """
        if self._closed:
            return
        self._closed = True
        self._stop.set()
        if self._thread is not threading.current_thread():
            self._thread.join()
        if self._error is None:
            try:
                self._drain()
            except Exception as e:
                self._error = e
        if self._error is None:
            self._rec.close()
            return
        with contextlib.suppress(Exception):  # file already damaged: report the first error
            self._rec.close()
        self._raise_if_failed()

    @property
    def closed(self) -> bool:
        """Whether :meth:`close` was called."""
        return self._closed

    @property
    def backlog(self) -> int:
        """Messages enqueued but not yet written."""
        return len(self._queue)

    def stats(self) -> RecorderStats:
        """Counters so far, including the backlog high-water mark."""
        inner = self._rec.stats()
        return RecorderStats(
            messages_written=inner.messages_written,
            messages_dropped=self._dropped + (len(self._queue) if self._error else 0),
            queue_high_water=self._high_water,
            flushes=inner.flushes,
            error=None if self._error is None else f"{type(self._error).__name__}: {self._error}",
        )

    # -- background -----------------------------------------------------------------

    def _raise_if_failed(self) -> None:
        if self._error is not None:
            lost = self._dropped + len(self._queue)
            raise RecorderError(
                f"{self.path}: recording failed ({type(self._error).__name__}: "
                f"{self._error}); {lost} messages lost"
            ) from self._error

    def _drain(self) -> None:
        """Write the whole backlog, ``batch`` messages per lock hold, yielding the GIL."""
        q, rec, batch = self._queue, self._rec, self._batch
        with self._drain_lock:
            n = len(q)
            if n > self._high_water:
                self._high_water = n
            while q:
                with rec._lock:
                    rec._check_open()
                    for _ in range(min(batch, len(q))):
                        rec._add(q.popleft())
                time.sleep(0)  # release the GIL for the control loop

    def _flush_file(self) -> None:
        with self._drain_lock:
            self._rec.flush()

    def _run(self) -> None:
        next_flush = time.monotonic() + self._flush_period_s
        try:
            while not self._stop.wait(self._poll_s):
                self._drain()
                now = time.monotonic()
                if now >= next_flush:
                    self._flush_file()
                    next_flush = max(next_flush + self._flush_period_s, now)
        except BaseException as e:  # recorded, surfaced by stats() and close()
            self._error = e


class SimSink:
    """A :data:`common.sim.Sink` writing every message of a simulated run to a recorder.

    The roles of :data:`common.sim.TOPIC_ROLES` become the station pair's topics, so the
    log is what the stations and the relay would have recorded.

    Args:
        recorder: A :class:`Recorder` (or :class:`ThreadedRecorder`).
        pair: Station pair of the topics.
    """

    def __init__(self, recorder: Any, pair: str = "default") -> None:
        from common.sim import TOPIC_ROLES  # noqa: PLC0415

        table = topics(pair)
        k = keys(pair)
        self._write = recorder.write
        self._channels = [
            recorder.register(getattr(k, role), table[getattr(k, role)]) for role in TOPIC_ROLES
        ]

    def __call__(self, role: int, log_time_ns: int, message: Message) -> None:
        """Record one message of ``role`` at ``log_time_ns``."""
        self._write(self._channels[role], log_time_ns, message.encode())
