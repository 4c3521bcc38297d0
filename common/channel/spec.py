"""Delay profile specs: parsing SPEC strings, TOML profiles and scenarios, printing, JSON.

The grammar is in :mod:`common.channel.models` (and ``docs/channel.md``). Parsing is pure:
files a spec names (a ``trace:PATH.csv``, a ``FILE.toml`` profile) are read by the
``read_text`` callback the caller passes (the commands pass
:func:`plumbing.files.read_text`), so this module never opens a file itself.
"""

from __future__ import annotations

import csv
import math
import tomllib
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

from common.channel.models import (
    DIRECTIONS,
    Ar1Delay,
    BernoulliLoss,
    ChannelProfile,
    ConstantDelay,
    DelayModel,
    GaussianDelay,
    GilbertElliottLoss,
    LossModel,
    Profile,
    ReplayDelay,
    Scenario,
    ScenarioPhase,
    TraceDelay,
    UniformDelay,
)
from common.errors import UserError

__all__ = ["DIRECTIONS", "describe", "format_spec", "parse_profile_argument", "parse_scenario_toml"]

#: Reads a file named by a spec: ``read_text(path) -> text``, raising ``UserError``.
ReadText = Callable[[Path], str]


def no_files(path: Path) -> str:
    """The default ``read_text``: a spec that names a file needs a reader."""
    raise UserError(f"{str(path)!r}: this spec names a file, but no file reader was given")


_SPEC_FORMS = {
    "constant": "constant:DELAY_S",
    "gaussian": "gaussian:MEAN_S,STD_S",
    "uniform": "uniform:LOW_S,HIGH_S",
    "ar1": "ar1:MEAN_S,STD_S,TAU_S",
    "trace": "trace:PATH.csv[,hold|linear][,loop|once]",
    "step": "step:BEFORE_S,AFTER_S,AT_S[,STD_S]",
    "ramp": "ramp:FROM_S,TO_S,START_S,END_S[,STD_S]",
    "spike": "spike:BASE_S,EXTRA_S,WIDTH_S,EVERY_S[,STD_S]",
    "flap": "flap:LOW_S,HIGH_S,PERIOD_S[,STD_S]",
}
# Number of required values of each shape spec (an optional STD_S may follow).
_SHAPE_VALUES = {"step": 3, "ramp": 4, "spike": 4, "flap": 3}
_PROFILE_KEYS = ("delay", "ordering", "loss", "duplicate", "min_delay_s")


def _numbers(text: str, kind: str, body: str, count: int) -> list[float]:
    parts = [p.strip() for p in body.split(",")]
    form = _SPEC_FORMS[kind]
    if len(parts) != count or any(not p for p in parts):
        raise UserError(f"bad delay spec {text!r}: expected {form}")
    values = []
    for p in parts:
        try:
            v = float(p)
        except ValueError:
            raise UserError(f"bad delay spec {text!r}: {p!r} is not a number") from None
        if not math.isfinite(v):
            raise UserError(f"bad delay spec {text!r}: {p!r} is not finite")
        values.append(v)
    return values


def parse_delay_model(
    text: str, base_dir: Path | None = None, read_text: ReadText = no_files
) -> DelayModel:
    """Parse the delay part of a SPEC (``gaussian:0.5,0.025`` etc.).

    Args:
        text: The delay spec.
        base_dir: Directory that relative trace paths are resolved against (default: cwd).
        read_text: Reads the trace file of a ``trace:`` spec.

    Returns:
        The delay model.
    """
    text = text.strip()
    kind, sep, body = text.partition(":")
    kind = kind.strip().lower()
    if not sep or kind not in _SPEC_FORMS:
        forms = ", ".join(_SPEC_FORMS.values())
        raise UserError(f"bad delay spec {text!r}: expected one of {forms}")
    try:
        if kind == "constant":
            return ConstantDelay(*_numbers(text, kind, body, 1))
        if kind == "gaussian":
            return GaussianDelay(*_numbers(text, kind, body, 2))
        if kind == "uniform":
            return UniformDelay(*_numbers(text, kind, body, 2))
        if kind == "ar1":
            return Ar1Delay(*_numbers(text, kind, body, 3))
        if kind in _SHAPE_VALUES:
            return _shape(text, kind, body)
    except UserError as exc:
        if str(exc).startswith("bad delay spec"):
            raise
        raise UserError(f"bad delay spec {text!r}: {exc}") from None
    return _parse_trace_spec(text, body, base_dir, read_text)


