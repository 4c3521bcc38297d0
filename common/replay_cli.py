"""``teleop-replay``: inspect, report, play back, re-simulate and recover MCAP logs.

Subcommands::

    teleop-replay info FILE...                       per file and merged overview
    teleop-replay report FILE... --out DIR           summary.json + PNG figures
    teleop-replay play FILE... [--rate R ...]        republish on Zenoh with recorded timing
    teleop-replay resim FILE... --method NAME --out DIR   counterfactual re-simulation
    teleop-replay recover FILE -o OUT                rebuild a cut-short file

Exit status: 0 ok, 2 bad input (one line on stderr), 1 other failure. The computations are
in :mod:`common.analysis`; this module reads files, sockets and clocks.
"""

from __future__ import annotations

import argparse
import contextlib
import fnmatch
import heapq
import json
import math
import os
import queue
import re
import struct
import sys
import threading
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from common.cli import ArgumentParser, guarded
from common.cliargs import nonneg_float, positive_float
from common.errors import UserError
from common.logread import Record, decode_record, iter_records, read_metadata
from common.messages import MessageError

PROG = "teleop-replay"
NS_PER_S = 1_000_000_000
_STATE_RE = re.compile(r"^teleop/([^/]+)/(master|slave)/state$")


# --------------------------------------------------------------------------- reading


@dataclass
class LogFile:
    """One input file: path, metadata and the role of the process that wrote it."""

    path: str
    metadata: dict[str, dict[str, str]]
    role: str  # sim, master, slave, relay, unknown
    index: int = 0
    status: Any = None


def _role(meta: dict[str, dict[str, str]]) -> str:
    if meta.get("setup", {}).get("source") == "teleop-sim":
        return "sim"
    role = meta.get("station", {}).get("role")
    if role in ("master", "slave"):
        return role
    if "netem" in meta:
        return "relay"
    return "unknown"


def open_logs(paths: Sequence[str]) -> list[LogFile]:
    """Metadata and role of each file (UserError if one is not MCAP)."""
    if not paths:
        raise UserError("no input file")
    out = []
    for i, p in enumerate(paths):
        if not os.path.isfile(p):
            raise UserError(f"{p}: no such file")
        meta = read_metadata(p)
        out.append(LogFile(p, meta, _role(meta), i))
    return out


_CHUNK_HEAD = struct.Struct("<BQQQQI")  # opcode, length, start, end, uncompressed size, crc
_MESSAGE_HEAD = struct.Struct("<BQHIQQ")  # opcode, length, channel, sequence, log, publish


class _FastStatus:
    """``ReadStatus``-like status of :func:`fast_records`."""

    def __init__(self) -> None:
        self.finalized = True
        self.log_time_ordered = True
        self.complete = False
        self.truncated = False
        self.messages = 0
        self.error: str | None = None


def fast_records(
    path: str, topics: Sequence[str] | None = None
) -> tuple[Iterator[Record], Any] | None:  # noqa: E501
    """Log-time-ordered records of a finalized file whose chunks do not overlap in time.

    ``mcap``'s ``SeekingReader`` orders messages through a heap with a Python ``__lt__``
    (about 50k messages/s here); when chunks are disjoint in time (any single-writer
    ``Recorder`` file) the chunk order plus a stable sort inside each chunk is the same
    order (ties in file order, as the heap does) at about 3x the speed. Returns None when
    that does not apply (cut short, unchunked, overlapping chunks): use ``iter_records``.
    """
    import zstandard  # noqa: PLC0415

    from common.logread import _open, _seeking_reader  # noqa: PLC0415

    f = _open(path)
    try:
        reader = _seeking_reader(f)
        summary = reader.get_summary() if reader is not None else None
    except Exception:
        summary = None
    if summary is None or summary.statistics is None or not summary.chunk_indexes:
        f.close()
        return None
    cis = sorted(summary.chunk_indexes, key=lambda c: (c.message_start_time, c.chunk_start_offset))
    in_chunks = sum(sum(1 for _ in c.message_index_offsets) for c in cis)
    if any(b.message_start_time < a.message_end_time for a, b in zip(cis, cis[1:], strict=False)):
        f.close()
        return None
    if summary.statistics.chunk_count != len(cis) or in_chunks == 0:
        f.close()
        return None
    want = None if topics is None else set(topics)
    chan: dict[int, tuple[str, str]] = {}
    for c in summary.channels.values():
        if want is None or c.topic in want:
            sch = summary.schemas.get(c.schema_id)
            chan[c.id] = (c.topic, sch.name if sch is not None else "")
    status = _FastStatus()
    dctx = zstandard.ZstdDecompressor()

    def gen() -> Iterator[Record]:
        head, mhead = _CHUNK_HEAD, _MESSAGE_HEAD
        try:
            for ci in cis:
                f.seek(ci.chunk_start_offset)
                buf = f.read(ci.chunk_length)
                _, _, _, _, usize, _ = head.unpack_from(buf, 0)
                pos = head.size
                (clen,) = struct.unpack_from("<I", buf, pos)
                comp = buf[pos + 4 : pos + 4 + clen].decode()
                pos += 4 + clen
                (rlen,) = struct.unpack_from("<Q", buf, pos)
                data = buf[pos + 8 : pos + 8 + rlen]
                if comp == "zstd":
                    data = dctx.decompress(data, max_output_size=usize)
                elif comp == "lz4":
                    import lz4.frame  # noqa: PLC0415

                    data = lz4.frame.decompress(data)
                elif comp:
                    raise ValueError(f"unknown compression {comp!r}")
                out = []
                p, end = 0, len(data)
                while p < end:
                    op, length = data[p], int.from_bytes(data[p + 1 : p + 9], "little")
                    if op == 0x05:
                        _, _, cid, _, log_t, pub_t = mhead.unpack_from(data, p)
                        meta = chan.get(cid)
                        if meta is not None:
                            body = data[p + mhead.size : p + 9 + length]
                            out.append(Record(meta[0], log_t, pub_t, body, meta[1]))
                    p += 9 + length
                out.sort(key=lambda r: r.log_time_ns)
                status.messages += len(out)
                yield from out
            status.complete = True
        except Exception as e:  # corrupt chunk: stop as logread does
            status.truncated = True
            status.error = f"{type(e).__name__}: {e}"
        finally:
            f.close()

    return gen(), status


def merged(
    logs: Sequence[LogFile], topics: Sequence[str] | None = None
) -> Iterator[tuple[LogFile, Record]]:  # noqa: E501
    """Records of all files merged by log time (each file tolerant of a torn tail)."""

    def one(lf: LogFile) -> Iterator[tuple[int, int, LogFile, Record]]:
        fast = fast_records(lf.path, topics)
        if fast is not None:
            recs, lf.status = fast
        else:
            recs = iter_records(lf.path, topics)
            lf.status = recs.status
        for r in recs:
            yield r.log_time_ns, lf.index, lf, r

    if len(logs) == 1:
        for _, _, lf, r in one(logs[0]):
            yield lf, r
        return
    for _, _, lf, r in heapq.merge(*(one(lf) for lf in logs), key=lambda e: (e[0], e[1])):
        yield lf, r


