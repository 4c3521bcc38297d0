r"""Delay channel models shared by the simulator and the ``teleop-netem`` relay.

The seed paper (Dikyar et al., IECON 2010, Sec. VI) delays each direction of the
bilateral link by a normally distributed random variable with mean 0.5 s and standard
deviation 0.025 s (the channel delays :math:`T_1(t)` master to slave and :math:`T_2(t)`
slave to master of eqs. (37)-(38)). This module draws such delays per message, together
with the other profiles of ``docs/channel.md`` (constant, uniform, AR(1) correlated
Gaussian with exact marginal, trace driven), loss (Bernoulli, Gilbert-Elliott),
duplication and an ordering policy. :mod:`common.channel.spec` parses and prints them.

Everything here is pure: time comes in as integer nanoseconds, randomness as
``numpy.random.Generator`` objects (:class:`ChannelRngs`), and state is an immutable
:class:`ChannelState` returned by :func:`draw_detailed`. The simulator drives
:class:`DelayLine` with simulated time, the relay with its release thread; both call the
same functions.

Spec strings (``--delay SPEC``)::

    constant:DELAY_S
    gaussian:MEAN_S,STD_S            # clamped at min_delay_s (default 0 s)
    uniform:LOW_S,HIGH_S
    ar1:MEAN_S,STD_S,TAU_S           # d_n = mu + a (d_{n-1} - mu) + sqrt(1 - a^2) sigma eps_n
    trace:PATH.csv[,hold|linear][,loop|once]

optionally followed by ``;key=value`` options with the keys of a TOML profile table, e.g.
``gaussian:0.5,0.025;ordering=fifo;loss=bernoulli:0.01;duplicate=0.001;min_delay_s=0.4``.

Semantics (documented choices):

* Every message draws a delay from the delay stream, lost or not, so enabling loss or
  duplication never changes the delay sequence (independent streams).
* Delays are clamped below at ``min_delay_s`` (default 0 s: a negative Gaussian draw is
  released at once, as GNS3/ubridge do). The AR(1) state keeps the unclamped value so the
  process marginal stays exact.
* AR(1): :math:`a = \exp(-\Delta t/\tau)` with :math:`\Delta t` the time since the previous
  message of the channel; the first draw is from the stationary marginal.
* Loss is decided first; a lost message releases nothing. A surviving message is duplicated
  with ``duplicate_probability``; the duplicate gets its own delay draw (from its own
  stream; for AR(1) an independent innovation from the same previous value, without
  advancing the process; for constant and trace delays the same value).
* Gilbert-Elliott: the loss decision uses the current state (loss probability
  ``loss_good`` / ``loss_bad``), then the state moves G->B with ``p`` and B->G with ``r``.
  The channel starts in Good. Stationary loss :math:`\pi_B h' + \pi_G k'` with
  :math:`\pi_B = p/(p+r)`; mean bad-state run length :math:`1/r`.
* Ordering ``independent``: each copy is released at ``t_in + d`` (reordering allowed,
  ~49 % adjacent inversions at 1 kHz under N(0.5, 0.025)). ``fifo``: release =
  ``max(t_in + d, previous release)``, which never reorders but raises the mean delay
  (+40 ms at 1 kHz under the paper's profile).
* Traces (CSV header ``t_s,delay_s`` or ``t_s,delay_ms``; ``t_s`` strictly increasing, time
  since the channel's first message): ``hold`` (default) uses the last row at or before
  ``t``, ``linear`` interpolates between rows; before the first row the first delay
  applies. ``loop`` (default) wraps time modulo the last row's ``t_s``, so the last row
  closes the cycle (repeat the first delay there for a seamless loop); ``once`` holds the
  last delay after the end.
* Scenarios (:class:`Scenario`): timed phases, each a profile, on the clock of the
  channel's first message; a phase change is a profile change (``docs/scenarios.md``).
"""

from __future__ import annotations

import bisect
import math
import zlib
from dataclasses import dataclass, field
from heapq import heappop, heappush
from typing import Any, Literal

import cython
import numpy as np

from common.errors import UserError
from common.records import Int
from common.units import NS_PER_S

Ordering = Literal["independent", "fifo"]
Direction = Literal["m2s", "s2m"]

