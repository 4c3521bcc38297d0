"""Shell pieces shared by the two stations: CLI flags, zenoh client, deadline loop, reports.

Lives in ``slave_station`` because shells may not add to ``common/`` (the functional core);
``master_station`` imports it. Nothing here computes control: see :mod:`common.core`.

* :func:`client_config`: zenoh **client** of the relay (``teleop-netem`` is the router),
  multicast scouting off, ``connect/timeout_ms: -1`` with retry, so the stations and the
  relay can start in any order (``../shared/reference/zenoh.md`` §1.1, §1.2).
* :class:`DeadlineLoop`: absolute-deadline period on ``time.monotonic_ns()``; sleeps to
  the deadline with 1 ns timer slack (``prctl(PR_SET_TIMERSLACK, 1)``), records every
  period's error in a preallocated array and reports once at exit.
* :class:`Reporter`: the loop hands rare human messages (first rejection of a reason) to
  this thread, so nothing is printed from the 1 kHz loop itself.
"""

from __future__ import annotations

import argparse
import array
import collections
import json
import os
import queue
import secrets
import sys
import threading
import time
from collections.abc import Callable
from typing import Any

import numpy as np
import zenoh

from common.cliargs import positive_float
from common.errors import UserError
from common.messages import MessageError
from netem.relay import DEFAULT_LISTEN, set_timer_slack_ns, validate_endpoint, zenoh_config
from netem.security import (
    INSECURE_WARNING,
    has_client_certificate,
    is_tls,
    station_config_path,
)

NS_PER_S = 1_000_000_000
# A period whose length differs from nominal by more than this is "outside tolerance". [ns]
TOLERANCE_NS = 500_000
# Late by more than this: give up catching up and restart the schedule from now. [ns]
# Shorter stalls are caught up (periods run back to back) so that every station keeps
# one period per nominal tick: the delay regulators schedule by seq * period, and a
# skipped stretch of time would time-warp the peer's stream (the SMO's open-loop
# prediction then drifts, see README "Limits").
RESCHEDULE_NS = 2_000_000_000
# GIL switch interval while a loop runs: a waking loop waits at most this long for the GIL
# held by the recorder or a zenoh callback thread (CPython's default is 5 ms). [s]
GIL_SWITCH_S = 0.0001
# Messages the recorder thread writes per GIL hold (~5 us each). [-]
RECORDER_BATCH = 8


def add_station_arguments(p: argparse.ArgumentParser) -> None:
    """The flags both stations share (``--connect``, ``--pair``, ``--config``, ``--set`` ...)."""
    p.add_argument("--connect", default=DEFAULT_LISTEN, help="relay endpoint (default %(default)s)")
    p.add_argument("--pair", default="default", help="station pair name (default %(default)s)")
    p.add_argument("--robot", choices=("pantograph", "scara"), help="robot (default: config)")
    p.add_argument("--record", required=True, help="MCAP file of all traffic and state")
    p.add_argument("--config", help="TOML configuration file")
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="SECTION.KEY=VALUE",
        help="configuration override (repeatable)",
    )
    p.add_argument("--rate-hz", type=positive_float, help="loop rate [Hz] (default: config)")
    p.add_argument(
        "--zenoh-config",
        action=_ZenohConfigAction,
        help="zenoh JSON5 config file (TLS keys etc.)",
    )
    p.add_argument(
        "--security",
        action=_ZenohConfigAction,
        metavar="DIR",
        help="mutual TLS with the identity ROLE.json5 of this teleop-certs directory "
        "(connect with tls/HOST:PORT); default: insecure plain tcp",
    )
    p.add_argument(
        "--rt-priority",
        type=int,
        default=0,
        help="SCHED_FIFO priority of the loop thread (needs CAP_SYS_NICE; 0 = off, default)",
    )


