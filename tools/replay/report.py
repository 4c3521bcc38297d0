"""``teleop-replay report``: the ``teleop-sim`` summary and figures, from any teleop logs.

One pass over the merged files (:func:`collect`) feeds the accumulators of
:mod:`common.analysis`; :func:`build_summary` turns them into ``summary.json``. On a
``teleop-sim`` log the tracking metrics are bit for bit the simulator's (same arrays, same
:func:`common.metrics.tracking_metrics`), and what only the simulator knew (whether it
stopped early, the delays it drew) is read from its ``sim_result`` record
(:func:`common.summary.simulator_facts`), not recomputed; on a networked run they are the
demo's, plus the realized delays per direction, relay timing and loop timing.
"""

from __future__ import annotations

import contextlib
import sys
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from tqdm import tqdm

from common import analysis as an
from common.channel.models import Scenario, delay_upper_bound_s
from common.channel.spec import format_spec, profile_from_dict
from common.messages import (
    DIRECTION_M2S,
    Command,
    Feedback,
    MasterState,
    MessageError,
    PlayoutState,
    RelayRecord,
    SlaveState,
)
from common.metrics import (
    force_metrics,
    json_safe,
    playout_summary,
)
from common.station.build import device_robot, reference_from_config
from common.summary import (
    SIM_FACTS_RECORD,
    assemble,
    hold_start_s,
    master_penetration_m,
    run_identity,
)
from plumbing.logread import decode_record
from tools.replay.reading import (
    NS_PER_S,
    LogFile,
    config_of,
    json_field,
    merged,
    pair_of,
    profiles_of,
    total_messages,
)

PROG = "teleop-replay"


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


