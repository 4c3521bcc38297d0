"""The ``teleop-sim`` summary of a run: tracking metrics, realized delays, the run's identity.

Pure: a :class:`common.sim.SimResult` in, a JSON-able dict out. ``teleop-replay report``
computes the same tracking metrics from a log (:mod:`common.analysis`) with the same
function, :func:`common.metrics.tracking_metrics`. What only the simulator knows of a run
(:func:`simulator_facts`: whether it stopped early, the delays it drew for every message,
lost or still in flight included) ``teleop-sim --mcap`` writes into its log, and the report
reads it from there.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from common.channel.spec import format_spec
from common.metrics import (
    PRESSING_RATIO,
    contact_stable,
    delay_stats,
    force_metrics,
    json_safe,
    playout_keys,
    playout_summary,
    tracking_metrics,
)
from common.sim import SimResult
from common.station.build import device_robot, environment_params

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


def run_identity(config: Any, delay_specs: dict[str, str | None]) -> dict[str, Any]:
    """Which run it was: robot, method, reference, seed, condition, each direction's profile."""
    return {
        "robot": config.run.robot,
        "method": config.run.method,
        "reference": config.run.reference,
        "seed": config.run.seed,
        "condition": config.run.condition,
        "delay_m2s": delay_specs.get("m2s"),
        "delay_s2m": delay_specs.get("s2m"),
    }


def assemble(
    tracking: dict[str, Any],
    *,
    playout: tuple[dict[str, Any], dict[str, Any]],
    force: dict[str, Any] | None,
    config: Any,
    finished: bool,
    network_delay_s: dict[str, float | None],
) -> dict[str, Any]:
    """The summary's shared part, from the simulator's arrays and from a log's alike.

    Args:
        tracking: :func:`common.metrics.tracking_metrics` of the run.
        playout: :func:`common.metrics.playout_summary` of the m2s and s2m playouts.
        force: :func:`common.metrics.force_metrics` of the run (None: not known).
        config: The run's configuration (None: not known; no force verdict then).
        finished: The run reached its end (not stopped early).
        network_delay_s: The network's median one-way delay by direction (``m2s``,
            ``s2m``; None: unknown). [s]

    Returns:
        ``tracking`` plus the playout keys, ``network_delay_s`` and ``effective_rtt_s``
        (the network's round trip plus both playouts' mean wait) and, where known, the
        force keys and the environment; with an object, the press target and ``stable`` by
        :func:`common.metrics.contact_stable` instead of the free-space verdict.
    """
    summary = dict(tracking)
    summary.update(playout_keys(*playout))
    summary["network_delay_s"] = dict(network_delay_s)
    summary["effective_rtt_s"] = effective_rtt_s(network_delay_s, summary["added_delay_s"])
    if force is not None and config is not None:
        summary.update(force, environment=config.environment.kind)
        if config.environment.kind != "free":
            target = config.reference.press_force_n
            k_env = config.environment.contact[0]
            k_hand = config.operator.stiffness_n_per_m
            # a transparent teleoperator (no delay): the hand's spring in series with the
            # object's, driven by the press's intended depth target / k_hand
            ideal = target * k_env / (k_env + k_hand)
            mean = force.get("contact_force_mean_n", math.nan)
            finite = mean is not None and math.isfinite(mean)
            summary.update(
                contact_force_target_n=target,
                contact_force_ideal_n=ideal,
                force_target_ratio=mean / target if finite else math.nan,
                force_ideal_ratio=mean / ideal if finite else math.nan,
                presses=bool(finite and mean >= PRESSING_RATIO * ideal),
                environment_stiffness_n_per_m=k_env,
                stable=contact_stable(summary, force, finished),
            )
    return summary


def effective_rtt_s(
    network_delay_s: dict[str, float | None], added_delay_s: dict[str, float]
) -> float:
    """The round trip a user feels: both networks' median delays plus both playouts' waits.

    NaN if any part is unknown. [s]
    """
    parts = [network_delay_s.get(d) for d in ("m2s", "s2m")]
    parts += [added_delay_s.get(d) for d in ("m2s", "s2m")]
    if any(p is None or not math.isfinite(p) for p in parts):
        return math.nan
    return float(sum(parts))


def master_penetration_m(config: Any, x_m: np.ndarray) -> np.ndarray | None:
    """How far the master's handle stands inside the slave's object, by seq. [m]

    0 outside it; None in free space (no object).
    """
    if config.environment.kind == "free":
        return None
    env = environment_params(config, device_robot(config, "slave"))
    depth = -((np.asarray(x_m) - np.asarray(env.point_m)) @ np.asarray(env.normal))
    return np.maximum(depth, 0.0)


def hold_start_s(reference: Any) -> float | None:
    """When a reference's final hold starts (None: it has none). [s]"""
    end = getattr(reference, "motion_end_s", None)
    return float(end) if end is not None and math.isfinite(end) else None


def summarize(result: SimResult) -> dict[str, Any]:
    """The ``teleop-sim`` summary: tracking metrics, delays, run description."""
    log = result.log
    m, s = log.master, log.slave
    facts = simulator_facts(result)
    network = {d: facts[f"{d}_delay"].get("p50_s") for d in ("m2s", "s2m")}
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
        hold_start_s=hold_start_s(result.reference),
        network_delay_s=network["m2s"],
        resolution_rad=result.config.sensors.step_rad(result.config.run.robot),
        noisy=result.config.sensors.noisy(result.config.run.robot),
    )
    cfg = result.config
    specs = {"m2s": format_spec(result.profiles[0]), "s2m": format_spec(result.profiles[1])}
    summary.update(
        wall_s=result.wall_s,
        **run_identity(cfg, specs),
        realtime_factor=summary["sim_duration_s"] / result.wall_s if result.wall_s > 0 else None,
        **facts,
        rejected_commands=log.rejected_commands,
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
        fb_seq=m.fb_seq,
        master_penetration=master_penetration_m(result.config, m.x_m),
    )
    playout = (
        playout_summary(log.m2s_playout, log.dt_s),
        playout_summary(log.s2m_playout, log.dt_s),
    )
    return json_safe(
        assemble(
            summary,
            playout=playout,
            force=force,
            config=cfg,
            finished=not log.diverged,
            network_delay_s=network,
        )
    )
