"""Wire and log format of teleop messages: CDR (XCDR1, little endian) with ``ros2msg`` schemas.

The bytes a station publishes over Zenoh are the bytes the recorder stores in MCAP
(message encoding ``cdr``, schema encoding ``ros2msg``), so Foxglove decodes and plots
them without a plugin.

Layout of every payload: the 4-byte encapsulation header ``00 01 00 00`` (CDR_LE, no
options), then the fields in declaration order. Every field is 8 bytes wide (``int64``,
``uint64``, ``float64``, fixed ``float64[2]``; fixed arrays carry no length prefix), so
XCDR1 alignment never inserts padding and one precompiled :class:`struct.Struct` packs a
whole message.

Declaring a message type: a frozen record (``@cython.dataclasses.dataclass(frozen=True)``,
see :mod:`common.records`) deriving from :class:`Message`, whose fields are annotated with
the wire aliases :data:`Int64`, :data:`UInt64`, :data:`Float64`, :data:`Vec2`, in wire
order. :func:`message_spec` derives the field table ``[(name, ros2 type)]``, the
``struct.Struct``, the ``ros2msg`` schema text and generated ``encode``/``decode``
functions (a :class:`MessageSpec`); ``spec_of(cls)`` returns it. Add the class to
:data:`MESSAGE_TYPES` and, if it travels on a topic, to :func:`topics`. The core builds
these records every period (compiled: a C struct each), so the simulator and the
stations pass the same messages.

Arrays are stored as tuples of Python floats (``tuple[float, float]``): tuples keep the
record hashable and comparable, and :meth:`Message.decode` produces them. ``encode``
accepts any length-2 sequence of floats, including a numpy array of shape (2,); ``tuple(q)``
or ``q.tolist()`` gives a value that compares equal after a round trip. Use
``numpy.asarray(msg.q_rad)`` to get an array back.

Decoding is strict about form and silent about meaning: a wrong Python type, a wrong
length or a wrong header raises :class:`MessageError`; NaN, infinities and odd
sequence numbers are decoded as they are and judged by the receiver. Every current
type has a distinct size, so bytes of one type handed to another type's ``decode`` are
rejected by their length.

Cost (2-vCPU VM, CPython 3.11; ``benchmarks/bench_messages.py``): encode 0.4-0.7 µs,
decode 0.8-1.4 µs per message (Command 0.4 / 0.9 µs, MasterState 0.7 / 1.4 µs). A
numpy array in an array field adds ≈ 0.35 µs to encode. Decoding bypasses the
record's constructor.
"""

from __future__ import annotations

import struct
from collections.abc import Callable, Mapping
from dataclasses import dataclass, fields
from types import MappingProxyType
from typing import Annotated, Any, TypeVar

import cython

from common.errors import UserError

__all__ = [
    "CDR_LE_HEADER",
    "COMMAND_FLAG_SLAVE_DOB",
    "COMMAND_FLAG_SLAVE_RFOB",
    "COMMAND_FLAG_STATE_REF",
    "COMMAND_FLAG_TDPA",
    "COMMAND_FLAG_WAVE",
    "DIRECTION_M2S",
    "DIRECTION_S2M",
    "FEEDBACK_FLAG_GAP_STOP",
    "FEEDBACK_FLAG_REENGAGING",
    "FEEDBACK_FLAG_TORQUE_LIMITED",
    "FEEDBACK_FLAG_WATCHDOG_HOLD",
    "MASTER_FLAG_COMMAND_GAP",
    "MASTER_FLAG_FEEDBACK_GAP",
    "MESSAGE_ENCODING",
    "MESSAGE_TYPES",
    "NO_SEQ",
    "SCHEMA_ENCODING",
    "Command",
    "Feedback",
    "Float64",
    "Int64",
    "MasterState",
    "Message",
    "MessageError",
    "PlayoutState",
    "MessageSpec",
    "RelayRecord",
    "SlaveState",
    "TopicKeys",
    "UInt64",
    "Vec2",
    "by_schema_name",
    "keys",
    "message_spec",
    "spec_of",
    "topics",
    "validate_pair",
]

#: Encapsulation header of XCDR1 little endian (``CDR_LE``) with zero options.
CDR_LE_HEADER = b"\x00\x01\x00\x00"
#: MCAP message encoding of every message type here.
MESSAGE_ENCODING = "cdr"
#: MCAP schema encoding of every message type here.
SCHEMA_ENCODING = "ros2msg"
#: Package part of the schema names (``teleop_msgs/msg/Command``).
SCHEMA_PACKAGE = "teleop_msgs"

