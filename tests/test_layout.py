"""The architecture's rules (docs/architecture.md): what each layer may import, no cycles."""

from __future__ import annotations

import ast
import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("common", "plumbing", "master_station", "slave_station", "netem", "tools")
THIRD_PARTY_IO = ("zenoh", "mcap", "matplotlib", "tqdm", "foxglove", "dask", "distributed")


def _modules() -> dict[str, Path]:
    out = {}
    for pkg in PACKAGES:
        for path in (ROOT / pkg).rglob("*.py"):
            rel = path.relative_to(ROOT).with_suffix("")
            parts = rel.parts[:-1] if rel.name == "__init__" else rel.parts
            out[".".join(parts)] = path
    return out


def _imports(path: Path) -> set[str]:
    """Absolute module names a source imports, at any depth (lazy imports included)."""
    names = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module)
            names |= {f"{node.module}.{a.name}" for a in node.names}
    return names


MODULES = _modules()


def _project_imports(name: str) -> set[str]:
    return {m for m in _imports(MODULES[name]) if m in MODULES and m != name}


@pytest.mark.parametrize("name", sorted(m for m in MODULES if m.startswith("common")))
def test_core_imports_no_shell_and_no_io_library(name):
    imported = _imports(MODULES[name])
    shells = {m for m in imported if m.split(".")[0] in PACKAGES and not m.startswith("common")}
    assert not shells, f"{name} imports {shells}"
    io = {m for m in imported if m.split(".")[0] in THIRD_PARTY_IO}
    assert not io, f"{name} imports {io}"


@pytest.mark.parametrize("name", sorted(m for m in MODULES if m.startswith("plumbing")))
def test_plumbing_imports_no_shell(name):
    shells = {
        m
        for m in _imports(MODULES[name])
        if m.split(".")[0] in ("master_station", "slave_station", "netem", "tools")
    }
    assert not shells, f"{name} imports {shells}"


@pytest.mark.parametrize("station", ["master_station", "slave_station"])
def test_stations_import_no_relay(station):
    for name in MODULES:
        if name.startswith(station):
            relay = {m for m in _imports(MODULES[name]) if m.startswith("netem")}
            assert not relay, f"{name} imports {relay}"


def test_no_import_cycle():
    graph = {name: _project_imports(name) for name in MODULES}
    state: dict[str, int] = {}

    def visit(node: str, path: list[str]) -> None:
        state[node] = 1
        for nxt in graph[node]:
            # a package's __init__ importing its submodules is not a cycle of its submodules
            if state.get(nxt) == 1 and not node.startswith(nxt + "."):
                raise AssertionError("import cycle: " + " -> ".join([*path, nxt]))
            if nxt not in state:
                visit(nxt, [*path, nxt])
        state[node] = 2

    for name in sorted(graph):
        if name not in state:
            visit(name, [name])


_LOADED = """
import json, sys, runpy
sys.argv = [sys.argv[1], *sys.argv[2:]]
try:
    runpy.run_module(sys.argv[0], run_name="__main__")
except SystemExit:
    pass
print(json.dumps(sorted(sys.modules)), file=sys.__stdout__)
"""


def _loaded(module: str, *args: str) -> set[str]:
    proc = subprocess.run(
        [sys.executable, "-c", _LOADED, module, *args],
        capture_output=True,
        text=True,
        cwd=ROOT,
        timeout=120,
    )
    return set(json.loads(proc.stdout.strip().splitlines()[-1]))


def test_simulator_loads_no_zenoh_mcap_or_matplotlib(tmp_path):
    loaded = _loaded("tools.sim", "--duration-s", "0.05", "--quiet")
    heavy = {m for m in loaded if m.split(".")[0] in ("zenoh", "mcap", "matplotlib")}
    assert not heavy, heavy
    assert "common.sim" in loaded  # it did run


@pytest.mark.parametrize("station", ["master_station.station", "slave_station.station"])
def test_stations_load_no_relay_module(station):
    loaded = _loaded(station, "--record", "/nonexistent/x.mcap", "--connect", "nonsense")
    assert not {m for m in loaded if m.split(".")[0] == "netem"}
    assert "plumbing.station" in loaded


# Where a method's name may be written: its registry record, and the implementation that
# still dispatches the built-in methods by name.
METHOD_NAME_HOMES = ("common/control/methods.py", "common/control/controllers.py")


def _method_name_literals() -> list[str]:
    from common.control.methods import method_names  # noqa: PLC0415

    names = set(method_names())
    sources = [p for pkg in (*PACKAGES, "benchmarks") for p in (ROOT / pkg).rglob("*.py")]
    found = []
    for path in sources:
        rel = path.relative_to(ROOT).as_posix()
        if rel in METHOD_NAME_HOMES:
            continue
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Constant) and node.value in names:
                found.append(f"{rel}:{node.lineno}: {node.value!r}")
    return found


def test_no_method_name_outside_the_registry_and_the_controllers():
    # a property of a method (reflects force, its passivity figure, needs the slave's
    # model) is a field of its registry record, read where it is needed
    assert _method_name_literals() == []
