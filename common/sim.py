"""Deterministic closed-loop simulator: master, channel and slave in simulated time.

One loop period (1 kHz by default), in the order of the networked stations:

1. slave: deliver due commands (``slave_receive``: newest valid wins), ``slave_step``,
   feedback into the s2m channel;
2. master: deliver due feedback (``master_receive``), operator hand force, ``master_step``,
   command into the m2s channel;
3. plants: integrate the master (motor torque plus hand force) and the slave (motor torque
   plus external disturbance) over the period with the inputs held.

The channel is :mod:`common.channel` (``draw`` + ``DelayLine``), exactly as in the relay. The
same seed gives the same bytes: no clock is read except to report ``wall_s``.
"""

from __future__ import annotations

import gc
import time
from typing import Any, NamedTuple

import numpy as np

from common.channel import (
    ChannelProfile,
    ChannelRngs,
    ChannelState,
    DelayLine,
    DrawResult,
    draw_detailed,
)
from common.config import Config
from common.controllers import ControlOutput
from common.core import (
    AppliedCommand,
    MasterCoreState,
    MasterOutput,
    MasterParams,
    PlayoutBuffer,
    SlaveCoreState,
    SlaveOutput,
    SlaveParams,
    check_feedback,
    master_init,
    master_receive,
    master_step,
    slave_apply,
    slave_init,
    slave_receive,
    slave_step,
)
from common.errors import UserError
from common.reference import Reference
from common.robots import Robot
from common.setup import (
    Disturbance,
    delay_upper_bound_s,
    describe_setup,
    device_disturbance,
    device_robot,
    master_params,
    reference_from_config,
    slave_params,
)

NS_PER_S = 1_000_000_000
# The run stops early (and is reported unstable) when a joint error exceeds this. [rad]
DIVERGED_RAD = 3.0
# Both stations' epochs in simulation (fixed: the run is deterministic).
SIM_EPOCH = 1
# Layout of the per-period record buffers of :func:`run`; pairs take two columns.
MASTER_COLUMNS = (
    *("q_m", "q_m_1", "dq_m", "dq_m_1", "f_hand", "f_hand_1", "fb_seq"),
    *("p_est", "p_est_1", "w_est", "w_est_1", "p_d", "p_d_1"),
    *("tau_m", "tau_m_1", "tau_dis_m", "tau_dis_m_1"),
    *("u", "u_1", "cmd_q_ref", "cmd_q_ref_1", "cmd_kp", "cmd_kp_1", "cmd_kd", "cmd_kd_1"),
)
SLAVE_COLUMNS = (
    *("q_s", "q_s_1", "dq_s", "dq_s_1", "cmd_seq", "fb_flags"),
    *("tau_s", "tau_s_1", "tau_dis_s", "tau_dis_s_1"),
)


class SimLog(NamedTuple):
    """Everything a run produced, indexed by loop period k (time k * dt_s).

    Master arrays at index k describe command seq k; slave arrays at index k describe
    feedback seq k. Message deliveries are (release time, seq) pairs.
    """

    dt_s: float
    n: int  # periods actually simulated
    t_s: np.ndarray
    # master
    q_m: np.ndarray
    dq_m: np.ndarray
    x_m: np.ndarray
    q_ref: np.ndarray
    x_ref: np.ndarray
    u: np.ndarray  # command feed-forward torque tau_nm
    cmd_q_ref: np.ndarray
    cmd_kp: np.ndarray
    cmd_kd: np.ndarray
    cmd_flags: int
    p_est: np.ndarray
    w_est: np.ndarray
    p_d: np.ndarray
    tau_m: np.ndarray
    tau_dis_m: np.ndarray
    f_hand: np.ndarray
    fb_seq: np.ndarray
    # slave
    q_s: np.ndarray
    dq_s: np.ndarray
    x_s: np.ndarray
    tau_s: np.ndarray
    tau_dis_s: np.ndarray
    cmd_seq: np.ndarray
    fb_flags: np.ndarray
    # channel
    m2s_delivered: np.ndarray  # (M, 2) int64: release_ns, seq
    s2m_delivered: np.ndarray
    m2s_delay_ns: np.ndarray  # drawn delay per sent command (-1 if lost)
    s2m_delay_ns: np.ndarray
    rejected_commands: int
    diverged: bool


