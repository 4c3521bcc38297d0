"""Zenoh for the stations, the relay and the tools: configs, endpoints, sessions, I/O.

* :func:`zenoh_config`: the relay (a router) or a client, multicast scouting off, a 1 s
  lease, TX queues for express 1 kHz streams; :func:`client_config` for a station: a
  client of the relay that waits for it forever (so the processes start in any order).
* :class:`Inbox`: a subscriber callback that decodes and enqueues, never blocking;
  :class:`Sender`: publishes from its own thread, so a stuck link never stalls a loop.

Settings and measured behaviour: ``docs/zenoh.md``.
"""

from __future__ import annotations

import collections
import json
import re
import sys
import threading
import time
from collections.abc import Callable
from typing import Any

import zenoh

from common.errors import UserError
from common.messages import MessageError
from plumbing.realtime import set_realtime, set_timer_slack_ns
from plumbing.security import INSECURE_WARNING, has_client_certificate, is_tls

DEFAULT_LISTEN = "tcp/127.0.0.1:7447"
# Link lease of the relay and the stations [ms] (zenoh's default, for comparison).
LEASE_MS = 1000
_ZENOH_DEFAULT_LEASE_MS = 10_000
_ZENOH_DEFAULT_WAIT_BEFORE_CLOSE_US = 5_000_000

_ENDPOINT_RE = re.compile(
    r"^(?P<proto>tcp|udp|tls|quic)/"
    r"(?P<host>\[[0-9A-Fa-f:.]+\]|[A-Za-z0-9](?:[A-Za-z0-9.-]*[A-Za-z0-9])?)"
    r":(?P<port>[0-9]{1,5})(?:[?#].*)?$"
)


def validate_endpoint(text: str) -> str:
    """Check a Zenoh endpoint of the form ``tcp/HOST:PORT`` (also ``udp``, ``tls``, ``quic``).

    Args:
        text: Endpoint, e.g. ``tcp/127.0.0.1:7447`` or ``tls/[::1]:7447``; zenoh
            ``?metadata`` / ``#config`` suffixes are allowed.

    Returns:
        The endpoint unchanged.

    Raises:
        UserError: Not of that form or port out of range.
    """
    m = _ENDPOINT_RE.match(text or "")
    if m is None:
        raise UserError(
            f"bad endpoint {text!r}: expected tcp/HOST:PORT, udp/HOST:PORT, tls/HOST:PORT "
            "or quic/HOST:PORT"
        )
    if int(m.group("port")) > 65535:
        raise UserError(f"bad endpoint {text!r}: port must be in 0..65535")
    return text


def zenoh_config(
    mode: str, *, listen: str | None = None, connect: str | None = None, path: str | None = None
) -> zenoh.Config:
    """Zenoh config of the relay (router) or of a client, multicast scouting off.

    Args:
        mode: ``"router"`` or ``"client"``.
        listen: Endpoint to listen on.
        connect: Endpoint to connect to.
        path: Optional JSON5 file loaded first.
    """
    try:
        conf = zenoh.Config.from_file(path) if path else zenoh.Config()
    except (zenoh.ZError, OSError) as exc:
        raise UserError(f"cannot load zenoh config {path!r}: {exc}") from None
    conf.insert_json5("mode", json.dumps(mode))
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("scouting/gossip/enabled", "false")
    if listen is not None:
        conf.insert_json5("listen/endpoints", json.dumps([listen]))
    else:
        conf.insert_json5("listen/endpoints", "[]")
    if connect is not None:
        conf.insert_json5("connect/endpoints", json.dumps([connect]))
    # A 1 s lease (zenoh's default is 10 s; a config file's own value is kept): every node
    # announces it, so both ends of a partitioned link expire it within ~1 s, and a client
    # cut off from the relay starts reconnecting while the link is still down instead of
    # waiting for TCP retransmissions after it heals (docs/zenoh.md).
    if json.loads(conf.get_json("transport/link/tx/lease")) == _ZENOH_DEFAULT_LEASE_MS:
        conf.insert_json5("transport/link/tx/lease", str(LEASE_MS))
    # A BLOCK put stuck on a dead link keeps the transport open (and the lease from
    # expiring) until wait_before_close: 5 s by default, measured in the partition test.
    # Close such a link after one lease instead.
    block = "transport/link/tx/queue/congestion_control/block/wait_before_close"
    if json.loads(conf.get_json(block)) == _ZENOH_DEFAULT_WAIT_BEFORE_CLOSE_US:
        conf.insert_json5(block, str(LEASE_MS * 1000))
    # Express puts need a TX batch each; 16 instead of 2 avoids drops under short stalls.
    for prio in ("real_time", "interactive_high", "interactive_low", "data_high", "data"):
        conf.insert_json5(f"transport/link/tx/queue/size/{prio}", "16")
    return conf


