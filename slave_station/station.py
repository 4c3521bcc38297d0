r"""``teleop-slave``: the simulated slave device (pantograph or SCARA) with its DOB over Zenoh.

The slave half of the bilateral loop of Dikyar et al. (IECON 2010), Fig. 3: it applies the
newest valid command of the master (the generic slave law of :func:`common.core.slave_step`
with the slave DOB of Lemma 1, eq. 10), and publishes its position and velocity with the
echo of the applied command. Everything it computes is :mod:`common.core`, in the order of
:func:`common.sim.run`; this shell only adds the wall clock, Zenoh and the MCAP log.

One period (1 kHz by default, absolute deadlines):

1. drain the commands the subscriber callback decoded and enqueued (with local receive
   times); ``slave_receive`` validates each (rejections counted, the first of each reason
   reported once); valid ones go into the :class:`common.core.PlayoutBuffer`;
2. the due command (if any) is applied (``slave_apply``); ``slave_step`` (watchdog hold
   built in) gives the torque and the echo fields;
3. publish ``Feedback`` on ``teleop/P/s2m/sent`` (express, through the sender thread
   :class:`slave_station.runtime.Sender`, so a stuck link never stalls the loop), record
   it, the received bytes and ``SlaveState``; integrate the simulated plant over the period.

Faults: when the master's liveliness token goes (master killed, relay gone, partition) the
slave says "master gone" and records it on ``/log``; it holds through the watchdog, which
fires ``watchdog_s`` after the last command was applied (no command comes from a vanished
master). After a relay restart or a healed partition the zenoh client reconnects by itself
(retry every <= 0.5 s, 1 s lease) and the next valid command ends the hold. At exit it
prints how many messages it handed to the recorder, to check the log against.

Usage::

    teleop-slave --connect tcp/127.0.0.1:7447 --pair default --robot pantograph \
                 --record slave.mcap [--config FILE] [--set k=v ...] [--rate-hz 1000]
                 [--duration-s 0]
"""

from __future__ import annotations

import contextlib
import gc
import json
import logging
import sys
import threading
import time
from typing import Any

import numpy as np
import zenoh

from common.cliargs import UserErrorParser, nonneg_float
from common.config import Config, resolve, to_dict
from common.core import AppliedCommand, PlayoutBuffer, slave_apply, slave_init, slave_receive
from common.core import slave_step as core_slave_step
from common.errors import UserError
from common.messages import Command, Feedback, SlaveState, keys, validate_pair
from common.recorder import ThreadedRecorder, install_shutdown_signals
from common.setup import device_disturbance, device_robot, reference_from_config, slave_params
from slave_station.runtime import (
    GIL_SWITCH_S,
    NS_PER_S,
    RECORDER_BATCH,
    DeadlineLoop,
    Reporter,
    Sender,
    add_station_arguments,
    client_config,
    declare_station_io,
    open_session,
    random_epoch,
    set_realtime,
    set_realtime_threads,
    timing_line,
    wait_for_relay,
)

NAME = "teleop-slave"
log = logging.getLogger(NAME)


def build_parser() -> UserErrorParser:
    """Parser of ``teleop-slave``."""
    p = UserErrorParser(prog=NAME, description="Simulated slave robot station (Zenoh client).")
    add_station_arguments(p)
    p.add_argument(
        "--duration-s",
        type=nonneg_float,
        default=0.0,
        help="stop after this long [s]; 0 = until SIGINT/SIGTERM (default)",
    )
    return p


def initial_position(config: Config) -> np.ndarray:
    """Start pose: the reference's start configuration plus the slave's offset (as sim.py). [rad]"""
    robot = device_robot(config, "master")
    q0 = reference_from_config(config, robot).q_rad[0]
    return q0 + np.asarray(config.slave.initial_offset_rad)


