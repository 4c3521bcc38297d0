"""Relay tests: real zenoh on loopback, relay in a subprocess, unique ports per test."""

from __future__ import annotations

import json
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh

from common.channel.spec import parse_delay_spec
from common.errors import UserError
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
from netem.relay import ACK_KEY, ADMIN_KEY, Relay, main, validate_endpoint
from plumbing.logread import decode_record, iter_records, read_metadata


def endpoint() -> str:
    return f"tcp/127.0.0.1:{free_port()}"


def wait_until(pred, timeout_s=5.0):
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        if pred():
            return True
        time.sleep(0.01)
    return pred()


def summary_line(stdout: str, direction: str) -> str:
    lines = [ln for ln in stdout.splitlines() if ln.startswith(f"teleop-netem {direction}:")]
    assert len(lines) == 1, stdout
    return lines[0]


def field(line: str, name: str) -> int:
    return int(line.split(f"{name}=")[1].split()[0])


# ----------------------------------------------------------------------------- end to end


def run_end_to_end(spec: str, n: int = 3000, timeout_s: float = 5.0):
    """``n`` probes at 1 kHz through a relay with ``spec``; (Receiver, relay stdout)."""
    ep = endpoint()
    with relay(["--listen", ep, "--delay", spec, "--seed", "1"]) as r:
        with client_session(ep) as s:
            rx = Receiver(s, "teleop/t1/m2s/delivered")
            pub = probe_publisher(s, "teleop/t1/m2s/sent")
            assert wait_matched(pub)
            paced_publish([pub], n, 1000.0)
            assert wait_until(lambda: len(rx.got) >= n, timeout_s), f"{len(rx.got)} of {n}"
        rc = r.stop()
    assert rc == 0
    return rx, r.stdout


@pytest.mark.parametrize(
    ("spec", "mean_s", "std_s"),
    [("constant:0.05", 0.05, 0.0), ("gaussian:0.5,0.025", 0.5, 0.025)],
)
def test_end_to_end_1khz(spec, mean_s, std_s):
    n = 3000
    rx, stdout = run_end_to_end(spec, n, mean_s + 6 * std_s + 2.0)
    assert sorted(seq for seq, _, _ in rx.got) == list(range(n))  # every message, once
    d = np.array(rx.delays_s())
    # the realized delay is the profile's (2 ms of a 50 or 500 ms mean over 3000 messages:
    # a few stalls of tens of ms move it by a fraction of that)
    assert abs(d.mean() - mean_s) < 0.002
    if std_s:
        assert abs(d.std() / std_s - 1.0) < 0.10
    else:
        # a constant profile is never early; its median is the profile's. The spread
        # (transport jitter) and the tail are figures: benchmarks/bench_relay.py
        # --delay constant:0.05 (end-to-end IQR sigma and p99).
        assert d.min() >= mean_s
        assert abs(np.median(d) - mean_s) < 0.001
    line = summary_line(stdout, "m2s")
    assert field(line, "in") == n
    assert field(line, "out") == n
    assert field(line, "dropped") == 0
    assert "teleop-netem s2m: in=0" in stdout


