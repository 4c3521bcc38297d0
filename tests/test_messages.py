"""Wire format of common.messages: golden bytes, round trips, hostile inputs."""

import dataclasses
import math
import struct

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from common.errors import UserError
from common.messages import (
    CDR_LE_HEADER,
    MESSAGE_TYPES,
    Command,
    Feedback,
    MasterState,
    MessageError,
    PlayoutState,
    RelayRecord,
    SlaveState,
    by_schema_name,
    keys,
    spec_of,
    topics,
    validate_pair,
)

GOLDEN_COMMAND = Command(
    stamp_ns=-2,
    epoch=0x0102030405060708,
    seq=2,
    tau_nm=(1.0, -2.0),
    q_ref_rad=(0.5, 0.0),
    dq_ref_rad_s=(0.25, -0.0),
    kp_nm_per_rad=(100.0, 2.0),
    kd_nms_per_rad=(1.5, 0.0),
    flags=1,
    wave_u=(0.0, 0.0),
    wave_b_nms_per_rad=(0.0, 0.0),
    energy_j=0.0,
)
# Hand-computed XCDR1 little endian (IEEE 754 doubles written out byte by byte).
GOLDEN_COMMAND_HEX = (
    "00010000"  # encapsulation: CDR_LE, options 0
    "feffffffffffffff"  # stamp_ns = -2 (int64)
    "0807060504030201"  # epoch = 0x0102030405060708 (uint64)
    "0200000000000000"  # seq = 2
    "000000000000f03f"
    "00000000000000c0"  # tau_nm = 1.0, -2.0 (no length prefix)
    "000000000000e03f"
    "0000000000000000"  # q_ref_rad = 0.5, 0.0
    "000000000000d03f"
    "0000000000000080"  # dq_ref_rad_s = 0.25, -0.0
    "0000000000005940"
    "0000000000000040"  # kp_nm_per_rad = 100.0, 2.0
    "000000000000f83f"
    "0000000000000000"  # kd_nms_per_rad = 1.5, 0.0
    "0100000000000000"  # flags = 1
    "0000000000000000"  # wave_u[0] = 0.0
    "0000000000000000"  # wave_u[1] = 0.0
    "0000000000000000"  # wave_b_nms_per_rad[0] = 0.0
    "0000000000000000"  # wave_b_nms_per_rad[1] = 0.0
    "0000000000000000"  # energy_j = 0.0
)
GOLDEN_COMMAND_SCHEMA = """\
int64 stamp_ns
uint64 epoch
uint64 seq
float64[2] tau_nm
float64[2] q_ref_rad
float64[2] dq_ref_rad_s
float64[2] kp_nm_per_rad
float64[2] kd_nms_per_rad
uint64 flags
float64[2] wave_u
float64[2] wave_b_nms_per_rad
float64 energy_j
"""


def random_message(cls, rng):
    values = {}
    for name, ros2 in spec_of(cls).fields:
        if ros2 == "int64":
            values[name] = int(rng.integers(-(2**63), 2**63 - 1, endpoint=True))
        elif ros2 == "uint64":
            values[name] = int(rng.integers(0, 2**64 - 1, endpoint=True, dtype=np.uint64))
        elif ros2 == "float64":
            values[name] = float(rng.normal())
        else:
            values[name] = tuple(float(x) for x in rng.normal(scale=1e3, size=2))
    return cls(**values)


_FLOATS = st.floats(allow_nan=False, width=64)
_FIELD = {
    "int64": st.integers(-(2**63), 2**63 - 1),
    "uint64": st.integers(0, 2**64 - 1),
    "float64": _FLOATS,
    "float64[2]": st.tuples(_FLOATS, _FLOATS),
}


def messages(cls):
    """Any valid message of ``cls`` (every field over its whole wire range)."""
    return st.builds(cls, **{name: _FIELD[ros2] for name, ros2 in spec_of(cls).fields})


def fields_of(msg):
    return {f.name: getattr(msg, f.name) for f in dataclasses.fields(msg)}


def test_golden_command_bytes():
    assert GOLDEN_COMMAND.encode() == bytes.fromhex(GOLDEN_COMMAND_HEX)
    assert Command.decode(bytes.fromhex(GOLDEN_COMMAND_HEX)) == GOLDEN_COMMAND


