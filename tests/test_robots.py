"""Tests of common.robots against analytic values, physics invariants and Pinocchio itself."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pinocchio as pin  # tests may use Pinocchio directly as an independent oracle
import pytest

from common.errors import ModelError, UserError
from common.model.robots import (
    Pantograph,
    PantographParams,
    Robot,
    Scara,
    ScaraParams,
    make_robot,
)

DT_S = 1e-3  # [s]
KINDS = ["pantograph", "scara"]


def frictionless(kind: str, **kw: object) -> Robot:
    if kind == "pantograph":
        return Pantograph(PantographParams(viscous_nms_per_rad=(0.0, 0.0), **kw))
    return Scara(ScaraParams(viscous_nms_per_rad=(0.0, 0.0), **kw))


def random_qs(robot: Robot, seed: int, n: int = 20) -> list[np.ndarray]:
    """Joint configurations from random handle points inside the workspace box."""
    rng = np.random.default_rng(seed)
    x0, x1, y0, y1 = robot.workspace_box_m
    xs = np.column_stack([rng.uniform(x0, x1, n), rng.uniform(y0, y1, n)])
    return [robot.inverse_kinematics(x) for x in xs]


def tip_residual_m(robot: Pantograph, q: np.ndarray) -> float:
    """Distance between the two chain ends from Pinocchio FK on the full open-tree q."""
    data = robot.model.createData()
    pin.framesForwardKinematics(robot.model, data, robot.full_configuration(q))
    pl = data.oMf[robot.tip_l_frame_id].translation
    pr = data.oMf[robot.tip_r_frame_id].translation
    return float(np.linalg.norm(pl - pr))


# ----- kinematics ---------------------------------------------------------------------------
@pytest.mark.parametrize("kind", KINDS)
def test_fk_ik_round_trip_on_grid(kind: str) -> None:
    robot = make_robot(kind)
    for x in robot.workspace_grid(7):
        q = robot.inverse_kinematics(x)
        np.testing.assert_allclose(robot.forward_kinematics(q), x, atol=1e-12)


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_ik_fk_round_trip(kind: str, seed: int) -> None:
    robot = make_robot(kind)
    rng = np.random.default_rng(seed)
    for _ in range(30):
        q = robot.home_q + rng.uniform(-0.3, 0.3, 2)
        q_back = robot.inverse_kinematics(robot.forward_kinematics(q))
        diff = np.angle(np.exp(1j * (q_back - q)))  # compare modulo 2 pi
        np.testing.assert_allclose(diff, 0.0, atol=1e-10)


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("seed", [0, 1])
def test_jacobian_matches_central_differences(kind: str, seed: int) -> None:
    robot = make_robot(kind)
    eps = 1e-6
    for q in random_qs(robot, seed):
        jac = np.column_stack(
            [
                (robot.forward_kinematics(q + eps * e) - robot.forward_kinematics(q - eps * e))
                / (2 * eps)
                for e in np.eye(2)
            ]
        )
        np.testing.assert_allclose(robot.jacobian(q), jac, rtol=1e-6, atol=1e-9)


def test_pantograph_jacobian_matches_control_md_formula() -> None:
    robot = Pantograph()
    a1, a4 = robot.params.a1_m, robot.params.a4_m
    for q in random_qs(robot, 3):
        t1, t5 = q
        phi2, phi3 = robot.passive_angles(q)
        u, w = a1 * math.sin(phi2 - t1), a4 * math.sin(phi3 - t5)
        jac = np.array(
            [[u * math.sin(phi3), -w * math.sin(phi2)], [-u * math.cos(phi3), w * math.cos(phi2)]]
        ) / math.sin(phi3 - phi2)
        np.testing.assert_allclose(robot.jacobian(q), jac, rtol=1e-12, atol=1e-15)


@pytest.mark.parametrize("kind", KINDS)
def test_unreachable_targets_raise(kind: str) -> None:
    robot = make_robot(kind)
    with pytest.raises(UserError, match="reach"):
        robot.inverse_kinematics(np.array([2.0, 2.0]))
    assert not robot.is_reachable(np.array([2.0, 2.0]))
    assert robot.is_reachable(robot.home_x)


def test_pantograph_unassemblable_configuration_is_a_model_failure() -> None:
    # Default geometry can always be assembled (a1 + a4 + a5 < a2 + a3): use short distal links.
    robot = Pantograph(PantographParams(a2_m=0.08, a3_m=0.08))
    with pytest.raises(ModelError, match="assembled"):
        robot.forward_kinematics(np.array([0.0, math.pi]))  # elbows 0.28 m apart > a2 + a3
    with pytest.raises(ModelError):
        robot.step(np.array([0.0, math.pi]), np.zeros(2), np.zeros(2), DT_S)
    assert not issubclass(ModelError, UserError)  # not bad input: its own exit status


# ----- inertia ------------------------------------------------------------------------------
@pytest.mark.parametrize("kind", KINDS)
def test_mass_matrix_spd_across_workspace(kind: str) -> None:
    robot = make_robot(kind)
    for x in robot.workspace_grid(9):
        m = robot.mass_matrix(robot.inverse_kinematics(x))
        np.testing.assert_array_equal(m, m.T)
        assert np.all(np.linalg.eigvalsh(m) > 0.0)


def test_scara_mass_matrix_closed_form() -> None:
    p = ScaraParams()
    robot = Scara(p)
    alpha = p.i1_kgm2 + p.i2_kgm2 + p.m1_kg * p.lc1_m**2 + p.m2_kg * (p.l1_m**2 + p.lc2_m**2)
    beta = p.m2_kg * p.l1_m * p.lc2_m
    delta = p.i2_kgm2 + p.m2_kg * p.lc2_m**2
    # The Pelican arm's values (Kelly, Santibáñez, Loría 2005), docs/method.md section 6.
    assert (alpha, beta, delta) == pytest.approx((0.3353, 0.01218, 0.01267), abs=5e-5)
    for q2 in np.linspace(-math.pi, math.pi, 13):
        c2 = math.cos(q2)
        expected = np.array(
            [[alpha + 2 * beta * c2, delta + beta * c2], [delta + beta * c2, delta]]
        )
        m = robot.mass_matrix(np.array([0.7, q2]))
        np.testing.assert_allclose(m, expected, rtol=1e-12)


def test_scara_coriolis_closed_form() -> None:
    p = ScaraParams()
    robot = Scara(p)
    beta = p.m2_kg * p.l1_m * p.lc2_m
    rng = np.random.default_rng(4)
    for _ in range(10):
        q, dq = rng.uniform(-2, 2, 2), rng.uniform(-2, 2, 2)
        expected = beta * math.sin(q[1]) * np.array([-dq[1] * (2 * dq[0] + dq[1]), dq[0] ** 2])
        np.testing.assert_allclose(robot.bias_forces(q, dq), expected, rtol=1e-12, atol=1e-15)


@pytest.mark.parametrize("kind", KINDS)
def test_payload_adds_mp_jt_j(kind: str) -> None:
    m_p = 0.03  # [kg]
    robot = make_robot(kind)
    if kind == "pantograph":
        loaded = Pantograph(PantographParams(payload_kg=m_p))
    else:
        loaded = Scara(ScaraParams(payload_kg=m_p))
    for q in random_qs(robot, 5, n=8):
        jac = robot.jacobian(q)
        delta = loaded.mass_matrix(q) - robot.mass_matrix(q)
        np.testing.assert_allclose(delta, m_p * jac.T @ jac, rtol=1e-9, atol=1e-15)


@pytest.mark.parametrize("kind", KINDS)
def test_inertia_scale_scales_mass_matrix(kind: str) -> None:
    robot = make_robot(kind)
    if kind == "pantograph":
        heavy = Pantograph(PantographParams(inertia_scale=1.2))
    else:
        heavy = Scara(ScaraParams(inertia_scale=1.2))
    q = robot.home_q
    np.testing.assert_allclose(heavy.mass_matrix(q), 1.2 * robot.mass_matrix(q), rtol=1e-12)
    np.testing.assert_allclose(heavy.diagonal_inertia(q), 1.2 * robot.diagonal_inertia(q))


def test_pantograph_default_inertia_magnitude() -> None:
    robot = Pantograph()
    m = robot.mass_matrix(robot.home_q)
    # Light-distal approximation (Campion, Wang, Hayward 2005) as an order-of-magnitude check.
    p = robot.params
    i1 = p.link_mass_kg[0] * p.a1_m**2 / 3 + p.rotor_inertia_kgm2[0]
    assert 0.5 * i1 < m[0, 0] < 5 * i1
    np.testing.assert_allclose(robot.diagonal_inertia(robot.home_q), np.diag(m))


# ----- projection dynamics vs independent methods ------------------------------------------
def test_projected_velocity_satisfies_closure_and_energy() -> None:
    robot = Pantograph()
    rng = np.random.default_rng(6)
    data = robot.model.createData()
    for q in random_qs(robot, 6, n=10):
        dq = rng.uniform(-2, 2, 2)
        qf = robot.full_configuration(q)
        vf = robot.constraint_basis(q) @ dq
        pin.forwardKinematics(robot.model, data, qf, vf)
        pin.updateFramePlacements(robot.model, data)
        ref = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED
        v_l = pin.getFrameVelocity(robot.model, data, robot.tip_l_frame_id, ref).linear
        v_r = pin.getFrameVelocity(robot.model, data, robot.tip_r_frame_id, ref).linear
        np.testing.assert_allclose(v_l, v_r, atol=1e-12)
        np.testing.assert_allclose(v_l[:2], robot.jacobian(q) @ dq, atol=1e-12)
        ke_tree = pin.computeKineticEnergy(robot.model, data, qf, vf)
        assert robot.kinetic_energy(q, dq) == pytest.approx(ke_tree, rel=1e-12)


def test_acceleration_bias_matches_pinocchio_classical_acceleration() -> None:
    robot = Pantograph()
    rng = np.random.default_rng(7)
    data = robot.model.createData()
    ref = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED
    for q in random_qs(robot, 7, n=10):
        dq, ddq = rng.uniform(-2, 2, 2), rng.uniform(-50, 50, 2)
        qf = robot.full_configuration(q)
        vf = robot.constraint_basis(q) @ dq
        # ddq_full = S ddq + c with c taken from the model's internal bias.
        robot._core(q[0], q[1], dq[0], dq[1], 0.0, 0.0)
        af = robot.constraint_basis(q) @ ddq + robot._acc
        pin.forwardKinematics(robot.model, data, qf, vf, af)
        pin.updateFramePlacements(robot.model, data)
        acc = [
            pin.getFrameClassicalAcceleration(robot.model, data, fid, ref).linear
            for fid in (robot.tip_l_frame_id, robot.tip_r_frame_id)
        ]
        np.testing.assert_allclose(acc[0], acc[1], atol=1e-10)


def _constraint_dynamics(robot: Pantograph, q: np.ndarray, dq: np.ndarray, tau_full: np.ndarray):
    """Pinocchio constraintDynamics on the open tree with a 3-D tip-to-tip constraint."""
    model = robot.model
    data = model.createData()
    fl, fr = model.frames[robot.tip_l_frame_id], model.frames[robot.tip_r_frame_id]
    cm = pin.RigidConstraintModel(
        pin.ContactType.CONTACT_3D,
        model,
        fl.parentJoint,
        fl.placement,
        fr.parentJoint,
        fr.placement,
        pin.ReferenceFrame.LOCAL,
    )
    models = pin.StdVec_RigidConstraintModel()
    models.append(cm)
    datas = pin.StdVec_RigidConstraintData()
    datas.append(cm.createData())
    pin.initConstraintDynamics(model, data, models, datas)
    prox = pin.ProximalSettings(1e-14, 1e-10, 100)
    qf = robot.full_configuration(q)
    vf = robot.constraint_basis(q) @ dq
    return pin.constraintDynamics(model, data, qf, vf, tau_full, models, datas, prox)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_projection_matches_pinocchio_constraint_dynamics(seed: int) -> None:
    robot = Pantograph(PantographParams(payload_kg=0.02))
    rng = np.random.default_rng(seed)
    b = np.array(robot.params.viscous_nms_per_rad)
    for q in random_qs(robot, seed, n=10):
        dq, tau = rng.uniform(-3, 3, 2), rng.uniform(-0.05, 0.05, 2)
        tau_net = tau - b * dq
        tau_full = np.array([tau_net[0], 0.0, tau_net[1], 0.0])
        a_full = _constraint_dynamics(robot, q, dq, tau_full)
        ddq = robot.forward_dynamics(q, dq, tau)
        np.testing.assert_allclose(ddq, a_full[[0, 2]], rtol=1e-7, atol=1e-6)


def test_projection_matches_lagrange_multiplier_kkt() -> None:
    """Second independent check: KKT system from Pinocchio tip Jacobians (loop closure)."""
    robot = Pantograph()
    model, data = robot.model, robot.model.createData()
    rng = np.random.default_rng(8)
    ref = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED
    b = np.array(robot.params.viscous_nms_per_rad)
    for q in random_qs(robot, 8, n=10):
        dq, tau = rng.uniform(-3, 3, 2), rng.uniform(-0.05, 0.05, 2)
        qf = robot.full_configuration(q)
        vf = robot.constraint_basis(q) @ dq
        m = pin.crba(model, data, qf)
        h = pin.nonLinearEffects(model, data, qf, vf)
        pin.computeJointJacobians(model, data, qf)
        pin.forwardKinematics(model, data, qf, vf, np.zeros(4))
        pin.updateFramePlacements(model, data)
        jl = pin.getFrameJacobian(model, data, robot.tip_l_frame_id, ref)[:2]
        jr = pin.getFrameJacobian(model, data, robot.tip_r_frame_id, ref)[:2]
        a_mat = jl - jr
        bias = (
            pin.getFrameClassicalAcceleration(model, data, robot.tip_l_frame_id, ref).linear
            - pin.getFrameClassicalAcceleration(model, data, robot.tip_r_frame_id, ref).linear
        )[:2]
        tau_net = tau - b * dq
        tau_full = np.array([tau_net[0], 0.0, tau_net[1], 0.0])
        kkt = np.block([[m, -a_mat.T], [a_mat, np.zeros((2, 2))]])
        sol = np.linalg.solve(kkt, np.concatenate([tau_full - h, -bias]))
        np.testing.assert_allclose(robot.forward_dynamics(q, dq, tau), sol[[0, 2]], rtol=1e-9)


@pytest.mark.parametrize("kind", KINDS)
def test_forward_dynamics_inverts_to_tau(kind: str) -> None:
    """M ddq + h + B dq == tau (inverse of forward dynamics) with the model's own M and h."""
    robot = make_robot(kind)
    rng = np.random.default_rng(9)
    b = np.array(robot.params.viscous_nms_per_rad)
    for q in random_qs(robot, 9, n=10):
        dq, tau = rng.uniform(-2, 2, 2), rng.uniform(-0.1, 0.1, 2)
        ddq = robot.forward_dynamics(q, dq, tau)
        back = robot.mass_matrix(q) @ ddq + robot.bias_forces(q, dq) + b * dq
        np.testing.assert_allclose(back, tau, rtol=1e-9, atol=1e-14)


