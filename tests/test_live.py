"""Live view (Foxglove WebSocket): real foxglove-sdk servers, real WebSocket clients.

The clients speak the protocol with the ``websockets`` package (``plumbing.live.
LiveClient``), under both subprotocol names; CDR payloads are decoded with the advertised
``ros2msg`` schema by ``mcap-ros2-support``, the standard decoder. Loop timing with and
without a client is a figure: ``benchmarks/bench_live.py``.
"""

from __future__ import annotations

import collections
import contextlib
import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
from mcap.records import Schema
from mcap_ros2.decoder import DecoderFactory

from common.config import resolve
from common.errors import UserError
from common.messages import MasterState, by_schema_name
from common.sim import run as sim_run
from common.summary import summarize
from netem.probe import free_port
from plumbing.files import load_profiles
from plumbing.live import (
    LEGACY_SUBPROTOCOL,
    SUBPROTOCOL,
    LiveClient,
    LiveView,
    parse_live,
)
from plumbing.logread import iter_records
from tools.replay.cli import main as replay_main
from tools.sim import main as sim_main

ROOT = Path(__file__).resolve().parents[1]


def connect(url: str, subprotocol: str = LEGACY_SUBPROTOCOL, timeout_s: float = 60.0):
    """A client of the view at ``url``, retried while the server starts."""
    t_end = time.monotonic() + timeout_s
    while True:
        try:
            return LiveClient(url, subprotocol)
        except OSError:
            if time.monotonic() > t_end:
                raise
            time.sleep(0.1)


def collect(client: LiveClient, duration_s: float, stop=lambda: False):
    """Messages received for ``duration_s`` [s] (until the server closes)."""
    out = []
    t_end = time.monotonic() + duration_s
    while time.monotonic() < t_end and not stop():
        try:
            got = client.receive(0.2)
        except ConnectionError:
            break
        if got is not None:
            out.append(got)
    return out


def test_parse_live():
    assert parse_live("8765") == ("127.0.0.1", 8765)
    assert parse_live("0.0.0.0:9000") == ("0.0.0.0", 9000)
    assert parse_live("[::1]:9000") == ("::1", 9000)
    for bad in ("", "x", "70000", "host:", "::1:80"):
        with pytest.raises(UserError, match="expected \\[HOST:\\]PORT"):
            parse_live(bad)


@pytest.mark.parametrize("subprotocol", [SUBPROTOCOL, LEGACY_SUBPROTOCOL])
def test_view_serves_both_subprotocols_and_decimates_state(subprotocol):
    live = LiveView(("127.0.0.1", 0), "test", state_hz=100.0, rate_hz=1000.0)
    try:
        client = connect(live.url, subprotocol)
        assert client.subprotocol == subprotocol
        assert client.server_info == {} or client.server_info["name"] == "test"
        cid = live.register("teleop/t/master/state", MasterState)
        collect(client, 0.5)  # the advertisement, and the subscription it answers
        data = bytes(range(40))  # the view forwards bytes; it never decodes them
        for k in range(100):
            live.write(cid, 1_000 + k, data)
        got = collect(client, 1.0)
        assert [t for _, t, _ in got] == [1_000 + 10 * i for i in range(10)]  # every 10th
        assert all(d == data for _, _, d in got)
        ch = got[0][0]
        assert (ch["topic"], ch["encoding"], ch["schemaEncoding"]) == (
            "teleop/t/master/state",
            "cdr",
            "ros2msg",
        )
        client.close()
    finally:
        live.close()


@pytest.mark.slow
def test_port_in_use_and_bad_live_are_one_line_exit_2(tmp_path):
    blocker = socket.create_server(("127.0.0.1", 0))
    port = blocker.getsockname()[1]
    log = tmp_path / "slave.mcap"
    log.write_bytes(b"an earlier run")
    ep = f"tcp/127.0.0.1:{free_port()}"
    cases = [
        (["slave_station.station", "--connect", ep, "--record", str(log)], "port in use"),
        (["netem.relay", "--listen", ep, "--record", str(log)], "port in use"),
        (["tools.demo", "--out", str(tmp_path / "demo")], "port in use"),
    ]
    try:
        for argv, needle in cases:
            for live, why in ((str(port), needle), ("no:port", "expected [HOST:]PORT")):
                out = subprocess.run(
                    [sys.executable, "-m", *argv, "--live", live],
                    capture_output=True,
                    text=True,
                    timeout=60,
                    cwd=ROOT,
                )
                assert out.returncode == 2, out.stderr
                assert out.stderr.count("\n") == 1, out.stderr
                assert ": error: --live " in out.stderr
                assert why in out.stderr
        assert log.read_bytes() == b"an earlier run"  # nothing recorded was lost
        assert not (tmp_path / "demo" / "relay.mcap").exists()  # the demo started nothing
    finally:
        blocker.close()


