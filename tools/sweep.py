"""``teleop-sweep``: a grid of ``teleop-sim`` cases run in parallel on Dask.

Usage::

    teleop-sweep --methods smo,smo-dc --delays SPEC [SPEC ...] --seeds 0,1 [--robot R]
                 [--grid SECTION.KEY=V1,V2,... ...] [--reference REF] [--duration-s S]
                 [--condition NAME,...] [--config FILE.toml] [--set k=v ...]
                 --out DIR [--workers N | --scheduler tcp://HOST:PORT]

Every case (condition x method x delay x grid point x seed) is one deterministic
``teleop-sim`` run (``--condition`` takes a comma list of conditions here);
``--grid SECTION.KEY=V1,V2`` (repeatable) sweeps any configuration value, as ``--set`` would
set it (after the ``--set`` overrides). ``DIR/sweep.csv`` has one row per case, in that
order: ``robot, method, delay, seed, condition`` as given, ``error`` (empty unless the case failed),
each grid key with its value, then every key of the ``teleop-sim --summary`` JSON of the
case (nested keys joined with dots, values written as JSON scalars at full precision:
``wall_s``, ``realtime_factor`` and ``hot_path`` describe the run, not the case).
``DIR/map.png`` shows methods x profiles coloured by the delay-aligned RMS (the median
over the seeds), unstable cases hatched; ``DIR/sweep.md`` is the same grid as a Markdown
table (worst case over the seeds: delay-aligned RMS / max / final error in mrad). A case
that fails is a row with its error, not a crashed sweep.

By default the cases run on a local Dask cluster of ``--workers`` processes (default: the
CPU count); ``--scheduler`` sends them to an existing cluster (``dask scheduler``,
``dask worker``; the workers need this package importable). Everything a case needs
(configuration text, the parsed delay profiles) travels with it: workers read no files.
The CSV is written (atomically) when the sweep is complete; until then rows go to
``DIR/sweep.csv.partial`` as they come, so an interrupted sweep leaves no CSV that looks
complete (and an earlier sweep's CSV in DIR stays until a new one replaces it).

Exit status: 0 ok (also when some cases failed: see their rows), 2 bad input or an
unreachable scheduler (one line on stderr), 1 other failures.
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import itertools
import json
import logging
import math
import os
import signal
import sys
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from common.channel.spec import describe, profile_from_dict
from common.config import ENVIRONMENTS, REFERENCES, ROBOTS
from common.control.methods import method as method_record
from common.control.methods import method_names
from common.errors import UserError
from plumbing.cliargs import (
    UserErrorParser,
    add_config_arguments,
    guarded,
    positive_float,
    positive_int,
)
from plumbing.files import load_condition, read_text
from plumbing.realtime import install_shutdown_signals
from plumbing.supervise import PARENT_PID_ENV, end_with_parent
from tools.cli import profiles_of

PROG = "teleop-sweep"
CASE_COLUMNS = ("robot", "method", "delay", "seed", "condition", "error", "grid")
# The columns read back as text, never as JSON.
TEXT_COLUMNS = ("robot", "method", "delay", "condition", "error", "grid")
TEXT_COLUMNS = ("robot", "method", "delay", "error")
# How long to wait for an existing scheduler to answer. [s]
CONNECT_TIMEOUT_S = 5.0


@dataclass(frozen=True)
class Case:
    """One ``teleop-sim`` run of the grid, with everything a worker needs."""

    robot: str
    method: str
    delay: str  # the SPEC as given
    seed: int
    profiles: tuple[dict, dict]  # describe() of the m2s and s2m profiles
    config_text: str | None
    config_source: str
    sets: tuple[str, ...]
    reference: str | None
    duration_s: float | None
    grid: tuple[tuple[str, str], ...] = ()  # this case's (SECTION.KEY, value) of --grid
    condition: tuple[str, str] | None = None  # (name, TOML text) of --condition


def run_case(case: Case) -> dict[str, Any]:
    """The case's row: its identity, then its ``teleop-sim`` summary (or its error)."""
    # A local cluster's worker dies with the sweep, even in the middle of a case (Dask's
    # own watch of its parent waits for the GIL, which the compiled loop holds until the
    # case ends). Nothing to save here: the rows are written by the sweep.
    end_with_parent(signal.SIGKILL)
    row: dict[str, Any] = {
        "robot": case.robot,
        "method": case.method,
        "delay": case.delay,
        "seed": case.seed,
        "condition": case.condition[0] if case.condition else "ideal",
        "error": "",
        "grid": " ".join(f"{key}={value}" for key, value in case.grid),
        **{key: grid_value(value) for key, value in case.grid},
    }
    try:
        from common.config import resolve  # noqa: PLC0415
        from tools.sim import summary_of  # noqa: PLC0415

        config = resolve(
            case.config_text,
            [*case.sets, *(f"{key}={value}" for key, value in case.grid)],
            source=case.config_source,
            condition=case.condition,
            robot=case.robot,
            method=case.method,
            seed=case.seed,
            reference=case.reference,
            duration_s=case.duration_s,
        )
        m2s, s2m = (profile_from_dict(p) for p in case.profiles)
        row.update(flatten(summary_of(config, m2s, s2m)))
    except Exception as exc:  # noqa: BLE001 - a failed case is a row, not a crashed sweep
        row["error"] = f"{type(exc).__name__}: {exc}".replace("\n", " ")
    return row