def run(args: Any, config: Config) -> int:
    """Run the station until the duration ends or a signal arrives."""
    pair = validate_pair(args.pair)
    k = keys(pair)
    conf = client_config(args.connect, args.zenoh_config)
    epoch = random_epoch()
    dt = config.run.dt_s
    period_ns = round(dt * NS_PER_S)
    robot = device_robot(config, "slave")
    sp = slave_params(config)
    dist = device_disturbance(config, "slave")
    q = initial_position(config)
    dq = np.zeros(2)
    jitter_ns = round(config.receiver.jitter_buffer_s * NS_PER_S)

    metadata = {
        "config": {"json": json.dumps(to_dict(config))},
        "station": {
            "role": "slave",
            "pair": pair,
            "epoch": str(epoch),
            "connect": args.connect,
            "rate_hz": repr(config.run.rate_hz),
        },
    }
    rec = ThreadedRecorder(
        args.record, metadata=metadata, flush_period_s=0.25, batch=RECORDER_BATCH
    )
    ch_rx = rec.register(k.m2s_delivered, Command)
    ch_tx = rec.register(k.s2m_sent, Feedback)
    ch_state = rec.register(k.slave_state, SlaveState)
    rec.flush()

    stop = threading.Event()
    restore = install_shutdown_signals(stop.set)
    reporter = Reporter(NAME)
    session = None
    loop = DeadlineLoop(period_ns)
    reasons: dict[str, int] = {}
    malformed = 0
    n_rx = 0  # commands received and handed to the recorder
    tx_dropped = 0  # feedback the sender thread could not send (link stuck)
    kk = 0  # periods run = feedback and SlaveState messages handed to the recorder
    state = None
    try:
        session = open_session(
            conf,
            stop,
            lambda: print(
                f"{NAME}: connecting to relay at {args.connect} ...", file=sys.stderr, flush=True
            ),
        )
        if session is None:
            return 0
        inbox, sub, pub = declare_station_io(session, k.m2s_delivered, Command, k.s2m_sent)
        if not wait_for_relay(
            pub,
            stop,
            lambda: print(
                f"{NAME}: connected; waiting for the relay to subscribe {k.s2m_sent} ...",
                file=sys.stderr,
                flush=True,
            ),
        ):
            return 0
        token = session.liveliness().declare_token(f"teleop/{pair}/@live/slave")

        def on_master(s: zenoh.Sample) -> None:
            # Zenoh callback thread: the hold itself is the watchdog in the loop (no commands
            # come from a vanished master); here only the event, with its detection time.
            t = time.monotonic_ns()
            if s.kind == zenoh.SampleKind.PUT:
                text = f"master present ({s.key_expr})"
            else:
                text = f"master gone ({s.key_expr}), holding"
            print(f"{NAME}: {text}", file=sys.stderr, flush=True)
            with contextlib.suppress(Exception):  # recorder closed at exit
                rec.log_event(
                    t, "info" if s.kind == zenoh.SampleKind.PUT else "warning", "slave", text
                )

        live_sub = session.liveliness().declare_subscriber(
            f"teleop/{pair}/@live/master", on_master, history=True
        )
        print(
            f"{NAME}: waiting for master on {args.connect} (pair {pair}, epoch {epoch}); "
            "holding position",
            file=sys.stderr,
            flush=True,
        )
        state = slave_init(sp, (float(q[0]), float(q[1])))
        playout = PlayoutBuffer(period_ns, jitter_ns)
        play_epoch = 0
        n_max = round(args.duration_s / dt) if args.duration_s > 0 else -1
        items = inbox.items
        fk = robot.forward_kinematics
        step = robot.step
        dist_active = dist.active
        sender = Sender(pub, rt_priority=args.rt_priority)
        put = sender.put
        write = rec.write
        no_ext = None
        why = set_realtime(args.rt_priority) or set_realtime_threads(args.rt_priority)
        if why:
            print(f"{NAME}: {why}", file=sys.stderr, flush=True)
        gc.collect()
        gc.freeze()
        switch = sys.getswitchinterval()
        sys.setswitchinterval(GIL_SWITCH_S)
        t_ns = loop.start()
        t0 = t_ns
        late = 0
        t_tick = t_ns  # nominal start of this period [ns]
        while not stop.is_set() and kk != n_max:
            # 1. receive
            while items:
                t_arr, data, cmd = items.popleft()
                write(ch_rx, t_arr, data)
                n_rx += 1
                if cmd is None:
                    malformed += 1
                    if malformed == 1:
                        reporter.say("rejected command: malformed (counted, reported once)")
                    continue
                ac = AppliedCommand(
                    cmd.epoch,
                    cmd.seq,
                    cmd.stamp_ns,
                    cmd.tau_nm,
                    cmd.q_ref_rad,
                    cmd.dq_ref_rad_s,
                    cmd.kp_nm_per_rad,
                    cmd.kd_nms_per_rad,
                    cmd.flags,
                )
                state, reason = slave_receive(sp, state, ac, t_arr)
                if reason:
                    n = reasons.get(reason, 0) + 1
                    reasons[reason] = n
                    if n == 1:
                        reporter.say(f"rejected command: {reason} (counted, reported once)")
                    continue
                if ac.epoch != play_epoch:  # a (re)started master: new timeline
                    playout.reset()
                    play_epoch = ac.epoch
                # On the nominal tick grid, as sim.py: one command per period, no phase jitter.
                playout.push(ac.seq, ac, t_tick)
            due = playout.pop_due(t_tick)
            if due is not None:
                state = slave_apply(state, due, t_tick)
            # 2. step
            qs = (float(q[0]), float(q[1]))
            dqs = (float(dq[0]), float(dq[1]))
            state, so = core_slave_step(sp, state, t_tick, qs, dqs)
            # 3. publish and record
            fb = Feedback(
                stamp_ns=t_ns,
                epoch=epoch,
                seq=kk,
                cmd_seq=so.cmd_seq,
                cmd_stamp_ns=so.cmd_stamp_ns,
                cmd_epoch=so.cmd_epoch,
                q_rad=qs,
                dq_rad_s=dqs,
                tau_nm=so.tau,
                flags=so.flags,
            )
            data = fb.encode()
            put(data)
            write(ch_tx, t_ns, data)
            x = fk(q)
            st = SlaveState(
                stamp_ns=t_ns,
                seq=kk,
                q_rad=qs,
                dq_rad_s=dqs,
                x_m=(float(x[0]), float(x[1])),
                tau_nm=so.tau,
                tau_dis_hat_nm=so.tau_dis_hat,
                cmd_seq=so.cmd_seq,
                cmd_age_ns=t_ns - so.cmd_stamp_ns if so.cmd_seq >= 0 else -1,
                loop_late_ns=late,
                flags=so.flags,
                rejected_total=state.rejected + malformed,
            )
            write(ch_state, t_ns, st.encode())
            # 4. plant over the period, inputs held
            tau_ext = dist.at((t_ns - t0) * 1e-9) if dist_active else no_ext
            q, dq = step(q, dq, np.asarray(so.tau), dt, tau_ext=tau_ext)
            kk += 1
            if kk == n_max:
                break
            t_ns, late = loop.wait()
            t_tick = t_ns - late
        gc.unfreeze()
        sys.setswitchinterval(switch)
        sender.close()
        tx_dropped = sender.dropped
        for entity in (live_sub, token, sub, pub):
            with contextlib.suppress(zenoh.ZError):
                entity.undeclare()
    finally:
        restore()
        if session is not None:
            session.close()
        reporter.close()
        timing = loop.summary()
        rejections = dict(reasons)
        if malformed:
            rejections["malformed"] = malformed
        timing["rejections"] = rejections
        with contextlib.suppress(Exception):
            rec.add_metadata("timing", {"json": json.dumps(timing)})
        rec.close()
        rs = rec.stats()
        print(timing_line(NAME, timing), flush=True)
        print(
            f"{NAME}: recorded {kk} feedback, {kk} states, {n_rx} commands received "
            f"(recorder wrote {rs.messages_written}, dropped {rs.messages_dropped}); "
            f"feedback not sent (link stuck) {tx_dropped}",
            flush=True,
        )
        total = sum(rejections.values())
        detail = ", ".join(f"{r}={n}" for r, n in rejections.items()) or "none"
        print(f"{NAME}: rejected commands {total} ({detail})", flush=True)
        if state is not None and state.holding:
            print(f"{NAME}: ended holding position", flush=True)
    return 0


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``teleop-slave``.

    Args:
        argv: Arguments without the program name (default ``sys.argv[1:]``).

    Returns:
        Exit status: 0 ok, 1 runtime failure, 2 bad input.
    """
    try:
        args = build_parser().parse_args(sys.argv[1:] if argv is None else argv)
        validate_pair(args.pair)
        config = resolve(args.config, args.set, robot=args.robot, rate_hz=args.rate_hz)
        client_config(args.connect, args.zenoh_config)  # validate before creating files
        zenoh.init_log_from_env_or("error")
        return run(args, config)
    except UserError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except zenoh.ZError as exc:
        print(f"error: zenoh: {exc}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
