r"""Force reflection: the slave's force estimate, the wave and TDPA ports, the environment model.

The pieces the contact methods of :mod:`common.control.controllers` (``pf``, ``wave``,
``tdpa``, ``smo-fr``) and the slave's law (:mod:`common.station.slave`) share. Everything is
per joint in joint space (both devices have the same kinematics, so a joint torque on the
slave is displayed as the same joint torque on the master); forces at the handle are
``F = J^{-T} tau``. See ``docs/force.md``.

**Reaction force observer** (Murakami, Yu, Ohnishi, IEEE TIE 40(2) 1993). The slave's DOB
estimates every torque beyond its nominal model, contact included:
``tau_hat = M a + h + b dq - (J_n a + b_n dq) - tau_e``. Removing what the model knows,

.. math::

    \hat\tau_e = [M(q) a + h(q, \dot q) + b \dot q - (J_n a + b_n \dot q)] - \hat\tau_{dis},

with ``a`` the measured acceleration over the last period, leaves the environment's torque,
low-pass filtered at its own cut-off.

**Wave variables** (Niemeyer & Slotine, IEEE JOE 16(1) 1991): with wave impedance ``b``,
``u = (b dx + F)/sqrt(2b)``, ``v = (b dx - F)/sqrt(2b)``; the master sends
``u_m = sqrt(2b) dq_m - v_m`` and feels ``F_m = b dq_m - sqrt(2b) v_m``; the slave moves its
reference at ``dx_sd = (sqrt(2b) u_s - F_s)/b`` and returns ``v_s = u_s - sqrt(2/b) F_s``.
The channel is passive for any constant delay: the power entering it, ``F dx =
(u^2 - v^2)/2`` at each end, is stored in the waves in flight. Under the receiver's playout,
which warps time by its rate ``1 - dT/dt``, received waves are scaled by ``sqrt(rate)``
(Lozano, Chopra, Spong 2002: ``f^2 <= 1 - dT/dt``), so a playout that holds or stretches
injects no energy; the slave low-pass filters the waves it receives (a filter with
``|H| <= 1`` keeps the channel passive, Niemeyer & Slotine) against the reflections that make
a stiff contact chatter. The slave's reference also drifts slowly toward the master's
delayed position (the position drift of wave variables; not passive, documented).

**TDPA** (Hannaford & Ryu, IEEE TRA 18(1) 2002; Ryu, Artigas, Preusche, Mechatronics 20
2010), position-force: each port counts the energy that entered (``E_in``) and left
(``E_out``) the network there, sends its ``E_in`` to the other side, and its passivity
observer ``W = E_in(remote, delayed) - E_out + E_PC`` must stay non-negative; when it would
go negative, the passivity controller dissipates exactly ``-W``: damping on the master's
displayed force (impedance type), a velocity change on the slave's reference (admittance
type).
"""

from __future__ import annotations

import math

import cython

from common.records import ZERO, Pair

# Below this squared flow the passivity controllers do not act (no division by ~0).
PC_MIN_FLOW2 = 1e-10


@cython.dataclasses.dataclass(frozen=True)
class FeedbackForce:
    """The force-reflection part of a feedback message, as the master plays it."""

    tau_ext_hat_nm: Pair  # the slave's estimate of the environment's joint torque [N m]
    f_ext_hat_n: Pair  # the same at the handle [N]
    x_m: Pair  # the slave's handle position [m]
    wave_v: Pair  # wave variable v_s [sqrt(N m rad/s)]
    energy_j: float  # TDPA: energy that entered the network at the slave [J]


NO_FEEDBACK_FORCE = FeedbackForce(ZERO, ZERO, (math.nan, math.nan), ZERO, 0.0)


@cython.dataclasses.dataclass
class SlaveForceState:
    """The slave's force estimate and port between periods."""

    tau_ext_hat: Pair  # filtered estimate of the environment's joint torque [N m]
    f_ext_hat: Pair  # the same at the handle [N]
    dq_prev: Pair  # last period's velocity sample (acceleration estimate) [rad/s]
    q_sd: Pair  # wave / TDPA: the slave's reference position [rad]
    port_on: bool  # q_sd follows a port (else it is reset to the position on entry)
    e_in: float  # TDPA: energy into the network at the slave so far [J]
    e_out: float  # TDPA: energy out of the network at the slave so far [J]
    e_pc: float  # TDPA: energy dissipated by the slave's passivity controller [J]
    observer_j: float  # TDPA: the passivity observer W_S; wave: energy out of the channel [J]
    wave_v: Pair  # wave: v_s sent back
    wave_u: Pair  # wave: the received wave after the slave's low-pass (|H| <= 1: passive)


