"""The method registry: a master-only method added as a module and one registry line."""

from __future__ import annotations

import json

import pytest
from added_method import PD_SOFT, SoftPd

from common.config import resolve
from common.control import methods
from common.control.methods import method, method_names, shows_force
from common.errors import UserError
from common.station.build import master_params
from plumbing.files import load_profiles
from tools.sim import build_parser, main, summary_of


@pytest.fixture
def pd_soft(monkeypatch):
    """The registry with the added method's line."""
    monkeypatch.setattr(methods, "REGISTRY", (*methods.REGISTRY, PD_SOFT))
    return PD_SOFT.name


def test_registry_names_are_unique_and_described():
    names = method_names()
    assert len(set(names)) == len(names)
    assert all(method(n).description for n in names)
    with pytest.raises(UserError, match="unknown method 'nope'"):
        method("nope")


def test_force_shown_for_objects_and_force_methods_only():
    assert shows_force("wall", "pd")
    assert not shows_force("free", "pd")
    assert all(shows_force("free", n) for n in methods.force_methods())
    assert not shows_force("free", "an-old-log's-method")


def test_an_added_method_is_built_validated_and_run(pd_soft, tmp_path):
    # the configuration, the CLI and the setup know it from its registry line alone
    config = resolve(None, [f"run.method={pd_soft}", "run.duration_s=3"])
    assert config.run.method == pd_soft
    assert pd_soft in build_parser()._option_string_actions["--method"].choices
    params = master_params(config, (0.1, 0.1))
    assert type(params.controller) is SoftPd
    # it runs through the compiled master period and the simulator like a built-in one
    profiles = load_profiles("constant:0.01")  # pd, uncompensated, is stable there
    soft = summary_of(config, *profiles)
    pd = summary_of(resolve(None, ["run.method=pd", "run.duration_s=3"]), *profiles)
    assert soft["method"] == pd_soft
    assert soft["stable"]
    # its own law ran: half the stiffness tracks differently from pd on the same trace
    assert soft["delay_aligned_rms_rad"] != pd["delay_aligned_rms_rad"]
    summary = tmp_path / "s.json"
    argv = ["--method", pd_soft, "--delay", "constant:0.01", "--summary", str(summary)]
    assert main([*argv, "--quiet"]) == 0
    assert json.loads(summary.read_text())["method"] == pd_soft


def test_an_unregistered_method_is_a_one_line_error(capsys):
    with pytest.raises(UserError, match="unknown method 'pd-soft'"):
        resolve(None, ["run.method=pd-soft"])


def _same_run(a: dict, b: dict) -> None:
    """Two summaries of one run under two method names: equal but for the name and clock."""
    skip = {"method", "wall_s", "realtime_factor"}
    assert {k: v for k, v in a.items() if k not in skip} == {
        k: v for k, v in b.items() if k not in skip
    }


@pytest.mark.parametrize(
    ("variant", "base", "key", "fixed", "other"),
    [
        ("smo-k0", "smo", "smo.k_per_inertia", "0", "5"),
        ("smith", "smo-dc", "smo.k_per_inertia", "0", "5"),
        ("smo-paper", "smo", "pd.follow_omega_n_rad_s", "0", "10"),
    ],
)
def test_a_variant_is_its_base_with_its_settings(variant, base, key, fixed, other):
    """smo-k0 and smith are registry lines: smo and smo-dc with the sliding gain at zero,
    smo-paper is smo with the paper's slave (no follower PD), whatever the configuration
    says of it; the run is named after the variant."""
    record = method(variant)
    assert record.runs == base
    assert variant in build_parser()._option_string_actions["--method"].choices
    profiles = load_profiles("gaussian:0.5,0.025")
    sets = ["run.duration_s=8"]
    got = summary_of(resolve(None, [*sets, f"{key}={other}"], method=variant), *profiles)
    want = summary_of(resolve(None, [*sets, f"{key}={fixed}"], method=base), *profiles)
    assert got["method"] == variant
    _same_run(got, want)
    # and the setting changes the base's run (the variant is not its base by accident)
    other = summary_of(resolve(None, sets, method=base), *profiles)
    assert other["delay_aligned_rms_rad"] != got["delay_aligned_rms_rad"]
