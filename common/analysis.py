"""Pure computations over decoded teleop logs: tracking metrics, realized delays, traces.

Everything here takes decoded messages or arrays and returns numbers; no file, clock or
socket (``teleop-replay``, :mod:`tools.replay`, reads the MCAP files and feeds these
accumulators).

* :class:`TrackingCollector`: the ``teleop-sim`` summary metrics (:mod:`common.metrics`)
  from ``MasterState`` / ``SlaveState`` rows. Up to
  ``exact_limit`` slave periods it keeps compact columns and calls
  :func:`common.metrics.tracking_metrics` on them, which is bit-for-bit the simulator's
  summary (same arrays, same function). Beyond that it switches to a streaming mode with
  bounded memory (a ring of the last ``ring`` master rows for the delay alignment,
  per-block partial sums added with :func:`math.fsum`); the result then differs from the
  in-memory computation only by float summation order (relative 1e-15 or so).
* :class:`DelayAccumulator`: realized one-way delays of one direction from ``sent`` and
  ``delivered`` records matched by ``seq``: exact integer moments, a 10 µs histogram for
  percentiles and plots, loss, duplicates, reordering; memory bounded by the number of
  messages in flight.
* :class:`PhaseSplit`: the relay's realized and drawn delays of one direction split by
  scenario phase (``docs/scenarios.md``).
* :func:`sim_delay_trace` / :func:`station_delay_trace`: the per-message delay sequence a
  run experienced, in the simulator's message indexing, for ``teleop-replay resim``;
  :func:`trace_profile` turns it into a :class:`common.channel.models.ChannelProfile` that
  ``common.sim.run`` replays message by message.
"""

from __future__ import annotations

import bisect
import math
from array import array
from collections import deque
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from common.channel.models import (
    ChannelProfile,
    ReplayDelay,
    Scenario,
    TraceDelay,
    delay_moments,
)
from common.channel.spec import profile_from_dict
from common.metrics import (
    ERROR_KEYS,
    GAP_SUMMARY_KEYS,
    delay_stats,
    hold_min_s,
    hold_thirds,
    tracking_metrics,
    verdict_keys,
)
from common.units import NS_PER_S

#: Histogram bin width of realized delays [ns] (percentile resolution).
DELAY_BIN_NS = 10_000
#: Histogram range [ns]; larger delays go to an exact overflow list.
DELAY_HIST_MAX_NS = 10 * NS_PER_S
#: Percentiles reported for realized delays.
PERCENTILES = (1.0, 5.0, 25.0, 50.0, 75.0, 95.0, 99.0, 99.9)
#: Slave periods kept in memory for the exact metrics (5 min at 1 kHz, ~31 MB of columns).
EXACT_LIMIT = 300_000


# --------------------------------------------------------------------------- tracking