def slave_force_init(dq0: Pair) -> SlaveForceState:
    """Nothing touched, nothing exchanged."""
    return SlaveForceState(ZERO, ZERO, dq0, ZERO, False, 0.0, 0.0, 0.0, math.nan, ZERO, ZERO)


@cython.ccall
def handle_force(j: tuple, tau: Pair) -> tuple:
    """``F = J^{-T} tau`` for ``j = (J11, J12, J21, J22)`` [N] (NaN at a singular J)."""
    j11: float = j[0]
    j12: float = j[1]
    j21: float = j[2]
    j22: float = j[3]
    det: float = j11 * j22 - j12 * j21
    if det == 0.0 or not math.isfinite(det):
        return (math.nan, math.nan)
    t0: float = tau[0]
    t1: float = tau[1]
    # J^T = [[J11, J21], [J12, J22]], inverse / det = [[J22, -J21], [-J12, J11]]
    return ((j22 * t0 - j21 * t1) / det, (-j12 * t0 + j11 * t1) / det)


@cython.ccall
def joint_torque(j: tuple, f: Pair) -> tuple:
    """``tau = J^T F`` [N m]."""
    f0: float = f[0]
    f1: float = f[1]
    return (j[0] * f0 + j[2] * f1, j[1] * f0 + j[3] * f1)


@cython.ccall
def rfob_step(
    model: object,
    J_nom: Pair,
    b_nom: Pair,
    dt_s: float,
    pole: float,
    prev: Pair,
    q: Pair,
    dq: Pair,
    dq_prev: Pair,
    tau_dis_hat: Pair,
) -> tuple:
    """The reaction force observer's next filtered estimate of the environment's torque.

    Args:
        model: the slave's model (a :class:`common.model.robots.Robot`).
        J_nom: nominal inertia per joint. [kg m^2]
        b_nom: nominal viscous friction per joint. [N m s/rad]
        dt_s: loop period. [s]
        pole: ``exp(-g_r dt)`` of its low-pass.
        prev: the last estimate. [N m]
        q: joint angles now. [rad]
        dq: joint velocities now. [rad/s]
        dq_prev: joint velocities a period ago. [rad/s]
        tau_dis_hat: the DOB's estimate explaining ``dq``. [N m]

    Returns:
        The estimate of the environment's joint torque. [N m]
    """
    a0: float = (dq[0] - dq_prev[0]) / dt_s
    a1: float = (dq[1] - dq_prev[1]) / dt_s
    tm0: float
    tm1: float
    tm0, tm1 = model.model_torque(q[0], q[1], dq[0], dq[1], a0, a1)
    raw0: float = tm0 - (J_nom[0] * a0 + b_nom[0] * dq[0]) - tau_dis_hat[0]
    raw1: float = tm1 - (J_nom[1] * a1 + b_nom[1] * dq[1]) - tau_dis_hat[1]
    return (pole * prev[0] + (1.0 - pole) * raw0, pole * prev[1] + (1.0 - pole) * raw1)


@cython.ccall
def wave_slave(
    b: Pair,
    u: Pair,
    x_sd: Pair,
    q_ref: Pair,
    q: Pair,
    dq: Pair,
    kp: Pair,
    kd: Pair,
    drift_rate: float,
    dt_s: float,
) -> tuple:
    """The slave's wave port for one period (per joint, impedance ``b[i]``).

    Its PD ``F_s = kp (x_sd - q) + kd (dx_sd - dq)`` and the wave relation
    ``dx_sd = (sqrt(2b) u - F_s)/b`` are solved together; the reference also drifts toward
    the master's delayed position at ``drift_rate`` (the position drift of wave variables).

    Returns:
        ``(F_s, dx_sd, v_s, x_sd next)``: the PD torque [N m], the reference velocity
        [rad/s], the returned wave and the next reference [rad].
    """
    out_f = [0.0, 0.0]
    out_v = [0.0, 0.0]
    out_w = [0.0, 0.0]
    out_x = [0.0, 0.0]
    for i in (0, 1):
        bi: float = b[i]
        r2b: float = math.sqrt(2.0 * bi)
        r2_b: float = math.sqrt(2.0 / bi)
        w: float = (r2b * u[i] - kp[i] * (x_sd[i] - q[i]) + kd[i] * dq[i]) / (bi + kd[i])
        f: float = kp[i] * (x_sd[i] - q[i]) + kd[i] * (w - dq[i])
        out_f[i] = f
        out_w[i] = w
        out_v[i] = u[i] - r2_b * f
        out_x[i] = x_sd[i] + dt_s * (w + drift_rate * (q_ref[i] - x_sd[i]))
    return (
        (out_f[0], out_f[1]),
        (out_w[0], out_w[1]),
        (out_v[0], out_v[1]),
        (out_x[0], out_x[1]),
    )