def _shape(text: str, kind: str, body: str) -> TraceDelay:
    """A shape of the delay over the time since the channel's first message.

    ``step``: ``BEFORE_S`` until ``AT_S``, then ``AFTER_S``. ``ramp``: ``FROM_S`` until
    ``START_S``, linearly to ``TO_S`` at ``END_S``, then held. ``spike``: ``BASE_S``, plus
    ``EXTRA_S`` during the last ``WIDTH_S`` of every ``EVERY_S`` (a route change that sends
    the traffic through a slower path; first spike at ``EVERY_S - WIDTH_S``). ``flap``:
    ``LOW_S`` for the first half of every ``PERIOD_S``, ``HIGH_S`` for the second (a route
    that flaps between two paths). Optional Gaussian jitter ``STD_S`` on every message.
    """
    n = _SHAPE_VALUES[kind]
    values = _numbers(text, kind, body, n + 1 if body.count(",") == n else n)
    std_s = values[n] if len(values) > n else 0.0
    end = "once"
    if kind == "step":
        before, after, at = values[:3]
        if at <= 0.0:
            raise UserError(f"step time AT_S must be > 0, got {at!r}")
        times, delays, interpolation = (0.0, at), (before, after), "hold"
    elif kind == "ramp":
        start_d, end_d, t0, t1 = values[:4]
        if not 0.0 <= t0 < t1:
            raise UserError(f"ramp needs 0 <= START_S < END_S, got {t0!r}, {t1!r}")
        times, delays, interpolation = (0.0, t0, t1), (start_d, start_d, end_d), "linear"
        if t0 == 0.0:
            times, delays = (0.0, t1), (start_d, end_d)
    elif kind == "spike":
        base, extra, width, every = values[:4]
        if not 0.0 < width < every:
            raise UserError(f"spike needs 0 < WIDTH_S < EVERY_S, got {width!r}, {every!r}")
        times, delays = (0.0, every - width, every), (base, base + extra, base)
        interpolation, end = "hold", "loop"
    else:
        low, high, period = values[:3]
        if period <= 0.0:
            raise UserError(f"flap PERIOD_S must be > 0, got {period!r}")
        times, delays = (0.0, 0.5 * period, period), (low, high, low)
        interpolation, end = "hold", "loop"
    shape = f"{kind}:" + ",".join(_fmt(v) for v in values[:n])
    if std_s:
        shape += f",{_fmt(std_s)}"
    return TraceDelay(times, delays, interpolation, end, "", std_s, shape)


def _parse_trace_spec(
    text: str, body: str, base_dir: Path | None, read_text: ReadText
) -> TraceDelay:
    parts = [p.strip() for p in body.split(",")]
    path_text, options = parts[0], parts[1:]
    if not path_text:
        raise UserError(f"bad delay spec {text!r}: expected {_SPEC_FORMS['trace']}")
    interpolation, end = "hold", "loop"
    for opt in options:
        if opt in ("hold", "linear"):
            interpolation = opt
        elif opt in ("loop", "once"):
            end = opt
        else:
            raise UserError(
                f"bad delay spec {text!r}: unknown trace option {opt!r} "
                "(expected hold, linear, loop or once)"
            )
    path = Path(path_text).expanduser()
    if base_dir is not None and not path.is_absolute():
        path = base_dir / path
    times, delays = parse_trace_csv(read_text(path), str(path))
    return TraceDelay(times, delays, interpolation, end, str(path))


