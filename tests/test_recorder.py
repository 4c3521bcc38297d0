"""MCAP recorder and tolerant reader against the real mcap library (files, subprocesses)."""

import dataclasses
import json
import os
import signal
import subprocess
import sys
import textwrap
import threading
import time

import numpy as np
import pytest
from mcap.reader import make_reader

from common.errors import UserError
from common.messages import MESSAGE_TYPES, Command, spec_of, topics
from plumbing.logread import decode_record, iter_records, read_metadata
from plumbing.realtime import install_shutdown_signals
from plumbing.recorder import (
    LOG_TOPIC,
    Recorder,
    RecorderError,
    ThreadedRecorder,
)

GOLDEN_COMMAND = Command(
    stamp_ns=-2,
    epoch=7,
    seq=2,
    tau_nm=(1.0, -2.0),
    q_ref_rad=(0.5, 0.0),
    dq_ref_rad_s=(0.25, -0.0),
    kp_nm_per_rad=(100.0, 2.0),
    kd_nms_per_rad=(1.5, 0.0),
    flags=1,
    wave_u=(0.0, 0.0),
    wave_b_nms_per_rad=(0.0, 0.0),
    energy_j=0.0,
)


def random_message(cls, rng):
    values = {}
    for name, ros2 in spec_of(cls).fields:
        if ros2 == "int64":
            values[name] = int(rng.integers(-(2**63), 2**63 - 1, endpoint=True))
        elif ros2 == "uint64":
            values[name] = int(rng.integers(0, 2**64 - 1, endpoint=True, dtype=np.uint64))
        elif ros2 == "float64":
            values[name] = float(rng.normal(scale=1e3))
        else:
            values[name] = tuple(float(x) for x in rng.normal(scale=1e3, size=2))
    return cls(**values)


PAIR = "lab1"
EVENT_SCHEMA = {
    "title": "teleop.Event",
    "type": "object",
    "properties": {"kind": {"type": "string"}, "value": {"type": "number"}},
}


def fill(rec, rng, n=50):
    """Write n messages per topic of the pair, events and a JSON record; return expectations."""
    table = topics(PAIR)
    channels = {topic: rec.register(topic, cls) for topic, cls in table.items()}
    ev = rec.register_json("/events", "teleop.Event", EVENT_SCHEMA)
    rec.flush()
    expected = []
    for i in range(n):
        for topic, cls in table.items():
            msg = random_message(cls, rng)
            t = 1_000_000 + 1000 * i + len(expected) % 7
            rec.write(channels[topic], t, msg.encode(), publish_time_ns=t - 5)
            expected.append((topic, t, t - 5, msg))
    rec.write(ev, 2_000_000, json.dumps({"kind": "start", "value": 1.5}).encode())
    rec.log_event(3_000_000_123, "warning", "master", "late loop")
    return expected


@pytest.mark.parametrize("recorder_cls", [Recorder, ThreadedRecorder])
def test_round_trip_through_real_file(tmp_path, recorder_cls):
    path = tmp_path / "run.mcap"
    meta = {"config": {"toml": "[net]\ndelay_s = 0.1\n"}, "run": {"pair": PAIR}}
    with recorder_cls(path, metadata=meta, chunk_size=4096) as rec:
        expected = fill(rec, np.random.default_rng(0))
        rec.add_metadata("summary", {"overruns": "0"})
    assert rec.closed

    records = iter_records(path)
    assert records.status.finalized
    got = list(records)
    st = records.status
    assert st.complete
    assert not st.truncated
    assert st.log_time_ordered
    assert st.messages == len(expected) + 2
    assert [r.log_time_ns for r in got] == sorted(r.log_time_ns for r in got)

    by_topic = {}
    for r in got:
        by_topic.setdefault(r.topic, []).append(r)
    for topic, cls in topics(PAIR).items():
        want = [e for e in expected if e[0] == topic]
        have = by_topic[topic]
        assert len(have) == len(want)
        assert {r.schema_name for r in have} == {spec_of(cls).schema_name}
        pairs = zip(sorted(have, key=lambda r: r.log_time_ns), want, strict=True)
        for r, (_, t, tp, msg) in pairs:
            assert (r.log_time_ns, r.publish_time_ns) == (t, tp)
            assert decode_record(r.topic, r.data, r.schema_name) == msg

    (event,) = by_topic["/events"]
    assert decode_record(event.topic, event.data, event.schema_name) == {
        "kind": "start",
        "value": 1.5,
    }
    (log,) = by_topic[LOG_TOPIC]
    assert log.schema_name == "foxglove.Log"
    assert decode_record(log.topic, log.data, log.schema_name) == {
        "timestamp": {"sec": 3, "nsec": 123},
        "level": 3,
        "message": "late loop",
        "name": "master",
        "file": "",
        "line": 0,
    }
    assert read_metadata(path) == {**meta, "summary": {"overruns": "0"}}

    # Foxglove-facing details, read with the plain mcap reader.
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    encodings = {
        summary.channels[c].topic: (summary.schemas[summary.channels[c].schema_id].encoding, m)
        for c, m in ((c, summary.channels[c].message_encoding) for c in summary.channels)
    }
    for topic in topics(PAIR):
        assert encodings[topic] == ("ros2msg", "cdr")
    assert encodings[LOG_TOPIC] == ("jsonschema", "json")
    assert encodings["/events"] == ("jsonschema", "json")
    # one schema per message type, shared by its topics
    assert len(summary.schemas) == len(MESSAGE_TYPES) + 2


