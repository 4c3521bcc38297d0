r"""The slave station's period: validate and play out commands, apply the law, report back.

The slave half of the bilateral loop of Dikyar et al. (IECON 2010), Fig. 3. The simulator
(:mod:`common.sim`) and the networked station (:mod:`slave_station.station`) both call
:func:`slave_period` once per loop period; only the clock and the transport differ.

One period at local time ``t``, given the commands that arrived since the last one and the
device's joint state:

1. each arrival is validated on arrival (:func:`check_command`: non-finite, out of range,
   not newer, a foreign master, too old; rejections counted by reason) before it may touch
   the playout's timeline; a new master epoch starts a new timeline;
2. the playout (:class:`common.station.playout.Playout`) moves to this period's position;
   the blend of the commands around it (:func:`blend_commands`) becomes the applied one
   (:func:`slave_apply`), with its fractional position echoed to the master;
3. :func:`slave_step`: the generic slave law
   ``tau_ref = tau + kp (q_ref - q) + kd (dq_ref - dq)`` with the slave DOB (Lemma 1,
   eq. 10) when the command asks for it, then the torque limit. The feed-forward
   ``tau`` is scaled by how far the playout moved (at most ``1 + max_rate``; 0 while it
   holds, except in contact). A gap of the command playout switches to the stop law (a
   controlled stop within ``gap_reach_m``, DOB on) and its end to a re-engagement without
   a jump; the watchdog's hold after ``watchdog_s`` keeps the stop's point;
4. the feedback (joint state, with the echo of the applied command, which lets the master
   measure round trips without clock sync) and the state to log.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import cython

from common.control.controllers import FLAG_SLAVE_DOB, Gains
from common.control.dob import DobParams, DobState, dob_init, dob_step
from common.control.force import (
    SlaveForceState,
    damping_for,
    handle_force,
    joint_torque,
    rfob_step,
    slave_force_init,
    tdpa_port,
    wave_slave,
)
from common.messages import (
    COMMAND_FLAG_SLAVE_RFOB,
    COMMAND_FLAG_STATE_REF,
    COMMAND_FLAG_TDPA,
    COMMAND_FLAG_WAVE,
    DIRECTION_M2S,
    FEEDBACK_FLAG_GAP_STOP,
    FEEDBACK_FLAG_REENGAGING,
    FEEDBACK_FLAG_TORQUE_LIMITED,
    FEEDBACK_FLAG_WATCHDOG_HOLD,
    NO_SEQ,
    Command,
    Feedback,
    PlayoutState,
    SlaveState,
)
from common.model.devices import NAN_JACOBIAN, DeviceReading
from common.records import ZERO, Int, Pair
from common.station.playout import (
    MALFORMED,
    OWN_STALL_NS,
    Playout,
    PlayoutParams,
    count_reason,
)

# Without a valid command for this many watchdog periods, the transit baseline resets. [-]
REBASELINE_WATCHDOGS = 10
# A STATE_REF command's state is tracked at full gain for this many reengage_s, then the
# gain fades out over one more: the slave is on it, velocity included, when it lets go. [-]
CATCH_HOLD = 4.0
# The torque hands over from the stop law to the command law in 1/this of reengage_s,
# and from the command law to the stop law as fast. [-]
TORQUE_HANDOVER = 4.0
# SlaveGapState.stop_ns once the stop law has the torque. [ns]
STOP_HANDED_OVER_NS = 1 << 62
# Velocity references beyond this are out of range. [rad/s]
MAX_COMMAND_SPEED_RAD_S = 100.0


def _clip(v: float, limit: float) -> float:
    return limit if v > limit else (-limit if v < -limit else v)


@cython.dataclasses.dataclass
class SlaveParams:
    """Constants of the slave station."""

    dob: DobParams
    hold_gains: Gains  # PD used by the watchdog hold
    torque_limit_nm: float
    watchdog_ns: Int
    max_command_age_ns: Int
    max_command_torque_nm: float
    max_command_angle_rad: float
    max_hold_reach_rad: float  # bound of the watchdog hold's coasting reach [rad]
    gap_ns: Int  # a hold of the command playout at least this long is a gap: stop [ns]
    gap_reach_m: float  # bound of the stop's handle travel [m]
    reengage_ns: Int  # blend from the stop law to the command law over this long [ns]
    max_rate: float  # the playout's time-stretch rate: bound of the feed-forward scale [-]
    playout: PlayoutParams  # of the commands
    model: Any  # the slave's model (common.model.robots.Robot) for the force observer
    rfob_pole: float  # exp(-g_r Ts) of the reaction force observer's low-pass [-]
    force_sensor: bool  # the force comes from a handle sensor, not the observer
    drift_rate: float  # wave / TDPA reference drift toward the master [1/s]
    wave_pole: float  # exp(-2 pi f Ts) of the slave's wave low-pass [-]


@cython.dataclasses.dataclass
class SlaveCoreState:
    """State of the slave station between periods."""

    k: Int  # next feedback seq
    epoch: Int  # this slave's run id (tells a restarted slave apart)
    dob: DobState
    tau_prev: Pair  # motor torque applied during the last period [N m]
    cmd: Command | None  # the applied command (a blend of two, see blend_commands)
    cmd_pos: float  # its playout position (-1: none yet)
    # how far the playout moved in the last period [commands]: scales the feed-forward
    # torque (0 while the playout holds)
    cmd_rate: float
    cmd_received_ns: Int  # local time the playout last moved to a new position [ns]
    holding: bool
    q_hold: Pair  # position held by the watchdog [rad]
    rejected: Int  # total rejected commands (malformed ones included)
    reject_reasons: tuple  # (reason, count), first-seen order
    # Smallest receive-time-minus-stamp seen for the current master epoch (clock offset
    # plus minimum delay; the hosts' clocks need not agree), None before the first. [ns]
    transit_min_ns: Int | None
    playout: Playout  # the command playout (mutable, owned by this state)
    play_epoch: Int  # master epoch of the playout's timeline (0: none yet)
    force: SlaveForceState  # force estimate and wave / TDPA port
    gap: SlaveGapState  # the stop during a gap and the re-engagement after it


@cython.dataclasses.dataclass
class SlaveGapState:
    """The slave's stop law during a gap (or the watchdog's hold) and the blend after it."""

    stopped: bool  # the stop law runs
    q_stop: Pair  # where it brakes to [rad]
    blend_ns: Int  # time since the re-engagement began (-1: not blending) [ns]
    # the command's reference minus the slave's position when the re-engagement began
    # (None: not known yet, set by the first command law) [rad]
    ref_offset: Any
    stop_ns: Int  # time since the stop began (the torque hands over to it) [ns]
    tau_from: Pair  # the torque when the stop began [N m]
    # the stop interrupted commands (a gap or a hold), not the start: the slave returns to
    # the state the commands carry when it re-engages
    after_commands: bool


@cython.dataclasses.dataclass
class SlaveOutput:
    """Result of :func:`slave_step`."""

    tau: Pair  # motor torque to apply [N m]
    tau_dis_hat: Pair  # DOB estimate [N m]
    cmd_seq: Int  # seq of the command applied (-1 when holding)
    cmd_pos: float  # its playout position (-1 when holding)
    cmd_stamp_ns: Int
    cmd_epoch: Int
    flags: Int  # FEEDBACK_FLAG_*
    tau_ext_hat: Pair  # the environment's joint torque, estimated [N m]
    f_ext_hat: Pair  # the same at the handle [N]
    wave_v: Pair  # wave variable sent back
    energy_j: float  # TDPA: energy into the network at the slave [J]
    observer_j: float  # TDPA observer / wave channel energy out [J] (NaN: no port)


@cython.dataclasses.dataclass
class SlavePeriod:
    """What one slave period produced."""

    tau: Pair  # motor torque for the device, held over the period [N m]
    feedback: Feedback  # to send to the master
    log: SlaveState  # to record
    playout: PlayoutState  # to record
    new_rejections: tuple  # rejection reasons seen for the first time this period


def slave_init(params: SlaveParams, q0: Pair, epoch: int, dq0: Pair = ZERO) -> SlaveCoreState:
    """Slave state holding ``q0`` until the first valid command."""
    q0 = (float(q0[0]), float(q0[1]))
    return SlaveCoreState(
        k=0,
        epoch=epoch,
        dob=dob_init(params.dob, dq0),
        tau_prev=ZERO,
        cmd=None,
        cmd_pos=-1.0,
        cmd_rate=0.0,
        cmd_received_ns=0,
        holding=True,
        q_hold=q0,
        rejected=0,
        reject_reasons=(),
        transit_min_ns=None,
        playout=Playout(params.playout),
        play_epoch=0,
        force=slave_force_init((float(dq0[0]), float(dq0[1]))),
        gap=SlaveGapState(True, q0, -1, None, STOP_HANDED_OVER_NS, ZERO, False),
    )


@cython.ccall
def check_command(params: SlaveParams, state: SlaveCoreState, cmd: Command, t_ns: Int) -> str:
    """Why ``cmd`` must be rejected at local time ``t_ns``, or '' if it is valid.

    Reasons: ``non-finite``, ``out-of-range``, ``foreign-epoch`` (another master while the
    current one is alive), ``too-old`` / ``from-future``: the command's transit time
    ``t_ns - stamp_ns`` exceeds the smallest one seen from this master by more than
    ``max_command_age`` (resp. undercuts it by as much). Comparing transit times, not
    stamps, makes the check independent of the offset between the two hosts' clocks. The
    order of valid commands is the playout's business (``not-newer``, ``duplicate``).
    """
    v: float  # a C double when compiled
    # (Not a starred tuple of the fields: Cython 3.3 types its items as the fields' type.)
    vectors = (
        cmd.tau_nm, cmd.q_ref_rad, cmd.dq_ref_rad_s, cmd.kp_nm_per_rad, cmd.kd_nms_per_rad,
        cmd.wave_u, cmd.wave_b_nms_per_rad,
    )  # fmt: skip
    for pair in vectors:
        for v in pair:
            if not math.isfinite(v):
                return "non-finite"
    if not math.isfinite(cmd.energy_j):
        return "non-finite"
    tl, al = params.max_command_torque_nm, params.max_command_angle_rad
    for v in cmd.tau_nm:
        if abs(v) > tl:
            return "out-of-range"
    for v in cmd.q_ref_rad:
        if abs(v) > al:
            return "out-of-range"
    for v in cmd.dq_ref_rad_s:
        if abs(v) > MAX_COMMAND_SPEED_RAD_S:
            return "out-of-range"
    for pair in (cmd.kp_nm_per_rad, cmd.kd_nms_per_rad, cmd.wave_b_nms_per_rad):
        for v in pair:
            if v < 0.0 or v > 1e4:
                return "out-of-range"
    current = state.cmd
    if current is not None and cmd.epoch != current.epoch and not state.holding:
        return "foreign-epoch"
    transit_min = state.transit_min_ns
    if transit_min is not None and (current is None or cmd.epoch == current.epoch):
        age_ns = (t_ns - cmd.stamp_ns) - transit_min
        if age_ns > params.max_command_age_ns:
            return "too-old"
        if age_ns < -params.max_command_age_ns:
            return "from-future"
    return ""


def _replace(s: SlaveCoreState, **changes: Any) -> SlaveCoreState:
    """``s`` with some fields changed (off the per-period path)."""
    return dataclasses.replace(s, **changes)


def _rejected(state: SlaveCoreState, reason: str) -> SlaveCoreState:
    s = state
    return SlaveCoreState(
        s.k, s.epoch, s.dob, s.tau_prev, s.cmd, s.cmd_pos, s.cmd_rate, s.cmd_received_ns, s.holding,
        s.q_hold, s.rejected + 1, count_reason(s.reject_reasons, reason), s.transit_min_ns,
        s.playout, s.play_epoch, s.force, s.gap,
    )  # fmt: skip


def _with_transit(state: SlaveCoreState, transit_min_ns: Int | None) -> SlaveCoreState:
    s = state
    return SlaveCoreState(
        s.k, s.epoch, s.dob, s.tau_prev, s.cmd, s.cmd_pos, s.cmd_rate, s.cmd_received_ns, s.holding,
        s.q_hold, s.rejected, s.reject_reasons, transit_min_ns, s.playout, s.play_epoch,
        s.force, s.gap,
    )  # fmt: skip


@cython.ccall
def slave_receive(params: SlaveParams, state: SlaveCoreState, cmd: Command, t_ns: Int) -> tuple:
    """Validate an arriving command; count it if rejected (it is not applied yet).

    Args:
        params: constants.
        state: current state.
        cmd: the decoded command.
        t_ns: local receive time on the clock the command stamps are compared with. [ns]

    Returns:
        The new state and '' if valid (hand it to the playout, then :func:`slave_apply`),
        else the rejection reason.
    """
    reason = check_command(params, state, cmd, t_ns)
    if reason:
        return _rejected(state, reason), reason
    transit = t_ns - cmd.stamp_ns
    current = state.cmd
    if state.transit_min_ns is None or (current is not None and cmd.epoch != current.epoch):
        return _with_transit(state, transit), ""
    if transit < state.transit_min_ns:
        return _with_transit(state, transit), ""
    return state, ""


@cython.ccall
def blend_commands(a: Command, b: Command, frac: float) -> Command:
    """The command between ``a`` and the next received ``b``: ``a + frac (b - a)``.

    Torque, references, gains, the wave variable and the TDPA energy are blended linearly;
    seq, stamp, epoch, flags and the wave impedance are ``a``'s (the playout position says
    how far toward ``b``).
    """
    if frac == 0.0:
        return a
    g: float = frac
    f: float = 1.0 - frac
    t0, t1 = a.tau_nm, b.tau_nm
    q0, q1 = a.q_ref_rad, b.q_ref_rad
    w0, w1 = a.dq_ref_rad_s, b.dq_ref_rad_s
    p0, p1 = a.kp_nm_per_rad, b.kp_nm_per_rad
    d0, d1 = a.kd_nms_per_rad, b.kd_nms_per_rad
    return Command(
        a.stamp_ns,
        a.epoch,
        a.seq,
        (f * t0[0] + g * t1[0], f * t0[1] + g * t1[1]),
        (f * q0[0] + g * q1[0], f * q0[1] + g * q1[1]),
        (f * w0[0] + g * w1[0], f * w0[1] + g * w1[1]),
        (f * p0[0] + g * p1[0], f * p0[1] + g * p1[1]),
        (f * d0[0] + g * d1[0], f * d0[1] + g * d1[1]),
        a.flags,
        (f * a.wave_u[0] + g * b.wave_u[0], f * a.wave_u[1] + g * b.wave_u[1]),
        a.wave_b_nms_per_rad,
        f * a.energy_j + g * b.energy_j,
    )


@cython.ccall
def slave_apply(
    state: SlaveCoreState, cmd: Command, pos: float, rate: float, t_ns: Int
) -> SlaveCoreState:
    """Make ``cmd`` (the playout's output at position ``pos``, at ``t_ns``) the applied one.

    ``rate`` is how far the playout moved this period, in commands (0 while it holds).
    """
    s = state
    return SlaveCoreState(
        s.k, s.epoch, s.dob, s.tau_prev, cmd, pos, rate, t_ns, s.holding, s.q_hold,
        s.rejected, s.reject_reasons, s.transit_min_ns, s.playout, s.play_epoch, s.force, s.gap,
    )  # fmt: skip


@cython.ccall
def _coast_end(params: SlaveParams, q: Pair, dq: Pair) -> tuple:
    """Where the joints would coast to on the nominal model: ``q + dq J/b``, bounded.

    The watchdog holds there. A command stream that resumes after a hold then finds the
    slave at the final position of its free motion, the state the master's open-loop
    predictor carries forward (its free response is the same), so the hold leaves no
    lasting offset. The reach is bounded by ``max_hold_reach_rad`` (and is the plain
    position for an undamped model).
    """
    out = [0.0, 0.0]
    d = params.dob
    lim: float = params.max_hold_reach_rad
    for i in (0, 1):
        reach: float = 0.0
        if d.b_nom[i] > 0.0:
            reach = _clip(dq[i] * d.J_nom[i] / d.b_nom[i], lim)
        out[i] = q[i] + reach
    return (out[0], out[1])


@cython.ccall
def _stop_point(params: SlaveParams, q: Pair, dq: Pair, jac: tuple) -> tuple:
    """Where the stop law brakes the joints to from ``(q, dq)``: ``q + 2 dq / omega``.

    The stop law is a critically damped PD (natural frequency ``omega``) with the DOB on:
    from velocity ``dq`` toward ``q + 2 dq / omega`` it decelerates monotonically, without
    overshoot, and comes to rest there. The handle's travel to that point (through the
    Jacobian) is bounded by ``gap_reach_m`` (with no Jacobian, each joint by
    ``max_hold_reach_rad``): a faster slave brakes harder.
    """
    kp, kd = params.hold_gains
    # kp = J omega^2 and kd = 2 omega J: 2 / omega = kd / kp
    reach = [0.0, 0.0]
    for i in (0, 1):
        reach[i] = dq[i] * kd[i] / kp[i] if kp[i] > 0.0 else 0.0
    j11: float = jac[0]
    j12: float = jac[1]
    j21: float = jac[2]
    j22: float = jac[3]
    dx0: float = j11 * reach[0] + j12 * reach[1]
    dx1: float = j21 * reach[0] + j22 * reach[1]
    dist: float = math.hypot(dx0, dx1)
    if math.isfinite(dist):
        if dist > params.gap_reach_m:
            g: float = params.gap_reach_m / dist
            reach[0] *= g
            reach[1] *= g
    else:
        lim: float = params.max_hold_reach_rad
        reach[0] = _clip(reach[0], lim)
        reach[1] = _clip(reach[1], lim)
    return (float(q[0]) + reach[0], float(q[1]) + reach[1])


@cython.ccall
def slave_step(
    params: SlaveParams,
    state: SlaveCoreState,
    t_ns: Int,
    q: Pair,
    dq: Pair,
    jac: tuple = NAN_JACOBIAN,
    f_sensor: Pair = ZERO,
) -> tuple:
    """The law at local time ``t_ns`` with the measured joint state.

    The command law (the method's: feed-forward torque scaled by the playout's rate plus
    the command's PD, or its wave / TDPA port, with the DOB) runs while commands play. A
    gap of the command playout (a hold of at least ``gap_ns``) switches to the stop law:
    the hold's critically damped PD toward :func:`_stop_point` with the full DOB, so the
    slave brakes to rest within ``gap_reach_m`` instead of coasting, and holds a contact
    where it is. The watchdog's hold (no command for ``watchdog_s``) keeps that point.
    When commands play again, the reference the command law follows starts where the slave
    is and joins the command's over ``reengage_ns`` while the torque hands over from the
    stop law in a quarter of that: no jump in torque; a predictor's command state
    (``COMMAND_FLAG_STATE_REF``) is tracked until the slave is back on it.

    Args:
        params: constants.
        state: state after this period's command was applied.
        t_ns: local time. [ns]
        q: joint angles. [rad]
        dq: joint velocities. [rad/s]
        jac: the handle Jacobian (J11, J12, J21, J22). [m/rad]
        f_sensor: the handle force sensor's reading (``force.source = "sensor"``). [N]

    Returns:
        The new state (``k`` incremented) and the :class:`SlaveOutput`: the torque with
        the feedback's echo fields.
    """
    fs: SlaveForceState = state.force
    gs: SlaveGapState = state.gap
    dob_state, tau_hat = dob_step(params.dob, state.dob, state.tau_prev, dq)
    cmd = state.cmd
    since_ns = t_ns - state.cmd_received_ns
    fresh = cmd is not None and since_ns <= params.watchdog_ns
    transit_min = state.transit_min_ns
    if cmd is not None and since_ns > REBASELINE_WATCHDOGS * params.watchdog_ns:
        # No valid command for a long time (master gone, or a wrong baseline rejecting
        # everything): the next valid command sets a new transit-time baseline.
        transit_min = None
    in_gap: bool = cmd is not None and state.playout.gap_ns >= params.gap_ns
    stopped: bool = gs.stopped
    q_stop = gs.q_stop
    blend_ns: Int = gs.blend_ns
    ref_offset = gs.ref_offset
    stop_ns: Int = gs.stop_ns
    tau_from = gs.tau_from
    after_commands: bool = gs.after_commands
    if (in_gap or not fresh) and not stopped:
        stopped = True
        after_commands = True
        q_stop = _stop_point(params, q, dq, jac)
        blend_ns = -1
        stop_ns = 0
        tau_from = state.tau_prev
    elif fresh and not in_gap and stopped and state.playout.playable():
        stopped = False
        blend_ns = 0
        ref_offset = None
    holding = state.holding
    q_hold = state.q_hold
    if fresh and holding:
        holding = False
    elif not fresh and not holding:
        holding = True
        q_hold = q_stop  # the stop's point: the hold goes on from there
    cflags: Int = 0 if cmd is None else cmd.flags
    # The environment's torque, estimated when the command asks for force reflection.
    tau_ext = ZERO
    f_ext = ZERO
    if cflags & COMMAND_FLAG_SLAVE_RFOB:
        if params.force_sensor:
            f_ext = (float(f_sensor[0]), float(f_sensor[1]))
            tau_ext = joint_torque(jac, f_ext)
        else:
            d = params.dob
            tau_ext = rfob_step(params.model, d.J_nom, d.b_nom, d.dt_s, params.rfob_pole,
                                fs.tau_ext_hat, q, dq, fs.dq_prev, tau_hat)  # fmt: skip
            f_ext = handle_force(jac, tau_ext)
    q_sd, port_on, wave_u = fs.q_sd, False, ZERO
    e_in, e_out, e_pc, observer = fs.e_in, fs.e_out, fs.e_pc, math.nan
    wave_v = ZERO
    flags = 0
    # The stop law: PD to the stop point, full DOB (a contact is held where it is).
    hk, hd = params.hold_gains
    target = q_hold if holding else q_stop
    tau_stop = (
        hk[0] * (target[0] - q[0]) - hd[0] * dq[0] + tau_hat[0],
        hk[1] * (target[1] - q[1]) - hd[1] * dq[1] + tau_hat[1],
    )
    if stop_ns < STOP_HANDED_OVER_NS:
        # a stop that begins while the command law still pulls (re-engaging after an
        # earlier gap) takes the torque over in the same time as a re-engagement (and a
        # re-engagement that follows blends from that)
        handover: float = TORQUE_HANDOVER * stop_ns / params.reengage_ns
        if handover < 1.0:
            tau_stop = (
                tau_from[0] + handover * (tau_stop[0] - tau_from[0]),
                tau_from[1] + handover * (tau_stop[1] - tau_from[1]),
            )
            stop_ns += round(params.dob.dt_s * 1e9)
        else:
            stop_ns = STOP_HANDED_OVER_NS
    if holding:
        tau_ref = tau_stop
        flags |= FEEDBACK_FLAG_WATCHDOG_HOLD
        echo = (NO_SEQ, 0, 0)
        pos = -1.0
    elif stopped:
        tau_ref = tau_stop
        flags |= FEEDBACK_FLAG_GAP_STOP
        # the command the playout holds at, not applied: the master sees the stop in the
        # measurement it receives against the prediction for that command
        echo = (cmd.seq, cmd.stamp_ns, cmd.epoch)
        pos = state.cmd_pos
    else:
        tau, qr, dqr = cmd.tau_nm, cmd.q_ref_rad, cmd.dq_ref_rad_s
        kp, kd = cmd.kp_nm_per_rad, cmd.kd_nms_per_rad
        # Re-engaging: the reference the command law follows starts where the slave is
        # and moves with the command's, the offset fading out (smoothstep, lam 0 -> 1 over
        # reengage_ns) while the torque blends from the stop law to the command law; a
        # command that carries the slave's intended state (STATE_REF: the predictors') is
        # tracked with the hold's PD, at full gain for CATCH_HOLD times as long, then
        # faded out.
        lam: float = 1.0
        mix: float = 1.0  # weight of the command law against the stop law
        catch: float = 0.0
        if blend_ns >= 0:
            if ref_offset is None:
                ref_offset = (qr[0] - float(q[0]), qr[1] - float(q[1]))
            t_re: float = params.reengage_ns
            x: float = blend_ns / t_re
            lam_dot: float = 0.0
            if x < 1.0:
                lam = x * x * (3.0 - 2.0 * x)
                lam_dot = 6.0 * x * (1.0 - x) / (t_re * 1e-9)
                # the torque hands over in the first quarter: no jump, and the slave
                # starts moving with the reference at once
                mix = min(1.0, TORQUE_HANDOVER * x)
            if cflags & COMMAND_FLAG_STATE_REF and after_commands:
                catch = 1.0 if x < CATCH_HOLD else CATCH_HOLD + 1.0 - x
            if x < 1.0 or catch > 0.0:
                g0: float = 1.0 - lam
                qr = (qr[0] - g0 * ref_offset[0], qr[1] - g0 * ref_offset[1])
                dqr = (dqr[0] + lam_dot * ref_offset[0], dqr[1] + lam_dot * ref_offset[1])
                flags |= FEEDBACK_FLAG_REENGAGING
                blend_ns += round(params.dob.dt_s * 1e9)
            else:
                blend_ns = -1
        # The feed-forward torque is a torque per command: scaled by the playout's rate,
        # the slave receives the impulse the master sent whatever the playout does.
        r: float = state.cmd_rate
        x_sd = fs.q_sd if fs.port_on else (float(q[0]), float(q[1]))
        dt: float = params.dob.dt_s
        wb = cmd.wave_b_nms_per_rad
        if cflags & COMMAND_FLAG_WAVE and wb[0] > 0.0 and wb[1] > 0.0:
            # received waves scaled by sqrt(playout rate): no energy from a warped delay
            g: float = math.sqrt(r)
            a_f: float = params.wave_pole
            u = (
                a_f * fs.wave_u[0] + (1.0 - a_f) * g * cmd.wave_u[0],
                a_f * fs.wave_u[1] + (1.0 - a_f) * g * cmd.wave_u[1],
            )
            wave_u = u
            tau_ref, w_sd, wave_v, q_sd = wave_slave(
                wb, u, x_sd, qr, q, dq, kp, kd, params.drift_rate, dt
            )
            port_on = True
            prev = fs.observer_j if math.isfinite(fs.observer_j) else 0.0
            observer = prev + dt * (tau_ref[0] * w_sd[0] + tau_ref[1] * w_sd[1])
        elif cflags & COMMAND_FLAG_TDPA:
            v = (
                dqr[0] + params.drift_rate * (qr[0] - x_sd[0]),
                dqr[1] + params.drift_rate * (qr[1] - x_sd[1]),
            )
            # power into the network here: the environment's torque against the slave's
            # motion (a static press costs no energy)
            e_in, e_out, observer, dissipate = tdpa_port(
                tau_ext, dq, e_in, e_out, e_pc, cmd.energy_j, dt
            )
            if dissipate > 0.0:  # admittance PC: move the flow along the force
                beta: float = damping_for(dissipate, tau_ext, dt)
                v = (v[0] + beta * tau_ext[0], v[1] + beta * tau_ext[1])
                e_pc += dissipate
                observer = 0.0
            tau_ref = (
                kp[0] * (x_sd[0] - q[0]) + kd[0] * (v[0] - dq[0]),
                kp[1] * (x_sd[1] - q[1]) + kd[1] * (v[1] - dq[1]),
            )
            q_sd = (x_sd[0] + dt * v[0], x_sd[1] + dt * v[1])
            port_on = True
        else:
            tau_ref = (
                r * tau[0] + kp[0] * (qr[0] - q[0]) + kd[0] * (dqr[0] - dq[0]),
                r * tau[1] + kp[1] * (qr[1] - q[1]) + kd[1] * (dqr[1] - dq[1]),
            )
        if catch > 0.0:
            tau_ref = (
                tau_ref[0] + catch * (hk[0] * (qr[0] - q[0]) + hd[0] * (dqr[0] - dq[0])),
                tau_ref[1] + catch * (hk[1] * (qr[1] - q[1]) + hd[1] * (dqr[1] - dq[1])),
            )
        if cflags & COMMAND_FLAG_SLAVE_RFOB:
            # RFOB mode compensates the model's terms only: the environment acts on the slave.
            tau_ref = (tau_ref[0] + tau_hat[0] + tau_ext[0], tau_ref[1] + tau_hat[1] + tau_ext[1])
        elif cflags & FLAG_SLAVE_DOB:
            tau_ref = (tau_ref[0] + tau_hat[0], tau_ref[1] + tau_hat[1])
        if mix < 1.0:
            tau_ref = (
                (1.0 - mix) * tau_stop[0] + mix * tau_ref[0],
                (1.0 - mix) * tau_stop[1] + mix * tau_ref[1],
            )
        echo = (cmd.seq, cmd.stamp_ns, cmd.epoch)
        pos = state.cmd_pos
    lim = params.torque_limit_nm
    tau_out = (_clip(tau_ref[0], lim), _clip(tau_ref[1], lim))
    if tau_out != tau_ref:
        flags |= FEEDBACK_FLAG_TORQUE_LIMITED
    force = SlaveForceState(tau_ext, f_ext, (float(dq[0]), float(dq[1])), q_sd, port_on,
                            e_in, e_out, e_pc, observer, wave_v, wave_u)  # fmt: skip
    gap = gs
    if (
        stopped != gs.stopped
        or blend_ns != gs.blend_ns
        or stop_ns != gs.stop_ns
        or after_commands != gs.after_commands
    ):
        gap = SlaveGapState(
            stopped, q_stop, blend_ns, ref_offset, stop_ns, tau_from, after_commands
        )
    s = state
    new = SlaveCoreState(
        s.k + 1, s.epoch, dob_state, tau_out, cmd, s.cmd_pos, s.cmd_rate, s.cmd_received_ns,
        holding, q_hold, s.rejected, s.reject_reasons, transit_min, s.playout, s.play_epoch,
        force, gap,
    )  # fmt: skip
    return new, SlaveOutput(
        tau_out, tau_hat, echo[0], pos, echo[1], echo[2], flags, tau_ext, f_ext, wave_v, e_in,
        observer,
    )  # fmt: skip


@cython.ccall
def slave_period(
    params: SlaveParams,
    state: SlaveCoreState,
    t_ns: Int,
    late_ns: Int,
    arrivals: list,
    reading: DeviceReading,
) -> tuple:
    """One slave period: everything the station does between two ticks of its clock.

    Args:
        params: constants.
        state: state after the last period.
        t_ns: nominal start of this period on the station's clock. [ns]
        late_ns: how late the period actually started (0 in the simulator). [ns]
        arrivals: ``(arrival time [ns], Command or None if it did not decode)`` of every
            command received since the last period, in arrival order.
        reading: the device's sensors at the start of the period.

    Returns:
        The new state and the :class:`SlavePeriod` (torque, feedback, log records).
    """
    # Typed locals: C field reads when compiled.
    cmd: Command
    out: SlaveOutput
    playout: Playout = state.playout
    n_reasons = len(state.reject_reasons)
    for t_arr, cmd in arrivals:
        if cmd is None:
            state = _rejected(state, MALFORMED)
            continue
        # Judged on arrival, before the playout: a stale, non-finite or foreign message
        # must not move its timeline.
        state, reason = slave_receive(params, state, cmd, t_arr)
        if reason:
            continue
        if cmd.epoch != state.play_epoch:  # a (re)started master: new timeline
            playout.reset()
            state = _replace(state, play_epoch=cmd.epoch)
        # On the nominal tick grid: one command per period, no phase jitter.
        reason = playout.push(cmd.seq, cmd, t_ns)
        if reason:
            state = _rejected(state, reason)
    before: float = playout.position
    moved: bool = playout.advance(t_ns)
    if late_ns > OWN_STALL_NS and playout.gap_ns > 0:
        playout.forgive()  # the receiver's own stall is not a gap
    if moved:
        applied = blend_commands(playout.lower, playout.upper, playout.frac)
        rate: float = playout.position - before if before >= 0.0 else 1.0
        if rate > 1.0 + params.max_rate:
            # a jump over lost commands: their impulses are gone, not delivered at once
            rate = 1.0 + params.max_rate
        state = slave_apply(state, applied, playout.position, rate, t_ns)
    elif state.cmd_rate != 0.0 and not state.cmd.flags & COMMAND_FLAG_SLAVE_RFOB:
        # holding: the last command without its feed-forward; a command in contact (force
        # reflection) keeps its torque, so a press goes on until the stop law holds it
        state = _replace(state, cmd_rate=0.0)
    q, dq = reading.q_rad, reading.dq_rad_s
    seq = state.k
    f_sensor = reading.f_sensor_n
    if math.isnan(f_sensor[0]):  # NaN: the driver's f_ext_n is its sensor's reading
        f_sensor = reading.f_ext_n
    state, out = slave_step(params, state, t_ns, q, dq, reading.jacobian, f_sensor)
    stamp_ns = t_ns + late_ns
    feedback = Feedback(
        stamp_ns,
        state.epoch,
        seq,
        out.cmd_seq,
        out.cmd_stamp_ns,
        out.cmd_epoch,
        out.cmd_pos,
        q,
        dq,
        out.tau,
        out.tau_dis_hat,
        out.flags,
        reading.x_m,
        out.tau_ext_hat,
        out.f_ext_hat,
        out.wave_v,
        out.energy_j,
    )
    log = SlaveState(
        stamp_ns,
        seq,
        q,
        dq,
        reading.x_m,
        out.tau,
        out.tau_dis_hat,
        out.cmd_seq,
        out.cmd_pos,
        stamp_ns - out.cmd_stamp_ns if out.cmd_seq >= 0 else -1,
        late_ns,
        out.flags,
        state.rejected,
        reading.f_ext_n,
        reading.contact_depth_m,
        out.f_ext_hat,
        out.observer_j,
    )
    new_reasons = ()
    if len(state.reject_reasons) > n_reasons:
        new_reasons = tuple([item[0] for item in state.reject_reasons[n_reasons:]])
    return state, SlavePeriod(
        out.tau, feedback, log, playout.record(stamp_ns, seq, DIRECTION_M2S), new_reasons
    )
