"""``teleop-netem``: the delay relay between the master and slave stations.

A Zenoh **router** (stations connect as clients, so no traffic can bypass it; multicast
scouting off). For every station pair P it subscribes ``teleop/P/m2s/sent`` and
``teleop/P/s2m/sent``, holds each message for the delay its direction's profile draws
(:func:`common.channel.draw_detailed` and :class:`common.channel.DelayLine`, the code the
simulator runs) and republishes the bytes unchanged, with their encoding, attachment,
priority and timestamp, on ``.../delivered`` (express). The relay never decodes payloads.

Threads (``docs/relay.md``):

* Zenoh subscriber callbacks take ``t_in = monotonic_ns()``, draw under one short lock,
  push onto the delay line and notify the release thread only when the head changed.
  They never wait for anything but that lock; recording only enqueues.
* ONE release thread sleeps on a ``threading.Condition`` until the head deadline, with
  1 ns timer slack (``prctl(PR_SET_TIMERSLACK, 1)``), no busy-waiting, then publishes
  everything due in deadline order. Late messages go out at once and their lateness
  (actual minus scheduled release) is counted.
* Bounded: the delay line holds ``--capacity`` messages (drop-newest, counted), the
  recorder queue ``--record-queue`` (counted).
* Size limit (``--max-payload-bytes``, default 4096): larger payloads are not forwarded
  and are counted (``oversize``); forwarding a 1 MiB payload would hold a station's link
  for milliseconds and delay the real traffic queued behind it.
* Rate limit (``--max-rate-hz``): per stream (pair and direction) the relay estimates
  the arrival rate (last 0.2 s window, or the current one, counted over at least 0.1 s, if
  higher) and, above the limit, sheds each arriving message at random with probability
  ``1 - limit / rate`` before the delay draw, so the stream keeps about ``limit``
  messages/s. Random, not a
  token bucket: a token bucket shed the master's 1 kHz commands *every* time for over
  0.2 s when their phase locked onto a 10 kHz flood's bursts (the slave's watchdog
  fired); at random each of the master's commands passes with ``limit / rate``
  independently. Shed messages are counted (``shed``, not part of ``in``) and not
  recorded, so a flood cannot fill the recorder either. A
  stream that sheds is reported once a second on stderr and as an MCAP event. The relay
  does not decode payloads or know the publisher, so it sheds a flood and the legitimate
  station on the same key alike; access control (``--security``) keeps unauthorized
  publishers off the command key in the first place. Publishers use ``congestion_control=DROP``
  by default, so a slow or stuck consumer cannot stall the release thread (a put gives up
  after zenoh's ``wait_before_drop``, 1 ms); the TX queues are enlarged to 16 batches,
  which removes express-mode drops in practice (``docs/zenoh.md``).

Runtime profile changes (no restart): a query or a put on ``teleop/@netem/profile`` with
JSON ``{"direction": "m2s"|"s2m"|"both", "spec": SPEC, "pair": P (optional)}`` (or
``"profile": <common.channel.describe() dict>`` instead of ``spec``). The swap is atomic and
applies to messages arriving after it; in-flight messages keep their release times (in
``independent`` mode new messages may overtake them after a delay decrease, in ``fifo`` mode
they queue behind them). Without ``pair`` the change sets the direction's default and
applies to every pair. A ``spec`` that names a file is refused (the relay reads no file a
request names; ``teleop-netem set`` sends profiles parsed). A query gets the applied
profiles as its reply (or an error); a put is acknowledged on
``teleop/@netem/profile/ack``. Each change is logged on stderr and as an MCAP event. An
empty query returns the current profiles and counters.

Usage::

    teleop-netem [--listen tcp/127.0.0.1:7447] [--delay SPEC|FILE.toml]
                 [--delay-m2s SPEC] [--delay-s2m SPEC] [--scenario FILE.toml]
                 [--seed N] [--pair P ...]
                 [--record PATH.mcap] [--security DIR (with --listen tls/HOST:PORT)]
                 [--max-rate-hz 3000] [--max-payload-bytes 4096] [--capacity 8192]
    teleop-netem set --connect tcp/127.0.0.1:7447 [--pair P] [--direction both]
                     (--delay SPEC | --scenario FILE.toml) [--security DIR [--role admin]]

With ``--security`` the relay's access control lets only the ``admin`` certificate (made by
``teleop-certs``) query the admin key; a request under another role gets no reply (zenoh's
denials are silent), which ``teleop-netem set`` reports as a refusal (exit 2).
"""

from __future__ import annotations

import argparse
import array
import contextlib
import json
import logging
import math
import random
import sys
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import zenoh

from common.channel.models import (
    DEFAULT_CAPACITY,
    DEFAULT_SPEC,
    ChannelRngs,
    ChannelState,
    DelayLine,
    Profile,
    Scenario,
    draw_detailed,
)
from common.channel.spec import (
    DIRECTIONS,
    SCENARIO_PREFIX,
    describe,
    format_spec,
    parse_profile_argument,
    profile_from_dict,
)
from common.errors import UserError
from common.messages import DIRECTION_M2S, DIRECTION_S2M, RelayRecord, keys, topics, validate_pair
from common.metrics import json_safe
from plumbing.cliargs import (
    UserErrorParser,
    add_connect_argument,
    error_text,
    guarded,
    nonneg_float,
    nonneg_int,
    positive_float,
    positive_int,
)
from plumbing.files import load_profiles
from plumbing.live import add_live_argument, start_live, with_live
from plumbing.pki import client_tls
from plumbing.realtime import (
    install_shutdown_signals,
    set_realtime,
    set_realtime_threads,
    set_timer_slack_ns,
)
from plumbing.security import (
    ADMIN,
    ADMIN_KEY,
    INSECURE_WARNING,
    apply_relay_security,
    is_tls,
    load_identity,
)
from plumbing.supervise import end_with_parent
from plumbing.zenoh_io import DEFAULT_LISTEN, validate_endpoint, zenoh_config

