"""The summary's verdicts: the lag a user feels, and ``stable`` as a test of growth.

``delay_aligned_*`` isolate the loop (the playout's wait is left out), so a second key,
``network_aligned_rms_rad``, shifts the master by the network's median delay only, and
``effective_rtt_s`` adds both playouts' waits to the network's round trip. ``stable`` asks
whether the motion over the final hold grows (``common.metrics.stability``), not whether a
finite run stayed inside a bound: a slowly growing run is unstable inside 0.2 rad, a slowly
decaying one is stable outside it.
"""

from __future__ import annotations

import math

import pytest

from common.config import resolve
from common.metrics import ERROR_KEYS, STABLE_FINAL_ERROR_RAD, STABLE_MAX_ERROR_RAD, grows
from common.sim import run
from common.summary import summarize
from plumbing.files import load_profiles
from tools.cli import format_summary

PAPER = "gaussian:0.5,0.025"


def _summary(method: str, sets: tuple[str, ...] = (), **kw) -> dict:
    cfg = resolve(None, list(sets), method=method, **kw)
    return summarize(run(cfg, *load_profiles(PAPER)))


def test_the_playouts_wait_shows_in_the_network_aligned_error_and_the_round_trip():
    """0.3 s more of waiting each way: the loop's error (delay-aligned) hardly moves, the
    lag a user feels (network-aligned) grows several times, and so does the round trip."""
    base = _summary("smo")
    wait = _summary("smo", ("receiver.margin_s=0.3",))
    assert wait["delay_aligned_rms_rad"] < 1.5 * base["delay_aligned_rms_rad"]
    assert wait["network_aligned_rms_rad"] > 3.0 * base["network_aligned_rms_rad"]
    # the round trip is the network's (about 2 x 0.5 s) plus both waits
    for s in (base, wait):
        net = s["network_delay_s"]
        assert 0.49 < net["m2s"] < 0.51
        assert 0.49 < net["s2m"] < 0.51
        waits = s["added_delay_s"]["m2s"] + s["added_delay_s"]["s2m"]
        assert s["effective_rtt_s"] == pytest.approx(net["m2s"] + net["s2m"] + waits)
    assert wait["effective_rtt_s"] - base["effective_rtt_s"] > 0.55


def test_pd_under_the_papers_delay_diverges_with_no_tracking_figures():
    s = _summary("pd")
    assert s["stable"] is False
    assert s["settled"] is False
    assert 0 < s["diverged_at_s"] < s["sim_duration_s"] + 1e-9 < 28
    for key in ERROR_KEYS:
        assert s[key] is None, key
    text = format_summary(s)
    assert f"delay_aligned_rms_rad    diverged at t = {s['diverged_at_s']:.2f} s" in text


def test_a_slowly_growing_run_is_unstable_inside_the_bounds():
    """pd just beyond its delay margin, drawing a circle: the error stays inside 0.2 rad and
    ends under 50 mrad (what ``stable`` used to check), but the hold's oscillation grows."""
    s = _summary("pd", ("pd.omega_n_rad_s=0.86",), reference="circle")
    assert s["delay_aligned_max_rad"] < STABLE_MAX_ERROR_RAD
    assert s["final_error_rad"] < STABLE_FINAL_ERROR_RAD
    assert s["diverged_at_s"] is None
    basis = s["stability"]
    assert basis["basis"] == "hold"
    v1, v2, v3 = basis["speed_rad_s"]
    assert v1 < v2 < v3
    assert s["stable"] is False


def test_a_slowly_decaying_run_is_stable_but_not_settled():
    """pd at a low gain: 109 mrad off when the default run ends (outside the old 50 mrad
    bound), but the hold's error and speed decay (it is 10 mrad off at 90 s)."""
    s = _summary("pd", ("pd.omega_n_rad_s=0.78",))
    assert s["final_error_rad"] > STABLE_FINAL_ERROR_RAD
    e1, _, e3 = s["stability"]["error_rad"]
    v1, v2, v3 = s["stability"]["speed_rad_s"]
    assert e3 < e1
    assert v1 > v2 > v3
    assert s["stable"] is True
    assert s["settled"] is False


