"""Faults on real processes: relay restart, partition, SIGKILL, command flood.

Each test starts ``teleop-netem``, ``teleop-slave`` and ``teleop-master`` (own sessions,
unique ports or private namespaces), injects one fault, and judges the run from the
processes' MCAP logs and exit summaries. One host shares ``time.monotonic_ns()`` across
processes (and network namespaces), so the test's fault times and the logs' stamps are on
one time axis; a slave in a shifted time namespace is corrected by its known offset.
Every process and namespace is removed in ``finally``.
"""

from __future__ import annotations

import bisect
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from test_netns import PORT, RELAY_M, RELAY_S, NsProc, _exe, _ip, three_hosts  # noqa: F401
from test_stations import Proc, held, records, wait_for, watchdog_onset

from common.messages import keys
from netem.probe import free_port
from netem.relay import DEFAULT_MAX_RATE_HZ
from plumbing.logread import decode_record, iter_records, read_metadata
from plumbing.zenoh_io import LEASE_MS

PAIR = "f1"
K = keys(PAIR)
DELAY = "constant:0.05"
WATCHDOG_S = 0.2
SETS = [f"safety.watchdog_s={WATCHDOG_S}"]
RT = ["--rt-priority", "10"]
NS = 1_000_000_000
WATCHDOG_NS = round(WATCHDOG_S * NS)
LIMIT_HZ = DEFAULT_MAX_RATE_HZ  # the relay's rate limit per stream [1/s]
LEASE_NS = LEASE_MS * 1_000_000


def _sets(extra: list[str] = ()) -> list[str]:
    return [a for kv in (*SETS, *extra) for a in ("--set", kv)]


def relay_args(ep: str, record: Path, *extra: str) -> list[str]:
    return [
        "netem.relay",
        "--listen",
        ep,
        "--delay",
        DELAY,
        *RT,
        "--record",
        str(record),
        *extra,
    ]


def slave_args(ep: str, record: Path) -> list[str]:
    return ["slave_station.station", "--connect", ep, "--pair", PAIR, *_sets(), *RT] + [
        "--record",
        str(record),
    ]


def master_args(ep: str, record: Path, draw_s: float, hold_s: float) -> list[str]:
    ref = _sets([f"reference.draw_s={draw_s}", f"reference.hold_s={hold_s}"])
    return ["master_station.station", "--connect", ep, "--pair", PAIR, *ref, *RT] + [
        "--delay",
        DELAY,
        "--wait-for-slave-s",
        "30",
        "--record",
        str(record),
    ]


def events(path: Path) -> list[tuple[int, str]]:
    """(log time [ns], text) of the ``/log`` events of a log."""
    return [
        (r.log_time_ns, decode_record(r.topic, r.data, r.schema_name)["message"])
        for r in iter_records(path, ["/log"])
    ]


def topic_counts(path: Path) -> tuple[dict[str, int], bool]:
    """Messages per topic of a log, and whether it was finalized."""
    recs = iter_records(path)
    counts: dict[str, int] = {}
    for r in recs:
        counts[r.topic] = counts.get(r.topic, 0) + 1
    return counts, recs.status.finalized


_SLAVE_RE = re.compile(
    r"recorded (\d+) feedback, (\d+) states, (\d+) commands received "
    r"\(recorder wrote (\d+), dropped (\d+)\)"
)
_MASTER_RE = re.compile(
    r"recorded (\d+) commands, (\d+) states, (\d+) feedback received "
    r"\(recorder wrote (\d+), dropped (\d+)\)"
)


def check_station_logs(out: str, path: Path, role: str) -> dict[str, int]:
    """The station's exit summary and its log agree message for message."""
    m = (_SLAVE_RE if role == "slave" else _MASTER_RE).search(out)
    assert m, out
    sent, states, received, wrote, dropped = map(int, m.groups())
    counts, finalized = topic_counts(path)
    assert finalized
    assert dropped == 0
    if role == "slave":
        expect = {K.s2m_sent: sent, K.slave_state: states, K.m2s_delivered: received}
    else:
        expect = {K.m2s_sent: sent, K.master_state: states, K.s2m_delivered: received}
    for topic, n in expect.items():
        assert counts.get(topic, 0) == n, (topic, counts, m.group(0))
    assert sum(counts.values()) == wrote, (counts, wrote)
    return counts