def test_both_directions_two_pairs_and_payload_unchanged(tmp_path):
    ep = endpoint()
    path = tmp_path / "relay.mcap"
    args = ["--listen", ep, "--delay-m2s", "constant:0.02", "--delay-s2m", "constant:0.04"]
    with relay([*args, "--record", str(path)]), client_session(ep) as s:
        got: dict[str, list] = {}
        order: list[str] = []

        def cb(sample):
            order.append(str(sample.key_expr))
            got.setdefault(str(sample.key_expr), []).append(
                (
                    sample.payload.to_bytes(),
                    sample.attachment.to_bytes() if sample.attachment else None,
                    str(sample.encoding),
                    time.monotonic_ns(),
                )
            )

        subs = [
            s.declare_subscriber(f"teleop/{p}/{d}/delivered", cb)
            for p in ("a", "b")
            for d in ("m2s", "s2m")
        ]
        pubs = {
            f"teleop/{p}/{d}/sent": probe_publisher(s, f"teleop/{p}/{d}/sent")
            for p in ("a", "b")
            for d in ("m2s", "s2m")
        }
        assert wait_matched(*pubs.values())  # the relay's subscribers (no local one yet)
        undelayed = []
        subs.append(s.declare_subscriber("teleop/a/m2s/sent", lambda x: undelayed.append(1)))
        t_sent = {}
        for p in ("a", "b"):
            for d in ("m2s", "s2m"):
                key = f"teleop/{p}/{d}/sent"
                t_sent[key] = time.monotonic_ns()
                pubs[key].put(
                    bytes(range(256)) * 3,
                    attachment=b"att-" + key.encode(),
                    encoding=zenoh.Encoding.APPLICATION_CDR,
                )
        assert wait_until(lambda: sum(len(v) for v in got.values()) >= 4, 3.0)
        del subs
    for p in ("a", "b"):
        for d, delay in (("m2s", 0.02), ("s2m", 0.04)):
            key = f"teleop/{p}/{d}/delivered"
            ((payload, att, enc, t_rx),) = got[key]
            assert payload == bytes(range(256)) * 3
            assert att == b"att-" + f"teleop/{p}/{d}/sent".encode()
            assert enc == str(zenoh.Encoding.APPLICATION_CDR)
            assert (t_rx - t_sent[f"teleop/{p}/{d}/sent"]) * 1e-9 >= delay  # never early
    # each direction delayed by its own profile: the relay drew exactly that delay, and
    # released the four in deadline order (how much later than the delay they arrived is
    # a figure: benchmarks/bench_relay.py)
    drawn, scheduled = {}, {}
    for rec in iter_records(path):
        if "/relay/" in rec.topic:
            rr = decode_record(rec.topic, rec.data, rec.schema_name)
            drawn[rec.topic] = rr.drawn_delay_ns
            scheduled[rec.topic.replace("/relay/", "/") + "/delivered"] = rr.scheduled_ns
            assert rr.lateness_ns >= 0
    assert drawn == {
        "teleop/a/relay/m2s": 20_000_000,
        "teleop/b/relay/m2s": 20_000_000,
        "teleop/a/relay/s2m": 40_000_000,
        "teleop/b/relay/s2m": 40_000_000,
    }
    assert order == sorted(scheduled, key=scheduled.get)


def test_pair_filter_ignores_other_pairs():
    ep = endpoint()
    with relay(["--listen", ep, "--delay", "constant:0.01", "--pair", "x"]) as r:
        with client_session(ep) as s:
            rx_x = Receiver(s, "teleop/x/m2s/delivered")
            rx_y = Receiver(s, "teleop/y/m2s/delivered")
            px = probe_publisher(s, "teleop/x/m2s/sent")
            py = probe_publisher(s, "teleop/y/m2s/sent")
            assert wait_matched(px)
            # y before x in every step: a forwarded y would be released before its x
            paced_publish([py, px], 50, 500.0)
            assert wait_until(lambda: len(rx_x.got) == 50, 3.0)
            assert rx_y.got == []
        r.stop()
    assert field(summary_line(r.stdout, "m2s"), "in") == 50


# ----------------------------------------------------------------------------- profile change


def run_profile_change(record: Path, n: int = 1000, at: int = 500) -> dict:
    """1 kHz probes through a 50 ms relay; at probe ``at`` a query sets 200 ms both ways.

    Returns the times around the query (``t0`` before, ``t1`` after the reply, test
    clock [ns]), the reply, per probe its send time and realized delay [s] (by seq), and
    the relay's record per probe (arrival, drawn delay [ns]).
    """
    ep = endpoint()
    args = ["--listen", ep, "--delay", "constant:0.05", "--record", str(record)]
    with relay(args), client_session(ep) as s:
        rx = Receiver(s, "teleop/t1/m2s/delivered")
        pub = probe_publisher(s, "teleop/t1/m2s/sent")
        assert wait_matched(pub)
        marks = {}

        def change(k):
            if k == at:
                marks["t0"] = time.monotonic_ns()
                req = json.dumps({"direction": "both", "spec": "constant:0.2"})
                replies = list(s.get(ADMIN_KEY, payload=req, timeout=2.0))
                marks["t1"] = time.monotonic_ns()
                marks["reply"] = json.loads(replies[0].ok.payload.to_string())

        paced_publish([pub], n, 1000.0, on_step=change)
        assert wait_until(lambda: len(rx.got) >= n, 3.0)
    relay_in = {}
    for rec in iter_records(record):
        if rec.topic == "teleop/t1/m2s/sent":
            relay_in[PROBE.unpack_from(rec.data)[0]] = rec.log_time_ns
    drawn = {}
    for rec in iter_records(record, ["teleop/t1/relay/m2s"]):
        rr = decode_record(rec.topic, rec.data, rec.schema_name)
        drawn[rr.t_in_ns] = rr.drawn_delay_ns
    got = sorted(rx.got)
    return {
        **marks,
        "seq": np.array([g[0] for g in got]),
        "t_send": np.array([g[1] for g in got], dtype=np.int64),
        "delay_s": np.array([(g[2] - g[1]) * 1e-9 for g in got]),
        "drawn_ns": np.array([drawn[relay_in[g[0]]] for g in got], dtype=np.int64),
        "t_in": np.array([relay_in[g[0]] for g in got], dtype=np.int64),
    }


