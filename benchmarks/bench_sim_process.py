"""Whole-process cost of ``teleop-sim`` per period, against the Pinocchio calls it makes.

Runs ``teleop-sim --duration-s D --quiet`` (pantograph, smo, the paper's delay) as a child
process and takes its CPU time (user + system, start-up and imports included); in the same
run it times the Pinocchio calls such a run makes: ``crba`` and ``rnea`` of the pantograph
model, for the master and the slave, every period (four calls per period). The ratio of the
two is what to compare between versions: it divides out the machine's speed. Best of
``--repeat``, the two measurements interleaved.

``--instructions`` counts instructions instead, under valgrind's callgrind (deterministic:
the same count whatever else the machine is doing; slow, so use a shorter ``--duration-s``).

    python benchmarks/bench_sim_process.py [--duration-s 60] [--repeat 3] [--instructions]
"""

import argparse
import os
import re
import resource
import shutil
import subprocess
import sys
import tempfile
import time

PIN_CALLS = """
import sys, time
import numpy as np
import pinocchio as pin
from common.model.robots import make_robot
robot = make_robot("pantograph")
model, data = robot.model, robot.data
q0 = robot.full_configuration(robot.home_q)
rng = np.random.default_rng(0)
qs = [q0 + 0.01 * rng.standard_normal(4) for _ in range(64)]
v, a = np.full(4, 0.1), np.full(4, 0.01)
periods = int(sys.argv[1])
t0 = time.process_time()
for k in range(2 * periods):
    q = qs[k & 63]
    pin.crba(model, data, q)
    pin.rnea(model, data, q, v, a)
print(time.process_time() - t0)
"""


def child_cpu_s(cmd: list[str]) -> float:
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL)
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    return (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)


def instructions(cmd: list[str], toggle: str | None = None) -> int:
    """Instructions callgrind counts for ``cmd`` (only inside ``toggle`` functions if given)."""
    with tempfile.TemporaryDirectory() as d:
        out = os.path.join(d, "cg.out")
        vg = ["valgrind", "--tool=callgrind", f"--callgrind-out-file={out}"]
        if toggle:
            vg.append(f"--toggle-collect={toggle}")
        proc = subprocess.run([*vg, *cmd], capture_output=True, text=True, check=True)
    m = re.search(r"Collected : (\d+)", proc.stderr)
    return int(m.group(1))


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--duration-s", type=float, default=60.0)
    p.add_argument("--repeat", type=int, default=3, help="best of N")
    p.add_argument("--instructions", action="store_true", help="count instructions (callgrind)")
    args = p.parse_args()
    py = os.path.realpath(sys.executable)  # not a shim: valgrind follows no exec
    sim = [py, "-m", "tools.sim", "--duration-s", str(args.duration_s), "--quiet"]
    periods = round(args.duration_s * 1000)
    pin_cmd = [py, "-c", PIN_CALLS, str(periods)]
    if args.instructions:
        if shutil.which("valgrind") is None:
            sys.exit("--instructions needs valgrind")
        n_sim = instructions(sim)
        n_loop = instructions(sim, "__pyx_pw_*_periods*")  # the loop (pf may be inlined)
        n_pin = instructions(pin_cmd, "*pinocchio*")
        print(
            f"teleop-sim {args.duration_s:g} s: {n_sim:,} instructions "
            f"({n_sim / periods:,.0f} per period; the loop alone {n_loop / periods:,.0f})"
        )
        print(f"pinocchio calls (4 per period): {n_pin / periods:,.0f} instructions per period")
        print(f"ratio process / pinocchio: {n_sim / n_pin:.2f}")
        return
    sims, pins = [], []
    for _ in range(args.repeat):
        sims.append(child_cpu_s(sim))
        out = subprocess.run(pin_cmd, check=True, capture_output=True, text=True).stdout
        pins.append(float(out.strip()))
        time.sleep(0.1)
    s, pn = min(sims), min(pins)
    print(
        f"teleop-sim {args.duration_s:g} s, pantograph, smo: whole process {s:.3f} s CPU "
        f"({s / periods * 1e6:.2f} us per period), best of {args.repeat}"
    )
    print(f"pinocchio calls (4 per period): {pn:.3f} s ({pn / periods * 1e6:.2f} us per period)")
    print(f"ratio process / pinocchio: {s / pn:.2f}")


if __name__ == "__main__":
    main()
