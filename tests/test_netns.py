"""Relay, slave and master on three "hosts": Linux network namespaces joined by veth pairs.

Topology (addresses exist only inside the namespaces this test creates; no routes out)::

    tlm-<id> (master)            tlr-<id> (relay)                  tls-<id> (slave)
    m0 10.231.0.2/30 <-veth-> r0 10.231.0.1/30
                                 r1 10.231.0.5/30 <-veth-> s0 10.231.0.6/30

The relay listens on ``tcp/0.0.0.0:7447`` in its namespace (both interfaces); the slave
connects to 10.231.0.5, the master to 10.231.0.1, exactly as on three machines
(``docs/hosts.md``). Needs root; skipped otherwise.
"""

from __future__ import annotations

import contextlib
import json
import os
import secrets
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from common.config import resolve
from common.sim import run as sim_run
from common.summary import summarize
from plumbing.files import load_profiles
from tools.demo import summarize as demo_summary

PORT = 7447
RELAY_M, MASTER = "10.231.0.1", "10.231.0.2"  # master link, /30
RELAY_S, SLAVE = "10.231.0.5", "10.231.0.6"  # slave link, /30
SETS = ["reference.draw_s=4", "reference.hold_s=4"]
BIN = Path(sys.executable).parent
# As teleop-demo: SCHED_FIFO for the loops and the release thread (ignored without the right).
RT = ["--rt-priority", "10"]