def test_every_method_settles_on_the_papers_case_but_pd():
    for method in ("smo", "smo-dc", "cdob", "plike", "pf", "tdpa", "smo-fr", "wave"):
        s = _summary(method)
        assert s["stable"], method
        assert s["stability"]["basis"] == "hold", method
        assert s["settled"], method
        assert s["network_aligned_rms_rad"] >= s["delay_aligned_rms_rad"] * 0.5, method


def test_a_run_cut_before_its_hold_is_judged_on_the_bounds():
    cfg = resolve(None, ["run.duration_s=10"], method="smo")
    s = summarize(run(cfg, *load_profiles(PAPER)))
    assert s["stability"] == {"basis": "bounds"}
    assert s["stable"] is True
    assert s["settled"] is (s["final_error_rad"] < 1e-3)


@pytest.mark.parametrize(
    ("thirds", "growing"),
    [
        # at rest, settling onto an offset from below: not growth
        ({"error_rad": [3.24e-4, 3.29e-4, 3.55e-4], "speed_rad_s": [4e-4, 1.6e-4, 3e-5]}, False),
        # a slowly decaying oscillation (pd at omega_n = 0.78 rad/s)
        ({"error_rad": [0.139, 0.139, 0.128], "speed_rad_s": [0.211, 0.201, 0.189]}, False),
        # a sustained oscillation: no third decays
        ({"error_rad": [0.02, 0.02, 0.02], "speed_rad_s": [0.03, 0.0299, 0.03]}, True),
        # a growing one (pd at 0.86 on the circle)
        ({"error_rad": [0.0211, 0.0241, 0.0258], "speed_rad_s": [0.0317, 0.0339, 0.0381]}, True),
        # a drift that picks up while the speed's peak fell (the motion's tail came first)
        (
            {
                "error_rad": [1e-3, 3e-3, 5e-3],
                "speed_rad_s": [0.1, 0.01, 0.02],
                "end_error_rad": 5e-3,
            },
            True,
        ),
        # rising bumps that die out by the end (loss bursts in the hold: cdob, ar1 + loss)
        (
            {
                "error_rad": [1.1e-4, 1.64e-4, 1.74e-4],
                "speed_rad_s": [1.36e-3, 6.6e-5, 1.39e-3],
                "end_error_rad": 1.7e-7,
            },
            False,
        ),
        # a quiet first third, a transient in the middle that decays (fifo N(0.5, 0.1))
        ({"error_rad": [3.8e-4, 4.4e-4, 3.7e-5], "speed_rad_s": [2.9e-4, 3.5e-3, 1.13e-3]}, False),
        # one transient late in the hold, after a decay (a correction arriving)
        ({"error_rad": [4e-3, 1e-3, 3e-3], "speed_rad_s": [0.02, 0.004, 0.015]}, False),
        # a gap late in the hold: the re-engaging slave's speed rises third to third but
        # has died out by the end (smo-dc, 1 s bursts at 10 % loss, seed 1)
        (
            {
                "error_rad": [1e-5, 2e-4, 3e-4],
                "speed_rad_s": [8.4e-6, 1.05e-3, 4.5e-3],
                "end_error_rad": 2.4e-5,
                "end_speed_rad_s": 1e-5,
            },
            False,
        ),
        # numerical noise of a settled run
        ({"error_rad": [1e-9, 2e-9, 3e-9], "speed_rad_s": [1e-7, 2e-7, 3e-7]}, False),
        # no master row to compare with in a third: not shown to decay
        ({"error_rad": [1e-3, 1e-3, math.nan], "speed_rad_s": [0.1, 0.01, 0.01]}, True),
    ],
)
def test_growth_test(thirds, growing):
    assert grows(thirds) is growing
