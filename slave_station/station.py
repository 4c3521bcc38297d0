r"""``teleop-slave``: the slave robot (simulated pantograph or SCARA by default) over Zenoh.

The slave half of the bilateral loop of Dikyar et al. (IECON 2010), Fig. 3: every period,
:func:`common.station.slave.slave_period` validates and plays out the master's commands,
applies the generic slave law with the slave DOB (Lemma 1, eq. 10) and answers with its
joint state and the echo of the applied command. This module is the shell around it
(:class:`plumbing.station.Station`): the clock, Zenoh and the MCAP log.

Faults: when the master's liveliness token goes (master killed, relay gone, partition) the
slave says "master gone" and records it on ``/log``; it holds through the watchdog, which
fires ``watchdog_s`` after the last command was applied. After a relay restart or a healed
partition the zenoh client reconnects by itself (retry every <= 0.5 s, 1 s lease) and the
next valid command ends the hold. At exit it prints how many messages it handed to the
recorder, to check the log against.

Usage::

    teleop-slave --connect tcp/127.0.0.1:7447 --pair default --robot pantograph \
                 [--record slave.mcap] [--config FILE] [--set k=v ...] [--rate-hz 1000]
                 [--duration-s 0] [--device MODULE:CALLABLE]
"""

from __future__ import annotations

import json
import sys
import time
from typing import Any

import zenoh

from common.config import Config, to_dict
from common.messages import Command, Feedback, PlayoutState, SlaveState, keys, validate_pair
from common.metrics import playout_summary
from common.station.build import period_ns, slave_params
from common.station.slave import slave_init, slave_period
from plumbing.cliargs import UserErrorParser, guarded, nonneg_float
from plumbing.realtime import Reporter
from plumbing.station import (
    Channels,
    Station,
    config_of,
    load_device,
    random_epoch,
    station_parser,
)
from plumbing.supervise import end_with_parent
from plumbing.zenoh_io import client_config, wait_for_relay

NAME = "teleop-slave"


def build_parser() -> UserErrorParser:
    """Parser of ``teleop-slave``."""
    p = station_parser(NAME, "Slave robot station (Zenoh client).")
    p.add_argument(
        "--duration-s",
        type=nonneg_float,
        default=0.0,
        help="stop after this long [s]; 0 = until SIGINT/SIGTERM (default)",
    )
    return p


def run(args: Any, config: Config) -> int:
    """Run the station until the duration ends or a signal arrives."""
    pair = validate_pair(args.pair)
    k = keys(pair)
    conf = client_config(args.connect, args.zenoh_config)
    epoch = random_epoch()
    device = load_device(args.device, config, "slave", args.device_option)
    sp = slave_params(config)
    metadata = {
        "config": {"json": json.dumps(to_dict(config))},
        "station": {
            "role": "slave",
            "pair": pair,
            "epoch": str(epoch),
            "connect": args.connect,
            "rate_hz": repr(config.run.rate_hz),
            "device": args.device,
        },
    }
    channels = Channels(
        (k.m2s_delivered, Command),
        (k.s2m_sent, Feedback),
        (k.slave_state, SlaveState),
        (k.slave_playout, PlayoutState),
    )
    station = Station(NAME, args, conf, channels, period_ns(config), metadata)
    reporter = Reporter(NAME)
    state = None
    playout = None
    try:
        if not station.connect():
            return 0
        if not wait_for_relay(
            station.pub,
            station.stop,
            lambda: station.say(f"connected; waiting for the relay to subscribe {k.s2m_sent}"),
        ):
            return 0
        station.declare(station.session.liveliness().declare_token(f"teleop/{pair}/@live/slave"))

        def on_master(s: zenoh.Sample) -> None:
            # Zenoh callback thread: the hold itself is the watchdog in the loop (no commands
            # come from a vanished master); here only the event, with its detection time.
            t = time.monotonic_ns()
            present = s.kind == zenoh.SampleKind.PUT
            text = (
                f"master present ({s.key_expr})"
                if present
                else (f"master gone ({s.key_expr}), holding")
            )
            station.say(text)
            station.event(t, "info" if present else "warning", text)

        station.declare(
            station.session.liveliness().declare_subscriber(
                f"teleop/{pair}/@live/master", on_master, history=True
            )
        )
        station.say(
            f"waiting for master on {args.connect} (pair {pair}, epoch {epoch}); holding position"
        )
        state = slave_init(sp, device.read().q_rad, epoch)

        def step(t_ns: int, late_ns: int, arrivals: list, reading: Any) -> tuple:
            nonlocal state, playout
            state, out = slave_period(sp, state, t_ns, late_ns, arrivals, reading)
            for reason in out.new_rejections:
                reporter.say(f"rejected command: {reason} (counted, reported once)")
            playout = out.playout
            return out.tau, out.feedback, out.log, out.playout

        n_max = round(args.duration_s / config.run.dt_s) if args.duration_s > 0 else -1
        station.run(step, device, n_max)
    finally:
        station.stop_device(device)  # also when the loop never ran
        reporter.close()
        rejections = dict(state.reject_reasons) if state is not None else {}
        station.close(
            {"rejections": rejections, "playout": playout_summary(playout, config.run.dt_s)}
        )
        print(station.recorder_line("feedback", "states", "commands"), flush=True)
        print(station.playout_line("m2s", playout, config.run.dt_s), flush=True)
        detail = ", ".join(f"{r}={n}" for r, n in rejections.items()) or "none"
        print(f"{NAME}: rejected commands {sum(rejections.values())} ({detail})", flush=True)
        if state is not None and state.holding:
            print(f"{NAME}: ended holding position", flush=True)
    return 0


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``teleop-slave``.

    Args:
        argv: Arguments without the program name (default ``sys.argv[1:]``).

    Returns:
        Exit status: 0 ok, 1 runtime failure, 2 bad input, 3 model failure.
    """
    end_with_parent()  # a supervisor's child (teleop-demo): SIGTERM when it dies

    def body() -> int:
        args = build_parser().parse_args(sys.argv[1:] if argv is None else argv)
        validate_pair(args.pair)
        config = config_of(args)
        client_config(args.connect, args.zenoh_config)  # validate before creating files
        zenoh.init_log_from_env_or("error")
        return run(args, config)

    return guarded(NAME, body, failures=(zenoh.ZError, OSError))


if __name__ == "__main__":
    sys.exit(main())
