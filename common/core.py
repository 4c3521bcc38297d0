r"""Master and slave station cores: one loop period each, the same code in every runner.

The deterministic simulator (:mod:`common.sim`) and the networked stations
(:mod:`master_station`, :mod:`slave_station`) call exactly these functions; only the clock
and the transport differ.

Master period (paper Fig. 3): newest delayed feedback -> controller (SMO prediction and PD,
eq. 37, or another method) -> master DOB (eq. 10) -> command ``u(t)`` with seq ``k``.

Slave period: newest valid command (rejections counted) -> generic slave law
``tau_ref = tau + kp (q_ref - q) + kd (dq_ref - dq)`` -> slave DOB (Lemma 1) ->
torque limit -> feedback with the echo of the applied command's seq. A watchdog holds the
position (PD on the last position, DOB on) when no valid command arrived for
``watchdog_s``, and resumes when commands come back.

The master device is operated through a handle force sensor: the master DOB is given the
*measured* operator torque ``J^T F_h`` as part of its input torque, so it estimates and
cancels only the device's own dynamics and the operator drives the nominal linear device.
"""

from __future__ import annotations

import math
from heapq import heappop, heappush
from typing import Any

from common.controllers import (
    FLAG_SLAVE_DOB,
    ControlInput,
    Controller,
    ControllerState,
    ControlOutput,
    Gains,
)
from common.dob import DobParams, DobState, dob_init, dob_step
from common.frozen import Frozen, Int
from common.messages import FEEDBACK_FLAG_TORQUE_LIMITED, FEEDBACK_FLAG_WATCHDOG_HOLD, NO_SEQ

Pair = tuple[float, float]
ZERO: Pair = (0.0, 0.0)
# Without a valid command for this many watchdog periods, the transit baseline resets. [-]
REBASELINE_WATCHDOGS = 10
# A feedback stream silent for this long may be replaced by another slave epoch. [ns]
FEEDBACK_GONE_NS = 500_000_000
# Velocity references beyond this are out of range. [rad/s]
MAX_COMMAND_SPEED_RAD_S = 100.0


def _clip(v: float, limit: float) -> float:
    return limit if v > limit else (-limit if v < -limit else v)


# ------------------------------------------------------------------------- delay regulator


class PlayoutBuffer:
    """Receiver-side delay regulator (jitter buffer), the receive policy of both stations.

    The paper's analysis assumes constant delays T1, T2 (section IV). A time-varying delay
    time-warps the received streams: applying "the newest command on arrival" skips and
    repeats commands, so the slave integrates a different torque history than the master's
    predictor assumed, and the open-loop prediction drifts. The regulator releases message
    ``seq`` at the local time ``base + seq * period + jitter_buffer``: each message is applied
    once, in order, after a constant delay, whenever it arrives within the buffer. ``base``
    (clock offset plus the delay of the anchoring message; no clock sync needed) is set by
    the first arrival and re-anchored only when the delays change by more than the buffer:
    a message later than its release time re-anchors on itself (it is released at once), and
    one earlier than ``base - jitter_buffer`` does too (the network got faster). Between
    re-anchors the delay is constant. ``jitter_buffer_ns = 0`` releases every message on
    arrival, i.e. "keep the newest on arrival". The newest due message wins.

    A small mutable object like :class:`common.channel.DelayLine`, owned by the caller.
    """

    def __init__(self, period_ns: int, jitter_buffer_ns: int) -> None:
        self.period_ns = int(period_ns)
        self.jitter_buffer_ns = int(jitter_buffer_ns)
        self.base_ns: int | None = None
        self.late = 0  # messages that arrived after their release time
        self.reanchors = 0  # timeline changes after the first arrival
        self._heap: list[tuple[int, int, Any]] = []

    def reset(self) -> None:
        """Forget the timeline (a new sender epoch)."""
        self.base_ns = None
        self._heap.clear()

    def push(self, seq: Int, item: Any, t_arrival_ns: Int) -> None:
        """Hold ``item`` (sequence number ``seq``) that arrived at ``t_arrival_ns``."""
        offset = t_arrival_ns - seq * self.period_ns
        if self.base_ns is None:
            self.base_ns = offset
        elif offset > self.base_ns + self.jitter_buffer_ns:
            self.late += 1
            self.reanchors += 1
            self.base_ns = offset - self.jitter_buffer_ns
        elif offset < self.base_ns - self.jitter_buffer_ns:
            self.reanchors += 1
            self.base_ns = offset
        heappush(self._heap, (seq, len(self._heap), item))

    def pop_due(self, t_ns: Int) -> Any | None:
        """The newest item due at ``t_ns`` (older due items are dropped), or None."""
        heap = self._heap
        out = None
        if not heap:
            return out
        # base + seq * period + jitter_buffer <= t_ns (the release rule above), with the
        # constant part moved to the right-hand side
        latest = t_ns - self.base_ns - self.jitter_buffer_ns
        period = self.period_ns
        while heap and heap[0][0] * period <= latest:
            out = heappop(heap)[2]
        return out

    def __len__(self) -> int:
        return len(self._heap)