log = logging.getLogger("teleop-netem")

ACK_KEY = "teleop/@netem/profile/ack"
NODE_NAME = "netem"
PROG = "teleop-netem"
_DIRECTION_CODE = {"m2s": DIRECTION_M2S, "s2m": DIRECTION_S2M}
# Messages the recorder thread writes per GIL hold (~5 us each). [-]
RECORDER_BATCH = 8
# Rate limit per stream: 3x the stations' 1 kHz [messages/s]; arrival-rate window [ns];
# shortest span a rate is estimated over [ns]. A 1 kHz stream that catches up after a stall
# of S ms brings at most 100 + S messages into 100 ms: stalls up to 200 ms are no flood (a
# demo run shed 23 commands after a 143 ms stall with 50 ms); a 10 kHz flood is caught
# after about 30 ms.
DEFAULT_MAX_RATE_HZ = 3000.0
# Larger payloads are not forwarded (teleop messages are at most a few hundred bytes). [B]
DEFAULT_MAX_PAYLOAD_BYTES = 4096
_RATE_WINDOW_NS = 200_000_000
_RATE_MIN_SPAN_NS = 100_000_000
# Per-direction cap on stored lateness / delay samples for percentiles (~1.4 h at 1 kHz).
_MAX_SAMPLES = 5_000_000

# --------------------------------------------------------------------------- statistics


@dataclass
class DirectionStats:
    """Counters of one direction over all pairs (mutated under the relay lock)."""

    n_in: int = 0
    n_out: int = 0
    lost: int = 0
    dropped: int = 0
    shed: int = 0
    oversize: int = 0
    duplicated: int = 0
    publish_errors: int = 0
    lateness_ns: array.array = field(default_factory=lambda: array.array("q"))
    realized_ns: array.array = field(default_factory=lambda: array.array("q"))
    # Welford running moments of the realized delay [s]
    _n: int = 0
    _mean: float = 0.0
    _m2: float = 0.0
    max_lateness_ns: int = 0

    def add_release(self, lateness_ns: int, realized_ns: int) -> None:
        """Account one released copy."""
        self.n_out += 1
        if lateness_ns > self.max_lateness_ns:
            self.max_lateness_ns = lateness_ns
        if len(self.lateness_ns) < _MAX_SAMPLES:
            self.lateness_ns.append(lateness_ns)
            self.realized_ns.append(realized_ns)
        x = realized_ns * 1e-9
        self._n += 1
        d = x - self._mean
        self._mean += d / self._n
        self._m2 += d * (x - self._mean)

    def summary(self) -> dict[str, Any]:
        """JSON-able figures: counts, lateness percentiles [s], realized delay mean/std [s]."""
        lat = sorted(self.lateness_ns)

        def pct(q: float) -> float:
            if not lat:
                return math.nan
            return lat[min(len(lat) - 1, int(q * (len(lat) - 1) + 0.5))] * 1e-9

        std = math.sqrt(self._m2 / (self._n - 1)) if self._n > 1 else math.nan
        return {
            "in": self.n_in,
            "out": self.n_out,
            "lost": self.lost,
            "dropped": self.dropped,
            "shed": self.shed,
            "oversize": self.oversize,
            "duplicated": self.duplicated,
            "publish_errors": self.publish_errors,
            "lateness_p50_s": pct(0.50),
            "lateness_p99_s": pct(0.99),
            "lateness_max_s": self.max_lateness_ns * 1e-9 if lat else math.nan,
            "delay_mean_s": self._mean if self._n else math.nan,
            "delay_std_s": std,
        }


@dataclass
class Stream:
    """One direction of one station pair."""

    pair: str
    direction: str
    delivered_key: str
    rngs: ChannelRngs
    profile: Profile
    state: ChannelState = field(default_factory=ChannelState)
    next_seq: int = 0
    # recorder channel ids (sent, delivered, relay record, scenario phase), None without
    # recording
    channels: tuple[int, int, int, int] | None = None
    publishers: dict[int, zenoh.Publisher] = field(default_factory=dict)
    # arrival-rate estimate of the rate limit: window start [ns], arrivals in it, the
    # previous window's rate [messages/ns]; the RNG of the shedding decisions
    window_ns: int = 0
    window_count: int = 0
    prev_rate_per_ns: float = 0.0
    shed_rng: random.Random = field(default_factory=random.Random)
    shed: int = 0
    shed_reported: int = 0


# --------------------------------------------------------------------------- relay