def collect(
    logs: Sequence[LogFile], *, exact_limit: int | None = None, progress: bool = False
) -> dict[str, Any]:
    """One pass over the merged files: every accumulator the report needs."""
    config = config_of(logs)
    dt_s = config.run.dt_s if config is not None else 1e-3
    collector = an.TrackingCollector(dt_s, exact_limit=exact_limit or an.EXACT_LIMIT)
    if config is not None:
        collector.gap_threshold_ns = round(config.receiver.reanchor_gap_s * NS_PER_S)
    sim = any(lf.role == "sim" for lf in logs)
    delays = {"m2s": an.DelayAccumulator(), "s2m": an.DelayAccumulator()}
    relay: dict[str, dict[str, Any]] = {}  # created on the first RelayRecord (8 MB each)
    phases = {"m2s": an.PhaseSplit(), "s2m": an.PhaseSplit()}
    # A simulator log has no phase records: its scenarios start with its first message.
    sim_scenarios = _scenarios(logs) if any(lf.role == "sim" for lf in logs) else {}
    period_ns = round(dt_s * NS_PER_S)
    timing = {"master": an.LoopAccumulator(period_ns), "slave": an.LoopAccumulator(period_ns)}
    plot_m, plot_s = _Plot(), _Plot()
    plot_playout = {"m2s": _Plot(), "s2m": _Plot()}
    # force reflection: the master's displayed force and energy by seq, the slave's rows
    force_m: dict[int, tuple] = {}
    force_s: list[tuple] = []
    last_playout: dict[str, Any] = {"m2s": None, "s2m": None}
    last_slave: Any = None
    pair = pair_of(logs)
    bar = tqdm(
        total=total_messages(logs),
        disable=not progress,
        unit="msg",
        unit_scale=True,
        file=sys.stderr,
        desc=PROG,
    )
    n = 0
    undecodable = 0
    other_topics: dict[str, int] = {}
    # Which file's records count for the station-level delays of each direction.
    send_roles = {"m2s": ("master", "sim"), "s2m": ("slave", "sim")}
    recv_roles = {"m2s": ("slave", "sim"), "s2m": ("master", "sim")}
    for lf, r in merged(logs):
        n += 1
        if n & 0xFFF == 0:
            bar.update(0x1000)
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
        if kind == ("relay", "phase") and isinstance(msg, dict):
            with contextlib.suppress(KeyError, TypeError):
                d = msg["direction"]
                phases[d].phase(r.log_time_ns, int(msg["phase"]), float(msg["at_s"]), msg["spec"])
            continue
        if role == "sim" and kind[1] == "sent" and kind[0] in sim_scenarios:
            for i, p in enumerate(sim_scenarios.pop(kind[0]).phases):
                t_start = r.log_time_ns + round(p.at_s * NS_PER_S)
                phases[kind[0]].phase(t_start, i, p.at_s, format_spec(p.profile))
        if isinstance(msg, MasterState):
            collector.master(msg.seq, msg.stamp_ns, msg.q_rad, msg.x_m, msg.p_e_rad)
            force_m[msg.seq] = (*msg.f_display_n, msg.passivity_j, msg.fb_seq, *msg.x_m)
            timing["master"].add(msg.stamp_ns, msg.loop_late_ns)
            plot_m.add(
                (msg.stamp_ns, *msg.q_rad, *msg.x_m, *msg.q_ref_rad, *msg.x_ref_m,
                 *msg.f_display_n, msg.passivity_j)
            )  # fmt: skip
        elif isinstance(msg, SlaveState):
            collector.slave(msg.stamp_ns, msg.q_rad, msg.x_m, msg.tau_nm, msg.cmd_pos)
            force_s.append(
                (*msg.f_contact_n, *msg.f_ext_hat_n, msg.penetration_m, msg.cmd_pos,
                 msg.passivity_j, msg.seq)
            )  # fmt: skip
            timing["slave"].add(msg.stamp_ns, msg.loop_late_ns)
            plot_s.add(
                (msg.stamp_ns, *msg.q_rad, *msg.x_m, *msg.f_contact_n, *msg.f_ext_hat_n,
                 msg.penetration_m, msg.passivity_j)
            )  # fmt: skip
            last_slave = msg
        elif isinstance(msg, PlayoutState):
            d = "m2s" if msg.direction == DIRECTION_M2S else "s2m"
            last_playout[d] = msg
            collector.playout(d, msg.stamp_ns, msg.gap_ns)
            plot_playout[d].add((msg.stamp_ns, msg.offset_ns, msg.target_ns))
        elif isinstance(msg, RelayRecord):
            d = "m2s" if msg.direction == 0 else "s2m"
            if d not in relay:
                relay[d] = {k: an.DelayAccumulator() for k in ("realized", "drawn", "late")}
            relay[d]["realized"]._add(msg.stamp_ns - msg.t_in_ns)
            relay[d]["drawn"]._add(msg.drawn_delay_ns)
            relay[d]["late"]._add(max(msg.lateness_ns, 0))
            phases[d].add(msg.t_in_ns, msg.stamp_ns - msg.t_in_ns, msg.drawn_delay_ns)
        elif isinstance(msg, Command | Feedback) and kind[0] in delays:
            d = kind[0]
            if kind[1] == "sent" and role in send_roles[d]:
                delays[d].sent(msg.seq, r.log_time_ns)
            elif kind[1] == "delivered" and role in recv_roles[d]:
                delays[d].delivered(msg.seq, r.log_time_ns)
    bar.update(n & 0xFFF)
    bar.close()
    return {
        "config": config,
        "pair": pair,
        "collector": collector,
        "delays": delays,
        "relay": relay,
        "phases": phases,
        "timing": timing,
        "plot_m": plot_m,
        "plot_s": plot_s,
        "plot_playout": plot_playout,
        "force_m": force_m,
        "force_s": force_s,
        "last_playout": last_playout,
        "last_slave": last_slave,
        "messages": n,
        "undecodable": undecodable,
        "other_topics": other_topics,
        "sim": sim,
    }


def _scenarios(logs: Sequence[LogFile]) -> dict[str, Scenario]:
    """The directions whose configured profile is a scenario."""
    out = {}
    for d, desc in profiles_of(logs).items():
        with contextlib.suppress(Exception):
            prof = profile_from_dict(desc)
            if isinstance(prof, Scenario):
                out[d] = prof
    return out


def log_force_metrics(config: Any, reference: Any, force_m: dict, force_s: list) -> dict[str, Any]:
    """The contact metrics (``common.metrics.force_metrics``) of a log's state records."""
    n = max(force_m) + 1 if force_m else 0
    m = np.full((n, 6), np.nan)
    for seq, row in force_m.items():
        m[seq] = row
    m_x = m[:, 4:6]
    sl = np.asarray(force_s, dtype=float).reshape(-1, 8)
    # the row of the slave period whose feedback the master displayed, by master seq
    seqs = sl[:, 7]
    fb_seq = np.where(np.isfinite(m[:, 3]), m[:, 3], -1.0)
    row = np.minimum(np.searchsorted(seqs, fb_seq), max(len(seqs) - 1, 0))
    found = (fb_seq >= 0) & (len(seqs) > 0)
    if len(seqs):
        found &= seqs[row] == fb_seq
    fb = np.where(found, row, -1)
    return force_metrics(
        dt_s=config.run.dt_s, method=config.run.method, f_display=m[:, 0:2],
        f_contact=sl[:, 0:2], f_hat=sl[:, 2:4], penetration=sl[:, 4], cmd_pos=sl[:, 5],
        hold_window_s=reference.hold_window_s, passivity_m=m[:, 2], passivity_s=sl[:, 6],
        fb_seq=fb, master_penetration=master_penetration_m(config, m_x),
    )  # fmt: skip