class SimResult(NamedTuple):
    """A finished run."""

    config: Config
    profiles: tuple[ChannelProfile, ChannelProfile]
    log: SimLog
    reference: Reference
    setup: dict[str, Any]
    wall_s: float


def run(
    config: Config,
    m2s: ChannelProfile,
    s2m: ChannelProfile,
    *,
    duration_s: float | None = None,
) -> SimResult:
    """Simulate one run.

    Args:
        config: resolved configuration (``run.duration_s`` 0 = reference length).
        m2s: master-to-slave channel profile.
        s2m: slave-to-master channel profile.
        duration_s: overrides ``config.run.duration_s``. [s]

    Returns:
        The log of every period and message.
    """
    wall0 = time.perf_counter()
    dt = config.run.dt_s
    master_robot = device_robot(config, "master")
    slave_robot = device_robot(config, "slave")
    dur = duration_s if duration_s is not None else config.run.duration_s
    if dur > 0.0:
        n = int(round(dur / dt))
        # A run shorter than the reference needs only its first n samples.
        reference = reference_from_config(config, master_robot, max_samples=n)
    else:
        reference = reference_from_config(config, master_robot)
        dur = reference.duration_s
        n = int(round(dur / dt))
    if n < 1:
        raise UserError(f"duration {dur:g} s is shorter than one loop period ({dt:g} s)")

    bounds = (delay_upper_bound_s(m2s), delay_upper_bound_s(s2m))
    mp = master_params(config, bounds)
    sp = slave_params(config)
    q0 = reference.q_rad[0]
    qm0, qm1 = float(q0[0]), float(q0[1])
    off = config.slave.initial_offset_rad
    periods = _periods(
        n,
        dt,
        master_robot,
        slave_robot,
        mp,
        sp,
        (m2s, s2m),
        (
            ChannelRngs.from_seed(config.run.seed, "m2s"),
            ChannelRngs.from_seed(config.run.seed, "s2m"),
        ),
        round(config.receiver.jitter_buffer_s * NS_PER_S),
        (device_disturbance(config, "master"), device_disturbance(config, "slave")),
        (config.operator.stiffness_n_per_m, config.operator.damping_ns_per_m),
        reference,
        (qm0, qm1, qm0 + off[0], qm1 + off[1]),
    )
    n_done = periods.n
    n_ref = len(reference.x_m)
    idx_ref = np.minimum(np.arange(n_done), n_ref - 1)
    mr = periods.master
    sr = periods.slave

    def m_col(name: str) -> np.ndarray:
        i = MASTER_COLUMNS.index(name)
        return mr[:, i : i + 2].copy()

    def s_col(name: str) -> np.ndarray:
        i = SLAVE_COLUMNS.index(name)
        return sr[:, i : i + 2].copy()

    q_m_arr, q_s_arr = m_col("q_m"), s_col("q_s")
    log = SimLog(
        dt_s=dt,
        n=n_done,
        t_s=np.arange(n_done) * dt,
        q_m=q_m_arr,
        dq_m=m_col("dq_m"),
        x_m=master_robot.forward_kinematics_batch(q_m_arr),
        q_ref=reference.q_rad[idx_ref],
        x_ref=reference.x_m[idx_ref],
        u=m_col("u"),
        cmd_q_ref=m_col("cmd_q_ref"),
        cmd_kp=m_col("cmd_kp"),
        cmd_kd=m_col("cmd_kd"),
        cmd_flags=periods.last_cmd_flags,
        p_est=m_col("p_est"),
        w_est=m_col("w_est"),
        p_d=m_col("p_d"),
        tau_m=m_col("tau_m"),
        tau_dis_m=m_col("tau_dis_m"),
        f_hand=m_col("f_hand"),
        fb_seq=mr[:, MASTER_COLUMNS.index("fb_seq")].astype(np.int64),
        q_s=q_s_arr,
        dq_s=s_col("dq_s"),
        x_s=slave_robot.forward_kinematics_batch(q_s_arr),
        tau_s=s_col("tau_s"),
        tau_dis_s=s_col("tau_dis_s"),
        cmd_seq=sr[:, SLAVE_COLUMNS.index("cmd_seq")].astype(np.int64),
        fb_flags=sr[:, SLAVE_COLUMNS.index("fb_flags")].astype(np.int64),
        m2s_delivered=periods.m2s_delivered,
        s2m_delivered=periods.s2m_delivered,
        m2s_delay_ns=periods.m2s_delay_ns,
        s2m_delay_ns=periods.s2m_delay_ns,
        rejected_commands=periods.rejected_commands,
        diverged=periods.diverged,
    )
    return SimResult(
        config=config,
        profiles=(m2s, s2m),
        log=log,
        reference=reference,
        setup=describe_setup(config, mp.controller),
        wall_s=time.perf_counter() - wall0,
    )


