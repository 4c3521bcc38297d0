"""Networked-path benchmark: run teleop-demo N times and tabulate loop timing and relay lateness.

Usage: python benchmarks/bench_stations.py [--runs 3] [--set k=v ...] [teleop-demo flags]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

from netem.probe import free_port


def main() -> int:
    p = argparse.ArgumentParser()
    p.add_argument("--runs", type=int, default=3)
    args, rest = p.parse_known_args()
    rows = []
    for i in range(args.runs):
        out = Path(tempfile.mkdtemp(prefix=f"bench_stations_{i}_"))
        cmd = [
            sys.executable,
            "-m",
            "tools.demo",
            "--out",
            str(out),
            "--listen",
            f"tcp/127.0.0.1:{free_port()}",
            *rest,
        ]
        subprocess.run(cmd, check=True, capture_output=True, timeout=300)
        s = json.loads((out / "summary.json").read_text())
        rows.append(s)
        mt, st = s["master_timing"], s["slave_timing"]
        print(
            f"run {i}: rms {s['delay_aligned_rms_rad'] * 1e3:.3f} mrad, final "
            f"{s['final_error_rad'] * 1e3:.3f} mrad | master |e| p50 "
            f"{mt['p50_abs_error_s'] * 1e6:.0f} us p99 {mt['p99_abs_error_s'] * 1e6:.0f} us "
            f"max {mt['max_abs_error_s'] * 1e6:.0f} us within {mt['within_tolerance_fraction']:.4f}"
            f" | slave p50 {st['p50_abs_error_s'] * 1e6:.0f} us p99 "
            f"{st['p99_abs_error_s'] * 1e6:.0f} us max {st['max_abs_error_s'] * 1e6:.0f} us "
            f"within {st['within_tolerance_fraction']:.4f} | relay lateness p50 "
            f"{s['relay_lateness_p50_s'] * 1e6:.0f} us p99 {s['relay_lateness_p99_s'] * 1e6:.0f} us"
            f" | wall {s['wall_s']:.1f} s",
            flush=True,
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
