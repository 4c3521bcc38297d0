"""Run configuration: frozen dataclasses, TOML files and ``--set section.key=value``.

Every tunable of the simulator and the stations lives here, one dataclass per concern.
Defaults are in code; a TOML file and repeatable ``--set`` overrides change them. Unknown
sections or keys are errors, never ignored. The commands read the file
(:func:`plumbing.files.load_config`); this module parses its text.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
import types
import typing
from dataclasses import dataclass, field
from typing import Any

from common.control.methods import DEFAULT_METHOD
from common.control.methods import method as method_record
from common.errors import UserError

ROBOTS = ("pantograph", "scara")
REFERENCES = ("five", "circle", "step", "press")
ENVIRONMENTS = ("free", "wall", "soft")
__all__ = ["ENVIRONMENTS", "REFERENCES", "ROBOTS", "Config", "resolve"]


def _finite(name: str, value: float, *, positive: bool = False, nonneg: bool = False) -> None:
    if not math.isfinite(value):
        raise UserError(f"{name} must be finite, got {value}")
    if positive and value <= 0:
        raise UserError(f"{name} must be > 0, got {value}")
    if nonneg and value < 0:
        raise UserError(f"{name} must be >= 0, got {value}")


@dataclass(frozen=True)
class RunConfig:
    """What to run."""

    # "pantograph" (the paper's experiment) or "scara" (its simulations).
    robot: str = "pantograph"
    # Controller name, one of common.control.methods.REGISTRY.
    method: str = DEFAULT_METHOD
    # Operator reference: "five" (paper Fig. 8), "circle", "step" or "press" (contact).
    reference: str = "five"
    # Seed of every random stream (channel delays, loss, duplication). [-]
    seed: int = 0
    # Simulated duration; 0 means "reference length plus its final hold". [s]
    duration_s: float = 0.0
    # Control loop rate of both stations. [Hz]
    rate_hz: float = 1000.0
    # The named condition (``--condition``: conditions/NAME.toml or a file's stem) applied
    # before the configuration file and ``--set``; "ideal" is the defaults.
    condition: str = "ideal"

    def __post_init__(self) -> None:
        if self.robot not in ROBOTS:
            raise UserError(f"unknown robot '{self.robot}' (choose from {', '.join(ROBOTS)})")
        method_record(self.method)  # a registered name (UserError otherwise)
        if self.reference not in REFERENCES:
            raise UserError(
                f"unknown reference '{self.reference}' (choose from {', '.join(REFERENCES)})"
            )
        if self.seed < 0:
            raise UserError(f"seed must be >= 0, got {self.seed}")
        _finite("run.duration_s", self.duration_s, nonneg=True)
        _finite("run.rate_hz", self.rate_hz, positive=True)
        if not 10.0 <= self.rate_hz <= 20000.0:
            raise UserError(f"run.rate_hz must be within 10..20000 Hz, got {self.rate_hz}")

    @property
    def dt_s(self) -> float:
        """Loop period. [s]"""
        return 1.0 / self.rate_hz


@dataclass(frozen=True)
class DeviceConfig:
    """How one physical device (master or slave) differs from the base robot parameters."""

    # Multiplies every link mass and inertia of the true robot. [-]
    inertia_scale: float = 1.0
    # Point mass carried at the handle / end effector. [kg]
    payload_kg: float = 0.0
    # Coulomb friction per actuated joint. [N m]
    coulomb_nm: tuple[float, float] = (0.0, 0.0)
    # Multiplies the base viscous friction. [-]
    viscous_scale: float = 1.0
    # Initial joint offset from the reference start configuration. [rad]
    initial_offset_rad: tuple[float, float] = (0.0, 0.0)
    # Constant external joint disturbance. [N m]
    disturbance_nm: tuple[float, float] = (0.0, 0.0)
    # Amplitude of a sinusoidal joint disturbance. [N m]
    disturbance_sine_nm: tuple[float, float] = (0.0, 0.0)
    # Frequency of the sinusoidal disturbance. [Hz]
    disturbance_sine_hz: float = 0.5
    # Motor torque saturation per joint. [N m]
    torque_limit_nm: float = 5.0

    def __post_init__(self) -> None:
        _finite("inertia_scale", self.inertia_scale, positive=True)
        _finite("payload_kg", self.payload_kg, nonneg=True)
        _finite("viscous_scale", self.viscous_scale, nonneg=True)
        _finite("disturbance_sine_hz", self.disturbance_sine_hz, nonneg=True)
        _finite("torque_limit_nm", self.torque_limit_nm, positive=True)
        for name in ("coulomb_nm", "initial_offset_rad", "disturbance_nm", "disturbance_sine_nm"):
            for v in getattr(self, name):
                _finite(name, v)
        for v in self.coulomb_nm:
            _finite("coulomb_nm", v, nonneg=True)


@dataclass(frozen=True)
class SensorsConfig:
    """What the simulated devices' sensors and drivers make of the true state.

    The defaults are ideal sensors: exact joint angles and velocities, a noiseless handle
    force sensor, the torque applied the moment it is computed. A real driver
    (``--device``) reports its own sensors; these settings model them in simulation.
    """

    # Encoder counts per joint revolution; the angles are quantized to 2 pi / cpr. 0: exact
    # angles. [1/rev]
    encoder_cpr: int = 0
    # The SCARA's joint encoders when they differ (0: encoder_cpr). A SCARA's joints are
    # driven through gearheads with the encoder on the motor, so its joint resolution is the
    # motor encoder's counts times the gear ratio, far finer than a direct-drive
    # pantograph's. [1/rev]
    scara_encoder_cpr: int = 0
    # Velocity by differentiating the (quantized) angle, low-passed at this cut-off
    # (first order, exact discretization); 0: the true velocity. [Hz]
    velocity_cutoff_hz: float = 0.0
    # Standard deviation of the white noise of each axis of the handle force sensors (the
    # master's hand force, the slave's with force.source = "sensor"). [N]
    force_noise_std_n: float = 0.0
    # The torque computed in a period reaches the motor this many periods later (the
    # computation and the amplifier's latency; 0: in the same period). [-]
    compute_delay_periods: int = 0

    def __post_init__(self) -> None:
        for name, cpr in (
            ("encoder_cpr", self.encoder_cpr),
            ("scara_encoder_cpr", self.scara_encoder_cpr),
        ):
            if cpr < 0:
                raise UserError(f"sensors.{name} must be >= 0 (0: exact), got {cpr}")
            if 0 < cpr < 16:
                raise UserError(f"sensors.{name} must be 0 or >= 16, got {cpr}")
        _finite("sensors.velocity_cutoff_hz", self.velocity_cutoff_hz, nonneg=True)
        _finite("sensors.force_noise_std_n", self.force_noise_std_n, nonneg=True)
        if not 0 <= self.compute_delay_periods <= 100:
            raise UserError(
                f"sensors.compute_delay_periods must be within 0..100, got "
                f"{self.compute_delay_periods}"
            )

    def noisy(self, robot: str) -> bool:
        """Whether the sensors on ``robot`` add noise-like errors (quantization, force noise)."""
        return self.step_rad(robot) > 0.0 or self.force_noise_std_n > 0.0

    def step_rad(self, robot: str) -> float:
        """The encoders' resolution on ``robot``, 2 pi / counts (0: exact angles). [rad]"""
        cpr = self.encoder_cpr
        if robot == "scara" and self.scara_encoder_cpr > 0:
            cpr = self.scara_encoder_cpr
        return 2.0 * math.pi / cpr if cpr > 0 else 0.0


