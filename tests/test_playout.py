"""The receivers' adaptive playout (common.station.playout) on synthetic arrival streams."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from common.config import resolve
from common.station.build import playout_params
from common.station.playout import DUPLICATE, IMPLAUSIBLE, NOT_NEWER, Playout

P = 1_000_000  # sender and receiver period [ns]


def _params(*sets: str):
    return playout_params(resolve("", list(sets)))


def _arrivals(delays_ns, lost=()):
    """(arrival tick, seq) of message seq sent at seq * P with delays_ns[seq], tick-aligned."""
    lost = set(lost)
    out = []
    for seq, d in enumerate(delays_ns):
        if seq in lost:
            continue
        t = seq * P + int(d)
        out.append(((t + P - 1) // P * P, seq))
    out.sort()
    return out


def _play(playout, arrivals, n_ticks):
    """Run the playout tick by tick.

    Returns per-tick (position, lower seq, frac, moved, offset, skipped, reanchors) and the
    push results.
    """
    rows = []
    reasons = []
    i = 0
    for tick in range(n_ticks):
        t = tick * P
        while i < len(arrivals) and arrivals[i][0] <= t:
            reasons.append(playout.push(arrivals[i][1], arrivals[i][1], t))
            i += 1
        moved = playout.advance(t)
        rows.append(
            (
                playout.position, playout.lower_seq, playout.frac, moved, playout.offset_ns,
                playout.skipped, playout.reanchors,
            )
        )  # fmt: skip
        assert playout.lower is None or playout.lower == playout.lower_seq
    return np.array(rows, dtype=float), reasons


def _ticks(arrivals, after=5):
    """Ticks up to a little after the last arrival (the stream's end is a hold)."""
    return arrivals[-1][0] // P + after


def _start_skips(rows):
    """Messages skipped by the priming (older than the first position)."""
    return int(rows[np.flatnonzero(rows[:, 0] >= 0)[0], 5])


def test_constant_delay_plays_every_message_once_after_the_margin():
    pl = Playout(_params())
    rows, reasons = _play(pl, _arrivals([0.3e9] * 3000), 3500)
    assert set(reasons) == {""}
    played = rows[rows[:, 3] == 1]
    # once started, one new message per period, on the integers (no blending needed)
    assert np.all(np.diff(played[:, 0]) == 1.0)
    assert np.all(played[:, 2] == 0.0)
    # what arrived while priming (prime_s = 0.05 s) and is older than the first position
    # is skipped, the rest is played
    assert pl.released + pl.skipped == 3000
    assert 40 <= pl.skipped <= 50
    # the wait beyond arrival is the margin (2 ms)
    assert pl.added_ns_sum / pl.released == pytest.approx(2e6, abs=1.0)


def test_gaussian_jitter_late_fraction_and_added_delay_follow_the_quantile():
    rng = np.random.default_rng(1)
    sigma = 25e6
    delays = rng.normal(500e6, sigma, 20_000)
    pl = Playout(_params())
    rows, reasons = _play(pl, _arrivals(delays), 21_000)
    late = reasons.count(NOT_NEWER) / len(reasons)
    assert late < 0.01  # q = 0.997 aims at 0.3 %
    added = pl.added_ns_sum / pl.released
    assert 2.0 * sigma < added < 3.0 * sigma  # 2.75 sigma plus the margin
    # smooth: a period moves the position by 1 +- max_rate, or holds
    steps = np.diff(rows[rows[:, 0] >= 0][:, 0])
    assert np.all((np.abs(steps - 1.0) <= 0.1 + 1e-9) | (steps == 0.0))
    assert pl.reanchors == 0


def test_a_single_late_message_does_not_move_the_offset():
    delays = [0.2e9] * 3000
    delays[1500] = 0.5e9  # one spike of +300 ms
    pl = Playout(_params())
    arrivals = _arrivals(delays)
    rows, reasons = _play(pl, arrivals, _ticks(arrivals))
    assert reasons.count(NOT_NEWER) == 1  # dropped when it finally arrives
    assert pl.skipped - _start_skips(rows) == 1
    assert pl.interpolated == 1
    offsets = rows[rows[:, 3] == 1][:, 4]  # while playing (the stream's end is a hold)
    assert offsets.max() - offsets.min() == 0.0
    assert pl.reanchors == 0
    assert pl.repeated <= 5


def test_a_step_up_holds_once_then_plays_every_message():
    delays = [0.2e9] * 2000 + [1.0e9] * 3000
    pl = Playout(_params())
    arrivals = _arrivals(delays)
    rows, reasons = _play(pl, arrivals, _ticks(arrivals))
    assert set(reasons) == {""}
    assert pl.reanchors == 1
    assert pl.skipped == _start_skips(rows)
    assert pl.released + pl.skipped == 5000
    # the hold is the step (800 periods), plus the margin the re-anchor keeps
    assert 800 <= pl.repeated <= 805 + 5
    seqs = rows[rows[:, 3] == 1][:, 1]
    assert np.all(np.diff(seqs) >= 0)


def test_a_step_down_is_absorbed_smoothly_without_skipping():
    delays = [1.0e9] * 3000 + [0.2e9] * 12_000
    pl = Playout(_params())
    arrivals = _arrivals(delays)
    rows, reasons = _play(pl, arrivals, _ticks(arrivals))
    assert set(reasons) == {""}
    assert pl.reanchors == 0
    assert pl.skipped == _start_skips(rows)
    assert pl.repeated <= 5
    offsets = rows[rows[:, 3] == 1][:, 4]
    assert np.abs(np.diff(offsets)).max() <= 0.1 * P + 1e-6
    assert offsets[-1] == pytest.approx(0.2e9 + 2e6, abs=1e3)  # the new level plus the margin


def test_lost_messages_are_blended_over():
    lost = set(range(1000, 3000, 7))
    pl = Playout(_params())
    rows, reasons = _play(pl, _arrivals([0.1e9] * 4000, lost=lost), 4200)
    assert set(reasons) == {""}
    assert pl.skipped - _start_skips(rows) == len(lost)
    assert pl.interpolated > 0
    assert pl.released + pl.skipped == 4000


def test_duplicates_and_replays_are_rejected_by_the_playout():
    pl = Playout(_params("receiver.prime_s=0"))
    for seq in range(10):
        assert pl.push(seq, seq, seq * P + 50 * P) == ""
    assert pl.push(5, 5, 60 * P) == DUPLICATE
    for t in range(60, 200):
        pl.advance(t * P)
    assert pl.push(3, 3, 200 * P) == NOT_NEWER
    assert pl.late == 1
    assert pl.duplicate == 1
    assert pl.received == 12


def test_a_forged_first_message_is_outvoted_by_the_stream():
    """A seq that does not fit its arrival time is rejected; if the forged one came first,
    half a window of the real stream in a row restarts the timeline on it."""
    pl = Playout(_params("receiver.prime_s=0"))
    assert pl.push(2**63, "forged", 0) == ""
    reasons = [pl.push(seq, seq, seq * P + 100 * P) for seq in range(3000)]
    assert reasons[:999] == [IMPLAUSIBLE] * 999
    assert set(reasons[999:]) == {""}
    for t in range(2000, 2200):
        pl.advance(t * P)
    assert 1000 < pl.lower_seq < 2200
    assert pl.implausible == 1000  # the 1000th restarts


def test_reset_starts_a_new_timeline():
    pl = Playout(_params("receiver.prime_s=0"))
    _play(pl, _arrivals([0.05e9] * 500), 600)
    pl.reset()
    assert pl.push(7, 7, 700 * P) == ""  # a restarted sender counts from low seqs again
    for t in range(700, 705):
        pl.advance(t * P)
    assert pl.lower_seq == 7


def test_newest_mode_plays_the_newest_arrival_at_once():
    pl = Playout(_params("receiver.playout=newest"))
    pl.push(3, 3, 10 * P)
    pl.push(1, 1, 10 * P)
    assert pl.advance(10 * P)
    assert pl.lower_seq == 3
    assert not pl.advance(11 * P)  # nothing new: hold
    assert pl.push(2, 2, 11 * P) == NOT_NEWER
    pl.push(4, 4, 12 * P)
    assert pl.advance(12 * P)
    assert pl.lower_seq == 4
    assert pl.added_ns_sum == 0.0


def test_priming_waits_for_the_slow_messages():
    """Early arrivals are the fast ones; the first release waits until the spread stops
    growing, so the playout starts near its steady offset instead of stretching up to it."""
    rng = np.random.default_rng(2)
    pl = Playout(_params())
    rows, _ = _play(pl, _arrivals(rng.uniform(0.3e9, 0.9e9, 6000)), 6500)
    first = np.flatnonzero(rows[:, 0] >= 0)[0]
    assert rows[first, 4] > 0.85e9
    assert pl.stretched < 200


@settings(max_examples=60, deadline=None)
@given(
    seed=st.integers(0, 2**32 - 1),
    mean_ms=st.floats(0.0, 800.0),
    std_ms=st.floats(0.0, 200.0),
    loss=st.floats(0.0, 0.3),
    step_ms=st.floats(-600.0, 600.0),
)
def test_playout_invariants_on_random_streams(seed, mean_ms, std_ms, loss, step_ms):
    """Any stream: positions never go back, a period moves at most 1 + max_rate (or to the
    newest message), every seq passed is either released or skipped, counters add up."""
    rng = np.random.default_rng(seed)
    n = 1500
    d = np.clip(rng.normal(mean_ms, std_ms, n) * 1e6, 0.0, None)
    d[n // 2 :] = np.clip(d[n // 2 :] + step_ms * 1e6, 0.0, None)
    lost = set(np.flatnonzero(rng.random(n) < loss).tolist())
    arrivals = _arrivals(d, lost=lost)
    pl = Playout(_params())
    rows, reasons = _play(pl, arrivals, n + 2500)
    pos = rows[:, 0]
    started = pos >= 0
    moves = np.diff(pos[started])
    assert np.all(moves >= 0.0)
    # more than 1 + max_rate only at the end of a hold: a re-anchor, or the timeline
    # resuming over messages that never came (or came too late)
    jumps = np.flatnonzero(moves > 1.1 + 1e-9)
    reanchored = np.diff(rows[started][:, 6])[jumps] == 1
    after_hold = np.array([j > 0 and moves[j - 1] == 0.0 for j in jumps], dtype=bool)
    assert np.all(reanchored | after_hold)
    assert pl.received == len(arrivals) == len(reasons)
    assert reasons.count("") + pl.late + pl.duplicate == pl.received
    accepted = [seq for (_, seq), r in zip(arrivals, reasons, strict=True) if r == ""]
    if pl.lower_seq >= 0:
        assert pl.lower_seq <= pos[-1]
        assert pl.released + pl.skipped == pl.scan - min(accepted)
