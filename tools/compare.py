"""``teleop-compare``: the paper's Section V comparison, every method on both robots.

Every (robot, method) pair runs on the same seeded delay trace; ``DIR/compare.csv``,
``DIR/compare.md`` and the figures are written. ``--contact`` runs the contact comparison
instead: every method presses a wall and a soft object (``--reference press``) and
``DIR/contact.csv``, ``DIR/contact.md`` and ``DIR/contact_forces_ROBOT.png`` are written.

Usage::

    teleop-compare --out DIR [--robots pantograph,scara] [--methods smo,...]
                   [--seeds 0,1,2] [--workers N | --scheduler tcp://HOST:PORT] [--contact]
                   [--condition ideal,realistic]

``--condition`` takes a comma list here: every pair runs under each condition (the
``condition`` column; the figures show the first).

With several seeds every (robot, method) pair runs on each seed's delay trace: the CSV has
one row per run (its ``seed`` column), the Markdown table the median and the range
``[min, max]`` over the seeds of every figure and how many seeds were stable. The runs go
to the sweep's Dask engine (``teleop-sweep``: a local cluster of ``--workers`` processes,
or ``--scheduler``); with one worker they run in this process.
"""

from __future__ import annotations

import argparse
import csv
import math
import statistics
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from common.config import REFERENCES, ROBOTS
from common.control.methods import force_methods, method_names
from common.errors import UserError
from common.metrics import ERROR_KEYS, SUMMARY_KEYS
from plumbing.cliargs import (
    UserErrorParser,
    add_config_arguments,
    guarded,
    nonneg_int,
    positive_int,
)
from plumbing.files import load_config
from tools.cli import add_delay_arguments, resolve_profiles, summary_cell

PROG = "teleop-compare"
COLUMNS = ("robot", "method", "condition", "seed", *SUMMARY_KEYS)
CONTACT_COLUMNS = (
    "robot", "environment", "method", "condition", "seed", "force_target_ratio",
    "force_ideal_ratio", "presses", "force_error_rms_n",
    "force_error_fb_rms_n", "force_error_max_n", "displayed_stiffness_n_per_m",
    "environment_stiffness_n_per_m", "penetration_max_m", "contact_force_mean_n",
    "display_force_mean_n", "contact_losses", "contact_losses_late", "rfob_error_rms_n",
    "passivity_min_j", "stable",
)  # fmt: skip
# The markdown table: the metrics, not the run's duration and wall time.
TABLE_COLUMNS = tuple(c for c in COLUMNS if c not in ("seed", "sim_duration_s", "wall_s"))
# What identifies a pair across the seeds.
PAIR_KEYS = ("robot", "environment", "method", "condition")


def build_parser() -> UserErrorParser:
    """Parser of ``teleop-compare``."""
    p = UserErrorParser(
        prog=PROG,
        description="The paper's Section V comparison: every method on both robots under "
        "the same seeded delay trace.",
    )
    p.add_argument("--out", required=True, metavar="DIR", help="output directory")
    p.add_argument("--robots", default=",".join(ROBOTS), help="comma-separated robots")
    p.add_argument("--methods", help="comma-separated (default: every method)")
    p.add_argument("--reference", choices=REFERENCES, default="five")
    add_delay_arguments(p)
    seeds = p.add_mutually_exclusive_group()
    seeds.add_argument("--seed", type=nonneg_int, help="one seed (default 0)")
    seeds.add_argument("--seeds", help="comma list of seeds: median and range over them")
    p.add_argument("--no-plots", action="store_true", help="skip the PNGs")
    p.add_argument(
        "--contact",
        action="store_true",
        help="the contact comparison: every method presses a wall and a soft object "
        f"(--reference press; default methods {','.join(force_methods())})",
    )
    where = p.add_mutually_exclusive_group()
    where.add_argument(
        "--workers",
        "--jobs",
        type=positive_int,
        default=1,
        help="runs in parallel on a local Dask cluster of N processes (results do not "
        "depend on it; default 1: in this process)",
    )
    where.add_argument(
        "--scheduler", metavar="tcp://HOST:PORT", help="run on an existing Dask cluster"
    )
    add_config_arguments(p)
    return p


def names(text: str, allowed: Sequence[str] | None, what: str) -> list[str]:
    """A comma-separated list of names, each one of ``allowed`` (None: any)."""
    out = [t.strip() for t in text.split(",") if t.strip()]
    for name in out:
        if allowed is not None and name not in allowed:
            raise UserError(f"unknown {what} '{name}' (choose from {', '.join(allowed)})")
    if not out:
        raise UserError(f"no {what} given")
    return out


def seeds_of(args: argparse.Namespace) -> list[int]:
    """The seeds asked for (``--seeds`` list, or ``--seed``; default 0)."""
    if args.seeds is None:
        return [args.seed or 0]
    out = []
    for text in args.seeds.split(","):
        if not text.strip().isdigit():
            raise UserError(f"--seeds: {text.strip()!r} is not a non-negative integer")
        out.append(int(text))
    return out


def conditions_of(args: argparse.Namespace) -> list[str | None]:
    """``--condition NAME,...``: the conditions to compare (None: the defaults, ideal)."""
    if not args.condition:
        return [None]
    return names(args.condition, None, "condition")


