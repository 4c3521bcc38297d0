"""Closed-loop acceptance of the simulator: the paper's claims, determinism, CLI and logs."""

import json

import numpy as np
import pytest

from common.config import resolve
from common.sim import run
from common.station.build import device_robot, reference_from_config
from common.summary import summarize
from plumbing.files import load_config, load_profiles
from plumbing.logread import iter_records, read_metadata
from tools.compare import main as compare_main
from tools.sim import main as sim_main

PAPER = "gaussian:0.5,0.025"
MISMATCH = [
    "slave.inertia_scale=1.2",
    "master.inertia_scale=1.2",
    "slave.coulomb_nm=0.0002,0.0002",
    "slave.initial_offset_rad=0.05,0.05",
    "reference.hold_s=15",
]


def _summary(method, sets=(), robot="pantograph", delay=PAPER, seed=0):
    cfg = resolve(None, list(sets), method=method, robot=robot, seed=seed)
    m2s, s2m = load_profiles(delay)
    return summarize(run(cfg, m2s, s2m))


@pytest.fixture(scope="module")
def paper_runs():
    return {m: _summary(m) for m in ("smo", "pd", "plike", "cdob")}


def test_smo_bounded_and_ends_at_master_hold(paper_runs):
    smo = paper_runs["smo"]
    assert smo["stable"]
    assert smo["final_error_rad"] < 1e-3
    assert smo["delay_aligned_max_rad"] < 0.01


def test_pd_with_same_gains_unstable_or_much_worse(paper_runs):
    pd, smo = paper_runs["pd"], paper_runs["smo"]
    assert (not pd["stable"]) or pd["delay_aligned_rms_rad"] >= 5 * smo["delay_aligned_rms_rad"]


def test_smo_beats_plike(paper_runs):
    assert paper_runs["smo"]["delay_aligned_rms_rad"] < paper_runs["plike"]["delay_aligned_rms_rad"]
    assert paper_runs["plike"]["stable"]  # its damping condition holds: it is slow, not unstable


def test_cdob_reported(paper_runs):
    cdob = paper_runs["cdob"]
    assert cdob["stable"]
    assert cdob["delay_aligned_rms_rad"] > 0.0


def test_drift_correction_removes_mismatch_offset_and_friction_bias():
    dc = _summary("smo-dc", MISMATCH)
    smo = _summary("smo", MISMATCH)
    assert dc["final_error_rad"] < 1e-4
    # smo's figure on the same case is reported next to it (README); it is worse
    assert smo["final_error_rad"] > dc["final_error_rad"]


def test_same_seed_same_summary_and_bytes(tmp_path):
    args = ["--duration-s", "4", "--quiet"]
    for i in (1, 2):
        assert (
            sim_main(
                [
                    *args,
                    "--summary",
                    str(tmp_path / f"s{i}.json"),
                    "--mcap",
                    str(tmp_path / f"r{i}.mcap"),
                ]
            )
            == 0
        )
    s1, s2 = (json.loads((tmp_path / f"s{i}.json").read_text()) for i in (1, 2))
    for s in (s1, s2):
        s.pop("wall_s")
        s.pop("realtime_factor")
        assert s.pop("hot_path") in ("compiled", "pure", "partly compiled")
    assert s1 == s2
    assert (tmp_path / "r1.mcap").read_bytes() == (tmp_path / "r2.mcap").read_bytes()
    other = _summary("smo", ["reference.draw_s=3", "reference.hold_s=1"], seed=1)
    assert other["delay_aligned_rms_rad"] != s1["delay_aligned_rms_rad"]


def test_mcap_has_station_topics_and_resolved_config(tmp_path):
    path = tmp_path / "run.mcap"
    assert (
        sim_main(
            ["--duration-s", "2", "--quiet", "--mcap", str(path), "--set", "pd.omega_n_rad_s=12"]
        )
        == 0
    )
    records = iter_records(path)
    topics = {}
    for r in records:
        topics[r.topic] = topics.get(r.topic, 0) + 1
    assert records.status.finalized
    for name in (
        "m2s/sent",
        "m2s/delivered",
        "s2m/sent",
        "s2m/delivered",
        "master/state",
        "slave/state",
    ):
        assert topics[f"teleop/default/{name}"] > 0
    assert topics["teleop/default/m2s/sent"] == 2000
    meta = read_metadata(path)
    config = json.loads(meta["config"]["json"])
    assert config["pd"]["omega_n_rad_s"] == 12.0
    assert json.loads(meta["profiles"]["m2s"])["delay"]["mean_s"] == 0.5


def test_summary_keys_and_plots(tmp_path):
    out = tmp_path / "plots"
    assert (
        sim_main(
            [
                "--duration-s",
                "3",
                "--quiet",
                "--summary",
                str(tmp_path / "s.json"),
                "--plots",
                str(out),
                "--robot",
                "scara",
                "--reference",
                "circle",
            ]
        )
        == 0
    )
    s = json.loads((tmp_path / "s.json").read_text())
    for key in (
        "delay_aligned_rms_rad",
        "delay_aligned_max_rad",
        "raw_rms_rad",
        "final_error_rad",
        "path_error_rms_m",
        "prediction_rms_rad",
        "effort_rms_nm",
        "stable",
        "sim_duration_s",
        "wall_s",
    ):
        assert key in s
    assert isinstance(s["stable"], bool)
    assert s["sim_duration_s"] == pytest.approx(3.0)
    assert sorted(p.name for p in out.iterdir()) == [
        "delays.png",
        "errors.png",
        "joints.png",
        "path.png",
    ]


