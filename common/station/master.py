r"""The master station's period: play out feedback, run the method, command the slave.

The master half of the bilateral loop of Dikyar et al. (IECON 2010), Fig. 3. The simulator
(:mod:`common.sim`) and the networked station (:mod:`master_station.station`) both call
:func:`master_period` once per loop period; only the clock and the transport differ.

One period at local time ``t``, given the feedback that arrived since the last one and the
master device's reading (joints, and the operator's force on the handle):

1. each arrival is judged on arrival (:func:`check_feedback`: non-finite, not newer, or a
   foreign slave while the current one still reports) before it may touch the playout's
   timeline; a restarted slave starts a new timeline; the round trip of its echo is
   measured;
2. the playout (:class:`common.station.playout.Playout`) moves to this period's position;
   the blend of the feedback around it (:func:`master_receive`) gives the delayed slave
   state ``p_d, w_d`` and the playout position ``k_cmd`` of the command the slave was
   applying;
3. :func:`master_step`: the method (the SMO prediction and the PD of eq. 37, or another
   method of :mod:`common.control.controllers`), then the master DOB (eq. 10);
4. the command ``u(t)`` with seq ``k`` for the slave, the motor torque for the device,
   and the state to log.

The master device is operated through a handle force sensor: the master DOB is given the
*measured* operator torque ``J^T F_h`` as part of its input torque, so it estimates and
cancels only the device's own dynamics and the operator drives the nominal linear device.
"""

from __future__ import annotations

import math

import cython

from common.control.controllers import ControlInput, Controller, ControllerState, ControlOutput
from common.control.dob import DobParams, DobState, dob_init, dob_step
from common.control.force import NO_FEEDBACK_FORCE, FeedbackForce, handle_force
from common.messages import (
    DIRECTION_S2M,
    FEEDBACK_FLAG_GAP_STOP,
    FEEDBACK_FLAG_WATCHDOG_HOLD,
    MASTER_FLAG_COMMAND_GAP,
    MASTER_FLAG_FEEDBACK_GAP,
    NO_SEQ,
    Command,
    Feedback,
    MasterState,
    PlayoutState,
)
from common.model.devices import DeviceReading
from common.records import ZERO, Int, Pair
from common.station.playout import (
    MALFORMED,
    OWN_STALL_NS,
    Playout,
    PlayoutParams,
    count_reason,
)

# A feedback stream silent for this long may be replaced by another slave epoch. [ns]
FEEDBACK_GONE_NS = 500_000_000


def _clip(v: float, limit: float) -> float:
    return limit if v > limit else (-limit if v < -limit else v)


@cython.dataclasses.dataclass
class MasterParams:
    """Constants of the master station."""

    controller: Controller
    dob: DobParams
    torque_limit_nm: float
    playout: PlayoutParams  # of the feedback


@cython.dataclasses.dataclass
class MasterCoreState:
    """State of the master station between periods."""

    k: Int  # next command seq
    epoch: Int  # this master's run id (tells a restarted master apart)
    ctrl: ControllerState
    dob: DobState
    # motor + sensed operator torque during the last period [N m]
    tau_total_prev: Pair
    fb_seq: Int  # seq of the feedback played (the blend's first, -1: none)
    fb_epoch: Int
    p_d: Pair  # delayed slave position played [rad]
    w_d: Pair  # delayed slave velocity played [rad/s]
    fb_cmd_pos: float  # its echo: playout position of the command applied (-1: none)
    rejected: Int  # feedback messages rejected (malformed, stale or non-finite)
    reject_reasons: tuple  # (reason, count), first-seen order
    fb_time_ns: Int  # local time the newest feedback was accepted [ns]
    rtt_ns: Int  # newest measured round trip (-1: none yet) [ns]
    playout: Playout  # the feedback playout (mutable, owned by this state)
    play_epoch: Int  # slave epoch of the playout's timeline (0: none yet)
    fb_force: FeedbackForce  # the force-reflection part of the feedback played
    fb_flags: Int  # Feedback.flags of the feedback played (the slave's gap stop, hold)