def _summary_of(path: str) -> Any:
    """``mcap`` summary of a finalized file, else None."""
    from common.logread import _seeking_reader  # noqa: PLC0415

    with open(path, "rb") as f:
        reader = _seeking_reader(f)
        return reader.get_summary() if reader is not None else None


class Progress:
    """A progress line on stderr for long reads (carriage return on a tty, else every 10 %)."""

    def __init__(self, total: int | None, enabled: bool) -> None:
        self.total = total
        self.enabled = enabled
        self.tty = sys.stderr.isatty()
        self.t0 = time.monotonic()
        self.t_next = self.t0 + 0.5
        self.next_pct = 10
        self.n = 0

    def tick(self, n: int) -> None:
        """Messages read so far."""
        self.n = n
        if not self.enabled:
            return
        now = time.monotonic()
        if self.tty and now >= self.t_next:
            self.t_next = now + 0.5
            self._print(now, "\r")
        elif not self.tty and self.total and 100 * n >= self.next_pct * self.total:
            self.next_pct += 10
            self._print(now, "\n")

    def _print(self, now: float, end: str) -> None:
        rate = self.n / max(now - self.t0, 1e-9)
        if self.total:
            pct = min(100.0, 100.0 * self.n / self.total)
            width = 30
            bar = "#" * int(width * pct / 100)
            text = f"{PROG}: [{bar:<{width}}] {pct:5.1f}% {self.n:,}/{self.total:,} msgs"
        else:
            text = f"{PROG}: {self.n:,} msgs"
        sys.stderr.write(f"{text} {rate / 1e3:.0f}k msg/s{end}")
        sys.stderr.flush()

    def done(self) -> None:
        """End the progress line."""
        if self.enabled and self.tty:
            sys.stderr.write("\n")


def _total_messages(logs: Sequence[LogFile]) -> int | None:
    total = 0
    for lf in logs:
        try:
            s = _summary_of(lf.path)
        except Exception:
            s = None
        if s is None or s.statistics is None:
            return None
        total += s.statistics.message_count
    return total


# --------------------------------------------------------------------------- info


def info(logs: Sequence[LogFile], scan: bool = True) -> dict[str, Any]:
    """Per-file and merged overview (counts, rates, schemas, gaps, config, profiles)."""
    files = []
    merged_topics: dict[str, dict[str, Any]] = {}
    t_min, t_max = None, None
    for lf in logs:
        entry = _file_info(lf, scan)
        files.append(entry)
        for topic, t in entry["topics"].items():
            m = merged_topics.setdefault(
                topic, {"count": 0, "schema": t["schema"], "first_ns": None, "last_ns": None}
            )
            m["count"] += t["count"]
            for key, fn in (("first_ns", min), ("last_ns", max)):
                if t[key] is not None:
                    m[key] = t[key] if m[key] is None else fn(m[key], t[key])
        if entry["start_ns"] is not None:
            t_min = entry["start_ns"] if t_min is None else min(t_min, entry["start_ns"])
            t_max = entry["end_ns"] if t_max is None else max(t_max, entry["end_ns"])
    for m in merged_topics.values():
        span = (m["last_ns"] - m["first_ns"]) / NS_PER_S if m["first_ns"] is not None else 0.0
        m["rate_hz"] = (m["count"] - 1) / span if span > 0 else None
    return {
        "files": files,
        "merged": {
            "files": len(files),
            "start_ns": t_min,
            "end_ns": t_max,
            "duration_s": (t_max - t_min) / NS_PER_S if t_min is not None else 0.0,
            "messages": sum(f["messages"] for f in files),
            "topics": dict(sorted(merged_topics.items())),
        },
    }


def _file_info(lf: LogFile, scan: bool) -> dict[str, Any]:
    summary = None
    with contextlib.suppress(Exception):
        summary = _summary_of(lf.path)
    topics: dict[str, dict[str, Any]] = {}
    status = None
    if scan or summary is None:
        fast = fast_records(lf.path)
        recs, st = fast if fast is not None else (None, None)
        if recs is None:
            recs = iter_records(lf.path)
            st = recs.status
        last: dict[str, int] = {}
        gaps: dict[str, list[tuple[int, int]]] = {}
        for r in recs:
            t = topics.get(r.topic)
            if t is None:
                t = topics[r.topic] = {
                    "count": 0,
                    "schema": r.schema_name,
                    "first_ns": r.log_time_ns,
                    "last_ns": r.log_time_ns,
                }
                gaps[r.topic] = []
            t["count"] += 1
            prev = last.get(r.topic)
            if prev is not None:
                g = r.log_time_ns - prev
                top = gaps[r.topic]
                if len(top) < 5:
                    heapq.heappush(top, (g, prev))
                elif g > top[0][0]:
                    heapq.heapreplace(top, (g, prev))
            last[r.topic] = r.log_time_ns
            t["first_ns"] = min(t["first_ns"], r.log_time_ns)
            t["last_ns"] = max(t["last_ns"], r.log_time_ns)
        status = st
        for name, t in topics.items():
            span = (t["last_ns"] - t["first_ns"]) / NS_PER_S
            t["rate_hz"] = (t["count"] - 1) / span if span > 0 else None
            mean_gap = span / (t["count"] - 1) if t["count"] > 1 else 0.0
            # A gap is an interval of more than 10 mean periods and at least 50 ms.
            thr = max(10 * mean_gap, 0.05)
            t["gaps"] = [
                {"at_ns": at, "length_s": g / NS_PER_S}
                for g, at in sorted(gaps[name], reverse=True)
                if g / NS_PER_S > thr
            ]
    else:
        by_id = {c.id: c for c in summary.channels.values()}
        counts = summary.statistics.channel_message_counts if summary.statistics else {}
        for cid, n in counts.items():
            c = by_id[cid]
            s = summary.schemas.get(c.schema_id)
            topics[c.topic] = {
                "count": n,
                "schema": s.name if s else "",
                "first_ns": None,
                "last_ns": None,
                "rate_hz": None,
            }
    firsts = [t["first_ns"] for t in topics.values() if t["first_ns"] is not None]
    lasts = [t["last_ns"] for t in topics.values() if t["last_ns"] is not None]
    if summary is not None and summary.statistics is not None and not firsts:
        firsts, lasts = (
            [summary.statistics.message_start_time],
            [summary.statistics.message_end_time],
        )
    start = min(firsts) if firsts else None
    end = max(lasts) if lasts else None
    meta = lf.metadata
    config = _json_field(meta, "config", "json")
    profiles = {}
    if "profiles" in meta:
        profiles = {d: json.loads(v) for d, v in meta["profiles"].items()}
    elif "netem" in meta:
        profiles = {d: json.loads(meta["netem"][d]) for d in ("m2s", "s2m") if d in meta["netem"]}
    elif "station" in meta and "delay" in meta["station"]:
        profiles = {"spec": meta["station"]["delay"]}
    entry: dict[str, Any] = {
        "path": lf.path,
        "role": lf.role,
        "finalized": summary is not None,
        "state": "finalized" if summary is not None else "cut short (no summary/footer)",
        "messages": sum(t["count"] for t in topics.values()),
        "start_ns": start,
        "end_ns": end,
        "duration_s": (end - start) / NS_PER_S if start is not None else 0.0,
        "topics": dict(sorted(topics.items())),
        "metadata_records": sorted(meta),
        "config": _config_brief(config),
        "profiles": profiles,
    }
    if summary is not None:
        entry["chunks"] = len(summary.chunk_indexes)
    if status is not None:
        entry["read"] = {
            "complete": status.complete,
            "truncated": status.truncated,
            "error": status.error,
        }
    return entry