ORDERINGS: tuple[str, ...] = ("independent", "fifo")
DIRECTIONS: tuple[str, ...] = ("m2s", "s2m")
DEFAULT_SPEC = "gaussian:0.5,0.025"
DEFAULT_PAIR = "default"
# Default DelayLine bound: 10x what 1 kHz x (0.5 + 6 x 0.025) s of the paper's profile holds.
DEFAULT_CAPACITY = 8192

# Normal draws taken from a generator at a time (NormalBlocks).
_NORMAL_BLOCK = 256


def _check_finite(name: str, value: float) -> None:
    if not isinstance(value, int | float) or isinstance(value, bool) or not math.isfinite(value):
        raise UserError(f"{name} must be a finite number, got {value!r}")


def _check_nonnegative(name: str, value: float) -> None:
    _check_finite(name, value)
    if value < 0.0:
        raise UserError(f"{name} must be >= 0, got {value!r}")


def _check_probability(name: str, value: float) -> None:
    _check_finite(name, value)
    if not 0.0 <= value <= 1.0:
        raise UserError(f"{name} must be a probability in [0, 1], got {value!r}")


# --------------------------------------------------------------------------- delay models


@dataclass(frozen=True, slots=True)
class ConstantDelay:
    """Fixed delay."""

    # [s]
    delay_s: float

    def __post_init__(self) -> None:
        _check_nonnegative("constant delay_s", self.delay_s)


@dataclass(frozen=True, slots=True)
class GaussianDelay:
    """Independent N(mean_s, std_s^2) delay per message (the paper's channel)."""

    # [s]
    mean_s: float
    # [s]
    std_s: float

    def __post_init__(self) -> None:
        _check_nonnegative("gaussian mean_s", self.mean_s)
        _check_nonnegative("gaussian std_s", self.std_s)


@dataclass(frozen=True, slots=True)
class UniformDelay:
    """Independent U[low_s, high_s] delay per message (tc netem / Toxiproxy jitter)."""

    # [s]
    low_s: float
    # [s]
    high_s: float

    def __post_init__(self) -> None:
        _check_nonnegative("uniform low_s", self.low_s)
        _check_nonnegative("uniform high_s", self.high_s)
        if self.high_s < self.low_s:
            raise UserError(f"uniform high_s {self.high_s!r} is below low_s {self.low_s!r}")


@dataclass(frozen=True, slots=True)
class Ar1Delay:
    """Time-correlated Gaussian delay with exact N(mean_s, std_s^2) marginal."""

    # [s]
    mean_s: float
    # [s]
    std_s: float
    # correlation time [s]
    tau_s: float

    def __post_init__(self) -> None:
        _check_nonnegative("ar1 mean_s", self.mean_s)
        _check_nonnegative("ar1 std_s", self.std_s)
        _check_finite("ar1 tau_s", self.tau_s)
        if self.tau_s <= 0.0:
            raise UserError(f"ar1 tau_s must be > 0, got {self.tau_s!r}")


@dataclass(frozen=True, slots=True)
class TraceDelay:
    """Delay read from a ``(t_s, delay_s)`` series, evaluated at the arrival time.

    Also the shape of a ``step:`` or ``ramp:`` spec, optionally with Gaussian jitter.
    """

    # row times since channel start [s], strictly increasing
    times_s: tuple[float, ...]
    # [s]
    delays_s: tuple[float, ...]
    # "hold" or "linear"
    interpolation: str = "hold"
    # "loop" or "once"
    end: str = "loop"
    # where the series came from (for logs only)
    path: str = ""
    # Gaussian jitter added to every message's delay (standard deviation) [s]
    std_s: float = 0.0
    # the step:/ramp: spec it was built from ('' for a trace file)
    shape: str = ""

    def __post_init__(self) -> None:
        _check_nonnegative("trace std_s", self.std_s)
        if not self.times_s or len(self.times_s) != len(self.delays_s):
            raise UserError("trace needs at least one row and as many delays as times")
        for t, d in zip(self.times_s, self.delays_s, strict=True):
            _check_nonnegative("trace t_s", t)
            _check_nonnegative("trace delay_s", d)
        if any(b <= a for a, b in zip(self.times_s, self.times_s[1:], strict=False)):
            raise UserError("trace t_s must be strictly increasing")
        if self.interpolation not in ("hold", "linear"):
            raise UserError(
                f"unknown trace interpolation {self.interpolation!r}: expected hold or linear"
            )
        if self.end not in ("loop", "once"):
            raise UserError(f"unknown trace end {self.end!r}: expected loop or once")