class Relay:
    """Delay relay on an open zenoh session (the process's router).

    Args:
        session: Open zenoh session (router mode).
        profiles: Default profile per direction (``{"m2s": ..., "s2m": ...}``).
        seed: Run seed; each (pair, direction) derives its own streams.
        pairs: Pairs to serve; empty = any pair seen.
        capacity: Delay line bound [messages] (drop-newest when full).
        recorder: A ``common.recorder.ThreadedRecorder`` or None.
        congestion: Zenoh congestion control of the republishers.
        rt_priority: SCHED_FIFO priority of the release thread; 0 = normal scheduling.
        max_rate_hz: Per-stream intake rate limit [messages/s]; 0 = unlimited.
        clock_ns: Monotonic clock [ns] (injectable for tests).
    """

    def __init__(
        self,
        session: zenoh.Session,
        profiles: dict[str, Profile],
        *,
        seed: int = 0,
        pairs: Sequence[str] = (),
        capacity: int = DEFAULT_CAPACITY,
        recorder: Any = None,
        congestion: zenoh.CongestionControl = zenoh.CongestionControl.DROP,
        rt_priority: int = 0,
        max_rate_hz: float = 0.0,
        max_payload_bytes: int = 0,
        clock_ns: Callable[[], int] = time.monotonic_ns,
    ) -> None:
        self.session = session
        self.seed = seed
        self.pairs = tuple(pairs)
        self.recorder = recorder
        self.congestion = congestion
        self.rt_priority = rt_priority
        self.max_rate_hz = float(max_rate_hz)
        self.max_payload_bytes = int(max_payload_bytes)
        self._clock_ns = clock_ns
        self._defaults = dict(profiles)
        self._pair_overrides: dict[tuple[str, str], Profile] = {}
        self._line = DelayLine(capacity)
        self._cond = threading.Condition(threading.Lock())
        self._streams: dict[str, Stream] = {}
        self._stop = False
        self.stats = {d: DirectionStats() for d in DIRECTIONS}
        self.timer_slack_ok = False
        self._thread = threading.Thread(target=self._release_loop, name="netem-release")
        self._declared: list[Any] = []
        self._ack_pub: zenoh.Publisher | None = None
        # Warm-up: numpy's first SeedSequence/PCG64 costs ~20 ms; pay it before traffic.
        warm = ChannelRngs.from_seed(seed, "m2s", "warm-up")
        for profile in self._defaults.values():
            draw_detailed(profile, ChannelState(), 0, warm)

    # -- lifecycle --------------------------------------------------------------------

    def start(self) -> None:
        """Declare subscribers, admin endpoints and start the release thread."""
        if self.recorder is not None:
            for pair in self.pairs:
                self._register_pair(pair)
        self._thread.start()
        patterns = [keys(p) for p in self.pairs]
        for direction in DIRECTIONS:
            callback = self._make_callback(direction)
            if patterns:
                for k in patterns:
                    key = k.m2s_sent if direction == "m2s" else k.s2m_sent
                    self._declared.append(self.session.declare_subscriber(key, callback))
            else:
                key = f"teleop/*/{direction}/sent"
                self._declared.append(self.session.declare_subscriber(key, callback))
        self._ack_pub = self.session.declare_publisher(ACK_KEY)
        self._declared.append(self.session.declare_subscriber(ADMIN_KEY, self._on_admin_put))
        self._declared.append(self.session.declare_queryable(ADMIN_KEY, self._on_admin_query))

    def stop(self) -> None:
        """Undeclare everything and stop the release thread (pending messages stay unsent)."""
        for entity in reversed(self._declared):
            with contextlib.suppress(zenoh.ZError):
                entity.undeclare()
        self._declared.clear()
        with self._cond:
            self._stop = True
            self._cond.notify_all()
        if self._thread.is_alive():
            self._thread.join()

    @property
    def pending(self) -> int:
        """Messages held in the delay line."""
        with self._cond:
            return len(self._line)

    # -- intake (zenoh callback threads) ----------------------------------------------

    def _make_callback(self, direction: str) -> Callable[[zenoh.Sample], None]:
        stats = self.stats[direction]
        line = self._line
        cond = self._cond
        clock_ns = self._clock_ns
        streams = self._streams
        limit_per_ns = self.max_rate_hz * 1e-9
        max_bytes = self.max_payload_bytes

        def on_sample(sample: zenoh.Sample) -> None:
            t_in = clock_ns()
            key = str(sample.key_expr)
            stream = streams.get(key)
            if stream is None:
                stream = self._new_stream(key, direction)
                if stream is None:
                    return
            payload = sample.payload
            if max_bytes and len(payload) > max_bytes:
                # Forwarding a huge payload holds the station's link for milliseconds and
                # delays the real traffic behind it; no teleop message is near this size.
                with cond:
                    stats.oversize += 1
                return
            item_meta = (sample.encoding, sample.attachment, sample.timestamp, sample.priority)
            with cond:
                if limit_per_ns > 0.0 and _shed(stream, t_in, limit_per_ns):
                    stats.shed += 1
                    return
                profile, phase = stream.profile, stream.state.phase
                res = draw_detailed(profile, stream.state, t_in, stream.rngs)
                stream.state = res.state
                seq = stream.next_seq
                stream.next_seq = seq + 1
                stats.n_in += 1
                head = line.next_release_ns()
                if res.lost:
                    stats.lost += 1
                if len(res.release_ns) > 1:
                    stats.duplicated += len(res.release_ns) - 1
                for copy, (release_ns, delay_ns) in enumerate(
                    zip(res.release_ns, res.delay_ns, strict=False)
                ):
                    item = (stream, payload, item_meta, t_in, delay_ns, seq, copy)
                    if not line.push(release_ns, item):
                        stats.dropped += 1
                new_head = line.next_release_ns()
                if new_head is not None and (head is None or new_head < head):
                    cond.notify()
            if stream.channels is not None:
                self._record(stream.channels[0], t_in, payload)
            if res.state.phase != phase and isinstance(profile, Scenario):
                self._phase_entered(stream, profile, res.state, t_in)

        return on_sample

    def _phase_entered(self, stream: Stream, scenario: Scenario, state: Any, t_in: int) -> None:
        """Log a scenario phase change: stderr, an MCAP event and a phase record."""
        i = state.phase
        phase = scenario.phases[i]
        t_s = (t_in - state.start_ns) * 1e-9
        spec = format_spec(phase.profile)
        text = (
            f"scenario {stream.direction} pair={stream.pair}: phase {i + 1}/"
            f"{len(scenario.phases)} from {phase.at_s:g} s (message at {t_s:.3f} s): {spec}"
        )
        log.info("%s", text)
        self._event("info", text)
        if stream.channels is not None:
            record = {
                "direction": stream.direction,
                "phase": i,
                "phases": len(scenario.phases),
                "at_s": phase.at_s,
                "t_s": t_s,
                "spec": spec,
            }
            self._record(stream.channels[3], t_in, json.dumps(record).encode(), raw=True)

    def _new_stream(self, key: str, direction: str) -> Stream | None:
        parts = key.split("/")
        if len(parts) != 4:
            return None
        pair = parts[1]
        k = keys(pair)
        rngs = ChannelRngs.from_seed(self.seed, direction, pair)  # outside the lock
        with self._cond:
            stream = self._streams.get(key)
            if stream is not None:
                return stream
            stream = Stream(
                pair=pair,
                direction=direction,
                delivered_key=k.m2s_delivered if direction == "m2s" else k.s2m_delivered,
                rngs=rngs,
                profile=self._pair_overrides.get((pair, direction), self._defaults[direction]),
                window_ns=self._clock_ns(),
                shed_rng=random.Random(f"{self.seed}/{pair}/{direction}/shed"),
            )
        if self.recorder is not None:
            stream.channels = self._register_pair(pair)[direction]
        # Declared here, not at the first release: a publisher's first put is slow.
        self._publisher(stream, zenoh.Priority.DATA)
        with self._cond:
            self._streams.setdefault(key, stream)
            stream = self._streams[key]
        log.info("new stream %s (pair %s, %s)", key, pair, format_spec(stream.profile))
        self._event("info", f"new stream {key}: {format_spec(stream.profile)}")
        return stream

    # -- release thread ----------------------------------------------------------------

    def _release_loop(self) -> None:
        self.timer_slack_ok = set_timer_slack_ns(1)
        why = set_realtime(self.rt_priority)
        if why:
            log.warning("%s", why)
        cond, line, clock_ns = self._cond, self._line, self._clock_ns
        while True:
            with cond:
                while True:
                    if self._stop:
                        return
                    head = line.next_release_ns()
                    now = clock_ns()
                    if head is None:
                        cond.wait(0.5)
                    elif head > now:
                        cond.wait((head - now) * 1e-9)
                    else:
                        due = line.pop_due_entries(now)
                        depth = len(line)
                        dropped = line.dropped
                        break
            for release_ns, item in due:
                try:
                    self._publish(release_ns, item, depth, dropped)
                except Exception:  # keep releasing; count and report once per stream
                    self._publish_failed(item[0])

    def _publish(self, release_ns: int, item: tuple, depth: int, dropped_total: int) -> None:
        stream, payload, (encoding, attachment, timestamp, priority), t_in, delay_ns, seq, copy = (
            item
        )
        pub = stream.publishers.get(int(priority)) or self._publisher(stream, priority)
        t_out = self._clock_ns()
        stats = self.stats[stream.direction]
        try:
            pub.put(payload, encoding=encoding, attachment=attachment, timestamp=timestamp)
        except zenoh.ZError:
            with self._cond:
                stats.publish_errors += 1
            return
        lateness = t_out - release_ns
        with self._cond:
            stats.add_release(lateness, t_out - t_in)
        if stream.channels is not None:
            _, ch_delivered, ch_record, _ = stream.channels
            self._record(ch_delivered, t_out, payload)
            rec = RelayRecord(
                stamp_ns=t_out,
                t_in_ns=t_in,
                scheduled_ns=release_ns,
                drawn_delay_ns=delay_ns,
                lateness_ns=lateness,
                direction=_DIRECTION_CODE[stream.direction],
                relay_seq=seq,
                queue_depth=depth,
                dropped_total=dropped_total,
                duplicated=copy,
            )
            self._record(ch_record, t_out, rec.encode(), raw=True)

    def _publisher(self, stream: Stream, priority: zenoh.Priority) -> zenoh.Publisher:
        pub = self.session.declare_publisher(
            stream.delivered_key,
            express=True,
            congestion_control=self.congestion,
            priority=priority,
        )
        stream.publishers[int(priority)] = pub
        return pub

    def _publish_failed(self, stream: Stream) -> None:
        with self._cond:
            stats = self.stats[stream.direction]
            stats.publish_errors += 1
            first = stats.publish_errors == 1
        if first:
            log.exception("publishing on %s failed (counted, reported once)", stream.delivered_key)

    # -- recording ------------------------------------------------------------------------

    def _register_pair(self, pair: str) -> dict[str, tuple[int, int, int, int]]:
        from plumbing.recorder import PHASE_SCHEMA, phase_topic  # noqa: PLC0415

        rec = self.recorder
        table = topics(pair)
        k = keys(pair)
        phase = rec.register_json(phase_topic(pair), PHASE_SCHEMA["title"], PHASE_SCHEMA)
        return {
            "m2s": (
                rec.register(k.m2s_sent, table[k.m2s_sent]),
                rec.register(k.m2s_delivered, table[k.m2s_delivered]),
                rec.register(k.relay_m2s, RelayRecord),
                phase,
            ),
            "s2m": (
                rec.register(k.s2m_sent, table[k.s2m_sent]),
                rec.register(k.s2m_delivered, table[k.s2m_delivered]),
                rec.register(k.relay_s2m, RelayRecord),
                phase,
            ),
        }

    def _record(self, channel_id: int, t_ns: int, data: Any, raw: bool = False) -> None:
        try:
            self.recorder.write(channel_id, t_ns, data if raw else data.to_bytes())
        except Exception as exc:  # a recording failure must not stop the relay
            log.debug("recording failed: %s", exc)

    def _event(self, level: str, message: str) -> None:
        if self.recorder is not None:
            try:
                self.recorder.log_event(self._clock_ns(), level, NODE_NAME, message)
            except Exception as exc:
                log.debug("recording failed: %s", exc)

    # -- profile changes ----------------------------------------------------------------

    def profiles(self) -> dict[str, Any]:
        """Current default and per-pair profiles as JSON-able dicts."""
        with self._cond:
            return {
                "defaults": {d: describe(p) for d, p in self._defaults.items()},
                "pairs": {
                    f"{pair}/{d}": describe(p) for (pair, d), p in self._pair_overrides.items()
                },
            }

    def apply_change(self, request: Any) -> dict[str, Any]:
        """Apply an admin request (see module docstring).

        Args:
            request: Decoded JSON object.

        Returns:
            Acknowledgement: ``{"ok": True, "t_ns": ..., "changes": [...]}``.

        Raises:
            UserError: Malformed request.
        """
        if not isinstance(request, dict):
            raise UserError("profile request must be a JSON object")
        unknown = sorted(set(request) - {"direction", "spec", "profile", "pair"})
        if unknown:
            raise UserError(f"profile request: unknown key {unknown[0]!r}")
        direction = request.get("direction", "both")
        if direction not in ("m2s", "s2m", "both"):
            raise UserError(f"profile request: bad direction {direction!r}")
        pair = request.get("pair")
        if pair is not None:
            validate_pair(pair)
        if ("spec" in request) == ("profile" in request):
            raise UserError("profile request needs exactly one of 'spec' or 'profile'")
        if "spec" in request:
            spec = request["spec"]
            if not isinstance(spec, str):
                raise UserError("profile request: 'spec' must be a string")
            m2s, s2m = parse_profile_argument(spec)  # no file reader: a file is refused
            new = {"m2s": m2s, "s2m": s2m}
        else:
            p = profile_from_dict(request["profile"])
            new = {"m2s": p, "s2m": p}
        directions = DIRECTIONS if direction == "both" else (direction,)
        changes = []
        with self._cond:
            t_ns = self._clock_ns()
            for d in directions:
                profile = new[d]
                if pair is None:
                    self._defaults[d] = profile
                    for key in [k for k in self._pair_overrides if k[1] == d]:
                        del self._pair_overrides[key]
                else:
                    self._pair_overrides[(pair, d)] = profile
                for stream in self._streams.values():
                    if stream.direction == d and (pair is None or stream.pair == pair):
                        stream.profile = profile
                        stream.state = stream.state.after_profile_change()
                changes.append({"direction": d, "pair": pair, "profile": describe(profile)})
        for c in changes:
            text = f"profile {c['direction']} pair={c['pair'] or '*'}: {c['profile']['spec']}"
            log.info("%s", text)
            self._event("info", text)
        return {"ok": True, "t_ns": t_ns, "changes": changes}

    def _handle_admin(self, payload: bytes | None) -> dict[str, Any]:
        if not payload:
            with self._cond:
                stats = {d: s.summary() for d, s in self.stats.items()}
                pending = len(self._line)
            return {"ok": True, "profiles": self.profiles(), "stats": stats, "pending": pending}
        try:
            request = json.loads(payload)
        except (ValueError, UnicodeDecodeError) as exc:
            raise UserError(f"profile request is not JSON: {exc}") from None
        return self.apply_change(request)

    def _on_admin_query(self, query: zenoh.Query) -> None:
        with query:
            payload = query.payload.to_bytes() if query.payload is not None else None
            try:
                reply = self._handle_admin(payload)
            except UserError as exc:
                log.warning("rejected profile request: %s", exc)
                self._event("warning", f"rejected profile request: {exc}")
                query.reply_err(str(exc))
                return
            query.reply(ADMIN_KEY, json.dumps(json_safe(reply)))

    def _on_admin_put(self, sample: zenoh.Sample) -> None:
        try:
            reply = self._handle_admin(sample.payload.to_bytes())
        except UserError as exc:
            log.warning("rejected profile request: %s", exc)
            self._event("warning", f"rejected profile request: {exc}")
            reply = {"ok": False, "error": str(exc)}
        if self._ack_pub is not None:
            with contextlib.suppress(zenoh.ZError):
                self._ack_pub.put(json.dumps(json_safe(reply)))

    def report_shedding(self) -> None:
        """Say which streams shed messages since the last call (stderr and MCAP event)."""
        with self._cond:
            news = [(s, s.shed - s.shed_reported) for s in self._streams.values()]
            for stream, _ in news:
                stream.shed_reported = stream.shed
        for stream, n in news:
            if n > 0:
                text = (
                    f"shed {n} messages on {stream.pair}/{stream.direction} beyond "
                    f"{self.max_rate_hz:g} Hz; {stream.shed} in all"
                )
                log.warning("%s", text)
                self._event("warning", text)

    # -- summary ------------------------------------------------------------------------

    def summary_lines(self) -> list[str]:
        """One human-readable line per direction."""
        lines = []
        with self._cond:
            pending = len(self._line)
        for d in DIRECTIONS:
            s = self.stats[d].summary()
            lines.append(
                f"teleop-netem {d}: in={s['in']} out={s['out']} lost={s['lost']} "
                f"dropped={s['dropped']} shed={s['shed']} oversize={s['oversize']} "
                f"duplicated={s['duplicated']} "
                f"errors={s['publish_errors']} | lateness p50={_us(s['lateness_p50_s'])} "
                f"p99={_us(s['lateness_p99_s'])} max={_us(s['lateness_max_s'])} | "
                f"delay mean={_ms(s['delay_mean_s'])} std={_ms(s['delay_std_s'])} "
                f"(profile {format_spec(self._defaults[d])})"
            )
        lines.append(f"teleop-netem: {pending} messages still held at exit")
        return lines


