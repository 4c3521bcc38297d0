"""Flags and output shared by the simulator tools (``teleop-sim``, ``-compare``, ``-sweep``)."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from common.channel.models import ChannelProfile
from common.channel.spec import DIRECTIONS
from common.control.methods import shows_force
from common.errors import UserError
from common.metrics import ERROR_KEYS, FORCE_SUMMARY_KEYS, SUMMARY_KEYS
from plumbing.files import load_profiles

PAPER_DELAY = "gaussian:0.5,0.025"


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


def profiles_of(text: str) -> tuple[ChannelProfile, ChannelProfile]:
    """A SPEC, a TOML profile path, or ``recorded:LOG.mcap[,LOG2.mcap...]``."""
    if text.startswith("recorded:"):
        from tools.replay.resim import recorded_profiles  # noqa: PLC0415

        paths = [p for p in text.removeprefix("recorded:").split(",") if p]
        if not paths:
            raise UserError("recorded: needs at least one MCAP log path")
        return recorded_profiles(paths)
    return load_profiles(text)


def resolve_profiles(args: argparse.Namespace) -> tuple[ChannelProfile, ChannelProfile]:
    """Channel profiles from the delay flags (per-direction flags win)."""
    m2s, s2m = profiles_of(args.delay)
    if args.delay_m2s:
        m2s = profiles_of(args.delay_m2s)[DIRECTIONS.index("m2s")]
    if args.delay_s2m:
        s2m = profiles_of(args.delay_s2m)[DIRECTIONS.index("s2m")]
    return m2s, s2m


def environment_sets(args: argparse.Namespace) -> list[str]:
    """``--set`` overrides plus ``--environment`` (an ``environment.kind`` override)."""
    sets = list(args.set)
    if getattr(args, "environment", None):
        sets.append(f"environment.kind={args.environment}")
    return sets


def check_output(path: str | None, what: str) -> None:
    """An output file's directory must exist (checked before a long run, not after)."""
    if path is None:
        return
    parent = Path(path).resolve().parent
    if not parent.is_dir():
        raise UserError(f"{what} directory does not exist: {parent}")


def format_summary(summary: dict[str, Any]) -> str:
    """Human-readable lines of the main keys."""
    lines = []
    keys = SUMMARY_KEYS
    if shows_force(summary.get("environment", "free"), summary.get("method")):
        keys = (*keys, *FORCE_SUMMARY_KEYS)
    for key in keys:
        lines.append(f"{key:24s} {summary_cell(summary, key, '.6g')}")
    return "\n".join(lines)


def summary_cell(summary: dict[str, Any], key: str, number_format: str) -> str:
    """One summary value as text; a diverged run's tracking errors say when it diverged."""
    v = summary.get(key)
    diverged_at = summary.get("diverged_at_s")
    if v is None and key in ERROR_KEYS and diverged_at is not None:
        return f"diverged at t = {diverged_at:.2f} s"
    return format(v, number_format) if isinstance(v, float) else str(v)
