"""Live view: the log's topics served over the Foxglove WebSocket protocol (``docs/live.md``).

``--live [HOST:]PORT`` on the stations, the relay, ``teleop-demo`` and ``teleop-replay
play``. A :class:`LiveView` runs a ``foxglove-sdk`` WebSocket server and publishes what
the process records, with the same topics, encodings and schemas as its MCAP log, so the
shipped Foxglove layout works live and on a log alike. :class:`Tee` puts it beside a
recorder: every ``write`` goes to both.

* **Off the loop.** :meth:`LiveView.write` only appends to a deque (like
  :class:`plumbing.recorder.ThreadedRecorder`); a thread hands the messages to the SDK
  every :data:`POLL_S`, in batches with a GIL release between them. The state topics
  (``MasterState``, ``SlaveState``, ``PlayoutState``, ``RelayRecord``) are decimated to
  :data:`STATE_HZ`; commands, feedback, events and phase records go out at full rate.
  ``benchmarks/bench_live.py`` measures the loops with and without a client.
* **Both subprotocol names.** foxglove-sdk 0.30 accepts only ``foxglove.sdk.v1``, the new
  name of the same protocol; Foxglove and Lichtblick versions from before the rename offer
  ``foxglove.websocket.v1`` only. The SDK server therefore listens on an ephemeral
  loopback port, and :class:`_Front` accepts on the user's ``HOST:PORT``, renames the
  subprotocol in the HTTP upgrade request and its response, and then copies bytes both
  ways (the frames are the same).
* **Loopback by default.** ``--live 8765`` binds 127.0.0.1; reach it from another host
  with an SSH tunnel, or bind an address explicitly (``--live 0.0.0.0:8765``): the
  WebSocket has no authentication (``docs/security.md``).

The SDK keeps a per-client backlog (1024 messages) and drops the oldest for a slow client,
so a client never slows the process down.
"""

from __future__ import annotations

import argparse
import collections
import contextlib
import ipaddress
import json
import socket
import sys
import threading
import time
from collections.abc import Mapping
from typing import Any

from common.errors import UserError
from common.messages import (
    MESSAGE_ENCODING,
    SCHEMA_ENCODING,
    MasterState,
    Message,
    PlayoutState,
    RelayRecord,
    SlaveState,
    spec_of,
)
from plumbing.recorder import LOG_SCHEMA, LOG_TOPIC, RecorderStats, _log_json

#: The subprotocol foxglove-sdk speaks, and the name older clients ask for (same protocol).
SUBPROTOCOL = "foxglove.sdk.v1"
LEGACY_SUBPROTOCOL = "foxglove.websocket.v1"
DEFAULT_HOST = "127.0.0.1"
#: Rate the state topics are published at (every n-th message of a 1 kHz stream). [Hz]
STATE_HZ = 100.0
STATE_TYPES: tuple[type, ...] = (MasterState, SlaveState, PlayoutState, RelayRecord)
#: Queue polling period of the publishing thread [s]; messages handed over per GIL hold.
POLL_S = 0.01
BATCH = 32
# Largest HTTP upgrade request or response head the front accepts. [B]
_MAX_HEAD = 16384


def add_live_argument(p: argparse.ArgumentParser) -> None:
    """``--live [HOST:]PORT``: serve the process's topics to Foxglove while it runs."""
    p.add_argument(
        "--live",
        metavar="[HOST:]PORT",
        help="live view for Foxglove (WebSocket, the log's topics; docs/live.md) on this "
        "port, bound to 127.0.0.1 unless HOST is given",
    )


def parse_live(text: str) -> tuple[str, int]:
    """``--live [HOST:]PORT`` -> ``(host, port)``; the host defaults to loopback.

    IPv6 addresses are written in brackets (``[::1]:8765``). Port 0 picks a free one.

    Raises:
        UserError: Not ``[HOST:]PORT`` with a port in 0..65535 and an IP address or name.
    """
    text = str(text).strip()
    host, sep, port_text = text.rpartition(":")
    if not sep:
        host, port_text = DEFAULT_HOST, text
    host = host.strip("[]") if host.startswith("[") else host
    try:
        port = int(port_text)
    except ValueError:
        port = -1
    if not 0 <= port <= 65535 or not host or (":" in host and not text.startswith("[")):
        raise UserError(f"--live {text!r}: expected [HOST:]PORT, e.g. 8765 or 0.0.0.0:8765")
    return host, port