def _json_field(meta: dict[str, dict[str, str]], name: str, key: str) -> Any:
    try:
        return json.loads(meta[name][key])
    except (KeyError, ValueError, TypeError):
        return None


def _config_brief(config: Any) -> Any:
    if not isinstance(config, dict):
        return None
    run = config.get("run", {})
    return {
        k: run.get(k)
        for k in ("robot", "method", "reference", "seed", "rate_hz", "duration_s")
        if k in run
    }  # noqa: E501


def format_info(data: dict[str, Any]) -> str:
    """Human-readable text of :func:`info`."""
    lines = []
    for f in data["files"]:
        lines.append(f"{f['path']}: {f['role']}, {f['state']}")
        lines.append(
            f"  {f['messages']:,} messages over {f['duration_s']:.3f} s"
            + (f", {f['chunks']} chunks" if "chunks" in f else "")
        )
        if f.get("read") and f["read"]["truncated"]:
            lines.append(f"  read stopped at torn tail: {f['read']['error']}")
        if f["config"]:
            lines.append("  config: " + ", ".join(f"{k}={v}" for k, v in f["config"].items()))
        for d, p in f["profiles"].items():
            spec = p.get("spec") if isinstance(p, dict) else p
            lines.append(f"  delay {d}: {spec}")
        for name, t in f["topics"].items():
            rate = f"{t['rate_hz']:.1f} Hz" if t.get("rate_hz") else "-"
            lines.append(f"    {name:34s} {t['count']:>10,}  {rate:>10}  {t['schema']}")
            for g in t.get("gaps", []):
                lines.append(f"      gap {g['length_s']:.3f} s at {g['at_ns']} ns")
    m = data["merged"]
    if len(data["files"]) > 1:
        lines.append(f"merged: {m['messages']:,} messages over {m['duration_s']:.3f} s")
        for name, t in m["topics"].items():
            rate = f"{t['rate_hz']:.1f} Hz" if t.get("rate_hz") else "-"
            lines.append(f"    {name:34s} {t['count']:>10,}  {rate:>10}  {t['schema']}")
    return "\n".join(lines)


# --------------------------------------------------------------------------- report


@dataclass
class _Plot:
    """Decimated rows for the figures (at most ``cap``; the stride doubles when full)."""

    cap: int = 20_000
    stride: int = 1
    rows: list[tuple] = field(default_factory=list)
    n: int = 0

    def add(self, row: tuple) -> None:
        if self.n % self.stride == 0:
            self.rows.append(row)
            if len(self.rows) >= self.cap:
                self.rows = self.rows[::2]
                self.stride *= 2
        self.n += 1


def _pair_of(logs: Sequence[LogFile]) -> str | None:
    for lf in logs:
        pair = lf.metadata.get("station", {}).get("pair")
        if pair:
            return pair
    return None


def _config_of(logs: Sequence[LogFile]) -> Any:
    from common.config import from_dict  # noqa: PLC0415

    for lf in logs:
        cfg = _json_field(lf.metadata, "config", "json")
        if isinstance(cfg, dict):
            try:
                return from_dict(cfg)
            except Exception:
                continue
    return None


def collect(
    logs: Sequence[LogFile], *, exact_limit: int | None = None, progress: bool = False
) -> dict[str, Any]:
    """One pass over the merged files: every accumulator the report needs."""
    from common import analysis as an  # noqa: PLC0415
    from common.messages import Command, Feedback, MasterState, RelayRecord, SlaveState

    config = _config_of(logs)
    dt_s = config.run.dt_s if config is not None else 1e-3
    collector = an.TrackingCollector(dt_s, exact_limit=exact_limit or an.EXACT_LIMIT)
    sim = any(lf.role == "sim" for lf in logs)
    rejections = an.SlaveRejections(config) if sim and config is not None else None
    delays = {"m2s": an.DelayAccumulator(), "s2m": an.DelayAccumulator()}
    relay: dict[str, dict[str, Any]] = {}  # created on the first RelayRecord (8 MB each)
    period_ns = round(dt_s * NS_PER_S)
    timing = {"master": an.LoopAccumulator(period_ns), "slave": an.LoopAccumulator(period_ns)}
    plot_m, plot_s = _Plot(), _Plot()
    last_slave: Any = None
    pair = _pair_of(logs)
    bar = Progress(_total_messages(logs), progress)
    n = 0
    undecodable = 0
    other_topics: dict[str, int] = {}
    # Which file's records count for the station-level delays of each direction.
    send_roles = {"m2s": ("master", "sim"), "s2m": ("slave", "sim")}
    recv_roles = {"m2s": ("slave", "sim"), "s2m": ("master", "sim")}
    for lf, r in merged(logs):
        n += 1
        if n & 0xFFF == 0:
            bar.tick(n)
        parts = r.topic.split("/")
        if len(parts) != 4 or parts[0] != "teleop":
            other_topics[r.topic] = other_topics.get(r.topic, 0) + 1
            continue
        if pair is None:
            pair = parts[1]
        if parts[1] != pair:
            other_topics[r.topic] = other_topics.get(r.topic, 0) + 1
            continue
        try:
            msg = decode_record(r.topic, r.data, r.schema_name)
        except MessageError:
            undecodable += 1
            continue
        kind = (parts[2], parts[3])
        role = lf.role
        if isinstance(msg, MasterState):
            collector.master(msg.seq, msg.stamp_ns, msg.q_rad, msg.x_m, msg.p_e_rad)
            timing["master"].add(msg.stamp_ns, msg.loop_late_ns)
            plot_m.add((msg.stamp_ns, *msg.q_rad, *msg.x_m, *msg.q_ref_rad, *msg.x_ref_m))
        elif isinstance(msg, SlaveState):
            collector.slave(msg.stamp_ns, msg.q_rad, msg.x_m, msg.tau_nm, msg.cmd_seq)
            timing["slave"].add(msg.stamp_ns, msg.loop_late_ns)
            plot_s.add((msg.stamp_ns, *msg.q_rad, *msg.x_m))
            last_slave = msg
            if rejections is not None:
                rejections.state(r.log_time_ns, msg.q_rad, msg.dq_rad_s)
        elif isinstance(msg, RelayRecord):
            d = "m2s" if msg.direction == 0 else "s2m"
            if d not in relay:
                relay[d] = {k: an.DelayAccumulator() for k in ("realized", "drawn", "late")}
            relay[d]["realized"]._add(msg.stamp_ns - msg.t_in_ns)
            relay[d]["drawn"]._add(msg.drawn_delay_ns)
            relay[d]["late"]._add(max(msg.lateness_ns, 0))
        elif isinstance(msg, Command | Feedback) and kind[0] in delays:
            d = kind[0]
            if kind[1] == "sent" and role in send_roles[d]:
                delays[d].sent(msg.seq, r.log_time_ns)
            elif kind[1] == "delivered" and role in recv_roles[d]:
                delays[d].delivered(msg.seq, r.log_time_ns)
                if rejections is not None and d == "m2s":
                    rejections.delivered(r.log_time_ns, msg)
    bar.tick(n)
    bar.done()
    return {
        "config": config,
        "pair": pair,
        "collector": collector,
        "rejections": rejections,
        "delays": delays,
        "relay": relay,
        "timing": timing,
        "plot_m": plot_m,
        "plot_s": plot_s,
        "last_slave": last_slave,
        "messages": n,
        "undecodable": undecodable,
        "other_topics": other_topics,
        "sim": sim,
    }


