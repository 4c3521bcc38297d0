"""Hostile payloads at the stations' receive paths: property sweeps over seeded generators.

The pipeline under test is the one the stations run per received sample: CDR decode
(``MessageError`` = counted as malformed), then the periods (``slave_period``,
``master_period``): the on-arrival checks (``check_command``, ``check_feedback``) and the
playout's order checks. Properties: nothing but ``MessageError`` escapes a decoder,
nothing escapes the cores, every rejection is counted exactly once, an accepted message is
finite, in range, fresh, and its seq fits its arrival time.
"""

from __future__ import annotations

import dataclasses
import math
import struct

import numpy as np
import pytest

from common.config import Config
from common.messages import (
    CDR_LE_HEADER,
    COMMAND_FLAG_WAVE,
    Command,
    Feedback,
    MasterState,
    MessageError,
    RelayRecord,
    SlaveState,
    spec_of,
)
from common.model.devices import DeviceReading
from common.station.build import master_params, slave_params
from common.station.master import master_init, master_period
from common.station.slave import (
    MALFORMED,
    check_command,
    slave_init,
    slave_period,
)

READING = DeviceReading((0.0, 0.0), (0.0, 0.0), (0.0, 0.0), (0.0, 0.0), (0.0, 0.0),
                        (math.nan, math.nan), (math.nan, math.nan))  # fmt: skip

SEEDS = range(8)
N = 400
GATE_REASONS = {"non-finite", "out-of-range", "foreign-epoch", "too-old", "from-future"}
PLAYOUT_REASONS = {"not-newer", "duplicate", "implausible-seq"}
REASONS = GATE_REASONS | PLAYOUT_REASONS
T0 = 10_000_000_000_000  # local receive clock [ns]
SPECIAL = np.array([np.nan, np.inf, -np.inf, 1e308, -1e308, 1e30, 5e-324, -0.0, 0.0, 1.0])
MESSAGE_TYPES = (Command, Feedback, MasterState, SlaveState, RelayRecord)


@pytest.fixture(scope="module")
def sp():
    return slave_params(Config())


@pytest.fixture(scope="module")
def mp():
    return master_params(Config(), (0.5, 0.5))


def hostile_bytes(rng: np.random.Generator, cls: type) -> object:
    """One hostile payload for ``cls.decode``: bytes, wrong schema, wrong type, oversize ..."""
    size = spec_of(cls).size
    kind = rng.integers(9)
    if kind == 0:  # random bytes, random length
        return rng.bytes(int(rng.integers(0, 2 * size)))
    if kind == 1:  # random bytes, right length (header almost surely wrong)
        return rng.bytes(size)
    if kind == 2:  # right header, random body: arbitrary floats (NaN, inf ...) and ints
        return CDR_LE_HEADER + rng.bytes(size - len(CDR_LE_HEADER))
    if kind == 3:  # another message type's valid bytes (wrong schema)
        other = MESSAGE_TYPES[int(rng.integers(len(MESSAGE_TYPES)))]
        return CDR_LE_HEADER + rng.bytes(spec_of(other).size - len(CDR_LE_HEADER))
    if kind == 4:  # oversize
        return CDR_LE_HEADER + rng.bytes(int(rng.integers(size + 1, 1 << 20)))
    if kind == 5:  # truncated
        return CDR_LE_HEADER + rng.bytes(int(rng.integers(0, size - len(CDR_LE_HEADER))))
    if kind == 6:  # big-endian CDR header, right length
        return b"\x00\x00\x00\x00" + rng.bytes(size - 4)
    if kind == 7:  # wrong Python types
        return [None, "text", 12, 1.5, ["x"], {"a": 1}, object()][int(rng.integers(7))]
    return bytearray(CDR_LE_HEADER + rng.bytes(size - len(CDR_LE_HEADER)))


def decode_or_none(cls: type, data: object):
    try:
        return cls.decode(data)
    except MessageError:
        return None


def vec(rng: np.random.Generator, scale: float) -> tuple[float, float]:
    """Mostly plausible values, sometimes NaN/inf/huge."""
    out = []
    for _ in range(2):
        if rng.random() < 0.15:
            out.append(float(SPECIAL[rng.integers(len(SPECIAL))]))
        else:
            out.append(float(rng.normal(0.0, scale)))
    return (out[0], out[1])


