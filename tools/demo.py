"""``teleop-demo``: relay, slave and master as three processes on loopback, then a summary.

Starts ``teleop-netem``, ``teleop-slave`` and ``teleop-master`` (each in its own session),
waits for the master to finish its reference, stops the relay and the slave with SIGINT
(SIGKILL after a timeout), reads the three MCAP logs and writes ``DIR/summary.json``: what
``teleop-replay report`` computes from them (the ``teleop-sim`` metrics, realized delays,
relay and loop timing) plus the message accounting per hop, and the report's figures. Each
phase is announced on stderr as it starts.

The three processes end with the demo, whatever ends it: SIGINT or SIGTERM of the demo
stops them as at a normal end (master, slave, relay; logs finalized), a second signal kills
them at once, and if the demo is killed outright the kernel tells each of them, and each
shuts down as on SIGTERM (:mod:`plumbing.supervise`). A relay or slave that exits early
ends the demo at once with its last error line.

``--change AT_S=SPEC`` (repeatable) changes the relay's profile ``AT_S`` seconds after the
master started its reference, with ``teleop-netem set`` exactly as a user would from
another shell; the changes and their acknowledgements are in the summary.

``--live [HOST:]PORT`` serves one Foxglove view of the whole session: each process runs
its own live view on a free loopback port and the demo republishes them on PORT
(:class:`plumbing.live.LiveMerge`), each station's topics from the station, the relay's
records and scenario phases from the relay, everyone's ``/log``.

Usage::

    teleop-demo --out DIR [--duration-s S] [--delay SPEC] [--method NAME]
                [--listen tcp/127.0.0.1:7447] [--set k=v ...] [--change AT_S=SPEC ...]
                [--live [HOST:]PORT]
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import re
import signal
import subprocess
import sys
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from common.channel.models import DEFAULT_SPEC
from common.config import ENVIRONMENTS, REFERENCES
from common.control.methods import DEFAULT_METHOD
from common.errors import UserError
from common.messages import MessageError, keys, validate_pair
from common.metrics import json_safe
from common.station.build import device_robot, reference_from_config
from plumbing.cliargs import (
    EXIT_FAILURE,
    UserErrorParser,
    add_config_arguments,
    add_method_argument,
    add_pair_argument,
    guarded,
    nonneg_float,
)
from plumbing.files import load_config, load_profiles
from plumbing.live import LiveMerge, add_live_argument, start_live
from plumbing.logread import decode_record, iter_records
from plumbing.realtime import install_shutdown_signals
from plumbing.supervise import child_env
from plumbing.zenoh_io import DEFAULT_LISTEN, validate_endpoint
from tools.cli import format_summary

NAME = "teleop-demo"
STOP_TIMEOUT_S = 10.0
# How long the master may wait for the relay and the slave (its --wait-for-slave-s). [s]
WAIT_FOR_SLAVE_S = 30.0
# How often the demo looks at its processes while they run. [s]
POLL_S = 0.02
LIVE_URL = re.compile(r"live view on (ws://\S+)")
RUNNING = "slave present; running "
PROGRAMS = {"relay": "teleop-netem", "slave": "teleop-slave", "master": "teleop-master"}


def build_parser() -> argparse.ArgumentParser:
    """Parser of ``teleop-demo``."""
    p = UserErrorParser(prog=NAME, description="Relay, slave and master on loopback, one run.")
    p.add_argument("--out", required=True, help="run folder (logs, summary.json)")
    p.add_argument("--duration-s", type=nonneg_float, help="run length [s] (default reference)")
    p.add_argument("--delay", default=DEFAULT_SPEC, help="profile SPEC or FILE.toml")
    add_method_argument(p, DEFAULT_METHOD)
    p.add_argument("--reference", choices=REFERENCES, default="five")
    p.add_argument(
        "--environment", choices=ENVIRONMENTS, default="free", help="what the slave touches"
    )
    p.add_argument("--robot", choices=("pantograph", "scara"), default="pantograph")
    p.add_argument("--listen", default=DEFAULT_LISTEN, help="relay endpoint")
    add_pair_argument(p)
    p.add_argument("--seed", type=int, default=0, help="relay seed")
    add_config_arguments(p, "for both stations")
    p.add_argument(
        "--rt-priority",
        type=int,
        default=10,
        help="SCHED_FIFO priority of the station loops and the relay release thread; falls "
        "back to normal scheduling without CAP_SYS_NICE; 0 = off (default %(default)s)",
    )
    p.add_argument("--timeout-s", type=nonneg_float, default=120.0, help="master time limit")
    p.add_argument(
        "--change",
        action="append",
        default=[],
        type=profile_change,
        metavar="AT_S=SPEC",
        help="teleop-netem set --delay SPEC, AT_S seconds into the master's run (repeatable)",
    )
    add_live_argument(p)
    return p


def profile_change(text: str) -> tuple[float, str]:
    """``AT_S=SPEC`` of ``--change``: the time and a SPEC that parses (files read here)."""
    at, sep, spec = text.partition("=")
    try:
        at_s = float(at)
    except ValueError:
        at_s = math.nan
    if not sep or not math.isfinite(at_s) or at_s < 0.0:
        raise argparse.ArgumentTypeError(f"expected AT_S=SPEC with AT_S >= 0, got {text!r}")
    try:
        load_profiles(spec)
    except UserError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None
    return at_s, spec


def say(text: str) -> None:
    """One progress line on stderr."""
    print(f"{NAME}: {text}", file=sys.stderr, flush=True)


def _last_line(path: Path) -> str:
    """The last error line of a process's stderr (else its last line), or ''."""
    lines = [ln.strip() for ln in path.read_text(errors="replace").splitlines() if ln.strip()]
    errors = [ln for ln in lines if ": error: " in ln or "Error" in ln]
    return (errors or lines or [""])[-1]