def test_runtime_profile_change_applies_to_every_message_after_the_ack(tmp_path):
    run = run_profile_change(tmp_path / "relay.mcap")
    reply = run["reply"]
    assert reply["ok"]
    assert [c["profile"]["spec"] for c in reply["changes"]] == ["constant:0.2"] * 2
    assert run["t0"] <= reply["t_ns"] <= run["t1"]  # applied between request and reply
    assert sorted(run["seq"]) == list(range(1000))
    # In arrival order at the relay: the old delay, then from one message on the new one,
    # for every message that arrived after the change, so for all sent after the reply
    # (how long the reply took, and which message was the first with the new delay, are
    # figures: benchmarks/bench_relay.py --cases profile-change)
    by_arrival = run["drawn_ns"][np.argsort(run["t_in"])]
    k = int(np.sum(by_arrival == 50_000_000))
    assert 0 < k < len(by_arrival)
    assert list(by_arrival) == [50_000_000] * k + [200_000_000] * (len(by_arrival) - k)
    assert np.all(run["drawn_ns"][run["t_in"] > reply["t_ns"]] == 200_000_000)
    assert np.all(run["drawn_ns"][run["t_send"] > run["t1"]] == 200_000_000)
    # ... and was delivered no earlier than that delay after it was sent
    assert np.all(run["delay_s"] >= run["drawn_ns"] * 1e-9)


def test_set_cli_and_admin_put_with_ack():
    ep = endpoint()
    with relay(["--listen", ep, "--delay", "constant:0.05"]) as r:
        exe = shutil.which("teleop-netem")
        cmd = [exe] if exe else [sys.executable, "-m", "netem.relay"]
        out = subprocess.run(
            [
                *cmd,
                "set",
                "--connect",
                ep,
                "--pair",
                "t1",
                "--direction",
                "m2s",
                "--delay",
                "gaussian:0.1,0.01;ordering=fifo",
            ],
            capture_output=True,
            text=True,
            timeout=30,
        )
        assert out.returncode == 0, out.stderr
        assert "set m2s pair=t1: gaussian:0.1,0.01;ordering=fifo" in out.stdout
        bad = subprocess.run(
            [*cmd, "set", "--connect", ep, "--delay", "gaussian:0.1"],
            capture_output=True,
            text=True,
            timeout=30,
        )
        assert bad.returncode == 2
        assert bad.stderr.count("\n") == 1
        assert "expected gaussian:MEAN_S,STD_S" in bad.stderr
        with client_session(ep) as s:
            acks = []
            s.declare_subscriber(ACK_KEY, lambda x: acks.append(json.loads(x.payload.to_string())))
            admin = s.declare_publisher(ADMIN_KEY)
            assert wait_matched(admin)
            admin.put(json.dumps({"direction": "s2m", "spec": "uniform:0.01,0.02"}))
            admin.put(json.dumps({"direction": "sideways", "spec": "constant:0"}))
            assert wait_until(lambda: len(acks) >= 2, 3.0)
            status = json.loads(next(iter(s.get(ADMIN_KEY, timeout=2.0))).ok.payload.to_string())
        r.stop()
    assert acks[0]["ok"]
    assert acks[0]["changes"][0]["profile"]["spec"] == "uniform:0.01,0.02"
    assert not acks[1]["ok"]
    assert "bad direction" in acks[1]["error"]
    assert status["profiles"]["defaults"]["s2m"]["spec"] == "uniform:0.01,0.02"
    assert status["profiles"]["pairs"]["t1/m2s"]["spec"] == "gaussian:0.1,0.01;ordering=fifo"
    log = "\n".join(r.stderr_lines)
    assert "profile m2s pair=t1: gaussian:0.1,0.01;ordering=fifo" in log
    assert "profile s2m pair=*: uniform:0.01,0.02" in log


