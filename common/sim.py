"""Deterministic closed-loop simulator: master, channel and slave in simulated time.

One loop period (1 kHz by default), in the order of the networked stations:

1. slave station: the commands the m2s channel delivers by now, the device reading, then
   :func:`common.station.slave.slave_period`; its feedback enters the s2m channel;
2. master station: the feedback delivered by now, the device reading (with the operator's
   hand force), then :func:`common.station.master.master_period`; its command enters the
   m2s channel;
3. both devices integrate their plants over the period with the torques held
   (:mod:`common.model.devices`).

The channel is :mod:`common.channel.models` (``draw_detailed`` + ``DelayLine``), exactly as
in the relay. Every message the stations would send, deliver or log is handed to an
optional ``sink`` (``teleop-sim --mcap`` writes them to MCAP as the stations and the relay
would); the run keeps the columns its summary and plots need. The same seed gives the same
bytes: no clock is read except to report ``wall_s``.
"""

from __future__ import annotations

import gc
import time
from collections.abc import Callable
from typing import Any, NamedTuple

import cython
import numpy as np

from common.channel.models import (
    ChannelProfile,
    ChannelRngs,
    ChannelState,
    DelayLine,
    DrawResult,
    delay_upper_bound_s,
    draw_detailed,
)
from common.config import Config
from common.control.reference import Reference
from common.errors import ModelError, UserError
from common.messages import (
    DIRECTION_M2S,
    DIRECTION_S2M,
    Command,
    Feedback,
    MasterState,
    RelayRecord,
    SlaveState,
)
from common.model.devices import DeviceReading, SimulatedDevice, SimulatedMaster
from common.station.build import (
    describe_setup,
    device_robot,
    master_params,
    period_ns,
    reference_from_config,
    simulated_master,
    simulated_slave,
    slave_params,
)
from common.station.master import (
    MasterCoreState,
    MasterParams,
    MasterPeriod,
    master_init,
    master_period,
)
from common.station.slave import (
    SlaveCoreState,
    SlaveParams,
    SlavePeriod,
    slave_init,
    slave_period,
)

# The run stops early (and is reported unstable) when a joint error exceeds this. [rad]
DIVERGED_RAD = 3.0
# Both stations' epochs in simulation (fixed: the run is deterministic).
SIM_EPOCH = 1
# What a sink is told a message is (index into TOPIC_ROLES, field names of
# common.messages.TopicKeys).
M2S_SENT, M2S_DELIVERED, S2M_SENT, S2M_DELIVERED, MASTER_STATE, SLAVE_STATE = range(6)
RELAY_M2S, RELAY_S2M = 6, 7
TOPIC_ROLES = (
    "m2s_sent",
    "m2s_delivered",
    "s2m_sent",
    "s2m_delivered",
    "master_state",
    "slave_state",
    "relay_m2s",
    "relay_s2m",
)
#: ``sink(role, log_time_ns, message)``: role is one of the constants above.
Sink = Callable[[int, int, Any], None]


class Columns(NamedTuple):
    """Per-period values of a state message's fields, named as the message's fields."""

    q_rad: np.ndarray  # (n, 2) [rad]
    x_m: np.ndarray  # (n, 2) handle position [m]
    # master only (None for the slave)
    p_e_rad: np.ndarray | None  # the law's slave position estimate [rad]
    u_nm: np.ndarray | None  # command feed-forward torque [N m]
    q_ref_rad: np.ndarray | None  # the operator's target [rad]
    x_ref_m: np.ndarray | None  # the operator's target [m]
    # slave only (None for the master)
    tau_nm: np.ndarray | None  # motor torque [N m]
    cmd_seq: np.ndarray | None  # seq of the command applied (-1: none)


