"""Throughput and peak memory of ``teleop-replay report`` and ``info`` on long synthetic logs.

Writes a simulator-shaped log with :class:`common.recorder.Recorder` (per 1 ms period:
master and slave state, command and feedback sent and delivered 0.5 s later = 6 messages),
then runs the subcommands in a child process and reads its peak RSS
(``getrusage(RUSAGE_CHILDREN)``, one child per measurement).

Usage::

    python benchmarks/bench_replay.py --messages 1000000 2000000 [--dir /tmp]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

from common.messages import Command, Feedback, MasterState, SlaveState, keys
from plumbing.recorder import Recorder

DELAY_NS = 500_000_000
PERIOD_NS = 1_000_000


def write_log(path: Path, messages: int) -> float:
    k = keys("default")
    meta = {"setup": {"source": "teleop-sim", "json": "{}"}}
    n = messages // 6
    t0 = time.perf_counter()
    with Recorder(path, metadata=meta) as rec:
        ch = {
            "ms": rec.register(k.master_state, MasterState),
            "ss": rec.register(k.slave_state, SlaveState),
            "cs": rec.register(k.m2s_sent, Command),
            "cd": rec.register(k.m2s_delivered, Command),
            "fs": rec.register(k.s2m_sent, Feedback),
            "fd": rec.register(k.s2m_delivered, Feedback),
        }
        lag = DELAY_NS // PERIOD_NS
        ring = lag + 1
        cmds: list[bytes] = [b""] * ring  # bounded: the generator must not grow either
        fbs: list[bytes] = [b""] * ring
        w = rec.write
        for i in range(n):
            t = i * PERIOD_NS
            q = (0.001 * (i % 1000), 0.5)
            if i >= lag:
                w(ch["cd"], t, cmds[(i - lag) % ring])
                w(ch["fd"], t, fbs[(i - lag) % ring])
            j = i - lag - 1
            w(
                ch["ss"],
                t,
                SlaveState(t, i, q, q, q, q, q, j, float(j), 0, 0, 0, 0, q, 0.0, q, 0.0).encode(),
            )
            fb = Feedback(t, 1, i, j, 0, 1, float(j), q, q, q, q, 0, q, q, q, q, 0.0).encode()
            w(ch["fs"], t, fb)
            c = Command(t, 1, i, q, q, q, q, q, 0, q, q, 0.0).encode()
            w(ch["cs"], t, c)
            state = MasterState(t, i, q, q, q, q, q, q, q, q, q, q, q, 0, -1, -1, 0, q, 0.0, 0)
            w(ch["ms"], t, state.encode())
            cmds[i % ring] = c
            fbs[i % ring] = fb
    return time.perf_counter() - t0


CHILD = (
    "import resource, runpy, sys\n"
    "sys.argv = ['teleop-replay', *sys.argv[1:]]\n"
    "try:\n"
    "    runpy.run_module('common.replay_cli', run_name='__main__')\n"
    "finally:\n"
    "    print('RSS', resource.getrusage(resource.RUSAGE_SELF).ru_maxrss, file=sys.stderr)\n"
)


def measure(args: list[str]) -> tuple[float, float]:
    """Wall time [s] and the child's own peak RSS [MiB]."""
    t0 = time.perf_counter()
    r = subprocess.run(
        [sys.executable, "-c", CHILD, *args],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
        check=True,
    )
    wall = time.perf_counter() - t0
    rss_kib = int(r.stderr.rsplit("RSS", 1)[1].split()[0])
    return wall, rss_kib / 1024.0


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--messages", type=int, nargs="+", default=[1_000_000, 2_000_000])
    p.add_argument("--dir", default="/tmp")
    args = p.parse_args()
    rows = []
    for m in args.messages:
        path = Path(args.dir) / f"bench_replay_{m}.mcap"
        t_write = write_log(path, m)
        out = Path(args.dir) / f"bench_replay_{m}_report"
        wall, rss = measure(["report", str(path), "--out", str(out), "--progress", "off"])
        mode = json.loads((out / "summary.json").read_text())["metrics_mode"]
        # Bounded mode from the start (what a 1 h log gets after the first 1 M periods).
        argv = ["report", str(path), "--out", str(out), "--progress", "off", "--no-plots"]
        wall_s, rss_s = measure([*argv, "--exact-limit", "1000"])
        wall_i, rss_i = measure(["info", str(path)])
        rows.append(
            {
                "messages": m,
                "file_mb": os.path.getsize(path) / 1e6,
                "write_s": t_write,
                "report_s": wall,
                "report_msgs_per_s": m / wall,
                "report_peak_rss_mb": rss,
                "metrics_mode": mode,
                "streamed_report_s": wall_s,
                "streamed_msgs_per_s": m / wall_s,
                "streamed_peak_rss_mb": rss_s,
                "info_s": wall_i,
                "info_peak_rss_mb": rss_i,
            }
        )
        print(json.dumps(rows[-1]), flush=True)
        path.unlink()


if __name__ == "__main__":
    main()
