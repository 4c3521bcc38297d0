"""``teleop-compare``: the paper's Section V comparison, every method on both robots.

Every (robot, method) pair runs on the same seeded delay trace; ``DIR/compare.csv``,
``DIR/compare.md`` and the figures are written. ``--contact`` runs the contact comparison
instead: every method presses a wall and a soft object (``--reference press``) and
``DIR/contact.csv``, ``DIR/contact.md`` and ``DIR/contact_forces_ROBOT.png`` are written.

Usage::

    teleop-compare --out DIR [--robots pantograph,scara] [--methods smo,...] [--jobs N]
                   [--contact]
"""

from __future__ import annotations

import argparse
import csv
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from common.config import REFERENCES, ROBOTS
from common.control.methods import force_methods, method_names
from common.errors import UserError
from common.metrics import SUMMARY_KEYS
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
COLUMNS = ("robot", "method", *SUMMARY_KEYS)
CONTACT_COLUMNS = (
    "robot", "environment", "method", "force_target_ratio", "presses", "force_error_rms_n",
    "force_error_fb_rms_n", "force_error_max_n", "displayed_stiffness_n_per_m",
    "environment_stiffness_n_per_m", "penetration_max_m", "contact_force_mean_n",
    "display_force_mean_n", "contact_losses", "contact_losses_late", "rfob_error_rms_n",
    "passivity_min_j", "stable",
)  # fmt: skip
# The markdown table: the metrics, not the run's duration and wall time.
TABLE_COLUMNS = tuple(c for c in COLUMNS if c not in ("sim_duration_s", "wall_s"))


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
    p.add_argument("--seed", type=nonneg_int, default=0)
    p.add_argument("--no-plots", action="store_true", help="skip the PNGs")
    p.add_argument(
        "--contact",
        action="store_true",
        help="the contact comparison: every method presses a wall and a soft object "
        f"(--reference press; default methods {','.join(force_methods())})",
    )
    p.add_argument(
        "--jobs",
        type=positive_int,
        default=1,
        help="runs in parallel processes (results do not depend on it; default 1)",
    )
    add_config_arguments(p)
    return p


def names(text: str, allowed: Sequence[str], what: str) -> list[str]:
    """A comma-separated list of names, each one of ``allowed``."""
    out = [t.strip() for t in text.split(",") if t.strip()]
    for name in out:
        if name not in allowed:
            raise UserError(f"unknown {what} '{name}' (choose from {', '.join(allowed)})")
    if not out:
        raise UserError(f"no {what} given")
    return out


def compare_rows(args: argparse.Namespace) -> tuple[list[dict[str, Any]], list[Any]]:
    """Run every (robot, method) pair; returns the summary rows and the results."""
    from common.sim import run  # noqa: PLC0415
    from common.summary import summarize  # noqa: PLC0415

    robots = names(args.robots, ROBOTS, "robot")
    default = force_methods() if args.contact else method_names()
    methods = names(args.methods or ",".join(default), method_names(), "method")
    m2s, s2m = resolve_profiles(args)
    environments = ("wall", "soft") if args.contact else (None,)
    configs = [
        load_config(
            args.config,
            [*args.set, *([f"environment.kind={env}"] if env else [])],
            robot=robot,
            method=method,
            reference="press" if args.contact else args.reference,
            seed=args.seed,
        )
        for robot in robots
        for env in environments
        for method in methods
    ]
    if args.jobs == 1:
        results = [run(config, m2s, s2m) for config in configs]
    else:
        from concurrent.futures import ProcessPoolExecutor  # noqa: PLC0415

        with ProcessPoolExecutor(max_workers=args.jobs) as pool:
            results = list(pool.map(run, configs, [m2s] * len(configs), [s2m] * len(configs)))
    return [summarize(result) for result in results], results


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
        (out / "compare.md").write_text(format_table(rows) + "\n")
        if not args.no_plots:
            from tools.plots import plot_compare, plot_paths_grid  # noqa: PLC0415

            plot_compare(rows, out)
            for robot in {r["robot"] for r in rows}:
                plot_paths_grid(
                    [res for res in results if res.config.run.robot == robot],
                    out,
                    name=f"compare_paths_{robot}.png",
                )
        print(f"{PROG}: delay {rows[0]['delay_m2s']} each way, seed {args.seed}")
        print(format_table(rows))
        return 0

    return guarded(PROG, body)


def _write_contact(args: argparse.Namespace, out: Path, rows: list, results: list) -> int:
    """The contact comparison's files and table."""
    with (out / "contact.csv").open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=CONTACT_COLUMNS, extrasaction="ignore")
        writer.writeheader()
        writer.writerows(rows)
    table = format_table(rows, CONTACT_COLUMNS)
    (out / "contact.md").write_text(table + "\n")
    if not args.no_plots:
        from tools.plots import plot_contact_forces  # noqa: PLC0415

        for robot in {r["robot"] for r in rows}:
            plot_contact_forces(
                [res for res in results if res.config.run.robot == robot],
                out / f"contact_forces_{robot}.png",
            )
    print(f"{PROG}: contact, delay {rows[0]['delay_m2s']} each way, seed {args.seed}")
    print(table)
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
