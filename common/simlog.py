"""Summary and MCAP export of a simulated run, with the topics of the networked stations.

The simulator writes the same key expressions and schemas as ``teleop-master``,
``teleop-slave`` and ``teleop-netem`` record: commands and feedback as sent (at send time)
and as delivered (at release time), master and slave state every period. Log times are
simulated nanoseconds since the start of the run.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from common.channel import describe, format_spec
from common.config import to_dict
from common.messages import Command, Feedback, MasterState, SlaveState, keys
from common.metrics import delay_stats, json_safe, tracking_metrics
from common.recorder import Recorder
from common.sim import SIM_EPOCH, SimResult

NS_PER_S = 1_000_000_000


def summarize(result: SimResult) -> dict[str, Any]:
    """The ``teleop-sim`` summary: tracking metrics, delays, run description."""
    log = result.log
    summary = tracking_metrics(
        dt_s=log.dt_s,
        q_m=log.q_m,
        x_m=log.x_m,
        p_est=log.p_est,
        q_s=log.q_s,
        x_s=log.x_s,
        tau_s=log.tau_s,
        cmd_seq=log.cmd_seq,
        finished=not log.diverged,
    )
    summary["wall_s"] = result.wall_s
    cfg = result.config
    summary.update(
        robot=cfg.run.robot,
        method=cfg.run.method,
        reference=cfg.run.reference,
        seed=cfg.run.seed,
        delay_m2s=format_spec(result.profiles[0]),
        delay_s2m=format_spec(result.profiles[1]),
        realtime_factor=summary["sim_duration_s"] / result.wall_s if result.wall_s > 0 else None,
        diverged=log.diverged,
        m2s_delay=delay_stats(log.m2s_delay_ns),
        s2m_delay=delay_stats(log.s2m_delay_ns),
        rejected_commands=log.rejected_commands,
    )
    return json_safe(summary)


def metadata(result: SimResult) -> dict[str, dict[str, str]]:
    """MCAP metadata records: resolved configuration, channel profiles, derived setup."""
    return {
        "config": {"json": json.dumps(to_dict(result.config))},
        "profiles": {
            "m2s": json.dumps(describe(result.profiles[0])),
            "s2m": json.dumps(describe(result.profiles[1])),
        },
        "setup": {"json": json.dumps(result.setup), "source": "teleop-sim"},
    }


def _pair(a: np.ndarray, k: int) -> tuple[float, float]:
    return (float(a[k, 0]), float(a[k, 1]))


def write_mcap(result: SimResult, path: str | Path, pair: str = "default") -> int:
    """Write the run as MCAP; returns the number of messages written."""
    log = result.log
    topic = keys(pair)
    dt_ns = round(log.dt_s * NS_PER_S)
    rec = Recorder(path, metadata=metadata(result))
    count = 0
    try:
        ch = {
            "m2s_sent": rec.register(topic.m2s_sent, Command),
            "m2s_delivered": rec.register(topic.m2s_delivered, Command),
            "s2m_sent": rec.register(topic.s2m_sent, Feedback),
            "s2m_delivered": rec.register(topic.s2m_delivered, Feedback),
            "master": rec.register(topic.master_state, MasterState),
            "slave": rec.register(topic.slave_state, SlaveState),
        }
        zero = (0.0, 0.0)
        commands: list[bytes] = []
        feedback: list[bytes] = []
        m2s = log.m2s_delivered
        s2m = log.s2m_delivered
        i_m2s = i_s2m = 0
        write = rec.write
        for k in range(log.n):
            t = k * dt_ns
            # Deliveries released up to now (their bytes were sent earlier).
            while i_m2s < len(m2s) and m2s[i_m2s, 0] <= t and m2s[i_m2s, 1] < len(commands):
                write(ch["m2s_delivered"], int(m2s[i_m2s, 0]), commands[m2s[i_m2s, 1]])
                i_m2s += 1
                count += 1
            while i_s2m < len(s2m) and s2m[i_s2m, 0] <= t and s2m[i_s2m, 1] < len(feedback):
                write(ch["s2m_delivered"], int(s2m[i_s2m, 0]), feedback[s2m[i_s2m, 1]])
                i_s2m += 1
                count += 1
            cmd_seq = int(log.cmd_seq[k])
            fb = Feedback(
                stamp_ns=t,
                epoch=SIM_EPOCH,
                seq=k,
                cmd_seq=cmd_seq,
                cmd_stamp_ns=cmd_seq * dt_ns if cmd_seq >= 0 else 0,
                cmd_epoch=SIM_EPOCH if cmd_seq >= 0 else 0,
                q_rad=_pair(log.q_s, k),
                dq_rad_s=_pair(log.dq_s, k),
                tau_nm=_pair(log.tau_s, k),
                flags=int(log.fb_flags[k]),
            ).encode()
            feedback.append(fb)
            write(ch["s2m_sent"], t, fb)
            cmd = Command(
                stamp_ns=t,
                epoch=SIM_EPOCH,
                seq=k,
                tau_nm=_pair(log.u, k),
                q_ref_rad=_pair(log.cmd_q_ref, k),
                dq_ref_rad_s=zero,
                kp_nm_per_rad=_pair(log.cmd_kp, k),
                kd_nms_per_rad=_pair(log.cmd_kd, k),
                flags=log.cmd_flags,
            ).encode()
            commands.append(cmd)
            write(ch["m2s_sent"], t, cmd)
            write(
                ch["master"],
                t,
                MasterState(
                    stamp_ns=t,
                    seq=k,
                    q_rad=_pair(log.q_m, k),
                    dq_rad_s=_pair(log.dq_m, k),
                    q_ref_rad=_pair(log.q_ref, k),
                    x_m=_pair(log.x_m, k),
                    x_ref_m=_pair(log.x_ref, k),
                    p_e_rad=_pair(log.p_est, k),
                    w_e_rad_s=_pair(log.w_est, k),
                    p_d_rad=_pair(log.p_d, k),
                    u_nm=_pair(log.u, k),
                    tau_dis_hat_nm=_pair(log.tau_dis_m, k),
                    f_operator_n=_pair(log.f_hand, k),
                    loop_late_ns=0,
                    fb_seq=int(log.fb_seq[k]),
                    rtt_ns=(k - cmd_seq) * dt_ns if cmd_seq >= 0 else -1,
                    rejected_total=0,
                ).encode(),
            )
            write(
                ch["slave"],
                t,
                SlaveState(
                    stamp_ns=t,
                    seq=k,
                    q_rad=_pair(log.q_s, k),
                    dq_rad_s=_pair(log.dq_s, k),
                    x_m=_pair(log.x_s, k),
                    tau_nm=_pair(log.tau_s, k),
                    tau_dis_hat_nm=_pair(log.tau_dis_s, k),
                    cmd_seq=cmd_seq,
                    cmd_age_ns=(k - cmd_seq) * dt_ns if cmd_seq >= 0 else -1,
                    loop_late_ns=0,
                    flags=int(log.fb_flags[k]),
                    rejected_total=0,
                ).encode(),
            )
            count += 4
    finally:
        rec.close()
    return count
