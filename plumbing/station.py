"""The shell both stations share: flags, the device, Zenoh, the log, the paced loop.

A station (:mod:`master_station.station`, :mod:`slave_station.station`) is its core period
(:func:`common.station.master.master_period`, :func:`common.station.slave.slave_period`)
inside this shell. One period of :meth:`Station.run`:

1. drain what the subscriber received since the last period (receive time, bytes, decoded
   message or None), recording the bytes as received;
2. read the device, call the period, apply its torque to the device;
3. publish its message (through a sender thread) and record it and the state message.

The shell keeps time (:class:`plumbing.realtime.DeadlineLoop`) and moves bytes; everything
the station decides is in the period function.
"""

from __future__ import annotations

import argparse
import contextlib
import gc
import importlib
import json
import os
import secrets
import sys
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import zenoh

from common.config import ENVIRONMENTS, REFERENCES
from common.errors import UserError
from common.metrics import playout_summary
from common.model.devices import Device, DeviceReading
from common.records import Pair
from plumbing.cliargs import (
    UserErrorParser,
    add_config_arguments,
    add_connect_argument,
    add_pair_argument,
    positive_float,
)
from plumbing.live import add_live_argument, start_live, with_live
from plumbing.pki import station_config_path
from plumbing.realtime import (
    GIL_SWITCH_S,
    DeadlineLoop,
    install_shutdown_signals,
    set_realtime,
    set_realtime_threads,
    timing_line,
)
from plumbing.recorder import ThreadedRecorder
from plumbing.zenoh_io import (
    DEFAULT_LISTEN,
    Sender,
    declare_station_io,
    open_session,
)

# Messages the recorder thread writes per GIL hold (~5 us each). [-]
RECORDER_BATCH = 8
DEFAULT_DEVICE = "common.station.build:simulated_device"

#: ``step(t_ns, late_ns, arrivals, reading) -> (torque, message to send, state to log,
#: playout state to log)``.
PeriodStep = Callable[[int, int, list, DeviceReading], tuple[Pair, Any, Any, Any]]


def station_parser(name: str, description: str) -> UserErrorParser:
    """A station's parser with the flags both stations share."""
    p = UserErrorParser(prog=name, description=description)
    add_station_arguments(p)
    return p


def add_station_arguments(p: argparse.ArgumentParser) -> None:
    """The flags both stations share (``--connect``, ``--pair``, ``--config``, ``--set`` ...)."""
    add_connect_argument(p, DEFAULT_LISTEN)
    add_pair_argument(p)
    p.add_argument("--robot", choices=("pantograph", "scara"), help="robot (default: config)")
    p.add_argument(
        "--environment",
        choices=ENVIRONMENTS,
        help="what the slave touches (default: config, free); both stations need it for "
        "--reference press",
    )
    p.add_argument(
        "--reference",
        choices=REFERENCES,
        help="operator reference (default: config, five); give both stations the same",
    )
    p.add_argument(
        "--record",
        metavar="PATH.mcap",
        help="MCAP file of all traffic and state (default runs/ROLE-YYYYmmdd-HHMMSS.mcap)",
    )
    add_config_arguments(p)
    p.add_argument("--rate-hz", type=positive_float, help="loop rate [Hz] (default: config)")
    p.add_argument(
        "--device",
        default=DEFAULT_DEVICE,
        metavar="MODULE:CALLABLE",
        help="the robot: CALLABLE(config, role, **options) returns a device "
        "(common.model.devices.Device); default %(default)s, the simulated robot",
    )
    p.add_argument(
        "--device-option",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="keyword argument for --device (repeatable, values are strings)",
    )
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
    add_live_argument(p)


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
            # the file is checked after parsing (config_of), so --help works on any line
            path = station_config_path(path, parser.prog.removeprefix("teleop-"))
            namespace.security = str(values)
        namespace.zenoh_config = path


def config_of(args: argparse.Namespace, **run: Any) -> Any:
    """The station's configuration from its flags (``--environment`` is a ``--set``).

    Raises:
        UserError: A bad flag value, setting or file (also ``--security DIR`` without the
            station's identity).
    """
    from plumbing.files import load_config  # noqa: PLC0415

    if getattr(args, "security", None) is not None and not os.path.isfile(args.zenoh_config):
        role = os.path.basename(args.zenoh_config).removesuffix(".json5")
        raise UserError(
            f"--security: no {args.zenoh_config} (run teleop-certs --stations {role},...)"
        )
    sets = list(args.set)
    if args.environment is not None:
        sets.append(f"environment.kind={args.environment}")
    return load_config(
        args.config, sets, condition=args.condition, robot=args.robot, rate_hz=args.rate_hz,
        reference=args.reference, **run,
    )  # fmt: skip


