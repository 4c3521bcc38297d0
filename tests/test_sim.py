"""Closed-loop acceptance of the simulator: the paper's claims, determinism, CLI and logs."""

import csv
import json
import statistics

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
    """The README's model-mismatch figures. On the paper's torque-only slave smo-dc's drift
    correction ends within 0.5 mrad of the held master (Coulomb friction leaves a dither of
    a few 0.1 mrad) and smo farther; the slave's follower PD on the prediction (the default)
    removes the offset for both, without the dither."""
    paper = ["pd.follow_omega_n_rad_s=0"]
    dc_paper = _summary("smo-dc", MISMATCH + paper)
    smo_paper = _summary("smo", MISMATCH + paper)
    assert dc_paper["final_error_rad"] < 0.5e-3
    assert dc_paper["delay_aligned_rms_rad"] < 10e-3
    assert smo_paper["final_error_rad"] > dc_paper["final_error_rad"]
    for method, on_paper in (("smo-dc", dc_paper), ("smo", smo_paper)):
        followed = _summary(method, MISMATCH)
        assert followed["stable"]
        assert followed["final_error_rad"] < 1e-6
        assert followed["delay_aligned_rms_rad"] < on_paper["delay_aligned_rms_rad"]


def test_paper_case_playout_waits_about_three_sigma_and_cdob_is_fair(paper_runs):
    """N(0.5 s, 25 ms): the playout adds at most 3 sigma each way; the CDOB with its exact
    residual tracks at least as well as 1.5 times the SMO."""
    smo = paper_runs["smo"]
    for d in ("m2s", "s2m"):
        assert 0.05 < smo["added_delay_s"][d] <= 0.075
        assert smo["playout"][d]["late_fraction"] < 0.01
        assert smo["playout"][d]["reanchors"] == 0
    assert paper_runs["cdob"]["delay_aligned_rms_rad"] <= 1.5 * smo["delay_aligned_rms_rad"]
    assert smo["delay_aligned_rms_rad"] < 0.5e-3  # the paper's case, 0.46 mrad


def test_a_delay_step_up_reanchors_once_and_smo_dc_recovers():
    """0.2 s -> 1.0 s both ways 4 s into "number 5", in the middle of the motion: one hold
    and one re-anchor per direction, nothing skipped after the start; smo-dc back on the
    master within a round trip, the paper's smo without a lasting offset."""
    dc = _summary("smo-dc", delay="step:0.2,1.0,4", seed=3)
    smo = _summary("smo", delay="step:0.2,1.0,4", seed=3)
    for d in ("m2s", "s2m"):
        assert dc["playout"][d]["reanchors"] == 1
        assert 0.8 <= dc["playout"][d]["hold_s"] < 0.9
    assert dc["stable"]
    assert smo["stable"]
    assert dc["delay_aligned_rms_rad"] < 10e-3
    assert dc["final_error_rad"] < 1e-3
    assert smo["final_error_rad"] < 5e-3


def test_a_delay_step_down_is_absorbed_smoothly():
    """1.0 s -> 0.2 s: no hold, no re-anchor; the playout delay descends at the stretch
    rate, and every method stays on the master."""
    runs = {m: _summary(m, delay="step:1.0,0.2,6", seed=3) for m in ("smo", "smo-dc", "cdob")}
    for r in runs.values():
        assert r["stable"]
        for d in ("m2s", "s2m"):
            assert r["playout"][d]["reanchors"] == 0
            assert r["playout"][d]["repeated"] < 50  # the stream's end only
    assert runs["smo-dc"]["delay_aligned_rms_rad"] < 10e-3
    assert runs["smo-dc"]["final_error_rad"] < 1e-3


def test_heavy_jitter_is_played_out_not_skipped():
    """N(0.8 s, 0.1 s): about 0.3 % late, no re-anchor, the paper's accuracy."""
    smo = _summary("smo", delay="gaussian:0.8,0.1", seed=3)
    assert smo["stable"]
    assert smo["delay_aligned_rms_rad"] < 1e-3
    for d in ("m2s", "s2m"):
        assert smo["playout"][d]["late_fraction"] < 0.01
        assert smo["playout"][d]["reanchors"] == 0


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
        "hold_s",
        "final_aligned_error_rad",
        "stable",
        "sim_duration_s",
        "wall_s",
        "added_delay_s",
        "playout",
    ):
        assert key in s
    assert isinstance(s["stable"], bool)
    assert s["sim_duration_s"] == pytest.approx(3.0)
    assert set(s["added_delay_s"]) == {"m2s", "s2m"}
    for d in ("m2s", "s2m"):
        assert {
            "late_fraction",
            "skipped",
            "repeated",
            "interpolated",
            "reanchors",
            "hold_s",
        } <= set(s["playout"][d])
    assert sorted(p.name for p in out.iterdir()) == [
        "delays.png",
        "errors.png",
        "joints.png",
        "path.png",
        "playout.png",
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


def test_compare_over_seeds_on_dask_gives_medians_and_ranges(tmp_path):
    """--seeds on a local Dask cluster: one CSV row per run, equal to the single run of its
    seed; the table has each pair's median and range over the seeds."""
    out = tmp_path / "cmp"
    argv = ["--out", str(out), "--robots", "pantograph", "--methods", "smo,smith"]
    argv += ["--seeds", "0,1", "--workers", "2", "--no-plots"]
    argv += ["--set", "reference.draw_s=2", "--set", "reference.hold_s=1"]
    assert compare_main(argv) == 0
    with (out / "compare.csv").open() as f:
        rows = list(csv.DictReader(f))
    assert [(r["method"], r["seed"]) for r in rows] == [
        ("smo", "0"), ("smo", "1"), ("smith", "0"), ("smith", "1")
    ]  # fmt: skip
    sets = ["reference.draw_s=2", "reference.hold_s=1"]
    for r in rows:
        single = _summary(r["method"], sets, seed=int(r["seed"]))
        assert float(r["delay_aligned_rms_rad"]) == single["delay_aligned_rms_rad"]
    table = (out / "compare.md").read_text().splitlines()
    assert len(table) == 4  # header, rule, one line per method
    smo = [float(r["delay_aligned_rms_rad"]) for r in rows if r["method"] == "smo"]
    lo, hi = min(smo), max(smo)
    assert f"{statistics.median(smo):.3g} [{lo:.3g}, {hi:.3g}]" in table[2]
    stable = sum(r["stable"] == "True" for r in rows if r["method"] == "smo")
    assert f"| {stable}/2 |" in table[2]


def test_compare_bad_seeds_is_one_line_exit_2(tmp_path, capsys):
    assert compare_main(["--out", str(tmp_path), "--seeds", "0,x"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1
    assert "--seeds" in err[0]
