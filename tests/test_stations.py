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


def held(state) -> bool:
    """Whether a SlaveState (or Feedback) is flagged as a watchdog hold."""
    return bool(state.flags & FEEDBACK_FLAG_WATCHDOG_HOLD)


def watchdog_onset(states: list, i_hold: int, watchdog_ns: int) -> int:
    """Check the watchdog rule at the hold that begins at ``states[i_hold]``.

    The slave holds at the first period whose nominal start (stamp minus lateness, the
    clock its core judges on) is more than ``watchdog_ns`` after the nominal start of the
    period that applied the last command, and not one period earlier. This is an exact
    rule on the slave's own clock, whatever the host's load.

    Args:
        states: SlaveState messages, one per period, in order.
        i_hold: Index of the first held period.
        watchdog_ns: The slave's ``safety.watchdog_s``. [ns]

    Returns:
        Nominal start of the period that applied the last command. [ns]
    """
    hold, prev = states[i_hold], states[i_hold - 1]
    assert held(hold), "not a hold"
    assert not held(prev), "the hold began earlier"
    last = prev.cmd_seq
    assert last >= 0, "no command was applied before the hold"
    j = i_hold - 1
    while j > 0 and states[j - 1].cmd_seq == last and not held(states[j - 1]):
        j -= 1
    seqs = [s.seq for s in states[j : i_hold + 1]]
    assert seqs == list(range(seqs[0], seqs[0] + len(seqs))), "periods missing from the log"
    t_apply = states[j].stamp_ns - states[j].loop_late_ns
    since = [s.stamp_ns - s.loop_late_ns - t_apply for s in (prev, hold)]
    assert since[0] <= watchdog_ns < since[1], (since, watchdog_ns)
    return t_apply


def run_master_restart(out: Path, watchdog_s: float = 0.2) -> dict:
    """Slave and relay, master 1 SIGKILLed after 3 s, master 2 started 1.5 s later.

    Returns the parsed logs: ``states``, ``feedback`` and ``rx`` (slave), the two masters'
    epochs, master 1's state count and the slave's stderr.
    """
    ep = f"tcp/127.0.0.1:{free_port()}"
    sets = ["--set", f"safety.watchdog_s={watchdog_s}"]
    station = ["--connect", ep, "--pair", "t1", *sets]
    master = ["master_station.station", *station, "--delay", "constant:0.05"]
    procs: list[Proc] = []
    try:
        # Start order: slave before the relay (it waits), then the relay, then master 1.
        slave = Proc(
            ["slave_station.station", *station, "--record", str(out / "slave.mcap")],
            out,
            "slave",
        )
        procs.append(slave)
        assert wait_for(lambda: "connecting to relay" in slave.stderr(), 10)
        relay = Proc(
            ["netem.relay", "--listen", ep, "--delay", "constant:0.05"]
            + ["--record", str(out / "relay.mcap")],
            out,
            "relay",
        )
        procs.append(relay)
        ref1 = ["--set", "reference.draw_s=20", "--set", "reference.hold_s=1"]
        m1 = Proc([*master, *ref1, "--record", str(out / "m1.mcap")], out, "m1")
        procs.append(m1)
        assert wait_for(lambda: "slave present" in m1.stderr(), 20), m1.stderr()
        time.sleep(3.0)
        t_kill = time.monotonic_ns()
        m1.stop(signal.SIGKILL)
        time.sleep(1.5)
        ref2 = ["--set", "reference.draw_s=2", "--set", "reference.hold_s=1"]
        m2 = Proc([*master, *ref2, "--record", str(out / "m2.mcap")], out, "m2")
        procs.append(m2)
        assert m2.proc.wait(timeout=40) == 0, m2.stderr()
        time.sleep(0.3)
        assert slave.stop() == 0, slave.stderr()
        assert relay.stop() == 0
    finally:
        for p in procs:
            p.kill()
    return {
        "t_kill_ns": t_kill,
        "epoch1": int(read_metadata(out / "m1.mcap")["station"]["epoch"]),
        "epoch2": int(read_metadata(out / "m2.mcap")["station"]["epoch"]),
        "m1_states": len(records(out / "m1.mcap", K.master_state)),
        "states": [m for _, m in records(out / "slave.mcap", K.slave_state)],
        "feedback": [f for _, f in records(out / "slave.mcap", K.s2m_sent)],
        "rx": records(out / "slave.mcap", K.m2s_delivered),
        "slave_stderr": slave.stderr(),
        "watchdog_ns": round(watchdog_s * 1e9),
    }