def test_golden_command_schema():
    spec = spec_of(Command)
    assert spec.schema_name == "teleop_msgs/msg/Command"
    assert spec.schema_text == GOLDEN_COMMAND_SCHEMA
    assert spec.size == 156


@pytest.mark.parametrize("cls", MESSAGE_TYPES)
def test_layout_has_no_padding(cls):
    spec = spec_of(cls)
    n_words = sum(2 if t == "float64[2]" else 1 for _, t in spec.fields)
    assert spec.size == len(CDR_LE_HEADER) + 8 * n_words
    assert [f for f, _ in spec.fields] == list(cls.__dataclass_fields__)
    assert spec.schema_text.splitlines() == [f"{t} {n}" for n, t in spec.fields]
    assert by_schema_name(spec.schema_name) is cls


def test_sizes_distinct_so_wrong_type_is_caught_by_length():
    sizes = [spec_of(t).size for t in MESSAGE_TYPES]
    assert len(set(sizes)) == len(sizes)
    data = GOLDEN_COMMAND.encode()
    for cls in (Feedback, MasterState, SlaveState, RelayRecord):
        with pytest.raises(MessageError, match="expected"):
            cls.decode(data)


@pytest.mark.parametrize("cls", MESSAGE_TYPES)
def test_round_trip(cls):
    @given(messages(cls))
    def check(msg):
        data = msg.encode()
        assert type(data) is bytes
        assert len(data) == spec_of(cls).size
        out = cls.decode(data)
        assert out == msg
        assert type(out) is cls
        assert hash(out) == hash(msg)
        assert cls.decode(bytearray(data)) == msg
        assert cls.decode(memoryview(data)) == msg

    check()


@pytest.mark.parametrize("cls", MESSAGE_TYPES)
def test_extremes_and_non_finite_are_decoded_not_judged(cls):
    values = {}
    for name, ros2 in spec_of(cls).fields:
        values[name] = {
            "int64": -(2**63),
            "uint64": 2**64 - 1,
            "float64": math.nan,
            "float64[2]": (math.nan, -math.inf),
        }[ros2]
    msg = cls(**values)
    out = cls.decode(msg.encode())
    assert out.encode() == msg.encode()
    for name, ros2 in spec_of(cls).fields:
        if ros2 == "float64[2]":
            assert math.isnan(getattr(out, name)[0])
            assert getattr(out, name)[1] == -math.inf
        elif ros2 == "float64":
            assert math.isnan(getattr(out, name))
        else:
            assert getattr(out, name) == values[name]


def test_numpy_arrays_are_accepted_by_encode():
    q = np.array([0.5, 0.0])
    msg = Command(**{**fields_of(GOLDEN_COMMAND), "q_ref_rad": q, "seq": np.uint64(2)})
    assert msg.encode() == GOLDEN_COMMAND.encode()
    out = Command.decode(msg.encode())
    assert out.q_ref_rad == (0.5, 0.0)
    assert all(type(x) is float for x in out.q_ref_rad)


@pytest.mark.parametrize(
    "change",
    [
        {"tau_nm": (1.0,)},
        {"tau_nm": (1.0, 2.0, 3.0)},
        {"tau_nm": np.zeros(3)},
        {"tau_nm": 1.0},
        {"tau_nm": ("a", "b")},
        {"seq": -1},
        {"epoch": 2**64},
        {"stamp_ns": 2**63},
        {"stamp_ns": 1.5},
        {"flags": None},
    ],
)
def test_encode_rejects_bad_fields(change):
    msg = Command(**{**fields_of(GOLDEN_COMMAND), **change})
    with pytest.raises(MessageError, match="^Command: cannot encode"):
        msg.encode()


def test_messages_are_frozen():
    with pytest.raises(AttributeError):
        GOLDEN_COMMAND.seq = 3  # type: ignore[misc]


# -- hostile inputs: always MessageError, never anything else --------------------------

GOOD = GOLDEN_COMMAND.encode()


@pytest.mark.parametrize("cls", MESSAGE_TYPES)
def test_every_truncation_and_extension_rejected(cls):
    data = random_message(cls, np.random.default_rng(0)).encode()
    for n in range(len(data)):
        with pytest.raises(MessageError, match=f"expected {len(data)} bytes, got {n}"):
            cls.decode(data[:n])
    for extra in (b"\x00", b"\x00" * 8, data):
        with pytest.raises(MessageError, match="expected"):
            cls.decode(data + extra)


