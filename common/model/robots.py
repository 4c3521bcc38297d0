r"""Robot models: 2-DOF horizontal SCARA and planar pantograph (five-bar).

The only module in the project that imports :mod:`pinocchio`. It implements the plant of
Dikyar et al., "Delay Compensation for Nonlinear Teleoperators Using Predictor Observers",
IECON 2010, eq. (1)-(3) with F_G = 0 (horizontal robots):

.. math::

    M(q)\ddot q + h(q, \dot q) + B\dot q + \tau_c(\dot q) = \tau + \tau_{ext} + J(q)^T f_h,

where ``tau_ext`` is an external joint torque acting on the robot (the paper's disturbance
enters with the opposite sign, :math:`\tau_d = -\tau_{ext}`) and ``f_handle`` a force on the
handle. Both robots expose the same interface (:class:`Scara`, :class:`Pantograph`,
:func:`make_robot`); joint vectors are numpy float arrays of shape (2,).

* SCARA: the paper's simulation robot (§V). Pinocchio serial model, two revolute-Z joints;
  closed form in ``docs/method.md`` section 6.
* Pantograph: the paper's experiment robot (§VI), Hayward Mk-II convention
  (``docs/method.md`` section 6). Pinocchio open tree of two RR chains ``[theta1, psi2]`` and
  ``[theta5, psi3]``; the closed loop is handled by projection onto the actuated coordinates:
  the state is (theta, dtheta) only, the passive angles come from the closed-form forward
  kinematics at every evaluation, so loop closure holds to machine precision by construction.
  With ``q_full = [theta1, psi2, theta5, psi3]``, ``dq_full = S(theta) dtheta`` and
  ``ddq_full = S ddtheta + c`` (``A(q) dq_full = 0`` and ``A ddq_full + dA dq_full = 0``),

  .. math::

      S^T M S \ddot\theta = S^T (\tau_{full} - \mathrm{rnea}(q, S\dot\theta, c)),
      \qquad \mathrm{rnea}(q, \dot q, c) = M c + \mathrm{nle}(q, \dot q).

Coulomb friction. :meth:`forward_dynamics` (and therefore :meth:`step_rk4`) uses the smooth
regularisation :math:`F_c \tanh(\dot q / v_\epsilon)`, ``v_eps = coulomb_v_eps_rad_s``.
:meth:`step` instead treats Coulomb friction as set-valued and implicit (exact stick-slip):
the new velocity minimises
:math:`\tfrac12 (v - v_f)^T \tfrac{M}{dt} (v - v_f) + \sum_i F_{c,i}|v_i|`
with :math:`v_f` the velocity after all other forces, so friction can never reverse a
velocity within one step and a joint sticks exactly when the static condition holds.

Caveats. :meth:`step` is semi-implicit Euler in velocity form: energy error is bounded but
O(dt * speed); in 10 s of frictionless free motion at 1 kHz it stays < 1e-5 (SCARA at
0.3 rad/s) and ~3e-5 (pantograph at 0.1 rad/s) but reaches ~3e-3 for the pantograph at
0.3 rad/s sweeping near its singularities; use :meth:`step_rk4` (~1e-12) as the reference. The
pantograph model is valid on the elbow-up assembly branch away from singularities; it raises
:class:`~common.errors.UserError` when |sin(phi3 - phi2)| < 1e-6 or the loop cannot close.

References:
    Dikyar, Leblebici, Ozcelik, Unel, Sabanovic, Bogosyan, IECON 2010, eq. (1)-(3).
    Kelly, Santibáñez, Loría, "Control of Robot Manipulators in Joint Space", Springer 2005
    (Pelican arm parameters and the closed-form inertia matrix).
    Hayward, Choksi, Lanvin, Ramstein, "Design and multi-objective optimization of a
    linkage for a haptic interface", ARK 1994 (Pantograph Mk-II kinematics); Campion, Wang,
    Hayward, IROS 2005 (Pantograph Mk-II dynamics).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import cython
import numpy as np
import pinocchio as pin

from common.errors import ModelError, UserError

__all__ = [
    "Pantograph",
    "PantographParams",
    "Robot",
    "Scara",
    "ScaraParams",
    "make_robot",
]

# Below this |sin| of a link-angle difference the pantograph is treated as singular.
_SINGULAR_SIN = 1e-6


def _check_pair(name: str, value: Any, *, positive: bool) -> None:
    """Raise UserError unless ``value`` is a pair of finite (non-negative/positive) floats."""
    if len(value) != 2:
        raise UserError(f"{name} must have 2 entries (one per joint), got {len(value)}")
    _check_values(name, value, positive=positive)


def _check_values(name: str, values: Any, *, positive: bool) -> None:
    for v in values:
        _check_scalar(name, v, positive=positive)


def _check_scalar(name: str, v: Any, *, positive: bool) -> None:
    try:
        x = float(v)
    except (TypeError, ValueError):
        raise UserError(f"{name} must be a number, got {v!r}") from None
    if not math.isfinite(x):
        raise UserError(f"{name} must be finite, got {v!r}")
    if positive and x <= 0.0:
        raise UserError(f"{name} must be > 0, got {v!r}")
    if not positive and x < 0.0:
        raise UserError(f"{name} must be >= 0, got {v!r}")


def _check_common(p: Any) -> None:
    _check_pair("viscous_nms_per_rad", p.viscous_nms_per_rad, positive=False)
    _check_pair("coulomb_nm", p.coulomb_nm, positive=False)
    _check_pair("rotor_inertia_kgm2", p.rotor_inertia_kgm2, positive=False)
    _check_scalar("payload_kg", p.payload_kg, positive=False)
    _check_scalar("inertia_scale", p.inertia_scale, positive=True)
    _check_scalar("coulomb_v_eps_rad_s", p.coulomb_v_eps_rad_s, positive=True)


@dataclass(frozen=True)
class ScaraParams:
    """2-DOF horizontal SCARA parameters (default: Pelican arm used horizontally).

    Link values are the Pelican prototype of Kelly, Santibáñez, Loría, "Control of Robot
    Manipulators in Joint Space", Springer 2005 (a vertical arm; gravity dropped here), which
    give alpha, beta, delta = 0.3353, 0.01218, 0.01267. Link inertias
    are about the link centre of mass. Friction defaults are illustrative, not from the book.
    """

    # Link lengths [m].
    l1_m: float = 0.26
    l2_m: float = 0.26
    # Distance from each joint to its link's centre of mass [m].
    lc1_m: float = 0.0983
    lc2_m: float = 0.0229
    # Link masses [kg].
    m1_kg: float = 6.5225
    m2_kg: float = 2.0458
    # Link inertias about the centre of mass, z axis [kg m^2].
    i1_kgm2: float = 0.1213
    i2_kgm2: float = 0.0116
    # Reflected rotor inertia per joint [kg m^2] (Pelican values already lump it into links).
    rotor_inertia_kgm2: tuple[float, float] = (0.0, 0.0)
    # Viscous friction per joint [N m s/rad] (illustrative: time constants ~1.7 s, ~0.25 s).
    viscous_nms_per_rad: tuple[float, float] = (0.2, 0.05)
    # Coulomb friction level per joint [N m].
    coulomb_nm: tuple[float, float] = (0.0, 0.0)
    # Regularisation velocity of tanh Coulomb friction in forward_dynamics [rad/s].
    coulomb_v_eps_rad_s: float = 0.01
    # Point mass at the end effector [kg] (not scaled by inertia_scale).
    payload_kg: float = 0.0
    # Multiplies link masses, link inertias and rotor inertias [-] (1.2 = 20 % heavier).
    inertia_scale: float = 1.0

    def __post_init__(self) -> None:
        for name in ("l1_m", "l2_m", "m1_kg", "m2_kg"):
            _check_scalar(name, getattr(self, name), positive=True)
        for name in ("lc1_m", "lc2_m", "i1_kgm2", "i2_kgm2"):
            _check_scalar(name, getattr(self, name), positive=False)
        if self.lc1_m > self.l1_m or self.lc2_m > self.l2_m:
            raise UserError("SCARA centre of mass must lie on the link (lc_i <= l_i)")
        _check_common(self)


@dataclass(frozen=True)
class PantographParams:
    """Planar pantograph (five-bar) parameters, Hayward Mk-II convention (docs/method.md).

    P1 = (0, 0), P5 = (-a5, 0); proximal links a1 (P1->P2), a4 (P5->P4); distal links a2
    (P2->P3), a3 (P4->P3); actuated base joints theta1 (at P1) and theta5 (at P5).

    No public parameters exist for the paper's (Sabancı) pantographs; the defaults are the
    illustrative set: lengths a1 = a4 = 0.10, a2 = a3 = 0.15,
    a5 = 0.08 m; aluminium-like links of 50 g (proximal) and 40 g (distal, lighter to keep
    the handle inertia low), centre of mass at mid-link, slender-rod inertia m L^2 / 12;
    rotor inertia 2e-5 kg m^2 (small DC motor with capstan, reflected); viscous friction
    5e-4 N m s/rad per actuated joint; no Coulomb friction; no handle payload.
    """

    # Link lengths [m]: proximal a1, distal a2, distal a3, proximal a4, base a5.
    a1_m: float = 0.10
    a2_m: float = 0.15
    a3_m: float = 0.15
    a4_m: float = 0.10
    a5_m: float = 0.08
    # Link masses [kg], order (link 1, link 2, link 3, link 4) = (a1, a2, a3, a4).
    link_mass_kg: tuple[float, float, float, float] = (0.05, 0.04, 0.04, 0.05)
    # Centre of mass of each link as a fraction of its length from its proximal joint [-].
    link_com_frac: tuple[float, float, float, float] = (0.5, 0.5, 0.5, 0.5)
    # Link inertias about the centre of mass [kg m^2]; None = slender rod m L^2 / 12.
    link_inertia_kgm2: tuple[float, float, float, float] | None = None
    # Reflected rotor inertia on theta1, theta5 [kg m^2].
    rotor_inertia_kgm2: tuple[float, float] = (2e-5, 2e-5)
    # Viscous friction on theta1, theta5 [N m s/rad].
    viscous_nms_per_rad: tuple[float, float] = (5e-4, 5e-4)
    # Coulomb friction level on theta1, theta5 [N m].
    coulomb_nm: tuple[float, float] = (0.0, 0.0)
    # Regularisation velocity of tanh Coulomb friction in forward_dynamics [rad/s].
    coulomb_v_eps_rad_s: float = 0.01
    # Point mass at the handle P3 [kg] (not scaled by inertia_scale).
    payload_kg: float = 0.0
    # Multiplies link masses, link inertias and rotor inertias [-] (1.2 = 20 % heavier).
    inertia_scale: float = 1.0

    def __post_init__(self) -> None:
        for name in ("a1_m", "a2_m", "a3_m", "a4_m", "a5_m"):
            _check_scalar(name, getattr(self, name), positive=True)
        if len(self.link_mass_kg) != 4:
            raise UserError("link_mass_kg must have 4 entries (links 1..4)")
        _check_values("link_mass_kg", self.link_mass_kg, positive=True)
        if len(self.link_com_frac) != 4:
            raise UserError("link_com_frac must have 4 entries (links 1..4)")
        _check_values("link_com_frac", self.link_com_frac, positive=False)
        if any(float(f) > 1.0 for f in self.link_com_frac):
            raise UserError("link_com_frac must be in [0, 1] (centre of mass on the link)")
        if self.link_inertia_kgm2 is not None:
            if len(self.link_inertia_kgm2) != 4:
                raise UserError("link_inertia_kgm2 must have 4 entries (links 1..4) or None")
            _check_values("link_inertia_kgm2", self.link_inertia_kgm2, positive=False)
        _check_common(self)

    def lengths_m(self) -> tuple[float, float, float, float]:
        """Return the link lengths (a1, a2, a3, a4) [m]."""
        return (self.a1_m, self.a2_m, self.a3_m, self.a4_m)

    def inertias_kgm2(self) -> tuple[float, ...]:
        """Return the (unscaled) link inertias about the centre of mass [kg m^2]."""
        if self.link_inertia_kgm2 is not None:
            return tuple(float(i) for i in self.link_inertia_kgm2)
        return tuple(
            m * a * a / 12.0 for m, a in zip(self.link_mass_kg, self.lengths_m(), strict=True)
        )


def _rz_body(
    model: pin.Model, parent: int, x_m: float, name: str, mass: float, com_m: float, izz: float
) -> int:
    """Add a revolute-Z joint at (x_m, 0, 0) of ``parent`` carrying a planar link body."""
    placement = pin.SE3(np.eye(3), np.array([x_m, 0.0, 0.0]))
    jid = model.addJoint(parent, pin.JointModelRZ(), placement, name)
    # Only Izz matters in the plane; diag(0, Izz, Izz) is a valid rod inertia along x.
    inertia = pin.Inertia(mass, np.array([com_m, 0.0, 0.0]), np.diag([0.0, izz, izz]))
    model.appendBodyToJoint(jid, inertia, pin.SE3.Identity())
    return jid


def _tip(model: pin.Model, jid: int, x_m: float, name: str, payload_kg: float) -> int:
    """Add an operational frame at (x_m, 0, 0) of joint ``jid`` (and a point payload there)."""
    placement = pin.SE3(np.eye(3), np.array([x_m, 0.0, 0.0]))
    if payload_kg > 0.0:
        model.appendBodyToJoint(
            jid, pin.Inertia(payload_kg, np.zeros(3), np.zeros((3, 3))), placement
        )
    return model.addFrame(pin.Frame(name, jid, placement, pin.FrameType.OP_FRAME))


def _wrap(a: float) -> float:
    """Wrap an angle to (-pi, pi] [rad]."""
    return math.atan2(math.sin(a), math.cos(a))


@cython.cclass
class Robot:
    """Shared 2-DOF interface: friction, integrators, energy; subclasses provide ``_core``.

    Subclasses implement ``_core(q1, q2, dq1, dq2, fx, fy) -> (m11, m12, m22, r1, r2)`` with
    ``r = -h(q, dq) + J^T f`` (no friction, no joint torque), in plain floats.
    """

    kind: str = ""
    params: Any
    model: Any  # pin.Model
    data: Any  # pin.Data
    _b1: float
    _b2: float
    _fc1: float
    _fc2: float
    _v_eps: float
    _has_coulomb: bool

    def __init__(self, params: Any) -> None:
        self.params = params
        p = params
        self._b1, self._b2 = (float(b) for b in p.viscous_nms_per_rad)
        self._fc1, self._fc2 = (float(c) for c in p.coulomb_nm)
        self._has_coulomb = self._fc1 > 0.0 or self._fc2 > 0.0
        self._v_eps = float(p.coulomb_v_eps_rad_s)

    # ----- to be provided by subclasses -------------------------------------------------
    @cython.ccall
    def _core(
        self, q1: float, q2: float, dq1: float, dq2: float, fx: float, fy: float
    ) -> tuple[float, float, float, float, float]:
        raise NotImplementedError

    def forward_kinematics(self, q: np.ndarray) -> np.ndarray:
        """Return the handle / end-effector position (x, y) [m] for joint angles q [rad]."""
        raise NotImplementedError

    def inverse_kinematics(self, x: np.ndarray) -> np.ndarray:
        """Return joint angles [rad] placing the handle at x [m]; UserError if unreachable."""
        raise NotImplementedError

    def jacobian(self, q: np.ndarray) -> np.ndarray:
        """Return J(q) (2x2) [m/rad], handle velocity = J dq."""
        raise NotImplementedError

    @property
    def home_q(self) -> np.ndarray:
        """Nominal mid-workspace configuration [rad]."""
        raise NotImplementedError

    @property
    def workspace_box_m(self) -> tuple[float, float, float, float]:
        """Well-conditioned rectangle (x_min, x_max, y_min, y_max) [m] inside the workspace."""
        raise NotImplementedError

    @property
    def base_points_m(self) -> tuple[tuple[str, tuple[float, float]], ...]:
        """The fixed base joints, ``(name, (x, y))`` [m] (an object must not cut them)."""
        return (("joint 1", (0.0, 0.0)),)

    # ----- shared -----------------------------------------------------------------------
    def is_reachable(self, x: np.ndarray) -> bool:
        """Return True if the handle position x [m] is reachable (in the chosen branch)."""
        try:
            self.inverse_kinematics(x)
        except (UserError, ModelError):
            return False
        return True

    @property
    def home_x(self) -> np.ndarray:
        """Handle position at :attr:`home_q` [m]."""
        return self.forward_kinematics(self.home_q)

    def workspace_grid(self, n: int = 5) -> np.ndarray:
        """Return an (n*n, 2) grid of handle positions [m] over :attr:`workspace_box_m`."""
        x0, x1, y0, y1 = self.workspace_box_m
        xs, ys = np.meshgrid(np.linspace(x0, x1, n), np.linspace(y0, y1, n))
        return np.column_stack([xs.ravel(), ys.ravel()])

    def mass_matrix(self, q: np.ndarray) -> np.ndarray:
        """Return the inertia matrix M(q) (2x2) in actuated coordinates [kg m^2]."""
        q1, q2 = q.tolist()
        m11, m12, m22, _, _ = self._core(q1, q2, 0.0, 0.0, 0.0, 0.0)
        return np.array([[m11, m12], [m12, m22]])

    def diagonal_inertia(self, q: np.ndarray) -> np.ndarray:
        """Return diag M(q) [kg m^2] (a choice for the observers' nominal inertia J_nom)."""
        q1, q2 = q.tolist()
        m11, _, m22, _, _ = self._core(q1, q2, 0.0, 0.0, 0.0, 0.0)
        return np.array([m11, m22])

    def bias_forces(self, q: np.ndarray, dq: np.ndarray) -> np.ndarray:
        """Return h(q, dq) = C(q, dq) dq [N m] (Coriolis/centrifugal, no friction, no gravity)."""
        q1, q2 = q.tolist()
        dq1, dq2 = dq.tolist()
        _, _, _, r1, r2 = self._core(q1, q2, dq1, dq2, 0.0, 0.0)
        return np.array([-r1, -r2])

    def kinetic_energy(self, q: np.ndarray, dq: np.ndarray) -> float:
        """Return the kinetic energy 1/2 dq^T M(q) dq [J]."""
        q1, q2 = q.tolist()
        dq1, dq2 = dq.tolist()
        m11, m12, m22, _, _ = self._core(q1, q2, 0.0, 0.0, 0.0, 0.0)
        return 0.5 * (m11 * dq1 * dq1 + 2.0 * m12 * dq1 * dq2 + m22 * dq2 * dq2)

    def _accel(
        self,
        q1: float,
        q2: float,
        dq1: float,
        dq2: float,
        t1: float,
        t2: float,
        fx: float,
        fy: float,
    ) -> tuple[float, float]:
        """Accelerations [rad/s^2] with viscous and tanh-regularised Coulomb friction."""
        m11, m12, m22, r1, r2 = self._core(q1, q2, dq1, dq2, fx, fy)
        r1 += t1 - self._b1 * dq1
        r2 += t2 - self._b2 * dq2
        if self._has_coulomb:
            r1 -= self._fc1 * math.tanh(dq1 / self._v_eps)
            r2 -= self._fc2 * math.tanh(dq2 / self._v_eps)
        inv_det = 1.0 / (m11 * m22 - m12 * m12)
        return (m22 * r1 - m12 * r2) * inv_det, (m11 * r2 - m12 * r1) * inv_det

    @staticmethod
    def _inputs(
        tau: np.ndarray, tau_ext: np.ndarray | None, f_handle: np.ndarray | None
    ) -> tuple[float, float, float, float]:
        t1, t2 = tau.tolist()
        if tau_ext is not None:
            e1, e2 = tau_ext.tolist()
            t1 += e1
            t2 += e2
        fx, fy = (0.0, 0.0) if f_handle is None else f_handle.tolist()
        return t1, t2, fx, fy

    def forward_dynamics(
        self,
        q: np.ndarray,
        dq: np.ndarray,
        tau: np.ndarray,
        tau_ext: np.ndarray | None = None,
        f_handle: np.ndarray | None = None,
    ) -> np.ndarray:
        r"""Return joint accelerations ddq [rad/s^2].

        Solves :math:`M\ddot q = \tau + \tau_{ext} + J^T f - h - B\dot q
        - F_c\tanh(\dot q/v_\epsilon)`.

        Args:
            q: Joint angles [rad], shape (2,).
            dq: Joint velocities [rad/s], shape (2,).
            tau: Actuator torques [N m], shape (2,).
            tau_ext: External joint torque acting on the robot [N m] (= -tau_d of the paper).
            f_handle: Force applied to the handle / end effector, x and y [N].

        Returns:
            ddq [rad/s^2], shape (2,).
        """
        q1, q2 = q.tolist()
        dq1, dq2 = dq.tolist()
        t1, t2, fx, fy = self._inputs(tau, tau_ext, f_handle)
        return np.array(self._accel(q1, q2, dq1, dq2, t1, t2, fx, fy))

    def step(
        self,
        q: np.ndarray,
        dq: np.ndarray,
        tau: np.ndarray,
        dt_s: float,
        tau_ext: np.ndarray | None = None,
        f_handle: np.ndarray | None = None,
    ) -> tuple[np.ndarray, np.ndarray]:
        """Advance one step of semi-implicit (symplectic) Euler; the simulator's integrator.

        One dynamics evaluation: ``dq+ = dq + dt ddq(q, dq)``, ``q+ = q + dt dq+``. Viscous
        friction is explicit; Coulomb friction is set-valued and implicit (module docstring),
        so it never reverses a velocity within one step. Inputs are held over the step (ZOH).

        Args:
            q: Joint angles [rad], shape (2,).
            dq: Joint velocities [rad/s], shape (2,).
            tau: Actuator torques [N m], shape (2,).
            dt_s: Step length [s].
            tau_ext: External joint torque acting on the robot [N m].
            f_handle: Force applied to the handle / end effector, x and y [N].

        Returns:
            (q_next [rad], dq_next [rad/s]).
        """
        q1, q2 = q.tolist()
        dq1, dq2 = dq.tolist()
        t1, t2 = tau.tolist()
        if tau_ext is not None:
            e1, e2 = tau_ext.tolist()
            t1 += e1
            t2 += e2
        fx, fy = (0.0, 0.0) if f_handle is None else f_handle.tolist()
        q1, q2, v1, v2 = self.step_floats(q1, q2, dq1, dq2, t1, t2, fx, fy, dt_s)
        return np.array((q1, q2)), np.array((v1, v2))

    @cython.ccall
    def step_floats(
        self,
        q1: float,
        q2: float,
        dq1: float,
        dq2: float,
        t1: float,
        t2: float,
        fx: float,
        fy: float,
        dt_s: float,
    ) -> tuple[float, float, float, float]:
        """:meth:`step` on plain floats (the simulator's hot path; same integrator).

        Args:
            q1: joint 1 angle [rad].
            q2: joint 2 angle [rad].
            dq1: joint 1 velocity [rad/s].
            dq2: joint 2 velocity [rad/s].
            t1: total joint 1 torque, actuators plus external [N m].
            t2: total joint 2 torque [N m].
            fx: handle force, x [N].
            fy: handle force, y [N].
            dt_s: step length [s].

        Returns:
            (q1, q2, dq1, dq2) after the step.
        """
        m11: float
        m12: float
        m22: float
        r1: float
        r2: float
        b1: float = self._b1
        b2: float = self._b2
        m11, m12, m22, r1, r2 = self._core(q1, q2, dq1, dq2, fx, fy)
        r1 += t1 - b1 * dq1
        r2 += t2 - b2 * dq2
        inv_det = 1.0 / (m11 * m22 - m12 * m12)
        v1 = dq1 + dt_s * (m22 * r1 - m12 * r2) * inv_det
        v2 = dq2 + dt_s * (m11 * r2 - m12 * r1) * inv_det
        if self._has_coulomb:
            k = 1.0 / dt_s
            v1, v2 = _implicit_coulomb(v1, v2, m11 * k, m12 * k, m22 * k, self._fc1, self._fc2)
        return q1 + dt_s * v1, q2 + dt_s * v2, v1, v2

    @cython.ccall
    def model_torque(
        self, q1: float, q2: float, dq1: float, dq2: float, a1: float, a2: float
    ) -> tuple[float, float]:
        """Joint torque the model needs for acceleration ``a`` at ``(q, dq)``, no contact.

        ``M(q) a + h(q, dq) + b dq`` (Coulomb friction left out) [N m]: the inverse
        dynamics a reaction force observer removes from its DOB's estimate.
        """
        m11: float
        m12: float
        m22: float
        r1: float
        r2: float
        m11, m12, m22, r1, r2 = self._core(q1, q2, dq1, dq2, 0.0, 0.0)
        return (
            m11 * a1 + m12 * a2 - r1 + self._b1 * dq1,
            m12 * a1 + m22 * a2 - r2 + self._b2 * dq2,
        )

    @cython.ccall
    def handle_floats(
        self, q1: float, q2: float
    ) -> tuple[float, float, float, float, float, float]:
        """Handle position and Jacobian on plain floats: (x, y, J11, J12, J21, J22)."""
        raise NotImplementedError

    @cython.ccall
    def position_floats(self, q1: float, q2: float) -> tuple[float, float]:
        """Handle position on plain floats: (x, y) [m]."""
        raise NotImplementedError

    def forward_kinematics_batch(self, q: np.ndarray) -> np.ndarray:
        """Vectorized :meth:`forward_kinematics`: (N, 2) joint angles -> (N, 2) positions [m].

        Rows that cannot be assembled (or NaN rows) give NaN instead of raising.
        """
        raise NotImplementedError

    def inverse_kinematics_batch(self, x: np.ndarray) -> np.ndarray:
        """Vectorized :meth:`inverse_kinematics`: (N, 2) positions -> (N, 2) angles [rad].

        Raises:
            UserError: If any row is unreachable (the first such row is named).
        """
        raise NotImplementedError

    def _check_batch_ik(self, x: np.ndarray, q: np.ndarray, what: str) -> np.ndarray:
        back = self.forward_kinematics_batch(q)
        bad = ~(np.abs(back - x).sum(axis=1) <= 1e-9 * (1.0 + np.abs(x).sum(axis=1)))
        if bad.any():
            i = int(np.argmax(bad))
            raise UserError(
                f"{what} target ({x[i, 0]:.4g}, {x[i, 1]:.4g}) m is out of reach (row {i})"
            )
        return q

    def step_rk4(
        self,
        q: np.ndarray,
        dq: np.ndarray,
        tau: np.ndarray,
        dt_s: float,
        tau_ext: np.ndarray | None = None,
        f_handle: np.ndarray | None = None,
        substeps: int = 1,
    ) -> tuple[np.ndarray, np.ndarray]:
        """Advance one step with classical RK4 on :meth:`forward_dynamics` (reference).

        Four dynamics evaluations per substep; inputs held (ZOH). Coulomb friction is the
        tanh-regularised one, which is stiff for small ``coulomb_v_eps_rad_s``: use
        ``substeps`` > 1 then.

        Args:
            q: Joint angles [rad], shape (2,).
            dq: Joint velocities [rad/s], shape (2,).
            tau: Actuator torques [N m], shape (2,).
            dt_s: Step length [s].
            tau_ext: External joint torque acting on the robot [N m].
            f_handle: Force applied to the handle / end effector, x and y [N].
            substeps: Number of RK4 substeps of length dt_s / substeps.

        Returns:
            (q_next [rad], dq_next [rad/s]).
        """
        q1, q2 = q.tolist()
        v1, v2 = dq.tolist()
        t1, t2, fx, fy = self._inputs(tau, tau_ext, f_handle)
        f = self._accel
        h = dt_s / substeps
        hh = 0.5 * h
        for _ in range(substeps):
            # k_i = (velocity, acceleration) slopes of the state (q, v).
            a1, a2 = f(q1, q2, v1, v2, t1, t2, fx, fy)
            kv1, kv2 = v1 + hh * a1, v2 + hh * a2
            b1, b2 = f(q1 + hh * v1, q2 + hh * v2, kv1, kv2, t1, t2, fx, fy)
            lv1, lv2 = v1 + hh * b1, v2 + hh * b2
            c1, c2 = f(q1 + hh * kv1, q2 + hh * kv2, lv1, lv2, t1, t2, fx, fy)
            mv1, mv2 = v1 + h * c1, v2 + h * c2
            d1, d2 = f(q1 + h * lv1, q2 + h * lv2, mv1, mv2, t1, t2, fx, fy)
            q1 += h / 6.0 * (v1 + 2.0 * kv1 + 2.0 * lv1 + mv1)
            q2 += h / 6.0 * (v2 + 2.0 * kv2 + 2.0 * lv2 + mv2)
            v1 += h / 6.0 * (a1 + 2.0 * b1 + 2.0 * c1 + d1)
            v2 += h / 6.0 * (a2 + 2.0 * b2 + 2.0 * c2 + d2)
        return np.array((q1, q2)), np.array((v1, v2))


@cython.ccall
def _implicit_coulomb(
    vf1: float, vf2: float, w11: float, w12: float, w22: float, f1: float, f2: float
) -> tuple[float, float]:
    r"""Velocity after an implicit, set-valued Coulomb impulse (exact 2-D solution).

    Minimises :math:`\tfrac12 (v - v_f)^T W (v - v_f) + f_1|v_1| + f_2|v_2|`, W = M/dt,
    by checking the KKT conditions of the nine stick/slide cases. The problem is strictly
    convex, so exactly one case holds (up to ties on boundaries).
    """
    tol = 1.0 + 1e-12
    # Both stuck.
    g1 = -(w11 * vf1 + w12 * vf2)
    g2 = -(w12 * vf1 + w22 * vf2)
    if abs(g1) <= f1 * tol and abs(g2) <= f2 * tol:
        return 0.0, 0.0
    # Joint 1 stuck, joint 2 slides.
    if f1 > 0.0:
        for s2 in (1.0, -1.0):
            v2 = vf2 + (w12 * vf1 - f2 * s2) / w22
            if (f2 == 0.0 or v2 * s2 > 0.0) and abs(-w11 * vf1 + w12 * (v2 - vf2)) <= f1 * tol:
                return 0.0, v2
    # Joint 2 stuck, joint 1 slides.
    if f2 > 0.0:
        for s1 in (1.0, -1.0):
            v1 = vf1 + (w12 * vf2 - f1 * s1) / w11
            if (f1 == 0.0 or v1 * s1 > 0.0) and abs(-w22 * vf2 + w12 * (v1 - vf1)) <= f2 * tol:
                return v1, 0.0
    # Both slide: v = vf - W^-1 (f * s).
    inv_det = 1.0 / (w11 * w22 - w12 * w12)
    best = (vf1, vf2)
    for s1 in (1.0, -1.0):
        for s2 in (1.0, -1.0):
            p1, p2 = f1 * s1, f2 * s2
            v1 = vf1 - (w22 * p1 - w12 * p2) * inv_det
            v2 = vf2 - (w11 * p2 - w12 * p1) * inv_det
            if (f1 == 0.0 or v1 * s1 > 0.0) and (f2 == 0.0 or v2 * s2 > 0.0):
                return v1, v2
            best = (v1, v2)
    return best  # unreachable for a convex problem, kept as a defensive fallback


@cython.cclass
class Scara(Robot):
    r"""2-DOF horizontal SCARA on a Pinocchio serial model (docs/method.md, section 6).

    .. math::

        M = \begin{bmatrix}\alpha + 2\beta\cos q_2 & \delta + \beta\cos q_2\\
            \delta + \beta\cos q_2 & \delta\end{bmatrix},\quad
        \alpha = I_1 + I_2 + m_1 l_{c1}^2 + m_2(l_1^2 + l_{c2}^2),\ \beta = m_2 l_1 l_{c2},\
        \delta = I_2 + m_2 l_{c2}^2

    (plus rotor inertias on the diagonal and m_p J^T J for a payload). IK returns the
    q2 >= 0 elbow branch.
    """

    kind = "scara"
    tip_frame_id: Any
    _l1: float
    _l2: float
    _q: Any
    _v: Any
    _q_view: cython.double[::1]
    _v_view: cython.double[::1]

    def __init__(self, params: ScaraParams | None = None) -> None:
        p = ScaraParams() if params is None else params
        super().__init__(p)
        s = float(p.inertia_scale)
        model = pin.Model()
        model.name = "scara"
        model.gravity = pin.Motion.Zero()
        j1 = _rz_body(model, 0, 0.0, "q1", s * p.m1_kg, p.lc1_m, s * p.i1_kgm2)
        j2 = _rz_body(model, j1, p.l1_m, "q2", s * p.m2_kg, p.lc2_m, s * p.i2_kgm2)
        self.tip_frame_id = _tip(model, j2, p.l2_m, "tip", float(p.payload_kg))
        model.armature = s * np.array(p.rotor_inertia_kgm2, dtype=float)
        self.model = model
        self.data = model.createData()
        self._l1 = float(p.l1_m)
        self._l2 = float(p.l2_m)
        self._q = np.zeros(2)
        self._v = np.zeros(2)
        # The same buffers, as typed views when compiled: C stores.
        self._q_view = self._q
        self._v_view = self._v

    @cython.ccall
    def _core(
        self, q1: float, q2: float, dq1: float, dq2: float, fx: float, fy: float
    ) -> tuple[float, float, float, float, float]:
        self._q_view[0] = q1
        self._q_view[1] = q2
        self._v_view[0] = dq1
        self._v_view[1] = dq2
        (m11, m12), (_, m22) = pin.crba(self.model, self.data, self._q).tolist()
        h1, h2 = pin.nonLinearEffects(self.model, self.data, self._q, self._v).tolist()
        if fx != 0.0 or fy != 0.0:
            l1, l2 = self._l1, self._l2
            s1, c1 = math.sin(q1), math.cos(q1)
            s12, c12 = math.sin(q1 + q2), math.cos(q1 + q2)
            # J^T f with J = [[-l1 s1 - l2 s12, -l2 s12], [l1 c1 + l2 c12, l2 c12]]
            h1 -= (-l1 * s1 - l2 * s12) * fx + (l1 * c1 + l2 * c12) * fy
            h2 -= -l2 * s12 * fx + l2 * c12 * fy
        return m11, m12, m22, -h1, -h2

    def forward_kinematics(self, q: np.ndarray) -> np.ndarray:
        """Return the end-effector position (x, y) [m] for joint angles q [rad]."""
        q1, q2 = q.tolist()
        return np.array(
            (
                self._l1 * math.cos(q1) + self._l2 * math.cos(q1 + q2),
                self._l1 * math.sin(q1) + self._l2 * math.sin(q1 + q2),
            )
        )

    def inverse_kinematics(self, x: np.ndarray) -> np.ndarray:
        """Return joint angles [rad] (q2 >= 0 branch) for end-effector position x [m].

        Raises:
            UserError: If x is outside the annulus |l1 - l2| <= |x| <= l1 + l2.
        """
        px, py = (float(v) for v in x)
        l1, l2 = self._l1, self._l2
        c2 = (px * px + py * py - l1 * l1 - l2 * l2) / (2.0 * l1 * l2)
        if not -1.0 <= c2 <= 1.0:
            raise UserError(f"SCARA target ({px:.4g}, {py:.4g}) m is out of reach")
        q2 = math.acos(c2)
        q1 = math.atan2(py, px) - math.atan2(l2 * math.sin(q2), l1 + l2 * c2)
        return np.array((_wrap(q1), q2))

    def forward_kinematics_batch(self, q: np.ndarray) -> np.ndarray:
        """Vectorized :meth:`forward_kinematics` [m]."""
        q = np.asarray(q, dtype=float)
        q1, q12 = q[:, 0], q[:, 0] + q[:, 1]
        return np.column_stack(
            [
                self._l1 * np.cos(q1) + self._l2 * np.cos(q12),
                self._l1 * np.sin(q1) + self._l2 * np.sin(q12),
            ]
        )

    def inverse_kinematics_batch(self, x: np.ndarray) -> np.ndarray:
        """Vectorized :meth:`inverse_kinematics` (q2 >= 0 branch) [rad]."""
        x = np.asarray(x, dtype=float)
        px, py = x[:, 0], x[:, 1]
        l1, l2 = self._l1, self._l2
        c2 = (px * px + py * py - l1 * l1 - l2 * l2) / (2.0 * l1 * l2)
        with np.errstate(invalid="ignore"):
            q2 = np.arccos(c2)
        q1 = np.arctan2(py, px) - np.arctan2(l2 * np.sin(q2), l1 + l2 * c2)
        q = np.column_stack([np.arctan2(np.sin(q1), np.cos(q1)), q2])
        return self._check_batch_ik(x, q, "SCARA")

    @cython.ccall
    def handle_floats(
        self, q1: float, q2: float
    ) -> tuple[float, float, float, float, float, float]:
        """End-effector position and Jacobian on plain floats: (x, y, J11, J12, J21, J22)."""
        l1, l2 = self._l1, self._l2
        s1, c1 = math.sin(q1), math.cos(q1)
        s12, c12 = math.sin(q1 + q2), math.cos(q1 + q2)
        return (
            l1 * c1 + l2 * c12,
            l1 * s1 + l2 * s12,
            -l1 * s1 - l2 * s12,
            -l2 * s12,
            l1 * c1 + l2 * c12,
            l2 * c12,
        )

    @cython.ccall
    def position_floats(self, q1: float, q2: float) -> tuple[float, float]:
        """End-effector position on plain floats: (x, y) [m]."""
        return (
            self._l1 * math.cos(q1) + self._l2 * math.cos(q1 + q2),
            self._l1 * math.sin(q1) + self._l2 * math.sin(q1 + q2),
        )

    def jacobian(self, q: np.ndarray) -> np.ndarray:
        """Return J(q) (2x2) [m/rad], end-effector velocity = J dq."""
        q1, q2 = q.tolist()
        l1, l2 = self._l1, self._l2
        s1, c1 = math.sin(q1), math.cos(q1)
        s12, c12 = math.sin(q1 + q2), math.cos(q1 + q2)
        return np.array([[-l1 * s1 - l2 * s12, -l2 * s12], [l1 * c1 + l2 * c12, l2 * c12]])

    @property
    def home_q(self) -> np.ndarray:
        """Nominal configuration [rad]: q = (0, pi/2), elbow at right angle."""
        return np.array((0.0, 0.5 * math.pi))

    @property
    def workspace_box_m(self) -> tuple[float, float, float, float]:
        """Rectangle around home keeping 0.2 <= q2 <= 2.6 rad (approx.) [m]."""
        r = self._l1 + self._l2
        return (0.25 * r, 0.65 * r, 0.15 * r, 0.6 * r)


@cython.cclass
class Pantograph(Robot):
    r"""Planar pantograph / five-bar, dynamics by projection of a Pinocchio open tree.

    Tree: chain L = [theta1 at P1, psi2 at P2] ending at P3_L, chain R = [theta5 at P5,
    psi3 at P4] ending at P3_R, with psi the relative joint angles (phi2 = theta1 + psi2,
    phi3 = theta5 + psi3 absolute). Closure P3_L = P3_R gives, with
    s = sin(phi3 - phi2),

    .. math::

        \dot\phi_2 = \frac{-a_1\sin(\phi_3-\theta_1)\dot\theta_1
                      + a_4\sin(\phi_3-\theta_5)\dot\theta_5}{a_2 s},\quad
        \dot\phi_3 = \frac{-a_1\sin(\phi_2-\theta_1)\dot\theta_1
                      + a_4\sin(\phi_2-\theta_5)\dot\theta_5}{a_3 s},

    and the acceleration bias (zero actuated acceleration)
    :math:`\ddot\phi_2 = r\cdot e(\phi_3)/(a_2 s)`, :math:`\ddot\phi_3 = r\cdot e(\phi_2)/(a_3 s)`,
    :math:`r = a_1\dot\theta_1^2 e(\theta_1) + a_2\dot\phi_2^2 e(\phi_2)
    - a_4\dot\theta_5^2 e(\theta_5) - a_3\dot\phi_3^2 e(\phi_3)` (equals Pinocchio's classical
    tip accelerations, checked in the tests). The payload is a point mass on chain L's tip.
    """

    kind = "pantograph"
    tip_l_frame_id: Any
    tip_r_frame_id: Any
    _a: tuple
    _q: Any
    _v: Any
    _acc: Any
    _home_q: Any
    _q_view: cython.double[::1]
    _v_view: cython.double[::1]
    _acc_view: cython.double[::1]
    # The last _fk evaluation (its arguments and result).
    _fk_t1: float
    _fk_t5: float
    _fk_last: tuple[float, float, float, float, float, float, float, float, float, float]

    def __init__(self, params: PantographParams | None = None) -> None:
        p = PantographParams() if params is None else params
        super().__init__(p)
        s = float(p.inertia_scale)
        a1, a2, a3, a4 = p.lengths_m()
        m = [s * float(mi) for mi in p.link_mass_kg]
        c = [float(f) * a for f, a in zip(p.link_com_frac, (a1, a2, a3, a4), strict=True)]
        inertia = [s * i for i in p.inertias_kgm2()]
        model = pin.Model()
        model.name = "pantograph"
        model.gravity = pin.Motion.Zero()
        j1 = _rz_body(model, 0, 0.0, "theta1", m[0], c[0], inertia[0])
        j2 = _rz_body(model, j1, a1, "psi2", m[1], c[1], inertia[1])
        j5 = _rz_body(model, 0, -float(p.a5_m), "theta5", m[3], c[3], inertia[3])
        j3 = _rz_body(model, j5, a4, "psi3", m[2], c[2], inertia[2])
        self.tip_l_frame_id = _tip(model, j2, a2, "tip_l", float(p.payload_kg))
        self.tip_r_frame_id = _tip(model, j3, a3, "tip_r", 0.0)
        r1, r5 = (float(r) for r in p.rotor_inertia_kgm2)
        model.armature = s * np.array([r1, 0.0, r5, 0.0])
        self.model = model
        self.data = model.createData()
        self._a = (float(a1), float(a2), float(a3), float(a4), float(p.a5_m))
        self._q = np.zeros(4)
        self._v = np.zeros(4)
        self._acc = np.zeros(4)
        # The same buffers, as typed views when compiled: C stores.
        self._q_view = self._q
        self._v_view = self._v
        self._acc_view = self._acc
        # The last _fk evaluation: the simulator asks for the master's handle Jacobian
        # and then steps its dynamics at the same angles.
        self._fk_t1 = self._fk_t5 = math.nan
        self._fk_last = (0.0,) * 10
        self._home_q = self.inverse_kinematics(np.array((-0.5 * p.a5_m, self._home_y())))

    # ----- kinematics -------------------------------------------------------------------
    def _home_y(self) -> float:
        """Handle height of the home pose [m]: middle of the symmetric-axis reach."""
        lo, hi = self._axis_reach()
        return 0.5 * (lo + hi)

    def _axis_reach(self) -> tuple[float, float]:
        """Range of y [m] on x = -a5/2 where the elbow-up pose is comfortably regular."""
        a1, a2, a3, a4, a5 = self._a
        # Top: fully stretched minus a margin; bottom: distal links nearly parallel.
        top = math.sqrt(max((min(a1 + a2, a3 + a4)) ** 2 - (0.5 * a5) ** 2, 0.0))
        bottom = max(abs(a2 - a1), abs(a3 - a4), 0.25 * min(a2, a3))
        return bottom + 0.15 * (top - bottom), top - 0.15 * (top - bottom)

    def passive_angles(self, q: np.ndarray) -> np.ndarray:
        """Return the absolute distal link angles (phi2, phi3) [rad] from closed-form FK."""
        t1, t5 = q.tolist()
        k = self._fk(t1, t5)
        return np.array((math.atan2(k[6], k[5]), math.atan2(k[8], k[7])))

    def full_configuration(self, q: np.ndarray) -> np.ndarray:
        """Return the open-tree configuration [theta1, psi2, theta5, psi3] [rad]."""
        t1, t5 = q.tolist()
        phi2, phi3 = self.passive_angles(q).tolist()
        return np.array((t1, _wrap(phi2 - t1), t5, _wrap(phi3 - t5)))

    def constraint_basis(self, q: np.ndarray) -> np.ndarray:
        """Return S(theta) (4x2), the open-tree velocity dq_full = S dtheta [-]."""
        t1, t5 = q.tolist()
        c1, s1, c5, s5, _, e2x, e2y, e3x, e3y, _ = self._fk(t1, t5)
        p21, p25, p31, p35, _, _ = self._rates(c1, s1, c5, s5, e2x, e2y, e3x, e3y)
        return np.array([[1.0, 0.0], [p21 - 1.0, p25], [0.0, 1.0], [p31, p35 - 1.0]])

    @cython.ccall
    def _fk(
        self, t1: float, t5: float
    ) -> tuple[float, float, float, float, float, float, float, float, float, float]:
        """Closed-form FK (Hayward Mk-II convention) in floats.

        Returns:
            (c1, s1, c5, s5, x3, e2x, e2y, e3x, e3y, y3) with e2, e3 the distal unit vectors.
        """
        if t1 == self._fk_t1 and t5 == self._fk_t5:
            return self._fk_last
        # Annotated locals are C doubles when the module is compiled (setup.py).
        a1: float
        a2: float
        a3: float
        a4: float
        a5: float
        a1, a2, a3, a4, a5 = self._a
        c1: float = math.cos(t1)
        s1: float = math.sin(t1)
        c5: float = math.cos(t5)
        s5: float = math.sin(t5)
        x2, y2 = a1 * c1, a1 * s1
        x4, y4 = a4 * c5 - a5, a4 * s5
        dx, dy = x4 - x2, y4 - y2
        d2 = dx * dx + dy * dy
        d: float = math.sqrt(d2)
        if not d > 0.0:
            raise ModelError("pantograph elbows coincide (|P4 - P2| = 0): singular configuration")
        b = (a2 * a2 - a3 * a3 + d2) / (2.0 * d)
        h2 = a2 * a2 - b * b
        if not h2 >= 0.0:  # also catches NaN
            raise ModelError(
                f"pantograph configuration ({t1:.4g}, {t5:.4g}) rad cannot be assembled "
                f"(|P4 - P2| = {d:.4g} m)"
            )
        h: float = math.sqrt(h2)
        bd, hd = b / d, h / d
        x3 = x2 + bd * dx + hd * dy
        y3 = y2 + bd * dy - hd * dx
        e2x, e2y = (x3 - x2) / a2, (y3 - y2) / a2
        e3x, e3y = (x3 - x4) / a3, (y3 - y4) / a3
        self._fk_last = (c1, s1, c5, s5, x3, e2x, e2y, e3x, e3y, y3)
        self._fk_t1, self._fk_t5 = t1, t5
        return self._fk_last

    @cython.ccall
    def _rates(
        self,
        c1: float,
        s1: float,
        c5: float,
        s5: float,
        e2x: float,
        e2y: float,
        e3x: float,
        e3y: float,
    ) -> tuple[float, float, float, float, float, float]:
        """Passive-rate coefficients d(phi2, phi3)/d(theta1, theta5) and 1/(a s).

        The arguments are the cosines and sines of theta1 and theta5 and the distal unit
        vectors, as returned by :meth:`_fk`.
        """
        a1: float = self._a[0]
        a2: float = self._a[1]
        a3: float = self._a[2]
        a4: float = self._a[3]
        sd = e2x * e3y - e2y * e3x  # sin(phi3 - phi2)
        if not abs(sd) >= _SINGULAR_SIN:  # also catches NaN
            raise ModelError("pantograph at a boundary singularity (distal links aligned)")
        k2 = 1.0 / (a2 * sd)
        k3 = 1.0 / (a3 * sd)
        p21 = -a1 * (c1 * e3y - s1 * e3x) * k2  # -a1 sin(phi3 - theta1) / (a2 s)
        p25 = a4 * (c5 * e3y - s5 * e3x) * k2  # a4 sin(phi3 - theta5) / (a2 s)
        p31 = -a1 * (c1 * e2y - s1 * e2x) * k3  # -a1 sin(phi2 - theta1) / (a3 s)
        p35 = a4 * (c5 * e2y - s5 * e2x) * k3  # a4 sin(phi2 - theta5) / (a3 s)
        return p21, p25, p31, p35, k2, k3

    def forward_kinematics(self, q: np.ndarray) -> np.ndarray:
        """Return the handle position P3 = (x, y) [m] for actuated angles q [rad].

        Raises:
            UserError: If the linkage cannot be assembled at q.
        """
        t1, t5 = q.tolist()
        k = self._fk(t1, t5)
        return np.array((k[4], k[9]))

    def inverse_kinematics(self, x: np.ndarray) -> np.ndarray:
        """Return (theta1, theta5) [rad] putting the handle at x [m] (elbow-out/up branch).

        Raises:
            UserError: If x is out of reach or not reachable in the elbow-up assembly mode.
        """
        a1, a2, a3, a4, a5 = self._a
        px, py = (float(v) for v in x)
        r1 = math.hypot(px, py)
        r5 = math.hypot(px + a5, py)
        if r1 <= 0.0 or r5 <= 0.0:
            raise UserError(f"pantograph target ({px:.4g}, {py:.4g}) m is on a base joint")
        c_1 = (a1 * a1 + r1 * r1 - a2 * a2) / (2.0 * a1 * r1)
        c_5 = (r5 * r5 + a4 * a4 - a3 * a3) / (2.0 * r5 * a4)
        if not (-1.0 <= c_1 <= 1.0 and -1.0 <= c_5 <= 1.0):
            raise UserError(f"pantograph target ({px:.4g}, {py:.4g}) m is out of reach")
        t1 = _wrap(math.pi - math.acos(c_1) - math.atan2(py, -px))
        t5 = _wrap(math.atan2(py, px + a5) + math.acos(c_5))
        k = self._fk(t1, t5)
        if abs(k[4] - px) + abs(k[9] - py) > 1e-9 * (1.0 + r1):
            raise UserError(
                f"pantograph target ({px:.4g}, {py:.4g}) m is not in the elbow-up assembly mode"
            )
        return np.array((t1, t5))

    def forward_kinematics_batch(self, q: np.ndarray) -> np.ndarray:
        """Vectorized :meth:`forward_kinematics` (NaN where the linkage cannot close) [m]."""
        q = np.asarray(q, dtype=float)
        a1, a2, a3, a4, a5 = self._a
        x2, y2 = a1 * np.cos(q[:, 0]), a1 * np.sin(q[:, 0])
        x4, y4 = a4 * np.cos(q[:, 1]) - a5, a4 * np.sin(q[:, 1])
        dx, dy = x4 - x2, y4 - y2
        d2 = dx * dx + dy * dy
        with np.errstate(invalid="ignore", divide="ignore"):
            d = np.sqrt(d2)
            b = (a2 * a2 - a3 * a3 + d2) / (2.0 * d)
            h = np.sqrt(a2 * a2 - b * b)
            bd, hd = b / d, h / d
        return np.column_stack([x2 + bd * dx + hd * dy, y2 + bd * dy - hd * dx])

    def inverse_kinematics_batch(self, x: np.ndarray) -> np.ndarray:
        """Vectorized :meth:`inverse_kinematics` (elbow-out/up branch) [rad]."""
        x = np.asarray(x, dtype=float)
        a1, a2, a3, a4, a5 = self._a
        px, py = x[:, 0], x[:, 1]
        r1 = np.hypot(px, py)
        r5 = np.hypot(px + a5, py)
        with np.errstate(invalid="ignore", divide="ignore"):
            t1 = np.pi - np.arccos((a1 * a1 + r1 * r1 - a2 * a2) / (2.0 * a1 * r1))
            t1 = t1 - np.arctan2(py, -px)
            t5 = np.arctan2(py, px + a5) + np.arccos(
                (r5 * r5 + a4 * a4 - a3 * a3) / (2.0 * r5 * a4)
            )
        q = np.column_stack(
            [np.arctan2(np.sin(t1), np.cos(t1)), np.arctan2(np.sin(t5), np.cos(t5))]
        )
        return self._check_batch_ik(x, q, "pantograph")

    @cython.ccall
    def handle_floats(
        self, q1: float, q2: float
    ) -> tuple[float, float, float, float, float, float]:
        """Handle position and Jacobian on plain floats: (x, y, J11, J12, J21, J22)."""
        c1: float
        s1: float
        e2x: float
        e2y: float
        x3: float
        y3: float
        p21: float
        p25: float
        c1, s1, c5, s5, x3, e2x, e2y, e3x, e3y, y3 = self._fk(q1, q2)
        p21, p25, _, _, _, _ = self._rates(c1, s1, c5, s5, e2x, e2y, e3x, e3y)
        a1: float = self._a[0]
        a2: float = self._a[1]
        return (
            x3,
            y3,
            -a1 * s1 - a2 * p21 * e2y,
            -a2 * p25 * e2y,
            a1 * c1 + a2 * p21 * e2x,
            a2 * p25 * e2x,
        )

    @cython.ccall
    def position_floats(self, q1: float, q2: float) -> tuple[float, float]:
        """Handle position P3 on plain floats: (x, y) [m]."""
        k = self._fk(q1, q2)
        return k[4], k[9]

    def jacobian(self, q: np.ndarray) -> np.ndarray:
        """Return J(q) (2x2) [m/rad], handle velocity = J dtheta."""
        t1, t5 = q.tolist()
        c1, s1, c5, s5, _, e2x, e2y, e3x, e3y, _ = self._fk(t1, t5)
        p21, p25, _, _, _, _ = self._rates(c1, s1, c5, s5, e2x, e2y, e3x, e3y)
        a1, a2 = self._a[0], self._a[1]
        # dP3 = a1 dtheta1 n(theta1) + a2 dphi2 n(phi2), n(a) = (-sin a, cos a)
        return np.array(
            [
                [-a1 * s1 - a2 * p21 * e2y, -a2 * p25 * e2y],
                [a1 * c1 + a2 * p21 * e2x, a2 * p25 * e2x],
            ]
        )

    @property
    def home_q(self) -> np.ndarray:
        """Nominal configuration [rad]: handle on the symmetry axis x = -a5/2, mid-height."""
        return self._home_q.copy()

    @property
    def base_points_m(self) -> tuple[tuple[str, tuple[float, float]], ...]:
        """The two base joints P1 = (0, 0) and P5 = (-a5, 0) [m]."""
        return (("P1", (0.0, 0.0)), ("P5", (-float(self.params.a5_m), 0.0)))

    @property
    def workspace_box_m(self) -> tuple[float, float, float, float]:
        """Rectangle centred on the home handle position [m], away from singularities."""
        lo, hi = self._axis_reach()
        half_h = 0.3 * (hi - lo)
        half_w = 0.25 * min(self._a[1], self._a[2])
        x0 = -0.5 * self._a[4]
        yc = 0.5 * (lo + hi)
        return (x0 - half_w, x0 + half_w, yc - half_h, yc + half_h)

    # ----- dynamics ---------------------------------------------------------------------
    @cython.ccall
    def _core(
        self, q1: float, q2: float, dq1: float, dq2: float, fx: float, fy: float
    ) -> tuple[float, float, float, float, float]:
        # Annotated locals are C doubles when the module is compiled (setup.py).
        a1: float
        a2: float
        a3: float
        a4: float
        c1: float
        s1: float
        c5: float
        s5: float
        e2x: float
        e2y: float
        e3x: float
        e3y: float
        p21: float
        p25: float
        p31: float
        p35: float
        k2: float
        k3: float
        b0: float
        b1: float
        b2: float
        b3: float
        a1, a2, a3, a4, _ = self._a
        c1, s1, c5, s5, _, e2x, e2y, e3x, e3y, _ = self._fk(q1, q2)
        p21, p25, p31, p35, k2, k3 = self._rates(c1, s1, c5, s5, e2x, e2y, e3x, e3y)
        phi2: float = math.atan2(e2y, e2x)
        phi3: float = math.atan2(e3y, e3x)
        w2 = p21 * dq1 + p25 * dq2  # dphi2 [rad/s]
        w3 = p31 * dq1 + p35 * dq2  # dphi3 [rad/s]
        # r = a1 dq1^2 e(theta1) + a2 w2^2 e2 - a4 dq2^2 e(theta5) - a3 w3^2 e3
        u1, u2, u5, u3 = a1 * dq1 * dq1, a2 * w2 * w2, a4 * dq2 * dq2, a3 * w3 * w3
        rx = u1 * c1 + u2 * e2x - u5 * c5 - u3 * e3x
        ry = u1 * s1 + u2 * e2y - u5 * s5 - u3 * e3y
        qf = self._q_view
        qf[0] = q1
        qf[1] = phi2 - q1
        qf[2] = q2
        qf[3] = phi3 - q2
        vf = self._v_view
        vf[0] = dq1
        vf[1] = w2 - dq1
        vf[2] = dq2
        vf[3] = w3 - dq2
        af = self._acc_view
        af[1] = (rx * e3x + ry * e3y) * k2
        af[3] = (rx * e2x + ry * e2y) * k3
        mm = pin.crba(self.model, self.data, self._q).tolist()
        b0, b1, b2, b3 = pin.rnea(self.model, self.data, self._q, self._v, self._acc).tolist()
        row0, row1, row2, row3 = mm
        ma: float = row0[0]  # chain L block
        mb: float = row0[1]
        md: float = row1[1]
        me: float = row2[2]  # chain R block
        mf: float = row2[3]
        mg: float = row3[3]
        sg1, sg2 = p21 - 1.0, p25  # S rows of psi2
        rh1, rh2 = p31, p35 - 1.0  # S rows of psi3
        m11 = ma + 2.0 * mb * sg1 + md * sg1 * sg1 + mg * rh1 * rh1
        m12 = (mb + md * sg1) * sg2 + (mf + mg * rh2) * rh1
        m22 = md * sg2 * sg2 + me + 2.0 * mf * rh2 + mg * rh2 * rh2
        r1 = -(b0 + sg1 * b1 + rh1 * b3)
        r2 = -(sg2 * b1 + b2 + rh2 * b3)
        if fx != 0.0 or fy != 0.0:
            # J^T f, J = [[-a1 s1 - a2 p21 e2y, -a2 p25 e2y], [a1 c1 + a2 p21 e2x, a2 p25 e2x]]
            r1 += (-a1 * s1 - a2 * p21 * e2y) * fx + (a1 * c1 + a2 * p21 * e2x) * fy
            r2 += a2 * p25 * (e2x * fy - e2y * fx)
        return m11, m12, m22, r1, r2


def make_robot(kind: str, params: ScaraParams | PantographParams | None = None) -> Robot:
    """Build a robot model.

    Args:
        kind: ``"pantograph"`` or ``"scara"``.
        params: Matching parameter dataclass; None for the documented defaults.

    Returns:
        A :class:`Pantograph` or :class:`Scara`.

    Raises:
        UserError: For an unknown kind or mismatched parameters.
    """
    if kind == "pantograph":
        if params is not None and not isinstance(params, PantographParams):
            raise UserError("pantograph needs PantographParams")
        return Pantograph(params)
    if kind == "scara":
        if params is not None and not isinstance(params, ScaraParams):
            raise UserError("scara needs ScaraParams")
        return Scara(params)
    raise UserError(f"unknown robot kind {kind!r} (expected 'pantograph' or 'scara')")