def parse_trace_csv(text: str, path: str) -> tuple[tuple[float, ...], tuple[float, ...]]:
    """Parse a delay trace CSV with header ``t_s,delay_s`` (or ``t_s,delay_ms``).

    Args:
        text: The file's text. Blank lines and lines starting with ``#`` are skipped.
        path: Where it came from (for error messages).

    Returns:
        ``(times_s, delays_s)`` [s].
    """
    rows = [
        (n, row)
        for n, row in enumerate(csv.reader(text.splitlines()), start=1)
        if row and any(c.strip() for c in row) and not row[0].lstrip().startswith("#")
    ]
    if not rows:
        raise UserError(f"trace file {path!r} is empty")
    header = [c.strip() for c in rows[0][1]]
    if header == ["t_s", "delay_s"]:
        scale = 1.0
    elif header == ["t_s", "delay_ms"]:
        scale = 1e-3
    else:
        raise UserError(
            f"trace file {path!r} line {rows[0][0]}: expected header t_s,delay_s "
            f"(or t_s,delay_ms), got {','.join(header)!r}"
        )
    times: list[float] = []
    delays: list[float] = []
    for n, row in rows[1:]:
        where = f"trace file {path!r} line {n}"
        if len(row) != 2:
            raise UserError(f"{where}: expected 2 columns, got {len(row)}")
        try:
            t, d = float(row[0]), float(row[1]) * scale
        except ValueError:
            raise UserError(f"{where}: not a number: {','.join(row)!r}") from None
        if not (math.isfinite(t) and math.isfinite(d)) or t < 0.0 or d < 0.0:
            raise UserError(f"{where}: t_s and delay must be finite and >= 0")
        if times and t <= times[-1]:
            raise UserError(f"{where}: t_s {t!r} is not after {times[-1]!r}")
        times.append(t)
        delays.append(d)
    if not times:
        raise UserError(f"trace file {path!r} has a header but no rows")
    return tuple(times), tuple(delays)


def parse_loss(text: str) -> LossModel | None:
    """Parse ``none``, ``bernoulli:P`` or ``gilbert:p,r[,loss_good,loss_bad]``."""
    text = text.strip()
    kind, sep, body = text.partition(":")
    kind = kind.strip().lower()
    if kind == "none" and not sep:
        return None
    forms = "none, bernoulli:P or gilbert:p,r,loss_good,loss_bad"
    if not sep or kind not in ("bernoulli", "gilbert"):
        raise UserError(f"bad loss spec {text!r}: expected {forms}")
    parts = [p.strip() for p in body.split(",")]
    want = {"bernoulli": (1,), "gilbert": (2, 4)}[kind]
    if len(parts) not in want:
        raise UserError(f"bad loss spec {text!r}: expected {forms}")
    try:
        values = [float(p) for p in parts]
    except ValueError:
        raise UserError(f"bad loss spec {text!r}: not a number") from None
    try:
        if kind == "bernoulli":
            return BernoulliLoss(values[0])
        return GilbertElliottLoss(*values)
    except UserError as exc:
        raise UserError(f"bad loss spec {text!r}: {exc}") from None


def _profile_from_table(
    table: Mapping[str, Any], where: str, base_dir: Path | None, read_text: ReadText
) -> ChannelProfile:
    unknown = sorted(set(table) - set(_PROFILE_KEYS))
    if unknown:
        raise UserError(
            f"{where}: unknown key {unknown[0]!r} (allowed: {', '.join(_PROFILE_KEYS)})"
        )
    kwargs: dict[str, Any] = {}
    try:
        if "delay" in table:
            kwargs["delay"] = parse_delay_model(
                _as_str(table["delay"], "delay"), base_dir, read_text
            )
        if "loss" in table:
            kwargs["loss"] = parse_loss(_as_str(table["loss"], "loss"))
        if "ordering" in table:
            kwargs["ordering"] = _as_str(table["ordering"], "ordering").strip()
        if "duplicate" in table:
            kwargs["duplicate_probability"] = _as_float(table["duplicate"], "duplicate")
        if "min_delay_s" in table:
            kwargs["min_delay_s"] = _as_float(table["min_delay_s"], "min_delay_s")
        return ChannelProfile(**kwargs)
    except UserError as exc:
        if where.startswith("bad delay spec") and str(exc).startswith("bad delay spec"):
            raise
        raise UserError(f"{where}: {exc}") from None


def _as_str(value: Any, key: str) -> str:
    if not isinstance(value, str):
        raise UserError(f"{key} must be a string, got {value!r}")
    return value


def _as_float(value: Any, key: str) -> float:
    if isinstance(value, str):
        try:
            value = float(value)
        except ValueError:
            raise UserError(f"{key} must be a number, got {value!r}") from None
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise UserError(f"{key} must be a number, got {value!r}")
    return float(value)