@dataclass(frozen=True, slots=True)
class ReplayDelay:
    """Recorded delay of message ``n`` (the n-th message drawn on the channel), per message.

    Replays a run's realized delays exactly (``teleop-replay resim``): unlike
    :class:`TraceDelay` it is indexed by message, not by time, and ``-1`` means the
    message was lost. Messages beyond the recording are lost.
    """

    # delay of message n [ns]; -1 = lost
    delays_ns: tuple[int, ...]
    # delay bound reported to the controllers (delay_upper_bound_s) [s]
    bound_s: float

    def __post_init__(self) -> None:
        _check_nonnegative("replay bound_s", self.bound_s)
        if any(d < -1 for d in self.delays_ns):
            raise UserError("replay delays_ns must be >= 0, or -1 for lost")


DelayModel = ConstantDelay | GaussianDelay | UniformDelay | Ar1Delay | TraceDelay | ReplayDelay


def trace_delay_s(model: TraceDelay, t_s: float) -> float:
    """Evaluate a trace at a time since channel start.

    Args:
        model: The trace.
        t_s: Time since the channel's first message [s].

    Returns:
        The delay [s] (hold or linear interpolation, looping or holding the last row).
    """
    times, delays = model.times_s, model.delays_s
    period = times[-1]
    if model.end == "loop" and period > 0.0 and t_s >= period:
        t_s = math.fmod(t_s, period)
    i = bisect.bisect_right(times, t_s) - 1
    if i < 0:
        return delays[0]
    if i >= len(times) - 1 or model.interpolation == "hold":
        return delays[i]
    t0, t1 = times[i], times[i + 1]
    return delays[i] + (delays[i + 1] - delays[i]) * (t_s - t0) / (t1 - t0)


def delay_moments(model: DelayModel) -> tuple[float, float]:
    """Nominal mean and standard deviation of a delay model, before clamping.

    Args:
        model: The delay model.

    Returns:
        ``(mean_s, std_s)`` [s]; for a trace, the unweighted mean and std of its rows.
    """
    if isinstance(model, ConstantDelay):
        return model.delay_s, 0.0
    if isinstance(model, GaussianDelay | Ar1Delay):
        return model.mean_s, model.std_s
    if isinstance(model, UniformDelay):
        return 0.5 * (model.low_s + model.high_s), (model.high_s - model.low_s) / math.sqrt(12.0)
    if isinstance(model, ReplayDelay):
        values = np.asarray([d for d in model.delays_ns if d >= 0], dtype=float) / NS_PER_S
        return (float(values.mean()), float(values.std())) if values.size else (0.0, 0.0)
    values = np.asarray(model.delays_s)
    return float(values.mean()), float(values.std())


# --------------------------------------------------------------------------- loss models


@dataclass(frozen=True, slots=True)
class BernoulliLoss:
    """Independent loss with a fixed probability."""

    probability: float

    def __post_init__(self) -> None:
        _check_probability("bernoulli loss probability", self.probability)


@dataclass(frozen=True, slots=True)
class GilbertElliottLoss:
    """Two-state Markov loss (netem ``loss gemodel p r 1-h 1-k``)."""

    # P(Good -> Bad) per message
    p: float
    # P(Bad -> Good) per message
    r: float
    # loss probability in Good (netem 1-k)
    loss_good: float = 0.0
    # loss probability in Bad (netem 1-h)
    loss_bad: float = 1.0

    def __post_init__(self) -> None:
        for name in ("p", "r", "loss_good", "loss_bad"):
            _check_probability(f"gilbert {name}", getattr(self, name))

    def stationary_loss(self) -> float:
        """Long-run loss probability ``pi_B loss_bad + pi_G loss_good``."""
        if self.p + self.r == 0.0:
            return self.loss_good
        pi_bad = self.p / (self.p + self.r)
        return pi_bad * self.loss_bad + (1.0 - pi_bad) * self.loss_good


LossModel = BernoulliLoss | GilbertElliottLoss


# --------------------------------------------------------------------------- profile, state


