"""``teleop-replay play``: republish recorded topics on Zenoh with their recorded timing.

What ``ros2 bag play`` users expect: ``--rate``, ``--start-offset``, ``--duration``,
``--topics`` / ``--exclude-topics`` (globs), ``--loop``, ``--remap OLD=NEW``,
``--start-paused``, pause/resume with Enter or a put on ``teleop/replay/control``. A
read-ahead thread keeps chunk decoding off the timing path. ``--live [HOST:]PORT`` streams
the records into Foxglove instead (``docs/live.md``), with their recorded log times.
"""

from __future__ import annotations

import argparse
import contextlib
import fnmatch
import queue
import sys
import threading
import time
from collections.abc import Sequence
from typing import Any

import numpy as np
import zenoh

from common.errors import UserError
from plumbing.live import start_live
from plumbing.logread import channels_of, iter_records
from plumbing.realtime import set_timer_slack_ns
from plumbing.recorder import LOG_TOPIC
from plumbing.zenoh_io import validate_endpoint, zenoh_config
from tools.replay.info import info
from tools.replay.reading import NS_PER_S, LogFile, merged, open_logs

PROG = "teleop-replay"


class Player:
    """Publishes records at their recorded times (a read-ahead thread feeds a bounded queue).

    Timing: the target wall time of a record is ``wall0 + (log_time - t0) / rate``. The
    main thread sleeps (1 ns timer slack) until ``SPIN_S`` before the target, then spins;
    lateness = publish time - target. Pausing shifts ``wall0`` by the paused time.
    """

    SPIN_S = 0.0015
    SWITCH_S = 0.0002

    def __init__(
        self,
        logs: Sequence[LogFile],
        publish: Any,
        *,
        rate: float = 1.0,
        start_offset_s: float = 0.0,
        duration_s: float | None = None,
        include: Sequence[str] = (),
        exclude: Sequence[str] = (),
        remap: dict[str, str] | None = None,
        loop: bool = False,
        paused: bool = False,
        queue_size: int = 10_000,
        clock: Any = time.perf_counter_ns,
    ) -> None:
        self.logs = logs
        self.publish = publish
        self.rate = rate
        self.start_offset_ns = round(start_offset_s * NS_PER_S)
        self.duration_ns = None if duration_s is None else round(duration_s * NS_PER_S)
        self.include = list(include)
        self.exclude = list(exclude)
        self.remap = remap or {}
        self.loop = loop
        self.queue: queue.Queue = queue.Queue(maxsize=queue_size)
        self.stop = threading.Event()
        self.unpaused = threading.Event()
        if not paused:
            self.unpaused.set()
        self.clock = clock
        self.lateness: list[int] = []
        self.published = 0
        self.errors = 0
        # log time of the record being published [ns] (a loop shifts it past the end)
        self.t_log_ns = 0
        self._reader_error: BaseException | None = None

    def _wanted(self, topic: str) -> bool:
        if self.include and not any(fnmatch.fnmatchcase(topic, p) for p in self.include):
            return False
        return not any(fnmatch.fnmatchcase(topic, p) for p in self.exclude)

    def _first_time(self) -> int:
        first = None
        for lf in self.logs:
            for r in iter_records(lf.path):
                first = r.log_time_ns if first is None else min(first, r.log_time_ns)
                break
        return first or 0

    def _reader(self) -> None:
        try:
            t_first = self._first_time()
            t_begin = t_first + self.start_offset_ns
            t_end = None if self.duration_ns is None else t_begin + self.duration_ns
            shift = 0
            while not self.stop.is_set():
                last = t_begin
                for _, r in merged(self.logs):
                    if self.stop.is_set():
                        return
                    t = r.log_time_ns
                    if t < t_begin or not self._wanted(r.topic):
                        continue
                    if t_end is not None and t > t_end:
                        break
                    last = t
                    topic = self.remap.get(r.topic, r.topic)
                    self._put((t - t_begin + shift, topic, r.data, t + shift))
                if not self.loop:
                    break
                shift += (last - t_begin) + 1
        except BaseException as e:
            self._reader_error = e
        finally:
            self._put(None)

    def _put(self, item: Any) -> None:
        while not self.stop.is_set():
            try:
                self.queue.put(item, timeout=0.1)
                return
            except queue.Full:
                continue

    def pause(self) -> None:
        """Stop publishing until :meth:`resume`."""
        self.unpaused.clear()

    def resume(self) -> None:
        """Continue after :meth:`pause`."""
        self.unpaused.set()

    def toggle(self) -> None:
        """Pause if playing, else resume."""
        if self.unpaused.is_set():
            self.pause()
        else:
            self.resume()

    def run(self) -> dict[str, Any]:
        """Play to the end (or until :attr:`stop`); returns the timing summary."""
        # No SCHED_FIFO: the final spin would starve zenoh's (normal priority) TX threads
        # on a 2-vCPU host (measured p99 27 ms with FIFO 10 against 0.09 ms without).
        slack_ok = set_timer_slack_ns(1)
        reader = threading.Thread(target=self._reader, name="replay-reader", daemon=True)
        reader.start()
        # Start with a full read-ahead queue, so the first chunks' decoding is not on the clock.
        t_fill = time.monotonic() + 5.0
        while reader.is_alive() and not self.queue.full() and time.monotonic() < t_fill:
            time.sleep(0.005)
        clock = self.clock
        spin_ns = round(self.SPIN_S * NS_PER_S)
        # The reader thread must not hold the GIL for the default 5 ms at a deadline.
        switch = sys.getswitchinterval()
        sys.setswitchinterval(self.SWITCH_S)
        wall0 = None
        lat = self.lateness
        rate = self.rate
        pause_total = 0
        t_start = clock()
        try:
            while not self.stop.is_set():
                item = self.queue.get()
                if item is None:
                    break
                dt_log, topic, data, self.t_log_ns = item
                if not self.unpaused.is_set():
                    p0 = clock()
                    while not self.unpaused.wait(0.1):
                        if self.stop.is_set():
                            return self._summary(t_start, slack_ok, pause_total)
                    if wall0 is not None:
                        wall0 += clock() - p0
                    pause_total += clock() - p0
                if wall0 is None:
                    wall0 = clock()
                target = wall0 + int(dt_log / rate)
                now = clock()
                if target - now > spin_ns:
                    time.sleep((target - now - spin_ns) / NS_PER_S)
                t_pub = clock()
                while t_pub < target:
                    t_pub = clock()
                try:
                    self.publish(topic, data)
                except Exception:
                    self.errors += 1
                    continue
                lat.append(t_pub - target)
                self.published += 1
        finally:
            sys.setswitchinterval(switch)
            self.stop.set()
            reader.join(timeout=5)
        if self._reader_error is not None and not isinstance(self._reader_error, Exception):
            raise self._reader_error
        if isinstance(self._reader_error, UserError):
            raise self._reader_error
        return self._summary(t_start, slack_ok, pause_total)

    def _summary(self, t_start: int, slack_ok: bool, pause_total: int) -> dict[str, Any]:
        lat = np.asarray(self.lateness, dtype=np.int64)
        out: dict[str, Any] = {
            "published": self.published,
            "publish_errors": self.errors,
            "wall_s": (self.clock() - t_start) / NS_PER_S,
            "paused_s": pause_total / NS_PER_S,
            "rate": self.rate,
            "timer_slack_1ns": slack_ok,
        }
        if lat.size:
            out.update(
                lateness_p50_s=float(np.percentile(lat, 50)) / NS_PER_S,
                lateness_p99_s=float(np.percentile(lat, 99)) / NS_PER_S,
                lateness_max_s=float(lat.max()) / NS_PER_S,
            )
        if self._reader_error is not None:
            out["reader_error"] = f"{type(self._reader_error).__name__}: {self._reader_error}"
        return out