class _ZenohConfigAction(argparse.Action):
    """``--zenoh-config FILE`` or ``--security DIR`` (one of them): both set ``zenoh_config``.

    ``--security DIR`` names the station's mTLS config ``DIR/ROLE.json5`` written by
    ``teleop-certs``, ROLE from the program name (``teleop-master`` -> ``master``).
    """

    def __call__(
        self,
        parser: argparse.ArgumentParser,
        namespace: argparse.Namespace,
        values: Any,
        option_string: str | None = None,
    ) -> None:
        if getattr(namespace, "_zenoh_config_from", None) not in (None, option_string):
            raise UserError("--security and --zenoh-config are mutually exclusive")
        namespace._zenoh_config_from = option_string
        path = str(values)
        if option_string == "--security":
            role = parser.prog.removeprefix("teleop-")
            path = station_config_path(path, role)
            if not os.path.isfile(path):
                raise UserError(f"--security: no {path} (run teleop-certs --stations {role},...)")
            namespace.security = str(values)
        namespace.zenoh_config = path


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
    conf: zenoh.Config, stop: threading.Event, on_wait: Callable[[], None]
) -> zenoh.Session | None:
    """Open the zenoh session in a helper thread, so a signal can still stop the wait.

    Args:
        conf: Client configuration (blocks until the relay answers).
        stop: Set by the signal handler.
        on_wait: Called once if the relay did not answer within 0.5 s.

    Returns:
        The session, or None if ``stop`` was set first.
    """
    endpoints = json.loads(conf.get_json("connect/endpoints"))
    if not all(is_tls(e) for e in endpoints):
        print(f"warning: {INSECURE_WARNING} ({', '.join(endpoints)})", file=sys.stderr, flush=True)
    box: dict[str, Any] = {}
    done = threading.Event()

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
        raise box["error"]
    return box["session"]


def set_realtime(priority: int) -> str:
    """Put the calling thread under SCHED_FIFO ``priority`` (0: leave it); '' or why not."""
    if priority <= 0:
        return ""
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except (OSError, AttributeError, ValueError) as exc:
        return f"cannot use SCHED_FIFO {priority}: {exc}"
    return ""


def set_realtime_threads(priority: int) -> str:
    """SCHED_FIFO ``priority`` for every other Python thread of the process; '' or why not.

    The loop thread waits for the GIL whenever a zenoh callback thread, the recorder or
    the sender holds it. If that holder runs at normal priority, any busy process on the
    host can preempt it while it holds the GIL, and the real-time loop waits a whole
    scheduler slice (priority inversion: 96 % of periods within +-0.5 ms under the flood
    test instead of >= 99 %). Call after the subscribers (and their threads) exist.
    """
    if priority <= 0:
        return ""
    me = threading.get_ident()
    for t in threading.enumerate():
        if t.ident == me or t.native_id is None:
            continue
        try:
            os.sched_setscheduler(t.native_id, os.SCHED_FIFO, os.sched_param(priority))
        except (OSError, AttributeError, ValueError) as exc:
            return f"cannot use SCHED_FIFO {priority} for thread {t.name}: {exc}"
    return ""


def random_epoch() -> int:
    """A random non-zero 63-bit run id (tells a restarted station apart)."""
    return secrets.randbits(63) or 1


class Reporter:
    """A thread printing rare messages handed over by a real-time loop (never blocks it)."""

    def __init__(self, prefix: str) -> None:
        self._prefix = prefix
        self._queue: queue.SimpleQueue[str | None] = queue.SimpleQueue()
        self._thread = threading.Thread(target=self._run, name="reporter", daemon=True)
        self._thread.start()

    def say(self, message: str) -> None:
        """Enqueue one line for stderr."""
        self._queue.put(message)

    def close(self) -> None:
        """Print the backlog and stop."""
        self._queue.put(None)
        self._thread.join(timeout=2.0)

    def _run(self) -> None:
        while True:
            msg = self._queue.get()
            if msg is None:
                return
            print(f"{self._prefix}: {msg}", file=sys.stderr, flush=True)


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