class _Periods(NamedTuple):
    """What :func:`_periods` recorded (rows laid out as MASTER_COLUMNS, SLAVE_COLUMNS)."""

    n: int  # periods simulated
    master: np.ndarray  # (n, MASTER_COLUMNS)
    slave: np.ndarray  # (n, SLAVE_COLUMNS)
    m2s_delay_ns: np.ndarray  # drawn delay per command (-1: lost) [ns]
    s2m_delay_ns: np.ndarray
    m2s_delivered: np.ndarray  # (M, 2): release_ns [ns], seq
    s2m_delivered: np.ndarray
    last_cmd_flags: int
    rejected_commands: int
    diverged: bool


def _periods(
    n: int,
    dt: float,
    master_robot: Robot,
    slave_robot: Robot,
    mp: MasterParams,
    sp: SlaveParams,
    profiles: tuple[ChannelProfile, ChannelProfile],
    rngs: tuple[ChannelRngs, ChannelRngs],
    jitter_ns: int,
    disturbances: tuple[Disturbance, Disturbance],
    hand: tuple[float, float],
    reference: Reference,
    q_start: tuple[float, float, float, float],
) -> _Periods:
    """The loop of :func:`run`: ``n`` periods of ``dt`` from rest at ``q_start``.

    Args:
        n: periods to simulate.
        dt: loop period. [s]
        master_robot: the master device.
        slave_robot: the slave robot.
        mp: master station constants.
        sp: slave station constants.
        profiles: channel profiles, m2s and s2m.
        rngs: their random streams.
        jitter_ns: both receivers' jitter buffer. [ns]
        disturbances: external torques on the master and on the slave.
        hand: operator stiffness [N/m] and damping [N s/m].
        reference: the operator's target.
        q_start: master then slave joint angles. [rad]

    Returns:
        The records of every period and message.
    """
    # Annotated locals are C doubles when the module is compiled (setup.py).
    qm0: float
    qm1: float
    dqm0: float = 0.0
    dqm1: float = 0.0
    qs0: float
    qs1: float
    dqs0: float = 0.0
    dqs1: float = 0.0
    x0: float
    x1: float
    j11: float
    j12: float
    j21: float
    j22: float
    xr0: float
    xr1: float
    vr0: float
    vr1: float
    fh0: float
    fh1: float
    tm0: float
    tm1: float
    ts0: float
    ts1: float
    err: float
    k_h: float
    b_h: float
    qm0, qm1, qs0, qs1 = q_start
    k_h, b_h = hand
    m2s, s2m = profiles
    rng_m2s, rng_s2m = rngs
    dist_m, dist_s = disturbances
    dt_ns = round(dt * NS_PER_S)
    # Typed (extension types when compiled): C field reads in the loop.
    ms: MasterCoreState = master_init(mp, (qm0, qm1))
    ss: SlaveCoreState = slave_init(sp, (qs0, qs1))
    so: SlaveOutput
    mo: MasterOutput
    c: ControlOutput
    cmd: AppliedCommand
    res: DrawResult
    ch_m2s: ChannelState = ChannelState()
    ch_s2m: ChannelState = ChannelState()
    line_m2s: DelayLine = DelayLine(capacity=1 << 20)
    line_s2m: DelayLine = DelayLine(capacity=1 << 20)
    playout_s: PlayoutBuffer = PlayoutBuffer(dt_ns, jitter_ns)
    playout_m: PlayoutBuffer = PlayoutBuffer(dt_ns, jitter_ns)

    # Per-period records, one row per period (MASTER_COLUMNS, SLAVE_COLUMNS), written
    # through typed views when compiled (sim.pxd): no per-period object outlives its period,
    # so the loop reuses warm memory. Messages in flight travel inside the delay lines and
    # regulators.
    m_rec = np.zeros((n, len(MASTER_COLUMNS)))
    s_rec = np.zeros((n, len(SLAVE_COLUMNS)))
    m2s_delay = np.zeros(n, dtype=np.int64)
    s2m_delay = np.zeros(n, dtype=np.int64)
    mv: cython.double[:, ::1] = m_rec  # noqa: F821
    sv: cython.double[:, ::1] = s_rec  # noqa: F821
    m2s_delay_view: cython.longlong[::1] = m2s_delay  # noqa: F821
    s2m_delay_view: cython.longlong[::1] = s2m_delay  # noqa: F821
    # Deliveries (release_ns, seq): a message arrives at most twice (once duplicated).
    m2s_deliv = np.zeros((2 * n, 2), dtype=np.int64)
    s2m_deliv = np.zeros((2 * n, 2), dtype=np.int64)
    m2s_deliv_view: cython.longlong[:, ::1] = m2s_deliv  # noqa: F821
    s2m_deliv_view: cython.longlong[:, ::1] = s2m_deliv  # noqa: F821
    n_m2s = n_s2m = 0
    last_flags = 0
    x_ref_all = reference.x_m.tolist()
    dx_ref_all = reference.dx_m_s.tolist()
    n_ref = len(x_ref_all)
    disturb_m, disturb_s = dist_m.active, dist_s.active
    diverged = False

    # The loop creates no reference cycles: the collector would only walk the heap.
    gc_was_enabled = gc.isenabled()
    gc.disable()
    try:
        k: cython.Py_ssize_t = 0  # noqa: F821
        for k in range(n):
            t_ns = k * dt_ns
            qs = (qs0, qs1)
            dqs = (dqs0, dqs1)
            # ---- slave station
            for release_ns, cmd in line_m2s.pop_due_entries(t_ns):
                m2s_deliv_view[n_m2s, 0] = release_ns
                m2s_deliv_view[n_m2s, 1] = cmd.seq
                n_m2s += 1
                ss, reason = slave_receive(sp, ss, cmd, t_ns)
                if not reason:
                    playout_s.push(cmd.seq, cmd, t_ns)
            due = playout_s.pop_due(t_ns)
            if due is not None:
                ss = slave_apply(ss, due, t_ns)
            ss, so = slave_step(sp, ss, t_ns, qs, dqs)
            fb = (k, so.cmd_seq, qs, dqs)  # seq, echo, q, dq
            res = draw_detailed(s2m, ch_s2m, t_ns, rng_s2m)
            ch_s2m = res.state
            s2m_delay_view[k] = -1 if res.lost else res.delay_ns[0]
            for release_ns in res.release_ns:
                line_s2m.push(release_ns, fb)
            # ---- master station
            for release_ns, fb in line_s2m.pop_due_entries(t_ns):
                seq, _, fq, fdq = fb
                s2m_deliv_view[n_s2m, 0] = release_ns
                s2m_deliv_view[n_s2m, 1] = seq
                n_s2m += 1
                if check_feedback(ms, SIM_EPOCH, seq, fq, fdq, t_ns):
                    ms = ms._replace(rejected=ms.rejected + 1)
                else:
                    playout_m.push(seq, fb, t_ns)
            due = playout_m.pop_due(t_ns)
            if due is not None:
                seq, echo, fq, fdq = due
                ms, _ = master_receive(ms, SIM_EPOCH, seq, echo, fq, fdq, t_ns)
            # operator hand on the master handle (force sensed, see common.core)
            x0, x1, j11, j12, j21, j22 = master_robot.handle_floats(qm0, qm1)
            xr0, xr1 = x_ref_all[k if k < n_ref else n_ref - 1]
            vr0, vr1 = dx_ref_all[k if k < n_ref else n_ref - 1]
            fh0 = k_h * (xr0 - x0) + b_h * (vr0 - j11 * dqm0 - j12 * dqm1)
            fh1 = k_h * (xr1 - x1) + b_h * (vr1 - j21 * dqm0 - j22 * dqm1)
            tau_hand = (j11 * fh0 + j21 * fh1, j12 * fh0 + j22 * fh1)
            ms, mo = master_step(mp, ms, (qm0, qm1), (dqm0, dqm1), tau_hand)
            c = mo.control
            cmd = AppliedCommand(SIM_EPOCH, k, t_ns, c.tau, c.q_ref, c.dq_ref, c.kp, c.kd, c.flags)
            last_flags = c.flags
            res = draw_detailed(m2s, ch_m2s, t_ns, rng_m2s)
            ch_m2s = res.state
            m2s_delay_view[k] = -1 if res.lost else res.delay_ns[0]
            for release_ns in res.release_ns:
                line_m2s.push(release_ns, cmd)
            # ---- records: mv[k, i] is column i of MASTER_COLUMNS, sv[k, i] of SLAVE_COLUMNS
            pe, we, pd, tm, td = c.p_est, c.w_est, ms.p_d, mo.tau_motor, mo.tau_dis_hat
            u, qr, kp, kd = c.tau, c.q_ref, c.kp, c.kd
            mv[k, 0] = qm0
            mv[k, 1] = qm1
            mv[k, 2] = dqm0
            mv[k, 3] = dqm1
            mv[k, 4] = fh0
            mv[k, 5] = fh1
            mv[k, 6] = ms.fb_seq
            mv[k, 7] = pe[0]
            mv[k, 8] = pe[1]
            mv[k, 9] = we[0]
            mv[k, 10] = we[1]
            mv[k, 11] = pd[0]
            mv[k, 12] = pd[1]
            mv[k, 13] = tm[0]
            mv[k, 14] = tm[1]
            mv[k, 15] = td[0]
            mv[k, 16] = td[1]
            mv[k, 17] = u[0]
            mv[k, 18] = u[1]
            mv[k, 19] = qr[0]
            mv[k, 20] = qr[1]
            mv[k, 21] = kp[0]
            mv[k, 22] = kp[1]
            mv[k, 23] = kd[0]
            mv[k, 24] = kd[1]
            st, sd = so.tau, so.tau_dis_hat
            sv[k, 0] = qs0
            sv[k, 1] = qs1
            sv[k, 2] = dqs0
            sv[k, 3] = dqs1
            sv[k, 4] = so.cmd_seq
            sv[k, 5] = so.flags
            sv[k, 6] = st[0]
            sv[k, 7] = st[1]
            sv[k, 8] = sd[0]
            sv[k, 9] = sd[1]
            # ---- plants, inputs held over the period
            tm0, tm1 = mo.tau_motor
            if disturb_m:
                d = dist_m.at(k * dt)
                tm0, tm1 = tm0 + d[0], tm1 + d[1]
            ts0, ts1 = so.tau
            if disturb_s:
                d = dist_s.at(k * dt)
                ts0, ts1 = ts0 + d[0], ts1 + d[1]
            try:
                qm0, qm1, dqm0, dqm1 = master_robot.step_floats(
                    qm0, qm1, dqm0, dqm1, tm0, tm1, fh0, fh1, dt
                )
                qs0, qs1, dqs0, dqs1 = slave_robot.step_floats(
                    qs0, qs1, dqs0, dqs1, ts0, ts1, 0.0, 0.0, dt
                )
            except UserError:  # the linkage reached a singularity: the run has diverged
                diverged = True
                break
            err = abs(qs0 - qm0) + abs(qs1 - qm1)
            if not err < DIVERGED_RAD:  # also NaN and inf
                diverged = True
                break
    finally:
        if gc_was_enabled:
            gc.enable()
    n_done = k + 1
    return _Periods(
        n_done,
        m_rec[:n_done],
        s_rec[:n_done],
        m2s_delay[:n_done],
        s2m_delay[:n_done],
        m2s_deliv[:n_m2s].copy(),
        s2m_deliv[:n_s2m].copy(),
        last_flags,
        ss.rejected,
        diverged,
    )
