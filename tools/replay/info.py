"""``teleop-replay info``: what is in one or more logs (topics, counts, rates, gaps, config)."""

from __future__ import annotations

import contextlib
import heapq
import json
from collections.abc import Sequence
from typing import Any

from plumbing.logread import iter_records
from tools.replay.reading import (
    NS_PER_S,
    LogFile,
    fast_records,
    json_field,
    summary_of,
)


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
        summary = summary_of(lf.path)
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
    config = json_field(meta, "config", "json")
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
