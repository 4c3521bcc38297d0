"""Receiver playout: when each arriving message is handed to the station's law.

Both stations run one :class:`PlayoutBuffer` for the stream they receive (the slave for
commands, the master for feedback), in the simulator and through the relay alike.
"""

from __future__ import annotations

from heapq import heappop, heappush
from typing import Any

import cython

from common.records import Int

# Rejection reason of a received payload that does not decode.
MALFORMED = "malformed"


def count_reason(reasons: tuple, reason: str) -> tuple:
    """``reasons`` ((reason, count), first-seen order) with one more ``reason``."""
    out = list(reasons)
    for i, (r, n) in enumerate(out):
        if r == reason:
            out[i] = (r, n + 1)
            return tuple(out)
    return (*out, (reason, 1))


@cython.cclass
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

    A small mutable object like :class:`common.channel.models.DelayLine`, owned by the
    station state that holds it.
    """

    period_ns: Int
    jitter_buffer_ns: Int
    base_ns: Int | None
    late: Int  # messages that arrived after their release time
    reanchors: Int  # timeline changes after the first arrival
    _heap: list
    _pushed: Int  # items pushed so far: orders equal seqs (the items are not comparable)

    def __init__(self, period_ns: int, jitter_buffer_ns: int) -> None:
        self.period_ns = int(period_ns)
        self.jitter_buffer_ns = int(jitter_buffer_ns)
        self.base_ns = None
        self.late = 0
        self.reanchors = 0
        self._heap = []
        self._pushed = 0

    def reset(self) -> None:
        """Forget the timeline (a new sender epoch)."""
        self.base_ns = None
        self._heap.clear()

    @cython.ccall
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
        heappush(self._heap, (seq, self._pushed, item))
        self._pushed += 1

    @cython.ccall
    def pop_due(self, t_ns: Int) -> Any:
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
