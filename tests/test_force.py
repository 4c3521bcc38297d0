"""Force reflection: contact physics, the ports' energy, the press under the paper's delay."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from common.config import resolve
from common.control.force import handle_force, joint_torque, wave_master, wave_slave
from common.model.environment import FREE, SURFACE, EnvironmentParams, contact
from common.sim import run
from common.summary import summarize
from plumbing.files import load_profiles
from tools.sim import main as sim_main

PAPER = "gaussian:0.5,0.025"


def _press(method, delay=PAPER, env="wall", robot="pantograph", sets=()):
    cfg = resolve(None, [f"environment.kind={env}", *sets], method=method, robot=robot,
                  reference="press")  # fmt: skip
    result = run(cfg, *load_profiles(delay))
    return result, summarize(result)


@settings(max_examples=200, deadline=None)
@given(
    x=st.floats(-1.0, 1.0), y=st.floats(-1.0, 1.0), vx=st.floats(-5.0, 5.0),
    vy=st.floats(-5.0, 5.0), angle=st.floats(0.0, 2 * math.pi), k=st.floats(0.0, 1e4),
    b=st.floats(0.0, 100.0),
)  # fmt: skip
def test_the_contact_force_never_pulls(x, y, vx, vy, angle, k, b):
    n = (math.cos(angle), math.sin(angle))
    env = EnvironmentParams(SURFACE, (0.1, 0.2), n, k, b)
    fx, fy, depth = contact(env, x, y, vx, vy)
    inside = -(n[0] * (x - 0.1) + n[1] * (y - 0.2))
    assert depth == max(0.0, inside)
    push = fx * n[0] + fy * n[1]
    assert push >= 0.0  # along the outward normal: it pushes out, never in
    assert abs(fx * n[1] - fy * n[0]) <= 1e-9 * (1.0 + abs(push))  # and only along n
    if depth == 0.0:
        assert (fx, fy) == (0.0, 0.0)
    assert contact(EnvironmentParams(FREE, (0.0, 0.0), n, k, b), x, y, vx, vy) == (0.0, 0.0, 0.0)


def test_handle_force_inverts_the_jacobian_transpose():
    j = (0.1, -0.05, 0.02, 0.12)
    f = (1.5, -0.7)
    assert handle_force(j, joint_torque(j, f)) == pytest.approx(f)
    assert all(math.isnan(v) for v in handle_force((1.0, 2.0, 2.0, 4.0), (1.0, 1.0)))


@pytest.mark.parametrize("matched", [True, False])
def test_wave_energy_bookkeeping_matches_the_power_flow(matched):
    """Each port's power equals (u^2 - v^2)/2, and the energy in the channel (in minus out)
    equals the energy of the waves in flight, never negative, for a constant delay; the
    matching damper only dissipates."""
    rng = np.random.default_rng(0)
    b, dt, delay = (0.2, 0.5), 1e-3, 50
    kp, kd = (2.0, 2.0), (0.2, 0.2)
    u_line, v_line = [(0.0, 0.0)] * delay, [(0.0, 0.0)] * delay
    x_sd = q_s = (0.0, 0.0)
    dq_s = (0.0, 0.0)
    e_m = e_s = 0.0
    for _ in range(2000):
        dq_m = tuple(rng.normal(0.0, 0.5, 2))
        f_m, u_m, dx_p = wave_master(b, v_line[0], dq_m, matched)
        p_m = f_m[0] * dx_p[0] + f_m[1] * dx_p[1]
        assert p_m == pytest.approx(
            sum(u * u - v * v for u, v in zip(u_m, v_line[0], strict=True)) / 2
        )
        # what the master puts in minus what enters the channel: the damper's loss
        p_hand = f_m[0] * dq_m[0] + f_m[1] * dq_m[1]
        assert p_hand - p_m >= -1e-12
        if not matched:
            assert dx_p == dq_m
        f_s, w_sd, v_s, x_sd = wave_slave(b, u_line[0], x_sd, x_sd, q_s, dq_s, kp, kd, 0.0, dt)
        p_s = f_s[0] * w_sd[0] + f_s[1] * w_sd[1]
        assert p_s == pytest.approx(
            sum(u * u - v * v for u, v in zip(u_line[0], v_s, strict=True)) / 2, abs=1e-12
        )
        e_m += p_m * dt
        e_s += p_s * dt
        u_line = [*u_line[1:], u_m]
        v_line = [*v_line[1:], v_s]
        q_s = tuple(q + dt * rng.normal() for q in q_s)
        in_flight = sum(u * u for w in u_line for u in w) / 2 * dt
        in_flight += sum(v * v for w in v_line for v in w) / 2 * dt
        assert e_m - e_s == pytest.approx(in_flight, rel=1e-9, abs=1e-12)
        assert e_m - e_s >= -1e-12


def test_pf_without_delay_displays_the_contact_force():
    """With no delay the force pf displays is the contact force, within 10 % in the hold."""
    _, s = _press("pf", delay="constant:0.0")
    assert s["stable"]
    assert s["contact_force_mean_n"] > 0.5
    assert (
        abs(s["display_force_mean_n"] - s["contact_force_mean_n"])
        <= 0.1 * s["contact_force_mean_n"]
    )
    assert s["rfob_error_rms_n"] < 0.05 * s["contact_force_mean_n"]  # the observer is right


@pytest.fixture(scope="module")
def wall():
    return {m: _press(m) for m in ("pf", "wave", "tdpa", "smo-fr")}


def test_press_under_the_paper_delay(wall):
    """N(0.5 s, 25 ms) each way against the wall: pf shows the problem, the passivity
    baselines and smo-fr are stable and stay out of the wall, smo-fr presses with the
    operator's force and displays it better than the best passivity baseline."""
    s = {m: r[1] for m, r in wall.items()}
    assert (not s["pf"]["stable"]) or s["pf"]["force_error_rms_n"] >= 2 * s["smo-fr"][
        "force_error_rms_n"
    ]
    assert s["pf"]["force_error_rms_n"] >= 2 * s["smo-fr"]["force_error_rms_n"]
    for m in ("wave", "tdpa", "smo-fr"):
        assert s[m]["stable"], m
        assert s[m]["penetration_max_m"] < 0.02, m
    fr = s["smo-fr"]
    assert (
        abs(fr["contact_force_mean_n"] - fr["contact_force_target_n"])
        <= 0.2 * fr["contact_force_target_n"]
    )
    best = min(s["wave"]["force_error_rms_n"], s["tdpa"]["force_error_rms_n"])
    assert fr["force_error_rms_n"] <= 0.5 * best


