r"""The operator's hand on the master handle.

The operator pulls the handle along the reference (:mod:`common.control.reference`) with a
Cartesian impedance,

.. math::

    F_h = K_h (x_{ref} - x) + B_h (\dot x_{ref} - J(q) \dot q),\qquad \tau_h = J(q)^T F_h,

which the master's force sensor measures and its DOB is told about (the paper's master
torque ``tau_m`` of eq. (2) is the operator's torque minus the manipulator's).
"""

from __future__ import annotations

import cython

from common.records import Pair


@cython.dataclasses.dataclass
class HandParams:
    """The hand's impedance."""

    stiffness_n_per_m: float  # K_h [N/m]
    damping_ns_per_m: float  # B_h [N s/m]


@cython.ccall
def hand_force(
    params: HandParams,
    x_ref: Pair,
    dx_ref: Pair,
    x0: float,
    x1: float,
    j11: float,
    j12: float,
    j21: float,
    j22: float,
    dq0: float,
    dq1: float,
) -> tuple[float, float]:
    """``F_h`` at the handle position ``(x0, x1)`` [m], Jacobian ``J`` [m/rad] and ``dq`` [rad/s].

    Returns:
        The hand force (x, y). [N]
    """
    k: float = params.stiffness_n_per_m
    b: float = params.damping_ns_per_m
    xr0: float = x_ref[0]
    xr1: float = x_ref[1]
    vr0: float = dx_ref[0]
    vr1: float = dx_ref[1]
    return (
        k * (xr0 - x0) + b * (vr0 - j11 * dq0 - j12 * dq1),
        k * (xr1 - x1) + b * (vr1 - j21 * dq0 - j22 * dq1),
    )