def _zenoh_session(args: argparse.Namespace) -> Any:
    if args.connect:
        validate_endpoint(args.connect)
    if args.listen:
        validate_endpoint(args.listen)
    mode = args.mode or ("client" if args.connect and not args.listen else "peer")
    conf = zenoh_config(mode, listen=args.listen, connect=args.connect, path=args.zenoh_config)
    if mode == "client" and not args.connect:
        raise UserError("--mode client needs --connect ENDPOINT")
    try:
        return zenoh.open(conf)
    except zenoh.ZError as e:
        raise UserError(f"zenoh: cannot open session: {e}") from None


def _parse_remap(items: Sequence[str]) -> dict[str, str]:
    out = {}
    for item in items:
        old, sep, new = item.partition("=")
        if not sep or not old or not new:
            raise UserError(f"--remap {item!r}: expected OLD=NEW")
        out[old] = new
    return out


def _live_channels(live: Any, logs: Sequence[LogFile], remap: dict[str, str]) -> dict[str, int]:
    """The logs' channels (topics remapped) registered on the live view: topic -> id."""
    ids: dict[str, int] = {LOG_TOPIC: live._log_channel}  # the view's own /log channel
    for lf in logs:
        for topic, (encoding, schema_name, schema_encoding, schema) in channels_of(lf.path).items():
            name = remap.get(topic, topic)
            if name not in ids:
                ids[name] = live.register_raw(name, schema_name, schema_encoding, schema, encoding)
    return ids


