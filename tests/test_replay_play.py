"""teleop-replay play: timing against a real Zenoh subscriber on loopback, and a networked resim."""

from __future__ import annotations

import json
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from common.messages import Command, Feedback, keys
from netem.probe import free_port
from plumbing.logread import iter_records
from plumbing.recorder import Recorder
from tools.replay.cli import main

RATE_HZ = 1000  # per topic; two topics = 2 kHz in total
SECONDS = 3


def write_2khz_log(path: Path) -> Path:
    """Commands (``m2s/sent``) and feedback (``s2m/delivered``, 0.5 ms later) at 1 kHz."""
    k = keys("default")
    z = (0.0, 0.0)
    with Recorder(path) as rec:
        a = rec.register(k.m2s_sent, Command)
        b = rec.register(k.s2m_delivered, Feedback)
        for i in range(SECONDS * RATE_HZ):
            t = 10**12 + i * 1_000_000
            rec.write(a, t, Command(t, 1, i, z, z, z, z, z, 0, z, z, 0.0).encode())
            rec.write(
                b,
                t + 500_000,
                Feedback(t, 1, i, i, t, 1, float(i), z, z, z, z, 0, z, z, z, z, 0.0).encode(),
            )
    return path


# first to last record of the log [s]
SPAN_S = (SECONDS * RATE_HZ - 1) / RATE_HZ + 0.0005


@pytest.fixture(scope="module")
def log_2khz(tmp_path_factory):
    return write_2khz_log(tmp_path_factory.mktemp("play") / "2khz.mcap")


SUBSCRIBER = """
import json, sys, threading, zenoh
from common.messages import Command, Feedback, MessageError
conf = zenoh.Config()
conf.insert_json5("mode", '"peer"')
conf.insert_json5("listen/endpoints", json.dumps([sys.argv[1]]))
conf.insert_json5("scouting/multicast/enabled", "false")
s = zenoh.open(conf)
counts = {}
last = {}  # key -> seq of the last message
disorder = {}  # key -> messages that arrived after a higher seq (or did not decode)
lock = threading.Lock()
def on_sample(sample):
    k = str(sample.key_expr)
    try:
        seq = (Command if "/m2s/" in k else Feedback).decode(sample.payload.to_bytes()).seq
    except MessageError:
        seq = -1
    with lock:
        counts[k] = counts.get(k, 0) + 1
        if seq <= last.get(k, -1):
            disorder[k] = disorder.get(k, 0) + 1
        last[k] = max(seq, last.get(k, -1))
sub = s.declare_subscriber("teleop/**", on_sample)
print("ready", flush=True)
for line in sys.stdin:  # "put KEY VALUE" publishes, any other line prints the counts
    if line.startswith("put "):
        _, key, value = line.split()
        s.put(key, value)
        continue
    with lock:
        print(json.dumps({"counts": counts, "disorder": disorder}), flush=True)
        if line.strip() == "reset":
            counts.clear(); last.clear(); disorder.clear()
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

    def counts(self, reset: bool = False) -> dict[str, int]:
        """Messages received per key (since the last reset); ``reset`` starts anew."""
        return self.received(reset)["counts"]

    def received(self, reset: bool = False) -> dict[str, dict[str, int]]:
        """``counts`` per key and ``disorder``: per key, messages not newer than the last."""
        self.proc.stdin.write("reset\n" if reset else "\n")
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


def play_twice(log: Path, out: Path, *rates: str) -> list[tuple[dict, dict]]:
    """Play ``log`` once per rate to one subscriber; (player stats, what arrived) each."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    sub = Subscriber(endpoint)
    runs = []
    try:
        for rate in rates:
            stats = _play(log, endpoint, out, "--rate", rate)
            time.sleep(0.3)
            runs.append((stats, sub.received(reset=True)))
    finally:
        sub.close()
    return runs