def hostile_command(rng: np.random.Generator, t_ns: int, last_seq: int, epoch: int) -> Command:
    """A well-formed command with hostile content: bad values, replayed or future seqs/stamps."""
    r = rng.random()
    if r < 0.3:
        seq = last_seq + 1
    elif r < 0.5:
        seq = max(0, last_seq - int(rng.integers(0, 50)))  # replayed / out of order
    elif r < 0.6:
        seq = int(rng.integers(0, 1 << 63)) * 2 + int(rng.integers(2))  # up to 2**64 - 1
    else:
        seq = last_seq + int(rng.integers(1, 1000))
    r = rng.random()
    if r < 0.7:
        stamp = t_ns - int(rng.integers(0, 50_000_000))
    elif r < 0.8:
        stamp = t_ns - int(rng.integers(1, 1 << 62))  # stale
    elif r < 0.9:
        stamp = t_ns + int(rng.integers(1, 1 << 62))  # future
    else:
        stamp = int(rng.integers(-(1 << 63), 1 << 63))
    ep = epoch if rng.random() < 0.8 else int(rng.integers(1, 1 << 63))
    return Command(
        stamp_ns=stamp,
        epoch=ep,
        seq=seq,
        tau_nm=vec(rng, 2.0),
        q_ref_rad=vec(rng, 1.0),
        dq_ref_rad_s=vec(rng, 5.0),
        kp_nm_per_rad=tuple(abs(v) for v in vec(rng, 100.0)),
        kd_nms_per_rad=vec(rng, 5.0),
        flags=int(rng.integers(0, 1 << 63)),
        wave_u=vec(rng, 1.0),
        wave_b_nms_per_rad=(0.0, 0.0),
        energy_j=0.0,
    )


# --------------------------------------------------------------------------- decoders


@pytest.mark.parametrize("seed", SEEDS)
@pytest.mark.parametrize("cls", MESSAGE_TYPES, ids=lambda c: c.__name__)
def test_decoders_raise_only_message_error(cls, seed):
    rng = np.random.default_rng([seed, 1])
    for _ in range(N):
        data = hostile_bytes(rng, cls)
        try:
            msg = cls.decode(data)
        except MessageError as exc:
            reason = str(exc)
            msg = None
        if msg is None:
            assert "\n" not in reason  # one-line reason for the log
            continue
        # accepted: exactly the right size with the little-endian CDR header
        assert isinstance(data, bytes | bytearray)
        assert len(data) == spec_of(cls).size
        assert bytes(data[:4]) == CDR_LE_HEADER
        assert cls.decode(msg.encode()) == msg or _has_nan(msg)


def _has_nan(msg) -> bool:
    for v in (getattr(msg, f.name) for f in dataclasses.fields(msg)):
        items = v if isinstance(v, tuple) else (v,)
        if any(isinstance(x, float) and math.isnan(x) for x in items):
            return True
    return False


# A valid command's fields but its stamp and seq.
BASE = dict(
    epoch=5,
    tau_nm=(0.0, 0.0),
    q_ref_rad=(0.1, 0.1),
    dq_ref_rad_s=(0.0, 0.0),
    kp_nm_per_rad=(10.0, 10.0),
    kd_nms_per_rad=(1.0, 1.0),
    flags=0,
    wave_u=(0.0, 0.0),
    wave_b_nms_per_rad=(0.0, 0.0),
    energy_j=0.0,
)


def test_encode_rejects_out_of_range_fields():
    good = Command(stamp_ns=0, seq=2, **BASE)
    assert Command.decode(good.encode()) == good
    for bad in (
        {"seq": -1},
        {"seq": 1 << 64},
        {"stamp_ns": 1 << 63},
        {"tau_nm": (1.0,)},
        {"tau_nm": ("a", 1.0)},
        {"epoch": 1.5},
    ):
        fields = {**{f.name: getattr(good, f.name) for f in dataclasses.fields(good)}, **bad}
        with pytest.raises(MessageError):
            Command(**fields).encode()


# --------------------------------------------------------------------------- slave


def _new_reason(before: tuple, after: tuple) -> str:
    """The reason counted between two ``reject_reasons`` snapshots ('' if none)."""
    old = dict(before)
    new = [r for r, n in after if n > old.get(r, 0)]
    assert len(new) <= 1
    return new[0] if new else ""


def run_slave(sp, payloads, t_ns_of):
    """The slave station's receive path, one arrival per period.

    Returns (state, malformed, accepted, reasons); ``accepted`` holds (state before,
    command, arrival time).
    """
    state = slave_init(sp, (0.0, 0.0), 1)
    malformed = 0
    accepted = []
    reasons: dict[str, int] = {}
    for i, data in enumerate(payloads):
        t = t_ns_of(i)
        cmd = decode_or_none(Command, data)
        if cmd is None:
            malformed += 1
            continue
        before = state
        gate = check_command(sp, before, cmd, t)
        state, out = slave_period(sp, state, t, 0, [(t, cmd)], READING)
        reason = _new_reason(before.reject_reasons, state.reject_reasons)
        assert all(math.isfinite(v) for v in out.tau)
        if gate:
            assert reason == gate
        else:
            assert reason in {"", *PLAYOUT_REASONS}
        if reason:
            assert reason in REASONS
            assert state.rejected == before.rejected + 1
            reasons[reason] = reasons.get(reason, 0) + 1
            continue
        assert state.rejected == before.rejected
        accepted.append((before, cmd, t))
    return state, malformed, accepted, reasons


