r"""The device seam: what a station reads from its robot and the torque it applies.

A station's period (:func:`common.station.slave.slave_period`,
:func:`common.station.master.master_period`) takes a :class:`DeviceReading` and returns the
motor torque; a :class:`Device` supplies one and applies the other. The simulated devices
here are the reference implementation: the simulator and the networked stations use them
alike, and a driver for real hardware replaces them without touching the core
(``--device module:Callable`` on the stations, ``docs/devices.md``).

* :class:`SimulatedSlave`: the slave robot (:mod:`common.model.robots`), its external
  disturbance, integrated over each period with the torque held (ZOH).
* :class:`SimulatedMaster`: the master robot with the operator's hand
  (:mod:`common.control.operator`) pulling its handle along the reference; the reading
  carries the force the handle's sensor measures.

Simulated time counts periods (``k * dt``), so a disturbance is the same function of time
in the simulator and through the relay.
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple, Protocol

import cython
import numpy as np

from common.control.operator import HandParams, hand_force
from common.model.environment import FREE, EnvironmentParams, contact
from common.model.robots import Robot
from common.records import ZERO, Int, Pair

NAN_PAIR: Pair = (math.nan, math.nan)
NAN_JACOBIAN = (math.nan, math.nan, math.nan, math.nan)
#: Nothing to touch.
FREE_SPACE = EnvironmentParams(FREE, (0.0, 0.0), (0.0, 1.0), 0.0, 0.0)


@cython.dataclasses.dataclass
class DeviceReading:
    """A device's sensors at the start of a period."""

    q_rad: Pair  # joint angles [rad]
    dq_rad_s: Pair  # joint velocities [rad/s]
    x_m: Pair  # handle (end-effector) position [m]
    # Measured external joint torque: the operator's J^T F_h on the master (its DOB is
    # told about it), zero on the slave. [N m]
    tau_ext_nm: Pair
    f_ext_n: Pair  # the measured external force on the handle [N]
    # What the simulated operator intends (NaN where nobody knows, e.g. a real hand). [m]
    x_target_m: Pair
    q_target_rad: Pair  # the same in joint space [rad]
    # Handle Jacobian J(q), (J11, J12, J21, J22), handle velocity = J dq. [m/rad]
    jacobian: tuple = NAN_JACOBIAN
    # How deep the handle is in the environment (simulated slave; NaN if unknown). [m]
    contact_depth_m: float = math.nan


class Device(Protocol):
    """What a station needs from its robot, simulated or real.

    ``read`` samples the sensors at the start of a period; ``apply`` commands the motor
    torque for the rest of it (a simulated device integrates its plant over the period
    there). A real driver's ``apply`` returns at once: time passes by itself.
    """

    def read(self) -> DeviceReading:
        """The sensors now."""
        ...

    def apply(self, tau_nm: Pair) -> None:
        """Command the motor torque until the next ``apply`` [N m]."""
        ...

    def close(self) -> None:
        """The run is over: release the hardware (brakes on, bus closed).

        A station that ends (its run, a signal, an error, a failure to connect) applies
        zero torque, then calls this once (``plumbing.station.Station.stop_device``); a
        driver without it is still given the zero torque.
        """
        ...


class Disturbance(NamedTuple):
    """External joint torque on a device: constant plus sine (Lemma 1's test input)."""

    constant_nm: Pair
    sine_nm: Pair
    sine_hz: float

    def at(self, t_s: float) -> np.ndarray:
        """Torque at time t. [N m]"""
        s = np.sin(2.0 * np.pi * self.sine_hz * t_s)
        return np.array(
            [self.constant_nm[0] + self.sine_nm[0] * s, self.constant_nm[1] + self.sine_nm[1] * s]
        )

    @property
    def active(self) -> bool:
        """Whether any disturbance is configured."""
        return any(self.constant_nm) or any(self.sine_nm)


NO_DISTURBANCE = Disturbance(ZERO, ZERO, 0.0)


