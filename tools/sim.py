"""``teleop-sim``: one deterministic closed-loop run, its summary, MCAP log and plots.

Usage::

    teleop-sim [--robot R] [--method M] [--reference REF] [--delay SPEC] [--seed N]
               [--duration-s S] [--summary PATH.json] [--mcap PATH.mcap] [--plots DIR]
               [--config FILE.toml] [--set section.key=value ...] [--quiet]

Exit status: 0 ok, 2 bad input (one line on stderr), 1 other failures.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from common.config import ENVIRONMENTS, REFERENCES, ROBOTS
from plumbing.cliargs import (
    UserErrorParser,
    add_config_arguments,
    add_method_argument,
    guarded,
    nonneg_int,
    positive_float,
)
from plumbing.files import load_config
from tools.cli import (
    add_delay_arguments,
    check_output,
    environment_sets,
    format_summary,
    resolve_profiles,
)

PROG = "teleop-sim"


def build_parser() -> UserErrorParser:
    """Parser of ``teleop-sim``."""
    p = UserErrorParser(
        prog=PROG,
        description="Deterministic simulation of delayed bilateral teleoperation "
        "(Dikyar et al. 2010): master, channel and slave at 1 kHz in simulated time.",
    )
    p.add_argument("--robot", choices=ROBOTS, help="default pantograph")
    add_method_argument(p)
    p.add_argument("--reference", choices=REFERENCES, help="default five (paper Fig. 8)")
    p.add_argument(
        "--environment", choices=ENVIRONMENTS, help="what the slave touches (default free)"
    )
    add_delay_arguments(p)
    p.add_argument("--seed", type=nonneg_int, help="random seed of the channel (default 0)")
    p.add_argument(
        "--duration-s", type=positive_float, help="simulated time (default: reference + hold)"
    )
    p.add_argument("--summary", metavar="PATH.json", help="write the summary JSON here")
    p.add_argument("--mcap", metavar="PATH.mcap", help="write the MCAP log here")
    p.add_argument("--plots", metavar="DIR", help="write PNG plots into DIR")
    p.add_argument("--quiet", action="store_true", help="do not print the summary")
    add_config_arguments(p)
    return p


def simulate(args: argparse.Namespace) -> tuple[Any, dict[str, Any]]:
    """Resolve the configuration and profiles of parsed flags, run, and summarize.

    With ``args.mcap`` the run's messages go to that MCAP file as the stations and the
    relay would have recorded them.
    """
    config = load_config(
        args.config,
        environment_sets(args),
        condition=args.condition,
        robot=args.robot,
        method=args.method,
        reference=args.reference,
        seed=args.seed,
        duration_s=args.duration_s,
    )
    m2s, s2m = resolve_profiles(args)
    if getattr(args, "mcap", None):
        from common.summary import SIM_FACTS_RECORD, simulator_facts  # noqa: PLC0415
        from plumbing.recorder import Recorder, SimSink  # noqa: PLC0415

        with Recorder(args.mcap, metadata=sim_metadata(config, m2s, s2m)) as rec:
            result, summary = run_and_summarize(config, m2s, s2m, sink=SimSink(rec))
            facts = json.dumps(simulator_facts(result))
            rec.add_metadata(SIM_FACTS_RECORD, {"json": facts})
            return result, summary
    return run_and_summarize(config, m2s, s2m)


def run_and_summarize(config: Any, m2s: Any, s2m: Any, sink: Any = None) -> tuple[Any, dict]:
    """One run and its ``teleop-sim`` summary (``teleop-sweep`` rows are these)."""
    from common.accel import build_mode  # noqa: PLC0415
    from common.sim import run  # noqa: PLC0415
    from common.summary import summarize  # noqa: PLC0415

    result = run(config, m2s, s2m, sink=sink)
    summary = summarize(result)
    # How the loop ran (common.accel), beside realtime_factor; not part of the log.
    summary["hot_path"] = build_mode()
    return result, summary


def summary_of(config: Any, m2s: Any, s2m: Any) -> dict[str, Any]:
    """The ``teleop-sim --summary`` JSON of one case."""
    return run_and_summarize(config, m2s, s2m)[1]


def sim_metadata(config: Any, m2s: Any, s2m: Any) -> dict[str, dict[str, str]]:
    """MCAP metadata records of a simulated run: configuration, profiles, derived setup."""
    from common.channel.models import delay_upper_bound_s  # noqa: PLC0415
    from common.channel.spec import describe  # noqa: PLC0415
    from common.config import to_dict  # noqa: PLC0415
    from common.station.build import describe_setup, master_params  # noqa: PLC0415

    controller = master_params(config, (delay_upper_bound_s(m2s), delay_upper_bound_s(s2m)))
    return {
        "config": {"json": json.dumps(to_dict(config))},
        "profiles": {"m2s": json.dumps(describe(m2s)), "s2m": json.dumps(describe(s2m))},
        "setup": {
            "json": json.dumps(describe_setup(config, controller.controller)),
            "source": PROG,
        },
    }


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``teleop-sim``."""

    def body() -> int:
        args = build_parser().parse_args(argv)
        check_output(args.summary, "--summary")
        check_output(args.mcap, "--mcap")
        result, summary = simulate(args)
        if args.summary:
            Path(args.summary).write_text(json.dumps(summary, indent=2) + "\n")
        if args.plots:
            from tools.plots import plot_run  # noqa: PLC0415

            out = Path(args.plots)
            out.mkdir(parents=True, exist_ok=True)
            plot_run(result, out)
        if not args.quiet:
            print(
                f"{PROG}: {summary['robot']} {summary['method']} reference "
                f"{summary['reference']}, delay m2s {summary['delay_m2s']} "
                f"s2m {summary['delay_s2m']}, seed {summary['seed']}"
            )
            print(format_summary(summary))
        return 0

    return guarded(PROG, body)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