def _profiles_of(logs: Sequence[LogFile]) -> dict[str, Any]:
    for lf in logs:
        meta = lf.metadata
        if "profiles" in meta:
            return {d: json.loads(v) for d, v in meta["profiles"].items()}
        if "netem" in meta:
            return {d: json.loads(meta["netem"][d]) for d in ("m2s", "s2m") if d in meta["netem"]}
    return {}


def sim_diverged(config: Any, n_slave: int, last: Any, last_master: Any) -> bool:
    """Whether a simulator log stopped early (``common.sim`` ``DIVERGED_RAD``)."""
    from common.setup import device_robot, reference_from_config  # noqa: PLC0415
    from common.sim import DIVERGED_RAD  # noqa: PLC0415

    dur = config.run.duration_s
    if dur <= 0.0:
        dur = reference_from_config(config, device_robot(config, "master")).duration_s
    n = int(round(dur / config.run.dt_s))
    if n_slave < n:
        return True
    if last is None or last_master is None:
        return False
    err = abs(last[0] - last_master[0]) + abs(last[1] - last_master[1])
    return not math.isfinite(err) or err > DIVERGED_RAD


def build_summary(logs: Sequence[LogFile], acc: dict[str, Any]) -> dict[str, Any]:
    """``summary.json``: the ``teleop-sim`` keys plus delays, loop timing and read status."""
    from common import analysis as an  # noqa: PLC0415
    from common.channel import format_spec, profile_from_dict  # noqa: PLC0415
    from common.metrics import delay_stats, json_safe  # noqa: PLC0415
    from common.setup import delay_upper_bound_s  # noqa: PLC0415

    config = acc["config"]
    collector: an.TrackingCollector = acc["collector"]
    profiles = _profiles_of(logs)
    finished = True
    if acc["sim"] and config is not None and not collector.streaming:
        a = collector.arrays()
        last_m = a["q_m"][len(a["q_s"]) - 1] if len(a["q_s"]) else None
        last_s = a["q_s"][-1] if len(a["q_s"]) else None
        finished = not sim_diverged(config, len(a["q_s"]), last_s, last_m)
    summary: dict[str, Any] = collector.result(finished)
    wall = None
    for lf in logs:
        w = lf.metadata.get("run", {}).get("wall_s")
        if w is not None:
            wall = float(w)
    summary["wall_s"] = wall  # the simulator's wall clock is not in the log (unless recorded)
    if config is not None:
        summary.update(
            robot=config.run.robot,
            method=config.run.method,
            reference=config.run.reference,
            seed=config.run.seed,
        )
    prof_objs = {}
    for d in ("m2s", "s2m"):
        if d in profiles:
            with contextlib.suppress(Exception):
                prof_objs[d] = profile_from_dict(profiles[d])
        summary[f"delay_{d}"] = format_spec(prof_objs[d]) if d in prof_objs else None
    if acc["sim"]:
        summary["realtime_factor"] = summary["sim_duration_s"] / wall if wall else None
        summary["diverged"] = not finished
        n = len(collector.arrays()["q_m"]) if not collector.streaming else None
        for d in ("m2s", "s2m"):
            if d in prof_objs and n is not None and config is not None:
                drawn = an.redraw_delays(
                    prof_objs[d], config.run.seed, d, n, round(config.run.dt_s * NS_PER_S)
                )
                summary[f"{d}_delay"] = delay_stats(drawn)
        if acc["rejections"] is not None:
            summary["rejected_commands"] = acc["rejections"].result()
    elif acc["last_slave"] is not None:
        summary["slave_rejected_total"] = int(acc["last_slave"].rejected_total)
    realized = {}
    for d in ("m2s", "s2m"):
        entry = acc["delays"][d].stats()
        entry["configured"] = an.profile_moments(profiles.get(d))
        if d in prof_objs:
            entry["configured"]["bound_s"] = delay_upper_bound_s(prof_objs[d])
        realized[d] = entry
    summary["realized_delay"] = realized
    relay = {}
    for d, accs in acc["relay"].items():
        if accs["realized"].count:
            relay[d] = {
                "released": accs["realized"].count,
                "realized": accs["realized"].stats(),
                "drawn": accs["drawn"].stats(),
                "lateness": accs["late"].stats(),
            }
    if relay:
        summary["relay"] = relay
    summary["loop_timing"] = {role: t.stats() for role, t in acc["timing"].items() if t.n}
    for lf in logs:
        t = _json_field(lf.metadata, "timing", "json")
        if t is not None:
            summary[f"{lf.role}_timing"] = t
    summary["log"] = {
        "files": [
            {
                "path": lf.path,
                "role": lf.role,
                "finalized": bool(lf.status.finalized) if lf.status else None,
                "truncated": bool(lf.status.truncated) if lf.status else None,
                "messages": lf.status.messages if lf.status else None,
            }
            for lf in logs
        ],
        "messages": acc["messages"],
        "undecodable": acc["undecodable"],
        "other_topics": acc["other_topics"],
        "pair": acc["pair"],
    }
    return json_safe(summary)


