r"""Joint disturbance observer (DOB), Dikyar et al. 2010, section III, eqs. (4)-(12).

Per joint the robot is seen as the nominal plant ``J_nom dw/dt + b_nom w + tau_dis = tau``
(eq. 6) and the total disturbance is estimated with the low-pass ``G(s) = g / (s + g)``
(the paper prints ``g/(s+a)`` but uses ``g`` as the cut-off):

.. math::

    \hat\tau_{dis}(s) = G(s)\,(\tau(s) - b_{nom} w(s)) - (1 - G(s))\, g J_{nom} w(s)
                      = G(s)\,[\tau + (g J_{nom} - b_{nom}) w] - g J_{nom} w      (10)

Adding the estimate to the input, ``tau = tau_ref + tau_hat`` (Lemma 1), leaves the nominal
plant ``J_nom dw/dt + b_nom w = tau_ref`` below ``g`` (eq. 12).

Discretization at the loop period Ts, exact for the nominal plant: over one period with the
torque held, ``J dw/dt + b w = tau - tau_dis`` gives exactly
``w_k = alpha w_{k-1} + beta (tau_{k-1} - tau_dis)`` with ``alpha = exp(-b Ts / J)``,
``beta = (1 - alpha) / b``. The disturbance that explains the newest sample,
``d_k = tau_{k-1} - (w_k - alpha w_{k-1}) / beta``, is the discrete counterpart of
``tau - J dw/dt - b w`` that (10) low-pass filters, and ``G`` is applied with its exact pole
``a = exp(-g Ts)``: ``tau_hat_k = a tau_hat_{k-1} + (1 - a) d_k``. For the nominal plant
``d_k = 0`` exactly, and a constant disturbance is estimated as ``(1 - a^k) tau_dis`` for any
``g Ts`` (no ringing at the paper's g = 1000 rad/s with Ts = 1 ms). There is no algebraic
loop: ``tau_{k-1}`` is the torque that produced ``w_k``.

With a computation delay of ``d`` periods (``sensors.compute_delay_periods``: the torque
computed in a period reaches the motor ``d`` periods later) the torque that produced ``w_k``
is the one computed ``d`` periods before ``tau_{k-1}``: the DOB keeps the last ``d``
torques it was given and pairs each velocity with the one that acted.
"""

from __future__ import annotations

import math

import cython

from common.records import Int, Pair


@cython.dataclasses.dataclass
class DobParams:
    """Constants of one robot's DOBs (one per joint)."""

    J_nom: Pair  # nominal inertia per joint [kg m^2]
    b_nom: Pair  # nominal viscous friction per joint [N m s/rad]
    cutoff_rad_s: float  # g [rad/s]
    dt_s: float  # loop period Ts [s]
    pole: float  # exp(-g Ts) [-]
    alpha: Pair  # exp(-b Ts / J) [-]
    inv_beta: Pair  # b / (1 - alpha) [N m s/rad]
    delay_periods: Int  # computation delay d between a torque and the motor [-]


@cython.dataclasses.dataclass
class DobState:
    """Estimate and the previous velocity sample, per joint."""

    tau_hat: Pair  # [N m]
    dq_prev: Pair  # [rad/s]
    # the last delay_periods torques given, not yet at the motor, oldest first [N m]
    pending: tuple


def dob_params(
    J_nom: Pair, b_nom: Pair, cutoff_rad_s: float, dt_s: float, delay_periods: int = 0
) -> DobParams:
    """Precompute the DOB constants.

    Args:
        J_nom: nominal inertia per joint. [kg m^2]
        b_nom: nominal viscous friction per joint. [N m s/rad]
        cutoff_rad_s: cut-off g of G(s) = g/(s+g). [rad/s]
        dt_s: loop period. [s]
        delay_periods: periods between a computed torque and the motor (module docstring).
    """
    alpha = []
    inv_beta = []
    for J, b in zip(J_nom, b_nom, strict=True):
        a = b / J
        if a * dt_s < 1e-9:
            alpha.append(1.0)
            inv_beta.append(J / dt_s)
        else:
            e = math.exp(-a * dt_s)
            alpha.append(e)
            inv_beta.append(b / (1.0 - e))
    return DobParams(
        J_nom=(float(J_nom[0]), float(J_nom[1])),
        b_nom=(float(b_nom[0]), float(b_nom[1])),
        cutoff_rad_s=float(cutoff_rad_s),
        dt_s=float(dt_s),
        pole=math.exp(-cutoff_rad_s * dt_s),
        alpha=(alpha[0], alpha[1]),
        inv_beta=(inv_beta[0], inv_beta[1]),
        delay_periods=int(delay_periods),
    )


def dob_init(params: DobParams, dq: Pair) -> DobState:
    """State with no disturbance estimated yet and ``dq`` as the last velocity sample."""
    return DobState(
        tau_hat=(0.0, 0.0),
        dq_prev=(float(dq[0]), float(dq[1])),
        pending=((0.0, 0.0),) * params.delay_periods,
    )


@cython.ccall
def dob_step(params: DobParams, state: DobState, tau_applied_prev: Pair, dq: Pair) -> tuple:
    """Advance the DOB one period and return the disturbance estimate, eq. (10).

    Args:
        params: constants from :func:`dob_params`.
        state: previous state.
        tau_applied_prev: total torque computed for the last period (reference plus
            compensation, plus any *measured* external torque); with a computation delay
            the one that acted is taken from the DOB's pending torques. [N m]
        dq: newest joint velocity sample. [rad/s]

    Returns:
        The new state and the estimate tau_dis_hat per joint. [N m]
    """
    # Annotated locals are C doubles when the module is compiled (setup.py).
    a: float = params.pole
    al0: float = params.alpha[0]
    al1: float = params.alpha[1]
    ib0: float = params.inv_beta[0]
    ib1: float = params.inv_beta[1]
    v0: float = dq[0]
    v1: float = dq[1]
    acted = tau_applied_prev
    pending = state.pending
    if params.delay_periods > 0:
        pending = pending + (tau_applied_prev,)
        acted = pending[0]
        pending = pending[1:]
    d0: float = acted[0] - (v0 - al0 * state.dq_prev[0]) * ib0
    d1: float = acted[1] - (v1 - al1 * state.dq_prev[1]) * ib1
    t0: float = a * state.tau_hat[0] + (1.0 - a) * d0
    t1: float = a * state.tau_hat[1] + (1.0 - a) * d1
    tau_hat = (t0, t1)
    return DobState(tau_hat, (v0, v1), pending), tau_hat