@dataclass(frozen=True)
class NominalConfig:
    """The model the observers and the controller assume (eq. 4: D_nom, B_nom)."""

    # Multiplies the base link masses and inertias when computing J_nom. [-]
    inertia_scale: float = 1.0
    # Payload the observers believe is at the handle. [kg]
    payload_kg: float = 0.0
    # Nominal viscous friction b_nom per joint; None (empty) takes the robot's own. [N m s/rad]
    viscous_nms_per_rad: tuple[float, ...] = ()

    def __post_init__(self) -> None:
        _finite("nominal.inertia_scale", self.inertia_scale, positive=True)
        _finite("nominal.payload_kg", self.payload_kg, nonneg=True)
        if len(self.viscous_nms_per_rad) not in (0, 2):
            raise UserError("nominal.viscous_nms_per_rad needs 2 values (one per joint)")
        for v in self.viscous_nms_per_rad:
            _finite("nominal.viscous_nms_per_rad", v, nonneg=True)


@dataclass(frozen=True)
class DobConfig:
    """Disturbance observer, eq. (10)."""

    # Low-pass cut-off g of G(s) = g/(s+g); the paper's experiment uses 1000. [rad/s]
    cutoff_rad_s: float = 1000.0

    def __post_init__(self) -> None:
        _finite("dob.cutoff_rad_s", self.cutoff_rad_s, positive=True)