def hold_and_resume(
    states: list, t_fault_ns: int, t_back_ns: int, offset_ns: int = 0
) -> dict[str, float]:
    """Check the slave's one hold across a fault; returns its timing figures [s].

    The slave tracked up to the fault, then held exactly once: from the period the
    watchdog rule names (:func:`test_stations.watchdog_onset`), while the network was
    still down, without interruption until it applied a new command after the return.

    Args:
        states: SlaveState messages of the run, in order.
        t_fault_ns: When the fault began (test clock). [ns]
        t_back_ns: When the network came back (test clock). [ns]
        offset_ns: Slave clock minus test clock. [ns]
    """
    t = [s.stamp_ns - offset_ns for s in states]
    i_fault = bisect.bisect_left(t, t_fault_ns)
    last_seq = max(s.cmd_seq for s in states[:i_fault])
    assert last_seq > 500, "the slave did not track before the fault"
    assert not held(states[i_fault - 1]), "the slave was holding before the fault"
    i_res = next(
        (
            i
            for i in range(i_fault, len(states))
            if t[i] >= t_back_ns and states[i].cmd_seq > last_seq and not held(states[i])
        ),
        None,
    )
    assert i_res is not None, "the slave never applied a new command after the return"
    onsets = [i for i in range(i_fault, i_res) if held(states[i]) and not held(states[i - 1])]
    assert len(onsets) == 1, f"{len(onsets)} holds between the fault and the resumption"
    i_hold = onsets[0]
    assert all(held(s) for s in states[i_hold:i_res])  # held until the new commands
    t_apply = watchdog_onset(states, i_hold, WATCHDOG_NS)
    assert t[i_hold] < t_back_ns, "the slave did not hold while the network was down"
    hold, resumed = states[i_hold], states[i_res]
    return {
        "hold_onset_s": (t[i_hold] - t_fault_ns) / NS,
        "hold_after_last_apply_s": (hold.stamp_ns - hold.loop_late_ns - t_apply) / NS,
        "resume_s": (t[i_res] - t_back_ns) / NS,
        "held_s": (resumed.stamp_ns - hold.stamp_ns) / NS,
        "last_seq_before": last_seq,
        "first_seq_after": resumed.cmd_seq,
    }


def relay_started_ns(path: Path) -> int:
    """Log time of the relay's "relay started" event (its subscribers are declared). [ns]"""
    return next(t for t, text in events(path) if text.startswith("relay started"))


def run_relay_restart(out: Path) -> dict:
    """Relay SIGKILLed 2 s into the master's run, a new one started 1.5 s later.

    Returns the times of the fault (``t_kill``, ``t_spawn``, ``t_back``: the new relay's
    "relay started" event) [ns], the slave's states and the stations' log checks.
    """
    ep = f"tcp/127.0.0.1:{free_port()}"
    procs: list[Proc] = []
    try:
        relay1 = Proc(relay_args(ep, out / "relay1.mcap"), out, "relay1")
        procs.append(relay1)
        slave = Proc(slave_args(ep, out / "slave.mcap"), out, "slave")
        procs.append(slave)
        master = Proc(master_args(ep, out / "master.mcap", 6, 2), out, "master")
        procs.append(master)
        assert wait_for(lambda: "slave present; running" in master.stderr(), 20), master.stderr()
        time.sleep(2.0)
        t_kill = time.monotonic_ns()
        relay1.stop(signal.SIGKILL)
        time.sleep(1.5)
        t_spawn = time.monotonic_ns()
        relay2 = Proc(relay_args(ep, out / "relay2.mcap"), out, "relay2")
        procs.append(relay2)
        assert master.proc.wait(timeout=30) == 0, master.stderr()
        time.sleep(0.3)
        assert slave.stop() == 0, slave.stderr()
        assert relay2.stop() == 0, relay2.stderr()
    finally:
        for p in procs:
            p.kill()
    return {
        "t_kill": t_kill,
        "t_spawn": t_spawn,
        "t_back": relay_started_ns(out / "relay2.mcap"),
        "states": [m for _, m in records(out / "slave.mcap", K.slave_state)],
        "slave_log": check_station_logs(slave.out_path.read_text(), out / "slave.mcap", "slave"),
        "master_log": check_station_logs(
            master.out_path.read_text(), out / "master.mcap", "master"
        ),
        "stderr": slave.stderr() + master.stderr(),
    }


