"""Simulator speed: simulated seconds per wall second at 1 kHz, per robot and method.

Prints one row per (robot, method): real-time factor of the closed loop alone (CPU time of
``common.sim.run``), and with the MCAP export that ``teleop-sim --mcap`` adds. Ratios in
one run are what to compare; absolute figures depend on the machine. The first line says
whether the hot modules run compiled (setup.py) or as their sources; run it again with
``TELEOP_PURE_PYTHON=1`` for the other.

    python benchmarks/bench_sim.py [--duration-s 10] [--robots pantograph,scara]
"""

import argparse
import os
import tempfile
import time

from common.accel import build_mode
from common.channel.spec import parse_profile_argument
from common.config import resolve
from common.control.methods import method_names
from common.sim import run
from plumbing.recorder import Recorder, SimSink


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--duration-s", type=float, default=10.0)
    p.add_argument("--robots", default="pantograph,scara")
    p.add_argument("--methods", default=",".join(method_names()))
    p.add_argument("--repeat", type=int, default=2, help="best of N")
    args = p.parse_args()
    m2s, s2m = parse_profile_argument("gaussian:0.5,0.025")
    print(f"hot path: {build_mode()}")
    print(f"{'robot':11s} {'method':7s} {'loop x':>8s} {'us/step':>8s} {'+mcap x':>8s}")
    for robot in args.robots.split(","):
        for method in args.methods.split(","):
            cfg = resolve(None, [], robot=robot, method=method)
            best = float("inf")
            for _ in range(args.repeat):
                t0 = time.process_time()
                result = run(cfg, m2s, s2m, duration_s=args.duration_s)
                best = min(best, time.process_time() - t0)
            sim_s = result.log.n * result.log.dt_s
            with tempfile.TemporaryDirectory() as d:
                t0 = time.process_time()
                with Recorder(os.path.join(d, "r.mcap")) as rec:
                    run(cfg, m2s, s2m, duration_s=args.duration_s, sink=SimSink(rec))
                mcap_s = time.process_time() - t0 - best
            print(
                f"{robot:11s} {method:7s} {sim_s / best:8.1f} {best / result.log.n * 1e6:8.1f} "
                f"{sim_s / (best + mcap_s):8.1f}"
                + ("  (diverged early)" if result.log.diverged else "")
            )


if __name__ == "__main__":
    main()