@pytest.mark.parametrize("kind", KINDS)
def test_handle_force_and_external_torque(kind: str) -> None:
    robot = make_robot(kind)
    q, dq = robot.home_q, np.array([0.2, -0.1])
    tau, tau_ext, f = np.array([0.01, -0.02]), np.array([0.003, 0.004]), np.array([0.5, -0.3])
    jt_f = robot.jacobian(q).T @ f
    np.testing.assert_allclose(
        robot.forward_dynamics(q, dq, tau, tau_ext=tau_ext, f_handle=f),
        robot.forward_dynamics(q, dq, tau + tau_ext + jt_f),
        rtol=1e-12,
    )
    s1 = robot.step(q, dq, tau, DT_S, tau_ext=tau_ext, f_handle=f)
    s2 = robot.step(q, dq, tau + tau_ext + jt_f, DT_S)
    np.testing.assert_allclose(s1, s2, rtol=1e-12)


# ----- integration invariants ---------------------------------------------------------------
def test_five_bar_loop_closure_over_10_s_free_motion() -> None:
    robot = frictionless("pantograph")
    q, dq, tau = robot.home_q, np.array([0.3, -0.2]), np.zeros(2)
    worst = 0.0
    for k in range(10_000):
        q, dq = robot.step(q, dq, tau, DT_S)
        if k % 10 == 0:
            worst = max(worst, tip_residual_m(robot, q))
    assert worst < 1e-9
    assert np.linalg.norm(dq) > 0.1  # it really moved the whole time


