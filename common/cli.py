"""Command-line shells of the simulator: ``teleop-sim`` and ``teleop-compare``.

Each ``main(argv) -> int`` returns 0 on success, 2 on bad input (one-line error on stderr),
1 on other failures.
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, NoReturn

from common.channel import parse_profile_argument
from common.cliargs import nonneg_int, positive_float
from common.config import METHODS, REFERENCES, ROBOTS, resolve
from common.errors import UserError
from common.metrics import SUMMARY_KEYS

PAPER_DELAY = "gaussian:0.5,0.025"


class ArgumentParser(argparse.ArgumentParser):
    """argparse with one-line errors and exit status 2."""

    def error(self, message: str) -> NoReturn:
        """Print ``prog: error: message`` on one line and exit 2."""
        self.exit(2, f"{self.prog}: error: {message}\n")


def add_config_arguments(parser: argparse.ArgumentParser) -> None:
    """The shared ``--config`` and ``--set`` flags."""
    parser.add_argument("--config", metavar="FILE.toml", help="TOML configuration file")
    parser.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="SECTION.KEY=VALUE",
        help="override one setting (repeatable), e.g. --set pd.omega_n_rad_s=20",
    )


def add_delay_arguments(parser: argparse.ArgumentParser) -> None:
    """``--delay``, ``--delay-m2s``, ``--delay-s2m`` (SPEC or TOML profile path)."""
    parser.add_argument(
        "--delay",
        default=PAPER_DELAY,
        metavar="SPEC",
        help="both directions: constant:D, gaussian:MEAN,STD, uniform:LO,HI, ar1:MEAN,STD,TAU, "
        "trace:FILE.csv, a profile FILE.toml, or recorded:RUN.mcap[,MORE.mcap] (the "
        f"per-message delays of a recorded run; default {PAPER_DELAY}, the paper's)",
    )
    parser.add_argument("--delay-m2s", metavar="SPEC", help="master-to-slave only")
    parser.add_argument("--delay-s2m", metavar="SPEC", help="slave-to-master only")


def _profiles(text: str) -> tuple[Any, Any]:
    """A SPEC, a TOML profile path, or ``recorded:LOG.mcap[,LOG2.mcap...]``."""
    if text.startswith("recorded:"):
        from common.replay_cli import recorded_profiles  # noqa: PLC0415

        paths = [p for p in text.removeprefix("recorded:").split(",") if p]
        if not paths:
            raise UserError("recorded: needs at least one MCAP log path")
        return recorded_profiles(paths)
    return parse_profile_argument(text)


def resolve_profiles(args: argparse.Namespace) -> tuple[Any, Any]:
    """Channel profiles from the delay flags (per-direction flags win)."""
    m2s, s2m = _profiles(args.delay)
    if args.delay_m2s:
        m2s = _profiles(args.delay_m2s)[0]
    if args.delay_s2m:
        s2m = _profiles(args.delay_s2m)[1]
    return m2s, s2m


def guarded(prog: str, body: Callable[[], int]) -> int:
    """Run ``body``; bad input -> one line + 2; interrupted -> 130; other errors -> 1."""
    try:
        return body()
    except UserError as exc:
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"{prog}: interrupted", file=sys.stderr)
        return 130
    except OSError as exc:
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return 1


def _sim_parser() -> ArgumentParser:
    p = ArgumentParser(
        prog="teleop-sim",
        description="Deterministic simulation of delayed bilateral teleoperation "
        "(Dikyar et al. 2010): master, channel and slave at 1 kHz in simulated time.",
    )
    p.add_argument("--robot", choices=ROBOTS, help="default pantograph")
    p.add_argument("--method", choices=METHODS, help="default smo (the paper)")
    p.add_argument("--reference", choices=REFERENCES, help="default five (paper Fig. 8)")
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


def _check_output(path: str | None, what: str) -> None:
    if path is None:
        return
    parent = Path(path).resolve().parent
    if not parent.is_dir():
        raise UserError(f"{what} directory does not exist: {parent}")


def simulate(args: argparse.Namespace) -> tuple[Any, dict[str, Any]]:
    """Resolve the configuration and profiles of parsed flags, run, and summarize."""
    from common.accel import build_mode  # noqa: PLC0415
    from common.sim import run  # noqa: PLC0415
    from common.simlog import summarize  # noqa: PLC0415

    config = resolve(
        args.config,
        args.set,
        robot=args.robot,
        method=args.method,
        reference=args.reference,
        seed=args.seed,
        duration_s=args.duration_s,
    )
    m2s, s2m = resolve_profiles(args)
    result = run(config, m2s, s2m)
    summary = summarize(result)
    # How the loop ran (common.accel), beside realtime_factor; not part of the log.
    summary["hot_path"] = build_mode()
    return result, summary


def format_summary(summary: dict[str, Any]) -> str:
    """Human-readable lines of the main keys."""
    lines = []
    for key in SUMMARY_KEYS:
        v = summary.get(key)
        lines.append(f"{key:24s} {v:.6g}" if isinstance(v, float) else f"{key:24s} {v}")
    return "\n".join(lines)


def sim_main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``teleop-sim``."""
    args = _sim_parser().parse_args(argv)

    def body() -> int:
        _check_output(args.summary, "--summary")
        _check_output(args.mcap, "--mcap")
        result, summary = simulate(args)
        if args.summary:
            Path(args.summary).write_text(json.dumps(summary, indent=2) + "\n")
        if args.mcap:
            from common.simlog import write_mcap  # noqa: PLC0415

            write_mcap(result, args.mcap)
        if args.plots:
            from common.plots import plot_run  # noqa: PLC0415

            out = Path(args.plots)
            out.mkdir(parents=True, exist_ok=True)
            plot_run(result, out)
        if not args.quiet:
            head = (
                f"teleop-sim: {summary['robot']} {summary['method']} reference "
                f"{summary['reference']}, delay m2s {summary['delay_m2s']} "
                f"s2m {summary['delay_s2m']}, seed {summary['seed']}"
            )
            print(head)
            print(format_summary(summary))
        return 0

    return guarded("teleop-sim", body)


