"""Scenario files: parsing, the channel model's phases, the relay and the simulator alike.

The relay test runs a real relay subprocess on loopback with a probe client; its timing
figures (how close the probe's delays are to the phases') are in
``benchmarks/bench_scenario.py``.
"""

from __future__ import annotations

import json
import re
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from common.channel.models import (
    ChannelProfile,
    ChannelRngs,
    ChannelState,
    ConstantDelay,
    Scenario,
    ScenarioPhase,
    delay_upper_bound_s,
    draw_detailed,
)
from common.channel.spec import (
    describe,
    format_spec,
    parse_delay_spec,
    parse_scenario_toml,
    profile_from_dict,
)
from common.errors import UserError
from common.messages import RelayRecord
from netem.probe import (
    PROBE,
    Receiver,
    client_session,
    free_port,
    paced_publish,
    probe_publisher,
    relay,
    wait_matched,
)
from plumbing.files import load_profiles
from plumbing.logread import iter_records
from tools.replay.cli import main as replay_main
from tools.sim import main as sim_main

ROOT = Path(__file__).resolve().parents[1]
STEP = ROOT / "scenarios" / "step.toml"
ISSUE_EXAMPLE = """
[[phase]]
at_s = 0.0
delay = "gaussian:0.5,0.025"
[[phase]]
at_s = 10.0
direction = "m2s"            # optional, default both
delay = "gaussian:1.0,0.1;loss=bernoulli:0.05"
"""


def test_example_parses_per_direction_and_round_trips():
    m2s, s2m = parse_scenario_toml(ISSUE_EXAMPLE, "x.toml")
    assert [p.at_s for p in m2s.phases] == [0.0, 10.0]
    assert [p.at_s for p in s2m.phases] == [0.0]
    assert m2s.phases[1].profile == parse_delay_spec("gaussian:1.0,0.1;loss=bernoulli:0.05")
    assert s2m.phases[0].profile == parse_delay_spec("gaussian:0.5,0.025")
    for scenario in (m2s, s2m):
        desc = json.loads(json.dumps(describe(scenario)))
        assert profile_from_dict(desc) == scenario
    assert format_spec(m2s) == (
        "scenario:x.toml[0s gaussian:0.5,0.025 | 10s gaussian:1.0,0.1;loss=bernoulli:0.05]"
    )
    assert delay_upper_bound_s(m2s) == pytest.approx(1.4)
    assert load_profiles(f"scenario:{STEP}")[0].phases[1].profile.delay == ConstantDelay(0.6)


@pytest.mark.parametrize(
    ("text", "needle"),
    [
        ("[[phase]]\nat_s = 0\ndelay = 'constant:0'\n[[phase]]\nat_s = 5\ndelay = 'constant:1'\n"
         "[[phase]]\nat_s = 2\ndelay = 'constant:2'", "phase 3: out of order"),
        ("[[phase]]\nat_s = 0\ndelay = 'constant:0'\nspeed = 1", "unknown key 'speed'"),
        ("[[phase]]\nat_s = 0\ndelay = 'constant:0'\n[extra]", "unknown key 'extra'"),
        ("[[phase]]\nat_s = 1\ndelay = 'constant:0'", "no m2s phase at at_s = 0"),
        ("[[phase]]\nat_s = 0\ndirection = 'm2s'\ndelay = 'constant:0'", "no s2m phase"),
        ("[[phase]]\nat_s = 0\ndelay = 'constant:0'\n[[phase]]\nat_s = 0\ndirection = 's2m'\n"
         "delay = 'constant:1'", "a second s2m phase at at_s = 0"),
        ("[[phase]]\ndelay = 'constant:0'", "missing key 'at_s'"),
        ("[[phase]]\nat_s = -1\ndelay = 'constant:0'", "at_s must be a number >= 0"),
        ("[[phase]]\nat_s = 0\ndelay = 'constant:0'\ndirection = 'up'", "direction must be"),
        ("[[phase]]\nat_s = 0\ndelay = 'constant:0;loss=bernoulli:2'", "bad loss spec"),
        ("[[phase]]\nat_s = 0\ndelay = 'constant:0;loss=none'\nloss = 'none'", "repeated"),
        ("phase = 3", "[[phase]] tables"),
        ("[[phase]\n", "bad TOML"),
    ],
)  # fmt: skip
def test_bad_scenarios_name_the_problem(text, needle):
    with pytest.raises(UserError, match=re.escape(needle)):
        parse_scenario_toml(text, "bad.toml")