def relay_restart_figures(run: dict) -> dict:
    """Check the hold across the relay's restart; its figures [s]."""
    r = hold_and_resume(run["states"], run["t_kill"], run["t_back"])
    assert run["t_spawn"] < run["t_back"]
    r["relay_start_s"] = (run["t_back"] - run["t_spawn"]) / NS
    return r


@pytest.mark.slow
def test_relay_killed_and_restarted(tmp_path):
    run = run_relay_restart(tmp_path)
    # one hold, from the watchdog's period while the relay was gone, until the slave
    # applied the master's new commands through the new relay
    r = relay_restart_figures(run)
    print(f"relay restart: {r}")
    print(f"slave log {run['slave_log']}\nmaster log {run['master_log']}")
    print(run["stderr"])


def _unshare_time_ok() -> bool:
    try:
        r = subprocess.run(
            ["unshare", "--time", "--monotonic", "5000", "true"], capture_output=True, timeout=10
        )
    except (OSError, subprocess.SubprocessError):
        return False
    return r.returncode == 0


def _py(module_args: list[str]) -> list[str]:
    return [sys.executable, "-m", *module_args]


def run_partition(names: dict[str, str], procs: list, out: Path, clock_shift_s: int) -> dict:
    """Relay, slave and master on three hosts; the slave's link down for 1.5 s.

    Args:
        names: The namespaces (``test_netns.network_namespaces``).
        procs: Their process list (stopped by its owner).
        out: Folder for the logs.
        clock_shift_s: The slave's monotonic clock shift (``unshare --time``). [s]

    Returns:
        Fault times [ns], the slave's states, the master's events and feedback times, the
        log checks and the processes' output.
    """
    m, r, s = names["master"], names["relay"], names["slave"]
    ep_s, ep_m = f"tcp/{RELAY_S}:{PORT}", f"tcp/{RELAY_M}:{PORT}"
    shift = ["unshare", "--time", "--monotonic", str(clock_shift_s)] if clock_shift_s else []
    relay = NsProc(r, _py(relay_args(f"tcp/0.0.0.0:{PORT}", out / "relay.mcap")), out, "relay")
    procs.append(relay)
    slave = NsProc(s, shift + _py(slave_args(ep_s, out / "slave.mcap")), out, "slave")
    procs.append(slave)
    master = NsProc(m, _py(master_args(ep_m, out / "master.mcap", 5, 2)), out, "master")
    procs.append(master)
    assert wait_for(lambda: "slave present; running" in master.stderr(), 30), master.stderr()
    time.sleep(2.0)
    t_down = time.monotonic_ns()
    _ip("-n", s, "link", "set", "s0", "down")
    time.sleep(1.5)
    _ip("-n", s, "link", "set", "s0", "up")
    t_up = time.monotonic_ns()
    assert master.proc.wait(timeout=30) == 0, master.stderr()
    time.sleep(0.3)
    assert slave.stop() == 0, slave.stderr()
    assert relay.stop() == 0, relay.stderr()
    ev = events(out / "master.mcap")
    return {
        "t_down": t_down,
        "t_up": t_up,
        "offset_ns": clock_shift_s * NS,
        "states": [m for _, m in records(out / "slave.mcap", K.slave_state)],
        "gone": [t for t, text in ev if text.startswith("slave gone")],
        "back": [t for t, text in ev if text.startswith("slave back")],
        "feedback": [t for t, _ in records(out / "master.mcap", K.s2m_delivered)],
        "slave_log": check_station_logs(slave.out_path.read_text(), out / "slave.mcap", "slave"),
        "master_log": check_station_logs(
            master.out_path.read_text(), out / "master.mcap", "master"
        ),
        "output": "\n".join(
            [slave.stderr(), master.stderr()]
            + [p.out_path.read_text() for p in (slave, master, relay)]
        ),
    }