# ------------------------------------------------------------------------------- master


class MasterParams(Frozen):
    """Constants of the master station."""

    _fields = ("controller", "dob", "torque_limit_nm")

    def __init__(
        self,
        controller: Controller,
        dob: DobParams,
        torque_limit_nm: float,
    ) -> None:
        self.controller = controller
        self.dob = dob
        self.torque_limit_nm = torque_limit_nm


class MasterCoreState(Frozen):
    """State of the master station between periods."""

    _fields = (
        "k",
        "ctrl",
        "dob",
        "tau_total_prev",
        "fb_seq",
        "fb_epoch",
        "p_d",
        "w_d",
        "fb_cmd_seq",
        "rejected",
        "fb_time_ns",
    )

    def __init__(
        self,
        k: Int,
        ctrl: ControllerState,
        dob: DobState,
        tau_total_prev: Pair,
        fb_seq: Int,
        fb_epoch: Int,
        p_d: Pair,
        w_d: Pair,
        fb_cmd_seq: Int,
        rejected: Int,
        fb_time_ns: Int = 0,
    ) -> None:
        self.k = k  # next command seq
        self.ctrl = ctrl
        self.dob = dob
        # motor + sensed operator torque during the last period [N m]
        self.tau_total_prev = tau_total_prev
        self.fb_seq = fb_seq  # seq of the newest feedback accepted (-1: none)
        self.fb_epoch = fb_epoch
        self.p_d = p_d  # newest delayed slave position [rad]
        self.w_d = w_d  # newest delayed slave velocity [rad/s]
        self.fb_cmd_seq = fb_cmd_seq  # echo carried by that feedback
        self.rejected = rejected  # feedback messages rejected (stale or non-finite)
        self.fb_time_ns = fb_time_ns  # local time the newest feedback was accepted [ns]


class MasterOutput(Frozen):
    """Result of one master period."""

    _fields = ("control", "tau_motor", "tau_dis_hat")

    def __init__(
        self,
        control: ControlOutput,
        tau_motor: Pair,
        tau_dis_hat: Pair,
    ) -> None:
        self.control = control
        self.tau_motor = tau_motor  # torque of the master's motors [N m]
        self.tau_dis_hat = tau_dis_hat  # master DOB estimate [N m]


def master_init(params: MasterParams, q0: Pair, dq0: Pair = ZERO) -> MasterCoreState:
    """Master state at rest on ``q0``; the slave is assumed to start there too."""
    q0 = (float(q0[0]), float(q0[1]))
    return MasterCoreState(
        k=0,
        ctrl=params.controller.init(q0),
        dob=dob_init(params.dob, dq0),
        tau_total_prev=ZERO,
        fb_seq=NO_SEQ,
        fb_epoch=0,
        p_d=q0,
        w_d=ZERO,
        fb_cmd_seq=NO_SEQ,
        rejected=0,
    )


def check_feedback(
    state: MasterCoreState, epoch: Int, seq: Int, q: Pair, dq: Pair, t_ns: Int
) -> str:
    """Why an arriving feedback must be rejected at local time ``t_ns``, or ''.

    Checked on arrival, before the delay regulator, so that stale, replayed, non-finite or
    foreign messages cannot move the regulator's timeline. Reasons: ``non-finite``,
    ``not-newer`` (seq not above the newest accepted of the same slave epoch),
    ``foreign-epoch`` (another slave while the current one still reports: a new epoch is
    accepted only after ``FEEDBACK_GONE_NS`` without feedback, e.g. a restarted slave).
    """
    # Annotated locals are C doubles when the module is compiled (setup.py).
    q0: float = q[0]
    q1: float = q[1]
    dq0: float = dq[0]
    dq1: float = dq[1]
    if not (math.isfinite(q0) and math.isfinite(q1) and math.isfinite(dq0) and math.isfinite(dq1)):
        return "non-finite"
    if epoch == state.fb_epoch:
        if seq <= state.fb_seq:
            return "not-newer"
    elif state.fb_seq >= 0 and t_ns - state.fb_time_ns < FEEDBACK_GONE_NS:
        return "foreign-epoch"
    return ""