# Wire aliases: the Python type for type checkers, the ROS 2 type for the schema.
Int64 = Annotated[int, "int64"]
UInt64 = Annotated[int, "uint64"]
Float64 = Annotated[float, "float64"]
Vec2 = Annotated[tuple[float, float], "float64[2]"]

# ROS 2 type -> struct codes.
_WIRE_TYPES: Mapping[str, str] = MappingProxyType(
    {"int64": "q", "uint64": "Q", "float64": "d", "float64[2]": "2d"}
)
# Wire alias (as written in a field annotation) -> ROS 2 type.
_ALIASES: Mapping[str, str] = MappingProxyType(
    {"Int64": "int64", "UInt64": "uint64", "Float64": "float64", "Vec2": "float64[2]"}
)

#: ``Command.flags`` bit 0: the slave runs its disturbance observer.
COMMAND_FLAG_SLAVE_DOB = 1 << 0
#: ``Command.flags`` bit 1: the slave compensates only its model's terms (its DOB minus the
#: reaction force observer's external torque), so the environment acts on it, and reports
#: the external force.
COMMAND_FLAG_SLAVE_RFOB = 1 << 1
#: ``Command.flags`` bit 2: the slave runs the wave-variable port.
COMMAND_FLAG_WAVE = 1 << 2
#: ``Command.flags`` bit 3: the slave runs the TDPA port (passivity observer and controller).
COMMAND_FLAG_TDPA = 1 << 3
#: ``Command.flags`` bit 4: ``q_ref_rad``, ``dq_ref_rad_s`` are the method's estimate of the
#: slave's state when the command applies: the slave follows it with the command's gains
#: (the predictors' follower, zero for the paper's slave) and returns to it when it
#: re-engages after a gap.
COMMAND_FLAG_STATE_REF = 1 << 4
#: ``Feedback.flags`` bit 0: the slave's watchdog holds (commands too old).
FEEDBACK_FLAG_WATCHDOG_HOLD = 1 << 0
#: ``Feedback.flags`` bit 1: the applied torque was clipped to the limit.
FEEDBACK_FLAG_TORQUE_LIMITED = 1 << 1
#: ``Feedback.flags`` bit 2: the command playout is in a gap; the slave's stop law runs.
FEEDBACK_FLAG_GAP_STOP = 1 << 2
#: ``Feedback.flags`` bit 3: the slave is blending from its stop law back to the commands.
FEEDBACK_FLAG_REENGAGING = 1 << 3
#: ``MasterState.flags`` bit 0: the feedback playout is in a gap (no new slave state).
MASTER_FLAG_FEEDBACK_GAP = 1 << 0
#: ``MasterState.flags`` bit 1: the slave reports a command gap (its stop law runs).
MASTER_FLAG_COMMAND_GAP = 1 << 1
#: ``RelayRecord.direction`` values.
DIRECTION_M2S = 0
DIRECTION_S2M = 1
#: Sequence number meaning "none yet" in signed ``*_seq`` echo fields.
NO_SEQ = -1


class MessageError(ValueError):
    """Bytes that are not a valid encoding of a message type (one-line reason)."""


@dataclass(frozen=True)
class MessageSpec:
    """Everything derived from one message declaration.

    Attributes:
        cls: The message dataclass.
        schema_name: ROS 2 type name, e.g. ``teleop_msgs/msg/Command``.
        fields: Field table ``((name, ros2 type), ...)`` in wire order.
        wire_struct: Precompiled ``struct.Struct`` of header plus fields.
        size: Encoded size [bytes], header included.
        schema_text: ``ros2msg`` schema (one ``type name`` line per field).
        encode: ``encode(msg) -> bytes``.
        decode: ``decode(data) -> msg``.
    """

    cls: type
    schema_name: str
    fields: tuple[tuple[str, str], ...]
    wire_struct: struct.Struct
    size: int
    schema_text: str
    encode: Callable[[Any], bytes]
    decode: Callable[[Any], Any]

    @property
    def schema_data(self) -> bytes:
        """Schema text as UTF-8, as stored in the MCAP Schema record."""
        return self.schema_text.encode()


M = TypeVar("M", bound="Message")