def _energy_drift(robot: Robot, stepper: str, dq0: np.ndarray) -> float:
    q, dq, tau = robot.home_q, dq0, np.zeros(2)
    e0 = robot.kinetic_energy(q, dq)
    worst = 0.0
    step = getattr(robot, stepper)
    for _ in range(10_000):
        q, dq = step(q, dq, tau, DT_S)
        worst = max(worst, abs(robot.kinetic_energy(q, dq) / e0 - 1.0))
    return worst


@pytest.mark.parametrize("kind", KINDS)
def test_energy_conserved_rk4(kind: str) -> None:
    robot = frictionless(kind)
    assert _energy_drift(robot, "step_rk4", np.array([0.3, -0.2])) < 1e-3


@pytest.mark.parametrize(
    ("kind", "dq0"),
    [("scara", (0.3, -0.2)), ("scara", (1.0, -1.0)), ("pantograph", (0.1, 0.05))],
)
def test_energy_conserved_semi_implicit_euler(kind: str, dq0: tuple[float, float]) -> None:
    """Symplectic Euler's error is bounded but O(dt * speed); see the module caveat."""
    robot = frictionless(kind)
    assert _energy_drift(robot, "step", np.array(dq0)) < 1e-3


@pytest.mark.parametrize("kind", KINDS)
def test_viscous_friction_dissipates(kind: str) -> None:
    robot = make_robot(kind)
    q, dq = robot.home_q, np.array([0.3, -0.2])
    e_prev = robot.kinetic_energy(q, dq)
    for _ in range(500):
        q, dq = robot.step_rk4(q, dq, np.zeros(2), DT_S)
        e = robot.kinetic_energy(q, dq)
        assert e < e_prev
        e_prev = e