def test_config_file_and_set_reach_parameters(tmp_path):
    f = tmp_path / "c.toml"
    f.write_text(
        "[pd]\nomega_n_rad_s = 9.0\n[pantograph]\na5_m = 0.07\n[slave]\npayload_kg = 0.01\n"
    )
    cfg = load_config(str(f), ["smo.slope_c=30", "slave.coulomb_nm=0.001,0.002"])
    assert cfg.pd.omega_n_rad_s == 9.0
    assert cfg.pantograph.a5_m == 0.07
    assert cfg.slave.payload_kg == 0.01
    assert cfg.smo.slope_c == 30.0
    assert cfg.slave.coulomb_nm == (0.001, 0.002)


@pytest.mark.parametrize(
    "argv",
    [
        ["--method", "nope"],
        ["--robot", "delta"],
        ["--delay", "gaussian:0.5"],
        ["--delay", "gaussian:0.5,-1"],
        ["--delay", "trace:/nonexistent.csv"],
        ["--delay-m2s", "uniform:0.6,0.5"],
        ["--seed", "-3"],
        ["--duration-s", "0"],
        ["--duration-s", "nan"],
        ["--duration-s", "0.0004"],  # shorter than one 1 ms period
        ["--set", "pd.nope=1"],
        ["--set", "pd.zeta=abc"],
        ["--set", "pd.zeta=-1"],
        ["--set", "nosection"],
        ["--config", "/nonexistent.toml"],
        ["--summary", "/nonexistent/dir/s.json"],
        ["--set", "plike.damping_margin=0.5", "--method", "plike"],
    ],
)
def test_bad_input_one_line_exit_2(argv, capsys):
    with pytest.raises(SystemExit) as exc:
        raise SystemExit(
            sim_main(
                [*argv, "--duration-s", "0.5", "--quiet"]
                if "--duration-s" not in argv
                else [*argv, "--quiet"]
            )
        )
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("teleop-sim: error:")
    assert len(err.splitlines()) == 1


def test_bad_toml_is_one_line(tmp_path, capsys):
    f = tmp_path / "bad.toml"
    f.write_text("[pd\nomega = 1")
    assert sim_main(["--config", str(f), "--quiet"]) == 2
    assert len(capsys.readouterr().err.strip().splitlines()) == 1
    f.write_text("[pd]\nomega = 1\n")
    assert sim_main(["--config", str(f), "--quiet"]) == 2
    assert "omega" in capsys.readouterr().err


def test_compare_writes_csv_rows(tmp_path):
    out = tmp_path / "cmp"
    code = compare_main(
        [
            "--out",
            str(out),
            "--robots",
            "scara",
            "--methods",
            "smo,pd",
            "--set",
            "reference.draw_s=2",
            "--set",
            "reference.hold_s=1",
            "--no-plots",
        ]
    )
    assert code == 0
    lines = (out / "compare.csv").read_text().splitlines()
    header = lines[0].split(",")
    assert header[:2] == ["robot", "method"]
    assert "delay_aligned_rms_rad" in header
    assert len(lines) == 3


def test_trace_delay_profile_runs(tmp_path):
    trace = tmp_path / "t.csv"
    t = np.arange(0, 5, 0.1)
    trace.write_text("t_s,delay_s\n" + "".join(f"{a},{0.3 + 0.05 * np.sin(a)}\n" for a in t))
    s = _summary("smo", ["reference.draw_s=3", "reference.hold_s=1"], delay=f"trace:{trace}")
    assert s["stable"]


def test_recorded_delays_replay_the_run_exactly(tmp_path):
    """--delay recorded:LOG replays the per-message delays a run experienced, so the same
    configuration reproduces it bit for bit (on a lossy, reordering profile)."""
    log = tmp_path / "run.mcap"
    args = [
        "--duration-s",
        "3",
        "--quiet",
        "--set",
        "reference.draw_s=2",
        "--set",
        "reference.hold_s=1",
    ]
    lossy = "gaussian:0.3,0.03;loss=bernoulli:0.05"
    assert (
        sim_main(
            [*args, "--delay", lossy, "--mcap", str(log), "--summary", str(tmp_path / "a.json")]
        )
        == 0
    )
    assert (
        sim_main([*args, "--delay", f"recorded:{log}", "--summary", str(tmp_path / "b.json")]) == 0
    )
    a, b = (json.loads((tmp_path / f"{n}.json").read_text()) for n in "ab")
    for key in (
        "delay_aligned_rms_rad",
        "raw_rms_rad",
        "final_error_rad",
        "prediction_rms_rad",
        "effort_rms_nm",
    ):
        assert a[key] == b[key]
    # messages still in flight when the log ends have no recorded delay: replayed as lost
    assert b["m2s_delay"]["lost"] >= a["m2s_delay"]["lost"] > 0


@pytest.mark.parametrize("kind", ["five", "circle", "step"])
def test_short_run_samples_the_start_of_the_same_reference(kind):
    """A run shorter than the reference samples only its start, with the same values."""
    cfg = resolve(None, [], reference=kind)
    robot = device_robot(cfg, "master")
    full = reference_from_config(cfg, robot)
    head = reference_from_config(cfg, robot, max_samples=4000)
    assert len(head.x_m) == 4000 < len(full.x_m)
    for name in ("x_m", "dx_m_s", "q_rad"):
        assert np.array_equal(getattr(head, name), getattr(full, name)[:4000])
    assert head.motion_end_s == full.motion_end_s