def master_restart_hold(run: dict) -> dict:
    """Check the slave's hold between the two masters; returns its timing figures [s]."""
    epoch1, epoch2 = run["epoch1"], run["epoch2"]
    states, fb = run["states"], run["feedback"]
    rx1 = [(t, c) for t, c in run["rx"] if c.epoch == epoch1]
    last_arrival, last_cmd = max(rx1, key=lambda tc: tc[0])
    i_hold = next((i for i, s in enumerate(states) if s.stamp_ns > last_arrival and held(s)), None)
    assert i_hold is not None, "slave never held after the master was killed"
    t_apply = watchdog_onset(states, i_hold, run["watchdog_ns"])
    # the slave held on the last command it received from master 1
    assert states[i_hold - 1].cmd_seq == last_cmd.seq
    # the restarted master takes over: its commands are applied and held no more
    applied2 = [f for f in fb if f.cmd_epoch == epoch2 and f.cmd_seq >= 0]
    assert applied2, "the restarted master's commands were never applied"
    first2 = applied2[0].stamp_ns
    hold = states[i_hold]
    assert hold.stamp_ns < first2  # held before master 2 took over ...
    between = [s for s in states if hold.stamp_ns <= s.stamp_ns < first2]
    assert all(held(s) for s in between)  # ... and until then
    return {
        "hold_after_last_arrival_s": (hold.stamp_ns - last_arrival) * 1e-9,
        "hold_after_kill_s": (hold.stamp_ns - run["t_kill_ns"]) * 1e-9,
        "hold_after_apply_nominal_s": (hold.stamp_ns - hold.loop_late_ns - t_apply) * 1e-9,
        "held_s": (first2 - hold.stamp_ns) * 1e-9,
        "applied2": len(applied2),
        "first2_ns": first2,
    }


@pytest.mark.slow
def test_watchdog_hold_after_master_kill_and_restart(tmp_path):
    run = run_master_restart(tmp_path)
    assert "waiting for master" in run["slave_stderr"]
    # the killed master's file is readable up to its last flush
    assert run["m1_states"] > 2000
    res = master_restart_hold(run)
    print(f"watchdog hold: {res}")
    assert res["applied2"] > 2000
    fb = run["feedback"]
    after = [f for f in fb if res["first2_ns"] <= f.stamp_ns]
    applied2 = [f for f in after if f.cmd_epoch == run["epoch2"] and f.cmd_seq >= 0]
    after = [f for f in after if f.stamp_ns <= applied2[-1].stamp_ns]
    assert not any(held(f) for f in after)


@pytest.mark.parametrize(
    ("main", "argv", "needle"),
    [
        (slave_main, ["--record", "x.mcap", "--bogus"], "unrecognized"),
        (slave_main, ["--record", "x.mcap", "--connect", "nonsense"], "bad endpoint"),
        (slave_main, ["--record", "x.mcap", "--robot", "delta"], "invalid choice"),
        (slave_main, ["--record", "x.mcap", "--set", "pd.nope=1"], "unknown setting"),
        (slave_main, ["--record", "x.mcap", "--pair", "a/b"], "pair"),
        (slave_main, ["--record", "x.mcap", "--rate-hz", "-5"], "rate"),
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
    for k in range(300):
        if k == 150:
            time.sleep(0.01)  # the fault: one period overruns by 10 ms
        loop.wait()
    s = loop.summary()
    assert s["periods"] == 301
    assert s["intervals"] == 300
    # the overrun shows, wherever the rest of the periods fell on this host
    assert s["max_abs_error_s"] >= 0.009
    assert s["within_tolerance_fraction"] <= 299 / 300
    assert np.isfinite(s["p99_abs_error_s"])