@cython.dataclasses.dataclass
class MasterOutput:
    """Result of :func:`master_step`."""

    control: ControlOutput
    tau_motor: Pair  # torque of the master's motors [N m]
    tau_dis_hat: Pair  # master DOB estimate [N m]


@cython.dataclasses.dataclass
class MasterPeriod:
    """What one master period produced."""

    tau_motor: Pair  # motor torque for the device, held over the period [N m]
    command: Command  # to send to the slave
    log: MasterState  # to record
    playout: PlayoutState  # to record


def master_init(params: MasterParams, q0: Pair, epoch: int, dq0: Pair = ZERO) -> MasterCoreState:
    """Master state at rest on ``q0``; the slave is assumed to start there too."""
    q0 = (float(q0[0]), float(q0[1]))
    return MasterCoreState(
        k=0,
        epoch=epoch,
        ctrl=params.controller.init(q0),
        dob=dob_init(params.dob, dq0),
        tau_total_prev=ZERO,
        fb_seq=NO_SEQ,
        fb_epoch=0,
        p_d=q0,
        w_d=ZERO,
        fb_cmd_pos=-1.0,
        rejected=0,
        reject_reasons=(),
        fb_time_ns=0,
        rtt_ns=-1,
        playout=Playout(params.playout),
        play_epoch=0,
        fb_force=NO_FEEDBACK_FORCE,
        fb_flags=0,
    )


def _rejected(s: MasterCoreState, reason: str) -> MasterCoreState:
    return MasterCoreState(
        s.k, s.epoch, s.ctrl, s.dob, s.tau_total_prev, s.fb_seq, s.fb_epoch, s.p_d, s.w_d,
        s.fb_cmd_pos, s.rejected + 1, count_reason(s.reject_reasons, reason), s.fb_time_ns,
        s.rtt_ns, s.playout, s.play_epoch, s.fb_force, s.fb_flags,
    )  # fmt: skip


def _arrived(s: MasterCoreState, rtt_ns: Int, play_epoch: Int) -> MasterCoreState:
    return MasterCoreState(
        s.k, s.epoch, s.ctrl, s.dob, s.tau_total_prev, s.fb_seq, s.fb_epoch, s.p_d, s.w_d,
        s.fb_cmd_pos, s.rejected, s.reject_reasons, s.fb_time_ns, rtt_ns, s.playout, play_epoch,
        s.fb_force, s.fb_flags,
    )  # fmt: skip


@cython.ccall
def check_feedback(state: MasterCoreState, fb: Feedback, t_ns: Int) -> str:
    """Why an arriving feedback must be rejected at local time ``t_ns``, or ''.

    Checked on arrival, before the playout, so that stale, replayed, non-finite or
    foreign messages cannot move the playout's timeline. Reasons: ``non-finite``,
    ``foreign-epoch`` (another slave while the current one still reports: a new epoch is
    accepted only after ``FEEDBACK_GONE_NS`` without feedback, e.g. a restarted slave).
    """
    q, dq = fb.q_rad, fb.dq_rad_s
    # Annotated locals are C doubles when the module is compiled.
    q0: float = q[0]
    q1: float = q[1]
    dq0: float = dq[0]
    dq1: float = dq[1]
    if not (math.isfinite(q0) and math.isfinite(q1) and math.isfinite(dq0) and math.isfinite(dq1)):
        return "non-finite"
    alive = t_ns - state.fb_time_ns < FEEDBACK_GONE_NS
    if fb.epoch != state.fb_epoch and state.fb_seq >= 0 and alive:
        return "foreign-epoch"
    return ""


