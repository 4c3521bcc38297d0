"""Cost of a hostile payload at the slave: decode, judge and count, per message.

A flood of garbage must not stall a 1 kHz loop: prints the time per rejected payload
through the station's own path (``Command.decode``, then ``slave_period``), for random
bytes, oversize payloads and well-formed commands with hostile content.

    python benchmarks/bench_hostile.py [--n 20000]
"""

import argparse
import math
import time

import numpy as np

from common.config import Config
from common.messages import CDR_LE_HEADER, Command, MessageError, spec_of
from common.model.devices import DeviceReading
from common.station.build import slave_params
from common.station.slave import slave_init, slave_period

NAN2 = (math.nan, math.nan)


def payloads(kind: str, n: int, rng: np.random.Generator) -> list[bytes]:
    size = spec_of(Command).size
    if kind == "random bytes":
        return [rng.bytes(int(rng.integers(0, 2 * size))) for _ in range(n)]
    if kind == "oversize 10 kB":
        return [b"\x00" * 10_000] * n
    out = []
    for i in range(n):
        v = float(rng.choice([math.nan, math.inf, 1e300, 0.1]))
        out.append(
            Command(
                i,
                1,
                i,
                (v, 0.0),
                (0.0, 0.0),
                (0.0, 0.0),
                (1.0, 1.0),
                (0.1, 0.1),
                1,
                (0.0, 0.0),
                (0.0, 0.0),
                0.0,
            )
        )
    return [c.encode() for c in out]


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--n", type=int, default=20_000)
    args = p.parse_args()
    sp = slave_params(Config())
    reading = DeviceReading((0.0, 0.0), (0.0, 0.0), (0.0, 0.0), (0.0, 0.0), (0.0, 0.0), NAN2, NAN2)
    rng = np.random.default_rng(123)
    print(f"{'payload':22s} {'us per payload':>15s}")
    for kind in ("random bytes", "oversize 10 kB", "hostile content"):
        data = payloads(kind, args.n, rng)
        state = slave_init(sp, (0.0, 0.0), 7)
        t0 = time.perf_counter()
        for k in range(0, args.n, 10):  # ten arrivals per period
            arrivals = []
            for d in data[k : k + 10]:
                try:
                    arrivals.append((k, Command.decode(d)))
                except MessageError:
                    arrivals.append((k, None))
            state, _ = slave_period(sp, state, k * 1_000_000, 0, arrivals, reading)
        dt = time.perf_counter() - t0
        print(f"{kind:22s} {dt / args.n * 1e6:15.2f}")
    print(f"({CDR_LE_HEADER.hex()} header; periods include the law and the feedback record)")


if __name__ == "__main__":
    main()
