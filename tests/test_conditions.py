"""Realistic conditions: the [sensors] model, named conditions and their precedence."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from mcap.reader import make_reader

from common.config import resolve
from common.metrics import grows
from common.model.devices import (
    IDEAL_SENSORS,
    SensorParams,
    SimulatedDevice,
    encoder_angle,
    velocity_gain,
)
from common.sim import run
from common.station.build import device_robot, sensor_noise, sensor_params
from common.summary import summarize
from plumbing.files import load_condition, load_config, load_profiles
from tools.sim import main as sim_main

STEP = 2.0 * math.pi / 10752


def _slave(sensors: SensorParams = IDEAL_SENSORS, noise=None) -> SimulatedDevice:
    config = resolve()
    return SimulatedDevice(
        device_robot(config, "slave"), config.run.dt_s, (0.7, 2.3), sensors=sensors, noise=noise
    )


def test_realistic_condition_values_and_name():
    config = load_config(None, condition="realistic")
    s = config.sensors
    assert config.run.condition == "realistic"
    assert 0 < s.encoder_cpr <= 16384
    assert 0 < s.velocity_cutoff_hz <= 200
    assert s.compute_delay_periods >= 1
    assert s.force_noise_std_n > 0
    assert load_config(None).run.condition == "ideal"
    # the geared SCARA's joints read finer than the direct-drive pantograph's
    assert s.step_rad("pantograph") == pytest.approx(STEP)
    assert s.step_rad("scara") < s.step_rad("pantograph") / 10
    only_scara = load_config(None, ["sensors.scara_encoder_cpr=204800"]).sensors
    assert only_scara.noisy("scara")
    assert not only_scara.noisy("pantograph")
    assert sensor_params(load_config(None, condition="realistic", robot="scara")).step_rad == (
        s.step_rad("scara")
    )
    mismatch = load_config(None, condition="mismatch")
    assert abs(mismatch.slave.inertia_scale - mismatch.nominal.inertia_scale) >= 0.1


def test_precedence_condition_then_config_then_set(tmp_path):
    f = tmp_path / "c.toml"
    f.write_text("[sensors]\nencoder_cpr = 4096\nvelocity_cutoff_hz = 150.0\n")
    config = load_config(str(f), ["sensors.velocity_cutoff_hz=80"], condition="realistic")
    assert config.sensors.encoder_cpr == 4096  # the file over the condition
    assert config.sensors.velocity_cutoff_hz == 80.0  # --set over the file
    assert config.sensors.compute_delay_periods == 1  # the condition where nothing else says
    assert config.run.condition == "realistic"


def test_condition_file_is_named_by_its_stem(tmp_path):
    f = tmp_path / "bench.toml"
    f.write_text("[sensors]\nencoder_cpr = 2048\n")
    assert load_condition(str(f))[0] == "bench"
    assert load_config(None, condition=str(f)).sensors.encoder_cpr == 2048


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--condition", "nosuch"], "unknown condition 'nosuch'"),
        (["--condition", "/nonexistent/x.toml"], "not found"),
        (["--set", "sensors.encoder_cpr=-1"], "sensors.encoder_cpr must be >= 0"),
        (["--set", "sensors.velocity_cutoff_hz=-5"], "sensors.velocity_cutoff_hz must be >= 0"),
        (["--set", "sensors.velocity_cutoff_hz=600"], "below half the loop rate"),
        (["--set", "sensors.compute_delay_periods=-1"], "compute_delay_periods"),
        (["--set", "sensors.encoder_cpr=many"], "bad value for sensors.encoder_cpr"),
        (["--set", "sensors.scara_encoder_cpr=8"], "sensors.scara_encoder_cpr must be 0 or >= 16"),
    ],
)
def test_bad_condition_input_is_one_line(argv, message, capsys):
    assert sim_main([*argv, "--quiet"]) == 2
    err = capsys.readouterr().err.strip()
    assert message in err
    assert len(err.splitlines()) == 1


def test_encoder_reading_is_quantized_and_the_truth_stays_exact():
    dev = _slave(SensorParams(STEP, 0.0, 0.0, 0))
    for _ in range(300):
        dev.apply((0.002, -0.001))
        r = dev.read()
        for measured, true in zip(r.q_rad, (dev.q0, dev.q1), strict=True):
            assert abs(measured / STEP - round(measured / STEP)) < 1e-6
            assert abs(measured - true) <= 0.5 * STEP + 1e-12
    assert encoder_angle(0.1234, 0.0) == 0.1234


def test_filtered_velocity_follows_the_encoder_with_the_filters_lag():
    dt = 1e-3
    gain = velocity_gain(100.0, dt)
    assert gain == pytest.approx(1.0 - math.exp(-2.0 * math.pi * 100.0 * dt))
    exact, filtered = _slave(), _slave(SensorParams(0.0, gain, 0.0, 0))
    torque = (0.001, 0.0)
    # the filter's lag and the backward difference's half period
    lag_s = 1.0 / (2.0 * math.pi * 100.0) + 0.5 * dt
    errors = []
    for _ in range(400):
        exact.apply(torque)
        filtered.apply(torque)
        errors.append(filtered.read().dq_rad_s[0] - exact.read().dq_rad_s[0])
    # the two devices move alike (the sensors change only what is read), and under a
    # steady acceleration the estimate trails the true velocity by about lag * accel
    assert filtered.q0 == exact.q0
    accel = (exact.dq0 - 0.0) / (400 * dt)
    tail = np.mean(errors[-200:])
    assert tail < 0.0
    assert abs(tail) == pytest.approx(lag_s * accel, rel=0.5)


def test_compute_delay_applies_each_torque_periods_later():
    late = _slave(SensorParams(0.0, 0.0, 0.0, 2))
    now = _slave()
    torques = [(0.01 * math.sin(0.05 * k), 0.005) for k in range(200)]
    for k, tau in enumerate(torques):
        late.apply(tau)
        now.apply(torques[k - 2] if k >= 2 else (0.0, 0.0))
    assert (late.q0, late.q1, late.dq0) == (now.q0, now.q1, now.dq0)


def test_force_noise_is_seeded_and_leaves_the_truth_alone():
    def readings(seed: int) -> np.ndarray:
        config = resolve(None, ["sensors.force_noise_std_n=0.05"], seed=seed)
        dev = _slave(sensor_params(config), sensor_noise(config, "slave"))
        out = []
        for _ in range(2000):
            dev.apply((0.0, 0.0))
            r = dev.read()
            assert r.f_ext_n == (0.0, 0.0)  # nothing touches it: the true force is zero
            out.append(r.f_sensor_n)
        return np.asarray(out)

    a, b = readings(3), readings(3)
    assert np.array_equal(a, b)
    assert np.std(a) == pytest.approx(0.05, rel=0.1)
    assert not np.array_equal(a, readings(4))
    assert sensor_noise(resolve(), "slave") is None  # no noise: no stream


def test_grows_under_noisy_sensors():
    level = {"error_rad": [1e-3, 1.02e-3, 1.03e-3], "speed_rad_s": [0.5, 0.5, 0.5],
             "end_error_rad": 1e-3, "end_speed_rad_s": 0.5}  # fmt: skip
    assert grows(level)  # exact sensors: a motion that persists is a sustained oscillation
    assert not grows(level, noisy=True)  # noisy: the level the sensors drive
    rising = {**level, "speed_rad_s": [0.2, 0.4, 0.8], "end_speed_rad_s": 0.8}
    assert grows(rising, noisy=True)
    flicker = {**level, "span_rad": [STEP, STEP, 2 * STEP]}
    assert not grows(flicker, STEP)  # within two counts: at rest as far as the encoder sees
    assert grows({**flicker, "span_rad": [STEP, STEP, 3 * STEP]}, STEP)


def test_realistic_run_names_its_condition_in_summary_and_log(tmp_path):
    summary, log = tmp_path / "s.json", tmp_path / "run.mcap"
    argv = ["--condition", "realistic", "--method", "smo-fr", "--duration-s", "3"]
    assert sim_main([*argv, "--summary", str(summary), "--mcap", str(log), "--quiet"]) == 0
    s = json.loads(summary.read_text())
    assert s["condition"] == "realistic"
    with log.open("rb") as f:
        meta = {m.name: m.metadata for m in make_reader(f).iter_metadata()}
    recorded = json.loads(meta["config"]["json"])
    assert recorded["run"]["condition"] == "realistic"
    assert recorded["sensors"]["encoder_cpr"] == 10752


@pytest.mark.parametrize("station", ["master_station.station", "slave_station.station"])
def test_stations_take_a_condition(station):
    import importlib  # noqa: PLC0415

    from plumbing.station import config_of  # noqa: PLC0415

    args = importlib.import_module(station).build_parser().parse_args(["--condition", "realistic"])
    config = config_of(args)
    assert config.run.condition == "realistic"
    assert config.sensors.encoder_cpr == 10752


def _realistic(method: str, *sets: str) -> dict:
    config = load_config(None, list(sets), condition="realistic", method=method)
    m2s, s2m = load_profiles("gaussian:0.5,0.025")
    return summarize(run(config, m2s, s2m))


@pytest.mark.parametrize("method", ["smo", "cdob", "smo-fr"])
def test_the_predictors_stay_on_the_prediction_under_realistic_sensors(method):
    """The paper's case under quantized encoders, filtered velocities and a period of
    latency: every predictor stable, settled and within a count or so of the delayed master
    (smo and cdob through the slave's follower PD, smo-fr with the observers tuned to the
    sensors), not merely inside a bound."""
    s = _realistic(method)
    assert s["condition"] == "realistic"
    assert s["stable"]
    assert s["settled"]
    assert s["delay_aligned_rms_rad"] < 1e-3
    assert s["delay_aligned_max_rad"] < 4 * STEP


def test_the_papers_torque_only_slave_drifts_under_realistic_sensors():
    """Without the follower (smo-paper) the commands the playout skips and repeats leave
    the slave's velocity to random-walk against the model: tens of mrad off, not settled.
    What the follower is for; with it the same run stays within a count (above)."""
    s = _realistic("smo-paper")
    assert s["delay_aligned_rms_rad"] > 5e-3
    assert not s["settled"]
