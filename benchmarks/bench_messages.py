"""Encode/decode cost per message type and recorder write cost (µs per call).

Run: python benchmarks/bench_messages.py
"""

import os
import tempfile
import time
import timeit

import numpy as np

from common.messages import MESSAGE_TYPES, Command, spec_of
from plumbing.recorder import Recorder, ThreadedRecorder


def sample(cls, rng):
    values = {}
    for name, ros2 in spec_of(cls).fields:
        if ros2 == "float64[2]":
            values[name] = tuple(float(x) for x in rng.normal(size=2))
        elif ros2 == "float64":
            values[name] = float(rng.normal())
        else:
            values[name] = int(rng.integers(0, 2**62))
    return cls(**values)


def per_call_us(fn, number):
    best = min(timeit.repeat(fn, number=number, repeat=5))
    return best / number * 1e6


def main():
    rng = np.random.default_rng(0)
    n = 100_000
    print(f"{'type':<12} {'bytes':>5} {'encode µs':>10} {'decode µs':>10} {'construct µs':>13}")
    for cls in MESSAGE_TYPES:
        msg = sample(cls, rng)
        data = msg.encode()
        kwargs = vars(msg)
        enc = per_call_us(msg.encode, n)
        dec = per_call_us(lambda d=data, c=cls: c.decode(d), n)
        con = per_call_us(lambda k=kwargs, c=cls: c(**k), n)
        print(f"{cls.__name__:<12} {len(data):>5} {enc:>10.2f} {dec:>10.2f} {con:>13.2f}")
    q = np.array([0.1, 0.2])
    cmd = sample(Command, rng)
    np_cmd = Command(**{**vars(cmd), "tau_nm": q, "q_ref_rad": q, "dq_ref_rad_s": q})
    print(f"Command encode with 3 numpy fields: {per_call_us(np_cmd.encode, n):.2f} µs")

    data = cmd.encode()
    with tempfile.TemporaryDirectory() as d:
        for cls in (Recorder, ThreadedRecorder):
            path = os.path.join(d, f"{cls.__name__}.mcap")
            rec = cls(path)
            ch = rec.register("teleop/bench/m2s/sent", Command)
            rec.flush()
            m = 200_000
            t0 = time.perf_counter()
            for i in range(m):
                rec.write(ch, i, data)
            t1 = time.perf_counter()
            rec.close()
            t2 = time.perf_counter()
            size = os.path.getsize(path)
            print(
                f"{cls.__name__}.write: {(t1 - t0) / m * 1e6:.2f} µs/call in the caller, "
                f"{(t2 - t0) / m * 1e6:.2f} µs/msg incl. close/drain, {size / m:.0f} B/msg, "
                f"high water {rec.stats().queue_high_water}"
            )


if __name__ == "__main__":
    main()