class DeadlineLoop:
    """Fixed-rate loop on absolute deadlines of ``time.monotonic_ns()``.

    Period k starts at ``t0 + k * period`` (sleeping with 1 ns timer slack); a late period
    starts at once, and the schedule catches up unless it is more than
    :data:`RESCHEDULE_NS` behind, then it restarts from now (counted).

    Args:
        period_ns: Nominal period. [ns]
        capacity: Periods whose error is stored for the summary (later ones only counted).
    """

    def __init__(self, period_ns: int, capacity: int = 4_000_000) -> None:
        self.period_ns = int(period_ns)
        self.timer_slack_ok = set_timer_slack_ns(1)
        self._errors = array.array("q", bytes(8 * capacity))
        self._late = array.array("q", bytes(8 * capacity))
        self._capacity = capacity
        self.n = 0  # periods started
        self.reschedules = 0
        self._deadline = 0
        self._prev = 0

    def start(self) -> int:
        """Start the schedule now; returns the first period's start time. [ns]"""
        now = time.monotonic_ns()
        self._deadline = now + self.period_ns
        self._prev = now
        self.n = 1
        return now

    def wait(self) -> tuple[int, int]:
        """Sleep to the next deadline.

        Returns:
            (start time of the new period [ns], its lateness after the deadline [ns]).
        """
        d = self._deadline
        now = time.monotonic_ns()
        if d > now:
            time.sleep((d - now) * 1e-9)
            now = time.monotonic_ns()
        late = now - d
        i = self.n - 1
        if i < self._capacity:
            self._errors[i] = now - self._prev - self.period_ns
            self._late[i] = late
        self.n += 1
        self._prev = now
        if late > RESCHEDULE_NS:
            self.reschedules += 1
            self._deadline = now + self.period_ns
        else:
            self._deadline = d + self.period_ns
        return now, late

    def summary(self) -> dict[str, Any]:
        """Period error figures: ``periods``, ``p50/p99/max_abs_error_s``, ``within_fraction``."""
        m = min(self.n - 1, self._capacity)
        err = np.frombuffer(self._errors, dtype=np.int64, count=m)
        late = np.frombuffer(self._late, dtype=np.int64, count=m)
        if m == 0:
            return {"periods": self.n, "intervals": 0}
        a = np.abs(err)
        return {
            "periods": self.n,
            "intervals": int(m),
            "period_s": self.period_ns / NS_PER_S,
            "p50_abs_error_s": float(np.percentile(a, 50)) / NS_PER_S,
            "p99_abs_error_s": float(np.percentile(a, 99)) / NS_PER_S,
            "max_abs_error_s": float(a.max()) / NS_PER_S,
            "within_tolerance_fraction": float(np.mean(a <= TOLERANCE_NS)),
            "tolerance_s": TOLERANCE_NS / NS_PER_S,
            "late_p99_s": float(np.percentile(late, 99)) / NS_PER_S,
            "reschedules": self.reschedules,
            "timer_slack_1ns": self.timer_slack_ok,
        }


def timing_line(name: str, s: dict[str, Any]) -> str:
    """One human-readable timing summary line."""
    if not s.get("intervals"):
        return f"{name} timing: {s.get('periods', 0)} periods (too few for statistics)"
    return (
        f"{name} timing: {s['periods']} periods, period error |e| p50 "
        f"{s['p50_abs_error_s'] * 1e6:.0f} us, p99 {s['p99_abs_error_s'] * 1e6:.0f} us, "
        f"max {s['max_abs_error_s'] * 1e6:.0f} us, within +-0.5 ms "
        f"{100 * s['within_tolerance_fraction']:.2f} %, reschedules {s['reschedules']}"
    )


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
    express: no batching delay on a 1 kHz stream (zenoh.md Sec. 5.1-5.2).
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