@dataclass(frozen=True)
class SmoConfig:
    """Sliding-mode predictor observer, eqs. (15)-(25)."""

    # Slope C of the sliding surface sigma = de/dt + C e, eq. (20). [1/s]
    slope_c: float = 20.0
    # Switching gain K of eq. (25), per unit nominal inertia (K = k_per_inertia * J_nom). [rad/s^2]
    k_per_inertia: float = 2.0
    # Boundary layer phi of sat(sigma/phi); 0 means the pure signum. [rad/s]
    boundary_layer: float = 0.05
    # +1 is the sign that makes V = sigma^2/2 decrease; -1 is eq. (25) as printed (diverges).
    switching_sign: int = 1
    # Length of the prediction history used by drift correction (smo-dc). [s]
    history_s: float = 5.0

    def __post_init__(self) -> None:
        _finite("smo.slope_c", self.slope_c, positive=True)
        _finite("smo.k_per_inertia", self.k_per_inertia, nonneg=True)
        _finite("smo.boundary_layer", self.boundary_layer, nonneg=True)
        _finite("smo.history_s", self.history_s, positive=True)
        if self.switching_sign not in (-1, 1):
            raise UserError(f"smo.switching_sign must be +1 or -1, got {self.switching_sign}")


@dataclass(frozen=True)
class PdConfig:
    """PD gains shared by smo, smo-dc, pd and cdob (eq. 37), by pole placement on J_nom.

    Kp = J_nom * omega_n^2 and Kd = 2 * zeta * omega_n * J_nom per joint.
    """

    # Natural frequency of the position loop. [rad/s]
    omega_n_rad_s: float = 15.0
    # Damping ratio. [-]
    zeta: float = 1.0
    # The predictors' slave (smo, smo-dc, smith, smo-k0, cdob) follows the state its command
    # was predicted for with a PD of this natural frequency, zeta 1, beside the command's
    # torque: what the playout's skipped, repeated and late commands leave of the torque's
    # impulse does not accumulate into a drift the prediction never sees (docs/method.md,
    # "The slave follows the prediction"). 0: the paper's slave, torque and DOB only. [rad/s]
    follow_omega_n_rad_s: float = 10.0

    def __post_init__(self) -> None:
        _finite("pd.omega_n_rad_s", self.omega_n_rad_s, positive=True)
        _finite("pd.zeta", self.zeta, positive=True)
        _finite("pd.follow_omega_n_rad_s", self.follow_omega_n_rad_s, nonneg=True)


@dataclass(frozen=True)
class PlikeConfig:
    """Nuno et al. (2009) P-like controller with damping injection."""

    # Damping B = margin * K * (T1_max + T2_max) / 2, i.e. margin times the bound. [-]
    damping_margin: float = 1.5
    # Use the DOBs too (the paper's P-like compensates only viscous friction). [-]
    use_dob: bool = False

    def __post_init__(self) -> None:
        _finite("plike.damping_margin", self.damping_margin, positive=True)


