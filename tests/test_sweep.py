"""``teleop-sweep``: rows equal single runs, on a local cluster and on a Dask CLI cluster."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest
from test_stations import free_port

from common.config import resolve
from plumbing.files import load_profiles
from tools.sim import summary_of
from tools.sweep import flatten, main, read_rows

ROOT = Path(__file__).resolve().parents[1]
RUN_KEYS = {"wall_s", "realtime_factor"}  # how fast this run went, not what the case is
ARGS = [
    "--methods", "smo,smo-dc,plike",
    "--delays", "gaussian:0.5,0.025", "step:0.2,1.0,1",
    "--seeds", "0,1",
    "--duration-s", "2",
    "--set", "plike.damping_margin=0.5",  # plike's damping condition fails: error rows
    "--quiet",
]  # fmt: skip


def _case(row):
    return {k: v for k, v in row.items() if k not in RUN_KEYS}


@pytest.fixture(scope="module")
def local_rows(tmp_path_factory):
    out = tmp_path_factory.mktemp("sweep")
    assert main([*ARGS, "--workers", "2", "--out", str(out)]) == 0
    assert sorted(p.name for p in out.iterdir()) == ["map.png", "sweep.csv", "sweep.md"]
    return read_rows(out / "sweep.csv")


def test_rows_are_the_cases_in_order_and_equal_single_runs(local_rows):
    cases = [
        (m, d, s)
        for m in ("smo", "smo-dc", "plike")
        for d in ("gaussian:0.5,0.025", "step:0.2,1.0,1")
        for s in (0, 1)
    ]
    assert [(r["method"], r["delay"], r["seed"]) for r in local_rows] == cases
    for row in local_rows:
        assert row["robot"] == "pantograph"
        if row["method"] == "plike":
            assert "damping condition" in row["error"]
            continue
        assert row["error"] == ""
        config = resolve(
            None, ["plike.damping_margin=0.5"], method=row["method"], seed=row["seed"],
            duration_s=2.0, robot="pantograph",
        )  # fmt: skip
        single = dict(flatten(summary_of(config, *load_profiles(row["delay"]))))
        got = {k: v for k, v in _case(row).items() if k in single}
        assert got == _case(single)  # every summary key, at full precision
        assert set(single) <= set(row)


@pytest.mark.slow
def test_a_dask_cli_cluster_gives_identical_rows(local_rows, tmp_path):
    dask = Path(sys.executable).with_name("dask")
    exe = str(dask) if dask.exists() else shutil.which("dask")
    assert exe, "the dask command (distributed) is not installed"
    port = free_port()
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    procs = []
    try:
        procs.append(
            subprocess.Popen(
                [exe, "scheduler", "--host", "127.0.0.1", "--port", str(port), "--no-dashboard"],
                cwd=ROOT,
                env=env,
                stdout=subprocess.DEVNULL,
                stderr=subprocess.DEVNULL,
            )  # fmt: skip
        )
        address = f"tcp://127.0.0.1:{port}"
        procs.append(
            subprocess.Popen(
                [
                    exe,
                    "worker",
                    address,
                    "--nworkers",
                    "2",
                    "--nthreads",
                    "1",
                    "--host",
                    "127.0.0.1",
                    "--no-dashboard",
                ],
                cwd=ROOT,
                env=env,
                stdout=subprocess.DEVNULL,
                stderr=subprocess.DEVNULL,
            )  # fmt: skip
        )
        out = tmp_path / "remote"
        deadline = time.monotonic() + 60
        rc = None
        while time.monotonic() < deadline:  # the cluster takes a few seconds to come up
            rc = main([*ARGS, "--scheduler", address, "--out", str(out)])
            if rc == 0:
                break
            time.sleep(1.0)
        assert rc == 0
        remote = read_rows(out / "sweep.csv")
    finally:
        for p in reversed(procs):
            p.terminate()
        for p in procs:
            try:
                p.wait(timeout=20)
            except subprocess.TimeoutExpired:
                p.kill()
    assert [_case(r) for r in remote] == [_case(r) for r in local_rows]


@pytest.mark.parametrize(
    ("argv", "needle"),
    [
        (["--methods", "smo,magic", "--delays", "constant:0.1"], "unknown method 'magic'"),
        (["--methods", "smo", "--delays", "gaussian:oops"], "bad delay spec"),
        (["--methods", "smo", "--delays", "constant:0.1", "--seeds", "0,x"], "--seeds"),
        (["--methods", "smo", "--delays", "constant:0.1", "--set", "pd.nope=1"], "pd.nope"),
        (
            ["--methods", "smo", "--delays", "constant:0.1", "--scheduler", "tcp://127.0.0.1:1"],
            "cannot reach the Dask scheduler",
        ),
        (["--methods", "smo", "--delays", "constant:0.1", "--grid", "smo.slope_c"], "--grid"),
        (["--methods", "smo", "--delays", "constant:0.1", "--grid", "smo.slope_c="], "--grid"),
        (
            ["--methods", "smo", "--delays", "constant:0.1", "--grid", "smo.slope_c=1,fast"],
            "smo.slope_c",
        ),
        (["--methods", "smo", "--delays", "constant:0.1", "--grid", "smo.nope=1"], "smo.nope"),
    ],
)
def test_bad_input_is_one_line_exit_2_and_no_csv(argv, needle, tmp_path, capsys):
    out = tmp_path / "out"
    out.mkdir()
    (out / "sweep.csv").write_text("an earlier sweep\n")
    assert main([*argv, "--out", str(out), "--quiet"]) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1, lines
    assert lines[0].startswith("teleop-sweep: error: ")
    assert needle in lines[0]
    # nothing written, and the earlier complete sweep is kept
    assert sorted(p.name for p in out.iterdir()) == ["sweep.csv"]
    assert (out / "sweep.csv").read_text() == "an earlier sweep\n"


def test_a_grid_over_a_configuration_value_gives_the_single_runs(tmp_path):
    """``--grid`` sweeps any configuration value: one row per value (after the --set
    overrides), equal to the single run with that value set, and labelled in the tables."""
    out = tmp_path / "grid"
    argv = ["--methods", "smo", "--delays", "constant:0.2", "--duration-s", "2", "--quiet"]
    argv += ["--grid", "nominal.inertia_scale=0.7,1.3", "--set", "smo.slope_c=10"]
    argv += ["--grid", "slave.coulomb_nm=0.001,0.001"]  # a pair: one value
    assert main([*argv, "--workers", "1", "--out", str(out)]) == 0
    rows = read_rows(out / "sweep.csv")
    assert [r["nominal.inertia_scale"] for r in rows] == [0.7, 1.3]
    assert [r["grid"] for r in rows] == [
        "nominal.inertia_scale=0.7 slave.coulomb_nm=0.001,0.001",
        "nominal.inertia_scale=1.3 slave.coulomb_nm=0.001,0.001",
    ]
    for row in rows:
        sets = ["smo.slope_c=10", f"nominal.inertia_scale={row['nominal.inertia_scale']}"]
        sets.append("slave.coulomb_nm=0.001,0.001")
        config = resolve(None, sets, method="smo", duration_s=2.0, robot="pantograph")
        single = dict(flatten(summary_of(config, *load_profiles("constant:0.2"))))
        assert {k: v for k, v in _case(row).items() if k in single} == _case(single)
    assert rows[0]["delay_aligned_rms_rad"] != rows[1]["delay_aligned_rms_rad"]
    table = (out / "sweep.md").read_text()
    assert "| `constant:0.2 nominal.inertia_scale=0.7 slave.coulomb_nm=0.001,0.001` |" in table