@pytest.mark.parametrize("seed", SEEDS)
def test_slave_counts_every_hostile_command(sp, seed):
    rng = np.random.default_rng([seed, 2])
    epoch = 77
    payloads = []
    last_seq = 0
    for i in range(N):
        t = T0 + i * 1_000_000
        if rng.random() < 0.4:
            payloads.append(hostile_bytes(rng, Command))
        else:
            cmd = hostile_command(rng, t, last_seq, epoch)
            last_seq = max(last_seq, min(cmd.seq, 1 << 40))
            try:
                payloads.append(cmd.encode())
            except MessageError:
                payloads.append(b"")
    state, malformed, accepted, reasons = run_slave(sp, payloads, lambda i: T0 + i * 1_000_000)
    assert malformed + len(accepted) + sum(reasons.values()) == len(payloads)
    assert dict(state.reject_reasons) == reasons
    assert state.rejected == sum(reasons.values())
    for before, ac, t in accepted:
        values = (
            *ac.tau_nm,
            *ac.q_ref_rad,
            *ac.dq_ref_rad_s,
            *ac.kp_nm_per_rad,
            *ac.kd_nms_per_rad,
        )
        assert all(math.isfinite(v) for v in values)
        assert all(abs(v) <= sp.max_command_torque_nm for v in ac.tau_nm)
        assert all(abs(v) <= sp.max_command_angle_rad for v in ac.q_ref_rad)
        # transit time within max age of the smallest one seen before (clock-offset free)
        # (a new master epoch starts a new baseline)
        same_epoch = before.cmd is not None and before.cmd.epoch == ac.epoch
        if before.transit_min_ns is not None and same_epoch:
            assert abs((t - ac.stamp_ns) - before.transit_min_ns) <= sp.max_command_age_ns
        if before.cmd is not None and before.cmd.epoch == ac.epoch:
            assert ac.seq > before.cmd.seq
    assert reasons, "the generator should produce rejections"


def test_slave_replay_and_reorder_are_judged_by_the_playout(sp):
    """Reordered commands are fine until their place is passed; a duplicate of a held seq
    and a replay of a played one are rejected; a forged far-away seq too."""
    seqs = [1, 2, 3, 3, 2, 10, 4, 11]
    payloads = [Command(stamp_ns=T0, seq=s, **BASE).encode() for s in seqs]
    state, malformed, accepted, reasons = run_slave(sp, payloads, lambda i: T0)
    assert [ac.seq for _, ac, _ in accepted] == [1, 2, 3, 10, 4, 11]
    assert reasons == {"duplicate": 2}
    assert malformed == 0
    stale = Command(stamp_ns=T0 - sp.max_command_age_ns - 1, seq=12, **BASE)
    future = Command(stamp_ns=T0 + sp.max_command_age_ns + 1, seq=13, **BASE)
    assert check_command(sp, state, stale, T0) == "too-old"
    assert check_command(sp, state, future, T0) == "from-future"
    # once the playout has passed seq 2, a replay of it is late
    for k in range(1, 400):
        t = T0 + k * 1_000_000
        cmd = Command(stamp_ns=t, seq=11 + k, **BASE)
        state, _ = slave_period(sp, state, t, 0, [(t, cmd)], READING)
    t = T0 + 400 * 1_000_000
    before = state.reject_reasons
    replay = Command(stamp_ns=t, seq=2, **BASE)
    forged = Command(stamp_ns=t, seq=2**63, **BASE)
    state, _ = slave_period(sp, state, t, 0, [(t, replay), (t, forged)], READING)
    assert dict(state.reject_reasons)["not-newer"] == dict(before).get("not-newer", 0) + 1
    assert dict(state.reject_reasons)["implausible-seq"] == 1
    assert state.cmd_pos < 500