@cython.cclass
class Message:
    """Base of all message types: CDR encoding and decoding through :func:`spec_of`."""

    def encode(self) -> bytes:
        """Encode to CDR bytes (header included).

        Raises:
            MessageError: A field has the wrong type, range or array length.
        """
        return _SPECS[type(self)].encode(self)

    @classmethod
    def decode(cls: type[M], data: bytes | bytearray | memoryview) -> M:
        """Decode CDR bytes produced by :meth:`encode`.

        Raises:
            MessageError: Wrong Python type, length or encapsulation header.
        """
        return _SPECS[cls].decode(data)


def _field_table(cls: type) -> tuple[tuple[str, str], ...]:
    table = []
    for f in fields(cls):
        ann = f.type if isinstance(f.type, str) else getattr(f.type, "__name__", "")
        ros2 = _ALIASES.get(ann.strip())
        if ros2 is None:
            raise TypeError(
                f"{cls.__name__}.{f.name}: annotate with Int64, UInt64, Float64 or Vec2"
            )
        table.append((f.name, ros2))
    return tuple(table)


def _compile(
    cls: type, table: tuple[tuple[str, str], ...], st: struct.Struct
) -> tuple[Callable[[Any], bytes], Callable[[Any], Any]]:
    """Generate straight-line encode/decode functions (as dataclasses does for ``__init__``)."""
    unpack_lines, pack_args, ctor_args = [], [], []
    for i, (name, ros2) in enumerate(table):
        if ros2 == "float64[2]":
            a, b = f"v{i}a", f"v{i}b"
            unpack_lines.append(f"    {a}, {b} = m.{name}")
            pack_args += [a, b]
            ctor_args.append(f"({a}, {b})")
        else:
            pack_args.append(f"m.{name}")
            ctor_args.append(f"v{i}")
    wire_vars = []
    for i, (_, ros2) in enumerate(table):
        wire_vars += [f"v{i}a", f"v{i}b"] if ros2 == "float64[2]" else [f"v{i}"]
    name = cls.__name__
    src = "\n".join(
        [
            "def encode(m):",
            "    try:",
            *["    " + line for line in unpack_lines],
            f"        return _pack(_HEADER, {', '.join(pack_args)})",
            "    except (struct.error, TypeError, ValueError, AttributeError) as e:",
            f"        raise MessageError(f'{name}: cannot encode: {{e}}') from None",
            "",
            "def decode(data):",
            "    try:",
            f"        h, {', '.join(wire_vars)} = _unpack(data)",
            "    except (struct.error, TypeError) as e:",
            "        raise MessageError(_why(data, e)) from None",
            "    if h != _HEADER:",
            f"        raise MessageError(f'{name}: bad CDR header {{bytes(h).hex()}}, "
            f"expected {CDR_LE_HEADER.hex()}')",
            f"    return _cls({', '.join(ctor_args)})",
        ]
    )

    def why(data: Any, err: Exception) -> str:
        if not isinstance(data, bytes | bytearray | memoryview):
            return f"{name}: expected bytes, got {type(data).__name__}"
        n = memoryview(data).nbytes
        if n != st.size:
            return f"{name}: expected {st.size} bytes, got {n}"
        return f"{name}: cannot decode: {err}"

    namespace: dict[str, Any] = {
        "struct": struct,
        "MessageError": MessageError,
        "_pack": st.pack,
        "_unpack": st.unpack,
        "_HEADER": CDR_LE_HEADER,
        "_cls": cls,
        "_why": why,
    }
    exec(compile(src, f"<teleop message {name}>", "exec"), namespace)  # noqa: S102
    return namespace["encode"], namespace["decode"]


def message_spec(cls: type, name: str) -> MessageSpec:
    """Derive the wire description of a message record.

    Args:
        cls: The record class (fields annotated with the wire aliases, in wire order).
        name: Message name without package, e.g. ``"Command"`` for
            ``teleop_msgs/msg/Command``.
    """
    table = _field_table(cls)
    st = struct.Struct("<4s" + "".join(_WIRE_TYPES[t] for _, t in table))
    assert st.size == len(CDR_LE_HEADER) + 8 * sum(  # noqa: S101
        2 if t == "float64[2]" else 1 for _, t in table
    ), "padding would break XCDR1 alignment"
    encode_fn, decode_fn = _compile(cls, table, st)
    return MessageSpec(
        cls=cls,
        schema_name=f"{SCHEMA_PACKAGE}/msg/{name}",
        fields=table,
        wire_struct=st,
        size=st.size,
        schema_text="".join(f"{t} {n}\n" for n, t in table),
        encode=encode_fn,
        decode=decode_fn,
    )


