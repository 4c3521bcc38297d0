"""The paced real-time loop and the process set-up around it (timer slack, SCHED_FIFO, signals).

* :class:`DeadlineLoop`: absolute-deadline period on ``time.monotonic_ns()``; sleeps to
  the deadline with 1 ns timer slack (``prctl(PR_SET_TIMERSLACK, 1)``), records every
  period's error in a preallocated array and reports once at exit.
* :func:`set_realtime`, :func:`set_realtime_threads`: SCHED_FIFO for the loop thread and
  the threads it waits on for the GIL.
* :func:`install_shutdown_signals`: SIGTERM takes SIGINT's path, so logs are finalized.
* :class:`Reporter`: the loop hands rare human messages (a first rejection) to this
  thread, so nothing is printed from the 1 kHz loop itself.
"""

from __future__ import annotations

import array
import ctypes
import os
import queue
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterable
from types import FrameType
from typing import Any

import numpy as np

from common.units import NS_PER_S

# A period whose length differs from nominal by more than this is "outside tolerance". [ns]
TOLERANCE_NS = 500_000
# Late by more than this: give up catching up and restart the schedule from now. [ns]
# Shorter stalls are caught up (periods run back to back) so that every station keeps
# one period per nominal tick: the playouts schedule by seq * period, and a skipped
# stretch of time would time-warp the peer's stream.
RESCHEDULE_NS = 2_000_000_000
# GIL switch interval while a loop runs: a waking loop waits at most this long for the GIL
# held by the recorder or a zenoh callback thread (CPython's default is 5 ms). [s]
GIL_SWITCH_S = 0.0001
_PR_SET_TIMERSLACK = 29


def set_timer_slack_ns(slack_ns: int = 1) -> bool:
    """Set the calling thread's timer slack (Linux ``prctl``); no-op elsewhere.

    Args:
        slack_ns: Slack [ns]; the kernel default is 50 000 ns.

    Returns:
        Whether the call succeeded.
    """
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        return libc.prctl(_PR_SET_TIMERSLACK, ctypes.c_ulong(slack_ns), 0, 0, 0) == 0
    except (OSError, AttributeError):
        return False


def set_realtime(priority: int) -> str:
    """Put the calling thread under SCHED_FIFO ``priority`` (0: leave it); '' or why not."""
    if priority <= 0:
        return ""
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except (OSError, AttributeError, ValueError) as exc:
        return f"cannot use SCHED_FIFO {priority}: {exc}"
    return ""


def set_realtime_threads(priority: int, skip: Iterable[str] = ()) -> str:
    """SCHED_FIFO ``priority`` for every other Python thread of the process; '' or why not.

    The loop thread waits for the GIL whenever a zenoh callback thread, the recorder or
    the sender holds it. If that holder runs at normal priority, any busy process on the
    host can preempt it while it holds the GIL, and the real-time loop waits a whole
    scheduler slice (priority inversion: 96 % of periods within +-0.5 ms under the flood
    test instead of >= 99 %). Call after the subscribers (and their threads) exist.

    Args:
        priority: SCHED_FIFO priority; 0 leaves the threads alone.
        skip: Names of threads to leave alone (e.g. one with a priority of its own).
    """
    if priority <= 0:
        return ""
    me = threading.get_ident()
    skipped = set(skip)
    for t in threading.enumerate():
        if t.ident == me or t.native_id is None or t.name in skipped:
            continue
        try:
            os.sched_setscheduler(t.native_id, os.SCHED_FIFO, os.sched_param(priority))
        except (OSError, AttributeError, ValueError) as exc:
            return f"cannot use SCHED_FIFO {priority} for thread {t.name}: {exc}"
    return ""


class Reporter:
    """A thread printing rare messages handed over by a real-time loop (never blocks it)."""

    def __init__(self, prefix: str) -> None:
        self._prefix = prefix
        self._queue: queue.SimpleQueue[str | None] = queue.SimpleQueue()
        self._thread = threading.Thread(target=self._run, name="reporter", daemon=True)
        self._thread.start()

    def say(self, message: str) -> None:
        """Enqueue one line for stderr."""
        self._queue.put(message)

    def close(self) -> None:
        """Print the backlog and stop."""
        self._queue.put(None)
        self._thread.join(timeout=2.0)

    def _run(self) -> None:
        while True:
            msg = self._queue.get()
            if msg is None:
                return
            print(f"{self._prefix}: {msg}", file=sys.stderr, flush=True)


