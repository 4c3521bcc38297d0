r"""Delay-compensating controllers behind one interface, selectable by name.

Every method splits into a master part (this module's ``step``) and a generic slave law that
the command describes, ``tau_s = tau + kp (q_ref - q) + kd (dq_ref - dq)`` (plus the slave
DOB when the command's DOB flag is set), so the slave station is method-agnostic. The
predictors (smo, smo-dc, cdob) send the slave state their law assumed for the command as
``q_ref, dq_ref`` (``COMMAND_FLAG_STATE_REF``) with the follower's gains
(``pd.follow_omega_n_rad_s``, zero before the first measurement): the slave follows the
prediction beside the torque, so the commands the playout skips or repeats do not leave it
to drift, and it is where the slave returns to when it re-engages after a gap
(``docs/method.md``, "The slave follows the prediction"; ``docs/playout.md``).

Methods (same DOBs and the same PD gains wherever the methods share them):

``smo``
    The paper: PD on the SMO prediction, ``u = Kp (q_m - p_e) + Kd (dq_m - w_e)`` (eq. 37).
``smo-dc``
    The same with Smith-style drift correction from the measured round trip: the slave echoes
    the playout position ``k_cmd`` (fractional while its playout blends two commands) of the
    command it was applying when it sampled ``p_d``, and the prediction ``x_e`` plus the
    mismatch ``x_d - x_e[k_cmd]`` (the history blended at ``k_cmd``) carried forward on the
    nominal model from ``k_cmd`` to ``k`` replaces ``x_e`` (``docs/method.md``, section 4).
``pd``
    PD on the delayed feedback, no compensation: ``u = Kp (q_m - p_d) + Kd (dq_m - w_d)``.
``plike``
    Nuno, Basanez, Ortega (2009), P-like with damping injection; only positions are used:
    ``tau_m = K (q_s(t - T2) - q_m) - B dq_m``, ``tau_s = K (q_m(t - T1) - q_s) - B dq_s``,
    stable if ``4 B_m B_s > K_m K_s (T1_max + T2_max)^2`` (checked at construction).
    Viscous friction is "assumed known and compensated by adding B dq" (paper, section V).
``cdob``
    Natori et al. (2004) communication disturbance observer on the master:
    ``d_net = Q_c [u - P_n^{-1} y_s(t - T2)]``, ``x_hat = x_d + P_n d_net``, PD on ``x_hat``.
    Discretized exactly for the nominal model, like the DOB: ``P_n^{-1} y`` over a period
    is the torque that explains the newest delayed velocity sample under a zero-order
    hold, ``Q_c`` has its exact pole, and ``P_n d_net`` is the ZOH model response.

Tuning rules (no method is tuned by hand):

* PD (smo, smo-dc, pd, cdob): pole placement on the nominal inertia,
  ``Kp = J_nom omega_n^2``, ``Kd = 2 zeta omega_n J_nom``.
* P-like: ``K = Kp`` (same stiffness as the PD) and ``B = margin * K (T1_max + T2_max) / 2``
  with ``margin = 1.5``, the delay bounds taken from the
  configured profiles.
* CDOB: ``g_c = g_DOB / 10`` (below the DOB's cut-off).
* SMO: ``C = 20 1/s``, ``K = 2 rad/s^2 * J_nom``, boundary layer 0.05 rad/s.
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple

import cython

from common.control.force import (
    NO_FEEDBACK_FORCE,
    NO_SURFACE,
    FeedbackForce,
    SurfaceEstimate,
    damping_for,
    joint_torque,
    surface_force,
    surface_update,
    tdpa_port,
    wave_master,
)
from common.control.methods import method as method_record
from common.control.smo import (
    SmoParams,
    SmoState,
    smo_init,
    smo_params,
    smo_step,
    zoh_coefficients,
)
from common.errors import UserError
from common.messages import COMMAND_FLAG_SLAVE_DOB as FLAG_SLAVE_DOB
from common.messages import COMMAND_FLAG_SLAVE_RFOB as FLAG_SLAVE_RFOB
from common.messages import COMMAND_FLAG_STATE_REF as FLAG_STATE_REF
from common.messages import COMMAND_FLAG_TDPA as FLAG_TDPA
from common.messages import COMMAND_FLAG_WAVE as FLAG_WAVE
from common.messages import (
    FEEDBACK_FLAG_GAP_STOP,
    FEEDBACK_FLAG_REENGAGING,
    FEEDBACK_FLAG_WATCHDOG_HOLD,
)
from common.records import ZERO, Int, Pair

#: The methods whose slave follows the predicted state they send (pd.follow_omega_n_rad_s);
#: smo-fr has its own local PD (force.local_omega_n_rad_s).
FOLLOWING_METHODS = ("smo", "smo-dc", "cdob")

# Feedback of a slave not applying its commands as sent: the stop of a gap, the
# re-engagement after it, the watchdog's hold.
FEEDBACK_NOT_APPLYING = (
    FEEDBACK_FLAG_GAP_STOP | FEEDBACK_FLAG_REENGAGING | FEEDBACK_FLAG_WATCHDOG_HOLD
)
# smo-dc takes a measurement that returns after a gap in over this long. [s]
INTAKE_S = 0.2
# cdob recomputes a feedback gap of at most this many periods when it ends. [-]
REPLAY_MAX = 4000
# A feedback playout that moves more than this in one period jumped over missing
# measurements (a gap); steady playout moves 1 +- receiver.max_rate. [periods]
OBSERVER_JUMP = 2.0


class Gains(NamedTuple):
    """PD gains per joint."""

    kp: Pair  # [N m/rad]
    kd: Pair  # [N m s/rad]


#: A slave law without a position loop (the paper's slave).
NO_GAINS = Gains(ZERO, ZERO)


def pd_gains(J_nom: Pair, omega_n_rad_s: float, zeta: float) -> Gains:
    """Pole placement on the nominal inertia: Kp = J w^2, Kd = 2 zeta w J."""
    w = omega_n_rad_s
    return Gains(
        kp=(J_nom[0] * w * w, J_nom[1] * w * w),
        kd=(2.0 * zeta * w * J_nom[0], 2.0 * zeta * w * J_nom[1]),
    )


@cython.dataclasses.dataclass
class ControlInput:
    """What the master part sees in one period."""

    k: Int  # master step index, also the command's seq
    q_m: Pair  # master joint position [rad]
    dq_m: Pair  # master joint velocity [rad/s]
    p_d: Pair  # newest delayed slave position [rad]
    w_d: Pair  # newest delayed slave velocity [rad/s]
    # playout position of the command the slave applied when p_d was sampled (-1: none)
    fb_cmd_pos: float
    fb_seq: Int = -1  # seq of the newest feedback received (-1: none yet)
    # how far the feedback playout moved this period [periods] (0 while it holds)
    fb_advance: float = 1.0
    # the force-reflection part of the feedback played now
    force: FeedbackForce = NO_FEEDBACK_FORCE
    # the operator's torque on the master joints, J^T F_h (measured) [N m]
    tau_hand: Pair = ZERO
    # Feedback.flags of the feedback played (the slave's stop, re-engagement, hold)
    fb_flags: Int = 0


@cython.dataclasses.dataclass
class ControlOutput:
    """What the master part decides in one period."""

    tau: Pair  # feed-forward torque for the slave [N m]
    q_ref: Pair  # slave-side position reference [rad]
    dq_ref: Pair  # slave-side velocity reference [rad/s]
    kp: Pair  # slave-side stiffness [N m/rad]
    kd: Pair  # slave-side damping [N m s/rad]
    flags: Int  # FLAG_SLAVE_DOB
    tau_master: Pair  # torque on the master device, besides its DOB [N m]
    p_est: Pair  # the slave position estimate the law used [rad]
    w_est: Pair  # the slave velocity estimate the law used [rad/s]
    wave_u: Pair = ZERO  # wave: the wave variable sent
    wave_b: Pair = ZERO  # wave: its impedance per joint [N m s/rad]
    energy_j: float = 0.0  # TDPA: energy into the network at the master so far [J]
    passivity_j: float = math.nan  # TDPA: the master's observer; wave: channel energy in [J]


@cython.dataclasses.dataclass
class ControllerState:
    """Per-method state; unused parts stay None."""

    smo: SmoState | None
    # the SMO's initial condition was taken from the first measurement
    aligned: bool
    # smo-dc: ring of past predictions, index k % len (mutated in place, owned by this state)
    history: list | None
    # cdob: (core, anchor, sent): the core (network-disturbance estimate, its model
    # response p and w, last u, last w_d and p_d), the core when a feedback gap began
    # (None: none) and the torques sent since
    cdob: tuple | None
    # wave: (channel energy in, filtered v); tdpa: (E_in, E_out, E_PC); smo-fr: the
    # SurfaceEstimate
    port: Any = None
    # smo-dc: (k_cmd, p_d, w_d) of the newest feedback of a slave that was applying its
    # commands (not stopped by a gap, nor re-engaging): the correction's measurement
    echo: Any = None
    # the SMO's observer waited for such feedback in the last period
    frozen: bool = False
    # smo-dc: (k, echo) while a new measurement comes in after a gap: the correction
    # blends from the one of that older echo (None: not blending)
    intake: Any = None


@cython.ccall
def _history_at(hist: list, pos: float, n: Int) -> tuple:
    """The prediction history at fractional command position ``pos`` (linear blend)."""
    j: Int = int(pos)
    g: float = pos - j
    a = hist[j % n]
    if g == 0.0:
        return a
    b = hist[(j + 1) % n]
    f: float = 1.0 - g
    return (
        f * a[0] + g * b[0],
        f * a[1] + g * b[1],
        f * a[2] + g * b[2],
        f * a[3] + g * b[3],
    )


@cython.cclass
class Controller:
    """A named method with fixed parameters; ``init`` and ``step`` are pure (see history)."""

    method: str
    J_nom: Pair
    b_nom: Pair
    dt_s: float
    gains: Any
    smo: SmoParams | None
    history_len: Int
    plike_k: Pair
    plike_b: Pair
    plike_use_dob: bool
    cdob_cutoff_rad_s: float
    cdob_pole: float
    cdob_zoh: tuple
    contact_gains: Any  # pf, wave, tdpa: the slave's position PD (Gains)
    local_gains: Any  # smo-fr: the slave's PD on the prediction (Gains)
    follow_gains: Any  # the other predictors: the slave's PD on the prediction (Gains)
    wave_b: Pair  # wave impedance per joint [N m s/rad]
    wave_pole: float  # exp(-2 pi f Ts) of the master's wave low-pass [-]
    wave_matched: bool  # wave: impedance matching at the master's port
    model: Any  # smo-fr: the slave's model (kinematics of the predicted handle)
    surface_limits: tuple  # smo-fr: (threshold [N], k_min, k_max [N/m], rate [m/period])

    def __init__(
        self,
        method: str,
        *,
        J_nom: Pair,
        b_nom: Pair,
        dt_s: float,
        gains: Gains,
        smo: SmoParams | None = None,
        history_len: int = 0,
        plike_k: Pair = ZERO,
        plike_b: Pair = ZERO,
        plike_use_dob: bool = False,
        cdob_cutoff_rad_s: float = 100.0,
        contact_gains: Gains | None = None,
        local_gains: Gains | None = None,
        follow_gains: Gains | None = None,
        wave_b: Pair = ZERO,
        wave_pole: float = 0.0,
        wave_matched: bool = True,
        model: Any = None,
        surface_limits: tuple = (0.02, 50.0, 3000.0, 5e-5),
    ) -> None:
        method_record(method)  # a registered name (UserError otherwise)
        self.method = method
        self.J_nom = J_nom
        self.b_nom = b_nom
        self.dt_s = dt_s
        self.gains = gains
        self.smo = smo
        self.history_len = history_len
        self.plike_k = plike_k
        self.plike_b = plike_b
        self.plike_use_dob = plike_use_dob
        self.cdob_cutoff_rad_s = cdob_cutoff_rad_s
        self.cdob_pole = math.exp(-cdob_cutoff_rad_s * dt_s)
        self.cdob_zoh = tuple(zoh_coefficients(J_nom[i], b_nom[i], dt_s) for i in (0, 1))
        self.contact_gains = contact_gains if contact_gains is not None else gains
        self.local_gains = local_gains if local_gains is not None else gains
        self.follow_gains = follow_gains if follow_gains is not None else NO_GAINS
        self.wave_b = wave_b
        self.wave_pole = wave_pole
        self.wave_matched = wave_matched
        self.model = model
        self.surface_limits = surface_limits

    @property
    def uses_master_dob(self) -> bool:
        """Whether the master device runs its DOB (all but the paper's P-like)."""
        return self.method != "plike" or self.plike_use_dob

    def describe(self) -> dict[str, Any]:
        """Parameters as a JSON-able dict (recorded in logs)."""
        d: dict[str, Any] = {
            "method": self.method,
            "J_nom": list(self.J_nom),
            "b_nom": list(self.b_nom),
            "kp": list(self.gains.kp),
            "kd": list(self.gains.kd),
        }
        if self.method == "plike":
            d |= {"plike_k": list(self.plike_k), "plike_b": list(self.plike_b)}
        if self.method == "cdob":
            d["cdob_cutoff_rad_s"] = self.cdob_cutoff_rad_s
        if self.smo is not None:
            d |= {"smo_c": self.smo.slope_c, "smo_k": list(self.smo.K)}
        if self.method in ("pf", "wave", "tdpa"):
            d |= {"slave_kp": list(self.contact_gains.kp), "slave_kd": list(self.contact_gains.kd)}
        if self.method == "wave":
            d["wave_b"] = list(self.wave_b)
        if any(self.follow_gains.kp) or any(self.follow_gains.kd):
            d |= {"follow_kp": list(self.follow_gains.kp), "follow_kd": list(self.follow_gains.kd)}
        return d

    def init(self, q0: Pair) -> ControllerState:
        """State at rest, assuming the slave starts where the master does (paper, section V)."""
        q0 = (float(q0[0]), float(q0[1]))
        m = self.method
        smo_state = smo_init(q0) if m in ("smo", "smo-dc", "smo-fr") else None
        history = None
        if m == "smo-dc":
            history = [(q0[0], q0[1], 0.0, 0.0)] * self.history_len
        cdob = ((ZERO, ZERO, ZERO, ZERO, ZERO, q0), None, ()) if m == "cdob" else None
        port = {"wave": (0.0, 0.0, 0.0), "tdpa": (0.0, 0.0, 0.0), "smo-fr": NO_SURFACE}.get(m)
        return ControllerState(smo=smo_state, aligned=False, history=history, cdob=cdob, port=port)

    def _align(self, state: ControllerState, p_d: Pair) -> ControllerState:
        """Take the SMO's unknown initial position from the first measurement.

        The paper assumes equal initial positions of master and slave; shifting the
        observer (p_hat and the prediction p_e) by the first measured offset removes that
        assumption without changing the observer's dynamics.
        """
        s = state.smo
        d0, d1 = p_d[0] - s.p_hat[0], p_d[1] - s.p_hat[1]
        smo_state = SmoState((p_d[0], p_d[1]), s.eta, (s.p_e[0] + d0, s.p_e[1] + d1), s.w_e)
        history = state.history
        if history is not None:
            history[:] = [(h[0] + d0, h[1] + d1, h[2], h[3]) for h in history]
        return ControllerState(smo_state, True, history, state.cdob, state.port)

    @cython.ccall
    def _corrected(self, s: SmoState, p_d: Pair, w_d: Pair, h: tuple, age_s: float) -> tuple:
        """smo-dc: the prediction plus the measured mismatch, carried forward ``age_s``.

        The mismatch ``(x_d - x_e[k_cmd])`` between the slave and the prediction made for
        the command it applied evolves on the nominal model (both receive the same torques
        from then on) under the slave's follower PD (``follow_gains``, which pulls it to
        zero): ``J e'' + (b + K_d) e' + K_p e = 0`` over the ``age_s`` from command
        ``k_cmd`` to this one. Without the follower that is the free evolution
        ``dw = w0 e^{-a t}``, ``dp = p0 + w0 (1 - e^{-a t}) / a`` with ``a = b/J``.
        """
        p_out = [0.0, 0.0]
        w_out = [0.0, 0.0]
        fg = self.follow_gains
        for i in (0, 1):
            dp: float = p_d[i] - h[i]
            dw: float = w_d[i] - h[2 + i]
            m = _damped_transition(
                fg.kp[i] / self.J_nom[i], (self.b_nom[i] + fg.kd[i]) / self.J_nom[i], age_s
            )
            p_out[i] = s.p_e[i] + m[0] * dp + m[1] * dw
            w_out[i] = s.w_e[i] + m[2] * dp + m[3] * dw
        return (p_out[0], p_out[1]), (w_out[0], w_out[1])

    @cython.ccall
    def _intake(
        self, s: SmoState, hist: list, intake: tuple, p_est: Pair, w_est: Pair, k: Int
    ) -> tuple:
        """smo-dc after a gap: blend the correction from the older echo's to the new one.

        Over ``INTAKE_S`` (smoothstep), so that the command does not jump when a new
        measurement returns. Returns the blended estimate and the intake (None when done).
        """
        n = self.history_len
        x: float = (k - intake[0]) * self.dt_s / INTAKE_S
        old = intake[1]
        if x >= 1.0 or k - old[0] >= n - 1:
            return p_est, w_est, None
        h = _history_at(hist, old[0], n)
        hp, hw = self._corrected(s, old[1], old[2], h, (k - old[0]) * self.dt_s)
        lam: float = x * x * (3.0 - 2.0 * x)
        return (
            (hp[0] + lam * (p_est[0] - hp[0]), hp[1] + lam * (p_est[1] - hp[1])),
            (hw[0] + lam * (w_est[0] - hw[0]), hw[1] + lam * (w_est[1] - hw[1])),
            intake,
        )

    @cython.ccall
    def _smo_step(self, state: ControllerState, inp: ControlInput) -> tuple:
        """smo, smo-dc and smo-fr (docs/method.md, docs/force.md)."""
        kp, kd = self.gains
        q_m, dq_m = inp.q_m, inp.dq_m
        m = self.method
        if not state.aligned and inp.fb_seq >= 0:
            state = self._align(state, inp.p_d)
        s = state.smo
        p_est, w_est = s.p_e, s.w_e
        echo = state.echo
        intake = state.intake
        if m == "smo-dc":
            hist = state.history
            n = self.history_len
            hist[inp.k % n] = (s.p_e[0], s.p_e[1], s.w_e[0], s.w_e[1])
            pos: float = inp.fb_cmd_pos
            if inp.fb_flags & FEEDBACK_NOT_APPLYING:
                # The slave stopped for a gap (or re-engages, or holds): its state is not
                # the response to the commands, and it returns to the prediction when it
                # re-engages. The correction keeps the last measurement of a slave that
                # applied them, carried forward.
                pos = -1.0 if echo is None else echo[0]
            elif pos >= 0.0:
                resumed = state.frozen or inp.fb_advance > OBSERVER_JUMP
                if resumed and echo is not None and intake is None:
                    # the new measurement comes in over INTAKE_S, not as a jump
                    intake = (inp.k, echo)
                echo = (pos, inp.p_d, inp.w_d)
            if pos >= 0.0 and inp.k - pos < n - 1:
                h = _history_at(hist, pos, n)
                p_est, w_est = self._corrected(s, echo[1], echo[2], h, (inp.k - pos) * self.dt_s)
            if intake is not None:
                p_est, w_est, intake = self._intake(s, hist, intake, p_est, w_est, inp.k)
        u = (
            kp[0] * (q_m[0] - p_est[0]) + kd[0] * (dq_m[0] - w_est[0]),
            kp[1] * (q_m[1] - p_est[1]) + kd[1] * (dq_m[1] - w_est[1]),
        )
        port = state.port
        model_u = u
        tau_master = ZERO
        # the estimate the law used is where the slave is meant to be when this command
        # applies: the slave returns there after a gap
        flags = FLAG_SLAVE_DOB | FLAG_STATE_REF
        q_ref, dq_ref = p_est, w_est
        # the prediction is in the slave's frame only once the first measurement aligned it
        kp_s, kd_s = self.follow_gains if state.aligned else NO_GAINS
        if m == "smo-fr":
            # The operator's torque goes forward (the same nominal slave then moves as the
            # master does); the environment, estimated from the delayed feedback, acts on
            # the predicted slave and is displayed to the operator at once.
            u = (u[0] + inp.tau_hand[0], u[1] + inp.tau_hand[1])
            model = self.model
            x0, x1, j11, j12, j21, j22 = model.handle_floats(p_est[0], p_est[1])
            e0, e1, k11, k12, k21, k22 = model.handle_floats(s.p_e[0], s.p_e[1])
            est: SurfaceEstimate = port
            if inp.fb_advance > 0.0:
                lim = self.surface_limits
                est = surface_update(est, inp.force.x_m, inp.force.f_ext_hat_n, (x0, x1),
                                     (e0, e1), lim[0], lim[1], lim[2], lim[3])  # fmt: skip
            port = est
            tau_master = joint_torque((j11, j12, j21, j22), surface_force(est, x0, x1))
            tau_model = joint_torque((k11, k12, k21, k22), surface_force(est, e0, e1))
            model_u = (u[0] + tau_model[0], u[1] + tau_model[1])
            flags = FLAG_SLAVE_RFOB
            # The slave also follows the prediction locally (its own stiffness and damping
            # in contact, where the torque alone would bounce it off): the prediction is
            # where the model, environment included, says it is when this command applies.
            q_ref, dq_ref = s.p_e, s.w_e
            kp_s, kd_s = self.local_gains
        advance: float = inp.fb_advance
        frozen: bool = False
        if inp.fb_flags & FEEDBACK_NOT_APPLYING:
            # The slave stopped for a gap (or re-engages toward the prediction, or holds):
            # its motion is not the response to the commands, and the observer must not
            # correct the prediction toward it. The observer waits.
            advance = 0.0
            frozen = True
        elif state.frozen or advance > OBSERVER_JUMP:
            # After that, or after the feedback playout jumped over missing measurements
            # (a gap), the observer restarts on the new measurement instead of integrating
            # the whole gap in one step (whose correction would kick the prediction); the
            # prediction itself goes on.
            if advance > 1.0:
                advance = 1.0
            half: float = 0.5 * advance * self.dt_s
            s = SmoState(
                (inp.p_d[0] - half * inp.w_d[0], inp.p_d[1] - half * inp.w_d[1]), s.eta,
                s.p_e, s.w_e,
            )  # fmt: skip
        new = ControllerState(
            smo_step(self.smo, s, model_u, inp.p_d, inp.w_d, advance),
            state.aligned,
            state.history,
            None,
            port,
            echo,
            frozen,
            intake,
        )
        return new, ControlOutput(u, q_ref, dq_ref, kp_s, kd_s, flags, tau_master, p_est, w_est)

    @cython.ccall
    def _contact_step(self, state: ControllerState, inp: ControlInput) -> tuple:
        """pf, wave and tdpa: position forward, the slave's force (or wave) back."""
        q_m, dq_m = inp.q_m, inp.dq_m
        kp_s, kd_s = self.contact_gains
        fb = inp.force
        m = self.method
        dt = self.dt_s
        if m == "pf":
            # display the slave's environment torque as it arrives, nothing else
            return state, ControlOutput(
                ZERO, q_m, dq_m, kp_s, kd_s, FLAG_SLAVE_RFOB, fb.tau_ext_hat_nm, inp.p_d,
                inp.w_d,
            )  # fmt: skip
        if m == "wave":
            b = self.wave_b
            # the received wave, scaled by sqrt(playout rate) (no energy from a warped delay)
            g: float = math.sqrt(inp.fb_advance) if inp.fb_advance > 0.0 else 0.0
            a_f: float = self.wave_pole
            prev = state.port
            # low-passed like the slave's (|H| <= 1: still passive), against reflections
            v = (
                a_f * prev[1] + (1.0 - a_f) * g * fb.wave_v[0],
                a_f * prev[2] + (1.0 - a_f) * g * fb.wave_v[1],
            )
            f_m, u_m, dx_p = wave_master(b, v, dq_m, self.wave_matched)
            energy: float = prev[0] + dt * (f_m[0] * dx_p[0] + f_m[1] * dx_p[1])
            new = ControllerState(
                state.smo, state.aligned, state.history, state.cdob, (energy, v[0], v[1])
            )
            return new, ControlOutput(
                ZERO, q_m, ZERO, kp_s, kd_s, FLAG_SLAVE_RFOB | FLAG_WAVE, (-f_m[0], -f_m[1]),
                inp.p_d, inp.w_d, u_m, b, 0.0, energy,
            )  # fmt: skip
        # tdpa: the P-F display, passivated at the master (impedance PC)
        e_in, e_out, e_pc = state.port
        disp = fb.tau_ext_hat_nm
        e_in, e_out, w, dissipate = tdpa_port(
            (-disp[0], -disp[1]), dq_m, e_in, e_out, e_pc, fb.energy_j, dt
        )
        if dissipate > 0.0:
            alpha: float = damping_for(dissipate, dq_m, dt)
            disp = (disp[0] - alpha * dq_m[0], disp[1] - alpha * dq_m[1])
            e_pc += dissipate
            w = 0.0
        new = ControllerState(
            state.smo, state.aligned, state.history, state.cdob, (e_in, e_out, e_pc)
        )
        return new, ControlOutput(
            ZERO, q_m, dq_m, kp_s, kd_s, FLAG_SLAVE_RFOB | FLAG_TDPA, disp, inp.p_d, inp.w_d,
            ZERO, ZERO, e_in, w,
        )  # fmt: skip

    @cython.ccall
    def step(self, state: ControllerState, inp: ControlInput) -> tuple:
        """One master period: the command for the slave and the master-side torque."""
        kp, kd = self.gains
        q_m, dq_m = inp.q_m, inp.dq_m
        m = self.method
        if m in ("smo", "smo-dc", "smo-fr"):
            return self._smo_step(state, inp)
        if m in ("pf", "wave", "tdpa"):
            return self._contact_step(state, inp)
        if m == "pd":
            u = (
                kp[0] * (q_m[0] - inp.p_d[0]) + kd[0] * (dq_m[0] - inp.w_d[0]),
                kp[1] * (q_m[1] - inp.p_d[1]) + kd[1] * (dq_m[1] - inp.w_d[1]),
            )
            return state, ControlOutput(
                u, ZERO, ZERO, ZERO, ZERO, FLAG_SLAVE_DOB, ZERO, inp.p_d, inp.w_d
            )
        if m == "plike":
            K, B, b = self.plike_k, self.plike_b, self.b_nom
            # Injected damping minus the compensated viscous friction (B_total - b).
            kd_s = (B[0] - b[0], B[1] - b[1])
            tau_master = (
                K[0] * (inp.p_d[0] - q_m[0]) - kd_s[0] * dq_m[0],
                K[1] * (inp.p_d[1] - q_m[1]) - kd_s[1] * dq_m[1],
            )
            flags = FLAG_SLAVE_DOB if self.plike_use_dob else 0
            return state, ControlOutput(
                ZERO, q_m, ZERO, K, kd_s, flags, tau_master, inp.p_d, inp.w_d
            )
        return self._cdob_step(state, inp)

    @cython.ccall
    def _cdob_period(self, core: tuple, p_d: Pair, w_d: Pair, lag: float) -> tuple:
        """One CDOB period on the measurement ``p_d, w_d``: the estimate and the new core.

        ``core`` is ``(d_net, pz, wz, u_prev, w_prev, p_prev)``: the network-disturbance
        estimate, its nominal model response (position, velocity), the last torque sent
        and the last measurement. Returns ``(p_est, w_est, core)`` with the torque of the
        new core left to the caller (``u_prev`` unchanged).
        """
        d_prev, pz, wz, u_prev, w_prev, p_prev = core
        a = self.cdob_pole
        d_hat = [0.0, 0.0]
        pz_new = [0.0, 0.0]
        wz_new = [0.0, 0.0]
        for i in (0, 1):
            al, be, ga, de = self.cdob_zoh[i]
            # The exact residual of the nominal model over the last period (as the DOB):
            # the torque sent minus the torque that explains the newest velocity sample.
            residual: float = u_prev[i] - (w_d[i] - al * w_prev[i]) / be
            d_hat[i] = a * d_prev[i] + (1.0 - a) * residual
            # While the feedback playout holds (or runs slow), the measurement's time lags
            # the master's: its own motion w_d over the lag belongs to the estimate.
            pz_new[i] = pz[i] + ga * wz[i] + de * d_hat[i] + lag * ga * w_d[i]
            wz_new[i] = al * wz[i] + be * d_hat[i]
        p_est = (p_d[0] + pz_new[0], p_d[1] + pz_new[1])
        w_est = (w_d[0] + wz_new[0], w_d[1] + wz_new[1])
        return p_est, w_est, (
            (d_hat[0], d_hat[1]), (pz_new[0], pz_new[1]), (wz_new[0], wz_new[1]), u_prev,
            (w_d[0], w_d[1]), (p_d[0], p_d[1]),
        )  # fmt: skip

    @cython.ccall
    def _cdob_step(self, state: ControllerState, inp: ControlInput) -> tuple:
        """cdob: the estimate ``x_d + P_n d_net`` and PD on it.

        Over a gap of the feedback (the playout holds for ``H`` periods, then jumps ``N``
        measurement periods ahead), the residual of the held measurement explains no
        motion of the slave. When the measurement returns, the estimate is recomputed
        from where the gap began over the ``H + 1`` periods with the torques that were
        sent and the measurement bridged by the cubic Hermite curve between the states
        before and after the gap (positions and velocities consistent), as if it had
        arrived; the estimate then goes on from there.
        """
        kp, kd = self.gains
        core, anchor, sent = state.cdob
        lag: float = 1.0 - inp.fb_advance
        if inp.fb_advance > OBSERVER_JUMP and anchor is not None and len(sent) < REPLAY_MAX:
            h: Int = len(sent)
            n: float = inp.fb_advance
            span_s: float = n * self.dt_s
            pa, wa = anchor[5], anchor[4]
            pb, wb = inp.p_d, inp.w_d
            step_lag: float = 1.0 - n / (h + 1)
            core = anchor
            j: Int
            for j in range(1, h + 1):
                x: float = j / (h + 1.0)
                p_j, w_j = _hermite(pa, wa, pb, wb, x, span_s)
                _, _, core = self._cdob_period(core, p_j, w_j, step_lag)
                core = (core[0], core[1], core[2], sent[j - 1], core[4], core[5])
            p_est, w_est, core = self._cdob_period(core, pb, wb, step_lag)
            anchor = None
            sent = ()
        else:
            held: bool = inp.fb_advance <= 0.0 and inp.fb_seq >= 0
            if held and anchor is None:
                anchor = core
            elif not held:
                anchor = None
                sent = ()
            p_est, w_est, core = self._cdob_period(core, inp.p_d, inp.w_d, lag)
        q_m, dq_m = inp.q_m, inp.dq_m
        u = (
            kp[0] * (q_m[0] - p_est[0]) + kd[0] * (dq_m[0] - w_est[0]),
            kp[1] * (q_m[1] - p_est[1]) + kd[1] * (dq_m[1] - w_est[1]),
        )
        if anchor is not None:
            sent = (*sent, u)
        core = (core[0], core[1], core[2], u, core[4], core[5])
        # before the first measurement the estimate rests on the master's own start
        fg = self.follow_gains if inp.fb_seq >= 0 else NO_GAINS
        return ControllerState(None, False, None, (core, anchor, sent), None), ControlOutput(
            u, p_est, w_est, fg.kp, fg.kd, FLAG_SLAVE_DOB | FLAG_STATE_REF, ZERO, p_est, w_est,
        )  # fmt: skip


@cython.ccall
def _damped_transition(a1: float, a2: float, t_s: float) -> tuple:
    """``exp(A t)`` of ``e'' = -a1 e - a2 e'``, ``A = [[0, 1], [-a1, -a2]]``, row-major.

    With ``s = -a2/2`` and ``r^2 = s^2 - a1``: ``exp(A t) = c I + n (A - s I)`` with
    ``c = e^{s t} cosh(r t)``, ``n = e^{s t} sinh(r t) / r`` (``cos`` and ``sin`` for
    ``r^2 < 0``; ``e^{s t}`` and ``t e^{s t}`` at ``r = 0``). The overdamped case is formed
    from ``e^{(s +- r) t}`` (both exponents <= 0 for a1, a2 >= 0: no overflow at any age).
    """
    st: float = -0.5 * a2
    disc: float = st * st - a1
    c: float
    n: float
    r: float
    if disc > 1e-12:
        r = math.sqrt(disc)
        e_fast: float = math.exp((st - r) * t_s)
        e_slow: float = math.exp((st + r) * t_s)
        c = 0.5 * (e_slow + e_fast)
        n = 0.5 * (e_slow - e_fast) / r
    elif disc < -1e-12:
        r = math.sqrt(-disc)
        e: float = math.exp(st * t_s)
        c = e * math.cos(r * t_s)
        n = e * math.sin(r * t_s) / r
    else:
        c = math.exp(st * t_s)
        n = t_s * c
    return (c - n * st, n, -n * a1, c - n * (a2 + st))


@cython.ccall
def _hermite(pa: Pair, wa: Pair, pb: Pair, wb: Pair, x: float, span_s: float) -> tuple:
    """The cubic Hermite curve from ``(pa, wa)`` to ``(pb, wb)`` over ``span_s`` at ``x``.

    Returns ``(p, w)`` at the fraction ``x`` of the span; ``w`` is the curve's derivative,
    so the bridged measurement's position and velocity agree.
    """
    x2: float = x * x
    x3: float = x2 * x
    h00: float = 2.0 * x3 - 3.0 * x2 + 1.0
    h10: float = x3 - 2.0 * x2 + x
    h01: float = 3.0 * x2 - 2.0 * x3
    h11: float = x3 - x2
    d00: float = 6.0 * x2 - 6.0 * x
    d10: float = 3.0 * x2 - 4.0 * x + 1.0
    d11: float = 3.0 * x2 - 2.0 * x
    p = [0.0, 0.0]
    w = [0.0, 0.0]
    for i in (0, 1):
        p[i] = h00 * pa[i] + h10 * span_s * wa[i] + h01 * pb[i] + h11 * span_s * wb[i]
        w[i] = (d00 * (pa[i] - pb[i])) / span_s + d10 * wa[i] + d11 * wb[i]
    return (p[0], p[1]), (w[0], w[1])


def make_controller(
    method: str,
    *,
    J_nom: Pair,
    b_nom: Pair,
    dt_s: float,
    omega_n_rad_s: float,
    zeta: float,
    delay_bound_s: tuple[float, float],
    smo_slope_c: float = 20.0,
    smo_k_per_inertia: float = 2.0,
    smo_boundary_layer: float = 0.05,
    smo_switching_sign: int = 1,
    smo_history_s: float = 5.0,
    plike_damping_margin: float = 1.5,
    plike_use_dob: bool = False,
    cdob_cutoff_rad_s: float = 100.0,
    contact_omega_n_rad_s: float = 100.0,
    local_omega_n_rad_s: float = 30.0,
    follow_omega_n_rad_s: float = 0.0,
    wave_impedance_scale: float = 3.0,
    wave_filter_hz: float = 5.0,
    wave_matched: bool = True,
    model: Any = None,
    surface_limits: tuple = (0.02, 50.0, 3000.0, 0.05),
) -> Controller:
    """Build a controller by name with the tuning rules of this module's docstring.

    Args:
        method: a name in :data:`common.control.methods.REGISTRY`; an added method is
            built as its registered Controller subclass.
        J_nom: nominal inertia per joint. [kg m^2]
        b_nom: nominal viscous friction per joint. [N m s/rad]
        dt_s: loop period. [s]
        omega_n_rad_s: PD natural frequency. [rad/s]
        zeta: PD damping ratio. [-]
        delay_bound_s: upper bounds (T1_max, T2_max) of the one-way delays. [s]
        smo_slope_c: C of eq. (20). [1/s]
        smo_k_per_inertia: K / J_nom of eq. (25). [rad/s^2]
        smo_boundary_layer: phi of sat(sigma/phi). [rad/s]
        smo_switching_sign: +1 (converges) or -1 (eq. 25 as printed).
        smo_history_s: prediction history kept for drift correction. [s]
        plike_damping_margin: B over the stability bound K (T1_max + T2_max) / 2. [-]
        plike_use_dob: run the DOBs with P-like too.
        cdob_cutoff_rad_s: CDOB low-pass cut-off. [rad/s]
        contact_omega_n_rad_s: the slave's position PD of pf, wave and tdpa. [rad/s]
        local_omega_n_rad_s: smo-fr's slave PD on the prediction. [rad/s]
        follow_omega_n_rad_s: the other predictors' slave PD on the prediction (0: none,
            the paper's slave). [rad/s]
        wave_impedance_scale: wave impedance over that PD's damping. [-]
        wave_filter_hz: cut-off of the low-pass on the received waves. [Hz]
        wave_matched: impedance matching at the master's wave port.
        model: smo-fr: the slave's model (its handle kinematics).
        surface_limits: smo-fr: contact threshold [N], stiffness range [N/m] and the
            rendered surface's speed limit [m/s].

    Raises:
        UserError: unknown method, or P-like's damping condition violated.
    """
    record = method_record(method)  # UserError for an unknown name
    method = record.runs  # a variant runs its base's implementation
    added = method_record(method).controller_class()
    gains = pd_gains(J_nom, omega_n_rad_s, zeta)
    smo = None
    if method in ("smo", "smo-dc", "smo-fr"):
        K = (smo_k_per_inertia * J_nom[0], smo_k_per_inertia * J_nom[1])
        smo = smo_params(J_nom, b_nom, smo_slope_c, K, smo_boundary_layer, dt_s, smo_switching_sign)
    plike_k = plike_b = ZERO
    if method == "plike":
        t_sum = delay_bound_s[0] + delay_bound_s[1]
        plike_k = gains.kp
        plike_b = tuple(plike_damping_margin * k * t_sum / 2.0 for k in plike_k)
        for i in (0, 1):
            if not 4.0 * plike_b[i] * plike_b[i] > plike_k[i] * plike_k[i] * t_sum * t_sum:
                raise UserError(
                    f"plike damping condition 4 B^2 > K^2 (T1+T2)^2 fails on joint {i + 1} "
                    f"(B={plike_b[i]:.4g}, K={plike_k[i]:.4g}, T1+T2={t_sum:.3g} s); "
                    "raise plike.damping_margin above 1"
                )
    history_len = max(2, round(smo_history_s / dt_s)) if method == "smo-dc" else 0
    contact = pd_gains(J_nom, contact_omega_n_rad_s, 1.0)
    if record.needs_slave_model and model is None:
        raise UserError(f"{method} needs the slave's model")
    threshold, k_min, k_max, rate_m_s = surface_limits
    return (added or Controller)(
        method,
        J_nom=J_nom,
        b_nom=b_nom,
        dt_s=dt_s,
        gains=gains,
        smo=smo,
        history_len=history_len,
        plike_k=plike_k,
        plike_b=plike_b,
        plike_use_dob=plike_use_dob,
        cdob_cutoff_rad_s=cdob_cutoff_rad_s,
        contact_gains=contact,
        local_gains=pd_gains(J_nom, local_omega_n_rad_s, 1.0),
        follow_gains=pd_gains(
            J_nom, follow_omega_n_rad_s if method in FOLLOWING_METHODS else 0.0, 1.0
        ),
        wave_b=(wave_impedance_scale * contact.kd[0], wave_impedance_scale * contact.kd[1]),
        wave_pole=math.exp(-2.0 * math.pi * wave_filter_hz * dt_s),
        wave_matched=wave_matched,
        model=model,
        surface_limits=(threshold, k_min, k_max, rate_m_s * dt_s),
    )