def _ip(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(["ip", *args], capture_output=True, text=True, timeout=10, check=True)


def _exe(script: str, module: str) -> list[str]:
    """The installed console script, or ``python -m`` if it is not next to the interpreter."""
    path = BIN / script
    return [str(path)] if path.exists() else [sys.executable, "-m", module]


def _link_bytes(ns: str, dev: str) -> tuple[int, int]:
    """(rx, tx) byte counters of ``dev`` in namespace ``ns``."""
    stats = json.loads(_ip("-n", ns, "-s", "-j", "link", "show", dev).stdout)[0]["stats64"]
    return stats["rx"]["bytes"], stats["tx"]["bytes"]


def _netns_names() -> set[str]:
    out = subprocess.run(["ip", "netns", "list"], capture_output=True, text=True, timeout=10)
    return {line.split()[0] for line in out.stdout.splitlines() if line.strip()}


class NsProc:
    """A process in a namespace (``ip netns exec``), own session, output to files."""

    def __init__(self, ns: str, cmd: list[str], out: Path, name: str) -> None:
        self.name = name
        self.err_path = out / f"{name}.stderr"
        self.out_path = out / f"{name}.stdout"
        with open(self.out_path, "w") as f_out, open(self.err_path, "w") as f_err:
            self.proc = subprocess.Popen(
                ["ip", "netns", "exec", ns, *cmd],
                stdout=f_out,
                stderr=f_err,
                start_new_session=True,
            )

    def stop(self, sig: int = signal.SIGINT, timeout_s: float = 10.0) -> int:
        """Signal the process group, SIGKILL after ``timeout_s``; returns the exit status."""
        if self.proc.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(self.proc.pid, sig)
            try:
                self.proc.wait(timeout=timeout_s)
            except subprocess.TimeoutExpired:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(self.proc.pid, signal.SIGKILL)
                self.proc.wait(timeout=10)
        return self.proc.returncode

    def stderr(self) -> str:
        return self.err_path.read_text()


class NamespacesUnavailable(RuntimeError):
    """Network namespaces cannot be created here (not root, or no ``ip netns``)."""


@contextlib.contextmanager
def network_namespaces() -> Iterator[tuple[dict[str, str], list[NsProc]]]:
    """Three namespaces with veth links; yields (names, process list); removes all after.

    Raises:
        NamespacesUnavailable: Not root, or ``ip netns add`` failed.
    """
    if os.geteuid() != 0:
        raise NamespacesUnavailable("needs root (creates network namespaces)")
    rid = secrets.token_hex(3)
    names = {"master": f"tlm-{rid}", "relay": f"tlr-{rid}", "slave": f"tls-{rid}"}
    procs: list[NsProc] = []
    created: list[str] = []
    try:
        for ns in names.values():
            try:
                _ip("netns", "add", ns)
            except (subprocess.CalledProcessError, FileNotFoundError) as exc:
                reason = getattr(exc, "stderr", "") or str(exc)
                raise NamespacesUnavailable(f"'ip netns add' failed: {reason.strip()}") from None
            created.append(ns)
        m, r, s = names["master"], names["relay"], names["slave"]
        # Created inside the namespaces: nothing appears in the caller's namespace.
        _ip("-n", m, "link", "add", "m0", "type", "veth", "peer", "name", "r0", "netns", r)
        _ip("-n", s, "link", "add", "s0", "type", "veth", "peer", "name", "r1", "netns", r)
        for ns, dev, addr in (
            (m, "m0", MASTER),
            (r, "r0", RELAY_M),
            (r, "r1", RELAY_S),
            (s, "s0", SLAVE),
        ):
            _ip("-n", ns, "addr", "add", f"{addr}/30", "dev", dev)
            _ip("-n", ns, "link", "set", dev, "up")
        for ns in created:
            _ip("-n", ns, "link", "set", "lo", "up")
        yield names, procs
    finally:
        for p in procs:
            p.stop(signal.SIGKILL, timeout_s=5.0)
        for ns in created:
            subprocess.run(["ip", "netns", "del", ns], capture_output=True, timeout=10)
        left = _netns_names() & set(names.values())
        assert not left, f"namespaces left behind: {left}"
        alive = [p.name for p in procs if p.proc.poll() is None]
        assert not alive, f"processes left behind: {alive}"


@pytest.fixture
def three_hosts() -> Iterator[tuple[dict[str, str], list[NsProc]]]:
    """:func:`network_namespaces` for a test; skipped where namespaces are unavailable."""
    try:
        with network_namespaces() as hosts:
            yield hosts
    except NamespacesUnavailable as exc:  # raised before the yield only
        pytest.skip(str(exc))


def run_three_hosts(names: dict[str, str], procs: list[NsProc], out: Path) -> dict:
    """Relay, slave and master in the three namespaces, one reference; logs in ``out``.

    Returns the demo's summary of the logs, the relay's peers, the veth byte counts, the
    wall time [s] and the stations' output.
    """
    m, r, s = names["master"], names["relay"], names["slave"]
    sets = [a for kv in SETS for a in ("--set", kv)]
    t0 = time.monotonic()
    relay = NsProc(
        r,
        [
            *_exe("teleop-netem", "netem.relay"),
            "--listen",
            f"tcp/0.0.0.0:{PORT}",
            "--congestion",
            "block",
            *RT,
            "--record",
            str(out / "relay.mcap"),
        ],
        out,
        "relay",
    )
    procs.append(relay)
    slave = NsProc(
        s,
        [
            *_exe("teleop-slave", "slave_station.station"),
            "--connect",
            f"tcp/{RELAY_S}:{PORT}",
            *sets,
            *RT,
            "--record",
            str(out / "slave.mcap"),
        ],
        out,
        "slave",
    )
    procs.append(slave)
    before = {
        "m0": _link_bytes(m, "m0"),
        "s0": _link_bytes(s, "s0"),
        "r0": _link_bytes(r, "r0"),
        "r1": _link_bytes(r, "r1"),
    }
    master = NsProc(
        m,
        [
            *_exe("teleop-master", "master_station.station"),
            "--connect",
            f"tcp/{RELAY_M}:{PORT}",
            *sets,
            *RT,
            "--wait-for-slave-s",
            "30",
            "--record",
            str(out / "master.mcap"),
        ],
        out,
        "master",
    )
    procs.append(master)
    # While the master runs, the relay's sockets show both stations at their veth addresses.
    peers: set[str] = set()
    t_end = time.monotonic() + 30
    while master.proc.poll() is None and time.monotonic() < t_end:
        ss = subprocess.run(
            ["ip", "netns", "exec", r, "ss", "-Htn", "state", "established"],
            capture_output=True,
            text=True,
            timeout=10,
        )
        for line in ss.stdout.splitlines():
            local, peer = line.split()[-2:]
            if local.endswith(f":{PORT}"):
                peers.add(peer.rsplit(":", 1)[0])
        if {MASTER, SLAVE} <= peers:
            break
        time.sleep(0.2)
    assert master.proc.wait(timeout=45) == 0, master.stderr()
    after = {dev: _link_bytes(ns, dev) for ns, dev in ((m, "m0"), (s, "s0"), (r, "r0"), (r, "r1"))}
    time.sleep(0.2)
    assert slave.stop() == 0, slave.stderr()
    assert relay.stop() == 0, relay.stderr()
    wall_s = time.monotonic() - t0
    summary, _ = demo_summary(out, "default", wall_s)
    grew = {dev: (after[dev][0] - before[dev][0], after[dev][1] - before[dev][1]) for dev in after}
    return {
        "summary": summary,
        "peers": peers,
        "bytes_rx_tx": grew,
        "wall_s": wall_s,
        "master_out": master.out_path.read_text(),
        "slave_stderr": slave.stderr(),
    }


@pytest.mark.netns
@pytest.mark.slow
def test_three_hosts_over_veth(three_hosts, tmp_path):
    names, procs = three_hosts
    run = run_three_hosts(names, procs, tmp_path)
    summary, peers, grew = run["summary"], run["peers"], run["bytes_rx_tx"]
    assert {MASTER, SLAVE} <= peers, f"relay peers {peers}"
    acct = summary["messages"]
    n_cmd = acct["m2s"]["sent"]
    keep = ("delay_aligned_rms_rad", "final_error_rad", "lost_messages", "messages", "wall_s")
    keep += ("loop_within_tolerance_fraction", "relay_lateness_p50_s", "relay_lateness_p99_s")
    report = {key: summary[key] for key in keep} | {"bytes_rx_tx": grew, "peers": sorted(peers)}
    print(json.dumps(report, indent=1))
    # >= 60 B of command payload per period crossed each hop of the master link (and back).
    assert grew["m0"][1] > 60 * n_cmd, grew  # master -> relay
    assert grew["r0"][0] > 60 * n_cmd, grew
    assert grew["r1"][1] > 60 * n_cmd, grew  # relay -> slave
    assert grew["s0"][0] > 60 * n_cmd, grew
    assert grew["s0"][1] > 60 * n_cmd, grew  # feedback back
    assert f"sent {n_cmd} of {n_cmd} commands" in run["master_out"]
    assert acct["lost_total"] == 0, acct
    assert acct["m2s"]["received"] > 0.9 * n_cmd

    m2s, s2m = load_profiles("gaussian:0.5,0.025")
    sim = summarize(sim_run(resolve(None, SETS), m2s, s2m))
    assert summary["stable"]
    assert summary["delay_aligned_rms_rad"] <= 2.0 * sim["delay_aligned_rms_rad"]
    assert summary["final_error_rad"] < 1e-3
    assert "waiting for master" in run["slave_stderr"]
    # every period of the reference ran and sent its command (the wall time is a figure:
    # benchmarks/bench_netns.py)
    assert summary["master_timing"]["periods"] == n_cmd == round(sim["sim_duration_s"] * 1e3)