def grid_value(text: str) -> Any:
    """A grid value as the row holds it: a number if it reads as one, else the text."""
    try:
        return json.loads(text)
    except ValueError:
        return text


def parse_grid(items: Sequence[str]) -> list[tuple[str, list[str]]]:
    """``--grid SECTION.KEY=V1,V2,...`` flags: ``(key, values)`` in their order.

    Values are separated by commas, or by semicolons for a key whose value is a pair
    (``slave.coulomb_nm=0,0;0.002,0.002``).

    Raises:
        UserError: no ``=``, no values, an empty value, or a key given twice.
    """
    out: list[tuple[str, list[str]]] = []
    for item in items:
        key, eq, values = item.partition("=")
        key = key.strip()
        if not eq or "." not in key:
            raise UserError(f"--grid expects SECTION.KEY=V1,V2,..., got {item!r}")
        # pairs (``slave.coulomb_nm=0,0;0.002,0.002``) are separated by semicolons
        sep = ";" if _holds_pairs(key) else ","
        vals = [v.strip() for v in values.split(sep)]
        if not vals or any(not v for v in vals):
            raise UserError(f"--grid {key}: expected values separated by {sep!r}, got {values!r}")
        if any(k == key for k, _ in out):
            raise UserError(f"--grid: {key} given twice")
        out.append((key, vals))
    return out


def case_label(row: dict[str, Any]) -> str:
    """A row's line in the tables and the map: its delay, condition and grid point if any."""
    grid = row.get("grid") or ""
    condition = row.get("condition") or "ideal"
    label = row["delay"] if condition == "ideal" else f"{row['delay']} [{condition}]"
    return f"{label} {grid}" if grid else label


def _holds_pairs(key: str) -> bool:
    """Whether a configuration key's value is a pair (or longer tuple) by its default."""
    from common.config import Config  # noqa: PLC0415

    node: Any = Config()
    for part in key.split("."):
        node = getattr(node, part, None)
    return isinstance(node, tuple)


def flatten(summary: dict[str, Any], prefix: str = "") -> Iterator[tuple[str, Any]]:
    """``(dotted key, scalar)`` of a nested summary, in its order."""
    for key, value in summary.items():
        name = f"{prefix}{key}"
        if isinstance(value, dict):
            yield from flatten(value, f"{name}.")
        else:
            yield name, value


def cell(value: Any) -> str:
    """A CSV cell: strings as they are, everything else as its JSON text (full precision)."""
    if isinstance(value, str):
        return value
    return json.dumps(value)


