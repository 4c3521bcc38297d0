"""Faults on real processes: relay restart, partition, SIGKILL, command flood.

Each test starts ``teleop-netem``, ``teleop-slave`` and ``teleop-master`` (own sessions,
unique ports or private namespaces), injects one fault, and judges the run from the
processes' MCAP logs and exit summaries. One host shares ``time.monotonic_ns()`` across
processes (and network namespaces), so the test's fault times and the logs' stamps are on
one time axis; a slave in a shifted time namespace is corrected by its known offset.
Every process and namespace is removed in ``finally``.
"""

from __future__ import annotations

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
from test_stations import Proc, records, wait_for

from common.messages import FEEDBACK_FLAG_WATCHDOG_HOLD, keys
from netem.probe import free_port
from plumbing.logread import decode_record, iter_records, read_metadata

PAIR = "f1"
K = keys(PAIR)
DELAY = "constant:0.05"
WATCHDOG_S = 0.2
SETS = ["receiver.jitter_buffer_s=0.02", f"safety.watchdog_s={WATCHDOG_S}"]
RT = ["--rt-priority", "10"]
NS = 1_000_000_000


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
    """Hold onset after the fault and first applied new command after the return [s].

    Args:
        states: SlaveState messages of the run, in order.
        t_fault_ns: When the fault began (test clock). [ns]
        t_back_ns: When the network came back (test clock). [ns]
        offset_ns: Slave clock minus test clock. [ns]
    """
    before = [s for s in states if s.stamp_ns - offset_ns < t_fault_ns]
    last_seq = max(s.cmd_seq for s in before)
    assert last_seq > 500, "the slave did not track before the fault"
    after = [s for s in states if s.stamp_ns - offset_ns >= t_fault_ns]
    hold = next(s for s in after if s.flags & FEEDBACK_FLAG_WATCHDOG_HOLD)
    resumed = next(
        s
        for s in after
        if s.stamp_ns - offset_ns >= t_back_ns
        and s.cmd_seq > last_seq
        and not s.flags & FEEDBACK_FLAG_WATCHDOG_HOLD
    )
    # held without interruption from the onset until the new commands
    gap = [s for s in after if hold.stamp_ns <= s.stamp_ns < resumed.stamp_ns]
    assert all(s.flags & FEEDBACK_FLAG_WATCHDOG_HOLD for s in gap)
    return {
        "hold_onset_s": (hold.stamp_ns - offset_ns - t_fault_ns) / NS,
        "resume_s": (resumed.stamp_ns - offset_ns - t_back_ns) / NS,
        "held_s": (resumed.stamp_ns - hold.stamp_ns) / NS,
        "last_seq_before": last_seq,
        "first_seq_after": resumed.cmd_seq,
    }


def relay_started_ns(path: Path) -> int:
    """Log time of the relay's "relay started" event (its subscribers are declared). [ns]"""
    return next(t for t, text in events(path) if text.startswith("relay started"))


@pytest.mark.slow
def test_relay_killed_and_restarted(tmp_path):
    ep = f"tcp/127.0.0.1:{free_port()}"
    procs: list[Proc] = []
    try:
        relay1 = Proc(relay_args(ep, tmp_path / "relay1.mcap"), tmp_path, "relay1")
        procs.append(relay1)
        slave = Proc(slave_args(ep, tmp_path / "slave.mcap"), tmp_path, "slave")
        procs.append(slave)
        master = Proc(master_args(ep, tmp_path / "master.mcap", 6, 2), tmp_path, "master")
        procs.append(master)
        assert wait_for(lambda: "slave present; running" in master.stderr(), 20), master.stderr()
        time.sleep(2.0)
        t_kill = time.monotonic_ns()
        relay1.stop(signal.SIGKILL)
        time.sleep(1.5)
        t_spawn = time.monotonic_ns()
        relay2 = Proc(relay_args(ep, tmp_path / "relay2.mcap"), tmp_path, "relay2")
        procs.append(relay2)
        assert master.proc.wait(timeout=30) == 0, master.stderr()
        time.sleep(0.3)
        assert slave.stop() == 0, slave.stderr()
        assert relay2.stop() == 0, relay2.stderr()
    finally:
        for p in procs:
            p.kill()

    t_back = relay_started_ns(tmp_path / "relay2.mcap")
    states = [m for _, m in records(tmp_path / "slave.mcap", K.slave_state)]
    r = hold_and_resume(states, t_kill, t_back)
    r["relay_start_s"] = (t_back - t_spawn) / NS
    slave_counts = check_station_logs(slave.out_path.read_text(), tmp_path / "slave.mcap", "slave")
    master_counts = check_station_logs(
        master.out_path.read_text(), tmp_path / "master.mcap", "master"
    )
    print(f"relay restart: {r}")
    print(f"slave log {slave_counts}\nmaster log {master_counts}")
    print(slave.stderr())
    print(master.stderr())
    assert r["hold_onset_s"] <= WATCHDOG_S + 0.1
    assert r["resume_s"] < 1.0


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