def write_figures(acc: dict[str, Any], summary: dict[str, Any], out: Path) -> list[Path]:
    """Paper figures (paths: Figs. 4-6, 8; joints: Fig. 9) and the delay histogram/CDF."""
    from common.plots import MASTER_COLOR, REFERENCE_COLOR, SLAVE_COLOR, _figure, _note, _save

    title = (
        f"{summary.get('robot')}, {summary.get('method')}, delay "
        f"{summary.get('delay_m2s')} / {summary.get('delay_s2m')}"
    )
    m = np.asarray(acc["plot_m"].rows, dtype=float).reshape(-1, 9)
    s = np.asarray(acc["plot_s"].rows, dtype=float).reshape(-1, 5)
    t0 = m[0, 0] if len(m) else (s[0, 0] if len(s) else 0.0)
    paths = []
    fig = _figure(6.0, 5.5)
    ax = fig.add_subplot()
    if len(m):
        ax.plot(m[:, 7], m[:, 8], ":", color=REFERENCE_COLOR, lw=1.2, label="reference")
        ax.plot(m[:, 3], m[:, 4], "-", color=MASTER_COLOR, lw=1.5, label="master")
    if len(s):
        ax.plot(s[:, 3], s[:, 4], "--", color=SLAVE_COLOR, lw=1.5, label="slave")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.grid(True, alpha=0.3)
    if len(m) or len(s):
        ax.legend(loc="best", fontsize="small")
    else:
        _note(ax, "no master or slave state in the log")
    fig.suptitle(f"Handle path (log)\n{title}", fontsize="medium")
    paths.append(_save(fig, out / "path.png"))

    fig = _figure(8.0, 5.5)
    axes = fig.subplots(2, 1, sharex=True)
    for i, ax in enumerate(axes):
        if len(m):
            tm = (m[:, 0] - t0) / NS_PER_S
            ax.plot(tm, m[:, 5 + i], ":", color=REFERENCE_COLOR, lw=1.2, label="reference")
            ax.plot(tm, m[:, 1 + i], "-", color=MASTER_COLOR, lw=1.5, label="master")
        if len(s):
            ax.plot(
                (s[:, 0] - t0) / NS_PER_S,
                s[:, 1 + i],
                "--",
                color=SLAVE_COLOR,
                lw=1.5,
                label="slave",
            )  # noqa: E501
        ax.set_ylabel(f"q{i + 1} [rad]")
        ax.grid(True, alpha=0.3)
    if len(m) or len(s):
        axes[0].legend(loc="best", fontsize="small")
    axes[-1].set_xlabel("time [s]")
    fig.suptitle(f"Joint angles (log)\n{title}", fontsize="medium")
    paths.append(_save(fig, out / "joints.png"))

    fig = _figure(10.0, 7.0)
    axes = fig.subplots(2, 2)
    for col, (d, color) in enumerate((("m2s", MASTER_COLOR), ("s2m", SLAVE_COLOR))):
        acc_d = acc["delays"][d]
        edges, counts = acc_d.histogram()
        st = summary["realized_delay"][d]
        conf = st.get("configured", {})
        ax_h, ax_c = axes[0][col], axes[1][col]
        if counts.size == 0:
            _note(ax_h, "no delivered message")
            _note(ax_c, "no delivered message")
        else:
            width = edges[1] - edges[0] if len(edges) > 1 else 1e-5
            # rebin to at most 100 bars
            k = max(1, int(math.ceil(len(counts) / 100)))
            pad = (-len(counts)) % k
            c2 = np.concatenate([counts, np.zeros(pad, dtype=counts.dtype)]).reshape(-1, k).sum(1)
            e2 = edges[0] + np.arange(len(c2)) * width * k
            dens = c2 / (c2.sum() * width * k)
            ax_h.bar(
                e2, dens, width=width * k, align="edge", color=color, alpha=0.8, label="realized"
            )  # noqa: E501
            mean_c, std_c = conf.get("mean_s"), conf.get("std_s")
            if mean_c is not None and std_c:
                x = np.linspace(e2[0], e2[-1] + width * k, 200)
                pdf = np.exp(-0.5 * ((x - mean_c) / std_c) ** 2) / (std_c * math.sqrt(2 * math.pi))
                ax_h.plot(x, pdf, "k--", lw=1.0, label="configured N(mean, std)")
            ax_h.legend(loc="best", fontsize="small")
            ax_h.text(
                0.02,
                0.97,
                f"n = {st['count']}, lost = {st['lost']}, reordered = {st['reordered']}\n"
                f"mean = {st['mean_s']:.4f} s, std = {st['std_s']:.4f} s",
                transform=ax_h.transAxes,
                va="top",
                fontsize="small",
            )
            cdf = np.cumsum(counts) / counts.sum()
            ax_c.plot(edges + width, cdf, color=color, lw=1.5, label="realized")
            if mean_c is not None and std_c:
                x = np.linspace(edges[0], edges[-1] + width, 200)
                z = (x - mean_c) / (std_c * math.sqrt(2))
                ax_c.plot(
                    x, 0.5 * (1 + np.vectorize(math.erf)(z)), "k--", lw=1.0, label="configured"
                )  # noqa: E501
            ax_c.legend(loc="best", fontsize="small")
        ax_h.set_title(f"{d}: {conf.get('spec')}", fontsize="small")
        ax_h.set_xlabel("one-way delay [s]")
        ax_h.set_ylabel("density [1/s]")
        ax_c.set_xlabel("one-way delay [s]")
        ax_c.set_ylabel("CDF [-]")
        for ax in (ax_h, ax_c):
            ax.grid(True, alpha=0.3)
    fig.suptitle(f"Realized one-way delays (sent -> delivered, by seq)\n{title}", fontsize="medium")
    paths.append(_save(fig, out / "delays.png"))
    return paths


# --------------------------------------------------------------------------- recover


def recover(src: str, dst: str) -> dict[str, Any]:
    """Rebuild ``src`` (no footer, torn chunk) into a fully indexed ``dst``.

    Keeps every complete chunk and record, skips a corrupt chunk and goes on, stops at
    the truncation (``shared/reference/mcap.md`` section 2).
    """
    from mcap.reader import breakup_chunk  # noqa: PLC0415
    from mcap.records import (  # noqa: PLC0415
        Attachment,
        Channel,
        Chunk,
        Header,
        Message,
        Metadata,
        Schema,
    )
    from mcap.stream_reader import StreamReader  # noqa: PLC0415
    from mcap.writer import CompressionType, Writer  # noqa: PLC0415

    from common.logread import _open  # noqa: PLC0415

    if os.path.abspath(src) == os.path.abspath(dst):
        raise UserError("output must differ from the input")
    f = _open(src)
    out_f = open(dst, "wb")  # noqa: SIM115
    writer = Writer(out_f, compression=CompressionType.ZSTD)
    started = False
    schema_map: dict[int, int] = {}
    channel_map: dict[int, int] = {}
    stats = {
        "messages": 0,
        "chunks": 0,
        "corrupt_chunks": 0,
        "metadata": 0,
        "attachments": 0,
        "orphan_messages": 0,
        "stopped": None,
    }
    last_time = None

    def start(profile: str = "", library: str = "teleop-replay recover") -> None:
        nonlocal started
        if not started:
            writer.start(profile=profile, library=library)
            started = True

    def handle(rec: Any) -> None:
        nonlocal last_time
        if isinstance(rec, Header):
            start(rec.profile, rec.library)
        elif isinstance(rec, Schema):
            start()
            if rec.id not in schema_map:
                schema_map[rec.id] = writer.register_schema(rec.name, rec.encoding, rec.data)
        elif isinstance(rec, Channel):
            start()
            if rec.id not in channel_map:
                sid = schema_map.get(rec.schema_id, 0) if rec.schema_id else 0
                channel_map[rec.id] = writer.register_channel(
                    rec.topic, rec.message_encoding, sid, dict(rec.metadata)
                )
        elif isinstance(rec, Message):
            cid = channel_map.get(rec.channel_id)
            if cid is None:
                stats["orphan_messages"] += 1
                return
            writer.add_message(cid, rec.log_time, rec.data, rec.publish_time, rec.sequence)
            stats["messages"] += 1
            last_time = rec.log_time if last_time is None else max(last_time, rec.log_time)
        elif isinstance(rec, Metadata):
            start()
            writer.add_metadata(rec.name, dict(rec.metadata))
            stats["metadata"] += 1
        elif isinstance(rec, Attachment):
            start()
            writer.add_attachment(rec.create_time, rec.log_time, rec.name, rec.media_type, rec.data)
            stats["attachments"] += 1

    good_end = 0
    try:
        try:
            for rec in StreamReader(f, skip_magic=False, emit_chunks=True).records:
                if isinstance(rec, Chunk):
                    try:
                        inner = breakup_chunk(rec, validate_crc=True)
                    except Exception:
                        stats["corrupt_chunks"] += 1
                        continue
                    stats["chunks"] += 1
                    for r in inner:
                        handle(r)
                else:
                    handle(rec)
                good_end = f.tell()
        except Exception as e:  # truncation or corruption: keep what we have
            stats["stopped"] = f"{type(e).__name__}: {e}"
        start()
        writer.finish()
    finally:
        out_f.close()
        f.close()
    size_in = os.path.getsize(src)
    stats["input_bytes"] = size_in
    # Bytes after the last complete record: the torn chunk (its messages are lost whole).
    stats["unreadable_tail_bytes"] = size_in - good_end if stats["stopped"] else 0
    stats["output_bytes"] = os.path.getsize(dst)
    stats["last_log_time_ns"] = last_time
    return stats