def read_rows(path: Path) -> list[dict[str, Any]]:
    """The rows of a ``sweep.csv`` with the JSON values decoded (inverse of :func:`cell`)."""

    def value(text: str) -> Any:
        try:
            return json.loads(text)
        except ValueError:
            return text

    with path.open(newline="") as f:
        return [
            {k: (v if k in TEXT_COLUMNS else value(v)) for k, v in r.items()}
            for r in csv.DictReader(f)
        ]


def build_parser() -> UserErrorParser:
    """Parser of ``teleop-sweep``."""
    p = UserErrorParser(
        prog=PROG,
        description="Run a grid of teleop-sim cases (methods x delay profiles x seeds) "
        "in parallel on Dask; write sweep.csv (one row per case) and map.png.",
    )
    p.add_argument("--methods", required=True, help=f"comma list of {', '.join(method_names())}")
    p.add_argument(
        "--delays",
        required=True,
        nargs="+",
        metavar="SPEC",
        help="delay profiles (both directions): SPECs, profile FILE.toml (asymmetric "
        "directions), recorded:RUN.mcap",
    )
    p.add_argument("--seeds", default="0", help="comma list of seeds (default 0)")
    p.add_argument(
        "--grid",
        action="append",
        default=[],
        metavar="SECTION.KEY=V1,V2,...",
        help="sweep a configuration value too (repeatable: the grids multiply; separate "
        "pairs with ';': slave.coulomb_nm='0,0;0.002,0.002')",
    )
    p.add_argument("--robot", choices=ROBOTS, default="pantograph", help="default pantograph")
    p.add_argument("--reference", choices=REFERENCES, help="default five (paper Fig. 8)")
    p.add_argument("--environment", choices=ENVIRONMENTS, help="what the slave touches")
    p.add_argument("--duration-s", type=positive_float, help="simulated time per case")
    add_config_arguments(p, "for every case")
    p.add_argument("--out", required=True, metavar="DIR", help="output directory")
    where = p.add_mutually_exclusive_group()
    where.add_argument(
        "--workers", type=positive_int, help="local cluster size (default: the CPU count)"
    )
    where.add_argument(
        "--scheduler", metavar="tcp://HOST:PORT", help="run on an existing Dask cluster"
    )
    p.add_argument("--no-map", action="store_true", help="do not draw map.png")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    return p


def _list(text: str, what: str) -> list[str]:
    items = [x.strip() for x in text.split(",")]
    if not items or any(not x for x in items):
        raise UserError(f"--{what}: expected a comma-separated list, got {text!r}")
    return items


def cases_of(args: argparse.Namespace) -> list[Case]:
    """Validate everything on this host (methods, seeds, SPECs, configuration) first."""
    from common.config import resolve  # noqa: PLC0415

    methods = _list(args.methods, "methods")
    for m in methods:
        method_record(m)  # a registered name (UserError otherwise)
    seeds = []
    for s in _list(args.seeds, "seeds"):
        if not s.isdigit():
            raise UserError(f"--seeds: {s!r} is not a non-negative integer")
        seeds.append(int(s))
    profiles = {}
    for spec in args.delays:
        m2s, s2m = profiles_of(spec)
        profiles[spec] = (describe(m2s), describe(s2m))
    if args.environment:
        args.set = [*args.set, f"environment.kind={args.environment}"]
    text = read_text(args.config, "config file") if args.config else None
    source = str(args.config) if args.config else "config"
    named = _list(args.condition, "condition") if args.condition else []
    conditions = [load_condition(c) for c in named] or [None]
    grid = parse_grid(args.grid)
    points = [
        tuple(zip((k for k, _ in grid), combo, strict=True))
        for combo in itertools.product(*(vals for _, vals in grid))
    ]
    # every --set, grid value and the file are checked before the first case runs
    for m, point, cond in itertools.product(methods, points, conditions):
        sets = [*args.set, *(f"{key}={value}" for key, value in point)]
        resolve(text, sets, source=source, condition=cond, robot=args.robot, method=m)
    return [
        Case(
            args.robot,
            m,
            spec,
            seed,
            profiles[spec],
            text,
            source,
            tuple(args.set),
            args.reference,
            args.duration_s,
            point,
            cond,
        )  # fmt: skip
        for cond, m, spec, point, seed in itertools.product(
            conditions, methods, args.delays, points, seeds
        )
    ]