class SimLog(NamedTuple):
    """What a run recorded, by loop period k (time k * dt_s).

    ``master`` row k is ``MasterState`` seq k (command k); ``slave`` row k is
    ``SlaveState`` seq k. Message deliveries are (release time, seq) pairs.
    """

    dt_s: float
    n: int  # periods actually simulated
    master: Columns
    slave: Columns
    m2s_delivered: np.ndarray  # (M, 2) int64: release_ns, seq
    s2m_delivered: np.ndarray
    m2s_delay_ns: np.ndarray  # drawn delay per sent command (-1 if lost)
    s2m_delay_ns: np.ndarray
    rejected_commands: int
    diverged: bool

    @property
    def t_s(self) -> np.ndarray:
        """Period start times. [s]"""
        return np.arange(self.n) * self.dt_s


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
    sink: Sink | None = None,
) -> SimResult:
    """Simulate one run.

    Args:
        config: resolved configuration (``run.duration_s`` 0 = reference length).
        m2s: master-to-slave channel profile.
        s2m: slave-to-master channel profile.
        duration_s: overrides ``config.run.duration_s``. [s]
        sink: called with every message sent, delivered and logged, in time order per
            station (``teleop-sim --mcap``).

    Returns:
        The columns of every period and message.
    """
    wall0 = time.perf_counter()
    dt = config.run.dt_s
    robot = device_robot(config, "master")
    dur = duration_s if duration_s is not None else config.run.duration_s
    if dur > 0.0:
        n = int(round(dur / dt))
        # A run shorter than the reference needs only its first n samples.
        reference = reference_from_config(config, robot, max_samples=n)
    else:
        reference = reference_from_config(config, robot)
        dur = reference.duration_s
        n = int(round(dur / dt))
    if n < 1:
        raise UserError(f"duration {dur:g} s is shorter than one loop period ({dt:g} s)")
    master = simulated_master(config, reference, robot)
    slave = simulated_slave(config, reference)
    bounds = (delay_upper_bound_s(m2s), delay_upper_bound_s(s2m))
    mp = master_params(config, bounds)
    sp = slave_params(config)
    rngs = (
        ChannelRngs.from_seed(config.run.seed, "m2s"),
        ChannelRngs.from_seed(config.run.seed, "s2m"),
    )
    log = _periods(n, period_ns(config), master, slave, mp, sp, (m2s, s2m), rngs, sink)
    return SimResult(
        config=config,
        profiles=(m2s, s2m),
        log=log._replace(dt_s=dt),
        reference=reference,
        setup=describe_setup(config, mp.controller),
        wall_s=time.perf_counter() - wall0,
    )


def _released(sink: Sink, role: int, relay_role: int, due: list, line: DelayLine) -> list:
    """Record released messages as the relay would (delivery, RelayRecord); their arrivals.

    With a sink, the delay lines carry ``(message, t_in_ns, drawn_delay_ns, seq, copy)``.
    """
    direction = DIRECTION_M2S if role == M2S_DELIVERED else DIRECTION_S2M
    out = []
    depth = len(line) + len(due)
    for release_ns, item in due:
        msg, t_in, drawn, seq, copy = item
        depth -= 1
        sink(role, release_ns, msg)
        sink(
            relay_role,
            release_ns,
            RelayRecord(
                release_ns, t_in, release_ns, drawn, 0, direction, seq, depth, line.dropped, copy
            ),
        )
        out.append((release_ns, msg))
    return out


