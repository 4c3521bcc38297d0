"""Hostile input on real processes: a rogue zenoh client fuzzes both station keys.

``teleop-netem``, ``teleop-slave`` and ``teleop-master`` run on loopback (own sessions,
unique port). While the master runs its reference, a rogue *client* of the relay puts
~3000 hostile payloads in ~3 s on ``teleop/P/m2s/sent`` and ``teleop/P/s2m/sent``, so the
relay delivers them to the slave and to the master: random bytes of random lengths,
the other direction's message type, commands with NaN / infinities / 1e300, replayed and
out-of-order sequence numbers, stale and future stamps, a foreign epoch and a few
oversize payloads (64 KiB .. 1 MiB). It first sniffs the master's epoch and sequence
numbers and the slave's epoch from the ``delivered`` keys, as an attacker on the network
could.

The rogue writes what it sent, one entry per payload with its SHA-1 and the verdict the
slave (or master) must reach. The test maps every payload in the stations' logs back to
that verdict, so the counts the stations report must agree exactly with what reached them.
"""

from __future__ import annotations

import hashlib
import json
import re
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
from test_faults import check_station_logs, topic_counts
from test_stations import Proc, wait_for

from common.messages import Command, Feedback, MessageError, SlaveState, keys
from netem.probe import free_port
from plumbing.logread import iter_records, read_metadata
from tools.demo import summarize as demo_summary
from tools.replay.reading import open_logs
from tools.replay.resim import resim

PAIR = "f1"  # check_station_logs (test_faults) reads this pair
K = keys(PAIR)
DELAY = "constant:0.05"
# The default delay regulator (0.2 s buffer): the flood delays the relay's releases by up to
# tens of milliseconds, which a 20 ms buffer would turn into skipped commands.
SETS = ["reference.draw_s=4", "reference.hold_s=4"]
METHOD = "smo"
RT = ["--rt-priority", "10"]
NS = 1_000_000_000
PERIOD_NS = 1_000_000
N_PAYLOADS = 3000
FLOOD_S = 3.0