@contextlib.contextmanager
def dask_client(workers: int | None, scheduler: str | None) -> Iterator[Any]:
    """A ``distributed.Client`` on a local cluster or on ``scheduler`` (closed on exit)."""
    from distributed import Client, LocalCluster  # noqa: PLC0415

    if scheduler is not None:
        try:
            client = Client(scheduler, timeout=f"{CONNECT_TIMEOUT_S}s")
        except (OSError, TimeoutError, ValueError) as exc:
            msg = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
            raise UserError(f"cannot reach the Dask scheduler at {scheduler}: {msg}") from None
        with client:
            yield client
        return
    n = workers or os.cpu_count() or 1
    with (
        LocalCluster(
            n_workers=n,
            threads_per_worker=1,
            processes=True,
            dashboard_address=None,
            silence_logs=logging.ERROR,
            # the workers are this process's children: run_case ties them to it
            env={PARENT_PID_ENV: str(os.getpid())},
        ) as cluster,
        Client(cluster) as client,
    ):
        try:
            yield client
        except KeyboardInterrupt:
            _kill_workers(cluster)
            raise


def _kill_workers(cluster: Any) -> None:
    """SIGKILL a local cluster's workers before it closes (interrupted sweep).

    A worker in the middle of a case holds the GIL in the compiled loop and cannot answer
    its nanny's stop request: the cluster would wait about 4 s for each before it
    terminates them. The workers hold nothing to save, and the closed connections that
    Dask then logs (with tracebacks) are no news.
    """
    logging.getLogger("distributed").setLevel(logging.CRITICAL)
    for nanny in list(cluster.workers.values()):
        with contextlib.suppress(Exception):
            nanny.close_gracefully()  # Dask's "do not restart a worker that goes away"
            if nanny.pid:
                os.kill(nanny.pid, signal.SIGKILL)


def run_sweep(cases: list[Case], client: Any, partial: Path, progress: bool) -> list[dict]:
    """Every case's row, in the order of ``cases``; rows also go to ``partial`` as they come."""
    from distributed import as_completed  # noqa: PLC0415
    from tqdm import tqdm  # noqa: PLC0415

    futures = client.map(run_case, cases, pure=False)
    index = {f.key: i for i, f in enumerate(futures)}
    rows: list[dict | None] = [None] * len(cases)
    with (
        partial.open("w") as log,
        tqdm(total=len(cases), disable=not progress, file=sys.stderr, desc=PROG) as bar,
    ):
        for future in as_completed(futures):
            i = index[future.key]
            try:
                rows[i] = future.result()
            except Exception as exc:  # noqa: BLE001 - a lost worker is a failed case
                c = cases[i]
                rows[i] = dict(
                    robot=c.robot, method=c.method, delay=c.delay, seed=c.seed,
                    error=f"{type(exc).__name__}: {exc}",
                )  # fmt: skip
            log.write(json.dumps(rows[i]) + "\n")
            log.flush()
            bar.update(1)
    return [r for r in rows if r is not None]


def write_csv(rows: list[dict], path: Path) -> None:
    """``sweep.csv``: the case columns, then every summary key (first-seen order)."""
    columns = list(CASE_COLUMNS)
    for r in rows:
        columns += [k for k in r if k not in columns]
    tmp = path.with_suffix(".csv.tmp")
    with tmp.open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(columns)
        for r in rows:
            w.writerow([cell(r[k]) if k in r else "" for k in columns])
    tmp.replace(path)


