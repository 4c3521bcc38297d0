"""When the network drops out: the slave stops during gaps, the master rides them out.

Closed-loop runs of the simulator (the same period functions as the stations) under loss
bursts, an outage, in-order delivery and a delay spike, plus the receiver playout's and the
metrics' own rules on small hand-made streams (``docs/playout.md``, "Gaps").
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from common.config import resolve
from common.messages import FEEDBACK_FLAG_GAP_STOP, MASTER_FLAG_COMMAND_GAP
from common.metrics import aligned_positions, gap_metrics, gap_runs
from common.sim import run
from common.station.playout import Playout, PlayoutParams
from common.summary import summarize
from plumbing.files import load_profiles

BASE = "gaussian:0.4,0.02"
BURSTS_100MS = f"{BASE};loss=gilbert:0.0005,0.01,0,1"  # ~5 % lost, 0.1 s bursts
BURSTS_500MS = f"{BASE};loss=gilbert:0.0002,0.002,0,1"  # ~9 % lost, 0.5 s bursts
P = 1_000_000
ROOT = Path(__file__).resolve().parents[1]


def _sim(method, delay=None, m2s=None, s2m=None, sets=(), seed=11):
    cfg = resolve(None, list(sets), method=method, seed=seed)
    a, _ = load_profiles(m2s or delay)
    _, b = load_profiles(s2m or delay)
    result = run(cfg, a, b)
    return result, summarize(result)


@pytest.fixture(scope="module")
def bursts():
    """smo-dc under the 0.1 s bursts both ways (the issue's lurch: 0.39 rad before)."""
    return _sim("smo-dc", BURSTS_100MS)


def test_the_slave_stops_within_its_reach_during_gaps(bursts):
    result, s = bursts
    log = result.log
    assert s["gaps"]["m2s"] >= 3
    assert s["gap_max_s"]["m2s"] >= 0.2
    # on its own, during the gaps: the brake's reach (3 mm) and no more
    assert 0.0 < s["gap_travel_max_m"] < result.config.safety.gap_reach_m
    assert s["excursion_max_m"] < 0.005
    assert s["stable"]
    assert s["delay_aligned_max_rad"] < 0.02
    assert s["final_error_rad"] < 1e-3
    # the stop law ran in every command gap, and at rest by its end
    stopped = (log.slave.flags & FEEDBACK_FLAG_GAP_STOP) != 0
    for a, b in gap_runs(log.slave.playout_gap_ns, 20 * P):
        assert stopped[a + 25 : b].all()
        v = np.hypot(*np.diff(log.slave.x_m[b - 40 : b], axis=0).T) / log.dt_s
        if b - a > 300:
            assert v.max() < 2e-4  # [m/s]
    # the operator's cue: the master learns of each command gap from the feedback
    cue = (log.master.flags & MASTER_FLAG_COMMAND_GAP) != 0
    assert cue.any()


def test_re_engagement_has_no_torque_jump_and_no_overshoot(bursts):
    result, s = bursts
    log = result.log
    tau = log.slave.tau_nm
    step = np.max(np.abs(np.diff(tau, axis=0)), axis=1)
    for a, b in gap_runs(log.slave.playout_gap_ns, 20 * P):
        # into the stop and back: the torque hands over over tens of periods, no step
        window = slice(a, b + 600)
        span = np.ptp(tau[window], axis=0).max()
        assert step[window].max() <= 0.08 * span + 1e-9, (a, b)
    # the error after a gap rises only while the stopped slave accelerates to the stream
    assert s["post_gap_rise_rad"] < 2e-3
    assert s["recovery_s"] is not None
    assert s["recovery_s"] < 1.0


@pytest.mark.parametrize("delay", [BURSTS_100MS, BURSTS_500MS])
def test_master_rides_out_feedback_gaps(delay):
    """Bursts on the feedback only: the slave has every command; the master's observers
    restart on the measurement after a gap instead of integrating it in one step."""
    _, dc = _sim("smo-dc", m2s=BASE, s2m=delay)
    assert dc["gaps"]["s2m"] >= 1
    assert dc["gaps"]["m2s"] == 0
    assert dc["delay_aligned_max_rad"] < 0.01
    assert dc["delay_aligned_rms_rad"] < 0.002
    for method in ("smo", "cdob"):
        _, s = _sim(method, m2s=BASE, s2m=delay)
        assert s["stable"], (method, s["delay_aligned_max_rad"], s["final_error_rad"])
        assert s["delay_aligned_max_rad"] < 0.01, method


@pytest.mark.parametrize(
    "delay", ["gaussian:0.5,0.1;ordering=fifo", "gaussian:0.8,0.2;ordering=fifo"]
)
def test_in_order_delivery_is_not_a_change_of_the_delay(delay):
    """Head-of-line blocking holds a receiver and releases a burst: no re-anchor."""
    _, s = _sim("smo-dc", delay)
    assert s["playout"]["m2s"]["reanchors"] == 0
    assert s["playout"]["s2m"]["reanchors"] == 0
    assert s["gaps"]["m2s"] >= 1  # the stalls are there, and the slave stops through them
    assert s["delay_aligned_rms_rad"] < 0.01
    assert s["delay_aligned_max_rad"] < 0.2
    assert s["final_error_rad"] < 0.05
    assert s["stable"]
    assert s["final_error_rad"] < 1e-3


def test_in_order_stalls_widen_the_statistics_window():
    """N(0.8, 0.2) in order: a stall every 2 s or so. A 2 s transit window holds one stall
    at a time and moved the target up and down with each; the time-stretched torque stream
    left smo-dc hunting in the final hold (9.6 mrad off at the end, unstable). After the
    first head-of-line burst the window spans receiver.in_order_window_s (4 s). Measured
    on the paper's slave (no follower PD), which shows the stretched torque stream; the
    follower on the prediction also holds the narrow window's case."""
    delay = "gaussian:0.8,0.2;ordering=fifo"
    paper = ["pd.follow_omega_n_rad_s=0"]
    _, narrow = _sim("smo-dc", delay, sets=["receiver.in_order_window_s=2", *paper])
    _, wide = _sim("smo-dc", delay, sets=paper)
    assert not narrow["stable"]
    assert narrow["final_error_rad"] > 5e-3
    assert wide["stable"]
    assert wide["final_error_rad"] < 1e-3
    assert wide["playout"]["m2s"]["stretch_s"] < narrow["playout"]["m2s"]["stretch_s"]
    _, followed = _sim("smo-dc", delay, sets=["receiver.in_order_window_s=2"])
    assert followed["stable"]
    assert followed["final_error_rad"] < 1e-3


def test_outage_scenario_stops_and_recovers():
    _, s = _sim("smo-dc", f"scenario:{ROOT / 'scenarios' / 'outage.toml'}", seed=0)
    assert s["gap_max_s"]["m2s"] >= 0.9
    assert s["gap_max_s"]["s2m"] >= 0.9
    assert s["gap_travel_max_m"] < 0.003
    assert s["stable"]
    assert s["final_error_rad"] < 1e-3
    assert s["recovery_s"] is not None


def test_delay_step_up_is_still_one_reanchor():
    _, s = _sim("smo-dc", "step:0.2,1.0,4", seed=3)
    assert s["playout"]["m2s"]["reanchors"] == 1
    assert s["playout"]["s2m"]["reanchors"] == 1
    assert s["stable"]
    assert s["final_error_rad"] < 1e-3


def test_gap_during_the_wall_press_keeps_contact():
    """A 1 s outage in the press's hold: the stop law holds the slave where it presses.

    smo-fr and TDPA stay in contact and stable through the gap and after it. Wave keeps the
    contact during the gap, but it presses with only 0.16 N (its matched port passes no
    static force), and re-engaging it dips below the contact threshold once.
    """
    sets = ["environment.kind=wall", "reference.press_hold_s=12"]  # hold 4-16 s, gap 12-13 s
    outage = str(ROOT / "scenarios" / "outage.toml")
    for method in ("smo-fr", "tdpa", "wave"):
        cfg = resolve(None, sets, method=method, seed=0, reference="press")
        result = run(cfg, *load_profiles(f"scenario:{outage}"))
        s = summarize(result)
        log = result.log
        runs = [(a, b) for a, b in gap_runs(log.slave.playout_gap_ns, 20 * P) if b - a > 900]
        assert runs, method
        mag = np.hypot(*log.slave.f_contact_n.T)
        for a, b in runs:
            assert (mag[a:b] > 0.05).all(), method  # in contact all through the gap
            assert np.ptp(mag[a:b]) < 0.2 * mag[a], method  # pressing as before
        if method != "wave":
            assert s["stable"], (method, s["contact_losses_late"], s["penetration_max_m"])
            assert s["contact_losses_late"] == 0, method


# --------------------------------------------------------------------- playout rules


def _params(**kw):
    base = dict(
        period_ns=P, adaptive=True, quantile=0.997, window=2000, margin_ns=2 * P,
        max_rate=0.1, deadband_ns=5 * P, deadband_spread=0.25, max_added_ns=2000 * P,
        reanchor_gap_ns=20 * P, bridge=20, prime_ns=50 * P, in_order_window=4000,
    )  # fmt: skip
    base.update(kw)
    return PlayoutParams(**base)


def _feed(pl, arrivals, until):
    """Push ``(arrival [ns], seq)`` in order and advance every period; per-period rows."""
    arrivals = sorted(arrivals)
    rows = []
    i = 0
    for k in range(until):
        t = k * P
        while i < len(arrivals) and arrivals[i][0] <= t:
            pl.push(arrivals[i][1], arrivals[i][1], t)
            i += 1
        moved = pl.advance(t)
        rows.append((pl.position, moved, pl.gap_ns, pl.reanchors, pl.skipped))
    return rows


def test_a_run_of_lost_messages_is_a_gap_not_a_blend():
    """Messages 500-699 lost, the ones after on time: the output waits at 499 (no made-up
    stream), the gap is counted, and the playout resumes its timeline at once."""
    arr = [(s * P + 100 * P, s) for s in range(1500) if not 500 <= s < 700]
    pl = Playout(_params())
    rows = _feed(pl, arr, 1700)
    pos = np.array([r[0] for r in rows])
    gap = np.array([r[2] for r in rows])
    k499 = int(np.flatnonzero(pos >= 499)[0])
    assert pos[k499 + 150] == 499.0  # held, not blended toward 700
    assert gap.max() >= 190 * P
    resumed = int(np.flatnonzero(pos >= 700)[0])
    assert pos[resumed + 10] - pos[k499 - 10] == pytest.approx(resumed + 10 - (k499 - 10))
    assert rows[-1][3] == 0  # the delay did not change: no re-anchor
    assert pl.skipped >= 200


def test_a_late_burst_in_order_keeps_the_timeline_and_its_statistics():
    """Head-of-line blocking: 300-339 held up and released together with what followed."""
    arr = []
    for s in range(1500):
        t = s * P + 100 * P
        if 300 <= s < 380:
            t = max(t, 420 * P)  # everything behind the blocked message waits for it
        arr.append((t, s))
    pl = Playout(_params())
    rows = _feed(pl, arr, 1700)
    assert rows[-1][3] == 0
    pos = np.array([r[0] for r in rows])
    # nothing skipped after the start: every message of the burst is played, later
    k = int(np.flatnonzero(pos >= 250)[0])
    assert rows[-1][4] == rows[k][4]
    assert np.all(np.diff(pos[pos >= 0]) >= 0)
    gap = np.array([r[2] for r in rows])
    assert gap.max() >= 20 * P  # it was a gap


def test_a_step_up_is_one_reanchor():
    arr = [(s * P + (100 if s < 600 else 400) * P, s) for s in range(1500)]
    pl = Playout(_params())
    rows = _feed(pl, arr, 2000)
    assert rows[-1][3] == 1


# --------------------------------------------------------------------- metric rules


def test_aligned_positions_advance_through_a_hold():
    pos = np.array([-1, -1, 0, 1, 2, 2, 2, 2, -1, -1, 5, 6, 7.5, 8.5])
    a = aligned_positions(pos)
    # held at 2 (and the watchdog's -1): the positions the commands would have had; then
    # the playout plays again (5, behind them after a re-anchor), and counts as it is
    assert a.tolist() == [-1, -1, 0, 1, 2, 3, 4, 5, 6, 7, 5, 6, 7.5, 8.5]


def test_gap_metrics_of_a_hand_made_gap():
    dt = 1e-3
    n = 4000
    err = np.full(n, 2e-4)
    gap = np.zeros(n, dtype=np.int64)
    gap[1000:1300] = (np.arange(300) + 1) * P  # a 0.3 s gap
    err[1000:1300] = np.linspace(2e-4, 5e-3, 300)
    err[1300:1500] = np.linspace(5e-3, 2e-4, 200)
    x = np.zeros((n, 2))
    x[1000:1300, 0] = np.linspace(0.0, 0.001, 300)  # 1 mm on its own during the gap
    x[1300:, 0] = 0.001 + np.linspace(0.0, 0.01, n - 1300)  # then following again
    out = gap_metrics(dt, err, x, gap, np.zeros(n, dtype=np.int64), 20 * P)
    assert out["gaps"] == {"m2s": 1, "s2m": 0}
    assert out["gap_max_s"]["m2s"] == pytest.approx(0.3)
    assert out["gap_travel_max_m"] == pytest.approx(0.001, rel=1e-2)
    # recovered when back under max(1 mrad, 1.5 x 0.2 mrad) = 1 mrad and staying there
    rec = out["recovery_s"]
    assert 0.15 < rec < 0.2
    assert out["excursion_max_m"] > out["gap_travel_max_m"]
    assert out["post_gap_rise_rad"] == 0.0
    # a gap that never recovers
    err[1300:] = 5e-3
    assert gap_metrics(dt, err, x, gap, np.zeros(n, dtype=np.int64), 20 * P)["recovery_s"] is None