def parse_delay_spec(text: str, read_text: ReadText = no_files) -> ChannelProfile:
    """Parse a SPEC string into a profile.

    Args:
        text: ``MODEL:ARGS`` optionally followed by ``;key=value`` options (keys
            ``ordering``, ``loss``, ``duplicate``, ``min_delay_s``), for example
            ``gaussian:0.5,0.025;ordering=fifo;loss=bernoulli:0.01``.
        read_text: Reads the trace file of a ``trace:`` spec.

    Returns:
        The profile.
    """
    table = _spec_table(text, {})
    return _profile_from_table(table, f"bad delay spec {text.strip()!r}", None, read_text)


def _spec_table(text: Any, extra: Mapping[str, Any]) -> dict[str, Any]:
    """The profile table of a SPEC: ``delay`` and its ``;key=value`` options, plus ``extra``."""
    if not isinstance(text, str) or not text.strip():
        raise UserError(f"bad delay spec {text!r}: empty")
    head, *opts = text.split(";")
    table: dict[str, Any] = {**extra, "delay": head}
    for opt in opts:
        key, sep, value = opt.partition("=")
        key = key.strip()
        if not sep or not key:
            raise UserError(f"bad delay spec {text!r}: option {opt.strip()!r} is not key=value")
        if key == "delay" or key in table:
            raise UserError(f"bad delay spec {text!r}: repeated option {key!r}")
        table[key] = value.strip()
    return table


def parse_profile_toml(
    text: str, path: str, read_text: ReadText = no_files
) -> tuple[ChannelProfile, ChannelProfile]:
    """Parse a TOML profile with ``[both]``, ``[m2s]`` and/or ``[s2m]`` tables.

    ``[both]`` applies to both directions; ``[m2s]``/``[s2m]`` override it key by key.
    Missing keys take the :class:`ChannelProfile` defaults (the paper's Gaussian delay).
    Relative trace paths are resolved against the TOML file's directory.

    Args:
        text: The file's text.
        path: The ``.toml`` file it came from.
        read_text: Reads trace files it names.

    Returns:
        ``(m2s_profile, s2m_profile)``.
    """
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise UserError(f"profile file {path!r}: bad TOML: {exc}") from None
    unknown = sorted(set(data) - {"both", "m2s", "s2m"})
    if unknown:
        raise UserError(
            f"profile file {path!r}: unknown key {unknown[0]!r} (allowed: both, m2s, s2m)"
        )
    if not data:
        raise UserError(f"profile file {path!r}: no [both], [m2s] or [s2m] table")
    for name, table in data.items():
        if not isinstance(table, dict):
            raise UserError(f"profile file {path!r}: {name!r} must be a table")
    both = data.get("both", {})
    out = []
    for direction in DIRECTIONS:
        merged = {**both, **data.get(direction, {})}
        where = f"profile file {path!r} [{direction}]"
        out.append(_profile_from_table(merged, where, Path(path).parent, read_text))
    return out[0], out[1]


_PHASE_KEYS = ("at_s", "direction", *_PROFILE_KEYS)
SCENARIO_PREFIX = "scenario:"


