"""teleop-replay on real logs: teleop-sim, a SIGKILLed writer, another writer, not-MCAP."""

from __future__ import annotations

import dataclasses
import json
import signal
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest

from common.control.methods import method_names
from common.messages import keys, spec_of
from plumbing.logread import decode_record, iter_records
from tools.replay.cli import main
from tools.sim import main as sim_main

SIM_ONLY_WALL = {"wall_s", "realtime_factor", "hot_path"}  # how the simulator ran: not logged


@pytest.fixture(scope="module")
def sim_log(tmp_path_factory):
    d = tmp_path_factory.mktemp("sim")
    argv = ["--duration-s", "3", "--mcap", str(d / "sim.mcap"), "--summary", str(d / "sim.json")]
    assert sim_main([*argv, "--quiet"]) == 0
    return d


@pytest.fixture(scope="module")
def lossy_log(tmp_path_factory):
    d = tmp_path_factory.mktemp("lossy")
    spec = "gaussian:0.1,0.02;loss=bernoulli:0.05;ordering=fifo"
    argv = ["--duration-s", "3", "--method", "pd", "--delay", spec, "--seed", "3"]
    argv += ["--mcap", str(d / "sim.mcap"), "--summary", str(d / "sim.json"), "--quiet"]
    assert sim_main(argv) == 0
    return d


WRITER = textwrap.dedent(
    """
    import sys, time
    from plumbing.recorder import ThreadedRecorder
    from common.messages import MasterState, keys
    k = keys("default")
    rec = ThreadedRecorder(sys.argv[1], metadata={"station": {"role": "master"}},
                           flush_period_s=0.1)
    ch = rec.register(k.master_state, MasterState)
    rec.flush()
    z = (0.0, 0.0)
    i = 0
    while True:
        t = 10**9 + i * 1_000_000
        state = MasterState(t, i, z, z, z, z, z, z, z, z, z, z, z, 0, -1, -1, 0, z, 0.0, 0)
        rec.write(ch, t, state.encode())
        i += 1
        if i == 20_000:
            print("ready", flush=True)
        if i % 1000 == 0:
            time.sleep(0.005)
    """
)


@pytest.fixture(scope="module")
def killed_log(tmp_path_factory):
    d = tmp_path_factory.mktemp("killed")
    path = d / "killed.mcap"
    proc = subprocess.Popen(
        [sys.executable, "-c", WRITER, str(path)],
        stdout=subprocess.PIPE,
        text=True,
        start_new_session=True,
    )
    try:
        assert proc.stdout.readline().strip() == "ready"
        time.sleep(1.0)  # > flush period: the first 20 000 are on disk even under load
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=10)
    return path


@pytest.fixture(scope="module")
def foreign_log(tmp_path_factory):
    from mcap.writer import Writer

    path = tmp_path_factory.mktemp("foreign") / "other.mcap"
    with open(path, "wb") as f:
        w = Writer(f)
        w.start(profile="", library="test")
        sid = w.register_schema("Thing", "jsonschema", b'{"type":"object"}')
        a = w.register_channel("/imu", "json", sid)
        b = w.register_channel("/gps", "json", 0)
        for i in range(500):
            w.add_message(a, i * 10_000_000, json.dumps({"x": i}).encode(), i * 10_000_000)
            if i % 10 == 0:
                w.add_message(b, i * 10_000_000 + 1, b'{"lat": 1}', i * 10_000_000)
        w.finish()
    return path


def _diff(a, b, ignore=()):
    return {k: (v, b.get(k)) for k, v in a.items() if k not in ignore and b.get(k) != v}


def test_report_reproduces_sim_summary_exactly(sim_log, tmp_path):
    assert main(["report", str(sim_log / "sim.mcap"), "--out", str(tmp_path)]) == 0
    sim = json.loads((sim_log / "sim.json").read_text())
    rep = json.loads((tmp_path / "summary.json").read_text())
    assert _diff(sim, rep, SIM_ONLY_WALL) == {}
    assert rep["metrics_mode"] == "exact"
    for name in ("path.png", "joints.png", "delays.png"):
        assert (tmp_path / name).stat().st_size > 1000


