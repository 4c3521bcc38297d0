"""DOB (Lemma 1), SMO (Lemma 2, eq. 25 sign), controllers and the station cores."""

import dataclasses
import math

import numpy as np
import pytest

from common.config import Config, resolve
from common.control.controllers import ControlInput, _damped_transition, make_controller
from common.control.dob import dob_init, dob_params, dob_step
from common.control.smo import sliding_variable, smo_init, smo_params, smo_step, zoh_coefficients
from common.errors import UserError
from common.messages import Command
from common.model.robots import make_robot
from common.records import ZERO
from common.station.build import device_robot, nominal_model, slave_params
from common.station.slave import (
    blend_commands,
    check_command,
    slave_apply,
    slave_init,
    slave_receive,
    slave_step,
)

DT = 1e-3
DT_NS = 1_000_000


def _nominal_response(J, b, u_seq, q0, w0=(0.0, 0.0)):
    """Exact ZOH response of J dw/dt + b w = u per joint (the model Lemma 1 promises)."""
    co = [zoh_coefficients(J[i], b[i], DT) for i in (0, 1)]
    p = list(q0)
    w = list(w0)
    out = []
    for u in u_seq:
        out.append(tuple(p))
        for i in (0, 1):
            a, be, g, d = co[i]
            p[i] = p[i] + g * w[i] + d * u[i]
            w[i] = a * w[i] + be * u[i]
    return np.array(out)


def _run_joint(robot_kind, use_dob, steps=3000, disturbance=(0.0, 0.0), sine=(0.0, 0.0)):
    """Drive one robot's joints with a known torque and the slave core's DOB on or off.

    The constant disturbance acts from the start; the comparison window begins after a
    1 s warm-up (the DOB has converged; a step's first-period impulse is not Lemma 1's
    subject). The 0.5 Hz sine starts with the window.
    """
    cfg = resolve(None, [], robot=robot_kind)
    robot = device_robot(cfg, "slave")
    J, b = nominal_model(cfg)
    sp = slave_params(cfg)
    q = robot.home_q.copy()
    dq = np.zeros(2)
    state = slave_init(sp, tuple(q), 1)
    warm = 1000
    # torque of a smooth 0.2 rad motion q_d = A (1 - cos w t) of the nominal joint
    amp, w1, w2 = 0.1, 2 * math.pi * 0.7, 2 * math.pi * 0.4
    u_seq, q_log = [], []
    start = None
    for k in range(warm + steps):
        t = (k - warm) * DT
        u = (0.0, 0.0)
        if k >= warm:
            u = (
                J[0] * amp * w1 * w1 * math.cos(w1 * t) + b[0] * amp * w1 * math.sin(w1 * t),
                -(J[1] * amp * w2 * w2 * math.cos(w2 * t) + b[1] * amp * w2 * math.sin(w2 * t)),
            )
            if start is None:
                start = (q.copy(), dq.copy())
            u_seq.append(u)
            q_log.append(q.copy())
        cmd = Command(
            k * DT_NS, 1, k, u, (0, 0), (0, 0), (0, 0), (0, 0), int(use_dob), (0, 0), (0, 0), 0.0
        )
        state, reason = slave_receive(sp, state, cmd, k * DT_NS)
        assert reason == ""
        state = slave_apply(state, cmd, float(k), 1.0, k * DT_NS)
        state, out = slave_step(sp, state, k * DT_NS, tuple(q), tuple(dq))
        d = np.array(disturbance)
        if k >= warm:
            d = d + np.array(sine) * math.sin(2 * math.pi * 0.5 * t)
        q, dq = robot.step(q, dq, np.asarray(out.tau), DT, tau_ext=-d)
    # the slave applies command k during period k: its state at k reflects u_0..u_{k-1}
    nominal = _nominal_response(J, b, u_seq, start[0], start[1])
    return np.array(q_log), nominal


