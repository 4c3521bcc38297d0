r"""Receiver playout: which message (or blend of two) each station applies in each period.

Both stations run one :class:`Playout` for the stream they receive (the slave for commands,
the master for feedback), in the simulator and through the relay alike. The predictor
observer of the paper, the Smith-style correction and the CDOB all assume that the delay
they compensate is the delay the messages actually see, constant between changes
(section IV). A time-varying network delay time-warps the stream: applied on arrival,
messages are skipped and repeated and the slave integrates a torque history the master's
predictor never assumed. The playout turns the network's delay into a smoothly varying
playout delay instead (``docs/playout.md``):

* **Timeline without clock sync.** The *relative transit* of message ``seq`` received at
  local time ``t`` is ``d = t - seq * P`` (``P`` the sender's period); it is the one-way
  delay plus the unknown, constant offset between the hosts' clocks. The playout
  releases position ``s`` at local time ``D + s * P``: ``D`` is the *playout offset*, and
  ``D - d`` is the time a message waits beyond its arrival (its added delay).
* **Start.** The first message starts the statistics. The first messages to arrive are the
  fast ones, so the playout waits at least ``prime``, for at least ``prime`` worth of
  messages (not just the fast tail) and at least 1.5 times the range of transits seen so
  far (until the spread no longer grows with the wait), then starts at
  its target (nothing has been played, so the offset may jump); messages already older
  than its first position are skipped.
* **Target from measured statistics.** ``D* = quantile_q(d over the last window) +
  margin``, capped at ``min(d over the window) + max_added``: a late fraction of about
  ``1 - q`` and no more waiting than that.
* **Smooth changes.** ``D`` moves toward ``D*`` by at most ``max_rate * P`` per period:
  the playout position advances by ``1 ± max_rate`` messages per period (time-stretching,
  no wholesale skipping or repeating), and the station applies the linear blend of the two
  messages around the fractional position. A step of the target by ``Δ`` takes
  ``Δ / max_rate`` to complete.
* **Single late or lost messages** do not move the target (one sample of a window): the
  playout blends over the missing message (counted *interpolated*; the seq passed without
  having arrived is *skipped*) and drops it if it arrives after its place was passed
  (rejected as ``not-newer``, counted late). A late message enters the statistics only
  if it is at most the headroom (spread plus margin) late: the jitter's tail counts, a
  replayed old message does not inflate the delay.
* **Gaps.** When nothing at or beyond the playout position has arrived (the delay jumped
  up by more than the headroom, or the sender stopped), the playout holds its last
  position (*repeated* periods, the hold time): the station keeps applying the last
  message until its watchdog takes over. When messages resume after a gap of at least
  ``reanchor_gap``, the playout *re-anchors* once: it continues from the first message
  after the gap (none is skipped) with the headroom it had before (quantile minus median
  of the window, plus the margin), so the new delay level starts with the usual late
  fraction instead of a ratchet of small holds. Downward changes are never re-anchored:
  the target follows once the window has forgotten the old level, and ``D`` descends at
  ``max_rate``.

Limits: a quantile over a window of ``window`` messages reacts to a sustained increase of
the delay within ``(1 - q) * window`` messages, and to a decrease within ``q * window``
(then ``Δ / max_rate``); a clock-rate difference between the hosts appears as a slow drift
of ``d`` that the window tracks; delays above ``max_added`` beyond the fastest message of
the window are capped (the excess is held, not waited for).

``adaptive=False`` is the plain "newest message on arrival" policy (no playout delay, no
blending), for comparison.

A small mutable object like :class:`common.channel.models.DelayLine`, owned by the station
state that holds it.
"""

from __future__ import annotations

import math
from bisect import bisect_left, insort
from collections import deque
from typing import Any

import cython

from common.messages import PlayoutState
from common.records import Int

# Rejection reason of a received payload that does not decode.
MALFORMED = "malformed"
# Rejection reasons of the playout: the message's place was already passed (late, or
# replayed), or the same seq is already held ...
NOT_NEWER = "not-newer"
DUPLICATE = "duplicate"
# ... or its seq does not fit its arrival time: its relative transit is farther than
# max_added from the window's median (a forged or foreign seq; it would move the timeline).
IMPLAUSIBLE = "implausible-seq"
# A period that starts later than this is the receiver's own stall (its loop catches up):
# a hold in it is not a gap (Playout.forgive). [ns]
OWN_STALL_NS = 2_000_000
# The first release waits at least this many times the transit spread seen so far. [-]
PRIME_SPREADS = 1.5


