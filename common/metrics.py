"""Tracking metrics of a run (``docs/metrics.md``), from simulator or log arrays.

Definitions (both joints pooled; RMS = sqrt(mean of squares)):

* ``delay_aligned_rms_rad`` / ``delay_aligned_max_rad``: ``q_m[j] - q_s(t)`` where ``j`` is
  the playout position of the command the slave applied at ``t`` (the master's positions
  blended linearly at a fractional ``j``), so the master is shifted by the actual forward
  delay of that command, playout and reordering included. While the command playout
  holds (a gap, or the watchdog's hold), ``j`` is the position the missing commands would
  have had (:func:`aligned_positions`): those periods count.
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
* ``network_aligned_rms_rad``: ``q_m(t - d) - q_s(t)`` with ``d`` the network's median
  one-way delay (master to slave) only: the lag a user feels, the playout's wait included
  (``delay_aligned_*`` leave the wait out: they isolate the loop).
* ``stable`` (:func:`stability`): the run finished, its states are finite, the delay-aligned
  error stayed under ``BOUNDED_ERROR_RAD``, and over the final hold (the slave applying the
  commands sent after the master's motion ended, in thirds) the motion does not grow
  (:func:`grows`). A run whose final hold is shorter than ``HOLD_MIN_S`` or than
  ``HOLD_MIN_ROUND_TRIPS`` network round trips falls back on the bounds
  ``STABLE_MAX_ERROR_RAD`` and ``STABLE_FINAL_ERROR_RAD`` (``stability.basis`` says which).
* ``settled``: stable, and the final error is under ``SETTLED_ERROR_RAD``.
* ``diverged_at_s``: when a run diverged (it stopped early, or its states became
  non-finite); the tracking errors are then null.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from common.control.methods import PASSIVITY_CHANNEL, PASSIVITY_NONE, PASSIVITY_OBSERVERS, lookup

# stable: the delay-aligned error stays under this (the slave is nowhere near the master
# beyond it: at a joint limit, or on another branch of the linkage). [rad]
BOUNDED_ERROR_RAD = 1.0
# The final hold must be this long for the growth test (otherwise the bounds below) ... [s]
HOLD_MIN_S = 1.0
# ... and this many network round trips (each third spans one: a delayed loop's slowest
# modes have periods of about a round trip). [-]
HOLD_MIN_ROUND_TRIPS = 3.0
# Growth: the peak error rising from third to third, the last above this times the
# first's ... [-]
GROWTH_ERROR_TOLERANCE = 1.01
# ... and above this floor (a settled run's numerical noise is not growth). [rad]
GROWTH_ERROR_FLOOR_RAD = 1e-4
# Decay: a later third's peak joint speed at most this times the first third's. [-]
DECAY_SPEED_RATIO = 0.98
# A slave whose peak speed in the last third is under this is at rest. [rad/s]
GROWTH_SPEED_FLOOR_RAD_S = 1e-3
# With quantizing encoders: a slave whose joints span at most this many counts in the last
# third is at rest, and an error rise must exceed as many counts. [-]
RESOLUTION_SPAN_COUNTS = 2.0
# With noisy sensors a rise from third to third counts beyond this times the first. [-]
NOISY_GROWTH_RATIO = 1.25
# Without a final hold: the delay-aligned error never exceeds this ... [rad]
STABLE_MAX_ERROR_RAD = 0.2
# ... and the final delay-aligned error is under this. [rad]
STABLE_FINAL_ERROR_RAD = 0.05
# settled: the final error is under this. [rad]
SETTLED_ERROR_RAD = 1e-3
# The tracking errors, null in a run that diverged.
ERROR_KEYS = (
    "delay_aligned_rms_rad",
    "delay_aligned_max_rad",
    "network_aligned_rms_rad",
    "raw_rms_rad",
    "final_error_rad",
    "final_aligned_error_rad",
    "path_error_rms_m",
    "prediction_rms_rad",
)

SUMMARY_KEYS = (
    "delay_aligned_rms_rad",
    "delay_aligned_max_rad",
    "network_aligned_rms_rad",
    "effective_rtt_s",
    "raw_rms_rad",
    "final_error_rad",
    "final_aligned_error_rad",
    "path_error_rms_m",
    "prediction_rms_rad",
    "effort_rms_nm",
    "hold_s",
    "stable",
    "settled",
    "diverged_at_s",
    "excursion_max_m",
    "recovery_s",
    "sim_duration_s",
    "wall_s",
)
# What the gaps did (gap_metrics).
GAP_SUMMARY_KEYS = (
    "gaps",
    "gap_max_s",
    "excursion_max_m",
    "gap_travel_max_m",
    "recovery_s",
    "post_gap_rise_rad",
)
# recovery_s: the error must be back under max(this, 1.5 x its median before the gap) ... [rad]
RECOVERY_FLOOR_RAD = 1e-3
# ... and stay there this long. [s]
RECOVERY_HOLD_S = 0.2
# The contact keys printed after them when a run has them (an object, a force method).
FORCE_SUMMARY_KEYS = (
    "force_target_ratio",
    "force_ideal_ratio",
    "presses",
    "force_error_rms_n",
    "force_error_fb_rms_n",
    "force_error_max_n",
    "displayed_stiffness_n_per_m",
    "environment_stiffness_n_per_m",
    "penetration_max_m",
    "contact_force_mean_n",
    "display_force_mean_n",
    "contact_losses",
    "rfob_error_rms_n",
    "passivity_min_j",
)


def _rms(a: np.ndarray) -> float:
    a = a[np.isfinite(a)] if a.size else a
    return float(np.sqrt(np.mean(a * a))) if a.size else math.nan


def hold_thirds(
    err: np.ndarray,
    speed: np.ndarray,
    in_hold: np.ndarray,
    dt_s: float,
    min_s: float = HOLD_MIN_S,
    q: np.ndarray | None = None,
) -> dict[str, list[float]] | None:
    """Peak error and peak joint speed in the three thirds of the final hold.

    Args:
        err: delay-aligned error by slave period (max over joints; NaN: none). [rad]
        speed: joint speed by slave period (max over joints). [rad/s]
        in_hold: the periods of the final hold.
        dt_s: loop period. [s]
        min_s: the shortest hold that can be judged (:func:`hold_min_s`). [s]
        q: the slave's joint positions by period, (M, 2), for the span of each third
            (None: no span). [rad]

    Returns:
        ``{"error_rad": [first, second, third], "speed_rad_s": [...], "end_error_rad": e,
        "end_speed_rad_s": v}`` (the thirds' peaks, the error of the hold's last period and
        the peak speed over its last tenth), with ``q`` also ``"span_rad"`` (each third's
        largest joint range, max minus min), or None if the hold is shorter than ``min_s``.
    """
    idx = np.flatnonzero(in_hold)
    if idx.size < max(3, round(min_s / dt_s)):
        return None

    def peak(a: np.ndarray) -> float:
        # a period without a master row to compare with (a log that lost it) is left out;
        # non-finite positions make the run unstable before this test
        a = a[np.isfinite(a)]
        return float(np.max(a)) if a.size else math.nan

    parts = np.array_split(idx, 3)
    tail = err[idx][np.isfinite(err[idx])]
    out = {
        "error_rad": [peak(err[p]) for p in parts],
        "speed_rad_s": [peak(speed[p]) for p in parts],
        "end_error_rad": float(tail[-1]) if tail.size else math.nan,
        # the last tenth of the hold: is the motion still there when the run ends?
        "end_speed_rad_s": peak(speed[idx[-max(1, idx.size // 10) :]]),
    }
    if q is not None:
        out["span_rad"] = [float(np.max(np.ptp(q[p], axis=0))) for p in parts]
    return out


def hold_min_s(network_delay_s: float | None) -> float:
    """The shortest final hold the growth test judges. [s]

    ``HOLD_MIN_S``, and ``HOLD_MIN_ROUND_TRIPS`` round trips of the network (twice its
    one-way median).
    """
    if network_delay_s is None or not math.isfinite(network_delay_s):
        return HOLD_MIN_S
    return max(HOLD_MIN_S, HOLD_MIN_ROUND_TRIPS * 2.0 * network_delay_s)


def grows(thirds: dict[str, list[float]], resolution_rad: float = 0.0, noisy: bool = False) -> bool:
    """Whether the motion over the final hold grows, or fails to die out (module docstring).

    A slave at rest in the last third (peak speed under ``GROWTH_SPEED_FLOOR_RAD_S``) does
    not grow: with the master still the error cannot grow without motion (it may settle
    onto an offset from below). Otherwise the motion grows if the peak speed rises from
    third to third, or no third has decayed below ``DECAY_SPEED_RATIO`` times the one
    before it (a sustained oscillation), or the peak error rises from third to third beyond
    ``GROWTH_ERROR_TOLERANCE`` and ``GROWTH_ERROR_FLOOR_RAD`` and is still at least half of
    the last third's peak when the hold ends (a drift). A rising or persisting speed counts
    only if the motion is still there in the hold's last tenth (at least half the last
    third's peak speed). A single transient late in the hold
    (a correction arriving) rises after a decay, and bumps that die out by the end (gaps of
    a lossy link in the hold) do not persist: neither is growth.

    With encoders of resolution ``resolution_rad`` (``sensors.encoder_cpr``) the test sees
    what they can: a slave whose joints span at most ``RESOLUTION_SPAN_COUNTS`` counts in
    the last third is at rest (a count's flicker is a speed of a count per period, however
    still the arm), and an error rise must exceed as many counts. With ``noisy`` sensors
    (quantization, force noise) the motion they drive never dies out and its peaks rise
    by chance from third to third: the persisting rule is dropped, and a rise counts only
    beyond ``NOISY_GROWTH_RATIO`` times the first third's peak.
    """
    e1, e2, e3 = thirds["error_rad"]
    v1, v2, v3 = thirds["speed_rad_s"]
    end = thirds.get("end_error_rad", e3)
    end_speed = thirds.get("end_speed_rad_s", v3)
    if not all(math.isfinite(x) for x in (e1, e2, e3, v1, v2, v3, end, end_speed)):
        return True  # nothing to compare with: not shown to decay
    if v3 <= GROWTH_SPEED_FLOOR_RAD_S:
        return False
    resolved = RESOLUTION_SPAN_COUNTS * resolution_rad
    if resolution_rad > 0.0 and "span_rad" in thirds and thirds["span_rad"][2] <= resolved * 1.0001:
        return False
    # a motion that grows or persists is still there in the hold's last tenth; one that
    # a gap started late in the hold and that died out before the end is not
    persists = end_speed >= 0.5 * v3
    ratio = NOISY_GROWTH_RATIO if noisy else 1.0
    speed_rises = v1 < v2 < v3 and v3 > ratio * v1 and persists
    speed_stays = (
        not noisy and v2 >= DECAY_SPEED_RATIO * v1 and v3 >= DECAY_SPEED_RATIO * v2 and persists
    )
    tolerance = NOISY_GROWTH_RATIO if noisy else GROWTH_ERROR_TOLERANCE
    error_rises = (
        e1 < e2 < e3
        and e3 > max(tolerance * e1, GROWTH_ERROR_FLOOR_RAD, e1 + resolved)
        and end >= 0.5 * e3
    )
    return bool(speed_rises or speed_stays or error_rises)


def stability(
    finished: bool,
    finite: bool,
    aligned_max: float,
    final_aligned: float,
    thirds: dict[str, list[float]] | None,
    resolution_rad: float = 0.0,
    noisy: bool = False,
) -> tuple[bool, dict[str, Any]]:
    """The ``stable`` verdict (module docstring) and what it rests on.

    Returns:
        ``(stable, stability)``; ``stability`` holds ``basis`` (``"hold"``: the growth test
        over the final hold; ``"bounds"``: no final hold, the error bounds) and the thirds'
        peaks.
    """
    bounded = bool(finished and finite and aligned_max < BOUNDED_ERROR_RAD)
    if thirds is None:
        within = aligned_max < STABLE_MAX_ERROR_RAD and final_aligned < STABLE_FINAL_ERROR_RAD
        return bool(bounded and within), {"basis": "bounds"}
    grown = grows(thirds, resolution_rad, noisy)
    return bool(bounded and not grown), {"basis": "hold", **thirds}


def verdict_keys(
    finished: bool,
    finite: bool,
    aligned_max: float,
    final_aligned: float,
    final: float,
    thirds: dict[str, list[float]] | None,
    duration_s: float,
    first_bad_s: float | None,
    resolution_rad: float = 0.0,
    noisy: bool = False,
) -> dict[str, Any]:
    """``stable``, ``settled``, ``stability`` and ``diverged_at_s`` of a run.

    Args:
        finished: False if the run stopped early (it diverged at ``duration_s``).
        finite: all states finite.
        aligned_max: the largest delay-aligned error. [rad]
        final_aligned: the last delay-aligned error. [rad]
        final: ``final_error_rad``. [rad]
        thirds: :func:`hold_thirds` of the final hold (None: none long enough).
        duration_s: the run's length. [s]
        first_bad_s: when the slave's states first became non-finite (None: never). [s]
        resolution_rad: the encoders' resolution (0: exact angles, :func:`grows`). [rad]
        noisy: the sensors add noise-like errors (:func:`grows`).

    Returns:
        The keys; the caller nulls :data:`ERROR_KEYS` when ``diverged_at_s`` is set.
    """
    stable, basis = stability(
        finished, finite, aligned_max, final_aligned, thirds, resolution_rad, noisy
    )
    return {
        "stable": stable,
        "settled": bool(stable and final < SETTLED_ERROR_RAD),
        "stability": basis,
        "diverged_at_s": duration_s if not finished else first_bad_s,
    }


def joint_speed(q: np.ndarray, dt_s: float) -> np.ndarray:
    """Largest joint speed by period, from position differences (0 at the first). [rad/s]"""
    out = np.zeros(len(q))
    if len(q) > 1:
        out[1:] = np.max(np.abs(np.diff(q, axis=0)), axis=1) / dt_s
    return out


def network_positions(
    n_master: int,
    slave_stamp_ns: np.ndarray,
    master_stamp_ns: np.ndarray | None,
    dt_s: float,
    delay_s: float | None,
) -> np.ndarray:
    """The master position (fractional seq) ``delay_s`` before each slave period (-1: none).

    Args:
        n_master: master rows (seq 0 .. n_master - 1).
        slave_stamp_ns: time of each slave period. [ns]
        master_stamp_ns: time of each master seq (-1: missing); None: seq k at ``k * dt``
            and the slave's periods on the same clock (the simulator). [ns]
        dt_s: loop period. [s]
        delay_s: the network's median one-way delay, master to slave; None: unknown. [s]
    """
    out = np.full(len(slave_stamp_ns), -1.0)
    if delay_s is None or not math.isfinite(delay_s) or n_master == 0:
        return out
    if master_stamp_ns is None:
        master_stamp_ns = np.arange(n_master, dtype=np.int64) * round(dt_s * 1e9)
    have = np.flatnonzero(master_stamp_ns >= 0)
    if have.size < 2:
        return out
    t0 = int(master_stamp_ns[have[0]])
    # relative integers first: absolute stamps lose nanoseconds in a float
    xp = (master_stamp_ns[have] - t0).astype(np.float64)
    x = (np.asarray(slave_stamp_ns, dtype=np.int64) - t0).astype(np.float64) - delay_s * 1e9
    pos = np.interp(x, xp, have.astype(np.float64))
    inside = (x >= xp[0]) & (x <= xp[-1])
    out[inside] = pos[inside]
    return out


def at_position(values: np.ndarray, pos: np.ndarray) -> np.ndarray:
    """Rows of ``values`` (by seq) at fractional positions ``pos``: linear blends.

    ``pos`` must lie in ``[0, len(values) - 1]``; an integer position takes its row as is.
    """
    j = np.floor(pos).astype(np.int64)
    g = (pos - j)[:, None]
    nxt = np.minimum(j + 1, len(values) - 1)
    a = values[j]
    return np.where(g > 0.0, a + g * (values[nxt] - a), a)


def aligned_positions(cmd_pos: np.ndarray) -> np.ndarray:
    """The command position each slave period is compared at (-1 before the first).

    While the command playout advances, the applied position. While it holds (a gap: no
    new command to play, or the watchdog's hold), the position the missing commands would
    have had: the last one played plus the periods since, so that the slave's falling
    behind during a gap counts in the tracking metrics instead of being left out.
    """
    n = len(cmd_pos)
    out = np.full(n, -1.0)
    if n == 0:
        return out
    prev_max = np.maximum.accumulate(np.concatenate([[-1.0], cmd_pos[:-1]]))
    moved = cmd_pos > prev_max  # a new position (positions never go back within a run)
    idx = np.arange(n)
    last = np.maximum.accumulate(np.where(moved, idx, -1))
    started = last >= 0
    base = np.where(started, cmd_pos[np.maximum(last, 0)], -1.0)
    out[started] = base[started] + (idx - last)[started]
    return out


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
    gap_m2s_ns: np.ndarray | None = None,
    gap_s2m_ns: np.ndarray | None = None,
    gap_threshold_ns: int = 20_000_000,
    hold_start_s: float | None = None,
    network_delay_s: float | None = None,
    master_stamp_ns: np.ndarray | None = None,
    slave_stamp_ns: np.ndarray | None = None,
    resolution_rad: float = 0.0,
    noisy: bool = False,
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
        gap_m2s_ns: the slave's command playout hold by slave period (``PlayoutState``
            ``gap_ns``), (M,); None: the gap keys are null. [ns]
        gap_s2m_ns: the master's feedback playout hold by master period. [ns]
        gap_threshold_ns: a hold at least this long is a gap (``receiver.reanchor_gap_s``).
        hold_start_s: when the master's motion ended (the reference's ``motion_end_s``);
            None: no final hold (``stable`` by the bounds).
        network_delay_s: the network's median one-way delay, master to slave (None: the
            network-aligned error is null). [s]
        master_stamp_ns: time of each master seq (-1: missing); None: seq k at ``k * dt``
            (the simulator). [ns]
        slave_stamp_ns: time of each slave period; None: period i at ``i * dt``. [ns]
        resolution_rad: the slave's encoder resolution (0: exact angles, :func:`grows`).
            [rad]
        noisy: the sensors add noise-like errors (:func:`grows`).

    Returns:
        A dict with :data:`SUMMARY_KEYS` but ``wall_s`` (the caller adds it).
    """
    n_common = min(len(q_m), len(q_s))
    aligned = aligned_positions(cmd_pos)
    valid = (aligned >= 0) & (aligned <= len(q_m) - 1)
    pos = aligned[valid]
    e_aligned = at_position(q_m, pos) - q_s[valid]
    e_raw = q_m[:n_common] - q_s[:n_common]
    path = np.hypot(*(at_position(x_m, pos) - x_s[valid]).T) if pos.size else np.array([])
    pred = at_position(p_est, pos) - q_s[valid]
    if slave_stamp_ns is None:
        slave_stamp_ns = np.arange(len(q_s), dtype=np.int64) * round(dt_s * 1e9)
    net = network_positions(len(q_m), slave_stamp_ns, master_stamp_ns, dt_s, network_delay_s)
    e_net = at_position(q_m, net[net >= 0]) - q_s[net >= 0]
    finite = bool(np.isfinite(q_s).all() and np.isfinite(q_m).all())
    aligned_max = float(np.max(np.abs(e_aligned))) if e_aligned.size else math.nan
    final_aligned = float(np.max(np.abs(e_aligned[-1]))) if e_aligned.size else math.nan
    final = float(np.max(np.abs(q_m[n_common - 1] - q_s[n_common - 1]))) if n_common else math.nan
    started = np.flatnonzero(cmd_pos >= 0)
    hold = int(np.sum(cmd_pos[started[0] :] < 0)) if started.size else 0
    err = np.full(len(q_s), np.nan)
    if e_aligned.size:
        err[valid] = np.max(np.abs(e_aligned), axis=1)
    gaps = gap_metrics(
        dt_s, err, x_s, gap_m2s_ns, gap_s2m_ns, gap_threshold_ns,
        int(started[0]) if started.size else len(q_s),
    )  # fmt: skip
    thirds = None
    if hold_start_s is not None and math.isfinite(hold_start_s):
        in_hold = valid.copy()
        in_hold[valid] = pos * dt_s >= hold_start_s
        speed = joint_speed(q_s, dt_s)
        thirds = hold_thirds(err, speed, in_hold, dt_s, hold_min_s(network_delay_s), q_s)
    bad_rows = np.flatnonzero(~np.isfinite(q_s).all(axis=1)) if len(q_s) else np.array([])
    verdict = verdict_keys(
        finished, finite, aligned_max, final_aligned, final, thirds, len(q_s) * dt_s,
        float(bad_rows[0]) * dt_s if bad_rows.size else None, resolution_rad, noisy,
    )  # fmt: skip
    out = {
        "delay_aligned_rms_rad": _rms(e_aligned),
        "delay_aligned_max_rad": aligned_max,
        "network_aligned_rms_rad": _rms(e_net) if e_net.size else math.nan,
        "raw_rms_rad": _rms(e_raw),
        "final_error_rad": final,
        "final_aligned_error_rad": final_aligned,
        "path_error_rms_m": _rms(path),
        "prediction_rms_rad": _rms(pred),
        "effort_rms_nm": _rms(tau_s),
        "hold_s": hold * dt_s,
        **verdict,
        "sim_duration_s": len(q_s) * dt_s,
        **gaps,
    }
    if verdict["diverged_at_s"] is not None:
        out.update(dict.fromkeys(ERROR_KEYS))
    return out


def gap_runs(gap_ns: np.ndarray, threshold_ns: int, first: int = 0) -> list[tuple[int, int]]:
    """The gaps of a playout: its holds of at least ``threshold_ns``, from period ``first``.

    Returns ``(start, end)`` period indices (``end``: the first period playing again, or
    the length if none).
    """
    held = np.asarray(gap_ns) > 0
    if not held.any():
        return []
    edges = np.diff(np.concatenate([[0], held.astype(np.int8), [0]]))
    starts = np.flatnonzero(edges == 1)
    ends = np.flatnonzero(edges == -1)
    out = []
    for a, b in zip(starts, ends, strict=True):
        if a >= first and np.max(gap_ns[a:b]) >= threshold_ns:
            out.append((int(a), int(b)))
    return out


def gap_metrics(
    dt_s: float,
    err: np.ndarray,
    x_s: np.ndarray,
    gap_m2s_ns: np.ndarray | None,
    gap_s2m_ns: np.ndarray | None,
    threshold_ns: int,
    first: int = 0,
) -> dict[str, Any]:
    """What the gaps of both playouts did (``docs/metrics.md``, "Gaps").

    Keys: ``gaps`` and ``gap_max_s`` (``{"m2s": ..., "s2m": ...}``: the slave's command
    playout and the master's feedback playout), and over the command gaps:
    ``excursion_max_m`` (the largest distance of the slave's handle from where it was
    when a gap began, until its recovery: this includes following the master's motion
    again), ``gap_travel_max_m`` (the same during the gaps themselves: how far the slave
    went on its own), ``recovery_s`` (the longest time after a gap
    until the delay-aligned error is back under max(1 mrad, 1.5 times its median over the
    second before the gap) for 0.2 s, or until the run ended; null if it never is; a gap
    that lasts until the run's end is not judged) and ``post_gap_rise_rad``
    (the most the error rose, between a gap's end and its recovery or the next gap,
    above its value at the gap's end: 0 for a slave that takes up the stream at once).

    Args:
        dt_s: loop period. [s]
        err: delay-aligned error by slave period (max over joints, NaN before the first
            command). [rad]
        x_s: slave handle positions by slave period. [m]
        gap_m2s_ns: the slave's command playout hold by slave period; None: unknown.
        gap_s2m_ns: the master's feedback playout hold by master period; None: unknown.
        threshold_ns: a hold at least this long is a gap. [ns]
        first: the slave period of the first command (earlier holds are the start).
    """
    if gap_m2s_ns is None or gap_s2m_ns is None:
        return dict.fromkeys(GAP_SUMMARY_KEYS)
    per = round(dt_s * 1e9)
    runs = {
        "m2s": gap_runs(gap_m2s_ns, threshold_ns, first),
        "s2m": gap_runs(gap_s2m_ns, threshold_ns, 0),
    }
    out: dict[str, Any] = {
        "gaps": {d: len(r) for d, r in runs.items()},
        "gap_max_s": {
            d: max(((b - a) * per / 1e9 for a, b in r), default=0.0) for d, r in runs.items()
        },  # fmt: skip
    }
    excursion = travel = rise = 0.0
    recovery: float | None = 0.0
    n = len(err)
    settle = max(1, round(RECOVERY_HOLD_S / dt_s))
    before = max(1, round(1.0 / dt_s))
    m2s = runs["m2s"]
    for i, (a, b) in enumerate(m2s):
        if b >= n:
            break  # still in the gap when the run ended: nothing to judge after it
        nxt = m2s[i + 1][0] if i + 1 < len(m2s) else n
        pre = err[max(first, a - before) : a]
        pre = pre[np.isfinite(pre)]
        limit = max(RECOVERY_FLOOR_RAD, 1.5 * float(np.median(pre)) if pre.size else 0.0)
        rec_k = None
        k = b
        while k < n:
            # under the limit for RECOVERY_HOLD_S, or until the run ended
            bad = np.flatnonzero(~(err[k : k + settle] < limit))
            if bad.size == 0:
                rec_k = k
                break
            k += int(bad[-1]) + 1
        end = rec_k if rec_k is not None else n
        if rec_k is None:
            recovery = None
        elif recovery is not None:
            recovery = max(recovery, (rec_k - b) * dt_s)
        x0 = x_s[a]
        excursion = max(excursion, _farthest(x_s[a : max(end, b) + 1], x0))
        travel = max(travel, _farthest(x_s[a : b + 1], x0))
        if math.isfinite(err[b]):
            # until it recovered, or the next gap began
            after = err[b : max(min(end, nxt), b + 1)]
            if np.isfinite(after).any():
                rise = max(rise, float(np.nanmax(after)) - float(err[b]))
    out["excursion_max_m"] = excursion
    out["gap_travel_max_m"] = travel
    out["recovery_s"] = recovery
    out["post_gap_rise_rad"] = rise
    return out


def _farthest(x: np.ndarray, x0: np.ndarray) -> float:
    """The largest distance of the rows of ``x`` from ``x0`` (0 for none). [m]"""
    if not len(x):
        return 0.0
    d = np.hypot(x[:, 0] - x0[0], x[:, 1] - x0[1])
    return float(np.nanmax(d)) if np.isfinite(d).any() else math.nan


# A contact is a force on the slave's handle above this. [N]
CONTACT_N = 0.05
# A method whose mean contact force over the hold is under this share of what a
# transparent teleoperator reaches does not press (never reported as a best baseline). [-]
PRESSING_RATIO = 0.5
# With an object: a stable run stays out of it by less than this. [m]
STABLE_PENETRATION_M = 0.02


def force_metrics(
    *,
    dt_s: float,
    method: str,
    f_display: np.ndarray,
    f_contact: np.ndarray,
    f_hat: np.ndarray,
    penetration: np.ndarray,
    cmd_pos: np.ndarray,
    hold_window_s: tuple[float, float],
    passivity_m: np.ndarray,
    passivity_s: np.ndarray,
    fb_seq: np.ndarray | None = None,
    master_penetration: np.ndarray | None = None,
) -> dict[str, Any]:
    """Contact metrics (``docs/metrics.md``), aligned like the position metrics.

    Args:
        dt_s: loop period. [s]
        method: the run's method (which energy figure applies).
        f_display: force displayed at the master, by command seq, (N, 2). [N]
        f_contact: the environment's force on the slave's handle, by slave period. [N]
        f_hat: the slave's estimate of it, by slave period. [N]
        penetration: by slave period. [m]
        cmd_pos: playout position of the command applied per slave period (-1: none).
        hold_window_s: the press's hold, in the master's time (NaN: none). [s]
        passivity_m: the master's energy figure by seq (TDPA observer; wave: energy into
            the channel so far). [J]
        passivity_s: the slave's by slave period (TDPA observer; wave: energy out). [J]
        fb_seq: the slave period of the feedback the master displayed, by master seq (-1:
            none); None: ``force_error_fb_rms_n`` is null.
        master_penetration: how far the master's handle stands inside the slave's
            object, by master seq (None: ``displayed_stiffness_n_per_m`` is null). [m]
    """
    valid = (cmd_pos >= 0) & (cmd_pos <= len(f_display) - 1)
    pos = cmd_pos[valid]
    fc = f_contact[valid]
    err = np.hypot(*(at_position(f_display, pos) - fc).T) if pos.size else np.array([])
    mag = np.hypot(*f_contact.T)
    touching = mag > CONTACT_N
    t0, t1 = hold_window_s
    in_hold = valid.copy()
    in_hold[valid] = (pos * dt_s >= t0) & (pos * dt_s <= t1)
    first = int(np.argmax(touching)) if touching.any() else None
    losses = late_losses = 0
    if first is not None and math.isfinite(t1):
        last = np.flatnonzero(valid & (cmd_pos * dt_s <= t1))
        end = int(last[-1]) + 1 if last.size else first
        seg = touching[first:end]
        losses = int(np.sum(seg[:-1] & ~seg[1:])) if seg.size > 1 else 0
        # the second half of the hold: a bounce there is sustained, not an impact's
        mid = np.flatnonzero(valid & (cmd_pos * dt_s >= 0.5 * (t0 + t1)))
        start = max(first, int(mid[0])) if mid.size else end
        seg = touching[start:end]
        late_losses = int(np.sum(seg[:-1] & ~seg[1:])) if seg.size > 1 else 0
    hat_err = np.hypot(*(f_hat[touching] - f_contact[touching]).T) if touching.any() else []
    fb_err = np.array([])
    if fb_seq is not None and len(fb_seq):
        n_fb = min(len(fb_seq), len(f_display))
        src = np.asarray(fb_seq[:n_fb])
        ok = (src >= 0) & (src < len(f_contact))
        fb_err = np.hypot(*(f_display[:n_fb][ok] - f_contact[src[ok].astype(np.int64)]).T)
    # what the operator feels: the displayed force over how deep the master's handle
    # stands in the object, both at the master over the press's hold (a secant stiffness)
    stiffness = math.nan
    if master_penetration is not None and math.isfinite(t1):
        k = np.arange(min(len(master_penetration), len(f_display)))
        held = (k * dt_s >= t0) & (k * dt_s <= t1) & (master_penetration[: len(k)] > 0.0)
        if held.any():
            depth = float(np.mean(master_penetration[: len(k)][held]))
            shown = float(np.mean(np.hypot(*f_display[: len(k)][held].T)))
            stiffness = shown / depth if depth > 0.0 else math.nan
    out = {
        "force_error_rms_n": _rms(np.asarray(err)),
        "force_error_max_n": float(np.nanmax(err)) if len(err) else math.nan,
        "penetration_max_m": float(np.nanmax(penetration))
        if np.isfinite(penetration).any()
        else math.nan,
        "contact_force_mean_n": float(np.mean(mag[in_hold])) if in_hold.any() else math.nan,
        "display_force_mean_n": float(
            np.mean(np.hypot(*at_position(f_display, cmd_pos[in_hold]).T))
        )
        if in_hold.any()
        else math.nan,
        "contact_losses": losses,
        "contact_losses_late": late_losses,
        "contact_s": float(np.sum(touching)) * dt_s,
        "rfob_error_rms_n": _rms(np.asarray(hat_err)),
        "force_error_fb_rms_n": _rms(fb_err) if fb_err.size else math.nan,
        "displayed_stiffness_n_per_m": stiffness,
        "passivity_min_j": math.nan,
    }
    found = lookup(method)
    passivity = found.passivity if found is not None else PASSIVITY_NONE
    if passivity == PASSIVITY_OBSERVERS:
        both = np.concatenate([passivity_m[np.isfinite(passivity_m)],
                               passivity_s[np.isfinite(passivity_s)]])  # fmt: skip
        out["passivity_min_j"] = float(both.min()) if both.size else math.nan
    elif passivity == PASSIVITY_CHANNEL:
        n = min(len(passivity_m), len(passivity_s))
        stored = passivity_m[:n] - np.nan_to_num(passivity_s[:n])
        out["passivity_min_j"] = float(np.nanmin(stored)) if n else math.nan
    return out


def contact_stable(tracking: dict[str, Any], force: dict[str, Any], finished: bool) -> bool:
    """``stable`` with an object.

    The run finished, its states are finite, its motion does not grow over the final hold
    (:func:`grows`; without a final hold, it ended within ``STABLE_FINAL_ERROR_RAD`` of the
    master; the free-space error bound is left out: in contact the master may stand deeper
    than the slave), it did not bounce off in the second half of the press's hold (an
    impact may bounce; a sustained bounce is an unstable contact), and it stayed out of the
    object by less than ``STABLE_PENETRATION_M``.
    """
    aligned_max = tracking.get("delay_aligned_max_rad")
    final = tracking.get("final_aligned_error_rad")
    if aligned_max is None or final is None or not math.isfinite(aligned_max):
        return False
    basis = tracking.get("stability") or {}
    quiet = not grows(basis) if basis.get("basis") == "hold" else final < STABLE_FINAL_ERROR_RAD
    pen = force.get("penetration_max_m", math.nan)
    return bool(
        finished
        and quiet
        and force.get("contact_losses_late", 1) == 0
        and (pen < STABLE_PENETRATION_M or not math.isfinite(pen))
    )


def playout_summary(record: Any, period_s: float) -> dict[str, Any]:
    """What a station's playout did, from its last ``PlayoutState`` (totals).

    Keys: ``added_delay_s`` (mean time a released message waited beyond its arrival),
    ``late_fraction`` (arrived after their place was passed, of those received),
    ``skipped``, ``repeated``, ``interpolated``, ``reanchors``, ``duplicate``,
    ``hold_s`` (periods without a new position times the period), ``stretch_s`` (time the
    playout delay was moving), ``gaps`` and ``gap_max_s`` (its holds of at least
    ``receiver.reanchor_gap_s``, and the longest).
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
        "gaps": r.gaps,
        "gap_max_s": r.gap_max_ns / 1e9,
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