def play(args: argparse.Namespace) -> dict[str, Any]:
    """The ``play`` subcommand: open Zenoh and/or the live view, run the player.

    With ``--live`` alone nothing goes to Zenoh; with ``--connect``, ``--listen`` or
    ``--mode`` as well, both get every record.
    """
    logs = open_logs(args.files)
    remap = _parse_remap(args.remap)
    live = start_live(args.live, PROG)
    try:
        return _play(args, logs, remap, live)
    finally:
        if live is not None:
            live.close()


def _play(
    args: argparse.Namespace, logs: Sequence[LogFile], remap: dict[str, str], live: Any
) -> dict[str, Any]:
    use_zenoh = live is None or bool(args.connect or args.listen or args.mode)
    session = _zenoh_session(args) if use_zenoh else None
    live_ids = _live_channels(live, logs, remap) if live is not None else {}
    pubs: dict[str, Any] = {}
    lock = threading.Lock()
    congestion = (
        zenoh.CongestionControl.DROP if args.congestion == "drop" else zenoh.CongestionControl.BLOCK
    )

    def publish(topic: str, data: bytes) -> None:
        if live is not None:
            live.write(live_ids[topic], player.t_log_ns, data)
        if session is None:
            return
        pub = pubs.get(topic)
        if pub is None:
            with lock:
                pub = pubs.get(topic) or session.declare_publisher(
                    topic, express=True, congestion_control=congestion
                )
                pubs[topic] = pub
        pub.put(data)

    player = Player(
        logs,
        publish,
        rate=args.rate,
        start_offset_s=args.start_offset,
        duration_s=args.duration,
        include=args.topics,
        exclude=args.exclude_topics,
        remap=remap,
        loop=args.loop,
        paused=args.start_paused,
        queue_size=args.read_ahead,
    )
    # Declare publishers up front: a publisher's first put is slow.
    with contextlib.suppress(Exception):
        for name in info(logs, scan=False)["merged"]["topics"] if session is not None else ():
            if player._wanted(name):
                t = remap.get(name, name)
                pubs[t] = session.declare_publisher(t, express=True, congestion_control=congestion)

    def control(sample: Any) -> None:
        cmd = bytes(sample.payload.to_bytes()).decode(errors="replace").strip().lower()
        {"pause": player.pause, "resume": player.resume, "toggle": player.toggle}.get(
            cmd, lambda: None
        )()
        if cmd == "stop":
            player.stop.set()

    sub = session.declare_subscriber(args.control_key, control) if session is not None else None
    if args.stdin_control and sys.stdin and sys.stdin.isatty():

        def keys() -> None:
            for line in sys.stdin:
                word = line.strip().lower()
                if word in ("", "p", "pause", "resume", "toggle", " "):
                    player.toggle()
                    state = "playing" if player.unpaused.is_set() else "paused"
                    print(f"{PROG}: {state}", file=sys.stderr)
                elif word in ("q", "quit", "stop"):
                    player.stop.set()
                    return

        threading.Thread(target=keys, daemon=True).start()
    try:
        time.sleep(args.wait_s)
        summary = player.run()
    finally:
        if session is not None:
            with contextlib.suppress(Exception):
                sub.undeclare()
            for p in pubs.values():
                with contextlib.suppress(Exception):
                    p.undeclare()
            session.close()
    return summary
