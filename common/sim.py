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
    MasterState,
    PlayoutState,
    RelayRecord,
    SlaveState,
)
from common.model.devices import SimulatedDevice, SimulatedMaster
from common.records import Int
from common.station.build import (
    describe_setup,
    device_robot,
    master_params,
    period_ns,
    reference_from_config,
    run_duration_s,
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
RELAY_M2S, RELAY_S2M, MASTER_PLAYOUT, SLAVE_PLAYOUT = 6, 7, 8, 9
TOPIC_ROLES = (
    "m2s_sent",
    "m2s_delivered",
    "s2m_sent",
    "s2m_delivered",
    "master_state",
    "slave_state",
    "relay_m2s",
    "relay_s2m",
    "master_playout",
    "slave_playout",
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
    cmd_pos: np.ndarray | None  # its playout position (-1: none)
    # the station's playout (PlayoutState fields): slave m2s, master s2m
    playout_offset_ns: np.ndarray  # D [ns]
    playout_target_ns: np.ndarray  # D* [ns]
    playout_gap_ns: np.ndarray  # duration of the playout's current hold, 0 if playing [ns]
    flags: np.ndarray  # the state message's flags (MasterState, SlaveState)
    # force reflection: master f_display_n, slave f_contact_n / f_ext_hat_n [N]
    f_display_n: np.ndarray | None
    f_contact_n: np.ndarray | None
    f_ext_hat_n: np.ndarray | None
    penetration_m: np.ndarray | None  # slave [m]
    passivity_j: np.ndarray  # TDPA observer or wave channel energy [J] (NaN otherwise)
    # master only: the slave period of the feedback it used (-1: none)
    fb_seq: np.ndarray | None = None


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
    # the playouts' last records (totals): the slave's of commands, the master's of feedback
    m2s_playout: PlayoutState
    s2m_playout: PlayoutState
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
        config: resolved configuration (``run.duration_s`` 0: see
            :func:`common.station.build.run_duration_s`).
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
    bounds = (delay_upper_bound_s(m2s), delay_upper_bound_s(s2m))
    if (duration_s if duration_s is not None else config.run.duration_s) > 0.0:
        dur = run_duration_s(config, 0.0, bounds, duration_s)
        n = int(round(dur / dt))
        # A run shorter than the reference needs only its first n samples.
        reference = reference_from_config(config, robot, max_samples=n)
    else:
        reference = reference_from_config(config, robot)
        dur = run_duration_s(config, reference.duration_s, bounds, duration_s)
        n = int(round(dur / dt))
    if n < 1:
        raise UserError(f"duration {dur:g} s is shorter than one loop period ({dt:g} s)")
    master = simulated_master(config, reference, robot)
    slave = simulated_slave(config, reference)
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


@cython.cclass
class _Link:
    """One direction of the simulated network: the relay's draws and delay line.

    With a sink, it records what the relay would (each delivery and its ``RelayRecord``),
    and the delay line carries ``(message, t_in_ns, drawn_delay_ns, seq, copy)``.
    """

    profile: Any
    rngs: Any
    state: ChannelState
    line: DelayLine
    drawn: Any  # drawn delay of message k [ns], -1 if lost
    _drawn: cython.longlong[::1]
    delivered: Any  # (release_ns, seq) of every delivery
    _delivered: cython.longlong[:, ::1]
    n_delivered: cython.Py_ssize_t
    sink: Any
    role: Int  # the sink's role of a delivery
    relay_role: Int
    direction: Int  # DIRECTION_M2S or DIRECTION_S2M

    def __init__(
        self, profile: ChannelProfile, rngs: ChannelRngs, n: int, sink: Sink | None, m2s: bool
    ) -> None:
        self.profile = profile
        self.rngs = rngs
        self.state = ChannelState()
        self.line = DelayLine(capacity=1 << 20)
        self.drawn = np.zeros(n, dtype=np.int64)
        self._drawn = self.drawn
        # a message arrives at most twice (once duplicated)
        self.delivered = np.zeros((2 * n, 2), dtype=np.int64)
        self._delivered = self.delivered
        self.n_delivered = 0
        self.sink = sink
        self.role = M2S_DELIVERED if m2s else S2M_DELIVERED
        self.relay_role = RELAY_M2S if m2s else RELAY_S2M
        self.direction = DIRECTION_M2S if m2s else DIRECTION_S2M

    @cython.ccall
    def send(self, k: cython.Py_ssize_t, t_ns: Int, msg: Any) -> None:
        """Message ``k`` enters the channel at ``t_ns``."""
        res: DrawResult = draw_detailed(self.profile, self.state, t_ns, self.rngs)
        self.state = res.state
        self._drawn[k] = -1 if res.lost else res.delay_ns[0]
        recording = self.sink is not None
        for i in range(len(res.release_ns)):
            item = (msg, t_ns, res.delay_ns[i], k, i) if recording else msg
            self.line.push(res.release_ns[i], item)

    @cython.ccall
    def deliver(self, t_ns: Int) -> list:
        """``(release_ns, message)`` of everything released by ``t_ns``, recorded."""
        due = self.line.pop_due_entries(t_ns)
        if self.sink is not None:
            due = self._record(due)
        for release_ns, msg in due:
            self._delivered[self.n_delivered, 0] = release_ns
            self._delivered[self.n_delivered, 1] = msg.seq
            self.n_delivered += 1
        return due

    def _record(self, due: list) -> list:
        out = []
        depth = len(self.line) + len(due)
        for release_ns, item in due:
            msg, t_in, drawn, seq, copy = item
            depth -= 1
            self.sink(self.role, release_ns, msg)
            record = RelayRecord(
                release_ns, t_in, release_ns, drawn, 0, self.direction, seq, depth,
                self.line.dropped, copy,
            )  # fmt: skip
            self.sink(self.relay_role, release_ns, record)
            out.append((release_ns, msg))
        return out


@cython.cclass
class _Columns:
    """The per-period columns :class:`SimLog` keeps, written through typed views."""

    # q_rad, x_m, p_e_rad, u_nm, q_ref_rad, x_ref_m, playout offset, target, f_display_n,
    # passivity_j, playout gap, flags, fb_seq
    master: Any
    _m: cython.double[:, ::1]
    # q_rad, x_m, tau_nm, cmd_seq, cmd_pos, playout offset, target, f_contact_n,
    # f_ext_hat_n, penetration_m, passivity_j, playout gap, flags
    slave: Any
    _s: cython.double[:, ::1]

    def __init__(self, n: int) -> None:
        self.master = np.zeros((n, 20))
        self._m = self.master
        self.slave = np.zeros((n, 18))
        self._s = self.slave

    @cython.ccall
    def record(
        self, k: cython.Py_ssize_t, m: MasterState, s: SlaveState, mp: PlayoutState,
        sp: PlayoutState,
    ) -> None:  # fmt: skip
        """Row ``k`` from the period's state messages (their fields, see :class:`Columns`)."""
        mv = self._m
        sv = self._s
        mv[k, 0], mv[k, 1] = m.q_rad
        mv[k, 2], mv[k, 3] = m.x_m
        mv[k, 4], mv[k, 5] = m.p_e_rad
        mv[k, 6], mv[k, 7] = m.u_nm
        mv[k, 8], mv[k, 9] = m.q_ref_rad
        mv[k, 10], mv[k, 11] = m.x_ref_m
        mv[k, 12] = mp.offset_ns
        mv[k, 13] = mp.target_ns
        mv[k, 14], mv[k, 15] = m.f_display_n
        mv[k, 16] = m.passivity_j
        mv[k, 17] = mp.gap_ns
        mv[k, 18] = m.flags
        mv[k, 19] = m.fb_seq
        sv[k, 0], sv[k, 1] = s.q_rad
        sv[k, 2], sv[k, 3] = s.x_m
        sv[k, 4], sv[k, 5] = s.tau_nm
        sv[k, 6] = s.cmd_seq
        sv[k, 7] = s.cmd_pos
        sv[k, 8] = sp.offset_ns
        sv[k, 9] = sp.target_ns
        sv[k, 10], sv[k, 11] = s.f_contact_n
        sv[k, 12], sv[k, 13] = s.f_ext_hat_n
        sv[k, 14] = s.penetration_m
        sv[k, 15] = s.passivity_j
        sv[k, 16] = sp.gap_ns
        sv[k, 17] = s.flags

    def columns(self, n: int) -> tuple[Columns, Columns]:
        """The first ``n`` rows, as named columns."""
        m, s = self.master[:n], self.slave[:n]
        no_slave = dict(tau_nm=None, cmd_seq=None, cmd_pos=None, f_contact_n=None,
                        f_ext_hat_n=None, penetration_m=None)  # fmt: skip
        no_master = dict(p_e_rad=None, u_nm=None, q_ref_rad=None, x_ref_m=None,
                         f_display_n=None)  # fmt: skip
        return (
            Columns(
                q_rad=m[:, 0:2].copy(), x_m=m[:, 2:4].copy(), p_e_rad=m[:, 4:6].copy(),
                u_nm=m[:, 6:8].copy(), q_ref_rad=m[:, 8:10].copy(), x_ref_m=m[:, 10:12].copy(),
                playout_offset_ns=m[:, 12].copy(), playout_target_ns=m[:, 13].copy(),
                f_display_n=m[:, 14:16].copy(), passivity_j=m[:, 16].copy(),
                playout_gap_ns=m[:, 17].astype(np.int64), flags=m[:, 18].astype(np.int64),
                fb_seq=m[:, 19].astype(np.int64), **no_slave,
            ),
            Columns(
                q_rad=s[:, 0:2].copy(), x_m=s[:, 2:4].copy(), tau_nm=s[:, 4:6].copy(),
                cmd_seq=s[:, 6].astype(np.int64), cmd_pos=s[:, 7].copy(),
                playout_offset_ns=s[:, 8].copy(), playout_target_ns=s[:, 9].copy(),
                f_contact_n=s[:, 10:12].copy(), f_ext_hat_n=s[:, 12:14].copy(),
                penetration_m=s[:, 14].copy(), passivity_j=s[:, 15].copy(),
                playout_gap_ns=s[:, 16].astype(np.int64), flags=s[:, 17].astype(np.int64),
                **no_master,
            ),
        )  # fmt: skip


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
        The columns of every period and message (``dt_s`` is set by :func:`run`).
    """
    err: float
    # Typed (extension types when compiled): C calls and field reads in the loop.
    ms: MasterCoreState = master_init(mp, master.read().q_rad, SIM_EPOCH)
    ss: SlaveCoreState = slave_init(sp, slave.read().q_rad, SIM_EPOCH)
    mo: MasterPeriod
    so: SlavePeriod
    m2s: _Link = _Link(profiles[0], rngs[0], n, sink, True)
    s2m: _Link = _Link(profiles[1], rngs[1], n, sink, False)
    cols: _Columns = _Columns(n)
    diverged = False
    # The loop creates no reference cycles: the collector would only walk the heap.
    gc_was_enabled = gc.isenabled()
    gc.disable()
    try:
        k: cython.Py_ssize_t = 0
        for k in range(n):
            t_ns = k * dt_ns
            ss, so = slave_period(sp, ss, t_ns, 0, m2s.deliver(t_ns), slave.read())
            s2m.send(k, t_ns, so.feedback)
            ms, mo = master_period(mp, ms, t_ns, 0, s2m.deliver(t_ns), master.read())
            m2s.send(k, t_ns, mo.command)
            if sink is not None:
                sink(S2M_SENT, t_ns, so.feedback)
                sink(M2S_SENT, t_ns, mo.command)
                sink(MASTER_STATE, t_ns, mo.log)
                sink(SLAVE_STATE, t_ns, so.log)
                sink(MASTER_PLAYOUT, t_ns, mo.playout)
                sink(SLAVE_PLAYOUT, t_ns, so.playout)
            cols.record(k, mo.log, so.log, mo.playout, so.playout)
            # plants, inputs held over the period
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
    master_cols, slave_cols = cols.columns(n_done)
    return SimLog(
        dt_s=0.0,
        n=n_done,
        master=master_cols,
        slave=slave_cols,
        m2s_delivered=m2s.delivered[: m2s.n_delivered].copy(),
        s2m_delivered=s2m.delivered[: s2m.n_delivered].copy(),
        m2s_delay_ns=m2s.drawn[:n_done],
        s2m_delay_ns=s2m.drawn[:n_done],
        m2s_playout=so.playout,
        s2m_playout=mo.playout,
        rejected_commands=ss.rejected,
        diverged=diverged,
    )