@dataclass(frozen=True)
class CdobConfig:
    """Communication disturbance observer (Natori et al. 2004)."""

    # Cut-off of the CDOB low-pass Q_c; the rule is cutoff = dob.cutoff_rad_s / 10. [rad/s]
    cutoff_rad_s: float = 100.0

    def __post_init__(self) -> None:
        _finite("cdob.cutoff_rad_s", self.cutoff_rad_s, positive=True)


@dataclass(frozen=True)
class OperatorConfig:
    """The operator's hand: an impedance (mass, spring, damper) toward the intended position.

    The master's displayed force acts back on it through the handle.
    """

    # Cartesian stiffness of the hand. [N/m]
    stiffness_n_per_m: float = 400.0
    # Cartesian damping of the hand. [N s/m]
    damping_ns_per_m: float = 6.0
    # Mass of the hand on the handle, moving with it (the handle's force sensor measures the
    # arm's spring and damper above). [kg]
    hand_mass_kg: float = 0.0
    # The hand's damping while it presses (--reference press): a pressing hand grips
    # firmer. [N s/m]
    press_damping_ns_per_m: float = 12.0

    def __post_init__(self) -> None:
        _finite("operator.hand_mass_kg", self.hand_mass_kg, nonneg=True)
        _finite("operator.press_damping_ns_per_m", self.press_damping_ns_per_m, nonneg=True)
        _finite("operator.stiffness_n_per_m", self.stiffness_n_per_m, nonneg=True)
        _finite("operator.damping_ns_per_m", self.damping_ns_per_m, nonneg=True)


@dataclass(frozen=True)
class ReferenceConfig:
    """Operator reference shape and timing."""

    # Time to draw the shape (five, circle) or the whole step sequence. [s]
    draw_s: float = 20.0
    # Still time before the motion starts. [s]
    lead_s: float = 1.0
    # Still time after the motion, the master's held position. [s]
    hold_s: float = 6.0
    # Scale of the shape relative to its default size. [-]
    scale: float = 1.0
    # press: the force the hand asks of the surface, held for press_hold_s after moving its
    # intended position past the surface in press_ramp_s; approach and retract speed. [N],
    # [s], [s], [m/s]
    press_force_n: float = 2.0
    press_hold_s: float = 6.0
    press_ramp_s: float = 1.0
    press_speed_m_s: float = 0.01

    def __post_init__(self) -> None:
        _finite("reference.draw_s", self.draw_s, positive=True)
        _finite("reference.lead_s", self.lead_s, nonneg=True)
        _finite("reference.hold_s", self.hold_s, nonneg=True)
        _finite("reference.scale", self.scale, positive=True)
        _finite("reference.press_force_n", self.press_force_n, positive=True)
        _finite("reference.press_hold_s", self.press_hold_s, nonneg=True)
        _finite("reference.press_ramp_s", self.press_ramp_s, positive=True)
        _finite("reference.press_speed_m_s", self.press_speed_m_s, positive=True)


PLAYOUTS = ("adaptive", "newest")


@dataclass(frozen=True)
class EnvironmentConfig:
    """What the slave's handle touches (common.model.environment)."""

    # "free" (nothing), "wall" (a stiff planar surface) or "soft" (a compliant one).
    kind: str = "free"
    # Outward unit normal of the surface, out of the object into free space. [-]
    normal: tuple[float, float] = (0.0, -1.0)
    # Distance of the surface from the workspace centre (where "press" starts), along
    # -normal. [m]
    offset_m: float = 0.02
    # Contact stiffness and damping; 0 takes the kind's default (wall 3000 N/m and
    # 3 N s/m, soft 200 N/m and 1 N s/m: stable on both robots at 1 kHz). [N/m], [N s/m]
    stiffness_n_per_m: float = 0.0
    damping_ns_per_m: float = 0.0

    def __post_init__(self) -> None:
        if self.kind not in ENVIRONMENTS:
            raise UserError(
                f"unknown environment '{self.kind}' (choose from {', '.join(ENVIRONMENTS)})"
            )
        if len(self.normal) != 2:
            raise UserError("environment.normal needs 2 values")
        for v in self.normal:
            _finite("environment.normal", v)
        if math.hypot(*self.normal) < 1e-9:
            raise UserError("environment.normal must not be zero")
        _finite("environment.offset_m", self.offset_m, positive=True)
        _finite("environment.stiffness_n_per_m", self.stiffness_n_per_m, nonneg=True)
        _finite("environment.damping_ns_per_m", self.damping_ns_per_m, nonneg=True)

    @property
    def contact(self) -> tuple[float, float]:
        """(stiffness [N/m], damping [N s/m]) with the kind's defaults filled in."""
        k0, b0 = {"wall": (3000.0, 3.0), "soft": (200.0, 1.0)}.get(self.kind, (0.0, 0.0))
        return (self.stiffness_n_per_m or k0, self.damping_ns_per_m or b0)