@pytest.mark.parametrize("robot_kind", ["scara", "pantograph"])
def test_lemma1_dob_linearizes_nonlinear_joint(robot_kind):
    """Lemma 1: configuration-dependent inertia, Coriolis and a constant + 0.5 Hz disturbance
    are rejected; the joint follows J_nom dw/dt + b_nom w = tau_ref within 5 % of the motion
    over 3 s, and without the DOB it misses by more than 10 times as much."""
    J, _ = nominal_model(resolve(None, [], robot=robot_kind))
    dist = (5.0 * J[0], -4.0 * J[1])
    sine = (4.0 * J[0], 4.0 * J[1])
    q, nominal = _run_joint(robot_kind, True, disturbance=dist, sine=sine)
    motion = np.abs(nominal - nominal[0]).max()
    err = np.abs(q - nominal).max()
    assert motion > 0.05
    assert err < 0.05 * motion, (err, motion)
    q_off, nominal_off = _run_joint(robot_kind, False, disturbance=dist, sine=sine)
    err_off = np.abs(q_off - nominal_off).max()
    assert err_off > 10 * err, (err_off, err)


def test_dob_estimates_constant_disturbance_exactly():
    p = dob_params((0.01, 0.02), (0.05, 0.0), 1000.0, DT)
    s = dob_init(p, (0.0, 0.0))
    J = (0.01, 0.02)
    b = (0.05, 0.0)
    d = (0.3, -0.2)
    w = [0.0, 0.0]
    tau_prev = (0.1, 0.05)
    for _ in range(200):
        # exact nominal plant with disturbance, torque held over the period
        for i in (0, 1):
            a, be, _, _ = zoh_coefficients(J[i], b[i], DT)
            w[i] = a * w[i] + be * (tau_prev[i] - d[i])
        s, est = dob_step(p, s, tau_prev, tuple(w))
    assert est == pytest.approx(d, abs=1e-9)


# ----------------------------------------------------------------------------- Lemma 2


def _lemma2(switching_sign, steps=8000, T1=0.3, T2=0.2, b=(0.05, 0.05)):
    J = (0.01, 0.01)
    params = smo_params(J, b, 20.0, (0.02, 0.02), 0.05, DT, switching_sign)
    n1, n2 = round(T1 / DT), round(T2 / DT)
    co = [zoh_coefficients(J[i], b[i], DT) for i in (0, 1)]
    p = [[0.0, 0.0]]
    w = [[0.0, 0.0]]
    u_hist = []
    # Observer starts wrong: offset intermediate position and a wrong velocity prediction.
    st = dataclasses.replace(smo_init((0.0, 0.0)), p_hat=(0.01, -0.01), w_e=(0.5, -0.3))
    w_e, sigma = [], []
    for k in range(steps):
        t = k * DT
        u = (0.02 * math.sin(2 * math.pi * 0.5 * t), 0.015 * math.cos(2 * math.pi * 0.3 * t))
        u_hist.append(u)
        u_applied = u_hist[k - n1] if k >= n1 else (0.0, 0.0)
        i_meas = max(0, k - n2)
        pd_, wd_ = tuple(p[i_meas]), tuple(w[i_meas])
        w_e.append(st.w_e)
        sigma.append(sliding_variable(params, st, pd_, wd_)[0])
        st = smo_step(params, st, u, pd_, wd_)
        pn, wn = list(p[-1]), list(w[-1])
        for i in (0, 1):
            a, be, g, d = co[i]
            pn[i] = pn[i] + g * wn[i] + d * u_applied[i]
            wn[i] = a * wn[i] + be * u_applied[i]
        p.append(pn)
        w.append(wn)
        if not all(math.isfinite(v) for v in st.p_hat):
            break
    return np.array(w_e), np.array(w), n1, np.array(sigma)


