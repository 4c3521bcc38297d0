"""The device seam: the slave station runs unchanged behind another device implementation."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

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
    rows = [tuple(float(v) for v in line.split(",")) for line in torques.read_text().split()]
    assert rows == [s.tau_nm for s in replayed[: len(rows)]]
    assert len(rows) == 1000
    assert all(s.flags & 1 for s in replayed)  # holding: no command came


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