@pytest.mark.netns
@pytest.mark.slow
@pytest.mark.parametrize("clock_shift_s", [0, 5000], ids=["same-clock", "slave-clock+5000s"])
def test_partition_of_the_slave_host(three_hosts, tmp_path, clock_shift_s):  # noqa: F811
    if clock_shift_s and not _unshare_time_ok():
        pytest.skip("no time namespaces (unshare --time)")
    names, procs = three_hosts
    m, r, s = names["master"], names["relay"], names["slave"]
    ep_s, ep_m = f"tcp/{RELAY_S}:{PORT}", f"tcp/{RELAY_M}:{PORT}"
    shift = ["unshare", "--time", "--monotonic", str(clock_shift_s)] if clock_shift_s else []
    relay = NsProc(
        r, _py(relay_args(f"tcp/0.0.0.0:{PORT}", tmp_path / "relay.mcap")), tmp_path, "relay"
    )
    procs.append(relay)
    slave = NsProc(s, shift + _py(slave_args(ep_s, tmp_path / "slave.mcap")), tmp_path, "slave")
    procs.append(slave)
    master = NsProc(m, _py(master_args(ep_m, tmp_path / "master.mcap", 5, 2)), tmp_path, "master")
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

    offset = clock_shift_s * NS
    states = [m for _, m in records(tmp_path / "slave.mcap", K.slave_state)]
    assert abs(states[0].stamp_ns - offset - t_down) < 60 * NS  # the shift is in effect
    res = hold_and_resume(states, t_down, t_up, offset)
    gone = [t for t, text in events(tmp_path / "master.mcap") if text.startswith("slave gone")]
    back = [t for t, text in events(tmp_path / "master.mcap") if text.startswith("slave back")]
    assert gone, master.stderr()
    assert back, master.stderr()
    res["master_sees_slave_gone_s"] = (gone[0] - t_down) / NS
    res["master_sees_slave_back_s"] = (back[0] - t_up) / NS
    # feedback flows again too: the first feedback the master receives after the heal
    fb_times = [t for t, _ in records(tmp_path / "master.mcap", K.s2m_delivered)]
    res["feedback_back_s"] = (min(t for t in fb_times if t > t_up) - t_up) / NS
    slave_counts = check_station_logs(slave.out_path.read_text(), tmp_path / "slave.mcap", "slave")
    master_counts = check_station_logs(
        master.out_path.read_text(), tmp_path / "master.mcap", "master"
    )
    print(f"partition (slave clock {clock_shift_s:+d} s): {res}")
    print(f"slave log {slave_counts}\nmaster log {master_counts}")
    print(slave.stderr(), master.stderr(), sep="\n")
    print(slave.out_path.read_text(), master.out_path.read_text(), relay.out_path.read_text())
    assert res["hold_onset_s"] <= WATCHDOG_S + 0.1
    assert res["feedback_back_s"] < 1.0
    assert 0.5 <= res["master_sees_slave_gone_s"] <= 1.5  # lease 1 s, not zenoh's 10 s
    assert res["resume_s"] < 1.0
    # The shifted slave judged command age by transit time: nothing rejected as stale.
    assert states[-1].rejected_total == 0


def killed_log(path: Path, topic: str, t_kill_ns: int) -> dict[str, float]:
    """A SIGKILLed station's log: readable, not finalized, complete to the last flush."""
    recs = iter_records(path, [topic])
    times = [r.log_time_ns for r in recs]
    assert not recs.status.finalized
    assert times, "nothing readable in the killed process's log"
    return {"messages": len(times), "missing_tail_s": (t_kill_ns - max(times)) / NS}