def test_lemma2_smo_predicts_velocity_t_plus_T1():
    w_e, w, n1, _ = _lemma2(+1)
    k = np.arange(len(w_e) - n1)
    err = np.abs(w_e[k] - w[k + n1])
    assert err[:100].max() > 0.1  # started wrong
    assert err[-1000:].max() < 1e-4  # omega_e(t) -> omega(t + T1), eq. (36)


@pytest.mark.parametrize("b_over_j", [5.0, 0.5, 0.0])
def test_lemma2_prediction_error_decays_only_at_the_plants_own_rate(b_over_j):
    """What Lemma 2 really rests on: once the sliding mode has reached sigma = 0 (eta = 0),
    the prediction error obeys J de/dt = -b e, so it decays at the plant's b/J, not at a
    rate the observer sets. Undamped (b = 0) it never decays: eq. (36) needs damping, or
    an observer started right (the stations start it at rest on the first measurement),
    or a measured correction (smo-dc)."""
    J = 0.01
    w_e, w, n1, _ = _lemma2(+1, steps=6000, b=(b_over_j * J, b_over_j * J))
    k = np.arange(len(w_e) - n1)
    err = w_e[k, 0] - w[k + n1, 0]
    t1, t2 = 600, 1000  # after the sliding mode settled
    expected = math.exp(-b_over_j * (t2 - t1) * DT)
    assert abs(err[t1]) > 1e-3
    assert err[t2] / err[t1] == pytest.approx(expected, rel=0.05, abs=1e-6)


def _loop(method, b, w0_slave, steps=8000, n1=300, n2=200):
    """One nominal 2-joint slave behind constant delays, master held at rest by PD: the
    slave starts with a velocity the master does not know. Returns |q_m - q_s| over time."""
    J = (0.01, 0.01)
    ctrl = make_controller(
        method, J_nom=J, b_nom=b, dt_s=DT, omega_n_rad_s=15.0, zeta=1.0, delay_bound_s=(0.3, 0.2)
    )
    co = [zoh_coefficients(J[i], b[i], DT) for i in (0, 1)]
    st = ctrl.init((0.0, 0.0))
    p, w = [0.0, 0.0], list(w0_slave)
    hist_p, hist_w, u_hist, err = [], [], [], []
    for k in range(steps):
        hist_p.append(tuple(p))
        hist_w.append(tuple(w))
        j = k - n2  # the feedback sampled at period j, when command j - n1 was applied
        p_d, w_d = (hist_p[j], hist_w[j]) if j >= 0 else ((0.0, 0.0), (0.0, 0.0))
        pos = float(j - n1) if j - n1 >= 0 else -1.0
        inp = ControlInput(k, (0.0, 0.0), (0.0, 0.0), p_d, w_d, pos, j if j >= 0 else -1, 1.0)
        st, out = ctrl.step(st, inp)
        u_hist.append(out.tau)
        u = u_hist[k - n1] if k >= n1 else (0.0, 0.0)
        for i in (0, 1):
            a, be, g, d = co[i]
            p[i] = p[i] + g * w[i] + d * u[i]
            w[i] = a * w[i] + be * u[i]
        err.append(max(abs(p[0]), abs(p[1])))
    return np.array(err)


def test_smo_dc_removes_an_unknown_initial_velocity_on_an_undamped_plant():
    """The paper's smo cannot see the slave's unknown initial velocity on an undamped plant
    (its prediction never converges, the slave drifts away); smo-dc measures the mismatch
    and carries it forward, so the slave comes back to the master."""
    b, w0 = (0.0, 0.0), (0.02, -0.01)
    smo = _loop("smo", b, w0)
    dc = _loop("smo-dc", b, w0)
    assert smo[-1] > 0.1
    assert smo[-1] > smo[4000]  # drifting, 20 mrad/s for 8 s
    assert dc[-1] < 1e-4
    assert dc.max() < 0.05