@cython.ccall
def master_receive(
    state: MasterCoreState, a: Feedback, b: Feedback, frac: float, t_ns: Int
) -> MasterCoreState:
    """Play the feedback between ``a`` and the next received ``b`` (the playout's output).

    Position, velocity and the force-reflection fields are blended, ``a + frac (b - a)``;
    so is the echo of the command's playout position when both carry one of this master's
    epoch. A feedback from a new slave epoch (restarted slave) replaces the old stream.
    """
    g: float = frac
    f: float = 1.0 - frac
    echo: float = a.cmd_pos if a.cmd_epoch == state.epoch and a.cmd_seq >= 0 else -1.0
    if g > 0.0 and echo >= 0.0 and b.cmd_epoch == state.epoch and b.cmd_seq >= 0:
        echo = f * echo + g * b.cmd_pos
    qa, qb = a.q_rad, b.q_rad
    wa, wb = a.dq_rad_s, b.dq_rad_s
    s = state
    return MasterCoreState(
        s.k, s.epoch, s.ctrl, s.dob, s.tau_total_prev, a.seq, a.epoch,
        (f * qa[0] + g * qb[0], f * qa[1] + g * qb[1]),
        (f * wa[0] + g * wb[0], f * wa[1] + g * wb[1]),
        echo, s.rejected, s.reject_reasons, t_ns, s.rtt_ns, s.playout, s.play_epoch,
        FeedbackForce(
            _blend(a.tau_ext_hat_nm, b.tau_ext_hat_nm, f, g),
            _blend(a.f_ext_hat_n, b.f_ext_hat_n, f, g),
            _blend(a.x_m, b.x_m, f, g),
            _blend(a.wave_v, b.wave_v, f, g),
            f * a.energy_j + g * b.energy_j,
        ),
        a.flags,
    )  # fmt: skip


@cython.ccall
def _blend(a: Pair, b: Pair, f: float, g: float) -> tuple:
    """``f a + g b`` of two pairs."""
    return (f * a[0] + g * b[0], f * a[1] + g * b[1])


@cython.ccall
def master_step(
    params: MasterParams,
    state: MasterCoreState,
    q_m: Pair,
    dq_m: Pair,
    tau_hand: Pair,
    fb_advance: float = 1.0,
) -> tuple:
    """The method and the master DOB for one period.

    Args:
        params: constants.
        state: state after the feedback of this period was received.
        q_m: master joint position. [rad]
        dq_m: master joint velocity. [rad/s]
        tau_hand: measured operator torque on the master joints, J^T F_h. [N m]
        fb_advance: how far the feedback playout moved this period [periods].

    Returns:
        The new state (``k`` incremented) and the :class:`MasterOutput`: command, motor
        torque and DOB estimate. The command's seq is ``state.k``.
    """
    ctrl: Controller = params.controller
    out: ControlOutput
    inp = ControlInput(
        state.k, q_m, dq_m, state.p_d, state.w_d, state.fb_cmd_pos, state.fb_seq, fb_advance,
        state.fb_force, tau_hand, state.fb_flags,
    )  # fmt: skip
    ctrl_state, out = ctrl.step(state.ctrl, inp)
    dob_state, tau_hat = dob_step(params.dob, state.dob, state.tau_total_prev, dq_m)
    lim = params.torque_limit_nm
    if ctrl.uses_master_dob:
        tau_motor = (
            _clip(out.tau_master[0] + tau_hat[0], lim),
            _clip(out.tau_master[1] + tau_hat[1], lim),
        )
    else:
        tau_motor = (_clip(out.tau_master[0], lim), _clip(out.tau_master[1], lim))
    s = state
    new = MasterCoreState(
        s.k + 1, s.epoch, ctrl_state, dob_state,
        (tau_motor[0] + tau_hand[0], tau_motor[1] + tau_hand[1]), s.fb_seq, s.fb_epoch,
        s.p_d, s.w_d, s.fb_cmd_pos, s.rejected, s.reject_reasons, s.fb_time_ns, s.rtt_ns,
        s.playout, s.play_epoch, s.fb_force, s.fb_flags,
    )  # fmt: skip
    return new, MasterOutput(out, tau_motor, tau_hat)