# ----------------------------------------------------------------------------- recording


def test_record_mcap_and_sigterm_summary(tmp_path):
    ep = endpoint()
    path = tmp_path / "relay.mcap"
    n = 300
    with relay(["--listen", ep, "--delay", "gaussian:0.05,0.005", "--record", str(path)]) as r:
        with client_session(ep) as s:
            rx = Receiver(s, "teleop/p1/s2m/delivered")
            pub = probe_publisher(s, "teleop/p1/s2m/sent")
            assert wait_matched(pub)
            paced_publish([pub], n, 1000.0)
            list(s.get(ADMIN_KEY, payload=json.dumps({"spec": "constant:0.01"}), timeout=2.0))
            assert wait_until(lambda: len(rx.got) >= n, 3.0)
        rc = r.stop(signal.SIGTERM)
    assert rc == 0
    line = summary_line(r.stdout, "s2m")
    assert field(line, "in") == n
    assert field(line, "out") == n
    assert "lateness p50=" in line
    assert "delay mean=" in line
    by_topic: dict[str, list] = {}
    recs = iter_records(path)
    for rec in recs:
        by_topic.setdefault(rec.topic, []).append(rec)
    assert recs.status.finalized
    assert len(by_topic["teleop/p1/s2m/sent"]) == n
    assert len(by_topic["teleop/p1/s2m/delivered"]) == n
    relay_recs = [
        decode_record(x.topic, x.data, x.schema_name) for x in by_topic["teleop/p1/relay/s2m"]
    ]
    assert len(relay_recs) == n
    sent_payloads = sorted(x.data for x in by_topic["teleop/p1/s2m/sent"])
    assert sorted(x.data for x in by_topic["teleop/p1/s2m/delivered"]) == sent_payloads
    for rr in relay_recs:
        assert rr.direction == 1
        assert rr.scheduled_ns == rr.t_in_ns + rr.drawn_delay_ns
        assert rr.lateness_ns == rr.stamp_ns - rr.scheduled_ns
        assert rr.lateness_ns >= 0  # never early (how late: benchmarks/bench_relay.py)
    drawn = np.array([rr.drawn_delay_ns for rr in relay_recs]) * 1e-9
    assert abs(drawn.mean() - 0.05) < 0.002
    events = [json.loads(x.data)["message"] for x in by_topic["/log"]]
    assert any("profile m2s pair=*: constant:0.01" in e for e in events)
    meta = read_metadata(path)
    assert json.loads(meta["netem"]["s2m"])["spec"] == "gaussian:0.05,0.005"
    assert json.loads(meta["netem_summary"]["s2m"])["out"] == n


# ----------------------------------------------------------------------------- robustness


def run_slow_consumer(n: int = 2000) -> dict:
    """Two pairs at 1 kHz through a 50 ms relay, pair b's consumer takes 20 ms a message.

    Returns the fast receiver's delays [s], how many the slow one had when the fast one
    had all ``n``, and the relay's status then.
    """
    ep = endpoint()
    with relay(["--listen", ep, "--delay", "constant:0.05"]) as r:
        with client_session(ep) as fast, client_session(ep) as slow:
            rx = Receiver(fast, "teleop/a/m2s/delivered")
            rx_slow = Receiver(slow, "teleop/b/m2s/delivered", sleep_s=0.02)
            pa = probe_publisher(fast, "teleop/a/m2s/sent")
            pb = probe_publisher(fast, "teleop/b/m2s/sent")
            assert wait_matched(pa, pb)
            paced_publish([pa, pb], n, 1000.0)
            assert wait_until(lambda: len(rx.got) >= n, 3.0), f"{len(rx.got)} of {n}"
            slow_then = len(rx_slow.got)
            status = json.loads(next(iter(fast.get(ADMIN_KEY, timeout=2.0))).ok.payload.to_string())
            assert r.proc.poll() is None
        rc = r.stop()
    assert rc == 0
    return {
        "fast_delays_s": np.array(rx.delays_s()),
        "fast_received": len(rx.got),
        "slow_when_fast_done": slow_then,
        "status": status,
    }


