r"""Delay channel models shared by the simulator and the ``teleop-netem`` relay.

The seed paper (Dikyar et al., IECON 2010, Sec. VI) delays each direction of the
bilateral link by a normally distributed random variable with mean 0.5 s and standard
deviation 0.025 s (the channel delays :math:`T_1(t)` master to slave and :math:`T_2(t)`
slave to master of eqs. (37)-(38)). This module draws such delays per message, together
with the other profiles of ``../shared/reference/netem.md`` (constant, uniform, AR(1)
correlated Gaussian with exact marginal, trace driven), loss (Bernoulli, Gilbert-Elliott),
duplication and an ordering policy.

Everything here is pure: time comes in as integer nanoseconds, randomness as
``numpy.random.Generator`` objects (:class:`ChannelRngs`), and state is an immutable
:class:`ChannelState` returned by :func:`draw`. The simulator drives :class:`DelayLine`
with simulated time, the relay with its release thread; both call the same functions.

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
  duplication never changes the delay sequence (independent streams, netem.md Sec. 8.7).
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
  (+40 ms at 1 kHz, netem.md Sec. 1.4).
* Traces (CSV header ``t_s,delay_s`` or ``t_s,delay_ms``; ``t_s`` strictly increasing, time
  since the channel's first message): ``hold`` (default) uses the last row at or before
  ``t``, ``linear`` interpolates between rows; before the first row the first delay
  applies. ``loop`` (default) wraps time modulo the last row's ``t_s``, so the last row
  closes the cycle (repeat the first delay there for a seamless loop); ``once`` holds the
  last delay after the end.
"""

from __future__ import annotations

import bisect
import csv
import math
import tomllib
import zlib
from collections.abc import Mapping
from dataclasses import dataclass, field
from heapq import heappop, heappush
from pathlib import Path
from typing import Any, Literal

import numpy as np

from common.errors import UserError
from common.frozen import Frozen, Int

Ordering = Literal["independent", "fifo"]
Direction = Literal["m2s", "s2m"]

ORDERINGS: tuple[str, ...] = ("independent", "fifo")
DIRECTIONS: tuple[str, ...] = ("m2s", "s2m")
DEFAULT_SPEC = "gaussian:0.5,0.025"
DEFAULT_PAIR = "default"
# Default DelayLine bound: 10x the netem.md Sec. 8.4 minimum (1 kHz x (0.5 + 6 x 0.025) s).
DEFAULT_CAPACITY = 8192

_NS_PER_S = 1_000_000_000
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
    """Delay read from a ``(t_s, delay_s)`` series, evaluated at the arrival time."""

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

    def __post_init__(self) -> None:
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
        values = np.asarray([d for d in model.delays_ns if d >= 0], dtype=float) / _NS_PER_S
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


class ChannelState(Frozen):
    """Immutable state of one channel direction (cheap on the hot path, see common.frozen).

    Attributes:
        start_ns: Time of the first message (trace origin) [ns]; None before it.
        ar1_last_s: Last unclamped AR(1) value [s]; None before the first AR(1) draw.
        ar1_last_ns: Arrival time of that draw [ns].
        ge_bad: Gilbert-Elliott state (True = Bad).
        last_release_ns: Latest release time scheduled so far (FIFO clamp) [ns].
        drawn: Messages drawn so far (index of the next one, for ReplayDelay).
    """

    _fields = ("start_ns", "ar1_last_s", "ar1_last_ns", "ge_bad", "last_release_ns", "drawn")

    def __init__(
        self,
        start_ns: int | None = None,
        ar1_last_s: float | None = None,
        ar1_last_ns: int | None = None,
        ge_bad: bool = False,
        last_release_ns: int | None = None,
        drawn: Int = 0,
    ) -> None:
        self.start_ns = start_ns
        self.ar1_last_s = ar1_last_s
        self.ar1_last_ns = ar1_last_ns
        self.ge_bad = ge_bad
        self.last_release_ns = last_release_ns
        self.drawn = drawn

    def after_profile_change(self) -> ChannelState:
        """State to continue with after a profile swap.

        Keeps the FIFO clamp (new messages in ``fifo`` mode wait behind in-flight ones)
        and the Gilbert-Elliott state; restarts the AR(1) process and the trace clock
        at the next message.
        """
        return ChannelState(ge_bad=self.ge_bad, last_release_ns=self.last_release_ns)