def compare_rows(args: argparse.Namespace) -> tuple[list[dict[str, Any]], list[Any]]:
    """Run every (robot, method) pair on every seed; returns the summary rows and results."""
    from common.sim import run  # noqa: PLC0415
    from common.summary import summarize  # noqa: PLC0415

    seeds = seeds_of(args)
    robots = names(args.robots, ROBOTS, "robot")
    default = force_methods() if args.contact else method_names()
    methods = names(args.methods or ",".join(default), method_names(), "method")
    m2s, s2m = resolve_profiles(args)
    environments = ("wall", "soft") if args.contact else (None,)
    configs = [
        load_config(
            args.config,
            [*args.set, *([f"environment.kind={env}"] if env else [])],
            condition=condition,
            robot=robot,
            method=method,
            reference="press" if args.contact else args.reference,
            seed=seed,
        )
        for condition in conditions_of(args)
        for robot in robots
        for env in environments
        for method in methods
        for seed in seeds
    ]
    n = len(configs)
    if args.workers == 1 and args.scheduler is None:
        results = [run(config, m2s, s2m) for config in configs]
    else:
        from tools.sweep import dask_client  # noqa: PLC0415

        with dask_client(args.workers, args.scheduler) as client:
            results = client.gather(client.map(run, configs, [m2s] * n, [s2m] * n, pure=False))
    return [summarize(result) for result in results], results


def aggregate(rows: list[dict[str, Any]], columns: Sequence[str]) -> list[dict[str, Any]]:
    """One row per pair over its seeds.

    Numbers as ``median [min, max]``, verdicts as the count of seeds that hold them
    (``3/5``), a diverged pair's tracking errors as ``diverged (k/n)``.
    """
    pairs: dict[tuple, list[dict[str, Any]]] = {}
    for row in rows:
        pairs.setdefault(tuple(row.get(k) for k in PAIR_KEYS), []).append(row)
    out = []
    for group in pairs.values():
        agg: dict[str, Any] = {k: group[0].get(k) for k in PAIR_KEYS}
        n = len(group)
        diverged = sum(r.get("diverged_at_s") is not None for r in group)
        for c in columns:
            if c in agg:
                continue
            values = [r.get(c) for r in group]
            if all(isinstance(v, bool) for v in values):
                agg[c] = f"{sum(values)}/{n}"
            elif c in ERROR_KEYS and diverged:
                agg[c] = f"diverged ({diverged}/{n})"
            elif all(isinstance(v, int | float) and math.isfinite(v) for v in values):
                lo, mid, hi = min(values), statistics.median(values), max(values)
                agg[c] = f"{mid:.3g} [{lo:.3g}, {hi:.3g}]" if n > 1 else mid
            else:
                agg[c] = values[0] if n == 1 else "-"
        out.append(agg)
    return out


def format_table(rows: list[dict[str, Any]], columns: Sequence[str] = TABLE_COLUMNS) -> str:
    """Markdown table of the comparison."""
    out = ["| " + " | ".join(columns) + " |", "|" + "---|" * len(columns)]
    for row in rows:
        cells = [summary_cell(row, c, ".3g") for c in columns]
        out.append("| " + " | ".join(cells) + " |")
    return "\n".join(out)


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``teleop-compare``."""

    def body() -> int:
        args = build_parser().parse_args(argv)
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        rows, results = compare_rows(args)
        if args.contact:
            return _write_contact(args, out, rows, results)
        with (out / "compare.csv").open("w", newline="") as f:
            writer = csv.DictWriter(f, fieldnames=COLUMNS, extrasaction="ignore")
            writer.writeheader()
            writer.writerows(rows)
        table = format_table(aggregate(rows, TABLE_COLUMNS))
        (out / "compare.md").write_text(table + "\n")
        if not args.no_plots:
            from tools.plots import plot_compare, plot_paths_grid  # noqa: PLC0415

            first = seeds_of(args)[0]
            condition = rows[0]["condition"]
            plot_compare(
                [r for r in rows if (r["seed"], r["condition"]) == (first, condition)], out
            )
            for robot in {r["robot"] for r in rows}:
                plot_paths_grid(
                    _results_of(results, robot, first),
                    out,
                    name=f"compare_paths_{robot}.png",
                )
        print(f"{PROG}: delay {rows[0]['delay_m2s']} each way, {_seeds_text(args)}")
        print(table)
        return 0

    return guarded(PROG, body)


def _write_contact(args: argparse.Namespace, out: Path, rows: list, results: list) -> int:
    """The contact comparison's files and table."""
    with (out / "contact.csv").open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=CONTACT_COLUMNS, extrasaction="ignore")
        writer.writeheader()
        writer.writerows(rows)
    columns = tuple(c for c in CONTACT_COLUMNS if c != "seed")
    table = format_table(aggregate(rows, columns), columns)
    (out / "contact.md").write_text(table + "\n")
    if not args.no_plots:
        from tools.plots import plot_contact_forces  # noqa: PLC0415

        first = seeds_of(args)[0]
        for robot in {r["robot"] for r in rows}:
            plot_contact_forces(
                _results_of(results, robot, first),
                out / f"contact_forces_{robot}.png",
            )
    print(f"{PROG}: contact, delay {rows[0]['delay_m2s']} each way, {_seeds_text(args)}")
    print(table)
    return 0


def _results_of(results: list[Any], robot: str, seed: int) -> list[Any]:
    """The runs of one robot on one seed, first condition (the figures show those)."""
    condition = results[0].config.run.condition
    return [
        r
        for r in results
        if (r.config.run.robot, r.config.run.seed, r.config.run.condition)
        == (robot, seed, condition)
    ]


def _seeds_text(args: argparse.Namespace) -> str:
    seeds = seeds_of(args)
    if len(seeds) == 1:
        return f"seed {seeds[0]}"
    return f"seeds {','.join(map(str, seeds))} (median [min, max])"


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