def test_relay_survives_slow_consumer():
    n = 2000
    run = run_slow_consumer(n)
    # the fast pair got everything while the slow consumer, at 50 messages a second, had
    # a fraction: the relay's releases did not wait for it
    assert run["fast_received"] == n
    assert run["slow_when_fast_done"] < n // 2
    assert abs(np.median(run["fast_delays_s"]) - 0.05) < 0.002
    stats = run["status"]["stats"]["m2s"]
    assert stats["in"] == 2 * n
    # (the relay's lateness meanwhile is a figure: bench_relay.py --cases slow-consumer)
    assert stats["lateness_p50_s"] >= 0


@pytest.mark.parametrize(
    ("argv", "fragment"),
    [
        (["--listen", "127.0.0.1:7447"], "bad endpoint '127.0.0.1:7447'"),
        (["--listen", "tcp/127.0.0.1"], "bad endpoint"),
        (["--listen", "http/127.0.0.1:80"], "bad endpoint"),
        (["--listen", "tcp/127.0.0.1:70000"], "port must be in 0..65535"),
        (["--delay", "gaussian:0.5"], "expected gaussian:MEAN_S,STD_S"),
        (["--delay-m2s", "gaussian:0.5,-1"], "std_s must be >= 0"),
        (["--delay-s2m", "trace:/nonexistent.csv"], "not found"),
        (["--delay", "/nonexistent/p.toml"], "not found"),
        (["--seed", "-3"], "non-negative integer"),
        (["--pair", "a/b"], "must not contain /"),
        (["--bogus"], "unrecognized arguments: --bogus"),
        (["--capacity", "0"], "positive integer"),
        (["set", "--delay", "constant:0", "--connect", "nowhere"], "bad endpoint"),
        (["set", "--connect", "tcp/127.0.0.1:1"], "--delay --scenario is required"),
        (["set", "--delay", "constant:0", "--direction", "up"], "invalid choice"),
    ],
)
def test_bad_input_exit_2_one_line(argv, fragment, capsys):
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert re.match(r"teleop-[a-z]+( set)?: error: ", err), err
    assert err.count("\n") == 1
    assert fragment in err


def test_bad_flag_via_console_script():
    exe = shutil.which("teleop-netem")
    cmd = [exe] if exe else [sys.executable, "-m", "netem.relay"]
    out = subprocess.run([*cmd, "--listen", "bogus"], capture_output=True, text=True, timeout=30)
    assert out.returncode == 2
    assert out.stderr.strip().splitlines() == [
        "teleop-netem: error: bad endpoint 'bogus': expected tcp/HOST:PORT, udp/HOST:PORT, "
        "tls/HOST:PORT or quic/HOST:PORT"
    ]


def test_validate_endpoint_accepts_forms():
    for ep in (
        "tcp/127.0.0.1:7447",
        "udp/0.0.0.0:7447",
        "tls/relay.example:7447",
        "tcp/[::1]:7447",
        "tcp/localhost:0#iface=lo",
        "quic/10.0.0.1:7447",
    ):
        assert validate_endpoint(ep) == ep
    with pytest.raises(UserError):
        validate_endpoint("tcp/-bad-:1")


# ----------------------------------------------------------------------------- in process


class FakePublisher:
    def __init__(self, key, log):
        self.key, self.log = key, log

    def put(self, payload, **kw):
        self.log.append((self.key, payload, kw, time.monotonic_ns()))


class FakeSession:
    def __init__(self):
        self.log = []

    def declare_publisher(self, key, **kw):
        return FakePublisher(key, self.log)