@pytest.mark.parametrize("kind", KINDS)
def test_step_converges_to_rk4(kind: str) -> None:
    robot = make_robot(kind)
    q0, dq0 = robot.home_q, np.array([0.3, -0.2])
    tau = 0.05 * np.diag(robot.mass_matrix(q0))  # ~0.05 rad/s^2 push
    errs = []
    for dt in (1e-3, 5e-4):
        q, dq = q0, dq0
        qr, dqr = q0, dq0
        for _ in range(round(0.5 / dt)):
            q, dq = robot.step(q, dq, tau, dt)
            qr, dqr = robot.step_rk4(qr, dqr, tau, dt)
        errs.append(np.linalg.norm(q - qr))
    assert errs[0] < 1e-3
    assert errs[1] < 0.6 * errs[0]  # first order


# ----- Coulomb friction ---------------------------------------------------------------------
@pytest.mark.parametrize("kind", KINDS)
def test_coulomb_sticks_below_breakaway(kind: str) -> None:
    if kind == "pantograph":
        robot = Pantograph(PantographParams(coulomb_nm=(2e-3, 2e-3)))
    else:
        robot = Scara(ScaraParams(coulomb_nm=(0.5, 0.5)))
    fc = np.array(robot.params.coulomb_nm)
    q, dq = robot.home_q, np.zeros(2)
    for _ in range(100):
        q, dq = robot.step(q, dq, 0.3 * fc, DT_S)
    np.testing.assert_array_equal(dq, 0.0)
    np.testing.assert_array_equal(q, robot.home_q)
    # Well above breakaway (opposite signs so the inertial coupling cannot hold a joint).
    _, dq2 = robot.step(q, dq, 3.0 * fc * np.array([1.0, -1.0]), DT_S)
    assert dq2[0] > 0.0
    assert dq2[1] < 0.0