def client_config(endpoint: str, path: str | None = None) -> zenoh.Config:
    """Zenoh client config for a station: connect to the relay, wait for it forever.

    Args:
        endpoint: Relay endpoint, e.g. ``tcp/127.0.0.1:7447``.
        path: Optional zenoh JSON5 file loaded first (TLS, credentials).

    Raises:
        UserError: Bad endpoint or config file.
    """
    validate_endpoint(endpoint)
    conf = zenoh_config("client", connect=endpoint, path=path)
    if has_client_certificate(conf) and not is_tls(endpoint):
        raise UserError(f"a TLS identity needs a tls/HOST:PORT endpoint, got {endpoint!r}")
    conf.insert_json5("connect/timeout_ms", "-1")
    conf.insert_json5(
        "connect/retry",
        json.dumps({"period_init_ms": 200, "period_max_ms": 500, "period_increase_factor": 2}),
    )
    # Announce a short lease so the relay notices a vanished station within ~1 s.
    conf.insert_json5("transport/link/tx/lease", "1000")
    return conf


def open_session(
    conf: zenoh.Config,
    stop: threading.Event,
    on_wait: Callable[[], None],
    timeout_s: float = 0.0,
) -> zenoh.Session | None:
    """Open the zenoh session in a helper thread, so a signal can still stop the wait.

    Args:
        conf: Client configuration (blocks until the relay answers).
        stop: Set by the signal handler.
        on_wait: Called once if the relay did not answer within 0.5 s.
        timeout_s: Give up after this long [s] (zenoh's ``connect/timeout_ms``, so its
            retries stop too); 0 = the configuration's own timeout (a station's: none).

    Returns:
        The session, or None if ``stop`` was set first.

    Raises:
        TimeoutError: No relay answered within ``timeout_s``.
        zenoh.ZError: Zenoh could not open the session for another reason.
    """
    endpoints = json.loads(conf.get_json("connect/endpoints"))
    if not all(is_tls(e) for e in endpoints):
        print(f"warning: {INSECURE_WARNING} ({', '.join(endpoints)})", file=sys.stderr, flush=True)
    if timeout_s > 0:
        conf.insert_json5("connect/timeout_ms", str(max(1, round(timeout_s * 1000))))
    box: dict[str, Any] = {}
    done = threading.Event()
    t_start = time.monotonic()

    def run() -> None:
        try:
            box["session"] = zenoh.open(conf)
        except Exception as exc:  # reported by the caller
            box["error"] = exc
        done.set()

    threading.Thread(target=run, name="zenoh-open", daemon=True).start()
    if not done.wait(0.5):
        on_wait()
        while not done.wait(0.1):
            if stop.is_set():
                return None
    if "error" in box:
        if timeout_s > 0 and time.monotonic() - t_start >= timeout_s:
            where = ", ".join(endpoints)
            raise TimeoutError(f"no relay answered at {where} within {timeout_s:g} s") from None
        raise box["error"]
    return box["session"]


class Inbox:
    """Subscriber callback target: decode and enqueue, never block (a deque append).

    Items are ``(local receive time [ns], bytes, decoded message or None if malformed)``.
    """

    def __init__(self, message_type: Any) -> None:
        self.decode = message_type.decode
        self.items: collections.deque[tuple[int, bytes, Any]] = collections.deque()

    def on_sample(self, sample: zenoh.Sample) -> None:
        """Zenoh callback: local receive time, bytes, decoded message."""
        t = time.monotonic_ns()
        data = sample.payload.to_bytes()
        try:
            msg = self.decode(data)
        except MessageError:
            msg = None
        self.items.append((t, data, msg))