def format_table(rows: list[dict]) -> str:
    """Profiles x methods, worst over the seeds: ``rms / max / final`` [mrad], ``U`` unstable.

    With gaps in the rows, a second table says what the slave did in them (:func:`gap_table`).
    """
    methods = list(dict.fromkeys(r["method"] for r in rows))
    delays = list(dict.fromkeys(case_label(r) for r in rows))

    def worst(here: list[dict], key: str) -> float:
        values = [r.get(key) for r in here]
        if any(not isinstance(v, float) or not math.isfinite(v) for v in values):
            return math.nan
        return max(values) * 1e3

    lines = [
        "| profile | " + " | ".join(methods) + " |",
        "|---|" + "---|" * len(methods),
    ]
    for d in delays:
        cells = []
        for m in methods:
            here = [r for r in rows if r["method"] == m and case_label(r) == d]
            if not here or any(r.get("error") for r in here):
                cells.append("error")
                continue
            diverged = [r["diverged_at_s"] for r in here if r.get("diverged_at_s") is not None]
            if diverged:
                cells.append(f"diverged at t = {min(diverged):.2f} s **U**")
                continue
            text = " / ".join(
                f"{worst(here, k):.3g}"
                for k in ("delay_aligned_rms_rad", "delay_aligned_max_rad", "final_error_rad")
            )
            if any(not r.get("stable") for r in here):
                text += " **U**"
            cells.append(text)
        lines.append(f"| `{d}` | " + " | ".join(cells) + " |")
    lines += ["", lag_table(rows, methods, delays)]
    if any(r.get("gaps.m2s") or r.get("gaps.s2m") for r in rows):
        lines += ["", gap_table(rows, methods, delays)]
    return "\n".join(lines)


