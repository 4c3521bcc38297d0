"""Station tests: real relay, slave and master processes on loopback, unique ports."""

from __future__ import annotations

import contextlib
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from common.messages import FEEDBACK_FLAG_WATCHDOG_HOLD, keys
from master_station.station import main as master_main
from netem.probe import free_port
from plumbing.logread import decode_record, iter_records, read_metadata
from slave_station.station import main as slave_main

PY = sys.executable
K = keys("t1")


class Proc:
    """A station or relay subprocess in its own session; output to files."""

    def __init__(self, args: list[str], out: Path, name: str) -> None:
        self.name = name
        self.out_path = out / f"{name}.out"
        self.err_path = out / f"{name}.err"
        self._out = open(self.out_path, "w")  # noqa: SIM115
        self._err = open(self.err_path, "w")  # noqa: SIM115
        self.proc = subprocess.Popen(
            [PY, "-m", *args], stdout=self._out, stderr=self._err, start_new_session=True
        )

    def stop(self, sig: int = signal.SIGINT, timeout_s: float = 15.0) -> int | None:
        if self.proc.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(self.proc.pid, sig)
            try:
                self.proc.wait(timeout=timeout_s)
            except subprocess.TimeoutExpired:
                self.kill()
        self._out.close()
        self._err.close()
        return self.proc.returncode

    def kill(self) -> None:
        if self.proc.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(self.proc.pid, signal.SIGKILL)
            self.proc.wait(timeout=10)

    def stderr(self) -> str:
        return self.err_path.read_text()


def records(path: Path, topic: str) -> list:
    return [
        (r.log_time_ns, decode_record(r.topic, r.data, r.schema_name))
        for r in iter_records(path, [topic])
    ]


def wait_for(pred, timeout_s: float) -> bool:
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        if pred():
            return True
        time.sleep(0.05)
    return pred()


@pytest.mark.slow
def test_watchdog_hold_after_master_kill_and_restart(tmp_path):
    ep = f"tcp/127.0.0.1:{free_port()}"
    watchdog_s = 0.2
    sets = ["--set", "receiver.jitter_buffer_s=0", "--set", f"safety.watchdog_s={watchdog_s}"]
    station = ["--connect", ep, "--pair", "t1", *sets]
    procs: list[Proc] = []
    try:
        # Start order: slave before the relay (it waits), then the relay, then master 1.
        slave = Proc(
            ["slave_station.station", *station, "--record", str(tmp_path / "slave.mcap")],
            tmp_path,
            "slave",
        )
        procs.append(slave)
        assert wait_for(lambda: "connecting to relay" in slave.stderr(), 10)
        relay = Proc(
            [
                "netem.relay",
                "--listen",
                ep,
                "--delay",
                "constant:0.05",
                "--record",
                str(tmp_path / "relay.mcap"),
            ],
            tmp_path,
            "relay",
        )
        procs.append(relay)
        ref1 = ["--set", "reference.draw_s=20", "--set", "reference.hold_s=1"]
        m1 = Proc(
            [
                "master_station.station",
                *station,
                *ref1,
                "--delay",
                "constant:0.05",
                "--record",
                str(tmp_path / "m1.mcap"),
            ],
            tmp_path,
            "m1",
        )
        procs.append(m1)
        assert wait_for(lambda: "slave present" in m1.stderr(), 20), m1.stderr()
        time.sleep(3.0)
        m1.stop(signal.SIGKILL)
        time.sleep(1.5)
        ref2 = ["--set", "reference.draw_s=2", "--set", "reference.hold_s=1"]
        m2 = Proc(
            [
                "master_station.station",
                *station,
                *ref2,
                "--delay",
                "constant:0.05",
                "--record",
                str(tmp_path / "m2.mcap"),
            ],
            tmp_path,
            "m2",
        )
        procs.append(m2)
        assert m2.proc.wait(timeout=40) == 0, m2.stderr()
        time.sleep(0.3)
        assert slave.stop() == 0, slave.stderr()
        assert relay.stop() == 0
    finally:
        for p in procs:
            p.kill()

    assert "waiting for master" in slave.stderr()
    epoch1 = int(read_metadata(tmp_path / "m1.mcap")["station"]["epoch"])
    epoch2 = int(read_metadata(tmp_path / "m2.mcap")["station"]["epoch"])
    # the killed master's file is readable up to its last flush
    assert len(records(tmp_path / "m1.mcap", K.master_state)) > 2000
    rx = records(tmp_path / "slave.mcap", K.m2s_delivered)
    last_arrival = max(t for t, c in rx if c.epoch == epoch1)
    fb = records(tmp_path / "slave.mcap", K.s2m_sent)
    hold = [
        f.stamp_ns
        for _, f in fb
        if f.stamp_ns > last_arrival and f.flags & FEEDBACK_FLAG_WATCHDOG_HOLD
    ]
    assert hold, "slave never held after the master was killed"
    hold_after_s = (hold[0] - last_arrival) * 1e-9
    print(f"watchdog hold {hold_after_s * 1e3:.1f} ms after the last master message")
    assert watchdog_s <= hold_after_s + 0.002
    assert hold_after_s <= watchdog_s + 0.010
    # the restarted master takes over: its commands are applied and held no more
    applied2 = [f for _, f in fb if f.cmd_epoch == epoch2 and f.cmd_seq >= 0]
    assert len(applied2) > 2000
    first2 = applied2[0].stamp_ns
    after = [f for _, f in fb if first2 <= f.stamp_ns <= applied2[-1].stamp_ns]
    assert not any(f.flags & FEEDBACK_FLAG_WATCHDOG_HOLD for f in after)


