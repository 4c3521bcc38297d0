"""Benchmark of teleop-netem: 1 kHz each way through the relay under N(0.5 s, 0.025 s).

Starts the relay and two station stand-ins (separate processes on loopback): the "master"
publishes probes on ``teleop/bench/m2s/sent`` and receives ``.../s2m/delivered``, the
"slave" the reverse. Reports, per direction: relay lateness p50/p99/max (measured inside
the relay, actual minus scheduled release), realized end-to-end delay mean/sigma versus the
profile, its spread robustly (IQR / 1.349) and its p99, loss, and CPU% of every process.
With ``--delay constant:0.05`` the spread and p99 beyond 50 ms are the transport's jitter
and tail (the figures ``tests/test_netem.py`` no longer bounds).

``--cases`` adds the timing figures of two relay tests, each run ``--repeat`` times with
the tests' own scenario functions (``tests/test_netem.py``):

* ``profile-change``: how long a profile query took to be acknowledged, when the relay
  applied it, and how long after the request the first probe with the new delay was sent;
* ``slow-consumer``: the relay's release lateness while one consumer takes 20 ms a message.

    python benchmarks/bench_relay.py [--duration-s 10] [--rate-hz 1000]
        [--delay gaussian:0.5,0.025] [--record /tmp/bench.mcap] [--json out.json]
        [--cases main,profile-change,slow-consumer] [--repeat 5]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time

import numpy as np
import zenoh
from benchlib import figure, repeat, scratch, use_tests

from common.channel.models import delay_moments
from common.channel.spec import parse_delay_spec
from netem.probe import Receiver, client_session, free_port, paced_publish, relay
from netem.relay import ADMIN_KEY

CLK_TCK = os.sysconf("SC_CLK_TCK")


def cpu_s(pid: int) -> float:
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / CLK_TCK  # utime + stime


def station(args: argparse.Namespace) -> int:
    """One station stand-in: publish its direction, receive the other, print JSON."""
    tx, rx = ("m2s", "s2m") if args.station == "master" else ("s2m", "m2s")
    n = round(args.duration_s * args.rate_hz)
    with client_session(args.connect) as s:
        receiver = Receiver(s, f"teleop/bench/{rx}/delivered")
        # BLOCK: loss measured here is the relay's, not the station publisher's DROP
        pub = s.declare_publisher(
            f"teleop/bench/{tx}/sent",
            express=True,
            congestion_control=zenoh.CongestionControl.BLOCK,
        )
        time.sleep(0.5)
        print("go", flush=True)
        sys.stdin.readline()
        c0, t0 = time.process_time(), time.monotonic()
        paced_publish([pub], n, args.rate_hz)
        time.sleep(args.tail_s)
        cpu = (time.process_time() - c0) / (time.monotonic() - t0)
        got = list(receiver.got)
    d = np.array([(t - t_send) * 1e-9 for _, t_send, t in got])
    seqs = {seq for seq, _, _ in got}
    print(
        json.dumps(
            {
                "direction_received": rx,
                "sent": n,
                "received": len(got),
                "unique": len(seqs),
                "delay_mean_s": float(d.mean()) if len(d) else None,
                "delay_std_s": float(d.std()) if len(d) else None,
                "delay_p50_s": float(np.median(d)) if len(d) else None,
                "delay_p99_s": float(np.percentile(d, 99)) if len(d) else None,
                "delay_iqr_sigma_s": float(np.subtract(*np.percentile(d, [75, 25])) / 1.349)
                if len(d)
                else None,
                "cpu_fraction": cpu,
            }
        ),
        flush=True,
    )
    return 0


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--duration-s", type=float, default=10.0)
    p.add_argument("--rate-hz", type=float, default=1000.0)
    p.add_argument("--delay", default="gaussian:0.5,0.025")
    p.add_argument("--record", help="let the relay record to this MCAP file")
    p.add_argument("--json", help="write the results here")
    p.add_argument(
        "--cases",
        default="main",
        help="comma-separated: main (the 1 kHz run above), profile-change, slow-consumer",
    )
    p.add_argument("--repeat", type=int, default=5, help="runs of each extra case")
    p.add_argument("--station", choices=("master", "slave"), help=argparse.SUPPRESS)
    p.add_argument("--connect", help=argparse.SUPPRESS)
    p.add_argument("--tail-s", type=float, default=1.0, help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.station:
        return station(args)
    cases = args.cases.split(",")
    unknown = set(cases) - {"main", "profile-change", "slow-consumer"}
    if unknown:
        p.error(f"unknown case {sorted(unknown)[0]!r}")
    if "main" in cases:
        main_case(args)
    if "profile-change" in cases:
        profile_change_case(args.repeat)
    if "slow-consumer" in cases:
        slow_consumer_case(args.repeat)
    return 0


def profile_change_case(n: int) -> None:
    """Profile change by query, 50 ms -> 200 ms at 1 kHz (test_netem's scenario)."""
    use_tests()
    from test_netem import run_profile_change  # noqa: PLC0415

    def one(i: int) -> dict:
        with scratch("bench_relay_change_") as d:
            run = run_profile_change(d / "relay.mcap")
        new = run["drawn_ns"] == 200_000_000
        return {
            "ack_s": (run["t1"] - run["t0"]) * 1e-9,
            "applied_s": (run["reply"]["t_ns"] - run["t0"]) * 1e-9,
            "first_new_s": (run["t_send"][new].min() - run["t0"]) * 1e-9,
        }

    runs = repeat(n, one, "profile-change")
    print("profile change by query (request -> ...), 1 kHz, 50 ms -> 200 ms:")
    figure("  acknowledged (reply received)", [r["ack_s"] for r in runs])
    figure("  applied in the relay", [r["applied_s"] for r in runs])
    figure("  first probe with the new delay sent", [r["first_new_s"] for r in runs])


def slow_consumer_case(n: int) -> None:
    """Relay lateness with one consumer taking 20 ms a message (test_netem's scenario)."""
    use_tests()
    from test_netem import run_slow_consumer  # noqa: PLC0415

    runs = repeat(n, lambda i: run_slow_consumer(), "slow-consumer")
    stats = [r["status"]["stats"]["m2s"] for r in runs]
    print("slow consumer (2 pairs at 1 kHz, 50 ms; pair b's consumer 20 ms a message):")
    for q in ("p50", "p99", "max"):
        figure(f"  relay lateness {q}", [s[f"lateness_{q}_s"] for s in stats])
    figure(
        "  fast pair's realized delay p99",
        [float(np.percentile(r["fast_delays_s"], 99)) for r in runs],
    )


def main_case(args: argparse.Namespace) -> None:
    """The 1 kHz-each-way run through the relay with two station stand-ins."""
    mean_s, std_s = delay_moments(parse_delay_spec(args.delay).delay)
    ep = f"tcp/127.0.0.1:{free_port()}"
    relay_args = ["--listen", ep, "--delay", args.delay, "--seed", "1"]
    if args.record:
        relay_args += ["--record", args.record]
    tail_s = mean_s + 6 * std_s + 0.5
    with relay(relay_args) as r:
        stations = [
            subprocess.Popen(
                [
                    sys.executable,
                    __file__,
                    "--station",
                    role,
                    "--connect",
                    ep,
                    "--duration-s",
                    str(args.duration_s),
                    "--rate-hz",
                    str(args.rate_hz),
                    "--tail-s",
                    str(tail_s),
                ],
                stdin=subprocess.PIPE,
                stdout=subprocess.PIPE,
                text=True,
                start_new_session=True,
            )
            for role in ("master", "slave")
        ]
        try:
            for st in stations:
                assert st.stdout.readline().strip() == "go"
            relay_cpu0, t0 = cpu_s(r.proc.pid), time.monotonic()
            for st in stations:
                st.stdin.write("\n")
                st.stdin.flush()
            results = [
                json.loads(st.communicate(timeout=args.duration_s + tail_s + 60)[0])
                for st in stations
            ]
            relay_cpu = (cpu_s(r.proc.pid) - relay_cpu0) / (time.monotonic() - t0)
            with client_session(ep) as s:
                status = json.loads(
                    next(iter(s.get(ADMIN_KEY, timeout=5.0))).ok.payload.to_string()
                )
        finally:
            for st in stations:
                if st.poll() is None:
                    st.kill()
        r.stop()

    out = {
        "profile": args.delay,
        "rate_hz": args.rate_hz,
        "duration_s": args.duration_s,
        "relay_cpu_fraction": relay_cpu,
        "directions": {},
    }
    print(f"profile {args.delay}, {args.rate_hz:g} Hz each way, {args.duration_s:g} s")
    for res, role in zip(results, ("master", "slave"), strict=True):
        d = res["direction_received"]
        rs = status["stats"][d]
        row = {
            **res,
            "station_receiving": role,
            "loss": 1.0 - res["unique"] / res["sent"],
            "relay_lateness_p50_s": rs["lateness_p50_s"],
            "relay_lateness_p99_s": rs["lateness_p99_s"],
            "relay_lateness_max_s": rs["lateness_max_s"],
            "relay_delay_mean_s": rs["delay_mean_s"],
            "relay_delay_std_s": rs["delay_std_s"],
            "relay_dropped": rs["dropped"],
            "relay_in": rs["in"],
            "relay_out": rs["out"],
        }
        out["directions"][d] = row
        rel_std = (res["delay_std_s"] / std_s - 1) * 100 if std_s else 0.0
        print(
            f"{d}: sent {res['sent']} relay in {rs['in']} out {rs['out']} received "
            f"{res['received']} (loss {row['loss']:.2%}) | "
            f"relay lateness p50 {rs['lateness_p50_s'] * 1e6:.0f} us p99 "
            f"{rs['lateness_p99_s'] * 1e6:.0f} us max {rs['lateness_max_s'] * 1e3:.2f} ms | "
            f"end-to-end mean {res['delay_mean_s'] * 1e3:.2f} ms "
            f"(profile {mean_s * 1e3:.1f}, diff {(res['delay_mean_s'] - mean_s) * 1e3:+.2f}) "
            f"sigma {res['delay_std_s'] * 1e3:.2f} ms "
            f"(profile {std_s * 1e3:.1f}, {rel_std:+.1f} %) "
            f"IQR sigma {res['delay_iqr_sigma_s'] * 1e3:.3f} ms "
            f"p99 {res['delay_p99_s'] * 1e3:.2f} ms | "
            f"in-relay mean {rs['delay_mean_s'] * 1e3:.2f} ms "
            f"sigma {rs['delay_std_s'] * 1e3:.2f} ms | "
            f"station CPU {res['cpu_fraction']:.1%}"
        )
    print(f"relay CPU {relay_cpu:.1%} of one core")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(out, f, indent=2)


if __name__ == "__main__":
    sys.exit(main())
