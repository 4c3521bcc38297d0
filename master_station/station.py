r"""``teleop-master``: simulated master device, operator hand and delay-compensating law over Zenoh.

The master half of the bilateral loop of Dikyar et al. (IECON 2010), Fig. 3: newest delayed
feedback -> controller (SMO predictor observer eqs. 15-25 with the PD of eq. 37, or another
method of :mod:`common.controllers`) -> master DOB (eq. 10) -> command ``u(t)`` with seq k.
The operator is the hand impedance of :mod:`common.sim`:
``f_hand = K_h (x_ref - x) + B_h (dx_ref - J dq)``, ``tau_hand = J^T f_hand``.
Every computation is :mod:`common.core`, in the order of :func:`common.sim.run`.

The station waits (visibly) for the slave's liveliness token ``teleop/P/@live/slave``,
then runs the reference to its end (reference length including the final hold, or
``--duration-s``) at the fixed rate and exits 0. If the token goes during the run (slave
killed: ~10 ms; slave's link partitioned: one 1 s lease; relay gone), the master says
"slave gone", records the event on ``/log`` and **keeps sending**: the slave holds on its
watchdog meanwhile, and a restarted or reconnected slave picks the commands up at once
("slave back"). Commands are published by a sender thread
(:class:`slave_station.runtime.Sender`), so a stuck link never stalls the loop.

Usage::

    teleop-master --connect tcp/127.0.0.1:7447 --pair default --method smo --reference five \
                  --record master.mcap [--robot pantograph] [--delay SPEC] [--config FILE]
                  [--set k=v ...] [--duration-s S] [--wait-for-slave-s S]
"""

from __future__ import annotations

import contextlib
import gc
import json
import sys
import threading
import time
from collections.abc import Callable
from typing import Any

import numpy as np
import zenoh