def test_cdob_residual_is_the_network_disturbance_exactly():
    """On the exact nominal plant behind a constant delay the CDOB's residual is
    u(t) - u(t - T_rt), the network disturbance of its definition, so its estimate of the
    slave, x_d + P_n d_net, equals the undelayed response once the filter has converged."""
    J, b = (0.01, 0.02), (0.005, 0.0)
    n1, n2 = 120, 80
    ctrl = make_controller(
        "cdob", J_nom=J, b_nom=b, dt_s=DT, omega_n_rad_s=10.0, zeta=1.0,
        delay_bound_s=(0.12, 0.08), cdob_cutoff_rad_s=2000.0,
    )  # fmt: skip
    co = [zoh_coefficients(J[i], b[i], DT) for i in (0, 1)]
    st = ctrl.init((0.0, 0.0))
    p, w = [0.0, 0.0], [0.0, 0.0]
    ideal_p, ideal_w = [0.0, 0.0], [0.0, 0.0]
    hist, u_hist, est_err = [], [], []
    for k in range(4000):
        hist.append((tuple(p), tuple(w)))
        j = k - n2
        p_d, w_d = hist[j] if j >= 0 else ((0.0, 0.0), (0.0, 0.0))
        t = k * DT
        q_m = (0.2 * math.sin(2 * math.pi * 0.5 * t), 0.1 * math.sin(2 * math.pi * 0.3 * t))
        inp = ControlInput(k, q_m, (0.0, 0.0), p_d, w_d, -1.0, j if j >= 0 else -1, 1.0)
        st, out = ctrl.step(st, inp)
        # the undelayed response to this period's u, from the ideal state before it
        est_err.append(max(abs(out.p_est[i] - ideal_p[i]) for i in (0, 1)))
        u_hist.append(out.tau)
        u = u_hist[k - n1] if k >= n1 else (0.0, 0.0)
        for i in (0, 1):
            a, be, g, d = co[i]
            p[i], w[i] = p[i] + g * w[i] + d * u[i], a * w[i] + be * u[i]
            ideal_p[i] = ideal_p[i] + g * ideal_w[i] + d * out.tau[i]
            ideal_w[i] = a * ideal_w[i] + be * out.tau[i]
    est_err = np.array(est_err)
    motion = 0.2
    # the low-pass of the exact residual lags by 1/g_c: its error is that lag's, tiny
    assert est_err[1000:].max() < 2e-3 * motion


def test_printed_sign_of_eq25_diverges():
    _, _, _, sigma_ok = _lemma2(+1, steps=3000)
    _, _, _, sigma_bad = _lemma2(-1, steps=3000)
    assert abs(sigma_ok[-1]) < 1e-6
    # printed sign: d sigma/dt = +(K/J) sgn(sigma), |sigma| grows at K/J = 2 rad/s^2 for ever
    assert abs(sigma_bad[-1]) > 0.9 * 2.0 * 3.0
    assert np.all(np.diff(np.abs(sigma_bad)) >= 0.0)


# --------------------------------------------------------------------------- controllers


def test_plike_damping_condition_checked_against_delay_bound():
    kw = dict(J_nom=(1e-3, 1e-3), b_nom=(5e-4, 5e-4), dt_s=DT, omega_n_rad_s=15.0, zeta=1.0)
    ctrl = make_controller("plike", delay_bound_s=(0.6, 0.6), **kw)
    K, B = ctrl.plike_k[0], ctrl.plike_b[0]
    assert 4 * B * B > K * K * 1.2**2
    with pytest.raises(UserError, match="damping condition"):
        make_controller("plike", delay_bound_s=(0.6, 0.6), plike_damping_margin=0.9, **kw)


def test_unknown_method_is_user_error():
    with pytest.raises(UserError, match="unknown method"):
        make_controller(
            "magic",
            J_nom=(1, 1),
            b_nom=(0, 0),
            dt_s=DT,
            omega_n_rad_s=1,
            zeta=1,
            delay_bound_s=(0, 0),
        )


# ------------------------------------------------------------------------- slave safety


