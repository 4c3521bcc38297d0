r"""What the slave's handle touches: free space, a stiff wall or a soft object.

A planar surface in the handle's task space with outward normal ``n`` (unit, pointing out
of the object into free space) through the point ``x_w``. Penetration and its rate,

.. math::

    \delta = \max(0, -n \cdot (x - x_w)), \qquad \dot\delta = -n \cdot \dot x,

give the Kelvin-Voigt contact force ``F_e = max(0, k delta + b d(delta)/dt) n`` while
``delta > 0``: the object pushes the handle out and never pulls it in (the damping part is
clamped so the total is never negative, e.g. while the handle leaves the surface faster
than the spring relaxes). The plant adds ``J^T F_e`` to its joint torques.
"""

from __future__ import annotations

import cython

from common.records import Int, Pair

#: ``EnvironmentParams.kind`` values: no contact anywhere.
FREE = 0
#: A planar object (wall or soft) whose surface is ``point_m`` with outward ``normal``.
SURFACE = 1


@cython.dataclasses.dataclass
class EnvironmentParams:
    """A planar object in the handle's task space (``kind`` FREE: nothing to touch)."""

    kind: Int  # FREE or SURFACE
    point_m: Pair  # a point of the surface [m]
    normal: Pair  # outward unit normal [-]
    stiffness_n_per_m: float  # k [N/m]
    damping_ns_per_m: float  # b [N s/m]


@cython.ccall
def contact(params: EnvironmentParams, x0: float, x1: float, v0: float, v1: float) -> tuple:
    """The contact force on the handle at ``(x0, x1)`` [m] moving at ``(v0, v1)`` [m/s].

    Returns:
        ``(fx, fy, penetration)``: the force [N] and the penetration depth [m] (0, 0, 0
        out of contact).
    """
    if params.kind == FREE:
        return 0.0, 0.0, 0.0
    n0: float = params.normal[0]
    n1: float = params.normal[1]
    depth: float = -(n0 * (x0 - params.point_m[0]) + n1 * (x1 - params.point_m[1]))
    if depth <= 0.0:
        return 0.0, 0.0, 0.0
    rate: float = -(n0 * v0 + n1 * v1)
    f: float = params.stiffness_n_per_m * depth + params.damping_ns_per_m * rate
    if f < 0.0:
        f = 0.0
    return f * n0, f * n1, depth