class DeadlineLoop:
    """Fixed-rate loop on absolute deadlines of ``time.monotonic_ns()``.

    Period k starts at ``t0 + k * period`` (sleeping with 1 ns timer slack); a late period
    starts at once, and the schedule catches up unless it is more than
    :data:`RESCHEDULE_NS` behind, then it restarts from now (counted).

    Args:
        period_ns: Nominal period. [ns]
        capacity: Periods whose error is stored for the summary (later ones only counted).
    """

    def __init__(self, period_ns: int, capacity: int = 4_000_000) -> None:
        self.period_ns = int(period_ns)
        self.timer_slack_ok = set_timer_slack_ns(1)
        self._errors = array.array("q", bytes(8 * capacity))
        self._late = array.array("q", bytes(8 * capacity))
        self._capacity = capacity
        self.n = 0  # periods started
        self.reschedules = 0
        self._deadline = 0
        self._prev = 0

    def start(self) -> int:
        """Start the schedule now; returns the first period's start time. [ns]"""
        now = time.monotonic_ns()
        self._deadline = now + self.period_ns
        self._prev = now
        self.n = 1
        return now

    def wait(self) -> tuple[int, int]:
        """Sleep to the next deadline.

        Returns:
            (start time of the new period [ns], its lateness after the deadline [ns]).
        """
        d = self._deadline
        now = time.monotonic_ns()
        if d > now:
            time.sleep((d - now) * 1e-9)
            now = time.monotonic_ns()
        late = now - d
        i = self.n - 1
        if i < self._capacity:
            self._errors[i] = now - self._prev - self.period_ns
            self._late[i] = late
        self.n += 1
        self._prev = now
        if late > RESCHEDULE_NS:
            self.reschedules += 1
            self._deadline = now + self.period_ns
        else:
            self._deadline = d + self.period_ns
        return now, late

    def summary(self) -> dict[str, Any]:
        """Period error figures: ``periods``, ``p50/p99/max_abs_error_s``, ``within_fraction``."""
        m = max(0, min(self.n - 1, self._capacity))  # n is 0 before start()
        err = np.frombuffer(self._errors, dtype=np.int64, count=m)
        late = np.frombuffer(self._late, dtype=np.int64, count=m)
        if m == 0:
            return {"periods": self.n, "intervals": 0}
        a = np.abs(err)
        return {
            "periods": self.n,
            "intervals": int(m),
            "period_s": self.period_ns / NS_PER_S,
            "p50_abs_error_s": float(np.percentile(a, 50)) / NS_PER_S,
            "p99_abs_error_s": float(np.percentile(a, 99)) / NS_PER_S,
            "max_abs_error_s": float(a.max()) / NS_PER_S,
            "within_tolerance_fraction": float(np.mean(a <= TOLERANCE_NS)),
            "tolerance_s": TOLERANCE_NS / NS_PER_S,
            "late_p99_s": float(np.percentile(late, 99)) / NS_PER_S,
            "reschedules": self.reschedules,
            "timer_slack_1ns": self.timer_slack_ok,
        }


def install_shutdown_signals(
    callback: Callable[[], object] | None = None,
    signals: Iterable[signal.Signals] = (signal.SIGINT, signal.SIGTERM),
) -> Callable[[], None]:
    """Route SIGTERM along the same path as SIGINT so ``finally: rec.close()`` runs.

    Python's default SIGTERM ends the process without running ``finally`` blocks, so
    the MCAP file loses its summary (docs/logs.md, what a kill loses). With this
    handler the first signal calls ``callback`` (e.g. ``stop_event.set``: the loop ends
    at its next check, the cleanest exit) or, without a callback, raises
    ``KeyboardInterrupt`` in the main thread. A second signal always raises
    ``KeyboardInterrupt``, so a stuck loop can still be stopped.

    Must be called from the main thread.

    Args:
        callback: Called with no arguments on the first signal; ``None`` raises
            ``KeyboardInterrupt`` instead.
        signals: Signals to handle.

    Returns:
        A function restoring the previous handlers (for tests calling ``main()``).
    """
    received = [0]

    def handler(signum: int, frame: FrameType | None) -> None:
        received[0] += 1
        if callback is None or received[0] > 1:
            raise KeyboardInterrupt(signal.Signals(signum).name)
        callback()

    previous = {s: signal.signal(s, handler) for s in signals}

    def restore() -> None:
        for s, h in previous.items():
            signal.signal(s, h)

    return restore


def timing_line(name: str, s: dict[str, Any]) -> str:
    """One human-readable timing summary line."""
    if not s.get("intervals"):
        return f"{name} timing: {s.get('periods', 0)} periods (too few for statistics)"
    return (
        f"{name} timing: {s['periods']} periods, period error |e| p50 "
        f"{s['p50_abs_error_s'] * 1e6:.0f} us, p99 {s['p99_abs_error_s'] * 1e6:.0f} us, "
        f"max {s['max_abs_error_s'] * 1e6:.0f} us, within +-0.5 ms "
        f"{100 * s['within_tolerance_fraction']:.2f} %, reschedules {s['reschedules']}"
    )