def count_reason(reasons: tuple, reason: str) -> tuple:
    """``reasons`` ((reason, count), first-seen order) with one more ``reason``."""
    out = list(reasons)
    for i, (r, n) in enumerate(out):
        if r == reason:
            out[i] = (r, n + 1)
            return tuple(out)
    return (*out, (reason, 1))


@cython.dataclasses.dataclass
class PlayoutParams:
    """Constants of a :class:`Playout` (``[receiver]`` of the configuration)."""

    period_ns: Int  # the sender's period P [ns]
    adaptive: bool  # False: newest message on arrival
    quantile: float  # q of the target [-]
    window: Int  # messages in the transit statistics [-]
    margin_ns: Int  # added to the quantile [ns]
    max_rate: float  # |dD/dt| limit, the time-stretch rate [-]
    deadband_ns: Int  # the offset moves once the target is this far away ... [ns]
    deadband_spread: float  # ... or this fraction of the window's spread, if more [-]
    max_added_ns: Int  # cap of the target above the window's fastest message [ns]
    reanchor_gap_ns: Int  # a gap at least this long ends with a re-anchor [ns]
    bridge: Int  # a blend bridges at most this many missing messages [-]
    prime_ns: Int  # statistics gathered before the first release [ns]
    # messages in the transit statistics once head-of-line blocking was seen: an ordered
    # transport's stalls are rarer than ``window``, and a window that holds one stall at a
    # time moves the target up and down with each (time-stretching the stream) [-]
    in_order_window: Int


