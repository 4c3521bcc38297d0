"""Processes end with the one that started them, and say why when they cannot start.

* ``teleop-demo``'s relay and stations end with it: SIGINT or SIGTERM of the demo stops them
  in order; after a SIGKILL the kernel tells each of them, and each takes its SIGTERM path
  (``plumbing.supervise``); every log is finalized either way. ``teleop-sweep``'s Dask
  workers end with the sweep.
* ``teleop-master --wait-for-slave-s`` gives up without a relay too.
* Errors from zenoh are one line, without its Rust source paths.
* A station's loop ends with zero torque on its device.

Every wait polls for the event with a deadline; every process is killed in ``finally``.
Stop times: ``benchmarks/bench_supervisor.py``.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import re
import signal
import socket
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import psutil
import pytest

from common.messages import Command, Feedback, PlayoutState, SlaveState, keys
from common.model.devices import DeviceReading
from netem.probe import RelayProcess, free_port
from plumbing.cliargs import error_text, guarded
from plumbing.logread import iter_records
from plumbing.station import Channels, Station
from plumbing.supervise import PARENT_PID_ENV, child_env, end_with_parent
from plumbing.zenoh_io import Inbox

PY = sys.executable
ROOT = Path(__file__).resolve().parents[1]
STATIONS = {
    "netem.relay": "relay",
    "slave_station.station": "slave",
    "master_station.station": "master",
}
SIGNALS = [signal.SIGINT, signal.SIGTERM, signal.SIGKILL]
# Where a Rust library's source shows through (what the user must not see).
RUST_PATH = re.compile(r"\.rs\b|\.cargo|\bsrc/\S+\.rs")
ZENOH_ERRORS = [
    "Can not create a new TCP listener bound to tcp/127.0.0.1:36333: [127.0.0.1:36333: Address "
    "already in use (os error 98) at /root/.cargo/git/checkouts/zenoh-9c599d5ef3e0480e/cc83980/"
    "io/zenoh-link-commons/src/tcp.rs:61.] at /root/.cargo/git/checkouts/zenoh-9c599d5ef3e0480e/"
    "cc83980/io/zenoh-links/zenoh-link-tcp/src/unicast.rs:338.",
    "Unable to connect to any of [Single(tcp/127.0.0.1:1)]. Timeout! at /root/.cargo/git/"
    "checkouts/zenoh-9c599d5ef3e0480e/cc83980/zenoh/src/net/runtime/orchestrator.rs:388.",
    "invalid endpoint (/root/.cargo/registry/src/index/zenoh-protocol/src/endpoint.rs:123)",
]


def wait_until(predicate, timeout_s: float, poll_s: float = 0.01) -> bool:
    """Poll ``predicate`` until it holds or the deadline passes; its last value."""
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        if predicate():
            return True
        time.sleep(poll_s)
    return bool(predicate())


def signal_and_wait(sup, sig: int, poll_s: float) -> tuple:
    """Send ``sig`` to a supervisor and wait for all of its processes to be gone.

    Returns its exit code, whether all were gone, and the time that took [s].
    """
    t0 = time.monotonic()
    os.kill(sup.proc.pid, sig)
    ok = wait_until(sup.all_gone, 60, poll_s)
    stop_s = time.monotonic() - t0
    return sup.proc.wait(timeout=10), ok, stop_s


def gone(pid: int) -> bool:
    """The process has exited (a zombie waiting for its new parent counts as gone)."""
    try:
        return psutil.Process(pid).status() == psutil.STATUS_ZOMBIE
    except psutil.NoSuchProcess:
        return True


class Supervised:
    """A supervisor subprocess (``python -m MODULE ...``) in its own session, stderr to a file.

    Its descendants seen by :meth:`descendants` are killed with it at the end, whatever
    happened, so a failing test leaves nothing running.
    """

    def __init__(self, argv: list[str], out: Path, name: str) -> None:
        self.err_path = out / f"{name}.stderr"
        with self.err_path.open("w") as err:
            self.proc = subprocess.Popen(
                [PY, "-m", *argv], stdout=subprocess.DEVNULL, stderr=err, start_new_session=True
            )
        self.seen: dict[int, str] = {}

    def stderr(self) -> str:
        return self.err_path.read_text(errors="replace")

    def descendants(self) -> dict[int, str]:
        """Pid -> command line of every descendant now (remembered for the clean-up)."""
        with contextlib.suppress(psutil.NoSuchProcess):
            for p in psutil.Process(self.proc.pid).children(recursive=True):
                with contextlib.suppress(psutil.NoSuchProcess):
                    self.seen[p.pid] = " ".join(p.cmdline())
        return dict(self.seen)

    def all_gone(self) -> bool:
        return gone(self.proc.pid) and all(gone(pid) for pid in self.seen)

    def __enter__(self) -> Supervised:
        return self

    def __exit__(self, *exc: object) -> None:
        for pid in [self.proc.pid, *self.seen]:
            for kill in (os.killpg, os.kill):
                with contextlib.suppress(ProcessLookupError, PermissionError):
                    kill(pid, signal.SIGKILL)
        with contextlib.suppress(subprocess.TimeoutExpired):
            self.proc.wait(timeout=10)


def finalized(path: Path) -> tuple[bool, int]:
    """(the MCAP file is finalized, its record count)."""
    records = iter_records(path)
    try:
        return records.status.finalized, sum(1 for _ in records)
    finally:
        records.close()


# -- teleop-demo ----------------------------------------------------------------------


def run_demo_stop(out: Path, sig: int, poll_s: float = 0.01) -> dict:
    """Start ``teleop-demo``, send ``sig`` once its master runs, wait for every process to go.

    Returns:
        ``rc``, ``stderr``, ``children`` (role of each child), ``phases`` (its progress
        lines), ``gone`` (whether all went), ``stop_s`` (signal to the last one gone [s]).
    """
    argv = ["tools.demo", "--out", str(out / "run"), "--listen", f"tcp/127.0.0.1:{free_port()}"]
    argv += ["--duration-s", "60", "--rt-priority", "0"]
    with Supervised(argv, out, "demo") as demo:
        # the event: the master runs its reference, so all three are up and recording
        running = "teleop-demo: running "
        assert wait_until(lambda: running in demo.stderr() or demo.proc.poll() is not None, 120)
        assert demo.proc.poll() is None, demo.stderr()
        children = demo.descendants()
        rc, ok, stop_s = signal_and_wait(demo, sig, poll_s)
    return {
        "rc": rc,
        "stderr": demo.stderr(),
        "children": sorted(STATIONS[m] for c in children.values() for m in STATIONS if m in c),
        "phases": re.findall(r"teleop-demo: (starting \w+|running)", demo.stderr()),
        "gone": ok,
        "stop_s": stop_s,
    }


@pytest.mark.slow
@pytest.mark.parametrize("sig", SIGNALS, ids=lambda s: s.name)
def test_demo_processes_end_with_the_demo_and_leave_finalized_logs(tmp_path, sig):
    r = run_demo_stop(tmp_path, sig)
    assert r["children"] == ["master", "relay", "slave"]
    assert r["phases"] == ["starting relay", "starting slave", "starting master", "running"]
    assert r["gone"], r["stderr"]
    assert r["rc"] == (-signal.SIGKILL if sig == signal.SIGKILL else 130), r["stderr"]
    out = tmp_path / "run"
    for name in ("relay", "slave", "master"):
        ok, _ = finalized(out / f"{name}.mcap")  # read to the end (may be empty: killed at once)
        assert ok, f"{name}.mcap not finalized"
    # each station ended through its normal shutdown (the summary it prints at the end)
    for station in ("master", "slave"):
        assert f"teleop-{station} timing:" in (out / f"{station}.stdout").read_text()


@pytest.mark.slow
def test_demo_reports_a_relay_that_cannot_start_at_once(tmp_path):
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        argv = ["tools.demo", "--out", str(tmp_path / "run"), "--listen", f"tcp/127.0.0.1:{port}"]
        with Supervised(argv, tmp_path, "demo") as demo:
            assert wait_until(lambda: demo.proc.poll() is not None, 60), demo.stderr()
            demo.descendants()
            assert wait_until(demo.all_gone, 30)
    assert demo.proc.returncode == 1
    errors = [ln for ln in demo.stderr().splitlines() if ": error: " in ln]
    assert len(errors) == 1, demo.stderr()
    assert errors[0].startswith("teleop-demo: error: teleop-netem exited with 1")
    assert "Address already in use" in errors[0]
    assert not RUST_PATH.search(demo.stderr())


# -- teleop-sweep ---------------------------------------------------------------------


def run_sweep_stop(out: Path, sig: int, poll_s: float = 0.01) -> dict:
    """Start ``teleop-sweep`` on a local cluster of 2, send ``sig`` while both workers run a
    case, wait for every process to go.

    Returns:
        ``rc``, ``stderr``, ``processes`` (what ran under the sweep), ``gone``, ``stop_s``
        (signal to the last one gone [s]), ``csv`` (whether a sweep.csv was written).
    """
    folder = out / "sweep"
    argv = ["tools.sweep", "--methods", "smo", "--delays", "constant:0.1", "--seeds", "0,1,2,3"]
    argv += ["--duration-s", "300", "--workers", "2", "--quiet", "--no-map", "--out", str(folder)]
    with Supervised(argv, out, "sweep") as sweep:

        def workers() -> list[psutil.Process]:
            found = []
            for pid, cmd in sweep.descendants().items():
                with contextlib.suppress(psutil.NoSuchProcess):
                    if "spawn_main" in cmd and not gone(pid):
                        found.append(psutil.Process(pid))
            return found

        def cpu_s(p: psutil.Process) -> float:
            try:
                return p.cpu_times().user
            except psutil.NoSuchProcess:
                return 0.0

        def submitted() -> bool:
            return (folder / "sweep.csv.partial").exists() and len(workers()) == 2

        assert wait_until(lambda: submitted() or sweep.proc.poll() is not None, 120)
        assert sweep.proc.poll() is None, sweep.stderr()
        # the event: both workers compute (0.5 s of CPU each since the cases went out)
        start = {p.pid: cpu_s(p) for p in workers()}
        assert wait_until(lambda: all(cpu_s(p) > start[p.pid] + 0.5 for p in workers()), 60)
        rc, ok, stop_s = signal_and_wait(sweep, sig, poll_s)
    return {
        "rc": rc,
        "stderr": sweep.stderr(),
        "processes": sorted(sweep.seen.values()),
        "gone": ok,
        "stop_s": stop_s,
        "csv": (folder / "sweep.csv").exists(),
    }


@pytest.mark.slow
@pytest.mark.parametrize("sig", SIGNALS, ids=lambda s: s.name)
def test_sweep_leaves_no_dask_process(tmp_path, sig):
    r = run_sweep_stop(tmp_path, sig)
    assert r["gone"], r["processes"]
    assert r["rc"] == (-signal.SIGKILL if sig == signal.SIGKILL else 130), r["stderr"]
    if sig != signal.SIGKILL:
        assert r["stderr"].strip().splitlines()[-1] == "teleop-sweep: interrupted"
    assert not r["csv"]


# -- the mechanism --------------------------------------------------------------------

PARENT = textwrap.dedent(
    """
    import subprocess, sys, time
    from plumbing.supervise import child_env
    child = subprocess.Popen([sys.executable, "-c", sys.argv[1], sys.argv[2]], env=child_env())
    print(child.pid, flush=True)
    time.sleep(600)
    """
)
CHILD = textwrap.dedent(
    """
    import sys, threading
    from pathlib import Path
    from plumbing.realtime import install_shutdown_signals
    from plumbing.supervise import end_with_parent
    stop = threading.Event()
    install_shutdown_signals(stop.set)
    assert end_with_parent()
    Path(sys.argv[1] + ".armed").write_text("")
    while not stop.wait(0.05):
        pass
    Path(sys.argv[1]).write_text("clean")  # the normal shutdown path ran
    """
)


def test_a_child_ends_cleanly_when_its_parent_is_killed(tmp_path):
    flag = tmp_path / "child"
    parent = subprocess.Popen(
        [PY, "-c", PARENT, CHILD, str(flag)], stdout=subprocess.PIPE, text=True, cwd=ROOT
    )
    child_pid = None
    try:
        child_pid = int(parent.stdout.readline())
        assert wait_until(lambda: Path(f"{flag}.armed").exists() or gone(child_pid), 30)
        parent.kill()
        parent.wait(timeout=10)
        assert wait_until(lambda: gone(child_pid), 30)
        assert flag.read_text() == "clean"
    finally:
        parent.kill()
        if child_pid is not None:
            with contextlib.suppress(ProcessLookupError):
                os.kill(child_pid, signal.SIGKILL)


def test_end_with_parent_only_for_the_supervisors_own_children(monkeypatch):
    monkeypatch.delenv(PARENT_PID_ENV, raising=False)
    assert not end_with_parent()
    monkeypatch.setenv(PARENT_PID_ENV, "nonsense")
    assert not end_with_parent()
    # inherited from a grandparent that still runs (here: this very process, not our parent)
    monkeypatch.setenv(PARENT_PID_ENV, str(os.getpid()))
    assert not end_with_parent()
    assert child_env({"A": "1"}) == {"A": "1", PARENT_PID_ENV: str(os.getpid())}


# -- teleop-master --wait-for-slave-s -------------------------------------------------


def master(argv: list[str], tmp_path: Path) -> subprocess.CompletedProcess:
    record = ["--record", str(tmp_path / "master.mcap")]
    return subprocess.run(
        [PY, "-m", "master_station.station", *argv, *record],
        capture_output=True,
        text=True,
        timeout=60,
        cwd=tmp_path,
    )


def test_master_gives_up_without_a_relay(tmp_path):
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    r = master(["--connect", endpoint, "--wait-for-slave-s", "1"], tmp_path)
    assert r.returncode == 1, r.stderr
    errors = [ln for ln in r.stderr.splitlines() if "error" in ln]
    assert errors == [f"teleop-master: error: no relay answered at {endpoint} within 1 s"]
    assert finalized(tmp_path / "master.mcap")[0]


def test_master_gives_up_without_a_slave(tmp_path):
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    relay = RelayProcess(["--listen", endpoint])
    try:
        relay.wait_ready(60)
        r = master(["--connect", endpoint, "--wait-for-slave-s", "1"], tmp_path)
    finally:
        relay.kill()
    assert r.returncode == 1, r.stderr
    errors = [ln for ln in r.stderr.splitlines() if "error" in ln]
    assert errors == ["teleop-master: error: no slave appeared within 1 s"]


# -- one-line errors ------------------------------------------------------------------


@pytest.mark.parametrize("text", ZENOH_ERRORS)
def test_error_text_drops_rust_source_paths(text):
    line = error_text(text)
    assert not RUST_PATH.search(line), line
    assert "\n" not in line
    assert line.split()[:2] == text.split()[:2]  # the message itself stays


def test_error_text_keeps_ordinary_words():
    assert error_text("no file at /tmp/data.rsx, retry at 5 s") == (
        "no file at /tmp/data.rsx, retry at 5 s"
    )
    assert error_text("two\nlines") == "two lines"
    assert error_text(OSError()) == "OSError"


def test_guarded_prints_one_line_without_rust_paths(capsys):
    def body() -> int:
        raise OSError(ZENOH_ERRORS[1])

    assert guarded("teleop-x", body) == 1
    assert capsys.readouterr().err == (
        "teleop-x: error: Unable to connect to any of [Single(tcp/127.0.0.1:1)]. Timeout!\n"
    )


def test_relay_on_a_port_in_use_says_so_in_one_line(tmp_path):
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        endpoint = f"tcp/127.0.0.1:{taken.getsockname()[1]}"
        error = one_error_line(["--listen", endpoint, "--record", str(tmp_path / "r.mcap")])
    assert error.startswith(f"teleop-netem: error: cannot open zenoh router on {endpoint}: ")
    assert "Address already in use" in error


def test_netem_set_without_a_relay_says_so_in_one_line():
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    error = one_error_line(
        ["set", "--connect", endpoint, "--delay", "constant:0.1", "--timeout-s", "1"]
    )
    assert error.startswith(f"teleop-netem: error: cannot connect to relay at {endpoint}: ")


def one_error_line(args: list[str]) -> str:
    """Run ``teleop-netem ARGS``: exit 1 with one error line, no Rust source path."""
    r = subprocess.run([PY, "-m", "netem.relay", *args], capture_output=True, text=True, timeout=60)
    assert r.returncode == 1
    errors = [ln for ln in r.stderr.splitlines() if ": error: " in ln]
    assert len(errors) == 1, r.stderr
    assert not RUST_PATH.search(r.stderr), r.stderr
    return errors[0]


# -- zero torque at the end of a station's loop ---------------------------------------


class TorqueLog:
    """A device that stands still and keeps every torque it is given."""

    def __init__(self) -> None:
        self.applied: list[tuple[float, float]] = []
        self.reading = DeviceReading(
            (0.0, 0.0), (0.0, 0.0), (0.0, 0.0), (0.0, 0.0), (0.0, 0.0), (0.0, 0.0), (0.0, 0.0)
        )

    def read(self) -> DeviceReading:
        return self.reading

    def apply(self, tau_nm) -> None:
        self.applied.append((float(tau_nm[0]), float(tau_nm[1])))

    def close(self) -> None:
        self.applied.append("closed")


class Encoded:
    def encode(self) -> bytes:
        return b"\x00" * 8


class NoPublisher:
    def put(self, data: bytes) -> None:
        pass


def shell(tmp_path: Path) -> Station:
    """A slave station's shell without zenoh: an inbox nobody fills, a publisher to nowhere."""
    k = keys("zero")
    args = argparse.Namespace(record=str(tmp_path / "s.mcap"), live=None, rt_priority=0)
    channels = Channels(
        (k.m2s_delivered, Command),
        (k.s2m_sent, Feedback),
        (k.slave_state, SlaveState),
        (k.slave_playout, PlayoutState),
    )
    station = Station("teleop-slave", args, None, channels, 1_000_000, {})
    station.inbox = Inbox(Command)
    station.pub = NoPublisher()
    return station