@dataclass(frozen=True, slots=True)
class ChannelProfile:
    """One direction of the channel: delay, loss, duplication and ordering."""

    delay: DelayModel = field(default_factory=lambda: GaussianDelay(0.5, 0.025))
    # None = no loss
    loss: LossModel | None = None
    # probability that a surviving message is delivered twice
    duplicate_probability: float = 0.0
    # "independent" (release at t_in + d, may reorder) or "fifo" (never reorders)
    ordering: str = "independent"
    # lower clamp on every drawn delay [s]
    min_delay_s: float = 0.0

    def __post_init__(self) -> None:
        _check_probability("duplicate probability", self.duplicate_probability)
        if self.ordering not in ORDERINGS:
            raise UserError(f"unknown ordering {self.ordering!r}: expected independent or fifo")
        _check_nonnegative("min_delay_s", self.min_delay_s)


DEFAULT_PROFILE = ChannelProfile()


@dataclass(frozen=True, slots=True)
class ScenarioPhase:
    """One phase of a :class:`Scenario`: a profile from ``at_s`` on."""

    # start, since the channel's first message [s]
    at_s: float
    profile: ChannelProfile


@dataclass(frozen=True, slots=True)
class Scenario:
    """A timed sequence of profiles for one direction (``docs/scenarios.md``).

    Phase ``i`` applies to the messages arriving from ``phases[i].at_s`` after the
    channel's first message on, until the next phase. A phase change is a profile change
    (``docs/channel.md``): the FIFO clamp and the Gilbert-Elliott state carry over, the
    AR(1) process and a trace's clock restart at the phase's first message.
    """

    phases: tuple[ScenarioPhase, ...]
    # the file it was read from (for logs only)
    path: str = ""

    def __post_init__(self) -> None:
        if not self.phases:
            raise UserError("a scenario needs at least one phase")
        for i, phase in enumerate(self.phases):
            if not isinstance(phase, ScenarioPhase) or not isinstance(
                phase.profile, ChannelProfile
            ):
                raise UserError(f"scenario phase {i + 1} is not a profile")
            _check_nonnegative(f"scenario phase {i + 1} at_s", phase.at_s)
        if self.phases[0].at_s != 0.0:
            raise UserError(f"the first phase must start at at_s = 0, not {self.phases[0].at_s!r}")
        for i in range(1, len(self.phases)):
            if self.phases[i].at_s <= self.phases[i - 1].at_s:
                raise UserError(
                    f"scenario phase {i + 1} (at_s = {self.phases[i].at_s!r}) does not start "
                    f"after phase {i} (at_s = {self.phases[i - 1].at_s!r})"
                )


#: What a direction runs: one profile, or a scenario of profiles.
Profile = ChannelProfile | Scenario


def scenario_phase(scenario: Scenario, t_s: float) -> int:
    """Index of the phase of a scenario at ``t_s`` since the channel's first message."""
    i = 0
    phases = scenario.phases
    while i + 1 < len(phases) and phases[i + 1].at_s <= t_s:
        i += 1
    return i


@cython.dataclasses.dataclass
class ChannelState:
    """Immutable state of one channel direction (cheap on the hot path, see common.records).

    Attributes:
        start_ns: Time of the first message (trace origin) [ns]; None before it.
        ar1_last_s: Last unclamped AR(1) value [s]; None before the first AR(1) draw.
        ar1_last_ns: Arrival time of that draw [ns].
        ge_bad: Gilbert-Elliott state (True = Bad).
        last_release_ns: Latest release time scheduled so far (FIFO clamp) [ns].
        drawn: Messages drawn so far (index of the next one, for ReplayDelay).
        phase: Under a :class:`Scenario`: index of the phase of the last message
            (-1 before the first); ``start_ns`` is then the scenario's clock origin.
        inner: Under a :class:`Scenario`: the state of the current phase's profile.
    """

    start_ns: Int | None = None
    ar1_last_s: float | None = None
    ar1_last_ns: Int | None = None
    ge_bad: bool = False
    last_release_ns: Int | None = None
    drawn: Int = 0
    phase: Int = -1
    inner: Any = None  # ChannelState | None

    def after_profile_change(self) -> ChannelState:
        """State to continue with after a profile swap (also a scenario's phase change).

        Keeps the FIFO clamp (new messages in ``fifo`` mode wait behind in-flight ones)
        and the Gilbert-Elliott state; restarts the AR(1) process and the trace clock
        (and a scenario's clock) at the next message.
        """
        if self.inner is not None:
            return self.inner.after_profile_change()
        return ChannelState(ge_bad=self.ge_bad, last_release_ns=self.last_release_ns)