@cython.cclass
class Playout:
    """Adaptive receiver playout (see the module docstring); one per received stream.

    Call :meth:`push` for every message that passed the station's checks, in arrival
    order, then :meth:`advance` once per period. After an advance, :attr:`lower` and
    :attr:`upper` are the messages around :attr:`position` and :attr:`frac` the weight of
    ``upper`` in the blend (0: ``lower`` itself).
    """

    params: PlayoutParams
    started: bool  # a message arrived on this timeline
    primed: bool  # the timeline exists (after prime_ns of statistics)
    first_ns: Int  # arrival of the timeline's first message [ns]
    offset_ns: float  # D [ns]
    target_ns: float  # D* of the last advance [ns]
    position: float  # s of the current output
    lower_seq: Int  # seq of lower (-1: nothing applied yet)
    lower: Any
    upper: Any
    frac: float
    newest: Int  # highest seq pushed since the timeline started
    scan: Int  # next seq the position will pass
    gap_ns: Int  # duration of the current hold [ns]
    headroom_ns: float  # quantile minus median plus margin when the hold began [ns]
    hold_offset_ns: float  # the offset when the hold began [ns]
    hole: bool  # the hold is a hole: the messages after it wait at their places
    moving: bool  # the offset is on its way to the target
    _items: dict  # seq -> (message, arrival time [ns])
    _fifo: Any  # relative transits in arrival order (deque)
    _sorted: list  # the same, sorted
    _window: Int  # messages kept in them (params.window, or in_order_window after a stall)
    # counters (common.messages.PlayoutState fields)
    received: Int
    late: Int
    duplicate: Int
    released: Int
    skipped: Int
    repeated: Int
    interpolated: Int
    stretched: Int
    reanchors: Int
    implausible: Int
    added_ns_sum: float
    gaps: Int  # holds of at least reanchor_gap (runs of them count once)
    gap_max_ns: Int  # the longest [ns]
    _run_ns: Int  # length of the current run of holds [ns]
    _run_counted: bool
    _implausible_run: Int  # implausible messages in a row

    def __init__(self, params: PlayoutParams) -> None:
        self.params = params
        self.received = self.late = self.duplicate = self.released = 0
        self.skipped = self.repeated = self.interpolated = self.stretched = 0
        self.reanchors = self.implausible = self._implausible_run = 0
        self.gaps = self.gap_max_ns = self._run_ns = 0
        self._run_counted = False
        self.added_ns_sum = 0.0
        self.reset()

    def reset(self) -> None:
        """Forget the timeline and its statistics (a new sender epoch); counters stay."""
        self.started = False
        self.primed = False
        self.first_ns = 0
        self.offset_ns = 0.0
        self.target_ns = 0.0
        self.position = -1.0
        self.lower_seq = -1
        self.lower = None
        self.upper = None
        self.frac = 0.0
        self.newest = -1
        self.scan = 0
        self.gap_ns = 0
        self.headroom_ns = 0.0
        self.hold_offset_ns = 0.0
        self.hole = False
        self.moving = False
        self._items = {}
        self._fifo = deque()
        self._sorted = []
        self._window = self.params.window

    @cython.ccall
    def record(self, stamp_ns: Int, seq: Int, direction: Int) -> PlayoutState:
        """The playout's state and counters as a log record."""
        return PlayoutState(
            stamp_ns, seq, direction, self.position, self.offset_ns, self.target_ns,
            self.received, self.late, self.duplicate, self.released, self.skipped,
            self.repeated, self.interpolated, self.stretched, self.reanchors,
            self.implausible, self.gap_ns, self._spread(), self.added_ns_sum, len(self._items),
            self.gaps, self.gap_max_ns,
        )  # fmt: skip

    @cython.ccall
    def _spread(self) -> float:
        """Quantile minus median of the window: the jitter the offset makes room for."""
        if not self._sorted:
            return 0.0
        return self._rank(self.params.quantile) - self._rank(0.5)

    @cython.ccall
    def push(self, seq: Int, item: Any, t_arrival_ns: Int) -> str:
        """Hold ``item`` (sequence number ``seq``) received at local time ``t_arrival_ns``.

        Returns:
            '' if held, else the rejection reason (``not-newer``: its place was already
            passed; ``duplicate``: that seq is held already; ``implausible-seq``: its seq
            does not fit its arrival time). Half a window of implausible messages in a row
            means the stream itself moved (e.g. a sender whose first message was forged):
            the timeline restarts on them.
        """
        p = self.params
        self.received += 1
        d: float = t_arrival_ns - seq * p.period_ns
        if self.started and abs(d - self._rank(0.5)) > p.max_added_ns:
            self.implausible += 1
            self._implausible_run += 1
            if self._implausible_run < p.window // 2:
                return IMPLAUSIBLE
            self.reset()
        self._implausible_run = 0
        if not self.started:
            self.started = True
            self.first_ns = t_arrival_ns
            self.offset_ns = d + p.margin_ns
            self.target_ns = self.offset_ns
            self.scan = seq
            self.primed = not p.adaptive  # the plain policy needs no statistics
        elif seq < self.scan:
            if self.primed:
                self.late += 1
                # The jitter's tail counts (the target must follow it); a message far
                # later than that is a replay or a stray, and must not inflate the delay.
                if d <= self.offset_ns + self._spread() + p.margin_ns:
                    self._observe(d)
                return NOT_NEWER
            self.scan = seq  # the timeline has not started: an earlier message counts
        if seq in self._items:
            self.duplicate += 1
            return DUPLICATE
        self._observe(d)
        self._items[seq] = (item, t_arrival_ns)
        if seq > self.newest:
            self.newest = seq
        return ""

    @cython.ccall
    def _observe(self, d: float) -> None:
        fifo = self._fifo
        ordered = self._sorted
        fifo.append(d)
        insort(ordered, d)
        while len(fifo) > self._window:
            old = fifo.popleft()
            del ordered[bisect_left(ordered, old)]

    @cython.ccall
    def _rank(self, q: float) -> float:
        ordered = self._sorted
        n: cython.Py_ssize_t = len(ordered)
        i: cython.Py_ssize_t = int(q * (n - 1))
        return ordered[i]

    @cython.ccall
    def advance(self, t_ns: Int) -> bool:
        """Move the playout position to local time ``t_ns``.

        Returns:
            True if there is an output and it changed (a new position); False while
            holding, or before the first message.
        """
        moved: bool = self._advance(t_ns)
        if self.gap_ns > 0:
            # a run of holds (a hole may follow a hole at once) is one gap
            self._run_ns += self.params.period_ns
            if self._run_ns >= self.params.reanchor_gap_ns:
                if not self._run_counted:
                    self.gaps += 1
                    self._run_counted = True
                if self._run_ns > self.gap_max_ns:
                    self.gap_max_ns = self._run_ns
        else:
            self._run_ns = 0
            self._run_counted = False
        return moved

    @cython.ccall
    def _advance(self, t_ns: Int) -> bool:
        if not self.started:
            return False
        p = self.params
        period: float = p.period_ns
        if not p.adaptive:
            return self._newest(t_ns)
        target: float = self._rank(p.quantile) + p.margin_ns
        cap: float = self._rank(0.0) + p.max_added_ns
        if target > cap:
            target = cap
        self.target_ns = target
        if not self.primed:
            # Early arrivals are the fast messages: wait for the slow ones, i.e. until the
            # spread seen so far no longer grows with the time waited.
            waited: float = t_ns - self.first_ns
            seen: float = self._rank(1.0) - self._rank(0.0)
            enough: bool = len(self._sorted) * p.period_ns >= p.prime_ns  # not just a tail
            if waited < p.prime_ns or not enough or waited < PRIME_SPREADS * seen:
                return False
            # Nothing played yet: the timeline starts at its target, no stretching; what is
            # already older than its first position is skipped, not played in a burst.
            self.primed = True
            self.offset_ns = target
            start: Int = math.floor((t_ns - target) / period)
            if start > self.scan:
                for seq in [seq for seq in self._items if seq < start]:
                    del self._items[seq]
                self.skipped += start - self.scan
                self.scan = start
        step: float = target - self.offset_ns
        limit: float = p.max_rate * period
        if not self.moving:
            deadband: float = p.deadband_spread * (self._rank(p.quantile) - self._rank(0.5))
            if deadband < p.deadband_ns:
                deadband = p.deadband_ns
            self.moving = abs(step) > deadband
        if not self.moving:
            step = 0.0
        elif step > limit:
            step = limit
        elif step < -limit:
            step = -limit
        else:
            self.moving = False  # arrives this period
        if step != 0.0:
            self.stretched += 1
        offset: float = self.offset_ns + step
        pos: float = (t_ns - offset) / period
        if self.hole:
            if pos < self._next_held():  # still in the hole: the output waits
                self.offset_ns = offset
                return self._hold()
            self.hole = False
            self.gap_ns = 0
        elif pos > self.newest:  # nothing to play beyond the newest message: hold there
            pos = self.newest if self.newest > self.position else self.position
            if self.gap_ns == 0:  # the statistics still describe the delay before the hold
                self.headroom_ns = self._rank(p.quantile) - self._rank(0.5) + p.margin_ns
                self.hold_offset_ns = self.offset_ns
            offset = t_ns - pos * period
            self.gap_ns += p.period_ns
        elif self.gap_ns > 0 and self._items:  # messages resumed after a hold
            if self.gap_ns >= p.reanchor_gap_ns:
                if self._held_min_transit() <= self.hold_offset_ns:
                    # Some of them are on time on the timeline of before the hold: the
                    # delay did not change, messages were lost or held up behind one
                    # (in-order delivery). Resume that timeline, statistics kept; what
                    # its position has passed is skipped.
                    offset = self.hold_offset_ns
                    pos = (t_ns - offset) / period
                    self.moving = False
                elif self._arrived_together():
                    # All late, but they came together, as an ordered transport releases
                    # what waited behind a late message (head-of-line blocking): the delay
                    # did not change. Play on from the hold (nothing skipped); their
                    # transits are in the statistics, so the target makes room for them,
                    # and from now on the statistics span several such stalls.
                    self._window = p.in_order_window
                else:
                    # Every one of them is late on it: the delay went up. Re-anchor on
                    # the first message after the gap, with the headroom of the delay
                    # before it, and forget the statistics of that delay.
                    self.reanchors += 1
                    offset = self._restart_statistics(t_ns) + self.headroom_ns
                    self.moving = False
                    pos = (t_ns - offset) / period
            self.gap_ns = 0
        self.offset_ns = offset
        if pos < self.position:  # waiting out a re-anchor's headroom
            pos = self.position
        if self.gap_ns == 0 and self._hole_ahead(pos):
            self.hole = True
            self.headroom_ns = self._rank(p.quantile) - self._rank(0.5) + p.margin_ns
            self.hold_offset_ns = offset
            return self._hold()
        return self._move(pos, t_ns)

    @cython.ccall
    def _hold(self) -> bool:
        """A period of a hole's hold: the output stays, the gap grows."""
        self.gap_ns += self.params.period_ns
        self.repeated += 1
        return False

    @cython.ccall
    def _next_held(self) -> float:
        """The lowest seq held beyond the output (inf if none)."""
        seq: Int = self.lower_seq + 1
        while seq <= self.newest:
            if seq in self._items:
                return seq
            seq += 1
        return math.inf

    @cython.ccall
    def forgive(self) -> None:
        """This period's hold is the receiver's own stall, not a gap.

        A station whose loop ran late (its process was stopped, or not scheduled) catches
        its periods up back to back, while its transport hands over what arrived
        meanwhile: a hold then says nothing about the link. The hold does not count
        toward a gap (the playout plays on from it when the messages are there).
        """
        if self.gap_ns >= self.params.period_ns:
            self.gap_ns -= self.params.period_ns
            if self._run_ns >= self.params.period_ns:
                self._run_ns -= self.params.period_ns

    @cython.ccall
    def playable(self) -> bool:
        """Whether the output can move on.

        The next message, or one a blend bridges to, is held: not a lone message between
        two runs of missing ones (the slave stays stopped through it).
        """
        if self.gap_ns > 0:
            return False
        if not self._items or self.scan in self._items:
            return True
        return self._next_held() - self.lower_seq <= self.params.bridge

    @cython.ccall
    def _hole_ahead(self, pos: float) -> bool:
        """Whether ``pos`` lies in a run of missing messages too long to bridge.

        A blend bridges a few missing messages (at most ``bridge``); across a longer run it
        would play a made-up stream, so the output waits at the message before the run
        until the position reaches the one after it (a gap, the offset unchanged).
        """
        if self.lower_seq < 0 or pos <= self.lower_seq or self.scan in self._items:
            return False
        nxt: float = self._next_held()
        return nxt - self.lower_seq > self.params.bridge and pos < nxt

    @cython.ccall
    def _arrived_together(self) -> bool:
        """Whether the messages held now arrived as a burst.

        At least half as many as a gap's worth (``bridge / 2``, two at least: a loop that ran
        late also receives two at once), within half the time their sender took to send
        them.
        """
        if len(self._items) < max(2, self.params.bridge // 2):
            return False
        first_seq: float = math.inf
        last_seq: float = -math.inf
        first_t: float = math.inf
        last_t: float = -math.inf
        for seq in self._items:
            t: float = self._items[seq][1]
            first_seq = min(first_seq, seq)
            last_seq = max(last_seq, seq)
            first_t = min(first_t, t)
            last_t = max(last_t, t)
        return last_t - first_t < 0.5 * (last_seq - first_seq) * self.params.period_ns

    @cython.ccall
    def _held_min_transit(self) -> float:
        """The smallest relative transit of the messages held now [ns]."""
        period: float = self.params.period_ns
        first: float = math.inf
        for seq in self._items:
            d: float = self._items[seq][1] - seq * period
            if d < first:
                first = d
        return first

    @cython.ccall
    def _restart_statistics(self, t_ns: Int) -> float:
        """Keep only the messages held now (those after a gap); their smallest transit."""
        self._fifo.clear()
        del self._sorted[:]
        period: float = self.params.period_ns
        first: float = math.inf
        for seq in sorted(self._items):
            d: float = self._items[seq][1] - seq * period
            self._observe(d)
            if d < first:
                first = d
        return first

    @cython.ccall
    def _move(self, pos: float, t_ns: Int) -> bool:
        """Pass the seqs up to ``pos`` and find the messages around it."""
        items = self._items
        last = math.floor(pos)
        while self.scan <= last:
            entry = items.pop(self.scan, None)
            if entry is None:
                self.skipped += 1
            else:
                self.lower_seq = self.scan
                self.lower = entry[0]
                self.released += 1
                self.added_ns_sum += t_ns - entry[1]
            self.scan += 1
        if self.lower_seq < 0:
            return False
        moved = pos > self.position
        if not moved:
            self.repeated += 1
        self.position = pos
        self.upper = self.lower
        self.frac = 0.0
        if pos > self.lower_seq:
            seq = self.scan
            while seq <= self.newest:
                if seq in items:
                    self.upper = items[seq][0]
                    self.frac = (pos - self.lower_seq) / (seq - self.lower_seq)
                    if seq - self.lower_seq > 1:
                        self.interpolated += 1
                    break
                seq += 1
        return moved

    @cython.ccall
    def _newest(self, t_ns: Int) -> bool:
        """The plain policy: the newest message that arrived, on arrival."""
        if self.newest < self.scan:
            self.repeated += 1
            return False
        while self.scan < self.newest:
            if self.scan in self._items:
                del self._items[self.scan]
            self.scan += 1
        entry = self._items.pop(self.newest)
        self.lower_seq = self.newest
        self.lower = self.upper = entry[0]
        self.frac = 0.0
        self.position = self.newest
        self.released += 1
        self.added_ns_sum += t_ns - entry[1]
        self.scan = self.newest + 1
        return True

    def __len__(self) -> int:
        return len(self._items)