def test_foxglove_log_schema_validates_events(tmp_path):
    jsonschema = pytest.importorskip("jsonschema")
    path = tmp_path / "log.mcap"
    with Recorder(path) as rec:
        for level in ("debug", "info", "WARNING", "error", "fatal"):
            rec.log_event(10**18 + 7, level, "slave", f"{level} ü")
    with open(path, "rb") as f:
        reader = make_reader(f)
        for schema, _, msg in reader.iter_messages(topics=[LOG_TOPIC]):
            assert schema.name == "foxglove.Log"
            event = json.loads(msg.data)
            jsonschema.validate(event, json.loads(schema.data))
            assert event["timestamp"] == {"sec": 10**9, "nsec": 7}


def test_topics_filter_and_file_order_fallback(tmp_path):
    path = tmp_path / "t.mcap"
    rec = Recorder(path, chunk_size=2048)
    expected = fill(rec, np.random.default_rng(1))
    rec.flush()
    # no close(): like a killed process after its last flush
    topic = f"teleop/{PAIR}/s2m/delivered"
    records = iter_records(path, topics=[topic])
    got = list(records)
    assert not records.status.finalized
    assert not records.status.log_time_ordered
    assert len(got) == sum(1 for e in expected if e[0] == topic)
    assert {r.topic for r in got} == {topic}
    assert read_metadata(path) == {}
    rec.close()