def test_slave_rejects_bad_wave_fields_and_survives_a_zero_impedance(sp):
    """The wave fields are checked like the others; a wave command with a zero impedance on
    one joint is not run as a wave port (it would divide by zero)."""
    base = {**BASE, "flags": COMMAND_FLAG_WAVE, "wave_b_nms_per_rad": (1.0, 1.0)}
    state = slave_init(sp, (0.0, 0.0), 1)
    for bad, reason in (
        ({"wave_u": (math.nan, 0.0)}, "non-finite"),
        ({"wave_b_nms_per_rad": (1.0, math.inf)}, "non-finite"),
        ({"energy_j": math.nan}, "non-finite"),
        ({"wave_b_nms_per_rad": (-1.0, 1.0)}, "out-of-range"),
        ({"wave_b_nms_per_rad": (1.0, 1e5)}, "out-of-range"),
    ):
        assert (
            check_command(sp, state, Command(stamp_ns=T0, seq=1, **{**base, **bad}), T0) == reason
        )
    zero = {**base, "wave_b_nms_per_rad": (1.0, 0.0)}
    for k in range(200):
        t = T0 + k * 1_000_000
        cmd = Command(stamp_ns=t, seq=k, **zero)
        state, out = slave_period(sp, state, t, 0, [(t, cmd)], READING)
    assert all(math.isfinite(v) for v in out.tau)


@pytest.mark.parametrize("seed", SEEDS)
def test_slave_period_counts_every_hostile_arrival(sp, seed):
    """The whole period, as the station runs it: malformed, rejected and played out."""
    rng = np.random.default_rng([seed, 4])
    state = slave_init(sp, (0.0, 0.0), 1)
    reading = READING
    n_malformed = n_arrivals = 0
    last_seq = 0
    first_seen: list[str] = []
    for k in range(N):
        t = T0 + k * 1_000_000
        arrivals = []
        for _ in range(int(rng.integers(0, 4))):
            if rng.random() < 0.4:
                cmd = decode_or_none(Command, hostile_bytes(rng, Command))
            else:
                cmd = hostile_command(rng, t, last_seq, 77)
                last_seq = max(last_seq, min(cmd.seq, 1 << 40))
            n_malformed += cmd is None
            arrivals.append((t, cmd))
        n_arrivals += len(arrivals)
        state, out = slave_period(sp, state, t, 0, arrivals, reading)
        first_seen += out.new_rejections
        assert all(math.isfinite(v) for v in out.tau)
        assert out.log.rejected_total == state.rejected
        assert out.feedback.seq == k
    reasons = dict(state.reject_reasons)
    assert reasons.get(MALFORMED, 0) == n_malformed
    assert state.rejected == sum(reasons.values()) <= n_arrivals
    assert first_seen == [r for r, _ in state.reject_reasons]  # each reported once


# --------------------------------------------------------------------------- master


@pytest.mark.parametrize("seed", SEEDS)
def test_master_counts_every_hostile_feedback(mp, seed):
    """The master's period on hostile feedback: every arrival is played or counted once,
    and what is played is finite."""
    rng = np.random.default_rng([seed, 3])
    state = master_init(mp, (0.0, 0.0), 1)
    malformed = accepted = 0
    for k in range(N):
        t = T0 + k * 1_000_000
        if rng.random() < 0.4:
            data = hostile_bytes(rng, Feedback)
        else:
            seq = int(rng.integers(0, 1 << 63)) if rng.random() < 0.1 else int(rng.integers(0, N))
            fb = Feedback(
                stamp_ns=int(rng.integers(-(1 << 63), 1 << 63)),
                epoch=int(rng.choice([9, 9, 9, int(rng.integers(1, 1 << 63))])),
                seq=seq,
                cmd_seq=int(rng.integers(-1, 1 << 40)),
                cmd_stamp_ns=int(rng.integers(-(1 << 63), 1 << 63)),
                cmd_epoch=int(rng.integers(0, 1 << 63)),
                cmd_pos=float(rng.choice([math.nan, -1.0, 1e300, float(rng.integers(0, N))])),
                q_rad=vec(rng, 1.0),
                dq_rad_s=vec(rng, 5.0),
                tau_nm=vec(rng, 2.0),
                tau_dis_hat_nm=vec(rng, 2.0),
                flags=int(rng.integers(0, 1 << 63)),
                x_m=vec(rng, 1.0),
                tau_ext_hat_nm=vec(rng, 1.0),
                f_ext_hat_n=vec(rng, 10.0),
                wave_v=vec(rng, 1.0),
                energy_j=float(rng.choice([math.nan, 0.0, 1e300, -1.0])),
            )
            data = fb.encode()
        fb = decode_or_none(Feedback, data)
        if fb is None:
            malformed += 1
            continue
        before = state
        state, out = master_period(mp, state, t, 0, [(t, fb)], READING)
        assert all(math.isfinite(v) for v in (*state.p_d, *state.w_d, *out.tau_motor))
        if state.rejected == before.rejected:
            accepted += 1
        else:
            assert state.rejected == before.rejected + 1
            assert _new_reason(before.reject_reasons, state.reject_reasons) in REASONS
    assert malformed + accepted + state.rejected == N
    assert state.rejected > 0


def test_cdr_header_constant_is_little_endian():
    assert CDR_LE_HEADER == b"\x00\x01\x00\x00"
    assert struct.calcsize("<q") == 8