def parse_scenario_toml(
    text: str, path: str, read_text: ReadText = no_files
) -> tuple[Scenario, Scenario]:
    """Parse a scenario file: a TOML list of timed phases (``docs/scenarios.md``).

    Each ``[[phase]]`` has ``at_s`` (its start since the channel's first message [s]), an
    optional ``direction`` (``m2s``, ``s2m`` or ``both``, the default) and a profile:
    ``delay`` is a SPEC with ``;key=value`` options, the other keys of a profile table
    (``ordering``, ``loss``, ``duplicate``, ``min_delay_s``) may also stand on their own.
    Phases are listed in time order; each direction needs a phase at ``at_s = 0``.
    Relative trace paths are resolved against the file's directory.

    Args:
        text: The file's text.
        path: The ``.toml`` file it came from.
        read_text: Reads trace files it names.

    Returns:
        ``(m2s_scenario, s2m_scenario)``.
    """
    where = f"scenario file {path!r}"
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise UserError(f"{where}: bad TOML: {exc}") from None
    unknown = sorted(set(data) - {"phase"})
    if unknown:
        raise UserError(f"{where}: unknown key {unknown[0]!r} (allowed: [[phase]] tables)")
    tables = data.get("phase")
    if not isinstance(tables, list) or not tables or not all(isinstance(t, dict) for t in tables):
        raise UserError(f"{where}: expected one or more [[phase]] tables")
    phases: dict[str, list[ScenarioPhase]] = {d: [] for d in DIRECTIONS}
    previous = 0.0
    for n, table in enumerate(tables, start=1):
        here = f"{where} phase {n}"
        unknown = sorted(set(table) - set(_PHASE_KEYS))
        if unknown:
            raise UserError(
                f"{here}: unknown key {unknown[0]!r} (allowed: {', '.join(_PHASE_KEYS)})"
            )
        if "at_s" not in table or "delay" not in table:
            missing = "at_s" if "at_s" not in table else "delay"
            raise UserError(f"{here}: missing key {missing!r}")
        at_s = table["at_s"]
        if isinstance(at_s, bool) or not isinstance(at_s, int | float) or not 0 <= at_s < math.inf:
            raise UserError(f"{here}: at_s must be a number >= 0, got {at_s!r}")
        at_s = float(at_s)
        if at_s < previous:
            raise UserError(
                f"{here}: out of order (at_s = {at_s:g} comes after a phase at {previous:g}; "
                "list phases in time order)"
            )
        previous = at_s
        direction = table.get("direction", "both")
        if direction not in ("m2s", "s2m", "both"):
            raise UserError(f"{here}: direction must be m2s, s2m or both, got {direction!r}")
        rest = {k: v for k, v in table.items() if k not in ("at_s", "direction", "delay")}
        try:
            spec_table = _spec_table(table["delay"], rest)
        except UserError as exc:
            raise UserError(f"{here}: {exc}") from None
        profile = _profile_from_table(spec_table, here, Path(path).parent, read_text)
        for d in DIRECTIONS if direction == "both" else (direction,):
            if phases[d] and phases[d][-1].at_s == at_s:
                raise UserError(f"{here}: a second {d} phase at at_s = {at_s:g}")
            phases[d].append(ScenarioPhase(at_s, profile))
    for d in DIRECTIONS:
        if not phases[d] or phases[d][0].at_s != 0.0:
            raise UserError(f"{where}: no {d} phase at at_s = 0 (each direction starts at 0)")
    m2s, s2m = (Scenario(tuple(phases[d]), str(path)) for d in DIRECTIONS)
    return m2s, s2m


def parse_profile_argument(text: str, read_text: ReadText = no_files) -> tuple[Profile, Profile]:
    """Parse a ``--delay`` argument: a SPEC, a path ending in ``.toml`` or ``scenario:FILE``.

    Args:
        text: The argument.
        read_text: Reads the TOML file, or the trace file of a ``trace:`` spec.

    Returns:
        ``(m2s_profile, s2m_profile)``; a SPEC gives the same profile both ways.
    """
    if isinstance(text, str) and text.strip().startswith(SCENARIO_PREFIX):
        path = Path(text.strip().removeprefix(SCENARIO_PREFIX).strip())
        if not str(path) or str(path) == ".":
            raise UserError("scenario: needs a file, scenario:FILE.toml")
        return parse_scenario_toml(read_text(path), str(path), read_text)
    if isinstance(text, str) and text.strip().lower().endswith(".toml"):
        path = Path(text.strip())
        return parse_profile_toml(read_text(path), str(path), read_text)
    profile = parse_delay_spec(text, read_text)
    return profile, profile


# --------------------------------------------------------------------------- printing


def _fmt(x: float) -> str:
    return repr(float(x))


def format_delay_spec(model: DelayModel) -> str:
    """Canonical spec string of a delay model (inverse of :func:`parse_delay_model`)."""
    if isinstance(model, ConstantDelay):
        return f"constant:{_fmt(model.delay_s)}"
    if isinstance(model, GaussianDelay):
        return f"gaussian:{_fmt(model.mean_s)},{_fmt(model.std_s)}"
    if isinstance(model, UniformDelay):
        return f"uniform:{_fmt(model.low_s)},{_fmt(model.high_s)}"
    if isinstance(model, Ar1Delay):
        return f"ar1:{_fmt(model.mean_s)},{_fmt(model.std_s)},{_fmt(model.tau_s)}"
    if isinstance(model, ReplayDelay):
        return f"replay:<{len(model.delays_ns)} recorded messages>"
    if model.shape:
        return model.shape
    return f"trace:{model.path or '<inline>'},{model.interpolation},{model.end}"