def test_report_of_a_press_reproduces_the_contact_metrics(tmp_path):
    """A teleop-sim press against the wall: the report's contact keys are the simulator's,
    and it draws force.png."""
    d = tmp_path / "press"
    d.mkdir()
    argv = ["--method", "smo-fr", "--environment", "wall", "--reference", "press"]
    argv += ["--set", "reference.press_hold_s=1", "--set", "reference.hold_s=0.5"]
    argv += ["--mcap", str(d / "sim.mcap"), "--summary", str(d / "sim.json"), "--quiet"]
    assert sim_main(argv) == 0
    assert main(["report", str(d / "sim.mcap"), "--out", str(tmp_path / "r")]) == 0
    sim = json.loads((d / "sim.json").read_text())
    rep = json.loads((tmp_path / "r" / "summary.json").read_text())
    assert sim["contact_s"] > 0.5
    assert _diff(sim, rep, SIM_ONLY_WALL) == {}
    assert (tmp_path / "r" / "force.png").stat().st_size > 1000


def test_report_lossy_fifo_run_exactly(lossy_log, tmp_path):
    out = tmp_path / "r"
    assert main(["report", str(lossy_log / "sim.mcap"), "--out", str(out), "--no-plots"]) == 0
    sim = json.loads((lossy_log / "sim.json").read_text())
    rep = json.loads((out / "summary.json").read_text())
    assert _diff(sim, rep, SIM_ONLY_WALL) == {}
    real = rep["realized_delay"]["m2s"]
    assert real["reordered"] == 0  # fifo never reorders
    assert 0.02 < real["loss_fraction"] < 0.09
    # fifo release = max(t + d, previous release): realized delays exceed the drawn ones
    assert real["mean_s"] > sim["m2s_delay"]["mean_s"] + 0.005


def test_streamed_metrics_agree_with_exact(sim_log, tmp_path):
    out = tmp_path / "s"
    argv = ["report", str(sim_log / "sim.mcap"), "--out", str(out), "--no-plots"]
    assert main([*argv, "--exact-limit", "500"]) == 0
    sim = json.loads((sim_log / "sim.json").read_text())
    rep = json.loads((out / "summary.json").read_text())
    assert rep["metrics_mode"] == "streamed"
    for key in (
        "delay_aligned_rms_rad",
        "delay_aligned_max_rad",
        "raw_rms_rad",
        "final_error_rad",
        "path_error_rms_m",
        "prediction_rms_rad",
        "effort_rms_nm",
    ):
        assert rep[key] == pytest.approx(sim[key], rel=1e-12), key
    assert rep["stable"] == sim["stable"]
    assert rep["sim_duration_s"] == sim["sim_duration_s"]


def test_info_finalized_killed_foreign(sim_log, killed_log, foreign_log, capsys):
    assert main(["info", "--json", str(sim_log / "sim.mcap")]) == 0
    data = json.loads(capsys.readouterr().out)
    f = data["files"][0]
    assert f["finalized"]
    assert f["role"] == "sim"
    assert f["topics"][keys("default").master_state]["count"] == 3000
    assert f["profiles"]["m2s"]["spec"] == "gaussian:0.5,0.025"
    assert main(["info", "--json", str(killed_log)]) == 0
    f = json.loads(capsys.readouterr().out)["files"][0]
    assert not f["finalized"]
    assert f["messages"] >= 20_000
    assert main(["info", str(foreign_log), str(sim_log / "sim.mcap")]) == 0
    text = capsys.readouterr().out
    assert "/imu" in text
    assert "merged:" in text


def test_report_on_killed_and_foreign(killed_log, foreign_log, tmp_path):
    assert main(["report", str(killed_log), "--out", str(tmp_path / "k"), "--no-plots"]) == 0
    rep = json.loads((tmp_path / "k" / "summary.json").read_text())
    assert rep["log"]["files"][0]["finalized"] is False
    assert main(["report", str(foreign_log), "--out", str(tmp_path / "f")]) == 0
    rep = json.loads((tmp_path / "f" / "summary.json").read_text())
    assert rep["log"]["other_topics"] == {"/imu": 500, "/gps": 50}


def test_not_mcap_is_one_line_exit_2(tmp_path, capsys):
    bad = tmp_path / "x.mcap"
    bad.write_bytes(b"hello, not an mcap file\n")
    for argv in (["info", str(bad)], ["report", str(bad), "--out", str(tmp_path)]):
        assert main(argv) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1
        assert "not an MCAP file" in err
    assert main(["info", str(tmp_path / "missing.mcap")]) == 2