def partition_figures(run: dict) -> dict:
    """Check the order of the partition's events; their figures [s]."""
    t_down, t_up, states = run["t_down"], run["t_up"], run["states"]
    assert states[0].stamp_ns - run["offset_ns"] < t_down < states[-1].stamp_ns - run["offset_ns"]
    res = hold_and_resume(states, t_down, t_up, run["offset_ns"])
    # The master saw the slave go after the link went down, through the 1 s lease (zenoh's
    # default 10 s would outlast the 1.5 s partition: no event at all), and come back
    # after the heal; then feedback flowed again.
    gone = [t for t in run["gone"] if t > t_down]
    assert gone, run["output"]
    back = [t for t in run["back"] if t > gone[0]]
    assert back, run["output"]
    assert t_up < back[0]
    fb_after = [t for t in run["feedback"] if t > t_up]
    assert fb_after, "no feedback reached the master after the heal"
    res["master_sees_slave_gone_s"] = (gone[0] - t_down) / NS
    res["master_sees_slave_back_s"] = (back[0] - t_up) / NS
    res["feedback_back_s"] = (fb_after[0] - t_up) / NS
    return res


@pytest.mark.netns
@pytest.mark.slow
@pytest.mark.parametrize("clock_shift_s", [0, 5000], ids=["same-clock", "slave-clock+5000s"])
def test_partition_of_the_slave_host(three_hosts, tmp_path, clock_shift_s):  # noqa: F811
    if clock_shift_s and not _unshare_time_ok():
        pytest.skip("no time namespaces (unshare --time)")
    names, procs = three_hosts
    run = run_partition(names, procs, tmp_path, clock_shift_s)
    # the shift is in effect: the slave's first state is within a minute of the test's
    # clock plus the shift (the run takes seconds, the shift is 5000 s)
    assert abs(run["states"][0].stamp_ns - run["offset_ns"] - run["t_down"]) < 60 * NS
    res = partition_figures(run)
    print(f"partition (slave clock {clock_shift_s:+d} s): {res}")
    print(f"slave log {run['slave_log']}\nmaster log {run['master_log']}")
    print(run["output"])
    # The shifted slave judged command age by transit time: nothing rejected as stale.
    assert run["states"][-1].rejected_total == 0


def killed_log(path: Path, topic: str, t_kill_ns: int) -> dict[str, float]:
    """A SIGKILLed station's log: readable, not finalized, every period up to its last flush.

    Returns the number of messages and the time from the last one to the kill. [s]
    """
    recs = iter_records(path, [topic])
    msgs = [(r.log_time_ns, decode_record(r.topic, r.data, r.schema_name)) for r in recs]
    assert not recs.status.finalized
    assert msgs, "nothing readable in the killed process's log"
    seqs = [m.seq for _, m in msgs]
    # what was lost is one tail: the log holds every period from the first to the last
    assert seqs == list(range(seqs[0], seqs[0] + len(seqs)))
    t_last = msgs[-1][0]
    assert t_last < t_kill_ns
    return {"messages": len(msgs), "missing_tail_s": (t_kill_ns - t_last) / NS}


def event_after(path: Path, prefix: str, t_ns: int) -> int | None:
    """Log time of the first ``/log`` event starting with ``prefix`` after ``t_ns``. [ns]"""
    times = [t for t, text in events(path) if text.startswith(prefix) and t > t_ns]
    return min(times) if times else None


def run_sigkill(out: Path) -> dict:
    """SIGKILL the slave 2 s into the run, start another; SIGKILL the master 2 s after.

    Returns the kill times [ns], the logs' events, the master's and slave 2's states and
    master's sent commands.
    """
    ep = f"tcp/127.0.0.1:{free_port()}"
    procs: list[Proc] = []
    try:
        relay = Proc(relay_args(ep, out / "relay.mcap"), out, "relay")
        procs.append(relay)
        slave1 = Proc(slave_args(ep, out / "slave1.mcap"), out, "slave1")
        procs.append(slave1)
        master = Proc(master_args(ep, out / "master.mcap", 20, 2), out, "master")
        procs.append(master)
        assert wait_for(lambda: "slave present; running" in master.stderr(), 20), master.stderr()
        time.sleep(2.0)
        t_kill_slave = time.monotonic_ns()
        slave1.stop(signal.SIGKILL)
        assert wait_for(lambda: "slave gone" in master.stderr(), 5), master.stderr()
        slave2 = Proc(slave_args(ep, out / "slave2.mcap"), out, "slave2")
        procs.append(slave2)
        assert wait_for(lambda: "slave back" in master.stderr(), 20), master.stderr()
        time.sleep(2.0)
        t_kill_master = time.monotonic_ns()
        master.stop(signal.SIGKILL)
        assert wait_for(lambda: slave2.stderr().count("master gone") >= 1, 5), slave2.stderr()
        time.sleep(0.5)
        assert slave2.stop() == 0, slave2.stderr()
        assert relay.stop() == 0, relay.stderr()
    finally:
        for p in procs:
            p.kill()
    mpath, s2path = out / "master.mcap", out / "slave2.mcap"
    return {
        "t_kill_slave": t_kill_slave,
        "t_kill_master": t_kill_master,
        "slave_gone": event_after(mpath, "slave gone", t_kill_slave),
        "slave_back": event_after(mpath, "slave back", t_kill_slave),
        "master_gone": event_after(s2path, "master gone", t_kill_master),
        "master_states": [m for _, m in records(mpath, K.master_state)],
        "master_sent": [m for _, m in records(mpath, K.m2s_sent)],
        "states2": [m for _, m in records(s2path, K.slave_state)],
        "killed_slave_log": killed_log(out / "slave1.mcap", K.slave_state, t_kill_slave),
        "killed_master_log": killed_log(mpath, K.master_state, t_kill_master),
        "slave2_log": check_station_logs(slave2.out_path.read_text(), s2path, "slave"),
    }


