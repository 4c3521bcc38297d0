"""The device seam: the slave station runs unchanged behind another device implementation."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest
from test_stations import wait_for

from common.config import Config
from common.errors import UserError
from common.messages import SlaveState, keys
from netem.probe import free_port
from plumbing.logread import decode_record, iter_records
from plumbing.station import load_device
from tools.sim import main as sim_main

TESTS = Path(__file__).resolve().parent
PY = sys.executable


def _states(path: Path) -> list[SlaveState]:
    topic = keys("default").slave_state
    return [decode_record(r.topic, r.data, r.schema_name) for r in iter_records(path, [topic])]


@pytest.mark.slow
def test_slave_station_behind_a_replay_device(tmp_path):
    source = tmp_path / "source.mcap"
    assert sim_main(["--duration-s", "3", "--quiet", "--mcap", str(source)]) == 0
    ep = f"tcp/127.0.0.1:{free_port()}"
    env = {**os.environ, "PYTHONPATH": str(TESTS)}
    relay = subprocess.Popen(
        [PY, "-m", "netem.relay", "--listen", ep, "--delay", "constant:0.01"],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,
    )
    try:
        torques = tmp_path / "torques.csv"
        slave = subprocess.run(
            [
                PY,
                "-m",
                "slave_station.station",
                "--connect",
                ep,
                "--duration-s",
                "1",
                "--record",
                str(tmp_path / "slave.mcap"),
                "--device",
                "replay_device:ReplayDevice",
                "--device-option",
                f"log={source}",
                "--device-option",
                f"torques={torques}",
            ],  # fmt: skip
            capture_output=True,
            text=True,
            env=env,
            timeout=60,
        )
    finally:
        relay.terminate()
        relay.wait(timeout=20)
    assert slave.returncode == 0, slave.stderr
    recorded, replayed = _states(source), _states(tmp_path / "slave.mcap")
    assert len(replayed) == 1000
    # every period the station read what the device returned: the recorded joint states
    assert [s.q_rad for s in replayed] == [s.q_rad for s in recorded[:1000]]
    assert [s.x_m for s in replayed] == [s.x_m for s in recorded[:1000]]
    # and handed the device the torque it logged (no master: the watchdog's hold)
    lines = torques.read_text().split()
    assert lines[-1] == "closed"  # and closed it at the end, after a zero torque
    rows = [tuple(float(v) for v in line.split(",")) for line in lines[:-1]]
    assert rows[:-1] == [s.tau_nm for s in replayed]
    assert rows[-1] == (0.0, 0.0)
    assert all(s.flags & 1 for s in replayed)  # holding: no command came


@pytest.mark.slow
@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_a_signal_leaves_the_device_at_zero_torque_and_closed(tmp_path, sig):
    """A station ended by SIGINT or SIGTERM applies zero torque, then closes its device."""
    source = tmp_path / "source.mcap"
    assert sim_main(["--duration-s", "2", "--quiet", "--mcap", str(source)]) == 0
    ep = f"tcp/127.0.0.1:{free_port()}"
    env = {**os.environ, "PYTHONPATH": str(TESTS)}
    torques = tmp_path / "torques.csv"
    relay = subprocess.Popen(
        [PY, "-m", "netem.relay", "--listen", ep, "--delay", "constant:0.01"],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,
    )
    slave = subprocess.Popen(
        [
            PY,
            "-m",
            "slave_station.station",
            "--connect",
            ep,
            "--record",
            str(tmp_path / "slave.mcap"),
            "--device",
            "replay_device:ReplayDevice",
            "--device-option",
            f"log={source}",
            "--device-option",
            f"torques={torques}",
        ],  # fmt: skip
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        env=env,
        start_new_session=True,
    )
    out = ""
    try:
        # the device writes its torques every 500 periods: the loop is running
        assert wait_for(lambda: torques.exists() or slave.poll() is not None, 60)
        assert slave.poll() is None, "the slave ended before the signal"
        slave.send_signal(sig)
        out, _ = slave.communicate(timeout=30)
    finally:
        for p in (slave, relay):
            if p.poll() is None:
                p.kill()
            p.wait(timeout=20)
    rows = torques.read_text().split()
    assert rows[-1] == "closed", out
    assert rows.count("closed") == 1
    assert tuple(float(v) for v in rows[-2].split(",")) == (0.0, 0.0)
    # before the stop, the hold's torques (no master): the zero is the station's stop
    assert len(rows) >= 500 + 2


@pytest.mark.parametrize(
    ("spec", "options", "needle"),
    [
        ("nocolon", [], "expected MODULE:CALLABLE"),
        ("no.such.module:X", [], "no.such.module"),
        ("common.model.devices:Nothing", [], "Nothing"),
        ("common.station.build:simulated_device", ["bad option"], "KEY=VALUE"),
        ("builtins:slice", [], "no read\\(\\) method"),
        ("builtins:dict", [], "cannot build the device"),
    ],
)
def test_bad_device_is_one_line(spec, options, needle):
    with pytest.raises(UserError, match=needle) as info:
        load_device(spec, Config(), "slave", options)
    assert "\n" not in str(info.value)