class TrackingCollector:
    """Summary metrics of a run from master and slave state rows.

    Feed rows in (approximately) log-time order with :meth:`master` and :meth:`slave`,
    then call :meth:`result`. The slave rows used are those inside the master's time
    span (as ``teleop-demo`` does; in a simulator log that is every row).
    """

    def __init__(self, dt_s: float, *, exact_limit: int = EXACT_LIMIT, ring: int = 1 << 16) -> None:
        """Create an empty collector.

        Args:
            dt_s: Loop period [s].
            exact_limit: Slave rows kept for the exact computation; beyond it, streaming.
            ring: Master rows kept for the delay alignment in streaming mode.
        """
        self.dt_s = dt_s
        self.exact_limit = exact_limit
        # exact columns
        self._m_seq = array("q")
        self._m_stamp = array("q")
        self._m_vals = array("d")  # q(2) x(2) p(2) per row
        self._s_stamp = array("q")
        self._s_vals = array("d")  # q(2) x(2) tau(2) per row
        self._s_cmd = array("d")
        # the playouts' holds (PlayoutState.gap_ns) by stamp: the slave's of commands, the
        # master's of feedback
        self._gap: dict[str, dict[int, int]] = {"m2s": {}, "s2m": {}}
        self.gap_threshold_ns = 20_000_000
        self._stream: _StreamedTracking | None = None
        self._ring = ring

    @property
    def streaming(self) -> bool:
        """Whether the collector switched to bounded-memory streaming."""
        return self._stream is not None

    def master(
        self, seq: int, stamp_ns: int, q: Sequence[float], x: Sequence[float], p: Sequence[float]
    ) -> None:  # noqa: E501
        """One ``MasterState`` row (``q_rad``, ``x_m``, ``p_e_rad``)."""
        if self._stream is not None:
            self._stream.master(seq, stamp_ns, (*q, *x, *p))
            return
        self._m_seq.append(seq)
        self._m_stamp.append(stamp_ns)
        self._m_vals.extend((*q, *x, *p))

    def slave(
        self,
        stamp_ns: int,
        q: Sequence[float],
        x: Sequence[float],
        tau: Sequence[float],
        cmd_pos: float,
    ) -> None:
        """One ``SlaveState`` row (``q_rad``, ``x_m``, ``tau_nm``, ``cmd_pos``)."""
        if self._stream is not None:
            self._stream.slave(stamp_ns, (*q, *x, *tau), cmd_pos)
            return
        self._s_stamp.append(stamp_ns)
        self._s_vals.extend((*q, *x, *tau))
        self._s_cmd.append(cmd_pos)
        if len(self._s_stamp) > self.exact_limit:
            self._switch()

    def playout(self, direction: str, stamp_ns: int, gap_ns: int) -> None:
        """One ``PlayoutState`` row: the hold of that direction's playout (exact mode)."""
        if self._stream is None:
            self._gap[direction][stamp_ns] = gap_ns

    def _switch(self) -> None:
        st = _StreamedTracking(self.dt_s, self._ring)
        mv = np.frombuffer(self._m_vals, dtype=np.float64).reshape(-1, 6)
        sv = np.frombuffer(self._s_vals, dtype=np.float64).reshape(-1, 6)
        events = [(t, 0, i) for i, t in enumerate(self._m_stamp)]
        events += [(t, 1, i) for i, t in enumerate(self._s_stamp)]
        events.sort()
        for _, kind, i in events:
            if kind == 0:
                st.master(self._m_seq[i], self._m_stamp[i], tuple(mv[i].tolist()))
            else:
                st.slave(self._s_stamp[i], tuple(sv[i].tolist()), self._s_cmd[i])
        self._stream = st
        self._m_seq = array("q")
        self._m_stamp = array("q")
        self._m_vals = array("d")
        self._s_stamp = array("q")
        self._s_vals = array("d")
        self._s_cmd = array("d")
        self._gap = {"m2s": {}, "s2m": {}}

    def arrays(self) -> dict[str, np.ndarray]:
        """The exact-mode arrays ``q_m, x_m, p_est`` (by seq) and windowed slave arrays.

        Raises:
            RuntimeError: In streaming mode (arrays were not kept).
        """
        if self._stream is not None:
            raise RuntimeError("streaming mode keeps no arrays")
        seq = np.frombuffer(self._m_seq, dtype=np.int64)
        mv = np.frombuffer(self._m_vals, dtype=np.float64).reshape(-1, 6)
        n = int(seq.max()) + 1 if seq.size else 0
        m = np.full((n, 6), np.nan)
        m[seq] = mv
        stamps = np.frombuffer(self._m_stamp, dtype=np.int64)
        stamp_by_seq = np.full(n, -1, dtype=np.int64)
        stamp_by_seq[seq] = stamps
        s_stamp = np.frombuffer(self._s_stamp, dtype=np.int64)
        sv = np.frombuffer(self._s_vals, dtype=np.float64).reshape(-1, 6)
        s_cmd = np.frombuffer(self._s_cmd, dtype=np.float64)
        if stamps.size:
            t_first, t_last = int(stamps.min()), int(stamps.max())
            win = (s_stamp >= t_first) & (s_stamp <= t_last)
        else:
            win = np.zeros(len(s_stamp), dtype=bool)
        gm = self._gap["m2s"]
        gs = self._gap["s2m"]
        have_gaps = bool(gm) and bool(gs)
        return {
            "gap_m2s_ns": np.array([gm.get(int(t), 0) for t in s_stamp[win]], dtype=np.int64)
            if have_gaps
            else None,
            "gap_s2m_ns": np.array([gs.get(int(t), 0) for t in np.sort(stamps)], dtype=np.int64)
            if have_gaps
            else None,
            "q_m": m[:, 0:2],
            "x_m": m[:, 2:4],
            "p_est": m[:, 4:6],
            "master_stamp_ns": stamps,
            "master_stamp_by_seq_ns": stamp_by_seq,
            "q_s": sv[win, 0:2],
            "x_s": sv[win, 2:4],
            "tau_s": sv[win, 4:6],
            "cmd_pos": s_cmd[win],
            "slave_stamp_ns": s_stamp[win],
        }

    def result(
        self,
        finished: bool = True,
        *,
        hold_start_s: float | None = None,
        network_delay_s: float | None = None,
        resolution_rad: float = 0.0,
        noisy: bool = False,
    ) -> dict[str, Any]:
        """``tracking_metrics`` keys plus ``metrics_mode`` (``exact`` or ``streamed``).

        Args:
            finished: False if the run stopped early (the simulator diverged).
            hold_start_s: when the master's motion ended (None: no final hold). [s]
            network_delay_s: the network's median one-way delay, master to slave (the
                stations' clocks must agree: one host, or synchronized clocks). [s]
            resolution_rad: the slave's encoder resolution (0: exact angles). [rad]
            noisy: the sensors add noise-like errors (``common.metrics.grows``).
        """
        if self._stream is not None:
            out = self._stream.result(
                finished, hold_start_s, network_delay_s, resolution_rad, noisy
            )
            out["metrics_mode"] = "streamed"
            return out
        a = self.arrays()
        out = tracking_metrics(
            dt_s=self.dt_s,
            q_m=a["q_m"],
            x_m=a["x_m"],
            p_est=a["p_est"],
            q_s=a["q_s"],
            x_s=a["x_s"],
            tau_s=a["tau_s"],
            cmd_pos=a["cmd_pos"],
            finished=finished,
            gap_m2s_ns=a["gap_m2s_ns"],
            gap_s2m_ns=a["gap_s2m_ns"],
            gap_threshold_ns=self.gap_threshold_ns,
            hold_start_s=hold_start_s,
            network_delay_s=network_delay_s,
            master_stamp_ns=a["master_stamp_by_seq_ns"],
            slave_stamp_ns=a["slave_stamp_ns"],
            resolution_rad=resolution_rad,
            noisy=noisy,
        )
        out["metrics_mode"] = "exact"
        return out


