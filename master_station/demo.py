"""``teleop-demo``: relay, slave and master as three processes on loopback, then a summary.

Starts ``teleop-netem``, ``teleop-slave`` and ``teleop-master`` (each in its own session),
waits for the master to finish its reference, stops the relay and the slave with SIGINT
(SIGKILL after a timeout), reads the three MCAP logs and writes ``DIR/summary.json`` with
the ``teleop-sim`` metrics (:func:`common.metrics.tracking_metrics`) plus relay lateness
and per-station loop timing.

Usage::

    teleop-demo --out DIR [--duration-s S] [--delay SPEC] [--method NAME]
                [--listen tcp/127.0.0.1:7447] [--set k=v ...]
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from common.channel import DEFAULT_SPEC, parse_profile_argument
from common.cliargs import UserErrorParser, nonneg_float
from common.config import METHODS, REFERENCES, resolve
from common.errors import UserError
from common.logread import decode_record, iter_records
from common.messages import MessageError, keys, validate_pair
from common.metrics import json_safe, tracking_metrics
from netem.relay import DEFAULT_LISTEN, validate_endpoint
from slave_station.runtime import TOLERANCE_NS

NAME = "teleop-demo"
STOP_TIMEOUT_S = 10.0


def build_parser() -> argparse.ArgumentParser:
    """Parser of ``teleop-demo``."""
    p = UserErrorParser(prog=NAME, description="Relay, slave and master on loopback, one run.")
    p.add_argument("--out", required=True, help="run folder (logs, summary.json)")
    p.add_argument("--duration-s", type=nonneg_float, help="run length [s] (default reference)")
    p.add_argument("--delay", default=DEFAULT_SPEC, help="profile SPEC or FILE.toml")
    p.add_argument("--method", choices=METHODS, default="smo")
    p.add_argument("--reference", choices=REFERENCES, default="five")
    p.add_argument("--robot", choices=("pantograph", "scara"), default="pantograph")
    p.add_argument("--listen", default=DEFAULT_LISTEN, help="relay endpoint")
    p.add_argument("--pair", default="default")
    p.add_argument("--seed", type=int, default=0, help="relay seed")
    p.add_argument("--set", action="append", default=[], help="config override for both stations")
    p.add_argument("--config", help="TOML config for both stations")
    p.add_argument(
        "--rt-priority",
        type=int,
        default=10,
        help="SCHED_FIFO priority of the station loops and the relay release thread; falls "
        "back to normal scheduling without CAP_SYS_NICE; 0 = off (default %(default)s)",
    )
    p.add_argument("--timeout-s", type=nonneg_float, default=120.0, help="master time limit")
    return p


def _start(cmd: list[str], out: Path, name: str) -> subprocess.Popen:
    f_out = open(out / f"{name}.stdout", "w")  # noqa: SIM115 (closed with the process)
    f_err = open(out / f"{name}.stderr", "w")  # noqa: SIM115
    return subprocess.Popen(cmd, stdout=f_out, stderr=f_err, start_new_session=True)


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


def _records(path: Path, topic: str) -> list[Any]:
    return [decode_record(r.topic, r.data, r.schema_name) for r in iter_records(path, [topic])]


def _loop_fraction(stamps: np.ndarray, period_ns: int) -> float:
    if len(stamps) < 2:
        return float("nan")
    e = np.diff(stamps) - period_ns
    return float(np.mean(np.abs(e) <= TOLERANCE_NS))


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


def summarize(out: Path, pair: str, dt_s: float, wall_s: float) -> dict[str, Any]:
    """Metrics of one run from the three logs in ``out``."""
    k = keys(pair)
    period_ns = round(dt_s * 1e9)
    ms = _records(out / "master.mcap", k.master_state)
    ss = _records(out / "slave.mcap", k.slave_state)
    if not ms or not ss:
        raise RuntimeError("no master or slave state recorded")
    n = max(m.seq for m in ms) + 1
    q_m = np.full((n, 2), np.nan)
    x_m = np.full((n, 2), np.nan)
    p_est = np.full((n, 2), np.nan)
    for m in ms:
        q_m[m.seq], x_m[m.seq], p_est[m.seq] = m.q_rad, m.x_m, m.p_e_rad
    t_first, t_last = ms[0].stamp_ns, ms[-1].stamp_ns
    # slave periods on the master's time axis (one host: one monotonic clock)
    win = [s for s in ss if t_first <= s.stamp_ns <= t_last]
    q_s = np.array([s.q_rad for s in win]).reshape(-1, 2)
    x_s = np.array([s.x_m for s in win]).reshape(-1, 2)
    tau_s = np.array([s.tau_nm for s in win]).reshape(-1, 2)
    cmd_seq = np.array([s.cmd_seq for s in win], dtype=np.int64)
    summary = tracking_metrics(
        dt_s=dt_s,
        q_m=q_m,
        x_m=x_m,
        p_est=p_est,
        q_s=q_s,
        x_s=x_s,
        tau_s=tau_s,
        cmd_seq=cmd_seq,
    )
    summary["wall_s"] = wall_s
    lateness = []
    relay: dict[str, Any] = {}
    for direction, topic in (("m2s", k.relay_m2s), ("s2m", k.relay_s2m)):
        recs = _records(out / "relay.mcap", topic)
        lat = np.array([r.lateness_ns for r in recs], dtype=np.int64)
        realized = np.array([r.stamp_ns - r.t_in_ns for r in recs], dtype=np.int64) / 1e9
        lateness.append(lat)
        relay[direction] = {
            "released": len(recs),
            "delay_mean_s": float(realized.mean()) if len(recs) else None,
            "delay_std_s": float(realized.std()) if len(recs) else None,
        }
    lat = np.concatenate(lateness) / 1e9
    summary["relay_lateness_p50_s"] = float(np.percentile(lat, 50)) if lat.size else None
    summary["relay_lateness_p99_s"] = float(np.percentile(lat, 99)) if lat.size else None
    summary["relay"] = relay
    m_frac = _loop_fraction(np.array([m.stamp_ns for m in ms]), period_ns)
    s_frac = _loop_fraction(np.array([s.stamp_ns for s in ss]), period_ns)
    summary["loop_within_tolerance_fraction"] = {"master": m_frac, "slave": s_frac}
    summary["master_loop_within_tolerance_fraction"] = m_frac
    summary["slave_loop_within_tolerance_fraction"] = s_frac
    for role in ("master", "slave"):
        with contextlib.suppress(Exception):
            from common.logread import read_metadata  # noqa: PLC0415

            meta = read_metadata(out / f"{role}.mcap")
            if "timing" in meta:
                summary[f"{role}_timing"] = json.loads(meta["timing"]["json"])
    summary["slave_rejected_total"] = int(ss[-1].rejected_total)
    summary["messages"] = message_accounting(out, pair)
    summary["lost_messages"] = summary["messages"]["lost_total"]
    return summary


def run(args: argparse.Namespace) -> int:
    """Start the three processes, wait for the master, stop the others, summarize."""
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
        # BLOCK as the stations: DROP lost a few releases under CPU load (zenoh.md Sec. 5.2);
        # both consumers are this demo's own stations, so a stuck one is not a concern here.
        "--congestion",
        "block",
    ]
    common = ["--connect", args.listen, "--pair", args.pair, "--robot", args.robot]
    for s in args.set:
        common += ["--set", s]
    if args.rt_priority > 0:
        common += ["--rt-priority", str(args.rt_priority)]
        relay_cmd += ["--rt-priority", str(args.rt_priority)]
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
        "--reference",
        args.reference,
        "--delay",
        args.delay,
        "--wait-for-slave-s",
        "30",
    ]
    if args.duration_s is not None:
        master_cmd += ["--duration-s", str(args.duration_s)]
    procs: dict[str, subprocess.Popen] = {}
    t0 = time.monotonic()
    rc = 0
    try:
        procs["relay"] = _start(relay_cmd, out, "relay")
        procs["slave"] = _start(slave_cmd, out, "slave")
        procs["master"] = _start(master_cmd, out, "master")
        try:
            rc_master = procs["master"].wait(timeout=args.timeout_s)
        except subprocess.TimeoutExpired:
            print(f"error: master did not finish within {args.timeout_s} s", file=sys.stderr)
            rc_master = stop_process(procs["master"])
            rc = 1
        wall_s = time.monotonic() - t0
        if rc_master != 0:
            print(f"error: teleop-master exited with {rc_master}", file=sys.stderr)
            rc = 1
    finally:
        for name in ("master", "slave", "relay"):
            if name in procs:
                stop_process(procs[name])
    if rc:
        return rc
    config = resolve(args.config, args.set)
    summary = summarize(out, args.pair, config.run.dt_s, wall_s)
    summary["method"] = args.method
    summary["delay"] = args.delay
    summary = json_safe(summary)
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    figures = write_plots(out)
    print(format_demo_summary(summary, out, figures))
    return 0


def write_plots(out: Path) -> list[Path]:
    """The paper's figures from the three logs (``teleop-replay report``'s figures)."""
    from common.replay_cli import build_summary as report_summary  # noqa: PLC0415
    from common.replay_cli import collect, open_logs, write_figures  # noqa: PLC0415

    logs = open_logs([str(out / f"{name}.mcap") for name in ("master", "slave", "relay")])
    acc = collect(logs, progress=False)
    plots = out / "plots"
    plots.mkdir(exist_ok=True)
    return write_figures(acc, report_summary(logs, acc), plots)


def format_demo_summary(summary: dict[str, Any], out: Path, figures: list[Path]) -> str:
    """Human-readable lines: tracking (the teleop-sim keys), relay, loops, files."""
    from common.cli import format_summary  # noqa: PLC0415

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
        f"{'lost_messages':24s} {summary.get('lost_messages')}",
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
    try:
        args = build_parser().parse_args(sys.argv[1:] if argv is None else argv)
        validate_endpoint(args.listen)
        validate_pair(args.pair)
        parse_profile_argument(args.delay)
        resolve(args.config, args.set)
        return run(args)
    except UserError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
