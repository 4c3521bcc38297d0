"""The compiled hot path (setup.py, common.accel, tools/pxdgen.py): same results as the
sources, declarations that follow the sources, safe fallback.

These tests need the Cython build (``pip install -e .`` with a C compiler); on a pure Python
install they are skipped with the reason.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from common import accel

ROOT = Path(__file__).resolve().parents[1]
compiled = pytest.mark.skipif(
    accel.build_mode() != "compiled",
    reason=f"hot modules not compiled ({accel.build_mode()}): pip install -e . with a C compiler",
)


def _sim(
    tmp: Path, name: str, args: list[str], env: dict[str, str], cwd: Path = ROOT
) -> tuple[dict, bytes]:
    summary, log = tmp / f"{name}.json", tmp / f"{name}.mcap"
    proc = subprocess.run(
        [sys.executable, "-m", "tools.sim", *args, "--summary", str(summary), "--mcap", str(log)],
        capture_output=True,
        text=True,
        env=env,
        cwd=cwd,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stderr
    out = json.loads(summary.read_text())
    for wall_clock_key in ("wall_s", "realtime_factor"):
        out.pop(wall_clock_key)
    return out, log.read_bytes()


def _mode(env: dict[str, str], cwd: Path = ROOT) -> dict[str, bool]:
    code = "import json; from common import accel; print(json.dumps(accel.compiled_modules()))"
    proc = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, env=env, cwd=cwd
    )
    assert proc.returncode == 0, proc.stderr
    return json.loads(proc.stdout)


@compiled
@pytest.mark.parametrize(
    "args",
    [
        ["--robot", "pantograph", "--method", "smo-dc", "--duration-s", "3"],
        ["--robot", "scara", "--method", "cdob", "--delay", "ar1:0.2,0.02,0.1", "--seed", "3"],
        ["--method", "smo", "--delay", "scenario:SCENARIO", "--duration-s", "2.5"],
    ],
    ids=["pantograph-smo-dc", "scara-cdob-ar1", "pantograph-smo-scenario"],
)
def test_compiled_and_pure_runs_are_identical(tmp_path, args):
    env = {k: v for k, v in os.environ.items() if k != accel.PURE_ENV}
    scenario = tmp_path / "scenario.toml"
    scenario.write_text(
        "[[phase]]\nat_s = 0\ndelay = 'ar1:0.2,0.02,0.1;ordering=fifo'\n"
        "[[phase]]\nat_s = 1\ndirection = 'm2s'\ndelay = 'gaussian:0.1,0.03;loss=gilbert:0.1,0.3'\n"
        "[[phase]]\nat_s = 1.5\ndelay = 'uniform:0.05,0.15;duplicate=0.1'\n"
    )
    args = [a.replace("SCENARIO", str(scenario)) for a in args]
    if "--duration-s" not in args:
        args = [*args, "--duration-s", "3"]
    assert all(_mode(env).values())
    assert not any(_mode({**env, accel.PURE_ENV: "1"}).values())
    fast, fast_log = _sim(tmp_path, "compiled", args, env)
    pure, pure_log = _sim(tmp_path, "pure", args, {**env, accel.PURE_ENV: "1"})
    assert (fast.pop("hot_path"), pure.pop("hot_path")) == ("compiled", "pure")
    assert fast == pure
    assert fast_log == pure_log  # byte for byte, resolved configuration included


@compiled
@pytest.mark.parametrize("edited_file", ["control/dob.py", "model/robots.pxd"])
def test_extension_built_from_another_source_is_not_used(tmp_path, edited_file):
    """After an edit (or a git pull) the sources run, with a warning, until rebuilt.

    The compiled modules call each other through their .pxd types, so one stale module
    (its .py or its .pxd edited) sends all of them back to their sources.
    """
    pkg = tmp_path / "common"
    shutil.copytree(ROOT / "common", pkg, ignore=shutil.ignore_patterns("__pycache__"))
    edited = pkg / edited_file
    edited.write_text(edited.read_text() + "\n# EDITED_AFTER_BUILD\n")
    module = "common." + edited_file.split(".")[0].replace("/", ".")
    env = {k: v for k, v in os.environ.items() if k != accel.PURE_ENV}
    env["PYTHONPATH"] = str(tmp_path)
    code = (
        "import json, warnings\n"
        "warnings.simplefilter('always')\n"
        "import common.sim\n"
        "from common import accel\n"
        "print(json.dumps([common.sim.__file__, accel.compiled_modules(),"
        " accel.stale_extensions()]))\n"
    )
    proc = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, env=env, cwd=tmp_path
    )
    assert proc.returncode == 0, proc.stderr
    sim_file, modes, stale = json.loads(proc.stdout)
    assert sim_file == str(pkg / "sim.py")
    assert set(modes) == set(accel.COMPILED_MODULES)
    assert not any(modes.values())
    assert stale == [module]
    assert f"{module}: not compiled from the current source" in proc.stderr
    # a run from the sources still works
    summary, _ = _sim(tmp_path, "stale", ["--duration-s", "0.5"], env, cwd=tmp_path)
    assert summary["hot_path"] == "pure"
    # without the build's record nothing compiled is trusted
    (pkg / accel.BUILT_SOURCES_FILE).unlink()
    edited.write_text(edited.read_text().replace("\n# EDITED_AFTER_BUILD\n", ""))
    proc = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, env=env, cwd=tmp_path
    )
    assert proc.returncode == 0, proc.stderr
    assert not any(json.loads(proc.stdout)[1].values())


@compiled
def test_missing_extension_sends_all_to_their_sources(tmp_path):
    """One extension missing (its build failed): the others cannot be used without it."""
    pkg = tmp_path / "common"
    shutil.copytree(ROOT / "common", pkg, ignore=shutil.ignore_patterns("__pycache__"))
    for ext in pkg.glob("model/robots.*.so"):
        ext.unlink()
    env = {k: v for k, v in os.environ.items() if k != accel.PURE_ENV}
    env["PYTHONPATH"] = str(tmp_path)
    assert not any(_mode(env, tmp_path).values())


def test_declarations_follow_the_sources():
    """The .pxd files are derived from the sources: regenerating them changes nothing."""
    proc = subprocess.run(
        [sys.executable, "-m", "tools.pxdgen", "--check"], capture_output=True, text=True, cwd=ROOT
    )
    if accel.build_mode() == "compiled":
        assert proc.returncode == 0, proc.stdout
    from tools.pxdgen import generate, project_sources

    texts = generate(project_sources(str(ROOT), accel.COMPILED_MODULES), str(ROOT))
    slave = texts["common.station.slave"]
    # records: read-only C fields typed from the annotations
    assert "cdef class SlaveCoreState:" in slave
    assert "    cdef readonly DobState dob" in slave
    assert "    cdef readonly tuple tau_prev" in slave
    assert "    cdef readonly bint holding" in slave
    assert "    cdef readonly object k" in slave  # Int stays a Python int
    # ccall functions: cpdef, compiled classes typed, cimported across modules
    assert "from common.messages cimport Command, Feedback, PlayoutState, SlaveState" in slave
    assert "cpdef tuple slave_period(SlaveParams params, SlaveCoreState state," in slave
    robots = texts["common.model.robots"]
    assert "cpdef (double, double) position_floats(self, double q1, double q2)" in robots
    assert "    cdef double[::1] _q_view" in robots  # C-only types stay private


def test_generator_refuses_ambiguous_annotations(tmp_path):
    from tools.pxdgen import generate

    src = tmp_path / "m.py"
    src.write_text("import cython\n\n@cython.ccall\ndef f(x: int) -> float:\n    return 1.0\n")
    with pytest.raises(SyntaxError, match="Int, not int"):
        generate({"m": str(src)})