@cython.ccall
def gap_flags(params: MasterParams, state: MasterCoreState) -> Int:
    """``MasterState.flags``: a gap of the feedback, a command gap the slave reports.

    The operator's cue: the feedback playout holds for at least its re-anchor gap (no
    new slave state: the prediction runs on the commands alone), or the feedback played
    says the slave's stop law runs (its commands stopped arriving).
    """
    flags: Int = 0
    if state.playout.gap_ns >= params.playout.reanchor_gap_ns:
        flags |= MASTER_FLAG_FEEDBACK_GAP
    if state.fb_flags & (FEEDBACK_FLAG_GAP_STOP | FEEDBACK_FLAG_WATCHDOG_HOLD):
        flags |= MASTER_FLAG_COMMAND_GAP
    return flags


@cython.ccall
def master_period(
    params: MasterParams,
    state: MasterCoreState,
    t_ns: Int,
    late_ns: Int,
    arrivals: list,
    reading: DeviceReading,
) -> tuple:
    """One master period: everything the station does between two ticks of its clock.

    Args:
        params: constants.
        state: state after the last period.
        t_ns: nominal start of this period on the station's clock. [ns]
        late_ns: how late the period actually started (0 in the simulator). [ns]
        arrivals: ``(arrival time [ns], Feedback or None if it did not decode)`` of every
            feedback received since the last period, in arrival order.
        reading: the master device's sensors at the start of the period (joints, handle,
            measured operator force and torque).

    Returns:
        The new state and the :class:`MasterPeriod` (torque, command, log record).
    """
    # Typed locals: C field reads when compiled.
    fb: Feedback
    mo: MasterOutput
    c: ControlOutput
    playout: Playout = state.playout
    for t_arr, fb in arrivals:
        reason = MALFORMED if fb is None else check_feedback(state, fb, t_ns)
        if reason:
            state = _rejected(state, reason)
            continue
        play_epoch = state.play_epoch
        if fb.epoch != play_epoch:  # a (re)started slave: new timeline
            playout.reset()
            play_epoch = fb.epoch
        rtt_ns = state.rtt_ns
        if fb.cmd_epoch == state.epoch and fb.cmd_seq >= 0:
            rtt_ns = t_arr - fb.cmd_stamp_ns
        state = _arrived(state, rtt_ns, play_epoch)
        # On the nominal tick grid: one feedback per period, no phase jitter.
        reason = playout.push(fb.seq, fb, t_ns)
        if reason:
            state = _rejected(state, reason)
    before: float = playout.position
    # Before the first feedback the slave is assumed at rest where it started (section V),
    # a measurement whose time advances with the master's.
    fb_advance: float = 1.0 if state.fb_seq < 0 else 0.0
    moved: bool = playout.advance(t_ns)
    if late_ns > OWN_STALL_NS and playout.gap_ns > 0:
        playout.forgive()  # the receiver's own stall is not a gap
    if moved:
        state = master_receive(state, playout.lower, playout.upper, playout.frac, t_ns)
        fb_advance = playout.position - before if before >= 0.0 else 1.0
    q, dq = reading.q_rad, reading.dq_rad_s
    seq = state.k
    state, mo = master_step(params, state, q, dq, reading.tau_ext_nm, fb_advance)
    c = mo.control
    stamp_ns = t_ns + late_ns
    command = Command(
        stamp_ns, state.epoch, seq, c.tau, c.q_ref, c.dq_ref, c.kp, c.kd, c.flags, c.wave_u,
        c.wave_b, c.energy_j,
    )  # fmt: skip
    log = MasterState(
        stamp_ns,
        seq,
        q,
        dq,
        reading.q_target_rad,
        reading.x_m,
        reading.x_target_m,
        c.p_est,
        c.w_est,
        state.p_d,
        c.tau,
        mo.tau_dis_hat,
        reading.f_ext_n,
        late_ns,
        state.fb_seq,
        state.rtt_ns,
        state.rejected,
        handle_force(reading.jacobian, c.tau_master),
        c.passivity_j,
        gap_flags(params, state),
    )
    return state, MasterPeriod(
        mo.tau_motor, command, log, playout.record(stamp_ns, seq, DIRECTION_S2M)
    )