@dataclass(frozen=True)
class ForceConfig:
    """Force reflection: the contact methods and the slave's force estimate."""

    # Where the slave's force comes from: "rfob" (reaction force observer on its DOB) or
    # "sensor" (a handle force sensor).
    source: str = "rfob"
    # Cut-off of the reaction force observer's low-pass. [rad/s]
    rfob_cutoff_rad_s: float = 1000.0
    # Natural frequency of the slave's position PD in the contact methods (pf, wave, tdpa),
    # pole placement on J_nom, zeta 1. [rad/s]
    slave_omega_n_rad_s: float = 100.0
    # Natural frequency of smo-fr's local PD on the slave (it follows the prediction; its
    # stiffness matters only where the prediction is wrong, e.g. before a contact is known).
    # [rad/s]
    local_omega_n_rad_s: float = 30.0
    # Wave impedance b of the wave variables, as a multiple of that PD's damping. [-]
    wave_impedance_scale: float = 3.0
    # Cut-off of the low-pass each end applies to the waves it receives. [Hz]
    wave_filter_hz: float = 5.0
    # Impedance matching at the master's wave port (a damper b between the master and the
    # port, so that the port reflects no wave); false: the plain wave transform.
    wave_matching: bool = True
    # Wave and TDPA slaves pull their reference toward the master's delayed position at this
    # rate (drift compensation). [1/s]
    drift_rate_1_s: float = 1.0
    # smo-fr: a contact is detected above this force; its environment estimate is clamped to
    # this stiffness range, and its surface moves at most this fast. [N], [N/m], [m/s]
    contact_threshold_n: float = 0.02
    min_stiffness_n_per_m: float = 50.0
    max_stiffness_n_per_m: float = 6000.0
    surface_rate_m_s: float = 0.05

    def __post_init__(self) -> None:
        if self.source not in ("rfob", "sensor"):
            raise UserError(f"unknown force.source '{self.source}' (choose from rfob, sensor)")
        for name in (
            "rfob_cutoff_rad_s", "slave_omega_n_rad_s", "local_omega_n_rad_s",
            "wave_impedance_scale", "wave_filter_hz",
            "contact_threshold_n", "min_stiffness_n_per_m", "max_stiffness_n_per_m",
            "surface_rate_m_s",
        ):  # fmt: skip
            _finite(f"force.{name}", getattr(self, name), positive=True)
        _finite("force.drift_rate_1_s", self.drift_rate_1_s, nonneg=True)
        if self.max_stiffness_n_per_m < self.min_stiffness_n_per_m:
            raise UserError("force.max_stiffness_n_per_m is below force.min_stiffness_n_per_m")