def format_loss_spec(loss: LossModel | None) -> str:
    """Canonical spec string of a loss model (inverse of :func:`parse_loss`)."""
    if loss is None:
        return "none"
    if isinstance(loss, BernoulliLoss):
        return f"bernoulli:{_fmt(loss.probability)}"
    return f"gilbert:{_fmt(loss.p)},{_fmt(loss.r)},{_fmt(loss.loss_good)},{_fmt(loss.loss_bad)}"


def format_spec(profile: Profile) -> str:
    """One-line SPEC of a profile (parseable by :func:`parse_delay_spec`, except inline traces).

    A scenario reads ``scenario:FILE.toml[0s SPEC | 3s SPEC]`` (for people; not parsed).
    """
    if isinstance(profile, Scenario):
        phases = " | ".join(f"{p.at_s:g}s {format_spec(p.profile)}" for p in profile.phases)
        return f"{SCENARIO_PREFIX}{profile.path}[{phases}]"
    parts = [format_delay_spec(profile.delay)]
    if profile.ordering != "independent":
        parts.append(f"ordering={profile.ordering}")
    if profile.loss is not None:
        parts.append(f"loss={format_loss_spec(profile.loss)}")
    if profile.duplicate_probability:
        parts.append(f"duplicate={_fmt(profile.duplicate_probability)}")
    if profile.min_delay_s:
        parts.append(f"min_delay_s={_fmt(profile.min_delay_s)}")
    return ";".join(parts)


def describe(profile: Profile) -> dict[str, Any]:
    """JSON-able description of a profile (for logs, MCAP and the wire).

    Args:
        profile: The profile (or scenario).

    Returns:
        A dict that :func:`profile_from_dict` turns back into an equal profile. Traces
        carry their rows, so the file is not needed to rebuild them. A scenario's has
        ``spec`` and ``scenario``: its ``path`` and ``phases`` (``at_s`` and ``profile``).
    """
    if isinstance(profile, Scenario):
        phases = [{"at_s": p.at_s, "profile": describe(p.profile)} for p in profile.phases]
        return {"spec": format_spec(profile), "scenario": {"path": profile.path, "phases": phases}}
    model = profile.delay
    delay: dict[str, Any]
    if isinstance(model, ConstantDelay):
        delay = {"model": "constant", "delay_s": model.delay_s}
    elif isinstance(model, GaussianDelay):
        delay = {"model": "gaussian", "mean_s": model.mean_s, "std_s": model.std_s}
    elif isinstance(model, UniformDelay):
        delay = {"model": "uniform", "low_s": model.low_s, "high_s": model.high_s}
    elif isinstance(model, Ar1Delay):
        delay = {
            "model": "ar1",
            "mean_s": model.mean_s,
            "std_s": model.std_s,
            "tau_s": model.tau_s,
        }
    elif isinstance(model, ReplayDelay):
        delay = {"model": "replay", "delays_ns": list(model.delays_ns), "bound_s": model.bound_s}
    else:
        delay = {
            "model": "trace",
            "path": model.path,
            "interpolation": model.interpolation,
            "end": model.end,
            "times_s": list(model.times_s),
            "delays_s": list(model.delays_s),
            "std_s": model.std_s,
            "shape": model.shape,
        }
    loss: dict[str, Any] | None
    if profile.loss is None:
        loss = None
    elif isinstance(profile.loss, BernoulliLoss):
        loss = {"model": "bernoulli", "probability": profile.loss.probability}
    else:
        ge = profile.loss
        loss = {
            "model": "gilbert",
            "p": ge.p,
            "r": ge.r,
            "loss_good": ge.loss_good,
            "loss_bad": ge.loss_bad,
        }
    return {
        "spec": format_spec(profile),
        "delay": delay,
        "loss": loss,
        "duplicate_probability": profile.duplicate_probability,
        "ordering": profile.ordering,
        "min_delay_s": profile.min_delay_s,
    }


_DELAY_FIELDS = {
    "constant": (ConstantDelay, ("delay_s",)),
    "gaussian": (GaussianDelay, ("mean_s", "std_s")),
    "uniform": (UniformDelay, ("low_s", "high_s")),
    "ar1": (Ar1Delay, ("mean_s", "std_s", "tau_s")),
}