def _shed(stream: Stream, t_in: int, limit_per_ns: float) -> bool:
    """Whether to shed a message of ``stream`` arriving at ``t_in`` [ns] (caller locks).

    Args:
        stream: The stream (its rate window and RNG are updated).
        t_in: Arrival time [ns].
        limit_per_ns: Rate limit [messages/ns].
    """
    elapsed = t_in - stream.window_ns
    if elapsed >= _RATE_WINDOW_NS:
        # a window with no arrivals after it means the previous rate is stale
        stream.prev_rate_per_ns = (
            stream.window_count / elapsed if elapsed < 2 * _RATE_WINDOW_NS else 0.0
        )
        stream.window_ns = t_in
        stream.window_count = 0
        elapsed = 0
    stream.window_count += 1
    rate = max(stream.prev_rate_per_ns, stream.window_count / max(elapsed, _RATE_MIN_SPAN_NS))
    if rate <= limit_per_ns or stream.shed_rng.random() < limit_per_ns / rate:
        return False
    stream.shed += 1
    return True


def _us(x: float) -> str:
    return "n/a" if math.isnan(x) else f"{x * 1e6:.1f}us"


def _ms(x: float) -> str:
    return "n/a" if math.isnan(x) else f"{x * 1e3:.3f}ms"


# --------------------------------------------------------------------------- CLI