class LiveView:
    """A Foxglove WebSocket server publishing channels registered like a recorder's.

    Has the recorder API the stations and the relay use (``register``, ``register_json``,
    ``write``, ``log_event``, ``flush``, ``add_metadata``, ``close``, ``stats``), so it also
    stands alone where nothing is recorded. The front socket is bound in the constructor:
    a port in use is a :class:`UserError` before anything else starts.

    Args:
        address: ``(host, port)`` from :func:`parse_live`.
        name: Server name shown by Foxglove (the program name).
        state_hz: Rate of the state topics [Hz] (of a 1 kHz stream; 0 = every message).
        rate_hz: Rate of the process's loop [Hz], for the decimation of the state topics.
    """

    def __init__(
        self,
        address: tuple[str, int],
        name: str,
        *,
        state_hz: float = STATE_HZ,
        rate_hz: float = 1000.0,
    ) -> None:
        host, port = address
        self._front = _Front(host, port)  # binds first: a port in use fails here
        try:
            import foxglove  # noqa: PLC0415 (54 MB extension, only with --live)

            self._foxglove = foxglove
            # Quiet: the SDK's info lines name its internal port, and it logs an error for
            # every client that goes away without a close handshake (a closed browser tab).
            foxglove.set_log_level("CRITICAL")
            self._ctx = foxglove.Context()  # kept: a collected context closes its channels
            self._server = foxglove.start_server(
                name=name, host="127.0.0.1", port=0, context=self._ctx
            )
        except Exception as exc:
            self._front.close()
            raise UserError(f"--live: cannot start the Foxglove server: {exc}") from None
        self._front.start(self._server.port)
        self.host, self.port = host, self._front.port
        self._every_state = max(1, round(rate_hz / state_hz)) if state_hz > 0 else 1
        self._channels: list[Any] = []
        self._every: list[int] = []
        self._seen: list[int] = []
        self._queue: collections.deque[tuple[int, int, bytes]] = collections.deque()
        self._published = 0
        self._closed = False
        self._stop = threading.Event()
        self._log_channel = self.register_raw(
            LOG_TOPIC, "foxglove.Log", "jsonschema", json.dumps(LOG_SCHEMA).encode(), "json"
        )
        self._thread = threading.Thread(target=self._run, name="live-view", daemon=True)
        self._thread.start()

    @property
    def url(self) -> str:
        """``ws://HOST:PORT`` of the view."""
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"ws://{host}:{self.port}"

    # -- registration -------------------------------------------------------------------

    def register_raw(
        self, topic: str, schema_name: str, schema_encoding: str, schema: bytes, encoding: str
    ) -> int:
        """A channel with an explicit schema (as an MCAP channel); returns its id."""
        fg = self._foxglove
        channel = fg.Channel(
            topic,
            schema=fg.Schema(name=schema_name, encoding=schema_encoding, data=schema),
            message_encoding=encoding,
            context=self._ctx,
        )
        self._channels.append(channel)
        self._every.append(1)
        self._seen.append(0)
        return len(self._channels) - 1

    def register(self, topic: str, message_type: type[Message]) -> int:
        """A CDR channel of a ``common.messages`` type (state types decimated)."""
        spec = spec_of(message_type)
        cid = self.register_raw(
            topic, spec.schema_name, SCHEMA_ENCODING, spec.schema_data, MESSAGE_ENCODING
        )
        if issubclass(message_type, STATE_TYPES):
            self._every[cid] = self._every_state
        return cid

    def register_json(self, topic: str, schema_name: str, json_schema: Mapping[str, Any]) -> int:
        """A JSON channel described by a JSON schema."""
        schema = json.dumps(json_schema, sort_keys=True).encode()
        return self.register_raw(topic, schema_name, "jsonschema", schema, "json")

    # -- writing (any thread; never blocks) ------------------------------------------------

    def write(
        self, channel_id: int, log_time_ns: int, data: bytes, publish_time_ns: int | None = None
    ) -> None:
        """Queue one message for the clients (``publish_time_ns`` is not sent)."""
        if not self._closed:
            self._queue.append((channel_id, log_time_ns, data))

    def log_event(self, log_time_ns: int, level: str, name: str, message: str) -> None:
        """Queue a ``foxglove.Log`` event on ``/log``."""
        self.write(self._log_channel, log_time_ns, _log_json(log_time_ns, level, name, message))

    def add_metadata(self, name: str, data: Mapping[str, str]) -> None:
        """Metadata is for the log only."""

    def flush(self) -> None:
        """Nothing to flush (the thread publishes every :data:`POLL_S`)."""

    def stats(self) -> RecorderStats:
        """Messages handed to the SDK so far (decimated ones not counted)."""
        return RecorderStats(self._published, 0, 0, 0, None)

    def close(self) -> None:
        """Publish what is queued, stop the thread, the front and the server. Idempotent."""
        if self._closed:
            return
        self._closed = True
        self._stop.set()
        self._thread.join(timeout=5)
        with contextlib.suppress(Exception):
            self._server.stop()  # closes its clients' connections with a handshake first
        self._front.close()

    # -- background -------------------------------------------------------------------------

    def _run(self) -> None:
        while not self._stop.wait(POLL_S):
            self._drain()
        self._drain()

    def _drain(self) -> None:
        q, channels, every, seen = self._queue, self._channels, self._every, self._seen
        while q:
            for _ in range(min(BATCH, len(q))):
                cid, t_ns, data = q.popleft()
                n = seen[cid]
                seen[cid] = n + 1
                if n % every[cid] == 0:
                    channels[cid].log(data, log_time=t_ns)
                    self._published += 1
            time.sleep(0)  # release the GIL for the control loop


