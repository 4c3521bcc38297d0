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

Both read their state through :class:`SensorParams` (``[sensors]``, ``docs/conditions.md``):
encoders that quantize the angles, a velocity by filtered differentiation of the encoder,
noise on the handle force sensor, and a computation delay between the reading and the
torque reaching the motor. The defaults are ideal sensors (the true state, at once); the
physics (contact, the operator's hand) always sees the true state.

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
    # The external force on the handle: the true one in simulation (the metrics' truth),
    # the force sensor's reading on hardware. [N]
    f_ext_n: Pair
    # What the simulated operator intends (NaN where nobody knows, e.g. a real hand). [m]
    x_target_m: Pair
    q_target_rad: Pair  # the same in joint space [rad]
    # Handle Jacobian J(q), (J11, J12, J21, J22), handle velocity = J dq. [m/rad]
    jacobian: tuple = NAN_JACOBIAN
    # How deep the handle is in the environment (simulated slave; NaN if unknown). [m]
    contact_depth_m: float = math.nan
    # The handle force sensor's reading, its noise included; NaN: f_ext_n is the reading. [N]
    f_sensor_n: Pair = NAN_PAIR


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


@cython.dataclasses.dataclass
class SensorParams:
    """How a simulated device's sensors and driver see its true state (``[sensors]``)."""

    step_rad: float  # encoder resolution, 2 pi / counts per revolution; 0: exact [rad]
    velocity_gain: float  # gain of the velocity low-pass per period (velocity_gain()); 0: true
    force_noise_std_n: float  # white noise on each axis of the handle force sensor [N]
    compute_delay_periods: Int  # periods between a reading and its torque at the motor


#: Ideal sensors: the true state, the torque at once.
IDEAL_SENSORS = SensorParams(0.0, 0.0, 0.0, 0)


@cython.ccall
def encoder_angle(q_rad: float, step_rad: float) -> float:
    """What an encoder of resolution ``step_rad`` reads of angle ``q_rad`` (0: exact). [rad]

    The nearest count: the reading's error is within half a count, of zero mean.
    """
    if step_rad <= 0.0:
        return q_rad
    return math.floor(q_rad / step_rad + 0.5) * step_rad


@cython.ccall
def velocity_gain(cutoff_hz: float, dt_s: float) -> float:
    """Per-period gain ``1 - exp(-2 pi f_c dt)`` of a first-order low-pass, exact (0: none)."""
    if cutoff_hz <= 0.0:
        return 0.0
    return 1.0 - math.exp(-2.0 * math.pi * cutoff_hz * dt_s)


@cython.ccall
def differentiated(
    v_prev: float, q_rad: float, q_prev_rad: float, dt_s: float, gain: float
) -> float:
    """One period of the filtered difference: ``v + gain * ((q - q_prev) / dt - v)``. [rad/s]

    A pseudo-derivative ``w s / (s + w)`` of the encoder angle (``w = 2 pi f_c``).
    """
    return v_prev + gain * ((q_rad - q_prev_rad) / dt_s - v_prev)


@cython.cclass
class SimulatedDevice:
    """A simulated robot integrated one period per :meth:`apply` (semi-implicit Euler).

    Args:
        robot: The true robot.
        dt_s: Loop period. [s]
        q0: Initial joint angles, at rest. [rad]
        disturbance: External joint torque acting on it.
        environment: What its handle touches.
        sensors: How its sensors see the state (ideal by default).
        noise: Random stream of the force sensor's noise (``numpy.random.Generator``;
            needed only with ``sensors.force_noise_std_n`` > 0).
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
    sensors: SensorParams
    ideal: bool  # ideal sensors: the reading is the true state
    mq0: float  # the sensors' joint angles and velocities, sampled after each period
    mq1: float
    mv0: float
    mv1: float
    fn0: float  # the force sensor's noise of this period [N]
    fn1: float
    rng: Any  # numpy Generator of the force noise (None without noise)
    noise: list  # drawn standard normals, used two per period
    noise_at: Int
    torques: list  # torques computed and not yet at the motor (compute delay) [N m]

    def __init__(
        self,
        robot: Robot,
        dt_s: float,
        q0: Pair,
        disturbance: Disturbance = NO_DISTURBANCE,
        environment: EnvironmentParams = FREE_SPACE,
        sensors: SensorParams = IDEAL_SENSORS,
        noise: Any = None,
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
        self.sensors = sensors
        self.ideal = (
            sensors.step_rad <= 0.0
            and sensors.velocity_gain <= 0.0
            and sensors.force_noise_std_n <= 0.0
        )
        if sensors.force_noise_std_n > 0.0 and noise is None:
            raise ValueError("a force sensor with noise needs a random stream")
        self.rng = noise
        self.noise = []
        self.noise_at = 0
        self.torques = [ZERO] * sensors.compute_delay_periods
        self.mq0 = encoder_angle(self.q0, sensors.step_rad)
        self.mq1 = encoder_angle(self.q1, sensors.step_rad)
        self.mv0 = 0.0
        self.mv1 = 0.0
        self.fn0 = 0.0
        self.fn1 = 0.0
        self._sample()

    @cython.ccall
    def _sample(self) -> None:
        """The sensors after a period: encoder angles, filtered velocity, force noise."""
        sp: SensorParams = self.sensors
        if self.ideal:
            return
        m0: float = encoder_angle(self.q0, sp.step_rad)
        m1: float = encoder_angle(self.q1, sp.step_rad)
        if sp.velocity_gain > 0.0:
            self.mv0 = differentiated(self.mv0, m0, self.mq0, self.dt_s, sp.velocity_gain)
            self.mv1 = differentiated(self.mv1, m1, self.mq1, self.dt_s, sp.velocity_gain)
        else:
            self.mv0 = self.dq0
            self.mv1 = self.dq1
        self.mq0 = m0
        self.mq1 = m1
        if sp.force_noise_std_n > 0.0:
            if self.noise_at + 2 > len(self.noise):
                self.noise = self.rng.standard_normal(4096).tolist()
                self.noise_at = 0
            self.fn0 = sp.force_noise_std_n * self.noise[self.noise_at]
            self.fn1 = sp.force_noise_std_n * self.noise[self.noise_at + 1]
            self.noise_at += 2

    @cython.ccall
    def read(self) -> DeviceReading:
        """Joint state, handle and the environment's force on it now (held over the period).

        The contact force is what a handle force sensor would measure; the plant applies it
        over the period that follows (explicit in the contact state, like the inputs). With
        non-ideal sensors the joint state, handle and Jacobian are the sensors' (the
        encoder angles and the filtered velocity), ``f_sensor_n`` the force sensor's
        reading with its noise; the contact and ``f_ext_n`` stay the true ones.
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
        q = (self.q0, self.q1)
        dq = (self.dq0, self.dq1)
        f_sensor = (self.f0, self.f1)
        if not self.ideal:
            if self.sensors.step_rad > 0.0:
                x0, x1, j11, j12, j21, j22 = self.robot.handle_floats(self.mq0, self.mq1)
            q = (self.mq0, self.mq1)
            dq = (self.mv0, self.mv1)
            f_sensor = (self.f0 + self.fn0, self.f1 + self.fn1)
        return DeviceReading(
            q, dq, (x0, x1), ZERO, (self.f0, self.f1), NAN_PAIR, NAN_PAIR,
            (j11, j12, j21, j22), self.depth, f_sensor,
        )  # fmt: skip

    @cython.ccall
    def apply(self, tau_nm: Pair) -> None:
        """Integrate one period with ``tau_nm`` and the disturbance held.

        With a computation delay of ``d`` periods the motor gets the torque computed ``d``
        periods earlier (zero torque before the first).

        Raises:
            ModelError: The linkage reached a singularity.
        """
        if self.sensors.compute_delay_periods > 0:
            self.torques.append(tau_nm)
            tau_nm = self.torques.pop(0)
        t0: float = tau_nm[0]
        t1: float = tau_nm[1]
        if self.disturbed:
            d = self.disturbance.at(self.k * self.dt_s)
            t0, t1 = t0 + d[0], t1 + d[1]
        self.q0, self.q1, self.dq0, self.dq1 = self.robot.step_floats(
            self.q0, self.q1, self.dq0, self.dq1, t0, t1, self.f0, self.f1, self.dt_s
        )
        self.k += 1
        self._sample()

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
        sensors: How its sensors see the state (ideal by default).
        noise: Random stream of the hand force sensor's noise.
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
        sensors: SensorParams = IDEAL_SENSORS,
        noise: Any = None,
    ) -> None:
        q_ref = [tuple(r) for r in np.asarray(q_ref, dtype=float).tolist()]
        super().__init__(robot, dt_s, q_ref[0], disturbance, FREE_SPACE, sensors, noise)
        self.hand = hand
        self.x_ref = [tuple(r) for r in np.asarray(x_ref, dtype=float).tolist()]
        self.dx_ref = [tuple(r) for r in np.asarray(dx_ref, dtype=float).tolist()]
        self.q_ref = q_ref
        self.n_ref = len(q_ref)

    @cython.ccall
    def read(self) -> DeviceReading:
        """Joints, handle, and the hand force the handle's sensor measures now.

        The hand acts on the true handle; with non-ideal sensors the reading's joints,
        handle and Jacobian are the sensors', and ``tau_ext_nm`` is the force sensor's
        reading (with its noise) through the measured Jacobian.
        """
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
        q = (self.q0, self.q1)
        dq = (self.dq0, self.dq1)
        fs0: float = fh0
        fs1: float = fh1
        if not self.ideal:
            if self.sensors.step_rad > 0.0:
                x0, x1, j11, j12, j21, j22 = self.robot.handle_floats(self.mq0, self.mq1)
            q = (self.mq0, self.mq1)
            dq = (self.mv0, self.mv1)
            fs0 += self.fn0
            fs1 += self.fn1
        return DeviceReading(
            q, dq, (x0, x1), (j11 * fs0 + j21 * fs1, j12 * fs0 + j22 * fs1), (fh0, fh1), x_ref,
            self.q_ref[kr], (j11, j12, j21, j22), math.nan, (fs0, fs1),
        )  # fmt: skip


# The slave is a simulated robot in its environment.
SimulatedSlave = SimulatedDevice
