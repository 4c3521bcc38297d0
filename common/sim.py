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

import math
import time
from typing import Any, NamedTuple

import numpy as np

from common.channel import ChannelProfile, ChannelRngs, ChannelState, DelayLine, draw_detailed
from common.config import Config
from common.core import (
    AppliedCommand,
    PlayoutBuffer,
    master_init,
    master_receive,
    master_step,
    slave_apply,
    slave_init,
    slave_receive,
    slave_step,
)
from common.reference import Reference
from common.setup import (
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
    dt_ns = round(dt * NS_PER_S)
    master_robot = device_robot(config, "master")
    slave_robot = device_robot(config, "slave")
    reference = reference_from_config(config, master_robot)
    dur = duration_s if duration_s is not None else config.run.duration_s
    if dur <= 0.0:
        dur = reference.duration_s
    n = int(round(dur / dt))

    bounds = (delay_upper_bound_s(m2s), delay_upper_bound_s(s2m))
    mp = master_params(config, bounds)
    sp = slave_params(config)
    q0 = reference.q_rad[0]
    q_m = q0.copy()
    dq_m = np.zeros(2)
    q_s = q0 + np.asarray(config.slave.initial_offset_rad)
    dq_s = np.zeros(2)
    ms = master_init(mp, tuple(q0.tolist()))
    ss = slave_init(sp, tuple(q_s.tolist()))

    rng_m2s = ChannelRngs.from_seed(config.run.seed, "m2s")
    rng_s2m = ChannelRngs.from_seed(config.run.seed, "s2m")
    ch_m2s = ChannelState()
    ch_s2m = ChannelState()
    line_m2s = DelayLine(capacity=1 << 20)
    line_s2m = DelayLine(capacity=1 << 20)
    dist_s = device_disturbance(config, "slave")
    dist_m = device_disturbance(config, "master")
    jitter_ns = round(config.receiver.jitter_buffer_s * NS_PER_S)
    playout_s = PlayoutBuffer(dt_ns, jitter_ns)
    playout_m = PlayoutBuffer(dt_ns, jitter_ns)
    k_h = config.operator.stiffness_n_per_m
    b_h = config.operator.damping_ns_per_m

    # Preallocated logs.
    def arr() -> np.ndarray:
        return np.full((n, 2), np.nan)

    L = {
        name: arr()
        for name in [
            "q_m",
            "dq_m",
            "x_m",
            "u",
            "cmd_q_ref",
            "cmd_kp",
            "cmd_kd",
            "p_est",
            "w_est",
            "p_d",
            "tau_m",
            "tau_dis_m",
            "f_hand",
            "q_s",
            "dq_s",
            "x_s",
            "tau_s",
            "tau_dis_s",
        ]
    }
    fb_seq = np.full(n, -1, dtype=np.int64)
    cmd_seq = np.full(n, -1, dtype=np.int64)
    fb_flags = np.zeros(n, dtype=np.int64)
    m2s_delay = np.full(n, -1, dtype=np.int64)
    s2m_delay = np.full(n, -1, dtype=np.int64)
    m2s_deliv: list[tuple[int, int]] = []
    s2m_deliv: list[tuple[int, int]] = []
    commands: list[AppliedCommand] = []
    feedback: list[tuple[int, tuple[float, float], tuple[float, float]]] = []
    x_ref_all, dx_ref_all = reference.x_m, reference.dx_m_s
    n_ref = len(x_ref_all)
    cmd_flags = 0
    diverged = False

    k = 0
    for k in range(n):
        t_ns = k * dt_ns
        t_s = k * dt
        qs = (float(q_s[0]), float(q_s[1]))
        dqs = (float(dq_s[0]), float(dq_s[1]))
        # ---- slave station
        for release_ns, seq in line_m2s.pop_due_entries(t_ns):
            m2s_deliv.append((release_ns, seq))
            ss, reason = slave_receive(sp, ss, commands[seq], t_ns)
            if not reason:
                playout_s.push(seq, commands[seq], t_ns)
        due = playout_s.pop_due(t_ns)
        if due is not None:
            ss = slave_apply(ss, due, t_ns)
        ss, so = slave_step(sp, ss, t_ns, qs, dqs)
        feedback.append((so.cmd_seq, qs, dqs))
        res = draw_detailed(s2m, ch_s2m, t_ns, rng_s2m)
        ch_s2m = res.state
        s2m_delay[k] = -1 if res.lost else res.delay_ns[0]
        for release_ns in res.release_ns:
            line_s2m.push(release_ns, k)
        # ---- master station
        for release_ns, seq in line_s2m.pop_due_entries(t_ns):
            s2m_deliv.append((release_ns, seq))
            playout_m.push(seq, seq, t_ns)
        due = playout_m.pop_due(t_ns)
        if due is not None:
            echo, fq, fdq = feedback[due]
            ms, _ = master_receive(ms, SIM_EPOCH, due, echo, fq, fdq)
        x_m = master_robot.forward_kinematics(q_m)
        jac_m = master_robot.jacobian(q_m)
        kr = k if k < n_ref else n_ref - 1
        f_hand = k_h * (x_ref_all[kr] - x_m) + b_h * (dx_ref_all[kr] - jac_m @ dq_m)
        tau_hand = jac_m.T @ f_hand
        qm = (float(q_m[0]), float(q_m[1]))
        ms, mo = master_step(mp, ms, qm, (float(dq_m[0]), float(dq_m[1])), tuple(tau_hand.tolist()))
        c = mo.control
        cmd_flags = c.flags
        commands.append(
            AppliedCommand(SIM_EPOCH, k, t_ns, c.tau, c.q_ref, c.dq_ref, c.kp, c.kd, c.flags)
        )
        res = draw_detailed(m2s, ch_m2s, t_ns, rng_m2s)
        ch_m2s = res.state
        m2s_delay[k] = -1 if res.lost else res.delay_ns[0]
        for release_ns in res.release_ns:
            line_m2s.push(release_ns, k)
        # ---- logs
        L["q_m"][k] = q_m
        L["dq_m"][k] = dq_m
        L["x_m"][k] = x_m
        L["u"][k] = c.tau
        L["cmd_q_ref"][k] = c.q_ref
        L["cmd_kp"][k] = c.kp
        L["cmd_kd"][k] = c.kd
        L["p_est"][k] = c.p_est
        L["w_est"][k] = c.w_est
        L["p_d"][k] = ms.p_d
        L["tau_m"][k] = mo.tau_motor
        L["tau_dis_m"][k] = mo.tau_dis_hat
        L["f_hand"][k] = f_hand
        fb_seq[k] = ms.fb_seq
        L["q_s"][k] = qs
        L["dq_s"][k] = dqs
        L["x_s"][k] = slave_robot.forward_kinematics(q_s)
        L["tau_s"][k] = so.tau
        L["tau_dis_s"][k] = so.tau_dis_hat
        cmd_seq[k] = so.cmd_seq
        fb_flags[k] = so.flags
        # ---- plants
        tau_ext_m = dist_m.at(t_s) if dist_m.active else None
        q_m, dq_m = master_robot.step(
            q_m, dq_m, np.asarray(mo.tau_motor), dt, tau_ext=tau_ext_m, f_handle=f_hand
        )
        tau_ext_s = dist_s.at(t_s) if dist_s.active else None
        q_s, dq_s = slave_robot.step(q_s, dq_s, np.asarray(so.tau), dt, tau_ext=tau_ext_s)
        err = abs(qs[0] - qm[0]) + abs(qs[1] - qm[1])
        if not math.isfinite(err) or err > DIVERGED_RAD or not np.isfinite(q_s).all():
            diverged = True
            break
    n_done = k + 1
    log = SimLog(
        dt_s=dt,
        n=n_done,
        t_s=np.arange(n_done) * dt,
        q_ref=reference.q_rad[np.minimum(np.arange(n_done), n_ref - 1)],
        x_ref=reference.x_m[np.minimum(np.arange(n_done), n_ref - 1)],
        cmd_flags=cmd_flags,
        fb_seq=fb_seq[:n_done],
        cmd_seq=cmd_seq[:n_done],
        fb_flags=fb_flags[:n_done],
        m2s_delivered=np.array(m2s_deliv, dtype=np.int64).reshape(-1, 2),
        s2m_delivered=np.array(s2m_deliv, dtype=np.int64).reshape(-1, 2),
        m2s_delay_ns=m2s_delay[:n_done],
        s2m_delay_ns=s2m_delay[:n_done],
        rejected_commands=ss.rejected,
        diverged=diverged,
        **{name: a[:n_done] for name, a in L.items()},
    )
    return SimResult(
        config=config,
        profiles=(m2s, s2m),
        log=log,
        reference=reference,
        setup=describe_setup(config, mp.controller),
        wall_s=time.perf_counter() - wall0,
    )