def default_record_path(role: str, directory: str = "runs") -> str:
    """Where a station records without ``--record``: ``runs/ROLE-YYYYmmdd-HHMMSS.mcap``.

    The directory is created; a name already taken gets ``-1``, ``-2``, ... appended.

    Args:
        role: ``master`` or ``slave``.
        directory: Folder of the logs, relative to the working directory.
    """
    folder = Path(directory)
    folder.mkdir(parents=True, exist_ok=True)
    stem = f"{role}-{time.strftime('%Y%m%d-%H%M%S')}"
    path, n = folder / f"{stem}.mcap", 0
    while path.exists():
        n += 1
        path = folder / f"{stem}-{n}.mcap"
    return str(path)


def random_epoch() -> int:
    """A random non-zero 63-bit run id (tells a restarted station apart)."""
    return secrets.randbits(63) or 1


def load_device(spec: str, config: Any, role: str, options: list[str]) -> Device:
    """The device ``MODULE:CALLABLE`` builds for ``role`` (``--device``, ``--device-option``).

    Raises:
        UserError: Not ``MODULE:CALLABLE``, not importable, or an option not ``KEY=VALUE``.
    """
    module_name, sep, attr = spec.partition(":")
    if not sep or not module_name or not attr:
        raise UserError(f"--device {spec!r}: expected MODULE:CALLABLE")
    kwargs = {}
    for item in options:
        key, sep, value = item.partition("=")
        if not sep or not key.isidentifier():
            raise UserError(f"--device-option {item!r}: expected KEY=VALUE")
        kwargs[key] = value
    try:
        factory = getattr(importlib.import_module(module_name), attr)
    except (ImportError, AttributeError) as exc:
        raise UserError(f"--device {spec!r}: {exc}") from None
    try:
        device = factory(config, role, **kwargs)
    except TypeError as exc:  # a factory of another signature, a missing option
        raise UserError(f"--device {spec!r}: cannot build the device: {exc}") from None
    for method in ("read", "apply"):
        if not callable(getattr(device, method, None)):
            raise UserError(f"--device {spec!r}: the device has no {method}() method")
    return device


@dataclass
class Channels:
    """The station's topics: what it receives, sends and logs (key and message type)."""

    receive: tuple[str, type]
    send: tuple[str, type]
    state: tuple[str, type]
    playout: tuple[str, type]