@pytest.mark.parametrize(
    ("main", "argv", "needle"),
    [
        (slave_main, ["--record", "x.mcap", "--bogus"], "unrecognized"),
        (slave_main, ["--record", "x.mcap", "--connect", "nonsense"], "bad endpoint"),
        (slave_main, ["--record", "x.mcap", "--robot", "delta"], "invalid choice"),
        (slave_main, ["--record", "x.mcap", "--set", "pd.nope=1"], "unknown setting"),
        (slave_main, ["--record", "x.mcap", "--pair", "a/b"], "pair"),
        (slave_main, ["--record", "x.mcap", "--rate-hz", "-5"], "rate"),
        (slave_main, [], "--record"),
        (master_main, ["--record", "x.mcap", "--method", "magic"], "invalid choice"),
        (master_main, ["--record", "x.mcap", "--delay", "gaussian:oops"], "gaussian"),
        (master_main, ["--record", "x.mcap", "--connect", "tcp/1.2.3.4:99999"], "port"),
        (master_main, ["--record", "x.mcap", "--duration-s", "-1"], "duration"),
    ],
)
def test_bad_flags_exit_2_one_line(main, argv, needle, capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert main(argv) == 2
    err = capsys.readouterr().err
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert re.match(r"teleop-[a-z]+: error: ", lines[0]), lines[0]
    assert needle in lines[0]
    assert not (tmp_path / "x.mcap").exists()


def test_console_script_bad_flag():
    r = subprocess.run(
        [PY, "-m", "slave_station.station", "--record", "/nonexistent/x.mcap", "--nope"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert r.returncode == 2
    assert len(r.stderr.strip().splitlines()) == 1


def test_deadline_loop_timing():
    from plumbing.realtime import DeadlineLoop

    loop = DeadlineLoop(1_000_000)
    loop.start()
    for _ in range(300):
        loop.wait()
    s = loop.summary()
    assert s["periods"] == 301
    assert s["intervals"] == 300
    assert 0.0 <= s["within_tolerance_fraction"] <= 1.0
    assert np.isfinite(s["p99_abs_error_s"])
