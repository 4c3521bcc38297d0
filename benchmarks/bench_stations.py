"""Networked-path benchmark: run teleop-demo N times and tabulate loop timing and relay lateness.

One line per run: tracking error, each station's period error (p50, p99, max) and fraction
of periods within +-0.5 ms, the relay's lateness and the wall time; then each figure over
the runs. These are the timing figures ``tests/test_demo.py`` does not bound (it checks
tracking against the simulator and that every period ran); its settings are

    python benchmarks/bench_stations.py --runs 3 --set reference.draw_s=6 --set reference.hold_s=3

Usage: python benchmarks/bench_stations.py [--runs 3] [--set k=v ...] [teleop-demo flags]
"""

from __future__ import annotations

import argparse
import json
import signal
import subprocess
import sys

from benchlib import figure, scratch

from netem.probe import free_port


def run_demo(cmd: list[str], timeout_s: float) -> None:
    """Run teleop-demo; on a timeout SIGINT it, so it stops its three processes itself."""
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        _, err = proc.communicate(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        proc.send_signal(signal.SIGINT)
        try:
            proc.communicate(timeout=60)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait(timeout=10)
        raise
    if proc.returncode != 0:
        raise RuntimeError(f"teleop-demo exited with {proc.returncode}: {err.strip()}")


def main() -> int:
    p = argparse.ArgumentParser()
    p.add_argument("--runs", type=int, default=3)
    args, rest = p.parse_known_args()
    rows = []
    for i in range(args.runs):
        with scratch(f"bench_stations_{i}_") as out:
            cmd = [sys.executable, "-m", "tools.demo", "--out", str(out)]
            cmd += ["--listen", f"tcp/127.0.0.1:{free_port()}", *rest]
            run_demo(cmd, timeout_s=300)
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
    print(f"over {len(rows)} runs:")
    figure("  wall time", [s["wall_s"] for s in rows], "s", 1.0)
    for role in ("master", "slave"):
        figure(
            f"  {role} periods within +-0.5 ms",
            [s[f"{role}_timing"]["within_tolerance_fraction"] for s in rows],
            "",
            1.0,
        )
    figure("  relay lateness p99", [s["relay_lateness_p99_s"] for s in rows], "us", 1e6)
    return 0


if __name__ == "__main__":
    sys.exit(main())