@pytest.mark.parametrize("kind", KINDS)
def test_coulomb_never_reverses_velocity_and_stops(kind: str) -> None:
    if kind == "pantograph":
        robot = Pantograph(
            PantographParams(viscous_nms_per_rad=(0.0, 0.0), coulomb_nm=(5e-3, 3e-3))
        )
    else:
        robot = Scara(ScaraParams(viscous_nms_per_rad=(0.0, 0.0), coulomb_nm=(2.0, 0.3)))
    q, dq = robot.home_q, np.array([0.5, -0.4])
    for _ in range(3000):
        q_new, dq_new = robot.step(q, dq, np.zeros(2), DT_S)
        assert np.all(dq_new * dq >= 0.0)  # no sign flip within a step
        q, dq = q_new, dq_new
    np.testing.assert_array_equal(dq, 0.0)


def test_coulomb_step_matches_rk4_while_sliding() -> None:
    robot = Scara(ScaraParams(coulomb_nm=(0.5, 0.1), coulomb_v_eps_rad_s=1e-3))
    q0, dq0 = robot.home_q, np.array([1.0, 1.0])
    q, dq, qr, dqr = q0, dq0, q0, dq0
    for _ in range(100):
        q, dq = robot.step(q, dq, np.zeros(2), DT_S)
        qr, dqr = robot.step_rk4(qr, dqr, np.zeros(2), DT_S)
    np.testing.assert_allclose(dq, dqr, atol=5e-3)