def test_truncation_anywhere_never_raises(tmp_path):
    path = tmp_path / "full.mcap"
    with Recorder(path, metadata={"config": {"a": "1"}}, chunk_size=1024) as rec:
        expected = fill(rec, np.random.default_rng(2), n=20)
    data = path.read_bytes()
    cut = tmp_path / "cut.mcap"
    counts = []
    for n in sorted({*range(8, len(data), max(1, len(data) // 97)), len(data) - 1}):
        cut.write_bytes(data[:n])
        records = iter_records(cut)
        got = list(records)
        assert not records.status.finalized
        assert records.status.messages == len(got)
        assert records.status.truncated or records.status.complete
        for r in got:  # what is read is intact
            decode_record(r.topic, r.data, r.schema_name)
        counts.append(len(got))
        read_metadata(cut)
    assert counts == sorted(counts)
    assert counts[-1] >= len(expected)


@pytest.mark.parametrize("seed", range(5))
def test_corruption_never_raises(tmp_path, seed):
    rng = np.random.default_rng(seed)
    path = tmp_path / "c.mcap"
    with Recorder(path, chunk_size=1024) as rec:
        fill(rec, rng, n=10)
    data = bytearray(path.read_bytes())
    for _ in range(4):
        i = int(rng.integers(8, len(data) - 8))
        data[i : i + 8] = rng.bytes(8)
    path.write_bytes(bytes(data))
    records = iter_records(path)
    for _ in records:
        pass
    assert records.status.complete or records.status.truncated
    read_metadata(path)


def test_not_an_mcap_file(tmp_path):
    path = tmp_path / "x.mcap"
    for content in (b"", b"hello", b"\x89MCAP1\r\n" + b"\x00" * 100):
        path.write_bytes(content)
        with pytest.raises(UserError, match="not an MCAP file"):
            iter_records(path)
        with pytest.raises(UserError, match="not an MCAP file"):
            read_metadata(path)
    with pytest.raises(UserError, match="cannot open"):
        iter_records(tmp_path / "missing.mcap")


def test_recorder_errors(tmp_path):
    with pytest.raises(UserError, match="cannot create"):
        Recorder(tmp_path / "no" / "such" / "dir.mcap")
    with pytest.raises(TypeError):
        Recorder(tmp_path / "m.mcap", metadata={"config": {"delay_s": 0.1}})
    rec = Recorder(tmp_path / "r.mcap")
    ch = rec.register("teleop/lab1/m2s/sent", Command)
    data = GOLDEN_COMMAND.encode()
    with pytest.raises(ValueError, match="unknown channel"):
        rec.write(ch + 100, 1, data)
    with pytest.raises(ValueError, match="times"):
        rec.write(ch, -1, data)
    with pytest.raises(TypeError):
        rec.write(ch, 1.5, data)
    with pytest.raises(TypeError):
        rec.write(ch, 1, "text")
    with pytest.raises(ValueError, match="log level"):
        rec.log_event(1, "loud", "x", "y")
    with pytest.raises(TypeError):
        rec.register("t", dict)
    rec.write(ch, 1, memoryview(data))
    rec.close()
    rec.close()  # idempotent
    with pytest.raises(RecorderError, match="closed"):
        rec.write(ch, 2, data)
    records = iter_records(rec.path)
    assert [r.data for r in records] == [data]
    assert records.status.finalized


def test_threaded_recorder_counts_drops_and_high_water(tmp_path):
    rec = ThreadedRecorder(tmp_path / "q.mcap", poll_s=60.0, max_queue=10)
    ch = rec.register("teleop/lab1/m2s/sent", Command)
    data = GOLDEN_COMMAND.encode()
    for i in range(25):
        rec.write(ch, i, data)
    assert rec.backlog == 10
    rec.close()
    st = rec.stats()
    assert (st.messages_written, st.messages_dropped, st.queue_high_water) == (10, 15, 10)
    assert st.error is None
    assert len(list(iter_records(rec.path))) == 10


def test_threaded_recorder_many_producers(tmp_path):
    rec = ThreadedRecorder(tmp_path / "mt.mcap", poll_s=0.001, flush_period_s=0.01)
    chans = [rec.register(f"teleop/lab1/t{i}", Command) for i in range(4)]
    data = GOLDEN_COMMAND.encode()

    def produce(ch):
        for i in range(5000):
            rec.write(ch, i, data)

    threads = [threading.Thread(target=produce, args=(c,)) for c in chans]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    rec.close()
    assert rec.stats().messages_written == 20000
    assert rec.stats().flushes >= 1
    assert sum(1 for _ in iter_records(rec.path)) == 20000


@pytest.mark.skipif(not os.path.exists("/dev/full"), reason="needs /dev/full")
def test_threaded_recorder_reports_disk_full(tmp_path):
    rec = ThreadedRecorder("/dev/full", flush_period_s=0.01, poll_s=0.001)
    ch = rec.register("teleop/lab1/m2s/sent", Command)
    data = GOLDEN_COMMAND.encode()
    deadline = time.monotonic() + 5.0
    while rec.stats().error is None and time.monotonic() < deadline:
        rec.write(ch, 1, data)  # never raises in the loop
        time.sleep(0.001)
    assert "OSError" in rec.stats().error
    rec.write(ch, 1, data)
    assert rec.stats().messages_dropped >= 1
    with pytest.raises(RecorderError, match="recording failed"):
        rec.close()
    rec.close()  # second close is quiet


def wait_in_main_thread(done, deadline_s=10.0):
    """Until ``done()`` or the deadline; short waits, so a pending Python signal handler
    runs between them (it runs in the main thread, at a call boundary)."""
    t_end = time.monotonic() + deadline_s
    while not done() and time.monotonic() < t_end:
        threading.Event().wait(0.01)
    return done()


def interrupt_self():
    """SIGINT to this process: its handler raises KeyboardInterrupt in the wait."""
    os.kill(os.getpid(), signal.SIGINT)
    wait_in_main_thread(lambda: False)


def test_install_shutdown_signals_in_process():
    """The handlers route both signals to the callback, then restore what was there before
    (not Python's defaults: a process started in the background inherits SIGINT ignored)."""
    before = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    calls = []
    restore = install_shutdown_signals(lambda: calls.append(1))
    try:
        os.kill(os.getpid(), signal.SIGTERM)
        assert wait_in_main_thread(lambda: calls)
        assert calls == [1]
        with pytest.raises(KeyboardInterrupt):
            interrupt_self()
    finally:
        restore()
    assert {s: signal.getsignal(s) for s in before} == before


# -- real processes -------------------------------------------------------------------

WRITER = textwrap.dedent(
    """
    import dataclasses, sys, threading, time
    from common.messages import Command
    from plumbing.realtime import install_shutdown_signals
    from plumbing.recorder import ThreadedRecorder

    DATA = Command(
        -2, 7, 2, (1.0, -2.0), (0.5, 0.0), (0.25, -0.0), (100.0, 2.0), (1.5, 0.0), 1, (0.0, 0.0),
        (0.0, 0.0), 0.0,
    )
    path, mode = sys.argv[1], sys.argv[2]
    stop = threading.Event()
    if mode != "kill":
        install_shutdown_signals(stop.set if mode == "event" else None)
    rec = ThreadedRecorder(path, metadata={"config": {"mode": mode}})
    n = 0
    try:
        ch = rec.register("teleop/lab1/m2s/sent", Command)
        rec.flush()
        print("ready", flush=True)
        next_t = time.monotonic()
        while not stop.is_set():
            # the golden command, numbered: a reader can tell a hole from a lost tail
            rec.write(ch, time.monotonic_ns(), dataclasses.replace(DATA, seq=n).encode())
            n += 1
            next_t += 0.001
            time.sleep(max(0.0, next_t - time.monotonic()))
    except KeyboardInterrupt:
        pass
    finally:
        rec.close()
        print("written", n, rec.stats().messages_written, flush=True)
    """
)


def start_writer(tmp_path, mode):
    path = tmp_path / f"{mode}.mcap"
    proc = subprocess.Popen(
        [sys.executable, "-c", WRITER, str(path), mode],
        stdout=subprocess.PIPE,
        text=True,
        start_new_session=True,
        cwd=os.path.dirname(os.path.dirname(os.path.abspath(__file__))),
    )
    assert proc.stdout.readline().strip() == "ready"
    return proc, path


def run_writer_kill(out, run_s: float = 1.5) -> dict:
    """SIGKILL a 1 kHz ThreadedRecorder writer after ``run_s``; what its file holds."""
    proc, path = start_writer(out, "kill")
    time.sleep(run_s)
    t_kill = time.monotonic_ns()
    proc.kill()
    proc.wait(timeout=10)
    proc.stdout.close()
    assert proc.returncode == -signal.SIGKILL
    records = iter_records(path)
    got = list(records)
    return {"t_kill_ns": t_kill, "path": path, "records": got, "status": records.status}


def test_sigkill_loses_only_a_tail(tmp_path):
    run = run_writer_kill(tmp_path)
    got = run["records"]
    assert not run["status"].finalized
    assert len(got) > 500
    # Nothing is missing but a tail: the file holds messages 0 .. N-1 of the writer, in
    # order. (How long that tail is, about one flush period, is a figure:
    # benchmarks/bench_faults.py recorder-kill.)
    msgs = [decode_record(r.topic, r.data, r.schema_name) for r in got]
    assert msgs == [dataclasses.replace(GOLDEN_COMMAND, seq=i) for i in range(len(got))]
    times = [r.log_time_ns for r in got]
    assert times == sorted(times)  # one writer thread: file order is log-time order
    assert times[-1] < run["t_kill_ns"]
    assert read_metadata(run["path"]) == {"config": {"mode": "kill"}}


@pytest.mark.parametrize(
    ("sig", "mode"),
    [
        (signal.SIGTERM, "event"),
        (signal.SIGINT, "event"),
        (signal.SIGTERM, "interrupt"),
        (signal.SIGINT, "interrupt"),
    ],
)
def test_sigterm_and_sigint_finalize_the_file(tmp_path, sig, mode):
    proc, path = start_writer(tmp_path, mode)
    time.sleep(0.5)
    proc.send_signal(sig)
    out, _ = proc.communicate(timeout=20)
    assert proc.returncode == 0
    _, n_loop, n_written = out.split()
    assert int(n_loop) == int(n_written) > 100

    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    assert summary.statistics.message_count == int(n_written)
    records = iter_records(path)
    assert sum(1 for _ in records) == int(n_written)
    assert records.status.finalized
    assert records.status.complete