ROGUE = r"""
import dataclasses, hashlib, json, math, sys, threading, time
import numpy as np
import zenoh
from common.messages import Command, Feedback, MessageError, keys, spec_of

ep, pair, n_total, flood_s, out_path = (
    sys.argv[1], sys.argv[2], int(sys.argv[3]), float(sys.argv[4]), sys.argv[5]
)
k = keys(pair)
rng = np.random.default_rng(20240605)
conf = zenoh.Config()
conf.insert_json5("mode", '"client"')
conf.insert_json5("connect/endpoints", json.dumps([ep]))
conf.insert_json5("scouting/multicast/enabled", "false")
mine = set()  # sha1 of own payloads (the sniffers ignore them)
cmds, fbs = [], []  # sniffed (t_rx_ns, message, bytes)
lock = threading.Lock()

def sniff(store, cls):
    def cb(sample):
        data = sample.payload.to_bytes()
        if len(data) != spec_of(cls).size or hashlib.sha1(data).digest() in mine:
            return
        try:
            m = cls.decode(data)
        except MessageError:
            return
        with lock:
            store.append((time.monotonic_ns(), m, data))
            del store[:-2000]
    return cb

def verdict(cls, data):
    try:
        cls.decode(data)
    except MessageError:
        return "malformed"
    return "decodable"

with zenoh.open(conf) as s:
    subs = [
        s.declare_subscriber(k.m2s_delivered, sniff(cmds, Command)),
        s.declare_subscriber(k.s2m_delivered, sniff(fbs, Feedback)),
    ]
    pubs = {
        "m2s": s.declare_publisher(k.m2s_sent, express=True),
        "s2m": s.declare_publisher(k.s2m_sent, express=True),
    }
    t_end = time.monotonic() + 30
    while time.monotonic() < t_end and not (len(cmds) > 300 and len(fbs) > 300):
        time.sleep(0.05)
    assert cmds and fbs, "rogue saw no station traffic"
    master_epoch = cmds[-1][1].epoch
    slave_epoch = fbs[-1][1].epoch
    foreign = int(rng.integers(1, 2**62))
    poison = [math.nan, math.inf, -math.inf]
    vec_fields = ("tau_nm", "q_ref_rad", "dq_ref_rad_s", "kp_nm_per_rad", "kd_nms_per_rad")

    def latest():
        with lock:
            return cmds[-1][1], fbs[-1][1], list(cmds), list(fbs)

    def cmd_payload(cat):
        c, _, cs, _ = latest()
        now = time.monotonic_ns()
        if cat == "nonfinite":
            f = vec_fields[int(rng.integers(len(vec_fields)))]
            v = list(getattr(c, f)); v[int(rng.integers(2))] = poison[int(rng.integers(3))]
            return dataclasses.replace(c, **{f: tuple(v)}, stamp_ns=now).encode(), "non-finite"
        if cat == "huge":
            f = vec_fields[int(rng.integers(len(vec_fields)))]
            v = list(getattr(c, f)); v[int(rng.integers(2))] = float(rng.choice([1e300, -1e300]))
            return dataclasses.replace(c, **{f: tuple(v)}, stamp_ns=now).encode(), "out-of-range"
        if cat == "replay":  # a captured command, 150 ms to 1 s old, byte for byte
            # (no older: near the slave's 2 s age limit it would be too-old, not not-newer)
            old = [
                d for t, m, d in cs
                if c.seq - 1000 <= m.seq <= c.seq - 150 and m.epoch == master_epoch
            ]
            return old[int(rng.integers(len(old)))], "not-newer"
        if cat == "out-of-order":
            seq = max(0, c.seq - int(rng.integers(150, 1000)))
            return dataclasses.replace(c, seq=seq, stamp_ns=now).encode(), "not-newer"
        if cat == "stale":
            seq = c.seq + int(rng.integers(1000, 100000))
            return dataclasses.replace(c, seq=seq, stamp_ns=now - 10 * 10**9).encode(), "too-old"
        if cat == "future":
            seq = c.seq + int(rng.integers(1000, 100000))
            return dataclasses.replace(c, seq=seq, stamp_ns=now + 10 * 10**9).encode(), (
                "from-future"
            )
        if cat == "foreign":
            seq = int(rng.integers(0, 2**40))
            return dataclasses.replace(c, epoch=foreign, seq=seq, stamp_ns=now).encode(), (
                "foreign-epoch"
            )
        raise ValueError(cat)

    def fb_payload(cat):
        _, f, _, fs = latest()
        if cat == "nonfinite-fb":  # the slave's epoch, an old seq, NaN/inf state
            seq = max(0, f.seq - int(rng.integers(150, 1000)))
            q = (poison[int(rng.integers(3))], f.q_rad[1])
            return dataclasses.replace(f, seq=seq, q_rad=q).encode(), "rejected-uncounted"
        raise ValueError(cat)

    def rand_bytes():
        return rng.bytes(int(rng.integers(0, 301)))

    def oversize():
        return rng.bytes(int(rng.integers(64 * 1024, 1024 * 1024 + 1)))

    cmd_cats = (["random"] * 5 + ["wrong-type"] * 2 + ["nonfinite"] * 2 + ["huge"] * 2
                + ["replay", "out-of-order", "stale", "future", "foreign"] * 2)
    fb_cats = ["random"] * 6 + ["wrong-type"] * 3 + ["nonfinite-fb"]
    n_big = 6
    big_at = set(int(i) for i in rng.choice(np.arange(50, n_total - 50), n_big, replace=False))
    sent = []
    period_ns = round(flood_s * 1e9 / n_total)
    time.sleep(0.3)
    t = time.monotonic_ns()
    t_start = t
    for i in range(n_total):
        key = "m2s" if i % 2 == 0 else "s2m"
        cls = Command if key == "m2s" else Feedback
        if i in big_at:
            cat = "oversize"
            data = oversize()
            expect = verdict(cls, data)
        else:
            cats = cmd_cats if key == "m2s" else fb_cats
            cat = cats[int(rng.integers(len(cats)))]
            if cat == "random":
                data = rand_bytes()
                expect = verdict(cls, data)
            elif cat == "wrong-type":
                c, f, _, _ = latest()  # fresh bytes: a verbatim copy would alias the original
                now = time.monotonic_ns()
                other = f if key == "m2s" else c
                data = dataclasses.replace(other, stamp_ns=now).encode()
                expect = verdict(cls, data)
            elif key == "m2s":
                data, expect = cmd_payload(cat)
            else:
                data, expect = fb_payload(cat)
        h = hashlib.sha1(data).digest()
        mine.add(h)
        pubs[key].put(data)
        sent.append({"t_ns": time.monotonic_ns(), "key": key, "cat": cat, "len": len(data),
                     "sha1": h.hex(), "expect": expect})
        t += period_ns
        d = t - time.monotonic_ns()
        if d > 0:
            time.sleep(d * 1e-9)
    t_stop = time.monotonic_ns()
    time.sleep(0.2)
    for e in (*subs, *pubs.values()):
        e.undeclare()
with open(out_path, "w") as fh:
    json.dump({"t_start_ns": t_start, "t_stop_ns": t_stop, "master_epoch": master_epoch,
               "slave_epoch": slave_epoch, "foreign_epoch": foreign, "sent": sent}, fh)
print("rogue done", len(sent), flush=True)
"""