def _cmd(seq, tau=(0.0, 0.0), epoch=1, stamp=None):
    return Command(
        seq * DT_NS if stamp is None else stamp,
        epoch,
        seq,
        tau,
        (0, 0),
        (0, 0),
        (0, 0),
        (0, 0),
        1,
        (0.0, 0.0),
        (0.0, 0.0),
        0.0,
    )


def test_slave_rejects_bad_commands_and_counts_them():
    sp = slave_params(Config())
    st = slave_init(sp, (0.6, 2.5), 1)
    st, r = slave_receive(sp, st, _cmd(5), 5 * DT_NS)
    assert r == ""
    st = slave_apply(st, _cmd(5), 5.0, 1.0, 5 * DT_NS)
    st, _ = slave_step(sp, st, 5 * DT_NS, (0.6, 2.5), (0.0, 0.0))
    cases = [
        (_cmd(6, tau=(math.nan, 0.0)), "non-finite"),
        (_cmd(7, tau=(1e9, 0.0)), "out-of-range"),
        (_cmd(9, epoch=2), "foreign-epoch"),
        (_cmd(10, stamp=-(10**10)), "too-old"),
    ]
    for cmd, reason in cases:
        st, got = slave_receive(sp, st, cmd, 10 * DT_NS)
        assert got == reason
    assert st.rejected == len(cases)
    assert dict(st.reject_reasons) == {r: 1 for _, r in cases}


def test_watchdog_holds_and_resumes():
    sp = slave_params(Config())
    st = slave_init(sp, (0.6, 2.5), 1)
    st = slave_apply(st, _cmd(0), 0.0, 1.0, 0)
    st, out = slave_step(sp, st, 0, (0.6, 2.5), (0, 0))
    assert not st.holding
    assert out.cmd_seq == 0
    t = sp.watchdog_ns + DT_NS
    st, out = slave_step(sp, st, t, (0.61, 2.5), (0, 0))
    assert st.holding
    assert out.cmd_seq == -1
    assert out.flags & 1
    assert st.q_hold == (0.61, 2.5)
    st = slave_apply(st, _cmd(1000), 1000.0, 1.0, t)
    st, out = slave_step(sp, st, t + DT_NS, (0.61, 2.5), (0, 0))
    assert not st.holding
    assert out.cmd_seq == 1000


def test_blend_commands_is_linear_between_two_commands():
    a = Command(5, 1, 7, (1.0, -2.0), (0.1, 0.2), (0.0, 1.0), (10.0, 20.0), (1.0, 2.0), 1,
                (0.2, 0.0), (0.5, 0.5), 1.0)  # fmt: skip
    b = Command(6, 1, 9, (3.0, 2.0), (0.3, 0.0), (2.0, -1.0), (30.0, 0.0), (3.0, 0.0), 0,
                (0.6, 0.4), (0.9, 0.9), 3.0)  # fmt: skip
    assert blend_commands(a, b, 0.0) is a
    m = blend_commands(a, b, 0.25)
    assert (m.seq, m.stamp_ns, m.epoch, m.flags) == (7, 5, 1, 1)  # a's identity
    assert m.tau_nm == pytest.approx((1.5, -1.0))
    assert m.q_ref_rad == pytest.approx((0.15, 0.15))
    assert m.dq_ref_rad_s == pytest.approx((0.5, 0.5))
    assert m.kp_nm_per_rad == pytest.approx((15.0, 15.0))
    assert m.kd_nms_per_rad == pytest.approx((1.5, 1.5))


def test_robot_for_controller_defaults_is_pantograph():
    assert make_robot("pantograph").kind == "pantograph"


