"""Figures: every function writes non-empty PNG files, also for diverged and odd runs."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from common.config import resolve
from common.sim import SimResult, run
from common.summary import summarize
from plumbing.files import load_profiles
from tools.plots import plot_compare, plot_paths_grid, plot_run, run_title

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
SHORT = ["reference.draw_s=1", "reference.hold_s=0.5"]


def _run(method: str, overrides: list[str], spec: str = "gaussian:0.5,0.025") -> SimResult:
    cfg = resolve(None, overrides, method=method)
    m2s, s2m = load_profiles(spec)
    return run(cfg, m2s, s2m)


@pytest.fixture(scope="module")
def smo_run() -> SimResult:
    return _run("smo", SHORT)


@pytest.fixture(scope="module")
def diverged_pd_run() -> SimResult:
    result = _run("pd", ["reference.draw_s=4", "reference.hold_s=1"])
    assert result.log.diverged, "pd with draw_s=4 is expected to diverge"
    return result


def _assert_pngs(paths: list[Path]) -> None:
    assert paths
    for path in paths:
        assert path.is_file(), path
        data = path.read_bytes()
        assert len(data) > 1000, path
        assert data[:8] == PNG_SIGNATURE, path


def _row(result: SimResult) -> dict[str, object]:
    return {
        "robot": result.config.run.robot,
        "method": result.config.run.method,
        **summarize(result),
    }


def test_plot_run_writes_five_pngs(smo_run: SimResult, tmp_path: Path) -> None:
    paths = plot_run(smo_run, tmp_path / "out", prefix="smo_")
    assert [p.name for p in paths] == [
        "smo_path.png",
        "smo_joints.png",
        "smo_errors.png",
        "smo_delays.png",
        "smo_playout.png",
    ]
    _assert_pngs(paths)


def test_plot_run_diverged(diverged_pd_run: SimResult, tmp_path: Path) -> None:
    _assert_pngs(plot_run(diverged_pd_run, tmp_path))
    assert "diverged" in run_title(diverged_pd_run)


def test_plot_run_without_applied_commands(smo_run: SimResult, tmp_path: Path) -> None:
    # Slave never applied a command, every message lost, NaN tail.
    log = smo_run.log
    q_s = log.slave.q_rad.copy()
    q_s[len(q_s) // 2 :] = np.nan
    slave = log.slave._replace(cmd_seq=np.full_like(log.slave.cmd_seq, -1), q_rad=q_s)
    odd = smo_run._replace(
        log=log._replace(slave=slave, m2s_delay_ns=np.full_like(log.m2s_delay_ns, -1))
    )
    _assert_pngs(plot_run(odd, tmp_path))


def test_plot_run_title_names_robot_method_profile(smo_run: SimResult) -> None:
    title = run_title(smo_run)
    assert smo_run.config.run.robot in title
    assert "smo" in title
    assert "gaussian" in title


def test_plot_compare(smo_run: SimResult, diverged_pd_run: SimResult, tmp_path: Path) -> None:
    rows = [_row(smo_run), _row(diverged_pd_run)]
    assert rows[1]["stable"] is False
    rows.append({**rows[0], "robot": "other", "delay_aligned_rms_rad": math.nan})
    rows.append({**rows[0], "robot": "other", "method": "plike", "stable": "False"})
    paths = plot_compare(rows, tmp_path)
    assert [p.name for p in paths] == ["compare.png"]
    _assert_pngs(paths)


def test_plot_compare_without_finite_values(tmp_path: Path) -> None:
    rows = [{"robot": "r", "method": "pd", "delay_aligned_rms_rad": math.inf, "stable": False}]
    _assert_pngs(plot_compare(rows, tmp_path))


def test_plot_paths_grid(smo_run: SimResult, diverged_pd_run: SimResult, tmp_path: Path) -> None:
    paths = plot_paths_grid([smo_run, diverged_pd_run, smo_run, smo_run], tmp_path)
    assert [p.name for p in paths] == ["compare_paths.png"]
    _assert_pngs(paths)
    _assert_pngs(plot_paths_grid([smo_run], tmp_path, name="one.png"))


def test_plot_paths_grid_rejects_empty(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="at least one"):
        plot_paths_grid([], tmp_path)