def sigkill_figures(run: dict) -> dict:
    """Check what the survivors did after each SIGKILL; the figures [s]."""
    t_ks, t_km = run["t_kill_slave"], run["t_kill_master"]
    gone, back = run["slave_gone"], run["slave_back"]
    # master: saw the slave die through liveliness (the kernel closes the socket: well
    # within one lease, which is what a vanished link would take), then the new one come
    assert gone is not None
    assert back is not None
    assert t_ks < gone < t_ks + LEASE_NS
    assert gone < back
    # ... and kept its loop and kept sending in between: every period, every command
    periods = [m.seq for m in run["master_states"] if gone < m.stamp_ns < back]
    sent = [c.seq for c in run["master_sent"] if gone < c.stamp_ns < back]
    assert sent, "the master sent nothing while the slave was gone"
    assert periods == list(range(periods[0], periods[0] + len(periods)))
    assert sent == list(range(sent[0], sent[0] + len(sent)))
    # slave 2 took the master's commands up
    states2 = run["states2"]
    tracking = [s for s in states2 if s.cmd_seq >= 0 and not held(s)]
    assert len(tracking) > 1000
    # slave 2: saw the master die through liveliness, then held (watchdog) for good
    m_gone = run["master_gone"]
    assert m_gone is not None
    assert t_km < m_gone < t_km + LEASE_NS
    i_hold = next((i for i, s in enumerate(states2) if s.stamp_ns > t_km and held(s)), None)
    assert i_hold is not None, "slave 2 never held after the master was killed"
    watchdog_onset(states2, i_hold, WATCHDOG_NS)
    assert all(held(s) for s in states2[i_hold:])
    # the killed processes' logs hold every period up to their last flush
    for key in ("killed_slave_log", "killed_master_log"):
        assert run[key]["messages"] > 1000
    return {
        "master_sees_slave_gone_s": (gone - t_ks) / NS,
        "slave_sees_master_gone_s": (m_gone - t_km) / NS,
        "slave_hold_onset_s": (states2[i_hold].stamp_ns - t_km) / NS,
        "killed_slave_log_tail_s": run["killed_slave_log"]["missing_tail_s"],
        "killed_master_log_tail_s": run["killed_master_log"]["missing_tail_s"],
    }


@pytest.mark.slow
def test_sigkill_slave_then_master(tmp_path):
    run = run_sigkill(tmp_path)
    res = sigkill_figures(run)
    print(f"sigkill: {res}")
    print(f"slave 2 log {run['slave2_log']}")