@cython.cclass
class NormalBlocks:
    """Standard normal draws of one generator, taken from it in blocks.

    numpy fills an array with exactly the values that as many ``standard_normal()`` calls
    return, so the draws are those of one scalar call each, at a fraction of the cost. The
    generator runs up to one block ahead; that is seen only by other kinds of draws from
    it (after a swap to a uniform delay profile, the uniform draws start after the block).

    Args:
        rng: The generator (owned by this object from now on for normal draws).
    """

    rng: Any  # np.random.Generator
    _block: list
    _next: cython.Py_ssize_t

    def __init__(self, rng: np.random.Generator) -> None:
        self.rng = rng
        self._block = []
        self._next = 0

    @cython.ccall
    def draw(self) -> float:
        """The next standard normal value."""
        if self._next == len(self._block):
            self._block = self.rng.standard_normal(_NORMAL_BLOCK).tolist()
            self._next = 0
        value = self._block[self._next]
        self._next += 1
        return value


@dataclass(frozen=True, slots=True)
class ChannelRngs:
    """Independent random streams of one channel direction.

    Attributes:
        delay: Delay draws (one per message, lost or not).
        loss: Loss draws.
        duplicate: Duplication coin flips.
        duplicate_delay: Delay draws for duplicates.
        delay_normals: The normal draws of ``delay`` (Gaussian and AR(1) delays).
        duplicate_delay_normals: The normal draws of ``duplicate_delay``.
    """

    delay: np.random.Generator
    loss: np.random.Generator
    duplicate: np.random.Generator
    duplicate_delay: np.random.Generator
    delay_normals: NormalBlocks = field(init=False, repr=False, compare=False)
    duplicate_delay_normals: NormalBlocks = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "delay_normals", NormalBlocks(self.delay))
        object.__setattr__(self, "duplicate_delay_normals", NormalBlocks(self.duplicate_delay))

    @classmethod
    def from_seed(cls, seed: int, direction: str, pair: str = DEFAULT_PAIR) -> ChannelRngs:
        """Derive the four streams of one direction of one station pair from a run seed.

        Args:
            seed: Run seed (non-negative integer).
            direction: ``"m2s"`` or ``"s2m"``.
            pair: Station pair name; the default pair of the relay and the simulator agree.

        Returns:
            The streams (same seed, direction and pair -> same sequences).
        """
        if isinstance(seed, bool) or not isinstance(seed, int | np.integer) or seed < 0:
            raise UserError(f"seed must be a non-negative integer, got {seed!r}")
        if direction not in DIRECTIONS:
            raise UserError(f"unknown direction {direction!r}: expected m2s or s2m")
        key = (DIRECTIONS.index(direction), zlib.crc32(pair.encode()))
        children = np.random.SeedSequence(int(seed), spawn_key=key).spawn(4)
        gens = [np.random.Generator(np.random.PCG64(c)) for c in children]
        return cls(*gens)


@cython.dataclasses.dataclass
class DrawResult:
    """Full outcome of one :func:`draw_detailed` call.

    Attributes:
        state: New channel state.
        release_ns: Release times [ns]; empty = lost, two entries = duplicated.
        delay_ns: Drawn delay of each copy after the ``min_delay_s`` clamp, before the FIFO
            clamp [ns]; for a lost message, the delay it would have had.
        lost: Whether the message was dropped.
    """

    state: ChannelState
    release_ns: tuple
    delay_ns: tuple
    lost: bool