def profile_from_dict(data: Mapping[str, Any]) -> Profile:
    """Inverse of :func:`describe` (the ``spec`` entry is ignored).

    Args:
        data: A dict as produced by :func:`describe`.

    Returns:
        The profile (or scenario).
    """
    if not isinstance(data, Mapping):
        raise UserError(f"profile must be an object, got {type(data).__name__}")
    if "scenario" in data:
        return _scenario_from_dict(data)
    allowed = {"spec", "delay", "loss", "duplicate_probability", "ordering", "min_delay_s"}
    unknown = sorted(set(data) - allowed)
    if unknown:
        raise UserError(f"profile: unknown key {unknown[0]!r}")
    try:
        kwargs: dict[str, Any] = {}
        if "delay" in data:
            kwargs["delay"] = _delay_from_dict(data["delay"])
        if data.get("loss") is not None:
            kwargs["loss"] = _loss_from_dict(data["loss"])
        if "duplicate_probability" in data:
            kwargs["duplicate_probability"] = _as_float(
                data["duplicate_probability"], "duplicate_probability"
            )
        if "ordering" in data:
            kwargs["ordering"] = _as_str(data["ordering"], "ordering")
        if "min_delay_s" in data:
            kwargs["min_delay_s"] = _as_float(data["min_delay_s"], "min_delay_s")
        return ChannelProfile(**kwargs)
    except (TypeError, KeyError) as exc:
        raise UserError(f"profile: malformed ({exc})") from None


def _scenario_from_dict(data: Mapping[str, Any]) -> Scenario:
    unknown = sorted(set(data) - {"spec", "scenario"})
    if unknown:
        raise UserError(f"scenario: unknown key {unknown[0]!r}")
    body = data["scenario"]
    if not isinstance(body, Mapping) or not isinstance(body.get("phases"), list):
        raise UserError("scenario must be an object with a list of 'phases'")
    phases = []
    for p in body["phases"]:
        if not isinstance(p, Mapping) or set(p) != {"at_s", "profile"}:
            raise UserError("scenario phase must be an object with 'at_s' and 'profile'")
        profile = profile_from_dict(p["profile"])
        if isinstance(profile, Scenario):
            raise UserError("a scenario phase cannot be a scenario")
        phases.append(ScenarioPhase(_as_float(p["at_s"], "at_s"), profile))
    return Scenario(tuple(phases), _as_str(body.get("path", ""), "path"))


def _delay_from_dict(d: Any) -> DelayModel:
    if not isinstance(d, Mapping) or "model" not in d:
        raise UserError(f"profile delay must be an object with a 'model', got {d!r}")
    model = d["model"]
    if model == "replay":
        return ReplayDelay(
            tuple(int(x) for x in d["delays_ns"]), _as_float(d["bound_s"], "bound_s")
        )
    if model == "trace":
        return TraceDelay(
            tuple(float(t) for t in d["times_s"]),
            tuple(float(x) for x in d["delays_s"]),
            d.get("interpolation", "hold"),
            d.get("end", "loop"),
            _as_str(d.get("path", ""), "path"),
            _as_float(d.get("std_s", 0.0), "std_s"),
            _as_str(d.get("shape", ""), "shape"),
        )
    if model not in _DELAY_FIELDS:
        raise UserError(f"profile delay: unknown model {model!r}")
    cls, names = _DELAY_FIELDS[model]
    extra = sorted(set(d) - {"model", *names})
    if extra:
        raise UserError(f"profile delay: unknown key {extra[0]!r}")
    return cls(*(_as_float(d[n], n) for n in names))


def _loss_from_dict(d: Any) -> LossModel:
    if not isinstance(d, Mapping) or "model" not in d:
        raise UserError(f"profile loss must be an object with a 'model', got {d!r}")
    if d["model"] == "bernoulli":
        return BernoulliLoss(_as_float(d["probability"], "probability"))
    if d["model"] == "gilbert":
        return GilbertElliottLoss(
            *(_as_float(d[n], n) for n in ("p", "r", "loss_good", "loss_bad"))
        )
    raise UserError(f"profile loss: unknown model {d['model']!r}")