def test_play_order_counts_and_rate(log_2khz, tmp_path):
    n = 2 * SECONDS * RATE_HZ
    for (stats, got), rate in zip(play_twice(log_2khz, tmp_path, "1", "2"), (1, 2), strict=True):
        assert stats["published"] == n
        # reliable (congestion control block) on loopback, each key in recorded order
        assert sum(got["counts"].values()) == n, got
        assert got["counts"] == {
            keys("default").m2s_sent: n // 2,
            keys("default").s2m_delivered: n // 2,
        }
        assert got["disorder"] == {}, got
        # never ahead of the recording: the span of the log, scaled by the rate, at least
        # (how close it comes, and the lateness, are figures: benchmarks/bench_replay_play.py)
        assert stats["wall_s"] >= SPAN_S / rate


class VirtualTime:
    """A clock that sleeping advances: the player's timing without the host's."""

    def __init__(self) -> None:
        self.now = 0

    def clock(self) -> int:
        self.now += 10_000  # each read costs 10 us: the player's spin ends
        return self.now

    def sleep(self, seconds: float) -> None:
        self.now += round(seconds * 1e9)


@pytest.mark.parametrize("rate", [1.0, 2.0, 0.5])
def test_player_publishes_in_recorded_order_at_scaled_spacing(log_2khz, rate, monkeypatch):
    from tools.replay import play
    from tools.replay.reading import open_logs

    vt = VirtualTime()
    real_sleep = time.sleep

    def sleep(seconds: float) -> None:  # the read-ahead fill waits for real
        vt.sleep(seconds)
        real_sleep(min(seconds, 0.001))

    monkeypatch.setattr(play.time, "sleep", sleep)
    out: list[tuple[int, str, bytes]] = []
    player = play.Player(
        open_logs([str(log_2khz)]),
        lambda topic, data: out.append((vt.now, topic, data)),
        rate=rate,
        clock=vt.clock,
    )
    stats = player.run()
    monkeypatch.undo()
    recorded = [(r.log_time_ns, r.topic, bytes(r.data)) for r in iter_records(log_2khz)]
    recorded.sort(key=lambda r: r[0])
    assert stats["published"] == len(recorded) == 2 * SECONDS * RATE_HZ
    # every record, in the recorded order, unchanged
    assert [(t, bytes(d)) for _, t, d in out] == [(t, d) for _, t, d in recorded]
    # at the recorded spacing divided by the rate (to the virtual clock's 10 us reads)
    t_pub = np.array([t for t, _, _ in out]) - out[0][0]
    t_log = np.array([t for t, _, _ in recorded]) - recorded[0][0]
    assert np.all(np.abs(t_pub - t_log / rate) <= 20_000)
    assert stats["lateness_max_s"] <= 20e-6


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


class WatchedEvent(threading.Event):
    """An Event that tells when someone first waits on it."""

    def __init__(self) -> None:
        super().__init__()
        self.waited = threading.Event()

    def wait(self, timeout: float | None = None) -> bool:
        self.waited.set()
        return super().wait(timeout)


def test_play_start_paused_resumed_by_zenoh_key(log_2khz, tmp_path, monkeypatch):
    from tools.replay import play

    players: list[play.Player] = []

    class Watched(play.Player):
        def __init__(self, *args, **kwargs) -> None:
            super().__init__(*args, **kwargs)
            self.unpaused = WatchedEvent()  # started paused: not set
            players.append(self)

    monkeypatch.setattr(play, "Player", Watched)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    sub = Subscriber(endpoint)
    seen: dict[str, object] = {}

    def resume_when_paused() -> None:
        t_end = time.monotonic() + 60
        while not players and time.monotonic() < t_end:
            time.sleep(0.01)
        # the player holds its first record, waiting for the resume
        seen["paused"] = bool(players) and players[0].unpaused.waited.wait(60)
        time.sleep(0.3)
        seen["before_resume"] = sub.counts()
        sub.put("teleop/replay/control", "resume")

    resumer = threading.Thread(target=resume_when_paused, daemon=True)
    resumer.start()
    try:
        s = _play(log_2khz, endpoint, tmp_path, "--start-paused", "--duration", "0.5")
        resumer.join(timeout=10)
        time.sleep(0.3)
        after = sub.counts()
    finally:
        sub.close()
    assert seen["paused"]
    assert seen["before_resume"] == {}  # nothing published while paused
    assert s["published"] == 1001
    after.pop("teleop/replay/control")  # the subscriber's own put
    assert sum(after.values()) == 1001  # all of it after the resume
    assert s["paused_s"] > 0
