"""A stall of a receiver's own process is not a gap (real stations through the relay).

The slave and then the master are stopped for 50 ms (SIGSTOP, SIGCONT) in the middle of a
run. A station's loop catches up the periods it missed on their nominal times, with what
arrived meanwhile: its own playout never holds for it, and the slave never stops. (On
this host the peer's loop stalls too while a station is stopped, through the relay, so the
peer's view of the silence is not asserted here.)
"""

from __future__ import annotations

import os
import signal
import time

import pytest
from test_faults import PAIR, master_args, relay_args, slave_args
from test_stations import Proc, records, wait_for

from common.messages import FEEDBACK_FLAG_GAP_STOP, Feedback, keys
from netem.probe import client_session, free_port

K = keys(PAIR)
STALL_S = 0.05
GAP_NS = 20_000_000  # receiver.reanchor_gap_s
# How long after a stall a hold or a stop it caused can begin [ns]: the catch-up of the
# missed periods takes STALL_S; the playout then has what arrived meanwhile.
AFTER_NS = 300_000_000


def _stall(proc: Proc) -> tuple[int, int]:
    """SIGSTOP for STALL_S, then SIGCONT; the stall's (start, end) [monotonic ns]."""
    t0 = time.monotonic_ns()
    os.kill(proc.proc.pid, signal.SIGSTOP)
    try:
        time.sleep(STALL_S)  # the fault itself
    finally:
        os.kill(proc.proc.pid, signal.SIGCONT)
    return t0, time.monotonic_ns()


def _gap_windows(path, topic) -> list[tuple[int, int]]:
    """(start, end) stamps [ns] of the holds of a playout of at least GAP_NS."""
    out, start = [], None
    for _, p in records(path, topic):
        if p.gap_ns > 0 and start is None:
            start = p.stamp_ns
        if p.gap_ns >= GAP_NS and (not out or out[-1][0] != start):
            out.append((start, p.stamp_ns))
        if p.gap_ns >= GAP_NS:
            out[-1] = (start, p.stamp_ns)
        if p.gap_ns == 0:
            start = None
    return out


@pytest.mark.slow
def test_a_stall_of_the_receivers_own_process_is_not_a_gap(tmp_path):
    ep = f"tcp/127.0.0.1:{free_port()}"
    procs: list[Proc] = []
    try:
        procs.append(Proc(relay_args(ep, tmp_path / "relay.mcap"), tmp_path, "relay"))
        slave = Proc(slave_args(ep, tmp_path / "slave.mcap"), tmp_path, "slave")
        procs.append(slave)
        master = Proc(master_args(ep, tmp_path / "master.mcap", 4, 2), tmp_path, "master")
        procs.append(master)
        assert wait_for(lambda: "slave present; running" in master.stderr(), 30), master.stderr()
        with client_session(ep) as session:
            applied = [-1]  # the command seq the slave's newest feedback says it applies

            def on_feedback(sample) -> None:
                applied[0] = max(applied[0], Feedback.decode(sample.payload.to_bytes()).cmd_seq)

            sub = session.declare_subscriber(K.s2m_sent, on_feedback)
            # the event: the slave has followed the commands for 1 s (its playout primed)
            assert wait_for(lambda: applied[0] >= 1000, 30), applied
            slave_stall = _stall(slave)
            mark = applied[0]
            # ... and for another second after its stall
            assert wait_for(lambda: applied[0] >= mark + 1000, 30), (applied, mark)
            master_stall = _stall(master)
            sub.undeclare()
        assert master.proc.wait(timeout=60) == 0, master.stderr()
        for p in reversed(procs[:2]):
            assert p.stop() == 0, p.stderr()
    finally:
        for p in procs:
            p.kill()
    slave_gaps = _gap_windows(tmp_path / "slave.mcap", K.slave_playout)
    master_gaps = _gap_windows(tmp_path / "master.mcap", K.master_playout)
    states = [s for _, s in records(tmp_path / "slave.mcap", K.slave_state)]
    stopped = [s.stamp_ns for s in states if s.flags & FEEDBACK_FLAG_GAP_STOP]

    def near(windows, stall) -> bool:
        # A hold the stall caused starts at a period of the stall (the loop catches up
        # the periods it missed on their nominal stamps) or right after it. A loaded host
        # also holds a playout for 20-40 ms now and then on its own (seen in CI a second
        # and more after the stall, and 5 s later): those are the host's gaps, not the
        # stall's, so the window ends 0.3 s after the stall.
        return any(a <= stall[1] + AFTER_NS and b >= stall[0] - 10**8 for a, b in windows)

    # the slave's own stall: no command gap, no stop; the master's own stall: no
    # feedback gap
    assert not near(slave_gaps, slave_stall), (slave_gaps, slave_stall)
    assert not [t for t in stopped if slave_stall[0] - 10**8 <= t <= slave_stall[1] + AFTER_NS]
    assert not near(master_gaps, master_stall), (master_gaps, master_stall)
    # both ran to the end, every period logged
    assert len(states) > 5000
