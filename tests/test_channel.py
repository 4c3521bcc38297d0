"""Tests for common.channel: seeded, effect sizes against closed forms (docs/channel.md)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from common.channel.models import (
    DEFAULT_PROFILE,
    Ar1Delay,
    BernoulliLoss,
    ChannelProfile,
    ChannelRngs,
    ChannelState,
    ConstantDelay,
    DelayLine,
    GaussianDelay,
    GilbertElliottLoss,
    TraceDelay,
    UniformDelay,
    delay_moments,
    draw_detailed,
    trace_delay_s,
)
from common.channel.spec import (
    describe,
    format_spec,
    parse_trace_csv,
    profile_from_dict,
)
from common.channel.spec import parse_delay_spec as parse_spec_text
from common.channel.spec import parse_profile_argument as parse_text
from common.errors import UserError
from plumbing.files import load_profiles as parse_profile_argument
from plumbing.files import read_profile_file


def parse_delay_spec(text):
    """A SPEC, its trace file (if any) read as the commands read it."""
    return parse_spec_text(text, read_profile_file)


def draw(profile, state, t_in_ns, rngs):
    res = draw_detailed(profile, state, t_in_ns, rngs)
    return res.state, res.release_ns


NS = 1_000_000_000


def run(profile, n, rate_hz, seed=1, direction="m2s", t0_ns=10 * NS):
    """Push n messages at a fixed rate; return per-message tuples of release times."""
    rngs = ChannelRngs.from_seed(seed, direction)
    state = ChannelState()
    period_ns = round(NS / rate_hz)
    out = []
    for k in range(n):
        t_in = t0_ns + k * period_ns
        state, rel = draw(profile, state, t_in, rngs)
        out.append((t_in, rel))
    return out


def first_delays_s(results):
    return np.array([(rel[0] - t) / NS for t, rel in results if rel])


def adjacent_inversions(results):
    rel = np.array([r[0] for _, r in results])
    return float(np.mean(rel[1:] < rel[:-1]))


# ----------------------------------------------------------------------------- delay models


def test_default_is_paper_gaussian():
    assert DEFAULT_PROFILE.delay == GaussianDelay(0.5, 0.025)
    assert DEFAULT_PROFILE.ordering == "independent"
    assert DEFAULT_PROFILE.loss is None
    assert DEFAULT_PROFILE.duplicate_probability == 0.0


def test_gaussian_moments_200k():
    d = first_delays_s(run(parse_delay_spec("gaussian:0.5,0.025"), 200_000, 1000))
    assert abs(d.mean() - 0.5) < 0.0003  # 3 sigma of the mean is 0.17 ms
    assert abs(d.std() / 0.025 - 1.0) < 0.01
    # ~4-sigma tails are present (no netem-style +-4 sigma table truncation inside)
    assert np.percentile(d, 99) == pytest.approx(0.5 + 2.326 * 0.025, abs=0.001)


def test_gaussian_clamped_at_min_delay():
    p = parse_delay_spec("gaussian:0.001,0.01")
    d = first_delays_s(run(p, 20_000, 1000))
    assert d.min() == 0.0
    assert np.mean(d == 0.0) == pytest.approx(0.46, abs=0.02)  # P(N(1ms,10ms) < 0)
    p2 = parse_delay_spec("gaussian:0.5,0.1;min_delay_s=0.45")
    d2 = first_delays_s(run(p2, 20_000, 1000))
    assert d2.min() == pytest.approx(0.45)


def test_constant():
    d = first_delays_s(run(parse_delay_spec("constant:0.05"), 1000, 1000))
    assert np.all(d == 0.05)


def test_uniform_bounds_and_moments():
    d = first_delays_s(run(parse_delay_spec("uniform:0.4567,0.5433"), 100_000, 1000))
    assert d.min() >= 0.4567
    assert d.max() <= 0.5433
    assert d.mean() == pytest.approx(0.5, abs=0.0005)
    assert d.std() == pytest.approx(0.0866 / math.sqrt(12) * 1.0, rel=0.02)


@pytest.mark.parametrize(("rate_hz", "tau_s"), [(1000, 0.05), (100, 1.0)])
def test_ar1_marginal_and_lag1(rate_hz, tau_s):
    n = 200_000
    prof = parse_delay_spec(f"ar1:0.5,0.025,{tau_s}")
    assert prof.delay == Ar1Delay(0.5, 0.025, tau_s)
    d = first_delays_s(run(prof, n, rate_hz))
    a = math.exp(-1.0 / rate_hz / tau_s)
    # effective sample size for the mean / variance of an AR(1) process
    n_eff = n * (1 - a) / (1 + a)
    assert abs(d.mean() - 0.5) < 4 * 0.025 / math.sqrt(n_eff)
    assert abs(d.std() / 0.025 - 1.0) < 4 / math.sqrt(2 * n_eff) + 0.005
    x = d - d.mean()
    rho1 = float(np.dot(x[1:], x[:-1]) / np.dot(x, x))
    assert rho1 == pytest.approx(a, abs=0.005)


def test_ar1_uses_time_since_previous_draw():
    p = parse_delay_spec("ar1:0.5,0.025,0.1")
    rngs = ChannelRngs.from_seed(3, "m2s")
    state, _ = draw(p, ChannelState(), 0, rngs)
    # after 100 tau the process has forgotten the previous value: lag correlation ~ 0
    pairs = []
    t = 0
    for _ in range(5000):
        prev = state.ar1_last_s
        t += 10 * NS
        state, _ = draw(p, state, t, rngs)
        pairs.append((prev, state.ar1_last_s))
    x = np.array(pairs) - 0.5
    assert abs(np.corrcoef(x.T)[0, 1]) < 0.05


def test_ar1_inversions_at_100hz_tau_1s():
    # docs/channel.md: 0.23 % adjacent inversions at 100 Hz, tau = 1 s
    res = run(parse_delay_spec("ar1:0.5,0.025,1.0"), 200_000, 100)
    assert adjacent_inversions(res) == pytest.approx(0.0023, abs=0.0006)


# ----------------------------------------------------------------------------- trace


def write_csv(tmp_path, text, name="trace.csv"):
    path = tmp_path / name
    path.write_text(text)
    return path


def test_trace_hold_loop_and_linear(tmp_path):
    path = write_csv(tmp_path, "t_s,delay_s\n0,0.1\n1,0.2\n2,0.3\n4,0.1\n")
    hold = parse_delay_spec(f"trace:{path}").delay
    assert isinstance(hold, TraceDelay)
    assert hold.interpolation == "hold"
    assert hold.end == "loop"
    assert trace_delay_s(hold, 0.0) == 0.1
    assert trace_delay_s(hold, 0.999) == 0.1
    assert trace_delay_s(hold, 1.0) == 0.2
    assert trace_delay_s(hold, 3.5) == 0.3
    assert trace_delay_s(hold, 4.5) == 0.1  # looped: 4.5 mod 4 = 0.5
    assert trace_delay_s(hold, 5.2) == 0.2
    lin = parse_delay_spec(f"trace:{path},linear,once").delay
    assert trace_delay_s(lin, 0.5) == pytest.approx(0.15)
    assert trace_delay_s(lin, 3.0) == pytest.approx(0.2)
    assert trace_delay_s(lin, 100.0) == pytest.approx(0.1)  # once: hold last
    once = parse_delay_spec(f"trace:{path},once").delay
    assert trace_delay_s(once, 3.9) == 0.3


def test_trace_drives_channel_from_first_message(tmp_path):
    path = write_csv(tmp_path, "t_s,delay_ms\n0,100\n1,200\n2,100\n")
    p = parse_delay_spec(f"trace:{path}")
    rngs = ChannelRngs.from_seed(0, "s2m")
    state = ChannelState()
    got = []
    for t_s in (0.0, 0.5, 1.0, 1.5, 2.0, 3.2):
        t_in = 7 * NS + round(t_s * NS)
        state, rel = draw(p, state, t_in, rngs)
        got.append((rel[0] - t_in) / NS)
    assert got == pytest.approx([0.1, 0.1, 0.2, 0.2, 0.1, 0.2])


def test_trace_relative_to_toml(tmp_path):
    write_csv(tmp_path, "t_s,delay_s\n0,0.25\n")
    toml = tmp_path / "p.toml"
    toml.write_text('[both]\ndelay = "trace:trace.csv"\n')
    m2s, s2m = parse_profile_argument(str(toml))
    assert trace_delay_s(m2s.delay, 12.0) == 0.25
    assert m2s == s2m


# ----------------------------------------------------------------------------- loss, dup


def test_bernoulli_rate():
    res = run(parse_delay_spec("constant:0.1;loss=bernoulli:0.05"), 100_000, 1000)
    lost = np.mean([not r for _, r in res])
    assert lost == pytest.approx(0.05, abs=0.003)


@pytest.mark.parametrize(("p", "r", "lg", "lb"), [(0.01, 0.25, 0.0, 1.0), (0.05, 0.2, 0.02, 0.6)])
def test_gilbert_elliott_stationary_loss_and_bursts(p, r, lg, lb):
    prof = parse_delay_spec(f"constant:0.1;loss=gilbert:{p},{r},{lg},{lb}")
    res = run(prof, 200_000, 1000)
    lost = np.array([not rel for _, rel in res])
    expected = GilbertElliottLoss(p, r, lg, lb).stationary_loss()
    assert expected == pytest.approx(p / (p + r) * lb + r / (p + r) * lg)
    assert lost.mean() == pytest.approx(expected, rel=0.08)
    if lb == 1.0 and lg == 0.0:
        # loss runs = bad-state runs: geometric with mean 1/r
        edges = np.flatnonzero(np.diff(np.concatenate(([0], lost.astype(int), [0]))))
        runs = edges[1::2] - edges[::2]
        assert runs.mean() == pytest.approx(1.0 / r, rel=0.05)


def test_duplication_rate_and_independent_delay():
    prof = parse_delay_spec("gaussian:0.5,0.025;duplicate=0.02")
    res = run(prof, 100_000, 1000)
    dups = [rel for _, rel in res if len(rel) == 2]
    assert len(dups) / len(res) == pytest.approx(0.02, abs=0.002)
    gap = np.array([(b - a) / NS for a, b in dups])
    # independent draw: difference of two N(., 0.025) has std 0.025 * sqrt(2)
    assert gap.std() == pytest.approx(0.025 * math.sqrt(2), rel=0.08)
    assert all(len(rel) in (1, 2) for _, rel in res)


def test_loss_and_duplication_do_not_change_delay_sequence():
    base = run(parse_delay_spec("gaussian:0.5,0.025"), 5000, 1000, seed=9)
    lossy = run(
        parse_delay_spec("gaussian:0.5,0.025;loss=gilbert:0.1,0.3,0.05,0.9;duplicate=0.1"),
        5000,
        1000,
        seed=9,
    )
    n_lost = 0
    for (_, a), (_, b) in zip(base, lossy, strict=True):
        if b:
            assert b[0] == a[0]
        else:
            n_lost += 1
    assert n_lost > 500


def test_ar1_delay_sequence_unchanged_by_loss():
    a = run(parse_delay_spec("ar1:0.5,0.025,0.2"), 3000, 1000, seed=4)
    b = run(parse_delay_spec("ar1:0.5,0.025,0.2;loss=bernoulli:0.3"), 3000, 1000, seed=4)
    for (_, ra), (_, rb) in zip(a, b, strict=True):
        if rb:
            assert rb == ra


def test_draw_detailed_reports_delay_of_lost_message():
    prof = parse_delay_spec("constant:0.2;loss=bernoulli:1")
    r = draw_detailed(prof, ChannelState(), 5, ChannelRngs.from_seed(0, "m2s"))
    assert r.lost
    assert r.release_ns == ()
    assert r.delay_ns == (200_000_000,)


# ----------------------------------------------------------------------------- ordering


@pytest.mark.parametrize(
    ("rate_hz", "mean_ms", "std_ms"),
    [(100, 514.85, 17.92), (1000, 540.03, 12.63), (10, 499.97, 25.00)],
)
def test_fifo_never_reorders_and_shifts_mean(rate_hz, mean_ms, std_ms):
    n = 100_000 if rate_hz > 10 else 20_000
    res = run(parse_delay_spec("gaussian:0.5,0.025;ordering=fifo"), n, rate_hz)
    rel = np.array([r[0] for _, r in res])
    assert np.all(np.diff(rel) >= 0)
    d = first_delays_s(res) * 1000
    assert d.mean() == pytest.approx(mean_ms, abs=0.6)
    assert d.std() == pytest.approx(std_ms, rel=0.05)


@pytest.mark.parametrize(("rate_hz", "inversions"), [(1000, 0.490), (100, 0.389), (10, 0.002)])
def test_independent_ordering_inversion_rates(rate_hz, inversions):
    res = run(parse_delay_spec("gaussian:0.5,0.025"), 100_000, rate_hz)
    assert adjacent_inversions(res) == pytest.approx(inversions, abs=0.006)


def test_fifo_duplicate_not_before_original():
    prof = parse_delay_spec("gaussian:0.5,0.05;ordering=fifo;duplicate=0.5")
    res = run(prof, 5000, 1000)
    flat = [x for _, rel in res for x in rel]
    assert all(b >= a for a, b in zip(flat, flat[1:], strict=False))


def test_profile_change_state_keeps_fifo_clamp():
    prof = parse_delay_spec("constant:0.5;ordering=fifo")
    rngs = ChannelRngs.from_seed(0, "m2s")
    state, rel = draw(prof, ChannelState(), 0, rngs)
    state = state.after_profile_change()
    state, rel2 = draw(parse_delay_spec("constant:0.1;ordering=fifo"), state, NS // 10, rngs)
    assert rel2[0] == rel[0]  # waits behind the in-flight one
    state, rel3 = draw(parse_delay_spec("constant:0.1"), state, NS // 10, rngs)
    assert rel3[0] == NS // 10 + NS // 10  # independent: overtakes


# ----------------------------------------------------------------------------- determinism


def test_determinism_and_stream_independence():
    prof = parse_delay_spec("gaussian:0.5,0.025;loss=bernoulli:0.1;duplicate=0.05")
    assert run(prof, 2000, 1000, seed=5) == run(prof, 2000, 1000, seed=5)
    assert run(prof, 2000, 1000, seed=5) != run(prof, 2000, 1000, seed=6)
    assert run(prof, 2000, 1000, seed=5, direction="m2s") != run(
        prof, 2000, 1000, seed=5, direction="s2m"
    )
    a = ChannelRngs.from_seed(5, "m2s", "p1").delay.random()
    b = ChannelRngs.from_seed(5, "m2s", "p2").delay.random()
    assert a != b


# ----------------------------------------------------------------------------- delay line


def test_delay_line_order_ties_and_capacity():
    line = DelayLine(capacity=3)
    assert line.next_release_ns() is None
    assert line.push(30, "c")
    assert line.push(10, "a")
    assert line.push(10, "b")  # tie: insertion order
    assert not line.push(5, "x")  # full: drop-newest
    assert line.dropped == 1
    assert len(line) == 3
    assert line.next_release_ns() == 10
    assert line.pop_due_entries(9) == []
    assert line.pop_due_entries(10) == [(10, "a"), (10, "b")]
    assert line.pop_due_entries(100) == [(30, "c")]
    assert len(line) == 0
    with pytest.raises(UserError):
        DelayLine(0)


def test_delay_line_with_channel_preserves_release_order():
    line = DelayLine(capacity=10_000)
    res = run(DEFAULT_PROFILE, 2000, 1000)
    for k, (_, rel) in enumerate(res):
        for r in rel:
            line.push(r, k)
    out = []
    now = 0
    while len(line):
        now = line.next_release_ns()
        out.extend(item for _, item in line.pop_due_entries(now))
    rel_sorted = sorted(((r[0], k) for k, (_, r) in enumerate(res)))
    assert out == [k for _, k in rel_sorted]


# ----------------------------------------------------------------------------- parsing


def test_parse_forms():
    assert parse_delay_spec("constant:0.05").delay == ConstantDelay(0.05)
    assert parse_delay_spec(" gaussian: 0.5 , 0.025 ").delay == GaussianDelay(0.5, 0.025)
    assert parse_delay_spec("uniform:0.1,0.2").delay == UniformDelay(0.1, 0.2)
    assert parse_delay_spec("ar1:0.5,0.025,1").delay == Ar1Delay(0.5, 0.025, 1.0)
    p = parse_delay_spec(
        "gaussian:0.5,0.025;ordering=fifo;loss=gilbert:0.01,0.2;duplicate=0.001;min_delay_s=0.3"
    )
    assert p.ordering == "fifo"
    assert p.loss == GilbertElliottLoss(0.01, 0.2, 0.0, 1.0)
    assert p.duplicate_probability == 0.001
    assert p.min_delay_s == 0.3
    assert parse_delay_spec("constant:0;loss=bernoulli:0.01").loss == BernoulliLoss(0.01)
    assert parse_profile_argument("constant:0.05") == (
        ChannelProfile(ConstantDelay(0.05)),
        ChannelProfile(ConstantDelay(0.05)),
    )


def test_toml_profile(tmp_path):
    path = tmp_path / "prof.toml"
    path.write_text(
        '[both]\ndelay = "gaussian:0.5,0.025"\nordering = "fifo"\n'
        '[s2m]\ndelay = "constant:0.1"\nloss = "bernoulli:0.01"\nduplicate = 0.001\n'
        "min_delay_s = 0.05\n"
    )
    m2s, s2m = parse_profile_argument(str(path))
    assert m2s == ChannelProfile(GaussianDelay(0.5, 0.025), ordering="fifo")
    assert s2m == ChannelProfile(
        ConstantDelay(0.1), BernoulliLoss(0.01), 0.001, "fifo", min_delay_s=0.05
    )
    only = tmp_path / "only.toml"
    only.write_text('[m2s]\ndelay = "constant:0.2"\n')
    m2s, s2m = parse_profile_argument(str(only))
    assert m2s.delay == ConstantDelay(0.2)
    assert s2m == DEFAULT_PROFILE


def test_describe_round_trip(tmp_path):
    trace = write_csv(tmp_path, "t_s,delay_s\n0,0.1\n2,0.3\n")
    specs = [
        "gaussian:0.5,0.025",
        "constant:0.05;ordering=fifo",
        "uniform:0.1,0.3;loss=bernoulli:0.02",
        "ar1:0.5,0.025,1.0;loss=gilbert:0.01,0.2,0.001,0.9;duplicate=0.01;min_delay_s=0.1",
        f"trace:{trace},linear,once",
    ]
    for spec in specs:
        p = parse_delay_spec(spec)
        d = describe(p)
        assert profile_from_dict(json.loads(json.dumps(d))) == p
        if not spec.startswith("trace"):
            assert parse_delay_spec(format_spec(p)) == p
            assert d["spec"] == format_spec(p)


def test_delay_moments():
    assert delay_moments(GaussianDelay(0.5, 0.025)) == (0.5, 0.025)
    assert delay_moments(UniformDelay(0.0, 1.0))[1] == pytest.approx(1 / math.sqrt(12))
    assert delay_moments(ConstantDelay(0.2)) == (0.2, 0.0)


BAD_SPECS = [
    ("", "empty"),
    ("gaussian:0.5", "expected gaussian:MEAN_S,STD_S"),
    ("gaussian:0.5,-0.1", "std_s must be >= 0"),
    ("gaussian:nan,0.1", "not finite"),
    ("gaussian:0.5,inf", "not finite"),
    ("gaussian:0.5,abc", "is not a number"),
    ("gaussian:0.5,0.1,3", "expected gaussian:MEAN_S,STD_S"),
    ("constant:-1", "must be >= 0"),
    ("constant:", "expected constant:DELAY_S"),
    ("uniform:0.3,0.1", "below low_s"),
    ("ar1:0.5,0.025,0", "tau_s must be > 0"),
    ("ar1:0.5,0.025", "expected ar1:MEAN_S,STD_S,TAU_S"),
    ("pareto:1,2", "expected one of"),
    ("0.5", "expected one of"),
    ("trace:/nonexistent/x.csv", "not found"),
    ("trace:", "expected trace:PATH.csv"),
    ("gaussian:0.5,0.025;ordering=lifo", "unknown ordering 'lifo'"),
    ("gaussian:0.5,0.025;loss=bernoulli:1.5", "probability in [0, 1]"),
    ("gaussian:0.5,0.025;loss=gilbert:0.1", "bad loss spec"),
    ("gaussian:0.5,0.025;loss=poisson:1", "bad loss spec"),
    ("gaussian:0.5,0.025;duplicate=2", "probability in [0, 1]"),
    ("gaussian:0.5,0.025;duplicate=x", "must be a number"),
    ("gaussian:0.5,0.025;min_delay_s=-1", "min_delay_s must be >= 0"),
    ("gaussian:0.5,0.025;colour=red", "unknown key 'colour'"),
    ("gaussian:0.5,0.025;fifo", "not key=value"),
    ("gaussian:0.5,0.025;ordering=fifo;ordering=fifo", "repeated option"),
    ("/nonexistent/profile.toml", "not found"),
]


@pytest.mark.parametrize(("spec", "fragment"), BAD_SPECS)
def test_bad_specs_raise_one_line_user_error(spec, fragment):
    with pytest.raises(UserError) as info:
        parse_profile_argument(spec)
    msg = str(info.value)
    assert fragment in msg
    assert "\n" not in msg


@pytest.mark.parametrize(
    ("content", "fragment"),
    [
        ("t_s,delay_s\n0,0.1\n1,abc\n", "line 3: not a number"),
        ("t_s,delay_s\n0,0.1\n1\n", "line 3: expected 2 columns"),
        ("t_s,delay_s\n0,0.1\n0,0.2\n", "line 3: t_s 0.0 is not after"),
        ("t_s,delay_s\n0,-0.1\n", "line 2: t_s and delay must be finite and >= 0"),
        ("t_s,delay_s\n0,nan\n", "line 2"),
        ("time,delay\n0,0.1\n", "line 1: expected header t_s,delay_s"),
        ("t_s,delay_s\n", "no rows"),
        ("", "empty"),
    ],
)
def test_bad_trace_csv(tmp_path, content, fragment):
    path = write_csv(tmp_path, content)
    with pytest.raises(UserError, match=None) as info:
        parse_delay_spec(f"trace:{path}")
    assert fragment in str(info.value)
    assert "\n" not in str(info.value)
    with pytest.raises(UserError):
        parse_trace_csv(content, str(path))


@pytest.mark.parametrize(
    ("content", "fragment"),
    [
        ('[both]\ndelay = "gaussian:0.5"\n', "expected gaussian:MEAN_S,STD_S"),
        ('[both]\ndelai = "gaussian:0.5,0.1"\n', "unknown key 'delai'"),
        ('[m2z]\ndelay = "constant:0"\n', "unknown key 'm2z'"),
        ('delay = "constant:0"\n', "unknown key 'delay'"),
        ('[m2s]\nordering = "random"\n', "unknown ordering"),
        ("[m2s]\nduplicate = true\n", "duplicate must be a number"),
        ("[m2s]\ndelay = 0.5\n", "delay must be a string"),
        ("[m2s\n", "bad TOML"),
        ("", "no [both]"),
        ('[s2m]\ndelay = "trace:missing.csv"\n', "not found"),
    ],
)
def test_bad_toml(tmp_path, content, fragment):
    path = tmp_path / "bad.toml"
    path.write_text(content)
    with pytest.raises(UserError) as info:
        parse_profile_argument(str(path))
    assert fragment in str(info.value)
    assert "\n" not in str(info.value)


def test_bad_values_in_constructors_and_dicts():
    with pytest.raises(UserError):
        GaussianDelay(float("nan"), 0.1)
    with pytest.raises(UserError):
        ChannelProfile(ordering="random")
    with pytest.raises(UserError):
        ChannelRngs.from_seed(-1, "m2s")
    with pytest.raises(UserError):
        ChannelRngs.from_seed(1, "up")
    with pytest.raises(UserError):
        profile_from_dict({"delay": {"model": "gaussian", "mean_s": 0.5}})
    with pytest.raises(UserError):
        profile_from_dict({"delay": {"model": "warp"}})
    with pytest.raises(UserError):
        profile_from_dict({"bogus": 1})


# ----------------------------------------------------------------------------- properties

_SECONDS = st.floats(0.0, 2.0, allow_nan=False)
_PROB = st.floats(0.0, 1.0, allow_nan=False)
delay_models = st.one_of(
    st.builds(ConstantDelay, _SECONDS),
    st.builds(GaussianDelay, _SECONDS, st.floats(0.0, 0.2)),
    st.tuples(_SECONDS, _SECONDS).map(lambda ab: UniformDelay(min(ab), max(ab))),
    st.builds(Ar1Delay, _SECONDS, st.floats(0.0, 0.2), st.floats(0.01, 5.0)),
)
losses = st.one_of(
    st.none(),
    st.builds(BernoulliLoss, _PROB),
    st.builds(GilbertElliottLoss, _PROB, _PROB, _PROB, _PROB),
)
profiles = st.builds(
    ChannelProfile,
    delay=delay_models,
    loss=losses,
    duplicate_probability=_PROB,
    ordering=st.sampled_from(["independent", "fifo"]),
    min_delay_s=st.floats(0.0, 0.5),
)


@given(profiles)
def test_spec_round_trip_of_any_profile(profile):
    assert parse_text(format_spec(profile)) == (profile, profile)
    assert profile_from_dict(json.loads(json.dumps(describe(profile)))) == profile


@given(profiles, st.integers(0, 2**32))
def test_draws_of_any_profile_obey_the_semantics(profile, seed):
    rngs = ChannelRngs.from_seed(seed, "m2s")
    state = ChannelState()
    last_release = None
    for k in range(50):
        t_in = k * 1_000_000
        res = draw_detailed(profile, state, t_in, rngs)
        state = res.state
        assert len(res.release_ns) == (0 if res.lost else len(res.delay_ns))
        assert len(res.delay_ns) in (1, 2)
        for release, delay in zip(res.release_ns, res.delay_ns, strict=False):
            assert delay >= round(profile.min_delay_s * NS)  # the lower clamp
            assert release >= t_in + delay  # FIFO only ever holds a message longer
            if profile.ordering == "fifo" and last_release is not None:
                assert release >= last_release  # never reorders
            last_release = release if last_release is None else max(last_release, release)
        if isinstance(profile.loss, BernoulliLoss) and profile.loss.probability == 1.0:
            assert res.lost


def test_a_spec_naming_a_file_needs_a_reader():
    with pytest.raises(UserError, match="no file reader"):
        parse_text("trace:some.csv")
    with pytest.raises(UserError, match="no file reader"):
        parse_text("profile.toml")