class FailingDevice(TorqueLog):
    """A device whose ``apply`` (a driver's bus) or ``read`` (its model) fails at period 3."""

    def __init__(self, fails: str) -> None:
        super().__init__()
        self.fails = fails
        self.periods = 0

    def read(self) -> DeviceReading:
        if self.fails == "read" and self.periods == 2:
            raise ValueError("the model failed: non-finite state")
        return self.reading

    def apply(self, tau_nm) -> None:
        self.periods += 1
        if self.fails == "apply" and self.periods == 3:
            raise OSError("the bus is gone")
        super().apply(tau_nm)


@pytest.mark.parametrize("fails", ["apply", "read"])
def test_a_failing_device_is_still_stopped_and_closed(tmp_path, fails):
    station = shell(tmp_path)
    device = FailingDevice(fails)

    def step(t_ns, late_ns, arrivals, reading):
        return (1.0, -2.0), Encoded(), Encoded(), Encoded()

    try:
        with pytest.raises(OSError if fails == "apply" else ValueError):
            station.run(step, device, n_max=5)
    finally:
        station.close()
    # two periods' torques; the failed apply (or the period whose reading failed) sent
    # nothing; then zero torque and close, once
    assert device.applied == [(1.0, -2.0)] * 2 + [(0.0, 0.0), "closed"]