def test_command_age_is_independent_of_the_clock_offset_between_hosts():
    """Stamps from another host's clock (here 5000 s apart) are fine; a command that took
    max_command_age longer than the fastest one is stale."""
    sp = slave_params(Config())
    offset = -5000 * 10**9  # master clock far behind the slave's
    st = slave_init(sp, (0.6, 2.5), 1)
    for seq in range(50):
        t = seq * DT_NS + 500 * DT_NS  # 0.5 s transit
        cmd = _cmd(seq, stamp=seq * DT_NS + offset)
        st, reason = slave_receive(sp, st, cmd, t)
        assert reason == ""
        st = slave_apply(st, cmd, float(seq), 1.0, t)
    late = _cmd(60, stamp=60 * DT_NS + offset)
    t_late = 60 * DT_NS + 500 * DT_NS + sp.max_command_age_ns + DT_NS
    assert check_command(sp, st, late, t_late) == "too-old"
    assert check_command(sp, st, late, 60 * DT_NS + 600 * DT_NS) == ""


def _expm(a: np.ndarray) -> np.ndarray:
    """exp(a) by scaling and squaring of a Taylor series (no SciPy in the dependencies)."""
    k = max(0, int(np.ceil(np.log2(max(np.abs(a).sum(), 1e-300)))) + 4)
    x = a / 2.0**k
    out, term = np.eye(2), np.eye(2)
    for i in range(1, 25):
        term = term @ x / i
        out = out + term
    for _ in range(k):
        out = out @ out
    return out


@pytest.mark.parametrize(
    ("a1", "a2", "t_s"),
    [(100.0, 20.0, 0.3), (100.0, 30.0, 0.7), (100.0, 5.0, 0.4), (4.0, 0.0, 1.3), (25.0, 10.0, 0.2)],
)
def test_damped_transition_is_the_matrix_exponential(a1, a2, t_s):
    """smo-dc's mismatch under the slave's follower PD: exp(A t) of e'' = -a1 e - a2 e' in
    every regime (critically, over- and underdamped, undamped)."""
    want = _expm(np.array([[0.0, 1.0], [-a1, -a2]]) * t_s)
    got = np.array(_damped_transition(a1, a2, t_s)).reshape(2, 2)
    assert got == pytest.approx(want, rel=1e-9, abs=1e-12)


def test_damped_transition_stays_finite_at_any_age():
    got = _damped_transition(100.0, 2000.0, 5.0)  # r t far past what cosh can hold
    assert all(math.isfinite(v) for v in got)
    assert got[0] == pytest.approx(math.exp(-100.0 / 2000.0 * 5.0), rel=1e-3)


def _controller(method: str):
    return make_controller(
        method, J_nom=(0.01, 0.01), b_nom=(0.0, 0.0), dt_s=DT, omega_n_rad_s=15.0, zeta=1.0,
        delay_bound_s=(0.6, 0.6), follow_omega_n_rad_s=10.0,
        model=device_robot(resolve(), "slave"),
    )  # fmt: skip


@pytest.mark.parametrize("method", ["smo", "smo-dc", "cdob", "pd", "plike", "pf", "tdpa"])
def test_the_follower_is_the_predictors_and_waits_for_the_first_measurement(method):
    """Only the predictors' slave follows the predicted state (and the logs say so); before
    the first measurement the prediction rests on the master's own start, so the follower's
    gains are zero until then."""
    ctrl = _controller(method)
    follows = method in ("smo", "smo-dc", "cdob")
    assert ("follow_kp" in ctrl.describe()) == follows
    st = ctrl.init((0.1, 0.2))
    st, before = ctrl.step(st, ControlInput(0, (0.1, 0.2), (0.0, 0.0), (0.1, 0.2), ZERO, -1.0))
    if follows:
        assert before.kp == (0.0, 0.0)
    inp = ControlInput(1, (0.1, 0.2), (0.0, 0.0), (0.1, 0.2), ZERO, -1.0, 0, 1.0)
    st, after = ctrl.step(st, inp)
    if follows:
        assert after.kp == pytest.approx((0.01 * 100.0, 0.01 * 100.0))
        assert after.kd == pytest.approx((0.01 * 20.0, 0.01 * 20.0))