@cython.ccall
def wave_master(b: Pair, v: Pair, dq_m: Pair, matched: bool) -> tuple:
    """The master's wave port, per joint with impedance ``b[i]``: ``(F_m, u_m, dx_p)``.

    ``F_m`` is the force on the master's port (the master displays ``-F_m``), ``u_m`` the
    wave it sends, ``dx_p`` the port's velocity (the channel's power there is
    ``F_m . dx_p = (u^2 - v^2)/2``).

    Unmatched, the port moves with the master (``dx_p = dq_m``): ``F_m = b dq_m - sqrt(2b) v``,
    ``u_m = sqrt(2b) dq_m - v``, so a master held still reflects every wave it receives
    (``u_m = -v``). ``matched`` puts a damper ``b`` between the master and the port
    (Niemeyer & Slotine, IJRR 23(9) 2004, impedance matching): the port then presents ``b``
    to the channel and reflects nothing, ``F_m = b dq_m / 2 - sqrt(b/2) v``,
    ``u_m = sqrt(b/2) dq_m``, ``dx_p = dq_m / 2 + v / sqrt(2b)``; the damper dissipates
    ``F_m (dq_m - dx_p) = b (dq_m - dx_p)^2 >= 0``. Without it, under a long delay the waves
    bounce between a gripped master and a free slave as a slowly decaying oscillation.
    """
    b0: float = b[0]
    b1: float = b[1]
    if matched:
        h0: float = math.sqrt(0.5 * b0)
        h1: float = math.sqrt(0.5 * b1)
        return (
            (0.5 * b0 * dq_m[0] - h0 * v[0], 0.5 * b1 * dq_m[1] - h1 * v[1]),
            (h0 * dq_m[0], h1 * dq_m[1]),
            (
                0.5 * dq_m[0] + v[0] / math.sqrt(2.0 * b0),
                0.5 * dq_m[1] + v[1] / math.sqrt(2.0 * b1),
            ),
        )
    r0: float = math.sqrt(2.0 * b0)
    r1: float = math.sqrt(2.0 * b1)
    return (
        (b0 * dq_m[0] - r0 * v[0], b1 * dq_m[1] - r1 * v[1]),
        (r0 * dq_m[0] - v[0], r1 * dq_m[1] - v[1]),
        dq_m,
    )


@cython.ccall
def tdpa_port(
    force: Pair,
    flow: Pair,
    e_in: float,
    e_out: float,
    e_pc: float,
    remote_e_in: float,
    dt_s: float,
) -> tuple:
    """One port of the time-delay power network for one period.

    The power entering the network here is ``force . flow``; ``W = remote_e_in - E_out +
    E_PC`` is the passivity observer after this period's energies are counted.

    Returns:
        ``(e_in, e_out, W, dissipate)``: the new counters, the observer, and the energy the
        passivity controller must dissipate this period (``-W`` if ``W < 0``, else 0); the
        caller adds it to its ``E_PC`` (then ``W`` is 0).
    """
    p: float = force[0] * flow[0] + force[1] * flow[1]
    if p > 0.0:
        e_in += p * dt_s
    else:
        e_out -= p * dt_s
    w: float = remote_e_in - e_out + e_pc
    return e_in, e_out, w, (-w if w < 0.0 else 0.0)


@cython.ccall
def damping_for(energy: float, flow: Pair, dt_s: float) -> float:
    """The coefficient that dissipates ``energy`` over one period at ``flow``: E/(dt |flow|^2)."""
    f2: float = flow[0] * flow[0] + flow[1] * flow[1]
    if energy <= 0.0 or f2 < PC_MIN_FLOW2:
        return 0.0
    return energy / (dt_s * f2)


# --------------------------------------------------------------------------- smo-fr


@cython.dataclasses.dataclass
class SurfaceEstimate:
    """smo-fr: the master's model of the slave's environment (a planar surface).

    The contact force along the normal is fitted as ``f = k (s_w - s)`` with ``s = n . x``
    (recursive least squares with forgetting over the delayed contact samples, in
    coordinates centred on the first contact), and the surface the master renders moves
    toward the fit at a bounded rate.
    """

    seen: bool  # a contact was observed
    normal: Pair  # outward normal, the mean direction of the contact force [-]
    s0: float  # n . x of the first contact [m]
    theta: tuple  # (c0, c1): f = c0 + c1 (s - s0)
    p: tuple  # RLS covariance (p00, p01, p11)
    k: float  # fitted stiffness [N/m]
    s_w: float  # fitted surface, n . x [m]
    s_shown: float  # the surface rendered now, n . x [m]