def _early_exit(procs: Mapping[str, subprocess.Popen], out: Path) -> str | None:
    """Why the run cannot go on: the relay or the slave exited before the master; else None."""
    for name in ("relay", "slave"):
        rc = procs[name].poll()
        if rc is not None:
            last = _last_line(out / f"{name}.stderr")
            return f"{PROGRAMS[name]} exited with {rc} before the master finished" + (
                f": {last}" if last else ""
            )
    return None


def _wait_running(
    procs: Mapping[str, subprocess.Popen], out: Path, t_end: float
) -> tuple[float | None, str]:
    """Wait until the master runs its reference (its stderr says so) or the run fails.

    Returns:
        (the monotonic time it started [s], what it runs), or (None, why not).
    """
    master_err = out / "master.stderr"
    while time.monotonic() < t_end:
        if procs["master"].poll() is not None:
            return None, f"teleop-master exited with {procs['master'].returncode}: " + _last_line(
                master_err
            )
        for line in master_err.read_text(errors="replace").splitlines():
            if RUNNING in line:
                return time.monotonic(), line.split(RUNNING, 1)[1]
        why = _early_exit(procs, out)
        if why:
            return None, why
        time.sleep(POLL_S)
    return None, "the master did not start its run in time"


def _apply_changes(
    changes: list[tuple[float, str]], args: argparse.Namespace, out: Path, t_run: float,
    master: subprocess.Popen,
) -> list[dict[str, Any]]:  # fmt: skip
    """Run ``teleop-netem set`` at each change's time after the master started its run."""
    done: list[dict[str, Any]] = []
    for at_s, spec in sorted(changes):
        while time.monotonic() < t_run + at_s and master.poll() is None:
            time.sleep(0.005)
        if master.poll() is not None:
            break
        t = time.monotonic() - t_run
        cmd = [sys.executable, "-m", "netem.relay", "set", "--connect", args.listen,
               "--pair", args.pair, "--delay", spec]  # fmt: skip
        r = subprocess.run(cmd, capture_output=True, text=True, timeout=30, env=child_env())
        done.append(
            {"at_s": t, "spec": spec, "rc": r.returncode, "reply": (r.stdout + r.stderr).strip()}
        )
        with (out / "changes.log").open("a") as log:
            log.write(f"{t:.3f} s: {' '.join(cmd)}\n{r.stdout}{r.stderr}")
    return done


def _follow_live(merge: LiveMerge, out: Path, procs: dict[str, subprocess.Popen]) -> None:
    """Follow each process's live view (its URL is on its stderr) in one merged view."""
    pending = dict(procs)
    t_end = time.monotonic() + 30.0
    while pending and time.monotonic() < t_end:
        for name, proc in list(pending.items()):
            found = LIVE_URL.search((out / f"{name}.stderr").read_text(errors="replace"))
            if found or proc.poll() is not None:
                del pending[name]
            if found:
                # the relay's copies of the stations' topics would show every message twice
                merge.follow(found.group(1), ("/sent", "/delivered") if name == "relay" else ())
        time.sleep(0.01)


