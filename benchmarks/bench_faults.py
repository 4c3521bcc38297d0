"""Timing figures of the fault tests: watchdog hold onsets, recoveries, floods, kill tails.

The multi-process fault tests check orders and counts (the slave holds at the period its
watchdog rule names, the master sees the slave go before it comes back, ...); how long
each step took on this host is printed here, from the same scenarios (the tests' ``run_*``
functions, each run ``--repeat`` times; a run whose checks fail is reported and skipped):

* ``master-restart`` (tests/test_stations.py): slave hold onset after the master's last
  command arrived and after its SIGKILL, and how long it held until master 2 took over;
* ``relay-restart`` (tests/test_faults.py): hold onset after the relay's SIGKILL, the new
  relay's start-up, the slave's resumption after it;
* ``partition`` (tests/test_faults.py, network namespaces, root): hold onset, when the
  master saw the slave go and come back, feedback and commands after the heal;
* ``sigkill``: the survivors' detection of a SIGKILLed peer, the slave's hold onset, the
  killed processes' lost log tails;
* ``flood``: a 10 kHz rogue on the command key: its achieved rate, the master's commands
  passed, the slave's periods within +-0.5 ms during the flood and over the run;
* ``hostile`` (tests/test_hostile_processes.py): the slave's loop during the hostile flood
  (periods within +-0.5 ms, longest period, stalls next to an oversize arrival);
* ``recorder-kill`` (tests/test_recorder.py): the tail a SIGKILLed ThreadedRecorder loses.

    python benchmarks/bench_faults.py [--cases all | master-restart,flood,...] [--repeat 2]
        [--keep]

All cases at --repeat 2 take about six minutes. Every process (and namespace) a run
starts is removed when it ends, also on failure or Ctrl-C.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable
from pathlib import Path

from benchlib import figure, repeat, scratch, use_tests

use_tests()

# ruff: noqa: E402 - the tests' modules are importable only after use_tests()
import test_faults as tf
import test_hostile_processes as th
import test_recorder as tr
import test_stations as ts
from test_netns import network_namespaces


def master_restart(out: Path) -> dict:
    return ts.master_restart_hold(ts.run_master_restart(out))


def relay_restart(out: Path) -> dict:
    return tf.relay_restart_figures(tf.run_relay_restart(out))


def partition(out: Path) -> dict:
    with network_namespaces() as (names, procs):
        return tf.partition_figures(tf.run_partition(names, procs, out, 0))


def sigkill(out: Path) -> dict:
    return tf.sigkill_figures(tf.run_sigkill(out))


def flood(out: Path) -> dict:
    return tf.run_flood(out)["res"]


def hostile(out: Path) -> dict:
    res = th.run_hostile(out)["res"]
    res["slave_run_within_0.5ms"] = res["slave_run_within_0.5ms_%"] / 100
    return res


def recorder_kill(out: Path) -> dict:
    run = tr.run_writer_kill(out)
    return {"lost_tail_s": (run["t_kill_ns"] - run["records"][-1].log_time_ns) * 1e-9}


# case: (scenario, figures: key -> (label, unit, scale))
MS = ("ms", 1e3)
FRACTION = ("", 1.0)
CASES: dict[str, tuple[Callable[[Path], dict], dict[str, tuple[str, str, float]]]] = {
    "master-restart": (
        master_restart,
        {
            "hold_after_last_arrival_s": ("hold onset after master 1's last command", *MS),
            "hold_after_kill_s": ("hold onset after master 1's SIGKILL", *MS),
            "held_s": ("held until master 2's first command", *MS),
        },
    ),
    "relay-restart": (
        relay_restart,
        {
            "hold_onset_s": ("hold onset after the relay's SIGKILL", *MS),
            "relay_start_s": ("new relay: spawn to 'relay started'", *MS),
            "resume_s": ("slave applies new commands after 'relay started'", *MS),
            "held_s": ("held", *MS),
        },
    ),
    "partition": (
        partition,
        {
            "hold_onset_s": ("hold onset after the link went down", *MS),
            "master_sees_slave_gone_s": ("master: 'slave gone' after the link went down", *MS),
            "master_sees_slave_back_s": ("master: 'slave back' after the heal", *MS),
            "feedback_back_s": ("master: first feedback after the heal", *MS),
            "resume_s": ("slave applies new commands after the heal", *MS),
        },
    ),
    "sigkill": (
        sigkill,
        {
            "master_sees_slave_gone_s": ("master: 'slave gone' after the slave's SIGKILL", *MS),
            "slave_sees_master_gone_s": ("slave: 'master gone' after the master's SIGKILL", *MS),
            "slave_hold_onset_s": ("slave hold onset after the master's SIGKILL", *MS),
            "killed_slave_log_tail_s": ("killed slave's log: tail lost", *MS),
            "killed_master_log_tail_s": ("killed master's log: tail lost", *MS),
        },
    ),
    "flood": (
        flood,
        {
            "flood_rate_hz": ("rogue's achieved rate", "Hz", 1.0),
            "master_commands_passed_per_ms": ("master's commands passed per ms", *FRACTION),
            "master_command_max_gap_s": ("longest gap between master commands passed", *MS),
            "slave_periods_within_0.5ms_during_flood": (
                "slave periods within +-0.5 ms, flood",
                *FRACTION,
            ),
            "slave_periods_within_0.5ms_whole_run": (
                "slave periods within +-0.5 ms, run",
                *FRACTION,
            ),
        },
    ),
    "hostile": (
        hostile,
        {
            "slave_flood_within_0.5ms": ("slave periods within +-0.5 ms, flood", *FRACTION),
            "slave_run_within_0.5ms": ("slave periods within +-0.5 ms, run", *FRACTION),
            "slave_flood_max_period_error_us": ("longest period error, flood", "us", 1.0),
            "slave_flood_max_late_us": ("latest period start, flood", "us", 1.0),
            "slave_stalls_over_0.5ms": ("periods off by more than 0.5 ms, flood", *FRACTION),
            "slave_stalls_near_oversize": ("... of them <= 5 ms after an oversize", *FRACTION),
            "wall_s": ("wall time of the test's run", "s", 1.0),
        },
    ),
    "recorder-kill": (
        recorder_kill,
        {"lost_tail_s": ("SIGKILLed 1 kHz writer: newest record to the kill", *MS)},
    ),
}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--cases", default="all", help=f"all or comma-separated: {', '.join(CASES)}")
    p.add_argument("--repeat", type=int, default=2, help="runs of each case")
    p.add_argument("--keep", action="store_true", help="keep each run's logs")
    args = p.parse_args(argv)
    names = list(CASES) if args.cases == "all" else args.cases.split(",")
    unknown = [n for n in names if n not in CASES]
    if unknown:
        p.error(f"unknown case {unknown[0]!r}")
    for name in names:
        scenario, figures = CASES[name]

        def one(i: int, scenario=scenario, name=name) -> dict:
            with scratch(f"bench_faults_{name}_{i}_", args.keep) as d:
                return scenario(d)

        runs = repeat(args.repeat, one, name)  # a host without namespaces fails partition
        print(f"{name}:", flush=True)
        for key, (label, unit, scale) in figures.items():
            figure(f"  {label}", [r[key] for r in runs], unit, scale)
    return 0


if __name__ == "__main__":
    sys.exit(main())