# --------------------------------------------------------------------------- resim


def extract_traces(logs: Sequence[LogFile], pair: str | None = None) -> dict[str, Any]:
    """The per-message delays a recorded run experienced, as simulator delay traces.

    A ``teleop-sim`` log: first delivery minus send time by seq. Station logs (master
    and slave files of one run): :func:`common.analysis.station_delay_trace`.

    Returns:
        ``config``, ``traces`` and ``bounds`` (per direction), ``master_rows`` (seq ->
        q, x, p_est, u) and ``periods``.
    """
    from common import analysis as an  # noqa: PLC0415
    from common.channel import profile_from_dict  # noqa: PLC0415
    from common.messages import Command, Feedback, MasterState, SlaveState
    from common.setup import delay_upper_bound_s  # noqa: PLC0415

    config = _config_of(logs)
    if config is None:
        raise UserError("no teleop configuration in the metadata: cannot rebuild the run")
    dt_ns = round(config.run.dt_s * NS_PER_S)
    profiles = _profiles_of(logs)
    bounds = {}
    for d in ("m2s", "s2m"):
        if d in profiles:
            bounds[d] = delay_upper_bound_s(profile_from_dict(profiles[d]))
    roles = {lf.role for lf in logs}
    sim = "sim" in roles
    if not sim and not {"master", "slave"} <= roles:
        raise UserError("resim needs a teleop-sim log, or the master and slave logs of a run")
    m_rows: dict[int, tuple] = {}
    master_ticks, master_seq = [], []
    slave_ticks, slave_seq = [], []
    sent = {"m2s": [], "s2m": []}
    arrivals = {"m2s": [], "s2m": []}
    for lf, r in merged(logs):
        parts = r.topic.split("/")
        if len(parts) != 4 or parts[0] != "teleop" or (pair and parts[1] != pair):
            continue
        try:
            msg = decode_record(r.topic, r.data, r.schema_name)
        except MessageError:
            continue
        if isinstance(msg, MasterState):
            m_rows[msg.seq] = (*msg.q_rad, *msg.x_m, *msg.p_e_rad, *msg.u_nm)
            master_ticks.append(msg.stamp_ns - msg.loop_late_ns)
            master_seq.append(msg.seq)
        elif isinstance(msg, SlaveState):
            slave_ticks.append(msg.stamp_ns)
            slave_seq.append(msg.seq)
        elif isinstance(msg, Command | Feedback):
            d, kind = parts[2], parts[3]
            want_send = ("master", "sim") if d == "m2s" else ("slave", "sim")
            want_recv = ("slave", "sim") if d == "m2s" else ("master", "sim")
            if kind == "sent" and lf.role in want_send:
                sent[d].append((msg.seq, r.log_time_ns))
            elif kind == "delivered" and lf.role in want_recv:
                arrivals[d].append((msg.seq, r.log_time_ns))
    if not m_rows:
        raise UserError("no master state in the log: cannot re-simulate")
    n = max(m_rows) + 1
    if sim:
        traces = {d: an.sim_delay_trace(sent[d], arrivals[d], n, dt_ns) for d in ("m2s", "s2m")}
    else:
        m0 = min(master_ticks)
        s_t = np.asarray(slave_ticks, dtype=np.int64)
        order = np.argsort(s_t, kind="stable")
        traces = {
            "m2s": an.station_delay_trace(
                sender_ticks_ns=np.asarray([t for _, t in sent["m2s"]], dtype=np.int64),
                sender_seq=np.asarray([s for s, _ in sent["m2s"]], dtype=np.int64),
                receiver_ticks_ns=s_t[order],
                arrivals=arrivals["m2s"],
                master_t0_ns=m0,
                dt_ns=dt_ns,
                n=n,
                receiver_is_master=False,
            ),
            "s2m": an.station_delay_trace(
                sender_ticks_ns=np.asarray([t for _, t in sent["s2m"]], dtype=np.int64),
                sender_seq=np.asarray([s for s, _ in sent["s2m"]], dtype=np.int64),
                receiver_ticks_ns=np.sort(np.asarray(master_ticks, dtype=np.int64)),
                arrivals=arrivals["s2m"],
                master_t0_ns=m0,
                dt_ns=dt_ns,
                n=n,
                receiver_is_master=True,
            ),
        }
    return {
        "config": config,
        "traces": traces,
        "bounds": bounds,
        "master_rows": m_rows,
        "periods": n,
    }


def recorded_profiles(paths: Sequence[str]) -> tuple[Any, Any]:
    """``(m2s, s2m)`` profiles replaying a recorded run message by message.

    For ``teleop-sim --delay recorded:FILE.mcap[,FILE2.mcap...]`` (see the report of
    issue 4 for the two lines in ``common/cli.py``).
    """
    from common import analysis as an  # noqa: PLC0415

    ex = extract_traces(open_logs(list(paths)))
    return tuple(an.trace_profile(ex["traces"][d], ex["bounds"].get(d)) for d in ("m2s", "s2m"))


