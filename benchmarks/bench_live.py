"""Live view cost: the stations' loop timing with and without a connected Foxglove client.

Runs ``teleop-demo`` alternately without ``--live`` and with ``--live PORT`` and a client
(``plumbing.live.LiveClient``, subprotocol ``foxglove.websocket.v1``, so through the
front) that subscribes to every channel and reads everything for the whole run. Prints
per run each station's period error (p50, p99, max) and the fraction of periods within
+-0.5 ms, the client's message count (all, and in the first 4 s after the command,
feedback and state channels were advertised), then the medians and the with/without
ratios, all from this one invocation.

Usage: python benchmarks/bench_live.py [--runs 2] [--duration-s 10]
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import threading
import time

from benchlib import scratch, use_tests

use_tests()

from netem.probe import free_port  # noqa: E402
from plumbing.live import LEGACY_SUBPROTOCOL, LiveClient  # noqa: E402

WANTED = {
    "teleop/default/m2s/sent",
    "teleop/default/s2m/delivered",
    "teleop/default/master/state",
    "teleop/default/slave/state",
}


def follow(port: int, stop: threading.Event, out: dict) -> None:
    """Read the demo's view until it closes: total count and count in a 4 s window."""
    client = None
    while client is None and not stop.is_set():
        try:
            client = LiveClient(f"ws://127.0.0.1:{port}", LEGACY_SUBPROTOCOL)
        except OSError:
            time.sleep(0.05)
    if client is None:
        return
    out.update(total=0, in_4s=0)
    t_window = None
    try:
        while not stop.is_set():
            try:
                got = client.receive(0.2)
            except ConnectionError:
                break
            if got is None:
                continue
            out["total"] += 1
            now = time.monotonic()
            if t_window is None and {c["topic"] for c in client.channels.values()} >= WANTED:
                t_window = now
            if t_window is not None and now - t_window <= 4.0:
                out["in_4s"] += 1
    finally:
        client.close()


def run(live: bool, duration_s: float) -> dict:
    with scratch("bench_live_") as out:
        cmd = [sys.executable, "-m", "tools.demo", "--out", str(out), "--duration-s"]
        cmd += [str(duration_s), "--listen", f"tcp/127.0.0.1:{free_port()}"]
        seen: dict = {}
        stop = threading.Event()
        reader = None
        if live:
            port = free_port()
            cmd += ["--live", str(port)]
            reader = threading.Thread(target=follow, args=(port, stop, seen), daemon=True)
            reader.start()
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
        stop.set()
        if reader is not None:
            reader.join(timeout=10)
        if proc.returncode != 0:
            raise RuntimeError(proc.stderr.strip())
        s = json.loads((out / "summary.json").read_text())
    row = {"live": live, "messages": seen.get("total"), "in_4s": seen.get("in_4s")}
    for role in ("master", "slave"):
        t = s[f"{role}_timing"]
        row[role] = {
            "p50_us": t["p50_abs_error_s"] * 1e6,
            "p99_us": t["p99_abs_error_s"] * 1e6,
            "max_us": t["max_abs_error_s"] * 1e6,
            "within": t["within_tolerance_fraction"],
        }
    return row


def main() -> int:
    p = argparse.ArgumentParser()
    p.add_argument("--runs", type=int, default=2)
    p.add_argument("--duration-s", type=float, default=10.0)
    args = p.parse_args()
    rows = []
    for i in range(args.runs):
        for live in (False, True):
            row = run(live, args.duration_s)
            rows.append(row)
            parts = [f"run {i} {'live+client' if live else 'no live   '}:"]
            for role in ("master", "slave"):
                r = row[role]
                parts.append(
                    f"{role} |e| p50 {r['p50_us']:.0f} us p99 {r['p99_us']:.0f} us max "
                    f"{r['max_us']:.0f} us within {r['within']:.4f}"
                )
            if live:
                parts.append(f"client got {row['messages']} ({row['in_4s']} in 4 s)")
            print(" | ".join(parts), flush=True)
    print(f"medians over {args.runs} runs each (ratio = with client / without):")
    for role in ("master", "slave"):
        for key in ("p50_us", "p99_us", "max_us", "within"):
            a = statistics.median(r[role][key] for r in rows if not r["live"])
            b = statistics.median(r[role][key] for r in rows if r["live"])
            unit = "" if key == "within" else " us"
            print(f"  {role} {key:7s} without {a:.4g}{unit}, with {b:.4g}{unit}, ratio {b / a:.3f}")
    counts = [r["in_4s"] for r in rows if r["live"]]
    print(f"  client messages in 4 s: median {statistics.median(counts):.0f}, min {min(counts)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