# ----- parameters ---------------------------------------------------------------------------
@pytest.mark.parametrize(
    "changes",
    [
        {"a1_m": 0.0},
        {"a2_m": -0.1},
        {"a5_m": float("nan")},
        {"link_mass_kg": (0.05, 0.04, 0.04)},
        {"link_mass_kg": (0.05, -0.04, 0.04, 0.05)},
        {"link_com_frac": (0.5, 1.5, 0.5, 0.5)},
        {"link_inertia_kgm2": (1e-5, 1e-5, -1e-5, 1e-5)},
        {"rotor_inertia_kgm2": (-1e-5, 1e-5)},
        {"viscous_nms_per_rad": (5e-4,)},
        {"viscous_nms_per_rad": (-5e-4, 5e-4)},
        {"coulomb_nm": (0.0, float("inf"))},
        {"payload_kg": -0.01},
        {"inertia_scale": 0.0},
        {"coulomb_v_eps_rad_s": 0.0},
        {"a1_m": "abc"},
    ],
)
def test_bad_pantograph_params_raise(changes: dict) -> None:
    with pytest.raises(UserError) as info:
        PantographParams(**changes)
    assert "\n" not in str(info.value)


@pytest.mark.parametrize(
    "changes",
    [
        {"l1_m": 0.0},
        {"m2_kg": -1.0},
        {"i1_kgm2": -0.1},
        {"lc1_m": 0.5},
        {"viscous_nms_per_rad": (0.1, 0.1, 0.1)},
        {"inertia_scale": -1.0},
        {"payload_kg": float("nan")},
    ],
)
def test_bad_scara_params_raise(changes: dict) -> None:
    with pytest.raises(UserError):
        ScaraParams(**changes)


def test_make_robot_kinds() -> None:
    assert isinstance(make_robot("pantograph"), Pantograph)
    assert isinstance(make_robot("scara", ScaraParams(payload_kg=0.1)), Scara)
    with pytest.raises(UserError, match="unknown robot kind"):
        make_robot("delta")
    with pytest.raises(UserError):
        make_robot("scara", PantographParams())


def test_params_frozen_and_replaceable() -> None:
    p = PantographParams()
    with pytest.raises(dataclasses.FrozenInstanceError):
        p.a1_m = 0.2  # type: ignore[misc]
    assert dataclasses.replace(p, inertia_scale=1.2).inertia_scale == 1.2


def test_models_have_no_gravity() -> None:
    for kind in KINDS:
        robot = make_robot(kind)
        np.testing.assert_array_equal(robot.model.gravity.linear, 0.0)
        # At rest with no input nothing moves.
        q, dq = robot.step(robot.home_q, np.zeros(2), np.zeros(2), DT_S)
        np.testing.assert_array_equal(dq, 0.0)


@pytest.mark.parametrize("seed", range(5))
def test_implicit_coulomb_satisfies_kkt(seed: int) -> None:
    from common.model.robots import _implicit_coulomb

    rng = np.random.default_rng(seed)
    for _ in range(200):
        a = rng.normal(size=(2, 2))
        w = a @ a.T + 0.1 * np.eye(2)
        vf = rng.normal(size=2)
        f = rng.uniform(0.0, 2.0, 2) * (rng.uniform(size=2) > 0.2)
        v = np.array(_implicit_coulomb(vf[0], vf[1], w[0, 0], w[0, 1], w[1, 1], f[0], f[1]))
        g = w @ (v - vf)  # gradient of the smooth part; KKT: -g in f * subdiff|v|
        for i in range(2):
            if v[i] != 0.0:
                assert g[i] == pytest.approx(-f[i] * np.sign(v[i]), abs=1e-9)
            else:
                assert abs(g[i]) <= f[i] + 1e-9