_REJ_RE = re.compile(r"rejected commands (\d+) \(([^)]*)\)")
_MASTER_MALFORMED_RE = re.compile(r"rejected feedback \d+ \([^)]*malformed=(\d+)")
_TIMING_RE = re.compile(r"within \+-0\.5 ms ([0-9.]+) %")
_RELAY_RE = re.compile(
    r"teleop-netem (m2s|s2m): in=(\d+) out=(\d+) .*? shed=(\d+) .*? errors=(\d+)"
)


def _sets() -> list[str]:
    return [a for kv in SETS for a in ("--set", kv)]


def raw(path: Path, topic: str) -> list[tuple[int, bytes]]:
    """(log time [ns], payload) of every record of ``topic``, not decoded."""
    return [(r.log_time_ns, bytes(r.data)) for r in iter_records(path, [topic])]


def decoded(path: Path, topic: str, cls: type) -> list:
    return [cls.decode(r.data) for r in iter_records(path, [topic])]


def expected_verdicts(
    received: list[tuple[int, bytes]], sent: dict[str, dict], cls: type
) -> tuple[Counter, int, int]:
    """Verdict counts of the payloads a station received (own traffic: no verdict).

    A replay is a byte-for-byte copy of a station's message: its first arrival is the
    original, later ones are the rogue's.
    """
    verdicts: Counter = Counter()
    hostile = legit = 0
    seen: set[str] = set()
    for _, data in received:
        h = hashlib.sha1(data).hexdigest()
        entry = sent.get(h)
        if entry is not None and entry["cat"] == "replay" and h not in seen:
            entry = None
        seen.add(h)
        if entry is None:
            try:
                cls.decode(data)
            except MessageError:
                verdicts["unknown-malformed"] += 1
            legit += 1
            continue
        hostile += 1
        verdicts["malformed" if entry["expect"] == "malformed" else entry["expect"]] += 1
    return verdicts, hostile, legit