@dataclass(frozen=True)
class ReceiverConfig:
    """Receive policy of both stations (common.station.playout, docs/playout.md)."""

    # "adaptive" (playout delay from transit statistics, smooth changes) or "newest"
    # (apply the newest message on arrival).
    playout: str = "adaptive"
    # Quantile of the relative transit times the playout delay aims at. [-]
    quantile: float = 0.997
    # Length of the transit statistics window. [s]
    window_s: float = 2.0
    # Added to the quantile. [s]
    margin_s: float = 0.002
    # Largest change of the playout delay per second of playout (time-stretch rate). [-]
    max_rate: float = 0.1
    # The playout delay moves to its target only once the target is farther than
    # deadband_s or deadband_spread times the spread (quantile minus median), if more. [s], [-]
    deadband_s: float = 0.005
    deadband_spread: float = 0.25
    # The playout delay stays within this of the fastest message of the window. [s]
    max_added_s: float = 2.0
    # A hold (no message to play) at least this long ends with a re-anchor. [s]
    reanchor_gap_s: float = 0.02
    # Transit statistics gathered before the first message is played. [s]
    prime_s: float = 0.05
    # The statistics window once head-of-line blocking (in-order delivery releasing a
    # burst) was seen: a few of an ordered link's stalls, so that the target does not
    # climb and fall with each one (at least window_s). [s]
    in_order_window_s: float = 4.0

    def __post_init__(self) -> None:
        if self.playout not in PLAYOUTS:
            raise UserError(
                f"unknown receiver.playout '{self.playout}' (choose from {', '.join(PLAYOUTS)})"
            )
        _finite("receiver.quantile", self.quantile, positive=True)
        if self.quantile > 1.0:
            raise UserError(f"receiver.quantile must be <= 1, got {self.quantile}")
        _finite("receiver.window_s", self.window_s, positive=True)
        _finite("receiver.margin_s", self.margin_s, nonneg=True)
        _finite("receiver.max_rate", self.max_rate, nonneg=True)
        if self.max_rate > 0.5:
            raise UserError(f"receiver.max_rate must be <= 0.5, got {self.max_rate}")
        _finite("receiver.deadband_s", self.deadband_s, nonneg=True)
        _finite("receiver.deadband_spread", self.deadband_spread, nonneg=True)
        _finite("receiver.max_added_s", self.max_added_s, positive=True)
        _finite("receiver.reanchor_gap_s", self.reanchor_gap_s, positive=True)
        _finite("receiver.prime_s", self.prime_s, nonneg=True)
        _finite("receiver.in_order_window_s", self.in_order_window_s, positive=True)


@dataclass(frozen=True)
class SlaveSafetyConfig:
    """Slave station safety (networked stations)."""

    # No new command for this long: hold position with damping (the last resort; a gap of
    # the command playout already stopped the slave, see gap_reach_m). [s]
    watchdog_s: float = 1.0
    # A gap of the command playout (a hold of at least receiver.reanchor_gap_s) makes the
    # slave stop: a critically damped brake (hold_omega_n_rad_s, DOB on) to a point whose
    # handle distance from where the gap was detected is at most this. [m]
    gap_reach_m: float = 0.003
    # After a gap or a hold, the slave blends from its stop law to the command stream's
    # law over this long (no jump in torque or reference). [s]
    reengage_s: float = 0.2
    # The hold stops the joints where they would coast to on the nominal model, at most
    # this far from where they are. [rad]
    max_hold_reach_rad: float = 0.2
    # Commands older than this (by the slave's receive order / stamp) are rejected. [s]
    max_command_age_s: float = 2.0
    # Natural frequency of the position hold (pole placement on J_nom, zeta = 1). [rad/s]
    hold_omega_n_rad_s: float = 15.0
    # Commands whose |tau|, |q_ref| or gains exceed these are out of range. [N m], [rad]
    max_command_torque_nm: float = 50.0
    max_command_angle_rad: float = 10.0

    def __post_init__(self) -> None:
        for name in (
            "watchdog_s",
            "gap_reach_m",
            "reengage_s",
            "max_hold_reach_rad",
            "max_command_age_s",
            "hold_omega_n_rad_s",
            "max_command_torque_nm",
            "max_command_angle_rad",
        ):
            _finite(f"safety.{name}", getattr(self, name), positive=True)