@cython.dataclasses.dataclass(frozen=True)
class Command(Message):
    """Master → slave. Slave law: ``tau = tau_nm + kp*(q_ref - q) + kd*(dq_ref - dq)``.

    The wave and TDPA slaves run their port on it instead (``flags``), see
    :mod:`common.station.slave`.
    """

    # Sender monotonic time [ns].
    stamp_ns: Int64
    # Random id of this master run, tells a restarted master apart.
    epoch: UInt64
    # Master step index.
    seq: UInt64
    # Feed-forward torque [N·m].
    tau_nm: Vec2
    # Position reference [rad].
    q_ref_rad: Vec2
    # Velocity reference [rad/s].
    dq_ref_rad_s: Vec2
    # Position gain [N·m/rad].
    kp_nm_per_rad: Vec2
    # Velocity gain [N·m·s/rad].
    kd_nms_per_rad: Vec2
    # Bit 0: COMMAND_FLAG_SLAVE_DOB, 1: _SLAVE_RFOB, 2: _WAVE, 3: _TDPA, 4: _STATE_REF.
    flags: UInt64
    # Wave variable u_m of the wave method [sqrt(N·m·rad/s)], and its impedance b per
    # joint [N·m·s/rad] (0 otherwise).
    wave_u: Vec2
    wave_b_nms_per_rad: Vec2
    # TDPA: energy that entered the network at the master so far [J] (0 otherwise).
    energy_j: Float64


@cython.dataclasses.dataclass(frozen=True)
class Feedback(Message):
    """Slave → master; echoes the command applied when ``q`` was sampled."""

    # Sender monotonic time [ns].
    stamp_ns: Int64
    # Random id of this slave run.
    epoch: UInt64
    # Slave step index.
    seq: UInt64
    # Seq of the command being applied, NO_SEQ (-1) if none yet.
    cmd_seq: Int64
    # That command's stamp_ns [ns] (master clock).
    cmd_stamp_ns: Int64
    # That command's epoch.
    cmd_epoch: UInt64
    # Playout position of the command applied: cmd_seq plus the fraction of the blend
    # toward the next one received; -1 if none.
    cmd_pos: Float64
    # Joint position [rad].
    q_rad: Vec2
    # Joint velocity [rad/s].
    dq_rad_s: Vec2
    # Torque applied, DOB included [N·m].
    tau_nm: Vec2
    # Slave DOB estimate: dynamics beyond the nominal model, contact included [N·m].
    tau_dis_hat_nm: Vec2
    # Bit 0: FEEDBACK_FLAG_WATCHDOG_HOLD, bit 1: FEEDBACK_FLAG_TORQUE_LIMITED, bit 2:
    # FEEDBACK_FLAG_GAP_STOP, bit 3: FEEDBACK_FLAG_REENGAGING.
    flags: UInt64
    # Handle position [m].
    x_m: Vec2
    # The slave's estimate of the environment's torque on its joints and force on its
    # handle (reaction force observer or sensor; 0 unless the command asks) [N·m], [N].
    tau_ext_hat_nm: Vec2
    f_ext_hat_n: Vec2
    # Wave variable v_s of the wave method [sqrt(N·m·rad/s)] (0 otherwise).
    wave_v: Vec2
    # TDPA: energy that entered the network at the slave so far [J] (0 otherwise).
    energy_j: Float64