from common.channel import DEFAULT_SPEC, format_spec, parse_profile_argument
from common.cliargs import UserErrorParser, nonneg_float
from common.config import METHODS, REFERENCES, Config, resolve, to_dict
from common.core import (
    PlayoutBuffer,
    check_feedback,
    master_init,
    master_receive,
    master_step,
)
from common.errors import UserError
from common.messages import (
    NO_SEQ,
    Command,
    Feedback,
    MasterState,
    keys,
    validate_pair,
)
from common.recorder import ThreadedRecorder, install_shutdown_signals
from common.setup import (
    delay_upper_bound_s,
    device_disturbance,
    device_robot,
    master_params,
    reference_from_config,
)
from slave_station.runtime import (
    GIL_SWITCH_S,
    NS_PER_S,
    RECORDER_BATCH,
    DeadlineLoop,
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

NAME = "teleop-master"


def build_parser() -> UserErrorParser:
    """Parser of ``teleop-master``."""
    p = UserErrorParser(prog=NAME, description="Simulated master station (Zenoh client).")
    add_station_arguments(p)
    p.add_argument("--method", choices=METHODS, help="controller (default: config, smo)")
    p.add_argument("--reference", choices=REFERENCES, help="operator reference (default five)")
    p.add_argument(
        "--delay",
        default=DEFAULT_SPEC,
        help="channel profile SPEC or FILE.toml, only to derive the delay bound "
        "(plike damping, smo-dc); default %(default)s",
    )
    p.add_argument(
        "--duration-s",
        type=nonneg_float,
        help="run length [s] (default: config run.duration_s, 0 = reference plus hold)",
    )
    p.add_argument(
        "--wait-for-slave-s",
        type=nonneg_float,
        default=0.0,
        help="give up if no slave appears within this time [s]; 0 = wait forever",
    )
    return p


def _say(msg: str) -> None:
    print(f"{NAME}: {msg}", file=sys.stderr, flush=True)


def wait_for_slave(
    session: zenoh.Session,
    pair: str,
    stop: threading.Event,
    timeout_s: float,
    where: str,
    on_event: Callable[[int, str, str], None] | None = None,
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
        where: Relay endpoint, for the waiting message.
        on_event: Called as ``on_event(t_ns, level, text)`` on every token change after
            the first appearance (e.g. to record it); on a zenoh callback thread.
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
        _say(text)
        if on_event is not None:
            on_event(t, level, text)

    sub = session.liveliness().declare_subscriber(
        f"teleop/{pair}/@live/slave", on_live, history=True
    )
    if present.wait(0.3):
        return True, sub
    _say(f"waiting for slave on {where} (teleop/{pair}/@live/slave) ...")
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
    m2s, s2m = parse_profile_argument(delay_spec)
    bounds = (delay_upper_bound_s(m2s), delay_upper_bound_s(s2m))
    epoch = random_epoch()
    dt = config.run.dt_s
    period_ns = round(dt * NS_PER_S)
    robot = device_robot(config, "master")
    reference = reference_from_config(config, robot)
    dur = args.duration_s if args.duration_s is not None else config.run.duration_s
    if dur <= 0.0:
        dur = reference.duration_s
    n = int(round(dur / dt))
    mp = master_params(config, bounds)
    dist = device_disturbance(config, "master")
    q0 = reference.q_rad[0]
    q_m = q0.copy()
    dq_m = np.zeros(2)
    k_h = config.operator.stiffness_n_per_m
    b_h = config.operator.damping_ns_per_m
    jitter_ns = round(config.receiver.jitter_buffer_s * NS_PER_S)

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
        },
    }
    rec = ThreadedRecorder(
        args.record, metadata=metadata, flush_period_s=0.25, batch=RECORDER_BATCH
    )
    ch_tx = rec.register(k.m2s_sent, Command)
    ch_rx = rec.register(k.s2m_delivered, Feedback)
    ch_state = rec.register(k.master_state, MasterState)
    rec.flush()

    stop = threading.Event()
    restore = install_shutdown_signals(stop.set)
    session = None
    loop = DeadlineLoop(period_ns)
    malformed = 0
    kk = 0  # periods run = commands and MasterState messages handed to the recorder
    n_rx = 0  # feedback received and handed to the recorder
    tx_dropped = 0  # commands the sender thread could not send (link stuck)
    rc = 0
    try:
        session = open_session(conf, stop, lambda: _say(f"connecting to relay at {args.connect}"))
        if session is None:
            return 0
        inbox, sub, pub = declare_station_io(session, k.s2m_delivered, Feedback, k.m2s_sent)
        token = session.liveliness().declare_token(f"teleop/{pair}/@live/master")

        def on_event(t_ns: int, level: str, text: str) -> None:
            with contextlib.suppress(Exception):  # recorder closed at exit
                rec.log_event(t_ns, level, "master", text)

        found, live_sub = wait_for_slave(
            session, pair, stop, args.wait_for_slave_s, args.connect, on_event
        )
        if not found:
            if not stop.is_set():
                print(f"error: no slave appeared within {args.wait_for_slave_s} s", file=sys.stderr)
                rc = 1
            return rc
        # The slave's token can be routed before the relay subscribes (see wait_for_relay).
        if not wait_for_relay(
            pub,
            stop,
            lambda: _say(f"slave present; waiting for the relay to subscribe {k.m2s_sent}"),
        ):
            return rc
        _say(
            f"slave present; running {config.run.method} on {config.run.reference} "
            f"for {n * dt:.1f} s (epoch {epoch})"
        )
        ms = master_init(mp, (float(q0[0]), float(q0[1])))
        playout = PlayoutBuffer(period_ns, jitter_ns)
        play_epoch = 0
        rtt_ns = -1
        items = inbox.items
        x_ref_all, dx_ref_all = reference.x_m, reference.dx_m_s
        q_ref_all = reference.q_rad
        n_ref = len(x_ref_all)
        fk, jac, step = robot.forward_kinematics, robot.jacobian, robot.step
        sender = Sender(pub, rt_priority=args.rt_priority)
        put, write = sender.put, rec.write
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
        while not stop.is_set():
            # 1. receive feedback into the delay regulator, newest due one to the law
            while items:
                t_arr, data, fb = items.popleft()
                write(ch_rx, t_arr, data)
                n_rx += 1
                if fb is None:
                    malformed += 1
                    continue
                # Judged on arrival, before the regulator: a stale, non-finite or foreign
                # message must not move its timeline.
                if check_feedback(ms, fb.epoch, fb.seq, fb.q_rad, fb.dq_rad_s, t_tick):
                    ms = ms._replace(rejected=ms.rejected + 1)
                    continue
                if fb.epoch != play_epoch:  # a (re)started slave: new timeline
                    playout.reset()
                    play_epoch = fb.epoch
                if fb.cmd_epoch == epoch and fb.cmd_seq >= 0:
                    rtt_ns = t_arr - fb.cmd_stamp_ns
                # On the nominal tick grid, as sim.py: one feedback per period, no phase jitter.
                playout.push(fb.seq, fb, t_tick)
            due = playout.pop_due(t_tick)
            if due is not None:
                echo = due.cmd_seq if due.cmd_epoch == epoch else NO_SEQ
                ms, _ = master_receive(
                    ms, due.epoch, due.seq, echo, due.q_rad, due.dq_rad_s, t_tick
                )
            # 2. operator hand and law
            x_m = fk(q_m)
            jac_m = jac(q_m)
            kr = kk if kk < n_ref else n_ref - 1
            f_hand = k_h * (x_ref_all[kr] - x_m) + b_h * (dx_ref_all[kr] - jac_m @ dq_m)
            tau_hand = jac_m.T @ f_hand
            qm = (float(q_m[0]), float(q_m[1]))
            dqm = (float(dq_m[0]), float(dq_m[1]))
            ms, mo = master_step(mp, ms, qm, dqm, (float(tau_hand[0]), float(tau_hand[1])))
            c = mo.control
            # 3. publish and record
            cmd = Command(
                stamp_ns=t_ns,
                epoch=epoch,
                seq=kk,
                tau_nm=c.tau,
                q_ref_rad=c.q_ref,
                dq_ref_rad_s=c.dq_ref,
                kp_nm_per_rad=c.kp,
                kd_nms_per_rad=c.kd,
                flags=c.flags,
            )
            data = cmd.encode()
            put(data)
            write(ch_tx, t_ns, data)
            xr = x_ref_all[kr]
            qr = q_ref_all[kr]
            st = MasterState(
                stamp_ns=t_ns,
                seq=kk,
                q_rad=qm,
                dq_rad_s=dqm,
                q_ref_rad=(float(qr[0]), float(qr[1])),
                x_m=(float(x_m[0]), float(x_m[1])),
                x_ref_m=(float(xr[0]), float(xr[1])),
                p_e_rad=c.p_est,
                w_e_rad_s=c.w_est,
                p_d_rad=ms.p_d,
                u_nm=c.tau,
                tau_dis_hat_nm=mo.tau_dis_hat,
                f_operator_n=(float(f_hand[0]), float(f_hand[1])),
                loop_late_ns=late,
                fb_seq=ms.fb_seq,
                rtt_ns=rtt_ns,
                rejected_total=malformed + ms.rejected,
            )
            write(ch_state, t_ns, st.encode())
            # 4. plant over the period, inputs held
            tau_ext = dist.at((t_ns - t0) * 1e-9) if dist.active else None
            q_m, dq_m = step(
                q_m, dq_m, np.asarray(mo.tau_motor), dt, tau_ext=tau_ext, f_handle=f_hand
            )
            kk += 1
            if kk >= n:
                break
            t_ns, late = loop.wait()
            t_tick = t_ns - late
        gc.unfreeze()
        sys.setswitchinterval(switch)
        sender.close()
        tx_dropped = sender.dropped
        if kk < n:
            rc = 0  # stopped by a signal: still a clean exit
        for entity in (live_sub, token, sub, pub):
            with contextlib.suppress(zenoh.ZError):
                entity.undeclare()
    finally:
        restore()
        if session is not None:
            session.close()
        timing = loop.summary()
        timing["commands"] = kk
        timing["malformed_feedback"] = malformed
        with contextlib.suppress(Exception):
            rec.add_metadata("timing", {"json": json.dumps(timing)})
        rec.close()
        rs = rec.stats()
        print(timing_line(NAME, timing), flush=True)
        print(
            f"{NAME}: sent {kk} of {n} commands, malformed feedback {malformed}, "
            f"rejected feedback {ms.rejected}",
            flush=True,
        )
        print(
            f"{NAME}: recorded {kk} commands, {kk} states, {n_rx} feedback received "
            f"(recorder wrote {rs.messages_written}, dropped {rs.messages_dropped}); "
            f"commands not sent (link stuck) {tx_dropped}",
            flush=True,
        )
    return rc


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``teleop-master``.

    Args:
        argv: Arguments without the program name (default ``sys.argv[1:]``).

    Returns:
        Exit status: 0 ok, 1 runtime failure (no slave), 2 bad input.
    """
    try:
        args = build_parser().parse_args(sys.argv[1:] if argv is None else argv)
        validate_pair(args.pair)
        parse_profile_argument(args.delay)
        config = resolve(
            args.config,
            args.set,
            robot=args.robot,
            method=args.method,
            reference=args.reference,
            rate_hz=args.rate_hz,
        )
        client_config(args.connect, args.zenoh_config)
        zenoh.init_log_from_env_or("error")
        return run(args, config, args.delay)
    except UserError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except zenoh.ZError as exc:
        print(f"error: zenoh: {exc}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
