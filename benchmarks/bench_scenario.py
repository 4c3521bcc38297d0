"""Scenario through the relay: an independent probe's one-way delays around a phase change.

``teleop-netem --scenario scenarios/step.toml`` (constant 0.2 s, then constant 0.6 s from
3 s on) with a probe client publishing 1 kHz on ``teleop/default/m2s/sent`` for 6 s and
receiving the delivered copies (send time in the payload, one host's monotonic clock).
Prints per phase the realized delays (mean, min, max, p99 of the excess over the phase's
delay), the messages lost, and whether the relay drew per message exactly what
``teleop-sim``'s channel draws on the same clock.

Usage: python benchmarks/bench_scenario.py [--runs 3]
"""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np
from benchlib import REPO, scratch, use_tests

use_tests()

from common.channel.models import ChannelRngs, ChannelState, draw_detailed  # noqa: E402
from common.messages import RelayRecord  # noqa: E402
from netem.probe import Receiver, client_session, free_port, paced_publish, relay  # noqa: E402
from plumbing.files import load_profiles  # noqa: E402
from plumbing.logread import iter_records  # noqa: E402

STEP = REPO / "scenarios" / "step.toml"
N = 6000  # 6 s at 1 kHz


def run_once(i: int) -> None:
    with scratch("bench_scenario_") as out:
        ep = f"tcp/127.0.0.1:{free_port()}"
        record = out / "relay.mcap"
        with relay(["--listen", ep, "--scenario", str(STEP), "--record", str(record)]) as r:
            with client_session(ep) as s:
                rx = Receiver(s, "teleop/default/m2s/delivered")
                pub = s.declare_publisher("teleop/default/m2s/sent", express=True)
                time.sleep(0.3)
                sent = paced_publish([pub], N, 1000.0)
                t_end = time.monotonic() + 3.0
                while len(rx.got) < N and time.monotonic() < t_end:
                    time.sleep(0.05)
            r.stop()
        records = sorted(
            (
                RelayRecord.decode(x.data)
                for x in iter_records(record, ["teleop/default/relay/m2s"])
            ),
            key=lambda rr: rr.relay_seq,
        )
    scenario = load_profiles(f"scenario:{STEP}")[0]
    rngs, state, same = ChannelRngs.from_seed(0, "m2s"), ChannelState(), 0
    for rr in records:
        res = draw_detailed(scenario, state, rr.t_in_ns, rngs)
        state = res.state
        same += res.delay_ns[0] == rr.drawn_delay_ns
    got = sorted(rx.got)
    seqs = np.array([g[0] for g in got])
    delay = np.array([(g[2] - g[1]) * 1e-9 for g in got])
    t_rel = np.array([sent[q] - sent[0] for q in seqs]) * 1e-9
    print(
        f"run {i}: sent {N}, received {len(got)}, distinct {len(set(seqs.tolist()))}, "
        f"relay draws equal to the simulator's {same}/{len(records)}",
        flush=True,
    )
    # probes sent within 10 ms of the switch may fall on either side (transport time)
    for name, mask, d in (
        ("before 3 s", t_rel < 2.99, 0.2),
        ("after 3 s ", t_rel > 3.01, 0.6),
    ):
        x = delay[mask]
        excess = (x - d) * 1e3
        print(
            f"  {name}: {x.size} probes, delay mean {x.mean() * 1e3:.3f} ms, min "
            f"{x.min() * 1e3:.3f} ms, max {x.max() * 1e3:.3f} ms; excess over {d} s "
            f"p50 {np.percentile(excess, 50):.3f} ms p99 {np.percentile(excess, 99):.3f} ms "
            f"max {excess.max():.3f} ms",
            flush=True,
        )


def main() -> int:
    p = argparse.ArgumentParser()
    p.add_argument("--runs", type=int, default=3)
    args = p.parse_args()
    for i in range(args.runs):
        run_once(i)
    return 0


if __name__ == "__main__":
    sys.exit(main())