def _start(cmd: list[str], out: Path, name: str) -> subprocess.Popen:
    """Start one process in its own session, its output in ``out``; it ends with the demo."""
    with (out / f"{name}.stdout").open("w") as f_out, (out / f"{name}.stderr").open("w") as f_err:
        return subprocess.Popen(
            cmd, stdout=f_out, stderr=f_err, start_new_session=True, env=child_env()
        )


def kill_process(proc: subprocess.Popen) -> int:
    """SIGKILL the process group and reap it; returns the exit status."""
    if proc.poll() is None:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(timeout=10)
    return proc.returncode


def stop_all(procs: Mapping[str, subprocess.Popen]) -> None:
    """Stop the processes in the order of a normal end (master, slave, relay).

    A signal meanwhile (a second Ctrl-C) kills whatever is left at once, then goes on.
    """
    try:
        for name in ("master", "slave", "relay"):
            if name in procs:
                stop_process(procs[name])
    except KeyboardInterrupt:
        for proc in procs.values():
            kill_process(proc)
        raise


def stop_process(proc: subprocess.Popen, timeout_s: float = STOP_TIMEOUT_S) -> int:
    """SIGINT the process group, SIGKILL after ``timeout_s``; returns the exit status."""
    if proc.poll() is None:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGINT)
        try:
            proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(timeout=10)
    return proc.returncode


def _ids(path: Path, topic: str) -> dict[tuple[int, int], int]:
    """(epoch, seq) of every valid message on ``topic`` -> its log time [ns] (first copy).

    Recorded bytes that do not decode (hostile or corrupt payloads, which the relay
    forwards and the stations record as received) are skipped.
    """
    ids: dict[tuple[int, int], int] = {}
    for r in iter_records(path, [topic]):
        try:
            m = decode_record(r.topic, r.data, r.schema_name)
        except MessageError:
            continue
        ids.setdefault((m.epoch, m.seq), r.log_time_ns)
    return ids


def message_accounting(out: Path, pair: str, margin_ns: int = 20_000_000) -> dict[str, Any]:
    """Messages per hop, from the three logs: what was sent, what arrived, what is missing.

    Hops: master -> relay and relay -> slave (``m2s``), slave -> relay and relay -> master
    (``s2m``). A release only counts for the downstream hop if it left the relay while the
    receiver's loop was running (its first to its last period, minus ``margin_ns``), since
    the demo stops the slave while commands are still held. Messages the profile dropped
    never leave the relay, so they are not counted as lost.

    Args:
        out: Run folder with ``master.mcap``, ``slave.mcap``, ``relay.mcap``.
        pair: Station pair.
        margin_ns: Guard before a receiver's last period. [ns]

    Returns:
        ``{"m2s": {...}, "s2m": {...}, "lost_total": n}``; each direction has ``sent``,
        ``relay_in``, ``lost_to_relay``, ``relay_out``, ``received``, ``lost_from_relay``.
    """
    k = keys(pair)
    relay_path = out / "relay.mcap"
    master_path, slave_path = out / "master.mcap", out / "slave.mcap"
    result: dict[str, Any] = {}
    lost_total = 0
    for direction, sender, receiver, sent_key, deliv_key, rx_state in (
        ("m2s", master_path, slave_path, k.m2s_sent, k.m2s_delivered, k.slave_state),
        ("s2m", slave_path, master_path, k.s2m_sent, k.s2m_delivered, k.master_state),
    ):
        sent = _ids(sender, sent_key)
        relay_in = _ids(relay_path, sent_key)
        relay_out = _ids(relay_path, deliv_key)
        received = _ids(receiver, deliv_key)
        stamps = [r.log_time_ns for r in iter_records(receiver, [rx_state])]
        lo, hi = (min(stamps), max(stamps) - margin_ns) if stamps else (0, -1)
        due = {i for i, t in relay_out.items() if lo <= t <= hi}
        up = len(set(sent) - set(relay_in))
        down = len(due - set(received))
        lost_total += up + down
        result[direction] = {
            "sent": len(sent),
            "relay_in": len(relay_in),
            "lost_to_relay": up,
            "relay_out": len(relay_out),
            "relay_out_while_receiving": len(due),
            "received": len(received),
            "lost_from_relay": down,
        }
    result["lost_total"] = lost_total
    return result