class Station:
    """One station's session, log and loop (a context manager: everything closes on exit).

    Args:
        name: Program name, e.g. ``teleop-slave`` (message prefix).
        args: Parsed :func:`add_station_arguments` flags.
        conf: Zenoh client configuration.
        channels: The station's topics.
        period_ns: Loop period. [ns]
        metadata: MCAP metadata records.
    """

    def __init__(
        self,
        name: str,
        args: argparse.Namespace,
        conf: zenoh.Config,
        channels: Channels,
        period_ns: int,
        metadata: Mapping[str, Mapping[str, str]],
    ) -> None:
        self.name = name
        self.args = args
        self.conf = conf
        self.channels = channels
        # SIGTERM (also from a dead supervisor, plumbing.supervise) takes SIGINT's path
        # from here on: a signal while the log opens still ends with a finalized log.
        self.stop = threading.Event()
        self._restore = install_shutdown_signals(self.stop.set)
        live = None
        try:
            # The live view binds its port first: a port in use must not cost the old log.
            live = start_live(getattr(args, "live", None), name, rate_hz=1e9 / period_ns)
            if args.record is None:
                args.record = default_record_path(name.removeprefix("teleop-"))
                self.say(f"recording to {args.record}")
            rec = ThreadedRecorder(
                args.record, metadata=metadata, flush_period_s=0.25, batch=RECORDER_BATCH
            )
        except BaseException:
            if live is not None:
                live.close()
            self._restore()
            raise
        self.rec = with_live(rec, live)
        self.ch_rx = self.rec.register(*channels.receive)
        self.ch_tx = self.rec.register(*channels.send)
        self.ch_state = self.rec.register(*channels.state)
        self.ch_playout = self.rec.register(*channels.playout)
        self.rec.flush()
        self.loop = DeadlineLoop(period_ns)
        self.session: zenoh.Session | None = None
        self.inbox: Any = None
        self.pub: zenoh.Publisher | None = None
        self._declared: list[Any] = []
        self._device_stopped = False
        self.periods = 0  # periods run = messages sent and states handed to the recorder
        self.received = 0  # messages received and handed to the recorder
        self.tx_dropped = 0  # messages the sender thread could not send (link stuck)

    def say(self, text: str) -> None:
        """One line on stderr, prefixed with the program name."""
        print(f"{self.name}: {text}", file=sys.stderr, flush=True)

    def event(self, t_ns: int, level: str, text: str) -> None:
        """Record an event on ``/log`` (callable from any thread, also after close)."""
        with contextlib.suppress(Exception):  # the recorder may be closed at exit
            self.rec.log_event(t_ns, level, self.name.removeprefix("teleop-"), text)

    def connect(self, timeout_s: float = 0.0) -> bool:
        """Open the session and the station's subscriber and publisher; False if stopped.

        Args:
            timeout_s: Give up after this long without the relay [s]; 0 = wait until
                stopped.

        Raises:
            TimeoutError: No relay answered within ``timeout_s``.
        """
        if self.stop.is_set():
            return False
        self.session = open_session(
            self.conf,
            self.stop,
            lambda: self.say(f"connecting to relay at {self.args.connect}"),
            timeout_s=timeout_s,
        )
        if self.session is None:
            return False
        rx_key, rx_type = self.channels.receive
        self.inbox, sub, self.pub = declare_station_io(
            self.session, rx_key, rx_type, self.channels.send[0]
        )
        self._declared += [sub, self.pub]
        return True

    def declare(self, entity: Any) -> Any:
        """Undeclare ``entity`` (a token, a subscriber) when the station closes."""
        self._declared.append(entity)
        return entity

    def stop_device(self, device: Device) -> None:
        """Zero torque on the device, then ``close()`` it if it has one; once per station.

        The loop calls it however it ends; the station's own exit path calls it too (a
        station that stopped before its loop ran still closes its device). A device that
        fails here has nothing more to be told.
        """
        if self._device_stopped:
            return
        self._device_stopped = True
        with contextlib.suppress(Exception):
            device.apply((0.0, 0.0))
        close = getattr(device, "close", None)
        if close is not None:
            with contextlib.suppress(Exception):
                close()

    def run(self, step: PeriodStep, device: Device, n_max: int = -1) -> int:
        """The paced loop until ``n_max`` periods (-1: until stopped); returns periods run.

        However the loop ends (its periods, a signal, an error), the device is then given
        zero torque and closed (:meth:`stop_device`).
        """
        items = self.inbox.items
        write, rec_rx, rec_tx, rec_state = self.rec.write, self.ch_rx, self.ch_tx, self.ch_state
        rec_playout = self.ch_playout
        sender = Sender(self.pub, rt_priority=self.args.rt_priority)
        put = sender.put
        read, apply = device.read, device.apply
        why = set_realtime(self.args.rt_priority) or set_realtime_threads(self.args.rt_priority)
        if why:
            self.say(why)
        gc.collect()
        gc.freeze()
        switch = sys.getswitchinterval()
        sys.setswitchinterval(GIL_SWITCH_S)
        loop = self.loop
        k = 0
        try:
            t_ns = loop.start()
            late = 0
            while not self.stop.is_set():
                arrivals = []
                while items:
                    t_arr, data, msg = items.popleft()
                    write(rec_rx, t_arr, data)
                    arrivals.append((t_arr, msg))
                self.received += len(arrivals)
                tau, out, log, playout = step(t_ns - late, late, arrivals, read())
                apply(tau)
                data = out.encode()
                put(data)
                write(rec_tx, t_ns, data)
                write(rec_state, t_ns, log.encode())
                write(rec_playout, t_ns, playout.encode())
                k += 1
                self.periods = k
                if k == n_max:
                    break
                t_ns, late = loop.wait()
        finally:
            self.stop_device(device)
            gc.unfreeze()
            sys.setswitchinterval(switch)
            sender.close()
            self.tx_dropped = sender.dropped
        return k

    def close(self, timing_extra: Mapping[str, Any] | None = None) -> dict[str, Any]:
        """Undeclare, close the session and the log; returns the loop timing summary."""
        for entity in reversed(self._declared):
            with contextlib.suppress(zenoh.ZError):
                entity.undeclare()
        self._declared.clear()
        self._restore()
        if self.session is not None:
            self.session.close()
        timing = self.loop.summary()
        timing.update(timing_extra or {})
        with contextlib.suppress(Exception):
            self.rec.add_metadata("timing", {"json": json.dumps(timing)})
        self.rec.close()
        print(timing_line(self.name, timing), flush=True)
        return timing

    def playout_line(self, direction: str, record: Any, period_s: float) -> str:
        """What the station's playout did (``common.metrics.playout_summary``), one line."""
        p = playout_summary(record, period_s)
        if not p.get("received"):
            return f"{self.name}: playout {direction}: nothing received"
        return (
            f"{self.name}: playout {direction}: added delay {p['added_delay_s'] * 1e3:.1f} ms, "
            f"late {p['late_fraction'] * 100:.2f} %, skipped {p['skipped']}, "
            f"repeated {p['repeated']}, interpolated {p['interpolated']}, "
            f"re-anchors {p['reanchors']}, hold {p['hold_s']:.3f} s, "
            f"gaps {p['gaps']} (longest {p['gap_max_s']:.3f} s)"
        )

    def recorder_line(self, sent: str, state: str, received: str) -> str:
        """What was handed to the recorder, and what it wrote and dropped."""
        rs = self.rec.stats()
        return (
            f"{self.name}: recorded {self.periods} {sent}, {self.periods} {state}, "
            f"{self.received} {received} received (recorder wrote {rs.messages_written}, "
            f"dropped {rs.messages_dropped}); {sent} not sent (link stuck) {self.tx_dropped}"
        )