def test_tdpa_observers_never_stay_negative_and_wave_stays_passive(wall):
    log = wall["tdpa"][0].log
    for observer in (log.master.passivity_j, log.slave.passivity_j):
        assert np.nanmin(observer) >= -1e-12
    assert wall["wave"][1]["passivity_min_j"] >= -1e-9  # energy in the channel


@pytest.mark.parametrize("method", ["pf", "wave", "tdpa", "smo-fr"])
def test_force_methods_track_in_free_space(method):
    cfg = resolve(None, [], method=method)
    s = summarize(run(cfg, *load_profiles(PAPER)))
    assert s["stable"]
    # wave without the master's impedance matching rang here: 26 mrad RMS, 14 mrad final
    assert s["delay_aligned_rms_rad"] < 0.005
    assert s["final_error_rad"] < 1e-3


def test_wave_impedance_is_per_joint_so_a_light_joint_is_not_overdamped():
    """SCARA: one wave impedance for both joints (the heavy joint's, 26 times the light
    one's) made the light master joint's rendered damper unstable at 1 kHz (104 N RMS of
    displayed force in free space); per joint it is a wave teleoperator's drag."""
    # the wave master drifts back for longer than the default 6 s hold: 36 s of hold to judge
    cfg = resolve(None, ["reference.hold_s=36"], method="wave", robot="scara")
    s = summarize(run(cfg, *load_profiles(PAPER)))
    assert s["stable"], s["stability"]
    assert s["force_error_rms_n"] < 20.0


def test_smo_fr_presses_the_soft_object_and_on_scara():
    _, soft = _press("smo-fr", env="soft")
    assert soft["stable"]
    assert soft["force_error_rms_n"] < 0.2
    _, scara = _press("smo-fr", robot="scara")
    assert scara["stable"]
    assert scara["penetration_max_m"] < 0.02


@pytest.mark.parametrize(
    ("argv", "needle"),
    [
        (["--environment", "lava"], "invalid choice"),
        (["--environment", "wall", "--set", "environment.stiffness_n_per_m=-5"], "stiffness"),
        (
            [
                "--environment",
                "wall",
                "--set",
                "environment.normal=0,1",
                "--set",
                "environment.offset_m=0.1",
            ],
            "base",
        ),
        (["--environment", "wall", "--set", "environment.normal=0,0"], "normal"),
        (["--reference", "press"], "needs an object"),
    ],
)
def test_bad_environment_is_one_line_exit_2(argv, needle, capsys):
    assert sim_main([*argv, "--quiet"]) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1, lines
    assert lines[0].startswith("teleop-sim: error: ")
    assert needle in lines[0]


def test_force_measures_tell_pressing_from_not_pressing():
    """The wall press under the paper's delay. A method that transmits almost nothing has
    almost no force error: ``force_target_ratio`` says it does not press (wave's damper in
    series). Aligned on the applied command the round trip is charged to every method that
    does not predict; aligned on the displayed feedback's sample, pf renders what it got."""
    runs = {m: _press(m)[1] for m in ("pf", "wave", "tdpa", "smo-fr")}
    for s in runs.values():
        target = s["contact_force_target_n"]
        assert s["force_target_ratio"] == pytest.approx(s["contact_force_mean_n"] / target)
        # the hand's spring (409 N/m) in series with the wall's: 1.76 N of the 2 N asked
        assert s["contact_force_ideal_n"] == pytest.approx(2.0 * 3000 / (3000 + 409), rel=0.01)
        assert s["presses"] is (s["force_ideal_ratio"] >= 0.5)
        assert s["environment_stiffness_n_per_m"] == 3000.0
    assert runs["wave"]["presses"] is False
    assert runs["wave"]["force_error_rms_n"] < runs["tdpa"]["force_error_rms_n"]  # the trap
    assert runs["smo-fr"]["force_target_ratio"] >= 0.8
    pf = runs["pf"]
    assert pf["force_error_fb_rms_n"] < 0.1 * pf["force_error_rms_n"]
    assert runs["smo-fr"]["force_error_rms_n"] < runs["smo-fr"]["force_error_fb_rms_n"]
    # what the operator feels: smo-fr renders a stiff wall, wave a soft one
    assert runs["smo-fr"]["displayed_stiffness_n_per_m"] > 0.5 * 3000.0
    assert runs["wave"]["displayed_stiffness_n_per_m"] < 0.05 * 3000.0