@dataclass(frozen=True)
class Config:
    """Everything one run needs; the resolved instance is recorded in every log."""

    run: RunConfig = field(default_factory=RunConfig)
    master: DeviceConfig = field(default_factory=DeviceConfig)
    slave: DeviceConfig = field(default_factory=DeviceConfig)
    sensors: SensorsConfig = field(default_factory=SensorsConfig)
    nominal: NominalConfig = field(default_factory=NominalConfig)
    dob: DobConfig = field(default_factory=DobConfig)
    smo: SmoConfig = field(default_factory=SmoConfig)
    pd: PdConfig = field(default_factory=PdConfig)
    plike: PlikeConfig = field(default_factory=PlikeConfig)
    cdob: CdobConfig = field(default_factory=CdobConfig)
    operator: OperatorConfig = field(default_factory=OperatorConfig)
    reference: ReferenceConfig = field(default_factory=ReferenceConfig)
    safety: SlaveSafetyConfig = field(default_factory=SlaveSafetyConfig)
    receiver: ReceiverConfig = field(default_factory=ReceiverConfig)
    environment: EnvironmentConfig = field(default_factory=EnvironmentConfig)
    force: ForceConfig = field(default_factory=ForceConfig)
    # Base (true) robot parameters, one table per robot; common.model.robots defaults.
    pantograph: Any = None
    scara: Any = None

    def __post_init__(self) -> None:
        from common.model.robots import PantographParams, ScaraParams  # noqa: PLC0415

        if self.pantograph is None:
            object.__setattr__(self, "pantograph", PantographParams())
        if self.scara is None:
            object.__setattr__(self, "scara", ScaraParams())
        nyquist_hz = 0.5 * self.run.rate_hz
        if self.sensors.velocity_cutoff_hz >= nyquist_hz:
            raise UserError(
                f"sensors.velocity_cutoff_hz must be below half the loop rate "
                f"({nyquist_hz:g} Hz), got {self.sensors.velocity_cutoff_hz:g}"
            )

    @property
    def robot_params(self) -> Any:
        """Base parameters of the selected robot."""
        return self.pantograph if self.run.robot == "pantograph" else self.scara


# ---------------------------------------------------------------- parsing


def _field_types(cls: type) -> dict[str, Any]:
    hints = typing.get_type_hints(cls)
    return {f.name: hints[f.name] for f in dataclasses.fields(cls)}


def _coerce(path: str, text_or_value: Any, annotation: Any, current: Any) -> Any:
    """Convert a TOML value or a ``--set`` string to the field's type."""
    if annotation is Any and current is not None and dataclasses.is_dataclass(current):
        annotation = type(current)
    origin = typing.get_origin(annotation)
    v = text_or_value
    try:
        if annotation is bool:
            if isinstance(v, bool):
                return v
            if isinstance(v, str) and v.lower() in ("true", "1", "yes", "on"):
                return True
            if isinstance(v, str) and v.lower() in ("false", "0", "no", "off"):
                return False
            raise ValueError
        if annotation is int:
            if isinstance(v, bool):
                raise ValueError
            if isinstance(v, float) and v.is_integer():
                return int(v)
            return int(v)
        if annotation is float:
            if isinstance(v, bool):
                raise ValueError
            return float(v)
        if annotation is str:
            if not isinstance(v, str):
                raise ValueError
            return v
        if origin is tuple or annotation is tuple:
            if isinstance(v, str):
                items = [s for s in v.replace("(", "").replace(")", "").split(",") if s.strip()]
            elif isinstance(v, list | tuple):
                items = list(v)
            else:
                items = [v]
            out = tuple(float(x) for x in items)
            args = typing.get_args(annotation)
            if args and args[-1] is not Ellipsis and len(out) != len(args):
                raise UserError(f"{path} needs {len(args)} comma-separated values, got {len(out)}")
            return out
        if isinstance(origin, type) and issubclass(origin, types.UnionType):
            return v
    except UserError:
        raise
    except (TypeError, ValueError):
        raise UserError(f"bad value for {path}: {v!r}") from None
    raise UserError(f"{path} cannot be set from a plain value")