@cython.dataclasses.dataclass(frozen=True)
class MasterState(Message):
    """Master internal state, one per control step (log only)."""

    stamp_ns: Int64
    seq: UInt64
    q_rad: Vec2
    dq_rad_s: Vec2
    # Operator reference [rad].
    q_ref_rad: Vec2
    # Handle position [m].
    x_m: Vec2
    # Reference handle position [m].
    x_ref_m: Vec2
    # Predicted slave position [rad] and velocity [rad/s].
    p_e_rad: Vec2
    w_e_rad_s: Vec2
    # Latest delayed slave position [rad].
    p_d_rad: Vec2
    # Control torque sent [N·m].
    u_nm: Vec2
    # Master DOB estimate [N·m].
    tau_dis_hat_nm: Vec2
    # Operator force [N].
    f_operator_n: Vec2
    # Step start lateness [ns].
    loop_late_ns: Int64
    # Seq of the latest feedback used (NO_SEQ if none).
    fb_seq: Int64
    # Measured round trip [ns], -1 unknown.
    rtt_ns: Int64
    # Feedback rejected so far: malformed payloads plus the core's rejections (stale
    # seq, non-finite values).
    rejected_total: UInt64
    # Force displayed to the operator, at the handle [N].
    f_display_n: Vec2
    # Passivity observer (TDPA) or energy into the channel so far (wave) [J]; NaN otherwise.
    passivity_j: Float64
    # Bit 0: MASTER_FLAG_FEEDBACK_GAP, bit 1: MASTER_FLAG_COMMAND_GAP (the operator's cue).
    flags: UInt64


@cython.dataclasses.dataclass(frozen=True)
class SlaveState(Message):
    """Slave internal state, one per control step (log only)."""

    stamp_ns: Int64
    seq: UInt64
    q_rad: Vec2
    dq_rad_s: Vec2
    # End-effector position [m].
    x_m: Vec2
    # Applied torque [N·m].
    tau_nm: Vec2
    # Slave DOB estimate [N·m].
    tau_dis_hat_nm: Vec2
    # Seq of the command applied (NO_SEQ if none).
    cmd_seq: Int64
    # Its playout position (as Feedback.cmd_pos), -1 if none.
    cmd_pos: Float64
    # Age of that command at application [ns].
    cmd_age_ns: Int64
    loop_late_ns: Int64
    # Same bits as Feedback.flags.
    flags: UInt64
    # Commands rejected so far (stale, wrong epoch, undecodable).
    rejected_total: UInt64
    # The environment's force on the handle (simulated plant or sensor) [N] and the
    # penetration [m] (NaN if unknown).
    f_contact_n: Vec2
    penetration_m: Float64
    # The slave's estimate of that force (sent back) [N].
    f_ext_hat_n: Vec2
    # Passivity observer (TDPA) or energy out of the channel so far (wave) [J]; NaN otherwise.
    passivity_j: Float64


@cython.dataclasses.dataclass(frozen=True)
class PlayoutState(Message):
    """A station's receive playout after its period (log only; common.station.playout).

    The counters are totals since the station started.
    """

    stamp_ns: Int64
    # The station's step index.
    seq: UInt64
    # DIRECTION_M2S (the slave's commands) or DIRECTION_S2M (the master's feedback).
    direction: UInt64
    # Playout position (seq plus blend fraction), -1 before the first message.
    position: Float64
    # Playout offset D and its target D*: release time of seq s is D + s * period, on the
    # receiver's clock minus the sender's (one-way delay plus clock offset) [ns].
    offset_ns: Float64
    target_ns: Float64
    # Messages handed to the playout.
    received: UInt64
    # Arrived after their place was passed.
    late: UInt64
    duplicate: UInt64
    # Passed while there.
    released: UInt64
    # Passed while missing (lost or late).
    skipped: UInt64
    # Periods without a new position (hold).
    repeated: UInt64
    # Periods whose blend bridged a missing message.
    interpolated: UInt64
    # Periods in which the offset moved toward its target.
    stretched: UInt64
    # Holds that ended with a re-anchor.
    reanchors: UInt64
    # Rejected: seq that does not fit its arrival time.
    implausible: UInt64
    # Duration of the current hold, 0 if playing [ns].
    gap_ns: Int64
    # Quantile minus median of the transit window: the jitter headroom [ns].
    spread_ns: Float64
    # Sum over released messages of release minus arrival time [ns].
    added_ns_sum: Float64
    # Messages in the buffer now, waiting for their release (the buffer level).
    buffered: UInt64
    # Gaps so far (holds of at least receiver.reanchor_gap_s) and the longest [ns].
    gaps: UInt64
    gap_max_ns: Int64


@cython.dataclasses.dataclass(frozen=True)
class RelayRecord(Message):
    """One message released by the delay relay (log only)."""

    # Actual release time [ns].
    stamp_ns: Int64
    # Arrival time at the relay [ns].
    t_in_ns: Int64
    # Planned release time [ns].
    scheduled_ns: Int64
    # Delay drawn for this message [ns].
    drawn_delay_ns: Int64
    # stamp_ns - scheduled_ns [ns].
    lateness_ns: Int64
    # DIRECTION_M2S (0) or DIRECTION_S2M (1).
    direction: UInt64
    relay_seq: UInt64
    # Messages waiting after this release.
    queue_depth: UInt64
    dropped_total: UInt64
    # Copies of this message released so far beyond the first.
    duplicated: UInt64