def _periods(
    n: int,
    dt_ns: int,
    master: SimulatedMaster,
    slave: SimulatedDevice,
    mp: MasterParams,
    sp: SlaveParams,
    profiles: tuple[ChannelProfile, ChannelProfile],
    rngs: tuple[ChannelRngs, ChannelRngs],
    sink: Sink | None,
) -> SimLog:
    """The loop of :func:`run`: ``n`` periods of ``dt_ns`` from rest.

    Args:
        n: periods to simulate.
        dt_ns: loop period. [ns]
        master: the master device (with the operator).
        slave: the slave device.
        mp: master station constants.
        sp: slave station constants.
        profiles: channel profiles, m2s and s2m.
        rngs: their random streams.
        sink: receives every message, or None.

    Returns:
        The columns of every period and message.
    """
    err: float
    m2s, s2m = profiles
    rng_m2s, rng_s2m = rngs
    # Typed (extension types when compiled): C field reads in the loop.
    rm: DeviceReading = master.read()
    rs: DeviceReading = slave.read()
    ms: MasterCoreState = master_init(mp, rm.q_rad, SIM_EPOCH)
    ss: SlaveCoreState = slave_init(sp, rs.q_rad, SIM_EPOCH)
    mo: MasterPeriod
    so: SlavePeriod
    m_log: MasterState
    s_log: SlaveState
    cmd: Command
    fb: Feedback
    res: DrawResult
    ch_m2s: ChannelState = ChannelState()
    ch_s2m: ChannelState = ChannelState()
    line_m2s: DelayLine = DelayLine(capacity=1 << 20)
    line_s2m: DelayLine = DelayLine(capacity=1 << 20)

    # Per-period columns, written through typed views when compiled: no per-period object
    # outlives its period (messages in flight travel inside the delay lines and playouts).
    m_rec = np.zeros((n, 12))  # q_rad, x_m, p_e_rad, u_nm, q_ref_rad, x_ref_m
    s_rec = np.zeros((n, 7))  # q_rad, x_m, tau_nm, cmd_seq
    m2s_delay = np.zeros(n, dtype=np.int64)
    s2m_delay = np.zeros(n, dtype=np.int64)
    mv: cython.double[:, ::1] = m_rec
    sv: cython.double[:, ::1] = s_rec
    m2s_delay_view: cython.longlong[::1] = m2s_delay
    s2m_delay_view: cython.longlong[::1] = s2m_delay
    # Deliveries (release_ns, seq): a message arrives at most twice (once duplicated).
    m2s_deliv = np.zeros((2 * n, 2), dtype=np.int64)
    s2m_deliv = np.zeros((2 * n, 2), dtype=np.int64)
    m2s_deliv_view: cython.longlong[:, ::1] = m2s_deliv
    s2m_deliv_view: cython.longlong[:, ::1] = s2m_deliv
    n_m2s = n_s2m = 0
    diverged = False
    recording = sink is not None

    # The loop creates no reference cycles: the collector would only walk the heap.
    gc_was_enabled = gc.isenabled()
    gc.disable()
    try:
        k: cython.Py_ssize_t = 0
        for k in range(n):
            t_ns = k * dt_ns
            # ---- slave station
            arrivals = line_m2s.pop_due_entries(t_ns)
            if recording:
                arrivals = _released(sink, M2S_DELIVERED, RELAY_M2S, arrivals, line_m2s)
            for release_ns, cmd in arrivals:
                m2s_deliv_view[n_m2s, 0] = release_ns
                m2s_deliv_view[n_m2s, 1] = cmd.seq
                n_m2s += 1
            rs = slave.read()
            ss, so = slave_period(sp, ss, t_ns, 0, arrivals, rs)
            fb = so.feedback
            res = draw_detailed(s2m, ch_s2m, t_ns, rng_s2m)
            ch_s2m = res.state
            s2m_delay_view[k] = -1 if res.lost else res.delay_ns[0]
            for i in range(len(res.release_ns)):
                release_ns = res.release_ns[i]
                line_s2m.push(release_ns, (fb, t_ns, res.delay_ns[i], k, i) if recording else fb)
            # ---- master station
            arrivals = line_s2m.pop_due_entries(t_ns)
            if recording:
                arrivals = _released(sink, S2M_DELIVERED, RELAY_S2M, arrivals, line_s2m)
            for release_ns, fb in arrivals:
                s2m_deliv_view[n_s2m, 0] = release_ns
                s2m_deliv_view[n_s2m, 1] = fb.seq
                n_s2m += 1
            rm = master.read()
            ms, mo = master_period(mp, ms, t_ns, 0, arrivals, rm)
            cmd = mo.command
            res = draw_detailed(m2s, ch_m2s, t_ns, rng_m2s)
            ch_m2s = res.state
            m2s_delay_view[k] = -1 if res.lost else res.delay_ns[0]
            for i in range(len(res.release_ns)):
                release_ns = res.release_ns[i]
                line_m2s.push(release_ns, (cmd, t_ns, res.delay_ns[i], k, i) if recording else cmd)
            if recording:
                sink(S2M_SENT, t_ns, so.feedback)
                sink(M2S_SENT, t_ns, cmd)
                sink(MASTER_STATE, t_ns, mo.log)
                sink(SLAVE_STATE, t_ns, so.log)
            # ---- columns (names of MasterState and SlaveState fields, see Columns)
            m_log = mo.log
            s_log = so.log
            mv[k, 0], mv[k, 1] = m_log.q_rad
            mv[k, 2], mv[k, 3] = m_log.x_m
            mv[k, 4], mv[k, 5] = m_log.p_e_rad
            mv[k, 6], mv[k, 7] = m_log.u_nm
            mv[k, 8], mv[k, 9] = m_log.q_ref_rad
            mv[k, 10], mv[k, 11] = m_log.x_ref_m
            sv[k, 0], sv[k, 1] = s_log.q_rad
            sv[k, 2], sv[k, 3] = s_log.x_m
            sv[k, 4], sv[k, 5] = s_log.tau_nm
            sv[k, 6] = s_log.cmd_seq
            # ---- plants, inputs held over the period
            try:
                master.apply(mo.tau_motor)
                slave.apply(so.tau)
            except ModelError:  # the linkage reached a singularity: the run has diverged
                diverged = True
                break
            err = abs(slave.q0 - master.q0) + abs(slave.q1 - master.q1)
            if not err < DIVERGED_RAD:  # also NaN and inf
                diverged = True
                break
    finally:
        if gc_was_enabled:
            gc.enable()
    n_done = k + 1
    m = m_rec[:n_done]
    s = s_rec[:n_done]
    return SimLog(
        dt_s=0.0,  # set by run()
        n=n_done,
        master=Columns(
            q_rad=m[:, 0:2].copy(),
            x_m=m[:, 2:4].copy(),
            p_e_rad=m[:, 4:6].copy(),
            u_nm=m[:, 6:8].copy(),
            q_ref_rad=m[:, 8:10].copy(),
            x_ref_m=m[:, 10:12].copy(),
            tau_nm=None,
            cmd_seq=None,
        ),
        slave=Columns(
            q_rad=s[:, 0:2].copy(),
            x_m=s[:, 2:4].copy(),
            p_e_rad=None,
            u_nm=None,
            q_ref_rad=None,
            x_ref_m=None,
            tau_nm=s[:, 4:6].copy(),
            cmd_seq=s[:, 6].astype(np.int64),
        ),
        m2s_delivered=m2s_deliv[:n_m2s].copy(),
        s2m_delivered=s2m_deliv[:n_s2m].copy(),
        m2s_delay_ns=m2s_delay[:n_done],
        s2m_delay_ns=s2m_delay[:n_done],
        rejected_commands=ss.rejected,
        diverged=diverged,
    )