@cython.ccall
def _sample_delay_s(
    model: DelayModel,
    state: ChannelState,
    t_in_ns: Int,
    rng: np.random.Generator,
    normals: NormalBlocks,
) -> tuple:
    """Return (delay_s unclamped, new AR(1) value or None); ``normals`` draws from ``rng``."""
    if isinstance(model, GaussianDelay):
        return model.mean_s + model.std_s * normals.draw(), None
    if isinstance(model, ConstantDelay):
        return model.delay_s, None
    if isinstance(model, UniformDelay):
        return float(rng.uniform(model.low_s, model.high_s)), None
    if isinstance(model, Ar1Delay):
        eps = normals.draw()
        if state.ar1_last_s is None or state.ar1_last_ns is None:
            value = model.mean_s + model.std_s * eps
        else:
            dt_s = max(0, t_in_ns - state.ar1_last_ns) / NS_PER_S
            a = math.exp(-dt_s / model.tau_s)
            value = (
                model.mean_s
                + a * (state.ar1_last_s - model.mean_s)
                + math.sqrt(1.0 - a * a) * model.std_s * eps
            )
        return value, value
    start_ns = t_in_ns if state.start_ns is None else state.start_ns
    value = trace_delay_s(model, (t_in_ns - start_ns) / NS_PER_S)
    if model.std_s > 0.0:
        value += model.std_s * normals.draw()
    return value, None


@cython.ccall
def _to_ns(delay_s: float, min_delay_s: float) -> Int:
    return round(max(delay_s, min_delay_s) * NS_PER_S)


@cython.ccall
def draw_detailed(
    profile: Profile, state: ChannelState, t_in_ns: Int, rngs: ChannelRngs
) -> DrawResult:
    """Decide the fate of one message entering the channel.

    Args:
        profile: The direction's profile (or scenario).
        state: The direction's state before this message.
        t_in_ns: Arrival time of the message at the channel [ns].
        rngs: The direction's random streams.

    Returns:
        The new state, release times, drawn delays and the loss flag.
    """
    if isinstance(profile, Scenario):
        return _draw_scenario(profile, state, t_in_ns, rngs)
    model = profile.delay
    replay_lost = False
    if isinstance(model, ReplayDelay):
        n = state.drawn
        d_ns = model.delays_ns[n] if n < len(model.delays_ns) else -1
        replay_lost = d_ns < 0
        delay_s, ar1_value = max(d_ns, 0) / NS_PER_S, None
        delays = [max(d_ns, round(profile.min_delay_s * NS_PER_S), 0)]
    else:
        delay_s, ar1_value = _sample_delay_s(model, state, t_in_ns, rngs.delay, rngs.delay_normals)
        delays = [_to_ns(delay_s, profile.min_delay_s)]
    start_ns = t_in_ns if state.start_ns is None else state.start_ns
    ar1_last_s, ar1_last_ns = state.ar1_last_s, state.ar1_last_ns
    if ar1_value is not None:
        ar1_last_s, ar1_last_ns = ar1_value, t_in_ns

    ge_bad = state.ge_bad
    lost = replay_lost
    loss = profile.loss
    if loss is None:
        pass
    elif isinstance(loss, BernoulliLoss):
        lost = float(rngs.loss.random()) < loss.probability or lost
    elif isinstance(loss, GilbertElliottLoss):
        u_loss, u_move = rngs.loss.random(2)
        lost = float(u_loss) < (loss.loss_bad if ge_bad else loss.loss_good) or lost
        ge_bad = float(u_move) >= loss.r if ge_bad else float(u_move) < loss.p

    # The coin is flipped for every message so loss does not shift the duplication sequence.
    duplicated = (
        profile.duplicate_probability > 0.0
        and float(rngs.duplicate.random()) < profile.duplicate_probability
    )
    if duplicated and not lost:
        dup_s = _duplicate_delay_s(model, state, t_in_ns, rngs, delay_s)
        delays.append(_to_ns(dup_s, profile.min_delay_s))

    last_release_ns = state.last_release_ns
    releases: tuple[int, ...] = ()
    if not lost:
        out = []
        for d_ns in delays:
            release = t_in_ns + d_ns
            if (
                profile.ordering == "fifo"
                and last_release_ns is not None
                and release < last_release_ns
            ):
                release = last_release_ns
            if last_release_ns is None or release > last_release_ns:
                last_release_ns = release
            out.append(release)
        releases = tuple(out)
    new_state = ChannelState(
        start_ns, ar1_last_s, ar1_last_ns, ge_bad, last_release_ns, state.drawn + 1
    )
    return DrawResult(new_state, releases, tuple(delays), lost)