def event_after(path: Path, prefix: str, t_ns: int) -> float:
    """Seconds from ``t_ns`` to the first ``/log`` event starting with ``prefix`` after it."""
    return min(t for t, text in events(path) if text.startswith(prefix) and t > t_ns) / NS - (
        t_ns / NS
    )


@pytest.mark.slow
def test_sigkill_slave_then_master(tmp_path):
    ep = f"tcp/127.0.0.1:{free_port()}"
    procs: list[Proc] = []
    try:
        relay = Proc(relay_args(ep, tmp_path / "relay.mcap"), tmp_path, "relay")
        procs.append(relay)
        slave1 = Proc(slave_args(ep, tmp_path / "slave1.mcap"), tmp_path, "slave1")
        procs.append(slave1)
        master = Proc(master_args(ep, tmp_path / "master.mcap", 20, 2), tmp_path, "master")
        procs.append(master)
        assert wait_for(lambda: "slave present; running" in master.stderr(), 20), master.stderr()
        time.sleep(2.0)
        t_kill_slave = time.monotonic_ns()
        slave1.stop(signal.SIGKILL)
        assert wait_for(lambda: "slave gone" in master.stderr(), 5), master.stderr()
        slave2 = Proc(slave_args(ep, tmp_path / "slave2.mcap"), tmp_path, "slave2")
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

    res: dict[str, object] = {}
    # master: detected the slave's death through liveliness, kept sending
    res["master_sees_slave_gone_s"] = event_after(
        tmp_path / "master.mcap", "slave gone", t_kill_slave
    )
    mstates = [m for _, m in records(tmp_path / "master.mcap", K.master_state)]
    t_m = [m.stamp_ns for m in mstates]
    during = [t for t in t_m if t_kill_slave < t < t_kill_slave + NS]
    assert len(during) > 900, "the master paused while the slave was gone"
    # slave 2 took the master's commands up
    states2 = [m for _, m in records(tmp_path / "slave2.mcap", K.slave_state)]
    tracking = [s for s in states2 if s.cmd_seq >= 0 and not s.flags & FEEDBACK_FLAG_WATCHDOG_HOLD]
    assert len(tracking) > 1000
    # slave 2: detected the master's death through liveliness, then held (watchdog)
    res["slave_sees_master_gone_s"] = event_after(
        tmp_path / "slave2.mcap", "master gone", t_kill_master
    )
    after = [s for s in states2 if s.stamp_ns > t_kill_master]
    hold = next(s for s in after if s.flags & FEEDBACK_FLAG_WATCHDOG_HOLD)
    res["slave_hold_onset_s"] = (hold.stamp_ns - t_kill_master) / NS
    assert all(s.flags & FEEDBACK_FLAG_WATCHDOG_HOLD for s in after if s.stamp_ns >= hold.stamp_ns)
    # the killed processes' logs are readable up to their last flush (0.25 s period)
    res["killed_slave_log"] = killed_log(tmp_path / "slave1.mcap", K.slave_state, t_kill_slave)
    res["killed_master_log"] = killed_log(tmp_path / "master.mcap", K.master_state, t_kill_master)
    check_station_logs(slave2.out_path.read_text(), tmp_path / "slave2.mcap", "slave")
    print(f"sigkill: {res}")
    assert res["master_sees_slave_gone_s"] < 0.1  # kernel closes the socket: no lease wait
    assert res["slave_sees_master_gone_s"] < 0.1
    assert res["slave_hold_onset_s"] <= 0.05 + 0.02 + WATCHDOG_S + 0.05
    for key in ("killed_slave_log", "killed_master_log"):
        assert res[key]["messages"] > 1000
        assert res[key]["missing_tail_s"] < 0.6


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
            kd_nms_per_rad=(0.1, 0.1), flags=1).encode()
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