def resim(
    logs: Sequence[LogFile], method: str | None, out: Path, pair: str | None = None
) -> dict[str, Any]:  # noqa: E501
    """Re-run ``common.sim.run`` on the delays the recorded run experienced."""
    import dataclasses  # noqa: PLC0415

    from common import analysis as an  # noqa: PLC0415
    from common.config import METHODS  # noqa: PLC0415
    from common.sim import run  # noqa: PLC0415
    from common.simlog import summarize  # noqa: PLC0415

    if method is not None and method not in METHODS:
        raise UserError(f"unknown method {method!r} (choose from {', '.join(METHODS)})")
    ex = extract_traces(logs, pair)
    config, traces, bounds = ex["config"], ex["traces"], ex["bounds"]
    m_rows, n = ex["master_rows"], ex["periods"]
    prof = {d: an.trace_profile(traces[d], bounds.get(d)) for d in ("m2s", "s2m")}
    recorded_method = config.run.method
    cfg = config
    run_changes: dict[str, Any] = {"duration_s": n * config.run.dt_s}
    if method is not None:
        run_changes["method"] = method
    cfg = dataclasses.replace(cfg, run=dataclasses.replace(cfg.run, **run_changes))
    result = run(cfg, prof["m2s"], prof["s2m"])
    out.mkdir(parents=True, exist_ok=True)
    summary = summarize(result)
    rec = np.full((n, 8), np.nan)
    for seq, row in m_rows.items():
        rec[seq] = row
    log = result.log
    comparison = an.compare_outputs(
        {"q_m": rec[:, 0:2], "x_m": rec[:, 2:4], "p_est": rec[:, 4:6], "u": rec[:, 6:8]},
        {"q_m": log.q_m, "x_m": log.x_m, "p_est": log.p_est, "u": log.u},
    )
    for d in ("m2s", "s2m"):
        (out / f"trace_{d}.csv").write_text(an.trace_csv(traces[d], bounds.get(d)))
    report = {
        "recorded_method": recorded_method,
        "method": cfg.run.method,
        "source": traces["m2s"].source,
        "periods": n,
        "trace": {
            d: {
                "messages": len(traces[d].delays_ns),
                "never_delivered": traces[d].lost,
                "delivered_late_in_replay": an.lost_replayed_late(
                    traces[d], bounds.get(d, 0.0) or 0.0
                ),
                "bound_s": bounds.get(d),
                "csv": str(out / f"trace_{d}.csv"),
            }
            for d in ("m2s", "s2m")
        },
        "summary": summary,
        "vs_recorded_master": comparison,
    }
    from common.metrics import json_safe  # noqa: PLC0415

    report = json_safe(report)
    (out / "resim.json").write_text(json.dumps(report, indent=2) + "\n")
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    return report


# --------------------------------------------------------------------------- play


def _set_timer_slack() -> bool:
    try:
        from netem.relay import set_timer_slack_ns  # noqa: PLC0415

        return set_timer_slack_ns(1)
    except Exception:
        return False


class Player:
    """Publishes records at their recorded times (a read-ahead thread feeds a bounded queue).

    Timing: the target wall time of a record is ``wall0 + (log_time - t0) / rate``. The
    main thread sleeps (1 ns timer slack) until ``SPIN_S`` before the target, then spins;
    lateness = publish time - target. Pausing shifts ``wall0`` by the paused time.
    """

    SPIN_S = 0.0015
    SWITCH_S = 0.0002

    def __init__(
        self,
        logs: Sequence[LogFile],
        publish: Any,
        *,
        rate: float = 1.0,
        start_offset_s: float = 0.0,
        duration_s: float | None = None,
        include: Sequence[str] = (),
        exclude: Sequence[str] = (),
        remap: dict[str, str] | None = None,
        loop: bool = False,
        paused: bool = False,
        queue_size: int = 10_000,
        clock: Any = time.perf_counter_ns,
    ) -> None:
        self.logs = logs
        self.publish = publish
        self.rate = rate
        self.start_offset_ns = round(start_offset_s * NS_PER_S)
        self.duration_ns = None if duration_s is None else round(duration_s * NS_PER_S)
        self.include = list(include)
        self.exclude = list(exclude)
        self.remap = remap or {}
        self.loop = loop
        self.queue: queue.Queue = queue.Queue(maxsize=queue_size)
        self.stop = threading.Event()
        self.unpaused = threading.Event()
        if not paused:
            self.unpaused.set()
        self.clock = clock
        self.lateness: list[int] = []
        self.published = 0
        self.errors = 0
        self._reader_error: BaseException | None = None

    def _wanted(self, topic: str) -> bool:
        if self.include and not any(fnmatch.fnmatchcase(topic, p) for p in self.include):
            return False
        return not any(fnmatch.fnmatchcase(topic, p) for p in self.exclude)

    def _first_time(self) -> int:
        first = None
        for lf in self.logs:
            for r in iter_records(lf.path):
                first = r.log_time_ns if first is None else min(first, r.log_time_ns)
                break
        return first or 0

    def _reader(self) -> None:
        try:
            t_first = self._first_time()
            t_begin = t_first + self.start_offset_ns
            t_end = None if self.duration_ns is None else t_begin + self.duration_ns
            shift = 0
            while not self.stop.is_set():
                last = t_begin
                for _, r in merged(self.logs):
                    if self.stop.is_set():
                        return
                    t = r.log_time_ns
                    if t < t_begin or not self._wanted(r.topic):
                        continue
                    if t_end is not None and t > t_end:
                        break
                    last = t
                    topic = self.remap.get(r.topic, r.topic)
                    self._put((t - t_begin + shift, topic, r.data))
                if not self.loop:
                    break
                shift += (last - t_begin) + 1
        except BaseException as e:
            self._reader_error = e
        finally:
            self._put(None)

    def _put(self, item: Any) -> None:
        while not self.stop.is_set():
            try:
                self.queue.put(item, timeout=0.1)
                return
            except queue.Full:
                continue

    def pause(self) -> None:
        """Stop publishing until :meth:`resume`."""
        self.unpaused.clear()

    def resume(self) -> None:
        """Continue after :meth:`pause`."""
        self.unpaused.set()

    def toggle(self) -> None:
        """Pause if playing, else resume."""
        if self.unpaused.is_set():
            self.pause()
        else:
            self.resume()

    def run(self) -> dict[str, Any]:
        """Play to the end (or until :attr:`stop`); returns the timing summary."""
        # No SCHED_FIFO: the final spin would starve zenoh's (normal priority) TX threads
        # on a 2-vCPU host (measured p99 27 ms with FIFO 10 against 0.09 ms without).
        slack_ok = _set_timer_slack()
        reader = threading.Thread(target=self._reader, name="replay-reader", daemon=True)
        reader.start()
        # Start with a full read-ahead queue, so the first chunks' decoding is not on the clock.
        t_fill = time.monotonic() + 5.0
        while reader.is_alive() and not self.queue.full() and time.monotonic() < t_fill:
            time.sleep(0.005)
        clock = self.clock
        spin_ns = round(self.SPIN_S * NS_PER_S)
        # The reader thread must not hold the GIL for the default 5 ms at a deadline.
        switch = sys.getswitchinterval()
        sys.setswitchinterval(self.SWITCH_S)
        wall0 = None
        lat = self.lateness
        rate = self.rate
        pause_total = 0
        t_start = clock()
        try:
            while not self.stop.is_set():
                item = self.queue.get()
                if item is None:
                    break
                dt_log, topic, data = item
                if not self.unpaused.is_set():
                    p0 = clock()
                    while not self.unpaused.wait(0.1):
                        if self.stop.is_set():
                            return self._summary(t_start, slack_ok, pause_total)
                    if wall0 is not None:
                        wall0 += clock() - p0
                    pause_total += clock() - p0
                if wall0 is None:
                    wall0 = clock()
                target = wall0 + int(dt_log / rate)
                now = clock()
                if target - now > spin_ns:
                    time.sleep((target - now - spin_ns) / NS_PER_S)
                t_pub = clock()
                while t_pub < target:
                    t_pub = clock()
                try:
                    self.publish(topic, data)
                except Exception:
                    self.errors += 1
                    continue
                lat.append(t_pub - target)
                self.published += 1
        finally:
            sys.setswitchinterval(switch)
            self.stop.set()
            reader.join(timeout=5)
        if self._reader_error is not None and not isinstance(self._reader_error, Exception):
            raise self._reader_error
        if isinstance(self._reader_error, UserError):
            raise self._reader_error
        return self._summary(t_start, slack_ok, pause_total)

    def _summary(self, t_start: int, slack_ok: bool, pause_total: int) -> dict[str, Any]:
        lat = np.asarray(self.lateness, dtype=np.int64)
        out: dict[str, Any] = {
            "published": self.published,
            "publish_errors": self.errors,
            "wall_s": (self.clock() - t_start) / NS_PER_S,
            "paused_s": pause_total / NS_PER_S,
            "rate": self.rate,
            "timer_slack_1ns": slack_ok,
        }
        if lat.size:
            out.update(
                lateness_p50_s=float(np.percentile(lat, 50)) / NS_PER_S,
                lateness_p99_s=float(np.percentile(lat, 99)) / NS_PER_S,
                lateness_max_s=float(lat.max()) / NS_PER_S,
            )
        if self._reader_error is not None:
            out["reader_error"] = f"{type(self._reader_error).__name__}: {self._reader_error}"
        return out