class Tee:
    """A recorder and a live view behind one recorder API: each write goes to both.

    The recorder's channel ids are the ids; ``write`` costs one more deque append.
    """

    def __init__(self, recorder: Any, live: LiveView) -> None:
        self.recorder = recorder
        self.live = live
        self.path = getattr(recorder, "path", None)
        self._live_ids: dict[int, int] = {}
        # the recorder's /log channel (ThreadedRecorder wraps a Recorder)
        log_channel = getattr(recorder, "_rec", recorder)._log_channel
        self._live_ids[log_channel] = live._log_channel

    def register(self, topic: str, message_type: type[Message]) -> int:
        """See :meth:`plumbing.recorder.Recorder.register`."""
        cid = self.recorder.register(topic, message_type)
        self._live_ids[cid] = self.live.register(topic, message_type)
        return cid

    def register_json(self, topic: str, schema_name: str, json_schema: Mapping[str, Any]) -> int:
        """See :meth:`plumbing.recorder.Recorder.register_json`."""
        cid = self.recorder.register_json(topic, schema_name, json_schema)
        self._live_ids[cid] = self.live.register_json(topic, schema_name, json_schema)
        return cid

    def write(
        self, channel_id: int, log_time_ns: int, data: bytes, publish_time_ns: int | None = None
    ) -> None:
        """Record, then queue for the live view."""
        self.recorder.write(channel_id, log_time_ns, data, publish_time_ns)
        self.live.write(self._live_ids[channel_id], log_time_ns, data)

    def log_event(self, log_time_ns: int, level: str, name: str, message: str) -> None:
        """Record and show an event."""
        self.recorder.log_event(log_time_ns, level, name, message)
        self.live.log_event(log_time_ns, level, name, message)

    def add_metadata(self, name: str, data: Mapping[str, str]) -> None:
        """Metadata goes to the log."""
        self.recorder.add_metadata(name, data)

    def flush(self) -> None:
        """Flush the recorder."""
        self.recorder.flush()

    def stats(self) -> RecorderStats:
        """The recorder's counters."""
        return self.recorder.stats()

    def close(self) -> None:
        """Close the live view, then the recorder (which may raise)."""
        self.live.close()
        self.recorder.close()


def with_live(recorder: Any, live: LiveView | None) -> Any:
    """The sink of a process: the recorder, the live view, both (:class:`Tee`) or None."""
    if live is None:
        return recorder
    return live if recorder is None else Tee(recorder, live)


def start_live(text: str | None, name: str, rate_hz: float = 1000.0) -> LiveView | None:
    """A :class:`LiveView` for ``--live [HOST:]PORT`` (None without), announced on stderr."""
    if text is None:
        return None
    live = LiveView(parse_live(text), name, rate_hz=rate_hz)
    print(f"{name}: live view on {live.url} (Foxglove WebSocket)", flush=True, file=sys.stderr)
    return live


# --------------------------------------------------------------------------- front