class _SumSq:
    """Sum of squares and count of the finite elements, block partial sums via fsum."""

    def __init__(self) -> None:
        self.parts: list[float] = []
        self.count = 0
        self.max_abs = -math.inf
        self.any_nan = False

    def add(self, a: np.ndarray) -> None:
        if a.size == 0:
            return
        fin = np.isfinite(a)
        if not fin.all():
            self.any_nan = True
            a = a[fin]
        if a.size:
            self.parts.append(float(np.sum(a * a)))
            self.count += int(a.size)
            self.max_abs = max(self.max_abs, float(np.max(np.abs(a))))

    def rms(self) -> float:
        return math.sqrt(math.fsum(self.parts) / self.count) if self.count else math.nan


class _StreamedTracking:
    """Bounded-memory version of ``tracking_metrics`` (see :class:`TrackingCollector`)."""

    BLOCK = 4096
    # Rows kept for the final hold's growth test (a longer hold is judged on its end).
    RECENT_ROWS = 1 << 17

    def __init__(self, dt_s: float, ring: int) -> None:
        self.dt_s = dt_s
        self.R = ring
        self.ring_seq = [-1] * ring
        self.ring_val: list[tuple[float, ...]] = [self._NAN6] * ring
        self.n_master = 0
        self.max_seq = -1
        self.master_finite = True
        self.t_first: int | None = None
        self.t_last: int | None = None
        self.pending: deque[tuple[int, tuple[float, ...], int]] = deque()
        self.M = 0  # slave rows in the window
        self.slave_finite = True
        self.unaligned = 0
        self.aligned, self.raw, self.path, self.pred, self.effort = (_SumSq() for _ in range(5))
        self.last_raw: tuple[int, float] = (-1, math.nan)
        self.last_aligned = math.nan
        self.started = False  # a slave row with a command was seen
        self.holds = 0  # rows without a command after that
        self.pos_max = -1.0  # highest command position so far
        self.pos_last = -1.0  # the position of the last row whose playout moved
        self.pos_since = 0  # rows since then
        self._buf: list[list[Any]] = [[], [], [], [], []]
        # the last rows' (aligned position, error, joint speed, q0, q1), for the final
        # hold's test
        self.recent: deque[tuple[float, ...]] = deque(maxlen=self.RECENT_ROWS)
        self.prev_q: tuple[float, float] | None = None
        self.first_bad: int | None = None  # the first slave row with a non-finite position

    def master(self, seq: int, stamp_ns: int, vals: tuple[float, ...]) -> None:
        i = seq % self.R
        self.ring_seq[i] = seq
        self.ring_val[i] = vals
        self.n_master += 1
        if seq > self.max_seq:
            self.max_seq = seq
        if self.master_finite and not (math.isfinite(vals[0]) and math.isfinite(vals[1])):
            self.master_finite = False
        if self.t_first is None:
            self.t_first = self.t_last = stamp_ns
        elif stamp_ns < self.t_first:
            self.t_first = stamp_ns
        elif stamp_ns > self.t_last:
            self.t_last = stamp_ns
        if self.pending:
            self._drain(final=False)

    def slave(self, stamp_ns: int, vals: tuple[float, ...], cmd_pos: float) -> None:
        # common.metrics.aligned_positions, row by row: while the playout holds, the
        # position the missing commands would have had
        if cmd_pos > self.pos_max:
            self.pos_max = self.pos_last = cmd_pos
            self.pos_since = 0
            j = cmd_pos
        elif self.pos_last >= 0.0:
            self.pos_since += 1
            j = self.pos_last + self.pos_since
        else:
            j = -1.0
        self.pending.append((stamp_ns, vals, j, cmd_pos < 0.0))
        self._drain(final=False)

    def _row(self, seq: int) -> tuple[float, ...] | None:
        if seq < 0 or seq > self.max_seq:
            return None
        i = seq % self.R
        return self.ring_val[i] if self.ring_seq[i] == seq else None

    def _drain(self, final: bool) -> None:
        if self.t_first is None:
            if final:
                self.pending.clear()
            return
        while self.pending:
            stamp, vals, j, no_command = self.pending[0]
            if stamp < self.t_first:
                self.pending.popleft()
                continue
            if stamp > self.t_last:
                if final:
                    self.pending.clear()
                return
            i = self.M
            if not final and (i > self.max_seq or math.ceil(j) > self.max_seq):
                return  # wait for the master rows this slave row needs
            self.pending.popleft()
            self._process(i, vals, j, no_command)

    _NAN6 = (math.nan,) * 6

    def _at(self, pos: float) -> tuple[float, ...] | None:
        """Master row at a fractional position (blend), NaN if missing, None if unaligned."""
        j = math.floor(pos)
        m = self._row(j)
        if m is None:
            if self.max_seq - self.R < j <= self.max_seq:
                return self._NAN6  # master row missing from the log: NaN as in exact mode
            self.unaligned += 1
            return None
        g = pos - j
        if g == 0.0:
            return m
        n = self._row(j + 1) if j + 1 <= self.max_seq else m
        if n is None:
            return self._NAN6
        return tuple(a + g * (b - a) for a, b in zip(m, n, strict=True))

    def _process(self, i: int, vals: tuple[float, ...], j: float, no_command: bool) -> None:
        self.M += 1
        q0, q1, x0, x1, t0, t1 = vals
        if self.slave_finite and not (math.isfinite(q0) and math.isfinite(q1)):
            self.slave_finite = False
            self.first_bad = i
        b = self._buf
        b[4] += (t0, t1)
        row_err = math.nan
        if j >= 0:
            m = self._at(j)
            if m is not None:
                b[0] += (m[0] - q0, m[1] - q1)
                b[2].append(math.hypot(m[2] - x0, m[3] - x1))
                b[3] += (m[4] - q0, m[5] - q1)
                row_err = max(abs(m[0] - q0), abs(m[1] - q1))
                self.last_aligned = row_err
        prev = self.prev_q
        speed = 0.0 if prev is None else max(abs(q0 - prev[0]), abs(q1 - prev[1])) / self.dt_s
        self.prev_q = (q0, q1)
        self.recent.append((j, row_err, speed, q0, q1))
        if not no_command:
            self.started = True
        elif self.started:
            self.holds += 1
        if i <= self.max_seq:
            mi = self._row(i) or self._NAN6
            d0, d1 = mi[0] - q0, mi[1] - q1
            b[1] += (d0, d1)
            self.last_raw = (i, max(abs(d0), abs(d1)))
        if len(b[4]) >= 2 * self.BLOCK:
            self._flush()

    def _flush(self) -> None:
        b = self._buf
        for acc, rows in zip(
            (self.aligned, self.raw, self.path, self.pred, self.effort), b, strict=True
        ):  # noqa: E501
            if rows:
                acc.add(np.asarray(rows, dtype=np.float64))
        self._buf = [[], [], [], [], []]

    def result(
        self,
        finished: bool,
        hold_start_s: float | None = None,
        network_delay_s: float | None = None,
        resolution_rad: float = 0.0,
        noisy: bool = False,
    ) -> dict[str, Any]:
        self._drain(final=True)
        self._flush()
        n_q_m = self.max_seq + 1
        n_common = min(n_q_m, self.M)
        final = self.last_raw[1] if self.last_raw[0] == n_common - 1 else math.nan
        master_finite = self.master_finite and self.n_master == n_q_m
        finite = self.slave_finite and master_finite
        al = self.aligned
        aligned_max = (math.nan if al.any_nan else al.max_abs) if al.count else math.nan
        final_aligned = self.last_aligned if al.count else math.nan
        thirds = None
        if hold_start_s is not None and math.isfinite(hold_start_s) and self.recent:
            rec = np.asarray(self.recent, dtype=np.float64)
            in_hold = (rec[:, 0] >= 0) & (rec[:, 0] * self.dt_s >= hold_start_s)
            min_s = hold_min_s(network_delay_s)
            thirds = hold_thirds(rec[:, 1], rec[:, 2], in_hold, self.dt_s, min_s, rec[:, 3:5])
        verdict = verdict_keys(
            finished, finite, aligned_max, final_aligned, final, thirds, self.M * self.dt_s,
            self.first_bad * self.dt_s if self.first_bad is not None else None, resolution_rad,
            noisy,
        )  # fmt: skip
        out = {
            "delay_aligned_rms_rad": al.rms(),
            "delay_aligned_max_rad": aligned_max,
            # needs the whole run's rows and the median delay (exact mode)
            "network_aligned_rms_rad": None,
            "raw_rms_rad": self.raw.rms(),
            "final_error_rad": final,
            "final_aligned_error_rad": final_aligned,
            "path_error_rms_m": self.path.rms(),
            "prediction_rms_rad": self.pred.rms(),
            "effort_rms_nm": self.effort.rms(),
            "hold_s": self.holds * self.dt_s,
            **verdict,
            "sim_duration_s": self.M * self.dt_s,
            "unaligned_rows": self.unaligned,
            # the gaps need the whole run's rows (exact mode)
            **dict.fromkeys(GAP_SUMMARY_KEYS),
        }
        if verdict["diverged_at_s"] is not None:
            out.update(dict.fromkeys(ERROR_KEYS))
        return out


