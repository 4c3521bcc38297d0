"""Relay, slave and master on three network namespaces: timing figures of the run.

Runs the scenario of ``tests/test_netns.py`` (three namespaces joined by veth pairs; the
reference drawn in 4 s and held 4 s; the default N(0.5 s, 0.025 s) profile) ``--repeat``
times and prints the figures the test no longer bounds: the wall time of a run (start of
the relay to the slave's exit), each station's periods within +-0.5 ms, the relay's
release lateness, and the tracking error. Needs root; every namespace and process is
removed after each run, also on failure or Ctrl-C.

    python benchmarks/bench_netns.py [--repeat 2] [--keep]
"""

from __future__ import annotations

import argparse
import sys

from benchlib import figure, repeat, scratch, use_tests


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--repeat", type=int, default=2, help="runs")
    p.add_argument("--keep", action="store_true", help="keep each run's logs")
    args = p.parse_args(argv)
    use_tests()
    from test_netns import network_namespaces, run_three_hosts  # noqa: PLC0415

    def one(i: int) -> dict:
        with scratch(f"bench_netns_{i}_", args.keep) as d, network_namespaces() as hosts:
            return run_three_hosts(*hosts, d)

    runs = repeat(args.repeat, one, "three hosts")
    sums = [r["summary"] for r in runs]
    print("three hosts over veth (tests/test_netns.py scenario):")
    figure("  wall time", [r["wall_s"] for r in runs], "s", 1.0)
    for role in ("master", "slave"):
        figure(
            f"  {role} periods within +-0.5 ms",
            [s["loop_within_tolerance_fraction"][role] for s in sums],
            "",
            1.0,
        )
    for q in ("p50", "p99"):
        figure(f"  relay lateness {q}", [s[f"relay_lateness_{q}_s"] for s in sums], "us", 1e6)
    figure("  delay-aligned rms error", [s["delay_aligned_rms_rad"] for s in sums], "mrad")
    figure("  messages lost", [s["lost_messages"] for s in sums], "", 1.0)
    return 0


if __name__ == "__main__":
    sys.exit(main())