def lag_table(rows: list[dict], methods: list[str], delays: list[str]) -> str:
    """Profiles x methods, worst over the seeds: the lag a user feels.

    ``network_aligned_rms_rad`` [mrad] (the slave against the master shifted by the
    network's median delay only: the playout's wait counts) and ``effective_rtt_s`` [s]
    (the network's round trip plus both playouts' waits).
    """
    lines = [
        "| profile (network-aligned RMS [mrad], effective RTT [s]) | "
        + " | ".join(methods) + " |",
        "|---|" + "---|" * len(methods),
    ]  # fmt: skip
    for d in delays:
        cells = []
        for m in methods:
            here = [
                r for r in rows if r["method"] == m and case_label(r) == d and not r.get("error")
            ]
            net = [r.get("network_aligned_rms_rad") for r in here]
            rtt = [r.get("effective_rtt_s") for r in here]
            if not here or any(not isinstance(v, float) for v in net + rtt):
                cells.append("-")
                continue
            cells.append(f"{max(net) * 1e3:.3g}, {max(rtt):.3g} s")
        lines.append(f"| `{d}` | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def gap_table(rows: list[dict], methods: list[str], delays: list[str]) -> str:
    """Profiles x methods, worst over the seeds: what the slave did in the command gaps.

    Its travel on its own during the gaps / its excursion until recovered [mm], and the
    recovery time [s] (``never``: some gap did not recover); the longest gap of each
    direction [s].
    """

    def most(here: list[dict], key: str) -> float:
        values = [r.get(key) for r in here]
        if any(not isinstance(v, int | float) or not math.isfinite(v) for v in values):
            return math.nan
        return float(max(values))

    lines = [
        "| profile | longest gap m2s / s2m [s] | " + " | ".join(methods) + " |",
        "|---|---|" + "---|" * len(methods),
    ]
    for d in delays:
        here_d = [r for r in rows if case_label(r) == d and not r.get("error")]
        longest = " / ".join(f"{most(here_d, f'gap_max_s.{x}'):.2g}" for x in ("m2s", "s2m"))
        cells = []
        for m in methods:
            here = [r for r in here_d if r["method"] == m]
            if not here:
                cells.append("error")
                continue
            if not any(r.get("gaps.m2s") for r in here):
                cells.append("-")
                continue
            rec = most(here, "recovery_s")
            cells.append(
                f"{most(here, 'gap_travel_max_m') * 1e3:.2g} / "
                f"{most(here, 'excursion_max_m') * 1e3:.2g} mm, "
                + (f"{rec:.2g} s" if math.isfinite(rec) else "never")
            )
        lines.append(f"| `{d}` | {longest} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def plot_map(rows: list[dict], path: Path) -> Path:
    """Methods x profiles, colour = median delay-aligned RMS over the seeds [mrad]."""
    import matplotlib  # noqa: PLC0415
    import numpy as np  # noqa: PLC0415
    from matplotlib.colors import LogNorm  # noqa: PLC0415
    from matplotlib.patches import Rectangle  # noqa: PLC0415

    from tools.plots import _figure, _save  # noqa: PLC0415

    methods = list(dict.fromkeys(r["method"] for r in rows))
    delays = list(dict.fromkeys(case_label(r) for r in rows))
    rms = np.full((len(methods), len(delays)), np.nan)
    unstable = np.zeros_like(rms, dtype=bool)
    failed = np.zeros_like(rms, dtype=bool)
    for i, m in enumerate(methods):
        for j, d in enumerate(delays):
            here = [r for r in rows if r["method"] == m and case_label(r) == d]
            ok = [r for r in here if not r.get("error")]
            failed[i, j] = len(ok) < len(here)
            values = [r.get("delay_aligned_rms_rad") for r in ok]
            values = [v for v in values if isinstance(v, float) and math.isfinite(v)]
            if values:
                rms[i, j] = float(np.median(values)) * 1e3
            unstable[i, j] = any(not r.get("stable") for r in ok)
    fig = _figure(max(6.0, 1.3 * len(delays) + 2.5), max(3.0, 0.6 * len(methods) + 2.0))
    ax = fig.add_subplot()
    finite = rms[np.isfinite(rms)]
    norm = None
    if finite.size:
        norm = LogNorm(vmin=max(finite.min(), 1e-3), vmax=max(finite.max(), 1e-2))
    cmap = matplotlib.colormaps["viridis"].with_extremes(bad="0.85")  # failed or diverged
    im = ax.imshow(np.ma.masked_invalid(rms), cmap=cmap, norm=norm, aspect="auto")
    for i in range(len(methods)):
        for j in range(len(delays)):
            v = rms[i, j]
            if np.isfinite(v):
                text = f"{v:.3g}"
                color = "white" if norm is None or norm(v) < 0.6 else "black"
            else:
                text, color = ("error" if failed[i, j] else "n/a"), "black"
            if unstable[i, j]:
                ax.add_patch(
                    Rectangle((j - 0.5, i - 0.5), 1, 1, fill=False, hatch="//", ec="red", lw=0)
                )
                text += "\nunstable"
            ax.text(j, i, text, ha="center", va="center", fontsize="small", color=color)
    ax.set_xticks(range(len(delays)), delays, rotation=30, ha="right", fontsize="small")
    ax.set_yticks(range(len(methods)), methods)
    if norm is not None:
        fig.colorbar(im, ax=ax, label="delay-aligned RMS [mrad]")
    robots = ", ".join(sorted({r["robot"] for r in rows}))
    ax.set_title(
        f"teleop-sweep: {robots}, {len(rows)} cases (median over seeds; hatched: unstable)",
        fontsize="medium",
    )
    return _save(fig, path)


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``teleop-sweep``."""

    def body() -> int:
        args = build_parser().parse_args(argv)
        cases = cases_of(args)
        out = Path(args.out)
        final, partial = out / "sweep.csv", out / "sweep.csv.partial"
        # SIGTERM as SIGINT (KeyboardInterrupt): the cluster closes on the way out
        restore = install_shutdown_signals()
        try:
            with dask_client(args.workers, args.scheduler) as client:
                out.mkdir(parents=True, exist_ok=True)
                rows = run_sweep(cases, client, partial, progress=not args.quiet)
        finally:
            restore()
        write_csv(rows, final)
        partial.unlink(missing_ok=True)
        (out / "sweep.md").write_text(format_table(rows) + "\n")
        failed = sum(bool(r.get("error")) for r in rows)
        if not args.no_map:
            plot_map(rows, out / "map.png")
        print(f"{PROG}: {len(rows)} cases ({failed} failed) -> {final}")
        return 0

    return guarded(PROG, body)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
