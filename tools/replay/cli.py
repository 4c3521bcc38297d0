"""``teleop-replay``: inspect, report, play back, re-simulate and recover MCAP logs.

Subcommands::

    teleop-replay info FILE...                       per file and merged overview
    teleop-replay report FILE... --out DIR           summary.json + PNG figures
    teleop-replay play FILE... [--rate R ...]        republish on Zenoh with recorded timing
    teleop-replay resim FILE... --method NAME --out DIR   counterfactual re-simulation
    teleop-replay recover FILE -o OUT                rebuild a cut-short file

Exit status: 0 ok, 2 bad input (one line on stderr), 1 other failure. Each subcommand is
its own module of :mod:`tools.replay`; the computations are in :mod:`common.analysis`.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from pathlib import Path

from common.errors import UserError
from plumbing.cliargs import (
    UserErrorParser,
    add_method_argument,
    guarded,
    nonneg_float,
    positive_float,
)
from plumbing.live import add_live_argument
from tools.cli import format_summary
from tools.replay.info import format_info, info
from tools.replay.reading import open_logs, total_messages

PROG = "teleop-replay"


def build_parser() -> UserErrorParser:
    """Parser of ``teleop-replay``."""
    p = UserErrorParser(
        prog=PROG,
        description="Inspect, report, play back, re-simulate and recover teleop MCAP logs.",
    )
    sub = p.add_subparsers(dest="command", required=True, parser_class=UserErrorParser)

    s = sub.add_parser("info", help="overview of one or more logs")
    s.add_argument("files", nargs="+", metavar="FILE")
    s.add_argument("--json", action="store_true", help="print JSON instead of text")
    s.add_argument("--no-scan", action="store_true", help="summary only (no gaps, fast)")

    s = sub.add_parser("report", help="summary.json and figures")
    s.add_argument("files", nargs="+", metavar="FILE")
    s.add_argument("--out", required=True, metavar="DIR")
    s.add_argument("--no-plots", action="store_true")
    s.add_argument(
        "--exact-limit",
        type=int,
        default=None,
        help="slave periods kept in memory for the exact metrics",
    )  # noqa: E501
    s.add_argument("--progress", choices=("auto", "on", "off"), default="auto")

    s = sub.add_parser("play", help="republish on Zenoh with the recorded timing")
    s.add_argument("files", nargs="+", metavar="FILE")
    s.add_argument("--rate", type=positive_float, default=1.0, help="speed factor (default 1)")
    s.add_argument(
        "--start-offset",
        type=nonneg_float,
        default=0.0,
        metavar="S",
        help="skip the first S seconds",
    )  # noqa: E501
    s.add_argument(
        "--duration",
        type=positive_float,
        default=None,
        metavar="S",
        help="play S seconds of log time",
    )  # noqa: E501
    s.add_argument(
        "--topics", nargs="+", default=[], metavar="PATTERN", help="only these topics (glob)"
    )  # noqa: E501
    s.add_argument("--exclude-topics", nargs="+", default=[], metavar="PATTERN")
    s.add_argument("--remap", action="append", default=[], metavar="OLD=NEW")
    s.add_argument("--loop", action="store_true")
    s.add_argument("--start-paused", action="store_true")
    s.add_argument("--read-ahead", type=int, default=10_000, help="read-ahead queue size")
    s.add_argument(
        "--control-key", default="teleop/replay/control", help="Zenoh key: pause|resume|toggle|stop"
    )  # noqa: E501
    s.add_argument(
        "--no-stdin",
        dest="stdin_control",
        action="store_false",
        help="no keyboard pause (Enter toggles)",
    )  # noqa: E501
    s.add_argument("--connect", metavar="ENDPOINT")
    s.add_argument("--listen", metavar="ENDPOINT")
    s.add_argument("--mode", choices=("client", "peer"))
    s.add_argument("--zenoh-config", metavar="FILE.json5")
    s.add_argument(
        "--wait-s", type=nonneg_float, default=0.5, help="wait for subscribers before playing"
    )  # noqa: E501
    s.add_argument("--stats", metavar="FILE.json", help="write the timing summary here")
    s.add_argument("--congestion", choices=("block", "drop"), default="block")
    add_live_argument(s)

    s = sub.add_parser("resim", help="re-simulate on the recorded delays")
    s.add_argument("files", nargs="+", metavar="FILE")
    add_method_argument(s, unset="the recorded one")
    s.add_argument("--out", required=True, metavar="DIR")

    s = sub.add_parser("recover", help="rebuild a cut-short file")
    s.add_argument("file", metavar="FILE")
    s.add_argument("-o", "--output", required=True, metavar="OUT")
    return p


def _report(args: argparse.Namespace) -> int:
    from tools.replay.report import build_summary, collect  # noqa: PLC0415

    logs = open_logs(args.files)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    total = total_messages(logs)
    enabled = args.progress == "on" or (
        args.progress == "auto" and (total is None or total > 200_000)
    )
    acc = collect(logs, exact_limit=args.exact_limit, progress=enabled)
    summary = build_summary(logs, acc)
    if not args.no_plots:
        from tools.plots import plot_log  # noqa: PLC0415

        summary["figures"] = [str(p) for p in plot_log(acc, summary, out)]
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    print(f"{PROG}: {acc['messages']:,} messages -> {out / 'summary.json'}")
    print(format_summary(summary))
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``teleop-replay``."""

    def body() -> int:
        args = build_parser().parse_args(argv)
        if args.command == "info":
            data = info(open_logs(args.files), scan=not args.no_scan)
            print(json.dumps(data, indent=2) if args.json else format_info(data))
            return 0
        if args.command == "report":
            return _report(args)
        if args.command == "play":
            from tools.replay.play import play  # noqa: PLC0415 (imports zenoh)

            summary = play(args)
            if args.stats:
                Path(args.stats).write_text(json.dumps(summary, indent=2) + "\n")
            lat = (
                f"lateness p50 {summary['lateness_p50_s'] * 1e6:.1f} us, p99 "
                f"{summary['lateness_p99_s'] * 1e6:.1f} us, max {summary['lateness_max_s'] * 1e6:.1f} us"  # noqa: E501
                if "lateness_p50_s" in summary
                else "nothing published"
            )
            print(f"{PROG}: published {summary['published']:,} in {summary['wall_s']:.3f} s, {lat}")  # noqa: E501
            return 0
        if args.command == "resim":
            from tools.replay.resim import resim  # noqa: PLC0415

            rep = resim(open_logs(args.files), args.method, Path(args.out))
            cmp_q = rep["vs_recorded_master"]["q_m"]
            print(
                f"{PROG}: {rep['method']} on the recorded delays ({rep['source']}), "
                f"{rep['periods']} periods; q_m vs recorded: max {cmp_q['max_abs']}, "
                f"bitwise {cmp_q['bitwise_equal']}"
            )
            return 0
        if args.command == "recover":
            from tools.replay.recover import recover  # noqa: PLC0415

            st = recover(args.file, args.output)
            print(
                f"{PROG}: kept {st['messages']:,} messages in {st['chunks']} complete chunks, "
                f"{st['metadata']} metadata; lost: {st['corrupt_chunks']} corrupt chunks, "
                f"{st['orphan_messages']} messages without channel, "
                f"{st['unreadable_tail_bytes']:,} B torn tail ({st['stopped'] or 'none'}); "
                f"last kept message at {st['last_log_time_ns']} ns; "
                f"{st['input_bytes']:,} -> {st['output_bytes']:,} B"
            )
            return 0
        raise UserError(f"unknown command {args.command!r}")

    return guarded(PROG, body)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