def never_delivered(summary: dict[str, Any]) -> str:
    """Messages never delivered per direction, as ``delays.png`` counts them ("lost").

    ``lost_messages`` counts what the transport lost between a station and the relay; the
    profile's own loss (and what the relay still held when the run ended) is here.
    """
    realized = summary.get("realized_delay", {})
    parts = []
    for d in ("m2s", "s2m"):
        st = realized.get(d, {})
        if st.get("lost") is not None:
            parts.append(f"{d} {st['lost']} ({100 * (st.get('loss_fraction') or 0.0):.1f} %)")
    return ", ".join(parts) or "none recorded"


def summarize(out: Path, pair: str, wall_s: float) -> tuple[dict[str, Any], Any]:
    """The run's summary from the three logs in ``out``, and the report's accumulators.

    ``teleop-replay report``'s summary (tracking metrics, realized delays, relay and loop
    timing), plus the worst direction's relay lateness, each station's fraction of periods
    within +-0.5 ms and the message accounting per hop.
    """
    from tools.replay.reading import open_logs  # noqa: PLC0415
    from tools.replay.report import build_summary, collect  # noqa: PLC0415

    logs = open_logs([str(out / f"{name}.mcap") for name in ("master", "slave", "relay")])
    acc = collect(logs)
    summary = build_summary(logs, acc)
    if summary.get("delay_aligned_rms_rad") is None:
        raise RuntimeError("no master or slave state recorded")
    summary["wall_s"] = wall_s
    relay = summary.get("relay", {})
    for p in ("p50", "p99"):
        values = [d["lateness"]["percentiles_s"][p] for d in relay.values() if "lateness" in d]
        summary[f"relay_lateness_{p}_s"] = max(values) if values else None
    loops = summary.get("loop_timing", {})
    summary["loop_within_tolerance_fraction"] = {
        role: loops.get(role, {}).get("within_tolerance_fraction") for role in ("master", "slave")
    }
    summary["messages"] = message_accounting(out, pair)
    summary["lost_messages"] = summary["messages"]["lost_total"]
    return summary, acc


def run(args: argparse.Namespace) -> int:
    """Start the three processes, wait for the master, stop the others, summarize.

    SIGTERM takes SIGINT's path meanwhile (``KeyboardInterrupt``: the processes stop in
    order, then the demo exits 130).
    """
    restore = install_shutdown_signals()
    try:
        return _run(args)
    finally:
        restore()


