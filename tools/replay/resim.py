"""``teleop-replay resim``: re-simulate a recorded run on the delays it experienced.

The per-message delays of a ``teleop-sim`` log, or of the master and slave logs of a
networked run, become a :class:`common.channel.models.ReplayDelay` profile; the
deterministic simulator runs on it, with the recorded method (it reproduces the recorded
master) or another one (what that method would have done on the same network).
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from common import analysis as an
from common.channel.models import delay_upper_bound_s
from common.channel.spec import profile_from_dict
from common.control.methods import method as method_record
from common.errors import UserError
from common.messages import Command, Feedback, MasterState, MessageError, SlaveState
from common.metrics import json_safe
from common.sim import run
from common.summary import summarize
from plumbing.logread import decode_record
from tools.replay.reading import NS_PER_S, LogFile, config_of, merged, open_logs, profiles_of


def extract_traces(logs: Sequence[LogFile], pair: str | None = None) -> dict[str, Any]:
    """The per-message delays a recorded run experienced, as simulator delay traces.

    A ``teleop-sim`` log: first delivery minus send time by seq. Station logs (master
    and slave files of one run): :func:`common.analysis.station_delay_trace`.

    Returns:
        ``config``, ``traces`` and ``bounds`` (per direction), ``master_rows`` (seq ->
        q, x, p_est, u) and ``periods``.
    """
    config = config_of(logs)
    if config is None:
        raise UserError("no teleop configuration in the metadata: cannot rebuild the run")
    dt_ns = round(config.run.dt_s * NS_PER_S)
    profiles = profiles_of(logs)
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
    sent_bytes: dict[str, dict[int, bytes]] = {"m2s": {}, "s2m": {}}
    delivered: dict[str, list] = {"m2s": [], "s2m": []}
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
                sent_bytes[d][msg.seq] = bytes(r.data)
            elif kind == "delivered" and lf.role in want_recv:
                delivered[d].append((msg.seq, r.log_time_ns, bytes(r.data)))
    if not m_rows:
        raise UserError("no master state in the log: cannot re-simulate")
    # A delivery counts when it is the message that was sent with its seq, byte for byte:
    # whatever else arrived on the key (another publisher, a forgery reusing a seq) is not
    # the run's traffic and must not shorten its delays.
    arrivals = {
        d: [(seq, t) for seq, t, data in delivered[d] if sent_bytes[d].get(seq) == data]
        for d in ("m2s", "s2m")
    }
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

    For ``teleop-sim --delay recorded:FILE.mcap[,FILE2.mcap...]``.
    """
    ex = extract_traces(open_logs(list(paths)))
    return tuple(an.trace_profile(ex["traces"][d], ex["bounds"].get(d)) for d in ("m2s", "s2m"))


def resim(
    logs: Sequence[LogFile], method: str | None, out: Path, pair: str | None = None
) -> dict[str, Any]:  # noqa: E501
    """Re-run ``common.sim.run`` on the delays the recorded run experienced."""
    if method is not None:
        method_record(method)  # a registered name (UserError otherwise)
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
    m = result.log.master
    comparison = an.compare_outputs(
        {"q_m": rec[:, 0:2], "x_m": rec[:, 2:4], "p_est": rec[:, 4:6], "u": rec[:, 6:8]},
        {"q_m": m.q_rad, "x_m": m.x_m, "p_est": m.p_e_rad, "u": m.u_nm},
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
    report = json_safe(report)
    (out / "resim.json").write_text(json.dumps(report, indent=2) + "\n")
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    return report
