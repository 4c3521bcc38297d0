"""teleop-replay play: timing against a real Zenoh subscriber on loopback, and a networked resim."""

from __future__ import annotations

import json
import subprocess
import sys
import threading
import time

import pytest

from common.messages import Command, Feedback, keys
from netem.probe import free_port
from plumbing.recorder import Recorder
from tools.replay.cli import main

RATE_HZ = 1000  # per topic; two topics = 2 kHz in total
SECONDS = 3


@pytest.fixture(scope="module")
def log_2khz(tmp_path_factory):
    path = tmp_path_factory.mktemp("play") / "2khz.mcap"
    k = keys("default")
    z = (0.0, 0.0)
    with Recorder(path) as rec:
        a = rec.register(k.m2s_sent, Command)
        b = rec.register(k.s2m_delivered, Feedback)
        for i in range(SECONDS * RATE_HZ):
            t = 10**12 + i * 1_000_000
            rec.write(a, t, Command(t, 1, i, z, z, z, z, z, 0).encode())
            rec.write(b, t + 500_000, Feedback(t, 1, i, i, t, 1, z, z, z, 0).encode())
    return path


SUBSCRIBER = """
import json, sys, threading, zenoh
conf = zenoh.Config()
conf.insert_json5("mode", '"peer"')
conf.insert_json5("listen/endpoints", json.dumps([sys.argv[1]]))
conf.insert_json5("scouting/multicast/enabled", "false")
s = zenoh.open(conf)
counts = {}
lock = threading.Lock()
def on_sample(sample):
    with lock:
        k = str(sample.key_expr)
        counts[k] = counts.get(k, 0) + 1
sub = s.declare_subscriber("teleop/**", on_sample)
print("ready", flush=True)
for line in sys.stdin:  # "put KEY VALUE" publishes, any other line prints the counts
    if line.startswith("put "):
        _, key, value = line.split()
        s.put(key, value)
        continue
    with lock:
        print(json.dumps(counts), flush=True)
sub.undeclare()
s.close()
"""


class Subscriber:
    """A Zenoh subscriber in its own process (its callbacks must not take our GIL)."""

    def __init__(self, endpoint: str) -> None:
        self.proc = subprocess.Popen(
            [sys.executable, "-c", SUBSCRIBER, endpoint],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            text=True,
            start_new_session=True,
        )
        assert self.proc.stdout.readline().strip() == "ready"

    def counts(self) -> dict[str, int]:
        self.proc.stdin.write("\n")
        self.proc.stdin.flush()
        return json.loads(self.proc.stdout.readline())

    def put(self, key: str, value: str) -> None:
        self.proc.stdin.write(f"put {key} {value}\n")
        self.proc.stdin.flush()

    def close(self) -> None:
        self.proc.stdin.close()
        try:
            self.proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait(timeout=10)


def _play(path, endpoint, tmp_path, *extra):
    stats = tmp_path / f"stats{len(list(tmp_path.iterdir()))}.json"
    argv = ["play", str(path), "--mode", "peer", "--connect", endpoint, "--no-stdin"]
    assert main([*argv, "--stats", str(stats), "--wait-s", "1", *extra]) == 0
    return json.loads(stats.read_text())


def test_play_timing_and_rate(log_2khz, tmp_path):
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    sub = Subscriber(endpoint)
    try:
        s1 = _play(log_2khz, endpoint, tmp_path)
        time.sleep(0.3)
        got = sub.counts()
        s2 = _play(log_2khz, endpoint, tmp_path, "--rate", "2")
    finally:
        sub.close()
    n = 2 * SECONDS * RATE_HZ
    assert s1["published"] == n
    assert s2["published"] == n
    assert sum(got.values()) == n  # reliable (congestion control block) on loopback
    assert s1["lateness_p99_s"] <= 1e-3, s1
    assert s2["lateness_p99_s"] <= 1e-3, s2
    span1 = s1["wall_s"]
    span2 = s2["wall_s"]
    assert 0.45 < span2 / span1 < 0.55, (span1, span2)


def test_play_filters_remap_and_duration(log_2khz, tmp_path):
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    sub = Subscriber(endpoint)
    k = keys("default")
    try:
        s = _play(
            log_2khz,
            endpoint,
            tmp_path,
            "--topics",
            k.m2s_sent,
            "--remap",
            f"{k.m2s_sent}=teleop/fresh/m2s/delivered",
            "--start-offset",
            "1",
            "--duration",
            "0.5",
            "--rate",
            "4",
        )
        time.sleep(0.3)
        got = sub.counts()
    finally:
        sub.close()
    assert s["published"] == 501  # [1.0 s, 1.5 s] of one 1 kHz topic, both ends included
    assert got == {"teleop/fresh/m2s/delivered": 501}


@pytest.mark.slow
def test_resim_networked_run_within_tolerance(tmp_path):
    """Three processes on loopback, then resim on their own delays.

    Tolerance: the re-run consumes every message in the period the stations did, but
    (a) the slave ran, holding, before the master started, (b) a message arriving between
    a station's wake-up and its receive step is attributed to the next period, (c) two
    slave ticks can fall into one simulator period under loop jitter. Measured on a 2-vCPU
    VM: q_m bitwise equal, p_est <= 2e-5 rad, u <= 5e-6 N m; the test allows 25x that.
    """
    out = tmp_path / "run"
    argv = [sys.executable, "-m", "tools.demo", "--out", str(out)]
    argv += ["--listen", f"tcp/127.0.0.1:{free_port()}"]
    argv += ["--set", "reference.draw_s=3", "--set", "reference.hold_s=1"]
    r = subprocess.run(argv, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    files = [str(out / f"{n}.mcap") for n in ("master", "slave", "relay")]
    assert main(["resim", *files, "--out", str(tmp_path / "rs")]) == 0
    rep = json.loads((tmp_path / "rs" / "resim.json").read_text())
    cmp = rep["vs_recorded_master"]
    assert rep["source"] == "stations"
    assert cmp["q_m"]["max_abs"] <= 1e-6
    assert cmp["p_est"]["max_abs"] <= 5e-4
    assert cmp["u"]["max_abs"] <= 1.25e-4
    demo = json.loads((out / "summary.json").read_text())
    assert main(["report", *files, "--out", str(tmp_path / "rep"), "--no-plots"]) == 0
    rep = json.loads((tmp_path / "rep" / "summary.json").read_text())
    for key in ("delay_aligned_rms_rad", "raw_rms_rad", "prediction_rms_rad", "effort_rms_nm"):
        assert rep[key] == demo[key], key


def test_play_start_paused_resumed_by_zenoh_key(log_2khz, tmp_path):
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    sub = Subscriber(endpoint)

    def resume_later() -> None:
        time.sleep(2.5)  # 1 s --wait-s, then 1.5 s paused
        sub.put("teleop/replay/control", "resume")

    threading.Thread(target=resume_later, daemon=True).start()
    try:
        s = _play(log_2khz, endpoint, tmp_path, "--start-paused", "--duration", "0.5")
    finally:
        sub.close()
    assert s["published"] == 1001
    # paused until the resume arrived (the player's own start-up takes part of the 2.5 s)
    assert s["paused_s"] > 0.3
    assert s["lateness_p99_s"] <= 1e-3
