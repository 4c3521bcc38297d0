"""Operator references: what the operator intends to draw with the master's handle.

References are handle paths in the robot's workspace, sampled at the loop rate and mapped to
joint space through the robot's inverse kinematics:

* ``five``: the "number 5" open curve the operator draws in the paper's experiment (Fig. 8):
  top bar right to left, the stem down, then the bowl, each stroke with a minimum-jerk speed
  profile (a hand slows down at corners), then a final hold.
* ``circle``: one lap of a circle with a minimum-jerk phase, then a hold.
* ``step``: handle steps between four points (each smoothed over 0.3 s), then a hold.
* ``press``: the contact task. From the workspace centre the hand approaches a surface along
  its normal, moves its intended position past it so that its spring asks for the target
  force once the handle rests on the surface, holds, and retracts to the start, then holds
  still. The hand's intended position is the reference; what it feels comes through the
  master (:mod:`common.control.operator`).

The operator's hand (:mod:`common.control.operator`) pulls the master handle along the
reference.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from common.errors import UserError

# Shape of the number 5 in a unit box (x to the right, y up), strokes in drawing order.
_FIVE_TOP = ((0.32, 0.5), (-0.28, 0.5))
_FIVE_STEM = ((-0.28, 0.5), (-0.25, -0.027))
_FIVE_BOWL_CENTER = (-0.02, -0.22)
_FIVE_BOWL_RADIUS = 0.3
_FIVE_BOWL_FROM_DEG = 140.0
_FIVE_BOWL_TO_DEG = -150.0
# Height of the drawn shape as a fraction of the workspace box height. [-]
_SHAPE_FILL = 0.6
# Smoothing time of each step of the "step" reference. [s]
_STEP_RAMP_S = 0.3


class Reference(NamedTuple):
    """A reference sampled every ``dt_s``; index k holds time k * dt_s."""

    kind: str
    dt_s: float
    x_m: np.ndarray  # (N, 2) handle position [m]
    dx_m_s: np.ndarray  # (N, 2) handle velocity [m/s]
    q_rad: np.ndarray  # (N, 2) joint angles through IK [rad]
    motion_end_s: float  # time the final hold starts [s]
    # press: the time span in which the hand holds its press [s] (NaN, NaN otherwise)
    hold_window_s: tuple = (math.nan, math.nan)

    @property
    def duration_s(self) -> float:
        """Total length including the final hold. [s]"""
        return (len(self.x_m) - 1) * self.dt_s

    def index(self, t_s: float) -> int:
        """Sample index for time t (held at the last sample after the end)."""
        k = int(t_s / self.dt_s + 0.5)
        return min(max(k, 0), len(self.x_m) - 1)


def minimum_jerk(tau: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Minimum-jerk profile s(tau) = 10 tau^3 - 15 tau^4 + 6 tau^5 and ds/dtau on [0, 1]."""
    t = np.clip(tau, 0.0, 1.0)
    s = t**3 * (10.0 - 15.0 * t + 6.0 * t * t)
    ds = 30.0 * t * t * (1.0 - t) ** 2
    return s, ds


def _polyline_stroke(points: np.ndarray) -> tuple[np.ndarray, float]:
    seg = np.diff(points, axis=0)
    length = float(np.sum(np.hypot(seg[:, 0], seg[:, 1])))
    return points, length


def _five_strokes() -> list[np.ndarray]:
    """Dense point lists of the three strokes of the number 5 in the unit box."""
    top = np.linspace(_FIVE_TOP[0], _FIVE_TOP[1], 200)
    stem = np.linspace(_FIVE_STEM[0], _FIVE_STEM[1], 200)
    a = np.radians(np.linspace(_FIVE_BOWL_FROM_DEG, _FIVE_BOWL_TO_DEG, 600))
    cx, cy = _FIVE_BOWL_CENTER
    bowl = np.column_stack([cx + _FIVE_BOWL_RADIUS * np.cos(a), cy + _FIVE_BOWL_RADIUS * np.sin(a)])
    bowl[0] = stem[-1]  # join exactly
    return [top, stem, bowl]


def _sample_strokes(
    strokes: list[np.ndarray], t: np.ndarray, t0: float, draw_s: float
) -> tuple[np.ndarray, np.ndarray]:
    """Positions and velocities along strokes, each with its own minimum-jerk profile.

    Stroke durations are proportional to their lengths.
    """
    lengths = []
    cum = []
    for pts in strokes:
        d = np.hypot(*np.diff(pts, axis=0).T)
        c = np.concatenate([[0.0], np.cumsum(d)])
        cum.append(c)
        lengths.append(c[-1])
    total = sum(lengths)
    x = np.repeat(strokes[0][:1], len(t), axis=0).astype(float)
    dx = np.zeros_like(x)
    start = t0
    for pts, c, length in zip(strokes, cum, lengths, strict=True):
        dur = draw_s * length / total
        tau = (t - start) / dur
        active = tau >= 0.0
        s, ds = minimum_jerk(tau)
        arc = s * length
        for j in (0, 1):
            xi = np.interp(arc, c, pts[:, j])
            slope = np.gradient(pts[:, j], c)
            vi = np.interp(arc, c, slope) * ds * length / dur
            x[active, j] = xi[active]
            dx[active, j] = np.where(tau[active] <= 1.0, vi[active], 0.0)
        start += dur
    return x, dx


