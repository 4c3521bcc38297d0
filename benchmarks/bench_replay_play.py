"""Timing of ``teleop-replay play`` against a Zenoh subscriber process on loopback.

Plays the tests' 3 s log (two topics at 1 kHz, ``tests/test_replay_play.py``) to a
subscriber in its own process, once per rate and run, and prints the player's publish
lateness (p50, p99, max, actual minus target time), its wall time against the log's span
divided by the rate, and the wall-time ratio of each rate to rate 1: the figures the
test no longer bounds (it checks order, counts and never-early).

    python benchmarks/bench_replay_play.py [--repeat 3] [--rates 1,2]
"""

from __future__ import annotations

import argparse
import sys

from benchlib import figure, repeat, scratch, use_tests


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--repeat", type=int, default=3, help="runs (each plays every rate)")
    p.add_argument("--rates", default="1,2", help="comma-separated playback rates")
    args = p.parse_args(argv)
    rates = args.rates.split(",")
    use_tests()
    from test_replay_play import SPAN_S, play_twice, write_2khz_log  # noqa: PLC0415

    with scratch("bench_replay_play_") as d:
        log = write_2khz_log(d / "2khz.mcap")

        def one(i: int) -> dict:
            out = d / f"run{i}"
            out.mkdir()
            return dict(zip(rates, play_twice(log, out, *rates), strict=True))

        runs = repeat(args.repeat, one, "play")
    print(f"teleop-replay play, {SPAN_S:.4f} s of log, 2 topics at 1 kHz, to a subscriber process")
    for rate in rates:
        stats = [r[rate][0] for r in runs]
        got = [sum(r[rate][1]["counts"].values()) for r in runs]
        print(f"rate {rate}: published {[s['published'] for s in stats]}, received {got}")
        for q in ("p50", "p99", "max"):
            figure(f"  rate {rate} lateness {q}", [s[f"lateness_{q}_s"] for s in stats], "us", 1e6)
        figure(
            f"  rate {rate} wall time beyond span / rate",
            [s["wall_s"] - SPAN_S / float(rate) for s in stats],
        )
        if rate != rates[0]:
            figure(
                f"  wall time rate {rate} / rate {rates[0]}",
                [r[rate][0]["wall_s"] / r[rates[0]][0]["wall_s"] for r in runs],
                "",
                1.0,
            )
    return 0


if __name__ == "__main__":
    sys.exit(main())
