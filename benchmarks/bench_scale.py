"""Scale benchmark of teleop-netem: N station pairs at 1 kHz each way through one relay.

For N = 1, 2, 4, ... (``--pairs``) it starts a fresh relay (as deployed: SCHED_FIFO release
thread, recording to MCAP unless ``--no-record``) and two stand-in processes on loopback:
the "masters" publish probes on ``teleop/bN-k/m2s/sent`` for every pair k and receive
``.../s2m/delivered``, the "slaves" the reverse, each in one paced 1 kHz loop that puts
one 100-byte probe per pair per period (express, BLOCK, like the stations). Reported per
N: the relay's release lateness (actual minus scheduled release, measured inside the
relay) p50/p99 over both directions, relay CPU (% of one core, from /proc), messages lost
end to end, and what the relay dropped or shed. Stops after the first N whose lateness p99
exceeds ``--limit-s`` (1 ms).

The stand-ins are far cheaper than real stations (no physics, no recording), so on one
host the figure is an upper bound for pairs whose stations share the relay's machine and
about right for a relay host of its own with the same CPU.

    python benchmarks/bench_scale.py [--pairs 1,2,4,6,8,12,16] [--duration-s 6]
        [--delay gaussian:0.5,0.025] [--no-record] [--json out.json]
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import zenoh

from common.channel.models import delay_moments
from common.channel.spec import parse_delay_spec
from netem.probe import PROBE, client_session, free_port, relay
from netem.relay import ADMIN_KEY

CLK_TCK = os.sysconf("SC_CLK_TCK")
RATE_HZ = 1000.0
PAD = b"x" * 84  # probe 16 B + 84 B = 100 B, a message of a station's size (Command: 156 B)


def cpu_s(pid: int) -> float:
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / CLK_TCK  # utime + stime


def side(args: argparse.Namespace) -> int:
    """Stand-in for N masters (or N slaves): one paced loop, N publishers, N receivers."""
    tx, rx = ("m2s", "s2m") if args.side == "masters" else ("s2m", "m2s")
    names = [f"b{args.n}-{k}" for k in range(args.n)]
    n = round(args.duration_s * RATE_HZ)
    counts = dict.fromkeys(names, 0)
    delays: list[int] = []

    def receiver(name: str):
        def on_sample(sample: zenoh.Sample) -> None:
            t = time.monotonic_ns()
            _, t0 = PROBE.unpack_from(sample.payload.to_bytes())
            counts[name] += 1
            delays.append(t - t0)

        return on_sample

    with client_session(args.connect) as s:
        subs = [s.declare_subscriber(f"teleop/{p}/{rx}/delivered", receiver(p)) for p in names]
        pubs = [
            s.declare_publisher(
                f"teleop/{p}/{tx}/sent",
                express=True,
                congestion_control=zenoh.CongestionControl.BLOCK,
            )
            for p in names
        ]
        if args.rt_priority > 0:
            with contextlib.suppress(OSError):
                os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(args.rt_priority))
        time.sleep(0.5)
        print("go", flush=True)
        sys.stdin.readline()
        c0, w0 = time.process_time(), time.monotonic()
        period = round(1e9 / RATE_HZ)
        t_next = time.monotonic_ns()
        late = 0
        for k in range(n):
            now = time.monotonic_ns()
            if t_next > now:
                time.sleep((t_next - now) * 1e-9)
            elif now - t_next > 500_000:
                late += 1
            data = PROBE.pack(k, time.monotonic_ns()) + PAD
            for pub in pubs:
                pub.put(data)
            t_next += period
        time.sleep(args.tail_s)
        cpu = (time.process_time() - c0) / (time.monotonic() - w0)
        got = dict(counts)
        for e in subs:
            e.undeclare()
    d = np.array(delays, dtype=np.int64) * 1e-9
    print(
        json.dumps(
            {
                "received_direction": rx,
                "sent_per_pair": n,
                "received": got,
                "delay_p50_s": float(np.median(d)) if len(d) else None,
                "cpu_fraction": cpu,
                "late_periods": late,
            }
        ),
        flush=True,
    )
    return 0


def run_n(args: argparse.Namespace, n: int, tmp: Path) -> dict:
    """One relay, N pairs for ``duration_s``; the row of the table."""
    mean_s, std_s = delay_moments(parse_delay_spec(args.delay).delay)
    tail_s = mean_s + 6 * std_s + 0.5
    ep = f"tcp/127.0.0.1:{free_port()}"
    in_flight = 2 * n * RATE_HZ * (mean_s + 6 * std_s)
    relay_args = ["--listen", ep, "--delay", args.delay, "--seed", "1"]
    relay_args += ["--capacity", str(max(8192, int(4 * in_flight)))]
    relay_args += ["--rt-priority", str(args.rt_priority)]
    if not args.no_record:
        relay_args += ["--record", str(tmp / f"relay-{n}.mcap")]
    with relay(relay_args) as r:
        sides = [
            subprocess.Popen(
                [
                    sys.executable,
                    __file__,
                    "--side",
                    role,
                    "--n",
                    str(n),
                    "--connect",
                    ep,
                    "--duration-s",
                    str(args.duration_s),
                    "--tail-s",
                    str(tail_s),
                    "--rt-priority",
                    str(args.rt_priority),
                ],
                stdin=subprocess.PIPE,
                stdout=subprocess.PIPE,
                text=True,
                start_new_session=True,
            )
            for role in ("masters", "slaves")
        ]
        try:
            for st in sides:
                assert st.stdout.readline().strip() == "go"
            relay_cpu0, t0 = cpu_s(r.proc.pid), time.monotonic()
            for st in sides:
                st.stdin.write("\n")
                st.stdin.flush()
            time.sleep(args.duration_s)
            relay_cpu = (cpu_s(r.proc.pid) - relay_cpu0) / (time.monotonic() - t0)
            results = [
                json.loads(st.communicate(timeout=args.duration_s + tail_s + 60)[0]) for st in sides
            ]
            with client_session(ep) as s:
                status = json.loads(
                    next(iter(s.get(ADMIN_KEY, timeout=5.0))).ok.payload.to_string()
                )
        finally:
            for st in sides:
                if st.poll() is None:
                    st.kill()
        r.stop()
    lat = status["stats"]
    sent = sum(res["sent_per_pair"] * n for res in results)
    received = sum(sum(res["received"].values()) for res in results)
    return {
        "pairs": n,
        "messages_per_s_through_relay": 2 * n * RATE_HZ,
        "lateness_p50_s": max(lat[d]["lateness_p50_s"] for d in ("m2s", "s2m")),
        "lateness_p99_s": max(lat[d]["lateness_p99_s"] for d in ("m2s", "s2m")),
        "lateness_max_s": max(lat[d]["lateness_max_s"] for d in ("m2s", "s2m")),
        "relay_cpu_fraction": relay_cpu,
        "sent": sent,
        "received": received,
        "loss": 1.0 - received / sent,
        "relay_dropped": sum(lat[d]["dropped"] for d in ("m2s", "s2m")),
        "relay_shed": sum(lat[d].get("shed", 0) for d in ("m2s", "s2m")),
        "stand_in_cpu_fraction": [res["cpu_fraction"] for res in results],
        "stand_in_late_periods": [res["late_periods"] for res in results],
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--pairs", default="1,2,4,6,8,12,16,24", help="N values, increasing")
    p.add_argument("--duration-s", type=float, default=6.0)
    p.add_argument("--delay", default="gaussian:0.5,0.025")
    p.add_argument("--limit-s", type=float, default=0.001, help="lateness p99 limit [s]")
    p.add_argument("--rt-priority", type=int, default=10, help="as teleop-demo; 0 = off")
    p.add_argument("--no-record", action="store_true", help="relay without --record")
    p.add_argument("--json", help="write the table here")
    p.add_argument("--side", choices=("masters", "slaves"), help=argparse.SUPPRESS)
    p.add_argument("--n", type=int, help=argparse.SUPPRESS)
    p.add_argument("--connect", help=argparse.SUPPRESS)
    p.add_argument("--tail-s", type=float, default=1.0, help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.side:
        return side(args)

    rows = []
    rec = "no recording" if args.no_record else "recording to MCAP"
    print(
        f"profile {args.delay}, 1 kHz each way per pair, {args.duration_s:g} s per N, "
        f"relay {rec}, rt-priority {args.rt_priority}, {os.cpu_count()} CPUs"
    )
    print(
        f"{'N':>3} {'msg/s':>7} {'late p50':>9} {'late p99':>9} {'late max':>9} "
        f"{'relay CPU':>9} {'loss':>7} {'dropped':>7} {'shed':>5}"
    )
    with tempfile.TemporaryDirectory() as tmp:
        for n in (int(x) for x in args.pairs.split(",")):
            row = run_n(args, n, Path(tmp))
            rows.append(row)
            print(
                f"{n:>3} {row['messages_per_s_through_relay']:>7.0f} "
                f"{row['lateness_p50_s'] * 1e6:>7.0f}us {row['lateness_p99_s'] * 1e6:>7.0f}us "
                f"{row['lateness_max_s'] * 1e3:>7.1f}ms {row['relay_cpu_fraction']:>9.0%} "
                f"{row['loss']:>7.2%} {row['relay_dropped']:>7} {row['relay_shed']:>5}",
                flush=True,
            )
            if row["lateness_p99_s"] > args.limit_s:
                break
    ok = [r["pairs"] for r in rows if r["lateness_p99_s"] <= args.limit_s]
    print(f"largest N with lateness p99 <= {args.limit_s * 1e3:g} ms: {max(ok) if ok else 'none'}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(rows, f, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
