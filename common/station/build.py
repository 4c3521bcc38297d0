"""Build the robots, devices, controller and station constants from a configuration.

Shared by the simulator and the networked stations, so a networked run and a simulated run
of the same configuration use the same numbers.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import numpy as np

from common.config import Config, apply_set
from common.control.controllers import Controller, make_controller, pd_gains
from common.control.dob import DobParams, dob_params
from common.control.methods import method as method_record
from common.control.operator import HandParams
from common.control.reference import Press, Reference, make_reference
from common.errors import UserError
from common.model.devices import (
    FREE_SPACE,
    Device,
    Disturbance,
    SensorParams,
    SimulatedDevice,
    SimulatedMaster,
    velocity_gain,
)
from common.model.environment import FREE, SURFACE, EnvironmentParams
from common.model.robots import Robot, make_robot
from common.records import Pair
from common.station.master import MasterParams
from common.station.playout import PlayoutParams
from common.station.slave import SlaveParams
from common.units import NS_PER_S

# spawn_key of the force sensors' noise streams (apart from the channel's).
SENSOR_STREAM = 0x5E45


def device_robot(config: Config, device: str) -> Robot:
    """The true robot of the master or the slave (base parameters plus the device's variation).

    The master carries the operator's hand on its handle (``operator.hand_mass_kg``).
    """
    dev = getattr(config, device)
    base = config.robot_params
    hand = config.operator.hand_mass_kg if device == "master" else 0.0
    params = dataclasses.replace(
        base,
        inertia_scale=base.inertia_scale * dev.inertia_scale,
        payload_kg=base.payload_kg + dev.payload_kg + hand,
        coulomb_nm=tuple(float(c) for c in dev.coulomb_nm),
        viscous_nms_per_rad=tuple(b * dev.viscous_scale for b in base.viscous_nms_per_rad),
    )
    return make_robot(config.run.robot, params)


def nominal_robot(config: Config) -> Robot:
    """The robot the observers believe in (eq. 4)."""
    base = config.robot_params
    nom = config.nominal
    params = dataclasses.replace(
        base,
        inertia_scale=base.inertia_scale * nom.inertia_scale,
        payload_kg=nom.payload_kg,
        coulomb_nm=(0.0, 0.0),
    )
    return make_robot(config.run.robot, params)


def nominal_model(config: Config) -> tuple[Pair, Pair]:
    """(J_nom, b_nom): diag M at the mid-workspace configuration and the nominal viscous friction.

    Identical on master, slave and in the predictor (``docs/method.md``).
    """
    robot = nominal_robot(config)
    J = robot.diagonal_inertia(robot.home_q)
    b = config.nominal.viscous_nms_per_rad or robot.params.viscous_nms_per_rad
    return (float(J[0]), float(J[1])), (float(b[0]), float(b[1]))


def controller_from_config(
    config: Config, delay_bound_s: tuple[float, float], J_nom: Pair, b_nom: Pair
) -> Controller:
    """The configured method with the module's tuning rules.

    A variant's settings (``common.control.methods.Method.settings``) apply over the
    configuration's.
    """
    c = config
    for key, value in method_record(c.run.method).settings:
        c = apply_set(c, f"{key}={value}")
    return make_controller(
        c.run.method,
        J_nom=J_nom,
        b_nom=b_nom,
        dt_s=c.run.dt_s,
        omega_n_rad_s=c.pd.omega_n_rad_s,
        zeta=c.pd.zeta,
        delay_bound_s=delay_bound_s,
        smo_slope_c=c.smo.slope_c,
        smo_k_per_inertia=c.smo.k_per_inertia,
        smo_boundary_layer=c.smo.boundary_layer,
        smo_switching_sign=c.smo.switching_sign,
        smo_history_s=c.smo.history_s,
        plike_damping_margin=c.plike.damping_margin,
        plike_use_dob=c.plike.use_dob,
        cdob_cutoff_rad_s=c.cdob.cutoff_rad_s,
        contact_omega_n_rad_s=c.force.slave_omega_n_rad_s,
        local_omega_n_rad_s=c.force.local_omega_n_rad_s,
        follow_omega_n_rad_s=c.pd.follow_omega_n_rad_s,
        wave_impedance_scale=c.force.wave_impedance_scale,
        wave_filter_hz=c.force.wave_filter_hz,
        wave_matched=c.force.wave_matching,
        model=nominal_robot(c) if method_record(c.run.method).needs_slave_model else None,
        surface_limits=(
            c.force.contact_threshold_n,
            c.force.min_stiffness_n_per_m,
            c.force.max_stiffness_n_per_m,
            c.force.surface_rate_m_s,
        ),
    )


def station_dob(config: Config, J_nom: Pair, b_nom: Pair) -> DobParams:
    """A station's DOB constants on the nominal model (``[dob]``, the computation delay)."""
    return dob_params(
        J_nom, b_nom, config.dob.cutoff_rad_s, config.run.dt_s,
        config.sensors.compute_delay_periods,
    )  # fmt: skip


def master_params(config: Config, delay_bound_s: tuple[float, float]) -> MasterParams:
    """Constants of the master station."""
    J_nom, b_nom = nominal_model(config)
    return MasterParams(
        controller=controller_from_config(config, delay_bound_s, J_nom, b_nom),
        dob=station_dob(config, J_nom, b_nom),
        torque_limit_nm=config.master.torque_limit_nm,
        playout=playout_params(config),
    )


def playout_params(config: Config) -> PlayoutParams:
    """Constants of both stations' playouts (``[receiver]``; the sender's period is ours)."""
    r = config.receiver
    p = period_ns(config)
    return PlayoutParams(
        period_ns=p,
        adaptive=r.playout == "adaptive",
        quantile=r.quantile,
        window=max(1, round(r.window_s * NS_PER_S / p)),
        margin_ns=round(r.margin_s * NS_PER_S),
        max_rate=r.max_rate,
        deadband_ns=round(r.deadband_s * NS_PER_S),
        deadband_spread=r.deadband_spread,
        max_added_ns=round(r.max_added_s * NS_PER_S),
        reanchor_gap_ns=round(r.reanchor_gap_s * NS_PER_S),
        # a run of missing messages shorter than a gap is bridged by the blend
        bridge=max(1, round(r.reanchor_gap_s * NS_PER_S / p)),
        prime_ns=round(r.prime_s * NS_PER_S),
        in_order_window=max(1, round(max(r.in_order_window_s, r.window_s) * NS_PER_S / p)),
    )


def slave_params(config: Config) -> SlaveParams:
    """Constants of the slave station."""
    J_nom, b_nom = nominal_model(config)
    s = config.safety
    return SlaveParams(
        dob=station_dob(config, J_nom, b_nom),
        hold_gains=pd_gains(J_nom, s.hold_omega_n_rad_s, 1.0),
        torque_limit_nm=config.slave.torque_limit_nm,
        watchdog_ns=round(s.watchdog_s * 1e9),
        max_command_age_ns=round(s.max_command_age_s * 1e9),
        max_command_torque_nm=s.max_command_torque_nm,
        max_command_angle_rad=s.max_command_angle_rad,
        max_hold_reach_rad=s.max_hold_reach_rad,
        gap_ns=round(config.receiver.reanchor_gap_s * 1e9),
        gap_reach_m=s.gap_reach_m,
        reengage_ns=round(s.reengage_s * 1e9),
        max_rate=config.receiver.max_rate,
        model=nominal_robot(config),
        rfob_pole=math.exp(-config.force.rfob_cutoff_rad_s * config.run.dt_s),
        force_sensor=config.force.source == "sensor",
        drift_rate=config.force.drift_rate_1_s,
        wave_pole=math.exp(-2.0 * math.pi * config.force.wave_filter_hz * config.run.dt_s),
        playout=playout_params(config),
    )


def run_duration_s(
    config: Config, reference_s: float, delay_bound_s: tuple[float, float], override: float | None
) -> float:
    """How long a run lasts [s]: ``override``, else ``run.duration_s``.

    0 means the reference plus one round trip of the delay bounds, so that the master's
    final hold reaches the slave and its effect comes back before the end (the final error
    is then that of the held position).
    """
    dur = override if override is not None else config.run.duration_s
    if dur <= 0.0:
        dur = reference_s + delay_bound_s[0] + delay_bound_s[1]
    return dur


def environment_params(config: Config, robot: Robot) -> EnvironmentParams:
    """The slave's environment: the configured surface placed relative to the workspace.

    Raises:
        UserError: The surface cuts through the robot's base or leaves the workspace centre
            (where the press starts) inside the object.
    """
    env = config.environment
    if env.kind == "free":
        return FREE_SPACE
    n = np.asarray(env.normal, dtype=float)
    n = n / np.linalg.norm(n)
    x_min, x_max, y_min, y_max = robot.workspace_box_m
    centre = np.array([0.5 * (x_min + x_max), 0.5 * (y_min + y_max)])
    point = centre - env.offset_m * n
    for name, base in robot.base_points_m:
        if float(n @ (np.asarray(base) - point)) <= 0.0:
            raise UserError(
                f"the {env.kind}'s surface passes through or behind the robot's base "
                f"({name} at {tuple(base)}): change environment.normal or offset_m"
            )
    k, b = env.contact
    return EnvironmentParams(SURFACE, (float(point[0]), float(point[1])),
                             (float(n[0]), float(n[1])), k, b)  # fmt: skip


def reference_from_config(
    config: Config, robot: Robot, max_samples: int | None = None
) -> Reference:
    """The operator reference of the run, sampled at the loop rate (see make_reference)."""
    r = config.reference
    press = None
    if config.run.reference == "press":
        env = environment_params(config, robot)
        if env.kind == FREE:
            raise UserError("--reference press needs an object: --environment wall or soft")
        depth = r.press_force_n / config.operator.stiffness_n_per_m
        press = Press(env.point_m, env.normal, depth, r.press_speed_m_s, r.press_ramp_s,
                      r.press_hold_s)  # fmt: skip
    return make_reference(
        config.run.reference,
        robot,
        dt_s=config.run.dt_s,
        draw_s=r.draw_s,
        lead_s=r.lead_s,
        hold_s=r.hold_s,
        scale=r.scale,
        max_samples=max_samples,
        press=press,
    )


def device_disturbance(config: Config, device: str) -> Disturbance:
    """The configured external disturbance of one device."""
    dev = getattr(config, device)
    return Disturbance(dev.disturbance_nm, dev.disturbance_sine_nm, dev.disturbance_sine_hz)


def period_ns(config: Config) -> int:
    """The loop period of both stations. [ns]"""
    return round(config.run.dt_s * NS_PER_S)


def sensor_params(config: Config) -> SensorParams:
    """The simulated devices' sensors (``[sensors]``)."""
    sc = config.sensors
    return SensorParams(
        sc.step_rad(config.run.robot),
        velocity_gain(sc.velocity_cutoff_hz, config.run.dt_s),
        sc.force_noise_std_n,
        sc.compute_delay_periods,
    )


def sensor_noise(config: Config, device: str) -> np.random.Generator | None:
    """The random stream of a device's force-sensor noise (None without noise).

    Its own stream of ``run.seed`` per device: the channel's draws do not change with it.
    """
    if config.sensors.force_noise_std_n <= 0.0:
        return None
    tag = (SENSOR_STREAM, 0 if device == "master" else 1)
    return np.random.default_rng(np.random.SeedSequence(config.run.seed, spawn_key=tag))


def simulated_master(
    config: Config, reference: Reference, robot: Robot | None = None
) -> SimulatedMaster:
    """The simulated master robot (``robot``, default a new one) with the operator's hand."""
    op = config.operator
    damping = op.press_damping_ns_per_m if config.run.reference == "press" else op.damping_ns_per_m
    return SimulatedMaster(
        robot if robot is not None else device_robot(config, "master"),
        config.run.dt_s,
        HandParams(op.stiffness_n_per_m, damping),
        reference.x_m,
        reference.dx_m_s,
        reference.q_rad,
        device_disturbance(config, "master"),
        sensor_params(config),
        sensor_noise(config, "master"),
    )


def slave_start_q(config: Config, reference: Reference) -> Pair:
    """Where the slave starts: the reference's start plus the configured offset. [rad]"""
    q0 = reference.q_rad[0]
    off = config.slave.initial_offset_rad
    return (float(q0[0]) + off[0], float(q0[1]) + off[1])


def simulated_slave(config: Config, reference: Reference) -> SimulatedDevice:
    """The simulated slave robot in its environment, at rest where the run starts."""
    robot = device_robot(config, "slave")
    return SimulatedDevice(
        robot,
        config.run.dt_s,
        slave_start_q(config, reference),
        device_disturbance(config, "slave"),
        environment_params(config, robot),
        sensor_params(config),
        sensor_noise(config, "slave"),
    )


def simulated_device(config: Config, role: str) -> Device:
    """The default ``--device`` of a station: the simulated robot of ``role``.

    Args:
        config: The run's configuration (robot, device variations, reference, operator).
        role: ``"master"`` or ``"slave"``.
    """
    robot = device_robot(config, "master")
    reference = reference_from_config(config, robot)
    if role == "master":
        return simulated_master(config, reference, robot)
    return simulated_slave(config, reference)


def describe_setup(config: Config, controller: Controller) -> dict[str, Any]:
    """Derived numbers worth recording next to the configuration."""
    J_nom, b_nom = nominal_model(config)
    return {"J_nom": list(J_nom), "b_nom": list(b_nom), "controller": controller.describe()}
