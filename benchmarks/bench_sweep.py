"""Cases per minute of ``teleop-sweep`` on this machine, with 1 and 2 local Dask workers.

Runs the same grid (paper-length cases of the family below) on a local cluster of each
size and prints cases/min and the ratio. The cluster start is included: it is what a
user waits for.

    python3 benchmarks/bench_sweep.py [--cases N] [--duration-s S]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from tools.sweep import main as sweep  # noqa: E402

DELAYS = ["gaussian:0.5,0.025", "gaussian:0.8,0.1", "uniform:0.3,0.9", "step:0.2,1.0,4"]
METHODS = "smo,smo-dc,cdob"


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--seeds", default="0,1")
    p.add_argument("--duration-s", default="0", help="0: the reference's length")
    args = p.parse_args()
    n = len(METHODS.split(",")) * len(DELAYS) * len(args.seeds.split(","))
    rates = {}
    for workers in (1, 2):
        with tempfile.TemporaryDirectory() as out:
            argv = ["--methods", METHODS, "--delays", *DELAYS, "--seeds", args.seeds,
                    "--workers", str(workers), "--out", out, "--quiet", "--no-map"]  # fmt: skip
            if float(args.duration_s) > 0:
                argv += ["--duration-s", args.duration_s]
            t0 = time.perf_counter()
            assert sweep(argv) == 0
            wall = time.perf_counter() - t0
        rates[workers] = n / wall * 60.0
        print(f"workers {workers}: {n} cases in {wall:.1f} s = {rates[workers]:.1f} cases/min")
    print(f"speed-up 2 workers / 1 worker: {rates[2] / rates[1]:.2f}x")
    return 0


if __name__ == "__main__":
    sys.exit(main())