ROGUE = r"""
import json, sys, time, zenoh
from common.messages import Command
ep, key, rate_hz, duration_s = sys.argv[1], sys.argv[2], float(sys.argv[3]), float(sys.argv[4])
conf = zenoh.Config()
conf.insert_json5("mode", '"client"')
conf.insert_json5("connect/endpoints", json.dumps([ep]))
conf.insert_json5("scouting/multicast/enabled", "false")
# Encoded up front (stamps at the planned send times), so that the rogue's own CPU use on
# this shared host is the puts, not the encoding.
per_tick = round(rate_hz / 1000)  # bursts of per_tick every 1 ms
t = time.monotonic_ns() + 1_000_000_000
total = int(rate_hz * duration_s)
payloads = [
    Command(stamp_ns=t + (n // per_tick) * 1_000_000, epoch=12345, seq=n, tau_nm=(0.0, 0.0),
            q_ref_rad=(0.1, 0.2), dq_ref_rad_s=(0.0, 0.0), kp_nm_per_rad=(1.0, 1.0),
            kd_nms_per_rad=(0.1, 0.1), flags=1, wave_u=(0.0, 0.0), wave_b_nms_per_rad=(0.0, 0.0),
            energy_j=0.0).encode()
    for n in range(total)
]
with zenoh.open(conf) as s:
    pub = s.declare_publisher(key, express=True)
    put = pub.put
    d = t - time.monotonic_ns()
    if d > 0:
        time.sleep(d * 1e-9)
    n = 0
    print("flood start", time.monotonic_ns(), flush=True)
    while n < total:
        for _ in range(per_tick):
            put(payloads[n])
            n += 1
        t += 1_000_000
        d = t - time.monotonic_ns()
        if d > 0:
            time.sleep(d * 1e-9)
    print("flood end", time.monotonic_ns(), n, flush=True)
"""


ROGUE_RT = ["chrt", "-f", "5"] if shutil.which("chrt") and os.geteuid() == 0 else []


