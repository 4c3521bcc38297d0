"""How long the supervisors take to leave nothing behind: ``teleop-demo`` and ``teleop-sweep``.

For each of SIGINT, SIGTERM and SIGKILL sent to the supervisor: the time from the signal to
the moment the supervisor and every process it started are gone (a zombie waiting for its
new parent counts as gone), measured by polling every millisecond. The scenarios are the
tests' (``tests/test_supervisor.py``: ``run_demo_stop`` signals the demo once its master
runs; ``run_sweep_stop`` signals the sweep while both of its Dask workers compute a case):

* demo, SIGINT/SIGTERM: the demo stops master, slave and relay in turn (each finalizes its
  log); SIGKILL: the kernel notifies each of them and each shuts down as on SIGTERM;
* sweep, SIGINT/SIGTERM: the sweep kills its busy workers and closes its cluster; SIGKILL:
  the kernel kills the workers (Dask's own watch of its parent waits for the case's end).

    python benchmarks/bench_supervisor.py [--repeat 3] [--cases demo,sweep] [--keep]

About 10 s per demo run and 6 s per sweep run on this project's 2-core VM.
"""

from __future__ import annotations

import argparse
import signal
import sys

from benchlib import figure, repeat, scratch, use_tests

use_tests()

# ruff: noqa: E402 - the tests' modules are importable only after use_tests()
from test_supervisor import SIGNALS, run_demo_stop, run_sweep_stop

CASES = {"demo": run_demo_stop, "sweep": run_sweep_stop}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--repeat", type=int, default=3, help="runs per case and signal")
    p.add_argument("--cases", default="demo,sweep", help="comma list of demo, sweep")
    p.add_argument("--keep", action="store_true", help="keep the runs' folders")
    args = p.parse_args(argv)
    for name in args.cases.split(","):
        scenario = CASES[name]
        for sig in SIGNALS:

            def one(i: int, sig: signal.Signals = sig, scenario=scenario, name=name) -> dict:
                with scratch(f"bench_supervisor_{name}_{sig.name}_{i}_", args.keep) as d:
                    r = scenario(d, sig, poll_s=0.001)
                if not r["gone"]:
                    raise RuntimeError(f"processes left after 60 s: {r}")
                return r

            runs = repeat(args.repeat, one, f"{name} {sig.name}")
            figure(f"{name}, {sig.name}: signal to all processes gone", [r["stop_s"] for r in runs])
    return 0


if __name__ == "__main__":
    sys.exit(main())