class _Front:
    """The user's listening socket in front of the SDK server (both subprotocol names).

    One thread accepts; each connection gets a thread that forwards the upgrade request
    (renaming :data:`LEGACY_SUBPROTOCOL` to :data:`SUBPROTOCOL`), the response (renaming
    it back), then copies client -> server while a second thread copies server -> client.
    """

    def __init__(self, host: str, port: int) -> None:
        try:
            family = socket.AF_INET6 if _is_ipv6(host) else socket.AF_INET
            self._sock = socket.create_server((host, port), family=family, backlog=16)
        except OSError as exc:
            reason = "port in use" if exc.errno == 98 else (exc.strerror or str(exc))
            raise UserError(f"--live {host}:{port}: cannot listen: {reason}") from None
        self.port = self._sock.getsockname()[1]
        self._backend = 0
        self._closed = False
        self._conns: set[socket.socket] = set()
        self._lock = threading.Lock()
        self._thread = threading.Thread(target=self._accept, name="live-front", daemon=True)

    def start(self, backend_port: int) -> None:
        self._backend = backend_port
        self._thread.start()

    def close(self) -> None:
        self._closed = True
        with contextlib.suppress(OSError):
            self._sock.shutdown(socket.SHUT_RDWR)
        self._sock.close()
        with self._lock:
            conns = list(self._conns)
        for c in conns:
            with contextlib.suppress(OSError):
                c.shutdown(socket.SHUT_RDWR)

    def _accept(self) -> None:
        while not self._closed:
            try:
                client, _ = self._sock.accept()
            except OSError:
                return
            threading.Thread(target=self._serve, args=(client,), daemon=True).start()

    def _serve(self, client: socket.socket) -> None:
        server = None
        try:
            head, rest = _read_head(client)
            head, legacy = _rename(head, LEGACY_SUBPROTOCOL, SUBPROTOCOL, request=True)
            server = socket.create_connection(("127.0.0.1", self._backend), timeout=5)
            server.settimeout(None)
            client.settimeout(None)
            with self._lock:
                self._conns.update((client, server))
            server.sendall(head + rest)
            head, rest = _read_head(server)
            if legacy:
                head, _ = _rename(head, SUBPROTOCOL, LEGACY_SUBPROTOCOL, request=False)
            client.sendall(head + rest)
            back = threading.Thread(target=_copy, args=(server, client), daemon=True)
            back.start()
            _copy(client, server)
            back.join()
        except (OSError, ValueError):
            pass
        finally:
            with self._lock:
                self._conns.discard(client)
                self._conns.discard(server)
            for s in (client, server):
                if s is not None:
                    with contextlib.suppress(OSError):
                        s.close()


def _is_ipv6(host: str) -> bool:
    try:
        return ipaddress.ip_address(host).version == 6
    except ValueError:
        return False


def _read_head(sock: socket.socket) -> tuple[bytes, bytes]:
    """An HTTP head (up to the blank line) and whatever arrived after it."""
    sock.settimeout(10)
    buf = b""
    while b"\r\n\r\n" not in buf:
        chunk = sock.recv(4096)
        if not chunk or len(buf) > _MAX_HEAD:
            raise ValueError("no HTTP head")
        buf += chunk
    end = buf.index(b"\r\n\r\n") + 4
    return buf[:end], buf[end:]


def _rename(head: bytes, old: str, new: str, *, request: bool) -> tuple[bytes, bool]:
    """Replace ``old`` by ``new`` in the Sec-WebSocket-Protocol header (if offered).

    A request that offers ``new`` already is left alone (the server picks it).
    """
    lines = head.split(b"\r\n")
    for i, line in enumerate(lines):
        name, sep, value = line.partition(b":")
        if not sep or name.strip().lower() != b"sec-websocket-protocol":
            continue
        offered = [v.strip() for v in value.decode("latin-1").split(",")]
        if old in offered and (not request or new not in offered):
            offered = [new if v == old else v for v in offered]
            lines[i] = b"Sec-WebSocket-Protocol: " + ", ".join(offered).encode("latin-1")
            return b"\r\n".join(lines), True
    return head, False


def _copy(src: socket.socket, dst: socket.socket) -> None:
    """Copy bytes until either side closes (the GIL is free while blocked)."""
    try:
        while True:
            data = src.recv(65536)
            if not data:
                break
            dst.sendall(data)
    except OSError:
        pass
    finally:
        with contextlib.suppress(OSError):
            dst.shutdown(socket.SHUT_WR)


# --------------------------------------------------------------------------- client