def master_receive(
    state: MasterCoreState,
    epoch: Int,
    seq: Int,
    cmd_seq: Int,
    q: Pair,
    dq: Pair,
    t_ns: Int = 0,
) -> tuple[MasterCoreState, bool]:
    """Keep the newest valid feedback by sequence number (released by the regulator).

    A feedback from a new slave epoch (restarted slave) replaces the old stream.

    Args:
        state: current state.
        epoch: the slave's epoch.
        seq: the feedback's seq.
        cmd_seq: the echo of the command the slave applied.
        q: slave joint position. [rad]
        dq: slave joint velocity. [rad/s]
        t_ns: local time. [ns]

    Returns:
        The new state and whether the feedback was accepted.
    """
    if check_feedback(state, epoch, seq, q, dq, t_ns) not in ("", "foreign-epoch"):
        return state._replace(rejected=state.rejected + 1), False
    return (
        MasterCoreState(
            state.k,
            state.ctrl,
            state.dob,
            state.tau_total_prev,
            seq,
            epoch,
            (float(q[0]), float(q[1])),
            (float(dq[0]), float(dq[1])),
            cmd_seq,
            state.rejected,
            t_ns,
        ),
        True,
    )


def master_step(
    params: MasterParams,
    state: MasterCoreState,
    q_m: Pair,
    dq_m: Pair,
    tau_hand: Pair,
) -> tuple[MasterCoreState, MasterOutput]:
    """One master period.

    Args:
        params: constants.
        state: state after the feedback of this period was received.
        q_m: master joint position. [rad]
        dq_m: master joint velocity. [rad/s]
        tau_hand: measured operator torque on the master joints, J^T F_h. [N m]

    Returns:
        The new state (``k`` incremented) and the command, motor torque and DOB estimate.
        The command's seq is ``state.k``.
    """
    ctrl = params.controller
    inp = ControlInput(state.k, q_m, dq_m, state.p_d, state.w_d, state.fb_cmd_seq, state.fb_seq)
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
    new = MasterCoreState(
        state.k + 1,
        ctrl_state,
        dob_state,
        (tau_motor[0] + tau_hand[0], tau_motor[1] + tau_hand[1]),
        state.fb_seq,
        state.fb_epoch,
        state.p_d,
        state.w_d,
        state.fb_cmd_seq,
        state.rejected,
        state.fb_time_ns,
    )
    return new, MasterOutput(out, tau_motor, tau_hat)


# -------------------------------------------------------------------------------- slave


class SlaveParams(Frozen):
    """Constants of the slave station."""

    _fields = (
        "dob",
        "hold_gains",
        "torque_limit_nm",
        "watchdog_ns",
        "max_command_age_ns",
        "max_command_torque_nm",
        "max_command_angle_rad",
    )

    def __init__(
        self,
        dob: DobParams,
        hold_gains: Gains,
        torque_limit_nm: float,
        watchdog_ns: Int,
        max_command_age_ns: Int,
        max_command_torque_nm: float,
        max_command_angle_rad: float,
    ) -> None:
        self.dob = dob
        self.hold_gains = hold_gains  # PD used by the watchdog hold
        self.torque_limit_nm = torque_limit_nm
        self.watchdog_ns = watchdog_ns
        self.max_command_age_ns = max_command_age_ns
        self.max_command_torque_nm = max_command_torque_nm
        self.max_command_angle_rad = max_command_angle_rad


class AppliedCommand(Frozen):
    """The fields of a command the slave law uses (a subset of ``messages.Command``)."""

    _fields = ("epoch", "seq", "stamp_ns", "tau", "q_ref", "dq_ref", "kp", "kd", "flags")

    def __init__(
        self,
        epoch: Int,
        seq: Int,
        stamp_ns: Int,
        tau: Pair,
        q_ref: Pair,
        dq_ref: Pair,
        kp: Pair,
        kd: Pair,
        flags: Int,
    ) -> None:
        self.epoch = epoch
        self.seq = seq
        self.stamp_ns = stamp_ns
        self.tau = tau
        self.q_ref = q_ref
        self.dq_ref = dq_ref
        self.kp = kp
        self.kd = kd
        self.flags = flags