def test_recover_keeps_every_complete_chunk(killed_log, tmp_path):
    linear = sum(1 for _ in iter_records(killed_log))
    out = tmp_path / "fixed.mcap"
    assert main(["recover", str(killed_log), "-o", str(out)]) == 0
    recs = iter_records(out)
    seqs = [decode_record(r.topic, r.data, r.schema_name).seq for r in recs]
    assert recs.status.finalized
    assert recs.status.complete
    assert len(seqs) == linear >= 20_000
    assert seqs == list(range(len(seqs)))  # a prefix, nothing skipped


def test_resim_recorded_method_is_bitwise(sim_log, tmp_path):
    assert main(["resim", str(sim_log / "sim.mcap"), "--out", str(tmp_path)]) == 0
    rep = json.loads((tmp_path / "resim.json").read_text())
    for key in ("q_m", "x_m", "p_est", "u"):
        assert rep["vs_recorded_master"][key]["bitwise_equal"], key
    sim = json.loads((sim_log / "sim.json").read_text())
    assert rep["summary"]["delay_aligned_rms_rad"] == sim["delay_aligned_rms_rad"]


def test_resim_other_method_differs(sim_log, tmp_path):
    assert main(["resim", str(sim_log / "sim.mcap"), "--method", "pd", "--out", str(tmp_path)]) == 0
    rep = json.loads((tmp_path / "resim.json").read_text())
    assert rep["method"] == "pd"
    assert rep["recorded_method"] == "smo"
    assert not rep["vs_recorded_master"]["u"]["bitwise_equal"]


def test_recorded_trace_csv_feeds_teleop_sim(sim_log, tmp_path):
    """teleop-sim --delay-m2s trace:FILE.csv,hold,once replays the run message by message."""
    assert main(["resim", str(sim_log / "sim.mcap"), "--out", str(tmp_path)]) == 0
    out = tmp_path / "again.mcap"
    argv = ["--duration-s", "3", "--mcap", str(out), "--quiet"]
    argv += ["--delay-m2s", f"trace:{tmp_path / 'trace_m2s.csv'},hold,once"]
    argv += ["--delay-s2m", f"trace:{tmp_path / 'trace_s2m.csv'},hold,once"]
    assert sim_main(argv) == 0
    topic = keys("default").master_state

    def q_m(path):
        return np.array(
            [
                decode_record(r.topic, r.data, r.schema_name).q_rad
                for r in iter_records(path, [topic])
            ]
        )

    assert np.array_equal(q_m(out), q_m(sim_log / "sim.mcap"))


def test_bad_arguments_exit_2(sim_log, tmp_path, capsys):
    argv = ["resim", str(sim_log / "sim.mcap"), "--method", "nope", "--out", str(tmp_path)]
    assert main(argv) == 2
    assert main(["play", str(sim_log / "sim.mcap"), "--rate", "0"]) == 2
    assert main(["recover", str(sim_log / "sim.mcap"), "-o", str(sim_log / "sim.mcap")]) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 3
    assert all(line.startswith("teleop-replay: error: ") for line in lines)


def test_recover_torn_chunk(killed_log, tmp_path):
    """Cut inside a chunk: the complete chunks before it are kept, the torn one is reported."""
    data = killed_log.read_bytes()
    torn = tmp_path / "torn.mcap"
    torn.write_bytes(data[: len(data) - 20_000])
    linear = sum(1 for _ in iter_records(torn))
    out = tmp_path / "fixed.mcap"
    assert main(["recover", str(torn), "-o", str(out)]) == 0
    recs = iter_records(out)
    n = sum(1 for _ in recs)
    assert recs.status.finalized
    assert n == linear
    assert n > 0


def test_foxglove_layout_paths_exist():
    """Every message path of the shipped layout names a logged topic and field."""
    import re
    from pathlib import Path

    from common.messages import topics

    layout = json.loads(Path("docs/foxglove/teleop-layout.json").read_text())
    table = topics("default")
    seen = 0
    for panel in layout["configById"].values():
        paths = [p["value"] for p in panel.get("paths", [])]
        if "xAxisPath" in panel:
            paths.append(panel["xAxisPath"]["value"])
        for value in paths:
            m = re.fullmatch(r'"([^"]+)"\.(\w+)(\[\d\])?', value)
            assert m, value
            topic, name = m.group(1), m.group(2)
            assert topic in table, topic
            assert name in dict(spec_of(table[topic]).fields), value
            seen += 1
    assert seen >= 10


