"""Tracking metrics of a run (``docs/metrics.md``), from simulator or log arrays.

Definitions (both joints pooled; RMS = sqrt(mean of squares)):

* ``delay_aligned_rms_rad`` / ``delay_aligned_max_rad``: ``q_m[j] - q_s(t)`` where ``j`` is
  the seq of the command the slave applied at ``t`` (so the master is shifted by the actual
  forward delay of that command, reordering and holds included).
* ``raw_rms_rad``: ``q_m(t) - q_s(t)`` at equal times.
* ``final_error_rad``: max over joints of ``|q_m(end) - q_s(end)|``, the master holding still.
* ``path_error_rms_m``: Euclidean ``|x_m[j] - x_s(t)|`` with the same alignment.
* ``prediction_rms_rad``: ``p_est[j] - q_s(t)``: the slave position the master's law assumed
  for command ``j`` (SMO prediction, corrected prediction, CDOB estimate, or the delayed
  measurement for pd and plike) against the position the slave had when it applied ``j``.
* ``effort_rms_nm``: RMS of the slave motor torque.
* ``stable``: the run finished, all states are finite and the delay-aligned max error stays
  below ``STABLE_MAX_ERROR_RAD``.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

# A run whose delay-aligned error ever exceeds this is called unstable. [rad]
STABLE_MAX_ERROR_RAD = 0.5

SUMMARY_KEYS = (
    "delay_aligned_rms_rad",
    "delay_aligned_max_rad",
    "raw_rms_rad",
    "final_error_rad",
    "path_error_rms_m",
    "prediction_rms_rad",
    "effort_rms_nm",
    "stable",
    "sim_duration_s",
    "wall_s",
)


def _rms(a: np.ndarray) -> float:
    a = a[np.isfinite(a)] if a.size else a
    return float(np.sqrt(np.mean(a * a))) if a.size else math.nan


def tracking_metrics(
    *,
    dt_s: float,
    q_m: np.ndarray,
    x_m: np.ndarray,
    p_est: np.ndarray,
    q_s: np.ndarray,
    x_s: np.ndarray,
    tau_s: np.ndarray,
    cmd_seq: np.ndarray,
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
        cmd_seq: seq of the command applied at each slave period (-1: none), (M,).
        finished: False if the run stopped early (divergence).

    Returns:
        A dict with :data:`SUMMARY_KEYS` but ``wall_s`` (the caller adds it).
    """
    n_common = min(len(q_m), len(q_s))
    valid = (cmd_seq >= 0) & (cmd_seq < len(q_m))
    j = cmd_seq[valid]
    e_aligned = q_m[j] - q_s[valid]
    e_raw = q_m[:n_common] - q_s[:n_common]
    path = np.hypot(*(x_m[j] - x_s[valid]).T) if j.size else np.array([])
    pred = p_est[j] - q_s[valid]
    finite = bool(np.isfinite(q_s).all() and np.isfinite(q_m).all())
    aligned_max = float(np.max(np.abs(e_aligned))) if e_aligned.size else math.nan
    final = float(np.max(np.abs(q_m[n_common - 1] - q_s[n_common - 1]))) if n_common else math.nan
    stable = bool(finished and finite and e_aligned.size > 0 and aligned_max < STABLE_MAX_ERROR_RAD)
    return {
        "delay_aligned_rms_rad": _rms(e_aligned),
        "delay_aligned_max_rad": aligned_max,
        "raw_rms_rad": _rms(e_raw),
        "final_error_rad": final,
        "path_error_rms_m": _rms(path),
        "prediction_rms_rad": _rms(pred),
        "effort_rms_nm": _rms(tau_s),
        "stable": stable,
        "sim_duration_s": len(q_s) * dt_s,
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