def build_parser() -> argparse.ArgumentParser:
    """Parser of ``teleop-netem`` (run mode)."""
    p = UserErrorParser(
        prog=PROG,
        description="Zenoh router that delays teleop traffic per direction "
        "(subcommand 'set' changes a running relay's profile).",
    )
    p.add_argument("--listen", default=DEFAULT_LISTEN, help="endpoint, default %(default)s")
    p.add_argument(
        "--delay",
        help=f"profile of both directions: SPEC, FILE.toml or scenario:FILE.toml (default "
        f"{DEFAULT_SPEC})",
    )
    p.add_argument("--delay-m2s", help="master->slave profile (SPEC or FILE.toml)")
    p.add_argument("--delay-s2m", help="slave->master profile (SPEC or FILE.toml)")
    p.add_argument(
        "--scenario",
        metavar="FILE.toml",
        help="timed phases of profiles (docs/scenarios.md), on the clock of each stream's "
        "first message; instead of --delay",
    )
    p.add_argument("--seed", type=nonneg_int, default=0, help="run seed (default 0)")
    p.add_argument("--pair", action="append", default=[], help="station pair to serve (repeatable)")
    p.add_argument("--record", help="MCAP file recording all traffic and relay timing")
    p.add_argument(
        "--capacity",
        type=positive_int,
        default=DEFAULT_CAPACITY,
        help="messages held at most (drop-newest beyond; default %(default)s)",
    )
    p.add_argument(
        "--max-rate-hz",
        type=nonneg_float,
        default=DEFAULT_MAX_RATE_HZ,
        help="per-stream intake rate limit [messages/s] (pair and direction); above it "
        "arrivals are shed at random to keep about this rate, and counted; 0 = unlimited "
        "(default %(default)s)",
    )
    p.add_argument(
        "--max-payload-bytes",
        type=nonneg_int,
        default=DEFAULT_MAX_PAYLOAD_BYTES,
        help="payloads larger than this are not forwarded (counted as oversize); 0 = no "
        "limit (default %(default)s; the largest teleop message is 260 bytes)",
    )
    p.add_argument(
        "--record-queue",
        type=positive_int,
        default=1_000_000,
        help="recorder backlog bound [messages] (default %(default)s)",
    )
    p.add_argument(
        "--congestion",
        choices=("drop", "block"),
        default="drop",
        help="zenoh congestion control of the republishers (default drop)",
    )
    p.add_argument(
        "--rt-priority",
        type=nonneg_int,
        default=0,
        help="SCHED_FIFO priority for the release thread (needs CAP_SYS_NICE; 0 = off)",
    )
    p.add_argument(
        "--switch-interval-s",
        type=positive_float,
        default=0.0005,
        help="Python GIL switch interval [s] (default %(default)s; CPython's is 0.005)",
    )
    p.add_argument("--zenoh-config", help="zenoh JSON5 config file (TLS keys etc.)")
    p.add_argument(
        "--security",
        metavar="DIR",
        help="mutual TLS with relay.pem/relay-key.pem/ca.pem of this teleop-certs directory "
        "plus role-based access control (needs --listen tls/HOST:PORT); default: insecure",
    )
    add_live_argument(p)
    p.add_argument("--log-level", default="info", choices=("debug", "info", "warning", "error"))
    return p


