r"""``teleop-master``: the master device, the operator and the delay-compensating law over Zenoh.

The master half of the bilateral loop of Dikyar et al. (IECON 2010), Fig. 3: every period,
:func:`common.station.master.master_period` plays out the slave's delayed feedback, runs
the method (the SMO predictor observer, eqs. 15-25, with the PD of eq. 37, or another
method of :mod:`common.control.controllers`) and the master DOB (eq. 10), and sends the
command ``u(t)`` with seq k. The default device is the simulated master robot with the
operator's hand pulling its handle along the reference (:mod:`common.model.devices`). This
module is the shell around it (:class:`plumbing.station.Station`).

The station waits (visibly) for the slave's liveliness token ``teleop/P/@live/slave``,
then runs the reference to its end (reference length including the final hold, or
``--duration-s``) at the fixed rate and exits 0. If the token goes during the run (slave
killed: ~10 ms; slave's link partitioned: one 1 s lease; relay gone), the master says
"slave gone", records the event on ``/log`` and **keeps sending**: the slave holds on its
watchdog meanwhile, and a restarted or reconnected slave picks the commands up at once
("slave back"). Commands are published by a sender thread, so a stuck link never stalls
the loop.

Usage::

    teleop-master --connect tcp/127.0.0.1:7447 --pair default --method smo --reference five \
                  [--record master.mcap] [--robot pantograph] [--delay SPEC] [--config FILE]
                  [--set k=v ...] [--duration-s S] [--wait-for-slave-s S]
"""

from __future__ import annotations

import json
import sys
import threading
import time
from collections.abc import Callable
from typing import Any

import zenoh

from common.channel.models import DEFAULT_SPEC, delay_upper_bound_s
from common.channel.spec import format_spec
from common.config import Config, to_dict
from common.messages import Command, Feedback, MasterState, PlayoutState, keys, validate_pair
from common.metrics import playout_summary
from common.station.build import (
    device_robot,
    master_params,
    period_ns,
    reference_from_config,
    run_duration_s,
)
from common.station.master import master_init, master_period
from plumbing.cliargs import (
    EXIT_FAILURE,
    UserErrorParser,
    add_method_argument,
    guarded,
    nonneg_float,
)
from plumbing.files import load_profiles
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

NAME = "teleop-master"


def build_parser() -> UserErrorParser:
    """Parser of ``teleop-master``."""
    p = station_parser(NAME, "Master station (Zenoh client).")
    add_method_argument(p)
    p.add_argument(
        "--delay",
        default=DEFAULT_SPEC,
        help="channel profile SPEC or FILE.toml, only to derive the delay bound "
        "(plike damping, smo-dc); default %(default)s",
    )
    p.add_argument(
        "--duration-s",
        type=nonneg_float,
        help="run length [s] (default: config run.duration_s, 0 = reference plus one round trip)",
    )
    p.add_argument(
        "--wait-for-slave-s",
        type=nonneg_float,
        default=0.0,
        help="give up (exit 1) if the relay and the slave are not both there within this "
        "time [s]; 0 = wait forever (default)",
    )
    return p


def wait_for_slave(
    session: zenoh.Session,
    pair: str,
    stop: threading.Event,
    timeout_s: float,
    say: Callable[[str], None],
    on_event: Callable[[int, str, str], None],
) -> tuple[bool, Any]:
    """Block until the slave's liveliness token exists; returns (found, subscriber).

    The subscriber stays declared for the run: when the token goes (slave killed, its
    link partitioned for a lease, relay gone) the master says "slave gone" and keeps
    sending, so the slave (holding on its watchdog meanwhile) takes the commands up
    again as soon as it is back; "slave back" when the token returns.

    Args:
        session: Open zenoh session.
        pair: Station pair.
        stop: Set by the signal handler.
        timeout_s: Give up after this long [s]; 0 = wait forever.
        say: Prints a line for the user.
        on_event: Called as ``on_event(t_ns, level, text)`` on every token change after
            the first appearance (to record it); on a zenoh callback thread.
    """
    present = threading.Event()
    seen = threading.Event()

    def on_live(s: zenoh.Sample) -> None:
        t = time.monotonic_ns()
        if s.kind == zenoh.SampleKind.PUT:
            present.set()
            if not seen.is_set():
                seen.set()
                return
            text, level = f"slave back ({s.key_expr})", "info"
        else:
            present.clear()
            text, level = f"slave gone ({s.key_expr}), still sending", "warning"
        say(text)
        on_event(t, level, text)

    sub = session.liveliness().declare_subscriber(
        f"teleop/{pair}/@live/slave", on_live, history=True
    )
    if present.wait(0.3):
        return True, sub
    say(f"waiting for slave (teleop/{pair}/@live/slave) ...")
    t_end = time.monotonic() + timeout_s if timeout_s > 0 else float("inf")
    while not present.wait(0.1):
        if stop.is_set() or time.monotonic() > t_end:
            return False, sub
    return True, sub