@cython.cclass
class SimulatedDevice:
    """A simulated robot integrated one period per :meth:`apply` (semi-implicit Euler).

    Args:
        robot: The true robot.
        dt_s: Loop period. [s]
        q0: Initial joint angles, at rest. [rad]
        disturbance: External joint torque acting on it.
    """

    robot: Robot
    dt_s: float
    disturbance: Any
    disturbed: bool
    environment: EnvironmentParams
    depth: float  # penetration at the last read [m]
    k: Int  # periods integrated so far
    q0: float  # joint state [rad], [rad/s]
    q1: float
    dq0: float
    dq1: float
    f0: float  # external handle force held over the period [N]
    f1: float

    def __init__(
        self,
        robot: Robot,
        dt_s: float,
        q0: Pair,
        disturbance: Disturbance = NO_DISTURBANCE,
        environment: EnvironmentParams = FREE_SPACE,
    ) -> None:
        self.robot = robot
        self.dt_s = dt_s
        self.disturbance = disturbance
        self.disturbed = disturbance.active
        self.environment = environment
        self.depth = 0.0
        self.k = 0
        self.q0 = float(q0[0])
        self.q1 = float(q0[1])
        self.dq0 = 0.0
        self.dq1 = 0.0
        self.f0 = 0.0
        self.f1 = 0.0

    @cython.ccall
    def read(self) -> DeviceReading:
        """Joint state, handle and the environment's force on it now (held over the period).

        The contact force is what a handle force sensor would measure; the plant applies it
        over the period that follows (explicit in the contact state, like the inputs).
        """
        x0: float
        x1: float
        j11: float
        j12: float
        j21: float
        j22: float
        x0, x1, j11, j12, j21, j22 = self.robot.handle_floats(self.q0, self.q1)
        if self.environment.kind != FREE:
            v0: float = j11 * self.dq0 + j12 * self.dq1
            v1: float = j21 * self.dq0 + j22 * self.dq1
            self.f0, self.f1, self.depth = contact(self.environment, x0, x1, v0, v1)
        return DeviceReading(
            (self.q0, self.q1),
            (self.dq0, self.dq1),
            (x0, x1),
            ZERO,
            (self.f0, self.f1),
            NAN_PAIR,
            NAN_PAIR,
            (j11, j12, j21, j22),
            self.depth,
        )

    @cython.ccall
    def apply(self, tau_nm: Pair) -> None:
        """Integrate one period with ``tau_nm`` and the disturbance held.

        Raises:
            ModelError: The linkage reached a singularity.
        """
        t0: float = tau_nm[0]
        t1: float = tau_nm[1]
        if self.disturbed:
            d = self.disturbance.at(self.k * self.dt_s)
            t0, t1 = t0 + d[0], t1 + d[1]
        self.q0, self.q1, self.dq0, self.dq1 = self.robot.step_floats(
            self.q0, self.q1, self.dq0, self.dq1, t0, t1, self.f0, self.f1, self.dt_s
        )
        self.k += 1

    def close(self) -> None:
        """A simulated robot holds nothing to release."""


@cython.cclass
class SimulatedMaster(SimulatedDevice):
    """The master robot with the operator's hand pulling the handle along a reference.

    Args:
        robot: The true master robot.
        dt_s: Loop period. [s]
        hand: The hand's impedance.
        x_ref: Reference handle positions, one per period (held after the end). [m]
        dx_ref: Reference handle velocities. [m/s]
        q_ref: The reference in joint space. [rad]
        disturbance: External joint torque acting on the master.
    """

    hand: HandParams
    x_ref: list
    dx_ref: list
    q_ref: list
    n_ref: Int

    def __init__(
        self,
        robot: Robot,
        dt_s: float,
        hand: HandParams,
        x_ref: Any,
        dx_ref: Any,
        q_ref: Any,
        disturbance: Disturbance = NO_DISTURBANCE,
    ) -> None:
        q_ref = [tuple(r) for r in np.asarray(q_ref, dtype=float).tolist()]
        super().__init__(robot, dt_s, q_ref[0], disturbance)
        self.hand = hand
        self.x_ref = [tuple(r) for r in np.asarray(x_ref, dtype=float).tolist()]
        self.dx_ref = [tuple(r) for r in np.asarray(dx_ref, dtype=float).tolist()]
        self.q_ref = q_ref
        self.n_ref = len(q_ref)

    @cython.ccall
    def read(self) -> DeviceReading:
        """Joints, handle, and the hand force the handle's sensor measures now."""
        x0: float
        x1: float
        j11: float
        j12: float
        j21: float
        j22: float
        fh0: float
        fh1: float
        x0, x1, j11, j12, j21, j22 = self.robot.handle_floats(self.q0, self.q1)
        kr = self.k if self.k < self.n_ref else self.n_ref - 1
        x_ref = self.x_ref[kr]
        fh0, fh1 = hand_force(
            self.hand, x_ref, self.dx_ref[kr], x0, x1, j11, j12, j21, j22, self.dq0, self.dq1
        )
        self.f0 = fh0
        self.f1 = fh1
        return DeviceReading(
            (self.q0, self.q1),
            (self.dq0, self.dq1),
            (x0, x1),
            (j11 * fh0 + j21 * fh1, j12 * fh0 + j22 * fh1),
            (fh0, fh1),
            x_ref,
            self.q_ref[kr],
            (j11, j12, j21, j22),
            math.nan,
        )


# The slave is a simulated robot in its environment.
SimulatedSlave = SimulatedDevice