def test_scenario_model_rejects_bad_phases():
    p = ChannelProfile(ConstantDelay(0.1))
    with pytest.raises(UserError, match="first phase"):
        Scenario((ScenarioPhase(1.0, p),))
    with pytest.raises(UserError, match="does not start after"):
        Scenario((ScenarioPhase(0.0, p), ScenarioPhase(0.0, p)))
    with pytest.raises(UserError, match="at least one"):
        Scenario(())


def _draws(profile, times_ns, swap=None):
    """Drawn delays [ns] (-1 lost) at ``times_ns``; ``swap=(k, profile)`` changes at k."""
    rngs = ChannelRngs.from_seed(7, "m2s")
    state = ChannelState()
    out, releases = [], []
    for k, t in enumerate(times_ns):
        if swap is not None and k == swap[0]:
            profile, state = swap[1], state.after_profile_change()
        res = draw_detailed(profile, state, t, rngs)
        state = res.state
        out.append(-1 if res.lost else res.delay_ns[0])
        releases.append(res.release_ns)
    return out, releases


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_phase_change_is_a_profile_change_at_the_first_message_of_the_phase(seed):
    """A scenario draws what a relay swapping profiles at the phase's first message draws."""
    a = parse_delay_spec("ar1:0.3,0.02,0.5;ordering=fifo;loss=gilbert:0.1,0.3")
    b = parse_delay_spec("gaussian:0.1,0.05;duplicate=0.2;loss=gilbert:0.1,0.3")
    scenario = Scenario((ScenarioPhase(0.0, a), ScenarioPhase(0.25, b)))
    rng = np.random.default_rng(seed)
    times = (10**9 + np.cumsum(rng.integers(500_000, 1_500_000, 500))).tolist()
    k = next(i for i, t in enumerate(times) if t - times[0] >= 250_000_000)
    assert _draws(scenario, times) == _draws(a, times, swap=(k, b))


def test_scenario_clock_starts_at_the_first_message_and_restarts_after_a_change():
    step = load_profiles(f"scenario:{STEP}")[0]
    times = [5 * 10**9 + k * 10**6 for k in range(4000)]
    drawn, _ = _draws(step, times)
    assert drawn == [200_000_000] * 3000 + [600_000_000] * 1000
    # a runtime change to the scenario starts its clock again at the next message
    other = ChannelProfile(ConstantDelay(0.05))
    drawn, _ = _draws(other, times, swap=(1000, step))
    assert drawn == [50_000_000] * 1000 + [200_000_000] * 3000


def test_fifo_clamp_carries_over_a_phase_decrease():
    fifo = parse_delay_spec("constant:0.6;ordering=fifo")
    scenario = Scenario((ScenarioPhase(0.0, fifo), ScenarioPhase(1.0, parse_delay_spec(
        "constant:0.2;ordering=fifo"))))  # fmt: skip
    times = [k * 10_000_000 for k in range(200)]
    _, releases = _draws(scenario, times)
    flat = [r[0] for r in releases]
    assert flat == sorted(flat)  # never reorders across the phase change
    assert flat[100] == flat[99]  # the first 0.2 s message waits behind the last 0.6 s one