def _zenoh_session(args: argparse.Namespace) -> Any:
    import zenoh  # noqa: PLC0415

    from netem.relay import validate_endpoint, zenoh_config  # noqa: PLC0415

    if args.connect:
        validate_endpoint(args.connect)
    if args.listen:
        validate_endpoint(args.listen)
    mode = args.mode or ("client" if args.connect and not args.listen else "peer")
    conf = zenoh_config(mode, listen=args.listen, connect=args.connect, path=args.zenoh_config)
    if mode == "client" and not args.connect:
        raise UserError("--mode client needs --connect ENDPOINT")
    try:
        return zenoh.open(conf)
    except zenoh.ZError as e:
        raise UserError(f"zenoh: cannot open session: {e}") from None


def _parse_remap(items: Sequence[str]) -> dict[str, str]:
    out = {}
    for item in items:
        old, sep, new = item.partition("=")
        if not sep or not old or not new:
            raise UserError(f"--remap {item!r}: expected OLD=NEW")
        out[old] = new
    return out


def play(args: argparse.Namespace) -> dict[str, Any]:
    """The ``play`` subcommand: open Zenoh, start the control channels, run the player."""
    import zenoh  # noqa: PLC0415

    logs = open_logs(args.files)
    remap = _parse_remap(args.remap)
    session = _zenoh_session(args)
    pubs: dict[str, Any] = {}
    lock = threading.Lock()
    congestion = (
        zenoh.CongestionControl.DROP if args.congestion == "drop" else zenoh.CongestionControl.BLOCK
    )

    def publish(topic: str, data: bytes) -> None:
        pub = pubs.get(topic)
        if pub is None:
            with lock:
                pub = pubs.get(topic) or session.declare_publisher(
                    topic, express=True, congestion_control=congestion
                )
                pubs[topic] = pub
        pub.put(data)

    player = Player(
        logs,
        publish,
        rate=args.rate,
        start_offset_s=args.start_offset,
        duration_s=args.duration,
        include=args.topics,
        exclude=args.exclude_topics,
        remap=remap,
        loop=args.loop,
        paused=args.start_paused,
        queue_size=args.read_ahead,
    )
    # Declare publishers up front: a publisher's first put is slow.
    with contextlib.suppress(Exception):
        for name in info(logs, scan=False)["merged"]["topics"]:
            if player._wanted(name):
                t = remap.get(name, name)
                pubs[t] = session.declare_publisher(t, express=True, congestion_control=congestion)

    def control(sample: Any) -> None:
        cmd = bytes(sample.payload.to_bytes()).decode(errors="replace").strip().lower()
        {"pause": player.pause, "resume": player.resume, "toggle": player.toggle}.get(
            cmd, lambda: None
        )()
        if cmd == "stop":
            player.stop.set()

    sub = session.declare_subscriber(args.control_key, control)
    if args.stdin_control and sys.stdin and sys.stdin.isatty():

        def keys() -> None:
            for line in sys.stdin:
                word = line.strip().lower()
                if word in ("", "p", "pause", "resume", "toggle", " "):
                    player.toggle()
                    state = "playing" if player.unpaused.is_set() else "paused"
                    print(f"{PROG}: {state}", file=sys.stderr)
                elif word in ("q", "quit", "stop"):
                    player.stop.set()
                    return

        threading.Thread(target=keys, daemon=True).start()
    try:
        time.sleep(args.wait_s)
        summary = player.run()
    finally:
        with contextlib.suppress(Exception):
            sub.undeclare()
        for p in pubs.values():
            with contextlib.suppress(Exception):
                p.undeclare()
        session.close()
    return summary


# --------------------------------------------------------------------------- parser


def build_parser() -> ArgumentParser:
    """Parser of ``teleop-replay``."""
    p = ArgumentParser(
        prog=PROG,
        description="Inspect, report, play back, re-simulate and recover teleop MCAP logs.",
    )  # noqa: E501
    sub = p.add_subparsers(dest="command", required=True, parser_class=ArgumentParser)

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

    s = sub.add_parser("resim", help="re-simulate on the recorded delays")
    s.add_argument("files", nargs="+", metavar="FILE")
    s.add_argument("--method", default=None, help="controller (default: the recorded one)")
    s.add_argument("--out", required=True, metavar="DIR")

    s = sub.add_parser("recover", help="rebuild a cut-short file")
    s.add_argument("file", metavar="FILE")
    s.add_argument("-o", "--output", required=True, metavar="OUT")
    return p


def _report(args: argparse.Namespace) -> int:
    logs = open_logs(args.files)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    total = _total_messages(logs)
    enabled = args.progress == "on" or (
        args.progress == "auto" and (total is None or total > 200_000)
    )
    acc = collect(logs, exact_limit=args.exact_limit, progress=enabled)
    summary = build_summary(logs, acc)
    if not args.no_plots:
        summary["figures"] = [str(p) for p in write_figures(acc, summary, out)]
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    print(f"{PROG}: {acc['messages']:,} messages -> {out / 'summary.json'}")
    from common.cli import format_summary  # noqa: PLC0415

    print(format_summary(summary))
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``teleop-replay``."""
    args = build_parser().parse_args(argv)

    def body() -> int:
        if args.command == "info":
            data = info(open_logs(args.files), scan=not args.no_scan)
            print(json.dumps(data, indent=2) if args.json else format_info(data))
            return 0
        if args.command == "report":
            return _report(args)
        if args.command == "play":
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
            rep = resim(open_logs(args.files), args.method, Path(args.out))
            cmp_q = rep["vs_recorded_master"]["q_m"]
            print(
                f"{PROG}: {rep['method']} on the recorded delays ({rep['source']}), "
                f"{rep['periods']} periods; q_m vs recorded: max {cmp_q['max_abs']}, "
                f"bitwise {cmp_q['bitwise_equal']}"
            )
            return 0
        if args.command == "recover":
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

    try:
        return guarded(PROG, body)
    except Exception as e:  # anything else: one line, status 1
        print(f"{PROG}: error: {type(e).__name__}: {e}", file=sys.stderr)
        return 1


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