def run(args: Any, config: Config, delay_spec: str) -> int:
    """Run the station to the end of the reference or until a signal arrives."""
    pair = validate_pair(args.pair)
    k = keys(pair)
    conf = client_config(args.connect, args.zenoh_config)
    m2s, s2m = load_profiles(delay_spec)
    bounds = (delay_upper_bound_s(m2s), delay_upper_bound_s(s2m))
    epoch = random_epoch()
    dt = config.run.dt_s
    device = load_device(args.device, config, "master", args.device_option)
    reference_s = reference_from_config(config, device_robot(config, "master")).duration_s
    dur = run_duration_s(config, reference_s, bounds, args.duration_s)
    n = int(round(dur / dt))
    mp = master_params(config, bounds)
    metadata = {
        "config": {"json": json.dumps(to_dict(config))},
        "station": {
            "role": "master",
            "pair": pair,
            "epoch": str(epoch),
            "connect": args.connect,
            "rate_hz": repr(config.run.rate_hz),
            "delay": format_spec(m2s) + " | " + format_spec(s2m),
            "delay_bound_s": json.dumps(list(bounds)),
            "periods": str(n),
            "device": args.device,
        },
    }
    channels = Channels(
        (k.s2m_delivered, Feedback),
        (k.m2s_sent, Command),
        (k.master_state, MasterState),
        (k.master_playout, PlayoutState),
    )
    station = Station(NAME, args, conf, channels, period_ns(config), metadata)
    state = None
    playout = None
    rc = 0
    # --wait-for-slave-s counts from here, for the relay and then the slave
    wait_s = args.wait_for_slave_s
    t_give_up = time.monotonic() + wait_s
    try:
        try:
            if not station.connect(timeout_s=wait_s):
                return 0
        except TimeoutError:
            station.say(f"error: no relay answered at {args.connect} within {wait_s:g} s")
            return EXIT_FAILURE
        station.declare(station.session.liveliness().declare_token(f"teleop/{pair}/@live/master"))
        left_s = max(1e-3, t_give_up - time.monotonic()) if wait_s > 0 else 0.0
        found, live_sub = wait_for_slave(
            station.session, pair, station.stop, left_s, station.say, station.event
        )
        station.declare(live_sub)
        if not found:
            if not station.stop.is_set():
                station.say(f"error: no slave appeared within {wait_s:g} s")
                rc = EXIT_FAILURE
            return rc
        # The slave's token can be routed before the relay subscribes (see wait_for_relay).
        if not wait_for_relay(
            station.pub,
            station.stop,
            lambda: station.say(f"slave present; waiting for the relay to subscribe {k.m2s_sent}"),
        ):
            return rc
        station.say(
            f"slave present; running {config.run.method} on {config.run.reference} "
            f"for {n * dt:.1f} s (epoch {epoch})"
        )
        state = master_init(mp, device.read().q_rad, epoch)

        def step(t_ns: int, late_ns: int, arrivals: list, reading: Any) -> tuple:
            nonlocal state, playout
            state, out = master_period(mp, state, t_ns, late_ns, arrivals, reading)
            playout = out.playout
            return out.tau_motor, out.command, out.log, out.playout

        station.run(step, device, n)
    finally:
        station.stop_device(device)  # also when the loop never ran
        rejections = dict(state.reject_reasons) if state is not None else {}
        station.close(
            {
                "commands": station.periods,
                "rejections": rejections,
                "playout": playout_summary(playout, dt),
            }
        )
        detail = ", ".join(f"{r}={k}" for r, k in rejections.items()) or "none"
        print(
            f"{NAME}: sent {station.periods} of {n} commands, rejected feedback "
            f"{sum(rejections.values())} ({detail})",
            flush=True,
        )
        print(station.recorder_line("commands", "states", "feedback"), flush=True)
        print(station.playout_line("s2m", playout, dt), flush=True)
    return rc


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``teleop-master``.

    Args:
        argv: Arguments without the program name (default ``sys.argv[1:]``).

    Returns:
        Exit status: 0 ok, 1 runtime failure (no slave), 2 bad input, 3 model failure.
    """
    end_with_parent()  # a supervisor's child (teleop-demo): SIGTERM when it dies

    def body() -> int:
        args = build_parser().parse_args(sys.argv[1:] if argv is None else argv)
        validate_pair(args.pair)
        load_profiles(args.delay)
        config = config_of(args, method=args.method)
        client_config(args.connect, args.zenoh_config)
        zenoh.init_log_from_env_or("error")
        return run(args, config, args.delay)

    return guarded(NAME, body, failures=(zenoh.ZError, OSError))


if __name__ == "__main__":
    sys.exit(main())
