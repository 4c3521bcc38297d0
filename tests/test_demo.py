"""teleop-demo end to end: three processes on loopback, compared with the simulator."""

from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from common.config import resolve
from common.messages import MasterState, PlayoutState, SlaveState
from common.sim import run as sim_run
from common.summary import summarize
from netem.probe import free_port
from plumbing.files import load_profiles
from plumbing.logread import iter_records
from tools.demo import main as demo_main

SETS = ["reference.draw_s=6", "reference.hold_s=3"]


def run_demo(out: Path, sets: list[str] = SETS, timeout_s: float = 120, extra: tuple = ()) -> dict:
    """``teleop-demo`` on loopback with ``sets``; returns its ``summary.json``."""
    argv = [sys.executable, "-m", "tools.demo", "--out", str(out), *extra]
    argv += ["--listen", f"tcp/127.0.0.1:{free_port()}"]
    for s in sets:
        argv += ["--set", s]
    r = subprocess.run(argv, capture_output=True, text=True, timeout=timeout_s)
    assert r.returncode == 0, r.stderr
    return json.loads((out / "summary.json").read_text())


@pytest.mark.slow
def test_demo_tracks_like_the_simulator(tmp_path):
    out = tmp_path / "run"
    summary = run_demo(out)
    for name in ("relay.mcap", "slave.mcap", "master.mcap"):
        assert (out / name).stat().st_size > 0
    m2s, s2m = load_profiles("gaussian:0.5,0.025")
    sim = summarize(sim_run(resolve(None, SETS), m2s, s2m))
    print(json.dumps(summary, indent=1))
    assert summary["stable"]
    assert summary["delay_aligned_rms_rad"] <= 2.0 * sim["delay_aligned_rms_rad"]
    assert summary["final_error_rad"] < 1e-3
    assert summary["relay_lateness_p50_s"] is not None
    assert summary["relay_lateness_p99_s"] is not None
    # every period of the reference ran and sent its command; both loops' timing was
    # summarized (the fractions and the wall time are figures: benchmarks/bench_stations.py)
    mt = summary["master_timing"]
    assert mt["periods"] == mt["commands"] == round(sim["sim_duration_s"] * 1e3)
    assert summary["messages"]["m2s"]["sent"] == mt["periods"]
    # the loops' figures are their logged periods': each state's stamp is its period's
    # actual start, so the intervals between stamps are the period errors the loop measured
    for role, state_type in (("master", MasterState), ("slave", SlaveState)):
        topic = f"teleop/default/{role}/state"
        stamps = [
            state_type.decode(r.data).stamp_ns for r in iter_records(out / f"{role}.mcap", [topic])
        ]
        err = np.abs(np.diff(np.asarray(stamps, dtype=np.int64)) - 1_000_000)
        from_log = float(np.mean(err <= 500_000))
        assert abs(summary["loop_within_tolerance_fraction"][role] - from_log) < 0.01, role
    # the lag a user feels, from the stations' logs and from the simulator on the delays
    # those logs recorded (teleop-replay resim): the same within 10 %
    resim = replay_resim(out)
    for key in ("network_aligned_rms_rad", "effective_rtt_s"):
        assert summary[key] == pytest.approx(resim[key], rel=0.1), key
    assert summary["network_aligned_rms_rad"] > summary["delay_aligned_rms_rad"]


def replay_resim(out: Path) -> dict:
    """``teleop-replay resim`` on a demo's three logs; returns its ``summary.json``."""
    logs = [str(out / f"{n}.mcap") for n in ("master", "slave", "relay")]
    r = subprocess.run(
        [sys.executable, "-m", "tools.replay.cli", "resim", "--out", str(out / "resim"), *logs],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert r.returncode == 0, r.stderr
    return json.loads((out / "resim" / "summary.json").read_text())


def reanchor_gaps_s(log: Path, topic: str) -> list[float]:
    """The hold before each re-anchor of a receiver's playout, from its logged records [s]."""
    records = [PlayoutState.decode(r.data) for r in iter_records(log, [topic])]
    return [
        prev.gap_ns / 1e9
        for prev, cur in zip(records, records[1:], strict=False)
        if cur.reanchors > prev.reanchors
    ]


@pytest.mark.slow
def test_demo_under_a_profile_change_tracks_like_the_simulator_on_its_trace(tmp_path):
    """``teleop-netem set --delay constant:1.0`` 4 s into the run (a step up in the middle
    of the motion): one re-anchor each way, smo-dc ends on the master, and the networked
    run is within 2x of teleop-sim on the delays it recorded (teleop-replay resim)."""
    out = tmp_path / "run"
    sets = ["reference.draw_s=6", "reference.hold_s=4"]
    summary = run_demo(out, sets, extra=("--method", "smo-dc", "--change", "4=constant:1.0"))
    (change,) = summary["profile_changes"]
    assert change["rc"] == 0
    assert 4.0 <= change["at_s"] < 4.5
    # One re-anchor each way ends the step's gap (about 0.5 s of silence). A scheduler stall
    # of the loaded host can hold a receiver for over 20 ms too and end in a re-anchor of
    # its own: that one follows a short gap, never a step's (how short depends on the host,
    # so it is not checked against a time).
    for d, station in (("m2s", "slave"), ("s2m", "master")):
        gaps = reanchor_gaps_s(out / f"{station}.mcap", f"teleop/default/{station}/playout")
        assert len(gaps) == summary["playout"][d]["reanchors"]
        assert len([g for g in gaps if g >= 0.3]) == 1, gaps
    assert summary["stable"]
    assert summary["final_error_rad"] < 1e-3
    sim = replay_resim(out)
    # the resim sees the delays the relay recorded: the step, and a stall only if the relay had it
    assert 1 <= sim["playout"]["m2s"]["reanchors"] <= summary["playout"]["m2s"]["reanchors"]
    assert summary["delay_aligned_rms_rad"] <= 2.0 * sim["delay_aligned_rms_rad"]
    assert sim["delay_aligned_rms_rad"] <= 2.0 * summary["delay_aligned_rms_rad"]


@pytest.mark.parametrize(
    "argv",
    [
        ["--out", "d", "--method", "nope"],
        ["--out", "d", "--change", "4"],
        ["--out", "d", "--change", "x=constant:1"],
        ["--out", "d", "--change", "3=constant:-1"],
        ["--out", "d", "--listen", "tcp/localhost"],
        ["--out", "d", "--delay", "weird:1"],
        ["--out", "d", "--set", "reference.draw_s=-1"],
        ["--duration-s", "3"],
    ],
)
def test_demo_bad_flags(argv, capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert demo_main(argv) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1
    assert re.match(r"teleop-[a-z]+: error: ", lines[0]), lines[0]
    assert not (tmp_path / "d").exists()
