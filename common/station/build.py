"""Build the robots, devices, controller and station constants from a configuration.

Shared by the simulator and the networked stations, so a networked run and a simulated run
of the same configuration use the same numbers.
"""

from __future__ import annotations

import dataclasses
from typing import Any

from common.config import Config
from common.control.controllers import Controller, make_controller, pd_gains
from common.control.dob import dob_params
from common.control.operator import HandParams
from common.control.reference import Reference, make_reference
from common.model.devices import Device, Disturbance, SimulatedDevice, SimulatedMaster
from common.model.robots import Robot, make_robot
from common.records import Pair
from common.station.master import MasterParams
from common.station.playout import PlayoutParams
from common.station.slave import SlaveParams
from common.units import NS_PER_S


def device_robot(config: Config, device: str) -> Robot:
    """The true robot of the master or the slave (base parameters plus the device's variation)."""
    dev = getattr(config, device)
    base = config.robot_params
    params = dataclasses.replace(
        base,
        inertia_scale=base.inertia_scale * dev.inertia_scale,
        payload_kg=base.payload_kg + dev.payload_kg,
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
    """The configured method with the module's tuning rules."""
    c = config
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
    )


def master_params(config: Config, delay_bound_s: tuple[float, float]) -> MasterParams:
    """Constants of the master station."""
    J_nom, b_nom = nominal_model(config)
    return MasterParams(
        controller=controller_from_config(config, delay_bound_s, J_nom, b_nom),
        dob=dob_params(J_nom, b_nom, config.dob.cutoff_rad_s, config.run.dt_s),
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
        prime_ns=round(r.prime_s * NS_PER_S),
    )


def slave_params(config: Config) -> SlaveParams:
    """Constants of the slave station."""
    J_nom, b_nom = nominal_model(config)
    s = config.safety
    return SlaveParams(
        dob=dob_params(J_nom, b_nom, config.dob.cutoff_rad_s, config.run.dt_s),
        hold_gains=pd_gains(J_nom, s.hold_omega_n_rad_s, 1.0),
        torque_limit_nm=config.slave.torque_limit_nm,
        watchdog_ns=round(s.watchdog_s * 1e9),
        max_command_age_ns=round(s.max_command_age_s * 1e9),
        max_command_torque_nm=s.max_command_torque_nm,
        max_command_angle_rad=s.max_command_angle_rad,
        max_hold_reach_rad=s.max_hold_reach_rad,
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


def reference_from_config(
    config: Config, robot: Robot, max_samples: int | None = None
) -> Reference:
    """The operator reference of the run, sampled at the loop rate (see make_reference)."""
    r = config.reference
    return make_reference(
        config.run.reference,
        robot,
        dt_s=config.run.dt_s,
        draw_s=r.draw_s,
        lead_s=r.lead_s,
        hold_s=r.hold_s,
        scale=r.scale,
        max_samples=max_samples,
    )


def device_disturbance(config: Config, device: str) -> Disturbance:
    """The configured external disturbance of one device."""
    dev = getattr(config, device)
    return Disturbance(dev.disturbance_nm, dev.disturbance_sine_nm, dev.disturbance_sine_hz)


def period_ns(config: Config) -> int:
    """The loop period of both stations. [ns]"""
    return round(config.run.dt_s * NS_PER_S)


def simulated_master(
    config: Config, reference: Reference, robot: Robot | None = None
) -> SimulatedMaster:
    """The simulated master robot (``robot``, default a new one) with the operator's hand."""
    op = config.operator
    return SimulatedMaster(
        robot if robot is not None else device_robot(config, "master"),
        config.run.dt_s,
        HandParams(op.stiffness_n_per_m, op.damping_ns_per_m),
        reference.x_m,
        reference.dx_m_s,
        reference.q_rad,
        device_disturbance(config, "master"),
    )


def slave_start_q(config: Config, reference: Reference) -> Pair:
    """Where the slave starts: the reference's start plus the configured offset. [rad]"""
    q0 = reference.q_rad[0]
    off = config.slave.initial_offset_rad
    return (float(q0[0]) + off[0], float(q0[1]) + off[1])


def simulated_slave(config: Config, reference: Reference) -> SimulatedDevice:
    """The simulated slave robot, at rest where the run starts."""
    return SimulatedDevice(
        device_robot(config, "slave"),
        config.run.dt_s,
        slave_start_q(config, reference),
        device_disturbance(config, "slave"),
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