# --------------------------------------------------------------------------- delays


class DelayAccumulator:
    """Realized one-way delays of one direction, matched by ``seq`` (bounded memory).

    Call :meth:`sent` and :meth:`delivered` in (approximately) log-time order; both
    clocks must be the same (simulated time, or one host's monotonic clock).
    """

    def __init__(self, horizon_ns: int = 30 * NS_PER_S) -> None:
        """Create an empty accumulator.

        Args:
            horizon_ns: A message still undelivered this long after it was sent is
                counted as lost and forgotten [ns].
        """
        self.horizon_ns = horizon_ns
        self.pending: dict[int, int] = {}
        self._pending_order: deque[tuple[int, int]] = deque()
        self.recent: dict[int, int] = {}
        self._recent_order: deque[tuple[int, int]] = deque()
        self.n_sent = 0
        self.n_delivered = 0
        self.duplicates = 0
        self.reordered = 0
        self.unmatched = 0  # delivered without a sent record
        self.lost = 0
        self.count = 0
        self.sum_ns = 0
        self.sumsq_ns = 0
        self.min_ns: int | None = None
        self.max_ns: int | None = None
        self.hist = np.zeros(DELAY_HIST_MAX_NS // DELAY_BIN_NS, dtype=np.int64)
        self.overflow: list[int] = []
        self.negative = 0
        self._max_seq = -1
        self.t_last = 0

    def sent(self, seq: int, t_ns: int) -> None:
        """A message ``seq`` entered the channel at ``t_ns``."""
        self.n_sent += 1
        self.pending[seq] = t_ns
        self._pending_order.append((t_ns, seq))
        self.t_last = max(self.t_last, t_ns)
        self._expire()

    def delivered(self, seq: int, t_ns: int) -> int | None:
        """A copy of ``seq`` left the channel at ``t_ns``; returns its delay [ns] or None."""
        self.n_delivered += 1
        self.t_last = max(self.t_last, t_ns)
        if seq in self.recent:
            self.duplicates += 1
            return None
        t0 = self.pending.pop(seq, None)
        if t0 is None:
            self.unmatched += 1
            return None
        self.recent[seq] = t_ns
        self._recent_order.append((t_ns, seq))
        if seq < self._max_seq:
            self.reordered += 1
        else:
            self._max_seq = seq
        d = t_ns - t0
        self._add(d)
        return d

    def _add(self, d: int) -> None:
        self.count += 1
        self.sum_ns += d
        self.sumsq_ns += d * d
        self.min_ns = d if self.min_ns is None else min(self.min_ns, d)
        self.max_ns = d if self.max_ns is None else max(self.max_ns, d)
        if d < 0:
            self.negative += 1
            self.overflow.append(d)
        elif d < DELAY_HIST_MAX_NS:
            self.hist[d // DELAY_BIN_NS] += 1
        else:
            self.overflow.append(d)

    def _expire(self) -> None:
        limit = self.t_last - self.horizon_ns
        po = self._pending_order
        while po and po[0][0] < limit:
            t, seq = po.popleft()
            if self.pending.get(seq) == t:
                del self.pending[seq]
                self.lost += 1
        ro = self._recent_order
        while ro and ro[0][0] < limit:
            t, seq = ro.popleft()
            if self.recent.get(seq) == t:
                del self.recent[seq]

    def percentile_ns(self, p: float) -> float:
        """Percentile ``p`` [%] of the delays, interpolated inside a histogram bin [ns]."""
        if self.count == 0:
            return math.nan
        rank = p / 100.0 * (self.count - 1)
        low = sorted(d for d in self.overflow if d < 0)
        high = sorted(d for d in self.overflow if d >= DELAY_HIST_MAX_NS)
        if rank < len(low):
            return float(low[int(rank)])
        r = rank - len(low)
        cum = np.cumsum(self.hist)
        inside = int(cum[-1])
        if r >= inside:
            k = int(r - inside)
            return float(high[min(k, len(high) - 1)])
        b = int(np.searchsorted(cum, r, side="right"))
        before = int(cum[b - 1]) if b else 0
        frac = (r - before + 0.5) / self.hist[b]
        return float(b * DELAY_BIN_NS + min(frac, 1.0) * DELAY_BIN_NS)

    def stats(self, in_flight_ns: int | None = None) -> dict[str, Any]:
        """Mean, std, min, max, percentiles [s]; loss, duplicates, reordering.

        Args:
            in_flight_ns: Undelivered messages sent within this time before the end of
                the log are "in flight" rather than lost (default: the largest delay seen).
        """
        window = self.max_ns if in_flight_ns is None else in_flight_ns
        window = window if window is not None else self.horizon_ns
        lost, in_flight = self.lost, 0
        for t in self.pending.values():
            if t >= self.t_last - window:
                in_flight += 1
            else:
                lost += 1
        out: dict[str, Any] = {
            "sent": self.n_sent,
            "delivered": self.n_delivered,
            "count": self.count,
            "lost": lost,
            "in_flight_at_end": in_flight,
            "loss_fraction": lost / (self.count + lost) if self.count + lost else None,
            "duplicates": self.duplicates,
            "reordered": self.reordered,
            "reordered_fraction": self.reordered / self.count if self.count else None,
            "unmatched": self.unmatched,
        }
        if self.count:
            mean = self.sum_ns / self.count
            var = max(self.sumsq_ns / self.count - mean * mean, 0.0)
            out.update(
                mean_s=mean / NS_PER_S,
                std_s=math.sqrt(var) / NS_PER_S,
                min_s=self.min_ns / NS_PER_S,
                max_s=self.max_ns / NS_PER_S,
                percentiles_s={f"p{p:g}": self.percentile_ns(p) / NS_PER_S for p in PERCENTILES},
                percentile_resolution_s=DELAY_BIN_NS / NS_PER_S,
            )
        return out

    def histogram(self) -> tuple[np.ndarray, np.ndarray]:
        """Non-empty range of the histogram: ``(bin_left_edges_s, counts)``."""
        nz = np.nonzero(self.hist)[0]
        if nz.size == 0:
            return np.zeros(0), np.zeros(0, dtype=np.int64)
        lo, hi = int(nz[0]), int(nz[-1]) + 1
        return np.arange(lo, hi) * (DELAY_BIN_NS / NS_PER_S), self.hist[lo:hi].copy()


def profile_moments(profile_desc: Mapping[str, Any] | None) -> dict[str, Any]:
    """Configured mean/std of a profile description (``common.channel.spec.describe``)."""
    if not profile_desc:
        return {}
    try:
        prof = profile_from_dict(profile_desc)
    except Exception:  # foreign or newer description: show the spec only
        return {"spec": profile_desc.get("spec")}
    if isinstance(prof, Scenario):
        phases = []
        for p in prof.phases:
            mean, std = delay_moments(p.profile.delay)
            phases.append({"at_s": p.at_s, "mean_s": mean, "std_s": std})
        return {"spec": profile_desc.get("spec"), "phases": phases}
    mean, std = delay_moments(prof.delay)
    return {"spec": profile_desc.get("spec"), "mean_s": mean, "std_s": std}


class PhaseSplit:
    """The relay's delays of one direction, split by scenario phase.

    Feed the phase starts (:meth:`phase`, from the relay's phase records or, for a
    simulator log, from the scenario and its first message) and the relay records
    (:meth:`add`) in log-time order: a message belongs to the phase its arrival time at
    the relay falls in (a phase starts before any of its messages is released).
    """

    def __init__(self) -> None:
        self._starts: list[int] = []
        self._phases: list[dict[str, Any]] = []
        self._realized: list[array] = []
        self._drawn: list[array] = []

    def phase(self, t_ns: int, index: int, at_s: float, spec: str) -> None:
        """Phase ``index`` (from 0, starting at ``at_s`` on the scenario clock) from ``t_ns``."""
        self._starts.append(t_ns)
        self._phases.append({"phase": index, "at_s": at_s, "spec": spec, "t_start_ns": t_ns})
        self._realized.append(array("q"))
        self._drawn.append(array("q"))

    def add(self, t_in_ns: int, realized_ns: int, drawn_ns: int) -> None:
        """One released message: arrival at the relay, realized and drawn delay [ns]."""
        i = bisect.bisect_right(self._starts, t_in_ns) - 1
        if i >= 0:
            self._realized[i].append(realized_ns)
            self._drawn[i].append(drawn_ns)

    def stats(self) -> list[dict[str, Any]]:
        """Per phase entered: its index, start, spec and realized/drawn delay statistics."""
        out = []
        for info, realized, drawn in zip(self._phases, self._realized, self._drawn, strict=True):
            entry = dict(info, released=len(realized))
            for name, values in (("realized", realized), ("drawn", drawn)):
                a = np.asarray(values, dtype=np.int64)
                entry[name] = delay_stats(a)
                if a.size:
                    entry[name].update(min_s=int(a.min()) / NS_PER_S, max_s=int(a.max()) / NS_PER_S)
            out.append(entry)
        return out


# --------------------------------------------------------------------------- traces

#: Marker of a message that was never delivered in a delay trace.
LOST = -1


@dataclass(frozen=True)
class DelayTrace:
    """Per-message one-way delays of one direction, in the simulator's message order.

    Attributes:
        delays_ns: Delay of message ``k`` (sent at period ``k``) [ns]; :data:`LOST` if
            it never arrived (lost, or still in flight when the run ended).
        dt_ns: Loop period [ns].
        source: How it was obtained (``sim-log``, ``stations``).
    """

    delays_ns: np.ndarray
    dt_ns: int
    source: str

    @property
    def lost(self) -> int:
        """Messages never delivered."""
        return int(np.sum(self.delays_ns < 0))


def sim_delay_trace(
    sent: Iterable[tuple[int, int]], delivered: Iterable[tuple[int, int]], n: int, dt_ns: int
) -> DelayTrace:  # noqa: E501
    """Delays of a simulator log: first delivery time minus send time, by seq.

    Args:
        sent: ``(seq, t_ns)`` of sent records.
        delivered: ``(seq, t_ns)`` of delivered records.
        n: Messages (periods) of the run.
        dt_ns: Period [ns].
    """
    t_sent = np.full(n, -1, dtype=np.int64)
    for seq, t in sent:
        if 0 <= seq < n:
            t_sent[seq] = t
    out = np.full(n, LOST, dtype=np.int64)
    for seq, t in delivered:
        if 0 <= seq < n and out[seq] == LOST and t_sent[seq] >= 0:
            out[seq] = t - t_sent[seq]
    return DelayTrace(out, dt_ns, "sim-log")


def station_delay_trace(
    *,
    sender_ticks_ns: np.ndarray,
    sender_seq: np.ndarray,
    receiver_ticks_ns: np.ndarray,
    arrivals: Iterable[tuple[int, int]],
    master_t0_ns: int,
    dt_ns: int,
    n: int,
    receiver_is_master: bool,
) -> DelayTrace:
    """Per-message delays of a networked run, quantized to the simulator's period grid.

    The simulator runs both stations on one grid ``k * dt`` (slave first, then master, in
    a period). A station tick at nominal time ``s`` belongs to simulator period
    ``ceil((s - master_t0) / dt)``. A message is consumed at the receiver's first tick
    at or after its arrival. Its simulator delay is (consuming period - sending period)
    ``* dt``, so the re-run consumes every message in the period the real run did.

    Args:
        sender_ticks_ns: Nominal tick time of each sent message (sender clock) [ns].
        sender_seq: Seq of each sent message.
        receiver_ticks_ns: Receiver's actual tick times, increasing [ns].
        arrivals: ``(seq, arrival_ns)`` at the receiver.
        master_t0_ns: Nominal time of the master's first tick [ns].
        dt_ns: Period [ns].
        n: Messages of the re-run (simulator periods).
        receiver_is_master: Feedback (slave to master) if True.

    Returns:
        The trace indexed by simulator period of the sender.
    """
    send_period = np.ceil((np.asarray(sender_ticks_ns) - master_t0_ns) / dt_ns).astype(np.int64)
    seq_to_period = dict(zip(np.asarray(sender_seq).tolist(), send_period.tolist(), strict=True))
    ticks = np.asarray(receiver_ticks_ns, dtype=np.int64)
    out = np.full(n, LOST, dtype=np.int64)
    for seq, t_arr in arrivals:
        k_send = seq_to_period.get(seq)
        if k_send is None or not 0 <= k_send < n or out[k_send] != LOST:
            continue
        i = int(np.searchsorted(ticks, t_arr, side="left"))
        if i >= len(ticks):
            continue
        k_recv = math.ceil((int(ticks[i]) - master_t0_ns) / dt_ns)
        # In a period the slave runs before the master: feedback may be consumed in the
        # period it was sent, a command at the earliest in the next one.
        k_recv = max(k_recv, k_send) if receiver_is_master else max(k_recv, k_send + 1)
        out[k_send] = (k_recv - k_send) * dt_ns
    return DelayTrace(out, dt_ns, "stations")


def trace_profile(trace: DelayTrace, bound_s: float | None = None) -> ChannelProfile:
    """A profile that replays ``trace`` message by message in ``common.sim.run``.

    A ``common.channel.models.ReplayDelay``: message ``n`` gets its recorded delay, lost messages
    (-1) are lost again, and the delay bound (which tunes the controllers) is the recorded
    run's.

    Args:
        trace: Per-message delays.
        bound_s: Delay bound of the recorded profile [s]; default the largest delay.
    """
    d = trace.delays_ns
    known = d[d >= 0]
    biggest = float(known.max()) / NS_PER_S if known.size else 0.0
    bound = max(bound_s if bound_s is not None else biggest, biggest)
    return ChannelProfile(delay=ReplayDelay(tuple(int(x) for x in d), bound))


def trace_table_profile(trace: DelayTrace, bound_s: float | None = None) -> ChannelProfile:
    """The same replay as a ``TraceDelay`` (rows of a ``t_s,delay_s`` CSV file).

    One row per period, ``hold``, ``once``: the simulator sends message ``k`` at exactly
    ``k * dt``, evaluates the trace at ``(k * dt_ns) / 1e9`` and ``bisect`` finds row ``k``
    (the row times are computed the same way), so each message gets its own recorded
    delay. A CSV cannot say "lost": lost messages get the delay bound (they arrive after
    the run ends if the bound exceeds the remaining time; otherwise late: see
    ``lost_replayed_late``). An extra row one period after the end carries ``bound_s`` so
    ``delay_upper_bound_s`` equals the recorded run's.
    """
    d = trace.delays_ns
    known = d[d >= 0]
    biggest = float(known.max()) / NS_PER_S if known.size else 0.0
    bound = max(bound_s if bound_s is not None else biggest, biggest)
    n = len(d)
    times = tuple((k * trace.dt_ns) / NS_PER_S for k in range(n + 1))
    delays = tuple(float(x) / NS_PER_S if x >= 0 else bound for x in d) + (bound,)
    return ChannelProfile(
        delay=TraceDelay(times, delays, "hold", "once", f"<recorded {trace.source}>"),
        min_delay_s=0.0,
    )


def lost_replayed_late(trace: DelayTrace, bound_s: float) -> int:
    """Lost messages that a ``TraceDelay`` replay would still deliver inside the run."""
    d = trace.delays_ns
    n = len(d)
    k = np.nonzero(d < 0)[0]
    end_ns = n * trace.dt_ns
    return int(np.sum(k * trace.dt_ns + round(bound_s * NS_PER_S) < end_ns))


def trace_csv(trace: DelayTrace, bound_s: float | None = None) -> str:
    """The trace as ``t_s,delay_s`` CSV for ``teleop-sim --delay trace:FILE.csv,hold,once``.

    Same rows as :func:`trace_table_profile` (``repr`` floats round-trip).
    """
    model = trace_table_profile(trace, bound_s).delay
    rows = zip(model.times_s, model.delays_s, strict=True)
    return "t_s,delay_s\n" + "".join(f"{float(t)!r},{float(v)!r}\n" for t, v in rows)


def compare_outputs(a: Mapping[str, np.ndarray], b: Mapping[str, np.ndarray]) -> dict[str, Any]:
    """Max and RMS absolute difference of equally named arrays (common length)."""
    out: dict[str, Any] = {}
    for key in a:
        if key not in b:
            continue
        x, y = np.asarray(a[key], dtype=float), np.asarray(b[key], dtype=float)
        n = min(len(x), len(y))
        diff = np.abs(x[:n] - y[:n])
        fin = np.isfinite(diff)
        out[key] = {
            "n": n,
            "max_abs": float(diff[fin].max()) if fin.any() else None,
            "rms": float(np.sqrt(np.mean(diff[fin] ** 2))) if fin.any() else None,
            "bitwise_equal": bool(n > 0 and np.array_equal(x[:n], y[:n], equal_nan=True)),
        }
    return out


class LoopAccumulator:
    """Loop timing of a state stream (stamps and lateness), bounded memory.

    Period error ``|stamp_k - stamp_{k-1} - period|`` and lateness go to 1 µs histograms
    (up to 0.1 s; larger values are kept exactly), so percentiles have 1 µs resolution.
    """

    BIN_NS = 1_000
    MAX_NS = NS_PER_S // 10

    def __init__(self, period_ns: int, tolerance_ns: int = 500_000) -> None:
        """Create an empty accumulator for a loop of period ``period_ns`` [ns].

        Args:
            period_ns: Nominal period. [ns]
            tolerance_ns: A period within this of nominal is "within tolerance". [ns]
        """
        self.period_ns = period_ns
        self.tolerance_ns = tolerance_ns
        self.within = 0
        self.n = 0
        self.last: int | None = None
        self.sum_dt = 0
        self.sumsq_dt = 0
        self.overruns = 0
        self.err = np.zeros(self.MAX_NS // self.BIN_NS, dtype=np.int64)
        self.late = np.zeros(self.MAX_NS // self.BIN_NS, dtype=np.int64)
        self.err_big: list[int] = []
        self.late_big: list[int] = []
        self.err_max = 0
        self.late_max = 0

    def add(self, stamp_ns: int, late_ns: int) -> None:
        """One loop period."""
        self.n += 1
        late_ns = max(late_ns, 0)
        self.late_max = max(self.late_max, late_ns)
        if late_ns < self.MAX_NS:
            self.late[late_ns // self.BIN_NS] += 1
        else:
            self.late_big.append(late_ns)
        if self.last is not None:
            dt = stamp_ns - self.last
            self.sum_dt += dt
            self.sumsq_dt += dt * dt
            if dt > 2 * self.period_ns:
                self.overruns += 1
            e = abs(dt - self.period_ns)
            if e <= self.tolerance_ns:
                self.within += 1
            self.err_max = max(self.err_max, e)
            if e < self.MAX_NS:
                self.err[e // self.BIN_NS] += 1
            else:
                self.err_big.append(e)
        self.last = stamp_ns

    def _pct(self, hist: np.ndarray, big: list[int], p: float) -> float:
        total = int(hist.sum()) + len(big)
        if total == 0:
            return math.nan
        rank = p / 100.0 * total
        cum = np.cumsum(hist)
        b = int(np.searchsorted(cum, rank, side="left"))
        if b < len(hist):
            return (b + 1) * self.BIN_NS / NS_PER_S  # upper edge: a bound, not an estimate
        big = sorted(big)
        return big[min(int(rank - cum[-1]), len(big) - 1)] / NS_PER_S

    def stats(self) -> dict[str, Any]:
        """Period mean/std, period-error p50/p99/max, lateness p50/p99/max [s], overruns."""
        out: dict[str, Any] = {"periods": self.n, "period_ns": self.period_ns}
        m = self.n - 1
        if m >= 1:
            mean = self.sum_dt / m
            out.update(
                period_mean_s=mean / NS_PER_S,
                period_std_s=math.sqrt(max(self.sumsq_dt / m - mean * mean, 0.0)) / NS_PER_S,
                period_error_p50_s=self._pct(self.err, self.err_big, 50),
                period_error_p99_s=self._pct(self.err, self.err_big, 99),
                period_error_max_s=self.err_max / NS_PER_S,
                within_tolerance_fraction=self.within / m,
                tolerance_s=self.tolerance_ns / NS_PER_S,
                overruns=self.overruns,
            )
        if self.n:
            out.update(
                late_p50_s=self._pct(self.late, self.late_big, 50),
                late_p99_s=self._pct(self.late, self.late_big, 99),
                late_max_s=self.late_max / NS_PER_S,
                resolution_s=self.BIN_NS / NS_PER_S,
            )
        return out