def _run(args: argparse.Namespace) -> int:
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    py = sys.executable
    relay_cmd = [
        py,
        "-m",
        "netem.relay",
        "--listen",
        args.listen,
        "--delay",
        args.delay,
        "--seed",
        str(args.seed),
        "--record",
        str(out / "relay.mcap"),
        # BLOCK as the stations: DROP lost a few releases under CPU load (docs/zenoh.md);
        # both consumers are this demo's own stations, so a stuck one is not a concern here.
        "--congestion",
        "block",
    ]
    common = ["--connect", args.listen, "--pair", args.pair, "--robot", args.robot]
    common += ["--environment", args.environment, "--reference", args.reference]
    for s in args.set:
        common += ["--set", s]
    if args.rt_priority > 0:
        common += ["--rt-priority", str(args.rt_priority)]
        relay_cmd += ["--rt-priority", str(args.rt_priority)]
    if args.condition:
        common += ["--condition", args.condition]
    if args.config:
        common += ["--config", args.config]
    slave_cmd = [py, "-m", "slave_station.station", *common, "--record", str(out / "slave.mcap")]
    master_cmd = [
        py,
        "-m",
        "master_station.station",
        *common,
        "--record",
        str(out / "master.mcap"),
        "--method",
        args.method,
        "--delay",
        args.delay,
        "--wait-for-slave-s",
        f"{WAIT_FOR_SLAVE_S:g}",
    ]
    if args.duration_s is not None:
        master_cmd += ["--duration-s", str(args.duration_s)]
    live = start_live(args.live, NAME)  # first: a port in use is bad input, nothing started
    merge = LiveMerge(live) if live is not None else None
    if live is not None:
        for cmd in (relay_cmd, slave_cmd, master_cmd):
            cmd += ["--live", "127.0.0.1:0"]
    procs: dict[str, subprocess.Popen] = {}
    t0 = time.monotonic()
    changes: list[dict[str, Any]] = []
    try:
        say(f"starting relay on {args.listen} ({args.delay}); logs in {out}")
        procs["relay"] = _start(relay_cmd, out, "relay")
        say(f"starting slave ({args.robot}, pair {args.pair})")
        procs["slave"] = _start(slave_cmd, out, "slave")
        say(f"starting master ({args.method}, {args.reference})")
        procs["master"] = _start(master_cmd, out, "master")
        if merge is not None:
            _follow_live(merge, out, procs)
        t_run, what = _wait_running(procs, out, t0 + args.timeout_s)
        if t_run is None:
            print(f"{NAME}: error: {what}", file=sys.stderr)
            return EXIT_FAILURE
        say(f"running {what}")
        changes = _apply_changes(args.change, args, out, t_run, procs["master"])
        rc_master = None
        while rc_master is None:
            rc_master = procs["master"].poll()
            why = None if rc_master is not None else _early_exit(procs, out)
            if why is None and rc_master is None and time.monotonic() - t0 > args.timeout_s:
                why = f"master did not finish in {args.timeout_s:g} s"
            if why:
                print(f"{NAME}: error: {why}", file=sys.stderr)
                return EXIT_FAILURE
            time.sleep(POLL_S)
        wall_s = time.monotonic() - t0
        if rc_master != 0:
            last = _last_line(out / "master.stderr")
            print(f"{NAME}: error: teleop-master exited with {rc_master}: {last}", file=sys.stderr)
            return EXIT_FAILURE
        say(f"master done after {wall_s:.1f} s; stopping slave and relay")
    finally:
        stop_all(procs)
        if merge is not None:
            merge.close()
            live.close()
    say("writing report (summary.json, plots)")
    from tools.plots import plot_log  # noqa: PLC0415

    summary, acc = summarize(out, args.pair, wall_s)
    summary["method"] = args.method
    summary["delay"] = args.delay
    if args.change:
        summary["profile_changes"] = changes
    summary = json_safe(summary)
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    plots = out / "plots"
    plots.mkdir(exist_ok=True)
    figures = plot_log(acc, summary, plots)
    print(format_demo_summary(summary, out, figures))
    return 0


def format_demo_summary(summary: dict[str, Any], out: Path, figures: list[Path]) -> str:
    """Human-readable lines: tracking (the teleop-sim keys), relay, loops, files."""
    loops = summary.get("loop_within_tolerance_fraction") or {}

    def pct(v: Any) -> str:
        return f"{100 * v:.2f} %" if isinstance(v, float) else str(v)

    def us(v: Any) -> str:
        return f"{1e6 * v:.0f} us" if isinstance(v, float) else str(v)

    lines = [
        f"{NAME}: {summary.get('method')} under {summary.get('delay')}, logs in {out}",
        format_summary(summary),
        f"{'relay_lateness_p50/p99':24s} {us(summary.get('relay_lateness_p50_s'))} / "
        f"{us(summary.get('relay_lateness_p99_s'))}",
        f"{'loops within +-0.5 ms':24s} master {pct(loops.get('master'))}, "
        f"slave {pct(loops.get('slave'))}",
        f"{'lost_messages':24s} {summary.get('lost_messages')} in transport; never delivered "
        f"(the profile's loss, start and end): {never_delivered(summary)}",
        f"{'summary':24s} {out / 'summary.json'}",
    ]
    if figures:
        lines.append(f"{'plots':24s} {', '.join(str(p) for p in figures)}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``teleop-demo``.

    Returns:
        Exit status: 0 ok, 1 a process failed, 2 bad input.
    """

    def body() -> int:
        args = build_parser().parse_args(sys.argv[1:] if argv is None else argv)
        validate_endpoint(args.listen)
        validate_pair(args.pair)
        load_profiles(args.delay)
        # validate the whole configuration (the press reference needs its object) here
        config = load_config(
            args.config, [*args.set, f"environment.kind={args.environment}"],
            condition=args.condition, robot=args.robot, method=args.method,
            reference=args.reference,
        )  # fmt: skip
        reference_from_config(config, device_robot(config, "master"))
        return run(args)

    return guarded(NAME, body)


if __name__ == "__main__":
    sys.exit(main())