class NormalBlocks:
    """Standard normal draws of one generator, taken from it in blocks.

    numpy fills an array with exactly the values that as many ``standard_normal()`` calls
    return, so the draws are those of one scalar call each, at a fraction of the cost. The
    generator runs up to one block ahead; that is seen only by other kinds of draws from
    it (after a swap to a uniform delay profile, the uniform draws start after the block).

    Args:
        rng: The generator (owned by this object from now on for normal draws).
    """

    def __init__(self, rng: np.random.Generator) -> None:
        self.rng = rng
        self._block: list[float] = []
        self._next = 0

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


class DrawResult(Frozen):
    """Full outcome of one :func:`draw_detailed` call.

    Attributes:
        state: New channel state.
        release_ns: Release times [ns]; empty = lost, two entries = duplicated.
        delay_ns: Drawn delay of each copy after the ``min_delay_s`` clamp, before the FIFO
            clamp [ns]; for a lost message, the delay it would have had.
        lost: Whether the message was dropped.
    """

    _fields = ("state", "release_ns", "delay_ns", "lost")

    def __init__(
        self,
        state: ChannelState,
        release_ns: tuple[int, ...],
        delay_ns: tuple[int, ...],
        lost: bool,
    ) -> None:
        self.state = state
        self.release_ns = release_ns
        self.delay_ns = delay_ns
        self.lost = lost


def _sample_delay_s(
    model: DelayModel,
    state: ChannelState,
    t_in_ns: Int,
    rng: np.random.Generator,
    normals: NormalBlocks,
) -> tuple[float, float | None]:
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
            dt_s = max(0, t_in_ns - state.ar1_last_ns) / _NS_PER_S
            a = math.exp(-dt_s / model.tau_s)
            value = (
                model.mean_s
                + a * (state.ar1_last_s - model.mean_s)
                + math.sqrt(1.0 - a * a) * model.std_s * eps
            )
        return value, value
    start_ns = t_in_ns if state.start_ns is None else state.start_ns
    return trace_delay_s(model, (t_in_ns - start_ns) / _NS_PER_S), None


def _to_ns(delay_s: float, min_delay_s: float) -> int:
    return round(max(delay_s, min_delay_s) * _NS_PER_S)


def draw_detailed(
    profile: ChannelProfile, state: ChannelState, t_in_ns: Int, rngs: ChannelRngs
) -> DrawResult:
    """Decide the fate of one message entering the channel.

    Args:
        profile: The direction's profile.
        state: The direction's state before this message.
        t_in_ns: Arrival time of the message at the channel [ns].
        rngs: The direction's random streams.

    Returns:
        The new state, release times, drawn delays and the loss flag.
    """
    model = profile.delay
    replay_lost = False
    if isinstance(model, ReplayDelay):
        n = state.drawn
        d_ns = model.delays_ns[n] if n < len(model.delays_ns) else -1
        replay_lost = d_ns < 0
        delay_s, ar1_value = max(d_ns, 0) / _NS_PER_S, None
        delays = [max(d_ns, round(profile.min_delay_s * _NS_PER_S), 0)]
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
    profile: ChannelProfile, state: ChannelState, t_in_ns: int, rngs: ChannelRngs
) -> tuple[ChannelState, tuple[int, ...]]:
    """Core channel step: release times of one message.

    Args:
        profile: The direction's profile.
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


class DelayLine:
    """Bounded min-heap of items keyed by release time.

    Ties release in insertion order. Overflow policy: drop-newest (the item being pushed
    is rejected and counted in :attr:`dropped`); already scheduled items keep their
    promise.

    Args:
        capacity: Maximum number of held items.
    """

    def __init__(self, capacity: int = DEFAULT_CAPACITY) -> None:
        if capacity < 1:
            raise UserError(f"delay line capacity must be >= 1, got {capacity!r}")
        self.capacity = capacity
        self.dropped = 0
        self._heap: list[tuple[int, int, Any]] = []
        self._counter = 0

    def push(self, release_ns: Int, item: Any) -> bool:
        """Schedule an item; return False (and count a drop) when full."""
        if len(self._heap) >= self.capacity:
            self.dropped += 1
            return False
        heappush(self._heap, (release_ns, self._counter, item))
        self._counter += 1
        return True

    def pop_due_entries(self, now_ns: Int) -> list[tuple[int, Any]]:
        """Remove and return ``(release_ns, item)`` with ``release_ns <= now_ns``, in order."""
        heap = self._heap
        out = []
        while heap and heap[0][0] <= now_ns:
            release_ns, _, item = heappop(heap)
            out.append((release_ns, item))
        return out

    def pop_due(self, now_ns: int) -> list[Any]:
        """Remove and return the items due at ``now_ns`` [ns], in release order."""
        return [item for _, item in self.pop_due_entries(now_ns)]

    def next_release_ns(self) -> int | None:
        """Release time of the head item [ns], or None when empty."""
        return self._heap[0][0] if self._heap else None

    def __len__(self) -> int:
        return len(self._heap)


# --------------------------------------------------------------------------- receiver rule


def is_newer(newest_seq: int | None, seq: int) -> bool:
    """Receiver rule: accept a message only if it is newer than the newest accepted one.

    Args:
        newest_seq: Sequence number of the newest accepted message, None if none yet.
        seq: Sequence number of the arriving message.

    Returns:
        True when ``seq`` should be applied.
    """
    return newest_seq is None or seq > newest_seq


def keep_newest(newest_seq: int | None, seq: int) -> tuple[bool, int | None]:
    """Apply :func:`is_newer` and return ``(accepted, new_newest_seq)``."""
    if is_newer(newest_seq, seq):
        return True, seq
    return False, newest_seq


# --------------------------------------------------------------------------- parsing

_SPEC_FORMS = {
    "constant": "constant:DELAY_S",
    "gaussian": "gaussian:MEAN_S,STD_S",
    "uniform": "uniform:LOW_S,HIGH_S",
    "ar1": "ar1:MEAN_S,STD_S,TAU_S",
    "trace": "trace:PATH.csv[,hold|linear][,loop|once]",
}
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


def parse_delay_model(text: str, base_dir: Path | None = None) -> DelayModel:
    """Parse the delay part of a SPEC (``gaussian:0.5,0.025`` etc.).

    Args:
        text: The delay spec.
        base_dir: Directory that relative trace paths are resolved against (default: cwd).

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
    except UserError as exc:
        if str(exc).startswith("bad delay spec"):
            raise
        raise UserError(f"bad delay spec {text!r}: {exc}") from None
    return _parse_trace_spec(text, body, base_dir)


