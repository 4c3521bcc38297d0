"""Tracking metrics of a run (``docs/metrics.md``), from simulator or log arrays.

Definitions (both joints pooled; RMS = sqrt(mean of squares)):

* ``delay_aligned_rms_rad`` / ``delay_aligned_max_rad``: ``q_m[j] - q_s(t)`` where ``j`` is
  the playout position of the command the slave applied at ``t`` (the master's positions
  blended linearly at a fractional ``j``), so the master is shifted by the actual forward
  delay of that command, playout and reordering included. Periods in which the slave's
  watchdog held position (no command applied) have no ``j`` and are left out; their total
  is ``hold_s``.
* ``raw_rms_rad``: ``q_m(t) - q_s(t)`` at equal times.
* ``final_error_rad``: max over joints of ``|q_m(end) - q_s(end)|``, the master holding still.
* ``final_aligned_error_rad``: max over joints of the delay-aligned error of the last period
  with a command (equal to ``final_error_rad`` once the master has held still for longer
  than the delays; meaningful also for a run that stops mid-motion).
* ``path_error_rms_m``: Euclidean ``|x_m[j] - x_s(t)|`` with the same alignment.
* ``prediction_rms_rad``: ``p_est[j] - q_s(t)``: the slave position the master's law assumed
  for command ``j`` (SMO prediction, corrected prediction, CDOB estimate, or the delayed
  measurement for pd and plike) against the position the slave had when it applied ``j``.
* ``effort_rms_nm``: RMS of the slave motor torque.
* ``hold_s``: time the slave's watchdog held position after the first command.
* ``stable``: the run finished, all states are finite, the delay-aligned error never
  exceeded ``STABLE_MAX_ERROR_RAD`` and the final delay-aligned error is below
  ``STABLE_FINAL_ERROR_RAD``: the slave followed the master all along and ended where the
  master was.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

# A run whose delay-aligned error ever exceeds this is called unstable. [rad]
STABLE_MAX_ERROR_RAD = 0.2
# ... or whose final delay-aligned error exceeds this. [rad]
STABLE_FINAL_ERROR_RAD = 0.05

SUMMARY_KEYS = (
    "delay_aligned_rms_rad",
    "delay_aligned_max_rad",
    "raw_rms_rad",
    "final_error_rad",
    "final_aligned_error_rad",
    "path_error_rms_m",
    "prediction_rms_rad",
    "effort_rms_nm",
    "hold_s",
    "stable",
    "sim_duration_s",
    "wall_s",
)


def _rms(a: np.ndarray) -> float:
    a = a[np.isfinite(a)] if a.size else a
    return float(np.sqrt(np.mean(a * a))) if a.size else math.nan


def is_stable(finished: bool, finite: bool, aligned_max: float, final_aligned: float) -> bool:
    """The ``stable`` verdict (module docstring)."""
    return bool(
        finished
        and finite
        and aligned_max < STABLE_MAX_ERROR_RAD
        and final_aligned < STABLE_FINAL_ERROR_RAD
    )


def at_position(values: np.ndarray, pos: np.ndarray) -> np.ndarray:
    """Rows of ``values`` (by seq) at fractional positions ``pos``: linear blends.

    ``pos`` must lie in ``[0, len(values) - 1]``; an integer position takes its row as is.
    """
    j = np.floor(pos).astype(np.int64)
    g = (pos - j)[:, None]
    nxt = np.minimum(j + 1, len(values) - 1)
    a = values[j]
    return np.where(g > 0.0, a + g * (values[nxt] - a), a)


def tracking_metrics(
    *,
    dt_s: float,
    q_m: np.ndarray,
    x_m: np.ndarray,
    p_est: np.ndarray,
    q_s: np.ndarray,
    x_s: np.ndarray,
    tau_s: np.ndarray,
    cmd_pos: np.ndarray,
    finished: bool = True,
) -> dict[str, Any]:
    """Summary metrics.

    Args:
        dt_s: loop period. [s]
        q_m: master joint positions by command seq, (N, 2). [rad]
        x_m: master handle positions by command seq, (N, 2). [m]
        p_est: the law's slave position estimate by command seq, (N, 2). [rad]
        q_s: slave joint positions by slave period, (M, 2). [rad]
        x_s: slave handle positions by slave period, (M, 2). [m]
        tau_s: slave motor torque by slave period, (M, 2). [N m]
        cmd_pos: playout position of the command applied at each slave period (-1: none),
            (M,).
        finished: False if the run stopped early (divergence).

    Returns:
        A dict with :data:`SUMMARY_KEYS` but ``wall_s`` (the caller adds it).
    """
    n_common = min(len(q_m), len(q_s))
    valid = (cmd_pos >= 0) & (cmd_pos <= len(q_m) - 1)
    pos = cmd_pos[valid]
    e_aligned = at_position(q_m, pos) - q_s[valid]
    e_raw = q_m[:n_common] - q_s[:n_common]
    path = np.hypot(*(at_position(x_m, pos) - x_s[valid]).T) if pos.size else np.array([])
    pred = at_position(p_est, pos) - q_s[valid]
    finite = bool(np.isfinite(q_s).all() and np.isfinite(q_m).all())
    aligned_max = float(np.max(np.abs(e_aligned))) if e_aligned.size else math.nan
    final_aligned = float(np.max(np.abs(e_aligned[-1]))) if e_aligned.size else math.nan
    final = float(np.max(np.abs(q_m[n_common - 1] - q_s[n_common - 1]))) if n_common else math.nan
    started = np.flatnonzero(cmd_pos >= 0)
    hold = int(np.sum(cmd_pos[started[0] :] < 0)) if started.size else 0
    return {
        "delay_aligned_rms_rad": _rms(e_aligned),
        "delay_aligned_max_rad": aligned_max,
        "raw_rms_rad": _rms(e_raw),
        "final_error_rad": final,
        "final_aligned_error_rad": final_aligned,
        "path_error_rms_m": _rms(path),
        "prediction_rms_rad": _rms(pred),
        "effort_rms_nm": _rms(tau_s),
        "hold_s": hold * dt_s,
        "stable": is_stable(finished, finite, aligned_max, final_aligned),
        "sim_duration_s": len(q_s) * dt_s,
    }


def playout_summary(record: Any, period_s: float) -> dict[str, Any]:
    """What a station's playout did, from its last ``PlayoutState`` (totals).

    Keys: ``added_delay_s`` (mean time a released message waited beyond its arrival),
    ``late_fraction`` (arrived after their place was passed, of those received),
    ``skipped``, ``repeated``, ``interpolated``, ``reanchors``, ``duplicate``,
    ``hold_s`` (periods without a new position times the period), ``stretch_s`` (time the
    playout delay was moving).
    """
    if record is None:
        return {"received": 0}
    r = record
    return {
        "received": r.received,
        "added_delay_s": r.added_ns_sum / r.released / 1e9 if r.released else math.nan,
        "late_fraction": r.late / r.received if r.received else math.nan,
        "skipped": r.skipped,
        "repeated": r.repeated,
        "interpolated": r.interpolated,
        "reanchors": r.reanchors,
        "duplicate": r.duplicate,
        "hold_s": r.repeated * period_s,
        "stretch_s": r.stretched * period_s,
    }


def playout_keys(m2s: dict[str, Any], s2m: dict[str, Any]) -> dict[str, Any]:
    """The summary keys of both playouts: ``added_delay_s`` by direction and ``playout``."""
    return {
        "added_delay_s": {
            "m2s": m2s.get("added_delay_s", math.nan),
            "s2m": s2m.get("added_delay_s", math.nan),
        },
        "playout": {"m2s": m2s, "s2m": s2m},
    }


def delay_stats(delay_ns: np.ndarray) -> dict[str, float]:
    """Mean, std and percentiles of drawn one-way delays (-1 = lost). [s]"""
    d = delay_ns[delay_ns >= 0] / 1e9
    lost = int(np.sum(delay_ns < 0))
    if d.size == 0:
        return {"count": 0, "lost": lost}
    p50, p99 = np.percentile(d, [50, 99])
    return {
        "count": int(d.size),
        "lost": lost,
        "mean_s": float(d.mean()),
        "std_s": float(d.std()),
        "p50_s": float(p50),
        "p99_s": float(p99),
    }


def json_safe(value: Any) -> Any:
    """Replace NaN/inf floats by None (in dicts, lists and tuples) so the JSON is standard."""
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {key: json_safe(v) for key, v in value.items()}
    if isinstance(value, list | tuple):
        return [json_safe(v) for v in value]
    return value