#: Every message type; the recorder, replay and tests iterate over it.
MESSAGE_TYPES: tuple[type[Message], ...] = (
    Command,
    Feedback,
    MasterState,
    SlaveState,
    PlayoutState,
    RelayRecord,
)

_SPECS: Mapping[type, MessageSpec] = MappingProxyType(
    {t: message_spec(t, t.__name__) for t in MESSAGE_TYPES}
)
_BY_SCHEMA_NAME: Mapping[str, type[Message]] = MappingProxyType(
    {spec.schema_name: t for t, spec in _SPECS.items()}
)


def spec_of(message_type: type) -> MessageSpec:
    """The wire description of a message type.

    Raises:
        TypeError: Not one of :data:`MESSAGE_TYPES`.
    """
    try:
        return _SPECS[message_type]
    except (KeyError, TypeError):
        raise TypeError(f"{message_type!r} is not a teleop message type") from None


def by_schema_name(schema_name: str) -> type[Message] | None:
    """Message type of a schema name (``teleop_msgs/msg/Command``), ``None`` if unknown."""
    return _BY_SCHEMA_NAME.get(schema_name)


_FORBIDDEN_PAIR_CHARS = frozenset("/*$?#@")


def validate_pair(pair: object) -> str:
    """Check a station-pair name is one Zenoh key chunk.

    Args:
        pair: Candidate name, e.g. ``"lab1"``.

    Returns:
        The name, unchanged.

    Raises:
        UserError: Not a string, empty, not printable or containing ``/ * $ ? # @``.
    """
    if not isinstance(pair, str):
        raise UserError(f"pair name must be a string, got {type(pair).__name__}")
    if not pair:
        raise UserError("pair name must not be empty")
    bad = sorted(set(pair) & _FORBIDDEN_PAIR_CHARS)
    if bad:
        raise UserError(f"pair name {pair!r} must not contain {' '.join(bad)}")
    if not pair.isprintable():
        raise UserError(f"pair name {pair!r} must be printable")
    return pair


@dataclass(frozen=True)
class TopicKeys:
    """Key expressions of one station pair (see :func:`keys`)."""

    m2s_sent: str
    m2s_delivered: str
    s2m_sent: str
    s2m_delivered: str
    master_state: str
    slave_state: str
    master_playout: str
    slave_playout: str
    relay_m2s: str
    relay_s2m: str


@cython.annotation_typing(False)  # a wrong type is bad input (UserError), not a TypeError
def keys(pair: str) -> TopicKeys:
    """Key expressions of station pair ``pair`` by role.

    Raises:
        UserError: Invalid pair name (see :func:`validate_pair`).
    """
    p = f"teleop/{validate_pair(pair)}"
    return TopicKeys(
        m2s_sent=f"{p}/m2s/sent",
        m2s_delivered=f"{p}/m2s/delivered",
        s2m_sent=f"{p}/s2m/sent",
        s2m_delivered=f"{p}/s2m/delivered",
        master_state=f"{p}/master/state",
        slave_state=f"{p}/slave/state",
        master_playout=f"{p}/master/playout",
        slave_playout=f"{p}/slave/playout",
        relay_m2s=f"{p}/relay/m2s",
        relay_s2m=f"{p}/relay/s2m",
    )


@cython.annotation_typing(False)  # a wrong type is bad input (UserError), not a TypeError
def topics(pair: str) -> dict[str, type[Message]]:
    """Topic table of station pair ``pair``: key expression → message type.

    Raises:
        UserError: Invalid pair name (see :func:`validate_pair`).
    """
    k = keys(pair)
    return {
        k.m2s_sent: Command,
        k.m2s_delivered: Command,
        k.s2m_sent: Feedback,
        k.s2m_delivered: Feedback,
        k.master_state: MasterState,
        k.slave_state: SlaveState,
        k.master_playout: PlayoutState,
        k.slave_playout: PlayoutState,
        k.relay_m2s: RelayRecord,
        k.relay_s2m: RelayRecord,
    }