def _parse_trace_spec(text: str, body: str, base_dir: Path | None) -> TraceDelay:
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
    times, delays = load_trace_csv(path)
    return TraceDelay(times, delays, interpolation, end, str(path))


def load_trace_csv(path: Path | str) -> tuple[tuple[float, ...], tuple[float, ...]]:
    """Read a delay trace CSV with header ``t_s,delay_s`` (or ``t_s,delay_ms``).

    Args:
        path: CSV file. Blank lines and lines starting with ``#`` are skipped.

    Returns:
        ``(times_s, delays_s)`` [s].
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise UserError(f"trace file {str(path)!r} not found") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise UserError(f"cannot read trace file {str(path)!r}: {exc}") from None
    rows = [
        (n, row)
        for n, row in enumerate(csv.reader(text.splitlines()), start=1)
        if row and any(c.strip() for c in row) and not row[0].lstrip().startswith("#")
    ]
    if not rows:
        raise UserError(f"trace file {str(path)!r} is empty")
    header = [c.strip() for c in rows[0][1]]
    if header == ["t_s", "delay_s"]:
        scale = 1.0
    elif header == ["t_s", "delay_ms"]:
        scale = 1e-3
    else:
        raise UserError(
            f"trace file {str(path)!r} line {rows[0][0]}: expected header t_s,delay_s "
            f"(or t_s,delay_ms), got {','.join(header)!r}"
        )
    times: list[float] = []
    delays: list[float] = []
    for n, row in rows[1:]:
        where = f"trace file {str(path)!r} line {n}"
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
        raise UserError(f"trace file {str(path)!r} has a header but no rows")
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
    table: Mapping[str, Any], where: str, base_dir: Path | None
) -> ChannelProfile:
    unknown = sorted(set(table) - set(_PROFILE_KEYS))
    if unknown:
        raise UserError(
            f"{where}: unknown key {unknown[0]!r} (allowed: {', '.join(_PROFILE_KEYS)})"
        )
    kwargs: dict[str, Any] = {}
    try:
        if "delay" in table:
            kwargs["delay"] = parse_delay_model(_as_str(table["delay"], "delay"), base_dir)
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


def parse_delay_spec(text: str) -> ChannelProfile:
    """Parse a SPEC string into a profile.

    Args:
        text: ``MODEL:ARGS`` optionally followed by ``;key=value`` options (keys
            ``ordering``, ``loss``, ``duplicate``, ``min_delay_s``), for example
            ``gaussian:0.5,0.025;ordering=fifo;loss=bernoulli:0.01``.

    Returns:
        The profile.
    """
    if not isinstance(text, str) or not text.strip():
        raise UserError(f"bad delay spec {text!r}: empty")
    head, *opts = text.split(";")
    table: dict[str, Any] = {"delay": head}
    for opt in opts:
        key, sep, value = opt.partition("=")
        key = key.strip()
        if not sep or not key:
            raise UserError(f"bad delay spec {text!r}: option {opt.strip()!r} is not key=value")
        if key == "delay" or key in table:
            raise UserError(f"bad delay spec {text!r}: repeated option {key!r}")
        table[key] = value.strip()
    return _profile_from_table(table, f"bad delay spec {text.strip()!r}", None)


def load_profile_file(path: Path | str) -> tuple[ChannelProfile, ChannelProfile]:
    """Load a TOML profile file with ``[both]``, ``[m2s]`` and/or ``[s2m]`` tables.

    ``[both]`` applies to both directions; ``[m2s]``/``[s2m]`` override it key by key.
    Missing keys take the :class:`ChannelProfile` defaults (the paper's Gaussian delay).
    Relative trace paths are resolved against the TOML file's directory.

    Args:
        path: The ``.toml`` file.

    Returns:
        ``(m2s_profile, s2m_profile)``.
    """
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise UserError(f"profile file {str(path)!r} not found") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise UserError(f"cannot read profile file {str(path)!r}: {exc}") from None
    except tomllib.TOMLDecodeError as exc:
        raise UserError(f"profile file {str(path)!r}: bad TOML: {exc}") from None
    unknown = sorted(set(data) - {"both", "m2s", "s2m"})
    if unknown:
        raise UserError(
            f"profile file {str(path)!r}: unknown key {unknown[0]!r} (allowed: both, m2s, s2m)"
        )
    if not data:
        raise UserError(f"profile file {str(path)!r}: no [both], [m2s] or [s2m] table")
    for name, table in data.items():
        if not isinstance(table, dict):
            raise UserError(f"profile file {str(path)!r}: {name!r} must be a table")
    both = data.get("both", {})
    out = []
    for direction in DIRECTIONS:
        merged = {**both, **data.get(direction, {})}
        where = f"profile file {str(path)!r} [{direction}]"
        out.append(_profile_from_table(merged, where, path.parent))
    return out[0], out[1]


def parse_profile_argument(text: str) -> tuple[ChannelProfile, ChannelProfile]:
    """Parse a ``--delay`` argument: a SPEC or a path ending in ``.toml``.

    Args:
        text: The argument.

    Returns:
        ``(m2s_profile, s2m_profile)``; a SPEC gives the same profile both ways.
    """
    if isinstance(text, str) and text.strip().lower().endswith(".toml"):
        return load_profile_file(text.strip())
    profile = parse_delay_spec(text)
    return profile, profile


# --------------------------------------------------------------------------- describe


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
    return f"trace:{model.path or '<inline>'},{model.interpolation},{model.end}"


def format_loss_spec(loss: LossModel | None) -> str:
    """Canonical spec string of a loss model (inverse of :func:`parse_loss`)."""
    if loss is None:
        return "none"
    if isinstance(loss, BernoulliLoss):
        return f"bernoulli:{_fmt(loss.probability)}"
    return f"gilbert:{_fmt(loss.p)},{_fmt(loss.r)},{_fmt(loss.loss_good)},{_fmt(loss.loss_bad)}"


def format_spec(profile: ChannelProfile) -> str:
    """One-line SPEC of a profile (parseable by :func:`parse_delay_spec`, except inline traces)."""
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


def describe(profile: ChannelProfile) -> dict[str, Any]:
    """JSON-able description of a profile (for logs, MCAP and the wire).

    Args:
        profile: The profile.

    Returns:
        A dict that :func:`profile_from_dict` turns back into an equal profile. Traces
        carry their rows, so the file is not needed to rebuild them.
    """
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


def profile_from_dict(data: Mapping[str, Any]) -> ChannelProfile:
    """Inverse of :func:`describe` (the ``spec`` entry is ignored).

    Args:
        data: A dict as produced by :func:`describe`.

    Returns:
        The profile.
    """
    if not isinstance(data, Mapping):
        raise UserError(f"profile must be an object, got {type(data).__name__}")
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
            d.get("path", ""),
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