class SlaveCoreState(Frozen):
    """State of the slave station between periods."""

    _fields = (
        "k",
        "dob",
        "tau_prev",
        "cmd",
        "cmd_received_ns",
        "holding",
        "q_hold",
        "rejected",
        "reject_reasons",
        "transit_min_ns",
    )

    def __init__(
        self,
        k: Int,
        dob: DobState,
        tau_prev: Pair,
        cmd: AppliedCommand | None,
        cmd_received_ns: Int,
        holding: bool,
        q_hold: Pair,
        rejected: Int,
        reject_reasons: tuple[tuple[str, int], ...],
        transit_min_ns: int | None = None,
    ) -> None:
        self.k = k  # next feedback seq
        self.dob = dob
        self.tau_prev = tau_prev  # motor torque applied during the last period [N m]
        self.cmd = cmd  # newest valid command
        self.cmd_received_ns = cmd_received_ns  # local time it was received [ns]
        self.holding = holding
        self.q_hold = q_hold  # position held by the watchdog [rad]
        self.rejected = rejected  # total rejected commands
        self.reject_reasons = reject_reasons  # (reason, count), first-seen order
        # Smallest receive-time-minus-stamp seen for the current master epoch (clock offset
        # plus minimum delay; the hosts' clocks need not agree), None before the first. [ns]
        self.transit_min_ns = transit_min_ns


def slave_init(params: SlaveParams, q0: Pair, dq0: Pair = ZERO) -> SlaveCoreState:
    """Slave state holding ``q0`` until the first valid command."""
    q0 = (float(q0[0]), float(q0[1]))
    return SlaveCoreState(
        k=0,
        dob=dob_init(params.dob, dq0),
        tau_prev=ZERO,
        cmd=None,
        cmd_received_ns=0,
        holding=True,
        q_hold=q0,
        rejected=0,
        reject_reasons=(),
        transit_min_ns=None,
    )


def _count(reasons: tuple[tuple[str, int], ...], reason: str) -> tuple[tuple[str, int], ...]:
    out = list(reasons)
    for i, (r, n) in enumerate(out):
        if r == reason:
            out[i] = (r, n + 1)
            return tuple(out)
    return (*out, (reason, 1))


def check_command(
    params: SlaveParams, state: SlaveCoreState, cmd: AppliedCommand, t_ns: Int
) -> str:
    """Why ``cmd`` must be rejected at local time ``t_ns``, or '' if it is valid.

    Reasons: ``non-finite``, ``out-of-range``, ``not-newer`` (seq not above the newest
    applied of the same master epoch), ``foreign-epoch`` (another master while the current
    one is alive), ``too-old`` / ``from-future``: the command's transit time
    ``t_ns - stamp_ns`` exceeds the smallest one seen from this master by more than
    ``max_command_age`` (resp. undercuts it by as much). Comparing transit times, not
    stamps, makes the check independent of the offset between the two hosts' clocks.
    """
    v: float  # a C double when compiled (setup.py)
    # (Not a starred tuple of the fields: Cython 3.3 types its items as the fields' type.)
    for pair in (cmd.tau, cmd.q_ref, cmd.dq_ref, cmd.kp, cmd.kd):
        for v in pair:
            if not math.isfinite(v):
                return "non-finite"
    tl, al = params.max_command_torque_nm, params.max_command_angle_rad
    for v in cmd.tau:
        if abs(v) > tl:
            return "out-of-range"
    for v in cmd.q_ref:
        if abs(v) > al:
            return "out-of-range"
    for v in cmd.dq_ref:
        if abs(v) > MAX_COMMAND_SPEED_RAD_S:
            return "out-of-range"
    for pair in (cmd.kp, cmd.kd):
        for v in pair:
            if v < 0.0 or v > 1e4:
                return "out-of-range"
    current = state.cmd
    if current is not None:
        if cmd.epoch == current.epoch:
            if cmd.seq <= current.seq:
                return "not-newer"
        elif not state.holding:
            return "foreign-epoch"
    transit_min = state.transit_min_ns
    if transit_min is not None and (current is None or cmd.epoch == current.epoch):
        age_ns = (t_ns - cmd.stamp_ns) - transit_min
        if age_ns > params.max_command_age_ns:
            return "too-old"
        if age_ns < -params.max_command_age_ns:
            return "from-future"
    return ""


def slave_receive(
    params: SlaveParams, state: SlaveCoreState, cmd: AppliedCommand, t_ns: Int
) -> tuple[SlaveCoreState, str]:
    """Validate an arriving command; count it if rejected (it is not applied yet).

    Args:
        params: constants.
        state: current state.
        cmd: the decoded command.
        t_ns: local receive time on the clock the command stamps are compared with. [ns]

    Returns:
        The new state and '' if valid (hand it to the delay regulator, then
        :func:`slave_apply`), else the rejection reason.
    """
    reason = check_command(params, state, cmd, t_ns)
    if reason:
        return (
            state._replace(
                rejected=state.rejected + 1,
                reject_reasons=_count(state.reject_reasons, reason),
            ),
            reason,
        )
    transit = t_ns - cmd.stamp_ns
    current = state.cmd
    if state.transit_min_ns is None or (current is not None and cmd.epoch != current.epoch):
        return state._replace(transit_min_ns=transit), ""
    if transit < state.transit_min_ns:
        return state._replace(transit_min_ns=transit), ""
    return state, ""