def _draw_scenario(
    scenario: Scenario, state: ChannelState, t_in_ns: Int, rngs: ChannelRngs
) -> DrawResult:
    """One message under a scenario: the draw of its phase's profile."""
    start_ns = t_in_ns if state.start_ns is None else state.start_ns
    i = scenario_phase(scenario, (t_in_ns - start_ns) / NS_PER_S)
    inner = state if state.inner is None else state.inner
    if i != state.phase:
        inner = inner.after_profile_change()
    res = draw_detailed(scenario.phases[i].profile, inner, t_in_ns, rngs)
    new_state = ChannelState(start_ns, None, None, False, None, state.drawn + 1, i, res.state)
    return DrawResult(new_state, res.release_ns, res.delay_ns, res.lost)


def _duplicate_delay_s(
    model: DelayModel,
    state: ChannelState,
    t_in_ns: int,
    rngs: ChannelRngs,
    original_s: float,
) -> float:
    if isinstance(model, ConstantDelay | TraceDelay | ReplayDelay):
        return original_s
    return _sample_delay_s(
        model, state, t_in_ns, rngs.duplicate_delay, rngs.duplicate_delay_normals
    )[0]


def draw(
    profile: Profile, state: ChannelState, t_in_ns: int, rngs: ChannelRngs
) -> tuple[ChannelState, tuple[int, ...]]:
    """Core channel step: release times of one message.

    Args:
        profile: The direction's profile (or scenario).
        state: The direction's state before this message.
        t_in_ns: Arrival time of the message at the channel [ns].
        rngs: The direction's random streams.

    Returns:
        ``(new_state, release_times_ns)``; an empty tuple means lost, two entries mean
        duplicated.
    """
    result = draw_detailed(profile, state, t_in_ns, rngs)
    return result.state, result.release_ns


# --------------------------------------------------------------------------- delay line


@cython.cclass
class DelayLine:
    """Bounded min-heap of items keyed by release time.

    Ties release in insertion order. Overflow policy: drop-newest (the item being pushed
    is rejected and counted in :attr:`dropped`); already scheduled items keep their
    promise.

    Args:
        capacity: Maximum number of held items.
    """

    capacity: Int
    dropped: Int
    _heap: list
    _counter: Int

    def __init__(self, capacity: int = DEFAULT_CAPACITY) -> None:
        if capacity < 1:
            raise UserError(f"delay line capacity must be >= 1, got {capacity!r}")
        self.capacity = capacity
        self.dropped = 0
        self._heap = []
        self._counter = 0

    @cython.ccall
    def push(self, release_ns: Int, item: Any) -> bool:
        """Schedule an item; return False (and count a drop) when full."""
        if len(self._heap) >= self.capacity:
            self.dropped += 1
            return False
        heappush(self._heap, (release_ns, self._counter, item))
        self._counter += 1
        return True

    @cython.ccall
    def pop_due_entries(self, now_ns: Int) -> list:
        """Remove and return ``(release_ns, item)`` with ``release_ns <= now_ns``, in order."""
        heap = self._heap
        out = []
        while heap and heap[0][0] <= now_ns:
            release_ns, _, item = heappop(heap)
            out.append((release_ns, item))
        return out

    def next_release_ns(self) -> int | None:
        """Release time of the head item [ns], or None when empty."""
        return self._heap[0][0] if self._heap else None

    def __len__(self) -> int:
        return len(self._heap)


# --------------------------------------------------------------------------- bounds

# Gaussian-like delays are bounded at mean + this many standard deviations. [-]
DELAY_BOUND_SIGMAS = 4.0


def delay_upper_bound_s(profile: Profile) -> float:
    """Upper bound of the one-way delay a profile produces (Gaussian: mean + 4 sigma). [s]

    A scenario's is the largest of its phases'.
    """
    if isinstance(profile, Scenario):
        return max(delay_upper_bound_s(p.profile) for p in profile.phases)
    d = profile.delay
    if isinstance(d, ConstantDelay):
        bound = d.delay_s
    elif isinstance(d, GaussianDelay | Ar1Delay):
        bound = d.mean_s + DELAY_BOUND_SIGMAS * d.std_s
    elif isinstance(d, UniformDelay):
        bound = d.high_s
    elif isinstance(d, TraceDelay):
        bound = max(d.delays_s) + DELAY_BOUND_SIGMAS * d.std_s
    elif isinstance(d, ReplayDelay):
        bound = d.bound_s
    else:  # pragma: no cover - exhaustive over DelayModel
        raise TypeError(f"unknown delay model {d!r}")
    return max(bound, profile.min_delay_s)