class Press(NamedTuple):
    """The press task: where the surface is and what the hand asks of it."""

    point_m: tuple[float, float]  # a point of the surface [m]
    normal: tuple[float, float]  # its outward unit normal [-]
    depth_m: float  # the intended position beyond the surface, target force / K_h [m]
    speed_m_s: float  # approach and retract speed [m/s]
    press_s: float  # time to move the intended position from the surface to its depth [s]
    hold_s: float  # time the press is held [s]


def press_path(
    press: Press, start: np.ndarray, t: np.ndarray, lead_s: float
) -> tuple[np.ndarray, np.ndarray, float, tuple[float, float]]:
    """The press task's intended positions and velocities at times ``t``.

    Returns:
        ``(x, dx, motion_end_s, hold_window_s)``.
    """
    n = np.asarray(press.normal, dtype=float)
    gap = float(-n @ (np.asarray(press.point_m) - start))  # start to surface along -n
    if gap <= 0.0:
        raise UserError("the press starts inside the object: move the surface or its normal")
    approach_s = gap / press.speed_m_s
    back_s = (gap + press.depth_m) / press.speed_m_s
    # distance travelled along -n at each phase boundary
    phases = [
        (lead_s, 0.0),
        (lead_s + approach_s, gap),
        (lead_s + approach_s + press.press_s, gap + press.depth_m),
        (lead_s + approach_s + press.press_s + press.hold_s, gap + press.depth_m),
        (lead_s + approach_s + press.press_s + press.hold_s + back_s, 0.0),
    ]
    d = np.zeros_like(t)
    dd = np.zeros_like(t)
    for (t0, d0), (t1, d1) in zip(phases, phases[1:], strict=False):
        if t1 <= t0:
            continue
        s, ds = minimum_jerk((t - t0) / (t1 - t0))
        active = t >= t0
        d[active] = d0 + s[active] * (d1 - d0)
        dd[active] = ds[active] * (d1 - d0) / (t1 - t0)
    x = start[None, :] - d[:, None] * n[None, :]
    dx = -dd[:, None] * n[None, :]
    hold = (phases[2][0], phases[3][0])
    return x, dx, phases[-1][0], hold


def make_reference(
    kind: str,
    robot: object,
    *,
    dt_s: float,
    draw_s: float = 20.0,
    lead_s: float = 1.0,
    hold_s: float = 6.0,
    scale: float = 1.0,
    max_samples: int | None = None,
    press: Press | None = None,
) -> Reference:
    """Sample a reference for ``robot`` (needs ``workspace_box_m`` and ``inverse_kinematics``).

    Args:
        kind: "five", "circle" or "step".
        robot: a :class:`common.model.robots.Robot`.
        dt_s: sample period. [s]
        draw_s: duration of the motion. [s]
        lead_s: still time before the motion. [s]
        hold_s: still time after the motion. [s]
        scale: size relative to the default (fills 60 % of the workspace box height). [-]
        max_samples: sample only the first this many (a run shorter than the reference);
            each sample is computed on its own, so they equal those of the whole reference.
        press: the press task (``kind`` "press"; its duration replaces ``draw_s``).

    Raises:
        UserError: unknown kind, or a point outside the reachable workspace.
    """
    x_min, x_max, y_min, y_max = robot.workspace_box_m
    cx, cy = 0.5 * (x_min + x_max), 0.5 * (y_min + y_max)
    size = _SHAPE_FILL * scale * min(y_max - y_min, x_max - x_min)
    hold_window = (math.nan, math.nan)
    if kind == "press":
        if press is None:
            raise UserError("the press reference needs a surface ([environment] kind wall or soft)")
        start = np.array([cx, cy])
        _, _, motion_end, hold_window = press_path(press, start, np.zeros(1), lead_s)
        draw_s = motion_end - lead_s
    n = int(round((lead_s + draw_s + hold_s) / dt_s)) + 1
    if max_samples is not None:
        n = max(1, min(n, max_samples))
    t = np.arange(n) * dt_s
    if kind == "five":
        strokes = [
            np.column_stack([cx + size * p[:, 0], cy + size * p[:, 1]]) for p in _five_strokes()
        ]
        x, dx = _sample_strokes(strokes, t, lead_s, draw_s)
    elif kind == "circle":
        r = 0.35 * size
        s, ds = minimum_jerk((t - lead_s) / draw_s)
        phase = 2.0 * math.pi * s
        dphase = 2.0 * math.pi * ds / draw_s
        x = np.column_stack([cx + r * np.cos(phase), cy + r * np.sin(phase)])
        dx = np.column_stack([-r * np.sin(phase) * dphase, r * np.cos(phase) * dphase])
    elif kind == "step":
        h = 0.3 * size
        targets = np.array([[cx, cy], [cx + h, cy], [cx + h, cy + h], [cx, cy + h], [cx, cy]])
        x = np.repeat(targets[:1], n, axis=0).astype(float)
        dx = np.zeros_like(x)
        seg = draw_s / (len(targets) - 1)
        for i in range(1, len(targets)):
            s, ds = minimum_jerk((t - lead_s - (i - 1) * seg) / _STEP_RAMP_S)
            active = t >= lead_s + (i - 1) * seg
            delta = targets[i] - targets[i - 1]
            x[active] = targets[i - 1] + s[active, None] * delta
            dx[active] = ds[active, None] * delta / _STEP_RAMP_S
    elif kind == "press":
        x, dx, _, _ = press_path(press, start, t, lead_s)
    else:
        raise UserError(f"unknown reference '{kind}' (choose from five, circle, step, press)")
    q = robot.inverse_kinematics_batch(x)
    return Reference(kind, dt_s, x, dx, q, lead_s + draw_s, hold_window)
