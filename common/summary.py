"""The ``teleop-sim`` summary of a run: tracking metrics, realized delays, the run's identity.

Pure: a :class:`common.sim.SimResult` in, a JSON-able dict out. ``teleop-replay report``
computes the same tracking metrics from a log (:mod:`common.analysis`) with the same
function, :func:`common.metrics.tracking_metrics`. What only the simulator knows of a run
(:func:`simulator_facts`: whether it stopped early, the delays it drew for every message,
lost or still in flight included) ``teleop-sim --mcap`` writes into its log, and the report
reads it from there.
"""

from __future__ import annotations

from typing import Any

from common.channel.spec import format_spec
from common.metrics import (
    contact_stable,
    delay_stats,
    force_metrics,
    json_safe,
    playout_keys,
    playout_summary,
    tracking_metrics,
)
from common.sim import SimResult

#: Name of the metadata record holding :func:`simulator_facts` in a ``teleop-sim`` log.
SIM_FACTS_RECORD = "sim_result"


def simulator_facts(result: SimResult) -> dict[str, Any]:
    """What only the simulator knows of a run (deterministic: no wall clock).

    ``diverged``: it stopped early (``common.sim`` ``DIVERGED_RAD`` or a singular linkage);
    ``m2s_delay`` and ``s2m_delay``: the statistics of the delay it drew per message.
    """
    log = result.log
    return json_safe(
        {
            "diverged": log.diverged,
            "m2s_delay": delay_stats(log.m2s_delay_ns),
            "s2m_delay": delay_stats(log.s2m_delay_ns),
        }
    )


def summarize(result: SimResult) -> dict[str, Any]:
    """The ``teleop-sim`` summary: tracking metrics, delays, run description."""
    log = result.log
    m, s = log.master, log.slave
    summary = tracking_metrics(
        dt_s=log.dt_s,
        q_m=m.q_rad,
        x_m=m.x_m,
        p_est=m.p_e_rad,
        q_s=s.q_rad,
        x_s=s.x_m,
        tau_s=s.tau_nm,
        cmd_pos=s.cmd_pos,
        finished=not log.diverged,
        gap_m2s_ns=s.playout_gap_ns,
        gap_s2m_ns=m.playout_gap_ns,
        gap_threshold_ns=round(result.config.receiver.reanchor_gap_s * 1e9),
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
        **simulator_facts(result),
        rejected_commands=log.rejected_commands,
    )
    summary.update(
        playout_keys(
            playout_summary(log.m2s_playout, log.dt_s), playout_summary(log.s2m_playout, log.dt_s)
        )
    )
    force = force_metrics(
        dt_s=log.dt_s,
        method=cfg.run.method,
        f_display=m.f_display_n,
        f_contact=s.f_contact_n,
        f_hat=s.f_ext_hat_n,
        penetration=s.penetration_m,
        cmd_pos=s.cmd_pos,
        hold_window_s=result.reference.hold_window_s,
        passivity_m=m.passivity_j,
        passivity_s=s.passivity_j,
    )
    summary.update(force, environment=cfg.environment.kind)
    if cfg.environment.kind != "free":
        summary["contact_force_target_n"] = cfg.reference.press_force_n
        summary["stable"] = contact_stable(summary, force, not log.diverged)
    return json_safe(summary)
