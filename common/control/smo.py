r"""Sliding-mode predictor observer (SMO), Dikyar et al. 2010, section IV, eqs. (13)-(38).

Per joint, on the DOB-linearized slave ``dp/dt = w``, ``J dw/dt + b w = u(t - T1)`` (13)-(14),
with the delayed measurement ``p_d(t) = p(t - T2)``, ``w_d(t) = w(t - T2)``:

.. math::

    \dot{\hat p} = \hat w                                    (15)
    J \dot{\hat w} + b w_e = u + u_o                         (16)
    J \dot w_e = J \dot w_d - u_{oeq}                        (17)
    \dot p_e = w_e                                           (18)
    e = p_d - \hat p,\quad \sigma = \dot e + C e             (19), (20)
    u_{oeq} = J \dot w_d + b w_e - u + J C \dot e            (24)
    u_o = u_{oeq} + s K\,\mathrm{sgn}(\sigma)                (25)

The paper prints ``s = -1`` in (25); then ``d sigma/dt = +(K/J) sgn(sigma)`` and the observer
diverges. ``s = +1`` gives ``d sigma/dt = -(K/J) sgn(sigma)``, so ``V = sigma^2/2`` decreases
(``docs/method.md``, section 3). Both are available through ``switching_sign``; only ``+1`` is
a working observer.

Implementation without differentiating the measurement (``docs/method.md``, section 3):
substituting (24)-(25) into (16) gives ``d w_hat/dt = d w_d/dt + C de/dt + s (K/J) sgn(sigma)``,
so ``w_hat = w_d + eta`` with ``d eta/dt = -C eta + s (K/J) sgn(sigma)`` and ``de/dt = -eta``;
(24) into (17) gives ``J dw_e/dt = -b w_e + u + J C eta`` (26), the nominal model driven by
``u``, whose state ``(p_e, w_e)`` is the prediction of the slave at ``t + T1`` (Lemma 2,
eq. 36). The model part is discretized exactly (zero-order hold over the period).

``sgn`` may be replaced by ``sat(sigma/phi)`` (boundary layer ``phi``) against chattering.
"""

from __future__ import annotations

import math

import cython

from common.records import Int, Pair


@cython.dataclasses.dataclass
class SmoParams:
    """Constants of the per-joint SMO."""

    J: Pair  # nominal inertia J_s [kg m^2]
    b: Pair  # nominal viscous friction b_s [N m s/rad]
    slope_c: float  # C of eq. (20) [1/s]
    K: Pair  # switching gain of eq. (25) [N m]
    boundary_layer: float  # phi; 0 = pure signum [rad/s]
    switching_sign: Int  # +1 converges, -1 is eq. (25) as printed
    dt_s: float  # [s]
    # Exact ZOH of dp = w, J dw = -b w + v over dt:
    # w+ = alpha w + beta v, p+ = p + gamma w + delta v
    alpha: Pair
    beta: Pair
    gamma: Pair
    delta: Pair


@cython.dataclasses.dataclass
class SmoState:
    """Observer state per joint."""

    # p^_k minus the half trapezoid step of the next velocity sample: p^ integrates
    # w^ = w_d + eta with the trapezoidal rule over the sampled w_d (consistent with how a
    # sampled position follows its velocity), completed when that sample arrives. [rad]
    p_hat: Pair
    eta: Pair  # w^ - w_d [rad/s]
    p_e: Pair  # predicted slave position p(t + T1) [rad]
    w_e: Pair  # predicted slave velocity w(t + T1) [rad/s]


def zoh_coefficients(J: float, b: float, dt_s: float) -> tuple[float, float, float, float]:
    """Exact discretization of ``dp/dt = w``, ``J dw/dt = -b w + v`` with ``v`` held over dt.

    Returns:
        (alpha, beta, gamma, delta) with ``w+ = alpha w + beta v`` and
        ``p+ = p + gamma w + delta v``.
    """
    a = b / J
    if a * dt_s < 1e-9:
        return 1.0, dt_s / J, dt_s, 0.5 * dt_s * dt_s / J
    e = math.exp(-a * dt_s)
    one_minus = (1.0 - e) / a
    return e, one_minus / J, one_minus, (dt_s - one_minus) / (a * J)


def smo_params(
    J: Pair,
    b: Pair,
    slope_c: float,
    K: Pair,
    boundary_layer: float,
    dt_s: float,
    switching_sign: int = 1,
) -> SmoParams:
    """Build SMO constants for a 2-joint robot."""
    c0 = zoh_coefficients(J[0], b[0], dt_s)
    c1 = zoh_coefficients(J[1], b[1], dt_s)
    return SmoParams(
        J=(float(J[0]), float(J[1])),
        b=(float(b[0]), float(b[1])),
        slope_c=float(slope_c),
        K=(float(K[0]), float(K[1])),
        boundary_layer=float(boundary_layer),
        switching_sign=int(switching_sign),
        dt_s=float(dt_s),
        alpha=(c0[0], c1[0]),
        beta=(c0[1], c1[1]),
        gamma=(c0[2], c1[2]),
        delta=(c0[3], c1[3]),
    )