def wait_for_relay(
    pub: zenoh.Publisher, stop: threading.Event, on_wait: Callable[[], None], timeout_s: float = 0.0
) -> bool:
    """Block until ``pub`` has a matching subscriber: the relay's ``teleop/*/DIR/sent``.

    The relay's router accepts clients before its subscribers are declared; whatever a
    station publishes in that window (up to ~0.3 s on a loaded host) has no route and is
    silently discarded, and the stations already see each other's liveliness tokens.

    Args:
        pub: The station's ``.../sent`` publisher.
        stop: Set by the signal handler.
        on_wait: Called once if no subscriber matched within 0.2 s.
        timeout_s: Give up after this long [s]; 0 = wait until ``stop``.

    Returns:
        Whether a subscriber matched (False: stopped or timed out).
    """
    t_end = time.monotonic() + timeout_s if timeout_s > 0 else float("inf")
    t_say = time.monotonic() + 0.2
    said = False
    while not pub.matching_status.matching:
        if stop.is_set() or time.monotonic() > t_end:
            return False
        if not said and time.monotonic() > t_say:
            on_wait()
            said = True
        stop.wait(0.005)
    return True


def declare_station_io(
    session: zenoh.Session, receive_key: str, message_type: Any, send_key: str
) -> tuple[Inbox, zenoh.Subscriber, zenoh.Publisher]:
    """The station's subscriber (into an :class:`Inbox`) and its 1 kHz publisher.

    The publisher uses BLOCK: DROP gave up after zenoh's 1 ms ``wait_before_drop`` while
    the TX thread was starved by CPU load (215 of 10,000 commands lost on one run); and
    express: no batching delay on a 1 kHz stream (docs/zenoh.md).
    """
    inbox = Inbox(message_type)
    sub = session.declare_subscriber(receive_key, inbox.on_sample)
    pub = session.declare_publisher(
        send_key,
        express=True,
        congestion_control=zenoh.CongestionControl.BLOCK,
        encoding=zenoh.Encoding.APPLICATION_CDR,
    )
    return inbox, sub, pub


class Sender:
    """Publishes from its own thread, so a blocking ``put`` never stalls the 1 kHz loop.

    The stations publish with ``CongestionControl.BLOCK`` (no loss under CPU load). When
    a link dies without FIN/RST (partition), zenoh's TX queue fills before the lease
    expires and a BLOCK ``put`` then waits up to ``wait_before_close`` (5 s): in the loop
    that froze the slave for 5.0 s in the partition test. Here only this thread waits; the
    loop appends to a bounded queue (drop-oldest beyond ``capacity``, counted) and goes on.

    Args:
        pub: The station's publisher.
        capacity: Messages queued at most (1 s at 1 kHz). [-]
        rt_priority: SCHED_FIFO priority of the thread, as the loop's; 0 = normal.
    """

    def __init__(self, pub: zenoh.Publisher, capacity: int = 1000, rt_priority: int = 0) -> None:
        self._pub = pub
        self._queue: collections.deque[bytes] = collections.deque()
        self._capacity = capacity
        self._wake = threading.Event()
        self._stop = False
        self._rt_priority = rt_priority
        self.dropped = 0  # queue overflow (the sender was stuck) [messages]
        self.errors = 0  # put raised (session closing) [messages]
        self.max_backlog = 0
        self._thread = threading.Thread(target=self._run, name="sender", daemon=True)
        self._thread.start()

    def put(self, data: bytes) -> None:
        """Enqueue one payload (never blocks)."""
        q = self._queue
        if len(q) >= self._capacity:
            q.popleft()
            self.dropped += 1
        q.append(data)
        self._wake.set()

    def close(self, timeout_s: float = 1.0) -> None:
        """Send the backlog (up to ``timeout_s``) and stop the thread."""
        self._stop = True
        self._wake.set()
        self._thread.join(timeout_s)

    def _run(self) -> None:
        set_timer_slack_ns(1)
        set_realtime(self._rt_priority)
        q, put, wake = self._queue, self._pub.put, self._wake
        while True:
            wake.wait()
            wake.clear()
            n = len(q)
            if n > self.max_backlog:
                self.max_backlog = n
            while q:
                data = q.popleft()
                try:
                    put(data)
                except zenoh.ZError:
                    self.errors += 1
            if self._stop:
                return