def test_scenario_bad_input_exit_2_one_line(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text("[[phase]]\nat_s = 0\ndelay = 'constant:0'\nspeed = 1\n")
    assert sim_main(["--delay", f"scenario:{bad}", "--duration-s", "1"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1
    assert err.startswith("teleop-sim: error: ")
    assert "unknown key 'speed'" in err
    cmd = [sys.executable, "-m", "netem.relay", "--listen", f"tcp/127.0.0.1:{free_port()}"]
    for extra, needle in (
        (["--scenario", str(bad)], "unknown key 'speed'"),
        (["--scenario", str(tmp_path / "none.toml")], "not found"),
        (["--scenario", str(STEP), "--delay", "constant:0"], "mutually exclusive"),
    ):
        out = subprocess.run([*cmd, *extra], capture_output=True, text=True, timeout=60)
        assert out.returncode == 2, out.stderr
        assert out.stderr.count("\n") == 1
        assert out.stderr.startswith("teleop-netem: error: ")
        assert needle in out.stderr


@pytest.mark.slow
def test_relay_scenario_step_matches_the_simulator(tmp_path):
    """constant 0.2 s, then 0.6 s from 3 s: every probe arrives, the relay drew per message
    what teleop-sim draws on the same clock, and the report splits the delays by phase."""
    ep = f"tcp/127.0.0.1:{free_port()}"
    record = tmp_path / "relay.mcap"
    n = 1200  # 6 s at 200 Hz
    with relay(["--listen", ep, "--scenario", str(STEP), "--record", str(record)]) as r:
        with client_session(ep) as s:
            rx = Receiver(s, "teleop/default/m2s/delivered")
            pub = probe_publisher(s, "teleop/default/m2s/sent")
            assert wait_matched(pub)
            paced_publish([pub], n, 200.0)
            t_end = time.monotonic() + 5.0
            while len(rx.got) < n and time.monotonic() < t_end:
                time.sleep(0.05)
        r.stop()
    got = sorted(rx.got)
    assert [g[0] for g in got] == list(range(n))  # nothing lost, nothing duplicated
    log = "\n".join(r.stderr_lines)
    assert "scenario m2s pair=default: phase 1/2 from 0 s" in log
    assert "scenario m2s pair=default: phase 2/2 from 3 s" in log
    records = [
        RelayRecord.decode(x.data) for x in iter_records(record, ["teleop/default/relay/m2s"])
    ]
    records.sort(key=lambda rr: rr.relay_seq)
    t0 = records[0].t_in_ns
    # the simulator's channel on the relay's arrival times: the same draws
    sim, _ = _draws(load_profiles(f"scenario:{STEP}")[0], [rr.t_in_ns for rr in records])
    assert [rr.drawn_delay_ns for rr in records] == sim
    assert [rr.drawn_delay_ns for rr in records] == [
        600_000_000 if rr.t_in_ns - t0 >= 3 * 10**9 else 200_000_000 for rr in records
    ]
    # the probe saw no message before its phase's delay
    by_seq = {g[0]: (g[2] - g[1]) for g in got}
    relay_seq_of = {PROBE.unpack_from(x.data)[0]: i for i, x in enumerate(
        iter_records(record, ["teleop/default/m2s/sent"]))}  # fmt: skip
    assert all(by_seq[q] >= records[relay_seq_of[q]].drawn_delay_ns for q in by_seq)
    phases = [json.loads(x.data) for x in iter_records(record, ["teleop/default/relay/phase"])]
    assert [(p["direction"], p["phase"], p["spec"]) for p in phases] == [
        ("m2s", 0, "constant:0.2"),
        ("m2s", 1, "constant:0.6"),
    ]
    assert replay_main(["report", str(record), "--out", str(tmp_path / "rep"), "--no-plots"]) == 0
    summary = json.loads((tmp_path / "rep" / "summary.json").read_text())
    split = summary["relay"]["m2s"]["phases"]
    assert [p["released"] for p in split] == [
        sum(rr.t_in_ns - t0 < 3 * 10**9 for rr in records),
        sum(rr.t_in_ns - t0 >= 3 * 10**9 for rr in records),
    ]
    assert [p["drawn"]["mean_s"] for p in split] == pytest.approx([0.2, 0.6])


def test_sim_report_splits_by_phase(tmp_path):
    log = tmp_path / "sim.mcap"
    assert sim_main(["--delay", f"scenario:{STEP}", "--duration-s", "4", "--mcap", str(log)]) == 0
    assert replay_main(["report", str(log), "--out", str(tmp_path / "rep"), "--no-plots"]) == 0
    summary = json.loads((tmp_path / "rep" / "summary.json").read_text())
    for d in ("m2s", "s2m"):
        split = summary["relay"][d]["phases"]
        assert [p["at_s"] for p in split] == [0.0, 3.0]
        assert [p["realized"]["min_s"] for p in split] == [0.2, 0.6]
        assert [p["realized"]["max_s"] for p in split] == [0.2, 0.6]
        assert split[0]["released"] == 3000  # messages 0..2999 sent before 3 s