def run_hostile(tmp_path: Path) -> dict:
    """Relay, slave and master on loopback, the rogue's flood on both keys.

    Returns ``res`` (the run's figures) and what the checks compare: the slave's
    rejections by reason (``got``, ``total``) against what reached it (``expect_slave``),
    the master's malformed count against ``expect_master``, the last slave state, the
    tracking summary and the simulator's.
    """
    ep = f"tcp/127.0.0.1:{free_port()}"
    rogue_json = tmp_path / "rogue.json"
    procs: list[Proc] = []
    rogue = None
    alive: dict[str, bool] = {}
    t0 = time.monotonic()
    try:
        # BLOCK republishers: with zenoh's DROP a 1-2 ms stall of the relay under the flood
        # dropped up to 12 consecutive legitimate commands on their way to the slave (never
        # recorded there, relay lost=0), and smo's open-loop prediction drifted 3-170 mrad in
        # about half of the runs. That is transport loss (smo-dc is the method for it), not
        # the hostile-input handling this test is about.
        relay = Proc(
            ["netem.relay", "--listen", ep, "--delay", DELAY, "--congestion", "block", *RT]
            + ["--record", str(tmp_path / "relay.mcap")],
            tmp_path,
            "relay",
        )
        procs.append(relay)
        station = ["--connect", ep, "--pair", PAIR, *_sets(), *RT]
        slave = Proc(
            ["slave_station.station", *station, "--record", str(tmp_path / "slave.mcap")],
            tmp_path,
            "slave",
        )
        procs.append(slave)
        master = Proc(
            [
                "master_station.station",
                *station,
                "--delay",
                DELAY,
                "--method",
                METHOD,
                "--wait-for-slave-s",
                "30",
            ]
            + ["--record", str(tmp_path / "master.mcap")],
            tmp_path,
            "master",
        )
        procs.append(master)
        assert wait_for(lambda: "slave present; running" in master.stderr(), 20), master.stderr()
        # the rogue sniffs the master's and the slave's streams before it floods
        rogue = subprocess.Popen(
            [sys.executable, "-c", ROGUE, ep, PAIR, str(N_PAYLOADS), str(FLOOD_S)]
            + [str(rogue_json)],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            start_new_session=True,
        )
        rogue_out, rogue_err = rogue.communicate(timeout=30)
        assert rogue.returncode == 0, rogue_err
        alive = {p.name: p.proc.poll() is None for p in procs}
        assert master.proc.wait(timeout=30) == 0, master.stderr()
        time.sleep(0.3)
        alive["slave_at_end"] = slave.proc.poll() is None
        alive["relay_at_end"] = relay.proc.poll() is None
        assert slave.stop() == 0, slave.stderr()
        assert relay.stop() == 0, relay.stderr()
    finally:
        if rogue is not None and rogue.poll() is None:
            rogue.kill()
            rogue.wait(timeout=10)
        for p in procs:
            p.kill()
    wall_s = time.monotonic() - t0

    assert all(alive.values()), alive
    rg = json.loads(rogue_json.read_text())
    sent_m2s = {e["sha1"]: e for e in rg["sent"] if e["key"] == "m2s"}
    sent_s2m = {e["sha1"]: e for e in rg["sent"] if e["key"] == "s2m"}
    t_start, t_stop = rg["t_start_ns"], rg["t_stop_ns"]
    slave_out = slave.out_path.read_text()
    master_out = master.out_path.read_text()
    relay_out = relay.out_path.read_text()
    res: dict[str, object] = {"wall_s": round(wall_s, 1), "flood_s": (t_stop - t_start) / NS}
    res["sent"] = dict(Counter(f"{e['key']}:{e['cat']}" for e in rg["sent"]))

    # -- logs finalized and agreeing with the exit summaries
    slave_counts = check_station_logs(slave_out, tmp_path / "slave.mcap", "slave")
    check_station_logs(master_out, tmp_path / "master.mcap", "master")
    relay_counts, relay_final = topic_counts(tmp_path / "relay.mcap")
    assert relay_final
    relay_lines = {
        m.group(1): tuple(map(int, m.groups()[1:])) for m in _RELAY_RE.finditer(relay_out)
    }
    res["relay_in_out_shed_errors"] = relay_lines
    assert relay_counts.get(K.m2s_sent) == relay_lines["m2s"][0]
    assert relay_counts.get(K.s2m_sent) == relay_lines["s2m"][0]

    # -- slave: every hostile payload it received is rejected, by the expected reason
    rx = raw(tmp_path / "slave.mcap", K.m2s_delivered)
    expect_slave, hostile_s, legit_s = expected_verdicts(rx, sent_m2s, Command)
    m = _REJ_RE.search(slave_out)
    assert m, slave_out
    total = int(m.group(1))
    got = {r: int(n) for r, n in (kv.split("=") for kv in m.group(2).split(", ") if "=" in kv)}
    # A replayed or reordered seq is a duplicate rather than late when the playout still
    # holds the original (its delay grew while the flood stalled the loop): one verdict.
    order = {"not-newer": got.get("not-newer", 0) + got.pop("duplicate", 0)}
    if order["not-newer"]:
        got.update(order)
    res["slave_received_hostile"] = hostile_s
    res["slave_hostile_sent"] = sum(e["key"] == "m2s" for e in rg["sent"])
    res["slave_rejections"] = got
    res["slave_expected"] = dict(expect_slave)
    states = decoded(tmp_path / "slave.mcap", K.slave_state, SlaveState)
    # the slave applied only the master's commands
    fb = decoded(tmp_path / "slave.mcap", K.s2m_sent, Feedback)
    res["slave_applied_epochs_only_master"] = {f.cmd_epoch for f in fb if f.cmd_seq >= 0} == {
        rg["master_epoch"]
    }
    res["slave_rejected_total_last_state"] = states[-1].rejected_total
    res["slave_reported_total"] = total

    # -- master: every undecodable feedback counted
    rxm = raw(tmp_path / "master.mcap", K.s2m_delivered)
    expect_master, hostile_m, _ = expected_verdicts(rxm, sent_s2m, Feedback)
    malformed_m = int(_MASTER_MALFORMED_RE.search(master_out).group(1))
    res["master_received_hostile"] = hostile_m
    res["master_malformed"] = malformed_m
    res["master_expected"] = dict(expect_master)
    res["master_hostile_sent"] = sum(e["key"] == "s2m" for e in rg["sent"])
    # the relay took in (recorded) and shed
    in_m2s = sum(
        hashlib.sha1(d).hexdigest() in sent_m2s for _, d in raw(tmp_path / "relay.mcap", K.m2s_sent)
    )
    in_s2m = sum(
        hashlib.sha1(d).hexdigest() in sent_s2m for _, d in raw(tmp_path / "relay.mcap", K.s2m_sent)
    )
    res["relay_hostile_in"] = {"m2s": in_m2s, "s2m": in_s2m}
    # messages the relay released that never reached the station (zenoh DROP, uncounted)
    res["relay_out_not_received"] = {
        "m2s": relay_lines["m2s"][1] - slave_counts[K.m2s_delivered],
        "s2m": relay_lines["s2m"][1] - len(rxm),
    }

    # -- slave loop timing over the flood
    stamps = np.array([s.stamp_ns for s in states])
    late = np.array([s.loop_late_ns for s in states])
    sel = (stamps >= t_start) & (stamps <= t_stop + int(0.2 * NS))
    st = stamps[sel]
    err = np.abs(np.diff(st) - PERIOD_NS)
    res["slave_flood_periods"] = int(err.size)
    flood_seqs = np.array([s.seq for s in states])[sel]
    res["slave_flood_periods_contiguous"] = bool(np.all(np.diff(flood_seqs) == 1))
    res["slave_flood_within_0.5ms"] = float(np.mean(err <= 500_000))
    res["slave_flood_max_period_error_us"] = float(err.max()) / 1e3
    res["slave_flood_max_late_us"] = float(late[sel].max()) / 1e3
    res["slave_run_within_0.5ms_%"] = float(_TIMING_RE.search(slave_out).group(1))
    # stalls next to an oversize arrival (within 5 ms before the period)
    big = np.array([t for t, d in rx if len(d) > 60_000])
    bad = st[1:][err > 500_000]
    near = [int(b) for b in bad if big.size and np.any((b - big >= 0) & (b - big <= 5_000_000))]
    res["slave_stalls_over_0.5ms"] = int(bad.size)
    res["slave_stalls_near_oversize"] = len(near)
    res["oversize_received"] = int(big.size)

    # -- tracking, against the simulator on the delays this run's own messages had: a
    # loaded host makes the relay late (spikes of 0.2 s on a 50 ms profile were seen on 2
    # busy cores), and the method answers those as it would on a network that has them
    trk = demo_summary(tmp_path, PAIR, 0.0)[0]  # the demo's figures of these logs
    logs = open_logs([str(tmp_path / "master.mcap"), str(tmp_path / "slave.mcap")])
    sim = resim(logs, None, tmp_path / "resim")["summary"]
    res["delay_aligned_rms_rad"] = trk["delay_aligned_rms_rad"]
    res["delay_aligned_max_rad"] = trk["delay_aligned_max_rad"]
    res["sim_delay_aligned_rms_rad"] = sim["delay_aligned_rms_rad"]
    res["final_error_rad"] = trk["final_error_rad"]
    res["slave_log_topics"] = slave_counts
    assert read_metadata(tmp_path / "slave.mcap")["timing"]
    return {
        "res": res,
        "got": got,
        "total": total,
        "expect_slave": expect_slave,
        "hostile_s": hostile_s,
        "last_state": states[-1],
        "malformed_m": malformed_m,
        "expect_master": expect_master,
        "hostile_m": hostile_m,
        "trk": trk,
        "sim": sim,
        "output": "\n".join([relay_out, slave_out, master_out, slave.stderr(), master.stderr()]),
    }