def network_delays(
    facts: dict[str, Any], realized: dict[str, dict[str, Any]]
) -> dict[str, float | None]:
    """The network's median one-way delay by direction. [s]

    A simulator log: the median of the delays the simulator drew (its ``sim_result``
    record), as ``teleop-sim`` reports it; a stations' log: the median of the realized
    delays, from each message's send stamp to its arrival at the other station.
    """
    out: dict[str, float | None] = {}
    for d in ("m2s", "s2m"):
        drawn = facts.get(f"{d}_delay")
        if isinstance(drawn, dict):
            out[d] = drawn.get("p50_s")
        else:
            out[d] = realized[d].get("percentiles_s", {}).get("p50")
    return out


def build_summary(logs: Sequence[LogFile], acc: dict[str, Any]) -> dict[str, Any]:
    """``summary.json``: the ``teleop-sim`` keys plus delays, loop timing and read status."""
    config = acc["config"]
    collector: an.TrackingCollector = acc["collector"]
    profiles = profiles_of(logs)
    prof_objs = {}
    for d in ("m2s", "s2m"):
        if d in profiles:
            with contextlib.suppress(Exception):
                prof_objs[d] = profile_from_dict(profiles[d])
    # what only the simulator knew, recorded in its log (none: not a teleop-sim log, or one
    # cut off before its end)
    facts: dict = {}
    for lf in logs:
        found = json_field(lf.metadata, SIM_FACTS_RECORD, "json")
        facts = found if isinstance(found, dict) else facts
    finished = facts.get("diverged") is not True
    period_s = config.run.dt_s if config is not None else 1e-3
    last = acc["last_playout"]
    playout = (playout_summary(last["m2s"], period_s), playout_summary(last["s2m"], period_s))
    reference = None
    if config is not None:
        reference = reference_from_config(config, device_robot(config, "master"))
    force = None
    if reference is not None and acc["force_s"]:
        force = log_force_metrics(config, reference, acc["force_m"], acc["force_s"])
    realized = {d: acc["delays"][d].stats() for d in ("m2s", "s2m")}
    network = network_delays(facts, realized)
    hold = hold_start_s(reference) if reference is not None else None
    tracking = collector.result(
        finished, hold_start_s=hold, network_delay_s=network["m2s"],
        resolution_rad=(
            config.sensors.step_rad(config.run.robot) if config is not None else 0.0
        ),
        noisy=config.sensors.noisy(config.run.robot) if config is not None else False,
    )  # fmt: skip
    summary = assemble(
        tracking, playout=playout, force=force, config=config, finished=finished,
        network_delay_s=network,
    )  # fmt: skip
    wall = None
    for lf in logs:
        w = lf.metadata.get("run", {}).get("wall_s")
        if w is not None:
            wall = float(w)
    summary["wall_s"] = wall  # the simulator's wall clock is not in the log (unless recorded)
    specs = {d: format_spec(p) for d, p in prof_objs.items()}
    if config is not None:
        summary.update(run_identity(config, specs))
    else:
        summary.update(delay_m2s=specs.get("m2s"), delay_s2m=specs.get("s2m"))
    if acc["sim"]:
        summary["realtime_factor"] = summary["sim_duration_s"] / wall if wall else None
        summary["diverged"] = facts.get("diverged")
        for d in ("m2s", "s2m"):
            if f"{d}_delay" in facts:
                summary[f"{d}_delay"] = facts[f"{d}_delay"]
        if acc["last_slave"] is not None:
            summary["rejected_commands"] = int(acc["last_slave"].rejected_total)
    elif acc["last_slave"] is not None:
        summary["slave_rejected_total"] = int(acc["last_slave"].rejected_total)
    for d in ("m2s", "s2m"):
        entry = realized[d]
        entry["configured"] = an.profile_moments(profiles.get(d))
        if d in prof_objs:
            entry["configured"]["bound_s"] = delay_upper_bound_s(prof_objs[d])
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
            split = acc["phases"][d].stats()
            if split:
                relay[d]["phases"] = split
    if relay:
        summary["relay"] = relay
    summary["loop_timing"] = {role: t.stats() for role, t in acc["timing"].items() if t.n}
    for lf in logs:
        t = json_field(lf.metadata, "timing", "json")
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