def slave_apply(state: SlaveCoreState, cmd: AppliedCommand, t_ns: Int) -> SlaveCoreState:
    """Make ``cmd`` (released by the delay regulator at ``t_ns``) the applied command.

    Ignored if it is not newer than the applied one of the same epoch.
    """
    cur = state.cmd
    if cur is not None and cmd.epoch == cur.epoch and cmd.seq <= cur.seq:
        return state
    return SlaveCoreState(
        state.k,
        state.dob,
        state.tau_prev,
        cmd,
        t_ns,
        state.holding,
        state.q_hold,
        state.rejected,
        state.reject_reasons,
        state.transit_min_ns,
    )


class SlaveOutput(Frozen):
    """Result of one slave period."""

    _fields = ("tau", "tau_dis_hat", "cmd_seq", "cmd_stamp_ns", "cmd_epoch", "flags")

    def __init__(
        self,
        tau: Pair,
        tau_dis_hat: Pair,
        cmd_seq: Int,
        cmd_stamp_ns: Int,
        cmd_epoch: Int,
        flags: Int,
    ) -> None:
        self.tau = tau  # motor torque to apply [N m]
        self.tau_dis_hat = tau_dis_hat  # DOB estimate [N m]
        self.cmd_seq = cmd_seq  # seq of the command applied (-1 when holding)
        self.cmd_stamp_ns = cmd_stamp_ns
        self.cmd_epoch = cmd_epoch
        self.flags = flags  # FEEDBACK_FLAG_*


def slave_step(
    params: SlaveParams, state: SlaveCoreState, t_ns: Int, q: Pair, dq: Pair
) -> tuple[SlaveCoreState, SlaveOutput]:
    """One slave period at local time ``t_ns`` with the measured joint state.

    Returns:
        The new state (``k`` incremented) and the torque with the feedback's echo fields.
    """
    dob_state, tau_hat = dob_step(params.dob, state.dob, state.tau_prev, dq)
    cmd = state.cmd
    since_ns = t_ns - state.cmd_received_ns
    fresh = cmd is not None and since_ns <= params.watchdog_ns
    transit_min = state.transit_min_ns
    if cmd is not None and since_ns > REBASELINE_WATCHDOGS * params.watchdog_ns:
        # No valid command for a long time (master gone, or a wrong baseline rejecting
        # everything): the next valid command sets a new transit-time baseline.
        transit_min = None
    holding = state.holding
    q_hold = state.q_hold
    if fresh and holding:
        holding = False
    elif not fresh and not holding:
        holding = True
        q_hold = (float(q[0]), float(q[1]))
    flags = 0
    if holding:
        kp, kd = params.hold_gains
        tau_ref = (
            kp[0] * (q_hold[0] - q[0]) - kd[0] * dq[0],
            kp[1] * (q_hold[1] - q[1]) - kd[1] * dq[1],
        )
        use_dob = True
        flags |= FEEDBACK_FLAG_WATCHDOG_HOLD
        echo = (NO_SEQ, 0, 0)
    else:
        tau_ref = (
            cmd.tau[0] + cmd.kp[0] * (cmd.q_ref[0] - q[0]) + cmd.kd[0] * (cmd.dq_ref[0] - dq[0]),
            cmd.tau[1] + cmd.kp[1] * (cmd.q_ref[1] - q[1]) + cmd.kd[1] * (cmd.dq_ref[1] - dq[1]),
        )
        use_dob = bool(cmd.flags & FLAG_SLAVE_DOB)
        echo = (cmd.seq, cmd.stamp_ns, cmd.epoch)
    if use_dob:
        tau_ref = (tau_ref[0] + tau_hat[0], tau_ref[1] + tau_hat[1])
    lim = params.torque_limit_nm
    tau = (_clip(tau_ref[0], lim), _clip(tau_ref[1], lim))
    if tau != tau_ref:
        flags |= FEEDBACK_FLAG_TORQUE_LIMITED
    new = SlaveCoreState(
        state.k + 1,
        dob_state,
        tau,
        cmd,
        state.cmd_received_ns,
        holding,
        q_hold,
        state.rejected,
        state.reject_reasons,
        transit_min,
    )
    return new, SlaveOutput(tau, tau_hat, echo[0], echo[1], echo[2], flags)