def build_set_parser() -> argparse.ArgumentParser:
    """Parser of ``teleop-netem set``."""
    p = UserErrorParser(
        prog="teleop-netem set", description="Change a running relay's profile or scenario."
    )
    add_connect_argument(p, DEFAULT_LISTEN)
    p.add_argument("--pair", help="only this station pair (default: all pairs)")
    p.add_argument("--direction", choices=("m2s", "s2m", "both"), default="both")
    what = p.add_mutually_exclusive_group(required=True)
    what.add_argument("--delay", help="SPEC, FILE.toml or scenario:FILE.toml")
    what.add_argument(
        "--scenario", metavar="FILE.toml", help="a scenario (its clock starts at the next message)"
    )
    p.add_argument("--timeout-s", type=float, default=5.0, help="reply timeout [s]")
    tls = p.add_mutually_exclusive_group()
    tls.add_argument("--zenoh-config", help="zenoh JSON5 config file (TLS keys etc.)")
    tls.add_argument(
        "--security",
        metavar="DIR",
        help="mutual TLS with the ROLE certificate of this teleop-certs directory (connect "
        "with tls/HOST:PORT); the relay lets only the admin role change profiles",
    )
    p.add_argument(
        "--role",
        default=ADMIN,
        help="certificate of --security DIR to use (default %(default)s)",
    )
    return p