@pytest.mark.parametrize(
    "header",
    [
        b"\x00\x00\x00\x00",  # CDR big endian
        b"\x00\x03\x00\x00",  # PL_CDR_LE
        b"\x00\x07\x00\x00",  # CDR2_LE
        b"\x00\x01\x00\x01",  # options set
        b"\x01\x00\x00\x00",
        b"\xff\xff\xff\xff",
    ],
)
def test_wrong_header_rejected(header):
    with pytest.raises(MessageError, match="bad CDR header"):
        Command.decode(header + GOOD[4:])


@pytest.mark.parametrize(
    "data", [None, 0, 1.5, "x" * 116, GOOD.hex(), list(GOOD), tuple(GOOD), object(), {}]
)
@pytest.mark.parametrize("cls", MESSAGE_TYPES)
def test_wrong_python_type_rejected(cls, data):
    with pytest.raises(MessageError, match="expected bytes"):
        cls.decode(data)


@given(st.binary(max_size=300), st.booleans())
def test_random_bytes_only_raise_message_error(data, with_header):
    if with_header:
        data = CDR_LE_HEADER + data  # get past the header check more often
    for cls in MESSAGE_TYPES:
        if len(data) == spec_of(cls).size and data[:4] == CDR_LE_HEADER:
            assert cls.decode(data).encode() == data
            continue
        with pytest.raises(MessageError) as info:
            cls.decode(data)
        assert str(info.value).startswith(cls.__name__)
        assert "\n" not in str(info.value)


@pytest.mark.parametrize("cls", MESSAGE_TYPES)
def test_right_size_random_payload_decodes(cls):
    rng = np.random.default_rng(1)
    data = CDR_LE_HEADER + rng.bytes(spec_of(cls).size - 4)
    out = cls.decode(data)
    assert out.encode() == data
    assert struct.unpack_from("<q", data, 4)[0] == out.stamp_ns


def test_message_error_is_value_error():
    assert issubclass(MessageError, ValueError)


# -- topics and pair names -----------------------------------------------------------


def test_topic_table():
    table = topics("lab1")
    assert table == {
        "teleop/lab1/m2s/sent": Command,
        "teleop/lab1/m2s/delivered": Command,
        "teleop/lab1/s2m/sent": Feedback,
        "teleop/lab1/s2m/delivered": Feedback,
        "teleop/lab1/master/state": MasterState,
        "teleop/lab1/slave/state": SlaveState,
        "teleop/lab1/master/playout": PlayoutState,
        "teleop/lab1/slave/playout": PlayoutState,
        "teleop/lab1/relay/m2s": RelayRecord,
        "teleop/lab1/relay/s2m": RelayRecord,
    }
    k = keys("lab1")
    assert k.m2s_sent == "teleop/lab1/m2s/sent"
    assert k.relay_s2m == "teleop/lab1/relay/s2m"
    assert set(dataclasses.asdict(k).values()) == set(table)


@pytest.mark.parametrize("pair", ["lab1", "a", "pair-2_x.y", "ünï", "with space"])
def test_valid_pairs(pair):
    assert validate_pair(pair) == pair


@pytest.mark.parametrize(
    "pair", ["", "a/b", "a*", "**", "$x", "a?", "#", "me@host", "tab\t", "nl\n", "\x00", 3, None]
)
def test_invalid_pairs(pair):
    with pytest.raises(UserError):
        validate_pair(pair)
    with pytest.raises(UserError):
        topics(pair)


def test_foxglove_style_cdr_decoder_agrees():
    """mcap_ros2 (the ROS 2 CDR decoder of the mcap project) reads our bytes and schema."""
    from mcap_ros2._dynamic import generate_dynamic

    for cls in MESSAGE_TYPES:
        msg = random_message(cls, np.random.default_rng(3))
        spec = spec_of(cls)
        out = generate_dynamic(spec.schema_name, spec.schema_text)[spec.schema_name](msg.encode())
        for name, ros2 in spec_of(cls).fields:
            got = getattr(out, name)
            want = getattr(msg, name)
            assert (tuple(got) if ros2 == "float64[2]" else got) == want, name