class LiveClient:
    """A Foxglove WebSocket client (``websockets``) that subscribes to every channel.

    Used by ``teleop-demo --live`` to merge its processes' views into one, and by the
    tests. :meth:`receive` returns ``(channel, log_time_ns, payload)`` with ``channel``
    the advertised channel (``topic``, ``encoding``, ``schemaName``, ``schemaEncoding``,
    ``schema``), or None on timeout; channels advertised later are subscribed as they come.

    Args:
        url: ``ws://HOST:PORT``.
        subprotocol: The one to offer (:data:`SUBPROTOCOL` or :data:`LEGACY_SUBPROTOCOL`).
        timeout_s: Connection timeout [s].
    """

    def __init__(self, url: str, subprotocol: str = SUBPROTOCOL, timeout_s: float = 10.0) -> None:
        from websockets.sync.client import connect  # noqa: PLC0415

        self._stack = contextlib.ExitStack()  # websockets >= 17.1 wants a context manager
        self._ws = self._stack.enter_context(
            connect(url, subprotocols=[subprotocol], open_timeout=timeout_s, max_size=None)
        )
        self.subprotocol = self._ws.subprotocol
        self.server_info: dict[str, Any] = {}
        self.channels: dict[int, dict[str, Any]] = {}
        self._subscriptions: dict[int, dict[str, Any]] = {}
        self._next_id = 1

    def receive(self, timeout_s: float) -> tuple[dict[str, Any], int, bytes] | None:
        """The next message of a subscribed channel, or None after ``timeout_s`` [s].

        Raises:
            ConnectionError: The server closed the connection.
        """
        from websockets.exceptions import ConnectionClosed  # noqa: PLC0415

        t_end = time.monotonic() + timeout_s
        while True:
            left = t_end - time.monotonic()
            if left <= 0:
                return None
            try:
                frame = self._ws.recv(timeout=left)
            except TimeoutError:
                return None
            except ConnectionClosed as exc:
                raise ConnectionError(f"live view closed: {exc}") from None
            if isinstance(frame, str):
                self._control(json.loads(frame))
            elif frame[:1] == b"\x01" and len(frame) >= 13:
                sub = int.from_bytes(frame[1:5], "little")
                channel = self._subscriptions.get(sub)
                if channel is not None:
                    return channel, int.from_bytes(frame[5:13], "little"), frame[13:]

    def _control(self, op: dict[str, Any]) -> None:
        if op.get("op") == "serverInfo":
            self.server_info = op
        elif op.get("op") == "advertise":
            subs = []
            for ch in op.get("channels", []):
                self.channels[ch["id"]] = ch
                self._subscriptions[self._next_id] = ch
                subs.append({"id": self._next_id, "channelId": ch["id"]})
                self._next_id += 1
            if subs:
                self._ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
        elif op.get("op") == "unadvertise":
            for cid in op.get("channelIds", []):
                self.channels.pop(cid, None)

    def close(self) -> None:
        """Close the connection."""
        with contextlib.suppress(Exception):
            self._stack.close()


class LiveMerge:
    """Republishes the channels of other live views on one (``teleop-demo --live``).

    One thread per followed view; a channel is keyed by topic, schema and encoding, so
    the ``/log`` events of every process land on one channel.

    Args:
        live: The view to publish on.
    """

    def __init__(self, live: LiveView) -> None:
        self.live = live
        self._ids: dict[tuple[str, str, str], int] = {
            (LOG_TOPIC, "foxglove.Log", "json"): live._log_channel
        }
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self.forwarded = 0

    def follow(self, url: str, skip: tuple[str, ...] = ()) -> None:
        """Republish the channels of the view at ``url``, but topics ending in ``skip``."""
        t = threading.Thread(target=self._follow, args=(url, skip), daemon=True)
        t.start()
        self._threads.append(t)

    def _follow(self, url: str, skip: tuple[str, ...]) -> None:
        try:
            client = LiveClient(url)
        except Exception:  # the process ended before it could be followed
            return
        try:
            while not self._stop.is_set():
                got = client.receive(0.2)
                if got is None:
                    continue
                ch, t_ns, data = got
                if ch["topic"].endswith(skip):
                    continue
                key = (ch["topic"], ch["schemaName"], ch["encoding"])
                with self._lock:
                    cid = self._ids.get(key)
                    if cid is None:
                        cid = self.live.register_raw(
                            ch["topic"],
                            ch["schemaName"],
                            ch["schemaEncoding"],
                            ch["schema"].encode(),
                            ch["encoding"],
                        )
                        self._ids[key] = cid
                self.live.write(cid, t_ns, data)
                self.forwarded += 1
        except Exception:  # the followed process closed its view
            pass
        finally:
            client.close()

    def close(self) -> None:
        """Stop following (after the processes stopped, so their last messages are in)."""
        self._stop.set()
        for t in self._threads:
            t.join(timeout=5)