def _delay_argument(args: argparse.Namespace) -> str:
    """The profile argument of ``--delay`` or ``--scenario`` (one of them, or the default)."""
    if getattr(args, "scenario", None) is not None:
        if (
            args.delay is not None
            or getattr(args, "delay_m2s", None)
            or getattr(args, "delay_s2m", None)
        ):
            raise UserError("--scenario and --delay/--delay-m2s/--delay-s2m are mutually exclusive")
        return SCENARIO_PREFIX + args.scenario
    return DEFAULT_SPEC if args.delay is None else args.delay


def _resolve_profiles(args: argparse.Namespace) -> dict[str, Profile]:
    m2s, s2m = load_profiles(_delay_argument(args))
    if args.delay_m2s is not None:
        m2s = load_profiles(args.delay_m2s)[0]
    if args.delay_s2m is not None:
        s2m = load_profiles(args.delay_s2m)[1]
    return {"m2s": m2s, "s2m": s2m}


def _run(args: argparse.Namespace) -> int:
    listen = validate_endpoint(args.listen)
    # The release thread must get the GIL quickly when its deadline fires; the default
    # 5 ms switch interval bounds how long another Python thread may keep it.
    sys.setswitchinterval(args.switch_interval_s)
    profiles = _resolve_profiles(args)
    for pair in args.pair:
        validate_pair(pair)
    conf = zenoh_config("router", listen=listen, path=args.zenoh_config)
    if args.security is not None:
        if not is_tls(listen):
            raise UserError(f"--security needs --listen tls/HOST:PORT, got {listen!r}")
        apply_relay_security(conf, load_identity(args.security, "relay"), pairs=args.pair)
    # Bound before the recorder opens its file: a port in use must not cost an old log.
    live = start_live(args.live, PROG)
    if args.security is None and not is_tls(listen):
        log.warning("%s (%s)", INSECURE_WARNING, listen)
    recorder = None
    if args.record:
        from plumbing.recorder import ThreadedRecorder  # noqa: PLC0415

        metadata = {
            "netem": {
                "listen": listen,
                "seed": str(args.seed),
                "pairs": ",".join(args.pair) or "*",
                "m2s": json.dumps(describe(profiles["m2s"])),
                "s2m": json.dumps(describe(profiles["s2m"])),
            }
        }
        # batch 8 (as the stations): the writer holds the GIL for ~40 us at a time, not the
        # ~0.3 ms of the default 64, which the release thread waits out (lateness p99).
        try:
            recorder = ThreadedRecorder(
                args.record, metadata=metadata, max_queue=args.record_queue, batch=RECORDER_BATCH
            )
        except BaseException:
            if live is not None:
                live.close()
            raise
    stop = threading.Event()
    restore = install_shutdown_signals(stop.set)
    relay = None
    try:
        relay = _serve(args, listen, profiles, conf, with_live(recorder, live), stop)
    finally:
        restore()
        if relay is not None:
            for line in relay.summary_lines():
                print(line, flush=True)
            if not relay.timer_slack_ok:
                log.warning("timer slack could not be set (release timing may be coarser)")
        if live is not None:
            live.close()
        rc = _close_recorder(recorder, relay, args.record)
    return rc if relay is not None else 1