def test_resim_ignores_forged_deliveries(sim_log, tmp_path):
    """A message on the key that is not the one sent with its seq does not shorten a delay.

    A copy of the log where, for every 50th command, a forgery with the same seq (other
    torque) was delivered at the moment the real one was sent: the replayed traces are the
    original's, byte for byte.
    """
    from mcap.reader import make_reader
    from mcap.writer import Writer

    from common.messages import Command

    forged_path = tmp_path / "forged.mcap"
    topics = keys("default")
    with open(sim_log / "sim.mcap", "rb") as f, open(forged_path, "wb") as out:
        reader = make_reader(f)
        w = Writer(out)
        w.start()
        schemas, channels, delivered_id = {}, {}, None
        for schema, channel, msg in reader.iter_messages(log_time_order=True):
            if schema.id not in schemas:
                schemas[schema.id] = w.register_schema(schema.name, schema.encoding, schema.data)
            if channel.id not in channels:
                channels[channel.id] = w.register_channel(
                    channel.topic, channel.message_encoding, schemas[schema.id], channel.metadata
                )
                if channel.topic == topics.m2s_delivered:
                    delivered_id = channels[channel.id]
            if channel.topic == topics.m2s_sent and delivered_id is not None:
                cmd = Command.decode(msg.data)
                if cmd.seq % 50 == 0:
                    forged = dataclasses.replace(cmd, tau_nm=(1.0, -1.0)).encode()
                    w.add_message(delivered_id, msg.log_time, forged, msg.publish_time)
            w.add_message(channels[channel.id], msg.log_time, msg.data, msg.publish_time)
        for meta in reader.iter_metadata():
            w.add_metadata(meta.name, meta.metadata)
        w.finish()
    clean, dirty = tmp_path / "clean", tmp_path / "dirty"
    assert main(["resim", str(sim_log / "sim.mcap"), "--out", str(clean)]) == 0
    assert main(["resim", str(forged_path), "--out", str(dirty)]) == 0
    for d in ("m2s", "s2m"):
        assert (dirty / f"trace_{d}.csv").read_text() == (clean / f"trace_{d}.csv").read_text()


@pytest.mark.parametrize("method", method_names())
def test_report_of_every_method_is_the_simulators_summary(method, tmp_path):
    """teleop-sim's summary and teleop-replay report's of that run's MCAP: one summary."""
    lossy = "gaussian:0.1,0.01;loss=gilbert:0.01,0.2,0,1"  # bursts of loss: gaps in both
    argv = ["--method", method, "--duration-s", "2", "--delay", lossy]
    argv += ["--mcap", str(tmp_path / "sim.mcap"), "--summary", str(tmp_path / "sim.json")]
    assert sim_main([*argv, "--quiet"]) == 0
    out = tmp_path / "r"
    assert main(["report", str(tmp_path / "sim.mcap"), "--out", str(out), "--no-plots"]) == 0
    sim = json.loads((tmp_path / "sim.json").read_text())
    rep = json.loads((out / "summary.json").read_text())
    assert _diff(sim, rep, SIM_ONLY_WALL) == {}


def test_report_of_a_diverged_run_says_so(tmp_path):
    """A run the simulator stopped early: the report takes that from the log, not a guess."""
    argv = ["--method", "pd", "--delay", "constant:0.3", "--duration-s", "20"]
    argv += ["--mcap", str(tmp_path / "sim.mcap"), "--summary", str(tmp_path / "sim.json")]
    assert sim_main([*argv, "--quiet"]) == 0
    sim = json.loads((tmp_path / "sim.json").read_text())
    assert sim["diverged"]
    assert not sim["stable"]
    out = tmp_path / "r"
    assert main(["report", str(tmp_path / "sim.mcap"), "--out", str(out), "--no-plots"]) == 0
    rep = json.loads((out / "summary.json").read_text())
    assert _diff(sim, rep, SIM_ONLY_WALL) == {}