@pytest.mark.slow
def test_command_flood(tmp_path):
    ep = f"tcp/127.0.0.1:{free_port()}"
    procs: list[Proc] = []
    rss: list[tuple[int, int]] = []
    try:
        # default rate limit: 3000 Hz per stream, burst 200
        relay = Proc(relay_args(ep, tmp_path / "relay.mcap"), tmp_path, "relay")
        procs.append(relay)
        slave = Proc(slave_args(ep, tmp_path / "slave.mcap"), tmp_path, "slave")
        procs.append(slave)
        master = Proc(master_args(ep, tmp_path / "master.mcap", 7, 1), tmp_path, "master")
        procs.append(master)
        assert wait_for(lambda: "slave present; running" in master.stderr(), 20), master.stderr()
        time.sleep(1.5)
        rss.append((time.monotonic_ns(), vm_rss_kib(relay.proc.pid)))
        rogue = subprocess.Popen(
            # real-time below the stations and the relay: it gets its 10 kHz out on this
            # 2-core host without pre-empting the processes under test
            [*ROGUE_RT, sys.executable, "-c", ROGUE, ep, K.m2s_sent, "10000", "3"],
            stdout=subprocess.PIPE,
            text=True,
            start_new_session=True,
        )
        try:
            while rogue.poll() is None:
                time.sleep(0.1)
                rss.append((time.monotonic_ns(), vm_rss_kib(relay.proc.pid)))
            out = rogue.communicate(timeout=10)[0]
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

    start = re.search(r"flood start (\d+)", out)
    end = re.search(r"flood end (\d+) (\d+)", out)
    t0, t1, n_flood = int(start.group(1)), int(end.group(1)), int(end.group(2))
    flood_rate_hz = n_flood / ((t1 - t0) / NS)
    states = [m for _, m in records(tmp_path / "slave.mcap", K.slave_state)]
    stamps = [s.stamp_ns for s in states if t0 <= s.stamp_ns <= t1 + int(0.2 * NS)]
    errs = [abs(b - a - 1_000_000) for a, b in zip(stamps, stamps[1:], strict=False)]
    flood_fraction = sum(e <= 500_000 for e in errs) / len(errs)
    slave_out = slave.out_path.read_text()
    run_fraction = float(_TIMING_RE.search(slave_out).group(1)) / 100
    relay_out = relay.out_path.read_text()
    shed = [int(x) for x in re.findall(r"m2s: in=\d+ .*? shed=(\d+)", relay_out)]
    shed_events = [text for _, text in events(tmp_path / "relay.mcap") if text.startswith("shed")]
    epoch = int(read_metadata(tmp_path / "master.mcap")["station"]["epoch"])
    rx = [c for _, c in records(tmp_path / "slave.mcap", K.m2s_delivered)]
    in_flood = [c for c in rx if c.epoch == epoch and t0 <= c.stamp_ns <= t1]
    gaps = [b.stamp_ns - a.stamp_ns for a, b in zip(in_flood, in_flood[1:], strict=False)]
    fb = [f for _, f in records(tmp_path / "slave.mcap", K.s2m_sent)]
    applied_epochs = {f.cmd_epoch for f in fb if f.cmd_seq >= 0}
    res = {
        "relay_shed_m2s": shed[0],
        "relay_shed_events": len(shed_events),
        "master_commands_passed_during_flood": len(in_flood) / ((t1 - t0) / 1e6),
        "master_command_max_gap_s": max(gaps) / NS,
        "slave_applied_only_the_master": applied_epochs == {epoch},
        "flood_rate_hz": flood_rate_hz,
        "flood_messages": n_flood,
        "slave_periods_within_0.5ms_during_flood": flood_fraction,
        "slave_periods_within_0.5ms_whole_run": run_fraction,
        "relay_rss_kib_before": rss[0][1],
        "relay_rss_kib_peak": max(r for _, r in rss),
        "relay_rss_kib_after": rss[-1][1],
        "slave_rejected": states[-1].rejected_total,
    }
    print(f"flood: {res}")
    print(relay_out, slave_out, master.out_path.read_text(), sep="\n")
    check_station_logs(slave_out, tmp_path / "slave.mcap", "slave")
    check_station_logs(master.out_path.read_text(), tmp_path / "master.mcap", "master")
    assert flood_rate_hz > 9000
    assert res["relay_shed_m2s"] > 10_000
    assert res["relay_shed_events"] >= 2  # once a second while it sheds
    # random shedding: no run of the master's commands long enough for the watchdog
    assert res["master_command_max_gap_s"] < WATCHDOG_S / 2
    assert res["slave_applied_only_the_master"]
    assert flood_fraction >= 0.99
    assert run_fraction >= 0.99
    assert res["relay_rss_kib_peak"] - res["relay_rss_kib_before"] < 100 * 1024