PRESS = ["--method", "smo-fr", "--environment", "wall", "--reference", "press"]
PRESS += ["--set", "reference.press_hold_s=2", "--set", "reference.hold_s=1"]


@pytest.mark.slow
def test_demo_live_view_has_the_whole_session_decodable(tmp_path):
    """While teleop-demo --live runs (smo-fr pressing the wall), a foxglove.websocket.v1
    client sees the command, feedback and state channels and >= 1,000 messages in 4 s, all
    CDR decodable; the networked press is stable, its force error within 2x of teleop-sim's
    on the same profile."""
    port = free_port()
    cmd = [sys.executable, "-m", "tools.demo", "--out", str(tmp_path), *PRESS]
    cmd += ["--live", str(port), "--listen", f"tcp/127.0.0.1:{free_port()}", "--rt-priority", "0"]
    demo = subprocess.Popen(
        cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, start_new_session=True, cwd=ROOT
    )
    try:
        client = connect(f"ws://127.0.0.1:{port}")
        assert client.subprotocol == LEGACY_SUBPROTOCOL
        wanted = {
            "teleop/default/m2s/sent",  # commands
            "teleop/default/s2m/delivered",  # feedback
            "teleop/default/master/state",
            "teleop/default/slave/state",
        }
        collect(client, 20.0, stop=lambda: wanted <= {c["topic"] for c in client.channels.values()})
        assert wanted <= {c["topic"] for c in client.channels.values()}
        t0 = time.monotonic()
        got = collect(client, 4.0)
        elapsed = time.monotonic() - t0
        client.close()
        rc = demo.wait(timeout=120)
        assert rc == 0, demo.stderr.read().decode()
    finally:
        if demo.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(demo.pid, signal.SIGKILL)
            demo.wait(timeout=10)
    # a rate, not a deadline: a loaded host may return from collect() late
    assert len(got) >= 1000, len(got)
    assert len(got) / elapsed >= 250, (len(got), elapsed)
    per_topic = collections.Counter(ch["topic"] for ch, _, _ in got)
    assert wanted <= set(per_topic), per_topic
    assert "teleop/default/relay/m2s" in per_topic  # the relay's records are in the view too
    factory = DecoderFactory()
    decoders = {}
    decoded = 0
    for ch, _, data in got:
        if ch["encoding"] != "cdr":
            continue
        key = ch["topic"]
        if key not in decoders:
            schema = Schema(
                id=len(decoders) + 1,  # the factory caches its decoders by schema id
                name=ch["schemaName"],
                encoding=ch["schemaEncoding"],
                data=ch["schema"].encode(),
            )
            decoders[key] = factory.decoder_for("cdr", schema)
        standard = decoders[key](data)
        ours = by_schema_name(ch["schemaName"]).decode(data)
        assert standard.stamp_ns == ours.stamp_ns
        assert getattr(standard, "seq", None) == getattr(ours, "seq", None)
        decoded += 1
    assert decoded >= 1000

    summary = json.loads((tmp_path / "summary.json").read_text())
    sets = [*PRESS[-3::2], "environment.kind=wall"]
    cfg = resolve(None, sets, method="smo-fr", reference="press")
    sim = summarize(sim_run(cfg, *load_profiles("gaussian:0.5,0.025")))
    assert summary["stable"], summary
    assert summary["contact_s"] > 1.0
    assert summary["force_error_rms_n"] <= 2.0 * sim["force_error_rms_n"]


@pytest.mark.slow
def test_replay_play_live_streams_the_recorded_records(tmp_path):
    log = tmp_path / "sim.mcap"
    assert sim_main(["--duration-s", "1", "--mcap", str(log)]) == 0
    topic = "teleop/default/m2s/sent"
    recorded = [(r.log_time_ns, bytes(r.data)) for r in iter_records(log, [topic])]
    port = free_port()
    argv = [sys.executable, "-m", "tools.replay.cli", "play", str(log), "--live", str(port)]
    argv += ["--topics", topic, "--wait-s", "2", "--no-stdin"]
    play = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, cwd=ROOT)
    try:
        client = connect(f"ws://127.0.0.1:{port}", SUBPROTOCOL)
        got = collect(client, 15.0, stop=lambda: play.poll() is not None)
        got += collect(client, 0.5)
        client.close()
        assert play.wait(timeout=30) == 0, play.stderr.read().decode()
    finally:
        if play.poll() is None:
            play.kill()
            play.wait(timeout=10)
    assert [(t, data) for ch, t, data in got if ch["topic"] == topic] == recorded
    assert replay_main(["play", str(log), "--live", "x:y"]) == 2