def _apply(obj: Any, path: str, parts: list[str], value: Any) -> Any:
    """Return a copy of dataclass ``obj`` with the field at ``parts`` replaced."""
    if not dataclasses.is_dataclass(obj):
        raise UserError(f"unknown setting '{path}'")
    types_ = _field_types(type(obj))
    name = parts[0]
    if name not in types_:
        known = ", ".join(types_)
        raise UserError(f"unknown setting '{path}' ('{name}' is not one of: {known})")
    current = getattr(obj, name)
    if len(parts) == 1:
        if dataclasses.is_dataclass(current):
            if not isinstance(value, dict):
                raise UserError(f"'{path}' is a section; set one of its keys")
            new = current
            for key, sub in value.items():
                new = _apply(new, f"{path}.{key}", [key], sub)
        else:
            new = _coerce(path, value, types_[name], current)
    else:
        new = _apply(current, path, parts[1:], value)
    try:
        return dataclasses.replace(obj, **{name: new})
    except TypeError as exc:
        raise UserError(f"bad value for {path}: {exc}") from None


def apply_table(config: Config, table: dict[str, Any], source: str = "config") -> Config:
    """Apply a nested TOML table to ``config``; unknown keys raise ``UserError``."""
    for section, value in table.items():
        config = _apply(config, section, [section], value)
    return config


def parse_config_text(text: str, source: str, config: Config | None = None) -> Config:
    """Apply the TOML text of a configuration file on top of ``config`` (or the defaults).

    Args:
        text: The file's text.
        source: Where it came from (for error messages).
        config: The configuration to change.
    """
    try:
        table = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise UserError(f"{source}: invalid TOML: {exc}") from None
    return apply_table(config or Config(), table, source)


def apply_set(config: Config, assignment: str) -> Config:
    """Apply one ``section.key=value`` override."""
    if "=" not in assignment:
        raise UserError(f"--set expects section.key=value, got '{assignment}'")
    key, _, value = assignment.partition("=")
    key = key.strip()
    parts = [p for p in key.split(".") if p]
    if len(parts) < 2:
        raise UserError(f"--set expects section.key=value, got '{assignment}'")
    return _apply(config, key, parts, value.strip())


def resolve(
    config_text: str | None = None,
    sets: list[str] | None = None,
    *,
    source: str = "config",
    condition: tuple[str, str] | None = None,
    **run_overrides: Any,
) -> Config:
    """Defaults, a condition, a configuration file's text, ``--set`` overrides, run flags.

    Args:
        config_text: TOML text of a configuration file, or None.
        sets: ``section.key=value`` overrides.
        source: Where the text came from (for error messages).
        condition: ``(name, TOML text)`` of a condition (``--condition``), applied first;
            its name becomes ``run.condition``.
        **run_overrides: ``run`` fields given by flags (None = not given).
    """
    config = Config()
    if condition is not None:
        name, text = condition
        config = parse_config_text(text, f"condition {name}", config)
        config = dataclasses.replace(config, run=dataclasses.replace(config.run, condition=name))
    if config_text is not None:
        config = parse_config_text(config_text, source, config)
    for assignment in sets or []:
        config = apply_set(config, assignment)
    run_changes = {k: v for k, v in run_overrides.items() if v is not None}
    if run_changes:
        try:
            config = dataclasses.replace(config, run=dataclasses.replace(config.run, **run_changes))
        except TypeError as exc:
            raise UserError(str(exc)) from None
    return config


def to_dict(config: Any) -> dict[str, Any]:
    """Plain nested dict (tuples as lists) for JSON and MCAP metadata."""

    def conv(v: Any) -> Any:
        if dataclasses.is_dataclass(v):
            return {f.name: conv(getattr(v, f.name)) for f in dataclasses.fields(v)}
        if isinstance(v, tuple | list):
            return [conv(x) for x in v]
        return v

    return conv(config)


def from_dict(table: dict[str, Any]) -> Config:
    """Inverse of :func:`to_dict` (used to re-run a recorded configuration)."""
    return apply_table(Config(), table)