def smo_init(p0: Pair, w0: Pair = (0.0, 0.0)) -> SmoState:
    """Observer at rest on the slave's assumed initial state (paper: equal initial positions)."""
    return SmoState(p_hat=tuple(p0), eta=(0.0, 0.0), p_e=tuple(p0), w_e=tuple(w0))


@cython.ccall
def _switch(sigma: float, phi: float) -> float:
    s: float
    if phi <= 0.0:
        return 1.0 if sigma > 0.0 else (-1.0 if sigma < 0.0 else 0.0)
    s = sigma / phi
    return 1.0 if s > 1.0 else (-1.0 if s < -1.0 else s)


@cython.ccall
def smo_step(
    params: SmoParams, state: SmoState, u: Pair, p_d: Pair, w_d: Pair, advance: float = 1.0
) -> SmoState:
    """Advance the observer one period.

    Call order in a loop period: read ``state.p_e, state.w_e`` (prediction for the command
    being computed), compute ``u`` from them (eq. 37), then call this with that ``u`` and the
    newest delayed measurement.

    Args:
        params: constants from :func:`smo_params`.
        state: current observer state.
        u: control torque sent to the slave this period. [N m]
        p_d: newest delayed slave position p(t - T2). [rad]
        w_d: newest delayed slave velocity w(t - T2). [rad/s]
        advance: how far the measurement's time ``t - T2`` moved this period, in periods:
            1 at a constant delay, ``1 ± rate`` while the receiver's playout changes its
            delay, 0 while it holds (no new measurement). The observer part (15), (19)-(25)
            runs on the measurement's time, the prediction (26) on the master's.

    Returns:
        The next state.
    """
    C, dt, phi = params.slope_c, params.dt_s, params.boundary_layer
    sgn = float(params.switching_sign)
    J, K, alpha, beta, gamma, delta = (
        params.J,
        params.K,
        params.alpha,
        params.beta,
        params.gamma,
        params.delta,
    )
    p_hat_0, eta_0, p_e_0, w_e_0 = _joint_step(
        C, dt, phi, sgn, K[0] / J[0], J[0], alpha[0], beta[0], gamma[0], delta[0],
        state.p_hat[0], state.eta[0], state.p_e[0], state.w_e[0], u[0], p_d[0], w_d[0], advance,
    )  # fmt: skip
    p_hat_1, eta_1, p_e_1, w_e_1 = _joint_step(
        C, dt, phi, sgn, K[1] / J[1], J[1], alpha[1], beta[1], gamma[1], delta[1],
        state.p_hat[1], state.eta[1], state.p_e[1], state.w_e[1], u[1], p_d[1], w_d[1], advance,
    )  # fmt: skip
    return SmoState((p_hat_0, p_hat_1), (eta_0, eta_1), (p_e_0, p_e_1), (w_e_0, w_e_1))


@cython.ccall
def _joint_step(
    C: float,
    dt: float,
    phi: float,
    sgn: float,
    gain: float,
    J: float,
    alpha: float,
    beta: float,
    gamma: float,
    delta: float,
    p_hat: float,
    eta: float,
    p_e: float,
    w_e: float,
    u: float,
    p_d: float,
    w_d: float,
    advance: float,
) -> tuple[float, float, float, float]:
    """:func:`smo_step` for one joint: the next (p_hat, eta, p_e, w_e).

    ``gain`` is K/J; the observer steps ``advance * dt`` of the measurement's time and its
    correction enters the prediction at that rate; the other arguments are the joint's
    fields of the parameters, state and inputs of :func:`smo_step`.
    """
    dt_obs = advance * dt
    half = 0.5 * dt_obs
    p_hat_k = p_hat + half * w_d  # complete the trapezoid: p^_k
    sigma = -eta + C * (p_d - p_hat_k)  # (19)-(21): e = p_d - p^, de/dt = -eta
    # eta' = -C eta + s (K/J) sgn(sigma)   (from (16), (24), (25))
    eta_next = eta + dt_obs * (-C * eta + sgn * gain * _switch(sigma, phi))
    p_hat_next = p_hat_k + dt_obs * eta + half * w_d  # (15), w^ = w_d + eta
    # (26): J w_e' = -b w_e + u + J C eta, exact ZOH (the correction at the observer's rate)
    v = u + advance * J * C * eta
    return p_hat_next, eta_next, p_e + gamma * w_e + delta * v, alpha * w_e + beta * v


def sliding_variable(params: SmoParams, state: SmoState, p_d: Pair, w_d: Pair) -> Pair:
    """Sliding variable sigma = de/dt + C e of eq. (20) at the current measurement. [rad/s]"""
    C, half = params.slope_c, 0.5 * params.dt_s
    return (
        -state.eta[0] + C * (p_d[0] - state.p_hat[0] - half * w_d[0]),
        -state.eta[1] + C * (p_d[1] - state.p_hat[1] - half * w_d[1]),
    )