NO_SURFACE = SurfaceEstimate(False, (0.0, 0.0), 0.0, (0.0, 0.0), (0.0, 0.0, 0.0), 0.0, 0.0, 0.0)
# RLS forgetting factor per sample, and the initial covariance of (c0 [N], c1 [N/m]).
RLS_FORGET = 0.999
RLS_P0 = (100.0, 0.0, 1e8)


@cython.ccall
def surface_update(
    est: SurfaceEstimate,
    x: Pair,
    f: Pair,
    x_now: Pair,
    x_model: Pair,
    threshold_n: float,
    k_min: float,
    k_max: float,
    rate_m_per_period: float,
) -> SurfaceEstimate:
    """Fold one delayed feedback sample into the estimate.

    ``x`` is the slave's handle [m] and ``f`` its estimated force [N] of that sample;
    ``x_now`` and ``x_model`` are where the rendered handle and the model's handle are now
    [m]: a new surface appears no deeper than either, so neither the displayed force nor
    the model's jumps.
    """
    f0: float = f[0]
    f1: float = f[1]
    mag: float = math.hypot(f0, f1)
    if not (mag > threshold_n and math.isfinite(x[0]) and math.isfinite(x[1])):
        return _relax(est, rate_m_per_period)
    if not est.seen:
        n = (f0 / mag, f1 / mag)
        s0: float = n[0] * x[0] + n[1] * x[1]
        k0: float = math.sqrt(k_min * k_max)
        # prior: the surface where the contact was first seen, a geometric-mean stiffness
        theta0 = (mag, -k0)
        s_now: float = n[0] * x_now[0] + n[1] * x_now[1]
        s_model: float = n[0] * x_model[0] + n[1] * x_model[1]
        shown: float = s0
        if s_now < shown:
            shown = s_now
        if s_model < shown:
            shown = s_model
        return SurfaceEstimate(True, n, s0, theta0, RLS_P0, k0, s0 + mag / k0, shown)
    # the normal: a slowly updated mean of the force direction
    g: float = 0.01
    nx: float = (1.0 - g) * est.normal[0] + g * f0 / mag
    ny: float = (1.0 - g) * est.normal[1] + g * f1 / mag
    nn: float = math.hypot(nx, ny)
    n = (nx / nn, ny / nn)
    y: float = n[0] * f0 + n[1] * f1
    z: float = (n[0] * x[0] + n[1] * x[1]) - est.s0
    p00: float = est.p[0]
    p01: float = est.p[1]
    p11: float = est.p[2]
    # gain = P phi / (lambda + phi' P phi), phi = (1, z)
    pp0: float = p00 + p01 * z
    pp1: float = p01 + p11 * z
    den: float = RLS_FORGET + pp0 + pp1 * z
    g0: float = pp0 / den
    g1: float = pp1 / den
    err: float = y - (est.theta[0] + est.theta[1] * z)
    c0: float = est.theta[0] + g0 * err
    c1: float = est.theta[1] + g1 * err
    p00 = (p00 - g0 * pp0) / RLS_FORGET
    p01 = (p01 - g0 * pp1) / RLS_FORGET
    p11 = (p11 - g1 * pp1) / RLS_FORGET
    k: float = -c1
    if k < k_min:
        k = k_min
    elif k > k_max:
        k = k_max
    s_w: float = est.s0 + c0 / k
    out = SurfaceEstimate(True, n, est.s0, (c0, c1), (p00, p01, p11), k, s_w, est.s_shown)
    return _relax(out, rate_m_per_period)


@cython.ccall
def _relax(est: SurfaceEstimate, step: float) -> SurfaceEstimate:
    """Move the rendered surface toward the fitted one by at most ``step`` [m]."""
    if not est.seen or est.s_shown == est.s_w:
        return est
    d: float = est.s_w - est.s_shown
    if d > step:
        d = step
    elif d < -step:
        d = -step
    return SurfaceEstimate(
        est.seen, est.normal, est.s0, est.theta, est.p, est.k, est.s_w, est.s_shown + d
    )


@cython.ccall
def surface_force(est: SurfaceEstimate, x0: float, x1: float) -> tuple:
    """The rendered surface's force at the handle position ``(x0, x1)`` [N] (never pulls)."""
    if not est.seen:
        return ZERO
    n0: float = est.normal[0]
    n1: float = est.normal[1]
    depth: float = est.s_shown - (n0 * x0 + n1 * x1)
    if depth <= 0.0:
        return ZERO
    f: float = est.k * depth
    return (f * n0, f * n1)