def vm_rss_kib(pid: int) -> int:
    """Resident set size of a process [KiB] (/proc/PID/status VmRSS)."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1])
    raise RuntimeError(f"no VmRSS for {pid}")


_TIMING_RE = re.compile(r"within \+-0\.5 ms ([0-9.]+) %")


def run_flood(out: Path, rate_hz: int = 10_000, flood_s: float = 3.0) -> dict:
    """A rogue client floods the master's command key while the stations run.

    Returns the figures of the run (``res``), the slave's log checks and the outputs.
    """
    ep = f"tcp/127.0.0.1:{free_port()}"
    procs: list[Proc] = []
    rss: list[tuple[int, int]] = []
    try:
        # default rate limit: 3000 Hz per stream, burst 200
        relay = Proc(relay_args(ep, out / "relay.mcap"), out, "relay")
        procs.append(relay)
        slave = Proc(slave_args(ep, out / "slave.mcap"), out, "slave")
        procs.append(slave)
        master = Proc(master_args(ep, out / "master.mcap", 7, 1), out, "master")
        procs.append(master)
        assert wait_for(lambda: "slave present; running" in master.stderr(), 20), master.stderr()
        time.sleep(1.5)
        rss.append((time.monotonic_ns(), vm_rss_kib(relay.proc.pid)))
        rogue = subprocess.Popen(
            # real-time below the stations and the relay: it gets its 10 kHz out on this
            # 2-core host without pre-empting the processes under test
            [*ROGUE_RT, sys.executable, "-c", ROGUE, ep, K.m2s_sent, str(rate_hz), str(flood_s)],
            stdout=subprocess.PIPE,
            text=True,
            start_new_session=True,
        )
        try:
            t_end = time.monotonic() + flood_s + 60
            while rogue.poll() is None and time.monotonic() < t_end:
                time.sleep(0.1)
                rss.append((time.monotonic_ns(), vm_rss_kib(relay.proc.pid)))
            out_rogue = rogue.communicate(timeout=10)[0]
        finally:
            if rogue.poll() is None:
                rogue.kill()
                rogue.wait(timeout=10)
        time.sleep(1.0)
        rss.append((time.monotonic_ns(), vm_rss_kib(relay.proc.pid)))
        assert master.proc.wait(timeout=30) == 0, master.stderr()
        time.sleep(0.3)
        assert slave.stop() == 0, slave.stderr()
        assert relay.stop() == 0, relay.stderr()
    finally:
        for p in procs:
            p.kill()

    start = re.search(r"flood start (\d+)", out_rogue)
    end = re.search(r"flood end (\d+) (\d+)", out_rogue)
    t0, t1, n_flood = int(start.group(1)), int(end.group(1)), int(end.group(2))
    states = [m for _, m in records(out / "slave.mcap", K.slave_state)]
    stamps = [s.stamp_ns for s in states if t0 <= s.stamp_ns <= t1 + int(0.2 * NS)]
    errs = [abs(b - a - 1_000_000) for a, b in zip(stamps, stamps[1:], strict=False)]
    slave_out = slave.out_path.read_text()
    relay_out = relay.out_path.read_text()
    shed = [int(x) for x in re.findall(r"m2s: in=\d+ .*? shed=(\d+)", relay_out)]
    # what the relay admitted on the command stream while the flood lasted (recorded on
    # arrival; shed messages are not recorded)
    admitted = [
        r.log_time_ns
        for r in iter_records(out / "relay.mcap", [K.m2s_sent])
        if t0 <= r.log_time_ns <= t1
    ]
    shed_events = [text for _, text in events(out / "relay.mcap") if text.startswith("shed")]
    epoch = int(read_metadata(out / "master.mcap")["station"]["epoch"])
    rx = [c for _, c in records(out / "slave.mcap", K.m2s_delivered)]
    in_flood = [c for c in rx if c.epoch == epoch and t0 <= c.stamp_ns <= t1]
    seq_gaps = [b.seq - a.seq for a, b in zip(in_flood, in_flood[1:], strict=False)]
    gaps = [b.stamp_ns - a.stamp_ns for a, b in zip(in_flood, in_flood[1:], strict=False)]
    fb = [f for _, f in records(out / "slave.mcap", K.s2m_sent)]
    res = {
        "relay_shed_m2s": shed[0],
        "relay_admitted_m2s_during_flood_hz": len(admitted) / ((t1 - t0) / NS),
        "relay_shed_events": len(shed_events),
        "master_commands_passed_during_flood": len(in_flood),
        "master_commands_passed_per_ms": len(in_flood) / ((t1 - t0) / 1e6),
        "master_command_max_seq_gap": max(seq_gaps),
        "master_command_max_gap_s": max(gaps) / NS,
        "slave_applied_epochs": {f.cmd_epoch for f in fb if f.cmd_seq >= 0},
        "master_epoch": epoch,
        "flood_rate_hz": n_flood / ((t1 - t0) / NS),
        "flood_messages": n_flood,
        "flood_messages_planned": int(rate_hz * flood_s),
        "slave_periods_within_0.5ms_during_flood": sum(e <= 500_000 for e in errs) / len(errs),
        "slave_periods_within_0.5ms_whole_run": float(_TIMING_RE.search(slave_out).group(1)) / 100,
        "relay_rss_kib_before": rss[0][1],
        "relay_rss_kib_peak": max(r for _, r in rss),
        "relay_rss_kib_after": rss[-1][1],
        "slave_rejected": states[-1].rejected_total,
    }
    check_station_logs(slave_out, out / "slave.mcap", "slave")
    check_station_logs(master.out_path.read_text(), out / "master.mcap", "master")
    return {"res": res, "output": "\n".join([relay_out, slave_out, master.out_path.read_text()])}


@pytest.mark.slow
def test_command_flood(tmp_path):
    run = run_flood(tmp_path)
    res = run["res"]
    print(f"flood: {res}")
    print(run["output"])
    assert res["flood_messages"] == res["flood_messages_planned"]  # the rogue sent them all
    # 30 000 in 3 s against a 3 kHz limit per stream. How many of them reach the relay
    # depends on the host (the rogue's zenoh drops what its TX queue cannot take: 13 000
    # on a loaded CI host); what must hold is the relay's part: the flood arrived above the
    # limit, the stream was held near the limit and the rest shed, reported once a second.
    flood_s = res["flood_messages"] / res["flood_rate_hz"]
    admitted_hz = res["relay_admitted_m2s_during_flood_hz"]
    arrived_hz = admitted_hz + res["relay_shed_m2s"] / flood_s
    assert arrived_hz > 1.5 * LIMIT_HZ, f"the flood never exceeded the limit: {res}"
    assert admitted_hz < 1.15 * LIMIT_HZ, res
    assert res["relay_shed_m2s"] > 0.8 * (arrived_hz - LIMIT_HZ) * flood_s, res
    assert res["relay_shed_events"] >= 2
    # random shedding: no run of the master's commands shed long enough for the watchdog
    # (counted in commands, one per master period, not in time)
    assert res["master_command_max_seq_gap"] < WATCHDOG_NS // 1_000_000 // 2
    assert res["slave_applied_epochs"] == {res["master_epoch"]}
    assert res["relay_rss_kib_peak"] - res["relay_rss_kib_before"] < 100 * 1024