class FakeSample:
    def __init__(self, key, payload):
        self.key_expr = key
        self.payload = payload
        self.encoding = None
        self.attachment = None
        self.timestamp = None
        self.priority = zenoh.Priority.DATA


def test_relay_core_with_fake_session_capacity_and_overrides():
    sess = FakeSession()
    prof = parse_delay_spec("constant:0.02")
    r = Relay(sess, {"m2s": prof, "s2m": prof}, capacity=6)
    r._thread.start()
    try:
        cb = r._make_callback("m2s")
        for k in range(5):
            cb(FakeSample("teleop/q/m2s/sent", k))
        ack = r.apply_change({"direction": "m2s", "pair": "q", "spec": "constant:0.001"})
        assert ack["changes"][0]["pair"] == "q"
        cb(FakeSample("teleop/q/m2s/sent", 99))
        cb(FakeSample("teleop/q/m2s/sent", 100))  # delay line full: dropped, counted
        assert r.stats["m2s"].dropped == 1
        assert wait_until(lambda: len(sess.log) == 6, 2.0)
    finally:
        r.stop()
    # the message after the change overtakes the five held at 20 ms (independent ordering)
    assert [entry[1] for entry in sess.log] == [99, 0, 1, 2, 3, 4]
    assert all(entry[0] == "teleop/q/m2s/delivered" for entry in sess.log)
    assert all(entry[2]["encoding"] is None for entry in sess.log)
    s = r.stats["m2s"].summary()
    assert s["in"] == 7
    assert s["out"] == 6
    assert s["dropped"] == 1
    assert s["lateness_p50_s"] >= 0  # released at the deadline or after, never before
    with pytest.raises(UserError):
        r.apply_change({"direction": "both"})
    with pytest.raises(UserError):
        r.apply_change({"spec": "constant:0", "colour": 1})


def test_release_thread_does_not_busy_wait():
    sess = FakeSession()
    prof = parse_delay_spec("constant:0.3")
    r = Relay(sess, {"m2s": prof, "s2m": prof})
    r._thread.start()
    try:
        cb = r._make_callback("m2s")
        cb(FakeSample("teleop/q/m2s/sent", 1))
        # the release thread's own CPU time (not the process's, nor the wall clock's)
        cpu = time.pthread_getcpuclockid(r._thread.ident)
        t0 = time.clock_gettime(cpu)
        time.sleep(0.25)
        used = time.clock_gettime(cpu) - t0
        assert used < 0.05  # waiting on the Condition, not spinning
        assert wait_until(lambda: len(sess.log) == 1, 1.0)
    finally:
        r.stop()
    assert not r._thread.is_alive()


def _stream():
    from common.channel.models import ChannelProfile, ChannelRngs
    from netem.relay import Stream

    return Stream("p", "m2s", "k", ChannelRngs.from_seed(0, "m2s"), ChannelProfile())


def test_rate_limit_spares_catch_up_after_a_stall_and_sheds_a_flood():
    from netem.relay import DEFAULT_MAX_RATE_HZ, _shed

    limit = DEFAULT_MAX_RATE_HZ * 1e-9
    ms = 1_000_000
    # a 1 kHz stream whose sender (or the relay) stalls 200 ms every second, then catches up
    stream, t, shed = _stream(), 0, 0
    stream.window_ns = 0
    for second in range(5):
        for k in range(800):
            t = (second * 1000 + k) * ms
            shed += _shed(stream, t, limit)
        burst_at = (second * 1000 + 1000) * ms
        shed += sum(_shed(stream, burst_at + i * 1000, limit) for i in range(200))
    assert shed == 0
    # a 10 kHz flood on top of the 1 kHz stream: caught within 40 ms, then about
    # 1 - 3 kHz / 11 kHz of the arrivals are shed
    stream, decisions = _stream(), []
    start = 10_000 * ms
    stream.window_ns = start
    for i in range(11_000):  # one second
        decisions.append(_shed(stream, start + i * 1_000_000_000 // 11_000, limit))
    first = decisions.index(True)
    assert first < 40 * 11  # arrivals in the first 40 ms
    kept = decisions[5_500:].count(False) / len(decisions[5_500:])
    assert kept == pytest.approx(3 / 11, abs=0.03)