@pytest.mark.parametrize("ending", ["periods", "signal", "error"])
def test_the_loop_ends_with_zero_torque(tmp_path, ending):
    station = shell(tmp_path)
    device = TorqueLog()
    k = [0]

    def step(t_ns, late_ns, arrivals, reading):
        k[0] += 1
        if ending == "signal" and k[0] == 3:
            station.stop.set()  # what SIGINT/SIGTERM does
        if ending == "error" and k[0] == 3:
            raise FloatingPointError("the period failed")
        return (1.0, -2.0), Encoded(), Encoded(), Encoded()

    try:
        if ending == "error":
            with pytest.raises(FloatingPointError):
                station.run(step, device, n_max=5)
        else:
            station.run(step, device, n_max=5)
    finally:
        station.close()
    torques = {"periods": 5, "signal": 3, "error": 2}[ending]
    assert device.applied == [(1.0, -2.0)] * torques + [(0.0, 0.0), "closed"]
    station.stop_device(device)  # the station's exit path again: once is enough
    assert device.applied[-2:] == [(0.0, 0.0), "closed"]
    assert device.applied.count("closed") == 1


def test_a_station_stopped_before_its_loop_still_stops_its_device(tmp_path):
    station = shell(tmp_path)
    device = TorqueLog()
    try:
        station.stop_device(device)  # what the stations' exit path does (connect failed)
    finally:
        station.close()
    assert device.applied == [(0.0, 0.0), "closed"]