# ------------------------------------------------------------------------ teleop-compare

COMPARE_METHODS = ("smo", "smo-dc", "pd", "plike", "cdob")


def _compare_parser() -> ArgumentParser:
    p = ArgumentParser(
        prog="teleop-compare",
        description="The paper's Section V comparison: every method on both robots under "
        "the same seeded delay trace.",
    )
    p.add_argument("--out", required=True, metavar="DIR", help="output directory")
    p.add_argument("--robots", default="pantograph,scara", help="comma-separated robots")
    p.add_argument("--methods", default=",".join(COMPARE_METHODS), help="comma-separated")
    p.add_argument("--reference", choices=REFERENCES, default="five")
    add_delay_arguments(p)
    p.add_argument("--seed", type=nonneg_int, default=0)
    p.add_argument("--no-plots", action="store_true", help="skip the PNGs")
    p.add_argument(
        "--jobs",
        type=int,
        default=1,
        help="runs in parallel processes (results do not depend on it; default 1)",
    )
    add_config_arguments(p)
    return p


COMPARE_COLUMNS = ("robot", "method", *SUMMARY_KEYS)


def compare_rows(args: argparse.Namespace) -> tuple[list[dict[str, Any]], list[Any]]:
    """Run every (robot, method) pair; returns the summary rows and the results."""
    from common.sim import run  # noqa: PLC0415
    from common.simlog import summarize  # noqa: PLC0415

    robots = [r.strip() for r in args.robots.split(",") if r.strip()]
    methods = [m.strip() for m in args.methods.split(",") if m.strip()]
    for r in robots:
        if r not in ROBOTS:
            raise UserError(f"unknown robot '{r}' (choose from {', '.join(ROBOTS)})")
    for m in methods:
        if m not in METHODS:
            raise UserError(f"unknown method '{m}' (choose from {', '.join(METHODS)})")
    m2s, s2m = resolve_profiles(args)
    configs = [
        resolve(
            args.config,
            args.set,
            robot=robot,
            method=method,
            reference=args.reference,
            seed=args.seed,
        )
        for robot in robots
        for method in methods
    ]
    if args.jobs < 1:
        raise UserError(f"--jobs must be >= 1, got {args.jobs}")
    if args.jobs == 1:
        results = [run(config, m2s, s2m) for config in configs]
    else:
        from concurrent.futures import ProcessPoolExecutor  # noqa: PLC0415

        with ProcessPoolExecutor(max_workers=args.jobs) as pool:
            results = list(pool.map(run, configs, [m2s] * len(configs), [s2m] * len(configs)))
    return [summarize(result) for result in results], results


def format_table(rows: list[dict[str, Any]]) -> str:
    """Markdown table of the comparison."""
    cols = (
        "robot",
        "method",
        "delay_aligned_rms_rad",
        "delay_aligned_max_rad",
        "raw_rms_rad",
        "final_error_rad",
        "path_error_rms_m",
        "prediction_rms_rad",
        "effort_rms_nm",
        "stable",
    )
    out = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    for row in rows:
        cells = []
        for c in cols:
            v = row.get(c)
            cells.append(f"{v:.3g}" if isinstance(v, float) else str(v))
        out.append("| " + " | ".join(cells) + " |")
    return "\n".join(out)


def compare_main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``teleop-compare``."""
    args = _compare_parser().parse_args(argv)

    def body() -> int:
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        rows, results = compare_rows(args)
        with (out / "compare.csv").open("w", newline="") as f:
            writer = csv.DictWriter(f, fieldnames=COMPARE_COLUMNS, extrasaction="ignore")
            writer.writeheader()
            writer.writerows(rows)
        (out / "compare.md").write_text(format_table(rows) + "\n")
        if not args.no_plots:
            from common.plots import plot_compare, plot_paths_grid  # noqa: PLC0415

            plot_compare(rows, out)
            for robot in {r["robot"] for r in rows}:
                plot_paths_grid(
                    [res for res in results if res.config.run.robot == robot],
                    out,
                    name=f"compare_paths_{robot}.png",
                )
        print(f"teleop-compare: delay {rows[0]['delay_m2s']} each way, seed {args.seed}")
        print(format_table(rows))
        return 0

    return guarded("teleop-compare", body)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(sim_main())