@pytest.mark.slow
def test_hostile_flood_on_both_keys(tmp_path):
    run = run_hostile(tmp_path)
    res, got, total, trk, sim = run["res"], run["got"], run["total"], run["trk"], run["sim"]
    hostile_s, hostile_m = run["hostile_s"], run["hostile_m"]
    expect_slave, expect_master = run["expect_slave"], run["expect_master"]
    print(f"hostile: {json.dumps(res, indent=1)}")
    print(run["output"])

    # every rejection counted, exactly by the reason expected for what reached the slave
    # (under CPU stress a legitimate command can be rejected too, e.g. too old: at most 2;
    # a few payloads recorded on arrival can still be queued when the loop stops: at most 5)
    assert sum(got.values()) == total
    assert hostile_s - 5 <= total <= hostile_s + 2
    assert total - 2 <= run["last_state"].rejected_total <= total
    short = {r: (got.get(r, 0), n) for r, n in expect_slave.items() if got.get(r, 0) < n - 5}
    assert not short, f"rejections (counted, expected) short by more than 5: {short}"
    assert got.get("malformed", 0) > 0
    assert len(got) >= 7, got  # every reason showed up
    assert res["slave_applied_epochs_only_master"]
    assert run["malformed_m"] == expect_master["malformed"] > 0
    # most of what was sent reached the stations (the rest: relay shed or zenoh DROP)
    assert hostile_s >= 0.7 * res["slave_hostile_sent"]
    assert hostile_m >= 0.7 * res["master_hostile_sent"]
    # The stations track as the simulator does on the same delays: the flood changes
    # nothing the network did not. Measured: 2.524 vs 2.524 mrad RMS (idle host), 3.184 vs
    # 3.182 (two busy loops beside it). A host loaded harder makes the relay late (spikes
    # of 0.2 s on this 50 ms profile, seen in CI): 29 vs 23 mrad there, final 58 vs 42
    # mrad, which is smo's open-loop prediction keeping what each delay change cost, in
    # the simulator as well. The final error also carries the flood's timing noise at the
    # end of the 4 s hold: 2 mrad on top keeps this a tracking check, not a precision one.
    assert trk["delay_aligned_rms_rad"] <= 1.5 * sim["delay_aligned_rms_rad"] + 5e-4
    assert trk["delay_aligned_max_rad"] <= 2.0 * sim["delay_aligned_max_rad"] + 2e-3
    assert trk["final_error_rad"] <= 2.0 * sim["final_error_rad"] + 2e-3
    # The slave's loop timing over the flood (periods within 0.5 ms, the longest period,
    # stalls next to an oversize arrival) are figures: benchmarks/bench_faults.py hostile.
    # What must hold whatever the host's load: every period of the flood was run and
    # logged, one after the other.
    assert res["slave_flood_periods_contiguous"]