def _serve(
    args: argparse.Namespace,
    listen: str,
    profiles: dict[str, Profile],
    conf: zenoh.Config,
    recorder: Any,
    stop: threading.Event,
) -> Relay | None:
    """Open the router, run the relay until ``stop`` is set; None if the router failed."""
    try:
        session = zenoh.open(conf)
    except zenoh.ZError as exc:
        print(
            f"{PROG}: error: cannot open zenoh router on {listen}: {error_text(exc)}",
            file=sys.stderr,
        )
        return None
    relay = None
    try:
        congestion = (
            zenoh.CongestionControl.BLOCK
            if args.congestion == "block"
            else zenoh.CongestionControl.DROP
        )
        relay = Relay(
            session,
            profiles,
            seed=args.seed,
            pairs=args.pair,
            capacity=args.capacity,
            recorder=recorder,
            congestion=congestion,
            rt_priority=args.rt_priority,
            max_rate_hz=args.max_rate_hz,
            max_payload_bytes=args.max_payload_bytes,
        )
        relay.start()
        if args.rt_priority > 1:
            # One below the release thread and the stations' loops (--rt-priority): the
            # release thread waits for the GIL whenever an intake callback or the recorder
            # holds it, and a flood's intake must not keep a station's loop off a CPU.
            why = set_realtime_threads(args.rt_priority - 1, skip=("netem-release",))
            if why:
                log.warning("%s", why)
        if recorder is not None:
            recorder.flush()
        log.info(
            "listening on %s (seed %d, pairs %s) m2s %s, s2m %s",
            listen,
            args.seed,
            ",".join(args.pair) or "*",
            format_spec(profiles["m2s"]),
            format_spec(profiles["s2m"]),
        )
        relay._event("info", f"relay started on {listen}")
        while not stop.wait(1.0):
            relay.report_shedding()
        relay.report_shedding()
    finally:
        if relay is not None:
            relay.stop()
        session.close()
    return relay


def _close_recorder(recorder: Any, relay: Relay | None, path: str | None) -> int:
    if recorder is None:
        return 0
    if relay is not None:
        summary = {d: json.dumps(json_safe(s.summary())) for d, s in relay.stats.items()}
        try:
            recorder.add_metadata("netem_summary", summary)
        except Exception as exc:
            log.warning("could not write summary metadata: %s", exc)
    try:
        recorder.close()
    except Exception as exc:
        print(f"{PROG}: error: recording {path}: {exc}", file=sys.stderr)
        return 1
    stats = recorder.stats()
    log.info(
        "recorded %d messages to %s (%d dropped)",
        stats.messages_written,
        path,
        stats.messages_dropped,
    )
    return 0


def _set(args: argparse.Namespace) -> int:
    connect = validate_endpoint(args.connect)
    if args.pair is not None:
        validate_pair(args.pair)
    if not args.timeout_s > 0:
        raise UserError(f"--timeout-s must be > 0, got {args.timeout_s}")
    # files are read here: the relay may not see them
    m2s, s2m = load_profiles(_delay_argument(args))
    dirs = DIRECTIONS if args.direction == "both" else (args.direction,)
    requests = [{"direction": d, "profile": describe(m2s if d == "m2s" else s2m)} for d in dirs]
    for r in requests:
        if args.pair is not None:
            r["pair"] = args.pair
    conf = zenoh_config("client", connect=connect, path=args.zenoh_config)
    if args.security is not None:
        if not is_tls(connect):
            raise UserError(f"--security needs --connect tls/HOST:PORT, got {connect!r}")
        ident = load_identity(args.security, args.role)
        tls = client_tls(ident.ca, ident.cert, ident.key)
        conf.insert_json5("transport/link/tls", json.dumps(tls))
    # A client that cannot reach the relay fails at once instead of retrying.
    conf.insert_json5("connect/timeout_ms", str(round(args.timeout_s * 1000)))
    try:
        session = zenoh.open(conf)
    except zenoh.ZError as exc:
        print(
            f"{PROG}: error: cannot connect to relay at {connect}: {error_text(exc)}",
            file=sys.stderr,
        )
        return 1
    try:
        for request in requests:
            rc = _request(session, request, args, connect)
            if rc:
                return rc
    finally:
        session.close()
    return 0


def _request(
    session: zenoh.Session, request: dict[str, Any], args: argparse.Namespace, connect: str
) -> int:
    """Send one admin request; print what the relay applied. Returns the exit status."""
    got = False
    replies = session.get(ADMIN_KEY, payload=json.dumps(request), timeout=args.timeout_s)
    for reply in replies:
        got = True
        if reply.ok is None:
            reason = reply.err.payload.to_string()
            print(f"{PROG}: error: relay rejected the profile: {reason}", file=sys.stderr)
            return 2
        ack = json.loads(reply.ok.payload.to_string())
        for c in ack.get("changes", []):
            print(f"set {c['direction']} pair={c['pair'] or '*'}: {c['profile']['spec']}")
    if got:
        return 0
    if args.security is not None:
        # Connected by mutual TLS to the relay itself: only its access control (which
        # drops refused requests silently) keeps the query from its queryable.
        print(
            f"{PROG}: error: the relay at {connect} refused the request of role "
            f"{args.role!r}: only the {ADMIN!r} certificate may change profiles "
            f"(teleop-netem set --security DIR --role {ADMIN})",
            file=sys.stderr,
        )
        return 2
    print(
        f"{PROG}: error: no relay answered on {connect} within {args.timeout_s} s",
        file=sys.stderr,
    )
    return 1


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``teleop-netem``.

    Args:
        argv: Arguments without the program name (default ``sys.argv[1:]``).

    Returns:
        Exit status: 0 ok, 1 runtime failure, 2 bad input.
    """
    end_with_parent()  # a supervisor's child (teleop-demo): SIGTERM when it dies
    argv = list(sys.argv[1:] if argv is None else argv)

    def body() -> int:
        if argv and argv[0] == "set":
            return _set(build_set_parser().parse_args(argv[1:]))
        args = build_parser().parse_args(argv[1:] if argv and argv[0] == "run" else argv)
        logging.basicConfig(
            stream=sys.stderr,
            level=getattr(logging, args.log_level.upper()),
            format=f"{PROG}: %(message)s",
        )
        zenoh.init_log_from_env_or("error")
        return _run(args)

    return guarded(PROG, body, failures=(zenoh.ZError, OSError))


if __name__ == "__main__":
    sys.exit(main())
